"""The outage protocol on shards whose answer is known in closed form, and what a model
may see: the context's IMU and GNSS, the outage's IMU, nothing else."""

import numpy as np
import pytest
import torch

from model.evaluate import evaluate, metrics, model_scores
from model.outage import OutageProtocol, outage_windows, rollout
from model.shards import Shards, write_shard
from model.streaming import Integrated
from model.zoo import build_model
from pipeline.constants import CONSTANT, TRUE_POSE
from tests.model.baselines.test_models import ALL, _cfg


class Oracle(Integrated, torch.nn.Module):
    """Reads the true speed change from a side channel (feature 37), plus ``bias``."""

    alignment = None
    uses_raw = False

    def __init__(self, bias: float = 0.0) -> None:
        super().__init__()
        self.bias = bias

    def encode(self, state, block):
        return state, block.features[..., 37] + self.bias


def _shard(root, tid, speed, truth=None, motion=None, pose=None):
    n = len(speed)
    features = np.zeros((n, 39), np.float32)
    motion = speed if motion is None else motion  # the car's speed (the IMU never drops)
    features[:-1, 37] = np.diff(motion)
    labels = np.zeros((n, 6))
    labels[:, 0], labels[:, 1] = speed, np.isfinite(speed)
    labels[:, 2] = speed if truth is None else truth
    labels[:, 3:6] = np.nan if pose is None else pose
    write_shard(root, tid, np.zeros((n, 2, 6)), labels, 2, features=features)


@pytest.fixture
def shards(tmp_path):
    t = np.arange(300)
    _shard(tmp_path, "a", 15 + 5 * np.sin(t / 20))
    speed = 10 + 0.05 * t
    gnss = speed.copy()
    gnss[200] = np.nan  # a dropout: windows needing it as reference are skipped
    gnss[90] = np.nan  # no fix at the start of the 30 s window at 90 s
    _shard(tmp_path, "b", gnss, truth=speed + 0.5, motion=speed)
    _shard(tmp_path, "short", np.full(70, 12.0))  # 30 s context + 60 s: too short
    return Shards(tmp_path)


def test_windows_follow_their_context_and_are_counted(shards):
    p = OutageProtocol()
    w = outage_windows(shards, ["a", "b", "short"], 30, p)
    a = w.start[w.trajectory == "a"]
    # 299 seconds with a speed at their end: windows at 30, 60, ..., 240 (300 > 299 - 30)
    assert list(a) == list(range(30, 270, 30))
    assert list(w.context[w.trajectory == "a"]) == [30, 60, 90, 120, 120, 120, 120, 120]
    assert w.no_fix == 1 and 90 not in w.start[w.trajectory == "b"]
    assert w.speeds[0].shape == (31,) and w.features[0].shape == (60, 39)
    w60 = outage_windows(shards, ["a", "b", "short"], 60, p)
    assert w60.short_trajectories == 1 and "short" not in set(w60.trajectory)
    shifted = outage_windows(shards, ["a"], 30, p.model_copy(update={"grid_offset_s": 3}))
    assert list(shifted.start) == list(range(33, 270, 30))


def test_perfect_model_scores_zero_and_the_floor_scores_itself(shards):
    res = evaluate(Oracle(), shards, ["a", "b"], name="oracle").results
    for h in (30, 60):
        m = model_scores(res)
        assert m[f"vel_mae_{h}s"] == pytest.approx(0, abs=1e-4)
        assert m[f"dist_mae_{h}s"] == pytest.approx(0, abs=1e-3)
        assert m[f"skill_{h}s"] == pytest.approx(1.0, abs=1e-4)
        assert m[f"skill_{h}s_lo95"] == pytest.approx(1.0, abs=1e-4)
        floor = res["scores"][CONSTANT]["gnss"]
        assert floor[f"vel_mae_{h}s"] > 0.5 and floor[f"skill_{h}s"] == 0.0
        assert floor[f"windows_{h}s"] == m[f"windows_{h}s"]  # the same windows
        lo, hi = floor[f"vel_mae_{h}s_lo95"], floor[f"vel_mae_{h}s_hi95"]
        assert lo <= floor[f"vel_mae_{h}s"] <= hi
    # trajectory b's truth is 0.5 m/s above its GNSS speed: the truth errors say so
    w = outage_windows(shards, ["b"], 30)
    truth = metrics(rollout(Oracle(), w), w.truth, 30)
    assert truth["vel_mae_30s"] == pytest.approx(0.5, abs=1e-4)
    assert truth["dist_mae_30s"] == pytest.approx(15.0, abs=1e-2)


def test_a_biased_model_drifts_as_integration_says(shards):
    b = 0.2
    w = outage_windows(shards, ["a"], 30)
    m = metrics(rollout(Oracle(b), w), w.gnss, 30)
    # error after second k is b (k + 1): mean b * 15.5, distance b * (1 + ... + 30)
    assert m["vel_mae_30s"] == pytest.approx(b * 15.5, rel=1e-4)
    assert m["dist_mae_30s"] == pytest.approx(b * 465, rel=1e-4)
    assert m["windows_30s"] == 8


