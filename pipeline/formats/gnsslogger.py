"""Android GnssLogger ``.txt`` logs (v2 and v3 headers).

Lines are parsed column-wise by record type, with the columns the log's own header
declares. ``UncalAccel``/``UncalGyro``/``UncalMag`` are preferred to the calibrated
records; ``Fix`` rows from the ``GPS`` provider (else ``FLP``) give the speed. v2 ``Fix``
rows carry no ``elapsedRealtimeNanos``: their ``UnixTimeMillis`` is mapped onto the
sensor clock through the sensors' own (``utcTimeMillis``, ``elapsedRealtimeNanos``) pairs.
"""

from __future__ import annotations

import re
from collections import Counter

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv

from pipeline.errors import Rejected
from pipeline.formats.source import Upload, read_envelope
from pipeline.formats.tables import (
    Columns,
    columns_xyz,
    lines,
    parse_numbers,
    skipping_into,
    typed_numbers,
)
from pipeline.recording import Fixes, Recording, Stream

NAME = "gnsslogger"
READER_VERSION = 1  # bump with a READER_CHANGES line when what is read changes
READER_CHANGES: dict[int, str] = {}
VERSION = re.compile(
    r"Version:\s*(v[\d.]+)\s+Platform:\s*(\S+)\s+Manufacturer:\s*(\S+)\s+"
    r"Model:\s*(.+?)\s*$"
)
INT_FIELDS = ("MockLocation", "NumberOfUsedSignals", "SolutionType")
CHUNK = 16 << 20  # bytes of log parsed at a time
SENSORS = {
    "acc": ("UncalAccel", "Accel"),
    "gyro": ("UncalGyro", "Gyro"),
    "mag": ("UncalMag", "Mag"),
}


def sniff(up: Upload) -> bool:
    if up.kind != "file":
        return False
    with open(up.path, "rb") as fh:
        head = fh.read(4096)
    return b"Header Description" in head and b"Version:" in head


def _header(text_lines: list[str]) -> tuple[dict[str, list[str]], re.Match | None]:
    cols: dict[str, list[str]] = {}
    version = None
    for line in text_lines:
        body = line.lstrip("#").strip()
        m = VERSION.search(body)
        if m:
            version = m
            continue
        parts = body.split(",")
        if len(parts) > 2 and parts[0].isalpha():
            cols[parts[0]] = parts[1:]
    return cols, version


class _Log:
    """The log's lines with each line's record type (the text before its first comma),
    dictionary-encoded once so that selecting one type is an integer comparison."""

    def __init__(self, lines: pa.Array) -> None:
        self.lines = lines
        head = pc.list_element(pc.split_pattern(lines, ",", max_splits=1), 0)
        encoded = head.dictionary_encode()
        self.index = encoded.indices
        self.kinds = {k: i for i, k in enumerate(encoded.dictionary.to_pylist())}

    def rows(self, kind: str) -> pa.Array:
        """The lines of one record type, in new buffers: a piece kept after its log is
        gone holds nothing of it (an empty slice would keep the whole piece alive)."""
        if kind not in self.kinds:
            return pa.array([], self.lines.type)
        return self.lines.filter(pc.equal(self.index, self.kinds[kind]))


def _records(
    rows: pa.Array,
    kind: str,
    columns: list[str],
    wanted: list[str],
    nullable: tuple[str, ...] = (),
    passthrough: tuple[str, ...] = (),
) -> tuple[dict[str, np.ndarray], int]:
    """The ``kind`` records as typed columns (wanted ones), malformed rows left out and
    counted (returned beside the columns)."""
    types = {
        c: pa.int64() if c.endswith(("Nanos", "Millis")) or c in INT_FIELDS else pa.float64()
        for c in wanted
    }
    fast = _records_csv(rows, columns, types, passthrough, nullable)
    if fast is not None:
        return fast
    # slow path (a value does not parse): split fields and check each value
    parts = pc.split_pattern(rows, ",")
    ok = pc.equal(pc.list_value_length(parts), len(columns) + 1)
    n_bad = len(rows) - pc.sum(ok).as_py()
    parts = parts.filter(ok)
    cols = {c: pc.list_element(parts, columns.index(c) + 1) for c in wanted}
    extra = {c: pc.list_element(parts, columns.index(c) + 1) for c in passthrough}
    out, n_unparsable = parse_numbers(cols, types, nullable=nullable, passthrough=extra)
    return out, n_bad + n_unparsable


