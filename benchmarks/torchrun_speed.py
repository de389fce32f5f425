"""gcqs.py under torchrun with 1 and 2 workers on FetchPush-v4, and what a 16-worker run needs (a
benchmark, not a test). Docs: README.md, "Many workers with torchrun".

For each worker count W it runs `torchrun --standalone --nproc-per-node W gcqs.py` with Table 1's
per-worker settings (2 rollouts per cycle, batch 256) and reads rank 0's progress.csv:
- episodes per second over all workers (rollout + update time, test episodes left out);
- seconds per update (each update sums the gradients of W workers' batches);
- the test success after each epoch, against the episodes collected so far;
- each worker's peak memory (max RSS) and its buffer's bytes per stored episode.
From the per-worker figures it projects a 16-worker run: memory per worker at the end of the
run (peak now + the rest of its buffer) and throughput if each worker has its own core (W x the
per-worker episode rate at the largest W measured; the gradient all-reduce grows with W, so this
is an upper bound). On a machine with fewer free cores than workers, the figures measure sharing.

python benchmarks/torchrun_speed.py --out benchmarks/results/torchrun_speed.json
"""
import csv
import json
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Tuple

import tyro

ROOT = Path(__file__).resolve().parents[1]
# Runs the script as __main__ and records this worker's peak memory and buffer size afterwards.
WRAPPER = """
import json, os, resource, runpy, sys
script, out = sys.argv[1], sys.argv[2]
sys.argv = [script, *sys.argv[3:]]
final = runpy.run_path(script, run_name="__main__")
buffer = final["buffer"]
rank = int(os.environ.get("RANK", 0))
json.dump({"rank": rank, "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
           "buffer_episodes": buffer.size, "bytes_per_episode": sum(v[0].nbytes for v in buffer.data.values())},
          open(os.path.join(out, f"rank{rank}.json"), "w"))
"""


@dataclass
class Args:
    workers: Tuple[int, ...] = (1, 2)
    """worker counts to measure, one torchrun launch each"""
    env_id: str = "FetchPush-v4"
    """the environment"""
    n_epochs: int = 2
    """epochs per launch"""
    n_cycles: int = 50
    """cycles per epoch (the paper's 50)"""
    num_envs: int = 2
    """episodes per cycle and worker (Table 1: 2)"""
    batch_size: int = 256
    """minibatch per worker and update (Table 1: 256)"""
    n_batches: int = 40
    """updates per cycle (the paper's 40)"""
    n_test_rollouts: int = 10
    """test episodes per worker and epoch (the baselines' 10 per worker)"""
    seed: int = 1
    """seed of every launch"""
    target_workers: int = 16
    """the worker count to project to (Table 1: 16)"""
    target_epochs: int = 20
    """epochs of the projected run (the paper's 20 for Fetch)"""
    out: Optional[str] = None
    """write the figures as JSON here"""


def measure(args, n_workers, work_dir):
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={n_workers}",
               str(work_dir / "wrapper.py"), str(ROOT / "gcqs.py"), str(work_dir),
               "--env-id", args.env_id, "--n-epochs", str(args.n_epochs), "--n-cycles", str(args.n_cycles),
               "--num-envs", str(args.num_envs), "--batch-size", str(args.batch_size),
               "--n-batches", str(args.n_batches), "--n-test-rollouts", str(args.n_test_rollouts),
               "--seed", str(args.seed)]
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    proc = subprocess.run(command, cwd=work_dir, capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        sys.exit(f"error: {n_workers} worker(s) failed:\n{proc.stderr[-3000:]}")
    run_dir = next((work_dir / "runs").iterdir())
    rows = list(csv.DictReader(open(run_dir / "progress.csv")))
    ranks = [json.load(open(work_dir / f"rank{r}.json")) for r in range(n_workers)]
    train_s = sum(float(r["rollout_s"]) + float(r["update_s"]) for r in rows)
    updates = int(rows[-1]["updates"])
    return {
        "workers": n_workers,
        "episodes": int(rows[-1]["episodes"]),
        "episodes_per_s": int(rows[-1]["episodes"]) / train_s,
        "episodes_per_s_per_worker": int(rows[-1]["episodes"]) / train_s / n_workers,
        "s_per_update": sum(float(r["update_s"]) for r in rows) / updates,
        "rollout_s": sum(float(r["rollout_s"]) for r in rows),
        "update_s": sum(float(r["update_s"]) for r in rows),
        "success_by_episodes": [(int(r["episodes"]), float(r["success_rate"])) for r in rows],
        "max_rss_mb_per_worker": max(r["max_rss_mb"] for r in ranks),
        "bytes_per_episode": ranks[0]["bytes_per_episode"],
        "buffer_episodes_per_worker": ranks[0]["buffer_episodes"],
    }


def project(args, largest):
    """A `target_workers` run from the per-worker figures of the largest run measured."""
    episodes_per_worker = args.target_epochs * args.n_cycles * args.num_envs
    more_buffer_mb = (episodes_per_worker - largest["buffer_episodes_per_worker"]) * largest["bytes_per_episode"] / 2**20
    rate = largest["episodes_per_s_per_worker"] * args.target_workers
    total_episodes = episodes_per_worker * args.target_workers
    return {
        "workers": args.target_workers,
        "episodes_per_epoch": args.n_cycles * args.num_envs * args.target_workers,
        "memory_mb_per_worker": largest["max_rss_mb_per_worker"] + more_buffer_mb,
        "buffer_mb_per_worker_at_end": episodes_per_worker * largest["bytes_per_episode"] / 2**20,
        "rank0_checkpoint_mb": args.target_workers * episodes_per_worker * largest["bytes_per_episode"] / 2**20,
        "episodes_per_s_upper_bound": rate,
        "hours_for_run_upper_bound": total_episodes / rate / 3600,
    }


if __name__ == "__main__":
    args = tyro.cli(Args)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for n_workers in args.workers:
            work_dir = Path(tmp) / f"w{n_workers}"
            work_dir.mkdir()
            (work_dir / "wrapper.py").write_text(WRAPPER)
            results.append(measure(args, n_workers, work_dir))
            r = results[-1]
            print(f"{n_workers} worker(s): {r['episodes_per_s']:.2f} episodes/s ({r['episodes_per_s_per_worker']:.2f} "
                  f"per worker), {1000 * r['s_per_update']:.1f} ms per update, peak {r['max_rss_mb_per_worker']:.0f} MB "
                  f"per worker; success by episodes {r['success_by_episodes']}", flush=True)
    projection = project(args, max(results, key=lambda r: r["workers"]))
    print(f"{projection['workers']} workers, {args.target_epochs} epochs: about "
          f"{projection['memory_mb_per_worker']:.0f} MB per worker at the end "
          f"({projection['buffer_mb_per_worker_at_end']:.0f} MB of it buffer), a "
          f"{projection['rank0_checkpoint_mb']:.0f} MB checkpoint gathered on rank 0, at most "
          f"{projection['episodes_per_s_upper_bound']:.1f} episodes/s with a core per worker "
          f"({projection['hours_for_run_upper_bound']:.1f} h)")
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        json.dump({"settings": vars(args), "runs": results, "projection": projection}, open(args.out, "w"), indent=1)
