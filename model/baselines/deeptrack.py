"""DeepTrack (baseline): PCA alignment, then a causal TCN on the per-second features.

The network sees the 39 per-second inputs of model.features in the PCA vehicle frame
(as DVSE sees them, unscaled) and regresses each second's speed change directly; there is
no rotation network and no reference velocity: alignment does that job, from GNSS and
the IMU before the outage (model.outage; in training, the trajectory's first 100 s).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from model.networks import temporal_blocks
from model.streaming import Block, Integrated, stream_sequential


class DeepTrackConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    channels: int = Field(64, ge=1)
    kernel: int = Field(3, ge=2)
    blocks: int = Field(2, ge=1)
    layers_per_block: int = Field(2, ge=1)


class DeepTrack(Integrated, nn.Module):
    alignment = "pca"
    uses_raw = False

    def __init__(self, cfg: DeepTrackConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or DeepTrackConfig()
        self.tcn = temporal_blocks(39, cfg.channels, cfg.kernel, cfg.blocks, cfg.layers_per_block)
        self.head = nn.Linear(cfg.channels, 1)

    def encode(self, state, block: Block):
        x, state = stream_sequential(self.tcn, block.features.transpose(1, 2), state)
        return state, self.head(x.transpose(1, 2)).squeeze(-1)
