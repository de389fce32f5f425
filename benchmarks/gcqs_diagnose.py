"""What drives the GCQS policy on a stored buffer of a Fetch or Hand task (a diagnosis, not a test). Docs: README.md, "Results".

Reads a `checkpoint.pt` of `gcqs.py` (or of `ddpg_her.py`, for comparison) and, on a minibatch drawn
from its own replay buffer the way training draws it, reports:
- the policy at relabelled goals g' and at desired goals g: mean log-std, |tanh(mu)|, and for gcqs
  min_k Q_k at its mean action tanh(mu) and at the zero action;
- for gcqs, the two forces on mu in Algorithm 1's step 2 (Eq. 15) at the desired goal, per sample
  and action dimension: the gradient of beta * KL (to the subgoal prior of Eq. 14) and of -Q; and
  how far mu(s, g) sits from the prior's components, in units of the prior's sigma (the KL and the
  sigma as the run's update took them, with its `--prior-eps` and `--prior-min-log-std`); the share of
  samples whose prior density is under `--prior-eps` (there the KL reads log pi(u) - log eps, and its
  descent widens sigma instead of pulling mu), and the signed mean gradient of each term on log-std;
- for ddpg_her, the gradient of -Q and of the action-L2 term on the actor's output;
- for wgcsl, |pi(s, g)| at relabelled and at desired goals, and on a policy minibatch (every goal relabelled, as training draws it): the advantage,
  the weight and the share above the BAW percentile, split by whether the object moves between t
  and the relabelled goal's step (`moving`) or not (`static`), and the share of the total policy
  weight that the moving samples carry; and Q at (s, pi(s, g'), g') against the value the
  relabelled reward implies when the object stays put (1 / (1 - gamma), 0 / 1 rewards);
- with `--test-episodes N`, N deterministic test episodes (the scripts' test env stream): success
  by push distance |g - object start| and by gripper-to-object start distance, and for the
  failures the share in which the object moved, the closest the gripper came to the object and
  how far the gripper went;
- along the gripper-to-object direction, on buffer states where the gripper is away from the
  object (> `--near` m) and the object away from the desired goal (> `--near` m), split by whether the
  sample's episode moved its object: how fast the policy at g heads for the object; for gcqs, how
  fast the subgoal prior heads for it and which way each force of step 2 pulls mu (the descent
  directions of beta * KL and of -Q, averaged over `--noise-draws` draws of u); for ddpg_her, the
  descent direction of -Q;
- the share of stored episodes in which the object moved (achieved goal at T vs 0 by more than
  `--moved-tol`), overall, in the first and in the last 1000 episodes.
The gripper and object figures need FetchPush's observation (FetchPush, FetchSlide, FetchPickAndPlace).
On the other tasks (FetchReach, HandReach, the HandManipulate tasks) they give way to goal distances in
the task's own measure (metres; on the HandManipulate tasks also the rotation in radians): how far the
stored episodes' achieved goal travels, and with `--test-episodes`, the test episodes' distance to the
desired goal at the start, at the end and at its closest, beside the same test goals under zero actions.

python benchmarks/gcqs_diagnose.py runs/FetchPush-v4__gcqs__1__.../checkpoint.pt --out diag.json
python benchmarks/gcqs_diagnose.py runs/HandReach-v3__gcqs__1__.../checkpoint.pt --test-episodes 100
"""
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import ddpg_her  # noqa: E402
import gcqs  # noqa: E402
import wgcsl  # noqa: E402


@dataclass
class Args:
    checkpoint: tyro.conf.Positional[str]
    """a `checkpoint.pt` of gcqs.py, ddpg_her.py or wgcsl.py (it holds the replay buffer)"""
    batch_size: int = 1024
    """transitions drawn from the buffer (relabelled as in training)"""
    moved_tol: float = 0.01
    """an episode moved its object when its achieved goal changed by more than this (metres)"""
    seed: int = 0
    """seed of the minibatch draw and of the sampled actions"""
    test_episodes: int = 0
    """if > 0, also run this many deterministic test episodes and break their success down"""
    near: float = 0.05
    """the gripper is at the object, and the object at its goal, within this distance (metres)"""
    noise_draws: int = 16
    """draws of u ~ pi(.|s, g) averaged in the approach forces of step 2"""
    beta: Optional[float] = None
    """beta of the step-2 figures (default: the run's own; set it to see the KL a `--beta 0` run would feel)"""
    out: Optional[str] = None
    """also write the figures to this JSON file"""


