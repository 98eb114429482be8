"""The lake's Delta tables: compaction keeps every row and readers' filters working,
vacuum ends time travel where the retention says, a split pins the versions it read, an
old or half-migrated lake is refused with what to do, and the quarantine keeps bytes on
object storage too."""

from __future__ import annotations

import json
import tarfile

import pytest

from pipeline.errors import ConfigError
from pipeline.ingest import Batching, discover, ingest_uploads
from pipeline.lake import Lake
from pipeline.splits import assign
from tests.conftest import lake_content
from tests.pipeline.ingest.conftest import SECRET


@pytest.fixture
def lake_of_small_commits(backend, small_inbox):
    """One commit per upload: a file per upload and table, as a busy crowd makes them."""
    lake = backend.lake()
    ingest_uploads(
        discover([small_inbox]), lake, backend.quarantine(), SECRET, batching=Batching(1)
    )
    return lake


def test_optimize_compacts_keeps_every_row_and_filters_still_work(lake_of_small_commits):
    lake = lake_of_small_commits
    before = lake_content(lake)
    files = {t: lake.files(t).num_rows for t in ("uploads", "trajectories", "gnss")}
    assert files["uploads"] >= 3
    tid = lake.connect().sql("SELECT min(trajectory_id) FROM trajectories").fetchall()[0][0]
    query = f"SELECT count(*), sum(sec) FROM gnss WHERE trajectory_id = '{tid}'"
    expected = lake.connect().sql(query).fetchall()
    reports = {r["table"]: r for r in lake.optimize()}
    assert reports["uploads"]["files_after"] == 1 < files["uploads"]
    # imu and gnss: one file per day (partition) that had several
    assert reports["gnss"]["files_after"] <= reports["gnss"]["files_before"]
    assert lake_content(lake) == before
    assert lake.connect().sql(query).fetchall() == expected  # filters on rewritten files
    import pyarrow.compute as pc

    assert lake.read("imu", pc.field("trajectory_id") == tid).num_rows > 0
    again = lake.optimize()
    assert sum(r["files_removed"] for r in again) == 0  # packed: nothing to do


def test_time_travel_reads_an_old_version_until_vacuum_removes_it(lake_of_small_commits):
    lake = lake_of_small_commits
    then = lake.versions()
    old = lake_content(lake.at(then))
    lake.optimize()
    assert lake.versions()["uploads"] > then["uploads"]
    assert lake_content(lake.at(then)) == old  # the files optimize replaced are still there
    assert sum(r["files_deleted"] for r in lake.vacuum(retention_hours=168)) == 0
    gone = lake.vacuum(retention_hours=0)
    assert sum(r["files_deleted"] for r in gone) > 0
    assert lake_content(lake) == old  # the current version reads the same rows
    with pytest.raises(Exception, match=r"(?i)not found|no such file|does not exist"):
        lake_content(Lake(lake.store).at(then))


def test_a_split_pins_the_versions_it_read(backend, small_inbox, tmp_path):
    """A split made now, and the same split made again from its recorded versions after
    new uploads arrived, are the same split: time travel reproduces a test set."""
    lake = backend.lake()
    uploads = discover([small_inbox])
    ingest_uploads(uploads[:2], lake, backend.quarantine(), SECRET)
    first = assign(lake, "trajectory", seed=0)
    assert set(first.versions) == {"uploads", "trajectories", "gnss"}
    ingest_uploads(uploads[2:], lake, backend.quarantine(), SECRET)
    now = assign(lake, "trajectory", seed=0)
    assert now.digest != first.digest  # more drives, other windows
    pinned = lake.at({**lake.versions(), **first.versions})
    assert assign(pinned, "trajectory", seed=0).digest == first.digest


def test_evaluations_record_their_splits_lake_versions(full_lake):
    from model.runs import split_facts

    digest = full_lake.latest_split()["digest"]
    kind, versions = split_facts(full_lake, digest)
    assert kind == "trajectory" and set(json.loads(versions)) == {"uploads", "trajectories", "gnss"}
    assert split_facts(full_lake, "0" * 64) == ("", None)


