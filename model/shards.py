"""Training data on disk: per-trajectory shards of per-second inputs, and windows over them.

``build`` turns every committed trajectory of the lake that has no shard yet (or one of an
older ``SHARD_VERSION``) into

    <datasets>/seconds/<trajectory_id>/raw.npy       float32 (n_seconds, rate, 6) resampled IMU
                                      /features.npy  float32 (n_seconds, 39) model.features
                                      /labels.npy    float32 (n_seconds, 6) speed, labeled, truth,
                                                     truth pose (qx, qy, qz)
                                      /mag.npy       float32 (n_seconds, 3) magnetometer (µT,
                                                     phone frame) at each second's middle;
                                                     NaN where the upload has none
                                      /meta.json     rate, n_seconds, feature names

one upload at a time (memory stays bounded by the largest upload; its rows are read from
the lake's Delta tables by day partition and upload) and each shard by an
atomic folder rename, so an interrupted build resumes where it stopped. Windows are read
from memory-mapped shards: a window of ``W`` seconds starting at ``s`` uses seconds
``s .. s + W`` (``W + 1`` labels give ``W`` speed changes).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.compute as pc

from model.features import FEATURES, per_second, resample
from pipeline import atomic
from pipeline.constants import RATE
from pipeline.lake import Lake
from pipeline.queries import sql_text

SHARD_VERSION = 2  # 2: mag.npy
LABELS = ["speed_mps", "labeled", "truth_speed_mps", "truth_qx", "truth_qy", "truth_qz"]


@dataclass
class BuildSummary:
    built: int = 0
    skipped: int = 0
    seconds: int = 0
    bytes: int = 0


def shard_dir(root: Path, trajectory_id: str) -> Path:
    return root / "seconds" / trajectory_id


def write_shard(
    root: Path,
    tid: str,
    raw: np.ndarray,
    labels: np.ndarray,
    rate: int,
    mag: np.ndarray | None = None,
    features: np.ndarray | None = None,
) -> int:
    """One trajectory's shard, atomically; ``features`` default to model.features of the
    stored ``raw`` (tests pass their own), ``mag`` to NaN (no magnetometer)."""
    target = shard_dir(root, tid)
    raw = raw.astype(np.float32)  # features from the stored samples: reproducible
    n = raw.shape[0]
    with atomic.directory(target, replace=True) as tmp:  # an outdated shard is rebuilt
        np.save(tmp / "raw.npy", raw)
        np.save(tmp / "features.npy", per_second(raw) if features is None else features)
        np.save(tmp / "labels.npy", labels.astype(np.float32))
        np.save(tmp / "mag.npy", np.full((n, 3), np.nan, np.float32) if mag is None else mag)
        (tmp / "meta.json").write_text(
            json.dumps(
                {
                    "shard_version": SHARD_VERSION,
                    "rate": rate,
                    "n_seconds": int(raw.shape[0]),
                    "features": FEATURES,
                    "labels": LABELS,
                }
            )
        )
    return sum(p.stat().st_size for p in target.iterdir())


def build(
    lake: Lake,
    root: Path,
    rate: int = RATE,
    on_trajectory: Callable[[str, bool], None] | None = None,
) -> BuildSummary:
    """Shards for the lake's committed trajectories that have none yet, or an outdated
    one (incremental)."""
    con = lake.connect()
    rows = con.sql(sql_text("trajectories_by_upload")).fetchall()
    summary = BuildSummary()
    by_upload: dict[tuple[str, str], list[tuple[str, int]]] = {}
    for tid, h, day, n in rows:
        if _current(shard_dir(root, tid)):
            summary.skipped += 1
            if on_trajectory:
                on_trajectory(tid, False)
            continue
        by_upload.setdefault((h, day), []).append((tid, n))
    tables = {t: lake.dataset(t) for t in ("imu", "gnss")} if by_upload else {}
    for (h, day), trajs in by_upload.items():
        imu, gnss = (tables[t].to_table(filter=_of_upload(h, day)) for t in ("imu", "gnss"))
        for tid, n in trajs:
            raw = np.concatenate([_sensor(imu, tid, s, n, rate) for s in ("acc", "gyro")], axis=-1)
            mag = _sensor(imu, tid, "mag", n, 1)[:, 0]
            summary.bytes += write_shard(root, tid, raw, _labels(gnss, tid, n), rate, mag)
            summary.built += 1
            summary.seconds += n
            if on_trajectory:
                on_trajectory(tid, True)
    return summary


def _of_upload(h: str, day: str):
    """The rows of one upload: its day's partition, then its files and row groups (the
    ``upload_hash`` statistics prune the rest)."""
    return (pc.field("day") == day) & (pc.field("upload_hash") == h)


def _current(d: Path) -> bool:
    meta = d / "meta.json"
    return meta.exists() and json.loads(meta.read_text()).get("shard_version") == SHARD_VERSION


def _sensor(imu, tid: str, sensor: str, n: int, rate: int) -> np.ndarray:
    """``(n, rate, 3)`` resampled samples of one sensor; NaN where the sensor is absent."""
    mask = pc.and_(
        pc.equal(imu.column("trajectory_id"), tid), pc.equal(imu.column("sensor"), sensor)
    )
    sub = imu.filter(mask)
    if sub.num_rows == 0:
        return np.full((n, rate, 3), np.nan)
    t = sub.column("t_ns").to_numpy()
    xyz = np.stack([sub.column(c).to_numpy() for c in ("x", "y", "z")], axis=-1)
    order = np.argsort(t, kind="stable")
    return resample(t[order], xyz[order].astype(np.float64), n, rate)


def _labels(gnss, tid: str, n: int) -> np.ndarray:
    sub = gnss.filter(pc.equal(gnss.column("trajectory_id"), tid))
    out = np.full((n, len(LABELS)), np.nan, dtype=np.float32)
    sec = sub.column("sec").to_numpy()
    out[sec, 0] = sub.column("speed_mps").to_numpy(zero_copy_only=False)
    out[sec, 1] = sub.column("labeled").to_numpy(zero_copy_only=False)
    for i, name in enumerate(LABELS[2:], start=2):
        if name in sub.column_names:  # lakes written before a column existed lack it
            out[sec, i] = sub.column(name).to_numpy(zero_copy_only=False)
    return out


class Shards:
    """Memory-mapped shards, opened lazily (safe to share with DataLoader workers)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self._open: dict[str, dict[str, np.ndarray]] = {}

    def get(self, tid: str) -> dict[str, np.ndarray]:
        if tid not in self._open:
            d = shard_dir(self.root, tid)
            if not _current(d):
                raise FileNotFoundError(f"{d}: no current shard (run `dvse dataset build`)")
            self._open[tid] = {
                k: np.load(d / f"{k}.npy", mmap_mode="r")
                for k in ("raw", "features", "labels", "mag")
            }
        return self._open[tid]

    def window(self, tid: str, start: int, window_s: int) -> dict[str, np.ndarray]:
        """Seconds ``start .. start + window_s`` of a trajectory, with Δv and V_r."""
        s = self.get(tid)
        sl = slice(start, start + window_s + 1)
        labels = np.asarray(s["labels"][sl])
        speed = labels[:, 0]
        return {
            "raw": np.asarray(s["raw"][start : start + window_s]),
            "features": np.asarray(s["features"][start : start + window_s]),
            "speed": speed[1:],  # GNSS speed at the end of each second
            "dv": np.diff(speed),  # the per-second label
            "v_r": speed[:1],  # reference velocity: the window's first frame
            "truth": labels[1:, 2],
        }
