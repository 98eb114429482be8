"""ONNX export of DVSE (and of every model of model.zoo), checked against PyTorch with
ONNX Runtime.

The exported graph takes **per-second inputs**: ``features`` float32 ``(batch, seconds,
39)`` (model.features: 18 accelerometer and 18 gyroscope statistics, then the 3
pre-integrated accelerations) and ``v_r`` float32 ``(batch, 1)``; it returns ``dv`` and
``v`` float32 ``(batch, seconds)``. ``seconds`` is dynamic. On a phone the statistics are
computed per second from the IMU (cheap) and the graph runs once per second or per window.
Models that read raw samples (VeTorch) take a third input ``raw`` float32 ``(batch,
seconds, rate, 6)``; the aligned baselines expect their inputs already in the PCA frame.
A model whose forward unrolls a Python loop over time (AI-IMU's filter) sets
``export_seconds``: its graph has that many seconds, fixed (one training window).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model.networks import n_parameters
from model.progress import Progress
from pipeline import atomic
from pipeline.constants import RATE


class _Wrapper(torch.nn.Module):
    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, features: torch.Tensor, v_r: torch.Tensor, raw=None):
        out = self.model(features, v_r, raw)
        return out["dv"], out["v"]


def _inputs(rng: np.random.Generator, batch: int, seconds: int, raw: bool) -> dict:
    out = {
        "features": rng.normal(0, 1, (batch, seconds, 39)).astype(np.float32),
        "v_r": rng.uniform(0, 30, (batch, 1)).astype(np.float32),
    }
    if raw:
        out["raw"] = rng.normal(0, 1, (batch, seconds, RATE, 6)).astype(np.float32)
    return out


def example_inputs(path: Path, seconds: int = 10) -> tuple[dict, dict]:
    """An input example of the exported model at ``path`` (one window of ``seconds``, the
    inputs its graph reads) and its outputs, by ONNX Runtime on the CPU: what a logged
    model's signature and input example are made of."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = {i.name for i in session.get_inputs()}
    inputs = _inputs(np.random.default_rng(0), 1, seconds, "raw" in names)
    inputs = {k: v for k, v in inputs.items() if k in names}
    outputs = session.run(None, inputs)
    return inputs, {o.name: v for o, v in zip(session.get_outputs(), outputs, strict=True)}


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
    model: torch.nn.Module,
    path: Path,
    real: np.ndarray | None = None,
    real_v_r: np.ndarray | None = None,
    opset: int = 17,
    real_raw: np.ndarray | None = None,
    progress: Progress | None = None,
) -> ExportReport:
    """Write ``path`` and check it: random inputs, and ``real`` per-second inputs if given
    (with ``real_raw`` for a model that reads raw samples). ``progress``
    (model.progress): the export, the check (per window: 4 random, then ``real``'s) and
    the latency."""
    import onnxruntime as ort

    tick = progress or (lambda stage, done, total: None)
    tick("ONNX export", 0, 1)
    model = model.eval()
    wrapper = _Wrapper(model)
    uses_raw = bool(getattr(model, "uses_raw", False))
    names = ["features", "v_r", *(["raw"] if uses_raw else [])]
    rng = np.random.default_rng(0)
    fixed = getattr(model, "export_seconds", None)  # the graph's seconds, where fixed
    example = tuple(torch.from_numpy(v) for v in _inputs(rng, 2, fixed or 10, uses_raw).values())
    time_axis = {} if fixed else {1: "seconds"}
    axes = {"features": {0: "batch", **time_axis}, "v_r": {0: "batch"}}
    if uses_raw:
        axes["raw"] = {0: "batch", **time_axis}
    with atomic.file(path) as tmp, warnings.catch_warnings():
        # the tracer's notes on GRU and slicing are about other graphs than this one:
        # parity is checked below, on several batch sizes and lengths
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", UserWarning)
        torch.onnx.export(
            wrapper,
            example,
            str(tmp),
            input_names=names,
            output_names=["dv", "v"],
            opset_version=opset,
            dynamo=False,
            dynamic_axes={
                **axes,
                "dv": {0: "batch", **time_axis},
                "v": {0: "batch", **time_axis},
            },
        )
    tick("ONNX export", 1, 1)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    graph_inputs = {i.name for i in session.get_inputs()}  # an input the graph ignores is pruned

    def diff(inputs: dict) -> float:
        with torch.no_grad():
            dv_t, v_t = wrapper(*(torch.from_numpy(v) for v in inputs.values()))
        feed = {k: v for k, v in inputs.items() if k in graph_inputs}
        dv_o, v_o = session.run(None, feed)
        return float(max(np.abs(dv_o - dv_t.numpy()).max(), np.abs(v_o - v_t.numpy()).max()))

    checked = 4 + (0 if real is None else real.shape[0])
    tick("ONNX vs PyTorch: window", 0, checked)
    d_random = diff(_inputs(rng, 4, fixed or 30, uses_raw))
    tick("ONNX vs PyTorch: window", 4, checked)
    d_real = None
    if real is not None:
        n = fixed or real.shape[1]
        inputs = {"features": real[:, :n].astype(np.float32), "v_r": real_v_r.astype(np.float32)}
        if uses_raw:
            inputs["raw"] = real_raw[:, :n].astype(np.float32)
        d_real = diff(inputs)
        tick("ONNX vs PyTorch: window", checked, checked)
    one = {k: v for k, v in _inputs(rng, 1, fixed or 10, uses_raw).items() if k in graph_inputs}
    tick("ONNX latency", 0, 1)  # not inside the timed runs
    for _ in range(5):
        session.run(None, one)
    t0 = time.perf_counter()
    n = 200
    for _ in range(n):
        session.run(None, one)
    latency = (time.perf_counter() - t0) / n * 1e3
    tick("ONNX latency", 1, 1)
    return ExportReport(
        str(path), n_parameters(model), path.stat().st_size, d_random, d_real, latency, opset
    )


_PEAK_SCRIPT = """
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort


def hwm():
    text = Path("/proc/self/status").read_text()
    return int(text.split("VmHWM:")[1].split()[0]) / 1024


before = hwm()
opts = ort.SessionOptions()
opts.intra_op_num_threads = 1
session = ort.InferenceSession(sys.argv[1], opts, providers=["CPUExecutionProvider"])
feed = {}
for i in session.get_inputs():
    shape = [1 if d == "batch" else 10 if not isinstance(d, int) else d for d in i.shape]
    feed[i.name] = np.zeros(shape, np.float32)
for _ in range(10):
    session.run(None, feed)
print(hwm() - before)
"""


def peak_memory_mb(path: Path) -> float | None:
    """Peak resident memory that loading and running the ONNX model adds (MiB), measured
    in a fresh process after importing ONNX Runtime (its own footprint excluded); one
    10 s window, batch 1. ``None`` where ``/proc`` is missing (not Linux)."""
    import subprocess
    import sys

    if not Path("/proc/self/status").exists():
        return None
    out = subprocess.run(
        [sys.executable, "-c", _PEAK_SCRIPT, str(path)],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    return float(out.stdout.strip().splitlines()[-1])
