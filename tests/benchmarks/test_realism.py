"""The simulator's car and phone against the real recordings
(benchmarks/diagnostics/sim_vs_real.py)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import KITTI_TAR, benchmark_script


def _script():
    return benchmark_script("sim_vs_real")


def test_pitch_gradient_recovers_a_known_gain_under_a_road_grade():
    svr = _script()
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 600.0, 0.1)
    a = np.convolve(rng.normal(0, 1.0, t.size), np.ones(20) / 20, mode="same") * 3
    speed = 10.0 + np.cumsum(a) * 0.1
    speed = np.clip(speed - speed.min() + 3.0, 3.0, None)
    grade = 0.03 * np.sin(2 * np.pi * t / 120.0)  # slow: the high-pass removes it
    k = np.deg2rad(0.3)
    g, n = svr.pitch_gradient(t, grade + k * np.gradient(speed, t), speed)
    assert n > 5000 and g == pytest.approx(0.3, rel=0.15)
    g0, _ = svr.pitch_gradient(t, grade, speed)
    assert abs(g0) < 0.03


def test_simulator_matches_the_real_recordings(real_data):
    """Body pitch within 0.7-1.4x the KITTI car's, and vibration per speed band within
    0.6-1.6x the real phones' median, where they have at least 50 s in the band."""
    svr = _script()
    if not KITTI_TAR.is_file():
        pytest.skip("KITTI archive missing")
    kitti = [
        svr.pitch_gradient(d["t"], d["pitch_up"], d["vf"])
        for d in svr.kitti_drives(KITTI_TAR).values()
    ]
    real_gain = np.median([g for g, n in kitti if n])
    (sim_std, sim_v), sim_gains = svr.simulated(1.5, seed=1)
    assert 0.7 < np.median(sim_gains) / real_gain < 1.4, (np.median(sim_gains), real_gain)
    compared = 0
    for std, v in svr.real_phones().values():
        for lo, hi in svr.BANDS[1:]:
            real = std[(v >= lo) & (v < hi)]
            sim = sim_std[(sim_v >= lo) & (sim_v < hi)]
            if real.size >= 50 and sim.size >= 50:
                ratio = np.median(sim) / np.median(real)
                assert 0.6 < ratio < 1.6, (lo, hi, ratio)
                compared += 1
    assert compared >= 3


def test_simulator_vibration_spectrum_is_within_the_real_phones(real_data):
    """In every speed band where both real phones have 20 or more 4 s segments, the
    simulator's median share of |acc| power in 0.5-3, 3-8 and 8-25 Hz lies within the
    phones' medians, widened by a third (before 2026-12-17 it put 0.75 above 8 Hz, the
    phones 0.19-0.56: this fails on it)."""
    svr = _script()
    real = svr.real_phone_spectra()
    f, power, v = svr.simulated_spectra(1.5, seed=1)
    sim = svr.power_shares(f, power)
    compared = 0
    for lo, hi in svr.BANDS[1:]:
        medians = []
        for rf, rp, rv in real.values():
            m = (rv >= lo) & (rv < hi)
            if m.sum() >= 20:
                medians.append(np.median(svr.power_shares(rf, rp)[m], axis=0))
        s = (v >= lo) & (v < hi)
        if len(medians) < 2 or s.sum() < 20:
            continue
        got = np.median(sim[s], axis=0)
        low, high = np.min(medians, axis=0) / 1.33, np.max(medians, axis=0) * 1.33
        assert ((got >= low) & (got <= high)).all(), (lo, hi, got, low, high)
        compared += 1
    assert compared >= 2
