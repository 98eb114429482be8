"""The DVSE Recorder upload (docs/upload-format.md), version 1: a folder or a zip."""

from __future__ import annotations

import json
from collections import Counter

import pyarrow as pa

from pipeline.errors import Rejected
from pipeline.formats.source import Upload, json_type
from pipeline.formats.tables import columns_xyz, read_csv
from pipeline.recording import Fixes, Recording, Stream

NAME = "canonical"
READER_VERSION = 1  # bump with a READER_CHANGES line when what is read changes
READER_CHANGES: dict[int, str] = {}
FILES = ("metadata.json", "accelerometer.csv", "gyroscope.csv", "gnss.csv")
XYZ = {"t_ns": pa.int64(), "x": pa.float64(), "y": pa.float64(), "z": pa.float64()}
GNSS = {
    "t_ns": pa.int64(),
    "speed_mps": pa.float64(),
    "speed_accuracy_mps": pa.float64(),
    "horizontal_accuracy_m": pa.float64(),
    "latitude_deg": pa.float64(),  # for the privacy zones only: never stored
    "longitude_deg": pa.float64(),
}


def sniff(up: Upload) -> bool:
    if up.kind == "file" or "metadata.json" not in up.basenames():
        return False
    try:
        meta = json.loads(up.read(up.basenames()["metadata.json"]))
    except (ValueError, UnicodeDecodeError, Rejected):
        return False
    return isinstance(meta, dict) and meta.get("format") == "dvse-upload"


def _stream(up: Upload, name: str, dropped: Counter) -> Stream:
    cols = read_csv(up, up.basenames()[name], name, XYZ, dropped)
    return Stream(cols["t_ns"], columns_xyz(cols, "xyz"))


def _object(meta: dict, key: str) -> dict:
    value = meta.get(key)
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise Rejected(
            "parse_error",
            f"metadata.json: field {key} is {json_type(value)}, expected an object",
        )
    return value


def _text(section: dict, where: str, key: str) -> str | None:
    value = section.get(key)
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, int | float) and not isinstance(value, bool):
        return str(value)
    raise Rejected(
        "parse_error",
        f"metadata.json: field {where}.{key} is {json_type(value)}, expected a string",
    )


def _integer(section: dict, where: str, key: str) -> int | None:
    value = section.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or value != int(value):
        raise Rejected(
            "parse_error",
            f"metadata.json: field {where}.{key} is {json_type(value)}, expected an integer",
        )
    return int(value)


def read(up: Upload) -> Recording:
    names = up.basenames()
    missing = [f for f in FILES if f not in names]
    if missing:
        raise Rejected(
            "missing_stream",
            f"canonical upload: files {missing} missing (expected {', '.join(FILES)})",
        )
    try:
        meta = json.loads(up.read(names["metadata.json"]))
    except (ValueError, UnicodeDecodeError) as exc:
        raise Rejected("parse_error", f"metadata.json: not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise Rejected("parse_error", "metadata.json: expected a JSON object at the top level")
    version = meta.get("format_version")
    if version != 1:
        raise Rejected(
            "unsupported_version", f"metadata.json: field format_version is {version!r}, expected 1"
        )
    dropped: Counter = Counter()
    acc = _stream(up, "accelerometer.csv", dropped)
    gyro = _stream(up, "gyroscope.csv", dropped)
    mag = _stream(up, "magnetometer.csv", dropped) if "magnetometer.csv" in names else None
    g = read_csv(
        up,
        names["gnss.csv"],
        "gnss.csv",
        GNSS,
        dropped,
        nullable=("speed_accuracy_mps", "horizontal_accuracy_m", "latitude_deg", "longitude_deg"),
    )
    recording = _object(meta, "recording")
    device = _object(meta, "device")
    driver = _object(meta, "driver")
    return Recording(
        source_format=NAME,
        acc=acc,
        gyro=gyro,
        mag=mag,
        gnss=Fixes(
            g["t_ns"],
            g["speed_mps"],
            g["speed_accuracy_mps"],
            g["horizontal_accuracy_m"],
            g["latitude_deg"],
            g["longitude_deg"],
        ),
        driver_id=_text(driver, "driver", "id"),
        device_id=_text(device, "device", "id"),
        manufacturer=_text(device, "device", "manufacturer"),
        model=_text(device, "device", "model"),
        start_utc_ms=_integer(recording, "recording", "start_utc_ms"),
        dropped=dropped,
    )
