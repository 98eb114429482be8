"""The lake layout of schema version 1 (before 2026-12-17), written as its code wrote it:
one Parquet file per upload and table, for the tests of ``dvse lake migrate``. Rows come
from today's ingestion (pipeline.ingest.prepare), less the columns added since."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.anonymize import key_fingerprint
from pipeline.ingest import prepare
from pipeline.lake import SCHEMAS

ADDED = {
    "imu": ["upload_hash"],
    "gnss": ["upload_hash"],
    "splits": ["lake_versions"],
    "results": ["lake_versions"],
}
CODED = {"imu": ["trajectory_id", "day", "sensor"], "gnss": ["trajectory_id", "day"]}


def v1_schema(table: str) -> pa.Schema:
    fields = [f for f in SCHEMAS[table] if f.name not in ADDED.get(table, [])]
    coded = pa.dictionary(pa.int32(), pa.string())
    return pa.schema(
        pa.field(f.name, coded) if f.name in CODED.get(table, []) else f for f in fields
    )


def _write(path: Path, table: str, t: pa.Table) -> None:
    schema = v1_schema(table)
    t = pa.table({f.name: t.column(f.name).cast(f.type) for f in schema}, schema=schema)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(t, path, compression="zstd")


def write_v1_lake(
    root: Path, uploads: list[Path], quarantine: Path, secret: bytes, orphan: bool = True
) -> None:
    """Ingest ``uploads`` the old way into ``root``; with ``orphan``, also the data files of
    one more upload without its manifest (a killed run's), which migration leaves out."""
    from pipeline.lake import Lake

    scratch = Lake(root.parent / f"{root.name}-scratch").init()  # only to decide duplicates
    (root).mkdir(parents=True)
    (root / "_meta.json").write_text(json.dumps({"schema_version": 1}))
    (root / "_key.json").write_text(json.dumps({"fingerprint": key_fingerprint(secret)}) + "\n")
    for table in ("uploads", "trajectories", "imu", "gnss", "quarantine", "splits", "results"):
        (root / table).mkdir(parents=True, exist_ok=True)
        pq.write_table(v1_schema(table).empty_table(), root / table / "_schema.parquet")
    for i, path in enumerate(uploads):
        p = prepare(path, scratch, quarantine, secret)
        rows = p.rows
        if rows is None:
            continue
        h, day = rows.upload_hash, rows.manifest["day"]
        for table, t in rows.tables.items():
            _write(root / table / f"day={day}" / f"{h}.parquet", table, t)
        if orphan and i == len(uploads) - 1:
            continue  # killed before its manifest
        manifest = {**rows.manifest, "schema_version": 1}
        _write(
            root / "uploads" / f"day={day}" / f"{h}.parquet",
            "uploads",
            pa.table({k: [v] for k, v in manifest.items()}),
        )
        scratch.commit_uploads([rows])
        if rows.status == "ingested" and rows.content_id:
            (root / "_content").mkdir(exist_ok=True)
            (root / "_content" / f"{rows.content_id}.json").write_text(
                json.dumps({"upload_hash": h})
            )
    split_rows = (
        scratch.connect()
        .sql("SELECT trajectory_id, start_sec FROM windows(10) ORDER BY 1, 2")
        .fetchall()
    )
    digest = hashlib.sha256(repr(split_rows).encode()).hexdigest()
    n = len(split_rows)
    _write(
        root / "splits" / "kind=trajectory" / f"{digest}.parquet",
        "splits",
        pa.table(
            {
                "digest": [digest] * n,
                "kind": ["trajectory"] * n,
                "seed": pa.array([0] * n, pa.int64()),
                "window_s": pa.array([10] * n, pa.int32()),
                "trajectory_id": [r[0] for r in split_rows],
                "start_sec": pa.array([r[1] for r in split_rows], pa.int32()),
                "split": ["train" if i % 5 else "test" for i in range(n)],
            }
        ),
    )
    (root / "splits" / "_latest.json").write_text(
        json.dumps({"digest": digest, "kind": "trajectory", "seed": 0})
    )
    import datetime as dt

    _write(
        root / "results" / "run=r1" / "0123456789abcdef.parquet",
        "results",
        pa.table(
            {
                "run_id": ["r1"],
                "model": ["dvse"],
                "selection": ["test"],
                "dataset_digest": [digest],
                "reference": ["gnss"],
                "metric": ["vel_mae_60s"],
                "value": [1.25],
                "split_kind": ["trajectory"],
                "breakdown": ["all"],
                "group_value": [""],
                "evaluated_at": pa.array(
                    [dt.datetime(2026, 12, 1, tzinfo=dt.UTC)], pa.timestamp("us", tz="UTC")
                ),
            }
        ),
    )
