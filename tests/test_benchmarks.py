"""The FetchPush benchmarks: the zero-action reference scores the goals the scripts are tested on;
the run launcher checks its flags before starting anything."""
import json
import math
import re
import subprocess
import sys
from functools import lru_cache
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from conftest import RL_SCRIPTS, ROOT, load


def load_compare():
    return load("benchmarks/fetchpush_compare")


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
    return load("benchmarks/gcqs_diagnose")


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
    return load("benchmarks/antmaze_speed")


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


def test_antmaze_speed_records_the_runs_folder_relative_to_its_working_folder():
    """The training run's folder and its banner's `output` path as the JSON keeps them: runs/..., no temp folder."""
    speed = load_antmaze_speed()
    work = Path("/tmp/antmaze_speed_abc123")
    banner = f"antmaze_gcqs on AntMaze_U: T=500, device cpu, output {work}/runs/AntMaze_U__antmaze_gcqs__1__17"
    assert speed.inside(work, banner).endswith(", output runs/AntMaze_U__antmaze_gcqs__1__17")
    run_dir = work / "runs" / "AntMaze_U__antmaze_gcqs__1__17"
    assert speed.inside(work, str(run_dir)) == "runs/AntMaze_U__antmaze_gcqs__1__17"


def test_benchmark_commands_record_paths_relative_to_the_repository(monkeypatch):
    """antmaze_explore.py's and antmaze_diagnose.py's `command`: absolute paths relative to the repository root."""
    explore = load("benchmarks/antmaze_explore")
    checkpoint = ROOT.parent / "antmaze_out" / "U" / "default_seed1" / "runs" / "R" / "checkpoint.pt"
    monkeypatch.setattr(sys, "argv", ["benchmarks/antmaze_diagnose.py", str(checkpoint), "--out",
                                      str(ROOT / "benchmarks" / "results" / "d.json"), "--batch-size", "256"])
    assert explore.command_line() == ("python benchmarks/antmaze_diagnose.py ../antmaze_out/U/default_seed1/runs/R/"
                                      "checkpoint.pt --out benchmarks/results/d.json --batch-size 256")
    assert explore.repo_relative(checkpoint) == "../antmaze_out/U/default_seed1/runs/R/checkpoint.pt"


