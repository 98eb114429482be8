"""A driver's erasure: every row and shard of the driver gone from the lake, datasets and
splits, the other drivers' rows untouched, the old Parquet files deleted from storage,
and an audit record that names no one."""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest

from flows.cli import main


def _others(lake, tids, hashes):
    from pipeline.lake import ERASED_BY

    keys = {"trajectory_id": tids, "upload_hash": hashes}
    out = {}
    for table, column in ERASED_BY.items():
        rows = lake.read(table, columns=[column]).column(0).to_pylist()
        out[table] = sum(v not in keys[column] for v in rows)
    return out


def _files_holding(root, values):
    """Every Parquet data file under ``root`` that holds one of ``values`` in a column."""
    found = []
    for f in root.rglob("*.parquet"):
        t = pq.read_table(f)
        for name in ("upload_hash", "trajectory_id"):
            if name in t.column_names and set(t.column(name).to_pylist()) & values:
                found.append(f)
    return found


@pytest.fixture
def workspace(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("DVSE_WORKDIR", str(tmp_path / "ws"))
    assert main(["simulate", "--drivers", "4", "--hours", "0.06", "-q", "--json"]) == 0
    assert main(["ingest", "-q", "--json"]) == 0
    assert main(["splits", "--seed", "1", "--json"]) == 0
    assert main(["train", "--model", "physics", "-q"]) == 0
    assert main(["evaluate", "--data", "test"]) == 0  # window errors per trajectory
    capsys.readouterr()
    return tmp_path / "ws"


def test_erasing_a_driver_removes_every_row_shard_and_old_file_of_it_only(workspace, capsys):
    from pipeline.settings import load_settings

    settings = load_settings(workdir=workspace)
    lake = settings.open_lake()
    ((driver,),) = (
        lake.connect()
        .sql(
            "SELECT driver_pseudonym FROM trajectories t JOIN splits s USING (trajectory_id) "
            "WHERE s.split = 'test' LIMIT 1"
        )
        .fetchall()
    )
    tids, hashes, before = lake.driver_rows(driver)
    assert before["window_errors"] > 0 and before["splits"] > 0 and before["imu"] > 0
    others = _others(lake, tids, hashes)
    files = _files_holding(workspace / "lake", set(tids) | set(hashes))
    assert files
    assert main(["drivers", "show", driver, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["rows"] == before
    assert main(["drivers", "erase", driver, "--yes", "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert record["rows_removed"] == before
    assert set(record["rows_left"].values()) == {0}
    assert lake.driver_rows(driver)[2] == dict.fromkeys(before, 0)
    assert _others(lake, tids, hashes) == others  # every other driver's rows stay
    assert not any(f.exists() for f in files)  # the old files are gone from storage
    assert _files_holding(workspace / "lake", set(tids) | set(hashes)) == []
    shards = workspace / "datasets" / "rate50" / "seconds"
    assert not any((shards / t).exists() for t in tids) and any(shards.iterdir())
    (audit,) = (workspace / "erasures").iterdir()
    text = audit.read_text()
    assert driver not in text and not any(h in text for h in hashes + tids)
    assert json.loads(text)["rows_removed"] == before
    assert main(["drivers", "erase", driver, "--yes"]) == 2  # nothing of it left
    assert "no trajectory of this pseudonym" in capsys.readouterr().err
