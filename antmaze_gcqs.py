# GCQS on the paper's long-horizon AntMazes (Section 6.2, Fig. 7), in one file. Docs: docs/antmaze.md
"""GCQS (Algorithm 1) on gymnasium-robotics' `AntMaze_*-v5`, `python antmaze_gcqs.py --maze U`, in gcqs.py's reading
order: Args, mazes and env, normaliser, buffer, K subgoals (Eq. 14), networks, update, rollouts, `main`, "Running it".
"# Shared by a.py, b.py" heads pieces those scripts carry identically (tests/test_shared_pieces.py).

Against the paper's benchmark (HIGL / PIG / BEAG) and gcqs.py, one line each (docs/antmaze.md has the detail):
- `--maze` U, S, Pi, Omega are the benchmark's layouts (via `maze_map`); UMaze, Medium, Large gymnasium's (L: Large).
- Cells of 4 units against 8; success radius 2.5 (the benchmark's at cell 4, 0.625 of a cell) for U, S, Pi, Omega.
- Ant steps of 0.1 s (frame skip 10, the benchmark's HIRO ant) for U, S, Pi, Omega; actions [-1, 1] against +-30.
- Motor torque 30 at action +-1 (`--gear`, the HIRO ant's +-30) for U, S, Pi, Omega; gymnasium's 150 flips the ant.
- UMaze, Medium, Large keep gymnasium's radius 0.45 and 0.05 s steps (frame skip 5).
- Training: a goal in a random free cell from a start in another (`--train-start fixed`: from the test start cell).
- Test: the layout's start cell to its goal cell; and to each cell along the corridor (`--distance-episodes`).
- One goal per episode of T steps (`continuing_task=True, reset_target=False`); success: within the radius at any step.
- Rewards: the Fetch tasks' -1 / 0 at `--reward-radius` (0.45, gymnasium's radius, or the success radius where
  smaller; gymnasium's rewards: 0 / 1).
- `--random-goal-ratio` (not in the paper; default 0.3): that share of goals from random stored episodes, after HER.
- Observation: torso x, y, then gymnasium's 27 ant values (the benchmark's 30 less t/1000); `--contact-forces`: +78.
- Eq. (14)'s prior: K = `--n-subgoals` (16) draws with replacement from the allowed achieved goals, not all T+1.
- Eq. (15)'s KL: against log(p + 1e-16) (`--prior-eps`, the public code's); the prior's log-std floored at -0.5
  (`--prior-min-log-std`, in neither: without it the prior is the policy itself and holds it at a standstill), as in
  gcqs.py, where FetchPush stalls without them.
- gamma 0.995 (the paper's 0.98, BEAG's 0.99: at 0.99 the U maze's test goal, 300-500 steps away, is worth within 5
  of the floor -100, and no run passed the corner); 160 updates a cycle in 16 blocks of 10, so 16 target updates
  (Table 1: 40 and one; gcqs.py's GPU form: 13 blocks of 40). At 4x Table 1's updates per env step U's cells come
  2.7-5x sooner.
- Per epoch, as Table 1: 50 cycles of 2 episodes, 10 test episodes; then 10 episodes per path cell.
- As gcqs.py against Algorithm 1: line 9's a' from the target actor pi'; the TD target clipped to [-1/(1-gamma), 0]
  ([-200, 0] at gamma 0.995); one Polyak step per block of updates; `--polyak 0.95` is the paper's tau = 0.05.
Everything else is gcqs.py's (its docstring lists how that differs from the paper and its public code).
"""
import csv
import difflib
import math
import os
import random
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, replace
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
from gymnasium_robotics.envs.maze import maps  # noqa: E402

