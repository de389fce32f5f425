"""GCQS-specific pieces: subgoal sampler, KL estimator of Eq. (15), twin critic, one update."""
import copy
import math

import numpy as np
import pytest
import torch

from conftest import load

gcqs = load("gcqs")


def test_subgoal_sampler_all_and_fraction():
    rng = np.random.default_rng(0)
    B, n = 4000, 51
    state = rng.bit_generator.state
    everything = np.ones((B, n), bool)
    np.testing.assert_array_equal(gcqs.sample_subgoals(everything, 1.0, rng), np.broadcast_to(np.arange(n), (B, n)))
    assert rng.bit_generator.state == state  # the default draws nothing
    times = gcqs.sample_subgoals(everything, 0.2, rng)
    K = round(0.2 * n)
    assert times.shape == (B, n) and np.all((times >= 0).sum(1) == K)
    assert np.all((times == np.arange(n)) | (times == -1))  # a time index where drawn
    # each time is chosen with probability K / n: within 5 standard errors
    freq = (times >= 0).mean(0)
    p = K / n
    assert np.all(np.abs(freq - p) < 5 * math.sqrt(p * (1 - p) / B))
    assert np.all((gcqs.sample_subgoals(everything, 1e-6, rng) >= 0).sum(1) == 1)  # at least one subgoal


def test_merge_subgoals_names_components():
    ag = np.zeros((3, 8, 3), np.float32)
    ag[0] = np.arange(8)[:, None]  # all distinct
    ag[1] = [[0, 0, 0]] * 3 + [[1, 0, 0]] * 2 + [[0, 0, 0]] * 3  # rests, moves, comes back
    ag[2] = 0.5
    ag[2, :, 0] += np.array([0, 4, -3, 9, 2, 0, 1, 7]) * 1e-7  # float32 jitter of a resting object
    rep = gcqs.merge_subgoals(ag, 1e-6)
    np.testing.assert_array_equal(rep[0], np.arange(8))
    np.testing.assert_array_equal(rep[1], [0, 0, 0, 3, 3, 0, 0, 0])
    np.testing.assert_array_equal(rep[2], np.zeros(8))
    np.testing.assert_array_equal(gcqs.merge_subgoals(ag, 0.0)[2], [0, 1, 2, 3, 4, 0, 6, 7])  # bit-equal only
    # on random walks: a name is an earlier (or the same) index, names itself, and lies within tol
    rng = np.random.default_rng(1)
    walk = np.cumsum(rng.normal(0, 1e-6, (50, 51, 3)) * (rng.random((50, 51, 1)) < 0.3), axis=1)
    rep = gcqs.merge_subgoals(walk, 2e-6)
    e = np.arange(50)[:, None]
    assert np.all(rep <= np.arange(51)) and np.all(rep[e, rep] == rep)
    assert np.all(np.abs(walk - walk[e, rep]).max(-1) <= 2e-6)
    assert 1 < np.mean([len(np.unique(r)) for r in rep]) < 51


def test_distinct_subgoals_counts():
    names = np.array([[0, 0, 3, 0, 3], [1, 2, 4, 7, 9], [5, 5, 5, 5, 5]])
    row_sample, row_t, log_w = gcqs.distinct_subgoals(names)
    np.testing.assert_array_equal(row_sample, [0, 0, 1, 1, 1, 1, 1, 2])
    np.testing.assert_array_equal(row_t, [0, 3, 1, 2, 4, 7, 9, 5])
    np.testing.assert_allclose(np.exp(log_w), [3 / 5, 2 / 5, 1 / 5, 1 / 5, 1 / 5, 1 / 5, 1 / 5, 1.0], rtol=1e-6)


def test_buffer_names_subgoals_once_and_restores_old_checkpoints():
    ag = prior_case("mixed", B=12, n=51)
    episodes = {"obs": np.zeros((12, 51, 5), np.float32), "ag": ag, "g": np.zeros((12, 50, 3), np.float32),
                "actions": np.zeros((12, 50, 2), np.float32)}
    buffer = gcqs.ReplayBuffer(10 * 50, 50, 5, 3, 2, merge_tol=1e-6)
    buffer.store(episodes)  # 12 into a ring of 10
    np.testing.assert_array_equal(buffer.episodes()["sg_rep"], gcqs.merge_subgoals(buffer.episodes()["ag"], 1e-6))
    state = buffer.state_dict()
    del state["data"]["sg_rep"]  # a checkpoint written before sub-goal names were stored
    restored = gcqs.ReplayBuffer(10 * 50, 50, 5, 3, 2, merge_tol=1e-6)
    restored.load_state_dict(state)
    np.testing.assert_array_equal(restored.data["sg_rep"], buffer.data["sg_rep"])


