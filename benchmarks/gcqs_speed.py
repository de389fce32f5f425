"""Where GCQS spends its time, and what the subgoal prior costs (a benchmark, not a test). Docs: README.md, "Speed".

All in one run, at batch 256 and 1024 and with 1 and 2 torch threads:
1. One update on a real FetchPush-v4 replay buffer: the buffer, normalisers and networks of
   `gcqs.py` after its first epoch (1000 episodes), with the subgoals' actual repeats. Variants:
   - gcqs at its defaults (merged subgoals, `--prior-dtype auto`, chunked forward);
   - gcqs with the prior in float32 (merged, chunked);
   - gcqs with the plain prior of Eq. (14) (every one of the T+1 subgoals, float32, one forward),
     which is what the script did before the speed-up;
   - gcqs worst case: every subgoal distinct (random goals), at the defaults;
   - gcqs with beta = 0 (no prior);
   - ddpg-style: Eq. (6)'s critic step and one actor step on -Q, same networks and batch;
   - `ddpg_her.update` itself (its own single-Q networks), the training loop's real baseline.
   Plus the cost of building one batch (relabelling, subgoal rows, normalising) and the share of
   the prior's forward that its first layer takes (lever "split the first layer").
2. The training loops themselves: `gcqs.py` and `ddpg_her.py` on FetchPush-v4 (batch 1024,
   `--n-cycles 4 --n-update-blocks 2`), both at once with one thread each, then one after the
   other with two threads; and `gcqs.py` on FetchReach-v4, where the gripper moves at every
   step (no repeated subgoals), and `gcqs.py --beta 0` (no prior at all: the floor that no change
   to the prior can go below). Seconds per update from each run's progress.csv.

python benchmarks/gcqs_speed.py --out benchmarks/out/gcqs_speed.json
"""
import csv
import json
import os
import subprocess
import sys
import tempfile
import time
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


@dataclass
class Args:
    reps: int = 20
    """timed repetitions of each update variant (after 3 warm-up ones); the median is reported"""
    batch_sizes: tuple[int, ...] = (256, 1024)
    """minibatch sizes of the update benchmark"""
    threads: tuple[int, ...] = (1, 2)
    """torch thread counts to measure"""
    skip_loops: bool = False
    """if toggled, time the updates only (no training-loop runs)"""
    checkpoint: Optional[str] = None
    """a FetchPush-v4 `checkpoint.pt` of gcqs.py to take the buffer from (default: train one epoch now)"""
    out: Optional[str] = None
    """write the figures to this JSON file"""


