"""What a trained DVSE does inside, on the test split of its run's lake:

* the error of ``dv`` at each position of the 10 s test windows (a loss that leaves one
  position unsupervised shows as a spike there);
* for a calibrated DVSE on the simulator (whose true pose the shards keep), the
  forward-axis error in degrees on the 60 s outage windows: of the pre-outage calibration
  alone, and of calibration and MTN together (each a mean over the outage's seconds),
  over all windows and split by whether the phone's pose moved inside the outage (where
  the calibration goes stale and only the MTN can follow);
* the velocity MAE at 30 s on each data block with each network's output switched off at
  evaluation (the noise network's ``N = 0``, the MTN's ``R = I``, both: the calibration
  and the turn observer), the turn observer off (model.turns), and all three off (the
  calibration alone), to see which part costs where (e.g. on real drives).

    python benchmarks/diagnostics/dvse_diagnostics.py WORKDIR RUN_ID
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from model.baselines.alignment import CALIBRATED, align_raw, calibration
from model.dataset import WindowDataset
from model.features import per_second
from model.networks import PREINT
from model.outage import (
    POSE_MOVED_DEG,
    OutageProtocol,
    outage_windows,
    rollout,
    true_forward_turn,
    window_starts,
)
from model.runs import load_model, selected_trajectories
from model.shards import Shards
from pipeline.lake import Lake
from pipeline.rotations import quat_vector_to_matrix
from pipeline.settings import Workspace, load_settings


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
    """Degrees between the estimated and the true forward axis, each a mean over the
    outage's seconds, and how far the true axis moves in the outage (a slip or a
    handling: the context's calibration goes stale), per outage window."""
    shards, p = Shards(root), OutageProtocol()
    cal, net, moved = [], [], []
    for tid in selected_trajectories(lake, digest, "test"):
        s = shards.get(tid)
        labels = np.asarray(s["labels"], dtype=np.float64)
        for start in window_starts(len(labels) - 1, horizon, p):
            q = labels[start : start + horizon, 3:6]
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
            true = quat_vector_to_matrix(q)[:, 1]  # the true forward axis, per second
            cal.append(_degrees(true @ R_cal[1]).mean())
            fwd = R_mtn[:, 1, :] @ R_cal  # each second's forward axis, phone coordinates
            fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
            net.append(_degrees((fwd * true).sum(axis=1)).mean())
            moved.append(true_forward_turn(q))
    return np.asarray(cal), np.asarray(net), np.asarray(moved)


def _degrees(cos: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def switched_off(model, lake: Lake, root: Path, digest: str, horizon: int = 30) -> dict:
    """Velocity MAE against GNSS on each data block of the benchmark (model.benchmark
    .BLOCKS) with the trained networks as they are and with each switched off at
    evaluation (``N = 0``; ``R = I``, the calibrated frame; both; the turn observer;
    all three: the calibration alone):
    ``{block: (windows, {variant: mae})}``. Which network's output costs where."""
    from model.benchmark import BLOCKS

    shards, out = Shards(root), {}
    for b in BLOCKS:
        tids = selected_trajectories(lake, digest, b.selection)
        w = outage_windows(
            shards, tids, horizon, placement=b.placement(lake, tids), alignment=model.alignment
        )
        ok = np.isfinite(w.gnss).all(axis=1) if len(w) else np.zeros(0, dtype=bool)
        if not ok.any():
            continue
        maes = {}
        for name, off in {
            "trained": (),
            "N = 0": ("noise",),
            "R = I": ("mtn",),
            "both off": ("noise", "mtn"),
            "turns off": ("turns",),
            "all off": ("noise", "mtn", "turns"),
        }.items():
            if "turns" in off and model.turns is None:
                continue  # no observer to switch off
            with model.parts(**dict.fromkeys(off)):
                v = rollout(model, w)
            maes[name] = float(np.abs(v[ok] - w.gnss[ok]).mean())
        out[b.name] = (int(ok.sum()), maes)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("workdir", type=Path)
    ap.add_argument("run_id")
    args = ap.parse_args()
    lake = load_settings(workdir=args.workdir).open_lake().init()
    root = Workspace(args.workdir).shards
    model, meta = load_model(args.workdir / "runs" / args.run_id)
    pos, n = per_position(model, lake, root, meta["dataset_digest"])
    print(f"|dv error| by position in {n} test windows (m/s): " + " ".join(f"{e:.3f}" for e in pos))
    if hasattr(model, "noise") and hasattr(model, "mtn"):
        print("velocity MAE against GNSS, 30 s outages, networks switched off at evaluation:")
        for block, (n, maes) in switched_off(model, lake, root, meta["dataset_digest"]).items():
            cells = ", ".join(f"{k} {v:.3f}" for k, v in maes.items())
            print(f"  {block} ({n} windows): {cells}")
    if getattr(model, "mtn", None) is None or model.alignment not in CALIBRATED:
        return
    cal, net, moved = axis_errors(model, lake, root, meta["dataset_digest"])
    if not len(cal):
        print("forward axis: no test window with a known true pose")
        return
    groups = (
        ("", np.ones(len(cal), dtype=bool)),
        (f", pose moved > {POSE_MOVED_DEG:g}° in the outage", moved > POSE_MOVED_DEG),
        (f", pose held (≤ {POSE_MOVED_DEG:g}°)", moved <= POSE_MOVED_DEG),
    )
    for label, keep in groups:
        for name, a in (("calibration", cal[keep]), ("calibration + MTN", net[keep])):
            if len(a):
                print(
                    f"forward-axis error{label}, {name}: median {np.median(a):.2f}°, 90th "
                    f"percentile {np.percentile(a, 90):.2f}° over {len(a)} windows of 60 s"
                )


if __name__ == "__main__":
    main()
