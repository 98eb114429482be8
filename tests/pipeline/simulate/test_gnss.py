"""GNSS: the configured delay and outages appear in the written uploads."""

import json

import numpy as np
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

from pipeline.simulate.config import GnssConfig
from pipeline.simulate.fleet import plan_fleet, simulate_fleet
from tests.pipeline.simulate.helpers import config


def _write(tmp_path, gnss: GnssConfig, minutes: float = 15.0, seed: int = 3):
    cfg = config(minutes=minutes, gnss=gnss)
    specs = plan_fleet(1, minutes / 60.0, seed, "canonical", cfg)
    summary = simulate_fleet(specs, cfg, tmp_path, jobs=1)
    name = summary.trips[0].upload
    fixes = pacsv.read_csv(tmp_path / name / "gnss.csv").to_pydict()
    truth = pq.read_table(tmp_path / f"{name}.truth.parquet")
    meta = json.loads(truth.schema.metadata[b"dvse.truth"])
    return fixes, truth.to_pydict(), meta


@pytest.mark.parametrize("delay", [0.0, 0.4, 0.8])
def test_configured_delay_is_recovered_from_the_files(tmp_path, delay):
    gnss = GnssConfig(
        delay_s=(delay, delay),
        speed_noise_mps=(0.0, 0.0),
        dropouts_per_hour=0,
        outages_per_hour=0,
        garage_start_probability=0,
    )
    fixes, truth, meta = _write(tmp_path, gnss)
    assert meta["gnss_delay_s"] == delay
    t_fix = np.asarray(fixes["t_ns"], dtype=np.int64)
    v_fix = np.asarray(fixes["speed_mps"])
    t_imu = np.asarray(truth["t_ns"], dtype=np.int64)
    v_true = np.asarray(truth["speed_mps"])
    moving = v_fix > 0.5
    candidates = np.arange(0.0, 1.5, 0.01)
    errors = [
        np.abs(np.interp(t_fix[moving] - d * 1e9, t_imu, v_true) - v_fix[moving]).mean()
        for d in candidates
    ]
    assert candidates[int(np.argmin(errors))] == pytest.approx(delay, abs=0.02)
    assert min(errors) < 0.01  # float32 rounding, nothing else


def test_outages_and_dropouts_appear_where_recorded(tmp_path):
    gnss = GnssConfig(
        outages_per_hour=12.0,
        outage_s=(40.0, 60.0),
        dropouts_per_hour=30.0,
        dropout_s=(2.0, 4.0),
        garage_start_probability=0.0,
        first_fix_s=(5.0, 5.0),
    )
    fixes, _, meta = _write(tmp_path, gnss, minutes=20.0, seed=8)
    t0 = meta["t0_ns"]
    t = (np.asarray(fixes["t_ns"], dtype=np.int64) - t0) / 1e9
    gaps = meta["gnss_outages_s"] + meta["gnss_dropouts_s"]
    assert len(meta["gnss_outages_s"]) >= 1 and len(meta["gnss_dropouts_s"]) >= 1
    for a, b in gaps:
        assert not np.any((t >= a) & (t < b)), f"fix inside gap {a:.1f}-{b:.1f}"
        before, after = t[t < a], t[t >= b]
        if before.size:
            assert a - before.max() <= 1.01
        if after.size:
            assert after.min() - b <= 1.01
    # outside the gaps the receiver delivers one fix per second
    dt = np.diff(t)
    assert np.median(dt) == pytest.approx(1.0, abs=0.01)
    big = dt > 1.5
    assert big.sum() == len(gaps)
    assert t.min() >= 5.0 - 0.01  # time to first fix


def test_gnss_fields_are_plausible(tmp_path):
    fixes, _, _ = _write(tmp_path, GnssConfig(), minutes=10.0, seed=5)
    speed = np.asarray(fixes["speed_mps"])
    assert speed.min() >= 0 and speed.max() <= 70
    assert np.all(np.asarray(fixes["speed_accuracy_mps"]) > 0)
    hacc = np.asarray(fixes["horizontal_accuracy_m"])
    assert 1.0 < np.median(hacc) < 15.0
    utc = np.asarray(fixes["utc_ms"], dtype=np.int64)
    assert np.all(utc % 1000 == 0)  # epochs at whole GPS seconds
