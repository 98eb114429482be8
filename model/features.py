"""Per-second inputs of DVSE (paper, sections 4.3 and 5.2): one implementation, in PyTorch.

The raw IMU of a trajectory is resampled to ``rate`` samples per second on each second's
own grid (sample ``j`` of second ``k`` at ``k + (j + 0.5) / rate`` s), giving ``raw`` of
shape ``(..., rate, 6)`` (accelerometer xyz, gyroscope xyz). From it, per second:

* six statistics per axis for each sensor: standard deviation, maximum, minimum, root mean
  square, skewness and kurtosis (population moments, Fisher kurtosis: the definitions of
  ``scipy.stats.skew`` / ``kurtosis`` with their defaults), 18 + 18 values; skewness and
  kurtosis are 0 where an axis is constant;
* the pre-integrated acceleration ``I_k = sum_j acc_kj / rate`` (m/s, phone frame).

The same functions serve dataset building (NumPy in, via :func:`per_second`) and
augmentation during training (batched tensors, via :func:`per_second_torch`): the model
rotates raw samples and recomputes, because statistics of rotated data are not rotated
statistics, while the linear pre-integration rotates exactly.
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.constants import GRAVITY

STATS = ("std", "max", "min", "rms", "skew", "kurt")
AXES = ("x", "y", "z")
GRAVITY_REF = (0.0, 0.0, GRAVITY)  # MTN's gravity reference
EPS = 1e-12


def feature_names(sensor: str) -> list[str]:
    return [f"{sensor}_{s}_{a}" for s in STATS for a in AXES]


FEATURES = [*feature_names("acc"), *feature_names("gyro"), "preint_x", "preint_y", "preint_z"]
PREINT = slice(FEATURES.index("preint_x"), FEATURES.index("preint_z") + 1)  # 36:39
GYRO_MAX = slice(FEATURES.index("gyro_max_x"), FEATURES.index("gyro_max_z") + 1)
GYRO_MIN = slice(FEATURES.index("gyro_min_x"), FEATURES.index("gyro_min_z") + 1)


def resample(t_ns: np.ndarray, xyz: np.ndarray, n_seconds: int, rate: int) -> np.ndarray:
    """Linear interpolation of ``xyz`` (N, 3) at times ``t_ns`` (ns since the trajectory
    start) onto ``rate`` points per second: ``(n_seconds, rate, 3)``."""
    grid = (np.arange(n_seconds * rate) + 0.5) / rate * 1e9
    t = t_ns.astype(np.float64)
    out = np.empty((n_seconds * rate, 3), dtype=np.float64)
    for i in range(3):
        out[:, i] = np.interp(grid, t, xyz[:, i])
    return out.reshape(n_seconds, rate, 3)


def second_stats(x: torch.Tensor) -> torch.Tensor:
    """``(..., rate, 3)`` samples to ``(..., 18)`` statistics, :data:`STATS` x axes."""
    mean = x.mean(dim=-2)
    d = x - mean.unsqueeze(-2)
    d2 = d * d
    m2 = d2.mean(dim=-2)
    m3 = (d2 * d).mean(dim=-2)
    m4 = (d2 * d2).mean(dim=-2)
    flat = m2 <= EPS * torch.clamp(mean * mean, min=1.0)
    safe = torch.where(flat, torch.ones_like(m2), m2)
    zero = torch.zeros_like(m2)
    skew = torch.where(flat, zero, m3 / safe**1.5)
    kurt = torch.where(flat, zero, m4 / (safe * safe) - 3.0)
    rms = torch.sqrt((x * x).mean(dim=-2))
    return torch.cat([torch.sqrt(m2), x.amax(dim=-2), x.amin(dim=-2), rms, skew, kurt], dim=-1)


def preintegrate(acc: torch.Tensor) -> torch.Tensor:
    """``(..., rate, 3)`` accelerometer samples to ``(..., 3)`` velocity increments (m/s)."""
    return acc.mean(dim=-2)


def per_second_torch(raw: torch.Tensor) -> torch.Tensor:
    """``(..., rate, 6)`` to the 39 per-second inputs: acc stats, gyro stats, I."""
    acc, gyro = raw[..., :3], raw[..., 3:]
    return torch.cat([second_stats(acc), second_stats(gyro), preintegrate(acc)], dim=-1)


def gyro_midrange(features: torch.Tensor) -> torch.Tensor:
    """``(..., 39)`` per-second inputs to each second's rotation rate ``(..., 3)`` (rad/s):
    the midrange of its gyroscope samples, what the inputs keep of their mean."""
    return (features[..., GYRO_MAX] + features[..., GYRO_MIN]) / 2


def per_second(raw: np.ndarray) -> np.ndarray:
    """NumPy in, float32 out; computed in float64 (float32 moments lose digits)."""
    t = torch.from_numpy(np.asarray(raw, dtype=np.float64))
    return per_second_torch(t).numpy().astype(np.float32)