def test_segment_logsumexp_by_hand():
    values = torch.tensor([0.0, math.log(3.0), -1000.0, 2.0, -2.0, 5.0], requires_grad=True)
    segment = torch.tensor([0, 0, 1, 2, 2, 0])
    got = gcqs.segment_logsumexp(values, segment, 3)
    expected = [math.log(1 + 3 + math.exp(5.0)), -1000.0, math.log(math.exp(2.0) + math.exp(-2.0))]
    torch.testing.assert_close(got, torch.tensor(expected), rtol=1e-6, atol=1e-6)  # -1000: a single term
    got.sum().backward()  # gradient = softmax within each segment
    grad = [1 / (4 + math.exp(5)), 3 / (4 + math.exp(5)), 1.0, 1 / (1 + math.exp(-4)), 1 / (1 + math.exp(4)),
            math.exp(5) / (4 + math.exp(5))]
    torch.testing.assert_close(values.grad, torch.tensor(grad), rtol=1e-5, atol=1e-7)


def plain_prior_log_prob(u, actor_target, obs, subgoals):
    """Eq. (14) as written, the reference: log (1/K) sum_k N(u; mu(s, sg_k), sigma(s, sg_k)) over
    all K subgoals in float32, one forward. u: (B, A), obs: (B, obs_dim), subgoals: (B, K, goal_dim)."""
    B, K = subgoals.shape[:2]
    with torch.no_grad():
        prior_mu, prior_log_std = actor_target(torch.cat([obs.unsqueeze(1).expand(B, K, -1), subgoals], -1))
    log_probs = gcqs.gaussian_log_prob(u.unsqueeze(1), prior_mu, prior_log_std)  # (B, K)
    return torch.logsumexp(log_probs, dim=1) - math.log(K)


def fast_prior_log_prob(u, actor_target, obs, ep_ag, ep_rep, times, dtype, chunk_rows):
    """The script's path: merged components, ragged rows, chunked forward in `dtype`."""
    row_sample, row_t, log_w = gcqs.distinct_subgoals(np.take_along_axis(ep_rep, times, axis=1))
    row_sample = torch.as_tensor(row_sample)
    sg = torch.as_tensor(ep_ag[row_sample.numpy(), row_t])
    mu, log_std = gcqs.prior_forward(actor_target, torch.cat([obs[row_sample], sg], -1), dtype, chunk_rows)
    return gcqs.prior_log_prob(u, mu, log_std, row_sample, torch.as_tensor(log_w)), (mu, log_std, row_sample)


def prior_case(kind, B=300, n=51, seed=0):
    """Episodes' achieved goals (B, n, 3), already normalised: random (no repeats), a resting
    object (many exact repeats) or a mix, with some episodes that have no repeats at all."""
    rng = np.random.default_rng(seed)
    ag = rng.normal(0, 1, (B, n, 3)).astype(np.float32)
    if kind in ("repeats", "mixed"):
        moves = rng.random((B, n)) < (0.05 if kind == "repeats" else 0.5)
        moves[:, 0] = True
        hold = np.maximum.accumulate(np.where(moves, np.arange(n), 0), axis=1)  # last move so far
        ag = np.take_along_axis(ag, hold[..., None], axis=1)
        ag[:5] = rng.normal(0, 1, (5, n, 3))  # episodes with no repeats among them
    return ag


@pytest.mark.parametrize("kind", ["random", "repeats", "mixed"])
@pytest.mark.parametrize("fraction", [1.0, 0.3])
def test_merged_chunked_prior_equals_plain_float32(kind, fraction):
    torch.manual_seed(4)
    ag = prior_case(kind)
    B, n = ag.shape[:2]
    rep = gcqs.merge_subgoals(ag, 1e-6)
    if kind == "random":
        assert np.all(rep == np.arange(n))
    if kind == "repeats":
        assert np.mean(rep == np.arange(n)) < 0.1  # most goals repeat an earlier one
    assert np.all(rep[:5] == np.arange(n))
    actor = gcqs.Actor(25, 3, 4)
    obs, u = torch.randn(B, 25), torch.randn(B, 4)
    times = gcqs.sample_subgoals(np.ones((B, n), bool), fraction, np.random.default_rng(5))
    times = np.sort(times, axis=1)[:, n - (times[0] >= 0).sum():]  # the K drawn ones (K equal for all)
    expected = plain_prior_log_prob(u, actor, obs, torch.as_tensor(np.take_along_axis(ag, times[..., None], 1)))
    got, (_, _, row_sample) = fast_prior_log_prob(u, actor, obs, ag, rep, times, torch.float32, chunk_rows=500)
    assert len(row_sample) > 500  # more than one chunk
    assert (got - expected).abs().max().item() <= 1e-5 * max(1.0, expected.abs().max().item())


