"""PCA alignment recovers a known phone pose from gravity, PCA and the GNSS sign."""

import numpy as np
import pytest
import torch

from model.baselines.alignment import (
    Fit,
    align_raw,
    calibration,
    calibration_and_delay,
    delayed,
    fit_forward,
    pca_alignment,
)
from model.features import preintegrate
from pipeline.rotations import random_rotation


def _drive(R_v_p, n=120, seed=0, stop=0):
    """Per-second vehicle-frame specific force (stops, accelerations, a little lateral),
    seen by a phone with vehicle-to-phone rotation ``R_v_p.T``; and the GNSS speed."""
    rng = np.random.default_rng(seed)
    a_fwd = 1.5 * np.sin(np.arange(n) / 7.0) + rng.normal(0, 0.1, n)
    a_lat = rng.normal(0, 0.3, n)
    a_fwd[:stop] = a_lat[:stop] = 0.0  # parked first: gravity from the stationary seconds
    f_vehicle = np.stack([a_lat, a_fwd, np.full(n, 9.81)], axis=1)
    preint = f_vehicle @ R_v_p  # rows: phone-frame vectors, R_v_p maps phone to vehicle
    v0 = 0.0 if stop else 5.0
    speed = np.concatenate([[v0], v0 + np.cumsum(a_fwd)])
    return preint, speed


@pytest.mark.parametrize("seed", range(6))
def test_recovers_a_random_pose(seed):
    R_true = random_rotation(np.random.default_rng(seed))
    preint, speed = _drive(R_true, seed=seed)
    R = pca_alignment(preint, speed)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
    # forward and up recovered to within a few degrees (lateral noise, finite sample)
    assert np.degrees(np.arccos(R[1] @ R_true[1])) < 5
    assert np.degrees(np.arccos(R[2] @ R_true[2])) < 1


def test_the_gnss_speed_decides_the_forward_sign():
    R_true = random_rotation(np.random.default_rng(3))
    preint, speed = _drive(R_true)
    flipped = pca_alignment(preint, speed[0] - (speed - speed[0]))  # a car driving backwards
    assert pca_alignment(preint, speed)[1] @ flipped[1] < -0.99


def test_needs_a_few_seconds():
    with pytest.raises(ValueError, match="at least 3 seconds"):
        pca_alignment(np.zeros((2, 3)), np.zeros(3))


def test_align_raw_puts_the_forward_acceleration_on_y():
    import torch

    R_true = random_rotation(np.random.default_rng(5))
    preint, speed = _drive(R_true, stop=10)
    raw = np.zeros((len(preint), 20, 6))
    raw[..., :3] = preint[:, None, :]
    out = align_raw(raw, speed)
    fwd = preintegrate(torch.from_numpy(out[..., :3])).numpy()[:, 1]
    assert np.abs(fwd - np.diff(speed)).max() < 0.1  # heading error of a few tenths of a degree


def test_world_alignment_recovers_east_north_up():
    from model.baselines.alignment import world_rotations

    R_true = random_rotation(np.random.default_rng(11))  # phone to world (E, N, U)
    n = 20
    g_world = np.tile([0.0, 0.0, 9.81], (n, 1))
    m_world = np.tile([0.0, 20.0, -40.0], (n, 1))  # north and down, northern hemisphere
    R = world_rotations(g_world @ R_true, m_world @ R_true)
    assert np.allclose(R, R_true[None], atol=1e-9)


def test_world_alignment_without_magnetometer_keeps_up_right():
    from model.baselines.alignment import world_rotations

    R_true = random_rotation(np.random.default_rng(12))
    g = np.tile([0.0, 0.0, 9.81], (5, 1)) @ R_true
    R = world_rotations(g, np.full((5, 3), np.nan))
    assert np.allclose(R[:, 2], R_true[2], atol=1e-9)  # up is right, the heading arbitrary
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)


def _turny_drive(R_v_p, n=120, seed=0, gain=0.85, offset=0.12):
    """A context whose horizontal specific force is mostly lateral (turns), with a
    forward scale error and an accelerometer offset along the forward axis: PCA's first
    component is the lateral axis, and only GNSS can tell the forward one."""
    rng = np.random.default_rng(seed)
    a_fwd = 0.6 * np.sin(np.arange(n) / 9.0) + rng.normal(0, 0.05, n)
    a_lat = 2.5 * np.sin(np.arange(n) / 4.0)
    f_vehicle = np.stack([a_lat, a_fwd / gain - offset / gain, np.full(n, 9.81)], axis=1)
    speed = np.concatenate([[8.0], 8.0 + np.cumsum(a_fwd)])
    return f_vehicle @ R_v_p, speed


@pytest.mark.parametrize("seed", range(4))
def test_the_calibration_finds_the_forward_axis_pca_misses_and_its_scale_and_offset(seed):
    R_true = random_rotation(np.random.default_rng(seed))
    preint, speed = _turny_drive(R_true, seed=seed)
    pca = pca_alignment(preint, speed)
    assert np.degrees(np.arccos(abs(pca[1] @ R_true[1]))) > 45  # PCA took the lateral axis
    R, a, b = calibration(preint, speed)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
    assert np.degrees(np.arccos(R[1] @ R_true[1])) < 3
    assert abs(a - 0.85) < 0.05  # the scale (the offset may come out as tilt: same result)
    # in the calibrated frame the forward axis integrates to the GNSS speed
    forward = a * (preint @ R[1]) + b
    assert np.abs(speed[0] + np.cumsum(forward) - speed[1:]).max() < 0.5


