"""DVSE (paper, sections 3 to 5): noise compensation GRU, motion transformation TCN.

    dv_t = (R_t I_t) . [0, 1, 0] + N_t        v_t = v_0 + sum_{s <= t} dv_s

``I_t`` is the pre-integrated acceleration of second ``t`` (phone frame), ``R_t`` the
phone-to-vehicle rotation the MTN estimates from ``[I_t, g_ref]``, ``N_t`` the disturbance
the noise network estimates from the 36 per-second statistics and the reference velocity.
Both networks are causal: outputs at second ``t`` depend on inputs up to ``t`` only.

By default (``calibrate``) DVSE goes beyond the paper: its inputs are in the frame of the
pre-outage calibration (model.baselines.alignment: rotation, forward scale and offset from
the context's GNSS), the MTN estimates what that rotation misses from ``[I_t, w_t]`` (the
gyroscope), gravity is taken off before the projection (``(R_t (I_t - g)) . [0, 1, 0]``:
a residual tilt of the MTN leaks no gravity forward), and both networks start from
``R = I``, ``N = 0``: an untrained DVSE integrates the calibrated forward axis. In an
outage, the speed each turn tells (model.turns: lateral specific force over yaw rate)
is fused with that integration (``DVSEConfig.turns``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from itertools import pairwise
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from model.features import AXES, GRAVITY_REF, PREINT, STATS, gyro_midrange
from model.streaming import Block, integrate, stream_sequential
from model.torch_rotations import euler_xyz_to_matrix
from model.turns import TurnConfig, TurnObserver, fuse
from model.uncertainty import HoldConfig, HoldPrior, Spread, report

N_STATS = len(STATS) * len(AXES)  # 18 per sensor


class _Config(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class NoiseNetConfig(_Config):
    kind: Literal["gru", "lstm", "tcn", "attention"] = Field(
        "gru", description="sequence core (the paper's network table compares the four)"
    )
    embed: int = Field(32, ge=1, description="units of each sensor's FC embedding")
    gru_hidden: tuple[int, ...] = Field(
        (32, 64), description="recurrent layers and their sizes (gru, lstm)"
    )
    tcn_channels: int = Field(128, ge=1, description="tcn: kernels per dilated convolution")
    tcn_kernel: int = Field(4, ge=2, description="tcn: with 3 layers, receptive field 10")
    tcn_layers: int = Field(3, ge=1)
    attn_dim: int = Field(64, ge=1, description="attention: model width")
    attn_heads: int = Field(4, ge=1)
    head: int = Field(32, ge=1, description="hidden units of the regression head")


class MTNConfig(_Config):
    channels: int = Field(32, ge=1)
    kernel: int = Field(3, ge=2)
    blocks: int = Field(2, ge=1, description="temporal blocks N_b (dilation 2^(i-1))")
    layers_per_block: int = Field(3, ge=1, description="dilated causal convolutions N_c")
    fc: int = Field(32, ge=1)

    @property
    def receptive_field(self) -> int:
        """The paper's formula: 1 + N_c (k - 1) sum_i 2^(i-1)."""
        return 1 + self.layers_per_block * (self.kernel - 1) * sum(
            2 ** (i - 1) for i in range(1, self.blocks + 1)
        )


class DVSEConfig(_Config):
    noise: NoiseNetConfig = Field(default_factory=NoiseNetConfig)
    mtn: MTNConfig = Field(default_factory=MTNConfig)
    use_noise: bool = Field(True, description="ablation: without the noise network")
    use_mtn: bool = Field(True, description="ablation: without MTN (R = identity)")
    calibrate: bool = Field(
        True,
        description="inputs in the pre-outage calibrated frame (model.baselines.alignment): "
        "the MTN and the noise network then estimate what the calibration leaves; off: the "
        "paper's DVSE on the phone's own axes",
    )
    gnss_delay: bool = Field(
        True,
        description="the calibration fits how late the GNSS speed is behind the IMU "
        "(model.baselines.alignment.DELAYS_S); off: GNSS taken as on time",
    )
    recent_offset: bool = Field(
        True,
        description="the calibration's offset weighted toward the outage start "
        "(model.baselines.alignment.OFFSET_TAU_S); off: every context second alike",
    )
    turns: TurnConfig = Field(
        default_factory=TurnConfig,
        description="with calibrate: the outage's speed fused with the speed its turns "
        "tell (model.turns)",
    )
    hold: HoldConfig = Field(
        default_factory=HoldConfig,
        description="with the noise network: its speed uncertainty weighs the outage's "
        "integrated change against holding the last GNSS speed (model.uncertainty)",
    )

    @property
    def alignment(self) -> str | None:
        """The kind of model.baselines.alignment the inputs go through (None: none)."""
        if not self.calibrate:
            return None
        return (
            "calibrated"
            + ("" if self.gnss_delay else "_on_time")
            + ("" if self.recent_offset else "_flat_offset")
        )


