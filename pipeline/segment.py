"""Segmentation: privacy zones, cuts, trajectories and whole-second bins.

A recording becomes zero or more trajectories. First the privacy zones at both trip ends
are removed (at least ``privacy_zone_m`` metres and ``privacy_zone_s`` seconds, measured
with the GNSS speed; public benchmarks have none). Then the recording is cut at IMU gaps,
at GNSS outages longer than ``max_gnss_gap_s`` (shorter ones stay, as unlabeled seconds)
and where the phone is handled. Each piece is aligned to the GNSS epochs: second ``k`` of
a trajectory spans ``[start + k s, start + (k + 1) s)`` and ``start`` is a GNSS epoch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from pipeline.recording import Recording, Stream, ground_distance_m

NS = 1_000_000_000


class SegmentConfig(BaseModel):
    """Segmentation and privacy knobs of ingestion (the ``[ingest]`` table of the settings)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    privacy_zone_m: float = Field(200.0, ge=0, description="cut this far from trip ends")
    privacy_zone_s: float = Field(30.0, ge=0, description="and at least this long")
    imu_gap_s: float = Field(1.0, gt=0, description="an IMU gap longer than this cuts")
    max_gnss_gap_s: float = Field(
        20.0, gt=0, description="longer GNSS outages cut; shorter ones stay as unlabeled seconds"
    )
    min_trajectory_s: int = Field(30, ge=1, description="shorter pieces are dropped")
    handling_rad_s: float = Field(0.25, gt=0, description="tilt rate that means phone handling")
    handling_pad_s: float = Field(1.0, ge=0, description="seconds cut either side of handling")


@dataclass(frozen=True)
class Piece:
    index: int
    start_ns: int  # on the recording clock, a GNSS epoch
    n_seconds: int
    cut_before: str
    cut_after: str

    @property
    def end_ns(self) -> int:
        return self.start_ns + self.n_seconds * NS


def _moving_mean(x: np.ndarray, n: int) -> np.ndarray:
    n = max(1, min(n, len(x)))
    c = np.cumsum(np.vstack([np.zeros((1, x.shape[1])), x]), axis=0)
    out = (c[n:] - c[:-n]) / n
    pad_lo = (n - 1) // 2
    return np.vstack(
        [np.repeat(out[:1], pad_lo, 0), out, np.repeat(out[-1:], len(x) - len(out) - pad_lo, 0)]
    )


def handling_intervals(rec: Recording, cfg: SegmentConfig) -> list[tuple[int, int]]:
    """Times (ns) when the phone is being moved relative to the car.

    A car rotates almost only about the vertical (yaw); a hand tilts the phone. So the
    gyroscope's rate perpendicular to gravity (gravity from the low-passed accelerometer),
    smoothed over 0.5 s, above ``handling_rad_s`` marks handling.
    """
    acc, gyro = rec.acc, rec.gyro
    if len(gyro) < 10 or len(acc) < 10:
        return []
    grate = gyro.rate_hz()
    gyro = gyro.take(np.arange(0, len(gyro), max(1, round(grate / 50.0))))  # 50 Hz is plenty
    grate = gyro.rate_hz()
    rate = acc.rate_hz()
    g = _moving_mean(acc.xyz, int(rate))
    g_at = np.stack([np.interp(gyro.t_ns, acc.t_ns, g[:, i]) for i in range(3)], axis=-1)
    g_at /= np.maximum(np.linalg.norm(g_at, axis=1, keepdims=True), 1e-9)
    w = gyro.xyz - gyro.median_xyz()
    perp = np.linalg.norm(w - np.sum(w * g_at, axis=1, keepdims=True) * g_at, axis=1)
    smooth = _moving_mean(perp[:, None], int(0.5 * grate))[:, 0]
    return _runs(gyro.t_ns, smooth > cfg.handling_rad_s, int(cfg.handling_pad_s * NS))


def _runs(t: np.ndarray, mask: np.ndarray, pad: int) -> list[tuple[int, int]]:
    if not mask.any():
        return []
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return [(int(t[a]) - pad, int(t[b]) + pad) for a, b in zip(starts, ends, strict=True)]


