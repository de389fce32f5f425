# WGCSL (Weighted Goal-Conditioned Supervised Learning, Yang et al. 2022), online, in one file. Docs: README.md
"""WGCSL on goal-conditioned Fetch / Hand tasks (gymnasium-robotics), the GCQS paper's baseline.

Reading guide: Args -> env factory and the per-task WGCSL defaults -> normaliser -> replay buffer,
`future` relabeller and the critic's goals -> deterministic actor and Q critic -> the three weights
(DRW x GEAW x BAW) and the FIFO of advantages -> one update -> the training loop.

WGCSL regresses the policy onto buffer actions for hindsight goals g', each sample weighted by
w = gamma^(i-t-1) * clip(exp(A(s, a, g')), 0, adv_clip) * baw(A): the discounted relabelling weight
(DRW), the goal-conditioned exponential advantage weight (GEAW) and the best-advantage weight (BAW).
With `--no-discount-weight --no-adv-weight --no-baw` every weight is 1: plain GCSL.
As in the public code, rewards are shifted to 0 / 1 (env reward + 1) for the critic and the
advantage, so the TD target's clip to +-1/(1-gamma) keeps Q in [0, 1/(1-gamma)] (with -1 / 0 rewards
V would shift by -1/(1-gamma) and A would not change). The squared error is averaged over the action
dimensions, also as the public code: mean(w * ||a - pi(s, g')||^2) / act_dim.

It follows the authors' public code (YangRui2015, `wgcsl/algo/supervised_sampler.py`, `wgcsl.py`).
Where this script differs from it:
- Settings of the training loop are the shared ones of gcqs.py (`n_cycles`, `num_envs`,
  `n_batches`, `n_update_blocks`, `gamma` 0.98, `n_test_rollouts`), so the three scripts compare at
  equal settings; the public code's per-task `n_cycles` / `n_batches` and its gamma = 1 - 1/T (0.98
  for T=50, 0.99 for T=100) are not used. Its own learning rates (5e-4), polyak (0.9), per-task
  batch size (512 / 128) and `baw_delta` (0.01 / 0.15) are the defaults here, except on FetchPush:
  batch 1024 and 50 epochs, the settings at which it was measured learning here.
- The public code collects 20 uniformly random episodes before training (`random_init`); like
  gcqs.py, this script has no warm-up.
- The normaliser floors the std at 0.01 (the baselines value all three scripts share); the public
  WGCSL config uses 1e-4.
- The public code trains no critic in the GCSL and discount-only modes (the critic is unused
  there); here the critic is always trained, so its loss columns are filled; in those modes it has
  no effect on the policy.
- The FIFO of advantages and the rising percentile are module globals in the public code; here
  they are one object that the checkpoint saves, so `--resume` continues them exactly.
- Single process: the public code's MPI workers are not implemented.
- Actions are stored and fed to the networks in [-1, 1] (divided by the env's max action).
"""
import csv
import difflib
import os
import random
import re
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass
from datetime import timedelta
from typing import Literal, Optional

import gymnasium as gym
import gymnasium_robotics
import imageio
import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
import tyro
from torch.utils.tensorboard import SummaryWriter

gym.register_envs(gymnasium_robotics)
SCRIPT = "wgcsl"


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
    """if toggled, save a GIF of the first test episode of each epoch to `runs/{run_name}/videos/`
    (headless: uses MUJOCO_GL=egl unless MUJOCO_GL is set)"""

    env_id: str = "FetchPush-v4"
    """the id of the environment (`FetchPush-v2`/`-v3` are accepted as aliases of `-v4`)"""
    n_epochs: Optional[int] = None
    """number of epochs. Default (None): 50 for FetchPush, 20 otherwise (the GCQS paper's length for
    Fetch). At 20 epochs of the one-block protocol WGCSL stays at the zero-action level on
    FetchPush here; at 50 (the length the baselines' single-process code runs FetchPush) it passed
    0.45 after 39,000 episodes (README, "Results"). With `--resume`: the checkpoint's own"""
    n_cycles: int = 50
    """collect/update cycles per epoch"""
    num_envs: int = 20
    """episodes collected per cycle, in parallel envs (20 gives the paper's 1000 episodes per epoch).
    Under torchrun, per worker: a cycle collects WORLD_SIZE x num_envs episodes; Table 1's 16 workers
    x 2 rollouts is `torchrun --nproc-per-node 16 wgcsl.py --num-envs 2 --batch-size 256`"""
    n_batches: int = 40
    """gradient updates in one block; the target networks take a Polyak step after each block"""
    n_update_blocks: int = 1
    """blocks of `n_batches` updates per cycle. 1 is the CPU form of the GCQS paper's code; its GPU
    runs did T*num_envs//(2*n_batches)+1 = 13 blocks for Fetch"""
    batch_size: Optional[int] = None
    """minibatch size of one update. Default (None): 1024 for FetchPush (as gcqs.py and ddpg_her.py,
    the batch at which it was measured learning here; WGCSL's code uses 512), else WGCSL's per-task
    value, 512 for FetchSlide, FetchPickAndPlace and HandReach, 128 otherwise. Under torchrun,
    per worker: each samples its own buffer and the summed gradient covers WORLD_SIZE x batch_size samples"""
    buffer_size: int = 1_000_000
    """replay buffer size in transitions (stored as whole episodes)"""
    gamma: float = 0.98
    """discount factor (of the critic and of the DRW weight gamma^(i-t-1))"""
    polyak: float = 0.9
    """target <- polyak * target + (1 - polyak) * online, after each block of updates (WGCSL's
    0.9; gcqs.py uses the GCQS paper's 0.95)"""
    actor_lr: float = 5e-4
    """Adam learning rate of the actor (WGCSL's 5e-4; gcqs.py uses 1e-3)"""
    critic_lr: float = 5e-4
    """Adam learning rate of the critic (WGCSL's 5e-4; gcqs.py uses 1e-3)"""
    hidden_dim: int = 256
    """width of the 3 hidden layers of actor and critic"""
    relabel_ratio: float = 0.8
    """probability that a critic sample keeps its relabelled future goal (the rest go back to the
    episode's desired goal); the policy's samples are all relabelled, as in the public code"""
    discount_weight: bool = True
    """weight each policy sample by the discounted relabelling weight gamma^(i-t-1) (DRW)"""
    adv_weight: bool = True
    """weight each policy sample by clip(exp(A), 0, adv_clip) (GEAW)"""
    baw: bool = True
    """weight each policy sample by 1 if its advantage is in the best (100 - p) % of the recent
    ones, else 0.05 (BAW). `--no-discount-weight --no-adv-weight --no-baw` is GCSL"""
    adv_clip: float = 10.0
    """upper clip of the exponential advantage weight"""
    baw_delta: Optional[float] = None
    """rise of the BAW percentile p per policy update. Default (None): WGCSL's per-task value,
    0.15 for FetchReach, 0.01 for FetchPush, FetchSlide, FetchPickAndPlace and HandReach, 0.1
    otherwise (the public code's fallback)"""
    baw_max: float = 80.0
    """the BAW percentile p stops rising at this value"""
    random_eps: float = 0.3
    """probability of a uniform random action during collection"""
    noise_eps: float = 0.2
    """std of the Gaussian exploration noise (times max action) during collection"""
    env_action_noise: float = 0.0
    """std of Gaussian noise (times max action) added to every action before the env executes
    it, in training and test episodes alike; the stored action is the chosen one (GCQS paper, D.4)"""
    n_test_rollouts: int = 100
    """deterministic test episodes after each epoch"""
    save_model: bool = True
    """save `checkpoint.pt` after every epoch and `best_model.pt` at the best eval success"""
    resume: Optional[str] = None
    """path of a `checkpoint.pt` to continue from (its settings are kept; `--n-epochs` and
    `--cuda` come from this command line)"""
    evaluate: Optional[str] = None
    """path of a saved model or checkpoint: run the test episodes with it, log, train nothing"""
    dist_backend: Literal["auto", "gloo", "nccl"] = "auto"
    """under torchrun, the torch.distributed backend. auto: nccl with `--cuda` where this worker sees
    a GPU (one per LOCAL_RANK), gloo otherwise; every worker must pick the same"""
    dist_timeout_s: float = 600.0
    """under torchrun, seconds a worker waits at the rendezvous or a collective before it stops with
    an error (a dead worker's closed sockets are usually reported at once; rank 0 must save a
    checkpoint within this time while the others wait)"""
    sync_check_every: int = 100
    """under torchrun, every this many updates check that all workers hold identical parameters and
    stop if not (as baselines' MpiAdam checks every 100 steps); 0: only before each checkpoint"""


