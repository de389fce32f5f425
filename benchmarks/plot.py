"""Figures of the FetchPush comparison, from committed results or from run folders. Docs: README.md, "Results".

Reads runs from `--results` (`benchmarks/results/fetchpush/{protocol}/{script}_seed{seed}/`, as
`benchmarks/fetchpush_runs.py` leaves them) or from `--runs` (folders `runs/{run_name}/` that
the algorithm scripts write), and writes to `--out`:
- `success.png`: test success against epochs and against episodes, mean and spread (std) over
  seeds per script, one column per protocol, with the zero-action level (the paper's Fig. 5);
- `episodes_to_threshold.png` and `episodes_to_threshold.md`: the episodes each script needs
  before its seed-mean success first reaches each `--thresholds` value (D.5, Fig. 16);
- `relabel_offsets.png`: the histogram of relabel offsets used in updates (Fig. 2);
- `successful_lengths.png`: the lengths of successful test episodes at the last epoch (Fig. 6);
- `ablations.png` and `ablations.md`: runs of `--ablations` (gcqs with other flags) per epoch
  beside gcqs and ddpg_her of the same protocol and seed: success, policy log-std and |action|,
  KL, Q; the table gives each run's episodes to 0.3 / 0.45 / 0.6 and its last success and log-std;
- `subgoals.png` and `subgoals.md` (`--subgoal-readings`, with `--results` only): the GCQS readings
  on the one-block protocol (all: `{results}/blocks1/gcqs_seed*`; future, ahead, F2, F0, F2-future,
  beta0, rawstep2: `{ablations}/blocks1/gcqs-{sgfuture,sgahead,F2,F0,F2-future,beta0[-bcmean],rawstep2}_seed*`)
  beside ddpg_her: each seed's success against episodes and the seed mean, one panel per reading, and
  the episodes to 0.3 / 0.45 / 0.6 / 0.9; the table adds the final success, the decision score (mean
  success over epochs 16-20, complete seeds) and each run's prior dtype and CPU (from its manifest),
  applies the decision rule for the default reading (KL on: all, future, ahead, F2, F0, F2-future;
  seeds 1-3), and pools `--default-reading` against ddpg_her over seeds 1-5 (the target, and the
  ratio of ddpg_her's episodes to 0.45 and 0.6 to the reading's);
- `subgoals_mechanism.md` (with `subgoals.md`): per epoch, success, |action|, policy log-std and KL
  at the desired goal and the prior's log-std before its floor, of the old default reading (all) and
  of `--default-reading`, seeds 2 and 4.
- with `--tasks`, only `tasks.png` and `tasks.md`: the paper's Fig. 5 on the tasks of
  `benchmarks/fetchpush_runs.py` (FetchReach, FetchPush, FetchPickAndPlace, FetchSlide, HandReach,
  HandManipulateBlockRotateZ), a panel per task with gcqs and ddpg_her, each seed and the seed mean, and
  the zero-action level (`{task}/zero_action.json`, benchmarks/zero_action.py); the table gives per seed
  and seed mean the episodes to 0.3 / 0.45 / 0.6 / 0.9 (and to 0.5 on BlockRotateZ, the paper's D.5), the
  final and best success, the wall time and its split (rollout, update, evaluation), a verdict per task,
  and names each seed that never leaves the zero-action level; an "At a glance" table has a row per task
  (the README's). Runs continued past a task's epochs (`{task}_epochs{N}/`) get a section and a row of
  their own, and the panel draws each seed's longest run.
The histograms come from each run's TensorBoard events. Missing or partial runs are named (on
stdout and in the table) and the rest is still drawn: a script's curves and table row use its
complete runs, or, where it has none, its partial ones up to their common length.

python benchmarks/plot.py --results benchmarks/results/fetchpush --out benchmarks/figures
python benchmarks/plot.py --tasks --out benchmarks/figures   # FetchPush's gcqs: --default-reading (F2)
"""
import csv
import glob
import importlib.util
import json
import re
import shlex
import subprocess
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
import numpy as np  # noqa: E402
import tyro  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("fetchpush_runs", ROOT / "benchmarks" / "fetchpush_runs.py")
_runs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_runs)
TASKS, TASK_FOLDER = _runs.TASKS, _runs.task_name  # the paper's tasks and their results folders
COLORS = {"gcqs": "tab:red", "ddpg_her": "tab:blue", "wgcsl": "tab:green"}
T = 50  # FetchPush episode length


@dataclass
class Args:
    results: str = "benchmarks/results/fetchpush"
    """folder of committed results: {protocol}/{script}_seed{seed}/progress.csv (+ events, manifest)"""
    runs: tuple[str, ...] = ()
    """run folders (runs/{run_name}/ with progress.csv) to plot instead of `--results`"""
    scripts: tuple[str, ...] = ("gcqs", "ddpg_her", "wgcsl")
    """scripts expected in every protocol (a missing one is named)"""
    seeds: tuple[int, ...] = (1, 2, 3)
    """seeds expected of each script"""
    expected: tuple[str, ...] = ("blocks1:20", "blocks13:6:1")
    """protocol:epochs[:seeds] that should be complete, seeds comma-separated (default `--seeds`);
    blocks13 needs gcqs and ddpg_her only, and the issue's budget there is one seed"""
    thresholds: tuple[float, ...] = (0.3, 0.45, 0.6)
    """success rates whose first crossing is tabulated"""
    zero_action: bool = True
    """draw the zero-action level (from `{results}/zero_action.json`; computed and cached if missing)"""
    out: str = "benchmarks/figures"
    """folder for the PNGs and the table"""
    ablations: Optional[str] = "benchmarks/results/fetchpush_ablations"
    """folder of ablation runs ({protocol}/gcqs-{tag}_seed{seed}/, `fetchpush_runs.py --tag`): drawn
    per epoch beside gcqs and ddpg_her of the same protocol and seed in `ablations.png` (None: skip)"""
    subgoal_readings: bool = True
    """write subgoals.png, subgoals.md and subgoals_mechanism.md: the GCQS readings (all, future, ahead,
    F2, F0, F2-future, beta0, rawstep2) on blocks1 beside ddpg_her, and the decision rule for the
    default reading (with `--results` only)"""
    default_reading: str = "F2"
    """the reading pooled over seeds 1-5 against ddpg_her in subgoals.md ("default vs DDPG+HER") and
    shown per epoch beside all in subgoals_mechanism.md (F2: gcqs.py's defaults, chosen by the rule on seeds 1-3)"""
    tasks: bool = False
    """draw only tasks.png and tasks.md instead: the paper's Fig. 5, a panel per task of
    benchmarks/fetchpush_runs.py (gcqs and ddpg_her, each seed and the seed mean, the zero-action level),
    from `{tasks_results}/{task}/blocks1/`; FetchPush's gcqs runs are `--default-reading`'s"""
    tasks_results: str = "benchmarks/results"
    """the folder of the tasks' results folders (fetchreach/, fetchpush/, ...), for `--tasks`"""


def read_rows(path):
    with open(path) as f:
        return [{k: float(v) for k, v in row.items() if v not in ("", None)} for row in csv.DictReader(f)]


def load_results(folder):
    """{(protocol, script, seed): run} from a results folder."""
    runs = {}
    for progress in sorted(Path(folder).glob("*/*_seed*/progress.csv")):
        match = re.fullmatch(r"(.+)_seed(\d+)", progress.parent.name)
        if match:
            runs[progress.parent.parent.name, match.group(1), int(match.group(2))] = {
                "rows": read_rows(progress), "dir": progress.parent}
    return runs


def load_runs(folders):
    """{(protocol, script, seed): run} from run folders named {env_id}__{exp_name}__{seed}__{time}."""
    runs = {}
    for folder in folders:
        folder = Path(folder)
        parts = folder.name.split("__")
        if len(parts) != 4 or not (folder / "progress.csv").exists():
            print(f"skipped {folder}: not a run folder with progress.csv")
            continue
        rows = read_rows(folder / "progress.csv")
        if not rows:
            print(f"skipped {folder}: progress.csv has no epochs yet")
            continue
        per_epoch = int(rows[0]["updates"])
        protocol = f"blocks{per_epoch // 2000}" if per_epoch % 2000 == 0 else f"{per_epoch}_updates_per_epoch"
        runs[protocol, parts[1], int(parts[2])] = {"rows": rows, "dir": folder}
    return runs


def check_expected(runs, args):
    """Lines naming every expected run that is missing or has fewer epochs than expected."""
    lines = []
    for item in args.expected:
        protocol, epochs, *seeds = item.split(":")
        seeds = [int(s) for s in seeds[0].split(",")] if seeds else args.seeds
        scripts = [s for s in args.scripts if protocol != "blocks13" or s != "wgcsl"]
        for script in scripts:
            for seed in seeds:
                run = runs.get((protocol, script, seed))
                if run is None:
                    lines.append(f"missing: {protocol}/{script}_seed{seed}")
                elif len(run["rows"]) < int(epochs):
                    lines.append(f"partial: {protocol}/{script}_seed{seed} has {len(run['rows'])} of {epochs} epochs")
    return lines


def success_matrix(group):
    """Seeds' success over their common epochs: (seeds, epochs), and the episodes of those epochs."""
    n = min(len(run["rows"]) for run in group)
    success = np.array([[row["success_rate"] for row in run["rows"][:n]] for run in group])
    episodes = np.array([row["episodes"] for row in group[0]["rows"][:n]])
    return success, episodes


def episodes_to(success, episodes, threshold):
    """Episodes at the first epoch whose seed-mean success reaches `threshold` (None: not reached)."""
    hit = np.nonzero(success.mean(0) >= threshold)[0]
    return None if len(hit) == 0 else int(episodes[hit[0]])


