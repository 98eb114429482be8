"""Alignments: phone-to-vehicle from gravity and PCA (VeTorch, DeepTrack, physics,
AI-IMU), a GNSS-aided one with the forward axis' scale and offset (``calibrated``: DVSE's
pre-outage calibration), and phone-to-world per second from gravity and the magnetometer
(DeepVIP).

PCA alignment:

VeTorch, DeepTrack and the physics baseline assume the IMU is already in the vehicle
frame; the paper initialises them "using the first 100 seconds of the test trajectory"
with GNSS to find stationary and forward segments. That would let them see the GNSS of the
very windows they are scored on, so the evaluation aligns each outage window from its
context only (model.outage); training windows, whose GNSS is the label anyway, use the
trajectory's first ``INIT_S`` seconds. From the per-second pre-integrated acceleration
``I_k`` of the first ``init_s`` seconds given:

1. gravity (up, +g at rest, as :data:`model.features.GRAVITY_REF`): the mean of ``I_k``
   over the seconds GNSS says are stationary (speed < 0.5 m/s), else over all of them;
2. forward axis: the first principal component of ``I_k`` projected on the horizontal
   plane (longitudinal acceleration dominates a car's horizontal specific force);
3. its sign: the one whose forward acceleration correlates positively with the GNSS speed
   change (the principal component alone cannot tell braking from accelerating).

The rotation's rows are the vehicle axes in phone coordinates (x right, y forward, z up),
so ``R @ a_phone`` is the vehicle-frame vector, as for the simulator's pose.

Pre-outage calibration (``calibrated``, the INS idea: calibrate while GNSS is there, carry
it through the outage). PCA finds an axis of large horizontal specific force, which in a
context full of turns is the lateral one (on the simulator, one test window in ten gets
an axis off by more than 70°). GNSS says which axis it is: with ``h_k`` the
horizontal specific force of second ``k`` in the PCA frame (right, forward) and ``dv_k``
the GNSS speed change, the least-squares fit ``dv_k = h_k . u + b``, ridge-regularised
toward the PCA forward axis ``u = (0, 1)`` with weight :data:`CALIBRATION_PRIOR` (m/s)²
(so that a context without acceleration keeps PCA's axis and scale), gives

* the forward axis, the direction of ``u``;
* the forward scale ``a = |u|``: the body pitch that grows with acceleration (the body
  squats and dives, tilting the phone) and the accelerometer's scale;
* the offset ``b``: what a rotation cannot hold, accelerometer bias, the gravity a
  residual tilt leaks forward, the mean road grade.

The samples are rotated into that frame and the forward axis mapped to ``a y + b``, so
that a car at constant speed integrates to zero. (The prior's weight was chosen on the
validation split's outage windows, among 0.3, 1, 3 and 10.)

GNSS delay: a phone's GNSS speed is late (the receiver filters it): the iPhone of
``../shared/data/real/phyphox`` is 1.25-1.5 s behind its IMU, the simulator's phones 0-1.5 s.
A second's speed change then matches the specific force of a second ``d`` earlier, and a
fit that takes it as on time shrinks the scale ``a`` (0.4-0.5 instead of ~0.9 on that
iPhone, so an outage integrates half of every speed change). The fit is made with the
force delayed by each of :data:`DELAYS_S` (:func:`delayed`) and the delay with the smallest
residual kept (:func:`fit_forward`), as the paper's matching loss picks a 0 or 1 s shift.
The outage's integration itself is not shifted: it starts from the GNSS speed of the
outage start, and the delay costs at most ``a d`` at either end, not a drift.

Recent offset: the offset is not one constant of the drive. Its largest part is the road's
grade (``g`` sin of it: 0.1 m/s² per 0.6°), which changes along the road, and the
accelerometer's bias walks; what the outage inherits is the offset of its start. So ``b``
is the mean residual of the fit weighted toward the context's end, ``exp(-age /``
:data:`OFFSET_TAU_S` ``)`` (a steady-state filter of an offset that walks); axis and scale,
which belong to the mount, come from the whole context. (The time constant was chosen on
the validation split's 60 s outage windows among 10, 20, 30 and 60 s, and the whole context.)

World alignment (DeepVIP's per-second coordinate transformation): for every second ``k``,
up from the mean specific force of the last ``GRAVITY_S`` seconds (a phone's gravity
sensor is such a low-pass filter), east = magnetometer x up, north = up x east; rows
(east, north, up). Where the upload has no magnetometer, east is the phone's x axis made
horizontal: the heading is then arbitrary but fixed in the phone.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

INIT_S = 100
STATIONARY_MPS = 0.5
GRAVITY_S = 5
CALIBRATION_PRIOR = 1.0
DELAYS_S = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0)  # GNSS speed behind the IMU
OFFSET_TAU_S = 30.0  # the offset's weight halves every 21 s back from the outage start


class Fit(NamedTuple):
    """How a calibration fits: the GNSS delays it considers, and the time constant of its
    offset's weights (None: every context second alike)."""

    delays: tuple[float, ...] = DELAYS_S
    offset_tau_s: float | None = OFFSET_TAU_S


