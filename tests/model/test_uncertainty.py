"""DVSE's speed uncertainty and the hold prior (model.uncertainty): the variance model, the
weighing against holding, that it streams, that it never moves the speed estimate in
training, and that the ONNX step reports it as PyTorch does."""

import numpy as np
import pytest
import torch

from model.networks import DVSE
from model.streaming import stream
from model.train import train
from model.uncertainty import HoldConfig, HoldPrior, report, spread_nll, window_variance
from tests.model.test_train import SMALL, Windows, _cfg


def test_the_variance_is_a_random_walk_plus_a_bias():
    sigma, beta = torch.full((1, 60), 0.2), torch.full((1, 60), 0.05)
    t = torch.arange(1, 61, dtype=torch.float32)
    want = t * 0.2**2 + (0.05 * t) ** 2
    torch.testing.assert_close(window_variance(sigma, beta)[0], want, atol=2e-4, rtol=0)


def test_the_nll_is_lowest_at_the_spread_of_the_errors():
    """Errors of a known random walk: the NLL over a grid of sigma is smallest at it."""
    g = torch.Generator().manual_seed(0)
    dv = torch.zeros(4000, 10)
    dv_hat = 0.3 * torch.randn(4000, 10, generator=g)  # white, 0.3 m/s a second
    nll = {
        s: float(spread_nll(dv_hat, dv, torch.full_like(dv, s), torch.full_like(dv, 1e-3)))
        for s in (0.1, 0.2, 0.3, 0.4, 0.6)
    }
    assert min(nll, key=nll.get) == 0.3, nll


def _hold(context: torch.Tensor, outage_s: int, sigma: float, beta: float = 0.0, **cfg):
    """The hold's state over ``context`` (B, C) of GNSS speeds, then an outage."""
    b = context.shape[0]
    gnss = torch.cat([context, torch.full((b, outage_s), float("nan"))], dim=1)
    n = gnss.shape[1]
    _, out = HoldPrior(HoldConfig(**cfg)).encode(
        None, gnss, torch.full((b, n), sigma), torch.full((b, n), beta), None
    )
    return out


STEADY = torch.full((1, 60), 20.0)


def test_a_change_the_integration_is_unsure_of_is_held_one_far_beyond_it_followed():
    hold = _hold(STEADY, 30, sigma=0.3, beta=0.05)
    j = 89  # the outage's 30th second: sqrt(P) = 2.2 m/s
    small, _ = report(hold, j, torch.tensor([21.0]))
    large, _ = report(hold, j, torch.tensor([30.0]))
    assert 20.0 < float(small) < 20.3, small  # 1 m/s: mostly held
    assert 29.0 < float(large) < 30.0, large  # 10 m/s: a car that accelerated
    # a surer integration is followed further for the same change
    sure, _ = report(_hold(STEADY, 30, sigma=0.05, beta=0.005), j, torch.tensor([21.0]))
    assert float(sure) > float(small) + 0.3


def test_the_reported_deviation_is_below_the_integrations_and_zero_with_gnss():
    """Where one branch explains the change the deviation is below the integration's
    (a Kalman update); between them it may be above (the posterior has two modes). The
    reported one is that times its calibration, ``sd_scale``."""
    hold = _hold(STEADY, 30, sigma=0.3, beta=0.05, sd_scale=1.0)
    wider = _hold(STEADY, 30, sigma=0.3, beta=0.05, sd_scale=1.4)
    for j in range(60, 90):
        for v in (20.1, 24.0, 45.0):
            speed, sd = report(hold, j, torch.tensor([v]))
            assert 20.0 <= float(speed) <= v
            assert float(sd) > 0
            if v != 24.0:
                assert float(sd) <= float(hold["P"][0, j].sqrt()) + 1e-6
            assert float(report(wider, j, torch.tensor([v]))[1]) == pytest.approx(1.4 * float(sd))
    speed, sd = report(hold, 30, torch.tensor([20.0]))
    assert float(speed) == 20.0 and float(sd) == 0.0


