"""Exactly once, on both backends (a local folder, an S3 server): kill -9 after every
commit of an ingestion, then rerun, gives the lake of one clean run; two or three
ingestions of the same inbox at once, and two of the same recordings in other bytes at
once, each leave the lake of one clean run."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT, lake_content
from tests.pipeline.ingest.conftest import SECRET, simulate

# one worker sets the module's workspace up once (`--dist loadgroup`): split over two,
# each would make its own
pytestmark = pytest.mark.xdist_group("exactly_once")

PER_COMMIT = 2  # uploads per commit: 4 uploads give 2 batches of 4 commits each


COPY, HIDDEN = "zz-copy", ".tmp-still-being-written"


@pytest.fixture(scope="module")
def inbox(tmp_path_factory):
    """4 uploads, a copy of one in other bytes (CRLF: its content is a duplicate, the
    copy sorted last), and an entry still being written (hidden: waiting)."""
    out = simulate(tmp_path_factory.mktemp("in"), "mixed", drivers=4, hours=0.03, seed=11)
    original = next(p for p in sorted(out.iterdir()) if p.is_dir())
    copy = shutil.copytree(original, out / COPY)
    for f in copy.rglob("*.csv"):
        f.write_bytes(f.read_bytes().replace(b"\n", b"\r\n"))
    shutil.copytree(original, out / HIDDEN)
    return out


def _env(backend) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DVSE_")}
    env |= backend.env() | {"DVSE_SECRET": SECRET.decode(), "PYTHONPATH": str(ROOT)}
    return env


def _run(backend, inbox: Path, kill_after: int = 0, per_commit: int = PER_COMMIT):
    cmd = [sys.executable, "-m", "tests.pipeline.ingest.kill_at", str(kill_after), str(inbox)]
    return subprocess.Popen(
        [*cmd, str(per_commit)],
        env=_env(backend),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def _clean(backend_type, inbox, tmp_path_factory):
    """The content of a lake the inbox was ingested into once, uninterrupted."""
    from pipeline.ingest import discover, ingest_uploads

    b = backend_type
    ingest_uploads(discover([inbox]), b.lake(), b.quarantine(), SECRET)
    return lake_content(b.lake())


@pytest.fixture
def clean(backend, inbox, tmp_path_factory):
    from tests.conftest import Backend

    other = (
        Backend("local", tmp_path_factory.mktemp("clean"))
        if backend.s3 is None
        else Backend("s3", tmp_path_factory.mktemp("clean"), backend.s3)
    )
    content = _clean(other, inbox, tmp_path_factory)
    assert content["uploads"][0] == 5 and content["imu"][0] > 0  # the copy's manifest too
    return content


@pytest.mark.slow
def test_kill_after_every_commit_then_rerun_equals_a_clean_run(backend, inbox, clean):
    """Each run is killed right after its first commit (so the next run starts from the
    state after one more commit of the whole ingestion), until a run has nothing left
    to commit; at every stop what the views show is complete."""
    from pipeline.lake import DATA_TABLES

    kills = 0
    while True:
        proc = _run(backend, inbox, kill_after=1)
        out, err = proc.communicate(timeout=300)
        if proc.returncode != -signal.SIGKILL:
            assert proc.returncode == 0, err.decode()[-2000:]
            statuses = json.loads(out)
            assert statuses.pop(HIDDEN) == "waiting"  # never read, never committed
            assert set(statuses.values()) == {"duplicate"}  # nothing was left
            break
        kills += 1
        lake = backend.lake()
        con = lake.connect()
        visible = con.sql("SELECT upload_hash, n_trajectories FROM uploads").fetchall()
        for h, n in visible:  # a committed upload has every table's rows
            got = con.sql(f"SELECT count(*) FROM trajectories WHERE upload_hash = '{h}'")
            assert got.fetchall()[0][0] == n
        for table in DATA_TABLES:
            shown = {h for (h,) in con.sql(f"SELECT DISTINCT upload_hash FROM {table}").fetchall()}
            assert shown <= {h for h, _ in visible}
        assert kills < 40, "the ingestion never finished"
    # 2 batches of (imu, gnss, trajectories, uploads), and the tables' creation before
    assert kills >= 8
    assert lake_content(backend.lake()) == clean


@pytest.mark.slow
@pytest.mark.parametrize("writers", [2, 3])
def test_ingestions_at_once_agree_with_a_clean_run(backend, inbox, clean, writers):
    procs = [_run(backend, inbox, per_commit=16) for _ in range(writers)]
    outs = [p.communicate(timeout=600) for p in procs]
    errs = [o[1].decode()[-3000:] for o in outs]
    assert all(p.returncode == 0 for p in procs), errs
    statuses = [json.loads(o[0].decode().strip().splitlines()[-1]) for o in outs]
    assert lake_content(backend.lake()) == clean, (statuses, errs)
    for name in statuses[0]:  # each upload ingested by exactly one of them
        got = sorted(s[name] for s in statuses)
        if name == HIDDEN:
            assert got == ["waiting"] * writers
        elif name == COPY:  # a copy of an upload each writer read first
            assert got == ["duplicate"] * writers, (statuses, errs)
        else:
            assert got == ["duplicate"] * (writers - 1) + ["ingested"], (name, statuses, errs)


def test_copies_of_one_recording_at_once_land_once(backend, inbox, tmp_path):
    """Two ingestions at once, of the same recordings in other bytes (CRLF line ends):
    each recording is ingested by one of them and a duplicate for the other, and the
    lake's data tables hold it once."""
    copies = tmp_path / "crlf"
    shutil.copytree(inbox, copies)
    for f in copies.rglob("*"):
        if f.is_file() and f.suffix in (".csv", ".txt"):
            f.write_bytes(f.read_bytes().replace(b"\n", b"\r\n"))
    procs = [_run(backend, inbox, per_commit=16), _run(backend, copies, per_commit=16)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1].decode()[-1500:] for o in outs]
    a, b = (json.loads(o[0]) for o in outs)
    assert sorted(a) == sorted(b)
    assert a.pop(HIDDEN) == b.pop(HIDDEN) == "waiting"
    assert a.pop(COPY) == b.pop(COPY) == "duplicate"  # each a copy of one its run read first
    for name in a:
        assert sorted([a[name], b[name]]) == ["duplicate", "ingested"], name
    lake = backend.lake()
    con = lake.connect()
    (n_uploads, n_ingested) = con.sql(
        "SELECT count(*), count(*) FILTER (WHERE status = 'ingested') FROM uploads"
    ).fetchall()[0]
    # the copy in `inbox` has the bytes of the CRLF original here: one upload, so 1 more
    assert (n_uploads, n_ingested) == (2 * len(a) + 1, len(a))
    # the data tables as stored: the ingested copies' rows only (a loser's were removed)
    for table in ("tracks", "imu", "gnss", "trajectories"):
        stored = con.sql(f"SELECT DISTINCT upload_hash FROM _raw_{table}").fetchall()
        ingested = con.sql("SELECT upload_hash FROM uploads WHERE status = 'ingested'")
        assert {h for (h,) in stored} <= {h for (h,) in ingested.fetchall()}
    assert lake.stray_rows() == {"waiting": {}, "not_ingested": {}}


