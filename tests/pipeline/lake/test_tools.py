"""The analysts' own tools read every table of the lake, outside the platform: deltalake to
pandas, and polars, each in a process that imports nothing of the repository (the
snippets of docs/lake.md), on a local lake and on an S3 one."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from pipeline.lake import TABLES

READER = r"""
import json, sys
import polars as pl
from deltalake import DeltaTable

root, options = sys.argv[1], json.loads(sys.argv[2]) or None
out = {}
for table in sys.argv[3:]:
    uri = f"{root}/{table}"
    df = DeltaTable(uri, storage_options=options).to_pandas(engine="datafusion")
    pl_df = pl.read_delta(uri, storage_options=options)
    out[table] = [len(df), pl_df.height, sorted(df.columns) == sorted(pl_df.columns)]
print(json.dumps(out))
"""


def test_pandas_and_polars_read_every_table(full_lake, tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    options = full_lake.store.delta_options()
    proc = subprocess.run(
        [sys.executable, "-c", READER, full_lake.uri, json.dumps(options), *TABLES],
        env=env,
        cwd=tmp_path,  # nothing of the repository on the path
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    got = json.loads(proc.stdout)
    for table in TABLES:
        n = full_lake.count(table)
        assert n > 0 and got[table] == [n, n, True], table


def test_duckdb_reads_the_tables_through_their_arrow_datasets(full_lake):
    """What `dvse query` does, as an analyst would in a notebook (no DuckDB extension)."""
    import duckdb
    from deltalake import DeltaTable

    con = duckdb.connect()
    uploads = DeltaTable(
        full_lake.table_uri("uploads"), storage_options=full_lake.store.delta_options()
    )
    con.register("uploads", uploads.to_pyarrow_dataset())
    rows = dict(con.sql("SELECT status, count(*) FROM uploads GROUP BY 1").fetchall())
    assert rows["quarantined"] == 1 and rows["ingested"] >= 3
