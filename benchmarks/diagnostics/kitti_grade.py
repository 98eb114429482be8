"""How much of an outage's error on KITTI is the road's grade, which no phone sees?

    python benchmarks/diagnostics/kitti_grade.py [--tar PATH] [--horizon 30] [--min-frames 600]

A phone fixed in a car measures specific force in the car's body frame, where the road's
grade and the body's pitch put ``g sin(pitch)`` on the forward axis. KITTI's OXTS INS
reports both that (``ax ay az``, what pipeline/formats/kitti.py reads) and the same force
in its level frame (``af al au``: heading-aligned, horizontal, attitude taken out with the
INS's own pitch and roll). This scores DVSE's pre-outage calibration alone
(model.baselines.alignment.calibration_and_delay: the context's GNSS speed changes fitted
on the horizontal specific force, then the calibrated forward axis integrated from the
outage start) on the drives as recorded, in the vehicle frame, with no phone pose and no
added noise, four ways:

- ``body``: the body-frame force, as a phone would see it;
- ``level``: the level-frame force (what the KITTI reader took before 2026-12-15);
- ``body, context pitch known``: the body-frame force, with the INS pitch's difference
  from its value at the outage start taken out of the context seconds only: what a
  calibration fit that no grade change in the context disturbs would buy;
- ``body, outage pitch known``: the same taken out of the outage seconds only (the context
  as a phone sees it): what knowing the grade change inside the outage would buy.

A "second" is 10 OXTS frames (the sync frames are ~0.103 s apart, so ~1.03 s: the fitted
scale takes it up), its speed the horizontal speed of its first frame. Windows: every
``--stride`` seconds, a context of up to 120 s (at least 30) and an outage of
``--horizon`` seconds; velocity MAE against the GNSS-like horizontal speed, mean over
windows, beside ``constant_speed``, and each variant minus ``body`` with a 95 % bootstrap
interval over drives (model.confidence).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from model.baselines.alignment import calibration_and_delay
from model.confidence import DriveBootstrap, interval
from model.outage import OutageProtocol
from model.streaming import MAX_SPEED
from pipeline.constants import GRAVITY
from pipeline.formats import kitti
from pipeline.formats.kitti_archive import oxts_records

G = GRAVITY
TAR = (
    Path(__file__).resolve().parents[3]
    / "shared/data/real/kitti_oxts/kitti_raw_oxts_sync_2011_09_26_28.tar.gz"
)
RATE = 10  # OXTS frames per second
PITCH = 4  # OXTS field: pitch, rad, positive nose down
AF, AL, AU = 14, 15, 16  # level frame (forward, left, up)
VARIANTS = ("body", "level", "body, context pitch known", "body, outage pitch known")


def drives(tar_path: Path, min_frames: int) -> dict[str, np.ndarray]:
    """OXTS records ``(frames, 30)`` of each drive with at least ``min_frames``, by name."""
    frames, _ = oxts_records(tar_path)
    out = {}
    for d, by_name in sorted(frames.items()):
        rows = [[float(x) for x in by_name[k]] for k in sorted(by_name)]
        rows = [r for r in rows if len(r) == kitti.N_FIELDS]
        if len(rows) >= min_frames:
            out[d] = np.asarray(rows)
    return out


def per_second(rows: np.ndarray) -> dict[str, np.ndarray]:
    """Per-second mean forces ``(n, 3)`` (x right, y forward, z up) of each frame, the mean
    of ``sin(pitch)`` over each second ``(n,)`` and at each second's start ``(n + 1,)``,
    and the horizontal speed at each second's start ``(n + 1,)``."""
    n = (len(rows) - 1) // RATE  # every second and the first frame after it
    block = rows[: n * RATE].reshape(n, RATE, -1).mean(axis=1)
    body = np.stack([-block[:, kitti.AY], block[:, kitti.AX], block[:, kitti.AZ]], axis=-1)
    level = np.stack([-block[:, AL], block[:, AF], block[:, AU]], axis=-1)
    starts = rows[::RATE][: n + 1]
    return {
        "body": body,
        "level": level,
        "sin_pitch": np.sin(rows[: n * RATE, PITCH]).reshape(n, RATE).mean(axis=1),
        "sin_pitch_start": np.sin(starts[:, PITCH]),
        "speed": np.hypot(starts[:, kitti.VN], starts[:, kitti.VE]),
    }


