"""Vectorised parsing of text tables with malformed rows dropped and counted."""

from __future__ import annotations

import contextlib
import io
import re
import sys
import threading
from collections import Counter

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv

from pipeline.errors import Rejected
from pipeline.formats.source import Upload

NUMBER = (
    r"^\s*([-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?"
    r"|[-+]?(nan|NaN|NAN|inf|Inf|INF|infinity|Infinity))\s*$"
)
INTEGER = r"^\s*[-+]?\d{1,18}\s*$"  # what an int64 holds (19 digits may overflow)
BLOCK = 8 << 20  # lines longer than this are not sensor data
MAX_BAD_ROWS = 10  # a few corrupt rows are dropped and counted ...
MAX_BAD_FRACTION = 0.01  # ... but a file with more than this is rejected


def skipping_into(store: list[str]):
    """An Arrow CSV invalid-row handler: keep each bad row's text in ``store``, skip it."""

    def handler(row) -> str:
        store.append(row.text)
        return "skip"

    return handler


def lines(data: bytes, name: str) -> pa.Array:
    """The non-empty lines of a text file as one string array (no CSV semantics)."""
    if b"\0" in data[:4096]:
        raise Rejected("not_text", f"{name}: binary data where text was expected")
    try:
        table = pacsv.read_csv(
            pa.py_buffer(data),
            read_options=pacsv.ReadOptions(column_names=["line"], block_size=BLOCK),
            parse_options=pacsv.ParseOptions(
                delimiter="\x1f", quote_char=False, escape_char=False, newlines_in_values=False
            ),
            convert_options=pacsv.ConvertOptions(column_types={"line": pa.large_string()}),
        )
    except pa.ArrowInvalid as exc:
        raise Rejected(
            "parse_error", f"{name}: not readable as text lines ({_short(exc)})"
        ) from None
    return table.column("line").combine_chunks()


_ROW_ECHO = re.compile(r"(got \d+(?: columns)?):.*$")  # Arrow quotes the offending row


def _short(exc: Exception) -> str:
    """A parser's complaint without the row it quotes (upload content)."""
    return _ROW_ECHO.sub(r"\1", str(exc).splitlines()[0])[:200]


THREADED_BYTES = 256 << 20  # members up to this size are parsed on every core
MAX_ROWS = 2_500_000  # per table: 3.5 h at 200 Hz; keeps an ingest under 1 GB (bench_bounds)


class Columns:
    """Typed columns gathered batch by batch, with the count of rows dropped on the way;
    judged once, over the whole table, by :meth:`result`."""

    def __init__(self, name: str, fields) -> None:
        self.name, self.fields = name, list(fields)
        self.parts: list[dict[str, np.ndarray]] = []
        self.rows = 0  # every row seen, bad ones included
        self.bad = 0

    def add(self, out: dict[str, np.ndarray], n_rows: int, n_bad: int) -> None:
        self.rows += n_rows
        self.bad += n_bad
        if self.bad > MAX_BAD_FRACTION * MAX_ROWS:  # the verdict cannot change: stop now
            count_bad(self.bad, self.rows, self.name, self.fields, Counter())
        if self.rows > MAX_ROWS:
            raise Rejected(
                "too_long",
                f"{self.name}: more than {MAX_ROWS} rows (expected at most {MAX_ROWS}: "
                "3.5 hours at 200 Hz keep ingestion under 1 GB; split longer recordings)",
            )
        if out:
            self.parts.append(out)

    def result(self, dropped: Counter) -> dict[str, np.ndarray]:
        count_bad(self.bad, self.rows, self.name, self.fields, dropped)
        out = {}
        for k in list(self.parts[0]) if self.parts else []:  # each column's parts freed
            out[k] = np.concatenate([p.pop(k) for p in self.parts])  # as it is joined
        self.parts = []
        return out


def columns_xyz(cols: dict[str, np.ndarray], keys) -> np.ndarray:
    """Three columns of ``cols`` as one (n, 3) array, each taken out of ``cols`` as it is
    copied (one column's worth of extra memory, not three)."""
    keys = list(keys)
    out = np.empty((len(cols[keys[0]]), 3), dtype=np.float64)
    for i, k in enumerate(keys):
        out[:, i] = cols.pop(k)
    return out


def header_names(head: bytes, name: str) -> list[str]:
    """The CSV's column names as Arrow reads them, from its first line only (``head``:
    the file's first bytes)."""
    first = head[: head.find(b"\n") + 1] or head
    try:
        first.decode("utf-8")
    except UnicodeDecodeError:
        raise Rejected(
            "not_text", f"{name}: the header row is not UTF-8 text (expected a CSV header)"
        ) from None
    try:
        reader = pacsv.open_csv(
            pa.py_buffer(first), read_options=pacsv.ReadOptions(block_size=1 << 16)
        )
    except pa.ArrowInvalid as exc:
        raise Rejected("parse_error", f"{name}: not a readable CSV ({_short(exc)})") from None
    return reader.schema.names


