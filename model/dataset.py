"""A PyTorch ``Dataset`` over one split of a dataset version: windows streamed from shards.

    ds = WindowDataset.from_lake(lake, shards_root, digest, "train")
    loader = torch.utils.data.DataLoader(ds, batch_size=512, shuffle=True, num_workers=2)

Each item is a dict of float32 tensors: ``raw`` (W, rate, 6), ``features`` (W, 39),
``dv`` (W,), ``speed`` (W,), ``v_r`` (1,), ``truth`` (W,). Shards are memory-mapped per
worker, so memory stays flat whatever the dataset size. With an ``alignment`` (the
baselines: ``pca`` from the trajectory's first 100 s, or ``world`` per second; see
model.baselines.alignment) every window is first rotated into that frame and its
features recomputed. ``calibrated`` (DVSE) is found per window from the seconds before it,
as the outage protocol's context (at most ``max_context_s``; a window with less than
``min_context_s`` before it uses the trajectory's first ``min_context_s``: a training
window's GNSS is its label anyway).

Vehicle-frame trajectories (KITTI's OXTS is bolted to the car) are read as a phone would
have recorded them: ``placement_seed`` gives each a seeded random pose and phone-grade
sensor errors (model.placement, as the evaluation's KITTI block), with the features
recomputed, so a model never trains on a sensor that sits in the vehicle frame.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from model.augment import rotate_raw
from model.baselines.alignment import CALIBRATED, calibrate_raw, calibration, rotations
from model.features import per_second_torch
from model.networks import PREINT
from model.outage import OutageProtocol
from model.placement import Placement
from model.shards import Shards
from pipeline.lake import Lake
from pipeline.queries import sql_text


class PlacedShards(Shards):
    """Shards whose trajectories ride as ``placement`` (model.placement.Placement) puts
    them, each placed once, as it is opened."""

    def __init__(self, root: Path, placement: Placement) -> None:
        super().__init__(root)
        self.placement = placement

    def get(self, tid: str) -> dict[str, np.ndarray]:
        opening = tid not in self._open
        s = super().get(tid)
        if opening:
            s = self._open[tid] = self.placement.shard(tid, s)
        return s


class WindowDataset(Dataset):
    def __init__(
        self,
        windows: list[tuple[str, int]],
        shards_root: Path,
        window_s: int,
        alignment: str | None = None,
        placed: set[str] | None = None,
        placement_seed: int = 0,
    ):
        self.windows = windows
        self.window_s = window_s
        self.shards = PlacedShards(shards_root, Placement(placement_seed, frozenset(placed or ())))
        self.alignment = alignment
        self._rotations: dict[str, torch.Tensor] = {}
        self._calibrations: dict[tuple[str, int], tuple[torch.Tensor, float, float]] = {}

    @classmethod
    def from_lake(
        cls,
        lake: Lake,
        shards_root: Path,
        digest: str,
        split: str,
        alignment: str | None = None,
        placement_seed: int = 0,
    ) -> WindowDataset:
        con = lake.connect()
        rows = con.sql(
            sql_text("split_windows"), params={"digest": digest, "split": split}
        ).fetchall()
        if not rows:
            raise LookupError(f"no {split!r} windows under digest {digest[:16]}")
        placed = {t for (t,) in con.sql(sql_text("vehicle_frame_trajectories")).fetchall()}
        windows = [(t, s) for t, s, _ in rows]
        placed &= {t for t, _ in windows}
        return cls(windows, shards_root, rows[0][2], alignment, placed, placement_seed)

    def on(self, windows: list[tuple[str, int]]) -> WindowDataset:
        """The same dataset on ``windows`` instead; shards and caches are shared."""
        out = copy.copy(self)
        out.windows = windows
        return out

    def where(self, trajectories: set[str], inside: bool = True) -> WindowDataset:
        """The same dataset on the windows of ``trajectories`` only (``inside=False``: on
        the others' only)."""
        return self.on([w for w in self.windows if (w[0] in trajectories) == inside])

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        tid, start = self.windows[i]
        w = self.shards.window(tid, start, self.window_s)
        item = {k: torch.from_numpy(v.astype("float32", copy=True)) for k, v in w.items()}
        if self.alignment in CALIBRATED:
            item["raw"] = calibrate_raw(
                item["raw"].to(torch.float64), *self._calibration_of(tid, start)
            )
            item["features"] = per_second_torch(item["raw"]).to(torch.float32)
            item["raw"] = item["raw"].to(torch.float32)
        elif self.alignment is not None:
            R = self._rotations_of(tid)[start : start + self.window_s]
            raw = rotate_raw(item["raw"][:, None].to(torch.float64), R)[:, 0]
            item["raw"] = raw.to(torch.float32)
            item["features"] = per_second_torch(raw).to(torch.float32)
        return item

    def _calibration_of(self, tid: str, start: int) -> tuple[torch.Tensor, float, float]:
        """The pre-outage calibration of the window at ``start`` (cached per worker)."""
        key = (tid, start)
        if key not in self._calibrations:
            p = OutageProtocol()
            s = self.shards.get(tid)
            lo = max(0, start - p.max_context_s)
            hi = max(start, min(p.min_context_s, len(s["labels"]) - 1))
            R, a, b = calibration(
                np.asarray(s["features"][lo:hi, PREINT], dtype=np.float64),
                np.asarray(s["labels"][lo : hi + 1, 0], dtype=np.float64),
                hi - lo,
                CALIBRATED[self.alignment],
            )
            self._calibrations[key] = (torch.from_numpy(R), a, b)
        return self._calibrations[key]

    def _rotations_of(self, tid: str) -> torch.Tensor:
        """Per-second rotations ``(n, 3, 3)`` of a trajectory (cached per worker)."""
        if tid not in self._rotations:
            s = self.shards.get(tid)
            R = rotations(
                self.alignment,
                np.asarray(s["features"][:, PREINT]),
                np.asarray(s["labels"][:, 0]),
                np.asarray(s["mag"]),
            )
            self._rotations[tid] = torch.from_numpy(R)
        return self._rotations[tid]