def _records_csv(rows, columns, types, passthrough, nullable):
    """Fast path: the rows of one type are a CSV; Arrow's reader parses them in C++."""
    lit = pa.scalar("", pa.large_string())
    text = pc.binary_join_element_wise(rows, lit, pa.scalar("\n", pa.large_string()))
    offsets = np.frombuffer(text.buffers()[1], dtype=np.int64)[text.offset :]
    data = text.buffers()[2][int(offsets[0]) : int(offsets[len(text)])]
    bad: list[str] = []

    col_types = {**types, **{c: pa.string() for c in passthrough}}
    try:
        table = pacsv.read_csv(
            pa.BufferReader(data),
            read_options=pacsv.ReadOptions(column_names=["record", *columns], block_size=8 << 20),
            parse_options=pacsv.ParseOptions(
                invalid_row_handler=skipping_into(bad), quote_char=False
            ),
            convert_options=pacsv.ConvertOptions(
                include_columns=[*types, *passthrough],
                column_types=col_types,
                null_values=[""],
                strings_can_be_null=True,
            ),
        )
    except pa.ArrowInvalid:
        return None
    cols = {c: table.column(c).combine_chunks() for c in types}
    extra = {c: table.column(c).combine_chunks() for c in passthrough}
    out, n_null = typed_numbers(cols, types, nullable, extra)
    return out, n_null + len(bad)


def _xyz_columns(cols: list[str]) -> list[str]:
    return [
        c
        for c in cols
        if re.search(r"[XYZ](Mps2|RadPerSec|MicroT|microT)$", c)
        and not c.startswith(("Bias", "Drift"))
    ]


def _refuse_truncated(tail: bytes, header: dict, name: str) -> None:
    """The app ends every record with a newline: a log whose last record has none is a
    copy cut mid-write (the complete copy, when it comes, is the upload; ingesting the
    cut one too would double its rows)."""
    if tail.endswith(b"\n") or b"\n" not in tail:
        return
    last = tail.rsplit(b"\n", 1)[1].rstrip(b"\r").decode("utf-8", errors="replace")
    kind = last.split(",", 1)[0]
    if kind in header:
        raise Rejected(
            "truncated",
            f"{name}: the last {kind} record has no line end (a copy cut mid-write?); "
            "GnssLogger ends every record with a newline",
        )


def _chunks(fh, size: int):
    """The stream in pieces of about ``size`` bytes, each ending at a line end (the last
    piece may not)."""
    rest = b""
    while block := fh.read(size):
        cut = block.rfind(b"\n")
        if cut < 0:
            rest += block
            continue
        yield rest + block[: cut + 1]
        rest = block[cut + 1 :]
    if rest:
        yield rest


def _sensor_kinds(header: dict[str, list[str]]) -> dict[str, tuple[list[str], list[str]]]:
    """The sensor record types the header declares usably: kind -> (columns, wanted)."""
    out = {}
    for kinds in SENSORS.values():
        for kind in kinds:
            cols = header.get(kind)
            if not cols:
                continue
            xyz = _xyz_columns(cols)
            if len(xyz) == 3 and "elapsedRealtimeNanos" in cols:
                out[kind] = (cols, ["utcTimeMillis", "elapsedRealtimeNanos", *xyz])
    return out