def test_an_old_layout_and_a_half_migrated_lake_are_refused_saying_what_to_do(tmp_path):
    old = tmp_path / "lake"
    old.mkdir()
    (old / "_meta.json").write_text(json.dumps({"schema_version": 1}))
    with pytest.raises(ConfigError, match=r"old layout.*dvse lake migrate"):
        Lake(old).init()
    (old / "_meta.json").unlink()
    (old / "_v1").mkdir()  # a migration that stopped half-way
    with pytest.raises(ConfigError, match=r"interrupted.*dvse lake migrate"):
        Lake(old).init()


def test_a_quarantined_upload_keeps_its_bytes_on_either_store(backend, tmp_path):
    bad = tmp_path / "trip_gnss_log.txt"
    bad.write_bytes(b"# GnssLogger, not really\n\x00\x01")
    (res,) = ingest_uploads([bad], backend.lake(), backend.quarantine(), SECRET)
    assert res.status == "quarantined"
    store = backend.quarantine()
    reason = json.loads(store.read_bytes(f"{res.upload_hash}/reason.json"))
    assert reason["reason_code"] == res.reason_code and reason["original"] == bad.name
    if store.local_path is not None:
        kept = store.local_path / res.upload_hash / "original" / bad.name
        assert kept.read_bytes() == bad.read_bytes()
    else:
        archive = tmp_path / "kept.tar"
        archive.write_bytes(store.read_bytes(f"{res.upload_hash}/original.tar"))
        with tarfile.open(archive) as tar:
            assert tar.extractfile(f"original/{bad.name}").read() == bad.read_bytes()
    # quarantined again: nothing is copied twice, nothing committed twice
    (again,) = ingest_uploads([bad], backend.lake(), backend.quarantine(), SECRET)
    assert again.status == "duplicate"


