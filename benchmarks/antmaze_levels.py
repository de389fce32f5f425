"""Chance levels of `antmaze_gcqs.py`'s success-against-distance evaluation, and its figure (a benchmark, not a test).
Docs: docs/antmaze.md#success-against-distance.

1. The levels: the script's own evaluation (`evaluate_path_cells`: the same cells along the shortest corridor path,
   episodes per cell, T, frame skip, radius and env seeds, SeedSequence([seed, 3])) run with a zero-action policy
   and with uniform random actions in [-1, 1] (a torch generator seeded with the seed), and, for its cost, with an
   untrained actor (what an epoch's evaluation spends). Computed once per setting and cached in
   `--cache` (benchmarks/results/antmaze/chance_levels.json), keyed by the settings; `--recompute` redoes them.
2. The figure (`--runs`): success rate against path cell (1 = next to the start cell, N = the goal cell) for
   selected epochs of each run's progress.csv (`--epochs`; default the first, middle and last), with the two
   chance levels of the run's settings (read from its best_model.pt / checkpoint.pt, or the manifest.json that
   `antmaze_runs.py` keeps beside a kept run's progress.csv, else this command's flags).
3. `--curves`: the same runs against env steps instead, one panel per path cell, then the test pair's success and
   final distance, each run a line, with the chance levels of the first run's settings (at the test pair those of
   its goal cell, the same start and goal cells in other episodes).

python benchmarks/antmaze_levels.py --maze U
python benchmarks/antmaze_levels.py --runs runs/AntMaze_U__antmaze_gcqs__1__1700000000 --png benchmarks/figures/x.png
python benchmarks/antmaze_levels.py --curves --runs benchmarks/results/antmaze/U/default_seed1 --png curves.png
"""
import csv
import json
import os
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import antmaze_gcqs as am  # noqa: E402

SETTINGS = ("maze", "max_episode_steps", "frame_skip", "gear", "success_radius", "distance_episodes", "seed")


@dataclass
class Args:
    maze: str = "U"
    """the maze (as antmaze_gcqs.py's --maze)"""
    max_episode_steps: Optional[int] = None
    """T; default: the maze's (antmaze_gcqs.py's)"""
    frame_skip: Optional[int] = None
    """default: the maze's (antmaze_gcqs.py's)"""
    gear: Optional[float] = None
    """motor torque at action +-1; default: the maze's (antmaze_gcqs.py's)"""
    success_radius: Optional[float] = None
    """default: the maze's (antmaze_gcqs.py's)"""
    distance_episodes: int = 10
    """episodes per path cell (antmaze_gcqs.py's default)"""
    seed: int = 1
    """the run's seed: env seeds SeedSequence([seed, 3]) as the script's, and the random actions' generator"""
    runs: tuple[str, ...] = ()
    """run folders (or their progress.csv) to draw; none: only the levels"""
    epochs: tuple[int, ...] = ()
    """epochs to draw from each run; default: its first, middle and last"""
    cache: str = "benchmarks/results/antmaze/chance_levels.json"
    """the cached levels, keyed by their settings"""
    recompute: bool = False
    """if toggled, compute the levels again even where the cache has them"""
    curves: bool = False
    """if toggled, draw `--runs` against env steps: success at each path cell, the test pair's success and distance"""
    labels: tuple[str, ...] = ()
    """with --curves, one legend label per run (default: the run folders' names)"""
    png: Optional[str] = None
    """the figure's path; default: benchmarks/figures/antmaze_{maze}_path_cells.png (--curves: ..._curves.png)"""


class ZeroActor(torch.nn.Module):
    """tanh(mu) = 0: the ant's motors idle."""

    def forward(self, x):
        return torch.zeros(len(x), 8), torch.zeros(len(x), 8)


class UniformActor(torch.nn.Module):
    """tanh(mu) uniform in [-1, 1]: mu = atanh(u), u ~ U(-1, 1), from its own generator."""

    def __init__(self, seed):
        super().__init__()
        self.generator = torch.Generator().manual_seed(seed)

    def forward(self, x):
        u = 2 * torch.rand(len(x), 8, generator=self.generator, dtype=torch.float64) - 1
        return torch.atanh(u).float(), torch.zeros(len(x), 8)


def resolved(settings):
    """The settings with the script's per-maze defaults filled in, as the run records them."""
    args = am.Args(**{key: settings[key] for key in SETTINGS})
    am.validate_args(args)  # the canonical maze name, or a clear error
    am.resolve_defaults(args)
    args.max_episode_steps = args.max_episode_steps or am.EPISODE_STEPS[args.maze]
    return {key: getattr(args, key) for key in SETTINGS}


