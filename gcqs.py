# GCQS (Goal-Conditioned RL with Q-BC and Subgoals), Algorithm 1 of the paper, in one file. Docs: README.md
"""GCQS on goal-conditioned Fetch / Hand tasks (gymnasium-robotics).

Reading order: Args, env, normaliser, replay buffer and `future` relabeller, subgoals (Eq. 14), actor and twin-Q
critic, one update (Algorithm 1, lines 9-13), rollouts, `main` (lines 1-14); below the banner "Running it": checkpoints,
many workers, input checks. "# Shared by a.py, b.py" heads a piece those scripts share (tests/test_shared_pieces.py).

Deviations from the paper and its public code, one line each (detail: README, "gcqs.py against Algorithm 1"):
- Eq. (12)'s BC term is mean((tanh(mu) - a)^2); the public code's sampled action is `--bc-action sample`.
- Step 2 (Eqs. 14-15) normalises g and the subgoals; the public code feeds them raw (`--step2-raw-goals`).
- The subgoals of Eq. (14) are all of ag[0..T] as in the public code, or later ones (`--subgoals future/ahead`).
- Test episodes use the mean action tanh(mu); the public code samples (`--eval-stochastic`).
- The public code's 13 update blocks per cycle on a GPU (1 on a CPU) are the flag `--n-update-blocks`.
- No warm-up steps (Table 1: 5000; the single-process code the paper builds on has none).
- Actions are stored and fed to the networks in [-1, 1] (divided by the env's max action).
- Eq. (14) in a fast form: subgoals within `--subgoal-merge-tol` merged, chunked, `--prior-dtype` (docs/speed.md).
- Neither actor loss has an action L2 penalty (nor has the public code); `ddpg_her.py` has `--action-l2`.
- Eq. (15)'s KL floors the prior's log-std at -0.5 (`--prior-min-log-std`, in neither); log(p + 1e-16) is the code's.
- Line 9's TD target samples a' from the target actor pi'(s', g'); Algorithm 1 writes pi.
- The TD target is clipped to [-1/(1-gamma), 0], the range of returns of the rewards -1 / 0.
- One Polyak step of the targets (line 14) per block of `--n-batches` updates; Algorithm 1 puts it in the update loop.
- `--polyak 0.95` is the paper's tau = 0.05: target <- (1 - tau) * target + tau * online.
"""
import csv
import difflib
import math
import os
import random
import re
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass
from datetime import timedelta
from types import SimpleNamespace
from typing import Literal, Optional

import gymnasium as gym
import imageio
import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
import tyro
from farama_notifications import notifications
from torch.utils.tensorboard import SummaryWriter

# drop the notice gymnasium-robotics prints at import about the Adroit hand envs' rewards (no script here uses them)
ADROIT_NOTICE = "AdroitHandRelocateDense-v1, AdroitHandHammerDense-v1, AdroitHandDoorDense-v1 environment's reward"
notifications["gymnasium_robotics"] = {v: text for v, text in notifications.get("gymnasium_robotics", {}).items()
                                       if not text.startswith(ADROIT_NOTICE)}
import gymnasium_robotics  # noqa: E402

gym.register_envs(gymnasium_robotics)
SCRIPT = "gcqs"


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (part of the run name)"""
    seed: int = 1
    """seed of the experiment (python, numpy, torch, envs)"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = False
    """if toggled, run the networks on the GPU when one is present"""
    capture_video: bool = False
    """if toggled, save a GIF of the first test episode of each epoch to `runs/{run_name}/videos/`"""

    env_id: str = "FetchPush-v4"
    """the id of the environment (`FetchPush-v2`/`-v3` are accepted as aliases of `-v4`)"""
    n_epochs: int = 20
    """number of epochs (the paper: 20 for Fetch, 50 for Hand)"""
    n_cycles: int = 50
    """collect/update cycles per epoch"""
    num_envs: int = 20
    """episodes collected per cycle, in parallel envs (per worker under torchrun: docs/torchrun.md)"""
    n_batches: int = 40
    """gradient updates in one block; the target networks take a Polyak step after each block"""
    n_update_blocks: int = 1
    """blocks of `n_batches` updates per cycle (the paper's GPU runs: 13 for Fetch; README, "The update budget")"""
    batch_size: int = 1024
    """minibatch size of one update (Table 1: 256 per worker with 16 workers; its base code: 1024)"""
    buffer_size: int = 1_000_000
    """replay buffer size in transitions (stored as whole episodes)"""
    gamma: float = 0.98
    """discount factor"""
    polyak: float = 0.95
    """target <- polyak * target + (1 - polyak) * online, after each block of updates"""
    actor_lr: float = 1e-3
    """Adam learning rate of the actor"""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic"""
    hidden_dim: int = 256
    """width of the 3 hidden layers of actor and critic"""
    relabel_ratio: float = 0.8
    """probability that a sampled transition's goal is relabelled with a future achieved goal"""
    beta: float = 0.2
    """weight of the KL to the subgoal prior, Eq. (15) (0: no subgoals, a flat policy)"""
    prior_eps: float = 1e-16
    """KL of Eq. (15) against log(p + eps), p the prior's density, as the public code (0: the exact log p).
    Bounds the KL by log pi(u) - log eps; without it `--subgoals future` reached 1e14 on FetchPush.
    Where p < eps the KL only widens sigma: on HandManipulateBlockRotateZ (20 joints) all samples by epoch 8.
    A negative epoch-mean `kl` in progress.csv is the sign (docs/results-tasks.md)."""
    prior_min_log_std: Optional[float] = -0.5
    """floor on the log-std of the prior's components, Eq. (14) (None: the target actor's own, no floor).
    Bounds the KL's pull on mu, beta |mu - mu_j| / sigma_j^2; without it FetchPush stalled on 4 seeds of 5.
    Measured on FetchPush and AntMaze U: docs/results-fetchpush.md, docs/antmaze.md."""
    bc_coef: float = 1.0
    """weight of the behaviour-cloning term of Q-BC, Eq. (12) (0: the paper's "no BC" ablation)"""
    bc_action: Literal["mean", "sample"] = "mean"
    """the action Eq. (12)'s BC term compares with the buffer's: tanh(mu), or a sample (public code; README)"""
    step2_raw_goals: bool = False
    """feed g and the subgoals un-normalised to step 2 (Eqs. 14-15), as the public code does"""
    subgoals: Literal["all", "future", "ahead"] = "all"
    """Eq. (14)'s subgoals at time t: all: ag[0..T] (public code); future: ag[t+1..T]; ahead: future less those
    ag[t] already reaches (README)"""
    subgoal_fraction: float = 1.0
    """fraction of the allowed achieved goals (`--subgoals`) used as subgoals in the prior, Eq. (14) (D.1)"""
    subgoal_merge_tol: float = 1e-6
    """achieved goals of one episode within this max-abs distance (raw units) are one prior component (docs/speed.md)"""
    prior_dtype: Literal["auto", "float32", "bfloat16"] = "auto"
    """dtype of the prior's target-actor forward, Eq. (14); auto: bfloat16 where native, else float32 (docs/speed.md)"""
    prior_chunk_rows: int = 4096
    """rows per chunk of the prior's forward (cache-sized chunks are faster: docs/speed.md)"""
    random_eps: float = 0.3
    """probability of a uniform random action during collection"""
    noise_eps: float = 0.2
    """std of the Gaussian exploration noise (times max action) during collection"""
    env_action_noise: float = 0.0
    """std of Gaussian noise (times max action) on every executed action, training and test (D.4)"""
    n_test_rollouts: int = 100
    """deterministic test episodes after each epoch"""
    eval_stochastic: bool = False
    """if toggled, test episodes use sampled actions (as the public code) instead of tanh(mu)"""
    save_model: bool = True
    """save `checkpoint.pt` after every epoch and `best_model.pt` at the best eval success"""
    resume: Optional[str] = None
    """path of a `checkpoint.pt` to continue from (its settings are kept; `--n-epochs`, `--cuda` are this command's)"""
    evaluate: Optional[str] = None
    """path of a saved model or checkpoint: run the test episodes with it, log, train nothing"""
    dist_backend: Literal["auto", "gloo", "nccl"] = "auto"
    """under torchrun, the torch.distributed backend; auto: nccl with `--cuda` and a GPU per worker, else gloo"""
    dist_timeout_s: float = 600.0
    """under torchrun, seconds a worker waits at the rendezvous or a collective before it stops"""
    sync_check_every: int = 100
    """under torchrun, check every this many updates that all workers hold identical parameters (0: at saves only)"""


