"""ONNX export of DVSE, checked against PyTorch with ONNX Runtime.

The exported graph takes **per-second inputs**: ``features`` float32 ``(batch, seconds,
39)`` (model.features: 18 accelerometer and 18 gyroscope statistics, then the 3
pre-integrated accelerations) and ``v_r`` float32 ``(batch, 1)``; it returns ``dv`` and
``v`` float32 ``(batch, seconds)``. ``seconds`` is dynamic. On a phone the statistics are
computed per second from the IMU (cheap) and the graph runs once per second or per window.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from model.networks import DVSE, n_parameters
from pipeline import atomic


class _Wrapper(torch.nn.Module):
    def __init__(self, model: DVSE) -> None:
        super().__init__()
        self.model = model

    def forward(self, features: torch.Tensor, v_r: torch.Tensor):
        out = self.model(features, v_r)
        return out["dv"], out["v"]


@dataclass
class ExportReport:
    path: str
    parameters: int
    file_bytes: int
    max_abs_diff_random: float
    max_abs_diff_real: float | None
    latency_ms_per_window: float  # ONNX Runtime, CPU, one 10 s window
    opset: int


def export(
    model: DVSE,
    path: Path,
    real: np.ndarray | None = None,
    real_v_r: np.ndarray | None = None,
    opset: int = 17,
) -> ExportReport:
    """Write ``path`` and check it: random inputs, and ``real`` per-second inputs if given."""
    import onnxruntime as ort

    model = model.eval()
    wrapper = _Wrapper(model)
    example = (torch.randn(2, 10, 39), torch.rand(2, 1) * 20)
    with atomic.file(path) as tmp, warnings.catch_warnings():
        # the tracer's notes on GRU and slicing are about other graphs than this one:
        # parity is checked below, on several batch sizes and lengths
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", UserWarning)
        torch.onnx.export(
            wrapper,
            example,
            str(tmp),
            input_names=["features", "v_r"],
            output_names=["dv", "v"],
            opset_version=opset,
            dynamo=False,
            dynamic_axes={
                "features": {0: "batch", 1: "seconds"},
                "v_r": {0: "batch"},
                "dv": {0: "batch", 1: "seconds"},
                "v": {0: "batch", 1: "seconds"},
            },
        )
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])

    def diff(features: np.ndarray, v_r: np.ndarray) -> float:
        f, v = torch.from_numpy(features), torch.from_numpy(v_r)
        with torch.no_grad():
            dv_t, v_t = wrapper(f, v)
        dv_o, v_o = session.run(None, {"features": features, "v_r": v_r})
        return float(max(np.abs(dv_o - dv_t.numpy()).max(), np.abs(v_o - v_t.numpy()).max()))

    rng = np.random.default_rng(0)
    rand_f = rng.normal(0, 1, (4, 30, 39)).astype(np.float32)
    rand_v = rng.uniform(0, 30, (4, 1)).astype(np.float32)
    d_random = diff(rand_f, rand_v)
    d_real = (
        diff(real.astype(np.float32), real_v_r.astype(np.float32)) if real is not None else None
    )
    one = {"features": rand_f[:1, :10], "v_r": rand_v[:1]}
    for _ in range(5):
        session.run(None, one)
    t0 = time.perf_counter()
    n = 200
    for _ in range(n):
        session.run(None, one)
    latency = (time.perf_counter() - t0) / n * 1e3
    return ExportReport(
        str(path), n_parameters(model), path.stat().st_size, d_random, d_real, latency, opset
    )


def report_dict(report: ExportReport) -> dict:
    return asdict(report)
