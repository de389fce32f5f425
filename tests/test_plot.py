"""benchmarks/plot.py on small synthetic results: the threshold table against hand-computed
values, histogram pooling from TensorBoard events, and missing / partial runs named."""
import csv
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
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


def write_progress(folder, rows):
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "progress.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def write_run(folder, success, **per_epoch):
    """progress.csv of a run with this success per epoch (1000 episodes, 2000 updates each) and further
    columns of one value in every epoch."""
    write_progress(folder, [{"epoch": i + 1, "episodes": 1000 * (i + 1), "updates": 2000 * (i + 1),
                             "success_rate": s, **per_epoch} for i, s in enumerate(success)])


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
                     expected=("blocks1:4", "blocks13:2"), thresholds=(0.3, 0.45, 0.6), out=str(tmp_path / "fig"),
                     ablations=None, subgoal_readings=False)  # not the repository's own ablation runs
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


# GCQS readings on blocks1 (subgoals.png / subgoals.md): 20 epochs each, success per epoch
READING_RUNS = {
    ("results", "gcqs", 1): [0.1] * 10 + [0.5] * 10,
    ("results", "gcqs", 2): [0.1] * 10 + [0.4] * 10,
    ("results", "gcqs", 3): [0.1] * 12 + [0.7] * 8,
    ("results", "ddpg_her", 1): [0.1] * 9 + [0.95] * 11,
    ("results", "ddpg_her", 2): [0.1] * 9 + [0.95] * 11,
    ("results", "ddpg_her", 3): [0.1] * 9 + [0.95] * 11,
    ("ablations", "gcqs-sgfuture", 1): [0.1] * 8 + [0.95] * 12,
    ("ablations", "gcqs-sgfuture", 2): [0.1] * 8 + [0.95] * 12,
    ("ablations", "gcqs-sgfuture", 3): [0.1] * 8 + [0.85] * 12,
    ("ablations", "gcqs-sgahead", 1): [0.1] * 3 + [0.95] * 7 + [0.8] * 10,  # fastest, but lower at the end
    ("ablations", "gcqs-sgahead", 2): [0.1] * 3 + [0.95] * 7 + [0.8] * 10,
    ("ablations", "gcqs-sgahead", 3): [0.1] * 3 + [0.95] * 7 + [0.8] * 10,
    ("ablations", "gcqs-beta0-bcmean", 1): [0.2] * 20,
    ("ablations", "gcqs-beta0", 1): [0.99] * 20,  # BC on the sampled action: not the beta0 reading
    ("ablations", "gcqs-beta0", 2): [0.6] * 20,
    ("ablations", "gcqs-rawstep2", 1): [0.5] * 20,
    ("ablations", "gcqs-rawstep2", 2): [0.8] * 20,
    ("ablations", "gcqs-rawstep2", 3): [0.1] * 9 + [0.99],  # in progress: 10 of 20 epochs
    **{("ablations", "gcqs-F2", seed): [0.1] * 10 + [0.6] * 10 for seed in (1, 2, 3)},  # score 0.6
    **{("ablations", "gcqs-F0", seed): [0.3] * 20 for seed in (1, 2, 3)},
    **{("ablations", "gcqs-F2-future", seed): [0.1] * 5 + [0.7] * 15 for seed in (1, 2, 3)},
}
READING_EXTRA = {"gcqs": "", "ddpg_her": "", "gcqs-sgfuture": "--subgoals future",
                 "gcqs-sgahead": "--subgoals ahead", "gcqs-beta0-bcmean": "--beta 0 --bc-action mean",
                 "gcqs-rawstep2": "--step2-raw-goals", "gcqs-F2": "--prior-eps 1e-16 --prior-min-log-std -0.5",
                 "gcqs-F0": "--prior-eps 1e-16 --prior-min-log-std 0",
                 "gcqs-F2-future": "--prior-eps 1e-16 --prior-min-log-std -0.5 --subgoals future"}
NO_SETUP = " not recorded / not recorded |"  # the prior dtype / CPU cell of a run whose manifest names neither


def make_reading_tree(tmp_path, runs=READING_RUNS):
    folders = {"results": tmp_path / "results", "ablations": tmp_path / "ablations"}
    for (where, name, seed), success in runs.items():
        folder = folders[where] / "blocks1" / f"{name}_seed{seed}"
        write_run(folder, success)
        extra = READING_EXTRA.get(name, "--beta 0 --bc-action " + ("sample" if seed == 1 else "mean"))
        (folder / "manifest.json").write_text(json.dumps({"extra_args": extra, "complete": len(success) >= 20}))
    folders["results"].mkdir(parents=True, exist_ok=True)
    (folders["results"] / "zero_action.json").write_text(json.dumps({str(s): [0.05] * 20 for s in range(1, 6)}))
    return folders["results"], folders["ablations"]


def md_rows(text):
    """{first cell: line} of a markdown table's rows, the first table where a name repeats."""
    rows = {}
    for line in text.splitlines():
        if line.startswith("| "):
            rows.setdefault(line.split(" | ")[0].lstrip("| "), line)
    return rows