# ---------------------------------------------------------------------------------------------
# Environments
FETCH_ALIAS = re.compile(r"^(Fetch(?:Reach|Push|Slide|PickAndPlace)(?:Dense)?)-v[23]$")


def resolve_env_id(env_id):
    """Map the paper-era `-v2`/`-v3` Fetch ids to `-v4` (the only working version), with a notice."""
    match = FETCH_ALIAS.match(env_id)
    if match:
        new_id = f"{match.group(1)}-v4"
        print(f"notice: {env_id} is not registered in gymnasium-robotics 1.4; using {new_id}")
        return new_id
    return env_id


def check_env_id(env_id):
    """Exit with a clear message if `env_id` is unknown or not a goal-conditioned env."""
    if env_id not in gym.registry:
        close = difflib.get_close_matches(env_id, list(gym.registry), n=5, cutoff=0.6)
        hint = f" Closest registered ids: {', '.join(close)}." if close else ""
        fail(f"--env-id {env_id!r} is not a registered environment.{hint}")
    try:
        env = gym.make(env_id)
    except Exception as e:  # e.g. the mujoco-py based -v1 Fetch envs
        fail(f"--env-id {env_id!r} could not be created ({type(e).__name__}: {e}).")
    space, base = env.observation_space, env.unwrapped
    env.close()
    keys = {"observation", "achieved_goal", "desired_goal"}
    if not (isinstance(space, gym.spaces.Dict) and keys <= set(space.spaces)) or not hasattr(
        base, "compute_reward"
    ):
        fail(
            f"--env-id {env_id!r} is not goal-conditioned: WGCSL needs dict observations with keys "
            f"{sorted(keys)} and env.unwrapped.compute_reward (e.g. FetchPush-v4, HandReach-v3)."
        )


def make_env(env_id, render=False):
    def thunk():
        return gym.make(env_id, render_mode="rgb_array" if render else None)

    return thunk


def make_vec_env(env_id, n, seed, stream, render_first=False, rank=0):
    """`n` envs stepped in lockstep; no autoreset, so every episode is exactly T steps. Env seeds
    come from SeedSequence([seed, stream, rank]): no two seeds, streams (0 train, 1 test) or
    torchrun ranks share one. Rank 0 (and a plain run) uses SeedSequence([seed, stream])."""
    envs = gym.vector.SyncVectorEnv(
        [make_env(env_id, render_first and i == 0) for i in range(n)],
        autoreset_mode=gym.vector.AutoresetMode.DISABLED,
    )
    key = [seed, stream, rank] if rank > 0 else [seed, stream]
    envs.reset(seed=[int(s) for s in np.random.SeedSequence(key).generate_state(n)])
    return envs


def env_rng_states(envs):
    return [env.unwrapped.np_random.bit_generator.state for env in envs.envs]


def set_env_rng_states(envs, states):
    for env, state in zip(envs.envs, states):
        env.unwrapped.np_random.bit_generator.state = state


# Per-task settings: (batch_size, baw_delta, n_epochs). batch_size and baw_delta are the public
# code's, except FetchPush's batch (1024, as measured here; the public code's is 512); n_epochs is
# 50 for FetchPush, where 20 epochs at one block do not learn (README, "Results"). Other tasks get
# the public code's fallback and 20 epochs.
TASK_DEFAULTS = {"FetchReach": (128, 0.15, 20), "FetchPush": (1024, 0.01, 50), "FetchSlide": (512, 0.01, 20),
                 "FetchPickAndPlace": (512, 0.01, 20), "HandReach": (512, 0.01, 20)}
FALLBACK_DEFAULTS = (128, 0.1, 20)


def resolve_task_defaults(args):
    """Fill `batch_size`, `baw_delta` and `n_epochs` left at None with the task's value, with a notice."""
    task = args.env_id.split("-")[0].removesuffix("Dense")
    batch_size, baw_delta, n_epochs = TASK_DEFAULTS.get(task, FALLBACK_DEFAULTS)
    chosen = []
    if args.batch_size is None:
        args.batch_size = batch_size
        chosen.append(f"--batch-size {batch_size}")
    if args.baw_delta is None:
        args.baw_delta = baw_delta
        chosen.append(f"--baw-delta {baw_delta}")
    if args.n_epochs is None:
        args.n_epochs = n_epochs
        chosen.append(f"--n-epochs {n_epochs}")
    if chosen:
        print(f"notice: {', '.join(chosen)}: the default for {task if task in TASK_DEFAULTS else 'other tasks'} (wgcsl.py --help)")
    return args


