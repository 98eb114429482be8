"""Streaming: every model runs as it would in a car, second by second, carrying its state.

A model of model.zoo streams through two methods:

* ``encode(state, block) -> (state, enc)``: the part that does not depend on the speed
  fed back, over a :class:`Block` of consecutive seconds, carrying ``state`` (recurrent
  states, causal-convolution histories, a filter) from the block before (``None`` at the
  start of a stream);
* ``decode(enc, j, v) -> dv``: second ``j`` of the block's speed change, given ``v``, the
  speed at that second's start (DVSE's noise head reads it as ``V_r``; for the other
  models it is ``enc[:, j]``);
* optionally ``report(enc, j, v) -> (speed, sd)``: the speed to report at the end of
  second ``j`` given ``v``, the integration's speed there, and its standard deviation
  (DVSE weighs its integration against holding the last GNSS speed: model.uncertainty);
  the integration, not the report, is what is fed back. Without it the report is ``v``
  and its deviation unknown (NaN).

:func:`stream` runs a model over context and outage (docs/metrics.md): in the context the
speed fed back is GNSS where it is known, in the outage the model's own estimate, clamped.
Because state is carried, the result does not depend on how the stream is cut into blocks
(tests: blocks of 1, 7 or all seconds, shifted by 3 s, give the same speeds), and a
model's output at second ``t`` depends on inputs up to ``t`` only.

``stream_sequential`` is the state-carrying twin of ``nn.Sequential``: modules with a
``stream(x, state) -> (y, state)`` method carry their state, the others are applied.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from itertools import pairwise

import torch
from torch import nn

from pipeline.constants import MAX_SPEED_MPS

MAX_SPEED = MAX_SPEED_MPS  # m/s: every speed estimate is clamped to [0, MAX_SPEED]


@dataclass(frozen=True)
class Block:
    """Consecutive seconds of one batch of streams."""

    features: torch.Tensor  # (B, T, 39) model.features
    raw: torch.Tensor | None = None  # (B, T, rate, 6) resampled samples, for raw models
    gnss: torch.Tensor | None = None  # (B, T) GNSS speed at each second's end; NaN: none
    v_start: torch.Tensor | None = None  # (B,) speed at the stream's start (first block)


def stream_sequential(seq: nn.Sequential, x: torch.Tensor, state: list | None):
    """``seq(x)``, carrying the state of every module that streams."""
    state = [None] * len(seq) if state is None else state
    new = []
    for module, s in zip(seq, state, strict=True):
        if hasattr(module, "stream"):
            x, s = module.stream(x, s)
        else:
            x = module(x)
        new.append(s)
    return x, new


def integrate(dv: torch.Tensor, v_r: torch.Tensor) -> torch.Tensor:
    """``v_t = V_r + sum_{s <= t} dv_s``: per-second speeds ``(B, T)`` of every model."""
    return v_r.reshape(-1, 1) + dv.cumsum(dim=1)


class Integrated:
    """Mixin for models whose speed change does not depend on the speed fed back:
    ``encode`` gives ``dv`` itself, and ``forward`` is one stream from a fresh state."""

    def decode(self, enc: torch.Tensor, j: int, v: torch.Tensor) -> torch.Tensor:
        return enc[:, j]

    def forward(self, features: torch.Tensor, v_r: torch.Tensor, raw=None) -> dict:
        _, dv = self.encode(None, Block(features, raw, None, v_r.reshape(-1)))
        return {"dv": dv, "v": integrate(dv, v_r)}


def stream(
    model: nn.Module,
    features: torch.Tensor,
    speeds: torch.Tensor,
    n_context: int,
    raw: torch.Tensor | None = None,
    block_s: int = 1,
    first_block_s: int | None = None,
    clamp: bool = True,
    with_sd: bool = False,
    progress: Callable[[int, int], None] | None = None,
):
    """Speeds ``(B, T - n_context)`` at the end of every outage second (with
    ``with_sd``, and their standard deviations likewise: the model's ``report``);
    ``progress(seconds done, T)`` after each block (model.progress).

    ``features`` (and ``raw``) cover ``T`` seconds: ``n_context`` of context, then the
    outage. ``speeds`` ``(B, n_context + 1)``: GNSS at the start of each context second
    and at the outage start (NaN where unknown; the last must be known): nothing of the
    outage's GNSS. Where the first is unknown the stream starts from 0 m/s until a fix.
    Blocks are ``block_s`` seconds (the first ``first_block_s``)."""
    b, t_all = features.shape[:2]
    if speeds.shape != (b, n_context + 1):
        raise ValueError(f"speeds {tuple(speeds.shape)}: expected ({b}, {n_context + 1})")
    gnss, v = context_gnss(speeds, t_all)
    out, sds = [], []
    report = getattr(model, "report", None)
    state = None
    bounds = _blocks(t_all, block_s, first_block_s)
    with torch.no_grad():
        for b0, b1 in bounds:
            block = Block(
                features[:, b0:b1],
                None if raw is None else raw[:, b0:b1],
                gnss[:, b0:b1],
                v if state is None else None,
            )
            state, enc = model.encode(state, block)
            for j in range(b1 - b0):
                t = b0 + j
                nxt = v + model.decode(enc, j, v)
                if t < n_context:  # the context: GNSS where it is known
                    nxt = torch.where(torch.isfinite(gnss[:, t]), gnss[:, t], nxt)
                if clamp:
                    nxt = nxt.clamp(0.0, MAX_SPEED)
                v = nxt
                if t < n_context:
                    continue
                speed, sd = (
                    (v, torch.full_like(v, float("nan"))) if report is None else report(enc, j, v)
                )
                out.append(speed.clamp(0.0, MAX_SPEED) if clamp else speed)
                sds.append(sd)
            if progress is not None:
                progress(b1, t_all)
    speeds_out = torch.stack(out, dim=1) if out else torch.zeros(b, 0)
    if not with_sd:
        return speeds_out
    return speeds_out, torch.stack(sds, dim=1) if sds else torch.zeros(b, 0)


def context_gnss(speeds: torch.Tensor, t_all: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A context's speeds ``(B, c + 1)`` (at the start of each context second and at the
    outage start) as the stream reads them: the GNSS speed at the end of each of ``t_all``
    seconds ``(B, t_all)`` (NaN after the context, and where unknown) and the speed the
    stream starts from ``(B,)`` (0 where unknown: the first fix sets it)."""
    speeds = speeds.to(torch.float32)
    gnss = torch.full((speeds.shape[0], t_all), float("nan"))
    gnss[:, : speeds.shape[1] - 1] = speeds[:, 1:]
    return gnss, torch.nan_to_num(speeds[:, 0], nan=0.0)


def _blocks(n: int, block_s: int, first: int | None) -> list[tuple[int, int]]:
    if block_s < 1:
        raise ValueError(f"block_s {block_s}: expected at least 1 second")
    edges = [0]
    if first:
        edges.append(min(first, n))
    while edges[-1] < n:
        edges.append(min(edges[-1] + block_s, n))
    return [(a, b) for a, b in pairwise(edges) if b > a]