def test_subgoal_readings_table_and_decision(tmp_path, capsys):
    results, ablations = make_reading_tree(tmp_path)
    out = tmp_path / "fig"
    plot.main(plot.Args(results=str(results), ablations=str(ablations), out=str(out), expected=("blocks1:20",),
                        default_reading="all"))  # the five-seed table of the reading before the floors
    assert (out / "subgoals.png").stat().st_size > 20_000
    text = (out / "subgoals.md").read_text()
    assert text in capsys.readouterr().out
    table, five = text.split("## default vs DDPG+HER over 5 seeds")
    rows = md_rows(table)
    # all: mean 0.1 (epochs 1-10), (0.5 + 0.4 + 0.1) / 3 = 0.33 (11-12), (0.5 + 0.4 + 0.7) / 3 = 0.53 (13-20)
    assert rows["all"] == ("| all | gcqs | 1, 2, 3 | 1, 2, 3 (20 ep.) | 11000 (s1 11000, s2 11000, s3 13000) | "
                           "13000 (s1 11000, s2 -, s3 13000) | - (s1 -, s2 -, s3 13000) | - (s1 -, s2 -, s3 -) | "
                           "0.53 (s1 0.50, s2 0.40, s3 0.70) | 0.533 (s1 0.500, s2 0.400, s3 0.700) |" + NO_SETUP)
    # future: mean (0.95 + 0.95 + 0.85) / 3 = 0.917 from epoch 9; ahead: 0.95 from epoch 4, 0.8 over epochs 11-20
    assert rows["future"] == ("| future | gcqs-sgfuture | 1, 2, 3 | 1, 2, 3 (20 ep.) | "
                              "9000 (s1 9000, s2 9000, s3 9000) | 9000 (s1 9000, s2 9000, s3 9000) | "
                              "9000 (s1 9000, s2 9000, s3 9000) | "
                              "9000 (s1 9000, s2 9000, s3 -) | 0.92 (s1 0.95, s2 0.95, s3 0.85) | "
                              "0.917 (s1 0.950, s2 0.950, s3 0.850) |" + NO_SETUP)
    assert " | 4000 (s1 4000, s2 4000, s3 4000) | " in rows["ahead"] and rows["ahead"].endswith(
        " | 0.800 (s1 0.800, s2 0.800, s3 0.800) |" + NO_SETUP)
    # beta0: seed 1 from gcqs-beta0-bcmean (0.2), seed 2 from gcqs-beta0 (0.6, BC mean); gcqs-beta0_seed1 is left out
    assert rows["beta0"] == ("| beta0 | gcqs-beta0 + gcqs-beta0-bcmean | 1, 2 (missing 3) | 1, 2 (20 ep.) | "
                             "1000 (s1 -, s2 1000) | - (s1 -, s2 1000) | - (s1 -, s2 1000) | - (s1 -, s2 -) | "
                             "0.40 (s1 0.20, s2 0.60) | 0.400 (s1 0.200, s2 0.600) |" + NO_SETUP)
    assert "beta0: gcqs-beta0_seed1 left out: its BC term is on the sampled action" in text
    # rawstep2: seed 3 is partial: drawn and named, out of the mean curve and of the score (0.5 + 0.8) / 2
    assert rows["rawstep2"] == ("| rawstep2 | gcqs-rawstep2 | 1, 2, 3 (3 partial: 10 of 20 epochs) | "
                                "1, 2 (20 ep.) | 1000 (s1 1000, s2 1000, s3* 10000) | "
                                "1000 (s1 1000, s2 1000, s3* 10000) | "
                                "1000 (s1 -, s2 1000, s3* 10000) | - (s1 -, s2 -, s3* 10000) | "
                                "0.65 (s1 0.50, s2 0.80, s3* 0.99 @10) | 0.650 (s1 0.500, s2 0.800) |" + NO_SETUP)
    assert ("partial: rawstep2 seed 3 (gcqs-rawstep2_seed3) has 10 of 20 epochs (manifest: complete false); "
            "drawn, left out of the decision score") in text
    assert "missing: beta0 seed(s) 3" in text
    # the decision: the highest score among all (0.533), future (0.917), ahead (0.800), F2 (0.600), F0 (0.300),
    # F2-future (0.700), not the fastest (ahead)
    assert ("among the readings with the KL on (all, future, ahead, F2, F0, F2-future), the one with the highest "
            "seed-mean test success over epochs 16-20 on seeds 1-3 becomes the default") in table
    assert ("Decision: **future** becomes the default (future 0.917, ahead 0.800, F2-future 0.700, F2 0.600, "
            "all 0.533, F0 0.300).") in table
    assert rows["F2"] == ("| F2 | gcqs-F2 | 1, 2, 3 | 1, 2, 3 (20 ep.) | 11000 (s1 11000, s2 11000, s3 11000) | "
                          "11000 (s1 11000, s2 11000, s3 11000) | 11000 (s1 11000, s2 11000, s3 11000) | "
                          "- (s1 -, s2 -, s3 -) | 0.60 (s1 0.60, s2 0.60, s3 0.60) | "
                          "0.600 (s1 0.600, s2 0.600, s3 0.600) |" + NO_SETUP)
    assert "manifest has" not in text  # every run's extra_args as its reading asks
    assert "(The decision above picks future: run with `--default-reading future`.)" in text
    # five seeds, default all: 0.9 on none of its 3 complete seeds, so not met whatever seeds 4, 5 give
    assert "Status: **not met**, whatever the seeds still to come give" in five
    assert "needs seeds 4, 5 (all: seeds 4, 5 missing; ddpg_her: seeds 4, 5 missing)" in five
    assert md_rows(five)["all"] == rows["all"].replace("| 1, 2, 3 |", "| 1, 2, 3 (missing 4, 5) |", 1)
    # the mechanism tables: all, seeds 2 (present) and 4 (missing); no second reading with the default all
    mechanism = (out / "subgoals_mechanism.md").read_text()
    assert "## all, seed 2 (gcqs_seed2; 20 epochs; prior not recorded / not recorded)" in mechanism
    assert "## all, seed 4: missing (blocks1/gcqs_seed4)" in mechanism and "## future" not in mechanism


