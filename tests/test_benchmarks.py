"""The FetchPush benchmarks: the zero-action reference scores the goals the scripts are tested on;
the run launcher checks its flags before starting anything."""
import importlib.util
from functools import lru_cache
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from conftest import RL_SCRIPTS, ROOT, load


def load_compare():
    spec = importlib.util.spec_from_file_location("fetchpush_compare", ROOT / "benchmarks" / "fetchpush_compare.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class ZeroActor(torch.nn.Module):
    """Outputs 0 (tanh(0) for the Gaussian actors): the arm holds still."""

    def __init__(self, act_dim, gaussian):
        super().__init__()
        self.act_dim, self.gaussian = act_dim, gaussian

    def forward(self, x):
        zeros = torch.zeros(x.shape[0], self.act_dim)
        return (zeros, zeros) if self.gaussian else zeros


@lru_cache(maxsize=None)  # the same for every script
def zero_action_reference(seed, n_epochs, n_test):
    return load_compare().zero_action_success(seed, n_epochs, n_test_rollouts=n_test)


@pytest.mark.parametrize("name", RL_SCRIPTS)
def test_zero_action_reference_matches_each_scripts_evaluation(name):
    """Per epoch, the reference equals the script's own evaluate_policy with a zero policy on its
    test envs (seed 5, stream 1), so a script scoring the same has not moved the block."""
    m, seed, n_epochs, n_test = load(name), 5, 2, 20
    args = SimpleNamespace(n_test_rollouts=n_test, eval_stochastic=False, env_action_noise=0.0)
    obs_norm, goal_norm = m.Normalizer(25), m.Normalizer(3)
    actor = ZeroActor(4, gaussian=name == "gcqs")

    def scripts_evaluation(stream):
        envs = m.make_vec_env("FetchPush-v4", n_test, seed, stream)
        rng = np.random.default_rng(0)
        rates = [m.evaluate_policy(envs, 50, actor, obs_norm, goal_norm, args, rng, "cpu")[0] for _ in range(n_epochs)]
        envs.close()
        return rates

    reference = zero_action_reference(seed, n_epochs, n_test)
    assert reference == scripts_evaluation(1)  # stream 1: the test envs
    # the comparison has power: the train envs' goals (stream 0) score differently, and some
    # test goals start within 5 cm of the block (about 1 in 12 over the benchmark's 900 episodes; 1 of
    # these 40)
    assert reference != scripts_evaluation(0)
    assert np.mean(reference) > 0


def run_fetchpush_runs(*flags):
    import subprocess
    import sys

    return subprocess.run([sys.executable, str(ROOT / "benchmarks" / "fetchpush_runs.py"), *flags],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("flags, message", [
    (["--tag", "beta0"], "--extra-args and --tag go together"),
    (["--extra-args=--beta 0"], "--extra-args and --tag go together"),
    (["--extra-args=--beta 0", "--tag", "beta 0"], "use letters, digits, dots and single hyphens"),
    (["--extra-args=--beta 0", "--tag", "../x"], "use letters, digits, dots and single hyphens"),
    (["--scripts", "sac"], "no sac.py"),
])
def test_fetchpush_runs_rejects_bad_flags_before_any_run(flags, message, tmp_path):
    """Ablation runs need their own folder name, and a safe one; nothing is started or written."""
    result = run_fetchpush_runs(*flags, "--out", str(tmp_path / "out"), "--results", str(tmp_path / "results"))
    assert result.returncode != 0
    assert message in result.stderr
    assert not (tmp_path / "out").exists() and not (tmp_path / "results").exists()


def load_diagnose():
    spec = importlib.util.spec_from_file_location("gcqs_diagnose", ROOT / "benchmarks" / "gcqs_diagnose.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_diagnose_approach_states_and_components_along_gripper_to_object():
    """Hand-built FetchPush states: which need an approach, and the components along gripper -> object."""
    d = load_diagnose()
    obs = np.zeros((4, 25), np.float32)
    obs[:, 3:6] = [1.3, 0.75, 0.42]                         # object position
    obs[:, 6:9] = [[0.1, 0, 0], [0, 0.2, 0], [0.01, 0, 0], [0, 0, -0.3]]  # object - gripper
    goal = np.array([[1.4, 0.75, 0.42], [1.3, 0.75, 0.42], [1.4, 0.75, 0.42], [1.3, 0.9, 0.42]], np.float32)
    sample = {"obs": obs, "desired_goal": goal, "ep": np.array([0, 1, 0, 1])}
    direction, masks = d.approach_mask(sample, np.array([True, False]), near=0.05)
    # 0: far from the object, object far from goal; 1: object at its goal; 2: gripper at the object; 3: both far
    assert masks["approach"].tolist() == [True, False, False, True]
    assert masks["approach_object_moved_in_episode"].tolist() == [True, False, False, False]
    assert masks["approach_object_static_in_episode"].tolist() == [False, False, False, True]
    np.testing.assert_allclose(direction[3], [0, 0, -1], atol=1e-6)
    actions = np.array([[0.5, 0.3, 0, 1], [1, 1, 1, 1], [1, 0, 0, 0], [0, 0, 0.25, -1]], np.float32)
    out = d.along(actions, direction, masks)
    # along: 0.5 for state 0 (toward +x), -0.25 for state 3 (the object is below, the action goes up)
    assert out["approach"]["n"] == 2 and out["approach"]["sum"] == pytest.approx(0.25)
    assert out["approach"]["positive_share"] == 0.5 and out["approach"]["median"] == pytest.approx(0.125)
    assert out["approach_object_static_in_episode"]["mean"] == pytest.approx(-0.25)


def load_antmaze_speed():
    spec = importlib.util.spec_from_file_location("antmaze_speed", ROOT / "benchmarks" / "antmaze_speed.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("updates_per_cycle", [40, 160])
def test_antmaze_speed_costs_the_runs_own_updates_per_cycle(updates_per_cycle):
    """The update cost and the GPU-form hours come from the run's updates (progress.csv), not the defaults."""
    speed = load_antmaze_speed()
    n_cycles, rollout, update, evals = 50, 70.0, 500.0, 6.0 + 36.0
    rows = [{"updates": str(updates_per_cycle * n_cycles * epoch), "rollout_s": str(rollout), "update_s": str(update),
             "eval_s": "6.0", "distance_eval_s": "36.0"} for epoch in (1, 2, 3)]
    figures = speed.costs(rows, n_cycles, 1.02e6)
    steps_per_epoch, epochs = n_cycles * 2 * 500, 1.02e6 / 50_000
    assert figures["per_update_ms"] == pytest.approx(1e3 * update / (n_cycles * updates_per_cycle))
    budget = figures["paper_budget"]
    assert budget["updates"] == pytest.approx(1020 * updates_per_cycle)
    assert budget["hours"] == pytest.approx((1.02e6 * (rollout + update) / steps_per_epoch + epochs * evals) / 3600)
    gpu = (1.02e6 * (rollout + 520 / updates_per_cycle * update) / steps_per_epoch + epochs * evals) / 3600
    assert budget["hours_at_the_gpu_forms_520_updates_per_cycle"] == pytest.approx(gpu)
    if updates_per_cycle == 40:  # Table 1's 40 a cycle: the GPU form is 13 times its updates
        assert gpu == pytest.approx((1.02e6 * (rollout + 13 * update) / steps_per_epoch + epochs * evals) / 3600)
