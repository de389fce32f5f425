"""WGCSL-specific pieces: the three weight factors against hand-computed values, the FIFO of
advantages and its rising percentile, the per-task defaults, the critic's goals, one update."""
import math

import gymnasium as gym
import gymnasium_robotics
import numpy as np
import pytest
import torch

from conftest import load

gym.register_envs(gymnasium_robotics)
wgcsl = load("wgcsl")
GAMMA = 0.98


def weights(advantage, offset, threshold=None, adv_clip=10.0, **flags):
    """wgcsl_weights on lists, with every factor off unless `flags` turns it on."""
    flags = {"discount_weight": False, "adv_weight": False, "baw": False, **flags}
    return wgcsl.wgcsl_weights(torch.tensor(advantage, dtype=torch.float32), torch.tensor(offset),
                               GAMMA, threshold, adv_clip, **flags)


def test_discount_weight_is_gamma_to_offset_minus_one():
    # the goal is ag[t + offset]; offset 1 (the next achieved goal) is the public code's i - t - 1 = 0
    w = weights([0.0, 0.0, 0.0, 0.0], [1, 2, 3, 50], discount_weight=True)
    torch.testing.assert_close(w, torch.tensor([1.0, 0.98, 0.9604, 0.98**49]))


@pytest.mark.parametrize("adv_clip", [10.0, 5.0])
def test_exp_advantage_weight_is_clipped(adv_clip):
    adv = [-2.0, -0.5, 0.0, 1.0, math.log(5.0), math.log(10.0), 3.0, 30.0]
    w = weights(adv, [1] * 8, adv_clip=adv_clip, adv_weight=True)
    expected = [0.135335, 0.606531, 1.0, 2.718282, 5.0, min(10.0, adv_clip), adv_clip, adv_clip]
    torch.testing.assert_close(w, torch.tensor(expected), rtol=1e-5, atol=1e-6)


def test_baw_splits_at_the_threshold():
    w = weights([-2.0, -1.0, 0.0, 0.5, 2.0], [1] * 5, threshold=0.0, baw=True)
    torch.testing.assert_close(w, torch.tensor([0.05, 0.05, 1.0, 1.0, 1.0]))  # A >= threshold: 1


def test_baw_at_a_known_percentile_of_the_queue():
    queue = wgcsl.AdvantageQueue(delta=25.0, max_percentile=80.0)
    adv = np.array([5.0, 1.0, 4.0, 2.0, 3.0])
    threshold = queue.update(adv)
    assert queue.percentile == 25.0
    assert threshold == 2.0  # 25th percentile of 1..5 by linear interpolation: 1 + 0.25 * (5 - 1)
    w = weights(adv.tolist(), [1] * 5, threshold=threshold, baw=True)
    torch.testing.assert_close(w, torch.tensor([1.0, 0.05, 1.0, 1.0, 1.0]))
    assert queue.update(np.array([0.0, 10.0])) == 3.0  # p = 50: median of {0, 1, 2, 3, 4, 5, 10}


def test_all_three_factors_multiply():
    w = weights([-1.0, 0.0, 1.0, 3.0], [1, 2, 3, 4], threshold=0.5,
                discount_weight=True, adv_weight=True, baw=True)
    # gamma^(offset-1) * min(exp(A), 10) * (1 if A >= 0.5 else 0.05)
    expected = [1 * 0.367879 * 0.05, 0.98 * 1.0 * 0.05, 0.9604 * 2.718282 * 1, 0.941192 * 10.0 * 1]
    torch.testing.assert_close(w, torch.tensor(expected), rtol=1e-5, atol=1e-6)


def test_gcsl_mode_gives_all_ones():
    rng = np.random.default_rng(0)
    adv = (rng.standard_normal(64) * 3).tolist()
    w = weights(adv, rng.integers(1, 51, 64).tolist(), threshold=0.0)
    torch.testing.assert_close(w, torch.ones(64))
    args = wgcsl.tyro.cli(wgcsl.Args, args=["--no-discount-weight", "--no-adv-weight", "--no-baw"])
    assert not (args.discount_weight or args.adv_weight or args.baw)


def test_percentile_schedule_rises_by_delta_and_caps():
    queue = wgcsl.AdvantageQueue(delta=0.15, max_percentile=80.0)
    assert queue.percentile == 0.0
    values = np.arange(100.0)
    assert queue.update(values) == pytest.approx(0.1485)  # used at once: p = 0.15 of 0..99
    assert queue.percentile == pytest.approx(0.15)
    for k in range(2, 600):
        queue.update(np.zeros(0))
        assert queue.percentile == pytest.approx(min(k * 0.15, 80.0))
    assert queue.percentile == 80.0  # capped exactly
    assert queue.update(np.zeros(0)) == pytest.approx(79.2)  # 80th percentile of 0..99