def histogram_counts(events_paths, tag, last_only=False):
    """Counts on the integers 1..T of a TensorBoard histogram, summed over files and epochs (or the
    last epoch only). A bucket (lo, hi] spreads its count evenly over the integers in it (exact for
    the scripts' integer bins; older runs used TensorBoard's default ~10 %-wide buckets)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    counts, found = np.zeros(T + 1), False
    events = []
    for path in events_paths:
        acc = EventAccumulator(str(path), size_guidance={"histograms": 0})
        acc.Reload()
        if tag in acc.Tags()["histograms"]:
            events += acc.Histograms(tag)
    if last_only and events:
        last = max(e.step for e in events)
        events = [e for e in events if e.step == last]
    for event in events:
        h = event.histogram_value
        limits, buckets = list(h.bucket_limit), list(h.bucket)
        for i, count in enumerate(buckets):
            if count == 0:
                continue
            lo = limits[i - 1] if i > 0 else h.min - 0.5
            ints = np.arange(np.floor(lo) + 1, np.floor(limits[i]) + 1).astype(int)
            ints = ints[(ints >= 1) & (ints <= T)]
            if len(ints):
                counts[ints] += count / len(ints)
                found = True
    return counts[1:] if found else None


def zero_action_levels(results, seeds, n_epochs):
    """Success of zero actions on each seed's test goals per epoch (test envs: stream 1, as the
    scripts build them), cached in `{results}/zero_action.json`."""
    path = Path(results) / "zero_action.json"
    cache = json.loads(path.read_text()) if path.exists() else {}
    todo = [s for s in seeds if len(cache.get(str(s), [])) < n_epochs]
    if todo:
        spec = importlib.util.spec_from_file_location("fetchpush_compare", ROOT / "benchmarks" / "fetchpush_compare.py")
        compare = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(compare)
        for seed in todo:
            print(f"zero-action level of seed {seed}: {n_epochs} epochs of 100 test episodes")
            cache[str(seed)] = compare.zero_action_success(seed, n_epochs)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(cache, indent=2) + "\n")
    return np.array([cache[str(s)][:n_epochs] for s in seeds])


def plot_success(groups, zero, out):
    protocols = sorted({p for p, _ in groups})
    fig, axes = plt.subplots(2, len(protocols), figsize=(5.5 * len(protocols), 7.5), squeeze=False)
    for col, protocol in enumerate(protocols):
        for (p, script), group in sorted(groups.items()):
            if p != protocol:
                continue
            success, episodes = success_matrix(group)
            mean, std = success.mean(0), success.std(0)
            label = f"{script} ({len(group)} seed{'s' if len(group) > 1 else ''})"
            for row, x in enumerate((np.arange(1, len(mean) + 1), episodes)):
                ax = axes[row, col]
                ax.plot(x, mean, color=COLORS.get(script), label=label, marker="o", ms=3)
                ax.fill_between(x, mean - std, mean + std, color=COLORS.get(script), alpha=0.2)
        if zero is not None:
            n = max(len(g[0]["rows"]) for (p, _), g in groups.items() if p == protocol)
            level = zero[:, :n].mean(0)
            episodes = np.arange(1, len(level) + 1) * 1000
            for row, x in enumerate((np.arange(1, len(level) + 1), episodes)):
                axes[row, col].plot(x, level, color="grey", ls="--", label="zero action")
        axes[0, col].set(title=f"FetchPush-v4, {protocol}", xlabel="epoch (1000 episodes)", ylabel="test success")
        axes[1, col].set(xlabel="episodes", ylabel="test success")
        for ax in axes[:, col]:
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
        axes[0, col].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "success.png", dpi=110)
    plt.close(fig)


def threshold_table(groups, thresholds):
    """Rows (protocol, script, seeds, epochs, {threshold: episodes or None}, per-seed crossings)."""
    table = []
    for (protocol, script), group in sorted(groups.items()):
        success, episodes = success_matrix(group)
        reached = {thr: episodes_to(success, episodes, thr) for thr in thresholds}
        per_seed = {thr: [episodes_to(s[None], episodes, thr) for s in success] for thr in thresholds}
        table.append((protocol, script, len(group), len(episodes), reached, per_seed))
    return table


def write_table(table, thresholds, notes, out):
    head = "| protocol | script | seeds | epochs | " + " | ".join(f"episodes to {t}" for t in thresholds) + " |"
    lines = [head, "|" + "---|" * (4 + len(thresholds))]
    for protocol, script, n_seeds, n_epochs, reached, per_seed in table:
        cells = []
        for thr in thresholds:
            seeds = ", ".join("-" if e is None else str(e) for e in per_seed[thr])
            cells.append(f"{'not reached' if reached[thr] is None else reached[thr]} ({seeds})")
        lines.append(f"| {protocol} | {script} | {n_seeds} | {n_epochs} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Episodes at the first epoch whose mean success over seeds reaches the threshold; in brackets, "
                 "each seed's own crossing (-: not reached).")
    lines += [f"- {note}" for note in notes]
    text = "\n".join(lines) + "\n"
    (out / "episodes_to_threshold.md").write_text(text)
    return text


def plot_thresholds(table, thresholds, out):
    protocols = sorted({row[0] for row in table})
    fig, axes = plt.subplots(1, len(protocols), figsize=(5.5 * len(protocols), 4), squeeze=False)
    for col, protocol in enumerate(protocols):
        ax = axes[0, col]
        rows = [r for r in table if r[0] == protocol]
        width = 0.8 / max(1, len(rows))
        for i, (_, script, n_seeds, n_epochs, reached, _) in enumerate(rows):
            x = np.arange(len(thresholds)) + (i - (len(rows) - 1) / 2) * width
            values = [reached[t] or 0 for t in thresholds]
            ax.bar(x, values, width, color=COLORS.get(script), label=f"{script} ({n_seeds} seeds, {n_epochs} ep.)")
            for xi, t in zip(x, thresholds):
                if reached[t] is None:
                    ax.text(xi, 0, f"> {n_epochs * 1000}", rotation=90, ha="center", va="bottom", fontsize=7)
        ax.set_xticks(np.arange(len(thresholds)), [f"success {t}" for t in thresholds])
        ax.set(title=f"episodes to reach, {protocol}", ylabel="episodes")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "episodes_to_threshold.png", dpi=110)
    plt.close(fig)


def plot_histograms(groups, out):
    """Relabel offsets (all epochs) and successful test-episode lengths (last epoch), per script."""
    notes = []
    for tag, name, last_only, xlabel in [("relabel/offset", "relabel_offsets.png", False, "relabel offset (steps)"),
                                         ("eval/successful_episode_length", "successful_lengths.png", True,
                                          "steps to first success, successful test episodes")]:
        protocols = sorted({p for p, _ in groups})
        fig, axes = plt.subplots(1, len(protocols), figsize=(5.5 * len(protocols), 3.8), squeeze=False)
        for col, protocol in enumerate(protocols):
            ax = axes[0, col]
            for (p, script), group in sorted(groups.items()):
                if p != protocol:
                    continue
                paths = [f for run in group for f in sorted(glob.glob(str(run["dir"] / "events*")))]
                counts = histogram_counts(paths, tag, last_only)
                if counts is None:
                    notes.append(f"no `{tag}` histograms in {protocol}/{script}")
                    continue
                x = np.arange(1, T + 1)
                mean = (x * counts).sum() / counts.sum()
                ax.step(x, counts / counts.sum(), where="mid", color=COLORS.get(script),
                        label=f"{script} (mean {mean:.1f}, n={counts.sum():.0f})")
            ax.set(title=f"{tag}, {protocol}", xlabel=xlabel, ylabel="fraction")
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
    return notes


ABLATION_PANELS = [("success_rate", "test success"), ("train_success_rate", "train success"),
                   ("log_std", "policy log-std at g (mean)"), ("abs_action", "|tanh(mu)| at g (mean)"),
                   ("kl", "KL estimate, Eq. (15) (mean)"), ("mean_q", "mean Q on buffer actions")]


def plot_ablations(runs, ablations, out):
    """ablations.png: per seed, every ablation run against gcqs and ddpg_her of its protocol.
    Returns the lines drawn as (label, run) and notes on what was missing."""
    lines, notes = [], []
    for (protocol, name, seed), run in sorted(ablations.items()):
        if not name.startswith("gcqs-"):
            notes.append(f"ablations: {protocol}/{name}_seed{seed} is not a gcqs-{{tag}} run, skipped")
            continue
        lines.append((f"{protocol} {name} seed {seed}", run))
    bases = sorted({(protocol, seed) for (protocol, _, seed) in ablations})
    for protocol, seed in bases:
        for script in ("gcqs", "ddpg_her"):
            run = runs.get((protocol, script, seed))
            if run is None:
                notes.append(f"ablations: no {protocol}/{script}_seed{seed} to compare with")
            else:
                lines.insert(0, (f"{protocol} {script} seed {seed}", run))
    if not lines:
        return lines, notes
    palette = iter(["tab:orange", "tab:purple", "tab:brown", "tab:olive", "tab:cyan", "tab:pink", "tab:grey"] * 10)
    colors = {label: COLORS.get(label.split()[1]) or next(palette) for label, _ in lines}  # same in every panel
    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5))
    for ax, (key, title) in zip(axes.flat, ABLATION_PANELS):
        for label, run in lines:
            epochs = [row["epoch"] for row in run["rows"] if key in row]
            values = [row[key] for row in run["rows"] if key in row]
            if values:
                ax.plot(epochs, values, marker="o", ms=3, label=label, color=colors[label],
                        ls="-" if label.split()[1] in COLORS else "--")
        ax.set(title=title, xlabel="epoch (1000 episodes)")
        ax.grid(alpha=0.3)
        if key == "kl":
            ax.set_yscale("symlog", linthresh=1.0)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "ablations.png", dpi=110)
    plt.close(fig)
    thresholds = (0.3, 0.45, 0.6)
    table = ["| run | epochs | " + " | ".join(f"episodes to {t}" for t in thresholds)
             + " | last success | last log-std at g |", "|---|---|" + "---|" * (len(thresholds) + 2)]
    for label, run in lines:
        success, episodes = success_matrix([run])
        cells = [str(e) if (e := episodes_to(success, episodes, t)) is not None else "not reached" for t in thresholds]
        log_std = run["rows"][-1].get("log_std")
        table.append(f"| {label} | {len(run['rows'])} | " + " | ".join(cells) + f" | {success[0, -1]:.2f} | "
                     + ("-" if log_std is None else f"{log_std:.2f}") + " |")
    (out / "ablations.md").write_text("\n".join(table) + "\n")
    return lines, notes


# GCQS readings on the one-block protocol: name -> (folder: results or ablations, run names, what it is)
F2_FLAGS, F0_FLAGS = "--prior-eps 1e-16 --prior-min-log-std -0.5", "--prior-eps 1e-16 --prior-min-log-std 0"
READINGS = {
    "all": ("results", ("gcqs",), "subgoals ag[0..T], no KL floors (the default before them)"),
    "future": ("ablations", ("gcqs-sgfuture",), "--subgoals future"),
    "ahead": ("ablations", ("gcqs-sgahead",), "--subgoals ahead"),
    "F2": ("ablations", ("gcqs-F2",), f"{F2_FLAGS} (the default)"),
    "F0": ("ablations", ("gcqs-F0",), F0_FLAGS),
    "F2-future": ("ablations", ("gcqs-F2-future",), f"{F2_FLAGS} --subgoals future"),
    "beta0": ("ablations", ("gcqs-beta0", "gcqs-beta0-bcmean"), "--beta 0 (KL off), BC on the mean action"),
    "rawstep2": ("ablations", ("gcqs-rawstep2",), "--step2-raw-goals"),
    "ddpg_her": ("results", ("ddpg_her",), "baseline"),
}
# what each reading's manifests' extra_args must contain (compared option by option; a reading without
# `--subgoals` here must have none or `--subgoals all`)
READING_FLAGS = {"future": "--subgoals future", "ahead": "--subgoals ahead", "beta0": "--beta 0",
                 "rawstep2": "--step2-raw-goals", "F2": F2_FLAGS, "F0": F0_FLAGS,
                 "F2-future": f"{F2_FLAGS} --subgoals future"}
READING_COLORS = {"all": "tab:red", "future": "tab:orange", "ahead": "tab:purple", "F2": "darkgreen",
                  "F0": "teal", "F2-future": "goldenrod", "beta0": "tab:brown", "rawstep2": "tab:olive",
                  "ddpg_her": "tab:blue"}
KL_ON = ("all", "future", "ahead", "F2", "F0", "F2-future")
BASELINES = ("ddpg_her",)  # no prior: dtype "-"
# `--prior-dtype auto` on the CPUs of the committed runs (docs/speed.md: this Xeon has AVX512-BF16 + AMX,
# the EPYC AVX2 only): the dtype of a run whose manifest says "not recorded (auto; ...)"
AUTO_PRIOR_DTYPE = {"Intel(R) Xeon(R) Processor": "bfloat16", "AMD EPYC": "float32"}
RATIO_THRESHOLDS = (0.45, 0.6)  # ddpg_her's episodes over the default reading's (the paper, D.5: 1.5x fewer)
MECHANISM_SEEDS = (2, 4)
MECHANISM_COLUMNS = ("success_rate", "abs_action", "log_std", "kl", "prior_log_std")
SUBGOAL_PROTOCOL, SUBGOAL_EPOCHS, SCORE_EPOCHS = "blocks1", 20, (16, 20)
SUBGOAL_THRESHOLDS = (0.3, 0.45, 0.6, 0.9)
DECISION_SEEDS, TARGET_SEEDS = (1, 2, 3), (1, 2, 3, 4, 5)
BC_MEAN_SINCE = "6326d9b"  # gcqs.py's BC term is on the mean action by default from this commit on
SEED_STYLES = [("o", "-", "tab:cyan"), ("s", "--", "tab:green"), ("^", ":", "tab:pink"),
               ("D", "-.", "tab:grey"), ("v", (0, (5, 1)), "gold")]  # marker, line style, colour per seed


def manifest_of(run):
    path = Path(run["dir"]) / "manifest.json"
    return json.loads(path.read_text()) if path.exists() else {}


def parse_flags(text):
    """{option: value} of a command line's `--options` (`--a b`, `--a=b`; None: a switch without a value),
    options with `_` spelt `-`. A value may start with a single `-` (`--prior-min-log-std -0.5`)."""
    try:
        tokens = shlex.split(text or "")
    except ValueError:
        tokens = (text or "").split()
    opts, i = {}, 0
    while i < len(tokens):
        if tokens[i].startswith("--"):
            key, eq, value = tokens[i].partition("=")
            key = "--" + key[2:].replace("_", "-")
            if eq:
                opts[key] = value
            elif i + 1 < len(tokens) and not tokens[i + 1].startswith("--"):
                opts[key], i = tokens[i + 1], i + 1
            else:
                opts[key] = None
        i += 1
    return opts


def same_value(a, b):
    """Two option values alike: as numbers where both are (1e-16 == 1.0e-16, 0 != -0.5), else as text."""
    if a is None or b is None:
        return a is None and b is None
    try:
        return float(a) == float(b)
    except (TypeError, ValueError):
        return str(a) == str(b)


def flag_mismatches(name, manifest):
    """How a run's manifest disagrees with READING_FLAGS[name]: each option missing from or different in
    its extra_args (option by option), a manifest field named like the option (`prior_min_log_std`) with
    another value, and, where the reading names no `--subgoals`, any but `all`. [] where it agrees or
    the manifest has no extra_args."""
    extra = manifest.get("extra_args")
    if extra is None or name in BASELINES:
        return []
    given, wanted = parse_flags(extra), parse_flags(READING_FLAGS.get(name, ""))
    wanted.setdefault("--subgoals", "all")
    given.setdefault("--subgoals", "all")  # gcqs.py's default
    problems = []
    for key, value in wanted.items():
        if key not in given or not same_value(given[key], value):
            problems.append(f"extra_args `{extra}`, not `{key}{'' if value is None else ' ' + value}`")
        field = key[2:].replace("-", "_")
        if value is not None and field in manifest and not same_value(manifest[field], value):
            problems.append(f"{field} {manifest[field]}, not {value}")
    return problems


def bc_form(run):
    """The action a gcqs run's BC term used ("mean", "sample" or None: unknown): `--bc-action` in its
    manifest's extra_args (or command), else the folder's -bcmean / -bcsample tag, else the default at
    the run's commit (mean from BC_MEAN_SINCE on, the sampled action before; asks git)."""
    manifest = manifest_of(run)
    flags = f"{manifest.get('extra_args') or ''} {manifest.get('command') or ''}"
    match = re.search(r"--bc-action[ =](\w+)", flags)
    if match:
        return match.group(1)
    tag = re.search(r"-bc(mean|sample)(?:-|_seed)", Path(run["dir"]).name)
    if tag:
        return tag.group(1)
    commit = manifest.get("commit")
    if not commit:
        return None
    try:
        rc = subprocess.run(["git", "-C", str(ROOT), "merge-base", "--is-ancestor", BC_MEAN_SINCE, commit],
                            capture_output=True, timeout=30).returncode
    except (OSError, subprocess.TimeoutExpired):
        return None
    return {0: "mean", 1: "sample"}.get(rc)