# ---------------------------------------------------------------------------------------------
# Normaliser (running mean / std, as Plappert et al. 2018)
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
# Replay buffer of whole episodes, `future` relabelling, the critic's goals
class ReplayBuffer:
    """Episodes of T steps: obs[T+1], ag[T+1], g[T], actions[T], in a ring of whole episodes."""

    def __init__(self, buffer_size, T, obs_dim, goal_dim, act_dim):
        self.capacity, self.T = buffer_size // T, T
        self.data = {
            "obs": np.zeros((self.capacity, T + 1, obs_dim), np.float32),
            "ag": np.zeros((self.capacity, T + 1, goal_dim), np.float32),
            "g": np.zeros((self.capacity, T, goal_dim), np.float32),
            "actions": np.zeros((self.capacity, T, act_dim), np.float32),
        }
        self.ptr, self.size = 0, 0

    def store(self, episodes):
        n = len(episodes["obs"])
        idx = (self.ptr + np.arange(n)) % self.capacity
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
            value[: self.size] = state["data"][key].numpy()


def relabel_future(episodes, batch_size, relabel_ratio, compute_reward, rng):
    """Sample transitions (episode, t ~ U{0..T-1}); with probability `relabel_ratio` replace the
    goal by ag[t + offset], offset ~ U{1..T-t} (the public code's i = t + 1 + floor(U * (T - t))).
    Rewards from the env's
    compute_reward(ag[t+1], goal). `offset` is 0 where the original goal was kept."""
    n_episodes, T = episodes["actions"].shape[:2]
    ep = rng.integers(0, n_episodes, batch_size)
    t = rng.integers(0, T, batch_size)
    future_offset = (rng.random(batch_size) * (T - t)).astype(np.int64) + 1  # 1..T-t
    relabel = rng.random(batch_size) < relabel_ratio
    desired_goal = episodes["g"][ep, t]
    goal = np.where(relabel[:, None], episodes["ag"][ep, t + future_offset], desired_goal)
    ag_next = episodes["ag"][ep, t + 1]
    return {
        "obs": episodes["obs"][ep, t],
        "obs_next": episodes["obs"][ep, t + 1],
        "action": episodes["actions"][ep, t],
        "goal": goal,
        "desired_goal": desired_goal,
        "ag_next": ag_next,
        "reward": compute_reward(ag_next, goal, {}).astype(np.float32),
        "ep": ep,
        "t": t,
        "offset": np.where(relabel, future_offset, 0),
    }


def critic_goals(sample, relabel_ratio, compute_reward, rng):
    """Goals of the critic's copy of a policy sample (whose goals are all relabelled): each keeps
    its future goal g' with probability `relabel_ratio`, else goes back to the episode's desired
    goal (the public code's keep_origin_rate 0.2). Rewards shifted to 0 / 1 (env reward + 1)."""
    keep = rng.random(len(sample["goal"])) < relabel_ratio
    goal = np.where(keep[:, None], sample["goal"], sample["desired_goal"])
    return goal, compute_reward(sample["ag_next"], goal, {}).astype(np.float32) + 1.0


# ---------------------------------------------------------------------------------------------
# Networks
def mlp(in_dim, out_dim, hidden_dim):
    return nn.Sequential(
        nn.Linear(in_dim, hidden_dim),
        nn.ReLU(),
        nn.Linear(hidden_dim, hidden_dim),
        nn.ReLU(),
        nn.Linear(hidden_dim, hidden_dim),
        nn.ReLU(),
        nn.Linear(hidden_dim, out_dim),
    )


class Actor(nn.Module):
    """Deterministic policy pi(s, g) = tanh(MLP(s, g)) in [-1, 1] (times max action in the env)."""

    def __init__(self, obs_dim, goal_dim, act_dim, hidden_dim=256):
        super().__init__()
        self.net = mlp(obs_dim + goal_dim, act_dim, hidden_dim)

    def forward(self, x):
        return torch.tanh(self.net(x))


class Critic(nn.Module):
    """Q(s, g, a) on normalised (s, g) and a in [-1, 1]; returns (B,)."""

    def __init__(self, obs_dim, goal_dim, act_dim, hidden_dim=256):
        super().__init__()
        self.net = mlp(obs_dim + goal_dim + act_dim, 1, hidden_dim)

    def forward(self, x, a):
        return self.net(torch.cat([x, a], -1)).squeeze(-1)


def soft_update(target, online, polyak):
    with torch.no_grad():
        for p_target, p in zip(target.parameters(), online.parameters()):
            p_target.lerp_(p, 1.0 - polyak)


# ---------------------------------------------------------------------------------------------
# The WGCSL weights: DRW x GEAW x BAW
ADV_QUEUE_SIZE = 50_000  # advantages the BAW percentile is taken over
BAW_LOW_WEIGHT = 0.05  # BAW weight of a sample below the percentile


class AdvantageQueue:
    """FIFO of the last `capacity` advantages and the BAW percentile p. Each policy update pushes
    its batch's advantages, raises p by `delta` up to `max_percentile` and returns the p-th
    percentile of the FIFO (linear interpolation). As in the public code, p starts at 0 and is
    raised before use, so update k uses p = min(k * delta, max_percentile)."""

    def __init__(self, delta, max_percentile=80.0, capacity=ADV_QUEUE_SIZE):
        self.delta, self.max_percentile, self.capacity = delta, max_percentile, capacity
        self.values = np.zeros(capacity, np.float64)
        self.ptr, self.size, self.percentile = 0, 0, 0.0

    def update(self, advantages):
        new = np.asarray(advantages, np.float64).reshape(-1)[-self.capacity:]
        self.values[(self.ptr + np.arange(len(new))) % self.capacity] = new
        self.ptr, self.size = (self.ptr + len(new)) % self.capacity, min(self.size + len(new), self.capacity)
        self.percentile = min(self.percentile + self.delta, self.max_percentile)
        return float(np.percentile(self.values[: self.size], self.percentile))

    def state_dict(self):
        return {"values": torch.from_numpy(self.values.copy()), "ptr": self.ptr, "size": self.size,
                "percentile": self.percentile}

    def load_state_dict(self, state):
        self.values = state["values"].numpy().copy()
        self.ptr, self.size, self.percentile = state["ptr"], state["size"], state["percentile"]


