"""The outage protocol (docs/metrics.md): which windows are scored, what a model may see.

    trajectory: |.. min_context_s ..| context (IMU + GNSS) | outage: IMU only, h s | ...
                                     <= max_context_s       scored against GNSS / truth

Each trajectory is tiled into outage windows of ``h`` seconds (30 and 60), starting
``min_context_s + grid_offset_s`` seconds after its start, back to back; a trajectory
shorter than that plus one window gives none (counted), and a window without a GNSS speed
at its start is skipped (counted). Every window is preceded by its context: everything of
the trajectory before it, at most ``max_context_s``. A model sees the IMU of context and
outage, the GNSS of the context (speeds at the start of each context second, and at the
outage start) and nothing else: not the outage's GNSS, nothing after it. Alignments the
baselines need (PCA, world) are computed here, per window, from that same information.

:func:`rollout` streams a model over context and outage (model.streaming) and returns its
speed at the end of every outage second.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator

from model.placement import Placement
from model.progress import Count
from model.shards import Shards
from pipeline.constants import MAX_CONTEXT_S, MAX_SPEED_MPS, MIN_CONTEXT_S, OUTAGE_HORIZONS_S
from pipeline.errors import DvseError


class OutageProtocol(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    horizons: tuple[int, ...] = Field(OUTAGE_HORIZONS_S, description="outage lengths, seconds")
    min_context_s: int = Field(MIN_CONTEXT_S, ge=0, description="windows need this much context")
    max_context_s: int = Field(MAX_CONTEXT_S, ge=0, description="context a model gets, at most")
    grid_offset_s: int = Field(0, ge=0, description="shift of the window grid")
    block_s: int = Field(1, ge=1, description="seconds per streamed block (no effect)")
    clamp: bool = Field(True, description=f"speed estimates kept in [0, {MAX_SPEED_MPS:g}] m/s")

    @model_validator(mode="after")
    def _ordered(self) -> OutageProtocol:
        if self.max_context_s < self.min_context_s:
            raise ValueError(
                f"max_context_s {self.max_context_s} < min_context_s {self.min_context_s}"
            )
        return self

    def label(self) -> str:
        """How an evaluation under a non-default protocol is named (``""``: default)."""
        d = OutageProtocol()
        parts = []
        if (self.min_context_s, self.max_context_s) != (d.min_context_s, d.max_context_s):
            parts.append(f"context={self.min_context_s}-{self.max_context_s}")
        if self.grid_offset_s != d.grid_offset_s:
            parts.append(f"offset={self.grid_offset_s}")
        if self.horizons != d.horizons:
            parts.append("horizons=" + "-".join(map(str, self.horizons)))
        if not self.clamp:
            parts.append("clamp=off")
        return ";".join(parts)


@dataclass(frozen=True)
class WindowSet:
    """The outage windows of one horizon: what models see, and what scores them."""

    horizon: int
    trajectory: np.ndarray  # (N,) trajectory id
    start: np.ndarray  # (N,) first outage second
    context: np.ndarray  # (N,) context seconds before it
    features: list[np.ndarray]  # per window (context + h, 39): model inputs
    raw: list[np.ndarray] | None  # per window (context + h, rate, 6), for raw models
    speeds: list[np.ndarray]  # per window (context + 1,): GNSS of the context, v0 last
    gnss: np.ndarray  # (N, h) GNSS speed at the end of each outage second (NaN: none)
    truth: np.ndarray  # (N, h) ground truth likewise (NaN: unknown)
    true_pose_dv: np.ndarray  # (N, h) (R_v_p I) . [0, 1, 0] with the true pose (NaN: unknown)
    short_trajectories: int  # trajectories too short for one window
    no_fix: int  # windows skipped: no GNSS speed at the outage start

    @property
    def v0(self) -> np.ndarray:
        return np.asarray([s[-1] for s in self.speeds], dtype=np.float64)

    def __len__(self) -> int:
        return len(self.start)


def window_starts(n_seconds: int, horizon: int, protocol: OutageProtocol) -> range:
    """First outage seconds of a trajectory's windows (``n_seconds`` with a speed at
    their end)."""
    first = protocol.min_context_s + protocol.grid_offset_s
    return range(first, n_seconds - horizon + 1, horizon)


def outage_windows(
    shards: Shards,
    trajectories: list[str],
    horizon: int,
    protocol: OutageProtocol | None = None,
    placement: Placement | None = None,
    alignment: str | None = None,
    with_raw: bool = False,
    progress: Count | None = None,
) -> WindowSet:
    """Windows of ``horizon`` seconds. ``placement`` (model.placement) makes the raw
    samples of the trajectories it places a phone's first; ``alignment`` (model.baselines.alignment)
    then rotates each window's samples into the frame a baseline expects, from the
    window's context only; the per-second inputs are recomputed from the samples.
    ``progress(trajectories done, of all)`` after each (model.progress)."""
    from model.features import per_second

    protocol = protocol or OutageProtocol()
    out: dict[str, list] = {
        k: [] for k in ("tid", "start", "ctx", "feat", "raw", "speeds", "gnss", "truth", "pose_dv")
    }
    short = no_fix = 0
    if progress is not None:
        progress(0, len(trajectories))
    for i, tid in enumerate(trajectories, 1):
        if progress is not None and i > 1:
            progress(i - 1, len(trajectories))
        s = shards.get(tid)
        if placement is not None:
            s = placement.shard(tid, s)
        labels = np.asarray(s["labels"], dtype=np.float64)
        n = labels.shape[0] - 1  # seconds with a speed at their end
        starts = window_starts(n, horizon, protocol)
        if not starts:
            short += 1
            continue
        phone_features = s["features"]
        raw = s["raw"]
        for start in starts:
            if not np.isfinite(labels[start, 0]):
                no_fix += 1
                continue
            c = min(start, protocol.max_context_s)
            seq = slice(start - c, start + horizon)
            speeds = labels[start - c : start + 1, 0].copy()  # nothing after the start
            if alignment is not None:
                win_raw = _aligned(raw[seq], speeds, np.asarray(s["mag"][seq]), alignment, c)
                feats = per_second(win_raw)
            else:
                win_raw = raw[seq]
                feats = np.asarray(phone_features[seq])
            out["tid"].append(tid)
            out["start"].append(start)
            out["ctx"].append(c)
            out["feat"].append(np.asarray(feats, dtype=np.float32))
            if with_raw:
                out["raw"].append(np.asarray(win_raw, dtype=np.float32))
            out["speeds"].append(speeds)
            out["gnss"].append(labels[start + 1 : start + horizon + 1, 0])
            out["truth"].append(labels[start + 1 : start + horizon + 1, 2])
            out["pose_dv"].append(  # NaN where the pose is unknown (or placed)
                _true_pose_dv(
                    np.asarray(phone_features[start : start + horizon]),
                    labels[start : start + horizon, 3:6],
                )
            )
    if progress is not None and trajectories:
        progress(len(trajectories), len(trajectories))
    empty = np.zeros((0, horizon))
    return WindowSet(
        horizon=horizon,
        trajectory=np.asarray(out["tid"], dtype=object),
        start=np.asarray(out["start"], dtype=np.int64),
        context=np.asarray(out["ctx"], dtype=np.int64),
        features=out["feat"],
        raw=out["raw"] if with_raw else None,
        speeds=out["speeds"],
        gnss=np.stack(out["gnss"]) if out["gnss"] else empty,
        truth=np.stack(out["truth"]) if out["truth"] else empty,
        true_pose_dv=np.stack(out["pose_dv"]) if out["pose_dv"] else empty,
        short_trajectories=short,
        no_fix=no_fix,
    )


def _aligned(raw, speeds, mag, kind: str, context: int) -> np.ndarray:
    """A window's samples in the frame of alignment ``kind``, found from its context."""
    from model.baselines.alignment import align_raw

    try:
        return align_raw(np.asarray(raw, dtype=np.float64), speeds, mag, kind, init_s=context)
    except ValueError as exc:
        raise DvseError(
            f"{kind} alignment of a window with {context} s of context: {exc} "
            "(give the protocol more context: --min-context)"
        ) from None


