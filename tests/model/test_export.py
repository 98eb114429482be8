"""ONNX parity with PyTorch (max abs difference <= 1e-4), on random and real-like inputs."""

import numpy as np
import onnx
import pytest
import torch

from model.export import export
from model.export_step import export_step
from model.features import per_second
from model.networks import DVSE, DVSEConfig, NoiseNetConfig
from model.streaming import stream
from model.turns import TurnConfig
from pipeline.errors import DvseError
from tests.model.test_turns import _turning


def _perturbed(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Weights away from DVSE's residual start (R = I, N = 0), where a graph that
    dropped a network would still match."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.05)
    return model


def _phone(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    raw = rng.normal(0, 0.3, (n, 50, 6))
    raw[..., 2] += 9.81  # a phone lying flat, gently shaken
    return per_second(raw)


def test_onnx_matches_pytorch(tmp_path):
    model = _perturbed(DVSE())
    rng = np.random.default_rng(1)
    raw = rng.normal(0, 0.3, (40, 50, 6))
    raw[..., 2] += 9.81  # a phone lying flat, gently shaken
    real = per_second(raw)[None]
    report = export(model, tmp_path / "dvse.onnx", real, np.array([[12.0]], np.float32))
    assert report.max_abs_diff_random <= 1e-4 and report.max_abs_diff_real <= 1e-4
    assert report.parameters > 0 and report.file_bytes > 4 * report.parameters * 0.9
    assert report.latency_ms_per_window > 0
    graph = onnx.load(tmp_path / "dvse.onnx")
    onnx.checker.check_model(graph)
    assert [i.name for i in graph.graph.input] == ["features", "v_r"]


def test_ablations_export_too(tmp_path):
    for cfg in (DVSEConfig(use_noise=False), DVSEConfig(use_mtn=False)):
        report = export(_perturbed(DVSE(cfg)), tmp_path / "m.onnx")
        assert report.max_abs_diff_random <= 1e-4


@pytest.mark.parametrize("kind", ["gru", "lstm", "tcn"])
def test_the_streaming_step_matches_pytorch_over_a_trajectory(tmp_path, kind):
    """The step graph (one second and the state in, dv and the state out), run closed loop
    over 200 s, gives the speeds of model.streaming.stream within 1e-4 m/s."""
    model = _perturbed(DVSE(DVSEConfig(noise=NoiseNetConfig(kind=kind))))
    report = export_step(model, tmp_path / "step.onnx", _phone(200), 12.0)
    assert report.seconds_checked == 200 and report.max_abs_diff_speed <= 1e-4
    assert report.state_tensors > 0 and report.latency_ms_per_second > 0
    graph = onnx.load(tmp_path / "step.onnx")
    onnx.checker.check_model(graph)
    names = [i.name for i in graph.graph.input]
    assert names[:4] == ["features", "v", "first", "gnss"] and names[4] == "state_0"


def test_the_step_carries_the_turn_observer_through_a_context(tmp_path):
    """With GNSS in the trajectory's first 100 s, the turn observer calibrates there and
    fuses in the outage after it: the graph gives the stream's speeds, which the observer
    changed."""
    feats = _turning(200, bias=0.1)
    context = np.full(101, 10.0)
    torch.manual_seed(0)
    model = _perturbed(DVSE())
    report = export_step(model, tmp_path / "step.onnx", feats, context)
    assert report.seconds_checked == 200 and report.max_abs_diff_speed <= 1e-4
    off = DVSE(model.cfg.model_copy(update={"turns": TurnConfig(use=False)}))
    off.load_state_dict(model.state_dict())
    args = (torch.from_numpy(feats)[None], torch.from_numpy(context.astype(np.float32))[None], 100)
    assert (stream(off.eval(), *args) - stream(model.eval(), *args)).abs().max() > 0.1


def test_a_state_that_grows_has_no_step(tmp_path):
    model = DVSE(DVSEConfig(noise=NoiseNetConfig(kind="attention")))
    with pytest.raises(DvseError, match="grows"):
        export_step(model, tmp_path / "step.onnx", _phone(20), 12.0)


def test_the_export_and_its_checks_report_their_progress(tmp_path):
    """Each stage: the export, the check against PyTorch per window (4 random, then the
    real one), the latency; the step's export and its closed loop per second on ONNX
    Runtime and on PyTorch. Before, nothing was reported until the end."""
    from model.networks import MTNConfig
    from tests.conftest import ProgressLog

    small = DVSEConfig(noise=NoiseNetConfig(embed=8, gru_hidden=(8,)), mtn=MTNConfig(channels=8))
    model = _perturbed(DVSE(small))
    log = ProgressLog()
    export(
        model, tmp_path / "m.onnx", _phone(20)[None], np.array([[12.0]], np.float32), progress=log
    )
    export_step(model, tmp_path / "step.onnx", _phone(30), 12.0, progress=log)
    assert log.stages() == [
        "ONNX export",
        "ONNX vs PyTorch: window",
        "ONNX latency",
        "step export",
        "step closed loop on ONNX Runtime: second",
        "step closed loop on PyTorch: second",
    ]
    assert [(d, t) for s, d, t in log.calls if s == "ONNX vs PyTorch: window"] == [
        (0, 5),
        (4, 5),
        (5, 5),
    ]
    onnx_seconds = [d for s, d, _ in log.calls if s.endswith("ONNX Runtime: second")]
    assert onnx_seconds == list(range(31))
    assert [d for s, d, _ in log.calls if s.endswith("PyTorch: second")] == list(range(1, 31))
