"""A Delta table's data files, written by ``pyarrow.parquet`` and committed by delta-rs.

Every file of the lake is written here, and committed through
``DeltaTable.create_write_transaction`` (add actions with their statistics; for a rewrite,
the files it replaces removed in the same log entry):

* Appends: ``pq.write_table`` writes a batch of uploads' rows about twice as fast as
  delta-rs's writer here (``benchmarks/performance/bench_lake.py``), dictionary-encoded
  strings as they come.
* Rewrites (compaction, deletes, replacements): delta-rs's own ``optimize``, ``delete``,
  ``update`` and predicate ``overwrite`` run on DataFusion and write their string columns
  as Arrow ``string_view``; ``pyarrow.dataset`` (what DuckDB reads the lake through)
  cannot compare a ``string_view`` column with a string literal, so every filtered read
  of a table holding such a file fails (``Function 'equal' has no kernel matching input
  types (string, string_view)``).

Every rewrite of a table carries the application transaction ``maintenance:<table>`` at
the next version, so two rewrites (two ``dvse lake optimize``, an optimize and a delete)
conflict in the log and the later one starts again from the new snapshot, while appends
(ingestion) never conflict with a rewrite: a rewrite removes only files it read.
"""

from __future__ import annotations

import datetime as dt
import functools
import json
import operator
import time
import uuid
from collections.abc import Callable
from urllib.parse import quote, unquote

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline.storage import Store

STAT_STRING_MAX = 64  # longer strings get no min/max statistics (delta-rs keeps 32 chars)


def maintenance_app(table: str) -> str:
    return f"maintenance:{table}"