# ---------------------------------------------------------------------------------------------
# Environments
# Shared by gcqs.py, ddpg_her.py, wgcsl.py
def make_env(env_id, render=False):
    return lambda: gym.make(env_id, render_mode="rgb_array" if render else None)


def make_vec_env(env_id, n, seed, stream, render_first=False, rank=0):
    """`n` envs stepped in lockstep; no autoreset, so every episode is exactly T steps. Env seeds
    come from SeedSequence([seed, stream, rank]): no two seeds, streams (0 train, 1 test) or
    torchrun ranks share one. Rank 0 (and a plain run) uses SeedSequence([seed, stream])."""
    envs = gym.vector.SyncVectorEnv([make_env(env_id, render_first and i == 0) for i in range(n)],
                                    autoreset_mode=gym.vector.AutoresetMode.DISABLED)
    key = [seed, stream, rank] if rank > 0 else [seed, stream]
    envs.reset(seed=[int(s) for s in np.random.SeedSequence(key).generate_state(n)])
    return envs


def env_rng_states(envs):
    return [env.unwrapped.np_random.bit_generator.state for env in envs.envs]


def set_env_rng_states(envs, states):
    for env, state in zip(envs.envs, states):
        env.unwrapped.np_random.bit_generator.state = state


# ---------------------------------------------------------------------------------------------
# Normaliser (running mean / std, as Plappert et al. 2018)
# Shared by gcqs.py, ddpg_her.py, wgcsl.py, antmaze_gcqs.py
class Normalizer:
    def __init__(self, size, eps=1e-2, clip_range=5.0, clip_obs=200.0):
        self.size, self.eps, self.clip_range, self.clip_obs = size, eps, clip_range, clip_obs
        self.sum = np.zeros(size, np.float64)
        self.sumsq = np.zeros(size, np.float64)
        self.count = 0
        self.mean = np.zeros(size, np.float64)
        self.std = np.ones(size, np.float64)

    def update(self, x):
        x = np.clip(x, -self.clip_obs, self.clip_obs).reshape(-1, self.size).astype(np.float64)
        # this worker's sums, then their totals over all torchrun workers, so that all normalise alike
        sum_, sumsq, count = sum_over_ranks(x.sum(0), (x**2).sum(0), x.shape[0])
        self.sum += sum_
        self.sumsq += sumsq
        self.count += count
        self.mean = self.sum / self.count
        self.std = np.sqrt(np.maximum(self.eps**2, self.sumsq / self.count - self.mean**2))

    def normalize(self, x):
        x = np.clip(x, -self.clip_obs, self.clip_obs)
        return np.clip((x - self.mean) / self.std, -self.clip_range, self.clip_range).astype(np.float32)

    def state_dict(self):
        return {"sum": torch.from_numpy(self.sum), "sumsq": torch.from_numpy(self.sumsq), "count": self.count}

    def load_state_dict(self, state):
        self.sum, self.sumsq = state["sum"].numpy().copy(), state["sumsq"].numpy().copy()
        self.count = state["count"]
        if self.count > 0:
            self.mean = self.sum / self.count
            self.std = np.sqrt(np.maximum(self.eps**2, self.sumsq / self.count - self.mean**2))


# ---------------------------------------------------------------------------------------------
# Replay buffer of whole episodes, `future` relabelling
# Shared by gcqs.py, antmaze_gcqs.py
class ReplayBuffer:
    """Episodes of T steps: obs[T+1], ag[T+1], g[T], actions[T], in a ring of whole episodes;
    sg_rep[T+1] names each achieved goal's mixture component in the prior (`merge_subgoals`)."""

    def __init__(self, buffer_size, T, obs_dim, goal_dim, act_dim, merge_tol=0.0):
        self.capacity, self.T, self.merge_tol = buffer_size // T, T, merge_tol
        self.data = {
            "obs": np.zeros((self.capacity, T + 1, obs_dim), np.float32),
            "ag": np.zeros((self.capacity, T + 1, goal_dim), np.float32),
            "g": np.zeros((self.capacity, T, goal_dim), np.float32),
            "actions": np.zeros((self.capacity, T, act_dim), np.float32),
            "sg_rep": np.zeros((self.capacity, T + 1), np.int32),
        }
        self.ptr, self.size = 0, 0

    @property
    def nbytes(self):
        return sum(value.nbytes for value in self.data.values())

    def store(self, episodes):
        n = len(episodes["obs"])
        idx = (self.ptr + np.arange(n)) % self.capacity
        episodes = {**episodes, "sg_rep": merge_subgoals(episodes["ag"], self.merge_tol)}  # once per episode
        for key, value in self.data.items():
            value[idx] = episodes[key]
        self.ptr, self.size = (self.ptr + n) % self.capacity, min(self.size + n, self.capacity)

    def episodes(self):
        return {key: value[: self.size] for key, value in self.data.items()}

    def state_dict(self):
        data = {key: torch.from_numpy(value[: self.size].copy()) for key, value in self.data.items()}
        return {"data": data, "ptr": self.ptr, "size": self.size}

    def load_state_dict(self, state):
        self.ptr, self.size = state["ptr"], state["size"]
        for key, value in self.data.items():
            if key == "sg_rep" and key not in state["data"]:  # a checkpoint from before sg_rep
                value[: self.size] = merge_subgoals(state["data"]["ag"].numpy(), self.merge_tol)
                continue
            value[: self.size] = state["data"][key].numpy()


# Shared by gcqs.py, ddpg_her.py, wgcsl.py, antmaze_gcqs.py
def relabel_future(episodes, batch_size, relabel_ratio, compute_reward, rng):
    """Sample transitions (episode, t ~ U{0..T-1}); with probability `relabel_ratio` replace the
    goal by ag[t + offset], offset ~ U{1..T-t} (Algorithm 1, line 8). Rewards from the env's
    compute_reward(ag[t+1], goal). `offset` is 0 where the original goal was kept."""
    n_episodes, T = episodes["actions"].shape[:2]
    ep = rng.integers(0, n_episodes, batch_size)
    t = rng.integers(0, T, batch_size)
    future_offset = (rng.random(batch_size) * (T - t)).astype(np.int64) + 1  # 1..T-t
    relabel = rng.random(batch_size) < relabel_ratio
    desired_goal = episodes["g"][ep, t]
    goal = np.where(relabel[:, None], episodes["ag"][ep, t + future_offset], desired_goal)
    ag_next = episodes["ag"][ep, t + 1]
    return {"obs": episodes["obs"][ep, t], "obs_next": episodes["obs"][ep, t + 1], "action": episodes["actions"][ep, t],
            "goal": goal, "desired_goal": desired_goal, "ag_next": ag_next,
            "reward": compute_reward(ag_next, goal, {}).astype(np.float32), "ep": ep, "t": t,
            "offset": np.where(relabel, future_offset, 0)}


# ---------------------------------------------------------------------------------------------
# Subgoals of the prior, Eq. (14)
# Shared by gcqs.py, antmaze_gcqs.py
def merge_subgoals(ag, tol):
    """Mixture components of Eq. (14) with equal subgoals are the same Gaussian, so achieved goals
    of one episode that agree within `tol` (max-abs, raw scale) become one component. Each ag[t]
    is named by the first earlier achieved goal that names itself and lies within `tol` (or by t).
    (E, T+1, goal_dim) -> (E, T+1) int32 indices into the episode."""
    E, n = ag.shape[:2]
    close = np.abs(ag[:, :, None] - ag[:, None]).max(-1) <= tol  # (E, n, n)
    rep, is_rep = np.zeros((E, n), np.int32), np.zeros((E, n), bool)
    is_rep[:, 0] = True
    for t in range(1, n):
        earlier = close[:, t, :t] & is_rep[:, :t]  # (E, t)
        found = earlier.any(1)
        rep[:, t] = np.where(found, earlier.argmax(1), t)
        is_rep[:, t] = ~found
    return rep


def allowed_subgoals(data, sample, mode, compute_reward):
    """Which of the episode's achieved goals ag[0..T] may be subgoals of each sample (episode ep,
    time t), by `--subgoals`: all of them; future: ag[t+1..T]; ahead: future less those that ag[t]
    already reaches (compute_reward(subgoal, ag[t]) == 0). -> (B, T+1) bool."""
    B, n = len(sample["t"]), data["ag"].shape[1]
    if mode == "all":
        return np.ones((B, n), bool)
    allowed = np.arange(n) > sample["t"][:, None]
    if mode == "ahead":
        ag = data["ag"][sample["ep"]]  # (B, T+1, goal_dim)
        now = np.repeat(ag[np.arange(B), sample["t"]], n, axis=0)
        reached = compute_reward(ag.reshape(B * n, -1), now, {}).reshape(B, n) == 0
        allowed &= ~reached
    return allowed


