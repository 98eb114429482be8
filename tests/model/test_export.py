"""ONNX parity with PyTorch (max abs difference <= 1e-4), on random and real-like inputs."""

import numpy as np
import onnx

from model.export import export
from model.features import per_second
from model.networks import DVSE, DVSEConfig


def test_onnx_matches_pytorch(tmp_path):
    model = DVSE()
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
        report = export(DVSE(cfg), tmp_path / "m.onnx")
        assert report.max_abs_diff_random <= 1e-4
