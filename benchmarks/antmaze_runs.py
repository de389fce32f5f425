"""Long `antmaze_gcqs.py` runs whose results are kept in git (a benchmark, not a test). Docs: docs/antmaze.md.

Runs the script on one maze per seed, one after another, each with `--threads` torch threads, at the script's
defaults plus `--extra-args` (a reading or a change under test, named by `--tag`). A finished run leaves, under
`benchmarks/results/antmaze/{maze}/{tag or default}_seed{seed}/`:
- `progress.csv` (the run's per-epoch log, with the success against path cell) and `events.tfevents`;
- `manifest.json`: command, commit, torch threads, machine, wall time, and the settings the run resolved (success
  and reward radius, frame skip, T, train start, subgoals reading, prior dtype), read from its checkpoint.
Runs already there with `--n-epochs` rows are skipped. Work in progress lives in `--out` (outside git); a run found
there with a checkpoint is resumed from it. While a file `PAUSE` exists in `--out`, the next run waits. `--snapshot`
copies the runs in progress as they stand, marked `"complete": false`.

python benchmarks/antmaze_runs.py --maze U --seeds 1 2 --n-epochs 20
python benchmarks/antmaze_runs.py --maze U --seeds 1 --n-epochs 6 --tag rr045 "--extra-args=--reward-radius 0.45"
"""
import csv
import json
import os
import platform
import re
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = ("maze", "max_episode_steps", "success_radius", "reward_radius", "frame_skip", "gear", "train_start",
            "subgoals", "beta", "gamma", "bc_coef", "prior_eps", "prior_min_log_std", "random_goal_ratio", "batch_size",
            "n_subgoals", "num_envs", "n_update_blocks", "distance_episodes")


@dataclass
class Args:
    maze: str = "U"
    """the maze (antmaze_gcqs.py's --maze)"""
    seeds: tuple[int, ...] = (1, 2)
    """seeds to run, in this order"""
    n_epochs: int = 20
    """epochs per run (at the defaults an epoch is 100 episodes: 50,000 env steps on U; 20 epochs are 1M)"""
    threads: int = 1
    """torch threads of each run (OMP_NUM_THREADS)"""
    out: str = "benchmarks/out/antmaze"
    """working folder of the runs (checkpoints live here, outside git)"""
    results: str = "benchmarks/results/antmaze"
    """where each finished run's progress.csv, TensorBoard events and manifest are kept"""
    extra_args: str = ""
    """further flags passed to every run, written `"--extra-args=--beta 0"`; give `--tag` with it"""
    tag: str = ""
    """the runs' folder name `{tag}_seed{seed}` (default: `default`), for runs with `--extra-args`"""
    snapshot: bool = False
    """run nothing: copy the runs in progress under `--out` to `--results` as they stand, `"complete": false`"""


def machine():
    cpu = platform.processor()
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()}


def n_rows(path):
    if not path.exists():
        return 0
    with open(path) as f:
        return len(list(csv.DictReader(f)))


def keep(cwd, dest):
    """Copy a run's progress.csv and TensorBoard events from its working folder; its wall time."""
    (run_dir,) = (cwd / "runs").iterdir()
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copy(run_dir / "progress.csv", dest / "progress.csv")
    for old in dest.glob("events*.tfevents"):
        old.unlink()
    events = sorted(run_dir.glob("events.out.tfevents.*"), key=lambda p: p.stat().st_mtime)
    for i, path in enumerate(events):  # one file per (re)start of the run
        shutil.copy(path, dest / (f"events{i}.tfevents" if i else "events.tfevents"))
    with open(run_dir / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    return float(rows[-1]["wall_s"]) if rows else 0.0


def resolved_settings(cwd):
    """What the run used: its checkpoint's settings, and the prior dtype from its banners (one per start)."""
    import torch

    (run_dir,) = (cwd / "runs").iterdir()
    saved = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=True, mmap=True)
    text = (cwd / "stdout.txt").read_text() if (cwd / "stdout.txt").exists() else ""
    dtypes = sorted(set(re.findall(r", prior (\w+), output ", text)))
    return {**{key: saved["args"].get(key) for key in SETTINGS}, "env_steps": saved["env_steps"],
            "prior_dtype": "+".join(dtypes) or "not recorded"}