def reading_runs(name, runs, ablations, seeds):
    """{seed: run} of a reading on SUBGOAL_PROTOCOL, and notes (runs left out, manifests that disagree)."""
    where, names, _ = READINGS[name]
    source = runs if where == "results" else ablations
    chosen, notes = {}, []
    for seed in seeds:
        candidates = []
        for run_name in names:
            run = source.get((SUBGOAL_PROTOCOL, run_name, seed))
            if run is None or not run["rows"]:
                continue
            label = f"{run_name}_seed{seed}"
            if name == "beta0" and (form := bc_form(run)) != "mean":
                commit = (manifest_of(run).get("commit") or "?")[:7]
                notes.append(f"beta0: {label} left out: its BC term is on the "
                             + {"sample": "sampled action", None: "an unknown action (no --bc-action, commit unknown)"}
                             .get(form, f"{form} action")
                             + f" (extra_args `{manifest_of(run).get('extra_args', '')}`, commit {commit}; "
                             f"the default is the mean action since {BC_MEAN_SINCE})")
                continue
            candidates.append((len(run["rows"]) >= SUBGOAL_EPOCHS, len(run["rows"]), label, run))
        if not candidates:
            continue
        candidates.sort(key=lambda c: c[:2], reverse=True)
        chosen[seed] = {**candidates[0][3], "label": candidates[0][2]}
        for _, _, label, _ in candidates[1:]:
            notes.append(f"{name}: {label} left out: seed {seed} is already {candidates[0][2]}")
        for problem in flag_mismatches(name, manifest_of(chosen[seed])):
            notes.append(f"{name}: {candidates[0][2]}'s manifest has {problem}")
    return chosen, notes


def reading_summary(name, seed_runs, seeds):
    """Episodes to SUBGOAL_THRESHOLDS, final success and decision score of one reading's seeds.
    The seed-mean curve is over its complete seeds (SUBGOAL_EPOCHS epochs; later epochs are cut), or,
    where it has none, over its partial ones up to their common length; the score over complete ones."""
    rows = {seed: run["rows"][:SUBGOAL_EPOCHS] for seed, run in sorted(seed_runs.items())}
    complete = [s for s, r in rows.items() if len(r) >= SUBGOAL_EPOCHS]
    partial = {s: len(r) for s, r in rows.items() if len(r) < SUBGOAL_EPOCHS}
    summary = {"name": name, "seeds": list(rows), "complete": complete, "partial": partial,
               "missing": [s for s in seeds if s not in rows], "labels": {s: seed_runs[s].get("label") for s in rows},
               "dirs": {s: seed_runs[s]["dir"] for s in rows},
               "setups": {s: run_setup(name, manifest_of(seed_runs[s])) for s in rows},
               "rows": rows, "mean_seeds": complete or list(rows), "reached": {}, "per_seed": {},
               "final": None, "per_seed_final": {}, "score": None, "per_seed_score": {}, "curve": None}
    if not rows:
        return summary
    own = {s: (np.array([[row["success_rate"] for row in r]]), np.array([row["episodes"] for row in r]))
           for s, r in rows.items()}
    success, episodes = success_matrix([{"rows": rows[s]} for s in summary["mean_seeds"]])
    summary["curve"] = (episodes, success)
    for thr in SUBGOAL_THRESHOLDS:
        summary["reached"][thr] = episodes_to(success, episodes, thr)
        summary["per_seed"][thr] = {s: episodes_to(sc, ep, thr) for s, (sc, ep) in own.items()}
    summary["final"] = float(success[:, -1].mean())
    summary["per_seed_final"] = {s: (float(sc[0, -1]), sc.shape[1]) for s, (sc, _) in own.items()}
    lo, hi = SCORE_EPOCHS
    summary["per_seed_score"] = {s: float(own[s][0][0, lo - 1:hi].mean()) for s in complete}
    if complete:
        summary["score"] = float(np.mean(list(summary["per_seed_score"].values())))
    return summary