gym.register_envs(gymnasium_robotics)
SCRIPT = "antmaze_gcqs"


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
    """if toggled, save a GIF of each epoch's first test episode, from above, in `runs/{run_name}/videos/`"""

    maze: str = "U"
    """the maze: U, S, Pi, Omega (the paper's benchmark layouts) or UMaze, Medium, Large (gymnasium's; L: Large)"""
    max_episode_steps: Optional[int] = None
    """T, steps of every episode; default: U 500, S, Pi, Omega 1000 (the paper), UMaze 700, Medium, Large 1000"""
    contact_forces: bool = False
    """if toggled, the observation keeps gymnasium's 78 contact forces (107 values instead of 29)"""
    success_radius: Optional[float] = None
    """distance to the goal counted as reached; default: U, S, Pi, Omega 2.5 (the benchmark's at cell 4), others 0.45"""
    reward_radius: Optional[float] = None
    """the training reward's radius (0 within it of the goal g or g', else -1); default: 0.45, or --success-radius
    where smaller (at 2.5, 97 % of relabelled samples are rewarded at their first step: docs/antmaze.md)"""
    frame_skip: Optional[int] = None
    """MuJoCo steps of 0.01 s per env step; default: U, S, Pi, Omega 10 (the benchmark's 0.1 s), else 5 (gymnasium's)"""
    gear: Optional[float] = None
    """torque of each motor at action +-1; default: U, S, Pi, Omega 30 (the benchmark's ant), else 150 (gymnasium's)"""
    train_start: Literal["random", "fixed"] = "random"
    """training starts: in a random free cell (the paper), or fixed in the test start cell (BEAG); goals random"""
    n_epochs: int = 20
    """number of epochs (the paper gives none for AntMaze; 20 are 1M env steps on U: docs/speed.md)"""
    n_cycles: int = 50
    """collect/update cycles per epoch (Table 1)"""
    num_envs: int = 2
    """episodes collected per cycle, in parallel envs (Table 1: 2 per worker; per worker under torchrun)"""
    n_batches: int = 10
    """gradient updates in one block; the target networks take a Polyak step after each block"""
    n_update_blocks: int = 16
    """blocks of `n_batches` updates per cycle: 160 updates and 16 target steps (Table 1: 1 block of 40)"""
    batch_size: int = 256
    """minibatch size of one update (Table 1: 256 per worker with 16 workers; its base code: 1024)"""
    buffer_size: int = 1_000_000
    """replay buffer size in transitions (Table 1), stored as whole episodes: 160 MiB at any T (docs/speed.md)"""
    gamma: float = 0.995
    """discount factor (the paper's 0.98 and BEAG's 0.99 leave far goals within the critic's error: docs/antmaze.md)"""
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
    random_goal_ratio: float = 0.3
    """fraction of the minibatch's goals then replaced by an achieved goal of a random stored episode and time (0: the
    paper's future goals only); such goals join walks that no single episode holds"""
    beta: float = 0.2
    """weight of the KL to the subgoal prior, Eq. (15) (0: no subgoals, a flat policy)"""
    prior_eps: float = 1e-16
    """KL of Eq. (15) against log(p + eps), p the prior's density, as the public code (0: the exact log p).
    Bounds the KL by log pi(u) - log eps; gcqs.py's default too (docs/antmaze-record.md, docs/results-fetchpush.md)."""
    prior_min_log_std: Optional[float] = -0.5
    """floor on the log-std of the prior's components, Eq. (14) (None: the target actor's own, no floor).
    Bounds the KL's pull on mu, beta |mu - mu_j| / sigma_j^2 (not in the paper); without it the ant stands still on U
    (docs/antmaze.md) and FetchPush stalls on 4 seeds of 5 (docs/results-fetchpush.md)."""
    bc_coef: float = 1.0
    """weight of the behaviour-cloning term of Q-BC, Eq. (12) (0: the paper's "no BC" ablation)"""
    bc_action: Literal["mean", "sample"] = "mean"
    """Eq. (12)'s BC action: tanh(mu), or a sample as the public code (sigma -> 0: docs/results-fetchpush.md)"""
    n_subgoals: int = 16
    """K, subgoals per sample in Eq. (14)'s prior, drawn with replacement: <= B*K rows per update (docs/speed.md)"""
    subgoals: Literal["all", "future", "ahead"] = "all"
    """Eq. (14)'s subgoals at t: all ag[0..T] (public code), future ag[t+1..T], ahead: future less what ag[t] reaches"""
    subgoal_merge_tol: float = 1e-6
    """an episode's achieved goals within this max-abs distance (raw units) are one prior component (docs/speed.md)"""
    prior_dtype: Literal["auto", "float32", "bfloat16"] = "auto"
    """dtype of the prior's forward, Eq. (14); auto: bfloat16 where the CPU / GPU has it natively (docs/speed.md)"""
    prior_chunk_rows: int = 4096
    """rows per chunk of the prior's forward (cache-sized chunks are faster: docs/speed.md)"""
    random_eps: float = 0.3
    """probability of a uniform random action during collection"""
    noise_eps: float = 0.2
    """std of the Gaussian exploration noise (times max action) during collection"""
    env_action_noise: float = 0.0
    """std of Gaussian noise (times max action) on every executed action, training and test (D.4)"""
    n_test_rollouts: int = 10
    """deterministic test episodes from the start cell to the goal cell after each epoch (Table 1)"""
    distance_episodes: int = 10
    """test episodes per cell of the shortest path from start to goal cell, each epoch (0: off; docs/antmaze.md)"""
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
# Mazes and the environment
def grid(rows):  # "111 101" -> [[1, 1, 1], [1, 0, 1]]: 1 wall, 0 free; any whitespace between rows
    return [[int(cell) for cell in row] for row in rows.split()]