def key_of(settings):
    return (f"{settings['maze']} T={settings['max_episode_steps']} frame_skip={settings['frame_skip']} "
            f"gear={settings['gear']:g} "
            f"radius={settings['success_radius']:g} episodes={settings['distance_episodes']} seed={settings['seed']}")


def compute_levels(settings):
    """The zero-action and the random-action levels (and an untrained actor's) by `am.evaluate_path_cells`."""
    args = am.Args(**settings)
    T, cells = settings["max_episode_steps"], am.corridor_path(settings["maze"])
    envs = am.make_vec_env(args.maze, min(args.distance_episodes, 20), args.seed, 3, T, frame_skip=args.frame_skip,
                           gear=args.gear)
    space = envs.single_observation_space
    obs_dim, goal_dim = space["observation"].shape[0], space["desired_goal"].shape[0]
    seeds = am.env_seeds(envs.num_envs, args.seed, 3)
    torch.manual_seed(args.seed)
    policies = {"zero": ZeroActor(), "random": UniformActor(args.seed),
                "untrained_actor": am.Actor(obs_dim, goal_dim, envs.single_action_space.shape[0])}
    result = {"settings": settings, "cells": [list(cell) for cell in cells],
              "env_steps": len(cells) * args.distance_episodes * T, "torch_threads": torch.get_num_threads(),
              "machine_load_1min": round(os.getloadavg()[0], 2)}
    for name, actor in policies.items():
        t0 = time.time()
        success, final = am.evaluate_path_cells(envs, seeds, cells, T, actor, am.Normalizer(obs_dim),
                                                am.Normalizer(goal_dim), args, torch.device("cpu"))
        result[name] = {"success": success.tolist(), "final_distance": final.round(3).tolist(),
                        "seconds": round(time.time() - t0, 2)}
        print(f"{name}: success {np.round(success, 2).tolist()}, final distance {np.round(final, 2).tolist()}, "
              f"{result[name]['seconds']:.1f} s", flush=True)
    envs.close()
    return result


def levels(settings, cache, recompute=False):
    """The levels of these (resolved) settings, from `cache` or computed and added to it."""
    path = ROOT / cache if not os.path.isabs(cache) else Path(cache)
    table = json.loads(path.read_text()) if path.exists() else {}
    key = key_of(settings)
    if key not in table or recompute:
        print(f"computing the chance levels of {key}", flush=True)
        table[key] = compute_levels(settings)
        path.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps(dict(sorted(table.items())), indent=1)
        flat = r"\[(?:[^\[\]{}]|\[[^\[\]{}]*\])*\]"  # lists (of numbers, or of lists of them) on one line
        path.write_text(re.sub(flat, lambda m: json.dumps(json.loads(m.group())), text) + "\n")
    return table[key]