def read_csv(
    up: Upload,
    member: str,
    name: str,
    required: dict[str, pa.DataType],
    dropped: Counter,
    nullable: tuple[str, ...] = (),
) -> dict[str, np.ndarray]:
    """Read a headered CSV member of ``up``; ``required`` columns are parsed as numbers.

    The header is checked first (a missing column costs 64 KiB, not the file); then the
    file streams through Arrow's reader batch by batch, only the required columns kept, at
    most :data:`MAX_ROWS` rows. Rows with the wrong number of fields or an unparsable
    number are dropped and counted under ``dropped[f"{name}: malformed row"]``. A file cut
    off mid-row is ``truncated``.
    """
    head = up.head(member)
    if not head or (head.isspace() and up.size(member) == len(head)):
        raise Rejected("empty", f"{name}: the file is empty")
    if b"\0" in head[:4096]:
        raise Rejected("not_text", f"{name}: binary data where CSV text was expected")
    found = header_names(head, name)
    missing = [c for c in required if c not in found]
    if missing:
        if any(re.match(NUMBER, c) for c in found[:12]):  # the first row read as a header
            raise Rejected(
                "missing_field",
                f"{name}: no header row (the first row holds numbers); expected a header "
                f"naming {', '.join(required)}",
            )
        raise Rejected("missing_field", f"{name}: columns {missing} missing (found {found[:12]})")
    try:
        try:  # fast path: Arrow parses the numbers itself
            cols, ends_mid_row = _stream_columns(up, member, name, required, nullable, False)
        except pa.ArrowInvalid as exc:
            if "conversion" not in str(exc).lower() and "invalid" not in str(exc).lower():
                raise
            cols, ends_mid_row = _stream_columns(up, member, name, required, nullable, True)
    except pa.ArrowInvalid as exc:
        raise Rejected("parse_error", f"{name}: not a readable CSV ({_short(exc)})") from None
    if ends_mid_row:
        raise Rejected("truncated", f"{name}: the file ends mid-row (truncated upload?)")
    return cols.result(dropped)


def _stream_columns(up, member, name, required, nullable, strings):
    """One pass over the member: typed columns, and whether it ends mid-row."""
    skipped = _Skipped()
    types = {c: pa.large_string() for c in required} if strings else required
    convert = parse_numbers if strings else typed_numbers
    cols = Columns(name, required)
    with up.stream(member, native=True) as fh, _quiet_undecodable_rows(skipped):
        tail = _Tail(fh) if up.kind == "zip" else None  # a file's tail is read directly
        reader = pacsv.open_csv(
            tail or fh,
            # Arrow's threaded reader races to the end of the stream before the first
            # batch comes back: a cap could not stop it early, so large members are
            # read serially (a few blocks ahead)
            read_options=pacsv.ReadOptions(
                block_size=BLOCK, use_threads=up.size(member) <= THREADED_BYTES
            ),
            parse_options=pacsv.ParseOptions(invalid_row_handler=skipped),
            convert_options=pacsv.ConvertOptions(
                include_columns=list(required),
                column_types=types,
                strings_can_be_null=True,
                null_values=[""],
            ),  # "nan" is a value (validation judges it), not a null
        )
        counted = 0
        for batch in reader:
            out, n_bad = convert({c: batch.column(c) for c in required}, required, nullable)
            new_skips, counted = skipped.n - counted, skipped.n
            cols.add(out, batch.num_rows + new_skips, n_bad + new_skips)
        cols.add({}, skipped.n - counted, skipped.n - counted)
    if not skipped.n:
        return cols, False
    last = tail.last if tail is not None else up.tail(member, 16)
    return cols, not last.rstrip(b"\r").endswith(b"\n")


_QUIET: set[int] = set()  # ids of the invalid-row handlers in use (any thread)
_QUIET_LOCK = threading.Lock()


def _unraisable(unraisable) -> None:
    if id(unraisable.object) in _QUIET and isinstance(unraisable.exc_value, UnicodeDecodeError):
        return
    _PREVIOUS_HOOK(unraisable)


_PREVIOUS_HOOK = sys.unraisablehook


@contextlib.contextmanager
def _quiet_undecodable_rows(handler):
    """Arrow decodes a bad row's text as UTF-8 before it calls the invalid-row handler; a
    row that is not UTF-8 raises there, outside any caller, and Python prints "Exception
    ignored ... UnicodeDecodeError" although the row is refused as it should be (the
    file is a parse error). Those reports, for the handlers in use, are dropped: one
    process-wide hook (installed at first use), a locked set of handlers (threads read at once)."""
    global _PREVIOUS_HOOK
    with _QUIET_LOCK:
        if sys.unraisablehook is not _unraisable:  # first use, or replaced since
            _PREVIOUS_HOOK, sys.unraisablehook = sys.unraisablehook, _unraisable
        _QUIET.add(id(handler))
    try:
        yield
    finally:
        with _QUIET_LOCK:
            _QUIET.discard(id(handler))


