"""Phone-to-vehicle alignment from gravity and PCA, as the PCA baselines need it.

VeTorch, DeepTrack and the physics baseline assume the IMU is already in the vehicle
frame; the paper initialises them "using the first 100 seconds of the test trajectory"
with GNSS to find stationary and forward segments. Per trajectory, from the per-second
pre-integrated acceleration ``I_k`` of its first ``init_s`` seconds:

1. gravity (up, +9.81 at rest, as :data:`model.features.GRAVITY_REF`): the mean of ``I_k``
   over the seconds GNSS says are stationary (speed < 0.5 m/s), else over all of them;
2. forward axis: the first principal component of ``I_k`` projected on the horizontal
   plane (longitudinal acceleration dominates a car's horizontal specific force);
3. its sign: the one whose forward acceleration correlates positively with the GNSS speed
   change (the principal component alone cannot tell braking from accelerating).

The rotation's rows are the vehicle axes in phone coordinates (x right, y forward, z up),
so ``R @ a_phone`` is the vehicle-frame vector, as for the simulator's pose.
"""

from __future__ import annotations

import numpy as np

INIT_S = 100
STATIONARY_MPS = 0.5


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


def align_raw(raw: np.ndarray, speed: np.ndarray, init_s: int = INIT_S) -> np.ndarray:
    """Raw samples ``(n, rate, 6)`` of one trajectory in its PCA vehicle frame."""
    import torch

    from model.augment import rotate_raw
    from model.features import preintegrate

    t = torch.from_numpy(np.asarray(raw, dtype=np.float64))
    R = pca_alignment(preintegrate(t[..., :3]).numpy(), speed, init_s)
    return rotate_raw(t[None], torch.from_numpy(R)[None])[0].numpy()