def test_subgoal_readings_not_decidable_names_what_is_missing(tmp_path):
    runs = {k: v for k, v in READING_RUNS.items() if k[1] != "gcqs-sgahead"}  # no ahead reading at all
    runs["ablations", "gcqs-sgfuture", 3] = [0.1] * 12  # in progress
    results, ablations = make_reading_tree(tmp_path, runs)
    out = tmp_path / "fig"
    out.mkdir()
    got = plot.plot_subgoal_readings(plot.load_results(results), plot.load_results(ablations),
                                     np.full((3, 20), 0.05), out, default_reading="future")
    assert got["decision"] is None
    assert ("Decision: not decidable yet: future: seed 3 partial (12 of 20 epochs); ahead: seeds 1, 2, 3 missing."
            in got["text"])
    assert ("(So far, on the complete seeds there are, not a decision: future 0.950, F2-future 0.700, F2 0.600, "
            "all 0.533, F0 0.300.)") in got["text"]
    assert "missing: ahead seed(s) 1, 2, 3 (gcqs-sgahead_seed*)" in got["notes"]
    rows = md_rows(got["text"])
    assert rows["ahead"] == "| ahead | gcqs-sgahead | none (missing 1, 2, 3) | - | - | - | - | - | - | - | - |"
    # future without seed 3's partial run in its curve: seeds 1, 2 at 0.95 from epoch 9
    assert rows["future"].startswith("| future | gcqs-sgfuture | 1, 2, 3 (3 partial: 12 of 20 epochs) | "
                                     "1, 2 (20 ep.) | 9000 (s1 9000, s2 9000, s3* -) |")
    # five seeds, default future: 0.9 on 2 seeds so far, 3 still open: needs seeds 3, 4, 5
    assert got["target"][-1].startswith("Status: needs seeds 3, 4, 5 (future: seeds 4, 5 missing; seed 3 partial "
                                        "(12 of 20 epochs); ddpg_her: seeds 4, 5 missing). So far: 0.9 within 20 "
                                        "epochs: reached on 2 of the 3 future seeds present (seeds 1, 2)")
    assert (out / "subgoals.png").stat().st_size > 20_000


def test_subgoal_decision_before_every_seed_when_no_missing_seed_can_change_it(tmp_path):
    """all at 0.9 on seeds 1-3; future and ahead low on seeds 2-3 and missing seed 1: even a seed 1 at 1.0
    leaves them below all, so the rule decides now; with all's seeds lower it does not."""
    runs = {("results", "gcqs", seed): [0.1] * 10 + [0.9] * 10 for seed in (1, 2, 3)}
    for seed in (2, 3):
        runs["ablations", "gcqs-sgfuture", seed] = [0.2] * 20
        runs["ablations", "gcqs-sgahead", seed] = [0.1] * 20
    for seed in (1, 2, 3):
        runs["ablations", "gcqs-F2", seed] = [0.2] * 20
        runs["ablations", "gcqs-F0", seed] = [0.3] * 20
        runs["ablations", "gcqs-F2-future", seed] = [0.25] * 20
    results, ablations = make_reading_tree(tmp_path, runs)
    out = tmp_path / "fig"
    out.mkdir()
    got = plot.plot_subgoal_readings(plot.load_results(results), plot.load_results(ablations), None, out)
    assert got["decision"] == "all"
    assert ("Decision: **all** becomes the default, whatever the missing seeds give: all 0.900 at least, "
            "future at most 0.467, ahead at most 0.400, F2 at most 0.200, F0 at most 0.300, F2-future at most 0.250 "
            "(a missing seed counted as 1.0; future: seed 1 missing; ahead: seed 1 missing).") in got["text"]
    runs = {**runs, **{("results", "gcqs", seed): [0.1] * 10 + [0.4] * 10 for seed in (1, 2, 3)}}
    results, ablations = make_reading_tree(tmp_path / "second", runs)
    got = plot.plot_subgoal_readings(plot.load_results(results), plot.load_results(ablations), None, out)
    assert got["decision"] is None  # future could still reach (0.2 + 0.2 + 1.0) / 3 = 0.467 > 0.4
    assert "Decision: not decidable yet: future: seed 1 missing; ahead: seed 1 missing." in got["text"]


def test_subgoal_readings_five_seed_target(tmp_path):
    runs = dict(READING_RUNS)
    for seed in (4, 5):
        runs["ablations", "gcqs-sgfuture", seed] = [0.1] * 8 + [0.95] * 12
        runs["results", "ddpg_her", seed] = [0.1] * 9 + [0.95] * 11
    results, ablations = make_reading_tree(tmp_path, runs)
    out = tmp_path / "fig"
    out.mkdir()
    loaded = plot.load_results(results), plot.load_results(ablations)
    got = plot.plot_subgoal_readings(*loaded, None, out, default_reading="future")
    # future: 0.9 on seeds 1, 2, 4, 5 (4 of 5); seed-mean 0.6 at 9000 episodes, ddpg_her's at 10000
    assert got["target"][-1] == ("Status: **met** (0.9 within 20 epochs: reached on 4 of the 5 future seeds present "
                                 "(seeds 1, 2, 4, 5), not reached on complete seed 3; seed-mean 0.6: future 9000 "
                                 "episodes, ddpg_her 10000 episodes; 0.9 part met, 0.6 part met).")
    five = md_rows(got["text"].split("## default vs DDPG+HER over 5 seeds")[1])
    assert five["future"].startswith("| future | gcqs-sgfuture | 1, 2, 3, 4, 5 | 1, 2, 3, 4, 5 (20 ep.) | 9000 (")
    assert five["ddpg_her"].startswith("| ddpg_her | ddpg_her | 1, 2, 3, 4, 5 | 1, 2, 3, 4, 5 (20 ep.) | 10000 (")
    # the readings table stays on seeds 1-3
    assert md_rows(got["text"])["future"].startswith("| future | gcqs-sgfuture | 1, 2, 3 | 1, 2, 3 (20 ep.) |")
    # ddpg_her one epoch faster to 0.6 than future: the 0.6 part fails
    for seed in range(1, 6):
        write_run(results / "blocks1" / f"ddpg_her_seed{seed}", [0.1] * 7 + [0.95] * 13)
    got = plot.plot_subgoal_readings(plot.load_results(results), loaded[1], None, out, default_reading="future")
    assert got["target"][-1].startswith("Status: **not met** (") and "0.6 part not met" in got["target"][-1]
    # every seed in, 0.9 on 2 of 5 only: not met, with no seed left to wait for
    for seed in (4, 5):
        write_run(ablations / "blocks1" / f"gcqs-sgfuture_seed{seed}", [0.1] * 20)
    got = plot.plot_subgoal_readings(plot.load_results(results), plot.load_results(ablations), None, out,
                                     default_reading="future")
    assert got["target"][-1] == ("Status: **not met** (0.9 within 20 epochs: reached on 2 of the 5 future seeds "
                                 "present (seeds 1, 2), not reached on complete seeds 3, 4, 5; seed-mean 0.6: future "
                                 "not reached, ddpg_her 8000 episodes; 0.9 part not met, 0.6 part not met).")


