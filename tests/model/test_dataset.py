"""Dataset shards from a real (simulated and ingested) lake: complete, incremental, exact."""

import json

import numpy as np
import pytest
import torch

from model.features import per_second
from model.shards import Shards, build, shard_dir
from pipeline.ingest import discover, ingest_uploads
from pipeline.lake import Lake
from pipeline.simulate.config import FleetConfig, TripConfig
from pipeline.simulate.fleet import plan_fleet, simulate_fleet

CFG = FleetConfig(trips=TripConfig(minutes=(4.0, 5.0), min_minutes=2.0))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    specs = plan_fleet(3, 0.08, 21, "mixed", CFG)
    simulate_fleet(specs[:2], CFG, root / "inbox1", jobs=1)
    simulate_fleet(specs[2:], CFG, root / "inbox2", jobs=1)
    lake = Lake(root / "lake").init()
    ingest_uploads(discover([root / "inbox1"]), lake, root / "q", b"s" * 32)
    return root, lake


def test_build_is_complete_then_incremental(world):
    root, lake = world
    out = root / "datasets"
    first = build(lake, out, rate=50)
    n1 = lake.connect().sql("SELECT count(*) FROM trajectories").fetchall()[0][0]
    assert first.built == n1 > 0 and first.skipped == 0
    again = build(lake, out, rate=50)
    assert again.built == 0 and again.skipped == n1
    ingest_uploads(discover([root / "inbox2"]), lake, root / "q", b"s" * 32)
    n2 = lake.connect().sql("SELECT count(*) FROM trajectories").fetchall()[0][0]
    third = build(lake, out, rate=50)
    assert third.built == n2 - n1 > 0 and third.skipped == n1  # only the new ones


def test_shards_hold_the_lake_exactly(world):
    root, lake = world
    out = root / "datasets"
    build(lake, out, rate=50)
    con = lake.connect()
    tid, n = con.sql("SELECT trajectory_id, n_seconds FROM trajectories LIMIT 1").fetchall()[0]
    d = shard_dir(out, tid)
    meta = json.loads((d / "meta.json").read_text())
    raw = np.load(d / "raw.npy")
    assert raw.shape == (n, 50, 6) and meta["n_seconds"] == n and meta["rate"] == 50
    np.testing.assert_array_equal(np.load(d / "features.npy"), per_second(raw))
    speeds = np.array(
        con.sql(f"SELECT speed_mps FROM gnss WHERE trajectory_id = '{tid}' ORDER BY sec").fetchall()
    )[:, 0]
    np.testing.assert_array_equal(np.load(d / "labels.npy")[:, 0], speeds.astype(np.float32))
    # the resampled accelerometer of second k is the lake's samples of second k
    acc = np.array(
        con.sql(
            f"SELECT t_ns, x, y, z FROM imu WHERE trajectory_id = '{tid}' AND "
            "sensor = 'acc' AND sec = 3 ORDER BY t_ns"
        ).fetchall()
    )
    assert np.abs(raw[3, :, :3].mean(axis=0) - acc[:, 1:].mean(axis=0)).max() < 0.05


def test_windows_give_speed_changes_and_reference_velocity(world):
    root, lake = world
    out = root / "datasets"
    build(lake, out, rate=50)
    tid = lake.connect().sql("SELECT trajectory_id FROM trajectories LIMIT 1").fetchall()[0][0]
    shards = Shards(out)
    w = shards.window(tid, 5, 10)
    labels = np.load(shard_dir(out, tid) / "labels.npy")
    assert w["raw"].shape == (10, 50, 6) and w["features"].shape == (10, 39)
    np.testing.assert_array_equal(w["dv"], np.diff(labels[5:16, 0]))
    assert w["v_r"][0] == labels[5, 0]
    np.testing.assert_allclose(w["v_r"][0] + np.cumsum(w["dv"]), w["speed"], atol=1e-5)
    with pytest.raises(FileNotFoundError, match="dataset build"):
        shards.get("no-such-trajectory")