def test_a_duplicate_committed_while_another_writer_appends_it_leaves_no_rows(
    backend, inbox, monkeypatch
):
    """Writer A has appended an upload's rows and not yet its manifest; writer B commits
    the same upload as a duplicate (of a copy earlier in its batch) and is killed before
    removing rows; A then finds the upload committed. The rows go once a manifest says
    duplicate: A removes what it appended, and optimize what B left."""
    from pipeline.ingest import discover, prepare
    from pipeline.lake import DATA_TABLES, UPLOAD_TABLES, Lake, UploadRows

    a, b = backend.lake(), backend.lake()
    prepared = [prepare(u, a, backend.quarantine(), SECRET) for u in discover([inbox])]
    landing = [p for p in prepared if p.rows is not None and "trajectories" in p.rows.tables]
    p, q = [p for p in landing if p.rows.tables["trajectories"].num_rows][:2]
    h = p.rows.upload_hash
    for table in UPLOAD_TABLES:  # A's data phase
        if table in p.rows.tables:
            a._append_once(table, {h: p.rows.tables[table]})
    monkeypatch.setattr(Lake, "_remove_rows", lambda self, days: None)  # B is killed there
    dup = {**p.rows.manifest, "status": "duplicate", "n_trajectories": 0, "n_seconds": 0}
    assert b.commit_uploads([UploadRows(h, dup)])[h].status == "duplicate"
    stray = b.stray_rows()
    assert stray["not_ingested"] == {t: [h] for t in DATA_TABLES}
    monkeypatch.undo()
    assert a.commit_uploads([p.rows])[h].status == "duplicate"  # B's manifest stands
    assert a.stray_rows() == {"waiting": {}, "not_ingested": {}}  # A removed them
    # the same, with optimize as the one to remove what a killed run left
    k = q.rows.upload_hash
    for table in UPLOAD_TABLES:
        if table in q.rows.tables:
            a._append_once(table, {k: q.rows.tables[table]})
    monkeypatch.setattr(Lake, "_remove_rows", lambda self, days: None)
    dup = {**q.rows.manifest, "status": "duplicate", "n_trajectories": 0, "n_seconds": 0}
    b.commit_uploads([UploadRows(k, dup)])
    monkeypatch.undo()
    assert b.stray_rows()["not_ingested"]
    b.optimize()
    assert b.stray_rows() == {"waiting": {}, "not_ingested": {}}
    con = b.connect()
    assert con.sql("SELECT count(*) FROM _raw_imu").fetchall() == [(0,)]
