"""DVSE's speed uncertainty, and the hold prior it is weighed against in an outage.

**The spread.** Besides ``N_t`` the noise network says how wrong its integration may be:
per second a white term ``sigma_t`` (vibration, the second's own error) and a drift term
``beta_t`` (what the pre-outage calibration got wrong, an offset that the integration
turns into an error growing with time), both in m/s. After ``t`` seconds without GNSS the
integrated change has the variance of a random walk plus a bias, as an inertial
navigation system's velocity error has::

    P_t = sum_{s <= t} sigma_s^2 + beta_s^2 (2 s - 1)     (= sum sigma^2 + beta^2 t^2
                                                             for a constant beta)

Trained by the Gaussian negative log-likelihood of the cumulative speed error of every
training window (``P_t`` against ``(sum dv_hat - sum dv)^2``, heteroscedastic as TLIO's
displacement covariance), with the error, and the core outputs the head reads, detached:
the uncertainty learns from the speed estimate but never moves it, so a DVSE with and
without the hold below is one training. A turn the observer measures (model.turns) shrinks
the variance by its gain, as a Kalman update does.

**The hold prior.** Holding the last GNSS speed is an estimate too, and a car mostly does
one of two things: it holds its speed (cruising, queueing: the speed wanders by
:attr:`HoldConfig.hold_rate` (m/s)^2 a second) or it changes it (braking, pulling away:
:attr:`HoldConfig.change_rate`). So after ``t`` seconds without GNSS the true change is a
priori a mixture: holding with probability ``pi``, of variance ``Q_h = hold_rate t``, else
``Q_c = change_rate t``. ``pi`` is this car's: the share of the context's pairs of fixes
:attr:`HoldConfig.lag_s` apart whose speeds differ by at most ``2 sqrt(hold_rate lag_s)``
(a car that held), shrunk toward :attr:`HoldConfig.holding` as if that many
(:attr:`HoldConfig.prior_pairs`) more pairs had said so. The integration's change ``D =
v_int - v_0`` measures the true one with variance ``P_t``; the reported speed is the
posterior mean, each branch a Kalman update toward the constant-speed prior weighed by how
well it explains ``D``::

    r_h ∝ pi N(D; 0, Q_h + P_t),  r_c ∝ (1 - pi) N(D; 0, Q_c + P_t)
    v_t = v_0 + (r_h Q_h / (Q_h + P_t) + r_c Q_c / (Q_c + P_t)) D

with the mixture's posterior standard deviation. A change the integration is unsure of
(``D`` within a few ``sqrt(P_t)``) is taken for a car that held its speed, and the report
holds; a change far beyond it is a car that braked or accelerated, and the report follows
the integration (the heavy tail a single Gaussian prior lacks: it would shrink every
braking toward the speed before it). The integration itself (``v_int``, fed back as
``V_r``) is not changed: the hold only weighs what is reported. The three constants were
chosen on the simulator's validation split (docs/dvse.md), not on the real recordings.

Everything is per second and carries its state (model.streaming), so it runs in the
ONNX step model as in PyTorch (model.export_step: outputs ``speed`` and ``sigma``).
"""

from __future__ import annotations

import math

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn
from torch.nn import functional as F

SIGMA0, BETA0 = 0.3, 0.03  # m/s: the head's output before training (softplus of its bias)
VAR_FLOOR = 1e-4  # (m/s)^2: no variance reaches 0 (the NLL's log)


class HoldConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    use: bool = Field(
        True,
        description="the outage's reported speed weighs the integrated change against "
        "holding the last GNSS speed by their variances (model.uncertainty); off: the "
        "integration as it is (the ablation no_hold)",
    )
    lag_s: int = Field(
        10, ge=1, description="seconds over which the context's speed changes are measured"
    )
    hold_rate: float = Field(
        0.01, gt=0, description="(m/s)^2 a second: how a car that holds its speed wanders"
    )
    change_rate: float = Field(
        8.0, gt=0, description="(m/s)^2 a second: how a car that changes its speed moves"
    )
    holding: float = Field(
        0.5, gt=0, lt=1, description="probability that a car holds its speed, before its context"
    )
    prior_pairs: float = Field(
        10.0, ge=0, description="weight of `holding` against the context's pairs of fixes"
    )
    spread_scale: float = Field(
        1.0,
        gt=0,
        description="the spread's deviations times this before they are weighed (chosen "
        "on validation with the rates above, docs/dvse.md: 1, larger ones hold too much)",
    )
    sd_scale: float = Field(
        1.4,
        gt=0,
        description="the reported deviation times this: its calibration, fitted on the "
        "simulator's validation split so that 68.3 % of the seconds fall inside one "
        "(`python benchmarks/diagnostics/hold_prior.py WORKDIR RUNS --grid`)",
    )


class Spread(nn.Module):
    """``(sigma_t, beta_t)`` per second from the noise network's core outputs (detached).
    ``fitted`` is 0 until training starts (and in weights from before the spread existed):
    an untrained head says nothing, and the hold stays off."""

    def __init__(self, width: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(width, hidden), nn.ReLU(), nn.Linear(hidden, 2))
        nn.init.zeros_(self.net[-1].weight)
        with torch.no_grad():
            self.net[-1].bias.copy_(torch.tensor([_inv_softplus(SIGMA0), _inv_softplus(BETA0)]))
        self.register_buffer("fitted", torch.zeros(()))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = F.softplus(self.net(x.detach())) + 1e-3
        return out[..., 0], out[..., 1]


def _inv_softplus(y: float) -> float:
    return math.log(math.expm1(y))


