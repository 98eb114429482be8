"""The outage protocol on shards whose answer is known in closed form."""

import numpy as np
import pytest
import torch

from model.dataset import Shards, shard_dir, write_shard
from model.evaluate import HORIZONS, evaluate, metrics, outage_windows, rollout


def _shard(root, tid, speed, truth=None, motion=None):
    n = len(speed)
    features = np.zeros((n, 39), np.float32)
    motion = speed if motion is None else motion  # the car's speed (the IMU never drops)
    features[:-1, 37] = np.diff(motion)  # the oracle's side channel: true dv of each second
    labels = np.stack([speed, np.isfinite(speed), speed if truth is None else truth], -1)
    write_shard(root, tid, np.zeros((n, 2, 6)), labels, 2, features=features)


def oracle(bias=0.0):
    return lambda f, v_r, raw=None: f[..., 37] + bias


@pytest.fixture
def shards(tmp_path):
    t = np.arange(200)
    _shard(tmp_path, "a", 15 + 5 * np.sin(t / 20))
    speed = 10 + 0.1 * t
    gnss = speed.copy()
    gnss[100] = np.nan  # a dropout: windows needing it as reference are skipped
    _shard(tmp_path, "b", gnss, truth=speed + 0.5, motion=speed)
    return Shards(tmp_path)


def test_perfect_model_scores_zero_against_gnss(shards):
    res = evaluate(oracle(), shards, ["a", "b"], chunk=10)
    for h in HORIZONS:
        assert res["gnss"][f"vel_mae_{h}s"] == pytest.approx(0, abs=1e-4)
        assert res["gnss"][f"dist_mae_{h}s"] == pytest.approx(0, abs=1e-3)
    # trajectory b's truth is 0.5 m/s above its GNSS speed: the truth errors say so
    w = outage_windows(shards, ["b"], 30)
    truth = metrics(rollout(oracle(), w, 10), w.truth, 30)
    assert truth["vel_mae_30s"] == pytest.approx(0.5, abs=1e-4)
    assert truth["dist_mae_30s"] == pytest.approx(15.0, abs=1e-2)


def test_a_biased_model_drifts_as_integration_says(shards):
    b = 0.2
    w = outage_windows(shards, ["a"], 30)
    m = metrics(rollout(oracle(b), w, 10), w.gnss, 30)
    # error after second k is b (k + 1): mean b * 15.5, distance b * (1 + ... + 30)
    assert m["vel_mae_30s"] == pytest.approx(b * 15.5, rel=1e-4)
    assert m["dist_mae_30s"] == pytest.approx(b * 465, rel=1e-4)
    assert m["windows_30s"] == 6  # 199 seconds: 6 whole windows, the partial one skipped


def test_windows_skip_unknown_references_and_start_from_gnss(shards):
    w = outage_windows(shards, ["b"], 30)
    assert w.v0[0] == pytest.approx(10.0)
    m = metrics(rollout(oracle(), w, 10), w.gnss, 30)
    assert m["windows_30s"] == len(w.v0) - 1  # the window holding the dropout


def test_rollout_feeds_back_its_own_estimate_and_clamps(shards):
    w = outage_windows(shards, ["a"], 30)
    seen = []

    def spy(f, v_r, raw=None):
        seen.append(v_r.clone())
        return torch.full(f.shape[:2], -5.0)

    v = rollout(spy, w, chunk=10)
    assert (v >= 0).all() and v[:, -1].max() == 0  # clamped at 0, never negative
    torch.testing.assert_close(seen[1][:, 0], torch.as_tensor(v[:, 9]))  # V_r = own estimate
    unclamped = rollout(lambda f, v_r, raw=None: torch.full(f.shape[:2], -5.0), w, 10, clamp=False)
    assert unclamped.min() < -100


def test_plots_are_written_for_both_references(shards, tmp_path):
    out = tmp_path / "plots"
    out.mkdir()
    evaluate(oracle(0.1), shards, ["a", "b"], chunk=10, plots_dir=out)
    names = sorted(p.name for p in out.iterdir())
    assert names == [
        "error_cdf_gnss.png",
        "error_cdf_truth.png",
        "traces_gnss_30s.png",
        "traces_gnss_60s.png",
        "traces_truth_30s.png",
        "traces_truth_60s.png",
    ]
    assert all(p.stat().st_size > 5000 for p in out.iterdir())
    assert (out / "traces_gnss_30s.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_true_pose_integration_reference_is_exact_for_exact_inputs(tmp_path):
    from model.evaluate import evaluate_reference
    from pipeline import rotations as rot

    t = np.arange(130)
    speed = 12 + 4 * np.sin(t / 15)
    R = rot.euler_xyz_to_matrix(0.4, -1.1, 2.0)  # R_v_p
    q = rot.matrix_to_quat(R)
    d = shard_dir(tmp_path, "p")
    features = np.zeros((130, 39), np.float32)
    # the phone measures the vehicle's forward speed change through its pose
    features[:-1, 36:39] = np.stack([np.zeros(129), np.diff(speed), np.zeros(129)], -1) @ R
    labels = np.zeros((130, 6), np.float32)
    labels[:, 0], labels[:, 1], labels[:, 2] = speed, 1, speed
    labels[:, 3:6] = q[1:]
    write_shard(tmp_path, "p", np.zeros((130, 2, 6)), labels, 2, features=features)
    ref = evaluate_reference(Shards(tmp_path), ["p"])
    assert ref["gnss"]["vel_mae_30s"] < 1e-4 and ref["truth"]["dist_mae_60s"] < 1e-2
    # with the wrong pose (identity) the same inputs drift
    labels[:, 3:6] = 0
    np.save(d / "labels.npy", labels)
    wrong = evaluate_reference(Shards(tmp_path), ["p"])
    assert wrong["gnss"]["vel_mae_30s"] > 0.1
