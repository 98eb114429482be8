"""Per-second inputs of DVSE (paper, sections 4.3 and 5.2), vectorised in NumPy.

The raw IMU of a trajectory is resampled to ``rate`` samples per second on each second's
own grid (sample ``j`` of second ``k`` at ``k + (j + 0.5) / rate`` s), giving ``raw`` of
shape ``(n_seconds, rate, 6)`` (accelerometer xyz, gyroscope xyz). From it, per second:

* six statistics per axis for each sensor: standard deviation, maximum, minimum, root mean
  square, skewness and kurtosis (population moments, Fisher kurtosis: the definitions of
  ``scipy.stats.skew`` / ``kurtosis`` with their defaults), 18 + 18 values; skewness and
  kurtosis are 0 where an axis is constant;
* the pre-integrated acceleration ``I_k = sum_j acc_kj / rate`` (m/s, phone frame).

Augmentation rotates ``raw`` and recomputes: statistics of rotated data are not rotated
statistics, while the pre-integration is linear and rotates exactly.
"""

from __future__ import annotations

import numpy as np

STATS = ("std", "max", "min", "rms", "skew", "kurt")
AXES = ("x", "y", "z")
GRAVITY_REF = np.array([0.0, 0.0, 9.81], dtype=np.float32)  # MTN's gravity reference
EPS = 1e-12


def feature_names(sensor: str) -> list[str]:
    return [f"{sensor}_{s}_{a}" for s in STATS for a in AXES]


def resample(t_ns: np.ndarray, xyz: np.ndarray, n_seconds: int, rate: int) -> np.ndarray:
    """Linear interpolation of ``xyz`` (N, 3) at times ``t_ns`` (ns since the trajectory
    start) onto ``rate`` points per second: ``(n_seconds, rate, 3)``."""
    grid = (np.arange(n_seconds * rate) + 0.5) / rate * 1e9
    t = t_ns.astype(np.float64)
    out = np.empty((n_seconds * rate, 3), dtype=np.float64)
    for i in range(3):
        out[:, i] = np.interp(grid, t, xyz[:, i])
    return out.reshape(n_seconds, rate, 3)


def second_stats(x: np.ndarray) -> np.ndarray:
    """``(n, rate, 3)`` samples to ``(n, 18)`` statistics ordered as :data:`STATS` x axes."""
    mean = x.mean(axis=1)
    d = x - mean[:, None, :]
    m2 = np.mean(d * d, axis=1)
    m3 = np.mean(d * d * d, axis=1)
    m4 = np.mean((d * d) ** 2, axis=1)
    std = np.sqrt(m2)
    flat = m2 <= EPS * np.maximum(1.0, mean * mean)
    safe = np.where(flat, 1.0, m2)
    skew = np.where(flat, 0.0, m3 / safe**1.5)
    kurt = np.where(flat, 0.0, m4 / safe**2 - 3.0)
    rms = np.sqrt(np.mean(x * x, axis=1))
    return np.concatenate([std, x.max(axis=1), x.min(axis=1), rms, skew, kurt], axis=1)


def preintegrate(acc: np.ndarray) -> np.ndarray:
    """``(n, rate, 3)`` accelerometer samples to ``(n, 3)`` velocity increments (m/s)."""
    return acc.sum(axis=1) / acc.shape[1]


def per_second(raw: np.ndarray) -> np.ndarray:
    """``raw`` (n, rate, 6) to the 39 per-second inputs: acc stats, gyro stats, I.

    Computed in float64 whatever the input (float32 moments lose digits), stored float32.
    """
    raw = np.asarray(raw, dtype=np.float64)
    return np.concatenate(
        [second_stats(raw[..., :3]), second_stats(raw[..., 3:]), preintegrate(raw[..., :3])],
        axis=1,
    ).astype(np.float32)


FEATURES = [*feature_names("acc"), *feature_names("gyro"), "preint_x", "preint_y", "preint_z"]
