"""The benchmark's bookkeeping: which entries run, shared trainings, skips, tables."""

import pytest

from model import benchmark
from model.benchmark import BenchmarkConfig, Entry
from pipeline.errors import DvseError


def _fake_runner(calls, fail_split=None):
    def runner(entry, cfg, digest):
        calls.append((entry.name, cfg.arch, digest))
        if entry.split == fail_split:
            raise DvseError(f"split {digest}: no 'val' windows")
        score = {"physics": 9.0, "deeptrack": 6.0, "vetorch": 7.0}.get(cfg.arch, 5.0)
        if not cfg.model.use_noise:
            score = 8.0
        if not cfg.loss.matching:
            score = 4.0  # an ablation that happens to be better: reported, not hidden
        return f"run-{len(calls)}", {"gnss": {"vel_mae_60s": score}}, None

    return runner


def test_dvse_trains_once_for_the_three_tables_that_show_it():
    calls = []
    outcomes = benchmark.run(BenchmarkConfig(epochs=1), lambda kind: kind, _fake_runner(calls))
    names = [c[0] for c in calls]
    assert names.count("dvse") == 1
    assert len(outcomes) == len(benchmark.ENTRIES)
    dvse_runs = {o.run_id for o in outcomes if o.entry.name == "dvse"}
    assert len(dvse_runs) == 1


def test_an_unsupported_split_is_skipped_with_its_reason():
    calls = []
    outcomes = benchmark.run(
        BenchmarkConfig(epochs=1, suites=("generalization",)),
        lambda kind: kind,
        _fake_runner(calls, fail_split="device"),
    )
    skipped = [o for o in outcomes if o.skipped]
    assert [o.entry.name for o in skipped] == ["dvse@device"]
    assert "no 'val' windows" in benchmark.markdown(outcomes)


def test_findings_report_the_orderings_as_measured():
    outcomes = benchmark.run(BenchmarkConfig(epochs=1), lambda k: k, _fake_runner([]))
    text = "\n".join(benchmark.findings(outcomes))
    assert "DVSE (5.00) beats physics (9.00)" in text
    assert "no_noise (8.00) is worse than full DVSE" in text
    assert "no_matching (4.00) is NOT worse than full DVSE" in text


def test_entry_overrides_reach_the_training_config():
    cfg = benchmark.train_config(
        Entry("x", "networks", {"model": {"noise": {"kind": "lstm", "gru_hidden": [128]}}}),
        BenchmarkConfig(epochs=7, seed=3),
    )
    assert cfg.model.noise.kind == "lstm" and cfg.model.noise.gru_hidden == (128,)
    assert cfg.epochs == 7 and cfg.seed == 3 and cfg.model.use_mtn  # the rest stays default


def test_unknown_suites_are_refused():
    with pytest.raises(ValueError, match="unknown suites"):
        benchmark.selected(BenchmarkConfig(suites=("speed",)))


def test_markdown_has_a_table_per_suite_with_deployment_columns_for_networks():
    outcomes = benchmark.run(BenchmarkConfig(epochs=1), lambda k: k, _fake_runner([]))
    md = benchmark.markdown(outcomes)
    for suite in benchmark.SUITES:
        assert f"### {suite}" in md
    assert "latency_ms" in md.split("### networks")[1].split("###")[0]
