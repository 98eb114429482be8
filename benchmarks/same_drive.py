"""What the lake holds after each step of the same-drive sequences of issue 28 (one
simulated drive, fleet seed 7): the drive through three apps; every file cut at 60 %,
then the whole drive, then a 95 % copy; the accelerometer alone cut at 70 %, then the
whole drive. The steps are those of tests/pipeline/ingest/test_same_drive.py.

    .venv/bin/python benchmarks/same_drive.py
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.pipeline.ingest.conftest import Workspace, simulate
from tests.pipeline.ingest.test_same_drive import _cut, _state, _upload


def _row(name: str, result, ws) -> str:
    s = _state(ws)
    why = (result.reason_code or "") + (f" ({result.reason[:70]})" if result.reason else "")
    uploads = ", ".join(f"{n} {k}" for k, n in sorted(s["uploads"].items()))
    return (
        f"| {name} | {result.status} {why} | {uploads} | {s['trajectories']} | {s['seconds']} "
        f"| {s['repeated']} |"
    )


def main() -> None:
    base = Path(tempfile.mkdtemp(prefix="dvse-same-drive-"))
    fmts = ("canonical", "gnsslogger", "sensorlogger")
    drive = {f: simulate(base / f, f, drivers=1, hours=0.1, seed=7) for f in fmts}
    src = _upload(drive["canonical"])
    print("| step | result | uploads | trajectories | seconds | GNSS keys held twice |")
    print("|---|---|---|---|---|---|")
    ws = Workspace(base / "apps")
    for f in fmts:
        print(_row(f"{f} export", ws.ingest(_upload(drive[f]))[0], ws))
    ws = Workspace(base / "cut")
    steps = [
        ("every file cut at 60 %", _cut(src, base / "c60", 0.6)),
        ("then the whole drive", src),
        ("then a 95 % copy", _cut(src, base / "c95", 0.95)),
    ]
    for name, up in steps:
        print(_row(name, ws.ingest(up)[0], ws))
    alone = Workspace(base / "alone")
    print(_row("(the whole drive alone)", alone.ingest(src)[0], alone))
    ws = Workspace(base / "acc")
    acc = _cut(src, base / "acc70", 0.7, only=("accelerometer.csv",))
    for name, up in (("accelerometer alone cut at 70 %", acc), ("then the whole drive", src)):
        print(_row(name, ws.ingest(up)[0], ws))


if __name__ == "__main__":
    main()
