"""A synthetic lake whose trajectories, devices and labels are known exactly: no drive
simulated, the rows written as ingestion commits them. For the split tests
(tests/pipeline/splits) and the lake's scale benchmark (benchmarks/performance/bench_lake.py).
"""

from __future__ import annotations

import numpy as np

from pipeline.lake import Lake, UploadRows, arrow_table


def make_lake(
    root,
    n_traj: int = 60,
    n_devices: int = 12,
    n_drivers: int = 6,
    seed: int = 0,
    gap_every: int = 0,
    evaluation_only: frozenset[int] = frozenset(),
    training_only: frozenset[int] = frozenset(),
    real: frozenset[int] | None = None,
    pieces: int = 1,
    commit_every: int = 16,
) -> Lake:
    """``n_traj`` trajectories ``t000 ...``, ``pieces`` consecutive ones per upload (a drive
    cut into pieces); trajectory ``i`` on device ``i % n_devices``, driver ``i % n_drivers``;
    ``commit_every`` uploads per commit, as ``dvse ingest`` batches them; ``real``: the
    real drives (default: the training-only ones), the others simulated."""
    real = training_only if real is None else real
    rng = np.random.default_rng(seed)
    lake = (root if isinstance(root, Lake) else Lake(root)).init()
    drives: dict[str, tuple[dict, dict]] = {}
    for i in range(n_traj):
        h = f"{i // pieces:064x}"
        tid = f"t{i:03d}"
        n_sec = int(rng.integers(30, 90))
        labeled = np.ones(n_sec, dtype=bool)
        if gap_every:
            labeled[gap_every::gap_every] = False
        traj = {
            "trajectory_id": [tid],
            "upload_hash": [h],
            "day": ["2026-03-01"],
            "segment_index": [i % pieces],
            "driver_pseudonym": [f"dri_{i % n_drivers}"],
            "device_pseudonym": [f"dev_{i % n_devices}"],
            "device_class": ["phone-100hz"],
            "source_format": ["canonical"],
            "frame": ["phone"],
            "imu_rate_hz": [100.0],
            "n_seconds": [n_sec],
            "n_labeled": [int(labeled.sum())],
            "has_truth": [False],
            "cut_before": ["privacy_zone"],
            "cut_after": ["privacy_zone"],
            "evaluation_only": [i in evaluation_only],
            "training_only": [i in training_only],
            "simulated": [i not in real],
        }
        gnss = {
            "trajectory_id": [tid] * n_sec,
            "upload_hash": [h] * n_sec,
            "day": ["2026-03-01"] * n_sec,
            "sec": np.arange(n_sec, dtype=np.int32),
            "labeled": labeled,
            "speed_mps": np.full(n_sec, 10.0, np.float32),
            "speed_accuracy_mps": np.full(n_sec, 0.3, np.float32),
            "horizontal_accuracy_m": np.full(n_sec, 3.0, np.float32),
            "fix_offset_ms": np.zeros(n_sec, np.int32),
            "truth_speed_mps": np.full(n_sec, np.nan, np.float32),
            **{f"truth_q{a}": np.full(n_sec, np.nan, np.float32) for a in "xyz"},
        }
        if h not in drives:
            drives[h] = ({k: [] for k in traj}, {k: [] for k in gnss})
        for table, part in zip(drives[h], (traj, gnss), strict=True):
            for k, v in part.items():
                table[k].extend(list(v))
    batch = []
    for h, (traj, gnss) in drives.items():
        n_sec = len(gnss["sec"])
        manifest = {
            "upload_hash": h,
            "day": "2026-03-01",
            "status": "ingested",
            "source_format": "canonical",
            "n_acc": 0,
            "n_gyro": 0,
            "n_mag": 0,
            "n_fixes": n_sec,
            "n_trajectories": len(traj["trajectory_id"]),
            "n_seconds": n_sec,
            "n_dropped": 0,
            "dropped": "{}",
            "reason_code": None,
            "reason": None,
            "schema_version": 2,
        }
        tables = {
            "trajectories": arrow_table("trajectories", traj),
            "gnss": arrow_table("gnss", gnss),
        }
        batch.append(UploadRows(h, manifest, tables))
    for i in range(0, len(batch), commit_every):  # as ingestion commits a batch of uploads
        lake.commit_uploads(batch[i : i + commit_every])
    return lake
