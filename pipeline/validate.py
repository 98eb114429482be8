"""Validation of a parsed recording: clean what can be cleaned (and count it), reject the rest.

Each rejection is a :class:`~pipeline.errors.Rejected` with a machine-readable code and a
message naming the stream, the field and what was expected.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.constants import GRAVITY, MAX_SPEED_MPS
from pipeline.errors import Rejected
from pipeline.recording import Fixes, Recording, Stream, ground_distance_m


@dataclass(frozen=True)
class Limits:
    min_imu_rate_hz: float = 20.0  # phones
    min_benchmark_rate_hz: float = 5.0  # public data sets (KITTI records at 10 Hz)
    max_nonfinite_fraction: float = 0.01  # more NaN/inf than this: not a glitch
    max_speed_mps: float = MAX_SPEED_MPS
    max_speed_accuracy_mps: float = 3.0  # accuracy gate for labels
    max_horizontal_accuracy_m: float = 50.0
    min_duration_s: float = 30.0
    gravity_band: tuple[float, float] = (0.8 * GRAVITY, 1.2 * GRAVITY)  # median |acc|
    max_bad_speed_fraction: float = 0.5  # beyond this the GNSS stream is implausible
    speed_to_displacement: tuple[float, float] = (0.7, 1.4)  # integrated speed / distance


def _clean_stream(s: Stream, name: str, rec: Recording, limits: Limits) -> Stream:
    if len(s) == 0:
        raise Rejected("missing_stream", f"{name}: no samples (expected a {name} stream)")
    finite = np.isfinite(s.xyz).all(axis=1)
    n_bad = int((~finite).sum())
    if n_bad > limits.max_nonfinite_fraction * len(s):
        raise Rejected(
            "non_finite",
            f"{name}: {n_bad} of {len(s)} samples are NaN or infinite "
            f"(at most {limits.max_nonfinite_fraction:.0%} expected)",
        )
    if n_bad:
        rec.dropped[f"{name}: non-finite sample"] += n_bad
        s = s.take(np.flatnonzero(finite))
    return _order(s, name, rec)


MAX_CONFLICTS = 0.01  # a few samples repeating a time with other values are a glitch
REVERSED = 0.9  # share of steps back in time beyond which the clock runs backwards
CLOCK_JUMP_S = 2.0  # a step back longer than this is the clock reset, not threads interleaving
JUMPS = 0.001  # at most this share of steps back: a stream in order but for its resets
MAX_RATE_HZ = 5_000.0  # phones sample at 500 Hz at most: faster, the unit is not ns
SPAN_GAP_S = 10.0  # streams of one recording start and end together, within this


def _values(s) -> np.ndarray:
    return s.xyz if isinstance(s, Stream) else s.speed[:, None]


def _order(s, name: str, rec: Recording):
    """Sort out-of-order samples (loggers that write from several threads interleave
    them) and drop repeated ones, counted; reject a stream whose clock runs backwards, or
    which repeats times with other values beyond a glitch."""
    steps = np.diff(s.t_ns) if len(s) > 1 else np.zeros(0, np.int64)
    back = int(np.sum(steps < 0))
    if len(s) > 10 and back > REVERSED * (len(s) - 1):
        raise Rejected(
            "unordered_time",
            f"{name}: {back} of {len(s) - 1} steps go back in time (a reversed file?); "
            "increasing time expected",
        )
    if 0 < back <= max(3, JUMPS * len(s)):  # in order but for a few steps: a reset?
        worst = float(-steps.min()) / 1e9
        if worst > CLOCK_JUMP_S:
            at = int(np.argmin(steps)) + 1
            raise Rejected(
                "clock_jump",
                f"{name}: the clock jumps back {worst:.0f} s at sample {at} of {len(s)} "
                f"(at most {CLOCK_JUMP_S:g} s of reordering expected: one clock per stream)",
            )
    if back:
        rec.dropped[f"{name}: out-of-order timestamps sorted"] += back
        s = s.take(np.argsort(s.t_ns, kind="stable"))
    if len(s) > 1:
        dup = np.diff(s.t_ns) == 0
        if dup.any():
            v = _values(s)
            differ = dup & np.any(v[1:] != v[:-1], axis=1)
            n_conflict = int(differ.sum())
            if n_conflict > max(10, MAX_CONFLICTS * len(s)):
                raise Rejected(
                    "conflicting_samples",
                    f"{name}: {n_conflict} samples repeat a timestamp with other values "
                    f"(at most {MAX_CONFLICTS:.0%} dropped; one value per time expected)",
                )
            rec.dropped[f"{name}: duplicate timestamp"] += int(dup.sum())
            s = s.take(np.flatnonzero(np.concatenate([[True], ~dup])))
    return s


# Unix milliseconds of 2001-01-01 and 2103-01-01: a recording start outside is no clock
START_UTC_MS = (978_307_200_000, 4_197_024_000_000)


def validate(rec: Recording, limits: Limits | None = None) -> Recording:
    """Return the cleaned recording (sorted, de-duplicated, gated) or raise ``Rejected``."""
    limits = limits or Limits()
    if rec.start_utc_ms is not None and not (START_UTC_MS[0] <= rec.start_utc_ms < START_UTC_MS[1]):
        raise Rejected(
            "implausible_time",
            "recording start: outside 2001-2103 (expected Unix milliseconds of the start)",
        )
    rec.acc = _clean_stream(rec.acc, "accelerometer", rec, limits)
    rec.gyro = _clean_stream(rec.gyro, "gyroscope", rec, limits)
    if rec.mag is not None:
        rec.mag = _clean_stream(rec.mag, "magnetometer", rec, limits) if len(rec.mag) else None

    floor = limits.min_benchmark_rate_hz if rec.public_benchmark else limits.min_imu_rate_hz
    for name, s in (("accelerometer", rec.acc), ("gyroscope", rec.gyro)):
        rate = s.rate_hz()
        if rate > MAX_RATE_HZ:
            raise Rejected(
                "timestamp_unit",
                f"{name}: {len(s)} samples at {rate:.2g} Hz (at most {MAX_RATE_HZ:g} Hz "
                "expected: timestamps in ms or µs where ns are expected?)",
            )
        if rate < floor:
            raise Rejected("low_rate", f"{name}: {rate:.1f} Hz (at least {floor:g} Hz expected)")
    duration = (rec.acc.t_ns[-1] - rec.acc.t_ns[0]) / 1e9
    if duration < limits.min_duration_s:
        raise Rejected(
            "too_short",
            f"accelerometer: {duration:.1f} s of data (at least "
            f"{limits.min_duration_s:g} s expected)",
        )

    if len(rec.gnss):  # its clock judged before its span (a jump moves where it starts)
        rec.gnss = _order(rec.gnss, "gnss", rec)
    _check_spans(rec)
    norm = rec.acc.median_norm()
    lo, hi = limits.gravity_band
    if not lo <= norm <= hi:
        hint = " (values in g?)" if 0.8 <= norm <= 1.2 else ""
        raise Rejected(
            "implausible_units",
            f"accelerometer: median |acc| is {norm:.2f} m/s^2, "
            f"expected about {GRAVITY:.2f} (gravity){hint}",
        )
    gyro_norm = rec.gyro.median_norm()
    if gyro_norm > 10.0:
        raise Rejected(
            "implausible_units",
            f"gyroscope: median |w| is {gyro_norm:.1f}, "
            "expected rad/s (a car turns at well under 1 rad/s; degrees?)",
        )

    rec.gnss = _gate_gnss(rec.gnss, rec, limits)
    if rec.truth_speed is not None:
        rec.truth_speed = _order(rec.truth_speed, "truth", rec)
    if rec.truth_pose is not None:
        rec.truth_pose = _order(rec.truth_pose, "truth pose", rec)
    return rec


def _check_spans(rec: Recording) -> None:
    """The streams of one recording end together: the accelerometer and the gyroscope
    within ``SPAN_GAP_S`` of each other, and the IMU not before the GNSS fixes (GNSS may
    end early: a garage). A stream that ends well before the others is a file cut short:
    ``truncated``. Starts are not judged (a cut loses its end; GnssLogger logs fixes
    before its sensors start, a phone may hold a cached first fix): fixes outside the
    IMU's span are dropped and counted."""
    a1, g1 = int(rec.acc.t_ns[-1]), int(rec.gyro.t_ns[-1])
    problems = []
    if (g1 - a1) / 1e9 > SPAN_GAP_S:
        problems.append(f"accelerometer ends {(g1 - a1) / 1e9:.0f} s before the gyroscope")
    if (a1 - g1) / 1e9 > SPAN_GAP_S:
        problems.append(f"gyroscope ends {(a1 - g1) / 1e9:.0f} s before the accelerometer")
    imu0 = max(int(rec.acc.t_ns[0]), int(rec.gyro.t_ns[0]))
    imu1 = min(a1, g1)
    if len(rec.gnss):
        f1 = int(rec.gnss.t_ns.max())
        if (f1 - imu1) / 1e9 > SPAN_GAP_S:
            problems.append(f"the IMU ends {(f1 - imu1) / 1e9:.0f} s before the last GNSS fix")
    if problems:
        raise Rejected(
            "truncated",
            "; ".join(problems) + f" (streams of one recording end together, within "
            f"{SPAN_GAP_S:g} s: a file cut short?)",
        )
    if len(rec.gnss):
        inside = (rec.gnss.t_ns >= imu0) & (rec.gnss.t_ns <= imu1)
        if not inside.all():
            rec.dropped["gnss: fix outside the IMU's span"] += int((~inside).sum())
            rec.gnss = rec.gnss.take(np.flatnonzero(inside))


