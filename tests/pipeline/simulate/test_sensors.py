"""The measurement chain: ideal sensors reproduce the physics, real ones its noise."""

import dataclasses

import numpy as np
import pytest

from pipeline import rotations as rot
from pipeline.simulate.config import PlacementConfig, SensorConfig
from pipeline.simulate.devices import CATALOGUE, DPS, MG, G, draw_device_constants, trip_errors
from pipeline.simulate.placement import PoseTimeline, draw_pose, draw_timeline
from pipeline.simulate.sensors import VehicleProfile, sample_times, simulate_imu
from pipeline.simulate.vehicle import DT, Kinematics, cumtrapz, motion_at
from tests.pipeline.simulate.helpers import ideal, trip


@pytest.fixture(scope="module")
def ideal_trip():
    return trip(ideal(minutes=8.0), seed=11, kind="commute")


def test_ideal_accelerometer_rotated_to_world_minus_gravity_is_the_car_acceleration(ideal_trip):
    tr = ideal_trip
    m = motion_at(tr.kinematics, tr.imu.t)
    R_vp = rot.quat_to_matrix(
        np.stack([tr.imu.truth[k] for k in ("q_w", "q_x", "q_y", "q_z")], axis=-1)
    )
    R_wp = m.R_w_v() @ R_vp
    a_w = rot.apply(R_wp, tr.imu.acc) - np.array([0.0, 0.0, G])
    np.testing.assert_allclose(a_w, m.world_accel(), atol=1e-9)
    forward = np.einsum("ni,ni->n", a_w, m.road_tangent())
    np.testing.assert_allclose(forward, m.accel, atol=1e-9)
    # integrating the true forward acceleration reproduces the true speed
    t = tr.imu.t
    v = m.speed[0] + np.concatenate(
        [[0.0], np.cumsum(np.diff(t) * (forward[1:] + forward[:-1]) / 2)]
    )
    assert np.abs(v - m.speed).max() < 0.01
    assert m.speed.max() > 15.0  # the check covered real driving


def test_sidecar_acceleration_integrates_to_sidecar_speed(ideal_trip):
    truth = ideal_trip.imu.truth
    t = ideal_trip.imu.t
    v = truth["speed_mps"][0] + cumtrapz(
        np.interp(np.arange(t[0], t[-1], DT), t, truth["accel_mps2"]), DT
    )
    ref = np.interp(np.arange(t[0], t[-1], DT), t, truth["speed_mps"])
    assert np.abs(v - ref).max() < 0.02


def test_ideal_gyroscope_integrates_to_the_attitude_change(ideal_trip):
    tr = ideal_trip
    m = motion_at(tr.kinematics, tr.imu.gyro_t)
    R_wv = m.R_w_v()
    # body rate from the attitude: R^T dR/dt by central differences
    dR = (R_wv[2:] - R_wv[:-2]) / (tr.imu.gyro_t[2:] - tr.imu.gyro_t[:-2])[:, None, None]
    W = np.swapaxes(R_wv[1:-1], -1, -2) @ dR
    w_from_attitude = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=-1)
    R_vp = tr.poses.initial
    w_phone_from_attitude = w_from_attitude @ R_vp  # R_p_v w = (w^T R_v_p)^T
    np.testing.assert_allclose(tr.imu.gyro[1:-1], w_phone_from_attitude, atol=2e-3)


def _stationary(seconds: float = 120.0) -> Kinematics:
    n = int(seconds / DT) + 1
    z = np.zeros(n)
    return Kinematics(z, z, z, z, z + 0.4, z + 0.02, z, z, z, z.astype(np.int8), [])


