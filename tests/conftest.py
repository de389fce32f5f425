"""Shared helpers: load each algorithm script as a module, run it as a subprocess."""
import importlib.util
import os
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Every algorithm script; the shared-piece tests run over each so that the twins stay equivalent.
RL_SCRIPTS = [name for name in ("gcqs", "ddpg_her", "wgcsl") if (ROOT / f"{name}.py").exists()]
# Scripts on other envs that carry the same relabeller, normaliser, buffer and soft update: the
# shared-piece tests that need no env run over them too.
TWIN_SCRIPTS = RL_SCRIPTS + [name for name in ("antmaze_gcqs",) if (ROOT / f"{name}.py").exists()]
# Small settings under which a whole run takes seconds.
TINY = ["--env-id", "FetchReach-v4", "--n-cycles", "2", "--num-envs", "2", "--n-batches", "4",
        "--batch-size", "32", "--n-test-rollouts", "4"]


@lru_cache(maxsize=None)
def load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_script(name, args, cwd, timeout=600):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run([sys.executable, str(ROOT / f"{name}.py"), *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout, env=env)


def read_progress(run_dir):
    import csv

    with open(Path(run_dir) / "progress.csv") as f:
        return list(csv.DictReader(f))


def only_run_dir(cwd):
    runs = sorted((Path(cwd) / "runs").iterdir())
    assert len(runs) == 1, runs
    return runs[0]


def run_torchrun(path, args, cwd, nproc=2, timeout=300, env=None):
    """`torchrun --standalone --nproc-per-node nproc path args` (an algorithm script or a test helper)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1", **(env or {})}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}",
               str(path), *map(str, args)]
    return subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)