MAZES = {  # wall map (drawn row by row), test start cell, test goal cell (row, column)
    "U": (grid("""11111
                  10001
                  11101
                  10001
                  11111"""), (1, 1), (3, 1)),
    "S": (grid("""1111111
                  1000001
                  1111101
                  1000001
                  1011111
                  1000001
                  1111111"""), (1, 1), (5, 5)),
    "Pi": (grid("""1111111
                   1001001
                   1011101
                   1001001
                   1101011
                   1000001
                   1111111"""), (1, 2), (1, 4)),
    "Omega": (grid("""1111111
                      1000001
                      1011101
                      1110001
                      1011101
                      1000001
                      1111111"""), (2, 1), (4, 1)),
    "UMaze": (maps.U_MAZE, (1, 1), (3, 1)),  # gymnasium's own layouts
    "Medium": (maps.MEDIUM_MAZE, (1, 1), (6, 6)),
    "Large": (maps.LARGE_MAZE, (1, 1), (7, 9)),
}
EPISODE_STEPS = {"U": 500, "S": 1000, "Pi": 1000, "Omega": 1000, "UMaze": 700, "Medium": 1000, "Large": 1000}
BENCHMARK = ("U", "S", "Pi", "Omega")  # the benchmark's radius and ant step; gymnasium's for its own layouts
SUCCESS_RADIUS = {maze: 2.5 if maze in BENCHMARK else 0.45 for maze in MAZES}  # 2.5: HIGL's U, BEAG's AntMazeSmall
FRAME_SKIP = {maze: 10 if maze in BENCHMARK else 5 for maze in MAZES}  # x 0.01 s: 0.1 s (HIRO's ant), 0.05 s
GEAR = {maze: 30.0 if maze in BENCHMARK else 150.0 for maze in MAZES}  # HIRO's motors: ctrl +-30, gear 1
REWARD_RADIUS = 0.45  # the training reward's, where the success radius is larger: gymnasium's radius
CELL_SIZE = 4.0  # gymnasium-robotics' maze_size_scaling for the ant
VIDEO_EVERY = 4  # one frame every 4 env steps (0.4 s of ant time at frame skip 10, 0.2 s at 5)


def resolve_maze(name):
    """The canonical maze name (any case; `L` is `Large`, with a notice), or exit listing the valid ones."""
    if name.lower() == "l":
        print(f"notice: the paper never defines its {name!r} maze; using gymnasium-robotics' Large")
        return "Large"
    by_lower = {key.lower(): key for key in MAZES}
    if name.lower() not in by_lower:
        close = difflib.get_close_matches(name.lower(), list(by_lower), n=1, cutoff=0.5)
        hint = f" Did you mean {by_lower[close[0]]}?" if close else ""
        fail(f"--maze {name!r} is not a known maze. Valid mazes: {', '.join(MAZES)} (and L, an alias of Large).{hint}")
    return by_lower[name.lower()]


def resolve_defaults(args):
    """The per-maze defaults of `--success-radius`, `--frame-skip`, `--gear`, `--reward-radius` where None (the run
    records them)."""
    if args.success_radius is None:
        args.success_radius = SUCCESS_RADIUS[args.maze]
    if args.frame_skip is None:
        args.frame_skip = FRAME_SKIP[args.maze]
    if args.gear is None:
        args.gear = GEAR[args.maze]
    if args.reward_radius is None:
        args.reward_radius = min(REWARD_RADIUS, args.success_radius)
    return args


def maze_cells(maze):
    """Wall map for gymnasium, the test start and goal cells, and the free cells, as (row, column) pairs."""
    walls, start, goal = MAZES[maze]
    return walls, start, goal, [(i, j) for i, row in enumerate(walls) for j, cell in enumerate(row) if cell == 0]


def corridor_path(maze):
    """The cells of the shortest 4-neighbour path through free cells from the test start cell to its goal cell (BFS,
    neighbours tried up, down, left, right), the start left out: [next to the start, ..., the goal cell]."""
    walls, start, goal, _ = maze_cells(maze)
    parent, todo = {start: None}, deque([start])
    while todo:
        i, j = todo.popleft()
        for cell in ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)):
            if walls[cell[0]][cell[1]] == 0 and cell not in parent:
                parent[cell] = (i, j)
                todo.append(cell)
    path = [goal]
    while parent[path[-1]] != start:
        path.append(parent[path[-1]])
    return path[::-1]


def start_to_goal_options(maze):
    """Reset options of a test episode: start cell to goal cell."""
    _, start, goal = MAZES[maze]
    return {"reset_cell": np.array(start), "goal_cell": np.array(goal)}


