"""MLflow tracking and the model registry on both backends the platform runs on: SQLite
(the embedded default) and PostgreSQL (the production stack's; here the machine's own)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest


@pytest.fixture
def postgres_uri(postgres_db):
    yield postgres_db
    import sqlalchemy

    sqlalchemy.orm.close_all_sessions()  # MLflow's sessions, before the database is dropped


@pytest.fixture(params=["sqlite", "postgresql"])
def tracking_uri(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'mlflow.db'}"
    return request.getfixturevalue("postgres_uri")


def test_metric_names_are_grouped():
    from mlflow.utils.validation import _validate_metric_name

    from flows.tracking import epoch_metrics, mlflow_metric_name

    epoch = {"epoch": 3, "train_loss": 1.0, "lr": 1e-3, "stage": 2, "val_loss": 2.0}
    epoch |= {"val_vel_mae_10s": 0.5, "val_real_loss": 3.0, "val_real_vel_mae_10s": 0.7}
    assert epoch_metrics(epoch) == {
        "train/loss": 1.0,
        "train/lr": 1e-3,
        "train/stage": 2.0,
        "val/loss": 2.0,
        "val/vel_mae_10s": 0.5,
        "val_real/loss": 3.0,
        "val_real/vel_mae_10s": 0.7,
    }
    # another split's test set (``@<digest>``), a calibrated baseline: names MLflow takes
    foreign = mlflow_metric_name("test@0123456789ab", "gnss_vel_mae_60s")
    assert foreign == "test_at_0123456789ab/gnss_vel_mae_60s"
    entry = mlflow_metric_name("kitti", "accuracy.deeptrack[calibrated].vel_mae_60s")
    assert entry == "kitti/accuracy.deeptrack_calibrated.vel_mae_60s"
    for name in (foreign, entry, mlflow_metric_name("a/b", "x")):
        _validate_metric_name(name)
        assert name.count("/") == 1


@pytest.mark.slow
def test_a_training_run_logs_and_registers(tracking_uri, fleet, tmp_path, monkeypatch):
    from flows import registry
    from flows.services import tracked_evaluate, tracked_export, tracked_train
    from flows.tracking import connect_mlflow, logged_run_id
    from model.networks import DVSEConfig, MTNConfig, NoiseNetConfig
    from model.train import TrainConfig
    from pipeline.ingest import discover, ingest_uploads
    from pipeline.lake import Lake
    from pipeline.settings import load_settings
    from pipeline.splits import resolve

    monkeypatch.setenv("DVSE_MLFLOW_TRACKING_URI", tracking_uri)
    settings = load_settings(workdir=tmp_path / "w")
    ws = settings.workspace.ensure()
    lake = Lake(ws.lake).init()
    ingest_uploads(discover([fleet]), lake, ws.quarantine, b"k" * 32)
    small = DVSEConfig(noise=NoiseNetConfig(embed=8, gru_hidden=(8,)), mtn=MTNConfig(channels=8))
    digest, _ = resolve(lake)
    run = tracked_train(settings, TrainConfig(model=small, epochs=2, batch_size=256), digest)
    run_dir = run.run_dir
    assert run.digest == digest and run.n_train > 0 and run.n_val > 0
    tracked_evaluate(settings, run_dir, "test")
    exported = tracked_export(settings, run_dir)
    assert exported.onnx.max_abs_diff_random < 1e-4 and exported.step is not None
    saved = json.loads((run_dir / "export.json").read_text())
    assert saved == json.loads(json.dumps(exported.to_dict()))
    version = registry.register(settings, run_dir)
    registry.promote(settings, version, "test")

    mlflow = connect_mlflow(settings)
    assert mlflow.get_tracking_uri() == tracking_uri
    logged = mlflow.get_run(logged_run_id(run_dir))
    assert logged.data.params["model.noise.kind"] == "gru" and logged.data.params["epochs"] == "2"
    assert logged.data.params["n_train_windows"] == str(run.n_train)
    # the trained model's params only (before: aiimu.*, deeptrack.* ... on a DVSE run too)
    assert not any(
        k.startswith(("aiimu.", "deeptrack.", "vetorch.", "deepvip.")) for k in logged.data.params
    )
    assert len(logged.data.tags["git_commit"]) >= 7
    history = mlflow.MlflowClient().get_metric_history(logged.info.run_id, "val/vel_mae_10s")
    assert [m.step for m in history] == [1, 2]
    # every metric in a group, the section MLflow's UI charts it in: the data it is of,
    # then the metric (before: val_loss, gnss_vel_mae_60s, onnx_... all in one section)
    keys = set(logged.data.metrics)
    assert not [k for k in keys if k.count("/") != 1]
    assert {k.split("/")[0] for k in keys} == {"train", "val", "test", "onnx", "onnx_step"}
    assert {
        "train/loss",
        "train/lr",
        "val/loss",
        "val/select",
        "test/gnss_vel_mae_60s",
        "test/constant_speed_gnss_vel_mae_60s",
        "test/truth_dist_mae_30s",
        "test/protocol_windows_60s",
        "onnx/max_abs_diff_random",
        "onnx_step/max_abs_diff_speed",
    } <= keys
    inputs = logged.inputs.dataset_inputs
    by_context = {{t.key: t.value for t in d.tags}["mlflow.data.context"]: d for d in inputs}
    tags = {t.key: t.value for t in by_context["training"].tags}
    assert tags["split_kind"] == "trajectory" and len(tags["split_digest"]) == 64
    # the evaluation's data too (before: only the training split was an input)
    scored = {t.key: t.value for t in by_context["evaluation"].tags}
    assert scored["selection"] == "test" and scored["split_digest"] == tags["split_digest"]
    assert int(scored["windows_60s"]) >= 0
    assert registry.champion(settings) == (version, run_dir.name)
    assert registry.run_folder(settings, "champion") == run_dir
    # the registered version: a signature and an input example (before: Inputs (0) /
    # Outputs (0), no example), the CPU as its provider, the step model beside it
    info = mlflow.models.get_model_info(f"models:/{registry.MODEL_NAME}/{version}")
    sig = info.signature.to_dict()
    assert "features" in sig["inputs"] and "dv" in sig["outputs"]
    assert info.saved_input_example_info is not None
    assert info.flavors["onnx"]["providers"] == ["CPUExecutionProvider"]
    files = mlflow.artifacts.download_artifacts(f"models:/{registry.MODEL_NAME}/{version}")
    assert (Path(files) / "extra_files" / "model_step.onnx").is_file()


@pytest.mark.slow
def test_benchmark_nests_its_entries_under_one_parent_run(fleet, tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    from flows.services import tracked_benchmark
    from flows.tracking import connect_mlflow
    from model.benchmark import BLOCKS, BenchmarkConfig
    from pipeline.ingest import discover, ingest_uploads
    from pipeline.lake import Lake
    from pipeline.settings import load_settings

    settings = load_settings(workdir=tmp_path / "w")
    ws = settings.workspace.ensure()
    ingest_uploads(discover([fleet]), Lake(ws.lake).init(), ws.quarantine, b"k" * 32)
    every = ["physics", "vetorch", "deeptrack", "deepvip", "aiimu", "dvse"]
    # one calibrated baseline: its name reaches MLflow's metric keys, which refuse brackets;
    # two of the network table's four cores (an RNN and attention: the deployment rows are
    # the same code for each; every core's export is checked in tests/model/baselines)
    chosen = (*every, "deeptrack[calibrated]", "gru", "attention")
    cfg = BenchmarkConfig(
        suites=("accuracy", "networks"), entries=chosen, epochs=1, max_train_windows=64, seeds=1
    )
    said: list[tuple] = []
    out = tracked_benchmark(settings, cfg, on_entry=lambda *a: said.append(a))
    # done/total per training (9: one per entry, one seed) as each starts, then the end
    assert said[0] == (0, 9, "accuracy/physics seed 0 (trajectory split)")
    assert [d for d, _, _ in said] == list(range(10)) and said[-1] == (9, 9, "")
    names = [o.entry.name for o in out.outcomes]
    assert names[:7] == [*every, "deeptrack[calibrated]"]
    assert names[7:] == ["gru", "attention"]
    for o in out.outcomes:
        (scored,) = o.scored("test_split")
        mine = scored.results["scores"][scored.results["model"]]["gnss"]
        floor = scored.results["scores"]["constant_speed"]["gnss"]
        assert mine["windows_60s"] == floor["windows_60s"] > 0
    assert "| constant_speed | trajectory |" in (out.dir / "tables.md").read_text()
    assert (out.dir / "tables.md").read_text() == out.text  # model.report.document
    assert (out.dir / "tables.md").read_text().count("| dvse |") == 2  # gnss and truth
    assert (out.dir / "accuracy.png").stat().st_size > 5000
    assert pq.read_table(out.dir / "tables.parquet").num_rows > 6 * 8
    mlflow = connect_mlflow(settings)
    (parent,) = mlflow.search_runs(
        experiment_names=["benchmark"], filter_string="tags.benchmark != ''", output_format="list"
    )
    children = mlflow.search_runs(
        experiment_names=["benchmark"],
        filter_string=f"tags.mlflow.parentRunId = '{parent.info.run_id}'",
        output_format="list",
    )
    assert len(children) == 9
    # per block, then the entry's metric; the bracket MLflow refuses replaced
    assert "test_split/accuracy.deeptrack_calibrated.vel_mae_60s" in parent.data.metrics
    assert all(k.split("/")[0] in {b.name for b in BLOCKS} for k in parent.data.metrics)
    deployment = (
        Lake(ws.lake)
        .connect()
        .sql("SELECT model, metric, value FROM results WHERE selection = 'deployment'")
        .fetchall()
    )
    assert {m for m, _, _ in deployment} == {"gru", "attention"}
    assert all(v > 0 for _, metric, v in deployment if metric != "peak_memory_mb")
    assert "| attention |" in (out.dir / "tables.md").read_text()
    assert "tables.md" in {a.path for a in mlflow.MlflowClient().list_artifacts(parent.info.run_id)}
    # the tables can be rebuilt from the finished runs (benchmarks/diagnostics/tables_from_runs.py)
    from model.benchmark import seed_run_from

    (dvse,) = [o for o in out.outcomes if o.entry.name == "dvse"]
    (run,) = dvse.runs
    again = seed_run_from(ws.runs / run.run_id, Lake(ws.lake))
    a, b = again.blocks["test_split"], run.blocks["test_split"]
    assert again.seed == run.seed

    def text(x) -> str:  # NaN == NaN as text
        return json.dumps(x, sort_keys=True)

    assert text(a.results) == text(b.results) and text(a.windows) == text(b.windows)