def test_committed_benchmark_json_holds_no_absolute_path():
    """Paths in the committed JSON are relative (to the repository root, or a run's own working folder)."""
    files = subprocess.run(["git", "ls-files", "benchmarks/*.json"], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.split()
    absolute = re.compile(r"(?<![\w./])/(?:work|tmp|root|home|Users|mnt|var)/")

    def strings(value):
        if isinstance(value, dict):
            return [s for v in value.values() for s in strings(v)]
        if isinstance(value, list):
            return [s for v in value for s in strings(v)]
        return [value] if isinstance(value, str) else []

    found = [(name, s) for name in files for s in strings(json.loads((ROOT / name).read_text())) if absolute.search(s)]
    assert len(files) > 100 and not found, found[:5]


def load_runs():
    return load("benchmarks/fetchpush_runs")


def test_fetchpush_runs_paths_and_commands_on_fetchpush_are_the_committed_ones(monkeypatch):
    """FetchPush-v4 keeps its folders ({out}/blocks{B}/{name}, benchmarks/results/fetchpush) and the command its
    committed manifests record, so running and finished runs still resume and skip, at any --n-epochs."""
    monkeypatch.chdir(ROOT)
    runs = load_runs()
    args = runs.settle(runs.Args(out="../fetchpush_out"))
    assert (args.env_id, args.n_epochs, args.results) == ("FetchPush-v4", 20, "benchmarks/results/fetchpush")
    assert runs.work_dir(args, "ddpg_her", 1) == (ROOT.parent / "fetchpush_out" / "blocks1" / "ddpg_her_seed1").resolve()
    assert runs.result_dir(args, "ddpg_her", 1) == ROOT / "benchmarks/results/fetchpush/blocks1/ddpg_her_seed1"
    manifest = json.loads((runs.result_dir(args, "ddpg_her", 1) / "manifest.json").read_text())
    assert runs.recorded(runs.command(args, "ddpg_her", 1), args, "ddpg_her") == manifest["command"]
    assert runs.settle(runs.Args()).out == "benchmarks/out/fetchpush"
    tagged = runs.settle(runs.Args(out="o", tag="F2", extra_args="--prior-eps 1e-16"))
    assert runs.work_dir(tagged, "gcqs", 2) == ROOT / "o" / "blocks1" / "gcqs-F2_seed2"
    assert runs.command(tagged, "gcqs", 2)[-2:] == ["--prior-eps", "1e-16"]
    assert runs.settle(runs.Args(n_update_blocks=13, n_epochs=6)).results == "benchmarks/results/fetchpush"
    longer = runs.settle(runs.Args(out="../fetchpush_out", n_epochs=50, results="benchmarks/results/fetchpush_epochs50"))
    assert runs.work_dir(longer, "wgcsl", 1) == runs.work_dir(args, "wgcsl", 1)  # continues the 20-epoch run
    manifest = json.loads((runs.result_dir(longer, "wgcsl", 1) / "manifest.json").read_text())
    assert runs.recorded(runs.command(longer, "wgcsl", 1), longer, "wgcsl") == manifest["command"]


def test_fetchpush_runs_paths_and_commands_on_another_task(monkeypatch, tmp_path):
    """Another task: its own results folder, its working folders under {out}/{task}/ (apart from FetchPush's),
    --env-id passed on; a longer --n-epochs resumes the same working folder."""
    monkeypatch.chdir(ROOT)
    runs = load_runs()
    args = runs.settle(runs.Args(env_id="FetchPickAndPlace-v4", out=str(tmp_path)))
    assert (args.n_epochs, args.results) == (20, "benchmarks/results/fetchpickandplace")
    assert runs.work_dir(args, "ddpg_her", 2) == tmp_path / "fetchpickandplace" / "blocks1" / "ddpg_her_seed2"
    assert runs.result_dir(args, "ddpg_her", 2) == ROOT / "benchmarks/results/fetchpickandplace/blocks1/ddpg_her_seed2"
    assert runs.recorded(runs.command(args, "ddpg_her", 2), args, "ddpg_her") == (
        "OMP_NUM_THREADS=1 python ddpg_her.py --env-id FetchPickAndPlace-v4 --seed 2 --n-epochs 20 --num-envs 20 "
        "--n-cycles 50 --n-batches 40 --n-update-blocks 1 --batch-size 1024 --n-test-rollouts 100")
    assert runs.settle(runs.Args(env_id="FetchSlide-v4")).out == "benchmarks/out"
    reach = runs.settle(runs.Args(env_id="FetchReach-v4", out=str(tmp_path)))
    assert (reach.n_epochs, reach.results) == (5, "benchmarks/results/fetchreach")
    hand = runs.settle(runs.Args(env_id="HandManipulateBlockRotateZ-v1", out=str(tmp_path)))
    longer = runs.settle(runs.Args(env_id="HandManipulateBlockRotateZ-v1", out=str(tmp_path), n_epochs=50,
                                   results="benchmarks/results/handmanipulateblockrotatez_epochs50"))
    assert hand.results == "benchmarks/results/handmanipulateblockrotatez"
    assert runs.result_dir(longer, "gcqs", 1) == \
        ROOT / "benchmarks/results/handmanipulateblockrotatez_epochs50/blocks1/gcqs_seed1"
    assert runs.work_dir(longer, "gcqs", 1) == runs.work_dir(hand, "gcqs", 1) == \
        tmp_path / "handmanipulateblockrotatez" / "blocks1" / "gcqs_seed1"
    # gcqs on the Hand tasks draws 20 % of the subgoals (TASK_FLAGS), before any --extra-args; nowhere else
    assert runs.command(hand, "gcqs", 1)[-4:] == ["--n-test-rollouts", "100", "--subgoal-fraction", "0.2"]
    tagged = runs.settle(runs.Args(env_id="HandReach-v3", out=str(tmp_path), tag="b", extra_args="--beta 2"))
    assert runs.command(tagged, "gcqs", 1)[-4:] == ["--subgoal-fraction", "0.2", "--beta", "2"]
    assert "--subgoal-fraction" not in runs.command(hand, "ddpg_her", 1) + runs.command(args, "gcqs", 1) + \
        runs.command(reach, "gcqs", 1) + runs.command(runs.settle(runs.Args(out="o")), "gcqs", 1)
    assert runs.task_flags(hand, "gcqs") == ["--subgoal-fraction", "0.2"] and runs.task_flags(args, "gcqs") == []
    checkpoint = runs.work_dir(hand, "gcqs", 1) / "runs" / "r" / "checkpoint.pt"
    assert runs.resume_command(longer, "gcqs", checkpoint)[2:] == ["--resume", str(checkpoint), "--n-epochs", "50"]
    assert runs.episode_steps("HandManipulateBlockRotateZ-v1") == 100 and runs.episode_steps("FetchSlide-v4") == 50


def test_fetchpush_runs_keeps_a_complete_shorter_result_apart(tmp_path):
    """A folder holding a complete 20-epoch result is not skipped at --n-epochs 50 (it has fewer rows) and not
    overwritten either: the call stops before any run, naming a folder for the continuation."""
    runs = load_runs()
    results, out = tmp_path / "results" / "handreach", tmp_path / "out"
    dest = results / "blocks1" / "ddpg_her_seed1"
    dest.mkdir(parents=True)
    (dest / "progress.csv").write_text("epoch\n" + "".join(f"{e}\n" for e in range(1, 21)))
    (dest / "manifest.json").write_text(json.dumps({"n_epochs": 20, "complete": True}))
    args = runs.settle(runs.Args(env_id="HandReach-v3", scripts=("ddpg_her",), seeds=(1, 2), n_epochs=50,
                                 results=str(results), out=str(out)))
    assert runs.n_rows(dest / "progress.csv") == 20 < args.n_epochs
    assert runs.shorter_results(args) == [(dest, 20)]
    assert runs.shorter_results(runs.settle(runs.Args(env_id="HandReach-v3", scripts=("ddpg_her",), seeds=(1,),
                                                      results=str(results)))) == []
    before = {p: p.read_bytes() for p in dest.iterdir()}
    out.mkdir()
    (out / "PAUSE").touch()  # should the call go on, it waits here instead of starting a run
    try:
        result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "fetchpush_runs.py"), "--env-id",
                                 "HandReach-v3", "--scripts", "ddpg_her", "--seeds", "1", "2", "--n-epochs", "50",
                                 "--results", str(results), "--out", str(out)], capture_output=True, text=True,
                                timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail("the call went on to a run")
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert f"--results {results}_epochs50" in result.stderr
    assert {p: p.read_bytes() for p in dest.iterdir()} == before and [p.name for p in out.iterdir()] == ["PAUSE"]