def video_shape(walls):
    """Frame width and height: 48 pixels a cell, at most 480 on the longer side (the ant stays visible)."""
    per_cell = min(48, 480 // max(len(walls), len(walls[0])))
    return per_cell * len(walls[0]), per_cell * len(walls)


class AntPositionObservation(gym.ObservationWrapper):
    """`observation` = [torso x, y (the achieved goal), gymnasium's ant observation]."""

    def __init__(self, env):
        super().__init__(env)
        space = env.observation_space
        n = space["observation"].shape[0] + space["achieved_goal"].shape[0]
        self.observation_space = gym.spaces.Dict({**space.spaces, "observation": gym.spaces.Box(
            -np.inf, np.inf, (n,), np.float64)})

    def observation(self, ob):
        return {**ob, "observation": np.concatenate([ob["achieved_goal"], ob["observation"]])}


def make_env(maze, T, contact_forces, render=False, frame_skip=None, train_start="random", gear=None):
    """One env; frame_skip, gear None: the maze's default; train_start fixed: resets without options start in the
    test start cell (gymnasium's "r" cell), with the goal in a random other free cell."""
    walls, start = maze_cells(maze)[:2]
    if train_start == "fixed":
        walls = [["r" if (i, j) == start else cell for j, cell in enumerate(row)] for i, row in enumerate(walls)]

    def thunk():
        # one goal per episode: continuing_task=True runs all T steps, reset_target=False keeps the goal
        kwargs = dict(maze_map=walls, continuing_task=True, reset_target=False, max_episode_steps=T,
                      include_cfrc_ext_in_observation=contact_forces,
                      frame_skip=FRAME_SKIP[maze] if frame_skip is None else frame_skip)
        if render:  # from above: the frame has the maze's aspect, so fitting its rows in the 45-deg fovy fits all
            width, height = video_shape(walls)
            distance = 1.1 * (CELL_SIZE * len(walls)) / 2 / math.tan(math.radians(22.5))
            kwargs.update(render_mode="rgb_array", width=width, height=height, default_camera_config={
                "lookat": np.zeros(3), "distance": distance, "elevation": -90.0, "azimuth": 90.0})
        env = gym.make("AntMaze_UMaze-v5", **kwargs)
        # gymnasium-robotics writes the maze's model to /tmp/ant_maze<time>.xml and never removes it; MuJoCo has read it
        os.remove(env.unwrapped.tmp_xml_file_path)
        # torque = gear * action: at gymnasium's 150 random actions keep the ant on its back 0.9 of the time
        env.unwrapped.ant_env.model.actuator_gear[:, 0] = GEAR[maze] if gear is None else gear
        return AntPositionObservation(env)

    return thunk


def make_vec_env(maze, n, seed, stream, T, contact_forces=False, render_first=False, rank=0, frame_skip=None,
                 train_start="random", gear=None):
    """`n` envs in lockstep, no autoreset: every episode is exactly T steps, seeded by `env_seeds`."""
    thunks = [make_env(maze, T, contact_forces, render_first and i == 0, frame_skip, train_start, gear)
              for i in range(n)]
    envs = gym.vector.SyncVectorEnv(thunks, autoreset_mode=gym.vector.AutoresetMode.DISABLED)
    envs.reset(seed=env_seeds(n, seed, stream, rank))
    return envs


def env_seeds(n, seed, stream, rank=0):
    """Seeds from SeedSequence([seed, stream, rank]), rank left out for rank 0: no two seeds, streams (0 train,
    1 test, 3 path cells) or torchrun ranks share one."""
    key = [seed, stream, rank] if rank > 0 else [seed, stream]
    return [int(s) for s in np.random.SeedSequence(key).generate_state(n)]


def env_rng_states(envs):
    """The maze's generator (goals, starts, their noise) and the ant's (its reset noise)."""
    return [[env.unwrapped.np_random.bit_generator.state, env.unwrapped.ant_env.np_random.bit_generator.state]
            for env in envs.envs]


def set_env_rng_states(envs, states):
    for env, (maze_state, ant_state) in zip(envs.envs, states):
        env.unwrapped.np_random.bit_generator.state = maze_state
        env.unwrapped.ant_env.np_random.bit_generator.state = ant_state


def sparse_reward(achieved_goal, desired_goal, radius):
    """The Fetch tasks' reward: 0 within `radius` of the goal, -1 elsewhere (vectorised)."""
    return -(np.linalg.norm(achieved_goal - desired_goal, axis=-1) > radius).astype(np.float32)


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
def sample_subgoals(data, sample, mode, K, compute_reward, rng):
    """Eq. (14)'s subgoals: K draws per sample, uniform with replacement, from the achieved goals `--subgoals` allows
    (an unbiased estimate of the mixture over all). -> (B, K) time indices, -1 where none is; O(B K), ahead O(B T)."""
    B, n = len(sample["t"]), data["ag"].shape[1]
    if mode == "all":
        return rng.integers(0, n, (B, K))
    t = sample["t"][:, None]
    if mode == "future":
        return t + 1 + rng.integers(0, n - 1 - t, (B, K))  # t+1..T
    allowed = allowed_subgoals(data, sample, mode, compute_reward)  # (B, T+1)
    n_allowed = allowed.sum(1)
    pick = rng.integers(0, np.maximum(n_allowed, 1)[:, None], (B, K))  # the pick-th allowed goal
    rows = np.arange(B)[:, None]  # each row's running count of allowed goals, shifted to sort as one array
    running = (np.cumsum(allowed, 1) + (n + 1) * rows).ravel()
    column = np.searchsorted(running, pick + 1 + (n + 1) * rows) - n * rows
    return np.where(n_allowed[:, None] > 0, column, -1)


def relabel_random(sample, episodes, ratio, compute_reward, rng):
    """With probability `ratio` replace a sample's goal by ag[e, i] of a uniformly drawn stored episode e and time
    i in 0..T, and recompute its reward. Unlike a future goal, such a goal need not lie on the sample's own episode,
    so the critic's targets can join a walk from a state toward a place that other episodes reached from there on.
    `random` marks the replaced samples (their `offset` is -1)."""
    n_episodes, n = episodes["ag"].shape[:2]
    B = len(sample["t"])
    random_goal = rng.random(B) < ratio
    goal = np.where(random_goal[:, None], episodes["ag"][rng.integers(0, n_episodes, B), rng.integers(0, n, B)],
                    sample["goal"])
    return {**sample, "goal": goal, "reward": compute_reward(sample["ag_next"], goal, {}).astype(np.float32),
            "offset": np.where(random_goal, -1, sample["offset"]), "random": random_goal}


def make_batch(data, args, compute_reward, obs_norm, goal_norm, rng, device):
    """Algorithm 1, lines 7-8 and Eq. (14)'s subgoals: a relabelled minibatch (normalised tensors), each sample's
    distinct subgoal rows (at most B*K; nothing (B, T) sized but under ahead) and the raw sample (for its offsets)."""
    sample = relabel_future(data, args.batch_size, args.relabel_ratio, compute_reward, rng)
    if args.random_goal_ratio > 0:
        sample = relabel_random(sample, data, args.random_goal_ratio, compute_reward, rng)
    times = sample_subgoals(data, sample, args.subgoals, args.n_subgoals, compute_reward, rng)  # (B, K)
    names = np.where(times >= 0, data["sg_rep"][sample["ep"][:, None], np.maximum(times, 0)], -1)
    row_sample, row_t, row_log_weight = distinct_subgoals(names)
    batch = {"obs": obs_norm.normalize(sample["obs"]), "obs_next": obs_norm.normalize(sample["obs_next"]),
             "goal": goal_norm.normalize(sample["goal"]), "desired_goal": goal_norm.normalize(sample["desired_goal"]),
             "action": sample["action"], "reward": sample["reward"]}
    subgoals = {"row_sample": row_sample, "subgoal": goal_norm.normalize(data["ag"][sample["ep"][row_sample], row_t]),
                "log_weight": row_log_weight, "has_prior": np.bincount(row_sample, minlength=args.batch_size) > 0}
    batch = {key: torch.as_tensor(value, device=device) for key, value in batch.items()}
    subgoals = {key: torch.as_tensor(value, device=device) for key, value in subgoals.items()}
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
def rollout(envs, T, actor, obs_norm, goal_norm, args, rng, device, explore, options=None, frames=None):
    """One T-step episode per env (Algorithm 1, lines 4-5: reset draws g ~ p(g), or as `options` say): the episodes
    and per episode success (in the radius at any step), its first step (-1: none), final and closest distance."""
    n, max_action = envs.num_envs, envs.single_action_space.high
    ob, _ = envs.reset(options=options)
    episodes = {"obs": [ob["observation"]], "ag": [ob["achieved_goal"]], "g": [], "actions": []}
    first_success, closest = np.full(n, -1), np.full(n, np.inf)
    for t in range(T):
        episodes["g"].append(ob["desired_goal"])
        a = policy_action(actor, obs_norm, goal_norm, ob["observation"], ob["desired_goal"], device,
                          deterministic=not explore and not args.eval_stochastic)
        if explore:
            a = explore_action(a, args.noise_eps, args.random_eps, rng)
        executed = a
        if args.env_action_noise > 0:  # D.4: noisy actuators
            executed = np.clip(a + args.env_action_noise * rng.standard_normal(a.shape), -1.0, 1.0)
        ob, _, _, _, _ = envs.step(executed * max_action)
        if frames is not None and t % VIDEO_EVERY == 0:
            frames.append(envs.envs[0].render())
        distance = np.linalg.norm(ob["achieved_goal"] - ob["desired_goal"], axis=-1)
        closest = np.minimum(closest, distance)
        first_success[(first_success < 0) & (distance <= args.success_radius)] = t + 1
        for key, value in (("obs", ob["observation"]), ("ag", ob["achieved_goal"]), ("actions", a)):
            episodes[key].append(value)
    episodes = {key: np.stack(value, 1).astype(np.float32) for key, value in episodes.items()}
    stats = {"success": (first_success > 0).astype(np.float64), "first_success": first_success,
             "final_distance": distance, "min_distance": closest}
    return episodes, stats


def play_test_episodes(n, envs, T, actor, obs_norm, goal_norm, args, rng, device, options, frames=None):
    """`n` test episodes with these reset options, in batches of the env set's size (`frames`: the first batch
    filmed): each episode's `rollout` stats."""
    stats = {}
    while len(stats.get("success", [])) < n:
        filmed = None if stats else frames  # only the first batch of episodes
        _, batch = rollout(envs, T, actor, obs_norm, goal_norm, args, rng, device, False, options, filmed)
        for key, value in batch.items():
            stats[key] = np.concatenate([stats.get(key, []), value])
    return {key: value[:n] for key, value in stats.items()}


def evaluate_policy(envs, T, actor, obs_norm, goal_norm, args, rng, device, gif=None):
    """Test episodes from the start cell to the goal cell: success rate, mean final and closest distance to the
    goal over `n_test_rollouts`, and the lengths of the successful ones; with a `gif` path, the first batch filmed."""
    frames = [] if gif else None
    stats = play_test_episodes(args.n_test_rollouts, envs, T, actor, obs_norm, goal_norm, args, rng, device,
                               start_to_goal_options(args.maze), frames)
    if frames:
        imageio.mimsave(gif, frames, duration=50, loop=0)
    lengths = stats["first_success"][stats["success"] > 0].astype(np.int64)
    return {"success_rate": float(stats["success"].mean()), "final_distance": float(stats["final_distance"].mean()),
            "min_distance": float(stats["min_distance"].mean())}, lengths


def evaluate_path_cells(envs, seeds, cells, T, actor, obs_norm, goal_norm, args, device):
    """Success against distance: `--distance-episodes` deterministic episodes from the start cell to each of `cells`
    (`corridor_path`) in turn, on `envs` reseeded with `seeds` first (the same noise every epoch, an action-noise
    generator of their own): per cell the success rate and the mean final distance, (N,) each."""
    envs.reset(seed=seeds)
    rng, args = np.random.default_rng(seeds), replace(args, eval_stochastic=False)  # no other stream is touched
    start = MAZES[args.maze][1]
    success, final = [], []
    for cell in cells:
        options = {"reset_cell": np.array(start), "goal_cell": np.array(cell)}
        stats = play_test_episodes(args.distance_episodes, envs, T, actor, obs_norm, goal_norm, args, rng, device,
                                   options)
        success.append(stats["success"].mean()), final.append(stats["final_distance"].mean())
    return np.array(success), np.array(final)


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

    def compute_reward(achieved_goal, desired_goal, info):  # the Fetch tasks' -1 / 0 at --reward-radius
        return sparse_reward(achieved_goal, desired_goal, args.reward_radius)

    T = args.max_episode_steps or EPISODE_STEPS[args.maze]
    eval_envs = make_vec_env(args.maze, min(args.n_test_rollouts, 20), args.seed, 1, T, args.contact_forces,
                             args.capture_video, rank, args.frame_skip, gear=args.gear)
    space, act_dim = eval_envs.single_observation_space, eval_envs.single_action_space.shape[0]
    obs_dim, goal_dim = space["observation"].shape[0], space["desired_goal"].shape[0]

    # Algorithm 1, lines 1-2: replay buffer, policy and value networks with their targets
    actor = Actor(obs_dim, goal_dim, act_dim, args.hidden_dim).to(device)
    critic = Critic(obs_dim, goal_dim, act_dim, args.hidden_dim).to(device)
    obs_norm, goal_norm = Normalizer(obs_dim), Normalizer(goal_dim)
    if args.evaluate is not None:
        return evaluate_saved(ckpt, args, run_dir, eval_envs, T, actor, obs_norm, goal_norm, rng, device)
    envs = make_vec_env(args.maze, args.num_envs, args.seed, 0, T, args.contact_forces, rank=rank,
                        frame_skip=args.frame_skip, train_start=args.train_start, gear=args.gear)
    distance_envs = None if args.distance_episodes == 0 else make_vec_env(  # success against distance, stream 3
        args.maze, min(args.distance_episodes, 20), args.seed, 3, T, args.contact_forces, rank=rank,
        frame_skip=args.frame_skip, gear=args.gear)
    PROGRESS_COLUMNS[:] = progress_columns(0 if distance_envs is None else len(corridor_path(args.maze)))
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
                          device=device, envs=envs, eval_envs=eval_envs, distance_envs=distance_envs, saved=saved,
                          own={"buffer": buffer})
    state = restore(run, ckpt)
    writer = open_logs(run, state)
    print(f"{SCRIPT} on AntMaze_{args.maze}: T={T}, obs {obs_dim}, goal {goal_dim}, action {act_dim}, "
          f"K={args.n_subgoals}, buffer {buffer.capacity} episodes ({buffer.nbytes / 2**20:.0f} MiB), device {device}, "
          f"prior {str(prior_dtype).replace('torch.', '')}, output {run_dir}")
    for epoch in range(state.epoch, args.n_epochs):  # Algorithm 1, line 3
        log = EpochLog(T, state)
        for cycle in range(args.n_cycles):
            # Algorithm 1, lines 4-5: a random goal from a random start (or the start cell), collect with pi, store
            t0 = time.time()
            episodes, stats = rollout(envs, T, actor, obs_norm, goal_norm, args, rng, device, explore=True)
            buffer.store(episodes)
            log.add_episodes(buffer, stats)
            state.episodes += args.num_envs * world_size  # every worker collected as many
            state.env_steps += args.num_envs * T * world_size
            # normalisers from a relabelled sample of the new episodes
            sample = relabel_future(episodes, args.num_envs * T, args.relabel_ratio, compute_reward, rng)
            obs_norm.update(sample["obs"])
            goal_norm.update(sample["goal"])
            log.rollout_s += time.time() - t0

            # Algorithm 1, line 6
            t0 = time.time()
            for _ in range(args.n_update_blocks):
                for _ in range(args.n_batches):
                    # Algorithm 1, lines 7-8: a minibatch relabelled with future goals; Eq. (14)'s K subgoals each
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

        # test episodes from the start cell to the goal cell and to each cell on the way, the epoch's log, checkpoint
        result, lengths, eval_s = run_evaluation(run, epoch, T, actor, obs_norm, goal_norm)
        by_cell = run_distance_evaluation(run, T, actor, obs_norm, goal_norm)  # {} with --distance-episodes 0
        state.epoch = epoch + 1
        log_epoch(run, writer, state, log, result, lengths, eval_s, by_cell)
        save_checkpoint(run, state, result["success_rate"])
    finish(run, writer)
    if distance_envs is not None:
        distance_envs.close()


