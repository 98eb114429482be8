import numpy as np
import pytest
from scipy import stats

from pipeline import rotations as rot


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def test_euler_round_trip(rng):
    a, b, g = (
        rng.uniform(-np.pi, np.pi, 500),
        rng.uniform(-1.5, 1.5, 500),
        rng.uniform(-np.pi, np.pi, 500),
    )
    R = rot.euler_xyz_to_matrix(a, b, g)
    assert rot.is_rotation(R)
    a2, b2, g2 = rot.matrix_to_euler_xyz(R)
    np.testing.assert_allclose(rot.euler_xyz_to_matrix(a2, b2, g2), R, atol=1e-12)
    np.testing.assert_allclose(np.stack([a2, b2, g2]), np.stack([a, b, g]), atol=1e-9)


def test_euler_order_is_the_papers():
    a, b, g = 0.3, -0.4, 1.1
    expected = rot.rot_x(a) @ rot.rot_y(b) @ rot.rot_z(g)
    np.testing.assert_allclose(rot.euler_xyz_to_matrix(a, b, g), expected)
    # Rx(90 deg) takes y to z: right-handed
    np.testing.assert_allclose(rot.rot_x(np.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-15)


def test_quaternion_round_trip(rng):
    R = rot.random_rotation(rng, 2000)
    q = rot.matrix_to_quat(R)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(rot.quat_to_matrix(q), R, atol=1e-12)
    # near-half-turns exercise every branch of the conversion
    for axis in np.eye(3):
        R = rot.axis_angle_to_matrix(axis, np.pi - 1e-9)
        np.testing.assert_allclose(rot.quat_to_matrix(rot.matrix_to_quat(R)), R, atol=1e-9)


def test_zxy_closed_form_matches_product(rng):
    y, p, r = rng.uniform(-3, 3, (3, 300))
    np.testing.assert_allclose(
        rot.zxy_to_matrix(y, p, r), rot.rot_z(y) @ rot.rot_x(p) @ rot.rot_y(r), atol=1e-14
    )


def test_axis_angle_and_geodesic(rng):
    axis = rng.normal(size=(100, 3))
    angle = rng.uniform(0, np.pi, 100)
    R = rot.axis_angle_to_matrix(axis, angle)
    assert rot.is_rotation(R)
    np.testing.assert_allclose(rot.geodesic_angle(np.eye(3), R), angle, atol=1e-7)
    unit = axis / np.linalg.norm(axis, axis=1, keepdims=True)
    np.testing.assert_allclose(rot.apply(R, unit), unit, atol=1e-12)  # the axis is fixed


def test_random_rotation_is_uniform_on_so3(rng):
    R = rot.random_rotation(rng, 20000)
    assert rot.is_rotation(R)
    # Haar measure: rotation angle has CDF (theta - sin theta) / pi
    theta = rot.geodesic_angle(np.eye(3), R)
    ks = stats.kstest(theta, lambda t: (t - np.sin(t)) / np.pi)
    assert ks.pvalue > 1e-3
    # a fixed vector is carried to a uniform point on the sphere: z ~ U(-1, 1)
    z = rot.apply(R, np.array([0.0, 0.0, 1.0]))[:, 2]
    assert stats.kstest(z, "uniform", args=(-1, 2)).pvalue > 1e-3
    # E[R] = 0 for the Haar measure
    assert np.abs(R.mean(axis=0)).max() < 0.03


def test_euler_angles_drawn_uniformly_are_not_uniform_rotations(rng):
    """The trap RoNIN fell into: uniform Euler angles bias the rotation angle."""
    a, b, g = rng.uniform(-np.pi, np.pi, (3, 20000))
    theta = rot.geodesic_angle(np.eye(3), rot.euler_xyz_to_matrix(a, b, g))
    assert stats.kstest(theta, lambda t: (t - np.sin(t)) / np.pi).pvalue < 1e-6


def test_is_rotation_rejects_reflections():
    assert not rot.is_rotation(np.diag([1.0, 1.0, -1.0]))
    assert not rot.is_rotation(2 * np.eye(3))


def test_a_quaternion_from_its_vector_part_is_the_rotation(rng):
    """The lake keeps the true pose as the quaternion's vector part with w >= 0: the
    rotation comes back from it, a half turn (w = 0) included."""
    R = rot.random_rotation(rng, 50)
    q = rot.matrix_to_quat(R)
    np.testing.assert_allclose(rot.quat_vector_to_matrix(q[:, 1:]), R, atol=1e-9)
    half_turn = rot.axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), np.pi)  # w = 0
    np.testing.assert_allclose(rot.quat_vector_to_matrix([0.0, 0.0, 1.0]), half_turn, atol=1e-12)