def bf16_output_error_sd(actor, x):
    """Standard deviation of the bf16 forward's output error, per row and output, by the
    probabilistic rounding-error model (Higham & Mary 2019): bf16 rounds the inputs, weights,
    biases and every layer's output, each rounding an independent relative error uniform on
    [-u, u] (u = 2^-8, variance u^2/3), products accumulate in float32 (negligible here). For
    h_l = relu(W h_{l-1} + b): var e_l <= W^2 var e_{l-1} + u^2/3 (W^2 h_{l-1}^2 + b^2 + h_l^2),
    relu being 1-Lipschitz. A worst-case bound grows with |W| summed over 256 inputs per layer
    and says nothing after four layers; independent roundings add in quadrature instead."""
    v = 2.0**-16 / 3
    h = x.double()
    var = v * h**2
    layers = [m for m in actor.net if isinstance(m, torch.nn.Linear)]
    for layer in layers:
        W2, b = layer.weight.double() ** 2, layer.bias.double()
        h_new = torch.relu(h @ layer.weight.double().T + b)
        var = var @ W2.T + v * (h**2 @ W2.T + b**2 + h_new**2)
        h = h_new
    sds = []
    for head in (actor.mu, actor.log_std):
        W2, b = head.weight.double() ** 2, head.bias.double()
        out = h @ head.weight.double().T + b
        sds.append(torch.sqrt(var @ W2.T + v * (h**2 @ W2.T + b**2 + out**2)))
    return sds  # clamp of log_std is 1-Lipschitz


