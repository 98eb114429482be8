"""Prefect flows under one session-scoped test harness: retries, Dask, champion/challenger."""

from __future__ import annotations

import shutil

import pytest

from flows.registry import decide

# one worker runs them all (the README's `--dist loadgroup`): one Prefect test server and
# one Dask cluster, where two workers would each start theirs (~25 s each)
pytestmark = pytest.mark.xdist_group("prefect")


def _settings(workdir, monkeypatch, **env):
    from pipeline.settings import load_settings

    for k, v in env.items():
        monkeypatch.setenv(k, v)
    return load_settings(workdir=workdir)


def _uploads(fleet, inbox):
    shutil.copytree(fleet, inbox)
    from pipeline.ingest import discover

    return discover([inbox])


@pytest.mark.slow
def test_ingest_flow_retries_a_task_that_fails_once(prefect_harness, fleet, tmp_path, monkeypatch):
    import pipeline.ingest as ingest_module
    from flows.orchestration import run_flow

    uploads = _uploads(fleet, tmp_path / "w" / "inbox")
    real = ingest_module.ingest_path
    calls = []

    def flaky(path, *args, **kwargs):
        calls.append(path.name)
        if len(calls) == 1:
            raise OSError("disk hiccup")  # transient: the task must be retried
        return real(path, *args, **kwargs)

    monkeypatch.setattr(ingest_module, "ingest_path", flaky)
    settings = _settings(
        tmp_path / "w",
        monkeypatch,
        DVSE_ORCHESTRATION__RETRY_DELAY_S="0",
        DVSE_ORCHESTRATION__MAX_WORKERS="2",
    )
    out = run_flow("ingest", settings, workdir=str(tmp_path / "w"))
    assert out == {
        "uploads": len(uploads),
        "ingested": len(uploads),
        "duplicate": 0,
        "quarantined": 0,
        "waiting": 0,
        "failed": 0,
        "skipped": 0,
    }
    assert len(calls) == len(uploads) + 1  # one retry
    # the inbox is drained: decided entries move to ingested/inbox/, the next scan reads
    # nothing again
    inbox = tmp_path / "w" / "inbox"
    assert list(inbox.iterdir()) == []
    kept = sorted(p.name for p in (tmp_path / "w" / "ingested" / "inbox").iterdir())
    assert kept == sorted(p.name for p in fleet.iterdir())  # side files too
    assert run_flow("ingest", settings, workdir=str(tmp_path / "w"))["uploads"] == 0
    _uploads(fleet, tmp_path / "w" / "inbox2")
    shutil.rmtree(inbox)
    (tmp_path / "w" / "inbox2").rename(inbox)  # the same drives dropped again
    again = run_flow("ingest", settings, workdir=str(tmp_path / "w"))
    assert again["duplicate"] == len(uploads) and again["ingested"] == 0


@pytest.mark.slow
def test_ingest_flow_fails_after_its_retries_but_ingests_the_rest(
    prefect_harness, fleet, tmp_path, monkeypatch
):
    import pipeline.ingest as ingest_module
    from flows.orchestration import run_flow
    from pipeline.lake import Lake

    uploads = _uploads(fleet, tmp_path / "w" / "inbox")
    real = ingest_module.ingest_path
    broken = uploads[0].name

    def failing(path, *args, **kwargs):
        if path.name == broken:
            raise OSError("disk gone")
        return real(path, *args, **kwargs)

    monkeypatch.setattr(ingest_module, "ingest_path", failing)
    settings = _settings(tmp_path / "w", monkeypatch, DVSE_ORCHESTRATION__RETRY_DELAY_S="0")
    with pytest.raises(RuntimeError, match=r"1 of \d+ uploads failed after retries"):
        run_flow("ingest", settings, workdir=str(tmp_path / "w"))
    con = Lake(settings.workspace.lake).connect()
    assert con.sql("SELECT count(*) FROM uploads").fetchall()[0][0] == len(uploads) - 1


@pytest.mark.slow
def test_ingest_flow_on_a_local_dask_cluster(prefect_harness, fleet, tmp_path, monkeypatch):
    from flows.orchestration import run_flow, task_runner

    uploads = _uploads(fleet, tmp_path / "w" / "inbox")
    settings = _settings(
        tmp_path / "w",
        monkeypatch,
        DVSE_ORCHESTRATION__TASK_RUNNER="dask",
        DVSE_ORCHESTRATION__MAX_WORKERS="2",
    )
    assert type(task_runner(settings)).__name__ == "DaskTaskRunner"
    out = run_flow("ingest", settings, workdir=str(tmp_path / "w"))
    assert out["ingested"] == len(uploads)
    from pipeline.lake import Lake

    con = Lake(settings.workspace.lake).connect()
    assert con.sql("SELECT count(*) FROM uploads").fetchall()[0][0] == len(uploads)


