"""benchmarks/diagnostics/kitti_grade.py: the road's grade is what separates the body
frame from the level frame, and the calibration integrates the level frame exactly."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.formats import kitti
from tests.conftest import benchmark_script

G = 9.80665


def _drive(n_s: int = 200, grade: float = 0.03) -> np.ndarray:
    """OXTS records of a car speeding up and down on a road whose pitch (positive nose
    down, as OXTS) varies: level-frame force is the car's acceleration, body-frame force
    has gravity through the pitch."""
    t = np.arange(n_s * 10) / 10.0
    v = 10.0 + 3.0 * np.sin(2 * np.pi * t / 40.0)
    a = 3.0 * 2 * np.pi / 40.0 * np.cos(2 * np.pi * (t + 0.05) / 40.0)  # mid-frame
    pitch = grade * np.sin(2 * np.pi * t / 150.0)
    rows = np.zeros((len(t), kitti.N_FIELDS))
    rows[:, 4] = pitch
    rows[:, kitti.VN] = rows[:, kitti.VF] = v
    rows[:, 14], rows[:, 16] = a, G  # af, au
    rows[:, kitti.AX] = a - np.sin(pitch) * G
    rows[:, kitti.AZ] = G * np.cos(pitch)
    return rows


def test_grade_is_the_body_frames_error_and_the_level_frame_integrates_exactly():
    kg = benchmark_script("kitti_grade")
    flat = kg.score({"flat": _drive(grade=0.0), "flat2": _drive(grade=0.0)}, 30, 15)
    assert flat["windows"] > 10
    for k in kg.VARIANTS:  # no pitch: every variant is the same exact integration
        assert flat["mae"][k] < 0.05, (k, flat["mae"])
    hilly = kg.score({"a": _drive(), "b": _drive(grade=0.05)}, 30, 15)
    assert hilly["mae"]["level"] < 0.05
    assert hilly["mae"]["body"] > 1.0
    # knowing the pitch in either part takes some of the grade's error out, not all of it
    for part in ("context", "outage"):
        known = hilly["mae"][f"body, {part} pitch known"]
        assert 0.2 < known < 0.8 * hilly["mae"]["body"], (part, hilly["mae"])
    diff, _, hi = hilly["difference"]["level"]  # level minus body, over the 2 drives
    assert diff == pytest.approx(hilly["mae"]["level"] - hilly["mae"]["body"])
    assert hi < 0