def test_bf16_prior_within_derived_bound_and_kl_close_to_float32():
    """The bf16 prior log-density differs from float32 by no more than its components' bf16
    errors allow. Per output, the error is within 6 standard deviations of the rounding model
    (`bf16_output_error_sd`). For one component, |d log N| is then at most the change of
    sum_a (-z^2/2 - log sigma), z = (u - mu)/sigma, with |d mu| <= e_mu and |d log sigma| <= e_s;
    and a log-sum-exp over components with weights p_j = softmax moves by at most
    log sum_j p_j exp(|d l_j|)."""
    if not any(getattr(torch.cpu, c, lambda: False)() for c in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")):
        pytest.skip("no native bf16 on this CPU (the script then uses float32 by default)")
    torch.manual_seed(6)
    ag = prior_case("mixed")
    B, n = ag.shape[:2]
    rep = gcqs.merge_subgoals(ag, 1e-6)
    actor = gcqs.Actor(25, 3, 4)
    with torch.no_grad():  # a trained-looking policy: smaller, varied sigmas
        actor.log_std.bias.add_(-1.5)
    obs, times = torch.randn(B, 25), gcqs.sample_subgoals(np.ones((B, n), bool), 1.0, None)
    mu_q, log_std_q = actor(torch.cat([obs, torch.randn(B, 3)], -1))
    u = (mu_q + log_std_q.exp() * torch.randn(B, 4)).detach()
    f32, (mu32, ls32, row_sample) = fast_prior_log_prob(u, actor, obs, ag, rep, times, torch.float32, 4096)
    bf16, (mu16, ls16, _) = fast_prior_log_prob(u, actor, obs, ag, rep, times, torch.bfloat16, 4096)
    row_t = gcqs.distinct_subgoals(np.take_along_axis(rep, times, axis=1))[1]
    x = torch.cat([obs[row_sample], torch.as_tensor(ag[row_sample.numpy(), row_t])], -1)
    sd_mu, sd_s = bf16_output_error_sd(actor, x)
    e_mu, e_s = 6 * sd_mu, 6 * sd_s
    assert torch.all((mu16 - mu32).abs().double() <= e_mu) and torch.all((ls16 - ls32).abs().double() <= e_s)
    assert (mu16 - mu32).abs().double().max() > 0.5 * sd_mu.median()  # the model is not vacuous
    # per component: worst change of the Gaussian log-density within those bounds
    dist, sigma = (u[row_sample] - mu32).abs().double(), ls32.double().exp()
    z = dist / sigma
    z_hi = (dist + e_mu) / (sigma * torch.exp(-e_s))
    z_lo = torch.clamp(dist - e_mu, min=0) / (sigma * torch.exp(e_s))
    change = (0.5 * torch.maximum(z_hi**2 - z**2, z**2 - z_lo**2) + e_s).sum(-1)  # (R,)
    log_w = fast_log_w(rep, times).double()
    terms = gcqs.gaussian_log_prob(u[row_sample], mu32, ls32).double() + log_w  # (R,)
    bound = gcqs.segment_logsumexp(terms + change, row_sample, B) - gcqs.segment_logsumexp(terms, row_sample, B)
    diff = (bf16 - f32).abs().double()
    assert torch.all(diff <= bound + 1e-5), (diff - bound).max()
    assert diff.max() > 0 and bound.median() < 0.5  # bf16 really ran; the tolerance is well under a nat
    # the KL estimate of Eq. (15) on the same batch, and its gradient, agree with float32's
    kl32 = gcqs.gaussian_log_prob(u, mu_q, log_std_q) - f32
    kl16 = gcqs.gaussian_log_prob(u, mu_q, log_std_q) - bf16
    assert abs(kl16.mean() - kl32.mean()).item() < 2e-3  # nats; beta * this is far below the Q term
    assert torch.quantile((kl16 - kl32).abs(), 0.99).item() < 0.05
    grads = []
    for dtype in (torch.float32, torch.bfloat16):  # d KL / d actor params through u = mu + sigma * eps
        actor.zero_grad()
        eps = torch.randn(B, 4, generator=torch.Generator().manual_seed(7))
        mu_q, log_std_q = actor(torch.cat([obs, torch.randn(B, 3, generator=torch.Generator().manual_seed(8))], -1))
        u = mu_q + log_std_q.exp() * eps
        mu, log_std, _ = fast_prior_log_prob(u, actor, obs, ag, rep, times, dtype, 4096)[1]
        gcqs.kl_estimate(u, mu_q, log_std_q, mu, log_std, row_sample, fast_log_w(rep, times)).mean().backward()
        grads.append(torch.cat([p.grad.flatten() for p in actor.parameters()]))
    cosine = torch.nn.functional.cosine_similarity(grads[0], grads[1], dim=0).item()
    assert cosine > 0.99, cosine


def fast_log_w(rep, times):
    return torch.as_tensor(gcqs.distinct_subgoals(np.take_along_axis(rep, times, axis=1))[2])


def closed_form_kl(mu_p, std_p, mu_q, std_q):
    """KL(N(mu_p, std_p^2) || N(mu_q, std_q^2)) for diagonal Gaussians, summed over dims."""
    return (torch.log(std_q / std_p) + (std_p**2 + (mu_p - mu_q) ** 2) / (2 * std_q**2) - 0.5).sum(-1)


def test_kl_estimate_matches_closed_form_with_one_component():
    torch.manual_seed(0)
    A, n = 4, 400_000
    mu, log_std = torch.tensor([0.3, -1.0, 0.0, 2.0]), torch.tensor([-0.5, 0.2, 0.0, -1.0])
    prior_mu, prior_log_std = torch.tensor([0.0, -0.5, 1.0, 1.5]), torch.tensor([0.0, 0.0, -0.3, -0.5])
    u = mu + log_std.exp() * torch.randn(n, A)
    est = gcqs.kl_estimate(u, mu.expand(n, A), log_std.expand(n, A), prior_mu.expand(n, A),
                           prior_log_std.expand(n, A), torch.arange(n), torch.zeros(n)).double()
    exact = closed_form_kl(mu, log_std.exp(), prior_mu, prior_log_std.exp()).item()
    se = est.std().item() / math.sqrt(n)
    assert abs(est.mean().item() - exact) < 5 * se, (est.mean().item(), exact, se)


def test_prior_log_prob_is_log_mixture_density():
    torch.manual_seed(1)
    B, K, A = 64, 51, 4
    u = torch.randn(B, A)
    prior_mu, prior_log_std = torch.randn(B, K, A), 0.3 * torch.randn(B, K, A)
    rows = torch.arange(B).repeat_interleave(K)
    got = gcqs.prior_log_prob(u, prior_mu.reshape(B * K, A), prior_log_std.reshape(B * K, A), rows,
                              torch.full((B * K,), -math.log(K)))
    dens = torch.distributions.Normal(prior_mu.double(), prior_log_std.double().exp())
    expected = dens.log_prob(u.double().unsqueeze(1)).sum(-1).exp().mean(1).log()
    torch.testing.assert_close(got.double(), expected, rtol=1e-4, atol=1e-4)
    # one component of weight 1 is that component's density
    one = gcqs.prior_log_prob(u, prior_mu[:, 0], prior_log_std[:, 0], torch.arange(B), torch.zeros(B))
    torch.testing.assert_close(one, gcqs.gaussian_log_prob(u, prior_mu[:, 0], prior_log_std[:, 0]))


def test_kl_estimate_with_prior_eps_is_log_of_density_plus_eps_and_bounded():
    """--prior-eps: KL = log pi(u) - log(p(u) + eps) (the public code's form); far from every subgoal's mode it
    stays at log pi(u) - log eps and the prior no longer pulls on u, where the exact KL grows without bound."""
    torch.manual_seed(3)
    B, K, A, eps = 32, 8, 4, 1e-16
    mu, log_std = torch.randn(B, A), torch.full((B, A), -1.0)
    u = mu + log_std.exp() * torch.randn(B, A)
    prior_mu, prior_log_std = torch.randn(B, K, A), torch.full((B, K, A), -1.0)
    rows, log_w = torch.arange(B).repeat_interleave(K), torch.full((B * K,), -math.log(K))
    args = (prior_mu.reshape(B * K, A), prior_log_std.reshape(B * K, A), rows, log_w)
    got = gcqs.kl_estimate(u, mu, log_std, *args, eps=eps).double()
    dens = torch.distributions.Normal(prior_mu.double(), prior_log_std.double().exp())
    p = dens.log_prob(u.double().unsqueeze(1)).sum(-1).exp().mean(1)
    expected = gcqs.gaussian_log_prob(u, mu, log_std).double() - torch.log(p + eps)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-4)
    assert torch.equal(gcqs.kl_estimate(u, mu, log_std, *args, eps=0.0), gcqs.kl_estimate(u, mu, log_std, *args))
    # narrow components (sigma e^-5) all 1 away from u in each of 4 dims: log p = -2 e^10 + 16.3, about -4.4e4
    far_mu = (u.detach().unsqueeze(1) + 1.0).expand(B, K, A).reshape(B * K, A)
    narrow = torch.full((B * K, A), -5.0)
    for e, bound in ((eps, True), (0.0, False)):
        u_leaf = u.detach().clone().requires_grad_(True)
        kl = gcqs.kl_estimate(u_leaf, mu, log_std, far_mu, narrow, rows, log_w, eps=e)
        kl.sum().backward()
        log_pi = gcqs.gaussian_log_prob(u_leaf, mu, log_std).detach()
        if bound:
            torch.testing.assert_close(kl.detach(), log_pi - math.log(eps), rtol=0, atol=1e-3)
            # only log pi(u)'s own gradient is left: (mu - u) / sigma^2
            torch.testing.assert_close(u_leaf.grad, (mu - u_leaf.detach()) / log_std.exp() ** 2, rtol=0, atol=1e-3)
        else:
            assert (kl.detach() - log_pi > 4e4).all()
            assert (u_leaf.grad.abs() > 1e3).all()  # the exact prior's pull: 1 / sigma^2 = e^10 per dim


