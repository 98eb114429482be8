"""``dvse lake migrate``: a lake of the old layout becomes Delta tables in place, with the
same rows (counts and content hashes checked), resumable after kill -9, idempotent, and
afterwards ingestion knows every upload and recording it knew before."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest

from flows.cli import main
from pipeline.ingest import discover, ingest_uploads
from pipeline.lake import Lake
from pipeline.lake_migrate import migrate, state
from tests.conftest import ROOT
from tests.pipeline.ingest.conftest import SECRET
from tests.pipeline.lake.v1_layout import write_v1_lake


@pytest.fixture
def old_lake(small_inbox, tmp_path):
    bad = tmp_path / "bad_gnss_log.txt"
    bad.write_bytes(b"# not a log\n")
    uploads = [bad, *discover([small_inbox])]  # the last: killed before its manifest
    root = tmp_path / "ws" / "lake"
    write_v1_lake(root, uploads, tmp_path / "ws" / "quarantine", SECRET, orphan=True)
    return root, uploads


def _view(lake, table, drop=()):
    con = lake.connect()
    cols = [c for c in con.sql(f"SELECT * FROM {table} LIMIT 0").columns if c not in drop]
    order = ", ".join(f'"{c}"' for c in cols)
    rows = con.sql(f"SELECT {order} FROM {table} ORDER BY {order}").fetchall()
    return [tuple(map(str, r)) for r in rows]  # NaN equals NaN as text


def test_migrate_keeps_every_row_and_ingestion_knows_what_it_knew(old_lake, tmp_path):
    root, uploads = old_lake
    assert state(root) == "old"
    report = migrate(root)
    assert report.ok, report.to_dict()
    checks = {t.table: t for t in report.tables}
    assert checks["imu"].left_out == 1  # the killed run's files stay behind, uncounted
    assert checks["uploads"].rows_new == len(uploads) - 1 and checks["splits"].rows_new > 0
    assert all(t.rows_old == t.rows_new and t.hash_old == t.hash_new for t in report.tables)
    assert state(root) == "migrated" and (root / "_v1" / "_migrated.json").is_file()
    lake = Lake(root).init()
    # the same rows as a lake into which the same uploads were ingested directly
    direct = Lake(tmp_path / "direct")
    ingest_uploads(uploads[:-1], direct, tmp_path / "q2", SECRET)
    for table in ("trajectories", "imu", "gnss", "quarantine"):
        assert _view(lake, table) == _view(direct, table), table
    assert _view(lake, "uploads", ["schema_version"]) == _view(
        direct, "uploads", ["schema_version"]
    )
    assert lake.latest_split()["kind"] == "trajectory"
    assert lake.connect().sql("SELECT value FROM results").fetchall() == [(1.25,)]
    # ingestion afterwards: what was ingested is a duplicate, the killed one lands now
    res = {
        r.path: r.status
        for r in ingest_uploads(uploads, lake, tmp_path / "ws" / "quarantine", SECRET)
    }
    assert [res[u] for u in uploads[:-1]] == ["duplicate"] * (len(uploads) - 1)
    assert res[uploads[-1]] == "ingested"
    again = migrate(root)  # idempotent: the report of the migration done
    assert again.already and again.ok


def test_a_killed_migration_completes_when_run_again(old_lake):
    root, _ = old_lake
    code = (
        "import os, signal, sys\n"
        "from pipeline import lake\n"
        "calls = [0]\n"
        "append = lake.Lake.append_migrated\n"
        "def counted(self, *a, **k):\n"
        "    append(self, *a, **k)\n"
        "    calls[0] += 1\n"
        "    if calls[0] == 3: os.kill(os.getpid(), signal.SIGKILL)\n"
        "lake.Lake.append_migrated = counted\n"
        "from pipeline.lake_migrate import migrate\n"
        "migrate(__import__('pathlib').Path(sys.argv[1]))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(root)],
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        timeout=300,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-1500:]
    assert state(root) == "interrupted"
    with pytest.raises(Exception, match="interrupted"):
        Lake(root).init()
    report = migrate(root)
    assert report.ok and not report.already, report.to_dict()


def _legacy_run(runs):
    """A run folder from before the window_errors table: its per-window errors in a
    Parquet file (the velocity error summed over the outage, absolute errors only)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    run = runs / "20261201-000000-abcdef"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"model": "dvse", "dataset_digest": "d" * 64}))
    (run / "results-test.json").write_text(json.dumps({"selection": "test"}))
    pq.write_table(
        pa.table(
            {
                "estimator": ["dvse", "constant_speed"],
                "reference": ["gnss"] * 2,
                "horizon_s": [60, 60],
                "trajectory_id": ["t1", "t1"],
                "drive": ["u1", "u1"],
                "start_sec": [30, 30],
                "context_s": [30, 30],
                "abs_err_sum": [90.0, 150.0],
                "dist_err": [40.0, 80.0],
            }
        ),
        run / "windows-test.parquet",
    )
    return run.name


def test_the_cli_says_to_migrate_then_migrates(old_lake, capsys, monkeypatch):
    root, _ = old_lake
    run_id = _legacy_run(root.parent / "runs")
    monkeypatch.setenv("DVSE_WORKDIR", str(root.parent))
    assert main(["query", "SELECT count(*) FROM uploads"]) == 2
    assert "dvse lake migrate" in capsys.readouterr().err
    assert main(["lake", "migrate", "--json", "-q"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] and {t["table"] for t in out["tables"] if t["equal"]} >= {"uploads", "imu"}
    assert out["window_errors_imported"] == 1
    rows = (
        Lake(root)
        .connect()
        .sql(
            "SELECT run_id, estimator, vel_abs_err, dist_abs_err, vel_err "
            "FROM window_errors ORDER BY 2"
        )
        .fetchall()
    )
    assert rows == [(run_id, "constant_speed", 2.5, 80.0, None), (run_id, "dvse", 1.5, 40.0, None)]
    assert main(["query", "SELECT count(*) AS n FROM uploads", "--format", "json"]) == 0
    assert json.loads(capsys.readouterr().out)[0]["n"] >= 3
    assert main(["lake", "migrate", "--remove-old", "-q"]) == 0
    assert not (root / "_v1").exists() and state(root) == "current"
