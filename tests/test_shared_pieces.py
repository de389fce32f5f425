"""Property tests of the pieces every algorithm script carries its own copy of: the `future`
relabeller, the normaliser and the episode replay buffer. Parametrised over the scripts so that
a fix in one twin that the others miss fails here."""
from functools import lru_cache

import gymnasium as gym
import gymnasium_robotics
import numpy as np
import pytest
import torch

from conftest import RL_SCRIPTS, TWIN_SCRIPTS, load

gym.register_envs(gymnasium_robotics)
T, N_EPISODES, GOAL_DIM = 50, 40, 3


@pytest.fixture(scope="module")
def compute_reward():
    env = gym.make("FetchReach-v4")
    yield env.unwrapped.compute_reward
    env.close()


def fake_episodes(rng):
    """Achieved goal of episode e at step i is (e, i, 0): far apart, so each goal names its source."""
    e, i = np.meshgrid(np.arange(N_EPISODES), np.arange(T + 1), indexing="ij")
    ag = np.stack([e, i, np.zeros_like(e)], -1).astype(np.float32)
    return {
        "obs": rng.standard_normal((N_EPISODES, T + 1, 10)).astype(np.float32),
        "ag": ag,
        "g": np.full((N_EPISODES, T, GOAL_DIM), -7.0, np.float32),
        "actions": rng.uniform(-1, 1, (N_EPISODES, T, 4)).astype(np.float32),
    }


@pytest.mark.parametrize("script", TWIN_SCRIPTS)
def test_relabel_future_properties(script, compute_reward):
    m = load(script)
    rng = np.random.default_rng(0)
    episodes = fake_episodes(rng)
    n = 200_000
    s = m.relabel_future(episodes, n, 0.8, compute_reward, np.random.default_rng(1))
    ep, t, offset = s["ep"], s["t"], s["offset"]
    relabelled = offset > 0
    assert t.min() == 0 and t.max() == T - 1
    # offsets in range: 1 .. T - t for relabelled samples
    assert np.all(offset[relabelled] <= T - t[relabelled])
    # goals: a later achieved goal of the same episode, or the original desired goal
    np.testing.assert_array_equal(s["goal"][relabelled], episodes["ag"][ep, t + offset][relabelled])
    np.testing.assert_array_equal(s["goal"][relabelled][:, 0], ep[relabelled])
    assert np.all(s["goal"][relabelled][:, 1] > t[relabelled])
    np.testing.assert_array_equal(s["goal"][~relabelled], episodes["g"][ep, t][~relabelled])
    np.testing.assert_array_equal(s["obs"], episodes["obs"][ep, t])
    np.testing.assert_array_equal(s["obs_next"], episodes["obs"][ep, t + 1])
    np.testing.assert_array_equal(s["action"], episodes["actions"][ep, t])
    # rewards are the env's own, and here 0 exactly when the goal is ag[t+1]
    np.testing.assert_array_equal(s["reward"], compute_reward(episodes["ag"][ep, t + 1], s["goal"], {}))
    np.testing.assert_array_equal(s["reward"] == 0, offset == 1)
    # relabel probability: 0.8 within 5 standard errors
    assert abs(relabelled.mean() - 0.8) < 5 * np.sqrt(0.8 * 0.2 / n)
    # offset law: P(k) = (1/T) sum_{t <= T-k} 1/(T-t), decreasing in k (Theorem 4.1)
    p = np.array([sum(1.0 / (T - tt) for tt in range(T - k + 1)) / T for k in range(1, T + 1)])
    freq = np.bincount(offset[relabelled], minlength=T + 1)[1:] / relabelled.sum()
    se = np.sqrt(p * (1 - p) / relabelled.sum())
    assert np.all(np.abs(freq - p) < 5 * se + 1e-12)
    assert np.all(np.diff(p) <= 0)


@pytest.mark.parametrize("script", TWIN_SCRIPTS)
def test_relabel_ratio_extremes(script, compute_reward):
    m = load(script)
    episodes = fake_episodes(np.random.default_rng(0))
    none = m.relabel_future(episodes, 1000, 0.0, compute_reward, np.random.default_rng(2))
    assert np.all(none["offset"] == 0) and np.all(none["goal"] == -7.0)
    every = m.relabel_future(episodes, 1000, 1.0, compute_reward, np.random.default_rng(2))
    assert np.all(every["offset"] >= 1)


