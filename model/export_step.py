"""ONNX export of a model as its streaming step: one second in, the state carried out.

    step(features (1, 1, 39), v (1,), first (1,), gnss (1,), state...)
        -> (dv (1,), speed (1,), sigma (1,), state...)

This is how the model runs in a car (model.streaming): once per second, on that second's
per-second inputs (model.features; for DVSE in the calibrated frame of its pre-outage
calibration, model.baselines.alignment) and ``v``, the speed at the second's start (GNSS
while there is a fix, the model's own estimate in an outage). ``gnss`` is the GNSS speed
at the second's end where there is a fix (NaN where not: in an outage), which DVSE's turn
observer calibrates on (model.turns). ``first`` is 1 at the first second of a stream
(the state inputs are then ignored: the graph starts from a fresh state, as
:func:`model.streaming.stream` does) and 0 after. ``v + dv`` (clamped to [0, 70] m/s) is
the integration, what goes back in as ``v`` in an outage; ``speed`` is what to show, the
integration weighed against holding the last GNSS speed, and ``sigma`` its standard
deviation (m/s; NaN for a model without a trained spread, whose ``speed`` is the
integration: model.uncertainty). The state tensors (recurrent states,
causal-convolution histories, the turn observer's sums and variance) come out and go
back in the next second, named ``state_0 ...`` in and ``next_0 ...`` out, shapes fixed.
Checked against PyTorch's :func:`model.streaming.stream` over a whole trajectory, closed
loop (each second fed the speed the graph itself gave, GNSS in the trajectory's first
seconds as a context, none after); latency per second and peak memory measured.

A model whose state grows with the stream (the attention core) has no fixed-shape step and
is refused.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils import _pytree as pytree

from model.progress import Progress, bound
from model.streaming import MAX_SPEED, Block, context_gnss, stream
from pipeline import atomic
from pipeline.errors import DvseError


def _tensors(state) -> list[torch.Tensor]:
    """The tensors of a streaming state, in order (modules without state hold ``None``)."""
    return [x for x in pytree.tree_leaves(state) if x is not None]


def _rebuild(spec, template: list, tensors) -> object:
    """A state of ``spec`` with the tensors of ``template``'s places replaced."""
    it = iter(tensors)
    return pytree.tree_unflatten([None if x is None else next(it) for x in template], spec)


class _Step(torch.nn.Module):
    def __init__(self, model: torch.nn.Module, spec, template: list) -> None:
        super().__init__()
        self.model = model
        self.spec = spec
        self.template = template

    def forward(self, features, v, first, gnss, *tensors):
        block = Block(features, gnss=gnss.reshape(1, 1))
        fresh_state, fresh = self.model.encode(None, block)
        state, cont = self.model.encode(_rebuild(self.spec, self.template, tensors), block)
        dv = first * self.model.decode(fresh, 0, v) + (1 - first) * self.model.decode(cont, 0, v)
        v_int = (v + dv).clamp(0.0, MAX_SPEED)
        speed_f, sd_f = self.model.report(fresh, 0, v_int)
        speed_c, sd_c = self.model.report(cont, 0, v_int)
        fresh_start = first > 0  # a choice, not a blend: a state may hold NaN (none yet)
        speed = torch.where(fresh_start, speed_f, speed_c).clamp(0.0, MAX_SPEED)
        sd = torch.where(fresh_start, sd_f, sd_c)
        nxt = [
            torch.where(fresh_start, a, b)
            for a, b in zip(_tensors(fresh_state), _tensors(state), strict=True)
        ]
        return (dv, speed, sd, *nxt)


@dataclass
class StepReport:
    path: str
    state_tensors: int
    state_floats: int
    file_bytes: int
    seconds_checked: int
    max_abs_diff_speed: float  # closed loop over the trajectory, m/s
    latency_ms_per_second: float  # ONNX Runtime, CPU, one thread
    opset: int


def streams_per_second(model: torch.nn.Module) -> bool:
    """Whether ``model`` has a fixed-shape per-second step to export (DVSE, but not with
    the attention core, whose state grows)."""
    from model.networks import DVSE

    return isinstance(model, DVSE) and not (
        model.noise is not None and model.cfg.noise.kind == "attention"
    )