def test_torch_dataset_streams_a_split(world):
    import torch

    from model.dataset import WindowDataset
    from pipeline.splits import assign, write

    root, lake = world
    build(lake, root / "datasets", rate=50)
    digest = write(lake, assign(lake, "trajectory", seed=4))
    ds = WindowDataset.from_lake(lake, root / "datasets", digest, "train")
    assert len(ds) > 10
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=8, shuffle=True)))
    assert batch["raw"].shape == (8, 10, 50, 6) and batch["features"].shape == (8, 10, 39)
    assert batch["dv"].shape == (8, 10) and batch["v_r"].shape == (8, 1)
    assert torch.isfinite(batch["dv"]).all()  # windows are fully labeled
    with pytest.raises(LookupError):
        WindowDataset.from_lake(lake, root / "datasets", "0" * 64, "train")


def test_outdated_shards_are_rebuilt_with_the_magnetometer(world):
    root, lake = world
    out = root / "datasets-old"
    build(lake, out, rate=50)
    tid = lake.connect().sql("SELECT min(trajectory_id) FROM trajectories").fetchall()[0][0]
    meta_path = shard_dir(out, tid) / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "shard_version": 1}))  # as an older build left it
    with pytest.raises(FileNotFoundError, match="no current shard"):
        Shards(out).get(tid)
    again = build(lake, out, rate=50)
    assert again.built == 1
    mag = np.asarray(Shards(out).get(tid)["mag"])
    assert mag.shape == (meta["n_seconds"], 3)
    # the simulated phones have a magnetometer: tens of µT, finite every second
    assert np.isfinite(mag).all() and 10 < np.linalg.norm(mag, axis=1).mean() < 100


def _rotated_drive(root, tid: str, labels_edit=None, n: int = 200, rate: int = 10):
    """A shard of a phone in a random pose: forward acceleration that the GNSS speed
    integrates, turns, gravity; ``labels_edit(labels)`` changes the GNSS before writing."""
    from model.shards import write_shard
    from pipeline.rotations import random_rotation

    rng = np.random.default_rng(4)
    t = np.arange(n)
    a_fwd = 0.8 * np.sin(t / 9.0) + rng.normal(0, 0.05, n)
    f_v = np.stack([1.5 * np.sin(t / 4.0), a_fwd, np.full(n, 9.81)], axis=1)
    acc = f_v @ random_rotation(rng)
    raw = np.repeat(np.concatenate([acc, np.zeros_like(acc)], axis=1)[:, None], rate, axis=1)
    labels = np.zeros((n + 1, 6))
    labels[:, 0] = 10 + np.concatenate([[0.0], np.cumsum(a_fwd)])
    labels[:, 1], labels[:, 2], labels[:, 3:6] = 1, labels[:, 0], np.nan
    if labels_edit is not None:
        labels_edit(labels)
    write_shard(root, tid, raw, labels[:n], rate)


def test_calibrated_windows_use_only_the_seconds_before_them(tmp_path):
    """A training window of the calibrated DVSE is calibrated from the (at most 120)
    seconds before it, as an outage window from its context: the GNSS of the window and
    later does not change its inputs; the GNSS before it does."""
    from model.dataset import WindowDataset

    def later(labels):
        labels[151:, 0] = 0.0  # after the speed at the window start

    def before(labels):
        labels[60:140, 0] += np.linspace(0, 20, 80)

    inputs = {}
    for name, edit in (("plain", None), ("later", later), ("before", before)):
        _rotated_drive(tmp_path / name, "t", edit)
        ds = WindowDataset([("t", 150)], tmp_path / name, 10, "calibrated")
        inputs[name] = ds[0]["features"]
    assert torch.equal(inputs["plain"], inputs["later"])
    assert (inputs["plain"] - inputs["before"]).abs().max() > 0.01
    # and the calibrated forward axis integrates the car's speed change
    fwd = inputs["plain"][:, 37].double()
    _rotated_drive(tmp_path / "ref", "t")
    speed = np.load(tmp_path / "ref" / "seconds" / "t" / "labels.npy")[:, 0]
    assert np.abs(fwd.numpy() - np.diff(speed[150:161])).max() < 0.1


