"""The lake: the one module that knows its layout, schemas and commit protocol.

Layout (``docs/lake.md``)::

    lake/_meta.json                          {"schema_version": 1}
    lake/<table>/_schema.parquet             zero rows: the table's schema
    lake/<table>/day=<YYYY-MM-DD>/<upload_hash>.parquet
    lake/splits/kind=<kind>/<digest>.parquet  one file per stored split
    lake/splits/_latest.json                 the split `dvse splits` made last

Commit protocol for one upload: data files first (each by atomic rename), the
``uploads`` manifest row last. Readers see only uploads whose manifest exists (the
catalog views join on it), so a crash at any point leaves nothing partial visible, and a
rerun rewrites the same files byte for byte. A per-upload lock (``flock``, released by
the kernel if the process dies) keeps two processes off the same upload.
"""

from __future__ import annotations

import contextlib
import fcntl
import importlib.resources
import json
import os
from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import atomic

SCHEMA_VERSION = 1
SQL_PACKAGE = "dvse_sql"  # the repository's sql/ folder, as installed (pyproject.toml)
f32, i32, i64, s = pa.float32(), pa.int32(), pa.int64(), pa.string()
d = pa.dictionary(pa.int32(), pa.string())  # few distinct values over many rows

SCHEMAS: dict[str, pa.Schema] = {
    "uploads": pa.schema(
        [
            ("upload_hash", s),
            ("day", s),
            ("status", s),
            ("source_format", s),
            ("n_acc", i64),
            ("n_gyro", i64),
            ("n_mag", i64),
            ("n_fixes", i64),
            ("n_trajectories", i32),
            ("n_seconds", i64),
            ("n_dropped", i64),
            ("dropped", s),
            ("reason_code", s),
            ("reason", s),
            ("schema_version", i32),
            # added after schema 1: the recording's content (pipeline.ingest.content_id)
            ("content_id", s),
            # added later still: the version of the format's reader (pipeline.formats)
            ("reader_version", i32),
        ]
    ),
    "trajectories": pa.schema(
        [
            ("trajectory_id", s),
            ("upload_hash", s),
            ("day", s),
            ("segment_index", i32),
            ("driver_pseudonym", s),
            ("device_pseudonym", s),
            ("device_class", s),
            ("source_format", s),
            ("frame", s),
            ("imu_rate_hz", f32),
            ("n_seconds", i32),
            ("n_labeled", i32),
            ("has_truth", pa.bool_()),
            ("cut_before", s),
            ("cut_after", s),
            # added after schema 1 (additive: older files read NULL, i.e. false)
            ("evaluation_only", pa.bool_()),
            ("training_only", pa.bool_()),
        ]
    ),
    "imu": pa.schema(
        [
            ("trajectory_id", d),
            ("day", d),
            ("sensor", d),
            ("t_ns", i64),
            ("sec", i32),
            ("x", f32),
            ("y", f32),
            ("z", f32),
        ]
    ),
    "gnss": pa.schema(
        [
            ("trajectory_id", d),
            ("day", d),
            ("sec", i32),
            ("labeled", pa.bool_()),
            ("speed_mps", f32),
            ("speed_accuracy_mps", f32),
            ("horizontal_accuracy_m", f32),
            ("fix_offset_ms", i32),
            ("truth_speed_mps", f32),
            ("truth_qx", f32),  # true phone pose R_v_p at the epoch (quaternion, w >= 0)
            ("truth_qy", f32),
            ("truth_qz", f32),
        ]
    ),
    "quarantine": pa.schema(
        [
            ("upload_hash", s),
            ("day", s),
            ("reason_code", s),
            ("reason", s),
            ("original_kind", s),
            ("original_bytes", i64),
        ]
    ),
    "splits": pa.schema(
        [
            ("digest", s),
            ("kind", s),
            ("seed", i64),
            ("window_s", i32),
            ("trajectory_id", s),
            ("start_sec", i32),
            ("split", s),
        ]
    ),
    "results": pa.schema(
        [
            ("run_id", s),
            ("model", s),
            ("selection", s),
            ("dataset_digest", s),
            ("reference", s),
            ("metric", s),
            ("value", pa.float64()),
            # added after schema 1 (additive: older files read these as NULL)
            ("split_kind", s),
            ("breakdown", s),  # all, speed_band, device_class
            ("group_value", s),  # e.g. 10-20 (m/s), phone_mid; empty for all
            ("evaluated_at", pa.timestamp("us", tz="UTC")),
        ]
    ),
}
DATA_TABLES = ("trajectories", "imu", "gnss")
# Dictionary-encode the repetitive string columns only: trying it on float columns costs time.
DICTIONARY = {
    name: [f.name for f in schema if pa.types.is_string(f.type) or pa.types.is_dictionary(f.type)]
    for name, schema in SCHEMAS.items()
}