@pytest.mark.slow
def test_service_uploads_fan_out_on_a_dask_cluster_of_two_processes(
    prefect_harness, dask_address, fleet, tmp_path, monkeypatch
):
    """Uploads completed through the service with no trigger (lost, say): the scheduled
    ingest finds them in the queue and maps them over a LocalCluster of 2 processes."""
    from flows.orchestration import run_flow
    from flows.upload_service.app import Running, free_port
    from flows.upload_service.client import Phone
    from flows.upload_service.ingestion import open_registry
    from pipeline.lake import Lake

    port = free_port()
    settings = _settings(
        tmp_path / "w",
        monkeypatch,
        DVSE_ORCHESTRATION__TASK_RUNNER="dask",
        DVSE_ORCHESTRATION__DASK_ADDRESS=dask_address,
        DVSE_UPLOADS__TRIGGER="none",
        DVSE_UPLOADS__PUBLIC_URL=f"http://127.0.0.1:{port}",
    )
    token = open_registry(settings).add_device("drv_x", "dev_x", "dev-x")
    logs = sorted(fleet.glob("*_gnss_log_*.txt"))
    assert len(logs) >= 2
    with Running(settings, port=port) as svc:
        phone = Phone(svc.url, token)
        ids = [phone.upload(p) for p in logs]
        import os

        import flows.orchestration as orchestration

        rows = []
        real = orchestration.create_table_artifact

        def keep(**kw):
            rows.extend(kw["table"])
            return real(**kw)

        monkeypatch.setattr(orchestration, "create_table_artifact", keep)
        out = run_flow("ingest", settings, workdir=str(tmp_path / "w"))
        assert out["ingested"] == len(ids) and out["uploads"] == len(ids)
        # each upload ingested in a Dask worker process, not in this one
        assert all(r["process"] != os.getpid() for r in rows) and len(rows) == len(ids)
        assert {phone.status(i)["status"] for i in ids} == {"ingested"}
        phone.close()
    con = Lake(settings.workspace.lake).connect()
    assert con.sql("SELECT count(*) FROM uploads").fetchall()[0][0] == len(ids)
    drivers = con.sql("SELECT DISTINCT driver_pseudonym FROM trajectories").fetchall()
    assert drivers == [("drv_x",)]


@pytest.mark.slow
def test_training_and_benchmark_entries_run_on_dask_worker_processes(
    prefect_harness, dask_address, fleet, tmp_path, monkeypatch
):
    """The train flow's training and the benchmark flow's entries are tasks: on a
    cluster of 2 worker processes everything they hand over (settings, the lake, the
    entry's runner) crosses to a worker process and back."""
    from flows.orchestration import run_flow
    from pipeline.lake import Lake

    w = str(tmp_path / "w")
    _uploads(fleet, tmp_path / "w" / "inbox")
    settings = _settings(
        tmp_path / "w",
        monkeypatch,
        DVSE_ORCHESTRATION__TASK_RUNNER="dask",
        DVSE_ORCHESTRATION__DASK_ADDRESS=dask_address,
    )
    run_flow("ingest", settings, workdir=w)
    run_flow("build-dataset", settings, workdir=w)
    run_id = run_flow("train", settings, overrides={"arch": "physics"}, workdir=w)
    assert (settings.workspace.runs / run_id).is_dir()
    bench = run_flow(
        "benchmark", settings, suites=["accuracy"], entries=["physics"], epochs=1, workdir=w
    )
    report = settings.workspace.benchmarks / bench
    assert report.is_dir() and any(report.iterdir())
    con = Lake(settings.workspace.lake).connect()
    runs = con.sql("SELECT count(DISTINCT run_id) FROM results").fetchall()[0][0]
    assert runs >= 1


@pytest.mark.slow
def test_nightly_keeps_the_champion_when_the_challenger_is_worse(
    prefect_harness, fleet, tmp_path, monkeypatch
):
    from flows import registry
    from flows.orchestration import run_flow

    w = str(tmp_path / "w")
    _uploads(fleet, tmp_path / "w" / "inbox")
    settings = _settings(tmp_path / "w", monkeypatch)
    run_flow("ingest", settings, workdir=w)
    # the champion: the physics baseline (no training: the test stays fast and its
    # quality does not hang on a few epochs)
    first = run_flow("nightly", settings, overrides={"arch": "physics"}, workdir=w)
    assert first["promoted"] and "no champion yet" in first["reason"]
    assert registry.champion(settings) == (first["version"], first["run"])
    # the challenger: plain integration of the phone's y axis (no calibration, no MTN, no
    # noise network)
    worse = {"model": {"use_mtn": False, "use_noise": False, "calibrate": False}}
    second = run_flow("nightly", settings, overrides=worse, workdir=w)
    assert not second["promoted"], second
    assert second["challenger"] > second["champion"]
    assert "keeping the champion" in second["reason"]
    assert registry.champion(settings) == (first["version"], first["run"])  # unchanged
    assert second["version"] != first["version"]  # the challenger is registered, not promoted
    from flows.registry import run_folder

    assert run_folder(settings, "champion").name == first["run"]


@pytest.mark.parametrize(
    ("challenger", "champion", "promote"),
    [(2.0, None, True), (2.0, 3.0, True), (3.0, 3.0, False), (4.0, 3.0, False), (None, 3.0, False)],
)
def test_decide(challenger, champion, promote):
    d = decide(challenger, champion, "vel_mae_60s")
    assert d.promote is promote and "vel_mae_60s" in d.reason
    if champion is not None and challenger is not None:  # the reason gives both scores
        assert f"{challenger:.3f}" in d.reason and f"{champion:.3f}" in d.reason


def test_serve_serves_ingest_every_15_minutes_and_nightly_at_2(tmp_path, monkeypatch):
    import prefect

    from flows.cli import main

    served = []
    monkeypatch.setattr(prefect, "serve", lambda *deployments: served.extend(deployments))
    assert main(["--workdir", str(tmp_path / "w"), "serve"]) == 0
    by_name = {d.name: d for d in served}
    assert set(by_name) == {"ingest", "nightly"}
    ingest, nightly = by_name["ingest"], by_name["nightly"]
    assert ingest.schedules[0].schedule.interval.total_seconds() == 900
    assert nightly.schedules[0].schedule.cron == "0 2 * * *"
    assert ingest.parameters == {"workdir": str(tmp_path / "w")}


def test_flow_command_refuses_unknown_parameters(tmp_path, capsys):
    from flows.cli import main

    assert main(["--workdir", str(tmp_path / "w"), "flow", "nightly", "--param", "foo=1"]) == 2
    assert "flow nightly takes split_seed, epochs, overrides, workdir" in capsys.readouterr().err