def test_constant_speed_holds_the_speed_of_the_outage_start(shards):
    class Still(Oracle):  # dv = 0: the model that learned nothing
        def encode(self, state, block):
            return state, torch.zeros(block.features.shape[:2])

    res = evaluate(Still(), shards, ["a", "b"], name="still").results
    for key in ("vel_mae_60s", "dist_p80_60s", "vel_mae_30s_hi95"):
        assert model_scores(res)[key] == pytest.approx(res["scores"][CONSTANT]["gnss"][key])
    assert model_scores(res)["skill_60s"] == pytest.approx(0.0, abs=1e-9)


def test_rollout_clamps_and_plots_show_context_outage_and_the_floor(shards, tmp_path):
    w = outage_windows(shards, ["a"], 30)
    v = rollout(Oracle(-5.0), w)
    assert (v >= 0).all() and v[:, -1].max() == 0
    out = tmp_path / "plots"
    out.mkdir()
    evaluate(Oracle(0.1), shards, ["a", "b"], plots_dir=out)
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


def test_true_pose_integration_reference_is_exact_for_exact_inputs(tmp_path):
    from pipeline import rotations as rot

    t = np.arange(200)
    speed = 12 + 4 * np.sin(t / 15)
    R = rot.euler_xyz_to_matrix(0.4, -1.1, 2.0)  # R_v_p
    q = rot.matrix_to_quat(R)
    features = np.zeros((200, 39), np.float32)
    # the phone measures the vehicle's forward speed change through its pose
    features[:-1, 36:39] = np.stack([np.zeros(199), np.diff(speed), np.zeros(199)], -1) @ R
    labels = np.zeros((200, 6))
    labels[:, 0], labels[:, 1], labels[:, 2] = speed, 1, speed
    labels[:, 3:6] = q[1:]
    write_shard(tmp_path, "p", np.zeros((200, 2, 6)), labels, 2, features=features)
    res = evaluate(Oracle(), Shards(tmp_path), ["p"]).results["scores"][TRUE_POSE]
    assert res["gnss"]["vel_mae_30s"] < 1e-4 and res["truth"]["dist_mae_60s"] < 1e-2
    labels[:, 3:6] = 0  # the wrong pose (identity): the same inputs drift
    write_shard(tmp_path, "p", np.zeros((200, 2, 6)), labels, 2, features=features)
    wrong = evaluate(Oracle(), Shards(tmp_path), ["p"]).results["scores"][TRUE_POSE]
    assert wrong["gnss"]["vel_mae_30s"] > 0.1


def _phone_shard(root, tid="drive", n=130, seed=0):
    """A drive in a tilted phone: forward acceleration along a fixed pose, gravity, noise."""
    from pipeline import rotations as rot

    rng = np.random.default_rng(seed)
    rate = 20
    speed = np.clip(12 + np.cumsum(rng.normal(0, 0.4, n)), 0, 30)
    acc = np.zeros((n, rate, 3))
    acc[:-1, :, 1] = np.diff(speed)[:, None]
    acc[..., 2] = 9.81
    R = rot.euler_xyz_to_matrix(0.3, -0.5, 1.2)  # R_v_p: vehicle = R phone
    raw = np.concatenate([acc @ R, rng.normal(0, 0.02, (n, rate, 3))], axis=-1)
    raw[..., :3] += rng.normal(0, 0.1, (n, rate, 3))
    labels = np.zeros((n, 6))
    labels[:, 0], labels[:, 1], labels[:, 2] = speed, 1, speed
    labels[:, 3:6] = rot.matrix_to_quat(R)[1:]
    write_shard(root, tid, raw, labels, rate)
    return labels


@pytest.mark.parametrize("name", ALL)
def test_no_model_peeks_at_the_gnss_of_a_scored_window_or_later(tmp_path, name):
    """Change every GNSS speed from a scored window's start on: that window's prediction
    stays exactly as it was (alignments included), while later windows, whose context now
    differs, change. The PCA alignment of the old protocol (first 100 s of the test
    trajectory, this window's GNSS among them: here its stationary seconds) fails this:
    checked, physics' prediction for this window moved by 0.65 m/s."""
    labels = _phone_shard(tmp_path)
    torch.manual_seed(0)
    model = build_model(_cfg(name)).eval()
    kw = {"alignment": model.alignment, "with_raw": model.uses_raw}
    w = outage_windows(Shards(tmp_path), ["drive"], 30, **kw)
    before = rollout(model, w)
    k = 1  # the window at 60 s: context 60 s, outage 60..90 s
    assert w.start[k] == 60
    changed = labels.copy()
    changed[61:, 0] = 0.0  # GNSS says: stopped, inside the window and after
    write_shard(tmp_path, "drive", np.load(tmp_path / "seconds/drive/raw.npy"), changed, 20)
    w2 = outage_windows(Shards(tmp_path), ["drive"], 30, **kw)
    after = rollout(model, w2)
    np.testing.assert_array_equal(w2.gnss[k] != w.gnss[k], True)  # the scores would differ
    np.testing.assert_allclose(after[: k + 1], before[: k + 1], atol=1e-6, rtol=0)
    assert not np.allclose(after[k + 1 :], before[k + 1 :])


