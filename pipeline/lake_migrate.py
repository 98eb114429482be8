"""``dvse lake migrate``: a lake of the old layout (schema version 1) to Delta tables, in place.

The old layout (until 2026-12-17) kept one Parquet file per upload and table::

    lake/_meta.json  {"schema_version": 1}      lake/_key.json  the key's fingerprint
    lake/<table>/_schema.parquet                 lake/<table>/day=<day>/<upload_hash>.parquet
    lake/splits/kind=<kind>/<digest>.parquet     lake/splits/_latest.json
    lake/results/run=<run>/<key>.parquet         lake/_content/, lake/_locks/

Migration, each step safe to interrupt and to run again:

1. Every old entry moves into ``lake/_v1/`` (renames; nothing is copied or deleted).
2. The Delta tables are created beside it, and each old file that the old catalog showed
   (manifests, and the files of uploads whose manifest committed them) is appended with
   the application transaction ``migrate:<path>``: a rerun appends nothing twice. The
   manifests' commits also carry ``upload:<hash>`` and ``content:<id>``, so that
   ingestion after the migration sees every upload and recording it saw before.
3. Every table is compared with what the old catalog showed: the same row count and the
   same content hash (an order-free sum of per-row MD5s over the old columns), and the
   report is written to ``lake/_v1/_migrated.json``. Until then the lake is refused by
   every command; after it, ``lake/_v1/`` may be deleted (``--remove-old``).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import atomic
from pipeline.errors import DvseError
from pipeline.lake import OLD_LAYOUT_DONE as DONE
from pipeline.lake import OLD_LAYOUT_FOLDER as OLD
from pipeline.lake import (
    SCHEMAS,
    TABLES,
    Lake,
    arrow_table,
    content_app,
    upload_app,
)
from pipeline.lake import layout_state as state

OLD_ENTRIES = ("_meta.json", "_key.json", "_content", "_locks", *TABLES)
BATCH_FILES, BATCH_BYTES = 64, 256 << 20


@dataclass
class TableCheck:
    table: str
    files: int = 0  # old files migrated
    left_out: int = 0  # old files of uploads never committed (a killed ingestion's)
    rows_old: int = 0
    rows_new: int = 0
    hash_old: str = ""
    hash_new: str = ""

    @property
    def equal(self) -> bool:
        return self.rows_old == self.rows_new and self.hash_old == self.hash_new


@dataclass
class Migration:
    lake: str
    already: bool = False
    tables: list[TableCheck] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(t.equal for t in self.tables)

    def to_dict(self) -> dict:
        return {
            "lake": self.lake,
            "ok": self.ok,
            "tables": [{**t.__dict__, "equal": t.equal} for t in self.tables],
        }


def migrate(
    root: Path, on_file: Callable[[str], None] | None = None, remove_old: bool = False
) -> Migration:
    """Convert the lake at ``root`` (see the module's docstring)."""
    root = Path(root)
    found = state(root)
    if found == "current":
        raise DvseError(f"{root}: no lake of the old layout here (nothing to migrate)")
    if found == "migrated":
        report = Migration(str(root), already=True)
        saved = json.loads((root / OLD / DONE).read_text())
        for t in saved["tables"]:
            report.tables.append(TableCheck(**{k: t[k] for k in TableCheck.__dataclass_fields__}))
        if remove_old and report.ok:
            shutil.rmtree(root / OLD)
        return report
    old = root / OLD
    old.mkdir(exist_ok=True)
    for name in OLD_ENTRIES:  # step 1: renames only
        src = root / name
        if src.exists() and not (src / "_delta_log").is_dir():
            src.rename(old / name)
    lake = Lake(root, migrating=True)
    for table in TABLES:
        lake.table(table)
    key = old / "_key.json"
    if key.is_file():
        lake.check_key(json.loads(key.read_text())["fingerprint"])
    manifests = _manifests(old)
    report = Migration(str(root))
    for table in TABLES:
        files, left = _committed_files(old, table, manifests)
        _append(lake, table, old, files, manifests, on_file)
        report.tables.append(_check(lake, old, table, files, len(left)))
    latest = old / "splits" / "_latest.json"
    if latest.is_file() and lake.latest_split() is None:
        lake.set_latest_split(json.loads(latest.read_text()))
    if report.ok:
        atomic.write_bytes(old / DONE, json.dumps(report.to_dict(), indent=2).encode())
        if remove_old:
            shutil.rmtree(old)
    return report


def _manifests(old: Path) -> dict[str, tuple[str, str | None]]:
    """upload hash -> (status, content id) of every old manifest."""
    out = {}
    for p in sorted((old / "uploads").glob("day=*/*.parquet")):
        t = pq.read_table(p)
        cid = t.column("content_id")[0].as_py() if "content_id" in t.column_names else None
        out[p.stem] = (t.column("status")[0].as_py(), cid)
    return out


def _committed_files(old: Path, table: str, manifests: dict) -> tuple[list[Path], list[Path]]:
    """The old files of ``table`` the old catalog showed, and those it hid."""
    base = old / table
    if not base.is_dir():
        return [], []
    files = sorted(p for p in base.rglob("*.parquet") if p.name != "_schema.parquet")
    if table in ("splits", "results", "uploads"):
        return files, []
    wanted = "quarantined" if table == "quarantine" else "ingested"
    keep = [p for p in files if manifests.get(p.stem, ("",))[0] == wanted]
    return keep, [p for p in files if p not in keep]


def _rows(table: str, path: Path) -> pa.Table:
    """One old file as rows of the Delta table (imu and gnss gain ``upload_hash``, the
    file's name; columns added since schema 1 read NULL)."""
    t = pq.read_table(path)
    cols = {n: t.column(n) for n in t.column_names}
    for n, c in list(cols.items()):
        if pa.types.is_dictionary(c.type):
            cols[n] = c.cast(c.type.value_type)
    if table in ("imu", "gnss"):
        cols["upload_hash"] = pa.repeat(pa.scalar(path.stem), t.num_rows)
    return arrow_table(table, {k: v for k, v in cols.items() if k in SCHEMAS[table].names})


def _append(lake: Lake, table: str, old: Path, files: list[Path], manifests: dict, on_file) -> None:
    dt = lake.table(table)
    todo = [p for p in files if dt.transaction_version(_app(old, p)) is None]
    batch: list[Path] = []
    size = 0
    for i, p in enumerate(todo):
        batch.append(p)
        size += p.stat().st_size
        if len(batch) >= BATCH_FILES or size >= BATCH_BYTES or i == len(todo) - 1:
            apps = [_app(old, b) for b in batch]
            if table in ("imu", "gnss", "trajectories", "quarantine", "uploads"):
                apps += [upload_app(b.stem) for b in batch]
            if table == "uploads":
                apps += [
                    content_app(manifests[b.stem][1])
                    for b in batch
                    if manifests[b.stem][0] == "ingested" and manifests[b.stem][1]
                ]
            data = pa.concat_tables([_rows(table, b) for b in batch])
            lake.append_migrated(table, data, apps)
            for b in batch:
                if on_file:
                    on_file(f"{table}: {b.relative_to(old)}")
            batch, size = [], 0


def _app(old: Path, path: Path) -> str:
    return f"migrate:{path.relative_to(old).as_posix()}"


def _check(lake: Lake, old: Path, table: str, files: list[Path], left_out: int) -> TableCheck:
    """Row count and content hash of the old files against the Delta table."""
    import duckdb

    cols = _old_columns(files, table)
    check = TableCheck(table, len(files), left_out)
    con = duckdb.connect()
    row = "CAST(ROW(" + ", ".join(f'"{c}"::VARCHAR' for c in cols) + ") AS VARCHAR)"
    digest = (
        f"SELECT count(*), coalesce(sum(md5_number_lower({row})), 0), "
        f"coalesce(sum(md5_number_upper({row})), 0) FROM src"
    )
    if files:
        names = "[" + ", ".join("'" + str(p).replace("'", "''") + "'" for p in files) + "]"
        con.execute(
            f"CREATE VIEW src AS SELECT * FROM read_parquet({names}, union_by_name = true, "
            "hive_partitioning = false)"
        )
        n, lo, hi = con.sql(digest).fetchall()[0]
    else:
        n, lo, hi = 0, 0, 0
    check.rows_old, check.hash_old = n, f"{hi:x}:{lo:x}"
    con.register("delta_src", lake.dataset(table))
    con.execute("CREATE OR REPLACE VIEW src AS SELECT * FROM delta_src")
    n, lo, hi = con.sql(digest).fetchall()[0] if cols else (lake.count(table), 0, 0)
    check.rows_new, check.hash_new = n, f"{hi:x}:{lo:x}"
    return check


def _old_columns(files: list[Path], table: str) -> list[str]:
    """The columns the old files hold, of those the table has (in its order)."""
    have: set[str] = set()
    for p in files:
        have |= set(pq.read_schema(p).names)
    return [n for n in SCHEMAS[table].names if n in have]
