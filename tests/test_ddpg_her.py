"""DDPG+HER-specific pieces of ddpg_her.py: networks, the clipped critic target, the actor loss with
its action penalty, one update, exploration. The shared pieces are tested in test_shared_pieces.py."""
import copy

import numpy as np
import pytest
import torch

from conftest import load

m = load("ddpg_her")
OBS, GOAL, ACT, HIDDEN = 10, 3, 4, 16


def mlp_by_hand(seq, x):
    """Forward pass of Linear-ReLU-...-Linear from the weights, without the module's forward."""
    linears = [layer for layer in seq if isinstance(layer, torch.nn.Linear)]
    for i, layer in enumerate(linears):
        x = x @ layer.weight.T + layer.bias
        if i < len(linears) - 1:
            x = torch.relu(x)
    return x


def make_update_inputs(B=32, seed=0):
    torch.manual_seed(seed)
    batch = {"obs": torch.randn(B, OBS), "obs_next": torch.randn(B, OBS), "goal": torch.randn(B, GOAL),
             "action": torch.rand(B, ACT) * 2 - 1, "reward": -(torch.rand(B) < 0.7).float()}
    actor, critic = m.Actor(OBS, GOAL, ACT, HIDDEN), m.Critic(OBS, GOAL, ACT, HIDDEN)
    actor_t, critic_t = m.Actor(OBS, GOAL, ACT, HIDDEN), m.Critic(OBS, GOAL, ACT, HIDDEN)
    actor_t.load_state_dict(actor.state_dict()), critic_t.load_state_dict(critic.state_dict())
    return batch, actor, actor_t, critic, critic_t


def optimizers(actor, critic, args):
    return torch.optim.Adam(actor.parameters(), args.actor_lr), torch.optim.Adam(critic.parameters(), args.critic_lr)


def run_update(batch, actor, actor_t, critic, critic_t, args):
    actor_opt, critic_opt = optimizers(actor, critic, args)
    return m.update(batch, actor, actor_t, critic, critic_t, actor_opt, critic_opt, args)


def test_networks_are_3x256_mlps_with_bounded_actor():
    actor, critic = m.Actor(OBS, GOAL, ACT), m.Critic(OBS, GOAL, ACT)
    for net, (n_in, n_out) in [(actor.net, (OBS + GOAL, ACT)), (critic.net, (OBS + GOAL + ACT, 1))]:
        shapes = [tuple(layer.weight.shape) for layer in net if isinstance(layer, torch.nn.Linear)]
        assert shapes == [(256, n_in), (256, 256), (256, 256), (n_out, 256)]
        assert sum(isinstance(layer, torch.nn.ReLU) for layer in net) == 3
    x = 1000 * torch.randn(64, OBS + GOAL)
    a = actor(x)
    assert a.shape == (64, ACT) and a.abs().max() <= 1.0
    torch.testing.assert_close(a, torch.tanh(mlp_by_hand(actor.net, x)))
    assert critic(x, a).shape == (64,)