@pytest.mark.parametrize("act_dim, saturated", [(4, False), (20, True)])
def test_kl_with_prior_eps_rewards_a_wider_policy_once_the_prior_density_is_under_eps(act_dim, saturated):
    """The same prior, 2 sigma off the policy's mean in every dimension at the floor's sigma e^-0.5: at
    u = mu + sigma z, log p = A (0.5 - 0.919) - |z - 2|^2 / 2, about -12 in 4 action dims (Fetch) and -58 in 20
    (the Hand tasks), against log 1e-16 = -36.8. Under eps the KL is log pi(u) - log eps: the prior no longer
    pulls mu, and the gradient on the policy's log-std is -1 in every dimension whatever z, so descent widens
    sigma each step with no bound but the log-std clamp."""
    B, eps = 256, 1e-16
    torch.manual_seed(4)
    mu = torch.zeros(B, act_dim, requires_grad=True)
    log_std = torch.full((B, act_dim), -0.5, requires_grad=True)
    u = mu + log_std.exp() * torch.randn(B, act_dim)
    prior_mu, prior_log_std = torch.full((B, act_dim), 2.0 * math.exp(-0.5)), torch.full((B, act_dim), -0.5)
    rows, log_w = torch.arange(B), torch.zeros(B)
    log_p = gcqs.prior_log_prob(u, prior_mu, prior_log_std, rows, log_w).detach()
    kl = gcqs.kl_estimate(u, mu, log_std, prior_mu, prior_log_std, rows, log_w, eps=eps)
    grad_mu, grad_log_std = torch.autograd.grad(kl.sum(), [mu, log_std])
    under = log_p < math.log(eps) - 3  # where eps outweighs p by e^3 and more
    if saturated:
        assert under.float().mean() > 0.9
        log_pi = gcqs.gaussian_log_prob(u, mu, log_std).detach()
        torch.testing.assert_close(kl.detach()[under], log_pi[under] - math.log(eps), rtol=0, atol=0.06)
        assert grad_mu[under].abs().max() < 0.2  # no pull toward the prior left (e^-3 of it at most)
        torch.testing.assert_close(grad_log_std[under], torch.full_like(grad_log_std[under], -1.0), rtol=0, atol=0.2)
    else:  # the prior holds: descent pulls mu toward it by (mu_j - u) / sigma_j^2, 2 / sigma_j = 3.3 on average
        assert (log_p > math.log(eps) + 3).all()
        assert -grad_mu.mean() == pytest.approx(2.0 / math.exp(-0.5), rel=0.1)


def test_twin_critic_one_pass_equals_separate_heads():
    torch.manual_seed(2)
    critic = gcqs.Critic(10, 3, 4, hidden_dim=32)
    x, a = torch.randn(16, 13), torch.rand(16, 4) * 2 - 1
    q = critic(x, a)
    assert q.shape == (2, 16)
    for k in range(2):
        h = torch.cat([x, a], -1)
        for i, layer in enumerate(l for l in critic.net if isinstance(l, gcqs.EnsembleLinear)):
            h = h @ layer.weight[k] + layer.bias[k]
            if i < 3:
                h = torch.relu(h)
        torch.testing.assert_close(q[k], h.squeeze(-1))
    assert not torch.allclose(q[0], q[1])  # independent heads