DEFAULT_FIT = Fit()
# the calibrated kinds (DVSEConfig.gnss_delay and .recent_offset pick one)
CALIBRATED = {
    "calibrated": DEFAULT_FIT,
    "calibrated_on_time": Fit(delays=(0.0,)),
    "calibrated_flat_offset": Fit(offset_tau_s=None),
    "calibrated_on_time_flat_offset": Fit((0.0,), None),  # runs of before 2026-12-15
}
KINDS = ("pca", *CALIBRATED, "world")


def pca_alignment(preint: np.ndarray, speed: np.ndarray, init_s: int = INIT_S) -> np.ndarray:
    """``preint`` (n, 3) and GNSS ``speed`` at second boundaries (``speed[k]`` at the start
    of second ``k``, NaN where unknown) to the (3, 3) phone-to-vehicle rotation."""
    speed = np.asarray(speed, dtype=np.float64)
    m = min(init_s, len(preint), len(speed) - 1)  # seconds with a speed at both ends
    if m < 3:
        raise ValueError(f"alignment needs at least 3 seconds, got {m}")
    preint = np.asarray(preint, dtype=np.float64)[:m]
    dv = np.diff(speed[: m + 1])
    still = np.isfinite(dv) & (speed[:m] < STATIONARY_MPS) & (speed[1 : m + 1] < STATIONARY_MPS)
    g = preint[still].mean(axis=0) if still.sum() >= 5 else preint.mean(axis=0)
    up = g / np.linalg.norm(g)
    horizontal = preint - np.outer(preint @ up, up)
    horizontal -= horizontal.mean(axis=0)
    forward = np.linalg.svd(horizontal, full_matrices=False)[2][0]
    forward -= (forward @ up) * up
    forward /= np.linalg.norm(forward)
    ok = np.isfinite(dv)
    if ok.any() and float((horizontal[ok] @ forward) @ dv[ok]) < 0:
        forward = -forward
    right = np.cross(forward, up)
    return np.stack([right, forward, up])


def delayed(h: np.ndarray, delay_s: float) -> np.ndarray:
    """Per-second values ``h`` (n, ...) as a signal ``delay_s`` seconds late: row ``k`` is
    the mean of ``h`` over ``[k - delay_s, k + 1 - delay_s]`` (linear in the fraction); the
    first rows, which would need seconds before the start, are NaN."""
    i = int(np.floor(delay_s))
    frac, n = float(delay_s - i), len(h)
    out = np.full(h.shape, np.nan)
    if frac == 0:
        out[i:] = h[: max(n - i, 0)]
    else:
        out[i + 1 :] = (1.0 - frac) * h[1 : max(n - i, 1)] + frac * h[: max(n - i - 1, 0)]
    return out


def calibration(
    preint: np.ndarray, speed: np.ndarray, init_s: int = INIT_S, fit: Fit = DEFAULT_FIT
) -> tuple[np.ndarray, float, float]:
    """The calibrated frame's rotation (rows right, forward, up in phone coordinates), the
    forward scale ``a`` and offset ``b`` (m/s per second, as ``I``) from the first
    ``init_s`` seconds (``speed`` as :func:`pca_alignment`), fitted as ``fit`` says
    (:func:`fit_forward`)."""
    return calibration_and_delay(preint, speed, init_s, fit)[:3]


def calibration_and_delay(
    preint: np.ndarray, speed: np.ndarray, init_s: int = INIT_S, fit: Fit = DEFAULT_FIT
) -> tuple[np.ndarray, float, float, float]:
    """:func:`calibration`'s ``(R, a, b)`` and the GNSS delay its fit chose (s; NaN
    without a speed change to fit)."""
    R = pca_alignment(preint, speed, init_s)
    speed = np.asarray(speed, dtype=np.float64)
    m = min(init_s, len(preint), len(speed) - 1)
    dv = np.diff(speed[: m + 1])
    h = np.asarray(preint, dtype=np.float64)[:m] @ R[:2].T  # (right, forward)
    found = fit_forward(h, dv, fit)
    if found is None:
        return R, 1.0, 0.0, float("nan")
    u, b, d = found
    a = float(np.linalg.norm(u))
    if a < 1e-9:  # GNSS says the horizontal specific force tells nothing: keep PCA's axes
        return R, 0.0, b, d
    forward = (u[0] * R[0] + u[1] * R[1]) / a
    return np.stack([np.cross(forward, R[2]), forward, R[2]]), a, b, d