def test_fifo_drops_the_oldest_beyond_50000():
    assert wgcsl.ADV_QUEUE_SIZE == 50_000
    queue = wgcsl.AdvantageQueue(delta=0.0)
    assert queue.capacity == 50_000
    queue.update(np.arange(30_000.0))
    assert queue.size == 30_000
    assert queue.update(np.arange(30_000.0, 60_000.0)) == 10_000.0  # p = 0: the oldest left
    assert queue.size == 50_000
    np.testing.assert_array_equal(np.sort(queue.values), np.arange(10_000.0, 60_000.0))
    big = wgcsl.AdvantageQueue(delta=0.0)
    assert big.update(np.arange(70_000.0)) == 20_000.0  # one push longer than the FIFO
    np.testing.assert_array_equal(np.sort(big.values), np.arange(20_000.0, 70_000.0))


def test_queue_state_round_trip_continues_exactly():
    rng = np.random.default_rng(1)
    queue = wgcsl.AdvantageQueue(delta=0.3, capacity=1000)
    for _ in range(7):
        queue.update(rng.standard_normal(256))
    restored = wgcsl.AdvantageQueue(delta=0.3, capacity=1000)
    restored.load_state_dict(queue.state_dict())
    for _ in range(3):
        new = rng.standard_normal(256)
        assert restored.update(new) == queue.update(new)
        assert restored.percentile == queue.percentile
    np.testing.assert_array_equal(restored.values, queue.values)


@pytest.mark.parametrize("env_id, batch_size, baw_delta, n_epochs", [
    ("FetchReach-v4", 128, 0.15, 20), ("FetchPush-v4", 1024, 0.01, 50), ("FetchSlide-v4", 512, 0.01, 20),
    ("FetchPickAndPlace-v4", 512, 0.01, 20), ("HandReach-v3", 512, 0.01, 20), ("FetchPushDense-v4", 1024, 0.01, 50),
    ("HandManipulateBlockRotateZ-v1", 128, 0.1, 20),
])
def test_task_defaults(env_id, batch_size, baw_delta, n_epochs):
    assert wgcsl.Args().batch_size is None and wgcsl.Args().baw_delta is None and wgcsl.Args().n_epochs is None
    args = wgcsl.resolve_task_defaults(wgcsl.Args(env_id=env_id))
    assert (args.batch_size, args.baw_delta, args.n_epochs) == (batch_size, baw_delta, n_epochs)
    kept = wgcsl.resolve_task_defaults(wgcsl.Args(env_id=env_id, batch_size=256, baw_delta=0.5, n_epochs=3))
    assert (kept.batch_size, kept.baw_delta, kept.n_epochs) == (256, 0.5, 3)


@pytest.mark.parametrize("field, value, needle", [
    ("adv_clip", 0.0, "> 0"), ("baw_delta", -0.1, ">= 0"), ("baw_max", 101.0, "[0, 100]"),
])
def test_validate_args_rejects_wgcsl_only(field, value, needle, capsys):
    with pytest.raises(SystemExit):
        wgcsl.validate_args(wgcsl.Args(**{field: value}))
    err = capsys.readouterr().err
    assert f"--{field.replace('_', '-')}" in err and needle in err


def test_critic_goals_put_a_fifth_back_and_shift_rewards():
    env = gym.make("FetchReach-v4")
    compute_reward = env.unwrapped.compute_reward
    env.close()
    rng = np.random.default_rng(2)
    n = 100_000
    goal = rng.uniform(0, 1, (n, 3)).astype(np.float32)
    sample = {"goal": goal, "desired_goal": goal + 10.0,
              "ag_next": np.where(rng.random((n, 1)) < 0.5, goal, goal + 1.0).astype(np.float32)}
    critic_goal, critic_reward = wgcsl.critic_goals(sample, 0.8, compute_reward, rng)
    original = np.all(critic_goal == sample["desired_goal"], axis=1)
    assert np.all(original | np.all(critic_goal == goal, axis=1))
    assert abs(original.mean() - 0.2) < 5 * math.sqrt(0.2 * 0.8 / n)
    np.testing.assert_array_equal(critic_reward, compute_reward(sample["ag_next"], critic_goal, {}) + 1.0)
    assert set(np.unique(critic_reward)) == {0.0, 1.0}
    assert np.all(critic_reward[original] == 0.0)  # far from the desired goal


def test_advantage_uses_online_values_of_the_policy_action():
    torch.manual_seed(4)
    actor, critic = wgcsl.Actor(10, 3, 4, 32), wgcsl.Critic(10, 3, 4, 32)
    x, x_next, reward = torch.randn(8, 13), torch.randn(8, 13), (torch.rand(8) < 0.5).float()
    got = wgcsl.compute_advantage(x, x_next, reward, actor, critic, GAMMA)
    expected = reward + GAMMA * critic(x_next, actor(x_next)) - critic(x, actor(x))
    torch.testing.assert_close(got, expected.detach())
    with torch.no_grad():  # a constant critic V = 2: A = r + 0.98 * 2 - 2
        critic.net[-1].weight.zero_()
        critic.net[-1].bias.fill_(2.0)
    got = wgcsl.compute_advantage(x, x_next, reward, actor, critic, GAMMA)
    torch.testing.assert_close(got, reward - 0.04)


