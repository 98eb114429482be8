"""`dvse query` is read-only and reads nothing but the lake's committed rows."""

from __future__ import annotations

import hashlib

import pytest

from pipeline import query_sandbox
from pipeline.errors import DvseError
from tests.pipeline.ingest.conftest import Workspace, simulate


@pytest.fixture(scope="module")
def lake_ws(tmp_path_factory):
    root = tmp_path_factory.mktemp("sandbox")
    from pipeline.ingest import Provenance, discover, ingest_uploads
    from tests.pipeline.ingest.conftest import SECRET

    ws = Workspace(root / "ws")
    inbox = simulate(root / "inbox", "canonical", drivers=1, hours=0.1, seed=3)
    published = Provenance(published=True)  # short trips: keep them whole
    results = ingest_uploads(
        discover([inbox]), ws.lake, ws.quarantine, SECRET, provenance=published
    )
    assert all(r.status == "ingested" for r in results)
    (root / "ws" / "secret.key").write_text("do-not-read")
    return ws, root


def _files(root):
    return {
        p.relative_to(root): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _run(ws, sql):
    con = query_sandbox.connect(ws.lake)
    query_sandbox.check(con, sql)
    return con.sql(sql).fetchall()


@pytest.mark.parametrize(
    ("sql", "refused"),
    [
        (
            "COPY (SELECT 1 AS x) TO '{lake}/gnss' (FORMAT parquet, PARTITION_BY (x), OVERWRITE)",
            "COPY",
        ),
        ("COPY (SELECT 1 AS x) TO '{lake}/gnss/x.parquet'", "COPY"),
        ("SELECT 1; COPY (SELECT 1) TO '{lake}/y.csv'", "COPY"),
        ("CREATE TABLE t AS SELECT 1", "CREATE"),
        ("INSERT INTO uploads SELECT * FROM uploads", "INSERT"),
        ("ATTACH '{root}/x.db'", "ATTACH"),
        ("SET enable_external_access = true", "SET"),
        ("INSTALL httpfs", "LOAD statements are refused"),  # DuckDB: INSTALL is a LOAD
        ("LOAD httpfs", "LOAD"),
        ("PRAGMA version", "PRAGMA"),
        ("SELECT read_text('{root}/ws/secret.key')", "read_text"),
        ("SELECT * FROM read_text('{root}/ws/secret.key')", "read_text"),
        ("SELECT * FROM read_csv('{root}/inbox/x.csv')", "read_csv"),
        ("SELECT * FROM read_parquet('{lake}/gnss/**/*.parquet')", "read_parquet"),
        ("SELECT * FROM glob('{root}/*')", "glob"),
        ("SELECT * FROM query('SELECT 1')", "query"),
        ("SELECT * FROM '{lake}/gnss/x.parquet'", "names a file"),
        ("SELECT getenv('HOME')", "getenv"),
        ("SELECT * FROM _raw_imu", "a table as stored"),  # rows no manifest committed
        ('SELECT count(*) FROM "_RAW_uploads"', "a table as stored"),
        ("SELECT * FROM read_parquet('{lake}/imu/day=*/*.parquet')", "read_parquet"),
        (
            "WITH a AS (SELECT * FROM read_blob('{root}/ws/secret.key')) SELECT * FROM a",
            "read_blob",
        ),
    ],
)
def test_every_write_and_every_read_outside_the_lake_is_refused(lake_ws, sql, refused):
    ws, root = lake_ws
    before = _files(root)
    with pytest.raises(DvseError, match=refused):
        _run(ws, sql.format(lake=ws.lake.root, root=root))
    assert _files(root) == before


def test_the_connection_itself_reads_nothing_outside_and_stays_locked(lake_ws):
    import duckdb

    ws, root = lake_ws
    con = query_sandbox.connect(ws.lake)
    with pytest.raises(duckdb.PermissionException):
        con.sql(f"SELECT * FROM read_text('{root}/ws/secret.key')").fetchall()
    with pytest.raises(duckdb.Error, match="configuration"):
        con.execute("SET enable_external_access = true")


def test_analysts_queries_still_run(lake_ws):
    ws, _ = lake_ws
    n = _run(ws, "SELECT count(*) FROM trajectories")[0][0]
    assert n >= 1
    assert _run(ws, "WITH t AS (SELECT * FROM windows(10)) SELECT count(*) > 0 FROM t") == [(True,)]
    assert _run(ws, "SELECT count(*) FROM range(3)") == [(3,)]
    assert _run(ws, "EXPLAIN SELECT * FROM gnss")