def test_a_car_whose_speed_moved_in_the_context_is_followed_further():
    varying = (15 + 5 * torch.sin(torch.arange(60.0) / 4)).reshape(1, -1)
    calm = _hold(STEADY, 30, sigma=0.3, beta=0.05)
    moving = _hold(varying, 30, sigma=0.3, beta=0.05)
    # 50 pairs of fixes 10 s apart in each context: all held, or nearly none
    assert float(calm["holding"][0, 89]) > 0.9 > 0.3 > float(moving["holding"][0, 89])
    v0 = float(moving["v0"][0, 89])
    a, _ = report(calm, 89, torch.tensor([23.0]))
    b, _ = report(moving, 89, torch.tensor([v0 + 3.0]))
    assert float(b) - v0 > float(a) - 20.0


def _trained_spread(model: DVSE) -> DVSE:
    """A DVSE whose spread head says something (random weights, marked trained)."""
    torch.manual_seed(3)
    for p in model.spread.parameters():
        p.data.normal_(0, 0.3)
    model.spread.fitted.fill_(1.0)
    return model.eval()


def _inputs(t=40, seed=0):
    return Windows(2, seed).features[:, :1].expand(-1, t, -1).clone() + 0.01 * torch.randn(
        2, t, 39, generator=torch.Generator().manual_seed(seed)
    )


def test_the_hold_streams_in_blocks_and_moves_the_reported_speed_toward_holding():
    torch.manual_seed(0)
    model = _trained_spread(DVSE(SMALL))
    features = _inputs()
    speeds = torch.full((2, 21), 12.0)
    ref, sd = stream(model, features, speeds, 20, block_s=1, clamp=False, with_sd=True)
    for kw in ({"block_s": 7}, {"block_s": 40}):
        got, sd2 = stream(model, features, speeds, 20, clamp=False, with_sd=True, **kw)
        torch.testing.assert_close(got, ref, atol=2e-4, rtol=0)
        torch.testing.assert_close(sd2, sd, atol=2e-4, rtol=0)
    with model.parts(hold=None):
        plain, no_sd = stream(model, features, speeds, 20, clamp=False, with_sd=True)
    assert torch.isnan(no_sd).all() and torch.isfinite(sd).all()
    # a car at a constant 12 m/s in the context: the report sits between hold and plain
    assert ((ref - 12).abs() <= (plain - 12).abs() + 1e-5).all()
    assert ((ref - 12).abs() < (plain - 12).abs() - 1e-4).any()


def test_an_untrained_spread_does_not_hold():
    """Before training (and in weights from before the spread) the report is the
    integration: an untrained DVSE still integrates its calibrated forward axis."""
    torch.manual_seed(0)
    model = DVSE(SMALL).eval()
    features, speeds = _inputs(), torch.full((2, 21), 12.0)
    got, sd = stream(model, features, speeds, 20, with_sd=True)
    with model.parts(hold=None):
        torch.testing.assert_close(stream(model, features, speeds, 20), got)
    assert torch.isnan(sd).all()


def test_the_spread_never_moves_the_speed_estimate(tmp_path):
    """Trained with the NLL weighted 1 or 0, the speed's weights end bit for bit the same
    (the error and the core outputs are detached, the heads clipped apart), and the spread
    learnt something only with the weight."""
    data, val = Windows(96, 4), Windows(32, 5)
    with_nll = train(_cfg(epochs=2), data, val, tmp_path / "a").model
    without = train(_cfg(epochs=2, loss={"spread": 0.0}), data, val, tmp_path / "b").model
    a, b = with_nll.state_dict(), without.state_dict()
    for k in a:
        if not k.startswith("spread."):
            assert torch.equal(a[k], b[k]), k
    assert not torch.equal(a["spread.net.2.bias"], b["spread.net.2.bias"])
    assert float(a["spread.fitted"]) == 1.0


def test_the_step_model_reports_the_held_speed_and_its_deviation(tmp_path):
    import onnxruntime as ort

    from model.export_step import export_step

    torch.manual_seed(0)
    model = _trained_spread(DVSE(SMALL))
    feats = _inputs(t=60)[0].numpy()
    context = np.full(21, 12.0)
    rep = export_step(model, tmp_path / "step.onnx", feats, context)
    assert rep.max_abs_diff_speed < 1e-3, rep
    session = ort.InferenceSession(str(tmp_path / "step.onnx"), providers=["CPUExecutionProvider"])
    assert [o.name for o in session.get_outputs()][:3] == ["dv", "speed", "sigma"]


@pytest.mark.parametrize("use", [True, False])
def test_the_hold_is_a_setting(use):
    cfg = SMALL.model_copy(update={"hold": HoldConfig(use=use)})
    assert (DVSE(cfg).hold is not None) == use