def run_setup(name, manifest):
    """(prior dtype, CPU) of a run from its manifest ("prior_dtype", "machine"."cpu"): "not recorded"
    where absent, dtype "-" for a baseline; "not recorded (auto; ...)" on a CPU of AUTO_PRIOR_DTYPE
    gives what auto resolves to there, marked "(inferred)"."""
    machine = manifest.get("machine")
    cpu = (machine.get("cpu") if isinstance(machine, dict) else machine) or "not recorded"
    if name in BASELINES:
        return "-", cpu
    dtype = manifest.get("prior_dtype") or "not recorded"
    if dtype.startswith("not recorded"):
        dtype = f"{AUTO_PRIOR_DTYPE[cpu]} (inferred)" if "auto" in dtype and cpu in AUTO_PRIOR_DTYPE \
            else "not recorded"
    return dtype, cpu


def short_cpu(cpu):
    """"Intel(R) Xeon(R) Processor" -> "Intel Xeon": no (R) / (TM), no trailing "Processor" / "CPU" or clock."""
    short = re.sub(r"\((?:R|TM)\)", "", cpu, flags=re.I)
    short = re.sub(r"\s*@.*$", "", short)
    short = re.sub(r"\s+(?:Processor|CPU)\s*$", "", short.strip(), flags=re.I)
    return re.sub(r"\s+", " ", short).strip() or cpu


def cpu_names(cpus):
    """{CPU string: name in the table}: short_cpu where no two of `cpus` shorten alike, else the string."""
    short = {cpu: short_cpu(cpu) for cpu in cpus}
    return {cpu: s if sum(v == s for v in short.values()) == 1 else cpu for cpu, s in short.items()}


def seed_span(seeds):
    """[1, 2, 3, 5] -> "s1-s3, s5" (three or more in a row as a range)."""
    parts, run = [], []
    for seed in sorted(seeds) + [None]:
        if run and (seed is None or seed != run[-1] + 1):
            parts += [f"s{run[0]}-s{run[-1]}"] if len(run) >= 3 else [f"s{s}" for s in run]
            run = []
        if seed is not None:
            run.append(seed)
    return ", ".join(parts)


def setup_cell(summary, names):
    """The "prior dtype / CPU" cell: one entry where every seed agrees, else one per group of seeds."""
    groups = {}
    for seed in summary["seeds"]:
        dtype, cpu = summary["setups"][seed]
        groups.setdefault(f"{dtype} / {names.get(cpu, cpu)}", []).append(seed)
    if not groups:
        return "-"
    if len(groups) == 1:
        return next(iter(groups))
    return "; ".join(f"{setup} ({seed_span(seeds)})" for setup, seeds in groups.items())


def _seed_mark(summary, seed):
    return f"s{seed}*" if seed in summary["partial"] else f"s{seed}"


def reading_table_row(summary, names=None):
    name = summary["name"]
    runs = " + ".join(READINGS[name][1]) if name in READINGS else name
    if not summary["seeds"]:
        return f"| {name} | {runs} | none (missing {', '.join(map(str, summary['missing']))}) | - |" \
               + " - |" * (len(SUBGOAL_THRESHOLDS) + 3)
    seeds = ", ".join(map(str, summary["seeds"]))
    extra = [f"{s} partial: {n} of {SUBGOAL_EPOCHS} epochs" for s, n in summary["partial"].items()]
    if summary["missing"]:
        extra.append(f"missing {', '.join(map(str, summary['missing']))}")
    if extra:
        seeds += f" ({'; '.join(extra)})"
    episodes, success = summary["curve"]
    mean_over = f"{', '.join(map(str, summary['mean_seeds']))} ({len(episodes)} ep.)"
    cells = []
    for thr in SUBGOAL_THRESHOLDS:
        reached = summary["reached"][thr]
        per = ", ".join(f"{_seed_mark(summary, s)} {'-' if e is None else e}"
                        for s, e in summary["per_seed"][thr].items())
        cells.append(f"{'-' if reached is None else reached} ({per})")
    per = ", ".join(f"{_seed_mark(summary, s)} {v:.2f}" + (f" @{n}" if s in summary["partial"] else "")
                    for s, (v, n) in summary["per_seed_final"].items())
    cells.append(f"{summary['final']:.2f} ({per})")
    if summary["score"] is None:
        cells.append("- (no complete seed)")
    else:
        per = ", ".join(f"s{s} {v:.3f}" for s, v in summary["per_seed_score"].items())
        cells.append(f"{summary['score']:.3f} ({per})")
    cells.append(setup_cell(summary, names or {}))
    return f"| {name} | {runs} | {seeds} | {mean_over} | " + " | ".join(cells) + " |"


def reading_table(summaries):
    head = ("| reading | runs | seeds | mean over seeds | "
            + " | ".join(f"episodes to {t}" for t in SUBGOAL_THRESHOLDS)
            + f" | final success | decision score (epochs {SCORE_EPOCHS[0]}-{SCORE_EPOCHS[1]}) | prior dtype / CPU |")
    names = cpu_names({cpu for s in summaries for _, cpu in s["setups"].values()})
    return [head, "|" + "---|" * (7 + len(SUBGOAL_THRESHOLDS))] + [reading_table_row(s, names) for s in summaries]


def setup_note(summaries):
    """The line that says what "(inferred)" in a dtype cell means ("" where no cell has one)."""
    inferred = sorted({(cpu, dtype) for s in summaries for dtype, cpu in s["setups"].values() if "(inferred)" in dtype})
    if not inferred:
        return ""
    where = ", ".join(f"{d.split()[0]} on the {short_cpu(c)}" for c, d in inferred)
    return (f"Prior dtype (inferred): the manifest says `not recorded (auto; the run predates the key)`; "
            f"`--prior-dtype auto` gives {where} (docs/speed.md).")


def _gaps(summary, seeds):
    """What a reading lacks of `seeds`: missing and partial seeds, as text ('' when complete)."""
    missing = [s for s in seeds if s not in summary["seeds"]]
    partial = [s for s in seeds if s in summary["partial"]]
    parts = []
    if missing:
        parts.append(f"seed{'s' if len(missing) > 1 else ''} {', '.join(map(str, missing))} missing")
    parts += [f"seed {s} partial ({summary['partial'][s]} of {SUBGOAL_EPOCHS} epochs)" for s in partial]
    return "; ".join(parts)


def decide_default(summaries):
    """(decided reading or None, text): the KL-on reading with the highest decision score on seeds 1-3."""
    gaps = {s["name"]: _gaps(s, DECISION_SEEDS) for s in summaries if s["name"] in KL_ON}
    scores = {s["name"]: s["score"] for s in summaries if s["name"] in KL_ON}
    lines = [f"Decision rule: among the readings with the KL on ({', '.join(KL_ON)}), the one with the highest "
             f"seed-mean test success over epochs {SCORE_EPOCHS[0]}-{SCORE_EPOCHS[1]} on seeds "
             f"{DECISION_SEEDS[0]}-{DECISION_SEEDS[-1]} becomes the default."]
    lacking = [f"{name}: {gap}" for name, gap in gaps.items() if gap]
    scored = sorted(((v, n) for n, v in scores.items() if v is not None), reverse=True)
    so_far = ", ".join(f"{n} {v:.3f}" for v, n in scored)
    if lacking:
        # bounds on each reading's seeds 1-3 mean, a missing or partial seed counted as 0 (low) or 1 (high)
        known = {s["name"]: [s["per_seed_score"].get(seed) for seed in DECISION_SEEDS] for s in summaries
                 if s["name"] in KL_ON}
        low = {n: sum(v or 0.0 for v in k) / len(k) for n, k in known.items()}
        high = {n: sum(1.0 if v is None else v for v in k) / len(k) for n, k in known.items()}
        leader = max(low, key=low.get)
        if all(low[leader] > high[n] for n in known if n != leader):
            bounds = ", ".join(f"{n} at most {high[n]:.3f}" for n in known if n != leader)
            lines.append(f"Decision: **{leader}** becomes the default, whatever the missing seeds give: {leader} "
                         f"{low[leader]:.3f} at least, {bounds} (a missing seed counted as 1.0; {'; '.join(lacking)}).")
            return leader, lines
        lines.append(f"Decision: not decidable yet: {'; '.join(lacking)}.")
        if so_far:
            lines.append(f"(So far, on the complete seeds there are, not a decision: {so_far}.)")
        return None, lines
    best = max(scores.values())
    winners = [n for n, v in scores.items() if v == best]
    if len(winners) > 1:
        lines.append(f"Decision: a tie between {' and '.join(winners)} at {best:.3f} ({so_far}); "
                     f"the rule does not pick one.")
        return None, lines
    lines.append(f"Decision: **{winners[0]}** becomes the default ({so_far}).")
    return winners[0], lines