def distinct_subgoals(names):
    """Merge each sample's K_i subgoals into distinct components with counts: (1/K_i) sum_k N_k
    equals sum_j (c_j / K_i) N_j. names: (B, K) `merge_subgoals` names of the drawn subgoals, -1
    for no subgoal (K_i counts the others). Returns ragged rows, each sample's together in order
    of name: row_sample (R,), row_t (R,) the component's time index in the episode, row_log_weight
    (R,) log(c_j / K_i). A sample without subgoals has no row."""
    B, K = names.shape
    drawn = names >= 0
    n = int(names.max()) + 1 if drawn.any() else 1
    key, count = np.unique((np.arange(B)[:, None] * n + names)[drawn], return_counts=True)
    row_sample, row_t = np.divmod(key, n)
    return row_sample, row_t, np.log(count / drawn.sum(1)[row_sample]).astype(np.float32)


# This file's own
def sample_subgoals(allowed, fraction, rng):
    """Which allowed achieved goals are subgoals in Eq. (14): all of them, or a random `fraction`
    of each sample's allowed ones (at least one where any is allowed, D.1), drawn before any
    merging. allowed: (B, n) bool -> (B, n) time indices, -1 where not drawn."""
    B, n = allowed.shape
    n_allowed = allowed.sum(1)
    K = np.where(n_allowed > 0, np.maximum(1, np.round(fraction * n_allowed)), 0).astype(np.int64)
    times = np.where(allowed, np.arange(n), -1)
    if np.all(K == n_allowed):
        return times
    keys = np.where(allowed, rng.random((B, n)), 2.0)  # not allowed: sorted last, never drawn
    rank = np.argsort(np.argsort(keys, axis=1), axis=1)  # each time index's place in a random order
    return np.where(rank < K[:, None], times, -1)


def step2_goal_input(goals, goal_norm, raw):
    """g or the subgoals as step 2 (Eqs. 14-15) feeds them: normalised, or raw (`--step2-raw-goals`, public code)."""
    return goals if raw else goal_norm.normalize(goals)


def make_batch(data, args, compute_reward, obs_norm, goal_norm, rng, device):
    """Algorithm 1, lines 7-8 and Eq. (14)'s subgoals: a relabelled minibatch (normalised tensors)
    and each sample's distinct subgoal rows; also the raw sample (its relabel offsets are logged)."""
    sample = relabel_future(data, args.batch_size, args.relabel_ratio, compute_reward, rng)
    allowed = allowed_subgoals(data, sample, args.subgoals, compute_reward)
    times = sample_subgoals(allowed, args.subgoal_fraction, rng)  # draw the fraction, then merge
    names = np.where(times >= 0, data["sg_rep"][sample["ep"][:, None], np.maximum(times, 0)], -1)
    row_sample, row_t, row_log_weight = distinct_subgoals(names)
    batch = {"obs": obs_norm.normalize(sample["obs"]), "obs_next": obs_norm.normalize(sample["obs_next"]),
             "goal": goal_norm.normalize(sample["goal"]), "action": sample["action"], "reward": sample["reward"],
             "desired_goal": step2_goal_input(sample["desired_goal"], goal_norm, args.step2_raw_goals)}
    subgoal = data["ag"][sample["ep"][row_sample], row_t]
    subgoals = {"row_sample": row_sample, "subgoal": step2_goal_input(subgoal, goal_norm, args.step2_raw_goals),
                "log_weight": row_log_weight, "has_prior": np.bincount(row_sample, minlength=args.batch_size) > 0}
    batch, subgoals = ({k: torch.as_tensor(v, device=device) for k, v in part.items()} for part in (batch, subgoals))
    return batch, subgoals, sample


