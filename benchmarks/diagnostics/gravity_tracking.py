"""Does carrying gravity through the outage with the gyroscope beat freezing it at its start?

    python benchmarks/diagnostics/gravity_tracking.py WORKDIR [--horizon 60] [--data test]

DVSE's pre-outage calibration (model.baselines.alignment.calibration) fixes the frame —
gravity (up), forward axis, scale, offset — from the context and keeps it through the
outage. A road whose grade changes inside the outage then leaks g·Δgrade into the forward
axis. The alternative is the INS one: carry the gravity direction with the gyroscope,

    du/dt = -(ω - b) × u        (u: gravity direction in the phone frame)

with the gyroscope bias ``b`` taken from the context (its component off the vertical: a
car turns about the vertical, so the mean rate off it is bias), corrected toward the
gravity GNSS implies while the context has GNSS (a complementary filter of gain ``1/τ``
on ``f - dv/dt · forward - v ψ̇ (u × forward)``, f the specific force, ψ̇ the rate about
u), and propagated alone through the outage. The forward specific force is then
``f · forward - g (u · forward)``.

This scores the calibration alone (no network) both ways on the outage windows of a
stored split, each beside ``constant_speed``: velocity MAE against GNSS over the window,
mean over windows. Computed here from the lake's shards.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from model.baselines.alignment import calibrate_raw, calibration
from model.benchmark import BLOCK
from model.features import preintegrate
from model.outage import outage_windows
from model.runs import selected_trajectories
from model.shards import Shards
from model.streaming import MAX_SPEED
from pipeline.constants import GRAVITY
from pipeline.settings import Workspace, load_settings
from pipeline.splits import resolve

G = GRAVITY


def tracked_up(raw: np.ndarray, R: np.ndarray, speeds: np.ndarray, context: int, tau: float):
    """Per sample of ``raw`` (n, rate, 6): the gravity direction in the phone frame,
    corrected toward GNSS's during the first ``context`` seconds, gyroscope only after."""
    n, rate, _ = raw.shape
    acc = raw[..., :3].reshape(-1, 3)
    gyro = raw[..., 3:].reshape(-1, 3)
    up0, fwd = R[2], R[1]
    ctx = slice(0, context * rate)
    w = gyro[ctx].mean(axis=0)
    bias = w - (w @ up0) * up0  # off the vertical: the car turns about it
    dv = np.diff(speeds[: context + 1])
    dt = 1.0 / rate
    u = up0.copy()
    out = np.empty_like(acc)
    gain = dt / tau
    for i in range(acc.shape[0]):
        step = (gyro[i] - bias) * dt
        u = u - np.cross(step, u)  # Exp(step)^T u to first order (steps of < 0.01 rad)
        k = i // rate
        if k < context and np.isfinite(dv[k]):
            # the car's acceleration: along track, and centripetal v ψ̇ (up × forward)
            v = speeds[k] + dv[k] * ((i % rate) + 0.5) / rate
            obs = acc[i] - dv[k] * fwd - v * (gyro[i] @ u) * np.cross(u, fwd)
            u = u + gain * (obs / np.linalg.norm(obs) - u)
        u /= np.linalg.norm(u)
        out[i] = u
    return out.reshape(n, rate, 3)


def score(workdir: Path, horizon: int, data: str, tau: float) -> dict[str, float]:
    lake = load_settings(workdir=workdir).open_lake()
    digest, _ = resolve(lake)  # the latest `dvse splits`, as `dvse train` uses
    tids = selected_trajectories(lake, digest, data)
    placement = BLOCK["kitti"].placement(lake, tids) if "kitti" in data else None
    ws = outage_windows(
        Shards(Workspace(workdir).shards), tids, horizon, placement=placement, with_raw=True
    )
    errs: dict[str, list[float]] = {"constant_speed": [], "frozen": [], "tracked": []}
    for i in range(len(ws.trajectory)):
        raw = ws.raw[i].astype(np.float64)
        c, speeds, gnss = int(ws.context[i]), ws.speeds[i], ws.gnss[i]
        t = torch.from_numpy(raw)
        pre = preintegrate(t[..., :3]).numpy()
        R, a, b = calibration(pre, speeds, c)
        frozen = calibrate_raw(t, torch.from_numpy(R), a, b).numpy()[..., 1].mean(axis=1)
        up = tracked_up(raw, R, speeds, c, tau)
        fwd = (raw[..., :3] @ R[1] - G * (up @ R[1])).mean(axis=1)
        dv = np.diff(speeds[: c + 1])
        ok = np.isfinite(dv)
        A = np.stack([fwd[:c][ok], np.ones(int(ok.sum()))], axis=1)
        a2, b2 = np.linalg.lstsq(A, dv[ok], rcond=None)[0]
        v0 = speeds[-1]
        for name, per_second in (("frozen", frozen[c:]), ("tracked", a2 * fwd[c:] + b2)):
            v = np.clip(v0 + np.cumsum(per_second), 0.0, MAX_SPEED)
            errs[name].append(float(np.nanmean(np.abs(gnss - v))))
        errs["constant_speed"].append(float(np.nanmean(np.abs(gnss - v0))))
    return {"windows": len(ws.trajectory), **{k: float(np.mean(v)) for k, v in errs.items()}}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("workdir", type=Path)
    ap.add_argument("--horizon", type=int, default=60)
    ap.add_argument("--data", default="test", help="a data selection (dvse evaluate --data)")
    ap.add_argument("--tau", type=float, default=5.0, help="complementary filter time constant, s")
    args = ap.parse_args(argv)
    r = score(args.workdir, args.horizon, args.data, args.tau)
    print(
        f"{args.data}, {args.horizon} s, {r['windows']} windows: constant_speed "
        f"{r['constant_speed']:.3f}, calibration frozen {r['frozen']:.3f}, "
        f"gravity tracked (τ = {args.tau:g} s) {r['tracked']:.3f} m/s"
    )


if __name__ == "__main__":
    main()
