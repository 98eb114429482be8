"""Physics baseline: gravity + PCA alignment (model.baselines.alignment), then plain
integration of the forward pre-integrated acceleration. No learning, no parameters: the
untrained floor every learned model must beat (ai-imu-dr issue #86)."""

from __future__ import annotations

import torch
from pydantic import BaseModel, ConfigDict
from torch import nn

from model.streaming import Block, Integrated

FORWARD = 37  # preint_y among model.features.FEATURES


class PhysicsConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Physics(Integrated, nn.Module):
    alignment = "pca"  # inputs in the PCA vehicle frame
    uses_raw = False

    def __init__(self, cfg: PhysicsConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or PhysicsConfig()

    def encode(self, state, block: Block) -> tuple[None, torch.Tensor]:
        return None, block.features[..., FORWARD]