def step2_kl(u, mu, log_std, prior_mu, prior_log_std, row_sample, row_log_weight, run_args):
    """Eq. (15)'s KL as the run's `gcqs.update` took it: the prior's log-std floored at `--prior-min-log-std` and
    its density at `--prior-eps` (runs from before the flags: neither). Returns the KL and the floored log-std."""
    floor = run_args.get("prior_min_log_std")
    if floor is not None:
        prior_log_std = prior_log_std.clamp(min=floor)
    kl = gcqs.kl_estimate(u, mu, log_std, prior_mu, prior_log_std, row_sample, row_log_weight,
                          run_args.get("prior_eps", 0.0))
    return kl, prior_log_std


def prior_under_eps(u, prior_mu, prior_log_std, row_sample, row_log_weight, run_args):
    """The prior's exact log density at u (floored log-std as the KL takes it), and where it is under the run's
    `--prior-eps`: there log(p + eps) ~ log eps, the KL is log pi(u) - log eps, and its descent widens sigma."""
    eps = run_args.get("prior_eps", 0.0)
    with torch.no_grad():
        log_prior = gcqs.prior_log_prob(u, prior_mu, prior_log_std, row_sample, row_log_weight)
    return log_prior, (log_prior < math.log(eps)) if eps > 0 else torch.zeros_like(log_prior, dtype=torch.bool)


def quantiles(x):
    x = x.detach().flatten().float()
    return {"mean": x.mean().item(), "median": x.median().item(), "p10": x.quantile(0.1).item(),
            "p90": x.quantile(0.9).item()}


def bins_of(values, success, edges):
    """Success rate per bin [lo, hi) of `values` (metres)."""
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        k = (values >= lo) & (values < hi)
        out.append({"from": lo, "to": hi, "n": int(k.sum()), "success_rate": float(success[k].mean()) if k.any() else None})
    return out


def object_task(env_id):
    """FetchPush, FetchSlide, FetchPickAndPlace: obs[:3] gripper, obs[3:6] object, obs[6:9] object - gripper."""
    return env_id.split("-")[0] in ("FetchPush", "FetchSlide", "FetchPickAndPlace")


def goal_distances(env, goal_a, goal_b):
    """The task's own distances between goals (..., goal_dim) -> name: (...): position and rotation
    (radians) on the HandManipulate tasks, one Euclidean norm on Fetch and HandReach (its 15 numbers:
    five fingertips). Each name comes with the threshold below which the task counts success."""
    task = env.unwrapped
    if hasattr(task, "_goal_distance"):  # HandManipulate*: (pos, quat) goals
        # its quaternion product takes (n, 4) at most: flatten the leading dimensions and restore them after
        lead, dim = goal_a.shape[:-1], goal_a.shape[-1]
        position, rotation = task._goal_distance(np.reshape(goal_a, (-1, dim)), np.reshape(goal_b, (-1, dim)))
        return {"position": (np.reshape(position, lead), task.distance_threshold),
                "rotation": (np.reshape(rotation, lead), task.rotation_threshold)}
    return {"distance": (np.linalg.norm(goal_a - goal_b, axis=-1), task.distance_threshold)}


