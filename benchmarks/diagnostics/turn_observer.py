"""How the turn observer's constants were chosen (model.turns), and what it buys a run.

    python benchmarks/diagnostics/turn_observer.py WORKDIR RUN_ID [--drift 0.02 0.05]
        [--noise 0.3 0.5] [--leak 0 0.1 0.2 0.4] [--data val:60 --data phone:30 ...]

The trained DVSE of ``RUN_ID`` (its networks as trained) is streamed over the outage
windows of each data block with the observer off and with each combination of the given
constants (the others as the run's), and scored against GNSS: velocity MAE (m/s,
mean over windows), beside ``constant_speed``, and the paired difference to the observer
off with its 95 % bootstrap interval over drives (model.confidence).

With ``--recordings NAME``, the evidence that a turn tells the speed, per whole trajectory
of ``NAME`` (hindsight, nothing held out): in the calibrated frame fitted on the whole
trajectory, the least-squares fit ``lat = c (-vbar w) + e`` over its seconds turning
faster than :attr:`model.turns.TurnConfig.min_yaw_rate`, with its R².

Data (``NAME:HORIZON``): ``val`` (the run's validation trajectories, where the constants
are chosen), ``test`` (its test split: for the final table only), ``kitti`` (the
evaluation-only KITTI drives in the benchmark's seeded random phone pose), ``phone`` (the
evaluation-only real phone recordings).
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np

from model.benchmark import BLOCK
from model.confidence import DriveBootstrap, interval
from model.diagnostic_data import DATA, trajectories
from model.evaluate import constant_speed
from model.outage import outage_windows, rollout
from model.runs import load_model
from model.shards import Shards
from model.turns import TurnConfig, TurnObserver
from pipeline.queries import sql_text
from pipeline.settings import Workspace, load_settings

DEFAULT_DATA = ("val:60", "val:30", "phone:30", "phone:60", "kitti:30")


def per_window_mae(v: np.ndarray, gnss: np.ndarray) -> np.ndarray:
    """Each window's mean |v - GNSS| over its outage seconds with a GNSS speed."""
    return np.nanmean(np.abs(v - gnss), axis=1)


def score(model, workdir: Path, digest: str, name: str, horizon: int, configs: list) -> dict:
    """``{"windows", "drives", "constant_speed", "off", "configs": [(cfg, mae, diff, lo,
    hi)]}`` for one data block."""
    lake = load_settings(workdir=workdir).open_lake()
    drive = {t: u for t, _, u in lake.connect().sql(sql_text("trajectory_groups")).fetchall()}
    tids = trajectories(lake, digest, name)
    w = outage_windows(
        Shards(Workspace(workdir).shards),
        tids,
        horizon,
        placement=BLOCK["kitti"].placement(lake, tids) if name == "kitti" else None,
        alignment=model.alignment,
    )
    out = {"windows": len(w), "drives": len({drive[t] for t in w.trajectory}), "configs": []}
    if not len(w):
        return out
    with model.parts(turns=None):
        off = per_window_mae(rollout(model, w), w.gnss)
    boot = DriveBootstrap(np.asarray([drive[t] for t in w.trajectory]))
    ones, ok = np.ones(len(w)), np.ones(len(w), dtype=bool)
    for cfg in configs:
        with model.parts(turns=TurnObserver(cfg)):
            e = per_window_mae(rollout(model, w), w.gnss)
        diff, reps = boot.ratio(e - off, ones, ok)
        out["configs"].append((cfg, float(e.mean()), diff, *interval(reps)))
    const = per_window_mae(constant_speed(w), w.gnss)
    out["constant_speed"], out["off"] = float(const.mean()), float(off.mean())
    return out


