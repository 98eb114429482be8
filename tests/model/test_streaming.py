"""Streaming (model.streaming): every model runs second by second carrying its state; the
result does not depend on how the stream is cut into blocks, never on later inputs, and
equals the training-time forward pass where the speed fed back is the same."""

import pytest
import torch

from model.baselines.aiimu import AIIMU
from model.streaming import Block, stream
from model.zoo import build_model
from tests.model.baselines.test_models import ALL, _cfg, _inputs

T, CONTEXT = 24, 9


def _model(name):
    torch.manual_seed(0)
    return build_model(_cfg(name)).eval()


def _speeds(b, seed=1):
    g = torch.Generator().manual_seed(seed)
    s = 10 + torch.rand(b, CONTEXT + 1, generator=g) * 5
    s[0, 3] = float("nan")  # a GNSS gap inside the context
    return s


def _run(model, features, raw, speeds, **kw):
    return stream(model, features, speeds, CONTEXT, raw=raw, clamp=False, **kw)


@pytest.mark.parametrize("name", ALL)
def test_blocks_do_not_change_the_result(name):
    """Second by second, 7 s blocks, blocks shifted by 3 s, one block: the same speeds.
    The chunked rollout that restarted every 10 s fails this (its outputs at a restart
    repeat the first step and forget the state)."""
    model = _model(name)
    features, _, raw = _inputs(b=2, t=T)
    speeds = _speeds(2)
    ref = _run(model, features, raw, speeds, block_s=1)
    assert ref.shape == (2, T - CONTEXT) and torch.isfinite(ref).all()
    for kw in ({"block_s": 7}, {"block_s": 10, "first_block_s": 3}, {"block_s": T}):
        torch.testing.assert_close(_run(model, features, raw, speeds, **kw), ref, atol=2e-4, rtol=0)


@pytest.mark.parametrize("name", ALL)
def test_output_at_second_t_never_depends_on_later_inputs(name):
    model = _model(name)
    features, _, raw = _inputs(b=2, t=T)
    speeds = _speeds(2)
    a = _run(model, features, raw, speeds, block_s=5)
    f2, r2 = features.clone(), raw.clone()
    cut = CONTEXT + 6  # outage second 6 onwards changes
    f2[:, cut:] += 3.0
    r2[:, cut:] += 3.0
    b = _run(model, f2, r2, speeds, block_s=5)
    torch.testing.assert_close(a[:, :6], b[:, :6], atol=1e-5, rtol=0)
    assert not torch.allclose(a[:, 6:], b[:, 6:])


@pytest.mark.parametrize("name", ALL)
def test_streaming_with_a_fixed_reference_speed_is_the_forward_pass(name):
    """encode/decode over blocks, with V_r held as in training, give forward()'s dv."""
    model = _model(name)
    features, v_r, raw = _inputs(b=2, t=T)
    with torch.no_grad():
        want = model(features, v_r, raw)["dv"]
        state, got = None, []
        for b0 in range(0, T, 5):
            sl = slice(b0, b0 + 5)
            block = Block(features[:, sl], raw[:, sl], None, v_r.reshape(-1))
            state, enc = model.encode(state, block)
            got += [model.decode(enc, j, v_r.reshape(-1)) for j in range(enc_len(enc))]
    torch.testing.assert_close(torch.stack(got, 1), want, atol=2e-4, rtol=0)


def enc_len(enc) -> int:
    return (enc[0] if isinstance(enc, tuple) else enc).shape[1]


def test_the_context_feeds_back_gnss_and_the_outage_the_models_own_speed():
    class Constant(torch.nn.Module):  # dv = 1 m/s every second, whatever it is told
        def encode(self, state, block):
            return state, torch.ones(block.features.shape[:2])

        def decode(self, enc, j, v):
            return enc[:, j]

    features = torch.zeros(1, T, 39)
    speeds = torch.full((1, CONTEXT + 1), 5.0)
    v = stream(Constant(), features, speeds, CONTEXT)
    # the context's own dv never accumulates: the outage starts from the GNSS speed
    torch.testing.assert_close(v[0], 5.0 + torch.arange(1, T - CONTEXT + 1, dtype=torch.float32))
    down = stream(Constant(), -features, torch.full((1, CONTEXT + 1), 0.5), CONTEXT)
    assert down.min() >= 0  # clamped


def test_aiimu_uses_the_context_gnss_to_learn_its_accelerometer_bias():
    """A 0.3 m/s^2 forward accelerometer offset: with GNSS in a 60 s context the filter
    estimates it and the 30 s outage drifts far less than from a cold start."""
    rate, context, outage = 50, 60, 30
    n = (context + outage) * rate
    raw = torch.zeros(1, n, 6)
    raw[..., 2] = 9.81
    raw[..., 1] = 0.3  # the car keeps 12 m/s; the phone's offset says it accelerates
    raw = raw.reshape(1, context + outage, rate, 6)
    features = torch.zeros(1, context + outage, 39)
    model = AIIMU().eval()
    warm = stream(model, features, torch.full((1, context + 1), 12.0), context, raw=raw)
    cold = stream(model, features[:, context:], torch.full((1, 1), 12.0), 0, raw=raw[:, context:])
    warm_err, cold_err = (warm - 12).abs().max(), (cold - 12).abs().max()
    assert cold_err > 5.0 and warm_err < 0.3 * cold_err
