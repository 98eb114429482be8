"""KITTI raw OXTS drives (``data/*.txt`` and ``timestamps.txt``): a public benchmark.

The OXTS RT3003 is rigidly mounted in the car (x forward, y left, z up); its axes are
turned into the platform's vehicle frame (x right, y forward, z up). The inertial fields
read are the body-frame ones, ``ax ay az`` (specific force, gravity included) and ``wx
wy wz`` (angular rates): what a sensor bolted to the car measures, as a phone in a mount
does. ``af al au`` and ``wf wl wu`` are the same in the OXTS's *level* frame
(heading-aligned, horizontal): the INS has taken its attitude out, so no road grade or
body pitch leaks gravity into them, which no phone can do (``ax ≈ af - sin(pitch) au``).
The GNSS-like speed is the horizontal speed ``|(vn, ve)|`` sampled at whole seconds;
``vf`` (horizontal) is kept apart as the ground-truth forward speed.
"""

from __future__ import annotations

import datetime as dt
from collections import Counter

import numpy as np

from pipeline.errors import Rejected
from pipeline.formats.source import Upload
from pipeline.recording import Fixes, Recording, Stream

NAME = "kitti"
READER_VERSION = 2  # bump with a READER_CHANGES line when what is read changes
READER_CHANGES: dict[int, str] = {
    2: "the body-frame force and rates (ax ay az, wx wy wz); version 1 read the INS's "
    "level frame (af al au, wf wl wu), which holds no road grade (2026-12-15)",
}
N_FIELDS = 30
VN, VE, VF = 6, 7, 8
AX, AY, AZ, WX, WY, WZ = 11, 12, 13, 17, 18, 19  # body frame (af al au: level frame)


def _layout(up: Upload) -> tuple[str, list[str]] | None:
    names = up.names()
    for prefix in ("", "oxts/"):
        if prefix + "timestamps.txt" in names:
            data = sorted(n for n in names if n.startswith(prefix + "data/") and n.endswith(".txt"))
            if data:
                return prefix + "timestamps.txt", data
    return None


def sniff(up: Upload) -> bool:
    return up.kind != "file" and _layout(up) is not None


def _time_ns(text: str) -> int:
    day, clock = text.strip().split(" ")
    whole, _, frac = clock.partition(".")
    base = dt.datetime.fromisoformat(f"{day}T{whole}").replace(tzinfo=dt.UTC)
    return int(base.timestamp()) * 1_000_000_000 + int((frac + "000000000")[:9])


def read(up: Upload) -> Recording:
    layout = _layout(up)
    if layout is None:
        raise Rejected("missing_stream", "KITTI drive: expected timestamps.txt and data/*.txt")
    ts_name, data_names = layout
    try:
        text = up.read(ts_name).decode()
    except UnicodeDecodeError as exc:
        raise Rejected(
            "not_text",
            f"{ts_name}: byte {exc.start} is not UTF-8 (expected text lines "
            "'YYYY-MM-DD HH:MM:SS.fffffffff')",
        ) from None
    stamps = [s for s in text.splitlines() if s.strip()]
    if len(stamps) != len(data_names):
        raise Rejected(
            "parse_error",
            f"{ts_name}: {len(stamps)} timestamps for "
            f"{len(data_names)} data files (expected one each)",
        )
    dropped: Counter = Counter()
    t, rows = [], []
    for stamp, name in zip(stamps, data_names, strict=True):
        try:
            values = [float(x) for x in up.read(name).split()]
            ns = _time_ns(stamp)
        except ValueError:
            dropped[f"{name}: malformed row"] += 1
            continue
        if len(values) != N_FIELDS:
            dropped[f"{name}: malformed row"] += 1
            continue
        t.append(ns)
        rows.append(values)
    if not rows:
        raise Rejected("empty", "KITTI drive: no readable OXTS record")
    t_ns = np.asarray(t, dtype=np.int64)
    v = np.asarray(rows)
    # vehicle frame: x right = -left, y forward, z up
    acc = np.stack([-v[:, AY], v[:, AX], v[:, AZ]], axis=-1)
    gyro = np.stack([-v[:, WY], v[:, WX], v[:, WZ]], axis=-1)
    horiz = np.hypot(v[:, VN], v[:, VE])
    # GNSS-like epochs: the first sample of each whole second
    sec = (t_ns - t_ns[0]) // 1_000_000_000
    first = np.flatnonzero(np.diff(sec, prepend=-1) > 0)
    nan = np.full(first.size, np.nan)
    return Recording(
        source_format=NAME,
        acc=Stream(t_ns, acc),
        gyro=Stream(t_ns, gyro),
        gnss=Fixes(t_ns[first], horiz[first], nan, nan, v[first, 0], v[first, 1]),
        truth_speed=Stream(t_ns, np.stack([v[:, VF], np.zeros(len(v)), np.zeros(len(v))], -1)),
        truth_pose=Stream(t_ns, np.zeros((len(v), 3))),  # the sensor is the vehicle frame
        frame="vehicle",
        start_utc_ms=int(t_ns[0] // 1_000_000),
        public_benchmark=True,
        dropped=dropped,
        model="OXTS RT3003",
    )