def run_settings(run, fallback):
    """A run's folder, its progress.csv rows and settings (from its saved model, else `fallback`)."""
    folder = Path(run).parent if Path(run).name == "progress.csv" else Path(run)
    with open(folder / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    for name in ("best_model.pt", "checkpoint.pt"):
        if (folder / name).exists():
            saved = torch.load(folder / name, map_location="cpu", weights_only=True, mmap=True)["args"]
            saved.setdefault("frame_skip", 5)  # a run from before the flag
            saved.setdefault("gear", 150.0)  # a run from before the flag: gymnasium's motors
            return folder, rows, resolved({key: saved.get(key, fallback[key]) for key in SETTINGS})
    if (folder / "manifest.json").exists():  # a kept run (antmaze_runs.py): the settings it resolved
        saved = json.loads((folder / "manifest.json").read_text())
        return folder, rows, resolved({key: saved.get(key, fallback[key]) for key in SETTINGS})
    return folder, rows, fallback


def draw(runs, epochs, cache, recompute, fallback, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(runs), figsize=(5.5 * len(runs), 3.8), squeeze=False)
    for ax, run in zip(axes[0], runs):
        folder, rows, settings = run_settings(run, fallback)
        chance = levels(settings, cache, recompute)
        n = len(chance["cells"])
        if "success_cell_1" not in rows[0]:
            raise SystemExit(f"{folder}: progress.csv has no success_cell_k columns (a run with --distance-episodes 0)")
        by_epoch = {int(row["epoch"]): row for row in rows}
        cells = np.arange(1, n + 1)
        for epoch in epochs or sorted({min(by_epoch), sorted(by_epoch)[len(by_epoch) // 2], max(by_epoch)}):
            if epoch not in by_epoch:
                raise SystemExit(f"{folder}: no epoch {epoch} in progress.csv ({min(by_epoch)}..{max(by_epoch)})")
            row = by_epoch[epoch]
            ax.plot(cells, [float(row[f"success_cell_{k}"]) for k in cells], marker="o", label=f"epoch {epoch}")
        ax.plot(cells, chance["zero"]["success"], "k--", label="zero actions")
        ax.plot(cells, chance["random"]["success"], "k:", label="random actions")
        ax.set(xlabel="path cell (1: next to the start, N: the goal)", ylabel="success rate", ylim=(-0.05, 1.05),
               xticks=cells, title=f"{folder.name[:40]}\n{key_of(settings)}")
        ax.title.set_fontsize(8)
        ax.legend(fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    print(f"written to {path}")


def draw_curves(runs, labels, cache, recompute, fallback, path):
    """Each run's success at every path cell, and the test pair's success and final distance, against env steps,
    with the zero- and random-action levels of the first run's settings; returns what was drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    loaded = [run_settings(run, fallback) for run in runs]
    chance = levels(loaded[0][2], cache, recompute)
    n = len(chance["cells"])
    panels = [(f"success_cell_{k}", f"path cell {k}" + (" (the goal cell)" if k == n else ""), "success rate")
              for k in range(1, n + 1)]
    panels += [("success_rate", "test pair: start to goal cell", "success rate"),
               ("final_distance", "test pair: final distance to the goal", "distance")]
    level_of = {f"success_cell_{k}": (chance["zero"]["success"][k - 1], chance["random"]["success"][k - 1])
                for k in range(1, n + 1)}
    level_of["success_rate"] = (chance["zero"]["success"][-1], chance["random"]["success"][-1])
    level_of["final_distance"] = (chance["zero"]["final_distance"][-1], chance["random"]["final_distance"][-1])
    columns = (len(panels) + 1) // 2
    fig, axes = plt.subplots(2, columns, figsize=(3.6 * columns, 6.4), squeeze=False)
    drawn = {"levels": level_of, "runs": {}}
    for (folder, rows, _), label in zip(loaded, labels or [Path(run).name for run in runs]):
        if "success_cell_1" not in rows[0]:
            raise SystemExit(f"{folder}: progress.csv has no success_cell_k columns (a run with --distance-episodes 0)")
        steps = [int(row["env_steps"]) / 1e6 for row in rows]
        drawn["runs"][label] = {"env_steps_M": steps}
        for ax, (column, _, _) in zip(axes.flat, panels):
            values = [float(row[column]) for row in rows]
            drawn["runs"][label][column] = values
            ax.plot(steps, values, marker=".", label=label)
    for ax, (column, title, ylabel) in zip(axes.flat, panels):
        zero, uniform = level_of[column]
        ax.axhline(zero, color="k", linestyle="--", linewidth=1, label="zero actions")
        ax.axhline(uniform, color="k", linestyle=":", linewidth=1, label="random actions")
        ax.set(title=title, xlabel="env steps (M)", ylabel=ylabel)
        if ylabel == "success rate":
            ax.set_ylim(-0.05, 1.05)
        ax.title.set_fontsize(9)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    handles, names = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=min(len(names), 4), fontsize=8)
    fig.suptitle(key_of(loaded[0][2]), fontsize=9)
    fig.tight_layout(rect=(0, 0.04 + 0.03 * ((len(names) - 1) // 4), 1, 1))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"written to {path}")
    return drawn


if __name__ == "__main__":
    args = tyro.cli(Args)
    settings = resolved({key: getattr(args, key) for key in SETTINGS})
    if args.labels and len(args.labels) != len(args.runs):
        raise SystemExit(f"--labels: {len(args.labels)} labels for {len(args.runs)} runs; give one per run")
    if args.curves:
        if not args.runs:
            raise SystemExit("--curves draws runs: give them with --runs")
        png = args.png or str(ROOT / "benchmarks" / "figures" / f"antmaze_{settings['maze']}_curves.png")
        draw_curves(args.runs, args.labels, args.cache, args.recompute, settings, png)
    elif args.runs:
        png = args.png or str(ROOT / "benchmarks" / "figures" / f"antmaze_{settings['maze']}_path_cells.png")
        draw(args.runs, args.epochs, args.cache, args.recompute, settings, png)
    else:
        found = levels(settings, args.cache, args.recompute)
        print(json.dumps({key: found[key] for key in ("cells", "zero", "random", "untrained_actor", "env_steps")}))
