"""Dataset splits: seeded, leak-proof assignments of windows to train/val/test, in SQL.

The assignment queries live in ``sql/`` (``windows.sql``, then ``splits_<kind>.sql``) and
run through DuckDB over the lake's catalog views. Each split is written to the lake's
``splits`` table under a content digest that names the dataset version: the SHA-256 of
its kind, seed, window length and every (trajectory, start, split) row, so the same seed
on the same lake gives the same digest, and any change of data or seed another. A split
also records the Delta version of each table it read (``lake_versions``): the lake can be
read as it was then (``Lake.at``), and every evaluation on the split carries them.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

import pyarrow as pa

from pipeline.constants import WINDOW_S
from pipeline.errors import BadValue, DvseError
from pipeline.lake import Lake
from pipeline.queries import sql_parameters, sql_text

KINDS = {
    "trajectory": ("splits_trajectory", {}),
    "traditional": ("splits_traditional", {}),
    "device": ("splits_grouped", {"group": "device"}),
    "driver": ("splits_grouped", {"group": "driver"}),
}


@dataclass(frozen=True)
class Split:
    kind: str
    seed: int
    window_s: int
    digest: str
    table: pa.Table  # trajectory_id, start_sec, split
    versions: dict[str, int] = field(default_factory=dict)  # the lake's tables it read

    def counts(self) -> dict[str, int]:
        import pyarrow.compute as pc

        values = pc.value_counts(self.table.column("split")).to_pylist()
        return {v["values"]: v["counts"] for v in values}


def _params(sql: str, available: dict) -> dict:
    names = sql_parameters(sql)
    return {k: v for k, v in available.items() if k in names}


def assign(lake: Lake, kind: str, seed: int, window_s: int = WINDOW_S) -> Split:
    """Assign every window of the lake's committed trajectories to a split."""
    if kind not in KINDS:
        raise BadValue(f"unknown split kind {kind!r}; expected one of {', '.join(KINDS)}")
    if window_s < 1:
        raise BadValue(f"window_s: {window_s}, expected at least 1 second")
    query, extra = KINDS[kind]
    lake = lake.at()  # every query below reads the same versions
    con = lake.connect()
    con.execute(sql_text("candidate_windows"), {"window_s": window_s})
    sql = sql_text(query)
    available = {"seed": seed, **extra}
    cols = ["trajectory_id", "start_sec", "split"]
    assigned = con.sql(sql, params=_params(sql, available)).to_arrow_table().select(cols)
    training_only = sql_text("training_only_windows")
    always_train = con.sql(training_only, params={"window_s": window_s}).to_arrow_table()
    table = pa.concat_tables([assigned, always_train.select(cols).cast(assigned.schema)])
    table = table.sort_by([("trajectory_id", "ascending"), ("start_sec", "ascending")])
    table = pa.table(
        {
            "trajectory_id": table.column("trajectory_id").cast(pa.string()),
            "start_sec": table.column("start_sec").cast(pa.int32()),
            "split": table.column("split").cast(pa.string()),
        }
    )
    read = lake.versions(("uploads", "trajectories", "gnss"))
    return Split(kind, seed, window_s, _digest(kind, seed, window_s, table), table, read)


def _digest(kind: str, seed: int, window_s: int, table: pa.Table) -> str:
    """SHA-256 of a canonical text form (CSV bytes are deterministic; buffers may pad)."""
    import io

    import pyarrow.csv as pacsv

    buf = io.BytesIO()
    pacsv.write_csv(table, buf)
    return hashlib.sha256(f"{kind}:{seed}:{window_s}\n".encode() + buf.getvalue()).hexdigest()


def write(lake: Lake, split: Split, latest: bool = False) -> str:
    """Store the split in the lake's ``splits`` table; returns its digest. With
    ``latest`` (``dvse splits``), it also becomes the split ``dvse train`` uses by default."""
    n = split.table.num_rows
    lake.write_split(
        split.digest,
        pa.table(
            {
                "digest": pa.repeat(pa.scalar(split.digest), n),
                "kind": pa.repeat(pa.scalar(split.kind), n),
                "seed": pa.repeat(pa.scalar(split.seed, pa.int64()), n),
                "window_s": pa.repeat(pa.scalar(split.window_s, pa.int32()), n),
                "trajectory_id": split.table.column("trajectory_id"),
                "start_sec": split.table.column("start_sec"),
                "split": split.table.column("split"),
                "lake_versions": pa.repeat(
                    pa.scalar(json.dumps(split.versions, sort_keys=True)), n
                ),
            }
        ),
    )
    if latest:
        lake.set_latest_split(
            {"digest": split.digest, "kind": split.kind, "seed": split.seed, **split.counts()}
        )
    return split.digest


def resolve(lake: Lake, digest: str | None = None, seed: int | None = None) -> tuple[str, str]:
    """The split a training uses and how it was chosen: ``digest`` (a stored split, or a
    unique prefix of one), else a new trajectory split with ``seed``, else the latest
    split ``dvse splits`` made, else (an empty choice on a lake without one) a new
    trajectory split with seed 0, which becomes the latest."""
    if digest is not None:
        rows = (
            lake.connect()
            .sql(sql_text("split_by_digest_prefix"), params={"prefix": digest})
            .fetchall()
        )
        if len(rows) != 1:
            raise BadValue(f"split {digest!r}: {len(rows)} stored splits match (expected one)")
        d, kind, s = rows[0]
        return d, f"split {kind} seed {s} {d[:16]} (--digest)"
    if seed is None:
        found = lake.latest_split()
        if found is not None:
            return found["digest"], (
                f"split {found['kind']} seed {found['seed']} {found['digest'][:16]} "
                "(the latest `dvse splits`)"
            )
    made = assign(lake, "trajectory", 0 if seed is None else seed)
    if made.table.num_rows == 0:
        raise DvseError("no windows: the lake has no labeled trajectory long enough to split")
    d = write(lake, made, latest=seed is None)
    why = "--split-seed" if seed is not None else "no split made yet: made one, now the latest"
    return d, f"split trajectory seed {made.seed} {d[:16]} ({why})"
