"""Ingestion decisions changed after the fact: uploads listed, shown, re-flagged (with
what that moves in a split) and removed (the same file can then land again, exactly
once); the quarantine re-read with today's readers (a retry killed midway completes);
a driver erased: every row and shard of it gone from the lake, datasets and splits,
the other drivers' rows untouched, the old Parquet files deleted from storage, and an
audit record that names no one."""

from __future__ import annotations

import json
import shutil

import pyarrow.parquet as pq
import pytest

from flows.cli import main
from pipeline.errors import Rejected

# one worker sets the module's workspace up once (`--dist loadgroup`): split over two,
# each would make its own
pytestmark = pytest.mark.xdist_group("decisions")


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


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A small workspace: simulated, ingested, split, a physics run evaluated (window
    errors per trajectory). Each test works on a copy."""
    ws = tmp_path_factory.mktemp("decisions") / "ws"
    mp = pytest.MonkeyPatch()
    mp.setenv("DVSE_WORKDIR", str(ws))
    try:
        assert main(["simulate", "--drivers", "4", "--hours", "0.06", "-q", "--json"]) == 0
        assert main(["ingest", "-q", "--json"]) == 0
        assert main(["splits", "--seed", "1", "--json"]) == 0
        assert main(["train", "--model", "physics", "-q"]) == 0
        assert main(["evaluate", "--data", "test"]) == 0
    finally:
        mp.undo()
    return ws


@pytest.fixture
def workspace(built, tmp_path, monkeypatch, capsys):
    ws = tmp_path / "ws"
    shutil.copytree(built, ws, symlinks=True)
    monkeypatch.setenv("DVSE_WORKDIR", str(ws))
    capsys.readouterr()
    return ws


def _lake(ws):
    from pipeline.settings import load_settings

    return load_settings(workdir=ws).open_lake()


def _json(capsys):
    return json.loads(capsys.readouterr().out)


def _train_upload(lake):
    ((h,),) = (
        lake.connect()
        .sql(
            "SELECT t.upload_hash FROM trajectories t JOIN splits s USING (trajectory_id) "
            "WHERE s.split = 'train' ORDER BY 1 LIMIT 1"
        )
        .fetchall()
    )
    return h


def test_uploads_are_listed_and_shown_with_their_windows_in_the_latest_split(workspace, capsys):
    lake = _lake(workspace)
    assert main(["uploads", "list", "--json"]) == 0
    rows = _json(capsys)
    held = lake.connect().sql("SELECT upload_hash, status FROM uploads").fetchall()
    assert sorted((r["upload_hash"], r["status"]) for r in rows) == sorted(held)
    assert main(["uploads", "list", "--status", "quarantined", "--json"]) == 0
    assert _json(capsys) == []
    h = _train_upload(lake)
    assert main(["uploads", "show", h[:10], "--json"]) == 0
    out = _json(capsys)
    assert out["upload"]["upload_hash"] == h and out["upload"]["status"] == "ingested"
    ((windows,),) = (
        lake.connect()
        .sql(
            "SELECT count(*) FROM splits JOIN trajectories USING (trajectory_id) "
            "WHERE upload_hash = $h AND split = 'train'",
            params={"h": h},
        )
        .fetchall()
    )
    assert sum(t["train_windows"] for t in out["trajectories"]) == windows > 0
    assert out["rows"]["imu"] > 0 and out["rows"]["trajectories"] == len(out["trajectories"])
    assert main(["uploads", "list"]) == 0  # the table: short hashes, the flags
    table = capsys.readouterr().out
    assert h[:12] in table and h[:13] not in table and "simulated" in table
    assert main(["uploads", "show", h[:10]]) == 0
    text = capsys.readouterr().out
    assert h in text and f"{windows}" in text and "rows per table" in text
    assert main(["uploads", "show", "abc"]) == 2  # too short a prefix
    assert main(["uploads", "show", "ffffffffff"]) == 2
    assert "no upload" in capsys.readouterr().err


def test_reflagging_an_upload_says_what_it_moves_in_a_split_and_is_undone_exactly(
    workspace, capsys
):
    import pyarrow.compute as pc

    lake = _lake(workspace)
    h = _train_upload(lake)
    assert main(["uploads", "set", h, "--evaluation-only", "--json"]) == 0
    out = _json(capsys)
    split = out["split"]
    assert out["trajectories_changed"] > 0
    assert split["upload_windows_before"].get("train", 0) > 0
    assert split["upload_windows_after"] == {}  # evaluation only: in no split
    assert split["digest_before"] != split["digest_after"]
    flags = lake.read("trajectories", pc.field("upload_hash") == h, ["evaluation_only"])
    assert set(flags.column(0).to_pylist()) == {True}
    assert main(["uploads", "set", h, "--evaluation-only", "--json"]) == 0
    assert _json(capsys)["trajectories_changed"] == 0  # nothing to change
    assert main(["uploads", "set", h, "--neither", "--json"]) == 0
    back = _json(capsys)["split"]
    assert back["digest_after"] == split["digest_before"]  # the same split as at first
    assert main(["uploads", "set", h, "--published"]) == 2
    assert "ingest the file again with --published" in capsys.readouterr().err


def test_a_removed_upload_leaves_every_table_and_lands_again_exactly_once(workspace, capsys):
    import pyarrow.compute as pc

    lake = _lake(workspace)
    h = _train_upload(lake)
    tids, before = lake.upload_rows([h])
    others = _others(lake, tids, [h])
    assert main(["uploads", "remove", h[:12], "--yes", "--json"]) == 0
    out = _json(capsys)
    assert out["rows_removed"] == before and set(out["rows_left"].values()) == {0}
    assert _others(lake, tids, [h]) == others
    assert not lake.committed(h)
    shards = workspace / "datasets" / "rate50" / "seconds"
    assert not any((shards / t).exists() for t in tids)
    # the same file, ingested again with the flag it should have had: it lands, once
    assert main(["ingest", "--evaluation-only", "-q", "--json"]) == 0
    results = _json(capsys)["uploads"]
    landed = [r for r in results if r["upload_hash"] == h]
    assert [r["status"] for r in landed] == ["ingested"]
    assert {r["status"] for r in results if r["upload_hash"] != h} == {"duplicate"}
    assert lake.upload_rows([h])[1] == {**before, "splits": 0, "window_errors": 0}
    flags = lake.read("trajectories", pc.field("upload_hash") == h, ["evaluation_only"])
    assert set(flags.column(0).to_pylist()) == {True}
    assert main(["ingest", "-q", "--json"]) == 0
    assert {r["status"] for r in _json(capsys)["uploads"]} == {"duplicate"}


def _quarantine_new_uploads(workspace, monkeypatch, capsys):
    """New uploads in the inbox, quarantined by a reader bug (patched in)."""

    def bug(rec, limits=None):
        raise Rejected("reader_bug", "accelerometer: a reader bug refused it")

    assert main(["simulate", "--drivers", "1", "--hours", "0.03", "--seed", "7", "-q"]) == 0
    capsys.readouterr()
    with monkeypatch.context() as m:
        m.setattr("pipeline.ingest.validate", bug)
        assert main(["ingest", "-q", "--json"]) == 0
    new = [r["upload_hash"] for r in _json(capsys)["uploads"] if r["status"] == "quarantined"]
    assert new
    return new


def test_a_quarantine_retry_lands_what_todays_readers_read_and_survives_a_kill(
    workspace, monkeypatch, capsys
):
    lake = _lake(workspace)
    new = _quarantine_new_uploads(workspace, monkeypatch, capsys)
    q = workspace / "quarantine"
    assert all((q / h / "reason.json").is_file() for h in new)
    assert main(["quarantine", "list", "--reason", "reader_bug", "--json"]) == 0
    assert sorted(r["upload_hash"] for r in _json(capsys)) == sorted(new)
    # a retry killed after releasing the first upload, before ingesting it
    import flows.decisions
    from pipeline.settings import load_settings

    def killed(*a, **k):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr("pipeline.ingest.ingest_path", killed)
        with pytest.raises(KeyboardInterrupt):
            flows.decisions.retry_quarantine(load_settings(workdir=workspace))
    assert sum(not lake.committed(h) for h in new) == 1  # released, its copy kept
    assert main(["quarantine", "list", "--json"]) == 0
    assert sorted(r["upload_hash"] for r in _json(capsys)) == sorted(new)
    assert main(["quarantine", "retry", "--reason", "reader_bug", "--json"]) == 0
    rows = _json(capsys)
    assert sorted(r["upload_hash"] for r in rows) == sorted(new)
    assert {r["now"] for r in rows} == {"ingested"} and all(r["trajectories"] for r in rows)
    assert not any((q / h).exists() for h in new)  # landed: out of the quarantine
    assert main(["quarantine", "list", "--json"]) == 0
    assert _json(capsys) == []
    status = dict(lake.connect().sql("SELECT upload_hash, status FROM uploads").fetchall())
    assert {status[h] for h in new} == {"ingested"}
    assert main(["quarantine", "retry", "--json"]) == 0
    assert _json(capsys) == []


def test_a_retry_refused_again_keeps_the_copy_with_its_new_reason(workspace, monkeypatch, capsys):
    new = _quarantine_new_uploads(workspace, monkeypatch, capsys)

    def other(rec, limits=None):
        raise Rejected("still_bad", "gyroscope: still refused")

    with monkeypatch.context() as m:
        m.setattr("pipeline.ingest.validate", other)
        assert main(["quarantine", "retry", "--json"]) == 0
    rows = _json(capsys)
    assert {(r["was"], r["now"], r["reason_code"]) for r in rows} == {
        ("reader_bug", "quarantined", "still_bad")
    }
    for h in new:
        reason = json.loads((workspace / "quarantine" / h / "reason.json").read_text())
        assert reason["reason_code"] == "still_bad"
        assert any((workspace / "quarantine" / h / "original").iterdir())
    assert main(["quarantine", "list", "--reason", "still_bad", "--json"]) == 0
    assert len(_json(capsys)) == len(new)


def test_erasing_a_driver_removes_every_row_shard_and_old_file_of_it_only(workspace, capsys):
    lake = _lake(workspace)
    ((driver,),) = (
        lake.connect()
        .sql(
            "SELECT driver_pseudonym FROM trajectories t JOIN splits s USING (trajectory_id) "
            "WHERE s.split = 'test' LIMIT 1"
        )
        .fetchall()
    )
    hashes = lake.driver_uploads(driver)
    tids, before = lake.upload_rows(hashes)
    assert before["window_errors"] > 0 and before["splits"] > 0 and before["imu"] > 0
    others = _others(lake, tids, hashes)
    files = _files_holding(workspace / "lake", set(tids) | set(hashes))
    assert files
    assert main(["drivers", "show", driver, "--json"]) == 0
    assert _json(capsys)["rows"] == before
    assert main(["drivers", "erase", driver, "--yes", "--json"]) == 0
    record = _json(capsys)
    assert record["rows_removed"] == before
    assert set(record["rows_left"].values()) == {0}
    assert lake.upload_rows(hashes)[1] == dict.fromkeys(before, 0)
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
    assert "no upload of this pseudonym" in capsys.readouterr().err
