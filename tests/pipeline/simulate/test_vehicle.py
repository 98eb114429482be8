"""Vehicle motion: bounded acceleration and jerk, full stops, turns, grade."""

import numpy as np
import pytest

from pipeline.simulate.vehicle import (
    DT,
    MAX_ACCEL,
    ROADS,
    DriverStyle,
    cumtrapz,
    legs_for,
    motion_at,
    simulate_kinematics,
)


@pytest.fixture(scope="module", params=["urban", "commute", "highway"])
def kin(request):
    rng = np.random.default_rng(3)
    style = DriverStyle(accel=2.5, decel=3.0, smoothing_s=0.8)  # the most abrupt driver
    return request.param, simulate_kinematics(rng, legs_for(rng, request.param, 1200.0), style)


def test_acceleration_and_jerk_bounded(kin):
    _, k = kin
    assert np.abs(k.accel).max() <= MAX_ACCEL + 1e-9
    jerk = np.diff(k.accel) / DT
    # box smoothing of width w bounds jerk by max |delta a| / w = 2 * 4 / 0.8
    assert np.abs(jerk).max() <= 2 * MAX_ACCEL / 0.8 + 1e-6


def test_speed_is_the_integral_of_acceleration(kin):
    _, k = kin
    np.testing.assert_allclose(cumtrapz(k.accel, DT), k.speed, atol=1e-9)
    assert k.speed.min() >= 0.0


def test_full_stops_and_road_speeds(kin):
    name, k = kin
    stopped = k.speed == 0.0
    assert stopped[:100].all() and stopped[-100:].all()  # parked at both ends
    starts = np.flatnonzero(np.diff(stopped.astype(int)) == -1)
    if name == "urban":
        assert starts.size >= 3  # stop-and-go
    if name in ("commute", "highway"):
        hw = k.road_code == ROADS["highway"].code
        assert np.percentile(k.speed[hw], 50) > 20.0
    assert k.speed.max() < 40.0


def test_turns_change_heading_by_their_angle_with_bounded_lateral_acceleration(kin):
    _, k = kin
    lateral = k.speed**2 * k.curvature
    assert np.abs(lateral).max() < 4.5
    for ev in k.events:
        i0, i1 = np.searchsorted(k.distance, [ev.s0 - 1e-9, ev.s0 + ev.length])
        if i1 >= k.speed.size - 1:
            continue
        turned = k.heading[i1] - k.heading[i0]
        assert turned == pytest.approx(ev.angle, abs=0.02)


def test_world_acceleration_is_the_derivative_of_velocity(kin):
    _, k = kin
    t = np.arange(5.0, k.duration_s - 5.0, 0.37)
    m = motion_at(k, t)
    h = 1e-3
    vel = [motion_at(k, t + s).speed[:, None] * motion_at(k, t + s).road_tangent() for s in (-h, h)]
    numeric = (vel[1] - vel[0]) / (2 * h)
    np.testing.assert_allclose(m.world_accel(), numeric, atol=0.05)


def test_grade_is_plausible(kin):
    _, k = kin
    assert np.abs(np.tan(k.road_pitch)).max() <= 0.06 + 1e-9