def write_manifest(folder, **fields):
    (folder / "manifest.json").write_text(json.dumps(fields))


def test_floor_readings_enter_the_decision_and_their_flags_are_checked(tmp_path):
    """F2 above all wins; F2 with a seed missing wins only while the bounds settle it; extra_args are
    compared option by option (-0.5 is not 0, 1e-16 is 1.0e-16)."""
    runs = {("results", "gcqs", seed): [0.5] * 20 for seed in (1, 2, 3)}
    for seed in (1, 2, 3):
        runs["ablations", "gcqs-sgfuture", seed] = [0.2] * 20
        runs["ablations", "gcqs-sgahead", seed] = [0.1] * 20
        runs["ablations", "gcqs-F2", seed] = [0.9] * 20
        runs["ablations", "gcqs-F0", seed] = [0.4] * 20
        runs["ablations", "gcqs-F2-future", seed] = [0.3] * 20
    results, ablations = make_reading_tree(tmp_path, runs)
    out = tmp_path / "fig"
    out.mkdir()
    load = lambda: (plot.load_results(results), plot.load_results(ablations))  # noqa: E731
    got = plot.plot_subgoal_readings(*load(), None, out)
    assert got["decision"] == "F2"
    assert ("Decision: **F2** becomes the default (F2 0.900, all 0.500, F0 0.400, F2-future 0.300, future 0.200, "
            "ahead 0.100).") in got["text"]
    assert "(The decision above picks F2: run with `--default-reading F2`.)" in got["text"]
    assert not any("manifest has" in note for note in got["notes"])
    # F2 seed 3 missing: at least (0.9 + 0.9 + 0) / 3 = 0.6 > all's 0.5: decided whatever seed 3 gives
    (ablations / "blocks1" / "gcqs-F2_seed3" / "progress.csv").unlink()
    got = plot.plot_subgoal_readings(*load(), None, out)
    assert got["decision"] == "F2"
    assert ("Decision: **F2** becomes the default, whatever the missing seeds give: F2 0.600 at least, all at most "
            "0.500, future at most 0.200, ahead at most 0.100, F0 at most 0.400, F2-future at most 0.300 (a missing "
            "seed counted as 1.0; F2: seed 3 missing).") in got["text"]
    assert "missing: F2 seed(s) 3 (gcqs-F2_seed*)" in got["notes"]
    # F2 at 0.6 on seeds 1, 2: between (1.2 + 0) / 3 = 0.4 and (1.2 + 1) / 3 = 0.733 against all's 0.5: open
    for seed in (1, 2):
        write_run(ablations / "blocks1" / f"gcqs-F2_seed{seed}", [0.6] * 20)
    got = plot.plot_subgoal_readings(*load(), None, out)
    assert got["decision"] is None
    assert "Decision: not decidable yet: F2: seed 3 missing." in got["text"]
    assert ("(So far, on the complete seeds there are, not a decision: F2 0.600, all 0.500, F0 0.400, F2-future "
            "0.300, future 0.200, ahead 0.100.)") in got["text"]
    # a run whose manifest is another reading's is named, option by option and by its manifest fields
    write_manifest(ablations / "blocks1" / "gcqs-F0_seed1", extra_args="--prior-eps 1e-16 --prior-min-log-std -0.5")
    write_manifest(ablations / "blocks1" / "gcqs-F2_seed1", extra_args="--prior-min-log-std=-0.5 --prior_eps 1.0e-16",
                   prior_eps=1e-16, prior_min_log_std=0.0, subgoals="all")
    write_manifest(ablations / "blocks1" / "gcqs-F2-future_seed1",
                   extra_args="--prior-eps 1e-16 --prior-min-log-std -0.5")
    got = plot.plot_subgoal_readings(*load(), None, out)
    assert [n for n in got["notes"] if "manifest has" in n] == [
        "F2: gcqs-F2_seed1's manifest has prior_min_log_std 0.0, not -0.5",
        "F0: gcqs-F0_seed1's manifest has extra_args `--prior-eps 1e-16 --prior-min-log-std -0.5`, "
        "not `--prior-min-log-std 0`",
        "F2-future: gcqs-F2-future_seed1's manifest has extra_args `--prior-eps 1e-16 --prior-min-log-std -0.5`, "
        "not `--subgoals future`"]
    assert plot.flag_mismatches("F2", {"extra_args": "--prior-eps 1e-16 --prior-min-log-std -0.5 --subgoals ahead"}) \
        == ["extra_args `--prior-eps 1e-16 --prior-min-log-std -0.5 --subgoals ahead`, not `--subgoals all`"]
    assert plot.flag_mismatches("F0", {"extra_args": "--prior-eps 1e-16 --prior-min-log-std 0.5"}) == [
        "extra_args `--prior-eps 1e-16 --prior-min-log-std 0.5`, not `--prior-min-log-std 0`"]
    assert plot.flag_mismatches("beta0", {"extra_args": "--beta 0.05"}) == ["extra_args `--beta 0.05`, not `--beta 0`"]
    assert plot.flag_mismatches("rawstep2", {"extra_args": "--step2-raw-goals"}) == []


