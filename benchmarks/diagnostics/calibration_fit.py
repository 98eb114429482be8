"""What each part of DVSE's pre-outage calibration buys, with nothing learned.

    python benchmarks/diagnostics/calibration_fit.py WORKDIR [--data test:60 --data phone:30 ...]
    python benchmarks/diagnostics/calibration_fit.py WORKDIR --recordings phone

DVSE's pre-outage calibration (model.baselines.alignment.calibration) fits the context's
GNSS speed changes on the horizontal specific force. Two parts of that fit can be turned
off (model.baselines.alignment.CALIBRATED): the GNSS delay (a phone's GNSS speed is late
behind its IMU; taken as on time, a late speed shrinks the fitted scale) and the recent
offset (the offset weighted toward the outage start; off, every context second alike).
This scores the calibration alone (the calibrated forward axis integrated from the outage
start) in each of the four kinds on the outage windows of the latest split's data
selections, beside ``constant_speed``: velocity MAE against GNSS (m/s, mean over windows)
and, for each other kind, the paired difference of the default kind against it with its
95 % bootstrap interval over drives (model.confidence); and the delays the fit chose
(median and 10th-90th percentile over the windows' contexts) with the scale ``a`` on time
and fitted.

With ``--recordings NAME``, the evidence for the delay per whole trajectory instead: the
least-squares slope and R² of each second's GNSS speed change on the forward specific force
``L`` seconds earlier, for L = 0, 1, 2 (a late receiver explains more of its speed changes
at L > 0).

Data (``NAME:HORIZON``): ``test`` (the split's test trajectories), ``val`` (its validation
trajectories, on which the offset's time constant was chosen), ``kitti`` (the
evaluation-only KITTI drives in a seeded random phone pose, as the benchmark's block),
``phone`` (the evaluation-only real phone recordings).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from model.baselines.alignment import CALIBRATED, Fit, calibration, calibration_and_delay
from model.benchmark import BLOCK
from model.confidence import DriveBootstrap, interval
from model.diagnostic_data import DATA, trajectories
from model.networks import PREINT
from model.outage import outage_windows
from model.runs import selected_trajectories
from model.shards import Shards
from model.streaming import MAX_SPEED
from pipeline.queries import sql_text
from pipeline.settings import Workspace, load_settings
from pipeline.splits import resolve

DEFAULT = ("test:60", "test:30", "kitti:30", "phone:30", "phone:60")
KINDS = tuple(CALIBRATED)  # the default first


def score(workdir: Path, name: str, horizon: int, fits: dict[str, Fit] = CALIBRATED) -> dict:
    lake = load_settings(workdir=workdir).open_lake()
    digest, _ = resolve(lake)  # the latest `dvse splits`, as `dvse train` uses
    tids = trajectories(lake, digest, name)
    drive = {t: u for t, _, u in lake.connect().sql(sql_text("trajectory_groups")).fetchall()}
    placement = BLOCK["kitti"].placement(lake, tids) if name == "kitti" else None
    shards = Shards(Workspace(workdir).shards)
    ws = outage_windows(shards, tids, horizon, placement=placement)
    out: dict = {"windows": len(ws), "drives": len({drive[t] for t in ws.trajectory})}
    if not len(ws):
        return out
    kinds = tuple(fits)
    errs: dict[str, list[float]] = {k: [] for k in ("constant_speed", *kinds)}
    delays, scales = [], {k: [] for k in kinds}
    for i in range(len(ws)):
        c, speeds, gnss = int(ws.context[i]), ws.speeds[i], ws.gnss[i]
        pre = ws.features[i][:, PREINT].astype(np.float64)  # the phone's own axes
        errs["constant_speed"].append(float(np.nanmean(np.abs(gnss - speeds[-1]))))
        for kind in kinds:
            R, a, b, d = calibration_and_delay(pre[:c], speeds, c, fits[kind])
            v = np.clip(speeds[-1] + np.cumsum(a * (pre[c:] @ R[1]) + b), 0.0, MAX_SPEED)
            errs[kind].append(float(np.nanmean(np.abs(gnss - v))))
            scales[kind].append(a)
            if kind == kinds[0]:  # the default, whose fit tries every delay
                delays.append(d)
    e = {k: np.asarray(v) for k, v in errs.items()}
    boot = DriveBootstrap(np.asarray([drive[t] for t in ws.trajectory]))
    ok, ones = np.ones(len(ws), dtype=bool), np.ones(len(ws))
    out["mae"] = {k: float(v.mean()) for k, v in e.items()}
    out["difference"] = {}
    for kind in kinds[1:]:
        diff, reps = boot.ratio(e[kinds[0]] - e[kind], ones, ok)
        out["difference"][kind] = (diff, *interval(reps))
    out["delay"] = tuple(float(x) for x in np.nanpercentile(np.asarray(delays), [50, 10, 90]))
    out["scale"] = {k: float(np.median(v)) for k, v in scales.items()}
    return out


def recordings(workdir: Path, name: str, lags=(0, 1, 2)) -> list[tuple[str, int, list]]:
    """Per trajectory of ``name``: its id, length and ``(lag, slope, r2)`` per lag."""
    lake = load_settings(workdir=workdir).open_lake()
    digest, _ = resolve(lake)
    shards = Shards(Workspace(workdir).shards)
    out = []
    for tid in selected_trajectories(lake, digest, DATA[name]):
        s = shards.get(tid)
        speed = np.asarray(s["labels"][:, 0], dtype=np.float64)
        pre = np.asarray(s["features"][:, PREINT], dtype=np.float64)
        n = len(speed) - 1
        R, _, _ = calibration(pre[:n], speed, n, CALIBRATED["calibrated_on_time"])
        f, dv = pre[:n] @ R[1], np.diff(speed)
        fits = []
        for lag in lags:
            x, y = f[: n - lag], dv[lag:]
            ok = np.isfinite(x) & np.isfinite(y)
            slope, icpt = np.polyfit(x[ok], y[ok], 1)
            r2 = (
                1.0
                - ((slope * x[ok] + icpt - y[ok]) ** 2).sum() / ((y[ok] - y[ok].mean()) ** 2).sum()
            )
            fits.append((lag, float(slope), float(r2)))
        out.append((tid, n, fits))
    return out


def _data(ap: argparse.ArgumentParser, item: str) -> tuple[str, str, str]:
    name, sep, h = item.partition(":")
    if name not in DATA or not h.isdigit():
        ap.error(f"--data {item!r}: expected NAME:HORIZON with NAME one of {list(DATA)}")
    return name, sep, h


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("workdir", type=Path)
    ap.add_argument(
        "--data",
        action="append",
        metavar="NAME:HORIZON",
        help=f"data and horizon, repeatable (NAME one of {', '.join(DATA)}) "
        f"[default: {' '.join(DEFAULT)}]",
    )
    ap.add_argument(
        "--recordings",
        choices=sorted(DATA),
        help="instead: slope and R² of GNSS speed changes on the force 0-2 s earlier, "
        "per whole trajectory of this data",
    )
    ap.add_argument(
        "--tau-sweep",
        action="store_true",
        help="instead: the default calibration with the offset's time constant 10, 20, 30, "
        "60 s and none (every second alike)",
    )
    args = ap.parse_args(argv)
    if args.tau_sweep:
        taus = (10.0, 20.0, 30.0, 60.0, None)
        fits = {f"{t:g} s" if t else "none": Fit(offset_tau_s=t) for t in taus}
        print("| data | windows | constant_speed | " + " | ".join(f"τ {k}" for k in fits) + " |")
        print("|---" * (3 + len(fits)) + "|")
        for item in args.data or DEFAULT:
            name, _, h = _data(ap, item)
            r = score(args.workdir, name, int(h), fits)
            cells = (
                [f"{r['mae'][k]:.3f}" for k in ("constant_speed", *fits)] if r["windows"] else []
            )
            print(f"| {name} {h} s | {r['windows']} | " + " | ".join(cells) + " |")
        return
    if args.recordings:
        print(
            "| trajectory | seconds | "
            + " | ".join(f"lag {k} s: slope, R²" for k in (0, 1, 2))
            + " |"
        )
        print("|---|---|---|---|---|")
        for tid, n, fits in recordings(args.workdir, args.recordings):
            cells = " | ".join(f"{sl:.2f}, {r2:.2f}" for _, sl, r2 in fits)
            print(f"| {tid[:12]} | {n} | {cells} |")
        return
    short = {k: k.removeprefix("calibrated").strip("_") or "default" for k in KINDS}
    results = []
    for item in args.data or DEFAULT:
        name, _, h = _data(ap, item)
        results.append((f"{name} {h} s", score(args.workdir, name, int(h))))
    print("Velocity MAE against GNSS (m/s), the calibration alone:\n")
    print("| data | windows | drives | constant_speed | " + " | ".join(short.values()) + " |")
    print("|---" * (4 + len(KINDS)) + "|")
    for label, r in results:
        cells = [f"{r['mae'][k]:.3f}" for k in ("constant_speed", *KINDS)] if r["windows"] else []
        print(f"| {label} | {r['windows']} | {r['drives']} | " + " | ".join(cells) + " |")
    print("\nThe default minus each other kind, 95 % interval over drives:\n")
    print("| data | " + " | ".join(f"default - {short[k]}" for k in KINDS[1:]) + " |")
    print("|---" * len(KINDS) + "|")
    for label, r in results:
        cells = []
        for k in KINDS[1:] if r["windows"] else ():
            d, lo, hi = r["difference"][k]
            ci = "no interval" if not np.isfinite(lo) else f"[{lo:+.3f}, {hi:+.3f}]"
            cells.append(f"{d:+.3f} {ci}")
        print(f"| {label} | " + " | ".join(cells) + " |")
    print("\nThe fitted GNSS delay and the forward scale:\n")
    print("| data | delay s, median [10-90 %] | scale a on time | scale a, delay fitted |")
    print("|---|---|---|---|")
    for label, r in results:
        if r["windows"]:
            d50, d10, d90 = r["delay"]
            on_time = r["scale"]["calibrated_on_time"]
            print(
                f"| {label} | {d50:.2f} [{d10:.2f}, {d90:.2f}] | {on_time:.2f} | "
                f"{r['scale']['calibrated']:.2f} |"
            )


if __name__ == "__main__":
    main()
