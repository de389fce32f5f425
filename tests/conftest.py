"""Shared helpers: load each algorithm script as a module, run it as a subprocess."""
import importlib.util
import os
import subprocess
import sys
from functools import lru_cache
from pathlib import Path
from types import SimpleNamespace

ROOT = Path(__file__).resolve().parents[1]
# Every algorithm script; the shared-piece tests run over each so that the twins stay equivalent.
RL_SCRIPTS = [name for name in ("gcqs", "ddpg_her", "wgcsl") if (ROOT / f"{name}.py").exists()]
# Scripts on other envs that carry the same relabeller, normaliser, buffer and soft update: the
# shared-piece tests that need no env run over them too.
TWIN_SCRIPTS = RL_SCRIPTS + [name for name in ("antmaze_gcqs",) if (ROOT / f"{name}.py").exists()]
# Small settings under which a whole run takes seconds.
TINY = ["--env-id", "FetchReach-v4", "--n-cycles", "2", "--num-envs", "2", "--n-batches", "4",
        "--batch-size", "32", "--n-test-rollouts", "4"]


# GCQS_TEST_PRIOR_DTYPE=float32 runs the suite as on a CPU without AVX512-BF16 / AMX, where
# `--prior-dtype auto` is float32: every GCQS script run gets `--prior-dtype float32`, and in-process
# code sees no native bfloat16 (the bf16-only tests skip, as on such a machine).
FORCED_PRIOR_DTYPE = os.environ.get("GCQS_TEST_PRIOR_DTYPE")
GCQS_SCRIPTS = ("gcqs", "antmaze_gcqs")


def with_prior_dtype(name, args):
    args = list(args)
    if FORCED_PRIOR_DTYPE and name in GCQS_SCRIPTS and "--prior-dtype" not in args:
        args += ["--prior-dtype", FORCED_PRIOR_DTYPE]
    return args


@lru_cache(maxsize=None)
def load(name):  # a script at the root ("gcqs") or a benchmark ("benchmarks/antmaze_diagnose")
    spec = importlib.util.spec_from_file_location(name.rsplit("/", 1)[-1], ROOT / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_script(name, args, cwd, timeout=600):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    args = with_prior_dtype(name, args)
    return subprocess.run([sys.executable, str(ROOT / f"{name}.py"), *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout, env=env)


def run_in_process(name, args, cwd):
    """What `python name.py args` does, the script's last line `main(tyro.cli(Args))`, in this process:
    no interpreter and torch start, about 3 s of each subprocess here. Returns returncode, stdout and
    stderr like run_script; any exception but SystemExit propagates, so a traceback fails the test."""
    import contextlib
    import io
    import signal

    m, out, err, code = load(name), io.StringIO(), io.StringIO(), 0
    here, sigint = os.getcwd(), signal.getsignal(signal.SIGINT)  # main installs its Ctrl-C handler
    try:
        os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            m.main(m.tyro.cli(m.Args, args=[str(a) for a in with_prior_dtype(name, args)]))
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        os.chdir(here)
        signal.signal(signal.SIGINT, sigint)
    return SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())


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
    if Path(path).stem != "torchrun_pieces":  # a script, or torchrun_dump.py running the script args[0]
        script = Path(str(args[0])).stem if Path(path).stem == "torchrun_dump" else Path(path).stem
        args = with_prior_dtype(script, args)
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}",
               str(path), *map(str, args)]
    return subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def no_native_bf16_when_forced(monkeypatch):
    if FORCED_PRIOR_DTYPE == "float32":
        import torch

        for check in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"):
            monkeypatch.setattr(torch.cpu, check, lambda: False, raising=False)