# ---------------------------------------------------------------------------------------------
# Networks and the prior
# Shared by gcqs.py, antmaze_gcqs.py
LOG_STD_MIN, LOG_STD_MAX = -20, 2


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy pi(a|s,g): a = tanh(u), u ~ N(mu, sigma)."""

    def __init__(self, obs_dim, goal_dim, act_dim, hidden_dim=256):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim + goal_dim, hidden_dim), nn.ReLU(),
                                 nn.Linear(hidden_dim, hidden_dim), nn.ReLU(),
                                 nn.Linear(hidden_dim, hidden_dim), nn.ReLU())
        self.mu = nn.Linear(hidden_dim, act_dim)
        self.log_std = nn.Linear(hidden_dim, act_dim)

    def forward(self, x):
        h = self.net(x)
        return self.mu(h), torch.clamp(self.log_std(h), LOG_STD_MIN, LOG_STD_MAX)


class EnsembleLinear(nn.Module):
    """n independent linear layers applied in one batched matmul: (n, B, in) -> (n, B, out)."""

    def __init__(self, n, in_features, out_features):
        super().__init__()
        bound = 1 / math.sqrt(in_features)  # nn.Linear's default initialisation
        self.weight = nn.Parameter(torch.empty(n, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n, 1, out_features).uniform_(-bound, bound))

    def forward(self, x):
        return torch.baddbmm(self.bias, x, self.weight)


class Critic(nn.Module):
    """Twin Q(s, g, a) heads evaluated in one pass; returns (n_heads, B)."""

    def __init__(self, obs_dim, goal_dim, act_dim, hidden_dim=256, n_heads=2):
        super().__init__()
        self.n_heads = n_heads
        self.net = nn.Sequential(EnsembleLinear(n_heads, obs_dim + goal_dim + act_dim, hidden_dim), nn.ReLU(),
                                 EnsembleLinear(n_heads, hidden_dim, hidden_dim), nn.ReLU(),
                                 EnsembleLinear(n_heads, hidden_dim, hidden_dim), nn.ReLU(),
                                 EnsembleLinear(n_heads, hidden_dim, 1))

    def forward(self, x, a):
        xa = torch.cat([x, a], -1)
        return self.net(xa.unsqueeze(0).expand(self.n_heads, *xa.shape)).squeeze(-1)


def gaussian_log_prob(u, mu, log_std):
    """log N(u; mu, diag(exp(log_std)^2)), summed over the action dimension."""
    return (-0.5 * ((u - mu) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def segment_logsumexp(values, segment, n):
    """log sum_{r: segment[r] = i} exp(values[r]) for i < n; segment sorted or not. (R,) -> (n,)."""
    shift = torch.full((n,), -torch.inf, dtype=values.dtype, device=values.device)
    shift = shift.scatter_reduce(0, segment, values.detach(), "amax")  # any constant shift is exact
    total = torch.zeros_like(shift).index_add(0, segment, (values - shift[segment]).exp())
    return shift + total.log()


def prior_forward(actor_target, x, dtype, chunk_rows):
    """The prior's components: the target actor on the (R, in) rows [s; subgoal], no gradient,
    in cache-sized chunks, in `dtype`. Returns float32 (R, act_dim) mu and log_std."""
    mus, log_stds = [], []
    with torch.no_grad(), torch.autocast(x.device.type, dtype=dtype, enabled=dtype != torch.float32):
        for chunk in x.split(chunk_rows):
            mu, log_std = actor_target(chunk)
            mus.append(mu.float()), log_stds.append(log_std.float())
    return torch.cat(mus), torch.cat(log_stds)


def prior_log_prob(u, prior_mu, prior_log_std, row_sample, row_log_weight):
    """Eq. (14) over distinct subgoals, weighted by their counts: log sum_j (c_j/K) N(u; mu_j, sigma_j).
    It equals log (1/K) sum_k N(u; mu_k, sigma_k) over all K subgoals where merged subgoals are equal,
    and approximates it where `--subgoal-merge-tol` merges goals that differ (by up to the tolerance).
    u: (B, A); prior_mu, prior_log_std: (R, A) rows of samples row_sample (R,) -> (B,).
    Eq. (14) as written, for subgoals sg (B, K, goal_dim), mu_k, log_std_k = actor_target(s, sg_k):
        torch.logsumexp(gaussian_log_prob(u[:, None], mu_k, log_std_k), dim=1) - math.log(K)"""
    log_probs = gaussian_log_prob(u[row_sample], prior_mu, prior_log_std) + row_log_weight  # (R,)
    return segment_logsumexp(log_probs, row_sample, u.shape[0])


def kl_estimate(u, mu, log_std, prior_mu, prior_log_std, row_sample, row_log_weight, eps=0.0):
    """Single-sample estimate of KL(pi(.|s,g) || pi_prior(.|s,g)) at u ~ pi(.|s,g), Eq. (15).
    Both densities are taken at the same u, so the tanh Jacobian cancels. eps > 0: the prior's density p is
    taken as p + eps (the public code's log(p + 1e-16)), so KL <= log pi(u) - log eps and the prior's pull
    on u fades where p << eps, i.e. where u is far from every subgoal's mode."""
    log_prior = prior_log_prob(u, prior_mu, prior_log_std, row_sample, row_log_weight)
    if eps > 0:
        log_prior = torch.logaddexp(log_prior, torch.full_like(log_prior, math.log(eps)))
    return gaussian_log_prob(u, mu, log_std) - log_prior


def resolve_prior_dtype(name, device):
    """`--prior-dtype auto`: bfloat16 where torch reports native bf16 support, float32 elsewhere."""
    if name != "auto":
        return getattr(torch, name)
    checks = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    native = torch.cuda.is_bf16_supported() if device.type == "cuda" else any(
        getattr(torch.cpu, check, lambda: False)() for check in checks)
    return torch.bfloat16 if native else torch.float32


# Shared by gcqs.py, ddpg_her.py, wgcsl.py, antmaze_gcqs.py
def soft_update(target, online, polyak):
    with torch.no_grad():
        for p_target, p in zip(target.parameters(), online.parameters()):
            p_target.lerp_(p, 1.0 - polyak)


def optimizer_step(optimizer, loss, module):
    """zero_grad, backward, step; under torchrun the gradients are first summed over workers (`all_reduce_grads`)."""
    optimizer.zero_grad()
    loss.backward()
    all_reduce_grads(module)  # nothing in a plain run
    optimizer.step()


# ---------------------------------------------------------------------------------------------
# One update, Algorithm 1 lines 9-13
# Shared by gcqs.py, antmaze_gcqs.py
def update(batch, subgoals, actor, actor_target, critic, critic_target, actor_optimizer, critic_optimizer, args,
           prior_dtype=torch.float32):
    """batch: normalised tensors obs, obs_next, goal (relabelled g'), desired_goal (g), action, reward;
    subgoals: ragged rows of each sample's distinct subgoals (`distinct_subgoals`): row_sample (R,),
    subgoal (R, goal_dim) normalised, log_weight (R,) log(count / K); has_prior (B,) bool."""
    x = torch.cat([batch["obs"], batch["goal"]], -1)
    x_next = torch.cat([batch["obs_next"], batch["goal"]], -1)

    # Algorithm 1, line 9 / Eq. (6): y = clamp(r + gamma * min_k Q'_k(s', a', g')), a' ~ pi'(s', g')
    with torch.no_grad():
        mu_next, log_std_next = actor_target(x_next)
        a_next = torch.tanh(mu_next + log_std_next.exp() * torch.randn_like(mu_next))
        q_next = critic_target(x_next, a_next).min(0).values
        y = torch.clamp(batch["reward"] + args.gamma * q_next, -1.0 / (1.0 - args.gamma), 0.0)
    q = critic(x, batch["action"])  # (2, B)
    critic_loss = 0.5 * ((q - y) ** 2).mean(1).sum()
    optimizer_step(critic_optimizer, critic_loss, critic)

    critic.requires_grad_(False)  # actor steps need dQ/da only
    # Algorithm 1, line 11 / Eq. (12): Q-BC on relabelled goals g'
    mu, log_std = actor(x)
    a_pi = torch.tanh(mu + log_std.exp() * torch.randn_like(mu))
    a_bc = torch.tanh(mu) if args.bc_action == "mean" else a_pi  # log pi(a|s,g') at a fixed variance
    q_bc_loss = args.bc_coef * ((a_bc - batch["action"]) ** 2).mean() - critic(x, a_pi).min(0).values.mean()
    optimizer_step(actor_optimizer, q_bc_loss, actor)

    # Algorithm 1, line 13 / Eqs. (14)-(15): on the desired goal g, stay close to the subgoal prior
    x_g = torch.cat([batch["obs"], batch["desired_goal"]], -1)
    mu, log_std = actor(x_g)
    u = mu + log_std.exp() * torch.randn_like(mu)
    has_prior = subgoals["has_prior"]  # samples with subgoals (`--subgoals ahead` may leave none)
    if args.beta > 0 and len(subgoals["row_sample"]) > 0:
        # Eq. (14): prior = target actor at (s, subgoal_j), over each sample's distinct subgoals
        row_sample = subgoals["row_sample"]
        x_sg = torch.cat([batch["obs"][row_sample], subgoals["subgoal"]], -1)  # (R, in)
        prior_mu, prior_log_std = prior_forward(actor_target, x_sg, prior_dtype, args.prior_chunk_rows)
        prior_spread = prior_log_std.mean()  # the components' log-std before the floor (logged)
        if args.prior_min_log_std is not None:  # narrow components pull mu by 1 / sigma_j^2: floor their spread
            prior_log_std = prior_log_std.clamp(min=args.prior_min_log_std)
        kl = kl_estimate(u, mu, log_std, prior_mu, prior_log_std, row_sample, subgoals["log_weight"],
                         args.prior_eps)
        if not has_prior.all():
            kl = torch.where(has_prior, kl, 0.0)  # no subgoal, no KL term: -Q alone
    else:
        kl = torch.zeros_like(u[:, 0])
        prior_spread = torch.tensor(float("nan"))  # no prior in this update: not averaged into the epoch's row
    kl_loss = (args.beta * kl - critic(x_g, torch.tanh(u)).min(0).values).mean()
    optimizer_step(actor_optimizer, kl_loss, actor)
    critic.requires_grad_(True)

    return {"critic_loss": critic_loss.detach(), "q_bc_loss": q_bc_loss.detach(), "kl_loss": kl_loss.detach(),
            "kl": kl[has_prior].mean().detach() if has_prior.any() else kl.sum().detach(),  # where a KL term is
            "kl_fraction": has_prior.float().mean(),  # of step-2 samples that have a KL term
            "mean_q": q.mean().detach(),
            # the policy at the desired goal g, before this step: its spread and how far it moves
            "log_std": log_std.mean().detach(), "abs_action": torch.tanh(mu).abs().mean().detach(),
            "prior_log_std": prior_spread}


# ---------------------------------------------------------------------------------------------
# Rollouts
# Shared by gcqs.py, antmaze_gcqs.py
def policy_action(actor, obs_norm, goal_norm, obs, goal, device, deterministic):
    """One forward pass over all envs: tanh(mu) or tanh(u), u ~ N(mu, sigma), in [-1, 1]."""
    x = np.concatenate([obs_norm.normalize(obs), goal_norm.normalize(goal)], -1)
    with torch.no_grad():
        mu, log_std = actor(torch.as_tensor(x, device=device))
        u = mu if deterministic else mu + log_std.exp() * torch.randn_like(mu)
    return torch.tanh(u).cpu().numpy()


# Shared by gcqs.py, ddpg_her.py, wgcsl.py, antmaze_gcqs.py
def explore_action(a, noise_eps, random_eps, rng):
    """Gaussian noise (std noise_eps, clipped to [-1, 1]), then with probability random_eps per env
    a uniform random action instead."""
    a = np.clip(a + noise_eps * rng.standard_normal(a.shape), -1.0, 1.0)
    random_action = rng.random(len(a)) < random_eps
    return np.where(random_action[:, None], rng.uniform(-1.0, 1.0, a.shape), a).astype(np.float32)


# This file's own
def rollout(envs, T, actor, obs_norm, goal_norm, args, rng, device, explore, frames=None):
    """Run one T-step episode in each env (Algorithm 1, lines 4-5: reset samples g ~ p(g)).
    Returns the episodes, success at the last step, and the first step of success (-1: none)."""
    ob, _ = envs.reset()
    steps, actions, first_success = [ob], [], np.full(envs.num_envs, -1)  # steps: the T+1 observations
    for t in range(T):
        a = policy_action(actor, obs_norm, goal_norm, ob["observation"], ob["desired_goal"], device,
                          deterministic=not explore and not args.eval_stochastic)
        if explore:
            a = explore_action(a, args.noise_eps, args.random_eps, rng)
        executed = a
        if args.env_action_noise > 0:  # D.4: noisy actuators
            executed = np.clip(a + args.env_action_noise * rng.standard_normal(a.shape), -1.0, 1.0)
        ob, _, _, _, info = envs.step(executed * envs.single_action_space.high)
        if frames is not None:
            frames.append(envs.envs[0].render())
        success = np.asarray(info["is_success"], dtype=bool)
        first_success[(first_success < 0) & success] = t + 1
        steps.append(ob)
        actions.append(a)
    stacked = {key: np.stack([o[key] for o in steps], 1) for key in ob}  # (n, T+1, dim) each
    episodes = {"obs": stacked["observation"], "ag": stacked["achieved_goal"], "g": stacked["desired_goal"][:, :T],
                "actions": np.stack(actions, 1).astype(np.float32)}
    return episodes, success.astype(np.float64), first_success


def evaluate_policy(envs, T, actor, obs_norm, goal_norm, args, rng, device, frames=None):
    """Success rate over `n_test_rollouts` test episodes and the lengths of the successful ones."""
    successes, lengths = [], []
    while len(successes) < args.n_test_rollouts:
        _, success, first = rollout(envs, T, actor, obs_norm, goal_norm, args, rng, device, False, frames)
        frames = None  # only the first batch of episodes is filmed
        successes.extend(success)
        lengths.extend(first)
    successes, lengths = (np.array(x[: args.n_test_rollouts]) for x in (successes, lengths))
    return float(successes.mean()), lengths[(successes > 0) & (lengths > 0)]


# ---------------------------------------------------------------------------------------------
# Training, Algorithm 1
def main(args):
    args, ckpt, rank, world_size, run_name, run_dir = prepare(args)  # input checks, --resume, torchrun
    seed = rank_seed(args.seed, rank)  # each worker explores on its own
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    rng = np.random.default_rng(seed)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    prior_dtype = resolve_prior_dtype(args.prior_dtype, device)

    eval_envs = make_vec_env(args.env_id, min(args.n_test_rollouts, 20), args.seed, 1, args.capture_video, rank)
    T, compute_reward = eval_envs.envs[0].spec.max_episode_steps, eval_envs.envs[0].unwrapped.compute_reward
    space = eval_envs.single_observation_space
    obs_dim, goal_dim = space["observation"].shape[0], space["desired_goal"].shape[0]
    act_dim = eval_envs.single_action_space.shape[0]
    check_buffer_size(args, T)

    # Algorithm 1, lines 1-2: replay buffer, policy and value networks with their targets
    actor = Actor(obs_dim, goal_dim, act_dim, args.hidden_dim).to(device)
    critic = Critic(obs_dim, goal_dim, act_dim, args.hidden_dim).to(device)
    obs_norm, goal_norm = Normalizer(obs_dim), Normalizer(goal_dim)
    if args.evaluate is not None:
        return evaluate_saved(ckpt, args, run_dir, eval_envs, T, actor, obs_norm, goal_norm, rng, device)
    envs = make_vec_env(args.env_id, args.num_envs, args.seed, 0, rank=rank)
    actor_target = Actor(obs_dim, goal_dim, act_dim, args.hidden_dim).to(device)
    critic_target = Critic(obs_dim, goal_dim, act_dim, args.hidden_dim).to(device)
    broadcast_parameters(actor, critic)  # rank 0's initial networks on every worker
    actor_target.load_state_dict(actor.state_dict())
    critic_target.load_state_dict(critic.state_dict())
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=args.actor_lr)
    critic_optimizer = torch.optim.Adam(critic.parameters(), lr=args.critic_lr)
    buffer = ReplayBuffer(args.buffer_size, T, obs_dim, goal_dim, act_dim, args.subgoal_merge_tol)

    saved = {"actor": actor, "critic": critic, "actor_target": actor_target, "critic_target": critic_target,
             "actor_optimizer": actor_optimizer, "critic_optimizer": critic_optimizer, "obs_norm": obs_norm,
             "goal_norm": goal_norm}  # in a checkpoint, rank 0's for all workers; `own`: each worker's
    run = SimpleNamespace(args=args, run_name=run_name, run_dir=run_dir, rank=rank, world_size=world_size, rng=rng,
                          device=device, envs=envs, eval_envs=eval_envs, saved=saved, own={"buffer": buffer})
    state = restore(run, ckpt)
    writer = open_logs(run, state)
    print(f"{SCRIPT} on {args.env_id}: T={T}, obs {obs_dim}, goal {goal_dim}, action {act_dim}, "
          f"device {device}, prior {str(prior_dtype).replace('torch.', '')}, output {run_dir}")
    for epoch in range(state.epoch, args.n_epochs):  # Algorithm 1, line 3
        log = EpochLog(T, state)
        for cycle in range(args.n_cycles):
            # Algorithm 1, lines 4-5: sample desired goals, collect trajectories with pi, store them
            t0 = time.time()
            episodes, success, _ = rollout(envs, T, actor, obs_norm, goal_norm, args, rng, device, explore=True)
            buffer.store(episodes)
            log.add_episodes(buffer, success)
            state.episodes += args.num_envs * world_size  # every worker collected as many
            state.env_steps += args.num_envs * T * world_size
            # normalisers from a relabelled sample of the new episodes
            sample = relabel_future(episodes, args.num_envs * T, args.relabel_ratio, compute_reward, rng)
            obs_norm.update(sample["obs"])
            goal_norm.update(sample["goal"])
            log.rollout_s += time.time() - t0

            # Algorithm 1, line 6
            t0 = time.time()
            for block in range(args.n_update_blocks):
                for _ in range(args.n_batches):
                    # Algorithm 1, lines 7-8: a minibatch relabelled with future achieved goals, Eq. (14)'s subgoals
                    batch, subgoals, sample = make_batch(buffer.episodes(), args, compute_reward, obs_norm,
                                                         goal_norm, rng, device)
                    # Algorithm 1, lines 9-13
                    losses = update(batch, subgoals, actor, actor_target, critic, critic_target,
                                    actor_optimizer, critic_optimizer, args, prior_dtype)
                    log.add_update(losses, subgoals, sample)
                    sync_check(run, state.updates + log.n_updates)
                # Algorithm 1, line 14: soft update of the target networks
                soft_update(actor_target, actor, args.polyak)
                soft_update(critic_target, critic, args.polyak)
            log.update_s += time.time() - t0
            report_cycle(run, state, log, epoch, cycle)
        state.updates += log.n_updates

        # test episodes with the deterministic policy, then the epoch's log and checkpoint
        success_rate, lengths, eval_s = run_evaluation(run, epoch, T, actor, obs_norm, goal_norm)
        state.epoch = epoch + 1
        log_epoch(run, writer, state, log, success_rate, lengths, eval_s)
        save_checkpoint(run, state, success_rate)
    finish(run, writer)