class Recurrent(nn.Module):
    """Stacked recurrent layers of the given sizes, batch first, outputs of the last."""

    def __init__(self, cell: type[nn.RNNBase], sizes: list[int]) -> None:
        super().__init__()
        self.layers = nn.ModuleList(cell(i, o, batch_first=True) for i, o in pairwise(sizes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stream(x, None)[0]

    def stream(self, x: torch.Tensor, state: list | None):
        """``(B, T, D)`` from the hidden states of the seconds before (``None``: zeros)."""
        state = [None] * len(self.layers) if state is None else state
        new = []
        for layer, h in zip(self.layers, state, strict=True):
            x, h = layer(x, h)
            new.append(h)
        return x, new


class _CausalTCN(nn.Module):
    def __init__(self, d_in: int, channels: int, kernel: int, layers: int) -> None:
        super().__init__()
        self.block = TemporalBlock(d_in, channels, kernel, 1, layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stream(x, None)[0]

    def stream(self, x: torch.Tensor, state):
        y, state = self.block.stream(x.transpose(1, 2), state)
        return y.transpose(1, 2), state


class _CausalAttention(nn.Module):
    """One Transformer encoder layer (post-norm) with a causal mask; no positional
    encoding: the mask orders the steps, and windows are short. Written out rather than
    ``nn.TransformerEncoderLayer``, whose fused path exports to ONNX with fixed shapes."""

    def __init__(self, d_in: int, dim: int, heads: int) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"attention width {dim} is not a multiple of {heads} heads")
        self.heads = heads
        self.embed = nn.Linear(d_in, dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.ff = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim))
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stream(x, None)[0]

    def stream(self, x: torch.Tensor, past: torch.Tensor | None):
        """New steps attend to themselves and to ``past``, the embedded steps before
        (the state: it grows with the stream)."""
        h = self.embed(x)
        full = h if past is None else torch.cat([past, h], dim=1)
        b, t, d = h.shape
        n = full.shape[1]
        heads = (b, -1, self.heads, d // self.heads)
        q = self.qkv(h)[..., :d].reshape(heads).transpose(1, 2)
        k, v = (z.reshape(heads).transpose(1, 2) for z in self.qkv(full)[..., d:].chunk(2, -1))
        scores = q @ k.transpose(-1, -2) / (d // self.heads) ** 0.5
        future = torch.ones(t, n, dtype=torch.bool, device=x.device).triu(n - t + 1)
        y = (scores.masked_fill(future, float("-inf")).softmax(-1) @ v).transpose(1, 2)
        h = self.norm1(h + self.proj(y.reshape(b, t, d)))
        return self.norm2(h + self.ff(h)), full


def sequence_core(cfg: NoiseNetConfig, d_in: int) -> tuple[nn.Module, int]:
    """The noise network's causal sequence model and its output width."""
    if cfg.kind in ("gru", "lstm"):
        cell = nn.GRU if cfg.kind == "gru" else nn.LSTM
        return Recurrent(cell, [d_in, *cfg.gru_hidden]), cfg.gru_hidden[-1]
    if cfg.kind == "tcn":
        core = _CausalTCN(d_in, cfg.tcn_channels, cfg.tcn_kernel, cfg.tcn_layers)
        return core, cfg.tcn_channels
    return _CausalAttention(d_in, cfg.attn_dim, cfg.attn_heads), cfg.attn_dim


class Standardise(nn.Module):
    """``(x - mean) / std`` with statistics of the training inputs (:meth:`fit`), stored
    with the weights (and so in the ONNX graph); identity until fitted."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(n))
        self.register_buffer("std", torch.ones(n))

    def fit(self, x: torch.Tensor) -> None:
        """From ``(..., n)`` samples; a constant input keeps scale 1."""
        flat = x.reshape(-1, x.shape[-1]).to(torch.float64)
        std = flat.std(dim=0)
        self.mean.copy_(flat.mean(dim=0).to(self.mean.dtype))
        self.std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)).to(self.std.dtype))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)


class NoiseNet(nn.Module):
    """FC embeddings per sensor, a causal sequence core, a head that also takes V_r: N_t."""

    def __init__(self, cfg: NoiseNetConfig) -> None:
        super().__init__()
        self.acc = nn.Sequential(
            nn.Linear(N_STATS, cfg.embed), nn.ReLU(), nn.Linear(cfg.embed, cfg.embed), nn.ReLU()
        )
        self.gyro = nn.Sequential(
            nn.Linear(N_STATS, cfg.embed), nn.ReLU(), nn.Linear(cfg.embed, cfg.embed), nn.ReLU()
        )
        self.core, width = sequence_core(cfg, 2 * cfg.embed)
        self.width = width
        self.head = nn.Sequential(nn.Linear(width + 1, cfg.head), nn.ReLU(), nn.Linear(cfg.head, 1))
        self.scale = Standardise(2 * N_STATS)

    def forward(self, features: torch.Tensor, v_r: torch.Tensor) -> torch.Tensor:
        x, _ = self.encode(features, None)
        return self.decode(x, v_r.reshape(-1, 1).expand(-1, x.shape[1]))

    def encode(self, features: torch.Tensor, state):
        """The sequence core's outputs ``(B, T, width)``, carrying its state."""
        stats = self.scale(features[..., : 2 * N_STATS])
        acc, gyro = stats[..., :N_STATS], stats[..., N_STATS:]
        return self.core.stream(torch.cat([self.acc(acc), self.gyro(gyro)], dim=-1), state)

    def decode(self, x: torch.Tensor, v_r: torch.Tensor) -> torch.Tensor:
        """``N`` from core outputs ``(..., width)`` and reference speeds ``(...)``."""
        return self.head(torch.cat([x, v_r[..., None].to(x.dtype)], dim=-1)).squeeze(-1)


class CausalConv(nn.Module):
    def __init__(self, c_in: int, c_out: int, kernel: int, dilation: int) -> None:
        super().__init__()
        self.pad = (kernel - 1) * dilation
        self.conv = nn.Conv1d(c_in, c_out, kernel, dilation=dilation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, T)
        return self.stream(x, None)[0]

    def stream(self, x: torch.Tensor, history: torch.Tensor | None):
        """``(B, C, T)`` after ``history``, the last ``pad`` input steps before it. At a
        stream's start the first step is repeated (still causal): zeros would tell the MTN
        that the window began in free fall, with no gravity at all."""
        if history is None:
            history = x[..., :1].expand(-1, -1, self.pad)
        padded = torch.cat([history, x], dim=-1)
        return self.conv(padded), padded[..., -self.pad :]


class TemporalBlock(nn.Module):
    """N_c dilated causal convolutions with a residual connection (Bai et al., TCN)."""

    def __init__(self, c_in: int, c_out: int, kernel: int, dilation: int, layers: int):
        super().__init__()
        convs = []
        for i in range(layers):
            convs += [CausalConv(c_in if i == 0 else c_out, c_out, kernel, dilation), nn.ReLU()]
        self.net = nn.Sequential(*convs)
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stream(x, None)[0]

    def stream(self, x: torch.Tensor, state: list | None):
        y, state = stream_sequential(self.net, x, state)
        return torch.relu(y + self.skip(x)), state


def temporal_blocks(
    c_in: int, channels: int, kernel: int, blocks: int, layers_per_block: int
) -> nn.Sequential:
    """A causal TCN: ``blocks`` temporal blocks of dilation 1, 2, 4, ... over ``(B, C, T)``."""
    return nn.Sequential(
        *(
            TemporalBlock(c_in if i == 0 else channels, channels, kernel, 2**i, layers_per_block)
            for i in range(blocks)
        )
    )


class MTN(nn.Module):
    """Motion transformation network: ``[I_t, g_ref]`` (6 per step) to ``R_t`` (Euler);
    with ``gyro``, ``[I_t, w_t]`` instead, ``w_t`` the midrange of the second's gyroscope
    samples (the rotation that tells a turn, whose lateral acceleration a wrong heading
    leaks forward)."""

    def __init__(self, cfg: MTNConfig, gyro: bool = False) -> None:
        super().__init__()
        self.gyro = gyro
        self.tcn = temporal_blocks(6, cfg.channels, cfg.kernel, cfg.blocks, cfg.layers_per_block)
        self.fc = nn.Sequential(nn.Linear(cfg.channels, cfg.fc), nn.ReLU(), nn.Linear(cfg.fc, 3))
        self.register_buffer("g_ref", torch.tensor(GRAVITY_REF, dtype=torch.float32))
        self.scale = Standardise(6)

    def channels(self, features: torch.Tensor) -> torch.Tensor:
        """The six input channels of every second ``(B, T, 6)``, before scaling."""
        preint = features[..., PREINT]
        if self.gyro:
            second = gyro_midrange(features)
        else:
            second = self.g_ref.to(preint.dtype).expand(*preint.shape[:-1], 3)
        return torch.cat([preint, second], dim=-1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``(B, T, 39)`` per-second inputs to ``(B, T, 3, 3)`` rotations."""
        return self.stream(features, None)[0]

    def stream(self, features: torch.Tensor, state):
        x = self.scale(self.channels(features)).transpose(1, 2)  # (B, 6, T)
        y, state = stream_sequential(self.tcn, x, state)
        return euler_xyz_to_matrix(self.fc(y.transpose(1, 2))), state


class DVSE(nn.Module):
    uses_raw = False

    def __init__(self, cfg: DVSEConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or DVSEConfig()
        # calibrated: from the context, as model.outage gives it; else the MTN finds the pose
        self.alignment = self.cfg.alignment
        self.noise = NoiseNet(self.cfg.noise) if self.cfg.use_noise else None
        self.mtn = MTN(self.cfg.mtn, gyro=self.cfg.calibrate) if self.cfg.use_mtn else None
        # the lateral axis the turns are read on is the calibrated frame's
        use_turns = self.cfg.calibrate and self.cfg.turns.use
        self.turns = TurnObserver(self.cfg.turns) if use_turns else None
        # residual start: R = identity and N = 0, so an untrained DVSE integrates its
        # (calibrated) forward axis, and training learns what that misses
        for last in (self.mtn and self.mtn.fc[-1], self.noise and self.noise.head[-1]):
            if last is not None:
                nn.init.zeros_(last.weight)
                nn.init.zeros_(last.bias)
        # the speed uncertainty (model.uncertainty), made last: the parts above draw the
        # same initial weights with or without it
        self.spread = (
            Spread(self.noise.width, self.cfg.noise.head) if self.noise is not None else None
        )
        use_hold = self.spread is not None and self.cfg.hold.use
        self.hold = HoldPrior(self.cfg.hold) if use_hold else None

    PARTS = ("noise", "mtn", "turns", "hold")

    @contextlib.contextmanager
    def parts(self, **replace) -> Iterator[DVSE]:
        """This model with some of its parts (:attr:`PARTS`: the noise network, the MTN,
        the turn observer) replaced for the block, ``None`` switching one off (``N = 0``,
        ``R = I``, no turns), and put back after, whatever happens: ``with
        model.parts(turns=None): rollout(model, windows)``."""
        unknown = set(replace) - set(self.PARTS)
        if unknown:
            raise ValueError(f"DVSE has no part {sorted(unknown)}; parts: {self.PARTS}")
        keep = {k: getattr(self, k) for k in replace}
        try:
            for k, v in replace.items():
                setattr(self, k, v)
            yield self
        finally:
            for k, v in keep.items():
                setattr(self, k, v)

    def fit_inputs(self, features: torch.Tensor) -> None:
        """Input scaling from training inputs ``(..., 39)`` (before the first epoch)."""
        if self.noise is not None:
            self.noise.scale.fit(features[..., : 2 * N_STATS])
        if self.mtn is not None:
            self.mtn.scale.fit(self.mtn.channels(features))
        if self.spread is not None:
            self.spread.fitted.fill_(1.0)

    @property
    def holds(self) -> bool:
        """Whether the outage's reported speed is weighed against holding: a hold prior
        and a spread that was trained (weights from before it have none)."""
        return self.hold is not None and self.spread is not None and bool(self.spread.fitted)

    def forward(self, features: torch.Tensor, v_r: torch.Tensor, raw=None) -> dict:
        """``features`` (B, T, 39), ``v_r`` (B, 1) to per-second ``dv``, ``v`` (B, T),
        the noise term and, with the MTN, its ``turn`` (B,): the window's mean of
        ``3 - tr R``, the squared angle of its rotations for small ones (the loss's
        ``pose_prior``), and with the noise network the spread ``sigma``, ``beta`` (B, T)
        of model.uncertainty."""
        rotations = []
        _, (forward, x, _, _) = self.encode(None, Block(features), rotations, observe=False)
        n = (
            self.noise.decode(x, v_r.reshape(-1, 1).expand_as(forward))
            if x is not None
            else torch.zeros_like(forward)
        )
        dv = forward + n
        out = {"dv": dv, "v": integrate(dv, v_r), "noise": n}
        if self.spread is not None and x is not None:
            out["sigma"], out["beta"] = self.spread(x)
        if rotations:
            trace = torch.diagonal(rotations[0], dim1=-2, dim2=-1).sum(-1)
            out["turn"] = (3.0 - trace).mean(dim=1)
        return out

    def encode(
        self,
        state: dict | None,
        block: Block,
        rotations: list | None = None,
        observe: bool = True,
    ):
        """The rotated forward term ``(R I) . [0, 1, 0]``, the noise network's core
        outputs, the turn observer's gain and measurement of every second and the hold
        prior's gain (model.uncertainty) (model.streaming): none depends on ``V_r``. The
        MTN's rotations ``(B, T, 3, 3)`` are appended to ``rotations`` where given;
        ``observe=False`` skips the observer and the hold (training windows have no GNSS
        for them: the observer's gain is 0 there, the hold's 1)."""
        state = dict(state or {})
        preint = block.features[..., PREINT]
        if self.mtn is not None:
            R, state["mtn"] = self.mtn.stream(block.features, state.get("mtn"))
            if rotations is not None:
                rotations.append(R)
            if self.cfg.calibrate:  # gravity off before projection (paper: a - R g)
                preint = preint - self.mtn.g_ref.to(preint.dtype)
            forward = (R[..., 1, :] * preint).sum(-1)
        else:
            forward = preint[..., 1]
        x = None
        if self.noise is not None:
            x, state["noise"] = self.noise.encode(block.features, state.get("noise"))
        turn = None
        if self.turns is not None and observe:
            state["turns"], turn = self.turns.encode(state.get("turns"), block.features, block.gnss)
        hold = None
        if self.holds and observe:
            sigma, beta = self.spread(x)
            gains = None if turn is None else turn[0]
            state["hold"], hold = self.hold.encode(
                state.get("hold"), block.gnss, sigma, beta, gains
            )
        return state, (forward, x, turn, hold)

    def decode(self, enc, j: int, v: torch.Tensor) -> torch.Tensor:
        """Second ``j``'s ``dv`` with ``V_r = v``, the speed at its start."""
        forward, x, turn, _ = enc
        dv = forward[:, j] if x is None else forward[:, j] + self.noise.decode(x[:, j], v)
        return dv if turn is None else fuse(dv, v, turn[0][:, j], turn[1][:, j])

    def report(self, enc, j: int, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Second ``j``'s reported speed and its standard deviation, from ``v``, the
        integration's speed at its end: weighed against holding (model.uncertainty), or
        ``v`` itself with NaN where there is no hold."""
        hold = enc[3]
        if hold is None:
            return v, torch.full_like(v, float("nan"))
        return report(hold, j, v)


def n_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