def test_vehicle_frame_trajectories_train_as_a_phone_would_record_them(tmp_path):
    """A vehicle-frame shard (KITTI) is read in a seeded random pose with phone-grade
    errors, features recomputed from the placed samples; phone-frame shards as stored."""
    from model.dataset import PlacedShards, WindowDataset
    from model.placement import Placement

    _rotated_drive(tmp_path, "car", n=60)
    _rotated_drive(tmp_path, "phone", n=60)
    stored = Shards(tmp_path)
    placed = PlacedShards(tmp_path, Placement(3, frozenset({"car"})))
    raw, raw0 = placed.get("car")["raw"], np.asarray(stored.get("car")["raw"])
    assert raw.shape == raw0.shape and np.abs(raw - raw0).max() > 1.0  # a new pose
    np.testing.assert_allclose(placed.get("car")["features"], per_second(raw), atol=1e-6)
    # a rotation keeps |acc|; the offset (< 0.06 g per axis) and noise change it a little
    assert np.abs(np.linalg.norm(raw[..., :3], axis=-1).mean() - 9.9).max() < 1.2
    np.testing.assert_array_equal(
        placed.get("phone")["raw"], np.asarray(stored.get("phone")["raw"])
    )
    again = PlacedShards(tmp_path, Placement(3, frozenset({"car"}))).get("car")["raw"]
    other = PlacedShards(tmp_path, Placement(4, frozenset({"car"}))).get("car")["raw"]
    np.testing.assert_array_equal(raw, again)
    assert np.abs(other - raw).max() > 1.0
    ds = WindowDataset([("car", 5), ("phone", 5)], tmp_path, 10, placed={"car"}, placement_seed=3)
    np.testing.assert_allclose(ds[0]["raw"].numpy(), raw[5:15], atol=1e-6)
    np.testing.assert_array_equal(
        ds[1]["raw"].numpy(), np.asarray(stored.get("phone")["raw"])[5:15]
    )


def test_training_mix_keeps_every_real_window_and_caps_the_others(tmp_path):
    from model.runs import real_trajectories, training_mix
    from model.train import TrainConfig
    from tests.pipeline.splits.conftest import make_lake

    real = frozenset({2, 5})
    lake = make_lake(tmp_path / "lake", n_traj=12, training_only=real)
    windows = lake.connect().sql("SELECT trajectory_id, start_sec FROM windows(10)").fetchall()
    windows = [(t, s) for t, s in windows]
    real_w = [w for w in windows if w[0] in {"t002", "t005"}]
    mixed, n_real = training_mix(
        real_trajectories(lake), windows, TrainConfig(real_repeat=3), max_train_windows=50
    )
    assert n_real == 3 * len(real_w) and len(mixed) == 50 + n_real
    assert all(mixed.count(w) == 3 for w in real_w)
    assert mixed == sorted(mixed)
    sim_only, n0 = training_mix(real_trajectories(lake), windows, TrainConfig(real_repeat=0))
    assert (
        n0 == 0 and not set(sim_only) & set(real_w) and len(sim_only) == len(windows) - len(real_w)
    )
    same, _ = training_mix(
        real_trajectories(lake), windows, TrainConfig(real_repeat=3), max_train_windows=50
    )
    assert same == mixed  # seeded by the training seed


def test_every_real_drive_lends_its_windows_to_the_mix_not_only_training_only_ones(tmp_path):
    """Real drives the split put in train (not ingested --training-only) are real windows
    of the mix as well: repeated real_repeat times, and alone in the finetuning stage.
    Before the lake knew a drive's origin, only training-only drives counted as real."""
    from model.runs import real_trajectories, training_mix
    from model.train import TrainConfig
    from tests.pipeline.splits.conftest import make_lake

    lake = make_lake(tmp_path / "lake", n_traj=10, real=frozenset({1, 4}))
    assert real_trajectories(lake) == {"t001", "t004"}
    windows = [
        tuple(w)
        for w in lake.connect().sql("SELECT trajectory_id, start_sec FROM windows(10)").fetchall()
    ]
    real_w = [w for w in windows if w[0] in {"t001", "t004"}]
    mixed, n_real = training_mix(real_trajectories(lake), windows, TrainConfig(real_repeat=2))
    assert n_real == 2 * len(real_w) > 0 and all(mixed.count(w) == 2 for w in real_w)
    alone, n = training_mix(
        real_trajectories(lake), windows, TrainConfig(real_repeat=0), real_only=True
    )
    assert alone == sorted(real_w) and n == len(real_w)
