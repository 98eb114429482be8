"""One simulated drive sent again (issue 28): the drive exported by three apps, the upload
of a simulated inbox, a copy of it cut short, and what a lake holds after each. The steps
of tests/pipeline/ingest/test_same_drive.py, which benchmarks/diagnostics/same_drive.py
prints as a table."""

from __future__ import annotations

import shutil
from pathlib import Path

from pipeline.lake import Lake
from pipeline.simulate.config import FleetConfig, GnssConfig, TripConfig
from pipeline.simulate.fleet import plan_fleet, simulate_fleet

CSVS = ("accelerometer.csv", "gyroscope.csv", "magnetometer.csv", "gnss.csv")
APPS = ("canonical", "gnsslogger", "sensorlogger")
# 4-6 minute trips with GNSS outages (the fleet of tests/pipeline/ingest's inboxes)
FLEET = FleetConfig(
    trips=TripConfig(minutes=(4.0, 6.0), min_minutes=2.0), gnss=GnssConfig(outages_per_hour=6.0)
)


def simulate_drive(base: Path, seed: int = 7) -> dict[str, Path]:
    """One simulated drive (one driver, 0.1 h, fleet ``seed``) exported by each of
    :data:`APPS` into ``base/<app>``: the same fleet seed, so the same drive."""
    out = {}
    for fmt in APPS:
        simulate_fleet(plan_fleet(1, 0.1, seed, fmt, FLEET), FLEET, base / fmt, jobs=1)
        out[fmt] = base / fmt
    return out


def upload_of(inbox: Path) -> Path:
    """The first upload of a simulated inbox (not the simulator's truth or envelope)."""
    return next(p for p in sorted(inbox.iterdir()) if not p.name.endswith((".parquet", ".json")))


def cut_upload(src: Path, dst: Path, share: float, only: tuple[str, ...] = CSVS) -> Path:
    """A copy of a canonical upload whose files ``only`` end at ``share`` of the drive."""
    shutil.copytree(src, dst)
    acc = (src / "accelerometer.csv").read_text().splitlines()
    t0, t1 = int(acc[1].split(",")[0]), int(acc[-1].split(",")[0])
    cut = t0 + int(share * (t1 - t0))
    for name in only:
        lines = (src / name).read_text().splitlines(keepends=True)
        kept = [row for row in lines[1:] if int(row.split(",", 1)[0]) <= cut]
        (dst / name).write_text(lines[0] + "".join(kept))
    return dst


def lake_state(lake: Lake) -> dict:
    """What the lake holds: uploads by status, trajectories, seconds, repeated track keys."""
    con = lake.connect()

    def sql(query: str):
        return con.sql(query).fetchall()

    uploads = dict(sql("SELECT status, count(*) FROM uploads GROUP BY 1"))
    ((n_traj, seconds),) = sql("SELECT count(*), coalesce(sum(n_seconds), 0) FROM trajectories")
    repeated = sql("SELECT count(*) FROM (SELECT key FROM tracks GROUP BY key HAVING count(*) > 1)")
    return {
        "uploads": uploads,
        "trajectories": n_traj,
        "seconds": seconds,
        "repeated": repeated[0][0],
    }