@pytest.mark.parametrize("env_id, message", [
    ("FetchPush-v3", "--env-id FetchPush-v3: use FetchPush-v4"),
    ("HandReach-v0", "--env-id HandReach-v0: use HandReach-v3"),
    ("AntMaze_U-v5", "is not one of this benchmark's tasks: FetchReach-v4, FetchPush-v4, FetchPickAndPlace-v4"),
])
def test_fetchpush_runs_rejects_an_unknown_env_id_in_one_line(env_id, message, tmp_path):
    """A task outside the benchmark's: one line naming the valid ids, a non-zero exit, no traceback, nothing made."""
    result = run_fetchpush_runs("--env-id", env_id, "--out", str(tmp_path / "out"), "--results", str(tmp_path / "res"))
    assert result.returncode != 0
    assert message in result.stderr and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert not (tmp_path / "out").exists() and not (tmp_path / "res").exists()


def load_zero_action():
    return load("benchmarks/zero_action")


def test_zero_action_any_task_repeats_the_fetchpush_reference():
    """On FetchPush-v4 benchmarks/zero_action.py scores the same test goals as fetchpush_compare.py."""
    assert load_zero_action().zero_action_success("FetchPush-v4", 5, 2, 20) == zero_action_reference(5, 2, 20)


def test_zero_action_on_a_100_step_task_is_the_scripts_evaluation(monkeypatch):
    """HandManipulateBlockRotateZ-v1 (T=100): gcqs.py's evaluate_policy with a zero policy on its test envs, with
    T steps per episode and min(n, 20) test envs of stream 1."""
    za, m, n_test = load_zero_action(), load("gcqs"), 4
    gcqs = za.load("gcqs.py", "gcqs")
    made, make = [], gcqs.make_vec_env

    def counted(*a, **k):
        envs, steps = make(*a, **k), []
        step = envs.step
        envs.step = lambda action: (steps.append(1), step(action))[1]
        made.append((a, steps))
        return envs

    monkeypatch.setattr(gcqs, "make_vec_env", counted)
    levels = za.zero_action_success("HandManipulateBlockRotateZ-v1", 3, 2, n_test)
    assert [(a, len(steps)) for a, steps in made] == [(("HandManipulateBlockRotateZ-v1", n_test, 3, 1), 2 * 100)]
    args = SimpleNamespace(n_test_rollouts=n_test, eval_stochastic=False, env_action_noise=0.0)
    envs = m.make_vec_env("HandManipulateBlockRotateZ-v1", n_test, 3, 1)
    obs_dim = envs.single_observation_space["observation"].shape[0]
    obs_norm, goal_norm, actor = m.Normalizer(obs_dim), m.Normalizer(7), ZeroActor(20, gaussian=True)
    rng = np.random.default_rng(0)
    assert levels == [m.evaluate_policy(envs, 100, actor, obs_norm, goal_norm, args, rng, "cpu")[0] for _ in range(2)]
    envs.close()