def test_delayed_shifts_per_second_means_by_a_fraction_of_a_second():
    h = np.arange(6.0)[:, None]
    assert np.array_equal(delayed(h, 0.0), h)
    np.testing.assert_array_equal(delayed(h, 1.0)[:, 0], [np.nan, 0, 1, 2, 3, 4])
    np.testing.assert_array_equal(delayed(h, 1.25)[:, 0], [np.nan, np.nan, 0.75, 1.75, 2.75, 3.75])
    for n, d in ((3, 3.5), (3, 3.0), (2, 2.5), (1, 0.5)):  # longer than the values: all NaN
        assert np.isnan(delayed(np.ones((n, 2)), d)).all()


def _late_gnss_drive(R_v_p, delay_s: float, n=120, seed=0):
    """A drive whose GNSS speed is ``delay_s`` late (a receiver's filter, as on phones:
    the iPhone of ../shared/data/real/ is 1.25-1.5 s late): speed at second ``k`` is the
    car's at ``k - delay_s``; per-second specific force the exact mean over each second."""
    rng = np.random.default_rng(seed)
    T, A, v0 = 3.0, 1.2, 12.0  # forward acceleration A sin(t / T): the car's speed swings
    speed_at = lambda t: v0 + A * T * (1.0 - np.cos(t / T))  # noqa: E731
    k = np.arange(n)
    a_fwd = speed_at(k + 1.0) - speed_at(k * 1.0)  # mean acceleration over each second
    a_lat = rng.normal(0, 0.3, n)
    f_vehicle = np.stack([a_lat, a_fwd, np.full(n, 9.81)], axis=1)
    return f_vehicle @ R_v_p, speed_at(np.arange(n + 1) - delay_s)


@pytest.mark.parametrize("delay_s", [0.0, 0.75, 1.5])
def test_the_calibration_fits_the_gnss_delay_so_the_scale_stays_right(delay_s):
    R_true = random_rotation(np.random.default_rng(3))
    preint, speed = _late_gnss_drive(R_true, delay_s)
    R, a, b = calibration(preint, speed)
    assert abs(a - 1.0) < 0.03
    assert np.degrees(np.arccos(R[1] @ R_true[1])) < 2
    # the calibrated forward axis, seen as late as GNSS, gives each second's speed change
    late = delayed((a * (preint @ R[1]) + b)[:, None], delay_s)[:, 0]
    assert np.nanmax(np.abs(late - np.diff(speed))) < 0.1
    h = preint @ R_true[:2].T
    assert fit_forward(h, np.diff(speed))[2] == pytest.approx(delay_s)
    *same, d = calibration_and_delay(preint, speed)  # the calibration says its delay
    assert d == pytest.approx(delay_s)
    np.testing.assert_array_equal(same[0], R)
    assert same[1:] == [a, b]
    if delay_s >= 1.0:  # taken as on time, GNSS explains ~cos(d / T) of the force
        _, a_on_time, _ = calibration(preint, speed, fit=Fit(delays=(0.0,)))
        assert a_on_time < 0.9


def test_the_offset_is_the_one_of_the_outage_start_when_the_grade_changes():
    """Uphill for the last minute of a two-minute context: the specific force leaks
    g sin(1.2°) = 0.2 m/s² forward that GNSS does not see. The outage starts on the hill,
    so what matters is the calibrated forward force's error there."""
    R_true = random_rotation(np.random.default_rng(5))
    preint, speed = _drive(R_true, n=120, seed=5)
    hill = preint + np.outer(np.where(np.arange(120) >= 60, 0.2, 0.0), R_true[1])
    errors = {}
    for name, fit in (("flat", Fit(offset_tau_s=None)), ("recent", Fit())):
        R, a, b = calibration(hill, speed, fit=fit)
        errors[name] = ((a * (hill @ R[1]) + b) - np.diff(speed))[-20:].mean()
    assert errors["flat"] > 0.09  # every second alike: about half the hill is left
    assert abs(errors["recent"]) < 0.06  # weighted toward the end: mostly taken out
    R, a, b = calibration(preint, speed)  # no hill: nothing to take out
    assert abs(((a * (preint @ R[1]) + b) - np.diff(speed))[-20:].mean()) < 0.03


def test_a_context_without_acceleration_keeps_the_pca_axis_and_scale():
    R_true = random_rotation(np.random.default_rng(7))
    n = 60
    f_vehicle = np.stack([np.zeros(n), np.full(n, 0.05), np.full(n, 9.81)], axis=1)
    preint, speed = f_vehicle @ R_true, np.full(n + 1, 20.0)  # cruising, a 0.05 offset
    R, a, b = calibration(preint, speed)
    assert abs(a - 1.0) < 1e-6  # the scale kept
    assert np.abs(a * (preint @ R[1]) + b).max() < 1e-6  # the offset gone: speed held


def test_calibrated_samples_integrate_to_the_gnss_speed():
    R_true = random_rotation(np.random.default_rng(2))
    preint, speed = _turny_drive(R_true, n=80)
    raw = np.repeat(np.concatenate([preint, np.zeros_like(preint)], axis=1)[:, None], 10, axis=1)
    out = align_raw(raw, speed, kind="calibrated", init_s=80)
    forward = preintegrate(torch.from_numpy(out[..., :3])).numpy()[:, 1]
    assert np.abs(speed[0] + np.cumsum(forward) - speed[1:]).max() < 0.5