def test_prior_dtype_and_cpu_column_from_manifests(tmp_path):
    runs = dict(READING_RUNS)
    for seed in (4, 5):
        runs["results", "gcqs", seed] = [0.1] * 20
        runs["results", "ddpg_her", seed] = [0.1] * 20
    results, ablations = make_reading_tree(tmp_path, runs)
    xeon, epyc = {"cpu": "Intel(R) Xeon(R) Processor", "cores": 2}, {"cpu": "AMD EPYC", "cores": 2}
    for seed in range(1, 6):
        old = seed <= 3
        write_manifest(results / "blocks1" / f"gcqs_seed{seed}", extra_args="", machine=xeon if old else epyc,
                       prior_dtype="not recorded (auto; the run predates the key)" if old else "float32")
        write_manifest(results / "blocks1" / f"ddpg_her_seed{seed}", extra_args="", machine=xeon if old else epyc)
    for seed in (1, 2, 3):  # F2: float32 on the EPYC, but seed 3 moved machines and names no CPU
        write_manifest(ablations / "blocks1" / f"gcqs-F2_seed{seed}", extra_args=READING_EXTRA["gcqs-F2"],
                       prior_dtype="float32" if seed < 3 else "bfloat16+float32",
                       **({"machine": epyc} if seed < 3 else {}))
    out = tmp_path / "fig"
    out.mkdir()
    got = plot.plot_subgoal_readings(plot.load_results(results), plot.load_results(ablations), None, out)
    table, five = got["text"].split("## default vs DDPG+HER over 5 seeds")
    assert table.splitlines()[2].endswith(" | final success | decision score (epochs 16-20) | prior dtype / CPU |")
    rows = md_rows(table)
    assert rows["all"].endswith(" | bfloat16 (inferred) / Intel Xeon |")
    assert rows["ddpg_her"].endswith(" | - / Intel Xeon |")
    assert rows["F2"].endswith(" | float32 / AMD EPYC (s1, s2); bfloat16+float32 / not recorded (s3) |")
    assert rows["future"].endswith(NO_SETUP)
    assert rows["F0"].endswith(" | 0.300 (s1 0.300, s2 0.300, s3 0.300) |" + NO_SETUP)
    assert ("Prior dtype (inferred): the manifest says `not recorded (auto; the run predates the key)`; "
            "`--prior-dtype auto` gives bfloat16 on the Intel Xeon (docs/speed.md).") in table
    rows = md_rows(five)
    assert rows["all"].endswith(" | bfloat16 (inferred) / Intel Xeon (s1-s3); float32 / AMD EPYC (s4, s5) |")
    assert rows["ddpg_her"].endswith(" | - / Intel Xeon (s1-s3); - / AMD EPYC (s4, s5) |")
    # CPU names: shortened only where no two shorten alike
    assert plot.cpu_names({"Intel(R) Xeon(R) Processor", "AMD EPYC 7B13 64-Core Processor"}) == {
        "Intel(R) Xeon(R) Processor": "Intel Xeon", "AMD EPYC 7B13 64-Core Processor": "AMD EPYC 7B13 64-Core"}
    assert plot.cpu_names({"Intel(R) Xeon(R) Processor", "Intel Xeon CPU"}) == {
        "Intel(R) Xeon(R) Processor": "Intel(R) Xeon(R) Processor", "Intel Xeon CPU": "Intel Xeon CPU"}
    assert plot.seed_span([1, 2, 3, 5]) == "s1-s3, s5" and plot.seed_span([4, 5]) == "s4, s5"


def test_episode_ratios_of_the_default_reading_against_ddpg_her(tmp_path):
    runs = {}
    for seed in range(1, 6):
        runs["ablations", "gcqs-F2", seed] = [0.1] * 7 + [0.5] * 3 + [0.95] * 10  # 0.45 at 8000, 0.6 at 11000
        runs["results", "ddpg_her", seed] = [0.1] * 11 + [0.95] * 9  # both at 12000
    results, ablations = make_reading_tree(tmp_path, runs)
    out = tmp_path / "fig"
    out.mkdir()
    got = plot.plot_subgoal_readings(plot.load_results(results), plot.load_results(ablations), None, out,
                                     default_reading="F2")
    assert got["ratios"][0] == ("Episodes to 0.45 and 0.6, DDPG+HER / F2 (seed-mean curves: F2 over seeds 1, 2, 3, "
                                "4, 5, ddpg_her over seeds 1, 2, 3, 4, 5; the paper, D.5: GCQS needs 1.5x fewer):")
    assert got["ratios"][2:] == ["- 0.45: 12000 / 8000 = 1.50: GCQS needs 1.50x fewer episodes than DDPG+HER",
                                 "- 0.6: 12000 / 11000 = 1.09: GCQS needs 1.09x fewer episodes than DDPG+HER"]
    assert "\n".join(got["ratios"]) in got["text"]
    assert md_rows(got["text"].split("## default vs DDPG+HER over 5 seeds")[1])["F2"].startswith(
        "| F2 | gcqs-F2 | 1, 2, 3, 4, 5 | 1, 2, 3, 4, 5 (20 ep.) | 8000 (")
    # slower than ddpg_her to 0.45 (15000), never at 0.6; seed 5 missing
    for seed in range(1, 5):
        write_run(ablations / "blocks1" / f"gcqs-F2_seed{seed}", [0.1] * 14 + [0.5] * 6)
    (ablations / "blocks1" / "gcqs-F2_seed5" / "progress.csv").unlink()
    got = plot.plot_subgoal_readings(plot.load_results(results), plot.load_results(ablations), None, out,
                                     default_reading="F2")
    assert ("F2 over seeds 1, 2, 3, 4, ddpg_her over seeds 1, 2, 3, 4, 5; so far: F2: seed 5 missing;"
            in got["ratios"][0])
    assert got["ratios"][2:] == ["- 0.45: 12000 / 15000 = 0.80: GCQS needs 1.25x more episodes than DDPG+HER",
                                 "- 0.6: - (F2 not reached, ddpg_her 12000)"]