def test_the_lake_commands(lake_of_small_commits, backend, capsys, monkeypatch, tmp_path):
    """dvse lake status / optimize / vacuum on the settings' lake (either backend)."""
    from flows.cli import main

    for key, value in backend.env().items():
        monkeypatch.setenv(key, value)
    monkeypatch.setenv("DVSE_WORKDIR", str(tmp_path / "ws"))
    assert main(["lake", "status", "--json"]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["lake"] == backend.lake_uri
    assert status["waiting"] == {} and status["not_ingested"] == {}
    files = {t["table"]: t["files"] for t in status["tables"]}
    assert files["uploads"] >= 3
    assert main(["lake", "optimize", "--json", "--table", "uploads"]) == 0
    (report,) = json.loads(capsys.readouterr().out)
    assert report["files_before"] == files["uploads"] and report["files_after"] == 1
    assert main(["lake", "vacuum", "--dry-run", "--retention-hours", "0", "--json"]) == 0
    dry = {r["table"]: r["files_deleted"] for r in json.loads(capsys.readouterr().out)}
    assert dry["uploads"] == files["uploads"]  # the compacted ones; nothing deleted yet
    assert main(["lake", "status", "--json"]) == 0
    assert {t["table"]: t["files"] for t in json.loads(capsys.readouterr().out)["tables"]}[
        "uploads"
    ] == 1
    assert main(["lake", "vacuum", "--table", "nope"]) == 2
    assert "nope" in capsys.readouterr().err


def test_rows_from_before_the_origin_column_read_simulated_as_they_were_made(tmp_path):
    """`trajectories.simulated` came later: a row without it (NULL) reads as simulated
    where the simulator's drives were the only phone-frame ones with a ground truth."""
    from pipeline.lake import SCHEMAS, UploadRows, arrow_table

    lake = Lake(tmp_path / "lake").init()
    batch = []
    for i, (frame, truth) in enumerate([("phone", True), ("vehicle", True), ("phone", False)]):
        h = f"{i:064x}"
        row = {f.name: [None] for f in SCHEMAS["trajectories"]}
        row |= {"trajectory_id": [f"t{i}"], "upload_hash": [h], "day": ["2026-03-01"]}
        row |= {"frame": [frame], "has_truth": [truth]}
        del row["simulated"]
        manifest = {"upload_hash": h, "day": "2026-03-01", "status": "ingested"}
        batch.append(UploadRows(h, manifest, {"trajectories": arrow_table("trajectories", row)}))
    lake.commit_uploads(batch)
    stored = lake.read("trajectories", columns=["simulated"]).column(0).to_pylist()
    assert stored == [None] * 3
    got = lake.connect().sql("SELECT trajectory_id, simulated FROM trajectories ORDER BY 1")
    assert got.fetchall() == [("t0", True), ("t1", False), ("t2", False)]


def test_a_released_upload_lands_again_exactly_once_on_either_store(backend, small_inbox):
    from pipeline.lake import ERASED_BY, upload_app

    lake = backend.lake()
    first = ingest_uploads(discover([small_inbox]), lake, backend.quarantine(), SECRET)
    h = next(r.upload_hash for r in first if r.status == "ingested")
    tids, before = lake.upload_rows([h])
    assert before["imu"] and before["trajectories"] == len(tids)
    others = {t: lake.count(t) - before[t] for t in ERASED_BY}
    assert lake.release_uploads([h]) == (tids, before)
    assert not lake.committed(h) and lake.upload_rows([h])[1] == dict.fromkeys(before, 0)
    assert {t: lake.count(t) for t in ERASED_BY} == others
    versions = {t: lake.table(t).transaction_version(upload_app(h)) for t in ("uploads", "imu")}
    assert versions == {"uploads": 2, "imu": 2}  # released: even
    again = ingest_uploads(discover([small_inbox]), lake, backend.quarantine(), SECRET)
    assert {r.upload_hash: r.status for r in again} == {
        r.upload_hash: "ingested" if r.upload_hash == h else "duplicate" for r in first
    }
    assert lake.upload_rows([h])[1] == before  # the same rows, once
    assert lake.table("imu").transaction_version(upload_app(h)) == 3
    (twice,) = [
        r
        for r in ingest_uploads(discover([small_inbox]), lake, backend.quarantine(), SECRET)
        if r.upload_hash == h
    ]
    assert twice.status == "duplicate" and lake.upload_rows([h])[1] == before


def test_the_quarantine_restores_and_discards_a_kept_upload_on_either_store(backend, tmp_path):
    from pipeline import quarantine

    bad = tmp_path / "trip_gnss_log.txt"
    bad.write_bytes(b"# GnssLogger, not really\n\x00\x01")
    (res,) = ingest_uploads([bad], backend.lake(), backend.quarantine(), SECRET)
    store = backend.quarantine()
    assert quarantine.kept(store) == [res.upload_hash]
    out = tmp_path / "restored"
    out.mkdir()
    path = quarantine.restore(store, res.upload_hash, out)
    assert path.name == bad.name and path.read_bytes() == bad.read_bytes()
    assert sorted(p.name for p in out.iterdir()) == [bad.name]
    quarantine.rewrite_reason(store, res.upload_hash, "other", "gnss: other", None)
    assert quarantine.reason(store, res.upload_hash)["reason_code"] == "other"
    quarantine.discard(store, res.upload_hash)
    assert quarantine.kept(store) == [] and not store.exists(f"{res.upload_hash}/reason.json")


def test_a_filter_on_any_column_finds_what_a_full_read_finds_on_either_store(full_lake):
    """Filters on a boolean, a float, a partition value, a timestamp and a string, through
    pyarrow and through DuckDB, against the rows a full read holds (deltalake 1.7's own
    dataset pruned every file on a column without statistics: `labeled = true` found
    nothing)."""
    import datetime as dt

    import pyarrow.compute as pc

    lake = full_lake
    gnss = lake.read("gnss").to_pylist()
    day = gnss[0]["day"]
    cases = {
        ("gnss", "labeled"): (pc.field("labeled") == True, lambda r: r["labeled"] is True),  # noqa: E712
        ("gnss", "speed"): (pc.field("speed_mps") > 5, lambda r: (r["speed_mps"] or 0) > 5),
        ("gnss", "day"): (pc.field("day") == day, lambda r: r["day"] == day),
        ("trajectories", "flag"): (
            pc.field("evaluation_only") == False,  # noqa: E712
            lambda r: r["evaluation_only"] is False,
        ),
        ("results", "time"): (
            pc.field("evaluated_at") >= dt.datetime(2026, 12, 1, tzinfo=dt.UTC),
            lambda r: r["evaluated_at"] >= dt.datetime(2026, 12, 1, tzinfo=dt.UTC),
        ),
        ("results", "string"): (pc.field("model") == "dvse", lambda r: r["model"] == "dvse"),
    }
    for (table, what), (expr, keep) in cases.items():
        rows = gnss if table == "gnss" else lake.read(table).to_pylist()
        want = sum(map(keep, rows))
        assert want > 0, (table, what)
        assert lake.read(table, expr).num_rows == want, (table, what)
    con = lake.connect()
    ((labeled,),) = con.sql("SELECT count(*) FROM _raw_gnss WHERE labeled = true").fetchall()
    ((on_day,),) = con.sql(f"SELECT count(*) FROM gnss WHERE day = '{day}'").fetchall()
    assert labeled == sum(r["labeled"] is True for r in gnss)
    assert on_day == sum(r["day"] == day for r in gnss)


def test_a_table_version_is_opened_once_and_a_new_version_is_seen(backend, small_inbox, tmp_path):
    """Lake.dataset builds a table's dataset (every file's statistics) once per version:
    a second connect reuses it; a commit makes the next read see the new rows (before:
    rebuilt at every connect, 9 tables each time: 1.0 s a connect on a lake of 50 commits,
    0.34 s now)."""
    from tests.pipeline.lake.conftest import fill

    lake = backend.lake().init()
    first = lake.dataset("results")
    assert lake.dataset("results") is first  # the same version: built once
    rows = {
        "run_id": "r",
        "model": "m",
        "selection": "s",
        "metric": ["a", "b"],
        "value": [1.0, 2.0],
    }
    lake.write_results("r", "s", rows)
    again = lake.dataset("results")
    assert again is not first and again.count_rows() == 2
    assert lake.connect().sql("SELECT count(*) FROM results").fetchall() == [(2,)]
    fill(lake, backend.quarantine(), small_inbox, tmp_path)
    assert (
        lake.connect().sql("SELECT count(*) FROM gnss").fetchall()[0][0] == lake.count("gnss") > 0
    )


def test_rows_are_built_from_the_schema_and_a_wrong_column_is_refused():
    """pipeline.lake.arrow_table: one value stands for every row, values are cast to the
    schema's types, a column left out is NULL, and a name the schema lacks or columns of
    unequal length are refused (before: a misspelt column was a silent NULL one)."""
    import numpy as np
    import pyarrow as pa

    from pipeline.lake import SCHEMAS, arrow_table, numpy_dtype

    t = arrow_table("results", {"run_id": "r", "metric": ["a", "b"], "value": np.array([1, 2])})
    assert t.schema.field("value").type == pa.float64() and t.num_rows == 2
    assert t.column("run_id").to_pylist() == ["r", "r"]
    assert t.column("model").null_count == 2  # left out
    assert t.column_names == SCHEMAS["results"].names
    with pytest.raises(ValueError, match="no column \\['valeu'\\]"):
        arrow_table("results", {"metric": ["a"], "valeu": [1.0]})
    with pytest.raises(ValueError, match="different lengths"):
        arrow_table("results", {"metric": ["a", "b"], "value": [1.0]})
    assert numpy_dtype("imu", "x") == np.float32 and numpy_dtype("imu", "t_ns") == np.int64