@pytest.mark.parametrize("q_next, expected_y", [
    (100.0, lambda r: torch.zeros_like(r)),  # r + gamma * 100 > 0: clipped to 0
    (-1000.0, lambda r: torch.full_like(r, -50.0)),  # below -1/(1-gamma) = -50: clipped
    (-10.0, lambda r: r + 0.98 * -10.0),  # inside the range: unclipped
])
def test_critic_target_is_clipped(q_next, expected_y):
    """A target critic that outputs the constant `q_next` everywhere: the critic loss is
    mean((Q - y)^2) with y = clip(r + gamma * q_next, -1/(1-gamma), 0)."""
    batch, actor, actor_t, critic, critic_t = make_update_inputs()
    last = [layer for layer in critic_t.net if isinstance(layer, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_(), last.bias.fill_(q_next)
    x = torch.cat([batch["obs"], batch["goal"]], -1)
    with torch.no_grad():
        q = mlp_by_hand(critic.net, torch.cat([x, batch["action"]], -1)).squeeze(-1)
    losses = run_update(batch, actor, actor_t, critic, critic_t, m.Args(gamma=0.98))
    expected = ((q - expected_y(batch["reward"])) ** 2).mean()
    torch.testing.assert_close(losses["critic_loss"], expected)
    torch.testing.assert_close(losses["mean_q"], q.mean())


@pytest.mark.parametrize("action_l2", [0.0, 1.0, 3.5])
def test_actor_loss_is_minus_q_plus_action_penalty(action_l2):
    batch, actor, actor_t, critic, critic_t = make_update_inputs(seed=1)
    x = torch.cat([batch["obs"], batch["goal"]], -1)
    with torch.no_grad():
        a = torch.tanh(mlp_by_hand(actor.net, x))
        q = mlp_by_hand(critic.net, torch.cat([x, a], -1)).squeeze(-1)
    expected = -q.mean() + action_l2 * (a**2).mean()
    assert (a**2).mean() > 0.01  # the penalty term is not negligible here
    losses = run_update(batch, actor, actor_t, critic, critic_t, m.Args(action_l2=action_l2))
    torch.testing.assert_close(losses["actor_loss"], expected)
    torch.testing.assert_close(losses["abs_action"], a.abs().mean())


def test_update_steps_each_net_on_its_own_loss_at_the_same_parameters():
    """The critic moves by one Adam step on the critic loss alone (no gradient from the actor loss);
    the actor by one Adam step on -Q + penalty under the critic as it was before this update."""
    batch, actor, actor_t, critic, critic_t = make_update_inputs(seed=2)
    with torch.no_grad():  # targets that differ from the online nets
        for p in (*actor_t.parameters(), *critic_t.parameters()):
            p.add_(0.3 * torch.randn_like(p))
    args = m.Args(action_l2=1.0)
    actor_ref, critic_ref = copy.deepcopy(actor), copy.deepcopy(critic)
    actor_opt, critic_opt = optimizers(actor_ref, critic_ref, args)
    x = torch.cat([batch["obs"], batch["goal"]], -1)
    x_next = torch.cat([batch["obs_next"], batch["goal"]], -1)
    with torch.no_grad():
        q_next = mlp_by_hand(critic_t.net, torch.cat([x_next, torch.tanh(mlp_by_hand(actor_t.net, x_next))], -1))
        y = torch.clamp(batch["reward"] + args.gamma * q_next.squeeze(-1), -1 / (1 - args.gamma), 0)
    critic_loss = ((mlp_by_hand(critic_ref.net, torch.cat([x, batch["action"]], -1)).squeeze(-1) - y) ** 2).mean()
    critic_opt.zero_grad()
    critic_loss.backward()
    a = torch.tanh(mlp_by_hand(actor_ref.net, x))
    frozen = copy.deepcopy(critic_ref)  # the critic before its step
    actor_loss = -mlp_by_hand(frozen.net, torch.cat([x, a], -1)).mean() + args.action_l2 * (a**2).mean()
    actor_opt.zero_grad()
    actor_loss.backward()
    critic_opt.step(), actor_opt.step()

    run_update(batch, actor, actor_t, critic, critic_t, args)
    for got, want in [(actor, actor_ref), (critic, critic_ref)]:
        for p, p_ref in zip(got.parameters(), want.parameters()):
            torch.testing.assert_close(p, p_ref)


def test_update_moves_online_nets_only():
    batch, actor, actor_t, critic, critic_t = make_update_inputs(seed=3)
    online = [p.clone() for p in (*actor.parameters(), *critic.parameters())]
    targets = [p.clone() for p in (*actor_t.parameters(), *critic_t.parameters())]
    losses = run_update(batch, actor, actor_t, critic, critic_t, m.Args())
    assert set(losses) == {"critic_loss", "actor_loss", "mean_q", "abs_action"}
    assert all(torch.isfinite(v) for v in losses.values())
    assert all(not torch.equal(b, a) for b, a in zip(online, (*actor.parameters(), *critic.parameters())))
    assert all(torch.equal(b, a) for b, a in zip(targets, (*actor_t.parameters(), *critic_t.parameters())))
    assert all(p.requires_grad for p in critic.parameters())


def test_critic_regression_on_a_fixed_batch_falls_and_stays_in_range():
    batch, actor, actor_t, critic, critic_t = make_update_inputs(B=64, seed=4)
    args = m.Args()
    actor_opt, critic_opt = optimizers(actor, critic, args)
    first = m.update(batch, actor, actor_t, critic, critic_t, actor_opt, critic_opt, args)
    for _ in range(150):
        last = m.update(batch, actor, actor_t, critic, critic_t, actor_opt, critic_opt, args)
    assert last["critic_loss"] < 0.2 * first["critic_loss"]
    assert -1 / (1 - args.gamma) - 0.5 < last["mean_q"] <= 0.5


def test_explore_action_noise_and_random_actions():
    rng = np.random.default_rng(0)
    n = 20_000
    a = np.full((n, ACT), 0.5, np.float32)
    # no noise, no random actions: the policy's action unchanged
    np.testing.assert_array_equal(m.explore_action(a, 0.0, 0.0, rng), a)
    # random_eps = 1: every action uniform in [-1, 1], whatever the policy said
    u = m.explore_action(a, 0.2, 1.0, rng)
    assert u.dtype == np.float32 and u.min() >= -1.0 and u.max() <= 1.0
    assert abs(u.mean()) < 5 * np.sqrt(1 / 3 / u.size) and abs(u.var() - 1 / 3) < 0.01
    freq = np.histogram(u, bins=10, range=(-1, 1))[0] / u.size
    assert np.all(np.abs(freq - 0.1) < 5 * np.sqrt(0.1 * 0.9 / u.size))
    # Gaussian noise alone: std noise_eps around the action, clipped to [-1, 1]
    g = m.explore_action(a, 0.2, 0.0, rng)
    assert abs((g - 0.5).std() - 0.2) < 0.01 * 0.2 * 5 and g.max() == 1.0
    # random_eps = 0.3: whole rows (one env's action) are replaced with probability 0.3
    r = m.explore_action(a, 0.0, 0.3, rng)
    replaced = np.any(r != 0.5, axis=1)
    assert np.all(np.all(r != 0.5, axis=1) == replaced)
    assert abs(replaced.mean() - 0.3) < 5 * np.sqrt(0.3 * 0.7 / n)


@pytest.fixture(scope="module")
def reach_envs():
    envs = m.make_vec_env("FetchReach-v4", 2, seed=5, stream=0)
    yield envs
    envs.close()


def rollout_with(envs, explore, **overrides):
    torch.manual_seed(6)
    actor = m.Actor(OBS, GOAL, ACT, HIDDEN)
    with torch.no_grad():  # a policy that pushes every action towards tanh(2) = 0.96
        actor.net[-1].bias.fill_(2.0)
    obs_norm, goal_norm = m.Normalizer(OBS), m.Normalizer(GOAL)
    data_rng = np.random.default_rng(7)
    obs_norm.update(data_rng.normal(1.0, 0.1, (100, OBS))), goal_norm.update(data_rng.normal(1.3, 0.1, (100, GOAL)))
    args = m.Args(**overrides)
    episodes, success, first = m.rollout(envs, 50, actor, obs_norm, goal_norm, args, np.random.default_rng(8),
                                         torch.device("cpu"), explore=explore)
    obs, g = episodes["obs"][:, :-1].reshape(-1, OBS), episodes["g"].reshape(-1, GOAL)
    x = np.clip(np.concatenate([(obs - obs_norm.mean) / obs_norm.std, (g - goal_norm.mean) / goal_norm.std], -1), -5, 5)
    with torch.no_grad():
        policy = torch.tanh(mlp_by_hand(actor.net, torch.as_tensor(x, dtype=torch.float32)))
    return episodes, policy.numpy().reshape(2, 50, ACT)


@pytest.mark.parametrize("explore, overrides", [
    (True, {"noise_eps": 0.0, "random_eps": 0.0}),  # collection without noise is the policy
    (False, {"noise_eps": 0.2, "random_eps": 0.3}),  # test episodes ignore the exploration settings
])
def test_rollout_without_noise_stores_the_deterministic_policy(reach_envs, explore, overrides):
    episodes, policy = rollout_with(reach_envs, explore, **overrides)
    assert episodes["actions"].shape == (2, 50, ACT)
    assert policy.min() > 0.5  # the policy's actions are far from a uniform draw's mean
    np.testing.assert_allclose(episodes["actions"], policy, rtol=1e-6, atol=1e-6)


def test_rollout_with_random_eps_one_stores_uniform_actions(reach_envs):
    episodes, policy = rollout_with(reach_envs, True, noise_eps=0.2, random_eps=1.0)
    a = episodes["actions"]
    assert a.min() >= -1.0 and a.max() <= 1.0
    assert abs(a.mean()) < 5 * np.sqrt(1 / 3 / a.size)  # the policy's mean is above 0.5
    assert a.min() < -0.9 and a.max() > 0.9
    assert not np.allclose(a, policy, atol=0.5)