def compute_advantage(x, x_next, reward, actor, critic, gamma):
    """A(s, a, g') = r + gamma V(s', g') - V(s, g'), V(s, g) = Q(s, pi(s, g), g) from the online
    networks. x, x_next: normalised (s, g') and (s', g'); reward: 0 / 1."""
    with torch.no_grad():
        xs = torch.cat([x, x_next])
        value, next_value = critic(xs, actor(xs)).chunk(2)
    return reward + gamma * next_value - value


def wgcsl_weights(advantage, offset, gamma, percentile_threshold, adv_clip=10.0, discount_weight=True,
                  adv_weight=True, baw=True):
    """Per-sample policy weight w = DRW * GEAW * BAW; all ones with every factor off (GCSL).
    advantage: (B,); offset: (B,) relabel offsets 1..T-t (the goal is ag[t + offset], so the public
    code's i - t - 1 is offset - 1); percentile_threshold: BAW's p-th percentile of recent advantages."""
    w = torch.ones_like(advantage)
    if discount_weight:  # DRW: gamma^(i-t-1)
        w = w * gamma ** (offset - 1).to(advantage.dtype)
    if adv_weight:  # GEAW: clip(exp(A), 0, adv_clip)
        w = w * torch.clamp(torch.exp(advantage), 0.0, adv_clip)
    if baw:  # BAW: 1 for the best advantages, 0.05 for the rest
        w = w * torch.where(advantage >= percentile_threshold, 1.0, BAW_LOW_WEIGHT)
    return w


# ---------------------------------------------------------------------------------------------
# One update: weighted supervised policy step, then the critic's TD step
def update(batch, actor, actor_target, critic, critic_target, actor_optimizer, critic_optimizer, adv_queue, args):
    """batch: normalised tensors obs, obs_next, action; goal (g', every sample relabelled), reward
    (0 / 1 for g'), offset; critic_goal (g' or the desired goal g) and critic_reward (0 / 1)."""
    x = torch.cat([batch["obs"], batch["goal"]], -1)
    x_next = torch.cat([batch["obs_next"], batch["goal"]], -1)

    # weights from the networks before this update, as in the public code
    threshold = None
    if args.adv_weight or args.baw:
        advantage = compute_advantage(x, x_next, batch["reward"], actor, critic, args.gamma)
        if args.baw:
            threshold = adv_queue.update(advantage.cpu().numpy())
    else:
        advantage = torch.zeros_like(batch["reward"])
    weights = wgcsl_weights(advantage, batch["offset"], args.gamma, threshold, args.adv_clip,
                            args.discount_weight, args.adv_weight, args.baw)
    # weighted GCSL loss: mean(w * ||a - pi(s, g')||^2 / act_dim)
    actor_loss = (weights * ((actor(x) - batch["action"]) ** 2).mean(-1)).mean()
    actor_optimizer.zero_grad()
    actor_loss.backward()
    all_reduce_grads(actor)
    actor_optimizer.step()

    # critic: y = clip(r + gamma * Q'(s', pi'(s', g), g), -1/(1-gamma), 1/(1-gamma)), g = g' or desired
    x_c = torch.cat([batch["obs"], batch["critic_goal"]], -1)
    x_c_next = torch.cat([batch["obs_next"], batch["critic_goal"]], -1)
    with torch.no_grad():
        q_next = critic_target(x_c_next, actor_target(x_c_next))
        clip_return = 1.0 / (1.0 - args.gamma)
        y = torch.clamp(batch["critic_reward"] + args.gamma * q_next, -clip_return, clip_return)
    q = critic(x_c, batch["action"])
    critic_loss = ((q - y) ** 2).mean()
    critic_optimizer.zero_grad()
    critic_loss.backward()
    all_reduce_grads(critic)
    critic_optimizer.step()

    return {
        "critic_loss": critic_loss.detach(),
        "actor_loss": actor_loss.detach(),
        "mean_q": q.mean().detach(),
        "mean_weight": weights.mean(),
    }


# ---------------------------------------------------------------------------------------------
# Rollouts
def policy_action(actor, obs_norm, goal_norm, obs, goal, device):
    """One forward pass over all envs: pi(s, g) in [-1, 1]."""
    x = np.concatenate([obs_norm.normalize(obs), goal_norm.normalize(goal)], -1)
    with torch.no_grad():
        return actor(torch.as_tensor(x, device=device)).cpu().numpy()


def rollout(envs, T, actor, obs_norm, goal_norm, args, rng, device, explore, frames=None):
    """Run one T-step episode in each env (reset samples the desired goals g ~ p(g)).
    Returns the episodes, success at the last step, and the first step of success (-1: none)."""
    n, max_action = envs.num_envs, envs.single_action_space.high
    ob, _ = envs.reset()
    obs, ag, g, actions = [ob["observation"]], [ob["achieved_goal"]], [], []
    first_success = np.full(n, -1)
    for t in range(T):
        g.append(ob["desired_goal"])
        a = policy_action(actor, obs_norm, goal_norm, ob["observation"], ob["desired_goal"], device)
        if explore:
            a = np.clip(a + args.noise_eps * rng.standard_normal(a.shape), -1.0, 1.0)
            random_action = rng.random(n) < args.random_eps
            a = np.where(random_action[:, None], rng.uniform(-1.0, 1.0, a.shape), a).astype(np.float32)
        executed = a
        if args.env_action_noise > 0:  # GCQS paper, D.4: noisy actuators
            executed = np.clip(a + args.env_action_noise * rng.standard_normal(a.shape), -1.0, 1.0)
        ob, _, _, _, info = envs.step(executed * max_action)
        if frames is not None:
            frames.append(envs.envs[0].render())
        success = np.asarray(info["is_success"], dtype=bool)
        first_success[(first_success < 0) & success] = t + 1
        obs.append(ob["observation"]), ag.append(ob["achieved_goal"]), actions.append(a)
    episodes = {
        "obs": np.stack(obs, 1),
        "ag": np.stack(ag, 1),
        "g": np.stack(g, 1),
        "actions": np.stack(actions, 1).astype(np.float32),
    }
    return episodes, success.astype(np.float64), first_success


def evaluate_policy(envs, T, actor, obs_norm, goal_norm, args, rng, device, frames=None):
    """Success rate over `n_test_rollouts` test episodes and the lengths of the successful ones."""
    successes, lengths = [], []
    while len(successes) < args.n_test_rollouts:
        _, success, first = rollout(envs, T, actor, obs_norm, goal_norm, args, rng, device, False, frames)
        frames = None  # only the first batch of episodes is filmed
        successes.extend(success)
        lengths.extend(first)
    successes = np.array(successes[: args.n_test_rollouts])
    lengths = np.array(lengths[: args.n_test_rollouts])
    return float(successes.mean()), lengths[(successes > 0) & (lengths > 0)]