POSE_MOVED_DEG = 5.0  # a turn inside an outage that the context's calibration cannot know


def true_forward_turn(q_vec: np.ndarray) -> float:
    """Degrees, at most, between the simulator's true forward axis (phone coordinates) in
    each second of ``q_vec`` ``(h, 3)`` (true pose, quaternion vector part) and in the
    first: how far the phone turned in the car (a slip, a handling); NaN where the pose is
    unknown (real recordings)."""
    from pipeline.rotations import quat_vector_to_matrix

    q_vec = np.asarray(q_vec, dtype=np.float64)
    if not len(q_vec) or not np.isfinite(q_vec).all():
        return float("nan")
    forward = quat_vector_to_matrix(q_vec)[:, 1]
    return float(np.degrees(np.arccos(np.clip(forward @ forward[0], -1.0, 1.0))).max())


def _true_pose_dv(features: np.ndarray, q_vec: np.ndarray) -> np.ndarray:
    """``(R_v_p I_k) . [0, 1, 0]`` per second with the simulator's true pose ``(h, 3)``
    (quaternion vector part, ``w >= 0``); NaN where the pose is unknown."""
    from model.features import PREINT
    from pipeline.rotations import quat_vector_to_matrix

    if not np.isfinite(q_vec).all():
        return np.full(len(q_vec), np.nan)
    R = quat_vector_to_matrix(q_vec)  # (h, 3, 3)
    return np.einsum("hj,hj->h", R[:, 1, :], features[:, PREINT].astype(np.float64))


