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
  KL, Q; the table gives each run's episodes to 0.3 / 0.45 / 0.6 and its last success and log-std.
The histograms come from each run's TensorBoard events. Missing or partial runs are named (on
stdout and in the table) and the rest is still drawn: a script's curves and table row use its
complete runs, or, where it has none, its partial ones up to their common length.

python benchmarks/plot.py --results benchmarks/results/fetchpush --out benchmarks/figures
"""
import csv
import glob
import importlib.util
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import tyro  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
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


def main(args):
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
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
    if args.ablations and not args.runs and Path(args.ablations).is_dir():
        drawn, ablation_notes = plot_ablations(runs, load_results(args.ablations), out)
        for note in ablation_notes:
            print(note)
        if drawn:
            names += ", ablations.png, ablations.md"
    print(f"figures in {out}: {names}")
    return table, notes


if __name__ == "__main__":
    main(tyro.cli(Args))