def test_mechanism_tables_of_the_old_and_new_default(tmp_path):
    runs = {("results", "gcqs", 2): [0.1] * 20, ("ablations", "gcqs-F2", 2): [0.1] * 20}
    results, ablations = make_reading_tree(tmp_path, runs)
    base = lambda i: {"epoch": i + 1, "episodes": 1000 * (i + 1), "updates": 2000 * (i + 1),  # noqa: E731
                      "success_rate": 0.1 * i, "abs_action": 0.2, "log_std": -0.5 * i, "kl": 1500.0 * i}
    # an old run: no prior_log_std column; the new one: the column, empty at epoch 1 (no prior in that epoch)
    write_progress(results / "blocks1" / "gcqs_seed2", [base(i) for i in range(3)])
    write_progress(ablations / "blocks1" / "gcqs-F2_seed2",
                   [{**base(i), "prior_log_std": "" if i == 0 else -1.25 * i} for i in range(20)])
    write_manifest(ablations / "blocks1" / "gcqs-F2_seed2", extra_args=READING_EXTRA["gcqs-F2"],
                   prior_dtype="float32", machine={"cpu": "AMD EPYC"})
    out = tmp_path / "fig"
    out.mkdir()
    got = plot.plot_subgoal_readings(plot.load_results(results), plot.load_results(ablations), None, out,
                                     default_reading="F2")
    text = (out / "subgoals_mechanism.md").read_text()
    assert text == got["mechanism"]
    assert text.startswith("# GCQS per epoch: all and F2, FetchPush-v4 blocks1, seeds 2, 4\n")
    old, new = text.split("## F2, seed 2 ")
    assert "## all, seed 2 (gcqs_seed2; 3 epochs, partial: 3 of 20; prior not recorded / not recorded)" in old
    assert "| epoch | episodes | success_rate | abs_action | log_std | kl | prior_log_std |" in old
    assert "| 3 | 3000 | 0.200 | 0.200 | -1.000 | 3000 | - |" in old
    assert "## all, seed 4: missing (blocks1/gcqs_seed4)" in old
    assert new.startswith("(gcqs-F2_seed2; 20 epochs; prior float32 / AMD EPYC)")
    assert "| 1 | 1000 | 0.000 | 0.200 | -0.000 | 0.000 | - |" in new
    assert "| 3 | 3000 | 0.200 | 0.200 | -1.000 | 3000 | -2.500 |" in new
    assert "## F2, seed 4: missing (blocks1/gcqs-F2_seed4)" in new


def write_task_run(folder, success, wall=None, extra_args=None, split=(1.0, 3.0, 0.5), task_flags=None, **logged):
    """A task run: per-epoch rollout / update / eval seconds (and `logged` columns) in progress.csv, a manifest."""
    write_run(folder, success, rollout_s=split[0], update_s=split[1], eval_s=split[2], **logged)
    manifest = {"machine": {"cpu": "AMD EPYC"}, "prior_dtype": "float32"}
    if wall is not None:
        manifest["wall_s"] = wall
    if extra_args is not None:
        manifest["extra_args"] = extra_args
    if task_flags is not None:  # fetchpush_runs.py's TASK_FLAGS
        manifest["task_flags"] = task_flags
    write_manifest(folder, **manifest)


def test_tasks_figure_tables_verdicts_and_zero_action_seeds(tmp_path):
    root = tmp_path / "results"
    reach = root / "fetchreach" / "blocks1"
    write_task_run(reach / "gcqs_seed1", [0.5, 0.95, 1.0, 1.0, 1.0], wall=7200)
    write_task_run(reach / "gcqs_seed2", [0.3, 0.86, 0.9, 1.0, 1.0], wall=3600)  # mean 0.4 0.905 0.95 1 1
    write_task_run(reach / "ddpg_her_seed1", [0.2, 0.5, 0.9, 1.0, 1.0])
    write_task_run(reach / "ddpg_her_seed2", [0.2, 0.7, 0.95, 1.0, 1.0])  # mean 0.2 0.6 0.925 1 1
    (root / "fetchreach" / "zero_action.json").write_text(json.dumps({"1": [0.0, 0.03], "2": [0.04, 0.02]}))
    rotate = root / "handmanipulateblockrotatez" / "blocks1"
    write_task_run(rotate / "gcqs_seed1", [0.1, 0.4, 0.6], task_flags="--subgoal-fraction 0.2",
                   extra_args="--beta 2")
    write_task_run(rotate / "ddpg_her_seed1", [0.0, 0.2, 0.5])
    write_task_run(rotate / "ddpg_her_seed2", [0.01, 0.02, 0.04],  # never leaves zero actions' 0.01 + 0.05
                   critic_loss=0.002, mean_q=-31.5, abs_action=0.9871)
    (root / "handmanipulateblockrotatez" / "zero_action.json").write_text(json.dumps({"1": [0.01], "2": [0.0, 0.01]}))
    slide = root / "fetchslide" / "blocks1"
    write_task_run(slide / "ddpg_her_seed1", [0.0, 0.1])
    # ddpg_her's BlockRotateZ seed 1 continued: its own section and glance row, the 3-epoch result kept
    write_task_run(root / "handmanipulateblockrotatez_epochs5" / "blocks1" / "ddpg_her_seed1",
                   [0.0, 0.2, 0.5, 0.7, 0.92])
    (root / "handmanipulateblockrotatez_epochs5x").mkdir()  # not a continuation folder: ignored
    out = tmp_path / "fig"
    plot.main(plot.Args(tasks=True, tasks_results=str(root), out=str(out), ablations=None))
    assert (out / "tasks.png").stat().st_size > 10000
    md = (out / "tasks.md").read_text()
    # per seed: episodes to 0.3 / 0.45 / 0.6 / 0.9, final, best, wall h, split of 1 / 3 / 0.5 s
    assert "| gcqs | 1 | 5 | 1k | 1k | 2k | 2k | 1.00 | 1.00 | 2.00 | 22% / 67% / 11% | - | float32 / AMD EPYC |" in md
    assert "| gcqs | 2 | 5 | 1k | 2k | 2k | 3k | 1.00 | 1.00 | 1.00 |" in md
    # the seed means: gcqs 0.4 0.905 -> 0.3 at 1k, 0.45 0.6 0.9 at 2k; ddpg_her 0.2 0.6 0.925 -> 2k 2k 2k 3k
    assert "| gcqs | mean of 1, 2 | 5 | 1k | 2k | 2k | 2k | 1.00 | 1.00 | 1.50 |" in md
    assert "| ddpg_her | mean of 1, 2 | 5 | 2k | 2k | 2k | 3k | 1.00 | 1.00 |" in md
    # per seed to 0.9: gcqs 2k, 3k; ddpg_her 3k, 3k: gcqs's seed 2 is level with both ddpg_her seeds
    assert "Verdict: GCQS ahead of DDPG+HER by 1000 episodes to 0.9 (2000 against 3000; DDPG+HER/GCQS 1.50x); " \
           "per seed, episodes to 0.9: GCQS 2000, 3000, DDPG+HER 3000, 3000 (GCQS sooner in 2 of 4 seed pairs)." in md
    # BlockRotateZ: the D.5 column and line, the flags, and the seed that stays at the zero-action level
    assert "| to 0.9 | to 0.5 | final |" in md
    assert "D.5 (episodes to 0.5 test success, seed mean; the paper: GCQS the fewest): gcqs 3k (seeds 3k); " \
           "ddpg_her - (seeds 3k, -)." in md
    assert "| 0.60 | 0.60 | - | 22% / 67% / 11% | --subgoal-fraction 0.2 --beta 2 | float32 / AMD EPYC |" in md
    assert "- ddpg_her seed 2 never leaves the zero-action level: best 0.04 against zero actions' 0.01 (+0.05) " \
           "in 3 epochs; epoch 3: critic_loss 0.002, mean_q -31.5, abs_action 0.987." in md
    assert "seed 1 never leaves" not in md
    # ddpg_her's seed mean (seeds 1, 2: 0.005 0.11 0.27) reaches no level, gcqs's 0.3 at 2k
    assert "Verdict: GCQS ahead: its seed mean reaches 0.6 at 3000 episodes, DDPG+HER's not in 3000; per seed, " \
           "episodes to 0.6: GCQS 3000, DDPG+HER -, - (GCQS sooner in 2 of 2 seed pairs)." in md
    assert "Verdict: no verdict yet: gcqs has no runs." in md  # FetchSlide
    assert "| gcqs | no runs yet |" in md
    assert "Verdict: no verdict yet: gcqs has no runs and ddpg_her has no runs." in md
    # the glance table: seeds, seed-mean episodes to 0.45 / 0.9, final, the short verdict
    assert "| FetchReach-v4 | 5 | 1, 2 | 2k / 2k | 1.00 | 1, 2 | 2k / 3k | 1.00 | " \
           "GCQS ahead, 1k fewer episodes to 0.9 (1.50x), sooner in 2 of 4 seed pairs |" in md
    assert "| HandManipulateBlockRotateZ-v1 | 3 | 1 | 3k / - | 0.60 | 1, 2 | - / - | 0.27 | " \
           "GCQS ahead, 0.6 at 3k, DDPG+HER not, sooner in 2 of 2 seed pairs |" in md
    assert "| FetchSlide-v4 | 2 | no runs yet | - | - | 1 | - / - | 0.10 | no verdict yet |" in md
    assert "| HandManipulateBlockRotateZ-v1, continued | 5 | no runs yet | - | - | 1 | 3k / 5k | 0.92 | " \
           "no verdict yet |" in md
    assert "## HandManipulateBlockRotateZ-v1, continued to 5 epochs (`handmanipulateblockrotatez_epochs5/`)" in md
    assert "| ddpg_her | 1 | 5 | 3k | 3k | 4k | 5k | 3k | 0.92 | 0.92 |" in md  # to 0.5 at 3k (D.5 column)
    assert "| ddpg_her | 1 | 3 | 3k | 3k | - | - | 3k | 0.50 | 0.50 |" in md  # the 20-epoch-style result stays
    assert md.count(", continued to ") == 1  # the epochs5x folder is no continuation
    assert "| FetchPush-v4 | - | no runs yet | - | - | no runs yet | - | - | no verdict yet |" in md