def run_test_episodes(module, run_args, actor, obs_norm, goal_norm, args, zero=False):
    """`args.test_episodes` deterministic test episodes (`module.rollout` without exploration) on the
    scripts' test stream, or with `zero` the same test goals under zero actions. Returns the episodes
    concatenated (obs, ag, g: (n, T+1 or T, dim)) and success (n,)."""
    run = module.Args(**run_args)
    envs = module.make_vec_env(module.resolve_env_id(run.env_id), 20, run.seed, 1)
    T = envs.envs[0].spec.max_episode_steps
    rng = np.random.default_rng(args.seed)
    if zero:  # an actor whose mean action is 0 everywhere: tanh(0) = 0
        actor = module.Actor(obs_norm.size, goal_norm.size, envs.single_action_space.shape[0], run.hidden_dim)
        for p in actor.parameters():
            torch.nn.init.zeros_(p)
    parts, success = [], []
    for _ in range(-(-args.test_episodes // 20)):
        episodes, s, _ = module.rollout(envs, T, actor, obs_norm, goal_norm, run, rng, torch.device("cpu"), False)
        parts.append(episodes), success.append(s)
    envs.close()
    n = args.test_episodes
    return {k: np.concatenate([e[k] for e in parts])[:n] for k in ("obs", "ag", "g")}, np.concatenate(success)[:n]


def test_breakdown(module, run_args, actor, obs_norm, goal_norm, args):
    """Test episodes, their success split by push distance and by the gripper's start distance to the
    object, and what the failures did (FetchPush's observation)."""
    episodes, success = run_test_episodes(module, run_args, actor, obs_norm, goal_norm, args)
    n = len(success)
    start, end, goal = episodes["ag"][:, 0], episodes["ag"][:, -1], episodes["g"][:, 0]
    gripper = episodes["obs"][:, :, :3]  # grip_pos: obs[:3], (n, T+1, 3)
    push = np.linalg.norm(goal - start, axis=-1)
    reach = np.linalg.norm(gripper[:, 0] - start, axis=-1)
    closest = np.linalg.norm(gripper - start[:, None], axis=-1).min(1)
    fail = success == 0
    edges = [0.0, 0.05, 0.1, 0.15, 1.0]
    report = {"n": n, "success_rate": float(success.mean()),
              "by_push_distance": bins_of(push, success, edges),
              "by_gripper_to_object_distance": bins_of(reach, success, edges)}
    if fail.any():
        report["failures"] = {
            "n": int(fail.sum()),
            "object_moved": float((np.abs(end - start).max(-1) > args.moved_tol)[fail].mean()),
            "closest_gripper_to_object_median": float(np.median(closest[fail])),
            "gripper_start_to_object_median": float(np.median(reach[fail])),
            "gripper_travel_median": float(np.median(np.linalg.norm(gripper[fail, -1] - gripper[fail, 0], axis=-1))),
        }
    report["successes_closest_gripper_to_object_median"] = float(np.median(closest[~fail])) if (~fail).any() else None
    return report


def distance_report(env, ag, g):
    """Episodes' achieved goals ag (n, T+1, dim) against their desired goal g (n, dim), per distance of
    `goal_distances`: at the start, at the end, at the closest step; the share of episodes that end
    nearer than they started, and that end within the task's threshold."""
    out = {}
    for name, (d, threshold) in goal_distances(env, ag, np.broadcast_to(g[:, None], ag.shape)).items():
        out[name] = {"threshold": float(threshold), "start": quantiles(torch.as_tensor(d[:, 0])),
                     "end": quantiles(torch.as_tensor(d[:, -1])), "closest": quantiles(torch.as_tensor(d.min(1))),
                     "ends_nearer_than_start": float((d[:, -1] < d[:, 0]).mean()),
                     "ends_within_threshold": float((d[:, -1] < threshold).mean())}
    return out


def test_distances(env, module, run_args, actor, obs_norm, goal_norm, args):
    """Test episodes of the policy and of zero actions on the same test goals, by goal distance."""
    report = {}
    for name, zero in (("policy", False), ("zero_action", True)):
        episodes, success = run_test_episodes(module, run_args, actor, obs_norm, goal_norm, args, zero)
        report[name] = {"n": len(success), "success_rate": float(success.mean()),
                        **distance_report(env, episodes["ag"], episodes["g"][:, 0])}
    return report


def approach_mask(sample, moved_ep, near):
    """Buffer states where the gripper must still reach the object: the gripper more than `near`
    from the object and the object more than `near` from the desired goal. FetchPush observation:
    obs[3:6] object position, obs[6:9] object minus gripper position. Returns the unit direction
    gripper -> object (B, 3) and named masks."""
    rel = sample["obs"][:, 6:9]
    far = (np.linalg.norm(rel, axis=-1) > near) & (np.linalg.norm(sample["desired_goal"] - sample["obs"][:, 3:6], axis=-1) > near)
    moved = moved_ep[sample["ep"]]
    direction = rel / np.maximum(np.linalg.norm(rel, axis=-1, keepdims=True), 1e-9)
    return direction, {"approach": far, "approach_object_moved_in_episode": far & moved,
                       "approach_object_static_in_episode": far & ~moved}


def along(vectors, direction, masks):
    """Per mask: the component of vectors[:, :3] along `direction`, its median, its mean, the share
    of samples in which it is positive, and its sum over the samples (one optimiser step's view)."""
    v = (np.asarray(vectors)[:, :3] * direction).sum(-1)
    out = {}
    for name, m in masks.items():
        out[name] = None if not m.any() else {
            "n": int(m.sum()), "median": float(np.median(v[m])), "mean": float(v[m].mean()),
            "positive_share": float((v[m] > 0).mean()), "sum": float(v[m].sum())}
    return out


def diagnose(ckpt, args):
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    run_args = ckpt["args"]
    script = ckpt["script"]
    env = gcqs.make_env(gcqs.resolve_env_id(run_args["env_id"]))()
    compute_reward = env.unwrapped.compute_reward
    T = env.spec.max_episode_steps
    space = env.observation_space
    obs_dim, goal_dim = space["observation"].shape[0], space["desired_goal"].shape[0]
    act_dim = env.action_space.shape[0]
    fetch_object = object_task(run_args["env_id"])
    module = {"gcqs": gcqs, "ddpg_her": ddpg_her, "wgcsl": wgcsl}[script]
    if script == "gcqs":
        buffer = gcqs.ReplayBuffer(run_args["buffer_size"], T, obs_dim, goal_dim, act_dim, run_args["subgoal_merge_tol"])
    else:
        buffer = module.ReplayBuffer(run_args["buffer_size"], T, obs_dim, goal_dim, act_dim)
    buffer.load_state_dict(ckpt["buffer"])
    obs_norm, goal_norm = module.Normalizer(obs_dim), module.Normalizer(goal_dim)
    obs_norm.load_state_dict(ckpt["obs_norm"])
    goal_norm.load_state_dict(ckpt["goal_norm"])
    actor = module.Actor(obs_dim, goal_dim, act_dim, run_args["hidden_dim"])
    critic = module.Critic(obs_dim, goal_dim, act_dim, run_args["hidden_dim"])
    actor.load_state_dict(ckpt["actor"])
    critic.load_state_dict(ckpt["critic"])
    critic.requires_grad_(False)

    data = buffer.episodes()
    ag = data["ag"]
    moved = np.abs(ag[:, -1] - ag[:, 0]).max(-1) > args.moved_tol
    report = {"script": script, "env_id": run_args["env_id"], "epoch": ckpt["epoch"], "episodes_stored": int(len(ag)),
              "success_rate": ckpt.get("success_rate")}
    if fetch_object:
        report["object_moved"] = {"all": float(moved.mean()), "first_1000": float(moved[:1000].mean()),
                                  "last_1000": float(moved[-1000:].mean())}
        if args.test_episodes > 0:
            report["test_episodes"] = test_breakdown(module, run_args, actor, obs_norm, goal_norm, args)
    else:  # how far the stored episodes' achieved goal travels, first and last 1000 episodes
        report["achieved_goal_travel"] = {
            part: {name: quantiles(torch.as_tensor(d)) for name, (d, _) in goal_distances(env, e[:, -1], e[:, 0]).items()}
            for part, e in (("first_1000", ag[:1000]), ("last_1000", ag[-1000:]))}
        if args.test_episodes > 0:
            report["test_episodes"] = test_distances(env, module, run_args, actor, obs_norm, goal_norm, args)
    env.close()

    if script == "wgcsl":
        return report | diagnose_wgcsl(data, actor, critic, obs_norm, goal_norm, compute_reward, run_args, ckpt, args, rng)
    sample = module.relabel_future(data, args.batch_size, run_args["relabel_ratio"], compute_reward, rng)
    obs = torch.as_tensor(obs_norm.normalize(sample["obs"]))
    goal = torch.as_tensor(goal_norm.normalize(sample["goal"]))
    desired = torch.as_tensor(goal_norm.normalize(sample["desired_goal"]))
    report["buffer_abs_action"] = float(np.abs(sample["action"]).mean())

    if fetch_object:
        direction, masks = approach_mask(sample, moved, args.near)
    if script != "gcqs":
        if fetch_object:
            x = torch.cat([obs, desired], -1)
            a = torch.tanh(actor.net(x)).detach().requires_grad_(True)
            (dq,) = torch.autograd.grad(critic(x, a).sum(), a)  # descent direction of -Q
            report["toward_object_at_desired_goal"] = {"policy_action": along(a.detach(), direction, masks),
                                                       "neg_q_descent": along(dq, direction, masks)}
        for name, g in (("relabelled_goal", goal), ("desired_goal", desired)):
            x = torch.cat([obs, g], -1)
            pre = actor.net(x).detach().requires_grad_(True)
            a = torch.tanh(pre)
            q = critic(x, a)
            (dq,) = torch.autograd.grad(-q.sum(), a)
            report[name] = {"abs_action": quantiles(a.abs()), "q": quantiles(q),
                            "grad_neg_q_wrt_action": quantiles(dq.abs()),
                            # d/da of action_l2 * mean(a^2) per sample: 2 * action_l2 * a / act_dim
                            "grad_action_l2_wrt_action": quantiles(2 * run_args["action_l2"] * a.abs() / act_dim)}
        return report

    beta = run_args["beta"] if args.beta is None else args.beta
    actor_target = gcqs.Actor(obs_dim, goal_dim, act_dim, run_args["hidden_dim"])
    actor_target.load_state_dict(ckpt["actor_target"])
    for name, g in (("relabelled_goal", goal), ("desired_goal", desired)):
        x = torch.cat([obs, g], -1)
        with torch.no_grad():
            mu, log_std = actor(x)
            q_mean, q_zero = critic(x, torch.tanh(mu)).min(0).values, critic(x, torch.zeros_like(mu)).min(0).values
        report[name] = {"log_std": quantiles(log_std), "abs_action": quantiles(torch.tanh(mu).abs()),
                        # the critic's view of the test action tanh(mu) and of the zero action
                        "q_at_mean_action": quantiles(q_mean), "q_at_zero_action": quantiles(q_zero)}

    # step 2 (Eq. 15) at the desired goal, as gcqs.update computes it, split into its two terms
    # a `--step2-raw-goals` run's step 2 sees the un-normalised g and subgoals (the public code's inputs)
    raw = run_args.get("step2_raw_goals", False)
    to_input = (lambda goals: torch.as_tensor(goals)) if raw else (lambda goals: torch.as_tensor(goal_norm.normalize(goals)))
    x_g = torch.cat([obs, to_input(sample["desired_goal"])], -1)
    with torch.no_grad():
        mu, log_std = actor(x_g)
    mu.requires_grad_(True)
    log_std.requires_grad_(True)
    u = mu + log_std.exp() * torch.randn_like(mu)
    allowed = gcqs.allowed_subgoals(data, sample, run_args.get("subgoals", "all"), compute_reward)
    times = gcqs.sample_subgoals(allowed, run_args["subgoal_fraction"], rng)
    names = np.where(times >= 0, data["sg_rep"][sample["ep"][:, None], np.maximum(times, 0)], -1)
    row_sample, row_t, row_log_weight = gcqs.distinct_subgoals(names)
    has_prior = torch.as_tensor(np.bincount(row_sample, minlength=args.batch_size) > 0)
    row_sample = torch.as_tensor(row_sample)
    subgoal = to_input(data["ag"][sample["ep"][row_sample.numpy()], row_t])
    prior_mu, raw_log_std = gcqs.prior_forward(actor_target, torch.cat([obs[row_sample], subgoal], -1),
                                               torch.float32, run_args["prior_chunk_rows"])
    row_log_weight = torch.as_tensor(row_log_weight)
    kl, prior_log_std = step2_kl(u, mu, log_std, prior_mu, raw_log_std, row_sample, row_log_weight, run_args)
    kl = torch.where(has_prior, kl, 0.0)  # a sample without subgoals has no KL term (`--subgoals ahead`)
    q = critic(x_g, torch.tanh(u)).min(0).values
    g_kl_mu, g_kl_std = torch.autograd.grad((beta * kl).sum(), [mu, log_std], retain_graph=True)
    g_q_mu, g_q_std = torch.autograd.grad((-q).sum(), [mu, log_std])
    distance = ((mu.detach()[row_sample] - prior_mu) / prior_log_std.exp()).abs()
    # where the prior's density p is under --prior-eps, log(p + eps) ~ log eps: the KL is log pi(u) - log eps,
    # whose gradient is -1 on each dimension's log-std (descent widens sigma) and 0 on mu
    log_prior, under_eps = prior_under_eps(u, prior_mu, prior_log_std, row_sample, row_log_weight, run_args)
    under_eps &= has_prior
    report["step2_desired_goal"] = {
        "beta": beta,
        "raw_goals": raw,
        "kl": quantiles(kl),
        "q": quantiles(q),
        "grad_beta_kl_wrt_mu": quantiles(g_kl_mu.abs()),
        "grad_neg_q_wrt_mu": quantiles(g_q_mu.abs()),
        "grad_beta_kl_wrt_log_std": quantiles(g_kl_std.abs()),
        "grad_neg_q_wrt_log_std": quantiles(g_q_std.abs()),
        # signed means per sample and dimension: < 0 means the step's descent raises log-std (widens sigma)
        "mean_grad_beta_kl_wrt_log_std": g_kl_std.mean().item(),
        "mean_grad_neg_q_wrt_log_std": g_q_std.mean().item(),
        "log_prior_density": quantiles(log_prior[has_prior]),
        "share_prior_density_under_eps": under_eps.float().mean().item(),
        # the same, summed over the batch as one optimiser step sees it (noise averages out here)
        "batch_grad_beta_kl_wrt_mu": g_kl_mu.sum(0).abs().mean().item(),
        "batch_grad_neg_q_wrt_mu": g_q_mu.sum(0).abs().mean().item(),
        "mu_to_prior_in_prior_sigmas": quantiles(distance),
        "prior_eps": run_args.get("prior_eps", 0.0),
        "prior_min_log_std": run_args.get("prior_min_log_std"),
        "prior_sigma": quantiles(prior_log_std.exp()),  # as the KL takes it, after the floor
        "prior_sigma_before_floor": quantiles(raw_log_std.exp()),
        "policy_sigma": quantiles(log_std.exp()),
        "prior_components_per_sample": len(row_sample) / args.batch_size,
    }

    if not fetch_object:
        return report
    # which way each force of step 2 pulls mu along gripper -> object, averaged over noise draws
    row_weight = row_log_weight.exp()  # count / K, sums to 1 per sample
    prior_action = torch.zeros_like(mu).index_add_(0, row_sample, torch.tanh(prior_mu) * row_weight[:, None])
    kl_descent, q_descent = torch.zeros_like(mu), torch.zeros_like(mu)
    for _ in range(args.noise_draws):
        u = mu + log_std.exp() * torch.randn_like(mu)
        kl, _ = step2_kl(u, mu, log_std, prior_mu, raw_log_std, row_sample, row_log_weight, run_args)
        kl = torch.where(has_prior, kl, 0.0)
        q = critic(x_g, torch.tanh(u)).min(0).values
        (g_kl,) = torch.autograd.grad((beta * kl).sum(), mu)
        (g_q,) = torch.autograd.grad((-q).sum(), mu)
        kl_descent -= g_kl / args.noise_draws
        q_descent -= g_q / args.noise_draws
    with torch.no_grad():  # the policy as tests run it: at the normalised g
        test_action = torch.tanh(actor(torch.cat([obs, desired], -1))[0])
    report["toward_object_at_desired_goal"] = {
        "policy_action": along(test_action, direction, masks),
        "prior_action": along(prior_action, direction, masks),
        "beta_kl_descent": along(kl_descent, direction, masks),
        "neg_q_descent": along(q_descent, direction, masks),
    }
    return report


def diagnose_wgcsl(data, actor, critic, obs_norm, goal_norm, compute_reward, run_args, ckpt, args, rng):
    """The WGCSL weights on a policy minibatch, as wgcsl.update computes them, by moving / static."""
    sample = wgcsl.relabel_future(data, args.batch_size, 1.0, compute_reward, rng)
    obs = torch.as_tensor(obs_norm.normalize(sample["obs"]))
    obs_next = torch.as_tensor(obs_norm.normalize(sample["obs_next"]))
    goal = torch.as_tensor(goal_norm.normalize(sample["goal"]))
    reward = torch.as_tensor(sample["reward"] + 1.0)  # 0 / 1, as wgcsl.update gets it
    x, x_next = torch.cat([obs, goal], -1), torch.cat([obs_next, goal], -1)
    advantage = wgcsl.compute_advantage(x, x_next, reward, actor, critic, run_args["gamma"])
    queue = wgcsl.AdvantageQueue(run_args["baw_delta"], run_args["baw_max"])
    queue.load_state_dict(ckpt["adv_queue"])
    threshold = float(np.percentile(queue.values[: queue.size], queue.percentile))
    weights = wgcsl.wgcsl_weights(advantage, torch.as_tensor(sample["offset"]), run_args["gamma"], threshold,
                                  run_args["adv_clip"], run_args["discount_weight"], run_args["adv_weight"],
                                  run_args["baw"])
    ag_t = data["ag"][sample["ep"], sample["t"]]
    moving = np.abs(sample["goal"] - ag_t).max(-1) > args.moved_tol
    desired = torch.as_tensor(goal_norm.normalize(sample["desired_goal"]))
    with torch.no_grad():
        value = critic(x, actor(x))
        abs_action_desired = actor(torch.cat([obs, desired], -1)).abs()
    report = {"buffer_abs_action": float(np.abs(sample["action"]).mean()),
              "relabelled_goal": {"abs_action": quantiles(actor(x).detach().abs())},
              "desired_goal": {"abs_action": quantiles(abs_action_desired)},
              "policy_batch": {
        "moving_share": float(moving.mean()),
        "reward_one_share": float((sample["reward"] + 1.0).mean()),
        "baw_percentile": queue.percentile, "baw_threshold": threshold,
        "moving_share_of_total_weight": float(weights[torch.as_tensor(moving)].sum() / weights.sum()),
        "value_max_for_a_goal_already_held": 1.0 / (1.0 - run_args["gamma"]),
    }}
    for name, mask in (("moving", moving), ("static", ~moving)):
        m = torch.as_tensor(mask)
        if not mask.any():
            report[name] = None
            continue
        report[name] = {"n": int(mask.sum()), "reward_one_share": float((sample["reward"][mask] + 1.0).mean()),
                        "advantage": quantiles(advantage[m]), "weight": quantiles(weights[m]),
                        "above_baw_threshold": float((advantage[m] >= threshold).float().mean()),
                        "value": quantiles(value[m])}
    return report


if __name__ == "__main__":
    args = tyro.cli(Args)
    if not Path(args.checkpoint).is_file():
        raise SystemExit(f"{args.checkpoint}: no such file; give a checkpoint.pt of gcqs.py, ddpg_her.py or wgcsl.py")
    torch.set_num_threads(1)
    try:
        ckpt = torch.load(args.checkpoint, map_location="cpu", weights_only=True)
    except Exception as e:
        raise SystemExit(f"{args.checkpoint}: not a readable torch checkpoint ({type(e).__name__})")
    if not isinstance(ckpt, dict):
        ckpt = {}
    if ckpt.get("script") not in ("gcqs", "ddpg_her", "wgcsl") or "buffer" not in ckpt:
        raise SystemExit(f"{args.checkpoint}: not a training checkpoint of gcqs.py, ddpg_her.py or wgcsl.py "
                         f"(script {ckpt.get('script')!r}); best_model.pt holds no buffer")
    report = diagnose(ckpt, args)
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