def sql_text(name: str) -> str:
    """The text of the query ``sql/NAME.sql``. The folder is installed as the package
    ``dvse_sql`` (pyproject.toml), its queries package data read through
    :mod:`importlib.resources`, so an installed wheel finds its own copies, never the
    source tree's (``tests/test_wheel.py``)."""
    return (importlib.resources.files(SQL_PACKAGE) / f"{name}.sql").read_text(encoding="utf-8")


def named_query(name: str) -> str | None:
    """The text of the named query ``sql/NAME.sql`` (or ``sql/results_NAME.sql``, the
    analysts' queries: ``leaderboard``, ``by_device_class`` ...), ``None`` if there is none."""
    import re

    if not re.fullmatch(r"[a-z_][a-z0-9_]*", name):
        return None
    queries = importlib.resources.files(SQL_PACKAGE)
    for candidate in (name, f"results_{name}"):
        if (queries / f"{candidate}.sql").is_file():
            return sql_text(candidate)
    return None


def sql_parameters(sql: str) -> set[str]:
    """The ``$name`` parameters a query of ``sql/`` expects."""
    import re

    return set(re.findall(r"\$(\w+)", sql))


class Lake:
    def __init__(self, root: Path) -> None:
        self.root = root

    def init(self) -> Lake:
        meta = self.root / "_meta.json"
        if meta.exists():
            found = json.loads(meta.read_text()).get("schema_version")
            if found != SCHEMA_VERSION:
                from pipeline.errors import ConfigError

                raise ConfigError(
                    f"{meta}: schema_version {found}, this code writes "
                    f"{SCHEMA_VERSION} (migrate or use a new workspace)"
                )
        for table, schema in SCHEMAS.items():
            path = self.root / table / "_schema.parquet"
            # rewritten when the code has added a column since (additive: older data files
            # read NULL there), so that the catalog views know every column
            if not path.exists() or pq.read_schema(path).names != schema.names:
                with atomic.file(path) as tmp:
                    pq.write_table(schema.empty_table(), tmp)
        if not meta.exists():
            atomic.write_bytes(meta, json.dumps({"schema_version": SCHEMA_VERSION}).encode())
        return self

    def path(self, table: str, day: str, upload_hash: str) -> Path:
        return self.root / table / f"day={day}" / f"{upload_hash}.parquet"

    def status(self, upload_hash: str) -> str | None:
        """The committed status of an upload, or ``None`` if it was never committed."""
        for p in (self.root / "uploads").glob(f"day=*/{upload_hash}.parquet"):
            return pq.read_table(p, columns=["status"]).column(0)[0].as_py()
        return None

    @contextlib.contextmanager
    def lock(self, upload_hash: str) -> Iterator[None]:
        d = self.root / "_locks"
        d.mkdir(parents=True, exist_ok=True)
        fd = os.open(d / f"{upload_hash}.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def content_owner(self, content_id: str) -> str | None:
        """The ingested upload that holds this recording content, if any (``_content/``
        maps a content id to the upload hash; a mark whose upload never committed, left by
        a killed run, does not count)."""
        mark = self.root / "_content" / f"{content_id}.json"
        if not mark.exists():
            return None
        owner = json.loads(mark.read_text()).get("upload_hash")
        return owner if owner and self.status(owner) == "ingested" else None

    def claim_content(self, content_id: str, upload_hash: str) -> None:
        """Mark the content as the upload's, before its commit (see :meth:`content_owner`)."""
        atomic.write_bytes(
            self.root / "_content" / f"{content_id}.json",
            json.dumps({"upload_hash": upload_hash}).encode() + b"\n",
        )

    def _write_file(self, path: Path, table: str, columns: dict) -> Path:
        """Columns to one Parquet file of ``table``'s schema, atomically, the lake's way.
        Columns added to a schema later (nullable, additive) may be left out: NULL."""
        n = len(next(iter(columns.values()))) if columns else 0
        columns = {f.name: columns.get(f.name, [None] * n) for f in SCHEMAS[table]}
        t = pa.table(columns, schema=SCHEMAS[table]).replace_schema_metadata(
            {"dvse.schema_version": str(SCHEMA_VERSION)}
        )
        with atomic.file(path) as tmp:
            pq.write_table(
                t,
                tmp,
                compression="zstd",
                compression_level=1,
                row_group_size=1 << 20,
                use_dictionary=DICTIONARY[table],
            )
        return path

    def _write(self, table: str, day: str, upload_hash: str, columns: dict) -> Path:
        return self._write_file(self.path(table, day, upload_hash), table, columns)

    def commit(self, upload_hash: str, day: str, manifest: dict, tables: dict[str, dict]) -> None:
        """Write the upload's data files, then its manifest row (the commit point)."""
        for table in (*DATA_TABLES, "quarantine"):
            if table in tables:
                self._write(table, day, upload_hash, tables[table])
        self._write("uploads", day, upload_hash, {k: [v] for k, v in manifest.items()})

    def write_split(self, kind: str, digest: str, columns: dict) -> Path:
        """A split, named by its digest: writing the same split again changes nothing."""
        path = self.root / "splits" / f"kind={kind}" / f"{digest}.parquet"
        if not path.exists():
            self._write_file(path, "splits", columns)
        return path

    def set_latest_split(self, facts: dict) -> None:
        """Remember the split the user made last (``dvse splits``): training's default."""
        atomic.write_bytes(self.root / "splits" / "_latest.json", json.dumps(facts).encode())

    def latest_split(self) -> dict | None:
        """What :meth:`set_latest_split` stored, ``None`` before the first ``dvse splits``."""
        path = self.root / "splits" / "_latest.json"
        return json.loads(path.read_text()) if path.exists() else None

    def write_results(self, run_id: str, selection: str, columns: dict) -> Path:
        """One evaluation's long-form results (replaces an earlier one of the same run and
        data selection)."""
        import hashlib

        key = hashlib.sha256(f"{run_id}:{selection}".encode()).hexdigest()[:16]
        return self._write_file(
            self.root / "results" / f"run={run_id}" / f"{key}.parquet", "results", columns
        )

    def read_upload(self, path: Path) -> pa.Table:
        """One upload's file of a table, dictionary columns decoded to plain strings."""
        t = pq.read_table(path)
        fields = [
            pa.field(f.name, f.type.value_type) if pa.types.is_dictionary(f.type) else f
            for f in t.schema
        ]
        return t.cast(pa.schema(fields))

    def check_key(self, fingerprint: str) -> None:
        """The lake remembers which key pseudonymised it (``_key.json``, a fingerprint,
        never the key): another key would give every driver and device a second
        pseudonym, so it is refused. A lake without the file adopts the key it meets."""
        from pipeline.errors import ConfigError

        path = self.root / "_key.json"
        if path.exists():
            known = json.loads(path.read_text()).get("fingerprint")
            if known != fingerprint:
                raise ConfigError(
                    f"{path}: this lake was pseudonymised with another key (fingerprint "
                    f"{known}, this one {fingerprint}); ingesting with it would give every "
                    "driver and device a second pseudonym. Use the lake's key (DVSE_SECRET or "
                    "the workspace's secret.key), or a new workspace for a new key."
                )
            return
        atomic.write_bytes(path, json.dumps({"fingerprint": fingerprint}).encode() + b"\n")

    def sweep(self, older_than_s: float = 600.0) -> int:
        """Remove temporaries that a killed writer left behind; returns how many."""
        return atomic.sweep(self.root, older_than_s)

    def connect(self):
        """A DuckDB connection with the catalog views of ``sql/catalog.sql``."""
        import duckdb

        con = duckdb.connect()
        lake = str(self.root.resolve()).replace("'", "''")
        con.execute(sql_text("catalog").replace("{lake}", lake))
        con.execute(sql_text("windows"))
        return con
