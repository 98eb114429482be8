"""Ingestion throughput and memory against the floor of plain CSV-to-Parquet conversion.

    python benchmarks/performance/bench_ingest.py         # 1-hour 200 Hz uploads, all three formats
    python benchmarks/performance/bench_ingest.py --minutes 10

For each format one upload is simulated; then, each in a fresh process (so peak memory
is that step's own): the *floor* reads every CSV/text file of the upload with
``pyarrow.csv`` and writes it with ``pyarrow.parquet``; *ingest* runs the platform's
``ingest_path`` (detect, parse, validate, privacy zones, segment, commit). Reported: MB/s
of upload bytes, IMU samples/s, the ratio ingest/floor and peak RSS.
Targets (issue 3): ingest at least half the floor's throughput; peak memory < 1 GB for a
1-hour 200 Hz upload.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pipeline.files import tree_size

RESULTS = Path(__file__).resolve().parents[1] / "results"  # benchmarks/results


def _files(p: Path) -> list[Path]:
    if p.is_dir():
        return sorted(f for f in p.iterdir() if f.suffix in (".csv", ".txt") and f.stat().st_size)
    return [p]


def child_floor(upload: Path, out: Path) -> None:
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    for i, f in enumerate(_files(upload)):
        if f.suffix == ".txt":  # GnssLogger: one record per line, comma separated
            opts = pacsv.ParseOptions(delimiter="\x1f")
            table = pacsv.read_csv(
                f, read_options=pacsv.ReadOptions(column_names=["line"]), parse_options=opts
            )
        else:
            table = pacsv.read_csv(f)
        pq.write_table(table, out / f"{i}.parquet", compression="zstd")


def child_ingest(upload: Path, work: Path) -> None:
    from pipeline.ingest import ingest_path
    from pipeline.lake import Lake

    res = ingest_path(upload, Lake(work / "lake").init(), work / "quarantine", b"b" * 32)
    if res.status != "ingested":
        raise SystemExit(f"ingest failed: {res.reason}")


def _run_child(step: str, upload: Path, out: Path, repeat: int) -> tuple[float, float]:
    """Best wall time of ``repeat`` fresh processes (the machine is shared), peak RSS."""
    walls, rss = [], []
    for _ in range(repeat):
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, __file__, "--child", step, str(upload), str(out)],
            capture_output=True,
            text=True,
            check=False,
        )
        walls.append(time.perf_counter() - t0)
        if proc.returncode:
            raise SystemExit(proc.stderr[-2000:])
        rss.append(float(proc.stdout.strip().splitlines()[-1]))
    return min(walls), max(rss)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=200.0)
    ap.add_argument("--repeat", type=int, default=3, help="runs per step; the best counts")
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        step, upload, out = args.child
        t0 = time.perf_counter()
        (child_floor if step == "floor" else child_ingest)(Path(upload), Path(out))
        elapsed = time.perf_counter() - t0
        print(elapsed)
        # VmHWM: this process's own peak (ru_maxrss would include the parent's, kept by exec)
        status = Path("/proc/self/status").read_text().split("VmHWM:")[1].split()[0]
        print(int(status) / 1024)
        return

    from pipeline.simulate.config import FleetConfig, GnssConfig, SensorConfig, TripConfig
    from pipeline.simulate.fleet import plan_fleet, simulate_fleet

    cfg = FleetConfig(
        sensors=SensorConfig(imu_rate_hz=args.rate),
        trips=TripConfig(minutes=(args.minutes, args.minutes), min_minutes=1),
        gnss=GnssConfig(outages_per_hour=1.0),
    )
    rows = []
    base = Path(tempfile.mkdtemp(prefix="dvse-bench-ingest-"))
    for fmt in ("canonical", "gnsslogger", "sensorlogger"):
        inbox = base / fmt / "inbox"
        summary = simulate_fleet(plan_fleet(1, args.minutes / 60, 2, fmt, cfg), cfg, inbox, jobs=1)
        upload = inbox / summary.trips[0].upload
        nbytes = tree_size(upload)
        f_wall, f_rss = _run_child("floor", upload, base / fmt / "floor", args.repeat)
        i_wall, i_rss = _run_child("ingest", upload, base / fmt / "work", args.repeat)
        from pipeline.lake import Lake

        samples = Lake(base / fmt / "work" / "lake").count("imu")
        rows.append(
            {
                "format": fmt,
                "mb": nbytes / 1e6,
                "floor_s": f_wall,
                "ingest_s": i_wall,
                "floor_rss_mb": f_rss,
                "ingest_rss_mb": i_rss,
                "lake_samples": samples,
            }
        )

    print(
        f"\nIngestion of one {args.minutes:g}-minute {args.rate:g} Hz upload per format "
        f"(each step in a fresh process, best of {args.repeat}; wall time includes "
        "interpreter start)\n"
    )
    print(
        "| format | upload MB | floor MB/s | ingest MB/s | ingest/floor | lake IMU samples/s "
        "| peak RSS floor | peak RSS ingest |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['format']} | {r['mb']:.0f} | {r['mb'] / r['floor_s']:.1f} | "
            f"{r['mb'] / r['ingest_s']:.1f} | {r['floor_s'] / r['ingest_s']:.2f} | "
            f"{r['lake_samples'] / r['ingest_s']:,.0f} | {r['floor_rss_mb']:.0f} MB | "
            f"{r['ingest_rss_mb']:.0f} MB |"
        )
    worst = min(r["floor_s"] / r["ingest_s"] for r in rows)
    peak = max(r["ingest_rss_mb"] for r in rows)
    print(
        f"\nworst ingest/floor ratio {worst:.2f} (target >= 0.5: "
        f"{'met' if worst >= 0.5 else 'NOT met'}); peak ingest RSS {peak:.0f} MB "
        f"(target < 1024 MB: {'met' if peak < 1024 else 'NOT met'})"
    )
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "ingest.json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
