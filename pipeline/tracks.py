"""The recording identity across formats: its GNSS track.

One drive sent through two apps (canonical, GnssLogger, Sensor Logger), or cut
differently, has other bytes and other samples, so neither the upload hash nor the
content id (pipeline.ingest.content_id) knows it. Its GNSS fixes are the same: the same
seconds of wall clock at the same places. Each fix becomes a key, a keyed hash of
(its UTC second, its position rounded to 1e-4 degrees, about 11 m), kept in the lake's
``tracks`` table (opaque without the platform's secret: no time or place can be read
from it). A new upload whose keys the lake holds already is the same drive:

* most of its fixes (``DUPLICATE_SHARE``) held: ``duplicate``, naming the upload
  that holds them;
* some (at least ``MIN_OVERLAP_S`` seconds): the seconds the lake lacks are ingested,
  the recording cropped to its longest stretch that no other upload holds, and the
  rest counted as dropped. A later, complete copy of a drive cut short thus adds what
  the lake lacks instead of the drive again: manifests never change (pipeline.lake),
  so nothing is replaced.

Two writers ingesting copies of one drive at the very same time may both land it: the
exactly-once guarantee is the upload's bytes and content; the track is checked against
what was committed when the upload was read.
"""

from __future__ import annotations

import hashlib
import hmac
from collections import Counter
from dataclasses import dataclass

import numpy as np

from pipeline.recording import Recording

CELL_DEG = 1e-4  # position rounding: about 11 m
DUPLICATE_SHARE = 0.8  # of a new upload's fixes held already: the same drive
MIN_OVERLAP_S = 30  # fewer common seconds than this are a coincidence (a shared road)


def fix_utc_s(rec: Recording) -> np.ndarray | None:
    """Each fix's wall-clock second, from the recording's start (the wall clock at its
    first accelerometer sample, in every format); ``None`` without a start."""
    if rec.start_utc_ms is None or not len(rec.acc) or not len(rec.gnss):
        return None
    t = rec.start_utc_ms / 1000.0 + (rec.gnss.t_ns - rec.acc.t_ns[0]) / 1e9
    return np.floor(t + 0.5).astype(np.int64)


def fix_keys(rec: Recording, secret: bytes) -> tuple[np.ndarray, np.ndarray]:
    """``(clock times, keys)`` of the fixes with a position, in the recording's order;
    empty without a start. Computed before any crop (the start anchors the clock)."""
    utc = fix_utc_s(rec)
    if utc is None:
        return np.zeros(0, np.int64), np.zeros(0, dtype=object)
    g = rec.gnss
    ok = np.isfinite(g.lat_deg) & np.isfinite(g.lon_deg)
    lat = np.round(g.lat_deg[ok] / CELL_DEG).astype(np.int64)
    lon = np.round(g.lon_deg[ok] / CELL_DEG).astype(np.int64)
    key = hmac.new(secret, b"dvse track v1", hashlib.sha256).digest()
    out = [
        hmac.new(key, f"{s}:{a}:{b}".encode(), hashlib.sha256).hexdigest()[:24]
        for s, a, b in zip(utc[ok], lat, lon, strict=True)
    ]
    return g.t_ns[ok], np.array(out, dtype=object)


@dataclass(frozen=True)
class Overlap:
    """What the lake (and the batch) holds of a new upload's track."""

    n_fixes: int
    common: int  # fixes whose key another upload holds
    owner: str | None  # the upload holding most of them
    held: np.ndarray  # per fix (with a position): held by another upload

    @property
    def duplicate(self) -> bool:
        return self.n_fixes > 0 and self.common >= DUPLICATE_SHARE * self.n_fixes

    @property
    def partial(self) -> bool:
        return not self.duplicate and self.common >= MIN_OVERLAP_S


def overlap(k: np.ndarray, owners: dict[str, str]) -> Overlap:
    """``owners``: key -> the upload holding it (the lake's and the batch's)."""
    held = np.array([x in owners for x in k], dtype=bool)
    by = Counter(owners[x] for x in k[held]) if held.any() else Counter()
    owner = by.most_common(1)[0][0] if by else None
    return Overlap(int(k.size), int(held.sum()), owner, held)


def free_span(t_ns: np.ndarray, held: np.ndarray) -> tuple[int, int] | None:
    """The longest stretch of the recording's clock between fixes another upload holds:
    ``(start, end)`` in ns, or ``None`` if every fix is held."""
    if held.all():
        return None
    best, start, last = None, None, None
    for t, h in zip(t_ns, held, strict=True):
        if h:
            if start is not None and (best is None or last - start > best[1] - best[0]):
                best = (start, last)
            start = None
        elif start is None:
            start, last = t, t
        else:
            last = t
    if start is not None and (best is None or last - start > best[1] - best[0]):
        best = (start, last)
    # the stretch reaches to the held fixes around it (exclusive): IMU before its first
    # free fix and after its last one belongs to it up to the neighbouring held fix
    before = t_ns[held & (t_ns < best[0])]
    after = t_ns[held & (t_ns > best[1])]
    lo = int(before.max()) + 1 if before.size else np.iinfo(np.int64).min
    hi = int(after.min()) - 1 if after.size else np.iinfo(np.int64).max
    return lo, hi


def crop(rec: Recording, lo: int, hi: int) -> Recording:
    """The recording's samples and fixes with ``lo <= t <= hi`` (every stream)."""

    def inside(s):
        return None if s is None else s.take(np.flatnonzero((s.t_ns >= lo) & (s.t_ns <= hi)))

    rec.acc, rec.gyro, rec.mag = inside(rec.acc), inside(rec.gyro), inside(rec.mag)
    rec.gnss = inside(rec.gnss)
    rec.truth_speed, rec.truth_pose = inside(rec.truth_speed), inside(rec.truth_pose)
    return rec
