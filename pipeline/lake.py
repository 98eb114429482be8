"""The lake: the one module that knows its layout, schemas and commit protocol.

Every table is a Delta Lake table (``deltalake``, the delta-rs engine) under one storage
URI (:mod:`pipeline.storage`: a local folder or ``s3://bucket/prefix``)::

    <lake>/<table>/_delta_log/        the table's transaction log
    <lake>/<table>/[day=<YYYY-MM-DD>/]part-*.parquet

Commit protocol for a batch of uploads (``docs/lake.md``): each data table (``imu``,
``gnss``, ``trajectories``; ``quarantine`` for rejected uploads) gets one append, then the
``uploads`` manifest gets one append: **the manifest's commit is the commit point**; the
catalog views show only what a manifest row committed. Each append carries one Delta
application transaction per upload (app id ``upload:<hash>``, version 1), so a rerun (or a
second writer) appends nothing a table already holds, and two writers appending the same
upload at once conflict in the Delta log: the loser re-reads and finds it there. The
manifest of an ingested upload also claims its recording content (app id
``content:<content id>``): two copies of one recording in other bytes, committed at once,
conflict, and the loser becomes a ``duplicate`` whose data rows are removed. On S3 the log
is written with conditional puts (``If-None-Match``): no lock service.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import threading
import weakref
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline.constants import LAKE_TABLES
from pipeline.errors import ConfigError, DvseError
from pipeline.queries import sql_text
from pipeline.storage import S3Options, Store

SCHEMA_VERSION = 2  # 1: a Parquet file per upload and table (`dvse lake migrate` converts it)
f32, f64, i32, i64, s = pa.float32(), pa.float64(), pa.int32(), pa.int64(), pa.string()
ts = pa.timestamp("us", tz="UTC")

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
            ("content_id", s),  # the recording's content (pipeline.ingest.content_id)
            ("reader_version", i32),  # the version of the format's reader (pipeline.formats)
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
            ("evaluation_only", pa.bool_()),
            ("training_only", pa.bool_()),
            # made by the simulator (pipeline.simulate), not a real drive: what the sim +
            # real training mix and the real validation and test blocks tell apart
            ("simulated", pa.bool_()),
        ]
    ),
    "imu": pa.schema(
        [
            ("trajectory_id", s),
            ("upload_hash", s),
            ("day", s),
            ("sensor", s),
            ("t_ns", i64),
            ("sec", i32),
            ("x", f32),
            ("y", f32),
            ("z", f32),
        ]
    ),
    "gnss": pa.schema(
        [
            ("trajectory_id", s),
            ("upload_hash", s),
            ("day", s),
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
    "tracks": pa.schema(  # the GNSS track as opaque keys (pipeline.tracks): no time, no place
        [
            ("upload_hash", s),
            ("day", s),
            ("key", s),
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
            ("lake_versions", s),  # JSON: the Delta version of each table the split read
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
            ("value", f64),
            ("split_kind", s),
            ("breakdown", s),  # all, speed_band, device_class
            ("group_value", s),  # e.g. 10-20 (m/s), phone_mid; empty for all
            ("evaluated_at", ts),
            ("lake_versions", s),  # JSON: the versions the split of dataset_digest read
        ]
    ),
    "window_errors": pa.schema(
        [
            ("run_id", s),
            ("model", s),  # the run's model
            ("estimator", s),  # the model, constant_speed or true_pose_integration
            ("selection", s),
            ("dataset_digest", s),
            ("reference", s),  # gnss or truth
            ("horizon_s", i32),
            ("trajectory_id", s),
            ("drive", s),  # the upload the trajectory came from
            ("start_sec", i32),  # the outage's first second
            ("context_s", i32),
            ("vel_err", f64),  # mean of (estimate - reference) over the outage, m/s
            ("vel_abs_err", f64),  # mean of |estimate - reference|, m/s
            ("dist_err", f64),  # distance estimated - distance driven, m
            ("dist_abs_err", f64),
            ("evaluated_at", ts),
        ]
    ),
}
TABLES = LAKE_TABLES
assert tuple(SCHEMAS) == TABLES, "pipeline.constants.LAKE_TABLES names every table"
# Committed in this order, before the manifest: the trajectories last, so that a table
# read without the manifest (pandas, polars) rarely shows an uncommitted upload.
DATA_TABLES = ("tracks", "imu", "gnss", "trajectories")
UPLOAD_TABLES = (*DATA_TABLES, "quarantine")
# What removing uploads (Lake.release_uploads: `dvse uploads remove`, a driver's erasure,
# a quarantine retry) removes, per table, in this order: the rows of their trajectories
# (every table that names one; results are aggregates), then the uploads' rows, the
# manifest last (the commit point, as for ingestion: a removal killed midway is still
# listed, and run again completes it)
ERASED_BY: dict[str, str] = {
    "splits": "trajectory_id",
    "window_errors": "trajectory_id",
    "trajectories": "upload_hash",
    "imu": "upload_hash",
    "gnss": "upload_hash",
    "tracks": "upload_hash",
    "quarantine": "upload_hash",
    "uploads": "upload_hash",
}
# Partitioned by the recording's day where a table is large and grows by day: compaction
# and Z-order then rewrite only the days that received uploads (docs/lake.md).
PARTITIONS: dict[str, list[str]] = {"imu": ["day"], "gnss": ["day"], "tracks": ["day"]}
# Compaction sorts each file it writes by what readers filter on, so row groups prune
# (a sort within each compacted file, not a global Z-order: memory stays one file's).
SORTED_BY: dict[str, list[str]] = {  # upload first: a file then spans few uploads' hashes
    "imu": ["upload_hash", "trajectory_id"],
    "gnss": ["upload_hash", "trajectory_id"],
    "splits": ["digest"],
    "window_errors": ["run_id"],
}
RAW = "_raw_"  # DuckDB name prefix of a table as stored (the views filter it)
MAX_COMMIT_ATTEMPTS = 20


def sql_literal(value: str) -> str:
    """A string as a SQL literal for a Delta predicate."""
    return "'" + str(value).replace("'", "''") + "'"


def upload_app(upload_hash: str) -> str:
    """The Delta application transaction id of one upload's commit to a table."""
    return f"upload:{upload_hash}"