# ---------------------------------------------------------------------------------------------
# Input checks, checkpoints
def fail(message):
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def validate_args(args):
    """Reject bad settings before any work: every message says what is wrong and what is right.
    `batch_size`, `baw_delta` and `n_epochs` may be None (the per-task default, filled in later)."""
    for name in ("n_epochs", "n_cycles", "num_envs", "n_batches", "n_update_blocks", "batch_size",
                 "buffer_size", "hidden_dim", "n_test_rollouts"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            fail(f"--{name.replace('_', '-')} must be a positive integer, got {value}.")
    for name in ("relabel_ratio", "random_eps", "polyak"):
        value = getattr(args, name)
        if not 0.0 <= value <= 1.0:
            fail(f"--{name.replace('_', '-')} is a probability/fraction and must be in [0, 1], got {value}.")
    if not 0.0 <= args.gamma < 1.0:
        fail(f"--gamma must be in [0, 1), got {args.gamma}.")
    for name in ("noise_eps", "env_action_noise", "baw_delta"):
        value = getattr(args, name)
        if value is not None and not value >= 0.0:
            fail(f"--{name.replace('_', '-')} must be >= 0, got {value}.")
    for name in ("actor_lr", "critic_lr", "dist_timeout_s", "adv_clip"):
        value = getattr(args, name)
        if not value > 0.0:
            fail(f"--{name.replace('_', '-')} must be > 0, got {value}.")
    if args.sync_check_every < 0:
        fail(f"--sync-check-every must be >= 0 (0: only before each checkpoint), got {args.sync_check_every}.")
    if not 0.0 <= args.baw_max <= 100.0:
        fail(f"--baw-max is a percentile and must be in [0, 100], got {args.baw_max}.")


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
    """Write to a temporary file in the same folder, then rename: a kill never leaves half a file."""
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


PROGRESS_COLUMNS = ["epoch", "episodes", "env_steps", "updates", "success_rate", "train_success_rate",
                    "critic_loss", "actor_loss", "mean_q", "mean_weight", "baw_percentile",
                    "wall_s", "rollout_s", "update_s", "eval_s"]


def write_progress(path, rows):
    tmp = f"{path}.tmp"
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=PROGRESS_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def time_estimate(rollout_s, update_s, n_updates, args, epochs_left):
    """What one epoch and the rest of the run take at the speed of the first cycle; test episodes
    are costed as rollouts of the same length."""
    def words(seconds):
        return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.0f} min" if seconds < 7200 else \
            f"{seconds / 3600:.1f} h"

    epoch_s = args.n_cycles * (rollout_s + update_s) + rollout_s / args.num_envs * args.n_test_rollouts
    return (f"first cycle: {args.num_envs} episodes in {rollout_s:.1f} s, {n_updates} updates in {update_s:.1f} s; "
            f"at this speed one epoch takes about {words(epoch_s)}, the {epochs_left} epoch(s) to go about "
            f"{words(epoch_s * epochs_left)}")


def show_progress(text, final=False):
    """In place on a terminal, plain lines otherwise."""
    if sys.stdout.isatty():
        print(f"\r\033[K{text}", end="\n" if final else "", flush=True)
    else:
        print(text, flush=True)


# ---------------------------------------------------------------------------------------------
# Many workers under torchrun: the baselines' MPI scheme (one env set, buffer and exploration per
# worker; parameters broadcast once, gradients summed, normaliser sums summed) on torch.distributed
def init_distributed(args):
    """Join torchrun's process group when it set RANK, WORLD_SIZE and LOCAL_RANK and return
    (rank, world_size); a plain run starts no group and returns (0, 1). Ranks other than 0 print
    nothing to stdout (their errors still go to stderr)."""
    names = ("RANK", "WORLD_SIZE", "LOCAL_RANK")
    found = [name in os.environ for name in names]
    if not any(found):
        return 0, 1
    if not all(found):
        fail(f"only some of torchrun's {', '.join(names)} are set: start the script with torchrun or plain python.")
    if args.evaluate is not None:
        fail("--evaluate runs in one process: start it with python, not torchrun.")
    rank, world_size, local_rank = (int(os.environ[name]) for name in names)
    backend = args.dist_backend
    if backend == "auto":
        backend = "nccl" if args.cuda and torch.cuda.device_count() > local_rank else "gloo"
    if backend == "nccl":
        if torch.cuda.device_count() <= local_rank:
            fail(f"--dist-backend nccl: rank {rank} (LOCAL_RANK {local_rank}) sees {torch.cuda.device_count()} "
                 f"GPU(s); nccl needs one per worker (use --dist-backend gloo).")
        torch.cuda.set_device(local_rank)
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})  # before the group starts its threads
    try:
        dist.init_process_group(backend, timeout=timedelta(seconds=args.dist_timeout_s))
    except Exception as e:
        fail(f"rank {rank}: the rendezvous of {world_size} workers failed within --dist-timeout-s "
             f"{args.dist_timeout_s:g} ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}).")

    def lost_worker(kind, error, trace):
        # a peer that died shows as a DistError, or from gloo as a RuntimeError naming its transport
        if not (isinstance(error, dist.DistError) or (isinstance(error, RuntimeError) and "gloo" in str(error))):
            return sys.__excepthook__(kind, error, trace)
        print(f"error: rank {rank}: lost contact with the other workers ({type(error).__name__}: "
              f"{str(error).splitlines()[0] if str(error) else ''}); stopping. The last checkpoint.pt is intact.",
              file=sys.stderr)
        os._exit(2)

    def stopped():  # torchrun ends every worker with SIGTERM when one of them fails
        signal.sigwait({signal.SIGTERM})
        print(f"error: rank {rank}: stopped by torchrun (another worker ended, see torchrun's message); "
              f"the last checkpoint.pt is intact.", file=sys.stderr, flush=True)
        os._exit(2)  # checkpoints are written to a temporary file and renamed: none is left half-written

    sys.excepthook = lost_worker
    # A Python signal handler would run only once the main thread leaves a blocking collective (a
    # dead peer's may not return before torchrun's SIGKILL), so a thread waits for the signal instead
    threading.Thread(target=stopped, daemon=True).start()
    if rank > 0:
        sys.stdout = open(os.devnull, "w")
    return rank, world_size


