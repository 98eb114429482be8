"""Random-rotation augmentation (paper, section 5.3): one rotation uniform on SO(3) per
window, applied to the raw accelerometer and gyroscope samples alike, then the per-second
inputs recomputed (statistics of rotated samples are not rotated statistics)."""

from __future__ import annotations

import torch

from model.features import per_second_torch
from model.torch_rotations import random_rotation


def rotate_raw(raw: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """``raw`` (B, T, rate, 6) rotated by ``R`` (B, 3, 3): both sensors, same rotation."""
    Rt = R.to(raw.dtype).transpose(-1, -2)[:, None, None]  # row vectors: v' = v R^T
    acc = (raw[..., None, :3] @ Rt).squeeze(-2)
    gyro = (raw[..., None, 3:] @ Rt).squeeze(-2)
    return torch.cat([acc, gyro], dim=-1)


def augment(
    raw: torch.Tensor, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotated per-second inputs ``(B, T, 39)`` and the rotations used ``(B, 3, 3)``."""
    R = random_rotation(raw.shape[0], generator)
    return per_second_torch(rotate_raw(raw, R)).to(torch.float32), R
