"""The benchmark's bookkeeping (entries, seeds, shared trainings, skips) and its report
(tables beside constant_speed, findings only where the intervals say so)."""

import numpy as np
import pytest

from model import benchmark, report
from model.benchmark import BenchmarkConfig, Entry, Scored, SeedRun
from pipeline.errors import DvseError

TRAJ = [f"t{i}" for i in range(8)]


def _scored(name: str, level: float | None, seed: int, noise: float = 0.3) -> Scored:
    """A run whose 60 s windows (4 per trajectory) have mean speed errors near ``level``
    (``None``: constant_speed's own errors, ±0.2 in turn); constant_speed's are near 5
    and the same in every run, as on real windows."""
    floor = 5.0 + np.random.default_rng(99).normal(0, noise, len(TRAJ) * 4)
    rng = np.random.default_rng([seed, int((level or 0) * 100)])
    if level is None:
        mine = floor + np.tile([0.2, -0.2], len(TRAJ) * 2)
    else:
        mine = np.maximum(0.0, level + rng.normal(0, noise, len(TRAJ) * 4))
    w = {k: [] for k in ("estimator", "reference", "horizon_s", "trajectory_id", "start_sec")}
    w |= {"context_s": [], "vel_abs_err": [], "dist_abs_err": []}
    errs = {name: [], "constant_speed": []}
    for e, values in ((name, mine), ("constant_speed", floor)):
        for i, (t, start) in enumerate((t, s) for t in TRAJ for s in (30, 90, 150, 210)):
            err = float(values[i])
            errs[e].append(err)
            for k, v in (
                ("estimator", e),
                ("reference", "gnss"),
                ("horizon_s", 60),
                ("trajectory_id", t),
                ("start_sec", start),
                ("context_s", min(start, 120)),
                ("vel_abs_err", err),
                ("dist_abs_err", err * 30),
            ):
                w[k].append(v)
    scores = {
        e: {"gnss": {"vel_mae_60s": float(np.mean(v)), "windows_60s": 32.0}}
        for e, v in errs.items()
    }
    scores[name]["gnss"]["skill_60s"] = 1 - scores[name]["gnss"]["vel_mae_60s"] / float(
        np.mean(errs["constant_speed"])
    )
    return Scored({"model": name, "scores": scores}, w)


LEVELS = {
    "physics": 6.0,
    "deeptrack": 3.0,
    "deeptrack[calibrated]": 2.0,
    "vetorch": 4.5,
    "no_noise": 4.0,
    "matching": 1.5,
    "sim_only": 3.5,
    "finetune": 2.0,
}


def _fake_runner(calls, fail_split=None):
    def runner(entry, cfg, digest):
        calls.append((entry.name, cfg.arch, cfg.seed, digest))
        if entry.split == fail_split:
            raise DvseError(f"split {digest}: no 'val' windows")
        level = LEVELS.get(entry.name, 2.6 if cfg.arch == "dvse" else None)
        name = entry.name if entry.name in LEVELS else cfg.arch
        blocks = {"test_split": _scored(name, level, cfg.seed)}
        return SeedRun(cfg.seed, f"run-{len(calls)}", blocks)

    return runner


def test_each_entry_trains_once_per_seed_and_dvse_once_for_four_tables():
    calls = []
    outcomes = benchmark.run(BenchmarkConfig(epochs=1, seeds=3), lambda k: k, _fake_runner(calls))
    assert sorted(c[2] for c in calls if c[0] == "dvse") == [0, 1, 2]
    assert [c[2] for c in calls if c[0] == "physics"] == [0]  # nothing to learn: one run
    assert len(outcomes) == len(benchmark.ENTRIES)
    dvse = [o for o in outcomes if o.entry.name == "dvse"]
    assert len(dvse) == 4 and all(len(o.runs) == 3 for o in dvse)
    assert len({r.run_id for o in dvse for r in o.runs}) == 3


def test_an_unsupported_split_is_skipped_with_its_reason():
    outcomes = benchmark.run(
        BenchmarkConfig(epochs=1, suites=("generalization",), seeds=1),
        lambda kind: kind,
        _fake_runner([], fail_split="device"),
    )
    skipped = [o for o in outcomes if o.skipped]
    assert [o.entry.name for o in skipped] == ["dvse@device"]
    assert "no 'val' windows" in report.markdown(outcomes)


