"""Exactly once: kill -9 mid-ingestion and rerun gives the clean run's lake; two processes
at once do not corrupt each other."""

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import ROOT
from tests.pipeline.ingest.conftest import SECRET, simulate


def _lake_digest(lake: Path) -> dict[str, str]:
    """Committed content only: manifests and the files of committed uploads."""
    committed = {p.stem for p in (lake / "uploads").glob("day=*/*.parquet")}
    out = {}
    for p in sorted(lake.rglob("*.parquet")):
        if p.stem in committed or p.name == "_schema.parquet":
            out[str(p.relative_to(lake))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _ingest_cmd(workdir: Path, inbox: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "flows.cli",
        "--workdir",
        str(workdir),
        "ingest",
        "-q",
        "--json",
        str(inbox),
    ]


def _env() -> dict:
    env = dict(os.environ)
    env["DVSE_SECRET"] = SECRET.decode()
    env["PYTHONPATH"] = str(ROOT)
    return env


@pytest.fixture(scope="module")
def inbox(tmp_path_factory):
    return simulate(tmp_path_factory.mktemp("in"), "mixed", drivers=6, hours=0.06, seed=11)


@pytest.fixture(scope="module")
def clean_lake(inbox, tmp_path_factory):
    work = tmp_path_factory.mktemp("clean")
    subprocess.run(
        _ingest_cmd(work, inbox), env=_env(), check=True, capture_output=True, timeout=600
    )
    digest = _lake_digest(work / "lake")
    assert len([k for k in digest if k.startswith("uploads/day=")]) == 6
    return digest


def test_kill_during_ingestion_then_rerun_equals_a_clean_run(inbox, clean_lake, tmp_path):
    work = tmp_path / "w"
    proc = subprocess.Popen(
        _ingest_cmd(work, inbox), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    manifests = work / "lake" / "uploads"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:  # kill after 2 of 6 commits
        if len(list(manifests.glob("day=*/*.parquet"))) >= 2:
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = _lake_digest(work / "lake")
    n_committed = len([k for k in partial if k.startswith("uploads/day=")])
    assert 2 <= n_committed < 6, "the kill came too late to test anything"
    # what is visible is complete: every committed upload has all its tables
    from pipeline.lake import Lake

    con = Lake(work / "lake").connect()
    assert con.sql("SELECT count(*) FROM uploads").fetchall()[0][0] == n_committed
    subprocess.run(
        _ingest_cmd(work, inbox), env=_env(), check=True, capture_output=True, timeout=600
    )
    assert _lake_digest(work / "lake") == clean_lake


def test_two_processes_at_once_agree_with_a_clean_run(inbox, clean_lake, tmp_path):
    work = tmp_path / "w"
    procs = [
        subprocess.Popen(
            _ingest_cmd(work, inbox), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-500:] for o in outs]
    assert _lake_digest(work / "lake") == clean_lake
    import json

    statuses = [r["status"] for o in outs for r in json.loads(o[0])["uploads"]]
    assert statuses.count("ingested") == 6 and statuses.count("duplicate") == 6