# =============================================================================================
# Running it: checkpoints, many workers, input checks (not needed to follow the algorithm)
# =============================================================================================
BASE_COLUMNS = ("epoch episodes env_steps updates success_rate final_distance min_distance train_success_rate "
                "train_min_distance critic_loss q_bc_loss kl_loss kl kl_fraction mean_q log_std abs_action "
                "prior_log_std distinct_subgoals prior_rows wall_s rollout_s update_s eval_s").split()
PROGRESS_COLUMNS = list(BASE_COLUMNS)  # progress.csv's header (`write_progress`); `main` sets this run's


def progress_columns(n_cells):
    """The columns of a run whose distance evaluation covers `n_cells` path cells (0: none)."""
    cells = [f"{kind}_cell_{k}" for kind in ("success", "distance") for k in range(1, n_cells + 1)]
    return BASE_COLUMNS + cells + (["distance_eval_s"] if n_cells else [])


class EpochLog:
    """What an epoch's row averages: losses, subgoal and relabel counts, training success and distance, phase times."""

    def __init__(self, T, state):
        self.T, self.losses, self.counts, self.n_updates = T, {}, {}, 0
        self.train_successes, self.train_closest = [], []
        self.distinct, self.prior_rows, self.offset_counts = 0, 0, np.zeros(T + 1, np.int64)
        self.rollout_s = self.update_s = 0.0
        self.start_step, self.start_time = state.env_steps, time.time()

    def add_episodes(self, buffer, stats):
        stored = buffer.data["sg_rep"][(buffer.ptr - np.arange(1, len(stats["success"]) + 1)) % buffer.capacity]
        self.distinct += int((stored == np.arange(self.T + 1)).sum())  # components of the new episodes
        self.train_successes.extend(stats["success"])
        self.train_closest.extend(stats["min_distance"])

    def add_update(self, losses, subgoals, sample):
        for key, value in losses.items():
            if torch.isnan(value) and key == "prior_log_std":  # an update without a prior
                continue
            self.losses[key] = self.losses.get(key, 0.0) + value
            self.counts[key] = self.counts.get(key, 0) + 1
        self.n_updates += 1
        self.prior_rows += len(subgoals["row_sample"])
        offsets = sample["offset"]
        self.offset_counts += np.bincount(offsets[offsets >= 0], minlength=self.T + 1)  # random goals have none


