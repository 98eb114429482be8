"""Per-second features against a slow scipy.stats reference, and the rotation property."""

import numpy as np
import pytest
import torch
from scipy import stats

from model.features import (
    FEATURES,
    per_second,
    per_second_torch,
    preintegrate,
    resample,
    second_stats,
)
from pipeline import rotations as rot


@pytest.fixture
def raw():
    rng = np.random.default_rng(3)
    x = rng.normal(0, 1, (40, 50, 6)) * rng.uniform(0.1, 3, 6) + rng.normal(0, 5, 6)
    x[5, :, 2] = 9.81  # a constant axis: skew and kurtosis are defined as 0
    return x


def _reference(x: np.ndarray) -> np.ndarray:
    """One second, one axis at a time, with scipy.stats: the slow obvious version."""
    out = np.zeros((x.shape[0], 18))
    for k in range(x.shape[0]):
        for a in range(3):
            v = x[k, :, a]
            const = np.ptp(v) == 0
            out[k, [a, 3 + a, 6 + a, 9 + a, 12 + a, 15 + a]] = [
                np.std(v),
                v.max(),
                v.min(),
                np.sqrt(np.mean(v**2)),
                0.0 if const else stats.skew(v),
                0.0 if const else stats.kurtosis(v),
            ]
    return out


def test_statistics_match_scipy_to_1e6(raw):
    for sensor in (raw[..., :3], raw[..., 3:]):
        fast = second_stats(torch.from_numpy(sensor)).numpy()
        np.testing.assert_allclose(fast, _reference(sensor), atol=1e-6, rtol=1e-6)


def test_per_second_layout(raw):
    f = per_second(raw)
    assert f.shape == (40, len(FEATURES)) == (40, 39) and f.dtype == np.float32
    np.testing.assert_allclose(f[:, 36:], raw[..., :3].mean(axis=1), rtol=1e-5)
    assert FEATURES[0] == "acc_std_x" and FEATURES[18] == "gyro_std_x"


def test_rotating_raw_samples_rotates_the_preintegration_exactly(raw):
    R = rot.random_rotation(np.random.default_rng(8))
    acc = torch.from_numpy(raw[..., :3])
    rotated = acc @ torch.from_numpy(R.T)
    np.testing.assert_allclose(
        preintegrate(rotated).numpy(), preintegrate(acc).numpy() @ R.T, atol=1e-12
    )
    # ...while statistics of rotated data are not rotated statistics
    assert not np.allclose(
        second_stats(rotated)[:, :3].numpy(), second_stats(acc)[:, :3].numpy() @ np.abs(R.T)
    )


def test_batched_torch_features_equal_the_numpy_path(raw):
    batch = torch.from_numpy(np.stack([raw[:10], raw[10:20]]))  # (2, 10, 50, 6)
    out = per_second_torch(batch)
    assert out.shape == (2, 10, 39)
    np.testing.assert_allclose(out[1].numpy(), per_second(raw[10:20]), rtol=1e-5, atol=1e-5)


def test_resample_is_exact_for_linear_signals():
    t = np.sort(np.random.default_rng(1).uniform(0, 10e9, 3000)).astype(np.int64)
    t[0], t[-1] = 0, int(10e9)
    xyz = np.stack([t * 1e-9, 2 * t * 1e-9, np.full(t.size, 9.81)], axis=-1)
    r = resample(t, xyz, 10, 50)
    grid = (np.arange(500) + 0.5) / 50
    np.testing.assert_allclose(r[..., 0].ravel(), grid, atol=1e-9)
    np.testing.assert_allclose(r[..., 2], 9.81)