def make_update_inputs(B=64, K=51, seed=3):
    torch.manual_seed(seed)
    batch = {"obs": torch.randn(B, 10), "obs_next": torch.randn(B, 10), "goal": torch.randn(B, 3),
             "desired_goal": torch.randn(B, 3), "action": torch.rand(B, 4) * 2 - 1,
             "reward": -(torch.rand(B) < 0.7).float()}
    actor, critic = gcqs.Actor(10, 3, 4, 64), gcqs.Critic(10, 3, 4, 64)
    actor_t, critic_t = gcqs.Actor(10, 3, 4, 64), gcqs.Critic(10, 3, 4, 64)
    actor_t.load_state_dict(actor.state_dict()), critic_t.load_state_dict(critic.state_dict())
    opts = torch.optim.Adam(actor.parameters(), 1e-3), torch.optim.Adam(critic.parameters(), 1e-3)
    subgoals = {"row_sample": torch.arange(B).repeat_interleave(K), "subgoal": torch.randn(B * K, 3),
                "log_weight": torch.full((B * K,), -math.log(K)), "has_prior": torch.ones(B, dtype=torch.bool)}
    return batch, subgoals, actor, actor_t, critic, critic_t, opts


@pytest.mark.parametrize("beta", [0.0, 0.2])
def test_update_moves_online_nets_only(beta):
    batch, subgoals, actor, actor_t, critic, critic_t, (actor_opt, critic_opt) = make_update_inputs()
    before = [p.clone() for p in (*actor.parameters(), *critic.parameters(), *actor_t.parameters())]
    args = gcqs.Args(beta=beta)
    losses = gcqs.update(batch, subgoals, actor, actor_t, critic, critic_t, actor_opt, critic_opt, args)
    assert all(torch.isfinite(v) for k, v in losses.items() if k != "prior_log_std")
    # the prior's log-std before any floor: the target actor's mean log-std at the subgoals; none at beta 0
    if beta == 0:
        assert torch.isnan(losses["prior_log_std"])
    else:
        x_sg = torch.cat([batch["obs"][subgoals["row_sample"]], subgoals["subgoal"]], -1)
        torch.testing.assert_close(losses["prior_log_std"], actor_t(x_sg)[1].mean().detach())
    n_online = len(list(actor.parameters())) + len(list(critic.parameters()))
    after = [*actor.parameters(), *critic.parameters(), *actor_t.parameters()]
    assert all(not torch.equal(b, a) for b, a in zip(before[:n_online], after[:n_online]))
    assert all(torch.equal(b, a) for b, a in zip(before[n_online:], after[n_online:]))
    assert all(p.requires_grad for p in critic.parameters())
    if beta == 0:
        assert losses["kl"].item() == 0.0
    else:
        assert losses["kl"].item() != 0.0


def test_prior_min_log_std_floors_the_priors_spread_in_the_kl_step():
    """--prior-min-log-std: the subgoal step's KL against a prior of narrow components (log-std -5) floored at -1 is
    the KL against the same components at log-std -1 (same draws, critic held still so that only the prior differs);
    a floor below the components' spread (-20) changes nothing, bit for bit; the floor lowers the KL by orders."""

    def step(target_log_std, floor):
        batch, subgoals, actor, actor_t, critic, critic_t, _ = make_update_inputs()
        with torch.no_grad():
            actor_t.log_std.weight.zero_(), actor_t.log_std.bias.fill_(target_log_std)
        actor_opt = torch.optim.Adam(actor.parameters(), lr=1e-3)
        critic_opt = torch.optim.Adam(critic.parameters(), lr=0.0)  # the critic step moves nothing
        torch.manual_seed(7)
        losses = gcqs.update(batch, subgoals, actor, actor_t, critic, critic_t, actor_opt, critic_opt,
                             gcqs.Args(beta=0.2, prior_eps=0.0, prior_min_log_std=floor))
        return losses, [p.detach().clone() for p in actor.parameters()]

    (exact, exact_actor), (floored, floored_actor) = step(-5.0, None), step(-5.0, -1.0)
    (wide, wide_actor), (no_op, no_op_actor) = step(-1.0, None), step(-5.0, -20.0)
    torch.testing.assert_close(floored["kl"], wide["kl"], rtol=1e-6, atol=1e-6)
    assert all(torch.allclose(a, b, atol=1e-7) for a, b in zip(floored_actor, wide_actor))
    assert all(torch.equal(no_op[k], exact[k]) for k in exact) and all(
        torch.equal(a, b) for a, b in zip(no_op_actor, exact_actor))
    assert exact["kl"] > 100 * floored["kl"].abs() and exact["kl"] > 1e3


