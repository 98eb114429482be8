"""Sensor Logger exports (folder or zip): one CSV per sensor, ``time`` in Unix ns."""

from __future__ import annotations

import csv
import io
from collections import Counter

import pyarrow as pa

from pipeline.errors import Rejected
from pipeline.formats.source import Upload, read_envelope
from pipeline.formats.tables import columns_xyz, read_csv
from pipeline.recording import Fixes, Recording, Stream

NAME = "sensorlogger"
READER_VERSION = 1  # bump with a READER_CHANGES line when what is read changes
READER_CHANGES: dict[int, str] = {}
ZYX = {"time": pa.int64(), "z": pa.float64(), "y": pa.float64(), "x": pa.float64()}
LOCATION = {
    "time": pa.int64(),
    "speed": pa.float64(),
    "speedAccuracy": pa.float64(),
    "horizontalAccuracy": pa.float64(),
    "latitude": pa.float64(),  # for the privacy zones only: never stored
    "longitude": pa.float64(),
}
CHOICES = {
    "acc": ("AccelerometerUncalibrated.csv", "TotalAcceleration.csv"),
    "gyro": ("GyroscopeUncalibrated.csv", "Gyroscope.csv"),
    "mag": ("MagnetometerUncalibrated.csv", "Magnetometer.csv"),
}


def sniff(up: Upload) -> bool:
    names = up.basenames()
    return up.kind != "file" and "Metadata.csv" in names and "Location.csv" in names


def _stream(up: Upload, key: str, dropped: Counter) -> Stream | None:
    names = up.basenames()
    for fname in CHOICES[key]:
        if fname in names:
            cols = read_csv(up, names[fname], fname, ZYX, dropped)
            return Stream(cols["time"], columns_xyz(cols, "xyz"))
    return None


def _metadata(up: Upload) -> dict[str, str]:
    text = up.read(up.basenames()["Metadata.csv"]).decode("utf-8", errors="replace")
    rows = list(csv.reader(io.StringIO(text)))
    if len(rows) < 2:
        raise Rejected("parse_error", "Metadata.csv: expected a header row and a value row")
    return dict(zip(rows[0], rows[1], strict=False))


def read(up: Upload) -> Recording:
    meta = _metadata(up)
    dropped: Counter = Counter()
    acc = _stream(up, "acc", dropped)
    gyro = _stream(up, "gyro", dropped)
    if acc is None or gyro is None:
        raise Rejected(
            "missing_stream",
            "Sensor Logger export: no accelerometer or gyroscope "
            "file (expected AccelerometerUncalibrated.csv or TotalAcceleration.csv, "
            "and GyroscopeUncalibrated.csv or Gyroscope.csv)",
        )
    loc = read_csv(
        up,
        up.basenames()["Location.csv"],
        "Location.csv",
        LOCATION,
        dropped,
        nullable=("speedAccuracy", "horizontalAccuracy", "latitude", "longitude"),
    )
    envelope = read_envelope(up.path)
    try:
        start = int(meta.get("recording epoch time", ""))
    except ValueError:
        start = int(acc.t_ns[0] // 1_000_000) if len(acc) else None
    return Recording(
        source_format=NAME,
        acc=acc,
        gyro=gyro,
        mag=_stream(up, "mag", dropped),
        gnss=Fixes(
            loc["time"],
            loc["speed"],
            loc["speedAccuracy"],
            loc["horizontalAccuracy"],
            loc["latitude"],
            loc["longitude"],
        ),
        driver_id=envelope.get("driver_id"),
        device_id=envelope.get("device_id") or meta.get("device id"),
        model=meta.get("device name"),
        start_utc_ms=start,
        dropped=dropped,
    )
