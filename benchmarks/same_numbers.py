"""Check that a change to the scripts changed no number: the same short fixed-seed runs at a
reference commit and in the working tree must give the same non-timing progress.csv columns and
bit-identical checkpoints (network weights, optimiser moments, normalisers, buffer, RNG states).

python benchmarks/same_numbers.py --ref 5ab359a                   # all four RL scripts
python benchmarks/same_numbers.py --ref HEAD --scripts gcqs --extra-args="--subgoals all"

The reference commit is checked out with `git worktree` under `--out`; each run has one torch
thread. Runs (per script; FetchReach for the Fetch scripts, the U maze with T = 60 for AntMaze):
    --seed 5 --n-epochs 2 --n-cycles 3 --num-envs 2 --n-batches 5 --batch-size 64
Exit status 0 when every script matches, 1 otherwise (each difference is printed).
"""
import csv
import os
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
TIMING = {"wall_s", "rollout_s", "update_s", "eval_s", "distance_eval_s"}
COMMON = ["--seed", "5", "--n-epochs", "2", "--n-cycles", "3", "--num-envs", "2", "--n-batches", "5",
          "--batch-size", "64"]
ENV_ARGS = {
    "gcqs": ["--env-id", "FetchReach-v4"],
    "ddpg_her": ["--env-id", "FetchReach-v4"],
    "wgcsl": ["--env-id", "FetchReach-v4"],
    "antmaze_gcqs": ["--maze", "U", "--max-episode-steps", "60", "--n-test-rollouts", "4"],
}
SKIP_KEYS = {"wall_s", "run_name", "args", "progress"}  # a clock, a name with a clock, paths; progress: the csv


@dataclass
class Args:
    ref: str = "HEAD"
    """the commit to compare the working tree with"""
    scripts: tuple[str, ...] = ("gcqs", "ddpg_her", "wgcsl", "antmaze_gcqs")
    """the scripts to run at both"""
    extra_args: str = ""
    """further flags for the working tree's runs only, written `"--extra-args=--subgoals all"`
    (a new flag whose value must reproduce the reference)"""
    both_args: str = ""
    """further flags for the runs at both commits, e.g. `"--both-args=--env-id FetchPush-v4"`"""
    out: str = "benchmarks/out/same_numbers"
    """working folder (not in git)"""


def run(tree, script, extra, cwd):
    if cwd.exists():
        shutil.rmtree(cwd)
    cwd.mkdir(parents=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    cmd = [sys.executable, str(tree / f"{script}.py"), *ENV_ARGS[script], *COMMON, *extra]
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
    (run_dir,) = (cwd / "runs").iterdir()
    with open(run_dir / "progress.csv") as f:
        rows = [{k: v for k, v in row.items() if k not in TIMING} for row in csv.DictReader(f)]
    return rows, torch.load(run_dir / "checkpoint.pt", weights_only=True)


def differences(a, b, where=""):
    """Paths at which two checkpoints differ (tensors bitwise, everything else by ==)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = [f"{where}/{k}: only in one" for k in set(a) ^ set(b) if k not in SKIP_KEYS]
        for k in a.keys() & b.keys():
            if k not in SKIP_KEYS:
                out += differences(a[k], b[k], f"{where}/{k}")
        return out
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return [f"{where}: length {len(a)} != {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in differences(x, y, f"{where}[{i}]")]
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
        same = a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
        return [] if same else [f"{where}: tensors differ"]
    return [] if a == b else [f"{where}: {a!r} != {b!r}"]


if __name__ == "__main__":
    args = tyro.cli(Args)
    unknown = [s for s in args.scripts if s not in ENV_ARGS]
    if unknown:
        raise SystemExit(f"--scripts: unknown {unknown}; choose from {', '.join(ENV_ARGS)}")
    out = (ROOT / args.out).resolve()
    commit = subprocess.run(["git", "rev-parse", args.ref], cwd=ROOT, capture_output=True, text=True)
    if commit.returncode != 0:
        raise SystemExit(f"--ref {args.ref!r} is not a commit of this repository")
    commit = commit.stdout.strip()
    ref_tree = out / f"tree_{commit[:10]}"
    if not ref_tree.exists():
        subprocess.run(["git", "worktree", "add", "--detach", str(ref_tree), commit], cwd=ROOT, check=True,
                       capture_output=True)
    failed = False
    for script in args.scripts:
        both = shlex.split(args.both_args)
        ref_rows, ref_ckpt = run(ref_tree, script, both, out / f"{script}_ref")
        new_rows, new_ckpt = run(ROOT, script, both + shlex.split(args.extra_args), out / f"{script}_new")
        common = [k for k in ref_rows[0] if k in new_rows[0]]
        added = [k for k in new_rows[0] if k not in ref_rows[0]]
        diffs = [f"progress.csv row {i + 1}: {k} {r[k]} != {n[k]}"
                 for i, (r, n) in enumerate(zip(ref_rows, new_rows)) for k in common if r[k] != n[k]]
        diffs += [f"progress.csv: column {k} only at {commit[:10]}" for k in ref_rows[0] if k not in new_rows[0]]
        diffs += differences(ref_ckpt, new_ckpt, "checkpoint")
        failed |= bool(diffs)
        note = f" (new columns: {', '.join(added)})" if added else ""
        print(f"{script}: {'SAME' if not diffs else 'DIFFERENT'} as {commit[:10]}, {len(ref_rows)} epochs, "
              f"{len(common)} progress columns{note}")
        for d in diffs[:20]:
            print(f"  {d}")
    subprocess.run(["git", "worktree", "remove", "--force", str(ref_tree)], cwd=ROOT, capture_output=True)
    sys.exit(1 if failed else 0)
