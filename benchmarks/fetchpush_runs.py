"""Long runs on the paper's Fetch and Hand tasks whose results are kept in git (a benchmark, not a test).
FetchPush-v4 by default; `--env-id` picks another task. Docs: README.md, "Results".

Runs one algorithm script per seed, one after another, each with `--threads` torch threads, at
one of the paper's two update protocols (REFERENCE.md, "The training protocol"):
- `--n-update-blocks 1`: the code the baselines come from (one block of 40 updates per cycle);
- `--n-update-blocks 13`: the GCQS code on a GPU (13 blocks of 40 updates per cycle).
Every run has batch 1024, 1000 episodes per epoch (20 envs x 50 cycles) and 100 test episodes, on
every task (the counts are of episodes, so they hold whatever the episode length T: 50 steps, 100 on
HandManipulateBlockRotateZ-v1). The tasks (`--env-id`) and the epochs a run has unless `--n-epochs`
says otherwise: FetchReach-v4 5; FetchPush-v4, FetchPickAndPlace-v4, FetchSlide-v4, HandReach-v3 and
HandManipulateBlockRotateZ-v1 20. Only these ids are taken (Fetch ids at -v4, the only registered version).
On the two Hand tasks `gcqs.py` runs with `--subgoal-fraction 0.2` (TASK_FLAGS: why, and what it buys).

A finished run leaves, under `{results}/blocks{B}/{script}_seed{seed}/`:
- `progress.csv`, the run's own per-epoch log;
- `events.tfevents` (its TensorBoard file: relabel offsets, successful episode lengths);
- `manifest.json`: env id and its T, command (with the task's flags, also as `task_flags`), commit, torch
  threads, machine, device, wall time, start and end, and for GCQS the `--subgoals` reading and the prior
  dtype the run used (`subgoals`, `prior_dtype`).
`{results}` is by default `benchmarks/results/{task}`, the env id in lower case without its version
(`fetchpush`, `fetchreach`, `fetchpickandplace`, `fetchslide`, `handreach`, `handmanipulateblockrotatez`).
Runs already there with `--n-epochs` rows are skipped, so later calls add seeds without redoing
earlier ones. A run continued past the length it was finished at goes to a folder of its own,
`--results benchmarks/results/{task}_epochs{N}` (as `benchmarks/results/fetchpush_epochs50` was made), so
that the shorter result stays: a call whose `--results` holds a complete result of fewer epochs than
`--n-epochs` stops before it starts anything and says so.

Work in progress lives in `--out` (not in git): FetchPush-v4 runs in `{out}/blocks{B}/{script}_seed{seed}/`
(`--out` by default `benchmarks/out/fetchpush`), the other tasks' in `{out}/{task}/blocks{B}/{script}_seed{seed}/`
(`--out` by default `benchmarks/out`). The working folder does not depend on `--n-epochs`: a run found
there with a checkpoint is resumed from it (`--resume CKPT --n-epochs N`), an interrupted one as well as
a finished one given a larger `--n-epochs`. While a file `PAUSE` exists in `--out`, the next run waits
(so that a timing elsewhere can have both cores without slowing a run half-way). Checkpoints and
buffers never go to `benchmarks/results/`.

python benchmarks/fetchpush_runs.py --scripts ddpg_her wgcsl --seeds 1 2 3
python benchmarks/fetchpush_runs.py --scripts gcqs --seeds 1 "--extra-args=--beta 0" --tag beta0 \
    --results benchmarks/results/fetchpush_ablations   # an ablation, kept apart from the main figures
python benchmarks/fetchpush_runs.py --env-id FetchPickAndPlace-v4 --scripts ddpg_her --seeds 1 2
    # 20 epochs into benchmarks/results/fetchpickandplace/blocks1/ddpg_her_seed{1,2}/
python benchmarks/fetchpush_runs.py --env-id FetchReach-v4 --scripts ddpg_her gcqs --seeds 1 2 3   # 5 epochs
python benchmarks/fetchpush_runs.py --env-id HandReach-v3 --scripts ddpg_her gcqs --seeds 1 2       # 20 epochs
python benchmarks/fetchpush_runs.py --env-id HandReach-v3 --scripts ddpg_her gcqs --seeds 1 2 --n-epochs 50 \
    --results benchmarks/results/handreach_epochs50   # the same runs continued from their epoch-20
    # checkpoints (same --out) to 50 epochs; the 20-epoch results in benchmarks/results/handreach/ stay
Give every call for one task the same `--out` (e.g. `--out ../fetchpush_out`), so that it finds its checkpoints.
The zero-action level of a task's test goals: benchmarks/zero_action.py.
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
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional

import tyro

ROOT = Path(__file__).resolve().parents[1]
# the paper's tasks and the epochs a run of each has by default
TASKS = {"FetchReach-v4": 5, "FetchPush-v4": 20, "FetchPickAndPlace-v4": 20, "FetchSlide-v4": 20,
         "HandReach-v3": 20, "HandManipulateBlockRotateZ-v1": 20}
# the fixed counts of every run: per episode, so the same on every task
COUNTS = ["--num-envs", "20", "--n-cycles", "50", "--n-batches", "40"]
# flags a script's runs take on a task by this protocol (the manifest's `task_flags`): on the Hand tasks every
# achieved goal differs, so Eq. (14) would run the target actor on B x (T+1) rows; 20 % of the subgoals
# (the paper's D.1 finds GCQS robust to 20-100 %) mean 5x fewer rows and 2.3-3.2x faster updates (docs/speed.md)
TASK_FLAGS = {("gcqs", "HandReach-v3"): ["--subgoal-fraction", "0.2"],
              ("gcqs", "HandManipulateBlockRotateZ-v1"): ["--subgoal-fraction", "0.2"]}


@dataclass
class Args:
    env_id: str = "FetchPush-v4"
    """the task: FetchReach-v4, FetchPush-v4, FetchPickAndPlace-v4, FetchSlide-v4, HandReach-v3 or
    HandManipulateBlockRotateZ-v1"""
    scripts: tuple[str, ...] = ("gcqs", "ddpg_her", "wgcsl")
    """the algorithm scripts to run, in this order"""
    seeds: tuple[int, ...] = (1, 2, 3)
    """seeds of each script"""
    n_epochs: Optional[int] = None
    """epochs per run (1000 episodes each); default: the task's (FetchReach-v4 5, the others 20). A run
    found in `--out` with fewer is continued from its checkpoint"""
    n_update_blocks: int = 1
    """blocks of 40 updates per cycle (1: the baselines' code; 13: the GCQS code on a GPU)"""
    threads: int = 1
    """torch threads of each run (OMP_NUM_THREADS)"""
    cuda: bool = False
    """pass `--cuda` to every run (a GPU machine); the results folder is then marked with the device"""
    out: Optional[str] = None
    """working folder of the runs (checkpoints live here, outside git); default: benchmarks/out/fetchpush
    for FetchPush-v4, benchmarks/out for the other tasks (whose runs go to `{out}/{task}/`)"""
    results: Optional[str] = None
    """where each finished run's progress.csv, TensorBoard events and manifest are kept; default:
    benchmarks/results/{task} (a run continued to more epochs: give benchmarks/results/{task}_epochs{N})"""
    extra_args: str = ""
    """further flags passed to every run, written `"--extra-args=--beta 0"` (an ablation); give `--tag` with it"""
    tag: str = ""
    """suffix of each run's folder name, `{script}-{tag}_seed{seed}`, for runs with `--extra-args`"""
    snapshot: bool = False
    """run nothing: copy the runs in progress under `--out` to `--results` as they stand, marked
    `"complete": false` (a later call without the flag resumes them from `--out` if it is still there)"""


def task_name(env_id):
    """The folder name of a task: its id in lower case without the version (FetchPush-v4: fetchpush)."""
    return re.sub(r"-v\d+$", "", env_id).lower()


def env_id_error(env_id):
    """None for a task this driver runs, else a one-line message naming the valid ids."""
    if env_id in TASKS:
        return None
    same = [task for task in TASKS if task_name(task) == task_name(env_id).lower()]
    if same:
        return f"--env-id {env_id}: use {same[0]} (the version registered by gymnasium-robotics 1.4)"
    return f"--env-id {env_id!r} is not one of this benchmark's tasks: {', '.join(TASKS)}"


def settle(args):
    """Check the flags and fill in the task's defaults (`--n-epochs`, `--out`, `--results`); a bad flag
    exits with a one-line message before anything is started or written."""
    message = env_id_error(args.env_id)
    if message:
        raise SystemExit(message)
    unknown = [s for s in args.scripts if not (ROOT / f"{s}.py").exists()]
    if unknown:
        raise SystemExit(f"--scripts: no {', '.join(unknown)}.py in {ROOT}; choose from gcqs, ddpg_her, wgcsl")
    n_epochs = TASKS[args.env_id] if args.n_epochs is None else args.n_epochs
    if n_epochs < 1 or args.n_update_blocks < 1 or args.threads < 1:
        raise SystemExit("--n-epochs, --n-update-blocks and --threads must be >= 1")
    if bool(args.extra_args) != bool(args.tag):
        raise SystemExit("--extra-args and --tag go together: runs with other flags need their own folder name")
    if args.tag and not re.fullmatch(r"[A-Za-z0-9.]+(-[A-Za-z0-9.]+)*", args.tag):
        raise SystemExit(f"--tag {args.tag!r}: use letters, digits, dots and single hyphens (it names folders)")
    task = task_name(args.env_id)
    fetchpush = args.env_id == "FetchPush-v4"
    out = args.out if args.out is not None else ("benchmarks/out/fetchpush" if fetchpush else "benchmarks/out")
    results = args.results if args.results is not None else f"benchmarks/results/{task}"
    return replace(args, n_epochs=n_epochs, out=out, results=results)


def shorter_results(args, device_tag=""):
    """The runs whose folder in `--results` holds a complete result of fewer epochs than `--n-epochs`:
    continuing them there would replace it (their continuation goes to a folder of its own)."""
    found = []
    for script in args.scripts:
        for seed in args.seeds:
            dest = result_dir(args, script, seed, device_tag)
            if not (dest / "manifest.json").exists():
                continue
            manifest = json.loads((dest / "manifest.json").read_text())
            n = manifest.get("n_epochs", 0)
            if manifest.get("complete", n_rows(dest / "progress.csv") >= n) and n < args.n_epochs:
                found.append((dest, n))
    return found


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
    events = sorted(run_dir.glob("events.out.tfevents.*"), key=lambda p: p.stat().st_mtime)
    for old in dest.glob("events*.tfevents"):
        old.unlink()
    for i, path in enumerate(events):  # one file per (re)start of the run
        shutil.copy(path, dest / (f"events{i}.tfevents" if i else "events.tfevents"))
    with open(run_dir / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    return float(rows[-1]["wall_s"]) if rows else 0.0


def gcqs_reading(script, cwd, run_dir=None):
    """The GCQS settings a result must name: the `--subgoals` reading (from the run's checkpoint)
    and the prior dtype that `--prior-dtype auto` resolved to on this machine (from the run's own
    banner, one per start; several if a resumed run moved machines). None for the baselines."""
    if script not in ("gcqs", "antmaze_gcqs"):
        return {"subgoals": None, "prior_dtype": None, "prior_eps": None, "prior_min_log_std": None}
    import torch

    if run_dir is None:
        (run_dir,) = (cwd / "runs").iterdir()
    saved = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=True, mmap=True)
    text = (cwd / "stdout.txt").read_text() if (cwd / "stdout.txt").exists() else ""
    dtypes = sorted(set(re.findall(r", prior (\w+), output ", text)))
    return {"subgoals": saved["args"].get("subgoals", "all"), "prior_dtype": "+".join(dtypes) or "not recorded",
            # the KL floors of Eq. (15) (runs from before these flags: 0 and None, the exact density)
            "prior_eps": saved["args"].get("prior_eps", 0.0),
            "prior_min_log_std": saved["args"].get("prior_min_log_std")}


def run_name(args, script, seed):
    return f"{script}-{args.tag}_seed{seed}" if args.tag else f"{script}_seed{seed}"


def work_dir(args, script, seed, device_tag=""):
    """A run's working folder: `{out}/blocks{B}/{name}` on FetchPush-v4, `{out}/{task}/blocks{B}/{name}` on the
    other tasks; the same for every `--n-epochs`, so that a longer call resumes the shorter run."""
    base = Path(args.out).resolve()
    if args.env_id != "FetchPush-v4":
        base = base / task_name(args.env_id)
    return base / f"blocks{args.n_update_blocks}{device_tag}" / run_name(args, script, seed)


def result_dir(args, script, seed, device_tag=""):
    return Path(args.results).resolve() / f"blocks{args.n_update_blocks}{device_tag}" / run_name(args, script, seed)


def command(args, script, seed):
    """The command of a run from scratch (a manifest records it, as `recorded` writes it)."""
    return [sys.executable, str(ROOT / f"{script}.py"), "--env-id", args.env_id, "--seed", str(seed),
            "--n-epochs", str(args.n_epochs), *COUNTS, "--n-update-blocks", str(args.n_update_blocks),
            "--batch-size", "1024", "--n-test-rollouts", "100"] + task_flags(args, script) + \
        shlex.split(args.extra_args) + \
        (["--cuda"] if args.cuda else [])


def task_flags(args, script):
    """The flags `script` takes on `--env-id` by this protocol (TASK_FLAGS; none on most tasks)."""
    return list(TASK_FLAGS.get((script, args.env_id), []))


def resume_command(args, script, checkpoint):
    """The command that continues a run from its checkpoint to `--n-epochs` (its settings come from the checkpoint)."""
    return [sys.executable, str(ROOT / f"{script}.py"), "--resume", str(checkpoint),
            "--n-epochs", str(args.n_epochs)] + (["--cuda"] if args.cuda else [])


def recorded(cmd, args, script):
    return " ".join(["OMP_NUM_THREADS=%d" % args.threads, "python", f"{script}.py"] + cmd[2:])


def episode_steps(env_id):
    """T, the task's episode length as registered (gym.make(env_id).spec.max_episode_steps)."""
    import gymnasium as gym
    from farama_notifications import notifications

    # as the scripts do: no notice at import about the Adroit hand envs' rewards (no task here uses them)
    adroit = "AdroitHandRelocateDense-v1, AdroitHandHammerDense-v1, AdroitHandDoorDense-v1 environment's reward"
    notifications["gymnasium_robotics"] = {v: text for v, text in notifications.get("gymnasium_robotics", {}).items()
                                           if not text.startswith(adroit)}
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.spec(env_id).max_episode_steps


if __name__ == "__main__":
    args = tyro.cli(Args)
    args = settle(args)
    T = episode_steps(args.env_id)
    device_tag = ""
    if args.cuda:
        import torch

        if not torch.cuda.is_available():
            raise SystemExit("--cuda: torch sees no GPU here; run without --cuda")
        device_tag = "_" + torch.cuda.get_device_name(0).replace(" ", "-")
    shorter = shorter_results(args, device_tag)
    if shorter:
        raise SystemExit(f"{shorter[0][0]} holds a complete {shorter[0][1]}-epoch result ({len(shorter)} such run(s)); "
                         f"keep it: give the {args.n_epochs}-epoch continuation its own folder, e.g. "
                         f"--results {args.results}_epochs{args.n_epochs}")
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads)}
    if args.snapshot:
        for script in args.scripts:
            for seed in args.seeds:
                cwd = work_dir(args, script, seed, device_tag)
                dest = result_dir(args, script, seed, device_tag)
                if not (cwd / "runs").is_dir() or n_rows(dest / "progress.csv") >= args.n_epochs:
                    continue
                wall_s = keep(cwd, dest)
                done = n_rows(dest / "progress.csv")
                started = json.loads((cwd / "started.json").read_text()) if (cwd / "started.json").exists() else \
                    {"commit": commit, "commit_note": "HEAD at the snapshot (the run predates started.json)"}
                (dest / "manifest.json").write_text(json.dumps({
                    "script": script, "seed": seed, "extra_args": args.extra_args, "env_id": args.env_id, "T": T,
                    "task_flags": " ".join(task_flags(args, script)), "n_epochs": args.n_epochs,
                    "n_update_blocks": args.n_update_blocks, "batch_size": 1024, "episodes_per_epoch": 1000,
                    "epochs_done": done, "complete": False, **started, **gcqs_reading(script, cwd),
                    "torch_threads": args.threads,
                    "device": device_tag.lstrip("_") or "cpu", "machine": machine(), "wall_s": wall_s,
                    "snapshot": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}, indent=2) + "\n")
                print(f"{script} seed {seed}: {done} of {args.n_epochs} epochs kept in {dest} (in progress)")
        raise SystemExit(0)
    for script in args.scripts:
        for seed in args.seeds:
            dest = result_dir(args, script, seed, device_tag)
            if n_rows(dest / "progress.csv") >= args.n_epochs:
                print(f"{script} seed {seed}: already in {dest}, skipped", flush=True)
                continue
            cwd = work_dir(args, script, seed, device_tag)
            cwd.mkdir(parents=True, exist_ok=True)
            cmd = command(args, script, seed)
            checkpoints = sorted((cwd / "runs").glob("*/checkpoint.pt")) if (cwd / "runs").exists() else []
            if checkpoints:  # continue an interrupted run, or a finished one to a larger --n-epochs
                run_cmd = resume_command(args, script, checkpoints[-1])
            else:
                shutil.rmtree(cwd / "runs", ignore_errors=True)
                run_cmd = cmd
            pause = Path(args.out).resolve() / "PAUSE"
            while pause.exists():  # a file that holds the next run back (e.g. while a timing needs both cores)
                time.sleep(10)
            # the code this run starts with (the tree may have moved on since this driver started)
            commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
            dirty = subprocess.run(["git", "diff", "--quiet", "HEAD", "--", f"{script}.py"], cwd=ROOT).returncode != 0
            (cwd / "started.json").write_text(json.dumps({
                "command": recorded(cmd, args, script),
                "commit": commit, "uncommitted_changes": dirty}) + "\n")
            started = time.time()
            print(f"{script} seed {seed}: {' '.join(run_cmd)}", flush=True)
            with open(cwd / "stdout.txt", "a") as log:
                code = subprocess.run(run_cmd, cwd=cwd, stdout=log, stderr=subprocess.STDOUT, env=env).returncode
            if code != 0:
                raise SystemExit(f"{script} seed {seed} failed (exit {code}); see {cwd / 'stdout.txt'}")
            wall_s = keep(cwd, dest)
            manifest = {
                "script": script, "seed": seed, "extra_args": args.extra_args, "env_id": args.env_id, "T": T,
                "task_flags": " ".join(task_flags(args, script)), "n_epochs": args.n_epochs,
                "n_update_blocks": args.n_update_blocks, "batch_size": 1024, "episodes_per_epoch": 1000,
                "command": recorded(cmd, args, script),
                "resumed": bool(checkpoints), "commit": commit, "uncommitted_changes": dirty,
                **gcqs_reading(script, cwd),
                "torch_threads": args.threads, "device": device_tag.lstrip("_") or "cpu", "machine": machine(),
                "wall_s": wall_s, "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "session_wall_s": round(time.time() - started, 1), "complete": True,
            }
            (dest / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
            print(f"{script} seed {seed}: done in {wall_s:.0f} s, kept in {dest}", flush=True)