def log_epoch(run, writer, state, log, result, lengths, eval_s, by_cell):
    """The epoch's row of progress.csv, its TensorBoard scalars and histograms, a line on the console."""
    args, step, T = run.args, state.epoch, log.T
    means = {key: float(value) / log.counts[key] for key, value in log.losses.items()}
    row = {"epoch": step, "episodes": state.episodes, "env_steps": state.env_steps, "updates": state.updates,
           **result, "train_success_rate": mean_over_ranks(float(np.mean(log.train_successes))),
           "train_min_distance": mean_over_ranks(float(np.mean(log.train_closest))), **means,
           "distinct_subgoals": round(log.distinct / (args.n_cycles * args.num_envs), 3),
           "prior_rows": round(log.prior_rows / log.n_updates, 1), "wall_s": round(time.time() - run.start_time, 2),
           "rollout_s": round(log.rollout_s, 2), "update_s": round(log.update_s, 2), "eval_s": round(eval_s, 2),
           **by_cell}
    state.rows.append(row)
    scalars = {**{f"eval/{key}": row[key] for key in ("success_rate", "final_distance", "min_distance")},
               **{f"losses/{key}": row[key] for key in ("critic_loss", "q_bc_loss", "kl_loss", "mean_q")},
               **{f"policy/{key}": row[key] for key in ("log_std", "abs_action")},
               **{f"charts/{key}": row[key] for key in ("episodes", "env_steps")},
               **{f"time/{key}": row[key] for key in ("rollout_s", "update_s", "eval_s")},
               "train/success_rate": row["train_success_rate"], "train/min_distance": row["train_min_distance"],
               "losses/kl_estimate": row["kl"], "prior/distinct_subgoals_per_episode": row["distinct_subgoals"],
               "prior/kl_fraction": row["kl_fraction"], "prior/rows_per_update": row["prior_rows"],
               "charts/SPS": int(state.env_steps / (time.time() - run.start_time))}
    for key, value in by_cell.items():  # success against distance
        scalars[f"time/{key}" if key == "distance_eval_s" else f"eval_distance/{key}"] = value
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
                  f"success_rate {result['success_rate']:.3f} | final distance {result['final_distance']:.2f} | "
                  f"closest {result['min_distance']:.2f} | wall {row['wall_s']:.0f}s (rollout {log.rollout_s:.0f}s, "
                  f"update {log.update_s:.0f}s, eval {eval_s:.0f}s)", final=True)
    if by_cell:
        cells = [value for key, value in by_cell.items() if key.startswith("success_cell_")]
        show_progress(f"  success by path cell, nearest first: {' '.join(f'{v:.2f}' for v in cells)} "
                      f"({by_cell['distance_eval_s']:.0f}s)", final=True)