@pytest.mark.parametrize("model", CATALOGUE[:4], ids=lambda m: m.model)
def test_stationary_phone_measures_gravity_within_its_noise(model):
    rng = np.random.default_rng(5)
    const = draw_device_constants(rng, model)
    err = trip_errors(rng, model, const, SensorConfig(imu_rate_hz=100.0))
    pose = PoseTimeline(draw_pose(rng, "any"), "any", "any", ())
    veh = dataclasses.replace(VehicleProfile.draw(rng, 0.0), electric=True)
    imu = simulate_imu(rng, _stationary(), pose, veh, err, vibration_on=True)
    norm = np.linalg.norm(imu.acc, axis=1)
    # within the phone's error budget: offset up to 60 mg per axis and its scale error
    bound = np.sqrt(3) * 60 * MG + model.acc_scale * G + 0.01 * G
    assert abs(norm.mean() - G) < bound
    # white noise matches the data sheet: sigma = density * sqrt(rate / 2), plus LSB
    expected = np.sqrt(err.acc_sigma**2 + err.acc_lsb**2 / 12)
    measured = np.std(np.diff(imu.acc, axis=0), axis=0) / np.sqrt(2)
    np.testing.assert_allclose(measured, expected, rtol=0.1)
    # and the gyroscope sees only its bias: no rotation
    assert np.abs(imu.gyro.mean(axis=0)).max() < model.gyro_bias_dps * DPS + 0.1 * DPS
    assert 75 <= model.acc_noise_ug <= 180 and 0.003 <= model.gyro_noise_dps <= 0.008


def test_ideal_stationary_phone_measures_exactly_g():
    rng = np.random.default_rng(9)
    err = trip_errors(
        rng,
        CATALOGUE[0],
        draw_device_constants(rng, CATALOGUE[0]),
        SensorConfig(imu_rate_hz=50.0, errors=False, jitter=False),
    )
    for _ in range(5):
        pose = PoseTimeline(rot.random_rotation(rng), "any", "any", ())
        imu = simulate_imu(
            rng, _stationary(10.0), pose, VehicleProfile.draw(rng, 1.0), err, vibration_on=False
        )
        np.testing.assert_allclose(np.linalg.norm(imu.acc, axis=1), G, atol=1e-9)


def test_sample_times_rate_and_jitter():
    rng = np.random.default_rng(1)
    t = sample_times(rng, 600.0, 200.0, 0.5e-3)
    assert np.all(np.diff(t) > 0)
    assert t.size / 600.0 == pytest.approx(200.0, rel=1e-3)
    jitter = t - np.polyval(np.polyfit(np.arange(t.size), t, 1), np.arange(t.size))
    assert np.std(jitter) == pytest.approx(0.5e-3, rel=0.1)


def test_pose_timeline_is_orthonormal_and_rates_match_its_derivative():
    rng = np.random.default_rng(4)
    tl = draw_timeline(rng, 600.0, {"windshield": 1, "seat": 1, "pocket": 1}, 1.0, 20.0, (2.0, 4.0))
    assert len(tl.events) >= 3
    t = np.arange(0.0, 600.0, 0.005)
    R, w_rel, a_hand, handling = tl.evaluate(t)
    assert rot.is_rotation(R, atol=1e-9)
    for ev in tl.events:  # each event starts and ends exactly at its poses
        i0, i1 = np.searchsorted(t, [ev.t0, ev.t1])
        assert rot.geodesic_angle(R[i0 - 1], ev.R0) < 1e-9
        assert rot.geodesic_angle(R[i1], ev.R1) < 1e-9
        assert handling[i0:i1].all() and not handling[i1]
    dR = (R[2:] - R[:-2]) / (2 * 0.005)
    W = np.swapaxes(R[1:-1], -1, -2) @ dR
    w_num = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=-1)
    np.testing.assert_allclose(w_num, w_rel[1:-1], atol=2e-3)
    # the hand's acceleration integrates to zero velocity after each event
    v_end = cumtrapz(a_hand[:, 2], 0.005)[-1]
    assert abs(v_end) < 1e-3


def test_sidecar_quaternions_are_unit_and_track_handling():
    placement = PlacementConfig(place_at_start_probability=1.0, handling_per_hour=30.0)
    tr = trip(ideal(minutes=6.0, placement=placement), seed=2)
    q = np.stack([tr.imu.truth[k] for k in ("q_w", "q_x", "q_y", "q_z")], axis=-1)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert rot.is_rotation(rot.quat_to_matrix(q))
    assert tr.imu.truth["handling"].any() and len(tr.poses.events) >= 2
    moved = rot.geodesic_angle(rot.quat_to_matrix(q[0]), rot.quat_to_matrix(q[-1]))
    assert moved > 0.05