def content_app(content_id: str) -> str:
    """The application transaction id that claims a recording's content."""
    return f"content:{content_id}"


def holds(dt, app: str) -> bool:
    """Whether the table ``dt`` holds the application transaction ``app`` (an upload's
    rows, a content's claim): its version is odd. The first commit writes 1; a release
    (``Lake.release_uploads``: an upload removed, erased or retried) writes the next even
    version in the commit that removes the rows, and a later commit of the same upload
    the next odd one: a released upload can be ingested again, and exactly once."""
    version = dt.transaction_version(app)
    return version is not None and version % 2 == 1


def _claim(dt, app: str) -> tuple[str, int]:
    """``app`` at the version that holds it (odd) next in the table ``dt``."""
    version = dt.transaction_version(app) or 0
    return app, version + 1 if version % 2 == 0 else version


def _released(dt, app: str) -> tuple[str, int] | None:
    """``app`` at the version that releases it (even) next, ``None`` where not held."""
    return (app, dt.transaction_version(app) + 1) if holds(dt, app) else None


def _one_value(v) -> bool:
    """A value that stands for every row of its column (not a sequence of them)."""
    return v is None or isinstance(v, str | bytes | int | float | datetime.date | np.generic)


def arrow_table(table: str, columns: dict | pa.Table) -> pa.Table:
    """Columns as a table of ``table``'s schema, each cast to the schema's type: a column
    is a sequence (one value per row) or, in a dict, one value that every row takes (a
    run id, a day); columns the caller leaves out (added to the schema later) are NULL;
    a string column may stay dictionary-encoded (the writer encodes it as such). A name
    the schema does not know is refused: a misspelt column would be a NULL one."""
    schema = SCHEMAS[table]
    if isinstance(columns, pa.Table):
        columns = {n: columns.column(n) for n in columns.column_names}
    else:
        unknown = sorted(set(columns) - set(schema.names))
        if unknown:
            raise ValueError(f"table {table!r} has no column {unknown}; it has {schema.names}")
    sized = [len(v) for v in columns.values() if not _one_value(v)]
    if len(set(sized)) > 1:
        raise ValueError(f"table {table!r}: columns of different lengths {sorted(set(sized))}")
    n = sized[0] if sized else 0
    arrays, fields = [], []
    for f in schema:
        value = columns.get(f.name)
        if value is None:
            arr = pa.nulls(n, f.type)
        elif _one_value(value):
            arr = pa.repeat(pa.scalar(value, f.type), n)
        elif isinstance(value, pa.ChunkedArray | pa.Array):
            arr = value
        else:
            arr = pa.array(value, f.type)
        keep = pa.types.is_dictionary(arr.type) and pa.types.is_string(f.type)
        if not keep or f.name in PARTITIONS.get(table, ()):  # a partition value is plain
            arr = arr.cast(f.type) if arr.type != f.type else arr
        arrays.append(arr)
        fields.append(pa.field(f.name, arr.type))
    return pa.table(arrays, schema=pa.schema(fields))


def numpy_dtype(table: str, column: str) -> np.dtype:
    """The NumPy type a numeric column of ``table`` is stored as (``float32`` for the
    IMU's axes): for building its rows in the lake's own width."""
    return np.dtype(SCHEMAS[table].field(column).type.to_pandas_dtype())


@dataclass
class UploadRows:
    """What one upload adds to the lake: its manifest row (``uploads``), and the rows of
    each table it writes (``imu``, ``gnss``, ``trajectories``, or ``quarantine``)."""

    upload_hash: str
    manifest: dict
    tables: dict[str, pa.Table] = field(default_factory=dict)

    @property
    def status(self) -> str:
        return self.manifest["status"]

    @property
    def content_id(self) -> str | None:
        return self.manifest.get("content_id")


@dataclass(frozen=True)
class Committed:
    """How an upload of a batch ended: as given, or ``duplicate`` (``reason`` says of
    what) where another writer committed the same upload, or the same content, first."""

    status: str
    reason: str | None = None
    owner: str | None = None  # the upload holding the same recording


class OldLayout(ConfigError):
    """The lake is of schema version 1 (a Parquet file per upload and table)."""


def duplicate_reason(owner: str) -> str:
    return (
        f"the same recording as upload {owner[:12]} (another copy of it: line ends, "
        "zipping or extra files differ)"
    )


_OPEN: weakref.WeakSet = weakref.WeakSet()  # every Lake of this process


def release() -> None:
    """Drop every open table of every lake of this process, and collect them, while Arrow
    and delta-rs are still whole: a process that ends with their scanners' threads alive
    may abort at exit ("terminate called without an active exception": apache/arrow#34314,
    delta-io/delta-rs#2184). The CLI and the workers' entry points call it before exit."""
    import gc

    for lake in list(_OPEN):
        lake._threads = threading.local()
    gc.collect()


OLD_LAYOUT_FOLDER = "_v1"  # where `dvse lake migrate` moves the old layout
OLD_LAYOUT_DONE = "_migrated.json"  # in it, once the migration is complete


def layout_state(root: Path) -> str:
    """The layout of the lake at ``root``: ``current`` (Delta tables), ``old`` (schema 1,
    not migrated: pipeline.lake_migrate), ``interrupted`` or ``migrated`` (done, ``_v1``
    still there)."""
    old = root / OLD_LAYOUT_FOLDER
    if old.is_dir():
        return "migrated" if (old / OLD_LAYOUT_DONE).is_file() else "interrupted"
    meta = root / "_meta.json"
    if meta.is_file() or (root / "uploads" / "_schema.parquet").is_file():
        return "old"
    return "current"


