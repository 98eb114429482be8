"""Peak memory and time of ingestion on the inputs that used to blow up (issue 13, item 4).

    python benchmarks/performance/bench_bounds.py             # every case (about 4 GB of scratch)
    python benchmarks/performance/bench_bounds.py --case log  # one case

Each case is built in a scratch folder, then ingested by ``ingest_path`` in a fresh
process under ``/usr/bin/time -v`` (peak RSS and wall time are that process's own).
The baseline in the same run reads every byte of the same upload once, inflated (each
zip member decompressed to its end), in a fresh process: ``ingest / read-all`` well under
1 means ingestion stopped early; about 1 or more, that it needed every byte. Cases:

- ``log``: a valid 2 h 200 Hz GnssLogger v3 log (~315 MB), ingested;
- ``log_3h25``: the same for 3 h 25 min (~540 MB, 2.46 M samples per sensor: just
  under ``MAX_ROWS``, about the largest recording accepted);
- ``bomb_header``: a 14 MB Sensor Logger zip whose accelerometer member inflates to
  1.9 GiB (ratio ~170:1, under the zip-bomb ratio) with a column missing: rejected from
  its header (``missing_field``) without inflating the rest;
- ``bomb_rows``: the same with a valid header: rejected when it passes ``MAX_ROWS`` rows
  (``too_long``), not after inflating 1.9 GiB;
- ``incompressible``: an 800 MB zip of random bytes (``unknown_format``): hashed and
  quarantined, never held in memory;
- ``large_file``: a 2.2 GiB plain file, over the per-file cap (``too_large``).

Target: peak RSS < 1 GB on every case.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[1] / "results"  # benchmarks/results
ROW = "1700000000{:09d},{:.4f},{:.4f},9.8066\n"


def _bomb_zip(path: Path, header: str) -> None:
    """A Sensor Logger zip whose accelerometer CSV inflates to ~1.9 GiB.

    The member repeats one 2.6 KB block of 64 rows (deflate at level 9 packs it ~172:1,
    under the zip-bomb ratio); the rows are numbers, so a parser that reads on would parse
    them.
    """
    block = "".join(ROW.format(i, (i % 97) / 97, (i % 89) / 89) for i in range(64))
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        zf.writestr("trip/Metadata.csv", "device name,recording epoch time\nPixel,1700000000000\n")
        zf.writestr(
            "trip/Location.csv",
            "time,speed,speedAccuracy,horizontalAccuracy,latitude,longitude\n"
            "1700000000000000000,10,0.5,5,48.1,11.5\n",
        )
        zf.writestr("trip/GyroscopeUncalibrated.csv", "time,z,y,x\n1700000000000000000,0,0,0\n")
        target = int(1.9 * (1 << 30))
        with zf.open("trip/AccelerometerUncalibrated.csv", "w", force_zip64=True) as fh:
            fh.write(header.encode())
            data = block.encode() * 512
            written = 0
            while written < target:
                fh.write(data)
                written += len(data)


def _log(path: Path, minutes: float) -> None:
    from pipeline.simulate.config import FleetConfig, GnssConfig, SensorConfig, TripConfig
    from pipeline.simulate.fleet import plan_fleet, simulate_fleet

    cfg = FleetConfig(
        sensors=SensorConfig(imu_rate_hz=200.0),
        trips=TripConfig(minutes=(minutes, minutes), min_minutes=1),
        gnss=GnssConfig(outages_per_hour=1.0),
    )
    inbox = path.parent / "sim"
    summary = simulate_fleet(plan_fleet(1, minutes / 60, 0, "gnsslogger", cfg), cfg, inbox, jobs=1)
    (inbox / summary.trips[0].upload).rename(path)  # seed 0: a v3 phone (Uncal* records)


def _incompressible(path: Path) -> None:
    with (
        zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zf,
        zf.open("recording/data.bin", "w", force_zip64=True) as fh,
    ):
        for _ in range(800):
            fh.write(os.urandom(1 << 20))


def _large_file(path: Path) -> None:
    with open(path, "wb") as fh:
        block = b"x" * (1 << 20)
        for _ in range(int(2.2 * 1024)):
            fh.write(block)


CASES = {
    "log": ("kweber0_gnss_log_2026_03_14_18_40_57.txt", lambda p: _log(p, 120)),
    "log_3h25": ("kweber0_gnss_log_2026_03_14_18_40_57.txt", lambda p: _log(p, 205)),
    "bomb_header": ("bomb_header.zip", lambda p: _bomb_zip(p, "time,z,y\n")),
    "bomb_rows": ("bomb_rows.zip", lambda p: _bomb_zip(p, "time,z,y,x\n")),
    "incompressible": ("incompressible.zip", _incompressible),
    "large_file": ("large_file.bin", _large_file),
}


def read_all(upload: Path) -> None:
    """Every byte once: a zip's members inflated, a file read; 1 MiB at a time."""
    if zipfile.is_zipfile(upload):
        with zipfile.ZipFile(upload) as zf:
            for info in zf.infolist():
                with zf.open(info) as fh:
                    while fh.read(1 << 20):
                        pass
        return
    with open(upload, "rb") as fh:
        while fh.read(1 << 20):
            pass