# =============================================================================================
# Running it: checkpoints, many workers, input checks (not needed to follow the algorithm)
# =============================================================================================
PROGRESS_COLUMNS = ["epoch", "episodes", "env_steps", "updates", "success_rate", "train_success_rate",
                    "critic_loss", "q_bc_loss", "kl_loss", "kl", "kl_fraction", "mean_q", "log_std",
                    "abs_action", "prior_log_std", "distinct_subgoals", "prior_rows", "wall_s", "rollout_s", "update_s", "eval_s"]


class EpochLog:
    """What an epoch's row averages: losses, subgoal and relabel statistics, time per phase."""

    def __init__(self, T, state):
        self.T, self.losses, self.counts, self.n_updates, self.train_successes = T, {}, {}, 0, []
        self.distinct, self.prior_rows, self.offset_counts = 0, 0, np.zeros(T + 1, np.int64)
        self.rollout_s = self.update_s = 0.0
        self.start_step, self.start_time = state.env_steps, time.time()

    def add_episodes(self, buffer, success):
        stored = buffer.data["sg_rep"][(buffer.ptr - np.arange(1, len(success) + 1)) % buffer.capacity]
        self.distinct += int((stored == np.arange(self.T + 1)).sum())  # components of the new episodes
        self.train_successes.extend(success)

    def add_update(self, losses, subgoals, sample):
        for key, value in losses.items():
            if torch.isnan(value) and key == "prior_log_std":  # an update without a prior
                continue
            self.losses[key] = self.losses.get(key, 0.0) + value
            self.counts[key] = self.counts.get(key, 0) + 1
        self.n_updates += 1
        self.prior_rows += len(subgoals["row_sample"])
        self.offset_counts += np.bincount(sample["offset"], minlength=self.T + 1)