def rank_seed(seed, rank):
    """This worker's seed of python, numpy and torch, from SeedSequence([seed, 2, rank]) (stream 2,
    beside the envs' 0 and 1); rank 0 (and a plain run) keeps `seed` itself."""
    return seed if rank == 0 else int(np.random.SeedSequence([seed, 2, rank]).generate_state(1)[0])


def distributed():
    return dist.is_available() and dist.is_initialized()


def backend_device():
    """Where the collectives take tensors: the GPU for nccl, the CPU for gloo."""
    return torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else torch.device("cpu")


def broadcast_parameters(*modules):
    """Rank 0's parameters and buffers on every rank (the same initial networks everywhere)."""
    if not distributed():
        return
    tensors = [t for module in modules for t in [*module.parameters(), *module.buffers()]]
    flat = torch.cat([t.detach().flatten() for t in tensors]).to(backend_device())
    dist.broadcast(flat, src=0)
    with torch.no_grad():
        for t, value in zip(tensors, flat.split([t.numel() for t in tensors])):
            t.copy_(value.view_as(t))


def all_reduce_grads(module):
    """Sum each gradient over all ranks before the optimiser step, as the baselines' MPI Allreduce
    (SUM); with Adam a sum and a mean differ only in eps. Nothing in a plain run."""
    if not distributed():
        return
    grads = [p.grad for p in module.parameters() if p.grad is not None]
    flat = torch.cat([g.flatten() for g in grads]).to(backend_device())
    dist.all_reduce(flat)
    for g, value in zip(grads, flat.split([g.numel() for g in grads])):
        g.copy_(value.view_as(g))


def sum_over_ranks(*values):
    """Elementwise sums of numbers or float64 arrays over all ranks, in one collective; an int stays
    an int. A plain run returns them unchanged."""
    if not distributed():
        return values
    parts = [np.asarray(value, np.float64) for value in values]
    flat = torch.from_numpy(np.concatenate([part.ravel() for part in parts])).to(backend_device())
    dist.all_reduce(flat)
    flat = flat.cpu().numpy()
    sums, start = [], 0
    for value, part in zip(values, parts):
        total = flat[start: start + part.size].reshape(part.shape)
        sums.append(int(round(float(total))) if isinstance(value, int) else total)
        start += part.size
    return tuple(sums)


def mean_over_ranks(value):
    """The mean of a number over all ranks (each rank's test success, over equal episode counts)."""
    if not distributed():
        return value
    return float(sum_over_ranks(float(value))[0]) / dist.get_world_size()


def broadcast_object(obj):
    """Rank 0's `obj` on every rank (e.g. the run name, which carries rank 0's clock)."""
    if not distributed():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def gather_rank_states(state):
    """Rank 0 gets the list of every other rank's own state (buffer, RNG states), in rank order,
    to store in its checkpoint; the other ranks get None. A plain run has no other ranks: []."""
    if not distributed():
        return []
    states = [None] * dist.get_world_size() if dist.get_rank() == 0 else None
    dist.gather_object(state, states, dst=0)
    return states[1:] if states is not None else None


def check_in_sync(modules, where):
    """Drift check: every parameter must be bitwise equal on all ranks (elementwise min == max over
    ranks, two collectives); stop every rank with a clear error if not."""
    if not distributed():
        return
    flat = torch.cat([p.detach().flatten() for module in modules for p in module.parameters()]).to(backend_device())
    low, high = flat.clone(), flat.clone()
    dist.all_reduce(low, dist.ReduceOp.MIN)
    dist.all_reduce(high, dist.ReduceOp.MAX)
    differ = int((low != high).sum())
    if differ:
        fail(f"rank {dist.get_rank()}: {differ} of {flat.numel()} parameters differ across the "
             f"{dist.get_world_size()} workers {where}; the workers have drifted apart, stopping.")


class SilentWriter:
    """The TensorBoard writer of ranks other than 0: only rank 0 writes."""

    def __getattr__(self, name):
        return lambda *args, **kwargs: None


