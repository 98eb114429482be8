import numpy as np

from model.placement import random_placement


def test_random_placement_is_seeded_per_trajectory_and_physical():
    raw = np.zeros((20, 50, 6))
    raw[..., 2] = 9.81  # vehicle frame at rest: gravity on z
    raw[..., 5] = 0.2  # yawing
    p = random_placement(3)
    a, b = p("t1", raw, 50), p("t1", raw, 50)
    np.testing.assert_array_equal(a, b)  # same seed, same trajectory: same perturbation
    assert not np.allclose(p("t2", raw, 50), a)  # another trajectory: another pose
    assert not np.allclose(random_placement(4)("t1", raw, 50), a)
    # a rotation plus small offsets and noise: |acc| stays near g, |gyro| near 0.2 rad/s
    assert abs(np.linalg.norm(a[..., :3], axis=-1).mean() - 9.81) < 1.1
    assert abs(np.linalg.norm(a[..., 3:], axis=-1).mean() - 0.2) < 0.03
    g = a[..., :3].reshape(-1, 3).mean(axis=0)
    assert np.degrees(np.arccos(g[2] / np.linalg.norm(g))) > 1.0  # gravity left the z axis


def test_placed_only_leaves_the_other_trajectories_as_recorded():
    from model.placement import placed_only, random_placement

    raw = np.random.default_rng(0).normal(size=(4, 10, 6))
    perturb = placed_only(random_placement(1), {"kitti"})
    assert perturb("phone", raw, 10) is raw
    np.testing.assert_array_equal(perturb("kitti", raw, 10), random_placement(1)("kitti", raw, 10))
    assert not np.allclose(perturb("kitti", raw, 10), raw)