@pytest.mark.parametrize("script", TWIN_SCRIPTS)
def test_normalizer_matches_numpy(script):
    m = load(script)
    rng = np.random.default_rng(3)
    norm = m.Normalizer(4)
    chunks = [rng.normal([1.0, -3.0, 0.0, 500.0], [2.0, 0.5, 0.001, 1.0], (n, 4)) for n in (7, 100, 33)]
    for chunk in chunks:
        norm.update(chunk)
    data = np.clip(np.concatenate(chunks), -200, 200)  # raw values clipped to +-200 first
    np.testing.assert_allclose(norm.mean, data.mean(0), rtol=1e-10, atol=1e-10)
    std = np.maximum(data.std(0), 0.01)  # std floored at eps = 0.01 (column 2 is nearly constant)
    np.testing.assert_allclose(norm.std, std, rtol=1e-6)
    x = rng.normal(0, 10, (50, 4))
    expected = np.clip((np.clip(x, -200, 200) - data.mean(0)) / std, -5, 5)
    np.testing.assert_allclose(norm.normalize(x), expected, rtol=1e-5, atol=1e-5)
    assert np.abs(norm.normalize(x)).max() <= 5.0
    restored = m.Normalizer(4)
    restored.load_state_dict(norm.state_dict())
    np.testing.assert_array_equal(restored.normalize(x), norm.normalize(x))


@pytest.mark.parametrize("script", TWIN_SCRIPTS)
def test_replay_buffer_ring_and_state(script):
    m = load(script)
    episodes = fake_episodes(np.random.default_rng(4))
    buffer = m.ReplayBuffer(buffer_size=25 * T, T=T, obs_dim=10, goal_dim=GOAL_DIM, act_dim=4)
    assert buffer.capacity == 25
    buffer.store({k: v[:20] for k, v in episodes.items()})
    assert buffer.size == 20
    buffer.store({k: v[20:30] for k, v in episodes.items()})  # wraps: 5 oldest are overwritten
    assert buffer.size == 25
    stored = sorted(buffer.episodes()["ag"][:, 0, 0].astype(int).tolist())
    assert stored == list(range(5, 30))
    restored = m.ReplayBuffer(buffer_size=25 * T, T=T, obs_dim=10, goal_dim=GOAL_DIM, act_dim=4)
    restored.load_state_dict(buffer.state_dict())
    assert (restored.ptr, restored.size) == (buffer.ptr, buffer.size)
    for key in buffer.data:
        np.testing.assert_array_equal(restored.data[key], buffer.data[key])


@pytest.mark.parametrize("script", TWIN_SCRIPTS)
def test_soft_update_is_polyak_average(script):
    m = load(script)
    online, target = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    polyak = m.Args().polyak
    expected = [polyak * pt + (1 - polyak) * p for p, pt in zip(online.parameters(), target.parameters())]
    m.soft_update(target, online, polyak)
    for e, p in zip(expected, target.parameters()):
        torch.testing.assert_close(p, e)


@pytest.mark.parametrize("script", RL_SCRIPTS)
def test_env_seeds_do_not_overlap(script):
    """Seeds 1 and 2, and the train (0) and test (1) streams, must give unrelated env streams:
    no initial desired goal may repeat across them (seed + i would share 19 of 20 envs)."""
    m = load(script)
    goals = []
    for seed, stream in [(1, 0), (2, 0), (1, 1)]:
        envs = m.make_vec_env("FetchReach-v4", 20, seed, stream)
        ob, _ = envs.reset()
        goals.append({tuple(np.round(g, 6)) for g in ob["desired_goal"]})
        envs.close()
    assert all(len(g) == 20 for g in goals)
    assert not (goals[0] & goals[1]) and not (goals[0] & goals[2])
    again = m.make_vec_env("FetchReach-v4", 20, 1, 0)
    assert {tuple(np.round(g, 6)) for g in again.reset()[0]["desired_goal"]} == goals[0]
    again.close()