def growth(sigma: torch.Tensor, beta: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The variance second ``t`` (1 for the first without GNSS) adds: ``sigma^2 + beta^2
    (2 t - 1)``, so that ``beta`` held for ``t`` seconds adds up to ``(beta t)^2``."""
    return sigma**2 + beta**2 * (2 * t - 1)


def window_variance(sigma: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """``P_t`` ``(B, T)`` of the integrated change after each second of ``(B, T)`` windows
    that start from a known speed."""
    t = torch.arange(1, sigma.shape[-1] + 1, dtype=sigma.dtype, device=sigma.device)
    return growth(sigma, beta, t).cumsum(dim=-1) + VAR_FLOOR


def spread_nll(
    dv_hat: torch.Tensor, dv: torch.Tensor, sigma: torch.Tensor, beta: torch.Tensor
) -> torch.Tensor:
    """The Gaussian NLL (without its constant) of the cumulative speed error of ``(B, T)``
    windows under ``P_t``; the error is detached (the spread never moves the estimate)."""
    err = (dv_hat - dv).detach().cumsum(dim=-1)
    var = window_variance(sigma, beta)
    return 0.5 * (err**2 / var + var.log()).mean()


class HoldPrior:
    """The streaming half: per block, every second's outage-start speed, the integration's
    variance and the prior's two variances; :func:`report` weighs them given the speed."""

    def __init__(self, cfg: HoldConfig) -> None:
        self.cfg = cfg
        self._held_within = 2 * math.sqrt(cfg.hold_rate * cfg.lag_s)  # m/s over lag_s

    def fresh(self, like: torch.Tensor) -> dict[str, torch.Tensor]:
        """State at a stream's start for a batch like ``like`` (B,): the last ``lag_s``
        GNSS speeds (NaN: none), the context's pairs of fixes ``lag_s`` apart and how many
        of them held, the last fix, the seconds since it and the integration's variance
        since it."""
        z = torch.zeros_like(like)
        nan = torch.full_like(like, float("nan"))
        return {
            "ring": nan[:, None].expand(-1, self.cfg.lag_s).clone(),
            "held": z,
            "n": z,
            "v0": nan,
            "t": z,
            "var": z,
        }

    def holding(self, s: dict[str, torch.Tensor]) -> torch.Tensor:
        """``pi``: the share of the context's pairs that held, shrunk toward the prior."""
        a = self.cfg.prior_pairs
        return ((s["held"] + a * self.cfg.holding) / (s["n"] + a).clamp(min=1e-6)).clamp(0.05, 0.95)

    def encode(
        self,
        state: dict | None,
        gnss: torch.Tensor | None,
        sigma: torch.Tensor,
        beta: torch.Tensor,
        turn_gain: torch.Tensor | None,
    ):
        """``gnss`` (B, T) at each second's end (NaN: none), the spread ``(B, T)`` each and
        the turn observer's gains (or None) to the state after the block and, each (B, T):
        the outage-start speed ``v0`` (0 where none), the integration's variance ``P``,
        the prior's ``Q_h`` and ``Q_c`` (all 0 where GNSS is known: nothing to weigh) and
        ``holding``, this car's ``pi``."""
        b, t = sigma.shape
        s = dict(state) if state is not None else self.fresh(sigma.new_zeros(b))
        if gnss is None:
            gnss = torch.full((b, t), float("nan"), dtype=sigma.dtype, device=sigma.device)
        out: dict[str, list] = {"v0": [], "P": [], "Qh": [], "Qc": [], "holding": []}
        for k in range(t):
            g = gnss[:, k].to(sigma.dtype)
            known = torch.isfinite(g)
            old = s["ring"][:, 0]
            pair = known & torch.isfinite(old)
            held = pair & ((g - old).abs() <= self._held_within)
            s["held"] = s["held"] + held.to(g.dtype)
            s["n"] = s["n"] + pair.to(g.dtype)
            s["ring"] = torch.cat([s["ring"][:, 1:], g[:, None]], dim=1)
            s["t"] = torch.where(known, torch.zeros_like(g), s["t"] + 1)
            gain = torch.zeros_like(g) if turn_gain is None else turn_gain[:, k].to(g.dtype)
            c = self.cfg.spread_scale
            grown = (s["var"] + growth(c * sigma[:, k], c * beta[:, k], s["t"])) * (1 - gain)
            s["var"] = torch.where(known, torch.zeros_like(g), grown)
            s["v0"] = torch.where(known, g, s["v0"])
            outage = ~known & torch.isfinite(s["v0"])
            zero = torch.zeros_like(g)
            out["v0"].append(torch.where(outage, s["v0"], zero))
            out["P"].append(torch.where(outage, s["var"], zero))
            out["Qh"].append(torch.where(outage, self.cfg.hold_rate * s["t"], zero))
            out["Qc"].append(torch.where(outage, self.cfg.change_rate * s["t"], zero))
            out["holding"].append(self.holding(s))
        hold = {k: torch.stack(v, dim=1) for k, v in out.items()}
        hold["sd_scale"] = torch.full_like(hold["P"], self.cfg.sd_scale)
        return s, hold


def report(
    hold: dict[str, torch.Tensor], j: int, v: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Second ``j``'s reported speed and standard deviation given ``v``, the integration's
    speed at its end: the mixture's posterior mean and deviation (``v`` itself, deviation
    0, where GNSS is known)."""
    v0, P, Qh, Qc, pi = (hold[k][:, j].to(v.dtype) for k in ("v0", "P", "Qh", "Qc", "holding"))
    outage = Qh > 0
    one = torch.ones_like(v)
    P, Qh, Qc = (torch.where(outage, x, one) for x in (P, Qh, Qc))
    d = torch.where(outage, v - v0, torch.zeros_like(v))
    log_h = pi.log() - 0.5 * (d**2 / (Qh + P) + (Qh + P).log())
    log_c = (1 - pi).log() - 0.5 * (d**2 / (Qc + P) + (Qc + P).log())
    r_h = torch.sigmoid(log_h - log_c)
    k_h, k_c = Qh / (Qh + P), Qc / (Qc + P)
    m_h, m_c = k_h * d, k_c * d
    mean = r_h * m_h + (1 - r_h) * m_c
    second = r_h * (k_h * P + m_h**2) + (1 - r_h) * (k_c * P + m_c**2)
    sd = (second - mean**2).clamp(min=0.0).sqrt() * hold["sd_scale"][:, j].to(v.dtype)
    return torch.where(outage, v0 + mean, v), torch.where(outage, sd, torch.zeros_like(v))