def rollout(
    model: torch.nn.Module,
    w: WindowSet,
    protocol: OutageProtocol | None = None,
    batch: int = 128,
    with_sd: bool = False,
    progress: Count | None = None,
):
    """The model's speed ``(N, h)`` at the end of every outage second, streamed from the
    start of each window's context (windows of one context length run as a batch); with
    ``with_sd`` also the standard deviation it reports for each (NaN: none).
    ``progress(windows done, N)`` as the seconds of each batch stream (model.progress: a
    batch counts as far as its seconds are streamed)."""
    from model.streaming import stream

    protocol = protocol or OutageProtocol()
    out = np.full((len(w), w.horizon), np.nan)
    sds = np.full((len(w), w.horizon), np.nan)
    model.eval()
    done = 0
    if progress is not None:
        progress(0, len(w))
    for c in np.unique(w.context):
        idx = np.flatnonzero(w.context == c)
        for part in np.array_split(idx, max(1, -(-len(idx) // batch))):
            seconds = None if progress is None else _batch(progress, done, len(part), len(w))
            raw = None
            if w.raw is not None:
                raw = torch.from_numpy(np.stack([w.raw[i] for i in part]))
            v = stream(
                model,
                torch.from_numpy(np.stack([w.features[i] for i in part])),
                torch.from_numpy(np.stack([w.speeds[i] for i in part])),
                int(c),
                raw=raw,
                block_s=protocol.block_s,
                clamp=protocol.clamp,
                with_sd=True,
                progress=seconds,
            )
            out[part], sds[part] = v[0].numpy(), v[1].numpy()
            done += len(part)
    return (out, sds) if with_sd else out


def _batch(progress: Count, before: int, n: int, total: int) -> Count:
    """``progress`` of windows as a batch of ``n`` of them, after ``before``, streams its
    seconds."""
    return lambda t, t_all: progress(before + n * t // max(t_all, 1), total)
