"""VeTorch (baseline): gravity + PCA alignment, then a causal TCN on the raw aligned IMU.

The TCN runs over the resampled samples themselves (``rate`` per second, m/s² and rad/s as
stored, vehicle frame), with dilations that span about a second; each
second's outputs are averaged (so second ``k`` depends on samples up to its end only) and
a linear head gives that second's speed change.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from model.networks import temporal_blocks
from model.streaming import Block, Integrated, stream_sequential


class VeTorchConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    channels: int = Field(32, ge=1)
    kernel: int = Field(3, ge=2)
    blocks: int = Field(4, ge=1, description="dilations 1, 2, 4, ...: samples per block")
    layers_per_block: int = Field(2, ge=1)


class VeTorch(Integrated, nn.Module):
    alignment = "pca"
    uses_raw = True

    def __init__(self, cfg: VeTorchConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or VeTorchConfig()
        self.tcn = temporal_blocks(6, cfg.channels, cfg.kernel, cfg.blocks, cfg.layers_per_block)
        self.head = nn.Linear(cfg.channels, 1)

    def encode(self, state, block: Block):
        raw = block.raw
        if raw is None:
            raise ValueError("VeTorch needs the raw samples (batch, seconds, rate, 6)")
        b, t, rate, _ = raw.shape
        x = raw.reshape(b, t * rate, 6).transpose(1, 2)  # (B, 6, T * rate)
        y, state = stream_sequential(self.tcn, x, state)
        y = y.reshape(b, -1, t, rate).mean(dim=-1).transpose(1, 2)  # (B, T, C)
        return state, self.head(y).squeeze(-1)