def make_update_inputs(B=64, seed=3):
    torch.manual_seed(seed)
    batch = {"obs": torch.randn(B, 10), "obs_next": torch.randn(B, 10), "goal": torch.randn(B, 3),
             "critic_goal": torch.randn(B, 3), "action": torch.rand(B, 4) * 2 - 1,
             "reward": (torch.rand(B) < 0.3).float(), "critic_reward": (torch.rand(B) < 0.3).float(),
             "offset": torch.randint(1, 51, (B,))}
    actor, critic = wgcsl.Actor(10, 3, 4, 64), wgcsl.Critic(10, 3, 4, 64)
    actor_t, critic_t = wgcsl.Actor(10, 3, 4, 64), wgcsl.Critic(10, 3, 4, 64)
    actor_t.load_state_dict(actor.state_dict()), critic_t.load_state_dict(critic.state_dict())
    opts = torch.optim.Adam(actor.parameters(), 1e-3), torch.optim.Adam(critic.parameters(), 1e-3)
    return batch, actor, actor_t, critic, critic_t, opts


@pytest.mark.parametrize("gcsl", [False, True])
def test_update_moves_online_nets_only(gcsl):
    batch, actor, actor_t, critic, critic_t, (actor_opt, critic_opt) = make_update_inputs()
    flags = dict(discount_weight=False, adv_weight=False, baw=False) if gcsl else {}
    args = wgcsl.Args(baw_delta=0.15, **flags)
    queue = wgcsl.AdvantageQueue(args.baw_delta)
    before = [p.clone() for p in (*actor.parameters(), *critic.parameters(),
                                  *actor_t.parameters(), *critic_t.parameters())]
    losses = wgcsl.update(batch, actor, actor_t, critic, critic_t, actor_opt, critic_opt, queue, args)
    assert all(torch.isfinite(v) for v in losses.values())
    n_online = len(list(actor.parameters())) + len(list(critic.parameters()))
    after = [*actor.parameters(), *critic.parameters(), *actor_t.parameters(), *critic_t.parameters()]
    assert all(not torch.equal(b, a) for b, a in zip(before[:n_online], after[:n_online]))
    assert all(torch.equal(b, a) for b, a in zip(before[n_online:], after[n_online:]))
    if gcsl:
        assert losses["mean_weight"].item() == 1.0
        assert queue.percentile == 0.0 and queue.size == 0  # no advantage, no BAW
    else:
        assert losses["mean_weight"].item() != 1.0
        assert queue.percentile == pytest.approx(0.15) and queue.size == 64


def test_actor_loss_is_the_weighted_squared_error():
    batch, actor, actor_t, critic, critic_t, (actor_opt, critic_opt) = make_update_inputs()
    args = wgcsl.Args(baw_delta=0.15, adv_weight=False, baw=False)  # weights gamma^(offset-1) only
    x = torch.cat([batch["obs"], batch["goal"]], -1)
    with torch.no_grad():
        w = GAMMA ** (batch["offset"] - 1).float()
        expected = (w * ((actor(x) - batch["action"]) ** 2).mean(-1)).mean()
    losses = wgcsl.update(batch, actor, actor_t, critic, critic_t, actor_opt, critic_opt,
                          wgcsl.AdvantageQueue(0.15), args)
    torch.testing.assert_close(losses["actor_loss"], expected)
    torch.testing.assert_close(losses["mean_weight"], w.mean())


@pytest.mark.parametrize("target_value", [1000.0, -1000.0])
def test_critic_target_is_clipped_to_plus_minus_one_over_one_minus_gamma(target_value):
    """A target critic that says +-1000 everywhere: the TD target is clipped to +-1/(1-gamma) = +-50,
    and the critic, regressed on one batch, settles there."""
    batch, actor, actor_t, critic, critic_t, (actor_opt, _) = make_update_inputs()
    with torch.no_grad():
        critic_t.net[-1].weight.zero_()
        critic_t.net[-1].bias.fill_(target_value)
    critic_opt = torch.optim.Adam(critic.parameters(), 1e-2)
    args = wgcsl.Args(baw_delta=0.15)
    queue = wgcsl.AdvantageQueue(args.baw_delta)
    for _ in range(300):
        losses = wgcsl.update(batch, actor, actor_t, critic, critic_t, actor_opt, critic_opt, queue, args)
    assert abs(losses["mean_q"].item() - math.copysign(50.0, target_value)) < 1.0
