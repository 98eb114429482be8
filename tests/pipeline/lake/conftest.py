"""A lake with a row in every table, on a local folder or an S3 server."""

from __future__ import annotations

import datetime as dt

import pytest

from pipeline.ingest import discover, ingest_uploads
from pipeline.lake import TABLES
from pipeline.splits import assign, write
from tests.pipeline.ingest.conftest import SECRET, simulate


def fill(lake, quarantine, inbox, tmp_path) -> None:
    """Ingest ``inbox`` and a broken upload, make a split, and write one evaluation's
    results and per-window errors."""
    bad = tmp_path / "bad"
    bad.mkdir(exist_ok=True)
    (bad / "broken_gnss_log.txt").write_bytes(b"# not a log\n")
    ingest_uploads(discover([inbox, bad / "broken_gnss_log.txt"]), lake, quarantine, SECRET)
    split = assign(lake, "trajectory", seed=0)
    digest = write(lake, split, latest=True)
    when = dt.datetime(2026, 12, 17, tzinfo=dt.UTC)
    lake.write_results(
        "run-1",
        "test",
        {
            "run_id": ["run-1"] * 2,
            "model": ["dvse", "constant_speed"],
            "selection": ["test"] * 2,
            "dataset_digest": [digest] * 2,
            "reference": ["gnss"] * 2,
            "metric": ["vel_mae_60s"] * 2,
            "value": [1.5, 2.5],
            "split_kind": ["trajectory"] * 2,
            "breakdown": ["all"] * 2,
            "group_value": [""] * 2,
            "evaluated_at": [when] * 2,
            "lake_versions": [None] * 2,
        },
    )
    (tid,) = [
        t
        for (t,) in lake.connect().sql("SELECT trajectory_id FROM trajectories LIMIT 1").fetchall()
    ]
    lake.write_window_errors(
        "run-1",
        "test",
        {
            "run_id": ["run-1"],
            "model": ["dvse"],
            "estimator": ["dvse"],
            "selection": ["test"],
            "dataset_digest": [digest],
            "reference": ["gnss"],
            "horizon_s": [60],
            "trajectory_id": [tid],
            "drive": ["u"],
            "start_sec": [30],
            "context_s": [30],
            "vel_err": [-0.5],
            "vel_abs_err": [1.5],
            "dist_err": [-30.0],
            "dist_abs_err": [30.0],
            "evaluated_at": [when],
        },
    )
    counts = {t: lake.count(t) for t in TABLES}
    assert all(counts.values()), counts


@pytest.fixture(scope="session")
def small_inbox(tmp_path_factory):
    # seed 7: every one of the three uploads keeps a trajectory past its privacy zones
    return simulate(tmp_path_factory.mktemp("lake-in"), "mixed", drivers=3, hours=0.05, seed=7)


@pytest.fixture
def full_lake(backend, small_inbox, tmp_path):
    lake = backend.lake()
    fill(lake, backend.quarantine(), small_inbox, tmp_path)
    return lake
