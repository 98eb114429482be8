"""The turn observer (model.turns): a turn's lateral acceleration tells the speed."""

import numpy as np
import pytest
import torch

from model.features import per_second
from model.networks import DVSE, DVSEConfig
from model.streaming import stream
from model.turns import TurnConfig, TurnObserver


def _turning(n: int, speed: float = 10.0, scale: float = 1.0, offset: float = 0.0, bias=0.0):
    """Per-second inputs of a phone in the calibrated frame of a car at ``speed`` weaving
    (yaw rate 0.2 sin(2 pi t / 20) rad/s): lateral ``scale (-v w) + offset``, a forward
    axis that reads ``bias`` m/s² (a drift the model integrates), gravity on up."""
    rng = np.random.default_rng(3)
    t = (np.arange(n * 50) + 0.5) / 50
    yaw = 0.2 * np.sin(2 * np.pi * t / 20)
    raw = np.zeros((n * 50, 6))
    raw[:, 0] = scale * (-speed * yaw) + offset + rng.normal(0, 0.05, len(t))
    raw[:, 1] = bias + rng.normal(0, 0.05, len(t))
    raw[:, 2] = 9.81
    raw[:, 5] = yaw + rng.normal(0, 0.002, len(t))
    return per_second(raw.reshape(n, 50, 6))


def _integrator(turns: bool) -> DVSE:
    """DVSE with both networks off: it integrates the calibrated forward axis."""
    cfg = DVSEConfig(use_noise=False, use_mtn=False, turns=TurnConfig(use=turns))
    return DVSE(cfg).eval()


def _outage(model, features, context: int, speed: float = 10.0):
    speeds = torch.full((1, context + 1), speed)
    return stream(model, torch.from_numpy(features)[None], speeds, context)[0].numpy()


def test_the_turns_of_an_outage_hold_a_drifting_integration_to_the_speed():
    feats = _turning(150, bias=0.2)  # the forward axis drifts 0.2 m/s every second
    drifted = _outage(_integrator(False), feats, 90)
    held = _outage(_integrator(True), feats, 90)
    assert drifted[-1] == pytest.approx(10 + 0.2 * 60, abs=0.5)
    assert abs(held[-1] - 10) < 0.3 * abs(drifted[-1] - 10)
    assert np.abs(held - 10).mean() < 0.5 * np.abs(drifted - 10).mean()


def test_the_context_fits_the_lateral_axis_scale_and_offset():
    feats = torch.from_numpy(_turning(100, scale=0.5, offset=0.2))[None]
    gnss = torch.full((1, 100), 10.0)
    obs = TurnObserver(TurnConfig(prior=0.0))
    state, _ = obs.encode(None, feats, gnss)
    c, e, ok = obs.fit(state)
    assert bool(ok[0]) and c.item() == pytest.approx(0.5, abs=0.02)
    assert e.item() == pytest.approx(0.2, abs=0.02)


def test_the_observer_measures_nothing_without_a_context_or_a_turn():
    obs = TurnObserver(TurnConfig())
    feats = torch.from_numpy(_turning(60))[None]
    _, (gain, _) = obs.encode(None, feats, None)  # no GNSS: nothing to calibrate on
    assert (gain == 0).all()
    short = torch.full((1, 60), float("nan"))
    short[:, :10] = 10.0  # 10 s of context: fewer than min_seconds
    _, (gain, _) = obs.encode(None, feats, short)
    assert (gain == 0).all()
    straight = _turning(60, speed=10.0)
    straight[:, 21:27] = 0.0  # gyroscope still: no turn
    gnss = torch.full((1, 60), float("nan"))
    gnss[:, :40] = 10.0
    _, (gain, _) = obs.encode(None, torch.from_numpy(straight)[None], gnss)
    assert (gain == 0).all()


def test_the_observer_streams_block_by_block_as_one():
    obs = TurnObserver(TurnConfig())
    feats = torch.from_numpy(_turning(80))[None]
    gnss = torch.full((1, 80), float("nan"))
    gnss[:, :40] = 10.0
    _, (g_all, z_all) = obs.encode(None, feats, gnss)
    state, parts = None, []
    for a in range(0, 80, 7):
        state, (g, z) = obs.encode(state, feats[:, a : a + 7], gnss[:, a : a + 7])
        parts.append((g, z))
    assert torch.allclose(torch.cat([g for g, _ in parts], 1), g_all)
    assert torch.allclose(torch.cat([z for _, z in parts], 1), z_all)
    assert (g_all[:, :40] == 0).all() and (g_all[:, 40:] > 0).any()


def test_a_turn_that_says_the_speed_is_below_zero_is_dropped():
    """Lateral force and yaw rate that disagree (the outage's frame is not the context's)
    measure no speed: the gain is 0 wherever ``z`` would be negative."""
    obs = TurnObserver(TurnConfig())
    feats = _turning(80)
    gnss = torch.full((1, 80), float("nan"))
    gnss[:, :40] = 10.0
    flipped = feats.copy()
    flipped[40:, 36] = -flipped[40:, 36]  # the lateral axis reversed in the outage
    _, (gain, z) = obs.encode(None, torch.from_numpy(flipped)[None], gnss)
    _, (gain_ok, _) = obs.encode(None, torch.from_numpy(feats)[None], gnss)
    assert (gain_ok[:, 40:] > 0).sum() >= 20
    assert (gain[:, 40:] == 0).all() and (z[:, 40:] == 0).all()


def test_dvse_with_the_observer_on_streams_alike_in_any_blocks_and_never_looks_ahead():
    """model.streaming's guarantees with the observer active (a 40 s context, above its
    min_seconds): blocks of 1, 7 or all seconds give the same outage speeds, the speed at
    second t does not depend on later inputs, and the observer did change them."""
    torch.manual_seed(0)
    model = DVSE().eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape) * 0.05)
    feats = torch.from_numpy(_turning(80, bias=0.1))[None]
    speeds = torch.full((1, 41), 10.0)
    runs = [stream(model, feats, speeds, 40, block_s=b) for b in (1, 7, 80)]
    assert all(torch.allclose(r, runs[0], atol=1e-5) for r in runs[1:])
    later = feats.clone()
    later[:, 60:] += torch.randn(later[:, 60:].shape)
    changed = stream(model, later, speeds, 40)
    assert torch.allclose(changed[:, :20], runs[0][:, :20], atol=1e-6)
    observer = model.turns
    with model.parts(turns=None):
        assert (stream(model, feats, speeds, 40) - runs[0]).abs().max() > 0.1
    assert model.turns is observer