def manifest(args, seed, cwd, started, wall_s, **more):
    return {"script": "antmaze_gcqs", "seed": seed, "extra_args": args.extra_args, "n_epochs": args.n_epochs,
            **started, **resolved_settings(cwd), "torch_threads": args.threads, "device": "cpu", "machine": machine(),
            "wall_s": wall_s, **more}


def main(args):
    if args.n_epochs < 1 or args.threads < 1:
        raise SystemExit("--n-epochs and --threads must be >= 1")
    if bool(args.extra_args) != bool(args.tag):
        raise SystemExit("--extra-args and --tag go together: runs with other flags need their own folder name")
    if args.tag and not re.fullmatch(r"[A-Za-z0-9.]+(-[A-Za-z0-9.]+)*", args.tag):
        raise SystemExit(f"--tag {args.tag!r}: use letters, digits, dots and single hyphens (it names folders)")
    sys.path.insert(0, str(ROOT))
    import antmaze_gcqs

    args.maze = antmaze_gcqs.resolve_maze(args.maze)  # the canonical name (it names folders), or a clear error
    name = args.tag or "default"
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads)}
    for seed in args.seeds:
        cwd = Path(args.out).resolve() / args.maze / f"{name}_seed{seed}"
        dest = Path(args.results).resolve() / args.maze / f"{name}_seed{seed}"
        if args.snapshot:
            if (cwd / "runs").is_dir() and list((cwd / "runs").glob("*/checkpoint.pt")) and \
                    n_rows(dest / "progress.csv") < args.n_epochs:
                started = json.loads((cwd / "started.json").read_text())
                wall_s = keep(cwd, dest)
                (dest / "manifest.json").write_text(json.dumps(manifest(
                    args, seed, cwd, started, wall_s, epochs_done=n_rows(dest / "progress.csv"), complete=False,
                    snapshot=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())), indent=2) + "\n")
                print(f"seed {seed}: {n_rows(dest / 'progress.csv')} of {args.n_epochs} epochs kept in {dest}")
            continue
        if n_rows(dest / "progress.csv") >= args.n_epochs:
            print(f"seed {seed}: already in {dest}, skipped", flush=True)
            continue
        cwd.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, str(ROOT / "antmaze_gcqs.py"), "--maze", args.maze, "--seed", str(seed),
               "--n-epochs", str(args.n_epochs)] + shlex.split(args.extra_args)
        checkpoints = sorted((cwd / "runs").glob("*/checkpoint.pt")) if (cwd / "runs").exists() else []
        if checkpoints:  # continue an interrupted run; its settings come from the checkpoint
            run_cmd = [sys.executable, str(ROOT / "antmaze_gcqs.py"), "--resume", str(checkpoints[-1]),
                       "--n-epochs", str(args.n_epochs)]
        else:
            shutil.rmtree(cwd / "runs", ignore_errors=True)
            run_cmd = cmd
        while (Path(args.out).resolve() / "PAUSE").exists():  # holds the next run back (a timing needs both cores)
            time.sleep(10)
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "diff", "--quiet", "HEAD", "--", "antmaze_gcqs.py"], cwd=ROOT).returncode != 0
        command = " ".join([f"OMP_NUM_THREADS={args.threads}", "python", "antmaze_gcqs.py"] + cmd[2:])
        started = {"command": command, "commit": commit, "uncommitted_changes": dirty}
        if checkpoints:  # the code it started with; the command as it now runs to its end
            started = {**json.loads((cwd / "started.json").read_text()), "command": command, "resumed_at": commit}
        (cwd / "started.json").write_text(json.dumps(started) + "\n")
        t0 = time.time()
        print(f"seed {seed}: {' '.join(run_cmd)}", flush=True)
        with open(cwd / "stdout.txt", "a") as log:
            code = subprocess.run(run_cmd, cwd=cwd, stdout=log, stderr=subprocess.STDOUT, env=env).returncode
        if code != 0:
            raise SystemExit(f"seed {seed} failed (exit {code}); see {cwd / 'stdout.txt'}")
        wall_s = keep(cwd, dest)
        (dest / "manifest.json").write_text(json.dumps(manifest(
            args, seed, cwd, started, wall_s, resumed=bool(checkpoints), complete=True,
            finished=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            session_wall_s=round(time.time() - t0, 1)), indent=2) + "\n")
        print(f"seed {seed}: done in {wall_s:.0f} s, kept in {dest}", flush=True)


if __name__ == "__main__":
    main(tyro.cli(Args))
