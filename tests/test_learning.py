"""Learning thresholds: each script reaches >= 0.9 test success on FetchReach-v4 in a small budget
(a few minutes here; a random policy scores about 0.1, and a broken update stays near it)."""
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


# Each script's defaults, except that gcqs takes a quarter of each episode's achieved goals as Eq. (14)'s
# subgoals (`--subgoal-fraction`, D.1), so its default fraction 1.0 is not learning-tested here: the
# prior's rows are most of its update, and with all of them the case took 319 s of a 1,240 s suite on a
# slow 2-core EPYC, 152 s with a quarter (max test success at seed 3: 0.95 with all, 1.0 with a quarter).
# Every line of the update still runs. `--bc-action sample` (the public code's BC term) is not run here
# either: what it changes, the gradient on sigma, is checked in test_gcqs_update.py.
GCQS = ["--subgoal-fraction", "0.25"]
CASES = [(script, GCQS if script == "gcqs" else []) for script in RL_SCRIPTS]
if "gcqs" in RL_SCRIPTS:
    if not default_prior_is_float32():  # the prior in float32 too; where auto is float32 the default case is that run
        CASES.append(("gcqs", [*GCQS, "--prior-dtype", "float32"]))


# The budget is the epochs; the wall-clock limit only catches a hang. It is over 5x the slowest case
# measured with a float32 prior (docs/speed.md, "Test suite": gcqs, 545 s beside two training runs
# on a slow 2-core EPYC), so such a machine still finishes.
HANG_S = 3000


@pytest.mark.parametrize("script, extra", CASES)
def test_fetch_reach_learns(script, extra, tmp_path):
    proc = run_script(script, BUDGET + extra, tmp_path, timeout=HANG_S)
    assert proc.returncode == 0, proc.stderr[-3000:]
    success = [float(r["success_rate"]) for r in read_progress(only_run_dir(tmp_path))]
    assert len(success) == 8
    assert max(success) >= 0.9, success