# Pieces that several scripts carry identically sit under a heading comment "# Shared by a.py, b.py"
# naming those scripts; the group runs to the next heading, a "# This file's own" line, a section rule
# ("# ---" or "# ===") or the `if __name__` line.
@lru_cache(maxsize=None)  # each file is parsed once, not once per piece of every other file
def shared_groups(name):
    """{(files named by the heading, piece name): source} of every top-level def, class and
    assignment inside a "# Shared by" group of `name`.py."""
    import ast
    import re

    from conftest import ROOT

    source = (ROOT / f"{name}.py").read_text()
    lines = source.splitlines()
    group, owner = None, {}
    for number, line in enumerate(lines, 1):
        if line.startswith("# Shared by "):
            group = tuple(re.findall(r"(\w+)\.py", line))
        elif line.startswith(("# This file's own", "# ---", "# ===", "if __name__")):
            group = None
        owner[number] = group
    found = {}
    for node in ast.parse(source).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            key = node.name
        elif isinstance(node, ast.Assign):
            key = ", ".join(ast.unparse(t) for t in node.targets)
        else:
            continue
        start = node.decorator_list[0].lineno if getattr(node, "decorator_list", None) else node.lineno
        if owner.get(start):
            found[(owner[start], key)] = "\n".join(lines[start - 1: node.end_lineno])
    return found


@pytest.mark.parametrize("script", TWIN_SCRIPTS)
def test_shared_pieces_are_identical_in_every_script_that_names_them(script):
    ours = shared_groups(script)
    assert len(ours) >= 25, f"{script}.py: only {len(ours)} shared pieces found"
    for (files, piece), source in ours.items():
        assert script in files, f"{script}.py: a group of {piece} that does not name {script}.py"
        for other in files:
            theirs = shared_groups(other)
            assert (files, piece) in theirs, f"{piece}: shared with {other}.py by {script}.py's heading, not there"
            assert theirs[(files, piece)] == source, f"{piece} differs between {script}.py and {other}.py"


def test_the_torchrun_pieces_are_shared_by_all_four():
    pieces = {piece for files, piece in shared_groups("gcqs") if len(files) == 4}
    assert {"init_distributed", "rank_seed", "distributed", "broadcast_parameters", "all_reduce_grads",
            "sum_over_ranks", "mean_over_ranks", "broadcast_object", "gather_rank_states", "check_in_sync",
            "SilentWriter", "Normalizer", "relabel_future", "soft_update", "save_checkpoint", "restore",
            "optimizer_step", "load_checkpoint", "save_atomic", "stop_on_ctrl_c"} <= pieces


@pytest.mark.parametrize("script", TWIN_SCRIPTS)
def test_distributed_flags_are_the_same(script):
    m, gcqs = load(script), load("gcqs")
    for field in ("dist_backend", "dist_timeout_s", "sync_check_every"):
        assert getattr(m.Args(), field) == getattr(gcqs.Args(), field), field


@pytest.mark.parametrize("script", TWIN_SCRIPTS)
def test_plain_run_starts_no_process_group(script, monkeypatch):
    m = load(script)
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    assert m.init_distributed(m.Args()) == (0, 1) and not m.distributed()
    assert m.rank_seed(7, 0) == 7
    x = np.arange(6.0).reshape(2, 3)
    assert m.sum_over_ranks(x, 5) == (x, 5) and m.mean_over_ranks(0.25) == 0.25
    assert m.broadcast_object("run") == "run" and m.gather_rank_states({"a": 1}) == []
    net = torch.nn.Linear(2, 2)
    net(torch.ones(1, 2)).sum().backward()
    grad = net.weight.grad.clone()
    m.all_reduce_grads(net)
    m.broadcast_parameters(net)
    m.check_in_sync([net], "here")
    assert torch.equal(net.weight.grad, grad)


@pytest.mark.parametrize("script", TWIN_SCRIPTS)
def test_only_some_torchrun_variables_is_a_clear_error(script, monkeypatch, capsys):
    m = load(script)
    monkeypatch.setenv("RANK", "0")
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    with pytest.raises(SystemExit) as exc:
        m.init_distributed(m.Args())
    assert exc.value.code == 2 and "only some of torchrun's" in capsys.readouterr().err


def test_the_two_gcqs_scripts_share_the_defaults_of_eqs_14_15():
    """GCQS is one method: gcqs.py and antmaze_gcqs.py weigh and bound the subgoal step alike (the KL floors were
    measured on AntMaze U and on FetchPush; docs/results-fetchpush.md)."""
    gcqs, antmaze = load("gcqs"), load("antmaze_gcqs")
    for field in ("beta", "prior_eps", "prior_min_log_std", "bc_coef", "bc_action", "subgoals"):
        assert getattr(antmaze.Args(), field) == getattr(gcqs.Args(), field), field
    assert (gcqs.Args().prior_eps, gcqs.Args().prior_min_log_std) == (1e-16, -0.5)
