"""Dataset splits: seeded, leak-proof assignments of windows to train/val/test, in SQL.

The assignment queries live in ``sql/`` (``windows.sql``, then ``splits_<kind>.sql``) and
run through DuckDB over the lake's catalog views. Each split is written to the lake's
``splits`` table under a content digest that names the dataset version: the SHA-256 of
its kind, seed, window length and every (trajectory, start, split) row, so the same seed
on the same lake gives the same digest, and any change of data or seed another.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import pyarrow as pa

from pipeline.errors import DvseError
from pipeline.lake import SQL_DIR, Lake, sql_parameters

KINDS = {
    "trajectory": ("splits_trajectory.sql", {}),
    "traditional": ("splits_traditional.sql", {}),
    "device": ("splits_grouped.sql", {"group": "device"}),
    "driver": ("splits_grouped.sql", {"group": "driver"}),
}


@dataclass(frozen=True)
class Split:
    kind: str
    seed: int
    window_s: int
    digest: str
    table: pa.Table  # trajectory_id, start_sec, split

    def counts(self) -> dict[str, int]:
        import pyarrow.compute as pc

        values = pc.value_counts(self.table.column("split")).to_pylist()
        return {v["values"]: v["counts"] for v in values}


def _params(sql: str, available: dict) -> dict:
    names = sql_parameters(sql)
    return {k: v for k, v in available.items() if k in names}


def assign(lake: Lake, kind: str, seed: int, window_s: int = 10) -> Split:
    """Assign every window of the lake's committed trajectories to a split."""
    if kind not in KINDS:
        raise DvseError(f"unknown split kind {kind!r}; expected one of {', '.join(KINDS)}")
    if window_s < 1:
        raise DvseError(f"window_s: {window_s}, expected at least 1 second")
    file, extra = KINDS[kind]
    con = lake.connect()
    con.execute("CREATE TEMP TABLE candidate_windows AS SELECT * FROM windows($w)", {"w": window_s})
    sql = (SQL_DIR / file).read_text()
    available = {"seed": seed, **extra}
    table = con.sql(sql, params=_params(sql, available)).to_arrow_table()
    table = table.sort_by([("trajectory_id", "ascending"), ("start_sec", "ascending")])
    table = pa.table(
        {
            "trajectory_id": table.column("trajectory_id").cast(pa.string()),
            "start_sec": table.column("start_sec").cast(pa.int32()),
            "split": table.column("split").cast(pa.string()),
        }
    )
    return Split(kind, seed, window_s, _digest(kind, seed, window_s, table), table)


def _digest(kind: str, seed: int, window_s: int, table: pa.Table) -> str:
    """SHA-256 of a canonical text form (CSV bytes are deterministic; buffers may pad)."""
    import io

    import pyarrow.csv as pacsv

    buf = io.BytesIO()
    pacsv.write_csv(table, buf)
    return hashlib.sha256(f"{kind}:{seed}:{window_s}\n".encode() + buf.getvalue()).hexdigest()


def write(lake: Lake, split: Split) -> str:
    """Store the split in the lake's ``splits`` table; returns its digest."""
    n = split.table.num_rows
    lake.write_split(
        split.kind,
        split.digest,
        {
            "digest": pa.array([split.digest] * n, pa.string()),
            "kind": pa.array([split.kind] * n, pa.string()),
            "seed": pa.array([split.seed] * n, pa.int64()),
            "window_s": pa.array([split.window_s] * n, pa.int32()),
            "trajectory_id": split.table.column("trajectory_id"),
            "start_sec": split.table.column("start_sec"),
            "split": split.table.column("split"),
        },
    )
    return split.digest
