"""What the lake holds after each step of the same-drive sequences of issue 28 (one
simulated drive, fleet seed 7): the drive through three apps; every file cut at 60 %,
then the whole drive, then a 95 % copy; the accelerometer alone cut at 70 %, then the
whole drive. The steps are those of tests/pipeline/ingest/test_same_drive.py.

    .venv/bin/python benchmarks/diagnostics/same_drive.py
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from pipeline.ingest import discover, ingest_uploads
from pipeline.lake import Lake
from pipeline.simulate.same_drive import APPS, cut_upload, lake_state, simulate_drive, upload_of

SECRET = b"test-secret-0123456789abcdef-0123456789"  # tests/pipeline/ingest/conftest.py's


class Workspace:
    """A lake and its quarantine under ``root``."""

    def __init__(self, root: Path) -> None:
        self.lake = Lake(root / "lake").init()
        self.quarantine = root / "quarantine"

    def ingest(self, *paths: Path):
        return ingest_uploads(discover(paths), self.lake, self.quarantine, SECRET)


def _row(name: str, result, ws: Workspace) -> str:
    s = lake_state(ws.lake)
    why = (result.reason_code or "") + (f" ({result.reason[:70]})" if result.reason else "")
    uploads = ", ".join(f"{n} {k}" for k, n in sorted(s["uploads"].items()))
    return (
        f"| {name} | {result.status} {why} | {uploads} | {s['trajectories']} | {s['seconds']} "
        f"| {s['repeated']} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.parse_args()  # no options: --help only
    base = Path(tempfile.mkdtemp(prefix="dvse-same-drive-"))
    fmts = APPS
    drive = simulate_drive(base)
    src = upload_of(drive["canonical"])
    print("| step | result | uploads | trajectories | seconds | GNSS keys held twice |")
    print("|---|---|---|---|---|---|")
    ws = Workspace(base / "apps")
    for f in fmts:
        print(_row(f"{f} export", ws.ingest(upload_of(drive[f]))[0], ws))
    ws = Workspace(base / "cut")
    steps = [
        ("every file cut at 60 %", cut_upload(src, base / "c60", 0.6)),
        ("then the whole drive", src),
        ("then a 95 % copy", cut_upload(src, base / "c95", 0.95)),
    ]
    for name, up in steps:
        print(_row(name, ws.ingest(up)[0], ws))
    alone = Workspace(base / "alone")
    print(_row("(the whole drive alone)", alone.ingest(src)[0], alone))
    ws = Workspace(base / "acc")
    acc = cut_upload(src, base / "acc70", 0.7, only=("accelerometer.csv",))
    for name, up in (("accelerometer alone cut at 70 %", acc), ("then the whole drive", src)):
        print(_row(name, ws.ingest(up)[0], ws))


if __name__ == "__main__":
    main()