def outage_speeds(force: np.ndarray, speed: np.ndarray, c: int) -> np.ndarray:
    """The calibration from the ``c`` context seconds, integrated over the rest."""
    R, a, b, _ = calibration_and_delay(force[:c], speed[: c + 1], c)
    return np.clip(speed[c] + np.cumsum(a * (force[c:] @ R[1]) + b), 0.0, MAX_SPEED)


def score(recs: dict[str, np.ndarray], horizon: int, stride: int) -> dict:
    p = OutageProtocol()
    errs: dict[str, list[float]] = {k: [] for k in ("constant_speed", *VARIANTS)}
    unit: list[str] = []
    for name, rows in recs.items():
        s = per_second(rows)
        n = len(s["body"])
        for c0 in range(p.min_context_s, n - horizon + 1, stride):
            lo = max(0, c0 - p.max_context_s)
            c, end = c0 - lo, c0 + horizon
            truth = s["speed"][c0 + 1 : end + 1]
            # the pitch's change from the outage start, taken out where it is known
            leak = G * (s["sin_pitch"][lo:end] - s["sin_pitch_start"][c0])
            forces = {"body": s["body"][lo:end], "level": s["level"][lo:end]}
            for k, part in (("context", slice(0, c)), ("outage", slice(c, None))):
                f = forces["body"].copy()
                f[part, 1] += leak[part]
                forces[f"body, {k} pitch known"] = f
            for k, f in forces.items():
                v = outage_speeds(f, s["speed"][lo : end + 1], c)
                errs[k].append(float(np.mean(np.abs(v - truth))))
            errs["constant_speed"].append(float(np.mean(np.abs(s["speed"][c0] - truth))))
            unit.append(name)
    e = {k: np.asarray(v) for k, v in errs.items()}
    boot = DriveBootstrap(np.asarray(unit))
    ok, ones = np.ones(len(unit), dtype=bool), np.ones(len(unit))
    diff = {}
    for k in ("constant_speed", *VARIANTS[1:]):
        d, reps = boot.ratio(e[k] - e["body"], ones, ok)
        diff[k] = (d, *interval(reps))
    return {
        "windows": len(unit),
        "drives": len(set(unit)),
        "mae": {k: float(v.mean()) for k, v in e.items()},
        "difference": diff,
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--tar", type=Path, default=TAR, help="the KITTI OXTS tarball")
    ap.add_argument("--horizon", type=int, default=30, help="outage seconds")
    ap.add_argument("--stride", type=int, default=15, help="seconds between outage starts")
    ap.add_argument(
        "--min-frames",
        type=int,
        default=600,
        help="drives of at least this many frames (600: the lake's evaluation-only ones)",
    )
    args = ap.parse_args(argv)
    if not args.tar.is_file():
        ap.error(f"{args.tar}: no such file (the KITTI OXTS tarball of ../shared/data/real)")
    r = score(drives(args.tar, args.min_frames), args.horizon, args.stride)
    print(
        f"KITTI, {args.horizon} s outages every {args.stride} s: {r['windows']} windows, "
        f"{r['drives']} drives; velocity MAE against the horizontal speed, m/s\n"
    )
    print("| force | MAE | minus body, 95 % interval over drives |\n|---|---|---|")
    for k in ("constant_speed", *VARIANTS):
        d = r["difference"].get(k)
        extra = "" if d is None else f"{d[0]:+.3f} [{d[1]:+.3f}, {d[2]:+.3f}]"
        print(f"| {k} | {r['mae'][k]:.3f} | {extra} |")


if __name__ == "__main__":
    main()
