"""DeepVIP (baseline, LSTM variant): the IMU turned into the world frame every second from
gravity and the magnetometer (model.baselines.alignment, ``world``), then an LSTM on the
per-second features of model.features and a linear head giving each second's speed
change. No initialisation from GNSS, but a magnetometer: inside a car it is disturbed by
the engine, the body's iron and passing traffic, which is the method's weak point."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from model.networks import Recurrent
from model.streaming import Block, Integrated


class DeepVIPConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    hidden: tuple[int, ...] = Field((64, 64), description="LSTM layers and their sizes")


class DeepVIP(Integrated, nn.Module):
    alignment = "world"
    uses_raw = False

    def __init__(self, cfg: DeepVIPConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or DeepVIPConfig()
        self.lstm = Recurrent(nn.LSTM, [39, *cfg.hidden])
        self.head = nn.Linear(cfg.hidden[-1], 1)

    def encode(self, state, block: Block):
        y, state = self.lstm.stream(block.features, state)
        return state, self.head(y).squeeze(-1)
