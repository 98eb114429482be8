"""Every model of the zoo trains one step, stays causal and exports with ONNX parity."""

import numpy as np
import pytest
import torch

from model.baselines.physics import Physics
from model.export import export
from model.features import per_second_torch
from model.networks import DVSE
from model.train import TrainConfig, train
from model.turns import TurnConfig
from model.zoo import ARCHS, build_model, model_name
from tests.model.test_train import SMALL, Windows

ALL = [
    *ARCHS,
    *(f"dvse:{k}" for k in ("lstm", "tcn", "attention")),
]


def _cfg(name: str, **kw) -> TrainConfig:
    arch, _, kind = name.partition(":")
    model = SMALL.model_copy(update={"noise": SMALL.noise.model_copy(update={"kind": kind})})
    base = dict(arch=arch, model=model if kind else SMALL, batch_size=16, epochs=1)
    return TrainConfig(**{**base, **kw})


def _inputs(b=2, t=12, rate=20, seed=0):
    g = torch.Generator().manual_seed(seed)
    raw = torch.randn(b, t, rate, 6, generator=g)
    raw[..., 2] += 9.81
    return per_second_torch(raw.double()).float(), torch.rand(b, 1, generator=g) * 20, raw


@pytest.mark.parametrize("name", ALL)
def test_trains_one_step(tmp_path, name):
    res = train(_cfg(name), Windows(32, 0), Windows(16, 1), tmp_path)
    assert np.isfinite(res.best_val)
    features, v_r, raw = _inputs()
    out = res.model(features, v_r, raw)
    assert out["dv"].shape == (2, 12) and out["v"].shape == (2, 12)


@pytest.mark.parametrize("name", ALL)
def test_causal(name):
    torch.manual_seed(0)
    model = build_model(_cfg(name)).eval()
    features, v_r, raw = _inputs()
    f2, r2 = features.clone(), raw.clone()
    f2[:, 7:] += 3.0
    r2[:, 7:] += 3.0
    with torch.no_grad():
        a, b = model(features, v_r, raw)["dv"], model(f2, v_r, r2)["dv"]
    assert torch.allclose(a[:, :7], b[:, :7], atol=1e-6)


@pytest.mark.parametrize("name", ALL)
def test_exports_with_parity(tmp_path, name):
    torch.manual_seed(0)
    model = build_model(_cfg(name))
    if getattr(model, "export_seconds", None):
        # a filter unrolled into the graph (AI-IMU: 10 s, 100 steps, 43k nodes, 90 s to
        # trace): the same graph over 2 s checks the same export, in a fifth of the time
        model.export_seconds = 2
    report = export(model, tmp_path / "m.onnx")
    assert report.max_abs_diff_random <= 1e-4


@pytest.mark.slow
def test_ai_imus_filter_exports_with_parity_over_its_whole_window(tmp_path):
    """The export a run ships: AI-IMU's 10 s (100 filter steps unrolled); float32 drift
    over the whole window stays within the parity bound."""
    torch.manual_seed(0)
    model = build_model(_cfg("aiimu"))
    assert model.export_seconds == 10
    report = export(model, tmp_path / "m.onnx")
    assert report.max_abs_diff_random <= 1e-4


def test_physics_integrates_the_forward_preintegration():
    features, v_r, _ = _inputs()
    out = Physics()(features, v_r)
    assert torch.allclose(out["v"], v_r + features[..., 37].cumsum(1))


def test_result_names_tell_variants_and_ablations_apart():
    paper = SMALL.model_copy(update={"calibrate": False})
    names = [
        model_name(_cfg("dvse")),
        model_name(_cfg("dvse", augment=False)),  # the calibrated default: no augmentation
        model_name(_cfg("dvse", augment=True)),
        model_name(_cfg("dvse:lstm")),
        model_name(_cfg("dvse", model=paper)),
        model_name(_cfg("dvse", model=paper, augment=False)),
        model_name(_cfg("dvse", model=SMALL.model_copy(update={"gnss_delay": False}))),
        model_name(_cfg("dvse", model=SMALL.model_copy(update={"recent_offset": False}))),
        model_name(_cfg("dvse", loss={"pose_prior": 2.5})),
        model_name(_cfg("dvse", model=SMALL.model_copy(update={"turns": TurnConfig(use=False)}))),
        model_name(_cfg("deeptrack")),
    ]
    assert names == [
        "dvse",
        "dvse",
        "dvse[augment]",
        "dvse[lstm]",
        "dvse[uncalibrated]",
        "dvse[uncalibrated][no_augment]",
        "dvse[gnss_on_time]",
        "dvse[flat_offset]",
        "dvse[pose_prior=2.5]",
        "dvse[no_turns]",
        "deeptrack",
    ]


@pytest.mark.parametrize("delay", [True, False])
@pytest.mark.parametrize("recent", [True, False])
def test_each_calibration_setting_has_its_alignment_kind(delay, recent):
    from model.baselines.alignment import CALIBRATED

    cfg = SMALL.model_copy(update={"gnss_delay": delay, "recent_offset": recent})
    fit = CALIBRATED[DVSE(cfg).alignment]
    assert (len(fit.delays) > 1, fit.offset_tau_s is not None) == (delay, recent)


def test_the_cli_offers_every_model_of_the_zoo():
    from flows.cli import cli

    train = cli.commands["train"]
    choice = next(p for p in train.params if p.name == "model_name").type
    assert tuple(choice.choices) == ARCHS


@pytest.mark.parametrize("arch", ["physics", "vetorch", "deeptrack", "deepvip", "aiimu"])
def test_a_calibrated_baseline_reads_dvses_calibrated_frame(arch):
    from model.zoo import build_model, model_name

    cfg = _cfg(arch, calibrated=True)
    assert build_model(cfg).alignment == "calibrated"
    assert model_name(cfg) == f"{arch}[calibrated]"
    assert build_model(_cfg(arch)).alignment != "calibrated"


def test_dvse_refuses_the_baselines_calibrated_flag():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match=r"model\.calibrate"):
        _cfg("dvse", calibrated=True)