def child(upload: Path, work: Path) -> None:
    from pipeline.ingest import ingest_path
    from pipeline.lake import Lake

    res = ingest_path(upload, Lake(work / "lake").init(), work / "quarantine", b"b" * 32)
    print(json.dumps({"status": res.status, "reason_code": res.reason_code}))


def _timed(cmd: list[str]) -> tuple[float, float, str]:
    """Wall seconds, peak RSS in MB and stdout of ``cmd`` under ``/usr/bin/time -v``."""
    t0 = time.perf_counter()
    proc = subprocess.run(["/usr/bin/time", "-v", *cmd], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode:
        raise SystemExit(proc.stderr[-3000:])
    rss_kb = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", proc.stderr)[1])
    return wall, rss_kb / 1024, proc.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--case", choices=sorted(CASES), action="append", help="default: all")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--read-all", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.read_all:
        read_all(Path(args.read_all))
        return
    if args.child:
        child(Path(args.child[0]), Path(args.child[1]))
        return
    if not Path("/usr/bin/time").exists():
        raise SystemExit("needs GNU time at /usr/bin/time (Debian: apt install time)")
    rows = []
    base = Path(tempfile.mkdtemp(prefix="dvse-bench-bounds-"))
    try:
        for case in args.case or list(CASES):
            name, build = CASES[case]
            folder = base / case
            folder.mkdir()
            upload = folder / name
            build(upload)
            r_wall, _, _ = _timed([sys.executable, __file__, "--read-all", str(upload)])
            wall, rss, out = _timed([sys.executable, __file__, "--child", str(upload), str(folder)])
            res = json.loads(out.strip().splitlines()[-1])
            rows.append(
                {
                    "case": case,
                    "mb": upload.stat().st_size / 1e6,
                    "outcome": res["reason_code"] or res["status"],
                    "ingest_s": wall,
                    "read_all_s": r_wall,
                    "peak_rss_mb": rss,
                }
            )
            shutil.rmtree(folder)
    finally:
        shutil.rmtree(base, ignore_errors=True)
    print("\n| case | upload MB | outcome | ingest s | read-all s | ingest/read-all | peak RSS |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['case']} | {r['mb']:.0f} | {r['outcome']} | {r['ingest_s']:.1f} | "
            f"{r['read_all_s']:.1f} | {r['ingest_s'] / r['read_all_s']:.2f} | "
            f"{r['peak_rss_mb']:.0f} MB |"
        )
    peak = max(r["peak_rss_mb"] for r in rows)
    print(f"\npeak RSS {peak:.0f} MB (target < 1024 MB: {'met' if peak < 1024 else 'NOT met'})")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "bounds.json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
