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
from pipeline.formats.tables import _numbers, lines, parse_numbers
from pipeline.recording import Fixes, Recording, Stream

NAME = "gnsslogger"
VERSION = re.compile(
    r"Version:\s*(v[\d.]+)\s+Platform:\s*(\S+)\s+Manufacturer:\s*(\S+)\s+"
    r"Model:\s*(.+?)\s*$"
)
INT_FIELDS = ("MockLocation", "NumberOfUsedSignals", "SolutionType")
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


def _records(
    all_lines: pa.Array,
    kind: str,
    columns: list[str],
    wanted: list[str],
    dropped: Counter,
    nullable: tuple[str, ...] = (),
    passthrough: tuple[str, ...] = (),
) -> dict[str, np.ndarray]:
    """The ``kind`` records as typed columns (wanted ones), malformed rows dropped."""
    rows = all_lines.filter(pc.starts_with(all_lines, kind + ","))
    if len(rows) == 0:
        return {}
    types = {
        c: pa.int64() if c.endswith(("Nanos", "Millis")) or c in INT_FIELDS else pa.float64()
        for c in wanted
    }
    fast = _records_csv(rows, kind, columns, types, passthrough, dropped, nullable)
    if fast is not None:
        return fast
    # slow path (a value does not parse): split fields and check each value
    parts = pc.split_pattern(rows, ",")
    ok = pc.equal(pc.list_value_length(parts), len(columns) + 1)
    n_bad = len(rows) - pc.sum(ok).as_py()
    parts = parts.filter(ok)
    cols = {c: pc.list_element(parts, columns.index(c) + 1) for c in wanted}
    extra = {c: pc.list_element(parts, columns.index(c) + 1) for c in passthrough}
    return parse_numbers(
        cols, types, kind, dropped, extra_bad=n_bad, nullable=nullable, passthrough=extra
    )


def _records_csv(rows, kind, columns, types, passthrough, dropped, nullable):
    """Fast path: the rows of one type are a CSV; Arrow's reader parses them in C++."""
    lit = pa.scalar("", pa.large_string())
    text = pc.binary_join_element_wise(rows, lit, pa.scalar("\n", pa.large_string()))
    offsets = np.frombuffer(text.buffers()[1], dtype=np.int64)[text.offset :]
    data = text.buffers()[2][int(offsets[0]) : int(offsets[len(text)])]
    bad = [0]

    def skip(_row) -> str:
        bad[0] += 1
        return "skip"

    col_types = {**types, **{c: pa.string() for c in passthrough}}
    try:
        table = pacsv.read_csv(
            pa.BufferReader(data),
            read_options=pacsv.ReadOptions(column_names=["record", *columns], block_size=8 << 20),
            parse_options=pacsv.ParseOptions(invalid_row_handler=skip, quote_char=False),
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
    return _numbers(cols, types, kind, dropped, bad[0], nullable, extra)


def _sensor(all_lines, header, names, dropped) -> tuple[Stream | None, str | None]:
    for kind in names:
        if kind not in header:
            continue
        cols = header[kind]
        xyz = [
            c
            for c in cols
            if re.search(r"[XYZ](Mps2|RadPerSec|MicroT|microT)$", c)
            and not c.startswith(("Bias", "Drift"))
        ]
        if len(xyz) != 3 or "elapsedRealtimeNanos" not in cols:
            continue
        rec = _records(
            all_lines, kind, cols, ["utcTimeMillis", "elapsedRealtimeNanos", *xyz], dropped
        )
        if rec and rec["elapsedRealtimeNanos"].size:
            s = Stream(rec["elapsedRealtimeNanos"], np.stack([rec[c] for c in xyz], axis=-1))
            s.utc_ms = rec["utcTimeMillis"]  # type: ignore[attr-defined]
            return s, kind
    return None, None


def read(up: Upload) -> Recording:
    data = up.read(up.path.name)
    all_lines = lines(data, up.path.name)
    comments = all_lines.filter(pc.starts_with(all_lines, "#"))
    header, version = _header(comments.to_pylist()[:400])
    if version is None:
        raise Rejected(
            "parse_error",
            f"{up.path.name}: header has no 'Version: … Manufacturer: …"
            " Model: …' line (expected a GnssLogger log)",
        )
    dropped: Counter = Counter()
    streams = {}
    for key, kinds in SENSORS.items():
        streams[key], _ = _sensor(all_lines, header, kinds, dropped)
    if streams["acc"] is None or streams["gyro"] is None:
        raise Rejected(
            "missing_stream",
            f"{up.path.name}: no accelerometer or gyroscope "
            "records (expected UncalAccel/Accel and UncalGyro/Gyro lines)",
        )
    fixes = _fixes(all_lines, header, streams["acc"], dropped, up.path.name)
    envelope = read_envelope(up.path)
    return Recording(
        source_format=NAME,
        acc=Stream(streams["acc"].t_ns, streams["acc"].xyz),
        gyro=Stream(streams["gyro"].t_ns, streams["gyro"].xyz),
        mag=Stream(streams["mag"].t_ns, streams["mag"].xyz) if streams["mag"] else None,
        gnss=fixes,
        driver_id=envelope.get("driver_id"),
        device_id=envelope.get("device_id"),
        manufacturer=version.group(3),
        model=version.group(4),
        start_utc_ms=int(streams["acc"].utc_ms[0]) if len(streams["acc"]) else None,
        dropped=dropped,
    )


def _fixes(all_lines, header, acc: Stream, dropped: Counter, name: str) -> Fixes:
    cols = header.get("Fix")
    if not cols:
        raise Rejected("missing_stream", f"{name}: header declares no Fix records")
    has_elapsed = "elapsedRealtimeNanos" in cols
    wanted = ["SpeedMps", "SpeedAccuracyMps", "AccuracyMeters", "UnixTimeMillis"]
    if has_elapsed:
        wanted.append("elapsedRealtimeNanos")
    # every numeric field is checked: one corrupt field means a corrupt row
    numeric = [c for c in cols if c != "Provider"]
    rec = _records(
        all_lines,
        "Fix",
        cols,
        numeric,
        dropped,
        nullable=tuple(c for c in numeric if c not in wanted[3:]),
        passthrough=("Provider",),
    )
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
    )
