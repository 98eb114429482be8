"""dvse ingest and dvse query as a user runs them."""

import json

import pytest

from flows.cli import main


def test_ingest_then_query_in_every_format(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DVSE_WORKDIR", str(tmp_path / "ws"))
    assert (
        main(["simulate", "--drivers", "2", "--hours", "0.04", "--format", "mixed", "-q", "--json"])
        == 0
    )
    capsys.readouterr()
    (tmp_path / "ws" / "inbox" / "broken.txt").write_text("hello\n")
    assert main(["ingest", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["counts"] == {"ingested": 2, "quarantined": 1}
    bad = next(u for u in out["uploads"] if u["upload"] == "broken.txt")
    assert bad["reason_code"] == "unknown_format" and "supported" in bad["reason"]
    assert main(["ingest", "--json"]) == 0  # again: all duplicates
    assert json.loads(capsys.readouterr().out)["counts"] == {"duplicate": 3}

    sql = "SELECT status, count(*) AS n FROM uploads GROUP BY 1 ORDER BY 1"
    assert main(["query", sql, "--format", "json"]) == 0
    assert json.loads(capsys.readouterr().out) == [
        {"status": "ingested", "n": 2},
        {"status": "quarantined", "n": 1},
    ]
    assert main(["query", sql, "--format", "csv"]) == 0
    assert capsys.readouterr().out.splitlines() == ["status,n", "ingested,2", "quarantined,1"]
    assert main(["query", "SELECT count(*) AS trajectories FROM trajectories"]) == 0
    assert "trajectories" in capsys.readouterr().out


def test_query_errors_are_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DVSE_WORKDIR", str(tmp_path / "ws"))
    assert main(["init"]) == 0
    assert main(["query", "SELECT nope FROM uploads"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("dvse: error: query failed") and len(err.splitlines()) == 1


def test_ingest_missing_path_is_a_usage_error(tmp_path, capsys):
    assert main(["ingest", str(tmp_path / "nowhere")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_splits_dataset_and_named_stats_query(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DVSE_WORKDIR", str(tmp_path / "ws"))
    assert main(["simulate", "--drivers", "3", "--hours", "0.06", "-q", "--json"]) == 0
    assert main(["ingest", "-q", "--json"]) == 0
    capsys.readouterr()
    assert main(["splits", "--seed", "1", "--kind", "trajectory", "--json"]) == 0
    split = json.loads(capsys.readouterr().out)
    assert set(split["windows"]) <= {"train", "val", "test"} and len(split["digest"]) == 64
    assert main(["splits", "--seed", "1", "--json"]) == 0  # same seed, same digest
    assert json.loads(capsys.readouterr().out)["digest"] == split["digest"]
    assert main(["dataset", "build", "-q"]) == 0
    assert "trajectories built" in capsys.readouterr().out
    assert (
        main(
            [
                "query",
                "stats_split_hours",
                "--param",
                f"digest={split['digest'][:12]}",
                "--format",
                "json",
            ]
        )
        == 0
    )
    rows = json.loads(capsys.readouterr().out)
    assert rows and sum(r["windows"] for r in rows) == sum(split["windows"].values())
    assert main(["query", "stats_split_hours"]) == 2  # a value missing: a usage error
    assert "--param digest=" in capsys.readouterr().err
    assert main(["query", "SELECT count(*) AS n FROM windows(10)", "--format", "csv"]) == 0
    assert int(capsys.readouterr().out.splitlines()[1]) == sum(split["windows"].values())


@pytest.mark.slow
def test_train_and_evaluate_log_to_mlflow_and_the_lake(tmp_path, capsys, monkeypatch):
    import mlflow

    monkeypatch.setenv("DVSE_WORKDIR", str(tmp_path / "ws"))
    assert main(["simulate", "--drivers", "3", "--hours", "0.1", "-q", "--json"]) == 0
    assert main(["ingest", "-q", "--json"]) == 0
    capsys.readouterr()
    small = [
        "--set",
        "model.noise.gru_hidden=[8, 8]",
        "--set",
        "model.mtn.channels=8",
        "--set",
        "batch_size=64",
    ]
    assert main(["train", "--epochs", "2", *small]) == 0
    printed = capsys.readouterr()
    assert "train: epoch 2/2" in printed.err  # the progress, on stderr
    assert "logged to MLflow" in printed.out
    assert main(["evaluate", "--run", "latest", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    mine, floor = res["scores"]["dvse"]["gnss"], res["scores"]["constant_speed"]["gnss"]
    assert mine["windows_30s"] >= 1 and mine["windows_30s"] == floor["windows_30s"]
    if mine["trajectories_30s"] >= 2:
        assert mine["vel_mae_30s_lo95"] <= mine["vel_mae_30s"] <= mine["vel_mae_30s_hi95"]
    else:  # one drive says nothing of the spread: no interval rather than a fake one
        assert mine["vel_mae_30s_lo95"] is None  # JSON null, never NaN
    assert (
        main(["query", "SELECT count(DISTINCT reference) AS n FROM results", "--format", "csv"])
        == 0
    )
    assert capsys.readouterr().out.splitlines()[1] == "2"
    capsys.readouterr()
    mlflow.set_tracking_uri(f"sqlite:///{tmp_path / 'ws' / 'mlflow.db'}")
    (run,) = mlflow.search_runs(experiment_names=["training"], output_format="list")
    assert (
        run.data.params["model.use_mtn"] == "True" and len(run.data.params["dataset_digest"]) == 64
    )
    assert "val/loss" in run.data.metrics and "test/gnss_vel_mae_60s" in run.data.metrics
    assert run.data.tags["git_commit"]
    history = mlflow.MlflowClient().get_metric_history(run.info.run_id, "val/loss")
    assert [m.step for m in history] == [1, 2]
    assert main(["evaluate", "--placement", "random", "--seed", "3", "--json"]) == 0
    moved = json.loads(capsys.readouterr().out)
    assert moved["data"] == "test;placement=random:3"
    assert (
        moved["scores"]["dvse"]["gnss"] != mine and "true_pose_integration" not in moved["scores"]
    )
    assert main(["export", "--run", "latest"]) == 0
    out = capsys.readouterr().out
    assert "max |onnx - torch|" in out and "model_step.onnx: step of one second" in out
    logged = mlflow.get_run(run.info.run_id).data.metrics
    assert "test_placement-random-3/gnss_vel_mae_60s" in logged  # a group per selection
    assert "onnx/max_abs_diff_random" in logged and logged["onnx_step/max_abs_diff_speed"] <= 1e-4
    assert main(["train", "--set", "lr=-1"]) == 2
    assert "invalid training config: lr" in capsys.readouterr().err


@pytest.mark.slow
def test_evaluation_only_data_stays_out_of_training(tmp_path, capsys, monkeypatch, kitti_drives):
    """Real recordings ingested for evaluation only are in no split, and `dvse train`
    trains on the split the user made last, saying so (not on a new one of its own)."""
    monkeypatch.setenv("DVSE_WORKDIR", str(tmp_path / "ws"))
    assert main(["simulate", "--drivers", "4", "--hours", "0.06", "-q", "--json"]) == 0
    assert main(["ingest", "-q", "--json"]) == 0
    drives = [str(p) for p in kitti_drives]
    assert main(["ingest", "--evaluation-only", "--published", "-q", "--json", *drives]) == 0
    capsys.readouterr()
    assert main(["splits", "--seed", "21", "--json"]) == 0
    digest = json.loads(capsys.readouterr().out)["digest"]
    held = "SELECT count(*) FROM trajectories WHERE evaluation_only AND source_format = 'kitti'"
    in_split = (
        "SELECT count(*) FROM splits s JOIN trajectories t USING (trajectory_id) "
        "WHERE t.source_format = 'kitti'"
    )
    windows = "SELECT count(*) FROM windows(10) WHERE evaluation_only"
    sql = f"SELECT ({held}) AS held, ({windows}) AS windows, ({in_split}) AS split"
    assert main(["query", sql, "--format", "json"]) == 0
    counts = json.loads(capsys.readouterr().out)[0]
    assert counts["held"] >= 1 and counts["windows"] > 0 and counts["split"] == 0
    small = ["--set", "model.noise.gru_hidden=[8]", "--set", "model.mtn.channels=8"]
    assert main(["train", "--epochs", "1", "-q", *small]) == 0
    out = capsys.readouterr().out
    assert f"data: split trajectory seed 21 {digest[:16]} (the latest `dvse splits`)" in out
    (run,) = (tmp_path / "ws" / "runs").iterdir()
    assert json.loads((run / "config.json").read_text())["dataset_digest"] == digest
    assert main(["train", "--digest", digest[:10], "--split-seed", "3"]) == 2


@pytest.mark.slow
def test_training_only_drives_are_trained_on_and_never_scored(
    tmp_path, capsys, monkeypatch, kitti_drives
):
    """Real labelled drives ingested `--training-only` land in train in every split, none
    in validation or test, and a training counts their windows twice (REAL_REPEAT)."""
    from model.train import REAL_REPEAT

    monkeypatch.setenv("DVSE_WORKDIR", str(tmp_path / "ws"))
    drives = [str(p) for p in kitti_drives]
    assert main(["ingest", "--training-only", "--evaluation-only", "-q", *drives]) == 2
    assert "exclude each other" in capsys.readouterr().err
    assert main(["simulate", "--drivers", "4", "--hours", "0.06", "-q", "--json"]) == 0
    assert main(["ingest", "-q", "--json"]) == 0
    assert main(["ingest", "--training-only", "--published", "-q", "--json", *drives]) == 0
    capsys.readouterr()
    assert main(["splits", "--seed", "4", "--json"]) == 0
    capsys.readouterr()
    sql = (
        "SELECT s.split, count(*) AS n FROM splits s JOIN trajectories t USING (trajectory_id) "
        "WHERE t.training_only AND t.source_format = 'kitti' GROUP BY s.split"
    )
    assert main(["query", sql, "--format", "json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["split"] for r in rows] == ["train"] and rows[0]["n"] > 0
    small = ["--set", "model.noise.gru_hidden=[8]", "--set", "model.mtn.channels=8"]
    assert main(["train", "--epochs", "1", "-q", *small]) == 0
    (run,) = (tmp_path / "ws" / "runs").iterdir()
    meta = json.loads((run / "config.json").read_text())
    assert meta["n_train_real"] == REAL_REPEAT * rows[0]["n"] > 0


@pytest.mark.slow
def test_real_drives_are_split_apart_selected_on_and_finetuned_on(
    tmp_path, capsys, monkeypatch, kitti_drives, kitti_short_drives
):
    """Real drives ingested plainly are split apart from the simulated ones (some in
    validation), lend their training windows to the mix, are scored apart in validation,
    and a finetuning stage trains on them alone from the first stage's best weights."""
    from model.train import REAL_REPEAT

    monkeypatch.setenv("DVSE_WORKDIR", str(tmp_path / "ws"))
    assert main(["simulate", "--drivers", "4", "--hours", "0.06", "-q", "--json"]) == 0
    assert main(["ingest", "-q", "--json"]) == 0
    drives = map(str, [*kitti_drives, *kitti_short_drives])  # four of them 30 s or more
    assert main(["ingest", "--published", "-q", "--json", *drives]) == 0
    assert main(["splits", "--seed", "4", "--json"]) == 0
    capsys.readouterr()
    sql = (
        "SELECT s.split, count(DISTINCT trajectory_id) AS n FROM splits s "
        "JOIN trajectories t USING (trajectory_id) WHERE NOT t.simulated GROUP BY s.split"
    )
    assert main(["query", sql, "--format", "json"]) == 0
    real = {r["split"]: r["n"] for r in json.loads(capsys.readouterr().out)}
    assert real == {"train": 2, "val": 1, "test": 1}, real
    small = ["--set", "model.noise.gru_hidden=[8]", "--set", "model.mtn.channels=8"]
    tune = ["--set", "finetune.epochs=2", "--set", "real_repeat=0"]
    assert main(["train", "--epochs", "1", "-q", *small, *tune]) == 0
    (run,) = (tmp_path / "ws" / "runs").iterdir()
    meta = json.loads((run / "config.json").read_text())
    assert meta["model"] == "dvse[sim_only][finetune]" and meta["n_train_real"] == 0
    assert meta["n_val_real"] > 0
    history = json.loads((run / "history.json").read_text())
    assert [m["epoch"] for m in history] == [1, 2, 3]
    assert [m.get("stage") for m in history] == [None, 2, 2]
    assert all(m["val_select"] == m["val_real_loss"] for m in history[1:])
    assert (run / "checkpoints" / "pretrain" / "best.pt").exists()
    assert (run / "checkpoints" / "best.pt").exists()
    assert REAL_REPEAT > 0


def test_a_second_key_in_one_workspace_is_refused(tmp_path, capsys, monkeypatch):
    """With DVSE_SECRET, then without it (the workspace's own key): two pseudonyms for
    every driver unless the lake says no."""
    monkeypatch.setenv("DVSE_WORKDIR", str(tmp_path / "ws"))
    assert main(["simulate", "--drivers", "1", "--hours", "0.05", "-q", "--json"]) == 0
    monkeypatch.setenv("DVSE_SECRET", "an-operator-key-0123456789abcdef-0123")
    assert main(["ingest", "-q", "--json"]) == 0
    monkeypatch.delenv("DVSE_SECRET")
    capsys.readouterr()
    assert main(["ingest", "-q", "--json"]) == 2
    assert "pseudonymised with another key" in capsys.readouterr().err


def test_a_lake_an_older_reader_read_is_warned_of(
    tmp_path, capsys, caplog, monkeypatch, kitti_drives
):
    from tests.pipeline.ingest.test_reader_versions import as_read_before_versions

    monkeypatch.setenv("DVSE_WORKDIR", str(tmp_path / "ws"))
    drives = [str(d) for d in kitti_drives]
    assert main(["ingest", "--published", "-q", "--json", *drives]) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["counts"]["ingested"] >= 1 and first["stale_readers"] == []
    assert "reader version" not in caplog.text

    as_read_before_versions(tmp_path / "ws" / "lake")  # as KITTI was read before 2026-12-15
    assert main(["ingest", "-q", "--json", *drives]) == 0
    out = json.loads(capsys.readouterr().out)
    (stale,) = out["stale_readers"]
    assert stale["source_format"] == "kitti" and stale["read_with"] == 1
    assert stale["uploads"] == first["counts"]["ingested"]
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warned) == 1 and "kitti upload(s)" in warned[0] and "rebuild" in warned[0]
