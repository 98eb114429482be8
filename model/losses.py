"""The DVSE loss (paper, section 6): SmoothL1 on dv and on the cumulative velocity, with
loss matching for the GNSS delay.

    L = lam * SmoothL1(dv_hat, dv) + (1 - lam) * SmoothL1(cumsum dv_hat, cumsum dv)
    matched: min(L(x[1:n], y[1:n]), L(x[1:n-1], y[2:n]))

(1-based: the aligned term covers every second, so no output goes unsupervised; the
shifted one pairs each output with the label one second later.)

The minimum is taken per window (each window comes from one trip, with its own delay);
``reduction="batch"`` takes it over the batch means instead, as a literal reading of the
paper's formula.

Who matches (``matching``): the paper's DVSE and the baselines, trained on GNSS labels
that may be late, by default; the calibrated DVSE does not (model.train.TrainConfig): its
pre-outage calibration fits the GNSS delay, its outage starts from the GNSS speed of the
outage start, as late as the labels, and it is scored against GNSS, so a speed change as
late as the labels is what it should output; choosing per window the shift that fits best
let it learn either (docs/dvse.md: with the matching it was worse on KITTI and the phones).

With ``pose_prior`` (default 0, docs/dvse.md) the loss adds that weight times the MTN's
mean ``3 - tr R`` over the batch: the calibrated frame as the prior of a phone that holds
its pose but for rare slips.
"""

from __future__ import annotations

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch.nn import functional as F


class LossConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    lam: float = Field(0.7, ge=0, le=1, description="weight of the dv term")
    matching: bool | None = Field(
        None,
        description="loss matching for the GNSS delay (the paper's); default (None) on for "
        "the paper's DVSE and the baselines, off for the calibrated DVSE, whose calibration "
        "fits the delay in the context and whose outage starts from a GNSS speed as late "
        "as the labels (model.train.TrainConfig.matches_by_default); the loss alone, None: on",
    )
    reduction: str = Field("window", pattern="^(window|batch)$")
    spread: float = Field(
        1.0,
        ge=0,
        description="weight of the speed uncertainty's Gaussian NLL (model.uncertainty); "
        "its gradient reaches the spread head only, so the weight sets how fast it learns",
    )
    pose_prior: float = Field(
        0.0,
        ge=0,
        description="weight of the MTN's turn away from the calibrated frame, the window's "
        "mean of 3 - tr R (the squared angle in rad² for small ones): a phone holds its pose "
        "but for rare slips, so the frame the context calibrated is the prior",
    )


def _per_window(x: torch.Tensor, y: torch.Tensor, lam: float) -> torch.Tensor:
    l_dv = F.smooth_l1_loss(x, y, reduction="none").mean(dim=1)
    l_v = F.smooth_l1_loss(x.cumsum(dim=1), y.cumsum(dim=1), reduction="none").mean(dim=1)
    return lam * l_dv + (1 - lam) * l_v


def dvse_loss(
    dv_hat: torch.Tensor,
    dv: torch.Tensor,
    cfg: LossConfig | None = None,
    turn: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Loss of ``(B, T)`` predictions against labels, plus ``cfg.pose_prior`` times the
    mean of ``turn`` (B,), the MTN's turn per window where the model has one
    (model.networks.DVSE); also returns the chosen shift per window (0: aligned, 1: the
    label lags the IMU by one second)."""
    cfg = cfg or LossConfig()
    loss, shift = _matched(dv_hat, dv, cfg)
    if turn is not None and cfg.pose_prior > 0:
        loss = loss + cfg.pose_prior * turn.mean()
    return loss, shift


def _matched(dv_hat: torch.Tensor, dv: torch.Tensor, cfg: LossConfig):
    if cfg.matching is False:
        return _per_window(dv_hat, dv, cfg.lam).mean(), torch.zeros(dv.shape[0])
    aligned = _per_window(dv_hat, dv, cfg.lam)
    shifted = _per_window(dv_hat[:, :-1], dv[:, 1:], cfg.lam)
    if cfg.reduction == "batch":
        use_shift = shifted.mean() < aligned.mean()
        loss = shifted.mean() if use_shift else aligned.mean()
        return loss, torch.full((dv.shape[0],), float(use_shift))
    both = torch.stack([aligned, shifted], dim=1)
    best, idx = both.min(dim=1)
    return best.mean(), idx.float()