def stats_json(t: pa.Table) -> str:
    """The Delta ``stats`` of one file: row count, null counts, and min/max of the
    columns readers prune on (strings, integers, timestamps; not floats, whose NaN have
    no order)."""
    mins, maxs, nulls = {}, {}, {}
    for name in t.column_names:
        col = t.column(name)
        nulls[name] = col.null_count
        if pa.types.is_dictionary(col.type):  # bounds from the dictionaries: no decoding
            col = pa.chunked_array([c.dictionary for c in col.chunks], col.type.value_type)
        typ = col.type
        if not (pa.types.is_string(typ) or pa.types.is_integer(typ) or pa.types.is_timestamp(typ)):
            continue
        if col.null_count == len(col):
            continue
        mm = pc.min_max(col)
        lo, hi = mm["min"].as_py(), mm["max"].as_py()
        if pa.types.is_string(typ) and max(len(lo), len(hi)) > STAT_STRING_MAX:
            continue
        if pa.types.is_timestamp(typ):
            lo, hi = (v.astimezone(dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ") for v in (lo, hi))
        mins[name], maxs[name] = lo, hi
    return json.dumps(
        {"numRecords": t.num_rows, "minValues": mins, "maxValues": maxs, "nullCount": nulls},
        default=str,
    )


def file_rows(dt_) -> pa.Table:
    """The table's current files (add actions, flattened) at the snapshot ``dt_``."""
    return pa.table(dt_.get_add_actions(flatten=True))


def dataset(dt_):
    """The ``pyarrow.dataset`` of the snapshot ``dt_``'s files, each file's guarantee
    made of what its statistics hold: its partition values, and the minimum and maximum
    of the columns that have them. (``DeltaTable.to_pyarrow_dataset`` also writes
    ``column >= null`` for a column without statistics, the floats and booleans here: a
    filter on such a column then prunes every file and finds no row, deltalake 1.7.)"""
    import pyarrow.dataset as ds

    base = dt_.to_pyarrow_dataset()  # its filesystem, format and schema
    files = file_rows(dt_)
    names = set(files.column_names)
    schema = base.schema
    rows = files.to_pylist()
    by_path = {unquote(r["path"]): r for r in rows} | {r["path"]: r for r in rows}
    fragments = []
    for frag in base.get_fragments():
        row = by_path[frag.path]
        terms = []  # partition values first: the scanner fills those columns from them
        for f in sorted(schema, key=lambda f: f"partition.{f.name}" not in names):
            part = f"partition.{f.name}"
            if part in names:
                value = row[part]
                e = (
                    pc.field(f.name).is_null()
                    if value is None
                    else (pc.field(f.name) == pa.scalar(value).cast(f.type))
                )
                terms.append(e)
                continue
            lo, hi = row.get(f"min.{f.name}"), row.get(f"max.{f.name}")
            if lo is None or hi is None:
                continue  # no statistics: no guarantee
            bounds = (pc.field(f.name) >= pa.scalar(lo).cast(f.type)) & (
                pc.field(f.name) <= pa.scalar(hi).cast(f.type)
            )
            if row.get(f"null_count.{f.name}"):
                bounds = bounds | pc.field(f.name).is_null()
            terms.append(bounds)
        guarantee = functools.reduce(operator.and_, terms) if terms else pc.scalar(True)
        fragments.append(
            base.format.make_fragment(frag.path, base.filesystem, partition_expression=guarantee)
        )
    return ds.FileSystemDataset(fragments, schema, base.format, base.filesystem)


def read_files(table_store: Store, files: pa.Table, partitions: list[str]) -> pa.Table:
    """The rows of the files listed (rows of :func:`file_rows`), partition values as
    columns."""
    fs, base = table_store.filesystem()
    parts = []
    for i, path in enumerate(files.column("path").to_pylist()):
        t = pq.read_table(f"{base}/{unquote(path)}", filesystem=fs)
        t = t.cast(  # as the table's schema has them: dictionary-encoded strings decoded
            pa.schema(
                pa.field(f.name, f.type.value_type) if pa.types.is_dictionary(f.type) else f
                for f in t.schema
            )
        )
        for k in partitions:
            value = files.column(f"partition.{k}")[i].as_py()
            t = t.append_column(k, pa.repeat(pa.scalar(value, pa.string()), t.num_rows))
        parts.append(t)
    return pa.concat_tables(parts, promote_options="permissive") if parts else None


def write_file(
    table_store: Store,
    data: pa.Table,
    partition: dict[str, str],
    write_options: dict,
    data_change: bool = True,
):
    """One data file (partition columns left out, as Delta keeps them in the path) and
    its add action."""
    from deltalake.transaction import AddAction

    fs, base = table_store.filesystem()
    folder = "/".join(f"{k}={quote(str(v), safe='')}" for k, v in partition.items())
    name = f"part-00000-{uuid.uuid4()}-c000.zstd.parquet"
    rel = f"{folder}/{name}" if folder else name
    data = data.drop_columns([k for k in partition if k in data.column_names])
    if folder:
        fs.create_dir(f"{base}/{folder}", recursive=True)
    with fs.open_output_stream(f"{base}/{rel}") as out:
        pq.write_table(data, out, **write_options)
    size = fs.get_file_info(f"{base}/{rel}").size
    now = int(time.time() * 1000)
    return AddAction(rel, size, dict(partition), now, data_change, stats_json(data))


def commit(
    dt_,
    partitions: list[str],
    added: list,
    apps: list[tuple[str, int]],
    op: str,
    removed: pa.Table | None = None,
    meta: dict | None = None,
    data_change: bool = True,
) -> None:
    """Add ``added`` (and remove ``removed``, file rows of the snapshot ``dt_``) in one
    log entry carrying the application transactions ``apps`` ((app id, version)):
    raises ``CommitFailedError`` where a commit since the snapshot carried one of them."""
    from deltalake import CommitProperties, Transaction
    from deltalake.transaction import RemoveAction

    now = int(time.time() * 1000)
    removes = []
    if removed is not None:
        sizes = removed.column("size_bytes").to_pylist()
        for i, path in enumerate(removed.column("path").to_pylist()):
            values = {k: removed.column(f"partition.{k}")[i].as_py() for k in partitions}
            removes.append(RemoveAction(path, data_change, now, sizes[i], values or None))
    dt_.create_write_transaction(
        [*removes, *added],
        "append",
        dt_.schema(),
        partition_by=partitions or None,
        commit_properties=CommitProperties(
            app_transactions=[Transaction(a, v) for a, v in apps],
            custom_metadata={"dvse.operation": op, **(meta or {})},
        ),
    )


def commit_rewrite(
    dt_,
    table: str,
    partitions: list[str],
    removed: pa.Table,
    added: list,
    op: str,
    data_change: bool = True,
    apps: list[tuple[str, int]] = (),
) -> None:
    """:func:`commit` of a rewrite, serialised against every other rewrite of the table
    (``maintenance:<table>`` at the next version), carrying the application transactions
    ``apps`` too (an upload's release); a compaction changes no data."""
    k = dt_.transaction_version(maintenance_app(table)) or 0
    apps = [(maintenance_app(table), k + 1), *apps]
    commit(dt_, partitions, added, apps, op, removed, data_change=data_change)


def select(files: pa.Table, keep: Callable[[int], bool]) -> pa.Table:
    return files.filter(pa.array([keep(i) for i in range(files.num_rows)], pa.bool_()))
