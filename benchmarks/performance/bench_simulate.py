"""Fleet simulator throughput: simulated driver-hours per wall second, and bytes written.

    python benchmarks/performance/bench_simulate.py          # 10 driver-hours at 100 Hz, the target
    python benchmarks/performance/bench_simulate.py --quick  # 2 driver-hours

Every number comes with a baseline measured in the same run, so ratios are comparable
across machines: the physics alone (no files) on one core, one worker against all cores,
and each upload format against the canonical one on the same trips.
Target (issue 2): 10 driver-hours at 100 Hz in under 30 s on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

from pipeline.simulate.config import FleetConfig, SensorConfig, TripConfig
from pipeline.simulate.fleet import plan_fleet, simulate_fleet
from pipeline.simulate.trip import simulate_trip

RESULTS = Path(__file__).resolve().parents[1] / "results"  # benchmarks/results


def _fleet(drivers: int, hours: float, fmt: str, rate: float):
    cfg = FleetConfig(sensors=SensorConfig(imu_rate_hz=rate), trips=TripConfig(minutes=(20, 40)))
    return cfg, plan_fleet(drivers, hours, seed=1, fmt=fmt, cfg=cfg)


def _write(specs, cfg, jobs: int) -> tuple[float, float, int]:
    out = Path(tempfile.mkdtemp(prefix="dvse-bench-"))
    try:
        s = simulate_fleet(specs, cfg, out, jobs=jobs)
        return s.wall_s, s.hours, s.bytes
    finally:
        shutil.rmtree(out, ignore_errors=True)


def _physics(specs, cfg) -> tuple[float, float]:
    t0 = time.perf_counter()
    hours = sum(simulate_trip(s, cfg).duration_s for s in specs) / 3600.0
    return time.perf_counter() - t0, hours


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="2 driver-hours instead of 10")
    ap.add_argument("--rate", type=float, default=100.0, help="IMU rate, Hz (default 100)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args()
    drivers = 2 if args.quick else 10
    rows = []

    cfg, specs = _fleet(drivers, 1.0, "canonical", args.rate)
    wall, hours, nbytes = _write(specs, cfg, args.jobs)
    rows.append(("canonical, all cores", args.jobs, hours, wall, nbytes))
    sub = specs[: max(1, len(specs) // 5)]
    p_wall, p_hours = _physics(sub, cfg)
    rows.append(("physics only (no files)", 1, p_hours, p_wall, 0))
    w1, h1, b1 = _write(sub, cfg, 1)
    rows.append(("canonical, 1 worker", 1, h1, w1, b1))
    for fmt in ("gnsslogger", "sensorlogger"):
        fcfg, fspecs = _fleet(drivers, 1.0, fmt, args.rate)
        fw, fh, fb = _write(fspecs[: len(sub)], fcfg, 1)
        rows.append((f"{fmt}, 1 worker", 1, fh, fw, fb))

    base = h1 / w1
    print(f"\nFleet simulator, {args.rate:g} Hz IMU, {os.cpu_count()} CPU cores\n")
    print("| run | workers | driver-hours | wall s | driver-h per s | MB | vs canonical 1 worker |")
    print("|---|---|---|---|---|---|---|")
    for name, jobs, h, w, b in rows:
        rate = h / w
        print(
            f"| {name} | {jobs} | {h:.2f} | {w:.2f} | {rate:.3f} | {b / 1e6:.0f} | "
            f"{rate / base:.2f}x |"
        )
    full_h, full_w = rows[0][2], rows[0][3]
    per_10h = full_w * 10.0 / full_h
    print(
        f"\n10 driver-hours would take {per_10h:.1f} s with {args.jobs} workers "
        f"(target < 30 s: {'met' if per_10h < 30 else 'NOT met'}); "
        f"{rows[0][4] / full_h / 1e6:.0f} MB per driver-hour (canonical)."
    )
    print(
        f"Writing files costs {100 * (1 - (h1 / w1) / (p_hours / p_wall)):.0f}% of "
        f"single-worker throughput; {args.jobs} workers give "
        f"{(full_h / full_w) / base:.2f}x one worker."
    )
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "simulate.json").write_text(
        json.dumps(
            [
                dict(zip(("run", "workers", "hours", "wall_s", "bytes"), r, strict=True))
                for r in rows
            ],
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