def test_critic_target_is_clipped_and_loss_falls():
    """The critic alone, regressed on a fixed batch, drives the Eq. (6) loss down; Q stays in the
    clipped range [-1/(1-gamma), 0] that the target lives in."""
    batch, subgoals, actor, actor_t, critic, critic_t, (actor_opt, critic_opt) = make_update_inputs()
    args = gcqs.Args(beta=0.2)
    first = gcqs.update(batch, subgoals, actor, actor_t, critic, critic_t, actor_opt, critic_opt, args)
    for _ in range(150):
        last = gcqs.update(batch, subgoals, actor, actor_t, critic, critic_t, actor_opt, critic_opt, args)
    assert last["critic_loss"] < 0.2 * first["critic_loss"]
    assert -1 / (1 - args.gamma) - 0.5 < last["mean_q"] <= 0.5


@pytest.mark.parametrize("bc_action", ["sample", "mean"])
def test_bc_on_a_sampled_action_shrinks_sigma_and_on_the_mean_leaves_it(bc_action):
    """With Q flat (last critic layer zeroed, critic frozen) and beta = 0, only Eq. (12)'s BC term
    moves the actor. On a sampled action its squared error carries sigma^2 and drives log-std down;
    on the mean action tanh(mu) the log-std head gets no gradient at all and stays bit for bit."""
    batch, subgoals, actor, actor_t, critic, critic_t, _ = make_update_inputs()
    with torch.no_grad():
        for net in (critic, critic_t):
            net.net[-1].weight.zero_(), net.net[-1].bias.zero_()
    actor_opt = torch.optim.Adam(actor.parameters(), lr=1e-3)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=0.0)
    x = torch.cat([batch["obs"], batch["goal"]], -1)
    args = gcqs.Args(beta=0.0, bc_action=bc_action)
    log_std_head = [p.clone() for p in actor.log_std.parameters()]
    before = actor(x)[1].mean().item()
    for _ in range(100):
        gcqs.update(batch, subgoals, actor, actor_t, critic, critic_t, actor_opt, critic_opt, args)
    after = actor(x)[1].mean().item()
    if bc_action == "sample":
        assert after < before - 0.5, (before, after)
    else:
        assert all(torch.equal(b, p) for b, p in zip(log_std_head, actor.log_std.parameters()))


class SpreadTwinQ(torch.nn.Module):
    """A target critic whose two heads differ and spread far past [-1/(1-gamma), 0]: (n_heads, B)."""

    def forward(self, x, a):
        return torch.stack([100 * x[:, 0] + a.sum(-1), 100 * x[:, 1] - a.sum(-1)])


def reference_update(batch, subgoal_lists, actor, actor_t, critic, critic_t, args, noise, lr):
    """Algorithm 1, lines 9-13, written out plainly with one SGD step per loss: each sample's K subgoals
    as a list (repeats kept), Eq. (14) as log (1/K) sum_k N(u; mu_k, sigma_k) by torch.distributions,
    the floors as the flags' help says. `noise`: the three standard-normal draws `update` makes."""
    def sgd(loss, net):
        grads = torch.autograd.grad(loss, list(net.parameters()))
        with torch.no_grad():
            for p, g in zip(net.parameters(), grads):
                p -= lr * g

    def gauss(mu, log_std):
        return torch.distributions.Independent(torch.distributions.Normal(mu, log_std.exp()), 1)

    s, g_rel, g, a, r = batch["obs"], batch["goal"], batch["desired_goal"], batch["action"], batch["reward"]
    # line 9: y = clip(r + gamma min(Q'_1, Q'_2)(s', a', g'), -1/(1-gamma), 0), a' ~ pi'(s', g')
    with torch.no_grad():
        mu_n, log_std_n = actor_t(torch.cat([batch["obs_next"], g_rel], -1))
        a_next = torch.tanh(mu_n + log_std_n.exp() * noise[0])
        q1, q2 = critic_t(torch.cat([batch["obs_next"], g_rel], -1), a_next)
        y = (r + args.gamma * torch.minimum(q1, q2)).clamp(-1 / (1 - args.gamma), 0)
    q1, q2 = critic(torch.cat([s, g_rel], -1), a)
    sgd(0.5 * ((q1 - y) ** 2).mean() + 0.5 * ((q2 - y) ** 2).mean(), critic)
    # line 11, Eq. (12): BC to the buffer's action at g' minus min Q at a sampled action
    mu, log_std = actor(torch.cat([s, g_rel], -1))
    a_pi = torch.tanh(mu + log_std.exp() * noise[1])
    q1, q2 = critic(torch.cat([s, g_rel], -1), a_pi)
    sgd(((torch.tanh(mu) - a) ** 2).mean() - torch.minimum(q1, q2).mean(), actor)
    # line 13, Eqs. (14)-(15): beta KL(pi(.|s,g) || prior) - min Q at g
    mu, log_std = actor(torch.cat([s, g], -1))
    u = mu + log_std.exp() * noise[2]
    kls = []
    for i, subgoal in enumerate(subgoal_lists):
        with torch.no_grad():
            mu_k, log_std_k = actor_t(torch.cat([s[i].expand(len(subgoal), -1), subgoal], -1))
        if args.prior_min_log_std is not None:
            log_std_k = log_std_k.clamp(min=args.prior_min_log_std)
        log_p_k = gauss(mu_k.double(), log_std_k.double()).log_prob(u[i].double())  # (K,)
        log_density = torch.logsumexp(log_p_k, 0) - math.log(len(subgoal))
        if args.prior_eps > 0:  # log(p + eps)
            log_density = torch.logaddexp(log_density, torch.tensor(math.log(args.prior_eps), dtype=torch.float64))
        kls.append(gauss(mu[i], log_std[i]).log_prob(u[i]).double() - log_density)
    q1, q2 = critic(torch.cat([s, g], -1), torch.tanh(u))
    sgd((args.beta * torch.stack(kls).float() - torch.minimum(q1, q2)).mean(), actor)
    return torch.stack(kls).float(), y