def recordings(workdir: Path, digest: str, name: str) -> list[tuple[str, int, float, float, float]]:
    """Per trajectory of ``name``: id, turning seconds, ``c``, ``e`` and R² (see above)."""
    import torch

    from model.baselines.alignment import calibrate_raw, calibration
    from model.features import per_second
    from model.turns import lateral_and_yaw

    lake, shards = load_settings(workdir=workdir).open_lake(), Shards(Workspace(workdir).shards)
    out = []
    for tid in trajectories(lake, digest, name):
        s = shards.get(tid)
        speed = np.asarray(s["labels"][:, 0], dtype=np.float64)
        raw = np.asarray(s["raw"], dtype=np.float64)
        n = min(len(raw), len(speed) - 1)
        R, a, b = calibration(raw[:n, :, :3].mean(axis=1), speed, n)
        feats = per_second(calibrate_raw(torch.from_numpy(raw[:n]), torch.from_numpy(R), a, b))
        lat, yaw = (x.numpy() for x in lateral_and_yaw(torch.from_numpy(feats)))
        x = -(speed[:n] + speed[1 : n + 1]) / 2 * yaw
        ok = np.isfinite(x) & (np.abs(yaw) >= TurnConfig().min_yaw_rate)
        if ok.sum() < 3:
            continue
        c, e = np.polyfit(x[ok], lat[ok], 1)
        r2 = 1.0 - np.var(lat[ok] - (c * x[ok] + e)) / np.var(lat[ok])
        out.append((tid, int(ok.sum()), float(c), float(e), float(r2)))
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("workdir", type=Path)
    ap.add_argument("run_id")
    d = TurnConfig()
    ap.add_argument("--drift", type=float, nargs="+", default=[d.drift], help="(m/s)^2 a second")
    ap.add_argument("--noise", type=float, nargs="+", default=[d.lateral_noise], help="m/s^2")
    ap.add_argument("--leak", type=float, nargs="+", default=[d.leak])
    ap.add_argument("--data", action="append", metavar="NAME:HORIZON", help=f"of {list(DATA)}")
    ap.add_argument(
        "--recordings",
        choices=sorted(DATA),
        help="instead: how well lat = c (-v w) + e fits each whole trajectory of this data",
    )
    args = ap.parse_args(argv)
    model, meta = load_model(args.workdir / "runs" / args.run_id)
    if args.recordings:
        print("| trajectory | turning seconds | c | e (m/s²) | R² |\n|---|---|---|---|---|")
        for tid, n, c, e, r2 in recordings(args.workdir, meta["dataset_digest"], args.recordings):
            print(f"| {tid[:12]} | {n} | {c:.2f} | {e:+.2f} | {r2:.2f} |")
        return
    if not hasattr(model, "turns") or model.alignment is None:
        ap.error(f"run {args.run_id}: not a calibrated DVSE, no turn observer to measure")
    configs = [
        model.cfg.turns.model_copy(update={"drift": q, "lateral_noise": s, "leak": k, "use": True})
        for q, s, k in itertools.product(args.drift, args.noise, args.leak)
    ]
    print("Velocity MAE against GNSS (m/s); the observer on minus off, 95 % interval over drives\n")
    cols = ("data", "windows", "drives", "constant_speed", "observer off", "drift", "noise")
    print("| " + " | ".join((*cols, "leak", "on", "on - off")) + " |")
    print("|---" * 10 + "|")
    for item in args.data or DEFAULT_DATA:
        name, _, h = item.partition(":")
        if name not in DATA or not h.isdigit():
            ap.error(f"--data {item!r}: expected NAME:HORIZON with NAME one of {list(DATA)}")
        r = score(model, args.workdir, meta["dataset_digest"], name, int(h), configs)
        if not r["windows"]:
            print(f"| {name} {h} s | 0 | | | | | | | | |")
            continue
        head = (
            f"| {name} {h} s | {r['windows']} | {r['drives']} "
            f"| {r['constant_speed']:.3f} | {r['off']:.3f}"
        )
        for cfg, mae, diff, lo, hi in r["configs"]:
            print(
                f"{head} | {cfg.drift:g} | {cfg.lateral_noise:g} | {cfg.leak:g} | {mae:.3f} "
                f"| {diff:+.3f} [{lo:+.3f}, {hi:+.3f}] |"
            )
            head = "| | | | |"


if __name__ == "__main__":
    main()
