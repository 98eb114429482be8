"""benchmarks/diagnostics/gravity_tracking.py: the gravity carried by the gyroscope is
right when the gyroscope is (the benchmark's verdict on real bias is its own)."""

from __future__ import annotations

import numpy as np

from pipeline import rotations as rot
from tests.conftest import benchmark_script


def _script():
    return benchmark_script("gravity_tracking")


def test_tracked_gravity_follows_a_pitching_car_through_the_outage():
    """A car turning and pitching (grade) with a gyroscope bias off the vertical: after a
    context of a steady turn (the bias seen as the mean rate off the vertical), the
    gravity carried through 30 s of outage follows the true pitch to 0.1°."""
    gt = _script()
    rate, context, n = 50, 40, 70
    R_v_p = rot.random_rotation(np.random.default_rng(3))  # phone to vehicle
    t = (np.arange(n * rate) + 0.5) / rate
    yaw_rate = 0.05
    pitch = np.where(t < context, 0.0, 0.03 * np.sin((t - context) / 30.0 * np.pi / 2))
    pitch_rate = np.gradient(pitch, t)
    up_v = np.stack([np.zeros_like(t), np.sin(pitch), np.cos(pitch)], axis=1)
    # body rates: the pitch about the right axis, the yaw about the world's vertical
    w_v = pitch_rate[:, None] * [1.0, 0.0, 0.0] + yaw_rate * up_v
    bias = R_v_p.T @ np.array([0.004, -0.003, 0.0])  # off the vertical, in the phone frame
    gyro = w_v @ R_v_p + bias  # phone frame: R_v_p^T w_v
    # constant speed 10 m/s: gravity and the turn's centripetal acceleration (to the left)
    acc = (9.81 * up_v + [-10.0 * yaw_rate, 0.0, 0.0]) @ R_v_p
    raw = np.concatenate([acc, gyro], axis=1).reshape(n, rate, 6)
    R = R_v_p  # rows: right, forward, up in phone coordinates
    speeds = np.full(context + 1, 10.0)
    up = gt.tracked_up(raw, R, speeds, context, tau=5.0).reshape(-1, 3)
    true_up_p = up_v @ R_v_p
    err = np.degrees(np.arccos(np.clip((up * true_up_p).sum(axis=1), -1.0, 1.0)))
    assert err[context * rate :].max() < 0.1, err.max()
    frozen = np.degrees(np.arccos(np.clip(true_up_p @ R[2], -1.0, 1.0)))
    assert frozen.max() > 1.5  # what freezing the context's gravity would miss
