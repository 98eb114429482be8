"""phyphox exports (iOS and Android; folder or zip): one CSV per sensor, ``Time (s)`` since
the experiment's start on one clock for every file.

``Accelerometer.csv`` is the acceleration *with* g (specific force, m/s², +z up when the
phone lies face up, as Android's), ``Gyroscope.csv`` rad/s, ``Location.csv`` the fixes with
``Velocity (m/s)`` (-1: unknown, dropped). ``meta/time.csv`` (optional) gives the system
time of the START event, the recording's wall clock; ``meta/device.csv`` (optional) the
device model, used for nothing but the coarse device class. Without ``meta/time.csv`` the
start is unknown: the trajectories land in the ``day=unknown`` partition, which is no
privacy loss (a day is the only wall-clock fact the lake keeps, and here there is none).
"""

from __future__ import annotations

import csv
import io
from collections import Counter

import numpy as np
import pyarrow as pa

from pipeline.errors import Rejected
from pipeline.formats.source import Upload, read_envelope
from pipeline.formats.tables import columns_xyz, read_csv
from pipeline.recording import Fixes, Recording, Stream

NAME = "phyphox"
READER_VERSION = 1  # bump with a READER_CHANGES line when what is read changes
READER_CHANGES: dict[int, str] = {}
TIME = "Time (s)"
XYZ_ACC = {TIME: pa.float64(), "X (m/s^2)": pa.float64(), "Y (m/s^2)": pa.float64(),
           "Z (m/s^2)": pa.float64()}  # fmt: skip
XYZ_GYRO = {TIME: pa.float64(), "X (rad/s)": pa.float64(), "Y (rad/s)": pa.float64(),
            "Z (rad/s)": pa.float64()}  # fmt: skip
LOCATION = {TIME: pa.float64(), "Velocity (m/s)": pa.float64(),
            "Horizontal Accuracy (m)": pa.float64(),
            "Latitude (°)": pa.float64(), "Longitude (°)": pa.float64()}  # fmt: skip
NS = 1_000_000_000


def sniff(up: Upload) -> bool:
    names = up.basenames()
    if up.kind == "file" or "Accelerometer.csv" not in names or "Location.csv" not in names:
        return False
    head = up.head(names["Accelerometer.csv"], 64).lstrip(b"\xef\xbb\xbf")
    return head.startswith((b'"Time (s)"', b"Time (s)"))


def _seconds_to_ns(t: np.ndarray, name: str) -> np.ndarray:
    if len(t) and (not np.isfinite(t).all() or np.abs(t).max() > 1e7):
        raise Rejected(
            "implausible_time",
            f"{name}: Time (s) outside 0-1e7 s or not finite (expected seconds since start)",
        )
    return np.round(t * NS).astype(np.int64)


def _sensor(up: Upload, fname: str, cols: dict, dropped: Counter) -> Stream:
    data = read_csv(up, up.basenames()[fname], fname, cols, dropped)
    keys = [k for k in cols if k != TIME]
    return Stream(_seconds_to_ns(data[TIME], fname), columns_xyz(data, keys))


def _meta(up: Upload, name: str) -> list[list[str]]:
    names = set(up.names())
    if name not in names:
        return []
    text = up.read(name).decode("utf-8", errors="replace")
    return list(csv.reader(io.StringIO(text)))


def _start_utc_ms(up: Upload) -> int | None:
    """The system time of the START event in ``meta/time.csv`` (seconds since 1970)."""
    rows = _meta(up, "meta/time.csv")
    if len(rows) < 2:
        return None
    head = [h.strip().lower() for h in rows[0]]
    if "event" not in head or "system time" not in head:
        raise Rejected("missing_field", "meta/time.csv: expected columns event and system time")
    for row in rows[1:]:
        if len(row) == len(head) and row[head.index("event")].strip().upper() == "START":
            try:
                seconds = float(row[head.index("system time")])
            except ValueError:
                raise Rejected(
                    "parse_error", "meta/time.csv: system time of START is not a number"
                ) from None
            if not np.isfinite(seconds):
                raise Rejected(
                    "implausible_time",
                    "meta/time.csv: system time of START is not finite (expected seconds "
                    "since 1970)",
                )
            return round(seconds * 1000)  # validation checks it lies in 2001-2103
    return None


def read(up: Upload) -> Recording:
    names = up.basenames()
    if "Gyroscope.csv" not in names:
        raise Rejected(
            "missing_stream",
            "phyphox export: no Gyroscope.csv (expected Accelerometer.csv with g and "
            "Gyroscope.csv)",
        )
    dropped: Counter = Counter()
    acc = _sensor(up, "Accelerometer.csv", XYZ_ACC, dropped)
    gyro = _sensor(up, "Gyroscope.csv", XYZ_GYRO, dropped)
    loc = read_csv(
        up,
        names["Location.csv"],
        "Location.csv",
        LOCATION,
        dropped,
        nullable=("Horizontal Accuracy (m)", "Latitude (°)", "Longitude (°)"),
    )
    speed, t = loc["Velocity (m/s)"], loc[TIME]
    unknown = np.isfinite(speed) & (speed < 0)  # phyphox writes -1 for unknown
    nan = ~np.isfinite(speed) | ~np.isfinite(t)  # an empty or NaN velocity or time
    known = ~unknown & ~nan
    if unknown.any():
        dropped["Location.csv: unknown velocity (-1)"] += int((unknown & ~nan).sum())
    if nan.any():
        dropped["Location.csv: velocity or time not a number"] += int(nan.sum())
    t_fix = _seconds_to_ns(loc[TIME][known], "Location.csv")
    device = {r[0]: r[1] for r in _meta(up, "meta/device.csv")[1:] if len(r) >= 2}
    envelope = read_envelope(up.path)
    return Recording(
        source_format=NAME,
        acc=acc,
        gyro=gyro,
        gnss=Fixes(
            t_fix,
            speed[known],
            np.full(int(known.sum()), np.nan),  # phyphox exports no speed accuracy
            loc["Horizontal Accuracy (m)"][known],
            loc["Latitude (°)"][known],  # the privacy zones only: never stored
            loc["Longitude (°)"][known],
        ),
        driver_id=envelope.get("driver_id"),
        device_id=envelope.get("device_id"),
        manufacturer=device.get("deviceBrand"),
        model=device.get("deviceModel"),
        start_utc_ms=_start_utc_ms(up),
        dropped=dropped,
    )
