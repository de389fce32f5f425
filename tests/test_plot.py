"""benchmarks/plot.py on small synthetic results: the threshold table against hand-computed
values, histogram pooling from TensorBoard events, and missing / partial runs named."""
import csv
import importlib.util
import json
from pathlib import Path

import numpy as np
from torch.utils.tensorboard import SummaryWriter

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("plot", ROOT / "benchmarks" / "plot.py")
plot = importlib.util.module_from_spec(spec)
spec.loader.exec_module(plot)

# success per epoch (1000 episodes each)
CURVES = {
    ("blocks1", "gcqs", 1): [0.1, 0.2, 0.5, 0.7],
    ("blocks1", "gcqs", 2): [0.1, 0.4, 0.3, 0.5],  # mean 0.1, 0.3, 0.4, 0.6
    ("blocks1", "ddpg_her", 1): [0.0, 0.1, 0.2, 0.5],
    ("blocks1", "ddpg_her", 2): [0.1, 0.1, 0.2],  # partial (3 of 4 epochs): named, left out of the mean
    ("blocks13", "gcqs", 1): [0.2, 0.9],
    ("blocks13", "ddpg_her", 1): [0.1],  # partial, but the script's only run: drawn as it is
}


def write_run(folder, success):
    folder.mkdir(parents=True)
    with open(folder / "progress.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["epoch", "episodes", "updates", "success_rate"])
        w.writeheader()
        for i, s in enumerate(success):
            w.writerow({"epoch": i + 1, "episodes": 1000 * (i + 1), "updates": 2000 * (i + 1), "success_rate": s})


def make_results(tmp_path):
    results = tmp_path / "results"
    for (protocol, script, seed), success in CURVES.items():
        write_run(results / protocol / f"{script}_seed{seed}", success)
    (results / "zero_action.json").write_text(json.dumps({"1": [0.1] * 4, "2": [0.05] * 4}))
    # offsets 1, 1, 2, 3 and 2 in two epochs; successful lengths 10, 12 then 20 at the last epoch
    writer = SummaryWriter(results / "blocks1" / "gcqs_seed1")
    bins = np.arange(0.5, 51.5)
    writer.add_histogram("relabel/offset", np.array([1, 1, 2, 3]), 1, bins=bins)
    writer.add_histogram("relabel/offset", np.array([2]), 2, bins=bins)
    writer.add_histogram("eval/successful_episode_length", np.array([10, 12]), 1, bins=bins)
    writer.add_histogram("eval/successful_episode_length", np.array([20]), 2, bins=bins)
    writer.close()
    return results


def test_threshold_table_and_missing_runs(tmp_path, capsys):
    results = make_results(tmp_path)
    args = plot.Args(results=str(results), scripts=("gcqs", "ddpg_her", "wgcsl"), seeds=(1, 2),
                     expected=("blocks1:4", "blocks13:2"), thresholds=(0.3, 0.45, 0.6), out=str(tmp_path / "fig"))
    table, notes = plot.main(args)
    rows = {(p, s): (n, e, reached, per_seed) for p, s, n, e, reached, per_seed in table}
    # gcqs, blocks1: mean 0.1, 0.3, 0.4, 0.6 -> 0.3 at epoch 2, 0.45 and 0.6 at epoch 4
    n, epochs, reached, per_seed = rows["blocks1", "gcqs"]
    assert (n, epochs) == (2, 4)
    assert reached == {0.3: 2000, 0.45: 4000, 0.6: 4000}
    assert per_seed == {0.3: [3000, 2000], 0.45: [3000, 4000], 0.6: [4000, None]}
    # ddpg_her: only the complete seed 1, 0.0, 0.1, 0.2, 0.5: 0.3 and 0.45 at epoch 4, never 0.6
    assert rows["blocks1", "ddpg_her"][:3] == (1, 4, {0.3: 4000, 0.45: 4000, 0.6: None})
    assert rows["blocks13", "gcqs"][2] == {0.3: 2000, 0.45: 2000, 0.6: 2000}
    assert rows["blocks13", "ddpg_her"][:3] == (1, 1, {0.3: None, 0.45: None, 0.6: None})
    out = capsys.readouterr().out
    for line in ["partial: blocks1/ddpg_her_seed2 has 3 of 4 epochs", "missing: blocks1/wgcsl_seed1",
                 "missing: blocks1/wgcsl_seed2", "missing: blocks13/gcqs_seed2", "partial: blocks13/ddpg_her_seed1 has 1 of 2 epochs"]:
        assert line in out and line in notes
    assert "missing: blocks13/wgcsl" not in out  # the 13-block protocol runs gcqs and ddpg_her only
    # an expected entry may name its seeds: blocks13 with seed 1 only has no missing seed 2
    args.expected = ("blocks1:4", "blocks13:2:1")
    _, notes = plot.main(args)
    assert "partial: blocks13/ddpg_her_seed1 has 1 of 2 epochs" in notes
    assert not any(n.startswith(("missing: blocks13", "partial: blocks13/gcqs")) for n in notes)
    assert "missing: blocks1/wgcsl_seed2" in notes
    md = (tmp_path / "fig" / "episodes_to_threshold.md").read_text()
    assert "| blocks1 | gcqs | 2 | 4 | 2000 (3000, 2000) | 4000 (3000, 4000) | 4000 (4000, -) |" in md
    assert "not reached" in md and "missing: blocks1/wgcsl_seed1" in md
    for name in ("success.png", "episodes_to_threshold.png", "relabel_offsets.png", "successful_lengths.png"):
        assert (tmp_path / "fig" / name).stat().st_size > 1000


def test_histogram_counts_from_events(tmp_path):
    results = make_results(tmp_path)
    paths = sorted((results / "blocks1" / "gcqs_seed1").glob("events*"))
    offsets = plot.histogram_counts(paths, "relabel/offset")
    np.testing.assert_allclose(offsets[:4], [2, 2, 1, 0])
    assert offsets.sum() == 5
    lengths = plot.histogram_counts(paths, "eval/successful_episode_length", last_only=True)
    assert lengths.sum() == 1 and lengths[19] == 1  # only the last epoch: length 20
    assert plot.histogram_counts(paths, "no/such/tag") is None


def test_no_runs_is_a_clear_error(tmp_path):
    import pytest

    with pytest.raises(SystemExit, match="no runs found"):
        plot.main(plot.Args(results=str(tmp_path / "empty"), out=str(tmp_path / "fig"), zero_action=False))


def test_ablations_are_drawn_beside_their_base_runs_and_gaps_named(tmp_path):
    results = make_results(tmp_path)
    ablations = tmp_path / "ablations"
    write_run(ablations / "blocks1" / "gcqs-beta0_seed1", [0.1, 0.3])
    write_run(ablations / "blocks13" / "gcqs-bc0_seed2", [0.1])  # no blocks13 runs of seed 2 to compare with
    write_run(ablations / "blocks1" / "wgcsl-x_seed1", [0.1])  # not a gcqs ablation
    out = tmp_path / "figures"
    out.mkdir()
    lines, notes = plot.plot_ablations(plot.load_results(results), plot.load_results(ablations), out)
    labels = [label for label, _ in lines]
    assert set(labels) == {"blocks1 ddpg_her seed 1", "blocks1 gcqs seed 1", "blocks1 gcqs-beta0 seed 1",
                           "blocks13 gcqs-bc0 seed 2"}
    assert sorted(notes) == ["ablations: blocks1/wgcsl-x_seed1 is not a gcqs-{tag} run, skipped",
                             "ablations: no blocks13/ddpg_her_seed2 to compare with",
                             "ablations: no blocks13/gcqs_seed2 to compare with"]
    assert (out / "ablations.png").stat().st_size > 10_000
    rows = {line.split(" | ")[0].lstrip("| "): line for line in (out / "ablations.md").read_text().splitlines()[2:]}
    # gcqs-beta0 seed 1: 0.1, 0.3 -> 0.3 at 2000 episodes, 0.45 and 0.6 not reached, last 0.30
    assert rows["blocks1 gcqs-beta0 seed 1"] == \
        "| blocks1 gcqs-beta0 seed 1 | 2 | 2000 | not reached | not reached | 0.30 | - |"
    # gcqs seed 1: 0.1, 0.2, 0.5, 0.7 -> 0.3 and 0.45 at 3000, 0.6 at 4000
    assert rows["blocks1 gcqs seed 1"] == "| blocks1 gcqs seed 1 | 4 | 3000 | 3000 | 4000 | 0.70 | - |"