def test_task_verdict_level_behind_and_neither():
    def summary(curve):
        success = np.array([curve])
        episodes = np.arange(1, len(curve) + 1) * 1000
        return {"curve": (episodes, success[0]), "final": curve[-1],
                "reached": {t: plot.episodes_to(success, episodes, t) for t in plot.TASK_THRESHOLDS}}

    assert plot.task_verdict(summary([0.1, 0.95]), summary([0.2, 0.91])) == \
        "level: both seed means reach 0.9 at 2000 episodes"
    assert plot.task_verdict(summary([0.1, 0.2, 0.7]), summary([0.3, 0.65, 0.95])) == \
        "GCQS behind: DDPG+HER's seed mean reaches 0.9 at 3000 episodes, GCQS's not in 3000"
    assert plot.task_verdict(summary([0.1, 0.2, 0.65]), summary([0.3, 0.6, 0.7])) == \
        "GCQS behind DDPG+HER by 1000 episodes to 0.6 (3000 against 2000; DDPG+HER/GCQS 0.67x)"
    assert plot.task_verdict(summary([0.0, 0.1]), summary([0.05, 0.2])) == \
        "neither seed mean reaches 0.3 (finals GCQS 0.10, DDPG+HER 0.20)"
    assert plot.short_verdict(summary([0.1, 0.95]), summary([0.2, 0.91])) == "level, both 2k to 0.9"
    assert plot.short_verdict(summary([0.1, 0.2, 0.7]), summary([0.3, 0.65, 0.95])) == \
        "GCQS behind, DDPG+HER 0.9 at 3k, GCQS not"
    assert plot.short_verdict(summary([0.1, 0.2, 0.65]), summary([0.3, 0.6, 0.7])) == \
        "GCQS behind, 1k more episodes to 0.6 (0.67x)"
    assert plot.short_verdict(summary([0.0, 0.1]), summary([0.05, 0.2])) == "neither reaches 0.3"