def log_epoch(run, writer, state, log, success_rate, lengths, eval_s):
    """The epoch's row of progress.csv, its TensorBoard scalars and histograms, a line on the console."""
    args, step, T = run.args, state.epoch, log.T
    means = {key: float(value) / log.counts[key] for key, value in log.losses.items()}
    row = {"epoch": step, "episodes": state.episodes, "env_steps": state.env_steps, "updates": state.updates,
           "success_rate": success_rate, "train_success_rate": mean_over_ranks(float(np.mean(log.train_successes))),
           **means, "distinct_subgoals": round(log.distinct / (args.n_cycles * args.num_envs), 3),
           "prior_rows": round(log.prior_rows / log.n_updates, 1), "wall_s": round(time.time() - run.start_time, 2),
           "rollout_s": round(log.rollout_s, 2), "update_s": round(log.update_s, 2), "eval_s": round(eval_s, 2)}
    state.rows.append(row)
    scalars = {"eval/success_rate": success_rate, "train/success_rate": row["train_success_rate"],
               **{f"losses/{key}": means[key] for key in ("critic_loss", "q_bc_loss", "kl_loss", "mean_q")},
               "losses/kl_estimate": means["kl"], **{f"policy/{key}": means[key] for key in ("log_std", "abs_action")},
               "prior/kl_fraction": means["kl_fraction"], "prior/rows_per_update": row["prior_rows"],
               "prior/distinct_subgoals_per_episode": row["distinct_subgoals"], "charts/episodes": state.episodes,
               "charts/SPS": int(state.env_steps / (time.time() - run.start_time)), "charts/env_steps": state.env_steps,
               **{f"time/{key}": row[key] for key in ("rollout_s", "update_s", "eval_s")}}
    if "prior_log_std" in means:  # the prior's log-std before `--prior-min-log-std`
        scalars["prior/log_std_before_floor"] = means["prior_log_std"]
    for tag, value in scalars.items():
        writer.add_scalar(tag, value, step)
    offsets = np.repeat(np.arange(1, T + 1), log.offset_counts[1:])  # Fig. 2: relabel offsets used
    if len(offsets):
        writer.add_histogram("relabel/offset", offsets, step, bins=np.arange(0.5, T + 1.5))
    if len(lengths):  # Fig. 6: lengths of successful test episodes
        writer.add_histogram("eval/successful_episode_length", lengths, step, bins=np.arange(0.5, T + 1.5))
    show_progress(f"epoch {step}/{args.n_epochs} | episodes {state.episodes} | env_steps {state.env_steps} | "
                  f"success_rate {success_rate:.3f} | wall {row['wall_s']:.0f}s (rollout {log.rollout_s:.0f}s, "
                  f"update {log.update_s:.0f}s, eval {eval_s:.0f}s)", final=True)


def run_evaluation(run, epoch, T, actor, obs_norm, goal_norm):
    """Test episodes after an epoch (a GIF of the first with `--capture-video`); success over all workers."""
    t0, frames = time.time(), [] if run.args.capture_video else None
    success_rate, lengths = evaluate_policy(run.eval_envs, T, actor, obs_norm, goal_norm, run.args, run.rng,
                                            run.device, frames)
    if frames:
        imageio.mimsave(os.path.join(run.run_dir, "videos", f"epoch_{epoch + 1}.gif"), frames, duration=40, loop=0)
    return mean_over_ranks(success_rate), lengths, time.time() - t0


def evaluate_saved(ckpt, args, run_dir, eval_envs, T, actor, obs_norm, goal_norm, rng, device):
    """`--evaluate`: the saved actor and normalisers on the test episodes; writes evaluation.csv."""
    for name, module in (("actor", actor), ("obs_norm", obs_norm), ("goal_norm", goal_norm)):
        module.load_state_dict(ckpt[name])
    writer, frames, step = SummaryWriter(run_dir), [] if args.capture_video else None, ckpt.get("epoch", 0)
    success_rate, lengths = evaluate_policy(eval_envs, T, actor, obs_norm, goal_norm, args, rng, device, frames)
    writer.add_scalar("eval/success_rate", success_rate, step)
    if len(lengths):
        writer.add_histogram("eval/successful_episode_length", lengths, step, bins=np.arange(0.5, T + 1.5))
    with open(os.path.join(run_dir, "evaluation.csv"), "w") as f:
        f.write(f"model,env_id,n_test_rollouts,env_action_noise,success_rate\n"
                f"{args.evaluate},{args.env_id},{args.n_test_rollouts},{args.env_action_noise},{success_rate}\n")
    if frames:
        imageio.mimsave(os.path.join(run_dir, "videos", "evaluation.gif"), frames, duration=40, loop=0)
    print(f"evaluate {args.evaluate}: success_rate {success_rate:.3f} over {args.n_test_rollouts} "
          f"test episodes on {args.env_id} (written to {run_dir})")
    writer.close()
    eval_envs.close()


def prepare(args):
    """Check the command line and settle the settings (`--resume`: the checkpoint's; `--evaluate`: the
    saved env and width), join torchrun's group, name the run and make its folder."""
    validate_args(args)
    if args.resume is not None and args.evaluate is not None:
        fail("--resume and --evaluate exclude each other: give one.")
    rank, world_size = init_distributed(args)  # (0, 1) in a plain run
    ckpt = None
    if args.resume is not None:
        ckpt = load_checkpoint(args.resume, "--resume")
        for key, before in (("prior_eps", 0.0), ("prior_min_log_std", None)):
            ckpt["args"].setdefault(key, before)  # a checkpoint from before these flags ran without the floors
        args = resumed_args(args, ckpt, world_size)
    elif args.evaluate is not None:
        ckpt = load_checkpoint(args.evaluate, "--evaluate")
        args.env_id, args.hidden_dim = ckpt["args"]["env_id"], ckpt["args"]["hidden_dim"]
    args.env_id = resolve_env_id(args.env_id)
    check_env_id(args.env_id)
    return (args, ckpt, rank, world_size, *make_run_dir(args, ckpt, rank, args.env_id))


def validate_args(args):
    """Reject bad settings before any work: every message says what is wrong and what is right."""
    checks = [(("n_epochs", "n_cycles", "num_envs", "n_batches", "n_update_blocks", "batch_size", "buffer_size",
                "hidden_dim", "n_test_rollouts", "prior_chunk_rows"), lambda v: v > 0, "must be a positive integer"),
              (("relabel_ratio", "random_eps", "polyak"), lambda v: 0.0 <= v <= 1.0,
               "is a probability/fraction and must be in [0, 1]"),
              (("subgoal_fraction",), lambda v: 0.0 < v <= 1.0, "must be in (0, 1] (at least one subgoal)"),
              (("gamma",), lambda v: 0.0 <= v < 1.0, "must be in [0, 1)"),
              (("beta", "bc_coef", "noise_eps", "env_action_noise", "subgoal_merge_tol"), lambda v: v >= 0.0,
               "must be >= 0"),
              (("prior_eps",), lambda v: 0.0 <= v < 1.0, "must be in [0, 1) (0: the exact log density)"),
              (("prior_min_log_std",), lambda v: v is None or -20.0 <= v <= 2.0,
               "must be in [-20, 2], the actor's log-std range (or left out: the prior's own)"),
              (("actor_lr", "critic_lr", "dist_timeout_s"), lambda v: v > 0.0, "must be > 0"),
              (("sync_check_every",), lambda v: v >= 0, "must be >= 0 (0: only before each checkpoint)")]
    for names, ok, rule in checks:
        for name in names:
            if not ok(getattr(args, name)):
                fail(f"--{name.replace('_', '-')} {rule}, got {getattr(args, name)}.")


# Shared by gcqs.py, ddpg_her.py, wgcsl.py
FETCH_ALIAS = re.compile(r"^(Fetch(?:Reach|Push|Slide|PickAndPlace)(?:Dense)?)-v[23]$")


def resolve_env_id(env_id):
    """Map the paper-era `-v2`/`-v3` Fetch ids to `-v4` (the only working version), with a notice."""
    match = FETCH_ALIAS.match(env_id)
    if not match:
        return env_id
    print(f"notice: {env_id} is not registered in gymnasium-robotics 1.4; using {match.group(1)}-v4")
    return f"{match.group(1)}-v4"


def check_env_id(env_id):
    """Exit with a clear message if `env_id` is unknown or not a goal-conditioned env."""
    if env_id not in gym.registry:
        close = difflib.get_close_matches(env_id, list(gym.registry), n=5, cutoff=0.6)
        fail(f"--env-id {env_id!r} is not a registered environment."
             + (f" Closest registered ids: {', '.join(close)}." if close else ""))
    try:
        env = gym.make(env_id)
    except Exception as e:  # e.g. the mujoco-py based -v1 Fetch envs
        fail(f"--env-id {env_id!r} could not be created ({type(e).__name__}: {e}).")
    space, keys = env.observation_space, {"observation", "achieved_goal", "desired_goal"}
    env.close()
    dict_space = isinstance(space, gym.spaces.Dict) and keys <= set(space.spaces)
    if not (dict_space and hasattr(env.unwrapped, "compute_reward")):
        fail(f"--env-id {env_id!r} is not goal-conditioned: {SCRIPT}.py needs dict observations with keys "
             f"{sorted(keys)} and env.unwrapped.compute_reward (e.g. FetchPush-v4, HandReach-v3).")