def test_zero_action_writes_the_levels_per_seed_and_epoch(tmp_path):
    """zero_action.json as benchmarks/plot.py reads it: {"seed": [level per epoch]}, each in [0, 1]; a longer
    --n-epochs extends a seed only if its first epochs repeat the values the file holds."""
    za = load_zero_action()
    args = za.Args(env_id="FetchReach-v4", seeds=(1, 2), n_epochs=2, n_test_rollouts=3, results=str(tmp_path))
    za.main(args)
    levels = json.loads((tmp_path / "zero_action.json").read_text())
    assert sorted(levels) == ["1", "2"] and all(len(v) == 2 for v in levels.values())
    assert all(0.0 <= x <= 1.0 and round(3 * x, 9) == round(3 * x) for v in levels.values() for x in v)
    za.main(za.Args(env_id="FetchReach-v4", seeds=(1,), n_epochs=3, n_test_rollouts=3, results=str(tmp_path)))
    longer = json.loads((tmp_path / "zero_action.json").read_text())
    assert longer["1"][:2] == levels["1"] and len(longer["1"]) == 3 and longer["2"] == levels["2"]
    (tmp_path / "zero_action.json").write_text(json.dumps({"1": [0.5]}))  # not a level of 3 episodes
    with pytest.raises(SystemExit, match="nothing written"):
        za.main(za.Args(env_id="FetchReach-v4", seeds=(1,), n_epochs=2, n_test_rollouts=3, results=str(tmp_path)))
    assert json.loads((tmp_path / "zero_action.json").read_text()) == {"1": [0.5]}
    with pytest.raises(SystemExit, match="give --results"):
        za.main(za.Args(env_id="FetchReach-v4", n_test_rollouts=3))
    with pytest.raises(SystemExit, match="use FetchSlide-v4"):
        za.main(za.Args(env_id="FetchSlide-v2", results=str(tmp_path)))


def test_diagnose_takes_the_kl_with_the_runs_floors():
    """The step-2 KL of the diagnosis is the one the run's update took: floored log-std, density at p + eps."""
    d = load_diagnose()
    gcqs = d.gcqs
    torch.manual_seed(0)
    mu, log_std = torch.zeros(2, 4), torch.full((2, 4), -0.6)
    u = mu + log_std.exp() * torch.randn(2, 4)
    row_sample = torch.tensor([0, 0, 1])
    prior_mu = torch.tensor([[0.3] * 4, [-0.2] * 4, [4.0] * 4])  # sample 1's only component is far from u
    prior_log_std = torch.full((3, 4), -3.0)  # narrower than the floor
    row_log_weight = torch.log(torch.tensor([0.5, 0.5, 1.0]))
    floors = {"prior_eps": 1e-16, "prior_min_log_std": -0.5}
    kl, used = d.step2_kl(u, mu, log_std, prior_mu, prior_log_std, row_sample, row_log_weight, floors)
    assert torch.equal(used, torch.full((3, 4), -0.5))
    expected = gcqs.kl_estimate(u, mu, log_std, prior_mu, torch.full((3, 4), -0.5), row_sample, row_log_weight, 1e-16)
    torch.testing.assert_close(kl, expected)
    log_pi = gcqs.gaussian_log_prob(u, mu, log_std)
    assert kl[1] <= log_pi[1] - math.log(1e-16) + 1e-4
    # sample 1's one component sits 4 / e^-0.5 = 6.6 sigma off in each of 4 dims: log p near -98, under log eps = -36.8
    log_prior, under = d.prior_under_eps(u, prior_mu, used, row_sample, row_log_weight, floors)
    one = torch.distributions.Normal(torch.tensor(4.0), math.exp(-0.5)).log_prob(u[1]).sum()
    torch.testing.assert_close(log_prior[1], one)
    assert under.tolist() == [False, True] and log_prior[0] > math.log(1e-16)
    assert not d.prior_under_eps(u, prior_mu, used, row_sample, row_log_weight, {"prior_eps": 0.0})[1].any()
    # a run from before the flags: neither floor, the exact log density (far larger here)
    bare, used = d.step2_kl(u, mu, log_std, prior_mu, prior_log_std, row_sample, row_log_weight, {})
    assert torch.equal(used, prior_log_std)
    torch.testing.assert_close(bare, gcqs.kl_estimate(u, mu, log_std, prior_mu, prior_log_std, row_sample,
                                                      row_log_weight))
    assert (bare > kl + 1.0).all()