def fit_forward(h: np.ndarray, dv: np.ndarray, fit: Fit = DEFAULT_FIT):
    """The ridge fit ``dv_k = h_k(d) . u + b`` of the GNSS speed changes ``dv`` (n,) on the
    horizontal specific force ``h`` (n, 2) seen ``d`` seconds late (:func:`delayed`), for
    the delay ``d`` of ``fit.delays`` with the smallest residual over the seconds every
    delay can fit: ``(u, b, d)``, or None without a speed change to fit. With
    ``fit.offset_tau_s``, ``b`` is then the residual's mean weighted toward the last
    seconds (``exp(-age / tau)``)."""
    lead = int(np.ceil(max(fit.delays)))
    best = None
    for d in fit.delays:
        hd = delayed(h, d)
        ok = np.isfinite(dv) & np.isfinite(hd).all(axis=1)
        ok[:lead] = False
        if not ok.any():
            continue
        x, y = hd[ok], dv[ok]
        xc = x - x.mean(axis=0)
        prior = CALIBRATION_PRIOR * np.eye(2)
        u = np.linalg.solve(xc.T @ xc + prior, xc.T @ (y - y.mean()) + prior @ [0.0, 1.0])
        b = float(y.mean() - x.mean(axis=0) @ u)
        rss = float(((x @ u + b - y) ** 2).sum())
        if best is None or rss < best[0]:
            best = (rss, u, b, float(d), ok, x, y)
    if best is None:
        return None
    _, u, b, d, ok, x, y = best
    if fit.offset_tau_s is not None:
        age = (len(dv) - 1 - np.flatnonzero(ok)).astype(np.float64)
        w = np.exp(-age / fit.offset_tau_s)
        b = float(w @ (y - x @ u) / w.sum())
    return u, b, d


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def world_rotations(preint: np.ndarray, mag: np.ndarray, gravity_s: int = GRAVITY_S) -> np.ndarray:
    """``(n, 3)`` pre-integrated acceleration and magnetometer (NaN: none) to ``(n, 3, 3)``
    phone-to-world (east, north, up) rotations, causal."""
    preint = np.asarray(preint, dtype=np.float64)
    c = np.cumsum(np.vstack([np.zeros((1, 3)), preint]), axis=0)
    k = np.arange(1, len(preint) + 1)
    lo = np.maximum(k - gravity_s, 0)
    up = _unit((c[k] - c[lo]) / (k - lo)[:, None])
    mag = np.asarray(mag, dtype=np.float64)
    phone_x = np.broadcast_to([1.0, 0.0, 0.0], up.shape)
    heading = np.where(np.isfinite(mag).all(axis=1, keepdims=True), mag, np.nan)
    east = np.cross(heading, up)
    fallback = phone_x - (phone_x * up).sum(-1, keepdims=True) * up
    bad = ~np.isfinite(east).all(axis=1) | (np.linalg.norm(np.nan_to_num(east), axis=1) < 1e-9)
    east[bad] = fallback[bad]
    east = _unit(east)
    north = np.cross(up, east)
    return np.stack([east, north, up], axis=1)


def rotations(
    kind: str, preint: np.ndarray, speed: np.ndarray, mag: np.ndarray, init_s: int = INIT_S
) -> np.ndarray:
    """Per-second rotations ``(n, 3, 3)`` for alignment ``kind``; ``pca`` from the first
    ``init_s`` seconds (and the speeds ``speed`` gives: NaN or absent ones are unknown)."""
    if kind == "pca":
        R = pca_alignment(preint, speed, init_s)
        return np.broadcast_to(R, (len(preint), 3, 3)).copy()
    if kind == "world":
        return world_rotations(preint, mag)
    if kind in CALIBRATED:  # also rescales the forward axis: not a rotation alone
        raise ValueError(f"alignment {kind!r}: use calibration() and calibrate_raw()")
    raise ValueError(f"alignment {kind!r}: expected one of {', '.join(KINDS)}")


def align_raw(
    raw: np.ndarray,
    speed: np.ndarray,
    mag: np.ndarray | None = None,
    kind: str = "pca",
    init_s: int = INIT_S,
) -> np.ndarray:
    """Raw samples ``(n, rate, 6)`` in the frame of alignment ``kind`` (``pca`` and
    ``calibrated`` from the first ``init_s`` seconds: the evaluation passes a window's
    context, and only its speeds)."""
    import torch

    from model.augment import rotate_raw
    from model.features import preintegrate

    t = torch.from_numpy(np.asarray(raw, dtype=np.float64))
    n = t.shape[0]
    if kind in CALIBRATED:
        R, a, b = calibration(preintegrate(t[..., :3]).numpy(), speed, init_s, CALIBRATED[kind])
        return calibrate_raw(t, torch.from_numpy(R), a, b).numpy()
    mag = np.full((n, 3), np.nan) if mag is None else mag
    R = rotations(kind, preintegrate(t[..., :3]).numpy(), speed, mag, init_s)
    # each second as its own batch element: one rotation per second
    return rotate_raw(t[:, None], torch.from_numpy(R))[:, 0].numpy()


def calibrate_raw(raw, R, a: float, b: float):
    """Raw samples ``(n, rate, 6)`` (a tensor) rotated by ``R`` (3, 3), the forward
    accelerometer axis ``y`` mapped to ``a y + b``."""
    from model.augment import rotate_raw

    out = rotate_raw(raw[None], R[None])[0].clone()
    out[..., 1] = a * out[..., 1] + b
    return out