if __name__ == "__main__":
    args = tyro.cli(Args)
    validate_args(args)
    ckpt = None
    if args.resume is not None and args.evaluate is not None:
        fail("--resume and --evaluate exclude each other: give one.")
    rank, world_size = init_distributed(args)  # (0, 1) in a plain run
    if args.resume is not None:
        ckpt = load_checkpoint(args.resume, "--resume")
        keep = {"n_epochs": ckpt["args"]["n_epochs"] if args.n_epochs is None else args.n_epochs, "cuda": args.cuda, "capture_video": args.capture_video,
                "resume": args.resume, "evaluate": None, "dist_backend": args.dist_backend,
                "dist_timeout_s": args.dist_timeout_s}
        args = Args(**{**ckpt["args"], **keep})
        validate_args(args)
        if ckpt.get("world_size", 1) != world_size:
            saved = ckpt.get("world_size", 1)
            how = "plain python" if saved == 1 else f"torchrun --nproc-per-node {saved} (or as many workers over --nnodes)"
            fail(f"--resume {args.resume!r} was written by {saved} worker(s) and holds each one's buffer and RNG "
                 f"state; this run has {world_size}. Resume it with {how}.")
        if args.n_epochs <= ckpt["epoch"]:
            fail(f"--n-epochs {args.n_epochs}: the checkpoint has already finished {ckpt['epoch']} epochs.")
    elif args.evaluate is not None:
        ckpt = load_checkpoint(args.evaluate, "--evaluate")
        args.env_id = ckpt["args"]["env_id"]
        args.hidden_dim = ckpt["args"]["hidden_dim"]
    args.env_id = resolve_env_id(args.env_id)
    check_env_id(args.env_id)
    if args.evaluate is None:
        resolve_task_defaults(args)

    if args.resume is not None:
        run_name, run_dir = ckpt["run_name"], os.path.dirname(os.path.abspath(args.resume))
    else:
        tag = "eval" if args.evaluate is not None else args.exp_name
        run_name = broadcast_object(f"{args.env_id}__{tag}__{args.seed}__{int(time.time())}")
        run_dir = os.path.join("runs", run_name)
    if rank == 0:  # only rank 0 writes
        os.makedirs(run_dir, exist_ok=True)
    args.capture_video = args.capture_video and rank == 0
    if args.capture_video:
        os.environ.setdefault("MUJOCO_GL", "egl")
        os.makedirs(os.path.join(run_dir, "videos"), exist_ok=True)

    seed = rank_seed(args.seed, rank)  # each worker explores on its own
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    rng = np.random.default_rng(seed)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    envs = make_vec_env(args.env_id, args.num_envs, args.seed, 0, rank=rank)
    eval_envs = make_vec_env(args.env_id, min(args.n_test_rollouts, 20), args.seed, 1, args.capture_video, rank)
    T = envs.envs[0].spec.max_episode_steps
    compute_reward = envs.envs[0].unwrapped.compute_reward
    space = envs.single_observation_space
    obs_dim, goal_dim = space["observation"].shape[0], space["desired_goal"].shape[0]
    act_dim = envs.single_action_space.shape[0]
    if args.buffer_size < T * args.num_envs:
        fail(f"--buffer-size {args.buffer_size} must hold at least one cycle: >= T * num_envs = {T * args.num_envs}.")

    # replay buffer, policy and value networks with their targets
    actor = Actor(obs_dim, goal_dim, act_dim, args.hidden_dim).to(device)
    critic = Critic(obs_dim, goal_dim, act_dim, args.hidden_dim).to(device)
    obs_norm, goal_norm = Normalizer(obs_dim), Normalizer(goal_dim)

    if args.evaluate is not None:
        actor.load_state_dict(ckpt["actor"])
        obs_norm.load_state_dict(ckpt["obs_norm"])
        goal_norm.load_state_dict(ckpt["goal_norm"])
        writer = SummaryWriter(run_dir)
        frames = [] if args.capture_video else None
        success_rate, lengths = evaluate_policy(eval_envs, T, actor, obs_norm, goal_norm, args, rng, device, frames)
        writer.add_scalar("eval/success_rate", success_rate, ckpt.get("epoch", 0))
        if len(lengths):
            writer.add_histogram("eval/successful_episode_length", lengths, ckpt.get("epoch", 0),
                                 bins=np.arange(0.5, T + 1.5))
        with open(os.path.join(run_dir, "evaluation.csv"), "w") as f:
            f.write(f"model,env_id,n_test_rollouts,env_action_noise,success_rate\n"
                    f"{args.evaluate},{args.env_id},{args.n_test_rollouts},{args.env_action_noise},{success_rate}\n")
        if frames:
            imageio.mimsave(os.path.join(run_dir, "videos", "evaluation.gif"), frames, duration=40, loop=0)
        print(f"evaluate {args.evaluate}: success_rate {success_rate:.3f} over {args.n_test_rollouts} "
              f"test episodes on {args.env_id} (written to {run_dir})")
        writer.close()
        sys.exit(0)

    actor_target = Actor(obs_dim, goal_dim, act_dim, args.hidden_dim).to(device)
    critic_target = Critic(obs_dim, goal_dim, act_dim, args.hidden_dim).to(device)
    broadcast_parameters(actor, critic)  # rank 0's initial networks on every worker
    actor_target.load_state_dict(actor.state_dict())
    critic_target.load_state_dict(critic.state_dict())
    networks = [actor, critic, actor_target, critic_target]  # what the drift check compares
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=args.actor_lr)
    critic_optimizer = torch.optim.Adam(critic.parameters(), lr=args.critic_lr)
    buffer = ReplayBuffer(args.buffer_size, T, obs_dim, goal_dim, act_dim)
    adv_queue = AdvantageQueue(args.baw_delta, args.baw_max)

    start_epoch, episodes_seen, global_step, updates_done, best_success, elapsed, rows = 0, 0, 0, 0, -1.0, 0.0, []
    if ckpt is not None:
        for name, module in [("actor", actor), ("critic", critic), ("actor_target", actor_target),
                             ("critic_target", critic_target), ("actor_optimizer", actor_optimizer),
                             ("critic_optimizer", critic_optimizer), ("obs_norm", obs_norm),
                             ("goal_norm", goal_norm)]:
            module.load_state_dict(ckpt[name])
        own = ckpt if rank == 0 else ckpt["ranks"][rank - 1]  # this worker's buffer and RNG states
        buffer.load_state_dict(own["buffer"])
        adv_queue.load_state_dict(own["adv_queue"])
        random.setstate(own["python_rng"])
        rng.bit_generator.state = own["numpy_rng"]
        torch.set_rng_state(own["torch_rng"])
        set_env_rng_states(envs, own["env_rng"])
        set_env_rng_states(eval_envs, own["eval_env_rng"])
        start_epoch, episodes_seen, global_step = ckpt["epoch"], ckpt["episodes"], ckpt["env_steps"]
        updates_done, best_success, elapsed, rows = ckpt["updates"], ckpt["best_success"], ckpt["wall_s"], ckpt["progress"]
        print(f"resuming {run_name} after epoch {start_epoch} (settings from the checkpoint)")

    writer = SummaryWriter(run_dir, purge_step=start_epoch if ckpt is not None else None) if rank == 0 else SilentWriter()
    writer.add_text(
        "hyperparameters",
        "|param|value|\n|-|-|\n%s" % ("\n".join([f"|{key}|{value}|" for key, value in vars(args).items()])),
    )
    progress_path = os.path.join(run_dir, "progress.csv")
    if rank == 0:
        write_progress(progress_path, rows)
    print(f"{SCRIPT} on {args.env_id}: T={T}, obs {obs_dim}, goal {goal_dim}, action {act_dim}, "
          f"device {device}, output {run_dir}")

    start_time = time.time() - elapsed
    for epoch in range(start_epoch, args.n_epochs):
        rollout_s = update_s = 0.0
        loss_sums, n_updates, train_successes = {}, 0, []
        offset_counts = np.zeros(T + 1, np.int64)
        epoch_start_step = global_step
        epoch_start = time.time()
        for cycle in range(args.n_cycles):
            # collect one episode per env with the exploring policy, store them
            t0 = time.time()
            episodes, success, _ = rollout(envs, T, actor, obs_norm, goal_norm, args, rng, device, explore=True)
            buffer.store(episodes)
            train_successes.extend(success)
            episodes_seen += args.num_envs * world_size  # every worker collected as many
            global_step += args.num_envs * T * world_size
            # normalisers from a relabelled sample of the new episodes
            sample = relabel_future(episodes, args.num_envs * T, args.relabel_ratio, compute_reward, rng)
            obs_norm.update(sample["obs"])
            goal_norm.update(sample["goal"])
            rollout_s += time.time() - t0

            t0 = time.time()
            for block in range(args.n_update_blocks):
                for _ in range(args.n_batches):
                    # every policy sample relabelled with a future goal g'; the critic's copy keeps g'
                    # with probability relabel_ratio, else goes back to the desired goal g
                    data = buffer.episodes()
                    sample = relabel_future(data, args.batch_size, 1.0, compute_reward, rng)
                    critic_goal, critic_reward = critic_goals(sample, args.relabel_ratio, compute_reward, rng)
                    offset_counts += np.bincount(sample["offset"], minlength=T + 1)
                    batch = {
                        "obs": obs_norm.normalize(sample["obs"]),
                        "obs_next": obs_norm.normalize(sample["obs_next"]),
                        "goal": goal_norm.normalize(sample["goal"]),
                        "critic_goal": goal_norm.normalize(critic_goal),
                        "action": sample["action"],
                        "reward": sample["reward"] + 1.0,  # 0 / 1, as the public code
                        "critic_reward": critic_reward,
                        "offset": sample["offset"],
                    }
                    batch = {key: torch.as_tensor(value, device=device) for key, value in batch.items()}
                    losses = update(batch, actor, actor_target, critic, critic_target, actor_optimizer,
                                    critic_optimizer, adv_queue, args)
                    for key, value in losses.items():
                        loss_sums[key] = loss_sums.get(key, 0.0) + value
                    n_updates += 1
                    if args.sync_check_every and (updates_done + n_updates) % args.sync_check_every == 0:
                        check_in_sync(networks, f"after update {updates_done + n_updates}")
                # soft update of the target networks after each block
                soft_update(actor_target, actor, args.polyak)
                soft_update(critic_target, critic, args.polyak)
            for key, value in loss_sums.items():
                if not torch.isfinite(value):
                    fail(f"non-finite {key} in epoch {epoch + 1}, cycle {cycle + 1}; stopping. The last good "
                         f"checkpoint is {os.path.join(run_dir, 'checkpoint.pt')}.")
            update_s += time.time() - t0
            if epoch == start_epoch and cycle == 0:
                show_progress(time_estimate(rollout_s, update_s, n_updates, args, args.n_epochs - start_epoch), final=True)
            sps = int((global_step - epoch_start_step) / (time.time() - epoch_start))
            if not sys.stdout.isatty() and (cycle + 1) % max(1, args.n_cycles // 5) != 0:
                continue
            show_progress(f"epoch {epoch + 1}/{args.n_epochs} cycle {cycle + 1}/{args.n_cycles} "
                          f"episodes {episodes_seen} SPS {sps}")
        updates_done += n_updates

        # test episodes with the deterministic online policy (the public code's test_with_polyak False)
        t0 = time.time()
        frames = [] if args.capture_video else None
        success_rate, lengths = evaluate_policy(eval_envs, T, actor, obs_norm, goal_norm, args, rng, device, frames)
        success_rate = mean_over_ranks(success_rate)
        eval_s = time.time() - t0
        if frames:
            imageio.mimsave(os.path.join(run_dir, "videos", f"epoch_{epoch + 1}.gif"), frames, duration=40, loop=0)

        means = {key: float(value) / n_updates for key, value in loss_sums.items()}
        row = {"epoch": epoch + 1, "episodes": episodes_seen, "env_steps": global_step, "updates": updates_done,
               "success_rate": success_rate, "train_success_rate": mean_over_ranks(float(np.mean(train_successes))), **means,
               "baw_percentile": round(adv_queue.percentile, 6),
               "wall_s": round(time.time() - start_time, 2), "rollout_s": round(rollout_s, 2),
               "update_s": round(update_s, 2), "eval_s": round(eval_s, 2)}
        rows.append(row)
        step = epoch + 1
        writer.add_scalar("eval/success_rate", success_rate, step)
        writer.add_scalar("train/success_rate", row["train_success_rate"], step)
        for key in ("critic_loss", "actor_loss", "mean_q", "mean_weight"):
            writer.add_scalar(f"losses/{key}", means[key], step)
        writer.add_scalar("charts/baw_percentile", adv_queue.percentile, step)
        writer.add_scalar("charts/SPS", int(global_step / (time.time() - start_time)), step)
        writer.add_scalar("charts/episodes", episodes_seen, step)
        writer.add_scalar("charts/env_steps", global_step, step)
        for key in ("rollout_s", "update_s", "eval_s"):
            writer.add_scalar(f"time/{key}", row[key], step)
        offsets = np.repeat(np.arange(1, T + 1), offset_counts[1:])  # GCQS paper, Fig. 2: relabel offsets used
        if len(offsets):
            writer.add_histogram("relabel/offset", offsets, step, bins=np.arange(0.5, T + 1.5))
        if len(lengths):  # GCQS paper, Fig. 6: lengths of successful test episodes
            writer.add_histogram("eval/successful_episode_length", lengths, step, bins=np.arange(0.5, T + 1.5))
        show_progress(f"epoch {epoch + 1}/{args.n_epochs} | episodes {episodes_seen} | env_steps {global_step} | "
                      f"success_rate {success_rate:.3f} | wall {row['wall_s']:.0f}s (rollout {rollout_s:.0f}s, "
                      f"update {update_s:.0f}s, eval {eval_s:.0f}s)", final=True)

        if args.save_model:
            check_in_sync(networks, f"before saving epoch {epoch + 1}")
            own = {"buffer": buffer.state_dict(), "adv_queue": adv_queue.state_dict(),
                   "python_rng": random.getstate(), "numpy_rng": rng.bit_generator.state,
                   "torch_rng": torch.get_rng_state(), "env_rng": env_rng_states(envs),
                   "eval_env_rng": env_rng_states(eval_envs)}  # this worker's own state
            others = gather_rank_states(own)  # the other workers' own states, for rank 0's one checkpoint
        if args.save_model and rank == 0:
            state = {"script": SCRIPT, "args": asdict(args), "run_name": run_name, "epoch": epoch + 1,
                     "actor": actor.state_dict(), "obs_norm": obs_norm.state_dict(),
                     "goal_norm": goal_norm.state_dict(), "success_rate": success_rate}
            if success_rate > best_success:
                best_success = success_rate
                save_atomic(state, os.path.join(run_dir, "best_model.pt"))
            state.update({
                "critic": critic.state_dict(), "actor_target": actor_target.state_dict(),
                "critic_target": critic_target.state_dict(), "actor_optimizer": actor_optimizer.state_dict(),
                "critic_optimizer": critic_optimizer.state_dict(),
                **own, "world_size": world_size, "ranks": others, "episodes": episodes_seen, "env_steps": global_step,
                "updates": updates_done, "best_success": best_success, "wall_s": time.time() - start_time,
                "progress": rows,
            })
            save_atomic(state, os.path.join(run_dir, "checkpoint.pt"))
        if rank == 0:
            write_progress(progress_path, rows)

    envs.close()
    eval_envs.close()
    writer.close()
    if distributed():
        dist.destroy_process_group()