def test_findings_state_an_ordering_only_where_the_interval_excludes_zero():
    outcomes = benchmark.run(BenchmarkConfig(epochs=1, seeds=3), lambda k: k, _fake_runner([]))
    text = "\n".join(report.findings(outcomes))
    assert "test_split: dvse beats constant_speed" in text
    assert "test_split: dvse beats physics" in text
    assert "test_split: physics is worse than constant_speed" in text
    # aiimu's errors are constant_speed's, up and down in turn: no difference
    assert "test_split: aiimu is not distinguishable from constant_speed" in text
    assert "test_split: no_noise is worse than full dvse" in text
    assert "test_split: matching beats full dvse" in text  # reported, not hidden
    assert "test_split: sim_only is worse than full dvse" in text  # the mix's comparison
    assert "test_split: sim_only beats constant_speed" in text
    assert "test_split: finetune beats sim_only" in text  # what the second stage buys
    # what the calibration buys a baseline: the same baseline in its own frame beside it
    assert "test_split: deeptrack[calibrated] beats deeptrack" in text
    assert "test_split: physics[calibrated] beats physics" in text
    assert len(set(text.splitlines())) == len(text.splitlines())  # dvse in 4 tables: once
    line = next(x for x in text.splitlines() if "dvse beats physics" in x)
    assert "3/1 seeds, 32 windows, 8 trajectories" in line


def test_findings_against_ground_truth_appear_where_the_windows_have_it():
    outcomes = benchmark.run(
        BenchmarkConfig(epochs=1, seeds=2, suites=("ablations",)), lambda k: k, _fake_runner([])
    )
    assert "against ground truth at 60 s" not in report.body(outcomes)  # GNSS only
    for s in {
        id(r.blocks["test_split"]): r.blocks["test_split"] for o in outcomes for r in o.runs
    }.values():
        w = s.windows
        n = len(w["estimator"])
        for k in w:  # the same errors against the true speed, as on simulated data
            w[k] += ["truth"] * n if k == "reference" else w[k][:n]
    text = report.body(outcomes)
    head = "## Findings (velocity MAE against ground truth at 60 s and 30 s"
    assert head in text
    truth = text.split(head)[1].split("## Against GNSS")[0]
    assert "test_split: no_noise is worse than full dvse" in truth
    assert text.index("## Against GNSS") < text.index("## Against ground truth")


def test_paired_comparison_of_identical_runs_finds_no_difference():
    s = [_scored("dvse", 3.0, seed) for seed in range(3)]
    c = report.compare(s, s)
    assert c["diff"] == pytest.approx(0.0) and c["lo"] < 0 < c["hi"]
    one = report.compare(s[:1], s[:1])  # one seed each: only the trajectories vary, paired
    assert one["lo"] == pytest.approx(0.0, abs=1e-12) and one["hi"] == pytest.approx(0.0, abs=1e-12)


def test_a_comparison_restricted_to_some_windows_scores_only_those():
    """benchmarks/diagnostics/pose_change.py compares on the windows where the pose moved: the
    restriction reaches the means, the counts and the drives."""
    a = [_scored("dvse", 3.0, seed) for seed in range(2)]
    b = [_scored("no_mtn", 4.0, seed) for seed in range(2)]
    keep = {(t, 90) for t in TRAJ[:3]}
    c = report.compare(a, b, windows=keep)
    assert (c["windows"], c["trajectories"], c["drives"]) == (3, 3, 3)
    errs = [
        [
            w["vel_abs_err"][i]
            for i in range(len(w["estimator"]))
            if w["estimator"][i] == "dvse" and (w["trajectory_id"][i], w["start_sec"][i]) in keep
        ]
        for w in (s.windows for s in a)
    ]
    assert c["a"] == pytest.approx(np.mean([np.mean(e) for e in errs]))
    assert report.compare(a, b, windows=set()) is None


def test_entry_overrides_and_seeds_reach_the_training_config():
    cfg = benchmark.train_config(
        Entry("x", "networks", {"model": {"noise": {"kind": "lstm", "gru_hidden": [128]}}}),
        BenchmarkConfig(epochs=7, seed=3),
        seed=5,
    )
    assert cfg.model.noise.kind == "lstm" and cfg.model.noise.gru_hidden == (128,)
    assert cfg.epochs == 7 and cfg.seed == 5 and cfg.model.use_mtn  # the rest stays default
    assert benchmark.seeds(Entry("y", "accuracy"), BenchmarkConfig(seed=3, seeds=2)) == [3, 4]


def test_unknown_suites_are_refused():
    with pytest.raises(ValueError, match="unknown suites"):
        benchmark.selected(BenchmarkConfig(suites=("speed",)))