# Shared by gcqs.py, ddpg_her.py, wgcsl.py, antmaze_gcqs.py
def fail(message):
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def check_buffer_size(args, T):
    if args.evaluate is None and args.buffer_size < T * args.num_envs:
        fail(f"--buffer-size {args.buffer_size} must hold at least one cycle: >= T * num_envs = {T * args.num_envs}.")


def resumed_args(args, ckpt, world_size):
    """`--resume`: the checkpoint's settings but this command's --n-epochs, --cuda, --capture-video, torchrun flags."""
    keep = {"n_epochs": args.n_epochs, "cuda": args.cuda, "capture_video": args.capture_video, "resume": args.resume,
            "evaluate": None, "dist_backend": args.dist_backend, "dist_timeout_s": args.dist_timeout_s}
    args = type(args)(**{**ckpt["args"], **keep})
    validate_args(args)
    if (saved := ckpt.get("world_size", 1)) != world_size:
        how = "plain python" if saved == 1 else f"torchrun --nproc-per-node {saved} (or as many workers over --nnodes)"
        fail(f"--resume {args.resume!r} was written by {saved} worker(s) and holds each one's buffer and RNG "
             f"state; this run has {world_size}. Resume it with {how}.")
    if args.n_epochs <= ckpt["epoch"]:
        fail(f"--n-epochs {args.n_epochs}: the checkpoint has already finished {ckpt['epoch']} epochs.")
    return args


def make_run_dir(args, ckpt, rank, env_name):
    """runs/{env}__{exp_name}__{seed}__{time}, or a resumed run's own folder (only rank 0 writes);
    from here on Ctrl-C ends the run with one line."""
    if args.resume is not None:
        run_name, run_dir = ckpt["run_name"], os.path.dirname(os.path.abspath(args.resume))
    else:
        tag = "eval" if args.evaluate is not None else args.exp_name
        run_name = broadcast_object(f"{env_name}__{tag}__{args.seed}__{int(time.time())}")
        run_dir = os.path.join("runs", run_name)
    if rank == 0:
        os.makedirs(run_dir, exist_ok=True)
    args.capture_video = args.capture_video and rank == 0
    if args.capture_video:
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering
        os.makedirs(os.path.join(run_dir, "videos"), exist_ok=True)
    stop_on_ctrl_c(args, run_dir, rank)
    return run_name, run_dir


def stop_on_ctrl_c(args, run_dir, rank):
    def stop(signum, frame):  # one line, not a traceback from inside MuJoCo
        path = os.path.join(run_dir, "checkpoint.pt")
        how = (f"the last checkpoint is {path}; continue with: python {SCRIPT}.py --resume {path} --n-epochs "
               f"{args.n_epochs}") if os.path.exists(path) else "no checkpoint yet (one is written after each epoch)"
        if rank == 0:
            print(f"\nstopped by Ctrl-C: {how}", file=sys.stderr, flush=True)
        raise SystemExit(130)

    signal.signal(signal.SIGINT, stop)


def restore(run, ckpt):
    """The run's counters: zero, or after `--resume` the checkpoint's, with its networks, this worker's
    own buffers and its RNG states."""
    state = SimpleNamespace(epoch=0, episodes=0, env_steps=0, updates=0, best_success=-1.0, wall_s=0.0, rows=[])
    if ckpt is not None:
        for name, module in run.saved.items():
            module.load_state_dict(ckpt[name])
        own = ckpt if run.rank == 0 else ckpt["ranks"][run.rank - 1]  # this worker's buffer and RNG states
        for name, part in run.own.items():
            part.load_state_dict(own[name])
        random.setstate(own["python_rng"])
        run.rng.bit_generator.state = own["numpy_rng"]
        torch.set_rng_state(own["torch_rng"])
        if own.get("cuda_rng") and run.device.type == "cuda":
            torch.cuda.set_rng_state_all(own["cuda_rng"])
        set_env_rng_states(run.envs, own["env_rng"])
        set_env_rng_states(run.eval_envs, own["eval_env_rng"])
        state = SimpleNamespace(**{key: ckpt[key] for key in ("epoch", "episodes", "env_steps", "updates",
                                                              "best_success", "wall_s")}, rows=ckpt["progress"])
        print(f"resuming {run.run_name} after epoch {state.epoch} (settings from the checkpoint)")
    run.start_time, run.first_epoch = time.time() - state.wall_s, state.epoch
    return state


def open_logs(run, state):
    """Rank 0's TensorBoard writer (events past a resumed checkpoint purged), the settings as a text
    table, and progress.csv as far as the checkpoint."""
    if run.rank != 0:
        return SilentWriter()
    writer = SummaryWriter(run.run_dir, purge_step=state.epoch if run.args.resume is not None else None)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n%s" % (
        "\n".join([f"|{key}|{value}|" for key, value in vars(run.args).items()])))
    write_progress(os.path.join(run.run_dir, "progress.csv"), state.rows)
    return writer


def save_checkpoint(run, state, success_rate):
    """After an epoch: best_model.pt (actor, normalisers) at a new best test success, checkpoint.pt with all
    a resume needs (every worker's own part too), then progress.csv; rank 0 writes, each file atomically."""
    if run.args.save_model:
        check_in_sync([m for m in run.saved.values() if isinstance(m, nn.Module)], f"before saving epoch {state.epoch}")
        own = {**{name: part.state_dict() for name, part in run.own.items()}, "python_rng": random.getstate(),
               "numpy_rng": run.rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
               "cuda_rng": torch.cuda.get_rng_state_all() if run.device.type == "cuda" else [],
               "env_rng": env_rng_states(run.envs), "eval_env_rng": env_rng_states(run.eval_envs)}
        others = gather_rank_states(own)  # the other workers' own states, for rank 0's one checkpoint
    if run.args.save_model and run.rank == 0:
        model = {"script": SCRIPT, "args": asdict(run.args), "run_name": run.run_name, "epoch": state.epoch,
                 **{name: run.saved[name].state_dict() for name in ("actor", "obs_norm", "goal_norm")},
                 "success_rate": success_rate}
        if success_rate > state.best_success:
            state.best_success = success_rate
            save_atomic(model, os.path.join(run.run_dir, "best_model.pt"))
        save_atomic({**model, **{name: module.state_dict() for name, module in run.saved.items()}, **own,
                     "world_size": run.world_size, "ranks": others, "episodes": state.episodes,
                     "env_steps": state.env_steps, "updates": state.updates, "best_success": state.best_success,
                     "wall_s": time.time() - run.start_time, "progress": state.rows},
                    os.path.join(run.run_dir, "checkpoint.pt"))
    if run.rank == 0:
        write_progress(os.path.join(run.run_dir, "progress.csv"), state.rows)


def report_cycle(run, state, log, epoch, cycle):
    """After each cycle: stop on a non-finite loss, the time estimate after the first, a progress line."""
    args = run.args
    for key, value in log.losses.items():
        if not torch.isfinite(value):
            fail(f"non-finite {key} in epoch {epoch + 1}, cycle {cycle + 1}; stopping. The last good "
                 f"checkpoint is {os.path.join(run.run_dir, 'checkpoint.pt')}.")
    if cycle == 0 and epoch == run.first_epoch:
        show_progress(time_estimate(log.rollout_s, log.update_s, log.n_updates, args, args.n_epochs - epoch), True)
    if sys.stdout.isatty() or (cycle + 1) % max(1, args.n_cycles // 5) == 0:
        sps = int((state.env_steps - log.start_step) / (time.time() - log.start_time))
        show_progress(f"epoch {epoch + 1}/{args.n_epochs} cycle {cycle + 1}/{args.n_cycles} "
                      f"episodes {state.episodes} SPS {sps}")


def sync_check(run, n_updates):  # under torchrun, every --sync-check-every updates
    if run.args.sync_check_every and n_updates % run.args.sync_check_every == 0:
        check_in_sync([m for m in run.saved.values() if isinstance(m, nn.Module)], f"after update {n_updates}")


def finish(run, writer):
    run.envs.close()
    run.eval_envs.close()
    writer.close()
    if distributed():
        dist.destroy_process_group()


def load_checkpoint(path, flag):
    """Load a file written by this script (weights_only=True) or exit with a clear message."""
    if not os.path.isfile(path):
        fail(f"{flag} {path!r}: no such file (expected a checkpoint.pt or best_model.pt written by {SCRIPT}.py).")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=True)  # mmap: every worker reads it
    except Exception as e:
        fail(f"{flag} {path!r} is not a readable checkpoint (truncated or not a torch file: {type(e).__name__}).")
    if not isinstance(ckpt, dict) or ckpt.get("script") != SCRIPT:
        found = ckpt.get("script") if isinstance(ckpt, dict) else None
        fail(f"{flag} {path!r} was not written by {SCRIPT}.py (found script={found!r}).")
    if flag == "--resume" and "buffer" not in ckpt:
        fail(f"--resume {path!r} is a saved model without training state; resume from checkpoint.pt.")
    return ckpt