def _gate_gnss(g: Fixes, rec: Recording, limits: Limits) -> Fixes:
    if len(g) == 0:
        raise Rejected("missing_stream", "gnss: no fixes with speed (expected GNSS speed labels)")
    g = _order(g, "gnss", rec)
    speed_ok = np.isfinite(g.speed) & (g.speed >= 0) & (g.speed <= limits.max_speed_mps)
    if (~speed_ok).mean() > limits.max_bad_speed_fraction:
        raise Rejected(
            "implausible_speed",
            f"gnss: {int((~speed_ok).sum())} of {len(g)} speeds "
            f"outside 0 to {limits.max_speed_mps:g} m/s (km/h or mph?)",
        )
    acc_ok = ~(g.speed_accuracy > limits.max_speed_accuracy_mps) & ~(
        g.horizontal_accuracy > limits.max_horizontal_accuracy_m
    )  # NaN (not reported) passes
    keep = speed_ok & acc_ok
    if (~speed_ok).any():
        rec.dropped["gnss: speed out of range"] += int((~speed_ok).sum())
    if (speed_ok & ~acc_ok).any():
        rec.dropped["gnss: accuracy gate"] += int((speed_ok & ~acc_ok).sum())
    g = g.take(np.flatnonzero(keep))
    _check_speed_against_positions(g, limits)
    return g


