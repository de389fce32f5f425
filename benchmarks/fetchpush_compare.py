"""GCQS vs DDPG+HER vs WGCSL on FetchPush-v4 (a benchmark, not a test). Docs: README.md, "Results".

Runs each script for each seed with the same protocol (1000 episodes per epoch: 20 envs x 50
cycles, 40 updates per block, 100 test episodes), `--parallel` runs at a time with one torch
thread each, then prints and writes:
- mean and std over seeds of the test success rate after each epoch, per script;
- the episodes each script needed before its seed-mean success first reached `--threshold`;
- the measured cost per env step and per update, the seconds per epoch split into rollout /
  update / eval, and the wall time the paper's budget (20 epochs, 13 blocks of 40 updates per
  cycle) would need here, computed from those costs;
- a reference row, "zero action": the success rate of sending zero actions (the arm holds still,
  the block stays where it starts) on the very test goals each epoch's evaluation used. A script
  whose row matches it has not yet learned to move the block to the goal.

python benchmarks/fetchpush_compare.py --n-epochs 3 --n-update-blocks 4 --out benchmarks/out/fetchpush_compare
"""
import csv
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Args:
    scripts: tuple[str, ...] = ("gcqs", "ddpg_her", "wgcsl")
    """the algorithm scripts to compare"""
    seeds: tuple[int, ...] = (1, 2, 3)
    """seeds of each script"""
    n_epochs: int = 3
    """epochs per run (1000 episodes each)"""
    n_update_blocks: int = 1
    """blocks of 40 updates per cycle for every script (the paper's GPU runs: 13)"""
    batch_size: int = 256
    """minibatch size for every script (Table 1: 256)"""
    threshold: float = 0.45
    """success rate whose first crossing is reported (the paper's D.5 uses 0.45)"""
    parallel: int = 2
    """runs at a time (one torch thread each)"""
    out: str = "benchmarks/out/fetchpush_compare"
    """folder for the runs, `summary.json` and `summary.md`"""
    summarize_only: bool = False
    """run nothing; rebuild `summary.json` and `summary.md` from the finished runs already in `--out`"""


def read_rows(run_root):
    (run_dir,) = (Path(run_root) / "runs").iterdir()
    with open(run_dir / "progress.csv") as f:
        return list(csv.DictReader(f))


def zero_action_success(seed, n_epochs, n_test_rollouts=100):
    """Test success per epoch of zero actions, on the test envs each script builds for `seed`
    (gcqs.make_vec_env stream 1, 20 envs, evaluated after every epoch with nothing else drawn)."""
    spec = importlib.util.spec_from_file_location("gcqs", ROOT / "gcqs.py")
    gcqs = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gcqs)
    envs = gcqs.make_vec_env("FetchPush-v4", 20, seed, 1)
    zero = np.zeros(envs.action_space.shape, np.float32)
    per_epoch = []
    for _ in range(n_epochs):
        successes = []
        while len(successes) < n_test_rollouts:
            envs.reset()
            for _ in range(50):
                _, _, _, _, info = envs.step(zero)
            successes.extend(np.asarray(info["is_success"], dtype=np.float64))
        per_epoch.append(float(np.mean(successes[:n_test_rollouts])))
    envs.close()
    return per_epoch


