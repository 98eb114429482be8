"""model.outage.true_forward_turn: how far the true forward axis turns inside an outage
(benchmarks/diagnostics/pose_change.py and dvse_diagnostics.py split the windows by it)."""

from __future__ import annotations

import numpy as np

from model.outage import true_forward_turn
from pipeline import rotations as rot


def test_the_turn_is_the_largest_angle_from_the_first_seconds_forward_axis():
    base = rot.random_rotation(np.random.default_rng(4))
    # a slip at second 40: 3° about the forward axis (which leaves it), then 8° of yaw
    roll = rot.axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), np.radians(3.0))
    yaw = rot.axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), np.radians(8.0))
    R = np.stack([base] * 40 + [roll @ base] * 10 + [yaw @ base] * 30)
    q = rot.matrix_to_quat(R)[:, 1:]  # as the shards keep the true pose
    assert np.isclose(true_forward_turn(q), 8.0)
    assert np.isclose(true_forward_turn(q[:40]), 0.0, atol=1e-6)  # before the slip
    assert np.isclose(true_forward_turn(q[40:50]), 0.0, atol=1e-6)  # a roll: axis held
    assert np.isclose(true_forward_turn(q[45:]), 8.0)
    q[45] = np.nan  # a real recording: no true pose
    assert np.isnan(true_forward_turn(q[30:60]))