def _check_speed_against_positions(g: Fixes, limits: Limits) -> None:
    """Speeds integrated over consecutive fixes (at most 2 s apart, moving) against the
    straight-line distance between their positions: a unit error (km/h as m/s: x3.6,
    x18 ...) moves the ratio far from 1; position noise and curves move it a little."""
    ok = np.isfinite(g.lat_deg) & np.isfinite(g.lon_deg)
    if ok.sum() < 30:
        return  # no positions to judge by
    t, v = g.t_ns[ok] / 1e9, g.speed[ok]
    lat, lon = g.lat_deg[ok], g.lon_deg[ok]
    dt = np.diff(t)
    step = ground_distance_m(lat[1:], lon[1:], lat[:-1], lon[:-1])
    moving = (dt > 0) & (dt <= 2.0) & (v[1:] > 3.0) & (v[:-1] > 3.0)
    if moving.sum() < 30 or step[moving].sum() < 200.0:
        return
    ratio = float(np.sum(dt[moving] * (v[1:] + v[:-1])[moving] / 2) / step[moving].sum())
    lo, hi = limits.speed_to_displacement
    if not lo <= ratio <= hi:
        raise Rejected(
            "implausible_speed",
            f"gnss: the speeds cover {ratio:.2f}x the distance between the reported "
            f"positions ({lo:g}-{hi:g}x expected; km/h or mph as m/s?)",
        )