if __name__ == "__main__":
    args = tyro.cli(Args)
    out = Path(args.out).resolve()
    jobs = [(script, seed) for script in args.scripts for seed in args.seeds]  # the slowest script first
    running, done, start = [], [], time.time()
    if args.summarize_only:
        done = [(script, seed, out / f"{script}_seed{seed}") for script, seed in jobs]
        missing = [str(cwd) for _, _, cwd in done if not (cwd / "runs").is_dir()]
        if missing:
            raise SystemExit(f"--summarize-only: no finished run in {', '.join(missing)}; run without the flag first")
        jobs = []
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    while jobs or running:
        while jobs and len(running) < args.parallel:
            script, seed = jobs.pop(0)
            cwd = out / f"{script}_seed{seed}"
            if (cwd / "runs").exists():
                shutil.rmtree(cwd / "runs")
            cwd.mkdir(parents=True, exist_ok=True)
            cmd = [sys.executable, str(ROOT / f"{script}.py"), "--env-id", "FetchPush-v4", "--seed", str(seed),
                   "--n-epochs", str(args.n_epochs), "--num-envs", "20", "--n-cycles", "50", "--n-batches", "40",
                   "--n-update-blocks", str(args.n_update_blocks), "--batch-size", str(args.batch_size),
                   "--n-test-rollouts", "100"]
            log = open(cwd / "stdout.txt", "w")
            running.append((script, seed, cwd, subprocess.Popen(cmd, cwd=cwd, stdout=log, stderr=subprocess.STDOUT,
                                                                env=env), log))
            print(f"[{time.time() - start:6.0f}s] started {script} seed {seed}", flush=True)
        time.sleep(5)
        for job in list(running):
            script, seed, cwd, proc, log = job
            if proc.poll() is not None:
                log.close()
                running.remove(job)
                if proc.returncode != 0:
                    raise SystemExit(f"{script} seed {seed} failed (exit {proc.returncode}); see {cwd / 'stdout.txt'}")
                done.append((script, seed, cwd))
                print(f"[{time.time() - start:6.0f}s] finished {script} seed {seed}", flush=True)

    rows = {(script, seed): read_rows(cwd) for script, seed, cwd in done}
    n_epochs = {len(r) for r in rows.values()}
    if len(n_epochs) != 1:
        raise SystemExit(f"the runs in {out} have different numbers of epochs {sorted(n_epochs)}; rerun them alike")
    (n_epochs,) = n_epochs
    wall_s = time.time() - start
    if args.summarize_only:  # keep the wall time of the run that made them
        wall_s = json.loads((out / "summary.json").read_text())["wall_s"] if (out / "summary.json").exists() else None
    blocks = {int(r[0]["updates"]) // (50 * 40) for r in rows.values()}  # the settings the runs had
    summary, lines = {"settings": {**vars(args), "n_epochs": n_epochs, "n_update_blocks": sorted(blocks)},
                      "wall_s": wall_s}, []
    header = "| script | " + " | ".join(f"epoch {e + 1}" for e in range(n_epochs)) + \
             f" | episodes to {args.threshold} | s/epoch (rollout / update / eval) | paper budget here |"
    lines += [header, "|" + "---|" * (n_epochs + 4)]
    for script in args.scripts:
        seeds = sorted(seed for s, seed in rows if s == script)
        runs = [rows[script, seed] for seed in seeds]
        success = np.array([[float(r["success_rate"]) for r in run] for run in runs])  # (seeds, epochs)
        mean, std = success.mean(0), success.std(0)
        crossed = np.nonzero(mean >= args.threshold)[0]
        episodes_to = None if len(crossed) == 0 else int(runs[0][crossed[0]]["episodes"])
        cost = {key: float(np.mean([float(r[key]) for run in runs for r in run]))
                for key in ("rollout_s", "update_s", "eval_s")}
        # costs from the runs' own counts (progress.csv holds cumulative env steps and updates)
        per_step = float(np.mean([sum(float(r["rollout_s"]) for r in run) / int(run[-1]["env_steps"]) for run in runs]))
        per_update = float(np.mean([sum(float(r["update_s"]) for r in run) / int(run[-1]["updates"]) for run in runs]))
        paper_epoch = 20 * 50 * 50 * per_step + 50 * 40 * 13 * per_update + cost["eval_s"]
        summary[script] = {"seeds": seeds, "success": success.tolist(), "success_mean": mean.tolist(),
                           "success_std": std.tolist(), "episodes_to_threshold": episodes_to, "epoch_cost_s": cost,
                           "s_per_env_step": per_step, "s_per_update": per_update,
                           "paper_budget_s_per_seed": 20 * paper_epoch}
        cells = " | ".join(f"{m:.3f} ± {s:.3f}" for m, s in zip(mean, std))
        reached = f"{episodes_to}" if episodes_to else f"not within {runs[0][-1]['episodes']}"
        lines.append(f"| {script} | {cells} | {reached} | {cost['rollout_s']:.0f} / {cost['update_s']:.0f} / "
                     f"{cost['eval_s']:.0f} | {20 * paper_epoch / 3600:.1f} h per seed |")
    zero = np.array([zero_action_success(seed, n_epochs) for seed in args.seeds])  # (seeds, epochs)
    summary["zero_action"] = {"seeds": list(args.seeds), "success": zero.tolist(),
                              "success_mean": zero.mean(0).tolist(), "success_std": zero.std(0).tolist()}
    cells = " | ".join(f"{m:.3f} ± {s:.3f}" for m, s in zip(zero.mean(0), zero.std(0)))
    lines.append(f"| zero action (reference) | {cells} | | | |")
    table = "\n".join(lines)
    print(table)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.md").write_text(table + "\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
