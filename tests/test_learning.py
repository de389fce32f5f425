"""Learning thresholds: each script reaches >= 0.9 test success on FetchReach-v4 in a small budget
(a few minutes here; a random policy scores about 0.1, and a broken update stays near it)."""
import os
from concurrent.futures import ThreadPoolExecutor

import pytest

import torch

from conftest import FORCED_PRIOR_DTYPE, RL_SCRIPTS, load, only_run_dir, read_progress, run_script

BUDGET = ["--env-id", "FetchReach-v4", "--n-epochs", "8", "--n-cycles", "5", "--num-envs", "2",
          "--batch-size", "256", "--n-test-rollouts", "20", "--seed", "3"]


def default_prior_is_float32():
    """What `--prior-dtype auto` gives the default case here (float32 on a CPU without bf16)."""
    if FORCED_PRIOR_DTYPE:
        return FORCED_PRIOR_DTYPE == "float32"
    return load("gcqs").resolve_prior_dtype("auto", torch.device("cpu")) == torch.float32


# Each script's defaults. `--bc-action sample` (the public code's BC term) is not run here: at about
# 4x a baseline's time it was the suite's costliest case; what it changes, the gradient on sigma,
# is checked in test_gcqs_update.py.
CASES = [(script, []) for script in RL_SCRIPTS]
if "gcqs" in RL_SCRIPTS:
    if not default_prior_is_float32():  # the prior in float32 too; where auto is float32 the default case is that run
        CASES.append(("gcqs", ["--prior-dtype", "float32"]))


# The budget is the epochs; the wall-clock limit only catches a hang. It is over 5x the slowest case
# measured with a float32 prior (docs/speed.md, "Test suite": gcqs, 544 s beside two training runs
# on a slow 2-core EPYC), so such a machine still finishes.
HANG_S = 3000


@pytest.fixture(scope="module")
def learning_runs(request, tmp_path_factory):
    """The selected cases' runs, started together, one per core with one torch thread each, the
    longest first: they are independent processes, so on 2 cores the wall time is about the gcqs
    run's instead of the sum of all three."""
    selected = [tuple(item.callspec.params[k] for k in ("script", "extra")) for item in request.session.items
                if getattr(item, "originalname", None) == "test_fetch_reach_learns"]
    selected.sort(key=lambda case: case[0] != "gcqs")  # the gcqs cases take about 3x a baseline's time

    def run(script, extra):
        cwd = tmp_path_factory.mktemp(script)
        return run_script(script, BUDGET + extra, cwd, timeout=HANG_S, env={"OMP_NUM_THREADS": "1"}), cwd

    pool = ThreadPoolExecutor(max_workers=max(1, min(len(selected), os.cpu_count() or 1)))
    yield {(script, tuple(extra)): pool.submit(run, script, extra) for script, extra in selected}
    pool.shutdown(wait=True)


@pytest.mark.parametrize("script, extra", CASES)
def test_fetch_reach_learns(script, extra, learning_runs):
    proc, cwd = learning_runs[(script, tuple(extra))].result()
    assert proc.returncode == 0, proc.stderr[-3000:]
    success = [float(r["success_rate"]) for r in read_progress(only_run_dir(cwd))]
    assert len(success) == 8
    assert max(success) >= 0.9, success
