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


def test_a_placement_places_its_trajectories_only_and_forgets_their_stored_pose():
    """One transform for the training windows and the outage protocol: the placed shard's
    samples in float32 (the shards' type), its features recomputed from them, its stored
    pose NaN (before: the outage path dropped it and the training path kept it, and the
    outage path kept float64 samples); another trajectory's shard is the very same."""
    from model.features import per_second
    from model.placement import Placement, random_placement

    rng = np.random.default_rng(0)
    raw = rng.normal(size=(8, 10, 6)).astype(np.float32)
    labels = rng.normal(size=(9, 6)).astype(np.float32)
    shard = {"raw": raw, "features": per_second(raw), "labels": labels, "mag": raw[..., :3]}
    placement = Placement(1, frozenset({"kitti"}))
    assert placement.shard("phone", shard) is shard
    placed = placement.shard("kitti", shard)
    assert placed["raw"].dtype == np.float32 and placed["features"].dtype == np.float32
    expected = random_placement(1)("kitti", raw.astype(np.float64), 10).astype(np.float32)
    np.testing.assert_array_equal(placed["raw"], expected)
    np.testing.assert_array_equal(placed["features"], per_second(expected))
    assert np.isnan(placed["labels"][:, 3:6]).all()
    np.testing.assert_array_equal(placed["labels"][:, :3], labels[:, :3])
    assert not np.isnan(labels).any()  # the stored shard is left as it was


def test_training_and_the_outage_protocol_read_the_same_placed_samples(tmp_path):
    """A vehicle-frame drive placed by the training dataset and by the outage windows:
    the same samples and features, and no true-pose integration from the stored pose."""
    from model.dataset import PlacedShards
    from model.outage import OutageProtocol, outage_windows
    from model.placement import Placement
    from model.shards import Shards
    from tests.model.test_dataset import _rotated_drive

    def with_pose(labels):  # a stored pose (identity), which placing makes unknown
        labels[:, 3:6] = 0.0

    _rotated_drive(tmp_path, "car", labels_edit=with_pose, n=200)
    placement = Placement(5, frozenset({"car"}))
    trained = PlacedShards(tmp_path, placement).get("car")
    protocol = OutageProtocol(horizons=(30,), min_context_s=30)
    w = outage_windows(Shards(tmp_path), ["car"], 30, protocol, placement, with_raw=True)
    plain = outage_windows(Shards(tmp_path), ["car"], 30, protocol, with_raw=True)
    assert len(w) == len(plain) > 0
    for i in range(len(w)):
        seq = slice(w.start[i] - w.context[i], w.start[i] + 30)
        np.testing.assert_array_equal(w.raw[i], trained["raw"][seq])
        np.testing.assert_array_equal(w.features[i], trained["features"][seq])
    assert np.isnan(w.true_pose_dv).all()
    assert np.isfinite(plain.true_pose_dv).all()  # the stored pose, unplaced
