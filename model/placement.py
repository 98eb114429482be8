"""Evaluation-time phone placement: a seeded random pose and phone-grade sensor errors.

A vehicle-frame source (KITTI's OXTS is bolted to the car) says nothing about placement
robustness. ``random_placement(seed)`` turns each trajectory into a phone ride: one pose
uniform on SO(3) per trajectory (the phone sits somewhere and stays), a zero-g offset up to
±60 mg and a zero-rate offset up to ±1 °/s per trajectory, and white noise of 150 µg/√Hz
and 0.005 °/s/√Hz, all drawn from ``(seed, trajectory)``: the same seed gives the same
perturbation.

:class:`Placement` is the one transform the training windows (model.dataset) and the
outage protocol (model.outage) both apply to a shard: the samples as the phone records
them (``float32``, the shards' type), the per-second inputs recomputed from them, and no
stored pose (the stored one is the sensor's, not this phone's: NaN). It places only the
trajectories it is given; a real phone recording is already a phone ride and stays as it
was recorded (model.runs.placement_of picks them).
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline import rotations as rot
from pipeline.constants import GRAVITY

Perturb = Callable[[str, np.ndarray, int], np.ndarray]


def random_placement(seed: int) -> Perturb:
    def perturb(trajectory_id: str, raw: np.ndarray, rate: int) -> np.ndarray:
        """``raw`` (n, rate, 6) seconds of one trajectory, as a phone would record them."""
        rng = np.random.default_rng([seed, zlib.crc32(trajectory_id.encode())])
        R_p_v = rot.random_rotation(rng).T  # vehicle (or sensor) frame to the phone frame
        acc_offset = rng.uniform(-1, 1, 3) * 0.060 * GRAVITY
        gyro_bias = np.deg2rad(rng.uniform(-1, 1, 3))
        acc_sigma = 150e-6 * GRAVITY * np.sqrt(rate / 2)
        gyro_sigma = np.deg2rad(0.005) * np.sqrt(rate / 2)
        out = np.empty_like(raw, dtype=np.float64)
        out[..., :3] = raw[..., :3] @ R_p_v.T + acc_offset
        out[..., 3:] = raw[..., 3:] @ R_p_v.T + gyro_bias
        out[..., :3] += rng.normal(0, acc_sigma, raw[..., :3].shape)
        out[..., 3:] += rng.normal(0, gyro_sigma, raw[..., 3:].shape)
        return out

    return perturb


@dataclass(frozen=True)
class Placement:
    """:func:`random_placement` of ``seed`` on the trajectories of ``placed``; the others
    as stored (see the module's docstring)."""

    seed: int
    placed: frozenset[str]

    def shard(self, trajectory_id: str, shard: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """A shard (model.shards.Shards.get) as this placement's phone records it."""
        if trajectory_id not in self.placed:
            return shard
        from model.features import per_second

        stored = np.asarray(shard["raw"])
        raw = random_placement(self.seed)(trajectory_id, stored.astype(np.float64), stored.shape[1])
        raw = raw.astype(stored.dtype)  # the shards' type (float32), as stored samples are
        labels = np.array(shard["labels"])  # a copy: the stored shard is left as it is
        labels[:, 3:6] = np.nan  # the stored pose is not this phone's
        return {**shard, "raw": raw, "features": per_second(raw), "labels": labels}