class _Skipped:
    """An Arrow CSV invalid-row handler that skips bad rows and counts them (their text is
    not kept: a file of bad rows costs no memory)."""

    def __init__(self) -> None:
        self.n = 0

    def __call__(self, row) -> str:
        self.n += 1
        return "skip"


class _Tail(io.RawIOBase):
    """A stream that remembers its last bytes (was the file cut mid-row?)."""

    def __init__(self, fh) -> None:
        self._fh = fh
        self.last = b""

    def readable(self) -> bool:
        return True

    def readinto(self, buf) -> int:
        data = self._fh.read(len(buf))
        if data:
            self.last = (self.last + data[-16:])[-16:]
        buf[: len(data)] = data
        return len(data)


def typed_numbers(
    cols: dict[str, pa.Array],
    types: dict[str, pa.DataType],
    nullable: tuple[str, ...],
    passthrough: dict[str, pa.Array] | None = None,
) -> tuple[dict[str, np.ndarray], int]:
    """Already typed columns as NumPy arrays of the good rows, and the number of bad rows
    (a null in a required column)."""
    n = len(next(iter(cols.values()))) if cols else 0
    ok = np.ones(n, dtype=bool)
    for c, arr in cols.items():
        if c not in nullable and arr.null_count:
            ok &= np.asarray(arr.is_valid())
    keep = slice(None) if ok.all() else ok  # no copy when every row is good
    out = {k: np.asarray(v.to_pylist(), dtype=object)[keep] for k, v in (passthrough or {}).items()}
    for c, arr in cols.items():
        if pa.types.is_floating(types[c]):
            out[c] = arr.to_numpy(zero_copy_only=False).astype(np.float64, copy=False)[keep]
        else:
            out[c] = np.asarray(arr.fill_null(0).to_numpy(zero_copy_only=False))[keep]
    return out, int((~ok).sum())


def count_bad(n_bad: int, n_rows: int, name: str, cols, dropped: Counter) -> None:
    """A few bad rows are dropped and counted; more is ``malformed_rows``."""
    if n_bad > max(MAX_BAD_ROWS, MAX_BAD_FRACTION * n_rows):
        raise Rejected(
            "malformed_rows",
            f"{name}: {n_bad} of {n_rows} rows malformed "
            f"(expected numbers in {', '.join(cols)}; at most "
            f"{MAX_BAD_FRACTION:.0%} bad rows are repaired)",
        )
    if n_bad:
        dropped[f"{name}: malformed row"] += n_bad


def _try_cast(
    cols: dict[str, pa.Array], types: dict[str, pa.DataType], nullable: tuple[str, ...]
) -> dict[str, pa.Array] | None:
    out = {}
    for c, arr in cols.items():
        if c in nullable:
            arr = pc.if_else(pc.equal(arr, ""), pa.scalar(None, arr.type), arr)
        try:
            out[c] = pc.cast(arr, types[c])
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
            return None
    return out


def parse_numbers(
    cols: dict[str, pa.Array],
    types: dict[str, pa.DataType],
    nullable: tuple[str, ...] = (),
    passthrough: dict[str, pa.Array] | None = None,
) -> tuple[dict[str, np.ndarray], int]:
    """String columns to NumPy numbers; rows with an unparsable value are dropped and
    counted (returned beside the columns).

    ``passthrough`` string columns are kept as they are, filtered like the others.
    """
    n = len(next(iter(cols.values()))) if cols else 0
    typed = _try_cast(cols, types, nullable)
    if typed is not None:  # fast path: every value parses
        return typed_numbers(typed, types, nullable, passthrough)
    ok = np.ones(n, dtype=bool)
    for c, arr in cols.items():
        pattern = INTEGER if pa.types.is_integer(types[c]) else NUMBER
        valid = pc.match_substring_regex(arr, pattern).fill_null(False)
        if c in nullable:
            valid = pc.or_(
                valid,
                pc.or_(pc.is_null(arr), pc.equal(pc.utf8_trim_whitespace(arr), "")).fill_null(True),
            )
        ok &= np.asarray(valid, dtype=bool)
    keep = pa.array(ok)
    out = {
        k: np.asarray(v.filter(keep).to_pylist(), dtype=object)
        for k, v in (passthrough or {}).items()
    }
    for c, arr in cols.items():
        arr = arr.filter(keep)
        if c in nullable:
            arr = pc.if_else(pc.equal(pc.utf8_trim_whitespace(arr), ""), None, arr)
        typed = pc.cast(pc.utf8_trim_whitespace(arr), types[c])
        if pa.types.is_floating(types[c]):
            out[c] = typed.to_numpy(zero_copy_only=False).astype(np.float64)
        else:
            out[c] = np.asarray(typed.fill_null(0).to_numpy(zero_copy_only=False))
    return out, int((~ok).sum())