def test_diagnose_goal_distances_in_the_tasks_own_measure():
    """HandReach: one norm over the five fingertips; BlockRotateZ: position ignored, rotation about z in radians."""
    d = load_diagnose()
    reach = d.gcqs.make_env("HandReach-v3")()
    a = np.zeros((2, 15))
    b = a.copy()
    b[0, :3] = [0.003, 0.004, 0.0]  # one fingertip 5 mm off
    out = d.goal_distances(reach, a, b)
    np.testing.assert_allclose(out["distance"][0], [0.005, 0.0], atol=1e-9)
    assert out["distance"][1] == pytest.approx(0.01)
    reach.close()
    block = d.gcqs.make_env("HandManipulateBlockRotateZ-v1")()
    half = 0.25  # quaternion of a 0.5 rad turn about z: (cos 0.25, 0, 0, sin 0.25)
    g_a = np.array([[1.0, 0.9, 0.2, 1, 0, 0, 0]])
    g_b = np.array([[1.1, 0.9, 0.2, math.cos(half), 0, 0, math.sin(half)]])
    out = d.goal_distances(block, g_a, g_b)
    assert out["position"][0][0] == 0.0  # RotateZ ignores the position
    assert out["rotation"][0][0] == pytest.approx(0.5, abs=1e-6)
    assert out["rotation"][1] == pytest.approx(0.1)
    # episodes (n, T+1, 7) against their goal: the library's quaternion product takes (n, 4) at most
    ag = np.stack([g_a, g_b, g_a], 1).repeat(2, 0)  # (2, 3, 7)
    out = d.goal_distances(block, ag, np.broadcast_to(g_b[:, None], ag.shape))
    np.testing.assert_allclose(out["rotation"][0], [[0.5, 0.0, 0.5]] * 2, atol=1e-6)
    assert out["position"][0].shape == (2, 3)
    block.close()


def test_diagnose_distance_report_start_end_closest():
    """Hand-built achieved goals: the start, end and closest distances and the two shares."""
    d = load_diagnose()
    env = SimpleNamespace(unwrapped=SimpleNamespace(distance_threshold=0.01))
    g = np.zeros((2, 1))
    ag = np.array([[[0.05], [0.005], [0.02]],    # starts 5 cm away, passes 5 mm, ends 2 cm: nearer, not within
                   [[0.01], [0.03], [0.008]]])   # starts 1 cm, ends 8 mm: nearer and within
    out = d.distance_report(env, ag, g)["distance"]
    assert out["threshold"] == 0.01
    assert out["start"]["mean"] == pytest.approx(0.03) and out["end"]["mean"] == pytest.approx(0.014)
    assert out["closest"]["mean"] == pytest.approx(0.0065)
    assert out["ends_nearer_than_start"] == 1.0 and out["ends_within_threshold"] == 0.5


def test_diagnose_zero_action_episodes_share_the_policys_test_goals():
    """run_test_episodes: the zero-action episodes have the policy's test goals, and on FetchReach (position
    deltas) the zero action leaves the gripper where it starts."""
    from dataclasses import asdict
    d = load_diagnose()
    run_args = asdict(d.gcqs.Args(env_id="FetchReach-v4", seed=3))
    obs_norm, goal_norm = d.gcqs.Normalizer(10), d.gcqs.Normalizer(3)
    torch.manual_seed(0)
    actor = d.gcqs.Actor(10, 3, 4, run_args["hidden_dim"])  # untrained: its mean actions are not 0
    args = SimpleNamespace(test_episodes=20, seed=0)
    moved, _ = d.run_test_episodes(d.gcqs, run_args, actor, obs_norm, goal_norm, args)
    still, success = d.run_test_episodes(d.gcqs, run_args, actor, obs_norm, goal_norm, args, zero=True)
    np.testing.assert_array_equal(moved["g"], still["g"])
    assert still["ag"].shape == (20, 51, 3) and success.shape == (20,)
    assert np.abs(still["ag"] - still["ag"][:, :1]).max() < 0.01  # the gripper holds its start (sags 7 mm)
    assert np.abs(moved["ag"] - moved["ag"][:, :1]).max() > 0.03