def target_check(default, ddpg):
    """Lines of the 5-seed target: `default` reaches 0.9 on >= 4 of 5 seeds within SUBGOAL_EPOCHS
    epochs, and its seed-mean curve reaches 0.6 in no more episodes than ddpg_her's."""
    name = default["name"]
    per = default["per_seed"].get(0.9, {})
    reached = [s for s in TARGET_SEEDS if per.get(s) is not None]
    failed = [s for s in TARGET_SEEDS if s in default["complete"] and per.get(s) is None]
    a, b = default["reached"].get(0.6), ddpg["reached"].get(0.6)
    lines = [f"Target: {name} reaches 0.9 on at least 4 of 5 seeds within {SUBGOAL_EPOCHS} epochs, and its "
             f"seed-mean curve reaches 0.6 in no more episodes than DDPG+HER's."]
    fmt = lambda e: "not reached" if e is None else f"{e} episodes"  # noqa: E731
    plural = lambda seeds: f"seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))}"  # noqa: E731
    facts = (f"0.9 within {SUBGOAL_EPOCHS} epochs: reached on {len(reached)} of the {len(default['seeds'])} "
             f"{name} seeds present" + (f" ({plural(reached)})" if reached else "")
             + (f", not reached on complete {plural(failed)}" if failed else "")
             + f"; seed-mean 0.6: {name} {fmt(a)}, ddpg_her {fmt(b)}")
    needs = sorted({s for summary in (default, ddpg) for s in TARGET_SEEDS if s not in summary["complete"]})
    who = "; ".join(f"{s['name']}: {g}" for s in (default, ddpg) if (g := _gaps(s, TARGET_SEEDS)))
    if needs and len(failed) > len(TARGET_SEEDS) - 4:
        lines.append(f"Status: **not met**, whatever the seeds still to come give ({facts})."
                     f" The table still needs seeds {', '.join(map(str, needs))} ({who}).")
    elif needs:
        lines.append(f"Status: needs seeds {', '.join(map(str, needs))} ({who}). So far: {facts}.")
    else:
        ok90 = len(reached) >= 4
        ok60 = a is not None and (b is None or a <= b)
        verdict = "met" if ok90 and ok60 else "not met"
        lines.append(f"Status: **{verdict}** ({facts}; 0.9 part {'met' if ok90 else 'not met'}, 0.6 part "
                     f"{'met' if ok60 else 'not met'}).")
    return lines


def episode_ratios(default, ddpg):
    """Lines of ddpg_her's seed-mean episodes to RATIO_THRESHOLDS over `default`'s ("-" where either
    curve never reaches it), and how many times fewer or more episodes GCQS needs."""
    name = default["name"]
    over = lambda s: ", ".join(map(str, s["mean_seeds"])) or "none"  # noqa: E731
    gaps = "; ".join(f"{s['name']}: {g}" for s in (default, ddpg) if (g := _gaps(s, TARGET_SEEDS)))
    lines = [f"Episodes to {' and '.join(map(str, RATIO_THRESHOLDS))}, DDPG+HER / {name} (seed-mean curves: "
             f"{name} over seeds {over(default)}, ddpg_her over seeds {over(ddpg)}"
             + (f"; so far: {gaps}" if gaps else "") + "; the paper, D.5: GCQS needs 1.5x fewer):", ""]
    for thr in RATIO_THRESHOLDS:
        a, b = default["reached"].get(thr), ddpg["reached"].get(thr)
        if a is None or b is None:
            fmt = lambda s, e: e if e is not None else "no runs" if s["curve"] is None else "not reached"  # noqa: E731
            lines.append(f"- {thr}: - ({name} {fmt(default, a)}, ddpg_her {fmt(ddpg, b)})")
            continue
        ratio = b / a
        need = (f"{ratio:.2f}x fewer" if ratio > 1 else f"{1 / ratio:.2f}x more" if ratio < 1 else "as many")
        lines.append(f"- {thr}: {b} / {a} = {ratio:.2f}: GCQS needs {need} episodes than DDPG+HER")
    return lines


def _cell(value):
    return "-" if value is None else f"{value:.3f}" if abs(value) < 1000 else f"{value:.4g}"


def mechanism_tables(runs, ablations, default_reading):
    """subgoals_mechanism.md's text: per epoch MECHANISM_COLUMNS of reading all (the old default) and of
    `default_reading` (where it is another GCQS reading), one table per reading and seed of MECHANISM_SEEDS."""
    names = ["all"] + ([default_reading] if default_reading in READINGS and default_reading != "all"
                       and default_reading not in BASELINES else [])
    seeds = ", ".join(map(str, MECHANISM_SEEDS))
    lines = [f"# GCQS per epoch: {' and '.join(names)}, FetchPush-v4 {SUBGOAL_PROTOCOL}, seeds {seeds}", "",
             "success_rate: test success. abs_action, log_std: the policy at the desired goal g (mean |tanh(mu)| "
             "and mean log-std, before the step-2 update). kl: the step-2 KL to the subgoal prior, Eq. (15). "
             "prior_log_std: the prior's mean log-std before `--prior-min-log-std` (-: not in the run's "
             "progress.csv). Old default: all; "
             + (f"`--default-reading`: {names[1]}." if len(names) > 1 else
                f"`--default-reading` is {default_reading}: no second reading.")]
    for name in names:
        chosen, _ = reading_runs(name, runs, ablations, MECHANISM_SEEDS)
        for seed in MECHANISM_SEEDS:
            run = chosen.get(seed)
            if run is None:
                where = " / ".join(f"{SUBGOAL_PROTOCOL}/{n}_seed{seed}" for n in READINGS[name][1])
                lines += ["", f"## {name}, seed {seed}: missing ({where})"]
                continue
            dtype, cpu = run_setup(name, manifest_of(run))
            epochs = len(run["rows"])
            lines += ["", f"## {name}, seed {seed} ({run['label']}; {epochs} epoch{'s' if epochs != 1 else ''}"
                      + (f", partial: {epochs} of {SUBGOAL_EPOCHS}" if epochs < SUBGOAL_EPOCHS else "")
                      + f"; prior {dtype} / {short_cpu(cpu)})", "",
                      "| epoch | episodes | " + " | ".join(MECHANISM_COLUMNS) + " |",
                      "|" + "---|" * (2 + len(MECHANISM_COLUMNS))]
            for row in run["rows"]:
                lines.append(f"| {int(row['epoch'])} | {int(row['episodes'])} | "
                             + " | ".join(_cell(row.get(c)) for c in MECHANISM_COLUMNS) + " |")
    return "\n".join(lines) + "\n"