def read(up: Upload) -> Recording:
    """The log, streamed in 16 MiB pieces: only the sensor and ``Fix`` records are kept
    (as numbers), so memory follows the samples, not the ``Raw``/``Status`` text."""
    name = up.path.name
    head = up.head(name).decode("utf-8", errors="replace").splitlines()
    n_header = next(
        (i for i, ln in enumerate(head) if ln.strip() and not ln.startswith("#")), len(head)
    )
    header, version = _header(head[:n_header])
    if version is None:
        raise Rejected(
            "parse_error",
            f"{name}: header has no 'Version: … Manufacturer: …"
            " Model: …' line (expected a GnssLogger log)",
        )
    _refuse_truncated(up.tail(name), header, name)
    kinds = _sensor_kinds(header)
    found = {kind: Columns(kind, wanted) for kind, (_, wanted) in kinds.items()}
    fix_parts = []
    with up.stream(name) as fh:
        for chunk in _chunks(fh, CHUNK):
            log = _Log(lines(chunk, name))
            for kind, (cols, wanted) in kinds.items():
                rows = log.rows(kind)
                if len(rows):
                    out, n_bad = _records(rows, kind, cols, wanted)
                    found[kind].add(out, len(rows), n_bad)
            fix_parts.append(log.rows("Fix"))
            del log, chunk
    dropped: Counter = Counter()
    streams: dict[str, Stream | None] = {}
    for key, choices in SENSORS.items():  # the first declared type with records
        kind = next((k for k in choices if k in found and found[k].rows), None)
        rec = found[kind].result(dropped) if kind else {}
        if not rec or not rec["elapsedRealtimeNanos"].size:
            streams[key] = None
            continue
        xyz = [c for c in kinds[kind][1] if c not in ("utcTimeMillis", "elapsedRealtimeNanos")]
        utc = rec.pop("utcTimeMillis")
        streams[key] = Stream(
            rec["elapsedRealtimeNanos"],
            columns_xyz(rec, xyz),
            utc if key == "acc" else None,  # the accelerometer's maps the clock to UTC
        )
    found.clear()  # the types not chosen (calibrated beside uncalibrated records)
    acc, gyro, mag = streams["acc"], streams["gyro"], streams["mag"]
    if acc is None or gyro is None:
        raise Rejected(
            "missing_stream",
            f"{name}: no accelerometer or gyroscope "
            "records (expected UncalAccel/Accel and UncalGyro/Gyro lines)",
        )
    fix_rows = pa.concat_arrays(fix_parts) if fix_parts else pa.array([], pa.large_string())
    fixes = _fixes(fix_rows, header, acc, dropped, name)
    envelope = read_envelope(up.path)
    return Recording(
        source_format=NAME,
        acc=Stream(acc.t_ns, acc.xyz),
        gyro=Stream(gyro.t_ns, gyro.xyz),
        mag=Stream(mag.t_ns, mag.xyz) if mag else None,
        gnss=fixes,
        driver_id=envelope.get("driver_id"),
        device_id=envelope.get("device_id"),
        manufacturer=version.group(3),
        model=version.group(4),
        start_utc_ms=int(acc.utc_ms[0]) if len(acc) else None,
        dropped=dropped,
    )


def _fixes(fix_rows: pa.Array, header, acc: Stream, dropped: Counter, name: str) -> Fixes:
    cols = header.get("Fix")
    if not cols:
        raise Rejected("missing_stream", f"{name}: header declares no Fix records")
    has_elapsed = "elapsedRealtimeNanos" in cols
    wanted = ["SpeedMps", "SpeedAccuracyMps", "AccuracyMeters", "UnixTimeMillis"]
    if has_elapsed:
        wanted.append("elapsedRealtimeNanos")
    # every numeric field is checked: one corrupt field means a corrupt row
    numeric = [c for c in cols if c != "Provider"]
    if len(fix_rows) == 0:
        return Fixes([], [], [], [])
    out, n_bad = _records(
        fix_rows,
        "Fix",
        cols,
        numeric,
        nullable=tuple(c for c in numeric if c not in wanted[3:]),
        passthrough=("Provider",),
    )
    got = Columns("Fix", numeric)
    got.add(out, len(fix_rows), n_bad)
    rec = got.result(dropped)
    if not rec:
        return Fixes([], [], [], [])
    providers = set(rec["Provider"])
    chosen = next((p for p in ("GPS", "FLP") if p in providers), None)
    if chosen is None:
        return Fixes([], [], [], [])
    sel = rec["Provider"] == chosen
    if has_elapsed:
        t = rec["elapsedRealtimeNanos"][sel]
    else:  # v2: map GNSS time onto the sensor clock
        offset = np.median(acc.t_ns - acc.utc_ms * 1_000_000)
        t = rec["UnixTimeMillis"][sel] * 1_000_000 + int(offset)
    speed = rec["SpeedMps"][sel]
    has_speed = np.isfinite(speed)
    if (~has_speed).any():
        dropped["Fix: no speed"] += int((~has_speed).sum())
    return Fixes(
        t[has_speed],
        speed[has_speed],
        rec["SpeedAccuracyMps"][sel][has_speed],
        rec["AccuracyMeters"][sel][has_speed],
        rec["LatitudeDegrees"][sel][has_speed] if "LatitudeDegrees" in rec else None,
        rec["LongitudeDegrees"][sel][has_speed] if "LongitudeDegrees" in rec else None,
    )