def run(script, extra, cwd, threads):
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    return subprocess.Popen([sys.executable, str(ROOT / f"{script}.py"), *extra], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def finish(proc, cwd):
    out = proc.communicate()[0]
    if proc.returncode != 0:
        raise SystemExit(f"a benchmark run failed:\n{out[-3000:]}")
    (run_dir,) = (Path(cwd) / "runs").iterdir()
    with open(run_dir / "progress.csv") as f:
        return list(csv.DictReader(f)), run_dir


def per_update(rows):
    return sum(float(r["update_s"]) for r in rows) / int(rows[-1]["updates"])


def ddpg_style_update(batch, actor, actor_target, critic, critic_target, actor_optimizer, critic_optimizer, gamma):
    x = torch.cat([batch["obs"], batch["goal"]], -1)
    x_next = torch.cat([batch["obs_next"], batch["goal"]], -1)
    with torch.no_grad():
        a_next = torch.tanh(actor_target(x_next)[0])
        y = torch.clamp(batch["reward"] + gamma * critic_target(x_next, a_next).min(0).values, -1 / (1 - gamma), 0)
    critic_loss = 0.5 * ((critic(x, batch["action"]) - y) ** 2).mean(1).sum()
    critic_optimizer.zero_grad()
    critic_loss.backward()
    critic_optimizer.step()
    critic.requires_grad_(False)
    actor_loss = -critic(x, torch.tanh(actor(x)[0])).min(0).values.mean()
    actor_optimizer.zero_grad()
    actor_loss.backward()
    actor_optimizer.step()
    critic.requires_grad_(True)


def make_batch(args, buffer, obs_norm, goal_norm, compute_reward, rng, distinct):
    """One minibatch as gcqs.py's loop builds it (`gcqs.make_batch`); `distinct=False` replaces the
    subgoals with random goals, so that nothing repeats and no component merges."""
    batch, subgoals, _ = gcqs.make_batch(buffer.episodes(), args, compute_reward, obs_norm, goal_norm, rng,
                                         torch.device("cpu"))
    if not distinct:
        T = buffer.T
        subgoal = buffer.episodes()["ag"][rng.integers(0, buffer.size, args.batch_size)].reshape(-1, 3)
        subgoal = rng.normal(subgoal.mean(0), subgoal.std(0) + 1e-2, subgoal.shape).astype(np.float32)
        subgoals = {"row_sample": torch.arange(args.batch_size).repeat_interleave(T + 1),
                    "subgoal": torch.as_tensor(goal_norm.normalize(subgoal)),
                    "log_weight": torch.full((args.batch_size * (T + 1),), -float(np.log(T + 1))),
                    "has_prior": torch.ones(args.batch_size, dtype=torch.bool)}
    return batch, subgoals


def median_time(fn, reps):
    for _ in range(3):
        fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def time_updates(ckpt, batch_size, reps):
    args = gcqs.Args(**{**ckpt["args"], "batch_size": batch_size})
    import gymnasium as gym

    env = gym.make("FetchPush-v4")
    compute_reward = env.unwrapped.compute_reward
    obs_dim, goal_dim, act_dim = 25, 3, 4
    buffer = gcqs.ReplayBuffer(args.buffer_size, 50, obs_dim, goal_dim, act_dim, args.subgoal_merge_tol)
    buffer.load_state_dict(ckpt["buffer"])
    obs_norm, goal_norm = gcqs.Normalizer(obs_dim), gcqs.Normalizer(goal_dim)
    obs_norm.load_state_dict(ckpt["obs_norm"]), goal_norm.load_state_dict(ckpt["goal_norm"])
    actor, actor_target = gcqs.Actor(obs_dim, goal_dim, act_dim), gcqs.Actor(obs_dim, goal_dim, act_dim)
    critic, critic_target = gcqs.Critic(obs_dim, goal_dim, act_dim), gcqs.Critic(obs_dim, goal_dim, act_dim)
    for name, net in [("actor", actor), ("actor_target", actor_target), ("critic", critic),
                      ("critic_target", critic_target)]:
        net.load_state_dict(ckpt[name])
    opts = torch.optim.Adam(actor.parameters(), 1e-3), torch.optim.Adam(critic.parameters(), 1e-3)
    d_actor, d_actor_t = ddpg_her.Actor(obs_dim, goal_dim, act_dim), ddpg_her.Actor(obs_dim, goal_dim, act_dim)
    d_critic, d_critic_t = ddpg_her.Critic(obs_dim, goal_dim, act_dim), ddpg_her.Critic(obs_dim, goal_dim, act_dim)
    d_opts = torch.optim.Adam(d_actor.parameters(), 1e-3), torch.optim.Adam(d_critic.parameters(), 1e-3)
    d_args = ddpg_her.Args()

    rng = np.random.default_rng(0)
    batch, subgoals = make_batch(args, buffer, obs_norm, goal_norm, compute_reward, rng, True)
    _, worst = make_batch(args, buffer, obs_norm, goal_norm, compute_reward, rng, False)
    T = buffer.T
    every = {"row_sample": torch.arange(batch_size).repeat_interleave(T + 1),
             "subgoal": torch.as_tensor(goal_norm.normalize(
                 buffer.episodes()["ag"][rng.integers(0, buffer.size, batch_size)].reshape(-1, goal_dim))),
             "log_weight": torch.full((batch_size * (T + 1),), -float(np.log(T + 1))),
             "has_prior": torch.ones(batch_size, dtype=torch.bool)}
    auto = gcqs.resolve_prior_dtype("auto", torch.device("cpu"))
    plain_args = gcqs.Args(**{**vars(args), "prior_chunk_rows": 10**9})

    def gcqs_update(sg, a, dtype):
        return lambda: gcqs.update(batch, sg, actor, actor_target, critic, critic_target, *opts, a, dtype)

    variants = {
        "gcqs (defaults: merged, auto dtype, chunked)": gcqs_update(subgoals, args, auto),
        "gcqs (merged, float32, chunked)": gcqs_update(subgoals, args, torch.float32),
        "gcqs (plain Eq. 14: all T+1 rows, float32, one forward)": gcqs_update(every, plain_args, torch.float32),
        "gcqs worst case (no repeats, defaults)": gcqs_update(worst, args, auto),
        "gcqs (beta 0, no prior)": gcqs_update(subgoals, gcqs.Args(**{**vars(args), "beta": 0.0}), auto),
        "ddpg-style (same nets, batch)": lambda: ddpg_style_update(batch, actor, actor_target, critic,
                                                                   critic_target, *opts, 0.98),
        "ddpg_her.update (its own nets)": lambda: ddpg_her.update(batch, d_actor, d_actor_t, d_critic, d_critic_t,
                                                                  *d_opts, d_args),
    }
    state = {name: net.state_dict() for name, net in [("actor", actor), ("critic", critic)]}
    result = {name: median_time(fn, reps) for name, fn in variants.items()}
    actor.load_state_dict(state["actor"]), critic.load_state_dict(state["critic"])
    result["batch building (relabel, subgoal rows, normalise)"] = median_time(
        lambda: make_batch(args, buffer, obs_norm, goal_norm, compute_reward, rng, True), reps)
    x = torch.cat([batch["obs"][subgoals["row_sample"]], subgoals["subgoal"]], -1)
    with torch.no_grad(), torch.autocast("cpu", dtype=auto, enabled=auto != torch.float32):
        whole = median_time(lambda: [actor_target(c) for c in x.split(args.prior_chunk_rows)], reps)
        first = median_time(lambda: [actor_target.net[0](c) for c in x.split(args.prior_chunk_rows)], reps)
    env.close()
    return result, {"prior_rows": len(subgoals["row_sample"]), "worst_rows": len(worst["row_sample"]),
                    "plain_rows": batch_size * (T + 1), "first_layer_share_of_prior_forward": first / whole,
                    "prior_dtype": str(auto).replace("torch.", "")}


LOOP = ["--n-epochs", "1", "--n-cycles", "4", "--n-update-blocks", "2", "--batch-size", "1024",
        "--n-test-rollouts", "10", "--no-save-model"]


def time_loops(threads):
    """Seconds per update inside the training loops: with one thread, gcqs.py and ddpg_her.py run
    at once (one core each, as two runs share this machine); with more, one after the other."""
    push, reach = ["--env-id", "FetchPush-v4", *LOOP], ["--env-id", "FetchReach-v4", *LOOP]
    pairs = [[("gcqs_push", "gcqs", push), ("ddpg_her_push", "ddpg_her", push)],
             [("gcqs_reach", "gcqs", reach), ("ddpg_her_reach", "ddpg_her", reach)],
             [("gcqs_beta0_push", "gcqs", push + ["--beta", "0"]), ("ddpg_her_push_again", "ddpg_her", push)]]
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for pair in pairs:
            jobs = {}
            for key, script, extra in pair:
                cwd = Path(tmp) / key
                cwd.mkdir()
                jobs[key] = (run(script, extra, cwd, threads), cwd)
                if threads > 1:
                    rows[key] = finish(*jobs[key])[0]
            if threads == 1:
                for key, job in jobs.items():
                    rows[key] = finish(*job)[0]
    out = {key: per_update(r) for key, r in rows.items()}
    out["distinct_subgoals_push"] = float(rows["gcqs_push"][0]["distinct_subgoals"])
    out["distinct_subgoals_reach"] = float(rows["gcqs_reach"][0]["distinct_subgoals"])
    return out


if __name__ == "__main__":
    args = tyro.cli(Args)
    report = {"cpu_count": os.cpu_count(), "prior_dtype_auto": str(gcqs.resolve_prior_dtype("auto", torch.device("cpu")))}
    with tempfile.TemporaryDirectory() as tmp:
        path = args.checkpoint
        if path is None:  # one real epoch of gcqs.py on FetchPush-v4 fills the buffer
            t0 = time.time()
            rows, run_dir = finish(run("gcqs", ["--env-id", "FetchPush-v4", "--n-epochs", "1"], tmp, max(args.threads)), tmp)
            path = str(run_dir / "checkpoint.pt")
            report["buffer_epoch"] = {"wall_s": time.time() - t0, **{k: rows[0][k] for k in (
                "rollout_s", "update_s", "eval_s", "distinct_subgoals", "prior_rows")}}
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    report["updates"] = {}
    for threads in args.threads:
        torch.set_num_threads(threads)
        for batch_size in args.batch_sizes:
            times, info = time_updates(ckpt, batch_size, args.reps)
            report["updates"][f"threads{threads}_batch{batch_size}"] = {"seconds": times, **info}
            base = times["ddpg-style (same nets, batch)"]
            print(f"one update, {threads} thread(s), batch {batch_size}, FetchPush-v4 buffer after one epoch "
                  f"(prior rows: {info['prior_rows']} merged, {info['plain_rows']} plain; first layer "
                  f"{100 * info['first_layer_share_of_prior_forward']:.0f}% of the prior forward):", flush=True)
            for name, seconds in times.items():
                print(f"  {name:58s} {seconds * 1000:8.1f} ms   {seconds / base:5.2f}x ddpg-style", flush=True)
    if not args.skip_loops:
        report["loops"] = {}
        for threads in args.threads:
            loop = time_loops(threads)
            report["loops"][f"threads{threads}"] = loop
            print(f"training loops, {threads} thread(s) ({'both at once' if threads == 1 else 'one at a time'}), "
                  f"batch 1024, s per update: gcqs {loop['gcqs_push'] * 1000:.1f} ms, ddpg_her "
                  f"{loop['ddpg_her_push'] * 1000:.1f} ms ({loop['gcqs_push'] / loop['ddpg_her_push']:.2f}x) on "
                  f"FetchPush-v4 ({loop['distinct_subgoals_push']:.1f} distinct subgoals per episode); FetchReach-v4: "
                  f"gcqs {loop['gcqs_reach'] * 1000:.1f} ms, ddpg_her {loop['ddpg_her_reach'] * 1000:.1f} ms "
                  f"({loop['gcqs_reach'] / loop['ddpg_her_reach']:.2f}x, "
                  f"{loop['distinct_subgoals_reach']:.1f} distinct); gcqs --beta 0 (no prior) on FetchPush-v4 "
                  f"{loop['gcqs_beta0_push'] * 1000:.1f} ms, ddpg_her again {loop['ddpg_her_push_again'] * 1000:.1f} ms",
                  flush=True)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)