def run_evaluation(run, epoch, T, actor, obs_norm, goal_norm):
    """Test episodes after an epoch (a GIF of the first with `--capture-video`), each figure averaged over workers."""
    t0, gif = time.time(), os.path.join(run.run_dir, "videos", f"epoch_{epoch + 1}.gif")
    result, lengths = evaluate_policy(run.eval_envs, T, actor, obs_norm, goal_norm, run.args, run.rng, run.device,
                                      gif if run.args.capture_video else None)
    return {key: mean_over_ranks(value) for key, value in result.items()}, lengths, time.time() - t0


def run_distance_evaluation(run, T, actor, obs_norm, goal_norm):
    """The success-against-distance episodes after an epoch, averaged over workers: {success_cell_k, distance_cell_k,
    distance_eval_s}, k = 1 nearest the start; {} when `--distance-episodes 0`."""
    if run.distance_envs is None:
        return {}
    t0, args = time.time(), run.args
    seeds = env_seeds(run.distance_envs.num_envs, args.seed, 3, run.rank)
    success, final = evaluate_path_cells(run.distance_envs, seeds, corridor_path(args.maze), T, actor, obs_norm,
                                         goal_norm, args, run.device)
    success, final = (value / run.world_size for value in sum_over_ranks(success, final))
    return {**{f"success_cell_{k}": float(v) for k, v in enumerate(success, 1)},
            **{f"distance_cell_{k}": float(v) for k, v in enumerate(final, 1)},
            "distance_eval_s": round(time.time() - t0, 2)}