def save_atomic(obj, path):
    """Write to a temporary file in the same folder, then rename: a kill never leaves half a file. A Ctrl-C
    during the write is held until the file is in place, then stops the run as usual."""
    held = []
    on_ctrl_c = signal.signal(signal.SIGINT, lambda signum, frame: held.append(signum))
    try:
        with open(f"{path}.tmp", "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(f"{path}.tmp", path)
    finally:
        signal.signal(signal.SIGINT, on_ctrl_c)
    if held:
        signal.raise_signal(signal.SIGINT)


def write_progress(path, rows):
    with open(f"{path}.tmp", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=PROGRESS_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(f"{path}.tmp", path)


def time_estimate(rollout_s, update_s, n_updates, args, epochs_left):
    """One epoch and the rest of the run at the first cycle's speed (test episodes costed as rollouts)."""
    def words(s):
        return f"{s:.0f} s" if s < 120 else f"{s / 60:.0f} min" if s < 7200 else f"{s / 3600:.1f} h"

    epoch_s = args.n_cycles * (rollout_s + update_s) + rollout_s / args.num_envs * args.n_test_rollouts
    return (f"first cycle: {args.num_envs} episodes in {rollout_s:.1f} s, {n_updates} updates in {update_s:.1f} s; "
            f"at this speed one epoch takes about {words(epoch_s)}, the {epochs_left} epoch(s) to go about "
            f"{words(epoch_s * epochs_left)}")


def show_progress(text, final=False):  # in place on a terminal, plain lines otherwise
    if sys.stdout.isatty():
        print(f"\r\033[K{text}", end="\n" if final else "", flush=True)
    else:
        print(text, flush=True)


# Shared by gcqs.py, ddpg_her.py, wgcsl.py, antmaze_gcqs.py
# Many workers under torchrun (docs/torchrun.md): one env set, buffer and exploration per worker;
# rank 0's parameters broadcast once, gradients and normaliser sums summed. A plain run starts no group.
def init_distributed(args):
    """(rank, world_size), joining torchrun's group where it set RANK, WORLD_SIZE, LOCAL_RANK; (0, 1) in a plain run."""
    names = ("RANK", "WORLD_SIZE", "LOCAL_RANK")
    if not any(name in os.environ for name in names):
        return 0, 1
    if not all(name in os.environ for name in names):
        fail(f"only some of torchrun's {', '.join(names)} are set: start the script with torchrun or plain python.")
    if args.evaluate is not None:
        fail("--evaluate runs in one process: start it with python, not torchrun.")
    rank, world_size, local_rank = (int(os.environ[name]) for name in names)
    gpus, backend = torch.cuda.device_count(), args.dist_backend
    if backend == "auto":
        backend = "nccl" if args.cuda and gpus > local_rank else "gloo"
    if backend == "nccl" and gpus <= local_rank:
        fail(f"--dist-backend nccl: rank {rank} (LOCAL_RANK {local_rank}) sees {gpus} GPU(s); nccl needs one per "
             f"worker (use --dist-backend gloo).")
    if backend == "nccl":
        torch.cuda.set_device(local_rank)
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})  # before the group starts its threads
    try:
        dist.init_process_group(backend, timeout=timedelta(seconds=args.dist_timeout_s))
    except Exception as e:
        fail(f"rank {rank}: the rendezvous of {world_size} workers failed within --dist-timeout-s "
             f"{args.dist_timeout_s:g} ({type(e).__name__}: {(str(e) or ' ').splitlines()[0]}).")

    def stop(why):  # checkpoints are written to a temporary file and renamed: none is left half-written
        print(f"error: rank {rank}: {why}; stopping. The last checkpoint.pt is intact.", file=sys.stderr, flush=True)
        os._exit(2)

    def lost_worker(kind, error, trace):  # a dead peer shows as a DistError, or from gloo as a RuntimeError
        if isinstance(error, dist.DistError) or (isinstance(error, RuntimeError) and "gloo" in str(error)):
            stop(f"lost contact with the other workers ({kind.__name__}: {(str(error) or ' ').splitlines()[0]})")
        sys.__excepthook__(kind, error, trace)

    def stopped():  # torchrun's SIGTERM when another worker ends; a thread, as a blocked collective may not return
        signal.sigwait({signal.SIGTERM})
        stop("stopped by torchrun (another worker ended, see torchrun's message)")

    sys.excepthook = lost_worker
    threading.Thread(target=stopped, daemon=True).start()
    if rank > 0:
        sys.stdout = open(os.devnull, "w")  # only rank 0 prints (errors still go to stderr)
    return rank, world_size


def distributed():
    return dist.is_available() and dist.is_initialized()


def rank_seed(seed, rank):  # rank 0 and a plain run keep `seed`; the envs' streams are 0 and 1
    return seed if rank == 0 else int(np.random.SeedSequence([seed, 2, rank]).generate_state(1)[0])


def broadcast_parameters(*modules):  # rank 0's parameters and buffers on every rank
    flat_collective([t for m in modules for t in [*m.parameters(), *m.buffers()]], lambda x: dist.broadcast(x, 0))


def all_reduce_grads(module):  # summed, as the baselines' MPI Allreduce (with Adam, sum or mean differ only in eps)
    flat_collective([p.grad for p in module.parameters() if p.grad is not None], dist.all_reduce)


def mean_over_ranks(value):
    return float(sum_over_ranks(float(value))[0]) / dist.get_world_size() if distributed() else value


def flat_collective(tensors, op):  # `op` on the tensors flattened into one, the result copied back; plain run: nothing
    if not distributed() or not tensors:
        return
    flat = torch.cat([t.detach().flatten() for t in tensors])
    flat = flat.to(torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else "cpu")
    op(flat)
    with torch.no_grad():
        for t, value in zip(tensors, flat.split([t.numel() for t in tensors])):
            t.copy_(value.view_as(t))


def sum_over_ranks(*values):  # numbers or float64 arrays summed over all ranks in one collective; ints stay ints
    if not distributed():
        return values
    parts = [torch.as_tensor(np.asarray(value, np.float64)) for value in values]
    flat_collective(parts, dist.all_reduce)
    return tuple(int(round(float(p))) if isinstance(v, int) else p.numpy() for v, p in zip(values, parts))


def broadcast_object(obj):  # rank 0's `obj` on every rank (e.g. the run name, which carries rank 0's clock)
    box = [obj]
    if distributed():
        dist.broadcast_object_list(box, src=0)
    return box[0]


def gather_rank_states(state):  # rank 0 gets every other rank's own state in rank order, others None; plain: []
    if not distributed():
        return []
    states = [None] * dist.get_world_size() if dist.get_rank() == 0 else None
    dist.gather_object(state, states, dst=0)
    return states[1:] if states is not None else None


def check_in_sync(modules, where):  # every parameter bitwise equal on all ranks (min == max), or all stop
    if distributed():
        flat = torch.cat([p.detach().flatten() for module in modules for p in module.parameters()])
        low, minus_high = flat.clone(), -flat  # the minimum of -x is minus the maximum: one collective for both
        flat_collective([low, minus_high], lambda x: dist.all_reduce(x, dist.ReduceOp.MIN))
        if differ := int((low != -minus_high).sum()):
            fail(f"rank {dist.get_rank()}: {differ} of {low.numel()} parameters differ across the "
                 f"{dist.get_world_size()} workers {where}; the workers have drifted apart, stopping.")


class SilentWriter:  # the TensorBoard writer of ranks other than 0: only rank 0 writes
    def __getattr__(self, name):
        return lambda *args, **kwargs: None


if __name__ == "__main__":
    main(tyro.cli(Args))
