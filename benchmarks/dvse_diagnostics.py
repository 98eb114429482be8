"""What a trained DVSE does inside, on the test split of its run's lake:

* the error of ``dv`` at each position of the 10 s test windows (a loss that leaves one
  position unsupervised shows as a spike there);
* for a calibrated DVSE on the simulator (whose true pose the shards keep), the
  forward-axis error in degrees on the 60 s outage windows: of the pre-outage calibration
  alone, and of calibration and MTN together (mean over each outage's seconds).

    python benchmarks/dvse_diagnostics.py WORKDIR RUN_ID
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from model.baselines.alignment import CALIBRATED, align_raw, calibration
from model.dataset import Shards
from model.experiment import load_model, selected_trajectories
from model.features import per_second
from model.networks import PREINT
from model.outage import OutageProtocol, window_starts
from model.windows import WindowDataset
from pipeline.lake import Lake
from pipeline.rotations import quat_to_matrix
from pipeline.settings import Workspace


def per_position(model, lake: Lake, root: Path, digest: str) -> tuple[np.ndarray, int]:
    ds = WindowDataset.from_lake(lake, root, digest, "test", model.alignment)
    errs = []
    with torch.no_grad():
        for b in torch.utils.data.DataLoader(ds, batch_size=512):
            errs.append((model(b["features"], b["v_r"])["dv"] - b["dv"]).abs())
    err = torch.cat(errs)
    ok = torch.isfinite(err).all(dim=1)
    return err[ok].mean(dim=0).numpy(), int(ok.sum())


def axis_errors(model, lake: Lake, root: Path, digest: str, horizon: int = 60):
    """Degrees between the estimated and the true forward axis, per outage window."""
    shards, p = Shards(root), OutageProtocol()
    cal, net = [], []
    for tid in selected_trajectories(lake, digest, "test"):
        s = shards.get(tid)
        labels = np.asarray(s["labels"], dtype=np.float64)
        for start in window_starts(len(labels) - 1, horizon, p):
            q = labels[start, 3:6]
            if not (np.isfinite(q).all() and np.isfinite(labels[start, 0])):
                continue
            c = min(start, p.max_context_s)
            speeds = labels[start - c : start + 1, 0]
            feats = np.asarray(s["features"][start - c : start, PREINT], dtype=np.float64)
            R_cal, _, _ = calibration(feats, speeds, c, CALIBRATED[model.alignment])
            raw = np.asarray(s["raw"][start - c : start + horizon], dtype=np.float64)
            x = torch.from_numpy(per_second(align_raw(raw, speeds, kind=model.alignment, init_s=c)))
            with torch.no_grad():
                R_mtn = model.mtn(x[None].float())[0, c:].double().numpy()
            true = quat_to_matrix(np.concatenate([[np.sqrt(max(0.0, 1 - q @ q))], q]))[1]
            cal.append(np.degrees(np.arccos(np.clip(R_cal[1] @ true, -1, 1))))
            fwd = R_mtn[:, 1, :] @ R_cal  # each second's forward axis, phone coordinates
            fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
            net.append(np.degrees(np.arccos(np.clip(fwd @ true, -1, 1))).mean())
    return np.asarray(cal), np.asarray(net)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("workdir", type=Path)
    ap.add_argument("run_id")
    args = ap.parse_args()
    lake = Lake(args.workdir / "lake").init()
    root = Workspace(args.workdir).shards
    model, meta = load_model(args.workdir / "runs" / args.run_id)
    pos, n = per_position(model, lake, root, meta["dataset_digest"])
    print(f"|dv error| by position in {n} test windows (m/s): " + " ".join(f"{e:.3f}" for e in pos))
    if getattr(model, "mtn", None) is None or model.alignment not in CALIBRATED:
        return
    cal, net = axis_errors(model, lake, root, meta["dataset_digest"])
    if not len(cal):
        print("forward axis: no test window with a known true pose")
        return
    for name, a in (("calibration", cal), ("calibration + MTN", net)):
        print(
            f"forward-axis error, {name}: median {np.median(a):.2f}°, 90th percentile "
            f"{np.percentile(a, 90):.2f}° over {len(a)} windows of 60 s"
        )


if __name__ == "__main__":
    main()