def evaluate_saved(ckpt, args, run_dir, eval_envs, T, actor, obs_norm, goal_norm, rng, device):
    """`--evaluate`: the saved actor and normalisers on the test episodes; writes evaluation.csv."""
    for name, module in (("actor", actor), ("obs_norm", obs_norm), ("goal_norm", goal_norm)):
        module.load_state_dict(ckpt[name])
    gif = os.path.join(run_dir, "videos", "evaluation.gif") if args.capture_video else None
    result, _ = evaluate_policy(eval_envs, T, actor, obs_norm, goal_norm, args, rng, device, gif)
    writer = SummaryWriter(run_dir)
    for key, value in result.items():
        writer.add_scalar(f"eval/{key}", value, ckpt.get("epoch", 0))
    with open(os.path.join(run_dir, "evaluation.csv"), "w") as f:
        f.write("model,maze,T,n_test_rollouts,env_action_noise,success_rate,final_distance,min_distance\n"
                f"{args.evaluate},{args.maze},{T},{args.n_test_rollouts},{args.env_action_noise},"
                f"{result['success_rate']},{result['final_distance']},{result['min_distance']}\n")
    print(f"evaluate {args.evaluate}: success_rate {result['success_rate']:.3f}, final distance "
          f"{result['final_distance']:.2f}, closest {result['min_distance']:.2f} over {args.n_test_rollouts} "
          f"test episodes on AntMaze_{args.maze} (written to {run_dir})")
    writer.close()
    eval_envs.close()


def prepare(args):
    """Check the command line and settle the settings (`--resume`: the checkpoint's; `--evaluate`: the saved maze, T,
    observation, radius, frame skip and width; else the maze's defaults), join torchrun's group, name the run and
    make its folder."""
    validate_args(args)
    if args.resume is not None and args.evaluate is not None:
        fail("--resume and --evaluate exclude each other: give one.")
    rank, world_size = init_distributed(args)  # (0, 1) in a plain run
    ckpt = None
    if args.resume is not None or args.evaluate is not None:
        ckpt = load_checkpoint(args.resume or args.evaluate, "--resume" if args.resume else "--evaluate")
        for key, before in (("frame_skip", 5), ("train_start", "random"), ("distance_episodes", 0), ("gear", 150.0)):
            ckpt["args"].setdefault(key, before)  # a checkpoint from before these flags ran so
    if args.resume is not None:
        args = resumed_args(args, ckpt, world_size)
    elif args.evaluate is not None:
        for key in ("maze", "max_episode_steps", "contact_forces", "success_radius", "frame_skip", "gear",
                    "hidden_dim"):
            setattr(args, key, ckpt["args"][key])
    resolve_defaults(args)
    check_buffer_size(args, args.max_episode_steps or EPISODE_STEPS[args.maze])  # before the run's folder
    return (args, ckpt, rank, world_size, *make_run_dir(args, ckpt, rank, f"AntMaze_{args.maze}"))


def validate_args(args):
    """Reject bad settings before any work: every message says what is wrong and what is right."""
    args.maze = resolve_maze(args.maze)  # the canonical name, or exit listing the valid ones
    checks = [(("n_epochs", "n_cycles", "num_envs", "n_batches", "n_update_blocks", "batch_size", "buffer_size",
                "hidden_dim", "n_test_rollouts", "prior_chunk_rows", "n_subgoals"), lambda v: v > 0,
               "must be a positive integer"),
              (("max_episode_steps", "frame_skip"), lambda v: v is None or v > 0, "must be a positive integer"),
              (("distance_episodes",), lambda v: v >= 0, "must be >= 0 (0: no success-against-distance evaluation)"),
              (("success_radius", "reward_radius", "gear"), lambda v: v is None or v > 0.0, "must be > 0"),
              (("relabel_ratio", "random_goal_ratio", "random_eps", "polyak"), lambda v: 0.0 <= v <= 1.0,
               "is a probability/fraction and must be in [0, 1]"),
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