class Lake:
    """The lake at ``root``: a local folder or an ``s3://`` URI (:class:`Store`)."""

    def __init__(
        self,
        root: str | Path | Store,
        s3: S3Options | None = None,
        versions: dict[str, int] | None = None,
        migrating: bool = False,
    ) -> None:
        self.store = Store.of(root, s3)
        self.pinned = dict(versions or {})  # table -> version: a lake as of then
        self.migrating = migrating  # pipeline.lake_migrate: the old layout is beside it
        # one DeltaTable per table and thread: a snapshot that one operation checks and
        # commits from is never moved by another thread's refresh
        self._threads = threading.local()
        _OPEN.add(self)

    # ------------------------------------------------------------------ identity
    @property
    def uri(self) -> str:
        return self.store.uri

    @property
    def root(self) -> Path | None:
        """The lake's folder when it is on local disk (``None`` on object storage)."""
        return self.store.local_path

    def __repr__(self) -> str:
        return f"Lake({self.uri!r})"

    def __getstate__(self) -> dict:
        """Sent to another process (a Dask worker) as where it is and what it pins; the
        open tables stay behind (each process opens its own)."""
        return {k: v for k, v in self.__dict__.items() if k != "_threads"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._threads = threading.local()
        _OPEN.add(self)

    def table_uri(self, table: str) -> str:
        return f"{self.uri}/{table}"

    # ------------------------------------------------------------------ tables
    def init(self) -> Lake:
        """Create the tables that do not exist yet (empty), and add to existing ones the
        columns the code has gained since (additive: older rows read NULL). Refuses a
        lake of the old layout (``dvse lake migrate``) or of a newer schema."""
        self.refuse_old_layout()
        for table in TABLES:
            self.table(table)
        return self

    def refuse_old_layout(self) -> None:
        """A lake of the old layout, or one whose migration was interrupted, is refused
        with what to do (pipeline.lake_migrate)."""
        root = self.root
        if root is None or self.migrating:
            return
        found = layout_state(root)
        if found == "old":
            raise OldLayout(
                f"{root}: the lake is in the old layout (schema version 1: a Parquet file "
                "per upload and table); convert it in place with `dvse lake migrate` "
                "(nothing is lost; docs/lake.md)"
            )
        if found == "interrupted":
            raise OldLayout(
                f"{root}: its migration to Delta tables was interrupted; run `dvse lake "
                "migrate` again to complete it"
            )

    def exists(self, table: str) -> bool:
        from deltalake import DeltaTable

        return DeltaTable.is_deltatable(self.table_uri(table), self.store.delta_options())

    def table(self, table: str, fresh: bool = True):
        """The ``DeltaTable`` of ``table`` (created if missing), at its latest version, or
        at the version this lake is pinned to."""
        if table not in SCHEMAS:
            raise DvseError(f"no lake table {table!r}; the tables are {', '.join(TABLES)}")
        opened = self._threads.__dict__.setdefault("open", {})
        dt = opened.get(table)
        if dt is None:
            dt = self._load_or_create(table)
            if table in self.pinned and dt.version() != self.pinned[table]:
                dt.load_as_version(self.pinned[table])
            opened[table] = dt
        elif fresh and table not in self.pinned:
            dt.update_incremental()
        return dt

    def _load_or_create(self, table: str):
        from deltalake import DeltaTable
        from deltalake.exceptions import TableNotFoundError

        uri, opts = self.table_uri(table), self.store.delta_options()
        for _ in range(MAX_COMMIT_ATTEMPTS):
            try:
                dt = DeltaTable(uri, storage_options=opts)
            except TableNotFoundError:
                self.refuse_old_layout()
                try:
                    DeltaTable.create(
                        uri,
                        SCHEMAS[table],
                        mode="ignore",
                        partition_by=PARTITIONS.get(table),
                        name=table,
                        configuration={"dvse.schema_version": str(SCHEMA_VERSION)},
                        storage_options=opts,
                        raise_if_key_not_exists=False,
                    )
                except Exception as exc:  # another writer created it first: load it
                    if not DeltaTable.is_deltatable(uri, opts):
                        raise DvseError(f"{uri}: cannot create the table ({exc})") from None
                continue
            except OSError as exc:
                raise DvseError(f"{uri}: cannot open the table ({exc})") from None
            self._check_schema(table, dt)
            return dt
        raise DvseError(f"{uri}: could not be created")

    def _check_schema(self, table: str, dt) -> None:
        from deltalake import Schema

        found = dt.metadata().configuration.get("dvse.schema_version")
        if found is not None and int(found) > SCHEMA_VERSION:
            raise ConfigError(
                f"{self.table_uri(table)}: schema version {found}, this code reads "
                f"{SCHEMA_VERSION} (upgrade the platform)"
            )
        have = set(dt.schema().to_arrow().names)
        missing = [f for f in SCHEMAS[table] if f.name not in have]
        if missing and table not in self.pinned:
            with contextlib.suppress(Exception):  # a concurrent writer added them first
                dt.alter.add_columns(Schema.from_arrow(pa.schema(missing)).fields)
            dt.update_incremental()

    def version(self, table: str) -> int:
        return self.table(table).version()

    def versions(self, tables: Iterable[str] = TABLES) -> dict[str, int]:
        return {t: self.version(t) for t in tables}

    def at(self, versions: dict[str, int] | None = None) -> Lake:
        """This lake pinned to ``versions`` (default: every table's version now): what
        it reads stays what it read, whatever is committed meanwhile (time travel)."""
        pinned = versions if versions is not None else self.versions()
        return Lake(self.store, versions=pinned)

    def dataset(self, table: str):
        """A ``pyarrow.dataset`` of the table's current files (lazy: filters and column
        selections read only what they need; pipeline.delta_files.dataset), made once per
        table version (a version's files never change; building it reads every file's
        statistics, ~1 ms a file) and kept per thread, as the tables are."""
        from pipeline import delta_files

        dt = self.table(table)
        made = self._threads.__dict__.setdefault("datasets", {})
        version, data = made.get(table, (None, None))
        if version != dt.version():
            version, data = dt.version(), delta_files.dataset(dt)
            made[table] = (version, data)
        return data

    def read(self, table: str, filter=None, columns: list[str] | None = None) -> pa.Table:
        """Rows of ``table`` as stored (a ``pyarrow.compute`` expression filters them)."""
        return self.dataset(table).to_table(filter=filter, columns=columns)

    def count(self, table: str) -> int:
        return self.dataset(table).count_rows()

    # ------------------------------------------------------------------ uploads
    def committed(self, upload_hash: str) -> bool:
        """Whether the upload's manifest row is committed (ingested, quarantined or a
        duplicate): a lookup in the log, no data read."""
        return holds(self.table("uploads"), upload_app(upload_hash))

    def upload_row(self, upload_hash: str) -> dict | None:
        """The manifest's row of an upload (status, reason code, trajectories), if any."""
        if not self.committed(upload_hash):
            return None
        import pyarrow.compute as pc

        rows = self.read(
            "uploads",
            pc.field("upload_hash") == upload_hash,
            ["status", "reason_code", "n_trajectories"],
        ).to_pylist()
        return rows[0] if rows else None

    def track_owners(self, days: Iterable[str], keys: list[str]) -> dict[str, str]:
        """Of these track keys (pipeline.tracks), those an ingested upload of these days
        holds: key -> the upload."""
        import pyarrow.compute as pc

        if not keys:
            return {}
        rows = self.read(
            "tracks",
            pc.field("day").isin(sorted(set(days))) & pc.field("key").isin(keys),
            ["key", "upload_hash"],
        )
        if not rows.num_rows:
            return {}
        keys_held, hashes = rows.column("key").to_pylist(), rows.column("upload_hash").to_pylist()
        gone = self._not_ingested(set(hashes))  # rows a killed run left behind
        uploads = self.table("uploads")
        valid = {h for h in set(hashes) if h not in gone and holds(uploads, upload_app(h))}
        return {k: h for k, h in zip(keys_held, hashes, strict=True) if h in valid}

    def content_owner(self, content_id: str) -> str | None:
        """The ingested upload that holds this recording content, if any."""
        if not holds(self.table("uploads"), content_app(content_id)):
            return None
        import pyarrow.compute as pc

        rows = self.read(
            "uploads",
            (pc.field("content_id") == content_id) & (pc.field("status") == "ingested"),
            ["upload_hash"],
        )
        return rows.column(0)[0].as_py() if rows.num_rows else None

    def commit_uploads(self, batch: list[UploadRows]) -> dict[str, Committed]:
        """Commit a batch of uploads exactly once: one append per table, then one to the
        manifest (the commit point), then the rows of every upload of the batch whose
        manifest says other than ``ingested`` (a copy that lost to another, a quarantined
        one a killed run had started) leave the data tables. Returns how each ended."""
        from deltalake.exceptions import CommitFailedError

        todo = {u.upload_hash: u for u in batch}
        out: dict[str, Committed] = {}
        by_others: list[str] = []  # committed by another writer: their status is read
        for table in UPLOAD_TABLES:
            self._append_once(
                table, {h: u.tables[table] for h, u in todo.items() if table in u.tables}
            )
        for _ in range(MAX_COMMIT_ATTEMPTS):
            uploads = self.table("uploads")
            for h in [h for h in todo if holds(uploads, upload_app(h))]:
                out[h] = Committed("duplicate", "committed by another writer meanwhile")
                by_others.append(h)
                del todo[h]
            for h, owner in self._claim_content(uploads, todo).items():  # a copy, first
                u = todo[h]
                u.manifest = {
                    **u.manifest,
                    "status": "duplicate",
                    "n_trajectories": 0,
                    "n_seconds": 0,
                    "n_dropped": 0,
                    "dropped": "{}",
                    "reason": duplicate_reason(owner),
                }
                u.tables = {}
                out[h] = Committed("duplicate", duplicate_reason(owner), owner)
            if not todo:
                break
            rows = pa.concat_tables(
                [arrow_table("uploads", _row(u.manifest)) for u in todo.values()]
            )
            apps = [upload_app(h) for h in todo]
            apps += [content_app(u.content_id) for u in todo.values() if _claims(u)]
            try:
                self._write(uploads, "uploads", rows, apps, {"dvse.uploads": len(todo)})
            except CommitFailedError:
                continue  # another writer committed an overlapping upload or content
            for h, u in todo.items():
                out.setdefault(h, Committed(u.status))
            break
        else:
            raise DvseError(f"{self.uri}: the manifest commit kept conflicting; try again")
        # after the commit point: a manifest never changes, so rows removed now cannot
        # belong to an upload that another writer commits as ingested later
        days = {h: u.manifest.get("day") for h, u in todo.items() if u.status != "ingested"}
        self._remove_rows(days | self._not_ingested(by_others))
        return out

    def _not_ingested(self, hashes: Iterable[str]) -> dict[str, str]:
        """Of these committed uploads, those whose manifest row says other than
        ``ingested``: upload -> its day."""
        import pyarrow.compute as pc

        hashes = list(hashes)
        if not hashes:
            return {}
        rows = self.read(
            "uploads",
            pc.field("upload_hash").isin(hashes) & (pc.field("status") != "ingested"),
            ["upload_hash", "day"],
        )
        return dict(zip(*(rows.column(c).to_pylist() for c in ("upload_hash", "day")), strict=True))

    def _claim_content(self, uploads, todo: dict[str, UploadRows]) -> dict[str, str]:
        """The ingested uploads of ``todo`` whose content another upload holds (committed
        at the snapshot ``uploads``, or earlier in this batch): upload -> owner."""
        import pyarrow.compute as pc

        lost, seen = {}, {}
        for h, u in todo.items():
            if not _claims(u):
                continue
            if holds(uploads, content_app(u.content_id)):
                # read at the same snapshot: the commit's conflict check starts from it
                owner = (
                    uploads.to_pyarrow_dataset()
                    .to_table(
                        filter=(pc.field("content_id") == u.content_id)
                        & (pc.field("status") == "ingested"),
                        columns=["upload_hash"],
                    )
                    .column(0)
                )
                lost[h] = owner[0].as_py() if len(owner) else "(unknown)"
            elif u.content_id in seen:
                lost[h] = seen[u.content_id]
            else:
                seen[u.content_id] = h
        return lost

    def _remove_rows(self, days: dict[str, str]) -> None:
        """Delete the rows of the uploads ``days`` names (upload -> day) from each data
        table that holds them (the upload's transaction is in its log): one rewrite per
        table, of the files of those days whose statistics admit those uploads; nothing
        where none of their rows is left (removed already)."""
        import pyarrow.compute as pc

        for table in DATA_TABLES if days else ():
            dt = self.table(table)
            held = sorted(h for h in days if holds(dt, upload_app(h)))
            if not held:
                continue
            wanted = {days[h] for h in held}

            def choose(files, held=held, table=table, wanted=wanted):
                if table in PARTITIONS:
                    files = files.filter(pc.field("partition.day").isin(list(wanted)))
                return _files_holding(files, "upload_hash", held)

            self.rewrite(
                table,
                choose,
                lambda t, held=held: t.filter(~pc.field("upload_hash").isin(held)),
                op="delete",
                only_if_changed=True,
            )

    def stray_rows(self) -> dict[str, dict[str, list[str]]]:
        """Rows in a data table that the catalog does not show: ``waiting`` (no manifest
        row: an ingestion in flight, or killed before its commit point; its rerun
        completes it) and ``not_ingested`` (the manifest says duplicate or quarantined: a
        run killed before removing them; optimize does)."""
        con = self.connect()
        out: dict[str, dict[str, list[str]]] = {"waiting": {}, "not_ingested": {}}
        for table in DATA_TABLES:
            rows = con.sql(
                f"SELECT DISTINCT r.upload_hash, u.status FROM {RAW}{table} AS r "
                "LEFT JOIN uploads AS u USING (upload_hash) ORDER BY 1"
            ).fetchall()
            for h, status in rows:
                if status is None:
                    out["waiting"].setdefault(table, []).append(h)
                elif status != "ingested":
                    out["not_ingested"].setdefault(table, []).append(h)
        return out

    def _append_once(self, table: str, rows: dict[str, pa.Table]) -> None:
        """Append each upload's rows unless the table holds them already (its app
        transaction is in the log); a concurrent writer's overlap conflicts, and the
        retry skips what it committed."""
        from deltalake.exceptions import CommitFailedError

        for _ in range(MAX_COMMIT_ATTEMPTS):
            dt = self.table(table)
            todo = {h: t for h, t in rows.items() if not holds(dt, upload_app(h))}
            todo = {h: t for h, t in todo.items() if t.num_rows}
            if not todo:
                return
            data = pa.concat_tables(list(todo.values()), promote_options="permissive")
            try:
                self._write(dt, table, data, [upload_app(h) for h in todo])
                return
            except CommitFailedError:
                continue
        raise DvseError(f"{self.table_uri(table)}: the commit kept conflicting; try again")

    def _write(
        self, dt, table: str, data: pa.Table, apps: list[str], meta: dict | None = None
    ) -> None:
        """Append ``data`` as one commit carrying the app transactions ``apps`` (each at
        the version that holds it: :func:`holds`), a file per partition
        (pipeline.delta_files)."""
        from pipeline import delta_files

        parts = PARTITIONS.get(table, [])
        store = self.store.child(table)
        data = arrow_table(table, data)
        added = [
            delta_files.write_file(store, rows, part, _parquet_options(table))
            for part, rows in _by_partition(data, parts)
        ]
        delta_files.commit(dt, parts, added, [_claim(dt, a) for a in apps], "append", meta=meta)

    def append_migrated(self, table: str, data: pa.Table, apps: list[str]) -> None:
        """Rows of the old layout (pipeline.lake_migrate), with their transactions."""
        self._write(self.table(table), table, data, apps, {"dvse.migrated": "v1"})

    def _retry(self, op) -> None:
        from deltalake.exceptions import CommitFailedError

        for _ in range(MAX_COMMIT_ATTEMPTS):
            try:
                op()
                return
            except CommitFailedError:
                continue
        raise DvseError(f"{self.uri}: a commit kept conflicting; try again")

    # ------------------------------------------------------------------ splits, results
    def write_split(self, digest: str, table: pa.Table) -> None:
        """A split, named by its digest: writing the same split again changes nothing
        (its app transaction ``split:<digest>`` is in the log)."""
        from deltalake.exceptions import CommitFailedError

        app = f"split:{digest}"
        for _ in range(MAX_COMMIT_ATTEMPTS):
            dt = self.table("splits")
            if dt.transaction_version(app) is not None:
                return
            try:
                self._write(dt, "splits", arrow_table("splits", table), [app])
                return
            except CommitFailedError:
                continue
        raise DvseError(f"{self.table_uri('splits')}: the commit kept conflicting; try again")

    def set_latest_split(self, facts: dict) -> None:
        """Remember the split the user made last (``dvse splits``): training's default. A
        property of the ``splits`` table, so it travels in time with it."""
        text = json.dumps(facts, sort_keys=True)
        self._retry(
            lambda: self.table("splits").alter.set_table_properties(
                {"dvse.latest_split": text}, raise_if_not_exists=False
            )
        )

    def latest_split(self) -> dict | None:
        """What :meth:`set_latest_split` stored, ``None`` before the first ``dvse splits``."""
        found = self.table("splits").metadata().configuration.get("dvse.latest_split")
        return json.loads(found) if found else None

    def replace_rows(self, table: str, where: dict[str, str], columns: dict | pa.Table) -> None:
        """Replace the rows of ``table`` that match ``where`` (column = value) by
        ``columns``, in one commit (an evaluation run again replaces its rows)."""
        import pyarrow.compute as pc

        match = None
        for k, v in where.items():
            e = pc.field(k) == v
            match = e if match is None else match & e
        (key, value), *_ = where.items()
        self.rewrite(
            table,
            lambda files: _files_holding(files, key, [value]),
            lambda t: t.filter(~match | match.is_null()),  # NULL is no match: kept
            add=arrow_table(table, columns),
            op="replace",
        )

    def write_results(self, run_id: str, selection: str, columns: dict | pa.Table) -> None:
        """One evaluation's long-form results (replaces an earlier one of the same run and
        data selection)."""
        self.replace_rows("results", {"run_id": run_id, "selection": selection}, columns)

    def write_window_errors(self, run_id: str, selection: str, columns: dict | pa.Table) -> None:
        """One evaluation's per-window errors (replaces an earlier one, as results)."""
        self.replace_rows("window_errors", {"run_id": run_id, "selection": selection}, columns)

    # ------------------------------------------------------------------ key
    def check_key(self, fingerprint: str) -> None:
        """The lake remembers which key pseudonymised it (a fingerprint, never the key, in
        the ``uploads`` table's properties): another key would give every driver and
        device a second pseudonym, so it is refused. A new lake adopts the key it meets
        (one metadata commit: two writers adopting at once conflict, one wins)."""
        from deltalake.exceptions import CommitFailedError

        for _ in range(MAX_COMMIT_ATTEMPTS):
            dt = self.table("uploads")
            known = dt.metadata().configuration.get("dvse.key_fingerprint")
            if known is not None:
                if known != fingerprint:
                    raise ConfigError(
                        f"{self.table_uri('uploads')}: this lake was pseudonymised with another "
                        f"key (fingerprint {known}, this one {fingerprint}); ingesting with it "
                        "would give every driver and device a second pseudonym. Use the "
                        "lake's key (DVSE_SECRET or the workspace's secret.key), or a new "
                        "workspace for a new key."
                    )
                return
            held = self.count("uploads")
            if held:  # a lake with data and no fingerprint: its key is unknown, not new
                raise ConfigError(
                    f"{self.table_uri('uploads')}: holds {held} uploads but records no key "
                    "fingerprint (removed?); adopting this key could give its drivers and "
                    "devices a second pseudonym. Restore the table's dvse.key_fingerprint "
                    "property, or use a new workspace."
                )
            try:
                dt.alter.set_table_properties(
                    {"dvse.key_fingerprint": fingerprint}, raise_if_not_exists=False
                )
            except CommitFailedError:
                continue
        raise DvseError(f"{self.uri}: could not record the key's fingerprint")

    # ------------------------------------------------------------------ maintenance
    def files(self, table: str) -> pa.Table:
        """The table's current data files: path, size, rows, partition values."""
        return pa.table(self.table(table).get_add_actions(flatten=True))

    def optimize(self, tables: Iterable[str] = TABLES, target_mb: float = 128.0) -> list[dict]:
        """Compact each table's small files (one per ingest batch) into files of about
        ``target_mb``, partition by partition, each compacted file sorted by what
        readers filter on (:data:`SORTED_BY`: row groups then prune); files already of half
        that size or more stay. Then a checkpoint, so that a reader loads the log from
        it. Safe beside ingestion: a compaction removes only files it read. Returns one
        report per table (files removed and added, seconds)."""
        import time

        target = int(target_mb * (1 << 20))
        tables = list(tables)
        if set(tables) & set(DATA_TABLES):  # rows a killed run left to remove
            stray = self.stray_rows()["not_ingested"]
            self._remove_rows(self._not_ingested({h for hs in stray.values() for h in hs}))
        reports = []
        for table in tables:
            t0 = time.perf_counter()
            before = self.files(table).num_rows
            removed = added = 0
            for paths in _bins(self.files(table), PARTITIONS.get(table, []), target):
                r, a = self.rewrite(
                    table,
                    lambda files, paths=paths: _files_named(files, paths),
                    lambda t, table=table: (
                        t.sort_by([(c, "ascending") for c in SORTED_BY[table]])
                        if table in SORTED_BY
                        else t
                    ),
                    op="optimize",
                )
                removed, added = removed + r, added + a
            if removed:
                self.table(table).create_checkpoint()
            reports.append(
                {
                    "table": table,
                    "files_before": before,
                    "files_removed": removed,
                    "files_added": added,
                    "files_after": self.files(table).num_rows,
                    "sorted_by": ",".join(SORTED_BY.get(table, [])),
                    "version": self.version(table),
                    "seconds": round(time.perf_counter() - t0, 3),
                }
            )
        return reports

    def rewrite(
        self,
        table: str,
        choose,
        transform,
        add: pa.Table | None = None,
        op: str = "rewrite",
        only_if_changed: bool = False,
        release: Iterable[str] = (),
    ) -> tuple[int, int]:
        """Replace the files ``choose(files)`` picks (rows of :meth:`files`) by
        ``transform`` of their rows, plus the rows ``add``, in one commit
        (pipeline.delta_files: files written by pyarrow, rewrites serialised against
        each other, never against appends); with ``only_if_changed``, nothing is
        committed where ``transform`` keeps every row. The same commit releases the
        application transactions ``release`` the table holds (:func:`holds`; committed
        even where no file changes). An ``optimize`` changes no data (its actions say so:
        ``dataChange`` false). Returns (files removed, added)."""
        from deltalake.exceptions import CommitFailedError

        from pipeline import delta_files

        parts = PARTITIONS.get(table, [])
        store = self.store.child(table)
        data_change = op != "optimize"
        for _ in range(MAX_COMMIT_ATTEMPTS):
            dt = self.table(table)
            apps = [a for a in (_released(dt, r) for r in release) if a is not None]
            chosen = choose(delta_files.file_rows(dt))
            if chosen.num_rows == 0 and (add is None or add.num_rows == 0) and not apps:
                return 0, 0
            old = delta_files.read_files(store, chosen, parts) if chosen.num_rows else None
            kept = transform(old) if old is not None else None
            if (
                only_if_changed
                and add is None
                and kept is not None
                and kept.num_rows == old.num_rows
            ):
                if not apps:
                    return 0, 0
                chosen, kept = chosen.slice(0, 0), None  # the release alone
            new = [t for t in (kept, add) if t is not None]
            data = (
                pa.concat_tables([arrow_table(table, t) for t in new], promote_options="permissive")
                if new
                else None
            )
            added = [
                delta_files.write_file(store, rows, part, _parquet_options(table), data_change)
                for part, rows in _by_partition(data, parts)
            ]
            try:
                delta_files.commit_rewrite(dt, table, parts, chosen, added, op, data_change, apps)
            except CommitFailedError:
                continue  # another rewrite committed first: start again from its snapshot
            return chosen.num_rows, len(added)
        raise DvseError(f"{self.table_uri(table)}: the {op} kept conflicting; try again")

    def find_uploads(self, prefix: str) -> list[str]:
        """The manifest's uploads whose hash starts with ``prefix`` (hex, any case)."""
        rows = (
            self.connect()
            .sql(
                "SELECT upload_hash FROM _raw_uploads WHERE starts_with(upload_hash, $p) "
                "ORDER BY 1",
                params={"p": prefix.lower()},
            )
            .fetchall()
        )
        return [h for (h,) in rows]

    def upload_rows(self, hashes: Iterable[str]) -> tuple[list[str], dict[str, int]]:
        """The trajectories of these uploads (in the tables, committed or not) and the
        rows each table of :data:`ERASED_BY` holds of them."""
        import pyarrow.compute as pc

        hashes = sorted(set(hashes))
        tids = (
            sorted(
                set(
                    self.read(
                        "trajectories", pc.field("upload_hash").isin(hashes), ["trajectory_id"]
                    )
                    .column(0)
                    .to_pylist()
                )
            )
            if hashes
            else []
        )
        keys = {"trajectory_id": tids, "upload_hash": hashes}
        counts = {}
        for table, column in ERASED_BY.items():
            values = keys[column]
            counts[table] = (
                self.read(table, pc.field(column).isin(values), [column]).num_rows if values else 0
            )
        return tids, counts

    def driver_uploads(self, pseudonym: str) -> list[str]:
        """The uploads that hold a trajectory of the driver ``pseudonym`` (committed or
        not)."""
        import pyarrow.compute as pc

        rows = self.read("trajectories", pc.field("driver_pseudonym") == pseudonym, ["upload_hash"])
        return sorted(set(rows.column(0).to_pylist()))

    def release_uploads(
        self, hashes: Iterable[str], op: str = "remove"
    ) -> tuple[list[str], dict[str, int]]:
        """Remove every row of these uploads, and of their trajectories, from every
        table that holds one (:data:`ERASED_BY`, in its order: the manifest last), one
        rewrite per table, of the files whose statistics admit them; each rewrite
        releases the uploads' application transactions in that table (and the manifest's
        their contents' claims), so that the same bytes can be ingested again, exactly
        once. The replaced files stay readable to time travel until :meth:`vacuum`
        deletes them. Returns the trajectories and the rows removed per table."""
        import pyarrow.compute as pc

        hashes = sorted(set(hashes))
        tids, counts = self.upload_rows(hashes)
        keys = {"trajectory_id": tids, "upload_hash": hashes}
        if not hashes:
            return tids, counts
        contents = (
            self.read("uploads", pc.field("upload_hash").isin(hashes), ["content_id"])
            .column(0)
            .drop_null()
            .to_pylist()
        )
        apps = [upload_app(h) for h in hashes]
        for table, column in ERASED_BY.items():
            values = keys[column]
            release = []
            if table in UPLOAD_TABLES:
                release = apps
            elif table == "uploads":
                release = [*apps, *(content_app(c) for c in sorted(set(contents)))]
            if not counts[table] and not release:
                continue
            match = pc.field(column).isin(values)
            self.rewrite(
                table,
                lambda files, column=column, values=values: (
                    _files_holding(files, column, values) if values else files.slice(0, 0)
                ),
                lambda t, match=match: t.filter(~match | match.is_null()),
                op=op,
                only_if_changed=True,
                release=release,
            )
        return tids, counts

    def set_flags(self, upload_hash: str, evaluation_only: bool, training_only: bool) -> int:
        """Set the ingestion flags of every trajectory of an upload (one rewrite of the
        files that hold them; nothing where they carry these flags already). Returns the
        trajectories that changed."""
        import pyarrow.compute as pc

        def reflag(t: pa.Table) -> pa.Table:
            mine = pc.fill_null(pc.equal(t.column("upload_hash"), upload_hash), False)
            for name, value in (
                ("evaluation_only", evaluation_only),
                ("training_only", training_only),
            ):
                i = t.schema.get_field_index(name)
                t = t.set_column(i, name, pc.if_else(mine, value, t.column(name)))
            return t

        rows = self.read(
            "trajectories",
            pc.field("upload_hash") == upload_hash,
            ["evaluation_only", "training_only"],
        ).to_pylist()
        wanted = {"evaluation_only": evaluation_only, "training_only": training_only}
        changing = sum(r != wanted for r in rows)
        if changing:
            self.rewrite(
                "trajectories",
                lambda files: _files_holding(files, "upload_hash", [upload_hash]),
                reflag,
                op="set_flags",
            )
        return changing

    def vacuum(
        self, retention_hours: int = 168, dry_run: bool = False, tables: Iterable[str] = TABLES
    ) -> list[dict]:
        """Delete the files no version of the last ``retention_hours`` reads (replaced by
        optimize, or written by a commit that lost a race); versions older than that can
        no longer be read (time travel ends there). Also drops log entries past the log
        retention (30 days) once a checkpoint covers them."""
        reports = []
        for table in tables:
            dt = self.table(table)
            gone = dt.vacuum(
                retention_hours=retention_hours,
                dry_run=dry_run,
                enforce_retention_duration=False,
                # full: also the files no commit references (a lost race's, a killed
                # writer's), but never with no retention: an ingestion in flight writes
                # its files before its commit references them
                full=retention_hours >= 1,
            )
            if not dry_run:
                dt.cleanup_metadata()
            reports.append({"table": table, "files_deleted": len(gone), "dry_run": dry_run})
        return reports

    def describe(self) -> list[dict]:
        """Each table's version, files, rows and bytes, and its last operation."""
        out = []
        for table in TABLES:
            dt = self.table(table)
            files = self.files(table)
            last = next(iter(dt.history(1)), {})
            out.append(
                {
                    "table": table,
                    "version": dt.version(),
                    "files": files.num_rows,
                    "rows": int(sum(files.column("num_records").to_pylist() or [0]))
                    if files.num_rows
                    else 0,
                    "megabytes": round(sum(files.column("size_bytes").to_pylist()) / 1e6, 3),
                    "partitions": ",".join(PARTITIONS.get(table, [])),
                    "last_operation": last.get("operation", ""),
                }
            )
        return out

    # ------------------------------------------------------------------ reading
    def connect(self):
        """A DuckDB connection with the catalog views of ``sql/catalog.sql`` over the
        tables at this lake's versions (each table registered as ``_raw_<table>``, read
        through ``pyarrow.dataset``: no DuckDB extension involved)."""
        import duckdb

        con = duckdb.connect()
        for table in TABLES:
            con.register(f"{RAW}{table}", self.dataset(table))
        con.execute(sql_text("catalog"))
        con.execute(sql_text("windows"))
        return con


def _parquet_options(table: str) -> dict:
    """How :mod:`pipeline.delta_files` writes a file of ``table`` (as appends do)."""
    strings = [f.name for f in SCHEMAS[table] if pa.types.is_string(f.type)]
    return {
        "compression": "zstd",
        "compression_level": 1,
        "row_group_size": 1 << 20,
        "use_dictionary": strings,
        # row-group statistics where readers prune (ids, seconds, times), not on the
        # floats: nothing filters on a sample's x, and writing them costs time
        "write_statistics": [f.name for f in SCHEMAS[table] if not pa.types.is_floating(f.type)],
    }


def _files_holding(files: pa.Table, column: str, values: list[str]) -> pa.Table:
    """The files whose statistics do not rule out holding one of ``values`` in ``column``
    (no statistics: every file)."""
    if files.num_rows == 0:
        return files
    lo = (
        files.column(f"min.{column}").to_pylist() if f"min.{column}" in files.column_names else None
    )
    hi = (
        files.column(f"max.{column}").to_pylist() if f"max.{column}" in files.column_names else None
    )
    keep = []
    for i in range(files.num_rows):
        if lo is None or hi is None or lo[i] is None or hi[i] is None:
            keep.append(True)
        else:
            keep.append(any(lo[i] <= v <= hi[i] for v in values))
    return files.filter(pa.array(keep, pa.bool_()))


def _files_named(files: pa.Table, paths: set[str]) -> pa.Table:
    return files.filter(pa.array([p in paths for p in files.column("path").to_pylist()]))


def _bins(files: pa.Table, keys: list[str], target: int) -> list[set[str]]:
    """Small files (under half ``target``) grouped per partition into bins of about
    ``target`` bytes; a bin of one file is no compaction and is left out."""
    if files.num_rows == 0:
        return []
    paths = files.column("path").to_pylist()
    sizes = files.column("size_bytes").to_pylist()
    cols = [files.column(f"partition.{k}").to_pylist() for k in keys]
    by_part: dict[tuple, list[tuple[str, int]]] = {}
    for i, (p, size) in enumerate(zip(paths, sizes, strict=True)):
        if size < target // 2:
            by_part.setdefault(tuple(c[i] for c in cols), []).append((p, size))
    bins = []
    for small in by_part.values():
        current, total = set(), 0
        for p, size in sorted(small):
            if current and total + size > target:
                bins.append(current)
                current, total = set(), 0
            current.add(p)
            total += size
        bins.append(current)
    return [b for b in bins if len(b) > 1]


def _by_partition(data: pa.Table | None, keys: list[str]):
    """``(partition values, rows)`` of each partition of ``data``."""
    if data is None or data.num_rows == 0:
        return
    if not keys:
        yield {}, data
        return
    import pyarrow.compute as pc

    values = data.column(keys[0]).cast(pa.string())
    distinct = sorted(pc.unique(values).to_pylist())
    if len(distinct) == 1:  # one upload's rows: one day, no copy
        yield {keys[0]: distinct[0]}, data
        return
    for v in distinct:
        yield {keys[0]: v}, data.filter(pc.equal(values, v))


def _row(manifest: dict) -> dict:
    return {k: [v] for k, v in manifest.items()}


def _claims(u: UploadRows) -> bool:
    return u.status == "ingested" and bool(u.content_id)