def _gaps(t: np.ndarray, limit_ns: int) -> list[tuple[int, int]]:
    if len(t) < 2:
        return []
    d = np.diff(t)
    idx = np.flatnonzero(d > limit_ns)
    return [(int(t[i]), int(t[i + 1])) for i in idx]


def _distance(t_fix: np.ndarray, speed: np.ndarray) -> np.ndarray:
    if len(t_fix) < 2:
        return np.zeros(len(t_fix))
    dt = np.diff(t_fix) / NS
    return np.concatenate([[0.0], np.cumsum(dt * (speed[1:] + speed[:-1]) / 2)])


def _near_the_ends(g, radius_m: float) -> np.ndarray | None:
    """Per fix: within ``radius_m`` (straight line) of the first or the last reported
    position; a fix without a position counts as near (privacy first). ``None`` when the
    upload reports fewer than two positions."""
    ok = np.isfinite(g.lat_deg) & np.isfinite(g.lon_deg)
    if ok.sum() < 2:
        return None

    def distance_to(i: int) -> np.ndarray:
        return ground_distance_m(g.lat_deg, g.lon_deg, g.lat_deg[i], g.lon_deg[i])

    first, last = np.flatnonzero(ok)[[0, -1]]
    near = (distance_to(first) < radius_m) | (distance_to(last) < radius_m)
    return np.where(ok, near, True)


def privacy_cuts(rec: Recording, lo: int, hi: int, cfg: SegmentConfig) -> list[tuple[int, int]]:
    """The spans (ns) the privacy zones remove from ``lo .. hi``: the first and last
    ``privacy_zone_s`` seconds, and every stretch within ``privacy_zone_m`` of the trip's
    first or last position (a radius, wherever the route passes, from the fix before it
    to the fix after it). Without positions, the first and last ``privacy_zone_m`` of
    path (speed integrated). Public benchmarks keep everything."""
    if rec.public_benchmark:
        return []
    zone_ns = int(cfg.privacy_zone_s * NS)
    cuts = [(lo, lo + zone_ns), (hi - zone_ns, hi)]
    g = rec.gnss
    inside = (g.t_ns >= lo) & (g.t_ns <= hi)
    g = g.take(np.flatnonzero(inside))
    t = g.t_ns
    if len(t) < 2:
        return [(lo, hi)]
    near = _near_the_ends(g, cfg.privacy_zone_m)
    if near is None:
        d = _distance(t, g.speed)
        if d[-1] < 2 * cfg.privacy_zone_m:
            return [(lo, hi)]
        t_a = int(t[np.searchsorted(d, cfg.privacy_zone_m)])
        t_b = int(t[np.searchsorted(d, d[-1] - cfg.privacy_zone_m, side="right") - 1])
        return [*cuts, (lo, t_a), (t_b, hi)]
    edges = np.diff(np.concatenate([[0], near.astype(np.int8), [0]]))
    for i0, i1 in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1, strict=True):
        a = int(t[i0 - 1]) if i0 > 0 else lo
        b = int(t[i1 + 1]) if i1 + 1 < len(t) else hi
        cuts.append((a, b))
    return cuts