@pytest.mark.parametrize("script", ["gcqs", "antmaze_gcqs"])
@pytest.mark.parametrize("prior_eps,prior_min_log_std", [(0.0, None), (1e-16, None), (0.0, -0.5), (1e-16, -0.5)])
def test_update_equals_algorithm_1_written_out(script, prior_eps, prior_min_log_std):
    """One `update` against `reference_update`: the three parameter steps agree, with each floor on and off.
    The case is built so that each piece bites: the TD target is clipped at both ends, the twin heads differ,
    samples repeat subgoals (count weights), the prior's log-std (-3) lies below the floor (-0.5), and without
    the floor its density at u is far below eps (so eps sets the KL)."""
    module = load(script)
    torch.manual_seed(11)
    B, A, K = 16, 4, 5
    batch = {"obs": torch.randn(B, 10), "obs_next": torch.randn(B, 10), "goal": torch.randn(B, 3),
             "desired_goal": torch.randn(B, 3), "action": torch.rand(B, A) * 2 - 1,
             "reward": -(torch.arange(B) % 2).float()}
    actor, critic = module.Actor(10, 3, A, 32), module.Critic(10, 3, A, 32)
    actor_t, critic_t = module.Actor(10, 3, A, 32), SpreadTwinQ()
    with torch.no_grad():
        actor_t.log_std.weight.zero_(), actor_t.log_std.bias.fill_(-3.0)  # narrow prior components
    # each sample's K subgoals: 2-3 distinct ones, repeated; the rows `update` takes, one per distinct subgoal
    pool = torch.randn(B, 3, 3)
    picks = [torch.tensor([0, 0, 1, 2, 2]), torch.tensor([1, 1, 1, 0, 0])] * (B // 2)
    subgoal_lists = [pool[i, picks[i]] for i in range(B)]
    rows = [(i, j, (picks[i] == j).sum().item()) for i in range(B) for j in picks[i].unique().tolist()]
    subgoals = {"row_sample": torch.tensor([i for i, _, _ in rows]),
                "subgoal": torch.stack([pool[i, j] for i, j, _ in rows]),
                "log_weight": torch.tensor([math.log(c / K) for _, _, c in rows]),
                "has_prior": torch.ones(B, dtype=torch.bool)}
    args = module.Args(beta=0.2, prior_eps=prior_eps, prior_min_log_std=prior_min_log_std)
    lr = 1e-2
    ref_nets = [copy.deepcopy(net) for net in (actor, actor_t, critic, critic_t)]

    torch.manual_seed(5)
    noise = [torch.randn(B, A) for _ in range(3)]  # the draws of `update`, in its order
    torch.manual_seed(5)
    losses = module.update(batch, subgoals, actor, actor_t, critic, critic_t, torch.optim.SGD(actor.parameters(), lr),
                           torch.optim.SGD(critic.parameters(), lr), args, prior_dtype=torch.float32)
    ref_kl, y = reference_update(batch, subgoal_lists, *ref_nets, args, noise, lr)

    assert (y == 0).any() and (y == -1 / (1 - args.gamma)).any(), y  # the case is what the docstring says
    torch.testing.assert_close(losses["kl"], ref_kl.mean(), rtol=1e-4, atol=1e-4)
    if prior_min_log_std is None:
        # narrow components: the exact density at u is below 1e-16 at every sample; eps caps the KL there
        assert ref_kl.max() < -math.log(1e-16) if prior_eps else ref_kl.min() > -math.log(1e-16) + 5
    for net, ref in zip((actor, actor_t, critic, critic_t), ref_nets):
        for (name, p), p_ref in zip(net.named_parameters(), ref.parameters()):
            torch.testing.assert_close(p, p_ref, rtol=1e-4, atol=1e-5, msg=f"{type(net).__name__}.{name}")