def test_entries_pick_from_the_chosen_tables_and_unknown_ones_are_named():
    cfg = BenchmarkConfig(suites=("ablations",), entries=("dvse", "no_mtn", "calibration_only"))
    assert [(e.name, e.suite) for e in benchmark.selected(cfg)] == [
        ("dvse", "ablations"),
        ("no_mtn", "ablations"),
        ("calibration_only", "ablations"),
    ]
    with pytest.raises(ValueError, match=r"\['vetorch'\] are not in the tables \['ablations'\]"):
        benchmark.selected(BenchmarkConfig(suites=("ablations",), entries=("vetorch",)))


def test_markdown_shows_constant_speed_seeds_and_deployment_columns():
    outcomes = benchmark.run(BenchmarkConfig(epochs=1, seeds=3), lambda k: k, _fake_runner([]))
    md = report.markdown(outcomes)
    for suite in benchmark.SUITES:
        assert f"### {suite}" in md
    accuracy = md.split("### accuracy")[1].split("###")[0]
    assert "| constant_speed | trajectory |" in accuracy
    assert "32 × 60 s windows" in accuracy
    row = next(x for x in accuracy.splitlines() if x.startswith("| dvse |"))
    assert "| 3 |" in row and " ± " in row
    assert "latency_ms" in md.split("### networks")[1].split("###")[0]


def test_the_network_table_shows_each_entrys_deployment():
    outcomes = benchmark.run(BenchmarkConfig(epochs=1, seeds=1), lambda k: k, _fake_runner([]))
    gru = next(o for o in outcomes if o.entry.suite == "networks" and o.entry.name == "gru")
    gru.runs[0].deployment = benchmark.Deployment(1234, 2048, 3.5, 0.25)
    networks = report.markdown(outcomes).split("### networks")[1].split("###")[0]
    row = next(x for x in networks.splitlines() if x.startswith("| gru |"))
    assert row.rstrip(" |").endswith("| 1234 | 2.0 | 3.5 | 0.250")
    lstm = next(x for x in networks.splitlines() if x.startswith("| lstm |"))
    assert lstm.rstrip(" |").endswith("| nan | nan | nan | nan")  # none measured: said so


def test_the_model_selection_table_shows_what_each_training_kept_once():
    """The kept epoch's validation on simulated and real drives, one row per training
    (DVSE, in two tables, once); no table where no run scored real validation windows."""
    cfg = BenchmarkConfig(epochs=1, seeds=2, suites=("accuracy", "mix"))
    outcomes = benchmark.run(cfg, lambda k: k, _fake_runner([]))
    assert report.selection(outcomes) == "" and "Model selection" not in report.body(outcomes)
    for o in outcomes:
        for r in o.runs:
            r.kept = {"epoch": 3 + r.seed, "val_vel_mae_10s": 0.2, "val_real_vel_mae_10s": 0.4}
    text = report.selection(outcomes)
    rows = [line for line in text.splitlines() if line.startswith("| ") and "kept" not in line]
    assert [line.split(" | ")[1] for line in rows].count("dvse") == 1
    assert "| accuracy | dvse | 2 | 3, 4 | 0.20 ± 0.00 | 0.40 ± 0.00 |" in rows
    assert "Model selection" in report.body(outcomes)


def test_kept_epoch_is_the_least_selection_loss_of_the_last_stage(tmp_path):
    import json

    from model.runs import RunPaths, kept_epoch

    paths = RunPaths(tmp_path)
    assert kept_epoch(tmp_path) == {}
    history = [
        {"epoch": 1, "val_loss": 0.5, "val_select": 0.2},
        {"epoch": 2, "val_loss": 0.4, "val_select": 0.3},
        {"epoch": 3, "val_loss": 0.9, "val_select": 0.6, "stage": 2},
        {"epoch": 4, "val_loss": 0.8, "val_select": 0.7, "stage": 2},
    ]
    paths.history.write_text(json.dumps(history))
    assert kept_epoch(tmp_path)["epoch"] == 3
    paths.history.write_text(
        json.dumps([{"epoch": 1, "val_loss": 0.5}, {"epoch": 2, "val_loss": 0.4}])
    )
    assert kept_epoch(tmp_path)["epoch"] == 2  # from before val_select: val_loss


def test_a_block_without_windows_takes_no_column():
    """Real validation drives of 30-60 s hold no outage window: their block is scored
    but empty, and the tables leave it out instead of a column of n/a."""
    empty = Scored(
        {"model": "dvse", "scores": {"constant_speed": {"gnss": {"windows_30s": 0.0}}}}, {}
    )
    run = SeedRun(0, "r", {"test_split": _scored("dvse", 2.0, 0), "real_val": empty})
    outcomes = [benchmark.Outcome(Entry("dvse", "accuracy"), [run])]
    text = report.markdown(outcomes)
    assert "test_split vel_mae_60s" in text and "real_val" not in text
