"""The analysts' SQL: read-only, on the lake's committed rows, nothing else.

``dvse query`` (and the named queries of ``sql/``) run here. Two locks, so that neither
alone has to be perfect:

1. The connection (:func:`connect`): the catalog views over the lake's Delta tables
   (registered Arrow datasets: DuckDB itself opens no file), then DuckDB's own sandbox:
   no file readable at all (``enable_external_access = false``, no allowed directory),
   no Python object scanned by name, no extension installed or loaded, and the
   configuration locked (``lock_configuration``), so a query cannot lift any of it.
2. The statement (:func:`check`): only ``SELECT`` (and ``EXPLAIN`` of one) runs: no
   ``COPY``, ``ATTACH``, ``CREATE``, ``INSERT``, ``SET``, ``PRAGMA``, ``INSTALL``; its
   relations must be the catalog's views and macros or the query's own CTEs (no
   ``read_parquet``, ``glob``, ``query()``, no ``FROM 'path/file.parquet'``, and no
   table as stored, ``_raw_*``: those could show rows the manifest never committed), and
   no function that reads files or the environment (``read_text``, ``read_blob``,
   ``getenv``).

DuckDB's own advice for untrusted SQL is a process sandbox on top; here the analyst is a
colleague with a shell account, and the locks keep a query from changing or leaking what
the lake does not show.
"""

from __future__ import annotations

import json

from pipeline.errors import DvseError
from pipeline.lake import RAW, Lake

TABLE_FUNCTIONS = {"windows", "latest_breakdown", "range", "generate_series", "unnest"}
DENIED_FUNCTIONS = {"read_text", "read_blob", "getenv"}
STATEMENTS = {"SELECT", "EXPLAIN"}


def connect(lake: Lake):
    """A connection with the lake's catalog views that reads nothing but the lake."""
    con = lake.connect()
    con.execute("SET enable_external_access = false")
    con.execute("SET python_enable_replacements = false")
    con.execute("SET autoinstall_known_extensions = false")
    con.execute("SET autoload_known_extensions = false")
    con.execute("SET lock_configuration = true")
    return con


def check(con, sql: str) -> None:
    """Refuse ``sql`` unless every statement is a read of the catalog (DvseError says
    which part is refused and what is allowed)."""
    import duckdb

    try:
        statements = con.extract_statements(sql)
    except duckdb.Error as exc:
        raise DvseError(f"query failed: {str(exc).splitlines()[0]}") from None
    if not statements:
        raise DvseError("query: no statement given")
    for st in statements:
        kind = st.type.name
        if kind not in STATEMENTS:
            raise DvseError(
                f"query: {kind} statements are refused; `dvse query` is read-only "
                "(SELECT over the catalog views, see `dvse query --help`)"
            )
    tree = json.loads(con.sql("SELECT json_serialize_sql($q)", params={"q": sql}).fetchall()[0][0])
    if tree.get("error"):  # EXPLAIN and friends do not serialise: check their text
        body = sql.split(None, 1)[1] if len(sql.split(None, 1)) > 1 else ""
        if not body.strip() or body.strip().upper().startswith("EXPLAIN"):
            raise DvseError("query: only EXPLAIN SELECT ... is allowed")
        check(con, body)
        return
    _walk(tree)


def _walk(node) -> None:
    if isinstance(node, list):
        for x in node:
            _walk(x)
        return
    if not isinstance(node, dict):
        return
    kind = node.get("type")
    if kind == "TABLE_FUNCTION":
        name = str((node.get("function") or {}).get("function_name", "")).lower()
        if name not in TABLE_FUNCTIONS:
            raise DvseError(
                f"query: table function {name}() is refused; read the catalog views "
                f"(uploads, trajectories, gnss, ...) and the macros "
                f"{', '.join(sorted(TABLE_FUNCTIONS))}"
            )
    elif kind == "BASE_TABLE":
        name = str(node.get("table_name", ""))
        if name.lower().startswith(RAW):
            raise DvseError(
                f"query: {name!r} is a table as stored; read the catalog views instead (they "
                "show what the manifest committed)"
            )
        if "/" in name or "\\" in name or "." in name:
            raise DvseError(
                f"query: {name!r} names a file; read the catalog views instead (a data "
                "file may hold rows its manifest never committed)"
            )
    if node.get("class") == "FUNCTION":
        name = str(node.get("function_name", "")).lower()
        if name in DENIED_FUNCTIONS:
            raise DvseError(f"query: {name}() is refused (it reads outside the lake)")
    for value in node.values():
        if isinstance(value, dict | list):
            _walk(value)