def plot_readings(summaries, zero, out):
    """subgoals.png: one panel per reading (each seed, seed mean, zero action), and a row of bars of
    the episodes to SUBGOAL_THRESHOLDS of each reading's seed-mean curve."""
    n = len(summaries)
    cols = min(n, 5)
    panel_rows = -(-n // cols)
    fig = plt.figure(figsize=(3.8 * cols, 4.3 * panel_rows + 3.9))
    grid = fig.add_gridspec(panel_rows + 1, cols, height_ratios=(1.1,) * panel_rows + (1,))
    first = None
    for i, summary in enumerate(summaries):
        col = i % cols
        ax = fig.add_subplot(grid[i // cols, col], sharey=first)
        first = first or ax
        name = summary["name"]
        for seed, rows in summary["rows"].items():
            marker, ls, color = SEED_STYLES[(seed - 1) % len(SEED_STYLES)]
            x = [row["episodes"] for row in rows]
            y = [row["success_rate"] for row in rows]
            partial = seed in summary["partial"]
            ax.plot(x, y, marker=marker, ls=ls, color=color, ms=3.5, lw=1.1, alpha=0.6 if partial else 0.9, zorder=3,
                    label=f"seed {seed}" + (f" (partial, {len(rows)} ep.)" if partial else ""))
        if summary["curve"] is not None:
            episodes, success = summary["curve"]
            ax.plot(episodes, success.mean(0), color=READING_COLORS.get(name, "black"), lw=3.2, zorder=2,
                    label=f"mean of seeds {', '.join(map(str, summary['mean_seeds']))}")
        else:
            ax.text(0.5, 0.5, "no runs yet", transform=ax.transAxes, ha="center", va="center", fontsize=11)
        if zero is not None and len(zero):
            level = zero[:, :SUBGOAL_EPOCHS].mean(0)
            ax.plot(np.arange(1, len(level) + 1) * 1000, level, color="grey", ls="--", lw=1, label="zero action")
        for thr in SUBGOAL_THRESHOLDS:
            ax.axhline(thr, color="black", lw=0.4, alpha=0.3)
        missing = f", missing {', '.join(map(str, summary['missing']))}" if summary["missing"] else ""
        what = textwrap.fill(f"{name}: {READINGS.get(name, ('', '', ''))[2]}", 46, break_on_hyphens=False)
        ax.set_title(f"{what}\n{len(summary['seeds'])} seed(s){missing}",
                     fontsize=9)
        ax.set(xlabel="episodes", xlim=(0, SUBGOAL_EPOCHS * 1000 + 500), ylim=(-0.02, 1.02))
        if col == 0:
            ax.set_ylabel(f"test success, FetchPush-v4 {SUBGOAL_PROTOCOL}")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="upper left")
    ax = fig.add_subplot(grid[panel_rows, :])
    width = 0.8 / n
    for i, summary in enumerate(summaries):
        x = np.arange(len(SUBGOAL_THRESHOLDS)) + (i - (n - 1) / 2) * width
        values = [summary["reached"].get(t) or 0 for t in SUBGOAL_THRESHOLDS]
        n_ep = 0 if summary["curve"] is None else len(summary["curve"][0])
        ax.bar(x, values, width, color=READING_COLORS.get(summary["name"]),
               label=f"{summary['name']} (" + (f"mean of {len(summary['mean_seeds'])} seed(s), {n_ep} ep.)"
                                               if n_ep else "no runs)"))
        for xi, t in zip(x, SUBGOAL_THRESHOLDS):
            if summary["reached"].get(t) is None:
                ax.plot(xi, 250, marker="x", color=READING_COLORS.get(summary["name"]), ms=7, mew=2)
                ax.text(xi, 600, "no runs" if n_ep == 0 else f"not reached in {n_ep * 1000}", rotation=90,
                        ha="center", va="bottom", fontsize=7)
    ax.set_xticks(np.arange(len(SUBGOAL_THRESHOLDS)), [f"success {t}" for t in SUBGOAL_THRESHOLDS])
    ax.set(ylabel="episodes to reach (seed-mean curve)", ylim=(0, SUBGOAL_EPOCHS * 1000 * 1.3),
           title="episodes until the seed-mean test success first reaches each level (x: not reached / no runs)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8, ncol=min(n, 6), loc="upper left")
    fig.tight_layout()
    fig.savefig(out / "subgoals.png", dpi=100)
    plt.close(fig)


def plot_subgoal_readings(runs, ablations, zero, out, default_reading="all"):
    """subgoals.png, subgoals.md and subgoals_mechanism.md from results (`runs`) and ablation runs
    (`ablations`), as load_results gives them.
    Returns {"summaries", "decision", "target", "ratios", "notes", "text", "mechanism"}."""
    notes, summaries = [], []
    for name in READINGS:
        chosen, reading_notes = reading_runs(name, runs, ablations, DECISION_SEEDS)
        notes += reading_notes
        summaries.append(reading_summary(name, chosen, DECISION_SEEDS))
    for summary in summaries:
        if summary["missing"]:
            notes.append(f"missing: {summary['name']} seed(s) {', '.join(map(str, summary['missing']))} "
                         f"({' / '.join(f'{n}_seed*' for n in READINGS[summary['name']][1])})")
        for seed, n in summary["partial"].items():
            done = manifest_of({"dir": summary["dirs"][seed]}).get("complete")
            notes.append(f"partial: {summary['name']} seed {seed} ({summary['labels'][seed]}) has {n} of "
                         f"{SUBGOAL_EPOCHS} epochs" + (" (manifest: complete false)" if done is False else "")
                         + "; drawn, left out of the decision score")
    decision, decision_lines = decide_default(summaries)
    plot_readings(summaries, zero, out)
    lines = [f"# GCQS readings, FetchPush-v4 {SUBGOAL_PROTOCOL} (seeds {', '.join(map(str, DECISION_SEEDS))})", ""]
    lines += reading_table(summaries)
    lines += ["", "Episodes: at the first epoch whose seed-mean success reaches the threshold (the mean over the "
              "complete seeds, or over the partial ones up to their common length where a reading has no complete "
              "seed); in brackets each seed's own crossing (-: not reached). Final success: at the last epoch of "
              "the mean curve, each seed at its own last epoch (@n: a partial run's epochs). Decision score: mean "
              f"test success over epochs {SCORE_EPOCHS[0]}-{SCORE_EPOCHS[1]}, complete seeds only. "
              "s<n>*: a partial run. Prior dtype / CPU: from each run's manifest (per seed where they differ; "
              "ddpg_her has no prior).", ""]
    if note := setup_note(summaries):
        lines += [note, ""]
    lines += decision_lines
    # default vs DDPG+HER over seeds 1-5
    target = ratios = None
    lines += ["", "## default vs DDPG+HER over 5 seeds", ""]
    if default_reading not in READINGS or default_reading == "ddpg_her":
        lines.append(f"`--default-reading {default_reading}` is not a GCQS reading "
                     f"({', '.join(n for n in READINGS if n != 'ddpg_her')}).")
    else:
        five = []
        for name in (default_reading, "ddpg_her"):
            chosen, five_notes = reading_runs(name, runs, ablations, TARGET_SEEDS)
            notes += [n for n in five_notes if n not in notes]
            five.append(reading_summary(name, chosen, TARGET_SEEDS))
        where = READINGS[default_reading]
        folder = "results" if where[0] == "results" else "ablations"
        lines.append(f"Default reading: {default_reading} (`--default-reading`), seeds 1-5 from the {folder} folder "
                     f"({' / '.join(f'{SUBGOAL_PROTOCOL}/{n}_seed*' for n in where[1])}); "
                     f"ddpg_her from results ({SUBGOAL_PROTOCOL}/ddpg_her_seed*).")
        lines += [""] + reading_table(five) + [""]
        if note := setup_note(five):
            lines += [note, ""]
        target = target_check(*five)
        ratios = episode_ratios(*five)
        lines += target + [""] + ratios
    if decision is not None and decision != default_reading:
        lines += ["", f"(The decision above picks {decision}: run with `--default-reading {decision}`.)"]
    if notes:
        lines += ["", "Notes:"] + [f"- {note}" for note in notes]
    text = "\n".join(lines) + "\n"
    (out / "subgoals.md").write_text(text)
    mechanism = mechanism_tables(runs, ablations, default_reading)
    (out / "subgoals_mechanism.md").write_text(mechanism)
    return {"summaries": summaries, "decision": decision, "target": target, "ratios": ratios, "notes": notes,
            "text": text, "mechanism": mechanism}


# --- The paper's Fig. 5: a panel per task, gcqs against ddpg_her (`--tasks`) ---
TASK_SCRIPTS = ("gcqs", "ddpg_her")
TASK_THRESHOLDS = (0.3, 0.45, 0.6, 0.9)
D5_TASK, D5_THRESHOLD = "HandManipulateBlockRotateZ-v1", 0.5  # the paper's D.5 reading on this task
ZERO_MARGIN = 0.05  # a seed whose best test success is within this of its zero-action level has not left it
STUCK_COLUMNS = ("critic_loss", "mean_q", "abs_action", "log_std", "kl")  # shown for such a seed's last epoch


def task_runs(results_root, env_id, ablations=None, default_reading="all", folder=None):
    """{script: {seed: run}} of one task's one-block runs, `{results_root}/{task}/blocks1/{script}_seed*/`
    (`folder`: another folder under `results_root`, e.g. `{task}_epochs50`, the runs continued past the
    task's epochs). On FetchPush-v4 the gcqs runs are those of `default_reading` (READINGS; an ablation
    tag reads `ablations`), so that the panel shows gcqs at the default the KL-floor runs settled."""
    task = folder or TASK_FOLDER(env_id)
    runs = load_results(Path(results_root) / task)
    found = {script: {seed: run for (protocol, name, seed), run in runs.items()
                      if protocol == SUBGOAL_PROTOCOL and name == script and run["rows"]}
             for script in TASK_SCRIPTS}
    if env_id == "FetchPush-v4" and default_reading != "all" and folder is None:
        where, names, _ = READINGS[default_reading]
        source = runs if where == "results" else (load_results(ablations) if ablations else {})
        found["gcqs"] = {seed: run for (protocol, name, seed), run in source.items()
                         if protocol == SUBGOAL_PROTOCOL and name in names and run["rows"]}
    return found


def run_times(run):
    """(wall seconds, {rollout, update, eval: share of the summed per-epoch times}) of a run. A manifest's
    `paused` ({epoch: seconds}, the SIGSTOP pauses of a run while a test suite had the cores) is taken out:
    its seconds from the wall time, its epochs from the split (the pause sits in one of their parts)."""
    rows = run["rows"]
    manifest = manifest_of(run)
    paused = {int(epoch): seconds for epoch, seconds in (manifest.get("paused") or {}).items()}
    wall = manifest.get("wall_s") or rows[-1].get("wall_s")
    if wall is not None:
        wall -= sum(paused.values())
    rows = [row for i, row in enumerate(rows, 1) if int(row.get("epoch", i)) not in paused] or rows
    parts = {part: sum(row.get(f"{part}_s", 0.0) for row in rows) for part in ("rollout", "update", "eval")}
    total = sum(parts.values())
    return wall, ({part: value / total for part, value in parts.items()} if total else {})


def run_flags(manifest):
    """The flags a run had beyond the protocol's counts: the task's (`task_flags`), then `--extra-args`."""
    return " ".join(f for f in (manifest.get("task_flags"), manifest.get("extra_args")) if f)


def task_summary(env_id, seed_runs, zero):
    """Per seed and seed mean: episodes to TASK_THRESHOLDS (and D5_THRESHOLD), final and best success,
    wall time and its split, the flags it ran with; and the seeds that never left the zero-action level.
    The seed mean is over the seeds with the most epochs (the others are named partial)."""
    n_full = max((len(run["rows"]) for run in seed_runs.values()), default=0)
    thresholds = TASK_THRESHOLDS + ((D5_THRESHOLD,) if env_id == D5_TASK else ())
    seeds = {}
    for seed, run in sorted(seed_runs.items()):
        success = np.array([[row["success_rate"] for row in run["rows"]]])
        episodes = np.array([row["episodes"] for row in run["rows"]])
        wall, split = run_times(run)
        level = zero.get(seed)
        seeds[seed] = {"epochs": len(episodes), "reached": {t: episodes_to(success, episodes, t) for t in thresholds},
                       "final": float(success[0, -1]), "best": float(success.max()), "wall": wall, "split": split,
                       "flags": run_flags(manifest_of(run)), "setup": run_setup("-", manifest_of(run)),
                       "zero": None if level is None else float(max(level)), "last": run["rows"][-1],
                       "stuck": level is not None and success.max() <= max(level) + ZERO_MARGIN}
    mean_seeds = [s for s, v in seeds.items() if v["epochs"] == n_full]
    summary = {"seeds": seeds, "mean_seeds": mean_seeds, "partial": [s for s in seeds if s not in mean_seeds],
               "epochs": n_full, "curve": None, "reached": {}, "final": None, "best": None}
    if mean_seeds:
        success, episodes = success_matrix([seed_runs[s] for s in mean_seeds])
        mean = success.mean(0)
        summary.update(curve=(episodes, mean), final=float(mean[-1]), best=float(mean.max()),
                       reached={t: episodes_to(success, episodes, t) for t in thresholds})
    return summary


def verdict_facts(gcqs, ddpg):
    """(kind, threshold, gcqs's episodes, ddpg_her's episodes) at the highest of TASK_THRESHOLDS that either
    seed mean reaches; kind: "level", "ahead" / "behind" (both reach it), "ahead only" / "behind only" (one
    does), "neither" (neither reaches the lowest), "none" (a script has no runs)."""
    if gcqs["curve"] is None or ddpg["curve"] is None:
        return "none", None, None, None
    for thr in sorted(TASK_THRESHOLDS, reverse=True):
        a, b = gcqs["reached"].get(thr), ddpg["reached"].get(thr)
        if a is None and b is None:
            continue
        if a is not None and b is not None:
            return ("level" if a == b else "ahead" if a < b else "behind"), thr, a, b
        return ("ahead only" if a is not None else "behind only"), thr, a, b
    return "neither", min(TASK_THRESHOLDS), None, None


def seed_episodes(summary, thr):
    """Each seed's episodes to `thr` (None: not reached), over the seeds of the seed mean."""
    seeds = summary.get("seeds", {})
    return [seeds[s]["reached"].get(thr) for s in summary.get("mean_seeds", [])]


def seed_pairs(gcqs, ddpg, thr, kind):
    """(k, n): in k of the n pairs of a gcqs seed and a ddpg_her seed, the script the verdict puts ahead
    reaches `thr` in strictly fewer episodes (a seed that never reaches it counts as past the end; two
    that never do are level). None for a verdict that puts neither ahead, or when either script has no
    seed-mean seeds."""
    a, b = seed_episodes(gcqs, thr), seed_episodes(ddpg, thr)
    if kind not in ("ahead", "behind", "ahead only", "behind only") or not a or not b:
        return None
    a, b = [np.inf if x is None else x for x in a], [np.inf if x is None else x for x in b]
    ahead = kind.startswith("ahead")
    return sum((x < y) if ahead else (y < x) for x in a for y in b), len(a) * len(b)


def stuck_behind(gcqs, ddpg, kind):
    """The name of the script the verdict puts behind when every one of its seed-mean seeds stays at the
    zero-action level (`task_summary`'s `stuck`), else None: then its seeds are not late but not learning,
    and a count of seed pairs would hide it."""
    if kind not in ("ahead", "behind", "ahead only", "behind only"):
        return None
    name, summary = ("DDPG+HER", ddpg) if kind.startswith("ahead") else ("GCQS", gcqs)
    seeds = [summary["seeds"][s] for s in summary.get("mean_seeds", [])]
    return name if seeds and all(seed.get("stuck") for seed in seeds) else None


def task_verdict(gcqs, ddpg):
    """One line: gcqs ahead of, level with or behind ddpg_her, by the seed-mean episodes to the highest of
    TASK_THRESHOLDS that either reaches (a threshold only one reaches puts that one ahead), then each seed's
    episodes to it and in how many seed pairs the one ahead is sooner: two seed means apart can hide seeds
    that are not. A script behind that never leaves the zero-action level is said to, in place of the pairs."""
    kind, thr, a, b = verdict_facts(gcqs, ddpg)
    line = _task_verdict(kind, thr, a, b, gcqs, ddpg)
    pairs = seed_pairs(gcqs, ddpg, thr, kind)
    stuck = stuck_behind(gcqs, ddpg, kind)
    if stuck:
        line += f"; {stuck} stays at the zero-action level on every seed"
    elif pairs:
        per_seed = {name: ", ".join("-" if x is None else str(x) for x in seed_episodes(s, thr))
                    for name, s in (("GCQS", gcqs), ("DDPG+HER", ddpg))}
        leader = "GCQS" if kind.startswith("ahead") else "DDPG+HER"
        line += (f"; per seed, episodes to {thr}: GCQS {per_seed['GCQS']}, DDPG+HER {per_seed['DDPG+HER']} "
                 f"({leader} sooner in {pairs[0]} of {pairs[1]} seed pairs)")
    return line


def _task_verdict(kind, thr, a, b, gcqs, ddpg):
    if kind == "none":
        return "no verdict yet: " + " and ".join(f"{name} has no runs" for name, s in
                                                 (("gcqs", gcqs), ("ddpg_her", ddpg)) if s["curve"] is None)
    if kind == "level":
        return f"level: both seed means reach {thr} at {a} episodes"
    if kind in ("ahead", "behind"):
        word = "ahead of" if kind == "ahead" else "behind"
        return (f"GCQS {word} DDPG+HER by {abs(b - a)} episodes to {thr} ({a} against {b}; "
                f"DDPG+HER/GCQS {b / a:.2f}x)")
    if kind == "ahead only":
        return (f"GCQS ahead: its seed mean reaches {thr} at {a} episodes, DDPG+HER's not in "
                f"{int(ddpg['curve'][0][-1])}")
    if kind == "behind only":
        return (f"GCQS behind: DDPG+HER's seed mean reaches {thr} at {b} episodes, GCQS's not in "
                f"{int(gcqs['curve'][0][-1])}")
    return (f"neither seed mean reaches {thr} (finals GCQS {gcqs['final']:.2f}, "
            f"DDPG+HER {ddpg['final']:.2f})")


def short_verdict(gcqs, ddpg):
    """task_verdict in a table cell: "GCQS ahead, 3k fewer episodes to 0.9 (1.23x), sooner in 24 of 25
    seed pairs", "GCQS behind, DDPG+HER 0.45 at 15k, GCQS not; GCQS at the zero-action level" and the like."""
    kind, thr, a, b = verdict_facts(gcqs, ddpg)
    cell = _short_verdict(kind, thr, a, b)
    pairs = seed_pairs(gcqs, ddpg, thr, kind)
    stuck = stuck_behind(gcqs, ddpg, kind)
    if stuck:
        cell += f"; {stuck} at the zero-action level"
    elif pairs:
        cell += f", sooner in {pairs[0]} of {pairs[1]} seed pairs"
    return cell


def _short_verdict(kind, thr, a, b):
    if kind == "none":
        return "no verdict yet"
    if kind == "level":
        return f"level, both {_episodes(a)} to {thr}"
    if kind == "ahead":
        return f"GCQS ahead, {_episodes(b - a)} fewer episodes to {thr} ({b / a:.2f}x)"
    if kind == "behind":
        return f"GCQS behind, {_episodes(a - b)} more episodes to {thr} ({b / a:.2f}x)"
    if kind == "ahead only":
        return f"GCQS ahead, {thr} at {_episodes(a)}, DDPG+HER not"
    if kind == "behind only":
        return f"GCQS behind, DDPG+HER {thr} at {_episodes(b)}, GCQS not"
    return f"neither reaches {thr}"


GLANCE_THRESHOLDS = (0.45, 0.9)


def glance_row(label, summaries):
    """One row of tasks.md's "At a glance" table (and the README's): the epochs, per script the seeds, the
    seed mean's episodes to GLANCE_THRESHOLDS and its final success; the short verdict."""
    epochs = sorted({summaries[script]["epochs"] for script in TASK_SCRIPTS if summaries[script]["seeds"]})
    cells = [label, ", ".join(map(str, epochs)) or "-"]
    for script in TASK_SCRIPTS:
        summary = summaries[script]
        if summary["curve"] is None:
            cells += ["no runs yet", "-", "-"]
            continue
        cells += [seed_span(summary["mean_seeds"]).replace("s", ""),
                  " / ".join(_episodes(summary["reached"].get(t)) for t in GLANCE_THRESHOLDS),
                  f"{summary['final']:.2f}"]
    return "| " + " | ".join(cells + [short_verdict(summaries["gcqs"], summaries["ddpg_her"])]) + " |"


def glance_table(rows):
    """The "At a glance" table of `glance_row` rows."""
    reach = " / ".join(map(str, GLANCE_THRESHOLDS))
    head = ("| task | epochs | " + " | ".join(f"{s} seeds | {s} to {reach} | {s} final" for s in TASK_SCRIPTS)
            + " | verdict |")
    return [head, "|" + "---|" * (3 + 3 * len(TASK_SCRIPTS))] + rows


def _episodes(value):
    return "-" if value is None else f"{value / 1000:g}k"


def task_table(env_id, summaries, title=None):
    """The markdown of one task (under `title`, by default the env id): a row per script and seed and per
    seed mean, the verdict, the D.5 reading where it applies, and the seeds that never left the
    zero-action level."""
    thresholds = TASK_THRESHOLDS + ((D5_THRESHOLD,) if env_id == D5_TASK else ())
    head = ("| script | seed | epochs | " + " | ".join(f"to {t}" for t in thresholds)
            + " | final | best | wall h | rollout / update / eval | flags | prior dtype / CPU |")
    lines = [f"## {title or env_id}", "", head, "|" + "---|" * (len(thresholds) + 9)]
    for script in TASK_SCRIPTS:
        summary = summaries[script]
        if not summary["seeds"]:
            lines.append(f"| {script} | no runs yet |" + " |" * (len(thresholds) + 7))
            continue
        for seed, v in summary["seeds"].items():
            split = " / ".join(f"{100 * v['split'][p]:.0f}%" for p in ("rollout", "update", "eval")) \
                if v["split"] else "-"
            wall = "-" if v["wall"] is None else f"{v['wall'] / 3600:.2f}"
            dtype, cpu = v["setup"]
            lines.append(f"| {script} | {seed}{' (partial)' if seed in summary['partial'] else ''} | {v['epochs']} | "
                         + " | ".join(_episodes(v["reached"][t]) for t in thresholds)
                         + f" | {v['final']:.2f} | {v['best']:.2f} | {wall} | {split} | {v['flags'] or '-'} | "
                         f"{dtype if script == 'gcqs' else '-'} / {short_cpu(cpu)} |")
        if summary["curve"] is not None:
            walls = [summary["seeds"][s]["wall"] for s in summary["mean_seeds"] if summary["seeds"][s]["wall"]]
            lines.append(f"| {script} | mean of {', '.join(map(str, summary['mean_seeds']))} | {summary['epochs']} | "
                         + " | ".join(_episodes(summary["reached"][t]) for t in thresholds)
                         + f" | {summary['final']:.2f} | {summary['best']:.2f} | "
                         + (f"{np.mean(walls) / 3600:.2f}" if walls else "-") + " | | | |")
    lines += ["", f"Verdict: {task_verdict(summaries['gcqs'], summaries['ddpg_her'])}."]
    if env_id == D5_TASK:
        cells = [f"{script} {_episodes(summaries[script]['reached'].get(D5_THRESHOLD))}"
                 + (" (seeds " + ", ".join(_episodes(v["reached"][D5_THRESHOLD])
                                           for v in summaries[script]["seeds"].values()) + ")"
                    if summaries[script]["seeds"] else "")
                 for script in TASK_SCRIPTS]
        lines.append(f"D.5 (episodes to {D5_THRESHOLD} test success, seed mean; the paper: GCQS the fewest): "
                     + "; ".join(cells) + ".")
    for script in TASK_SCRIPTS:
        for seed, v in summaries[script]["seeds"].items():
            if v["stuck"]:
                logged = ", ".join(f"{key} {v['last'][key]:.3g}" for key in STUCK_COLUMNS if key in v["last"])
                lines.append(f"- {script} seed {seed} never leaves the zero-action level: best {v['best']:.2f} "
                             f"against zero actions' {v['zero']:.2f} (+{ZERO_MARGIN}) in {v['epochs']} epochs"
                             + (f"; epoch {v['epochs']}: {logged}" if logged else "") + ".")
    return "\n".join(lines) + "\n"


def read_zero_action(folder):
    """{seed: [zero-action success per epoch]} of `folder/zero_action.json` ({} if there is none)."""
    path = Path(folder) / "zero_action.json"
    return {int(k): v for k, v in json.loads(path.read_text()).items()} if path.exists() else {}


def continuations(results_root, env_id):
    """[(N, folder)] of `{results_root}/{task}_epochs{N}/`, the task's runs continued to N epochs, by N."""
    task = TASK_FOLDER(env_id)
    found = [(int(m.group(1)), path) for path in Path(results_root).glob(f"{task}_epochs*")
             if path.is_dir() and (m := re.fullmatch(re.escape(task) + r"_epochs(\d+)", path.name))]
    return sorted(found)


def plot_tasks(results_root, out, ablations=None, default_reading="all"):
    """tasks.png (a panel per task of TASK_FOLDER's tasks: success against episodes, each seed and the seed
    mean of both scripts, the zero-action level) and tasks.md (task_table per task). Returns
    {env_id: {script: summary}} and the markdown."""
    summaries, texts = {}, []
    names = list(TASKS)
    cols = 3
    fig, axes = plt.subplots(-(-len(names) // cols), cols, figsize=(5.2 * cols, 4.2 * -(-len(names) // cols)),
                             squeeze=False)
    glance = []
    for ax, env_id in zip(axes.flat, names):
        found = task_runs(results_root, env_id, ablations, default_reading)
        zero = read_zero_action(Path(results_root) / TASK_FOLDER(env_id))
        summaries[env_id] = {script: task_summary(env_id, found[script], zero) for script in TASK_SCRIPTS}
        texts.append(task_table(env_id, summaries[env_id]))
        glance.append(glance_row(env_id, summaries[env_id]))
        drawn = {script: dict(found[script]) for script in TASK_SCRIPTS}
        for n_epochs, folder in continuations(results_root, env_id):  # e.g. handreach_epochs50/
            runs_c = task_runs(results_root, env_id, folder=folder.name)
            if not any(runs_c.values()):
                continue
            zero_c = read_zero_action(folder) or zero
            key = f"{env_id}, {n_epochs} epochs"
            summaries[key] = {script: task_summary(env_id, runs_c[script], zero_c) for script in TASK_SCRIPTS}
            texts.append(task_table(env_id, summaries[key], title=f"{env_id}, continued to {n_epochs} epochs "
                                                                  f"(`{folder.name}/`)"))
            glance.append(glance_row(f"{env_id}, continued", summaries[key]))
            for script in TASK_SCRIPTS:  # the panel draws each seed's longest run
                drawn[script].update({seed: run for seed, run in runs_c[script].items()
                                      if len(run["rows"]) > len(drawn[script].get(seed, {"rows": []})["rows"])})
            zero = max(zero, zero_c, key=lambda z: min(map(len, z.values()), default=0))  # the longer level drawn
        handles, seeds_drawn = [], set()
        for script in TASK_SCRIPTS:
            for seed, run in sorted(drawn[script].items()):
                marker, ls, _ = SEED_STYLES[(seed - 1) % len(SEED_STYLES)]
                ax.plot([r["episodes"] for r in run["rows"]], [r["success_rate"] for r in run["rows"]],
                        color=COLORS[script], marker=marker, ls=ls, ms=3, lw=0.9, alpha=0.55)
                seeds_drawn.add(seed)
            base = summaries[env_id][script]
            longer = task_summary(env_id, drawn[script], zero)  # the mean over the longest runs, where continued
            for summary in [base] + ([longer] if longer["epochs"] > base["epochs"] else []):
                if summary["curve"] is not None:
                    episodes, mean = summary["curve"]
                    ax.plot(episodes, mean, color=COLORS[script], lw=2.8 if summary is base else 1.8)
                    handles.append(Line2D([], [], color=COLORS[script], lw=2.8 if summary is base else 1.8,
                                          label=f"{script}, mean of {seed_span(summary['mean_seeds'])}"
                                                f" ({summary['epochs']} epochs)"))
        if zero:
            n = min(len(v) for v in zero.values())
            level = np.mean([v[:n] for v in zero.values()], axis=0)
            ax.plot(np.arange(1, n + 1) * 1000, level, color="grey", ls="--", lw=1)
            handles.append(Line2D([], [], color="grey", ls="--", lw=1, label="zero action"))
        for seed in sorted(seeds_drawn):
            marker, ls, _ = SEED_STYLES[(seed - 1) % len(SEED_STYLES)]
            handles.append(Line2D([], [], color="black", marker=marker, ls=ls, ms=3, lw=0.9, label=f"seed {seed}"))
        if not seeds_drawn:
            ax.text(0.5, 0.5, "no runs yet", transform=ax.transAxes, ha="center", va="center", fontsize=11)
        flags = {v["flags"] for v in summaries[env_id]["gcqs"]["seeds"].values()}
        ax.set_title(env_id + (f"\ngcqs {flags.pop()}" if len(flags) == 1 and "" not in flags else ""), fontsize=9)
        epochs = max([TASKS[env_id]] + [len(run["rows"]) for runs in drawn.values() for run in runs.values()])
        ax.set(xlabel="episodes", ylabel="test success", ylim=(-0.02, 1.02), xlim=(0, epochs * 1000 + 500))
        ax.grid(alpha=0.3)
        if handles:
            ax.legend(handles=handles, fontsize=6.5, loc="upper left")
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(Path(out) / "tasks.png", dpi=100)
    plt.close(fig)
    text = ("# GCQS against DDPG+HER on the paper's Fetch and Hand tasks (Fig. 5)\n\n"
            "One-block protocol (batch 1024, 1000 episodes and 2000 updates per epoch, one torch thread per run). "
            "Episodes to a level: the first epoch whose success reaches it (-: not reached); the seed mean is "
            "over the seeds with the most epochs. Wall time from the manifest, less the pauses its `paused` "
            "names (a run stopped while a test suite had the cores); its split is of the summed per-epoch "
            "rollout, update and evaluation times, the paused epochs left out. Drawn by "
            "`python benchmarks/plot.py --tasks` from benchmarks/results/{task}/blocks1/ (and "
            "{task}_epochs{N}/, runs continued to N epochs; a panel draws a script's longest runs).\n\n"
            "## At a glance\n\nSeed-mean episodes to " + " and ".join(map(str, GLANCE_THRESHOLDS))
            + " (-: not reached) and final test success; the verdict as in each task's section.\n\n"
            + "\n".join(glance_table(glance)) + "\n\n" + "\n".join(texts))
    (Path(out) / "tasks.md").write_text(text)
    return summaries, text



def main(args):
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.tasks:
        if args.default_reading not in READINGS:
            raise SystemExit(f"--default-reading {args.default_reading!r}: expected one of {', '.join(READINGS)}")
        _, text = plot_tasks(args.tasks_results, out, args.ablations, args.default_reading)
        print(text)
        print(f"figures in {out}: tasks.png, tasks.md")
        return
    runs = load_runs(args.runs) if args.runs else load_results(args.results)
    if not runs:
        raise SystemExit(f"no runs found in {', '.join(args.runs) if args.runs else args.results}: expected "
                         f"progress.csv files (run benchmarks/fetchpush_runs.py first)")
    notes = check_expected(runs, args) if not args.runs else []
    for note in notes:
        print(note)
    groups, wanted = {}, dict(item.split(":")[:2] for item in args.expected)
    for (protocol, script, seed), run in sorted(runs.items()):
        if run["rows"]:
            groups.setdefault((protocol, script), []).append(run)
    for key, group in groups.items():  # complete runs only, where there are any (partial ones are named)
        complete = [run for run in group if len(run["rows"]) >= int(wanted.get(key[0], 0))]
        groups[key] = complete or group
    zero = None
    if args.zero_action:
        seeds = sorted({seed for (_, _, seed) in runs})
        n = max(len(run["rows"]) for run in runs.values())
        zero = zero_action_levels(args.results, seeds, n)
    plot_success(groups, zero, out)
    table = threshold_table(groups, args.thresholds)
    notes += plot_histograms(groups, out)
    text = write_table(table, args.thresholds, notes, out)
    plot_thresholds(table, args.thresholds, out)
    print(text)
    names = "success.png, episodes_to_threshold.png, relabel_offsets.png, successful_lengths.png"
    ablations = load_results(args.ablations) if args.ablations and Path(args.ablations).is_dir() else {}
    if ablations and not args.runs:
        drawn, ablation_notes = plot_ablations(runs, ablations, out)
        for note in ablation_notes:
            print(note)
        if drawn:
            names += ", ablations.png, ablations.md"
    if args.subgoal_readings and not args.runs:
        readings = plot_subgoal_readings(runs, ablations, zero, out, args.default_reading)
        print(readings["text"])
        names += ", subgoals.png, subgoals.md, subgoals_mechanism.md"
    print(f"figures in {out}: {names}")
    return table, notes


if __name__ == "__main__":
    main(tyro.cli(Args))