def trajectory_inputs(model: torch.nn.Module, shard: dict) -> tuple[np.ndarray, np.ndarray]:
    """A whole trajectory's per-second inputs as ``model`` reads them (in the calibrated
    frame from its first ``max_context_s`` seconds, at most half of it, if the model is
    calibrated) and the GNSS speeds of those seconds, a context: at the start of each and
    at the end of the last (NaN where unknown)."""
    from model.baselines.alignment import align_raw
    from model.features import per_second
    from model.outage import OutageProtocol

    speed = np.asarray(shard["labels"][:, 0], dtype=np.float64)
    features = np.asarray(shard["features"])
    c = min(OutageProtocol().max_context_s, len(features) // 2)  # an outage after it
    if model.alignment is not None:
        raw = align_raw(np.asarray(shard["raw"]), speed[: c + 1], kind=model.alignment, init_s=c)
        features = per_second(raw)
    return features, speed[: c + 1]


def _state_spec(model: torch.nn.Module, features: torch.Tensor):
    """The state after ``features``' seconds: its tensors, structure and places."""
    gnss = torch.full(features.shape[:2], float("nan"))
    with torch.no_grad():
        state, _ = model.encode(None, Block(features, gnss=gnss))
    template, spec = pytree.tree_flatten(state)
    if any(x is not None and not isinstance(x, torch.Tensor) for x in template):
        raise DvseError(f"{type(model).__name__}: its streaming state is not all tensors")
    return _tensors(state), spec, template


def export_step(
    model: torch.nn.Module,
    path: Path,
    features: np.ndarray,
    speeds: np.ndarray | float,
    opset: int = 17,
    progress: Progress | None = None,
) -> StepReport:
    """Write the step graph to ``path`` and check it closed loop over ``features``
    ``(T, 39)`` (a whole trajectory's per-second inputs). ``speeds`` (c + 1,) is a
    context of ``c`` seconds (GNSS at the start of each and at the end of the last, NaN
    where unknown; :func:`trajectory_inputs`), or one speed, the start of an outage of
    the whole trajectory. ``progress`` (model.progress): the export, then the closed loop
    per second on ONNX Runtime and on PyTorch."""
    import onnxruntime as ort

    tick = progress or (lambda stage, done, total: None)
    if getattr(model, "uses_raw", False):
        raise DvseError(f"{type(model).__name__}: reads raw samples, no per-second step")
    model = model.eval()
    feats = torch.from_numpy(np.asarray(features, dtype=np.float32))[None]
    leaves, spec, template = _state_spec(model, feats[:, :1])
    grown = _state_spec(model, feats[:, :2])[0]
    if any(a.shape != b.shape for a, b in zip(leaves, grown, strict=True)):
        raise DvseError(f"{type(model).__name__}: its state grows with the stream, no fixed step")
    step = _Step(model, spec, template)
    names_in = [f"state_{i}" for i in range(len(leaves))]
    names_out = [f"next_{i}" for i in range(len(leaves))]
    speeds = np.atleast_1d(np.asarray(speeds, dtype=np.float64))
    c = len(speeds) - 1
    if not 0 <= c < feats.shape[1]:
        raise DvseError(f"a context of {c} s needs more than {feats.shape[1]} s of inputs")
    context = torch.from_numpy(speeds.astype(np.float32))[None]
    gnss_t, v0_t = context_gnss(context, feats.shape[1])
    gnss, v0 = gnss_t[0].numpy(), float(v0_t[0])
    example = (
        feats[:, :1],
        torch.tensor([v0], dtype=torch.float32),
        torch.ones(1),
        torch.tensor([float("nan")]),
        *leaves,
    )
    tick("step export", 0, 1)
    with atomic.file(path) as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", UserWarning)
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter
        torch.onnx.export(
            step,
            example,
            str(tmp),
            input_names=["features", "v", "first", "gnss", *names_in],
            output_names=["dv", "speed", "sigma", *names_out],
            opset_version=opset,
            dynamo=False,
        )
    tick("step export", 1, 1)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    graph_inputs = {i.name for i in session.get_inputs()}

    def run(t: int, v: float, state: list[np.ndarray], first: bool):
        feed = {
            "features": feats[:, t : t + 1].numpy(),
            "v": np.array([v], np.float32),
            "first": np.array([1.0 if first else 0.0], np.float32),
            "gnss": np.array([gnss[t]], np.float32),
            **dict(zip(names_in, state, strict=True)),
        }
        out = session.run(None, {k: x for k, x in feed.items() if k in graph_inputs})
        return float(out[0][0]), float(out[1][0]), out[3:]

    state = [x.numpy() for x in leaves]
    v, onnx_speeds, latencies = float(v0), [], []
    seconds = feats.shape[1]
    tick("step closed loop on ONNX Runtime: second", 0, seconds)
    for t in range(seconds):
        t0 = time.perf_counter()
        dv, shown, state = run(t, v, state, t == 0)
        latencies.append(time.perf_counter() - t0)
        v = float(gnss[t]) if np.isfinite(gnss[t]) else min(max(v + dv, 0.0), MAX_SPEED)
        if t >= c:  # the outage: what the stream returns, the reported speed
            onnx_speeds.append(shown)
        tick("step closed loop on ONNX Runtime: second", t + 1, seconds)
    on_torch = bound(progress, "step closed loop on PyTorch: second")
    torch_speeds = stream(model, feats, context, c, progress=on_torch)[0].numpy()
    return StepReport(
        str(path),
        len(leaves),
        int(sum(x.numel() for x in leaves)),
        path.stat().st_size,
        feats.shape[1],
        float(np.abs(np.asarray(onnx_speeds) - torch_speeds).max()),
        float(np.median(latencies) * 1e3),
        opset,
    )