def test_verdict_counts_the_seed_pairs_behind_a_seed_mean_gap():
    def summary(curves):
        success = np.array(curves)
        episodes = np.arange(1, success.shape[1] + 1) * 1000
        seeds = {s + 1: {"reached": {t: plot.episodes_to(success[s:s + 1], episodes, t)
                                     for t in plot.TASK_THRESHOLDS}} for s in range(len(curves))}
        return {"curve": (episodes, success.mean(0)), "final": float(success.mean(0)[-1]),
                "reached": {t: plot.episodes_to(success, episodes, t) for t in plot.TASK_THRESHOLDS},
                "seeds": seeds, "mean_seeds": sorted(seeds)}

    # GCQS seeds reach 0.9 at 2k and 3k (mean at 3k), DDPG+HER's at 3k and never (mean never)
    gcqs = summary([[0.5, 0.95, 0.95, 0.95], [0.5, 0.6, 0.95, 0.95]])
    ddpg = summary([[0.5, 0.6, 0.95, 0.95], [0.5, 0.6, 0.6, 0.6]])
    assert plot.seed_pairs(gcqs, ddpg, 0.9, "ahead only") == (3, 4)  # 2k<3k, 2k<never, 3k<never; 3k=3k
    assert plot.short_verdict(gcqs, ddpg) == "GCQS ahead, 0.9 at 3k, DDPG+HER not, sooner in 3 of 4 seed pairs"
    assert plot.task_verdict(gcqs, ddpg).endswith(
        "; per seed, episodes to 0.9: GCQS 2000, 3000, DDPG+HER 3000, - (GCQS sooner in 3 of 4 seed pairs)")
    # the other way round the leader is DDPG+HER, and the pairs count its seeds
    assert plot.seed_pairs(ddpg, gcqs, 0.9, "behind only") == (3, 4)
    assert plot.short_verdict(ddpg, gcqs) == "GCQS behind, DDPG+HER 0.9 at 3k, GCQS not, sooner in 3 of 4 seed pairs"
    # a level verdict counts no pairs; two seeds that never reach a threshold are level, not sooner
    assert plot.short_verdict(gcqs, gcqs) == "level, both 3k to 0.9"
    assert plot.seed_pairs(gcqs, gcqs, 0.9, "level") is None
    never = summary([[0.1, 0.2, 0.5, 0.5]])
    assert plot.seed_pairs(never, never, 0.9, "ahead") == (0, 1)


def test_verdict_names_a_script_behind_at_the_zero_action_level():
    """GCQS at 0.00 on its one seed against DDPG+HER seeds at 0.5 and 0.3: the verdict says GCQS does not
    learn, not that the seeds are level in 1 of 2 pairs; one seed above the level gives the pairs back."""
    def summary(curves, stuck):
        success = np.array(curves)
        episodes = np.arange(1, success.shape[1] + 1) * 1000
        seeds = {s + 1: {"reached": {t: plot.episodes_to(success[s:s + 1], episodes, t) for t in plot.TASK_THRESHOLDS},
                         "stuck": flag} for s, flag in enumerate(stuck)}
        return {"curve": (episodes, success.mean(0)), "final": float(success.mean(0)[-1]),
                "reached": {t: plot.episodes_to(success, episodes, t) for t in plot.TASK_THRESHOLDS},
                "seeds": seeds, "mean_seeds": sorted(seeds)}

    gcqs = summary([[0.0, 0.0, 0.0]], [True])
    ddpg = summary([[0.1, 0.6, 0.6], [0.1, 0.2, 0.4]], [False, False])  # mean 0.5 at 3k
    assert plot.seed_pairs(gcqs, ddpg, 0.45, "behind only") == (1, 2)
    assert plot.stuck_behind(gcqs, ddpg, "behind only") == "GCQS"
    assert plot.short_verdict(gcqs, ddpg) == "GCQS behind, DDPG+HER 0.45 at 3k, GCQS not; GCQS at the zero-action level"
    assert plot.task_verdict(gcqs, ddpg).endswith("; GCQS stays at the zero-action level on every seed")
    assert plot.stuck_behind(ddpg, gcqs, "ahead only") == "DDPG+HER"  # the same with the names swapped
    moving = summary([[0.0, 0.0, 0.0], [0.0, 0.1, 0.2]], [True, False])  # one seed leaves the level
    assert plot.stuck_behind(moving, ddpg, "behind only") is None
    assert plot.short_verdict(moving, ddpg).endswith("sooner in 2 of 4 seed pairs")
    assert plot.stuck_behind(gcqs, gcqs, "level") is None


def test_tasks_fetchpush_panel_takes_the_default_reading(tmp_path):
    root = tmp_path / "results"
    push = root / "fetchpush" / "blocks1"
    write_task_run(push / "gcqs_seed1", [0.1, 0.2])
    write_task_run(push / "ddpg_her_seed1", [0.1, 0.3])
    ablations = tmp_path / "ablations"
    write_task_run(ablations / "blocks1" / "gcqs-F2_seed1", [0.5, 0.95],
                   extra_args="--prior-eps 1e-16 --prior-min-log-std -0.5")
    summaries, _ = plot.plot_tasks(root, tmp_path, ablations, "all")
    assert summaries["FetchPush-v4"]["gcqs"]["final"] == 0.2
    summaries, md = plot.plot_tasks(root, tmp_path, ablations, "F2")
    assert summaries["FetchPush-v4"]["gcqs"]["final"] == 0.95
    assert "--prior-eps 1e-16 --prior-min-log-std -0.5" in md
    assert summaries["FetchPush-v4"]["ddpg_her"]["final"] == 0.3


def test_run_times_take_the_named_pauses_out(tmp_path):
    rows = [{"epoch": 1, "rollout_s": 10.0, "update_s": 30.0, "eval_s": 10.0},
            {"epoch": 2, "rollout_s": 10.0, "update_s": 30.0, "eval_s": 610.0},  # a 600 s pause in evaluation
            {"epoch": 3, "rollout_s": 10.0, "update_s": 30.0, "eval_s": 10.0}]
    (tmp_path / "manifest.json").write_text(json.dumps({"wall_s": 750.0}))
    wall, split = plot.run_times({"dir": tmp_path, "rows": rows})
    assert wall == 750.0 and split["eval"] == pytest.approx(630 / 750)
    (tmp_path / "manifest.json").write_text(json.dumps({"wall_s": 750.0, "paused": {"2": 600.0}}))
    wall, split = plot.run_times({"dir": tmp_path, "rows": rows})
    assert wall == 150.0
    assert split == pytest.approx({"rollout": 0.2, "update": 0.6, "eval": 0.2})