def test_shifting_the_window_grid_changes_metrics_within_noise(tmp_path):
    """Windows 3 s later: different seconds, the same protocol; the estimates differ (the
    shift moved the windows), by less than the bootstrap intervals say the noise is."""
    for i in range(6):
        _phone_shard(tmp_path, f"d{i}", n=400, seed=i)
    shards = Shards(tmp_path)
    torch.manual_seed(0)
    model = build_model(_cfg("physics")).eval()
    kw = {"alignment": "pca", "name": "physics"}
    tids = [f"d{i}" for i in range(6)]
    a = model_scores(evaluate(model, shards, tids, OutageProtocol(), **kw).results)
    shifted = OutageProtocol(grid_offset_s=3)
    b = model_scores(evaluate(model, shards, tids, shifted, **kw).results)
    for h in (30, 60):
        key = f"vel_mae_{h}s"
        half = (a[f"{key}_hi95"] - a[f"{key}_lo95"]) / 2
        assert 0 < abs(a[key] - b[key]) < half  # other windows, within the noise


def test_intervals_resample_drives_not_the_pieces_of_one(shards):
    """Two trajectories cut from one drive are one unit of the bootstrap: one drive gives
    no interval, two drives do."""
    one = evaluate(Oracle(0.1), shards, ["a", "b"], drive={"a": "d1", "b": "d1"}).results
    two = evaluate(Oracle(0.1), shards, ["a", "b"], drive={"a": "d1", "b": "d2"}).results
    m1, m2 = model_scores(one), model_scores(two)
    assert m1["trajectories_30s"] == 2 and m1["drives_30s"] == 1
    assert np.isnan(m1["vel_mae_30s_lo95"]) and m1["vel_mae_30s"] == m2["vel_mae_30s"]
    assert m2["drives_30s"] == 2 and m2["vel_mae_30s_lo95"] <= m2["vel_mae_30s"]


class Unsure(Oracle):
    """The oracle plus a known Gaussian error per second, reporting its deviation."""

    def __init__(self, sd: float, claimed: float) -> None:
        super().__init__()
        self.sd, self.claimed = sd, claimed
        self.gen = torch.Generator().manual_seed(0)

    def report(self, enc, j, v):
        noise = self.sd * torch.randn(v.shape, generator=self.gen, dtype=v.dtype)
        return v + noise, torch.full_like(v, self.claimed)


@pytest.mark.parametrize(("claimed", "inside"), [(1.0, 0.683), (0.5, 0.383), (2.0, 0.954)])
def test_the_reported_deviation_is_scored_by_the_share_of_seconds_inside_it(
    shards, claimed, inside
):
    m = model_scores(evaluate(Unsure(1.0, claimed), shards, ["a", "b"], name="u").results)
    assert m["within_1sd_30s"] == pytest.approx(inside, abs=0.08)
    assert m["sd_mean_60s"] == pytest.approx(claimed)
    assert m["within_2sd_30s"] > m["within_1sd_30s"]
    # a model that reports no deviation has no such metric, nor does the floor
    plain = evaluate(Oracle(), shards, ["a", "b"], name="o").results
    assert "within_1sd_30s" not in model_scores(plain)
    assert "within_1sd_30s" not in plain["scores"][CONSTANT]["gnss"]


def test_each_stage_of_an_evaluation_reports_its_progress(shards, tmp_path):
    """Per horizon: the windows read (per trajectory), the model streamed (every window
    count, as the seconds of each batch stream), the three estimators scored (per
    reference); then the error CDFs. Before, nothing was reported until the end."""
    from tests.conftest import ProgressLog

    log = ProgressLog()
    evaluate(Oracle(), shards, ["a", "b", "short"], name="oracle", plots_dir=tmp_path, progress=log)
    scores = "scores of oracle, constant_speed, true_pose_integration: reference"
    assert log.stages() == [
        *(
            f"{h} s {s}"
            for h in (30, 60)
            for s in ("windows: trajectory", "outages, oracle streamed: window", scores)
        ),
        "error CDFs: reference",
    ]
    for h in (30, 60):
        n = len(outage_windows(shards, ["a", "b", "short"], h))
        streamed = [(d, t) for s, d, t in log.calls if s.startswith(f"{h} s outages")]
        assert {t for _, t in streamed} == {n} and {d for d, _ in streamed} == set(range(n + 1))
        read = [(d, t) for s, d, t in log.calls if s == f"{h} s windows: trajectory"]
        assert read == [(0, 3), (1, 3), (2, 3), (3, 3)]