def segment(rec: Recording, cfg: SegmentConfig) -> list[Piece]:
    lo = int(max(rec.acc.t_ns[0], rec.gyro.t_ns[0]))
    hi = int(min(rec.acc.t_ns[-1], rec.gyro.t_ns[-1]))
    if hi - lo < cfg.min_trajectory_s * NS:
        return []
    cuts: list[tuple[int, int, str]] = [
        (a, b, "privacy_zone") for a, b in privacy_cuts(rec, lo, hi, cfg)
    ]
    gap = int(cfg.imu_gap_s * NS)
    for s in (rec.acc, rec.gyro):
        cuts += [(a, b, "imu_gap") for a, b in _gaps(s.t_ns, gap)]
    g = rec.gnss.t_ns
    outage = int(cfg.max_gnss_gap_s * NS)
    cuts += [(a, b, "gnss_outage") for a, b in _gaps(g, outage)]
    if len(g):
        if g[0] - lo > outage:
            cuts.append((lo, int(g[0]), "gnss_outage"))
        if hi - g[-1] > outage:
            cuts.append((int(g[-1]), hi, "gnss_outage"))
    cuts += [(a, b, "handling") for a, b in handling_intervals(rec, cfg)]
    cuts.sort()

    pieces: list[Piece] = []
    anchor = int(g[0]) if len(g) else lo
    cursor, reason = lo, "privacy_zone" if not rec.public_benchmark else "start"
    for a, b, why in [*cuts, (hi, hi, "privacy_zone" if not rec.public_benchmark else "end")]:
        a, b = min(max(a, lo), hi), min(max(b, lo), hi)  # clamp into the kept span
        if a > cursor:
            start = anchor + -((anchor - cursor) // NS) * NS  # ceil to the epoch grid
            end = anchor + ((a - anchor) // NS) * NS  # floor
            n = int((end - start) // NS)
            if n >= cfg.min_trajectory_s:
                pieces.append(Piece(len(pieces), int(start), n, reason, why))
        if b > cursor:
            cursor, reason = b, why
    return pieces


def bins(stream: Stream, piece: Piece) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples inside ``piece``: index, time relative to its start (ns), second index."""
    i0, i1 = np.searchsorted(stream.t_ns, [piece.start_ns, piece.end_ns])
    rel = stream.t_ns[i0:i1] - piece.start_ns
    return np.arange(i0, i1), rel, (rel // NS).astype(np.int32)


def labels(rec: Recording, piece: Piece) -> dict[str, np.ndarray]:
    """Per-second GNSS labels: the fix nearest each second's starting epoch (within 0.5 s)."""
    k = np.arange(piece.n_seconds)
    epochs = piece.start_ns + k * NS
    g = rec.gnss
    out = {
        "sec": k.astype(np.int32),
        "labeled": np.zeros(k.size, dtype=bool),
        "speed_mps": np.full(k.size, np.nan),
        "speed_accuracy_mps": np.full(k.size, np.nan),
        "horizontal_accuracy_m": np.full(k.size, np.nan),
        "fix_offset_ms": np.zeros(k.size, dtype=np.int32),
    }
    if len(g):
        j = (
            np.clip(np.searchsorted(g.t_ns, epochs), 1, len(g) - 1)
            if len(g) > 1
            else np.zeros(k.size, dtype=int)
        )
        if len(g) > 1:
            left_better = np.abs(g.t_ns[j - 1] - epochs) <= np.abs(g.t_ns[j] - epochs)
            j = np.where(left_better, j - 1, j)
        off = g.t_ns[j] - epochs
        ok = np.abs(off) <= NS // 2
        out["labeled"] = ok
        out["speed_mps"] = np.where(ok, g.speed[j], np.nan)
        out["speed_accuracy_mps"] = np.where(ok, g.speed_accuracy[j], np.nan)
        out["horizontal_accuracy_m"] = np.where(ok, g.horizontal_accuracy[j], np.nan)
        out["fix_offset_ms"] = np.where(ok, off // 1_000_000, 0).astype(np.int32)
    if rec.truth_speed is not None and len(rec.truth_speed):
        ts = rec.truth_speed
        inside = (epochs >= ts.t_ns[0]) & (epochs <= ts.t_ns[-1])
        out["truth_speed_mps"] = np.where(inside, np.interp(epochs, ts.t_ns, ts.xyz[:, 0]), np.nan)
    else:
        out["truth_speed_mps"] = np.full(k.size, np.nan)
    for axis in "xyz":
        out[f"truth_q{axis}"] = np.full(k.size, np.nan)
    if rec.truth_pose is not None and len(rec.truth_pose):
        tp = rec.truth_pose  # the pose is piecewise constant: the sample nearest the epoch
        j = np.clip(np.searchsorted(tp.t_ns, epochs), 0, len(tp) - 1)
        inside = (epochs >= tp.t_ns[0]) & (epochs <= tp.t_ns[-1])
        for i, axis in enumerate("xyz"):
            out[f"truth_q{axis}"] = np.where(inside, tp.xyz[j, i], np.nan)
    return out
