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
* a run of at least ``MIN_OVERLAP_S`` held fixes that starts or ends it (a copy cut
  differently, a drive sent again whole): the recording is cropped to what lies beyond
  those runs, the rest counted as dropped; held fixes only in the middle (cars side by
  side at a light) are a coincidence, and the upload lands whole.

A later, complete copy of a drive cut short thus adds what the lake lacks instead of the
drive again: manifests never change (pipeline.lake), so nothing is replaced. Only fixes
inside a trajectory (past the privacy zones) are kept as keys: no key marks a home.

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
MIN_OVERLAP_S = 30  # fixes (1 Hz: seconds) of a held run at a start or end: not chance


def fix_utc_s(rec: Recording) -> np.ndarray | None:
    """Each fix's wall-clock second, from the recording's start (the wall clock at its
    first accelerometer sample, in every format); ``None`` without a start."""
    if rec.start_utc_ms is None or not len(rec.acc) or not len(rec.gnss):
        return None
    t = rec.start_utc_ms / 1000.0 + (rec.gnss.t_ns - rec.acc.t_ns[0]) / 1e9
    return np.floor(t + 0.5).astype(np.int64)


def fix_keys(rec: Recording, secret: bytes) -> tuple[np.ndarray, np.ndarray]:
    """``(clock times, keys)`` of the fixes with a position, in the recording's order
    (empty without a start): three keys per fix, of the second before, its own (column 1:
    the one stored) and the second after; the lookup tries all three, since each app
    anchors its clock at its own start (a fraction of a second apart across apps).
    Computed before any crop: the start anchors the clock."""
    utc = fix_utc_s(rec)
    if utc is None:
        return np.zeros(0, np.int64), np.zeros((0, 3), dtype=object)
    g = rec.gnss
    ok = np.isfinite(g.lat_deg) & np.isfinite(g.lon_deg)
    lat = np.round(g.lat_deg[ok] / CELL_DEG).astype(np.int64)
    lon = np.round(g.lon_deg[ok] / CELL_DEG).astype(np.int64)
    key = hmac.new(secret, b"dvse track v1", hashlib.sha256).digest()

    def one(second, a, b) -> str:
        return hmac.new(key, f"{second}:{a}:{b}".encode(), hashlib.sha256).hexdigest()[:24]

    near = np.array(
        [[one(t + d, a, b) for d in (-1, 0, 1)] for t, a, b in zip(utc[ok], lat, lon, strict=True)],
        dtype=object,
    ).reshape(-1, 3)
    return g.t_ns[ok], near


@dataclass(frozen=True)
class Overlap:
    """What the lake (and the batch) holds of a new upload's track."""

    n_fixes: int
    common: int  # fixes whose key (a second either side) another upload holds
    owner: str | None  # the upload holding most of them
    held: np.ndarray  # per fix (with a position): held by another upload

    @property
    def duplicate(self) -> bool:
        return self.n_fixes > 0 and self.common >= DUPLICATE_SHARE * self.n_fixes


def overlap(near: np.ndarray, owners: dict[str, str]) -> Overlap:
    """``near``: each fix's keys (tracks.fix_keys); ``owners``: key -> the upload holding
    it (the lake's and the batch's)."""
    by: Counter = Counter()
    held = np.zeros(len(near), dtype=bool)
    for i, row in enumerate(near):
        found = next((owners[k] for k in row if k in owners), None)
        if found is not None:
            held[i] = True
            by[found] += 1
    owner = by.most_common(1)[0][0] if by else None
    return Overlap(len(near), int(held.sum()), owner, held)


def free_span(t_ns: np.ndarray, held: np.ndarray) -> tuple[int, int] | None:
    """The span of the recording's clock to keep when another upload holds a run of at
    least ``MIN_OVERLAP_S`` fixes that starts or ends it (a copy cut differently, a drive
    sent again whole): ``(lo, hi)`` in ns, between those runs. ``None`` when no such run
    exists: fixes held here and there in the middle (cars side by side at a light, a
    convoy) are a coincidence, and the upload lands whole."""
    n = len(held)
    lead = n if held.all() else int(np.argmin(held))
    trail = n if held.all() else int(np.argmin(held[::-1]))
    if lead < MIN_OVERLAP_S and trail < MIN_OVERLAP_S:
        return None
    lo = int(t_ns[lead - 1]) + 1 if lead >= MIN_OVERLAP_S else np.iinfo(np.int64).min
    hi = int(t_ns[n - trail]) - 1 if trail >= MIN_OVERLAP_S else np.iinfo(np.int64).max
    return (lo, hi) if lo < hi else (0, -1)


def inside(t_ns: np.ndarray, pieces) -> np.ndarray:
    """Which times fall inside the trajectories ``pieces`` (pipeline.segment)."""
    out = np.zeros(len(t_ns), dtype=bool)
    for piece in pieces:
        out |= (t_ns >= piece.start_ns) & (t_ns < piece.end_ns)
    return out


def crop(rec: Recording, lo: int, hi: int) -> Recording:
    """The recording's samples and fixes with ``lo <= t <= hi`` (every stream)."""

    def kept(s):
        return None if s is None else s.take(np.flatnonzero((s.t_ns >= lo) & (s.t_ns <= hi)))

    rec.acc, rec.gyro, rec.mag = kept(rec.acc), kept(rec.gyro), kept(rec.mag)
    rec.gnss = kept(rec.gnss)
    rec.truth_speed, rec.truth_pose = kept(rec.truth_speed), kept(rec.truth_pose)
    return rec
