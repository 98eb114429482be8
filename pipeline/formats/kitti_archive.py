"""The KITTI raw OXTS tarball as it is, every drive at once (``<day>/<drive>/data/*.txt``
and ``<day>/<drive>/timestamps.txt``), for the research scripts that read it whole
(benchmarks/diagnostics/sim_vs_real.py, kitti_grade.py). Ingestion reads one drive folder
at a time through :mod:`pipeline.formats.kitti`, whose layout this is.

Its string literals are read into :data:`pipeline.formats.SPEC_NAMES` like every module's
of pipeline/formats/: it uses only names :mod:`pipeline.formats.kitti` defines.
"""

from __future__ import annotations

import tarfile
from pathlib import Path

DATA = "data/"  # the records' folder of a drive (pipeline.formats.kitti's layout)
TIMESTAMPS = "timestamps.txt"
RECORD = ".txt"


def oxts_records(
    tar_path: Path,
) -> tuple[dict[str, dict[str, list[str]]], dict[str, list[str]]]:
    """The KITTI OXTS tarball as it is: per drive, each ``data/*.txt`` record's fields
    (whitespace-separated, unparsed) by file name, and the tokens of its timestamps.txt."""
    frames: dict[str, dict[str, list[str]]] = {}
    stamps: dict[str, list[str]] = {}
    folder = DATA[:-1]
    with tarfile.open(tar_path) as tar:
        for m in tar:
            if not m.isfile():
                continue
            parts = Path(m.name).parts
            drive = parts[-3] if len(parts) >= 3 and parts[-2] == folder else parts[-2]
            text = tar.extractfile(m).read().decode()  # type: ignore[union-attr]
            if m.name.endswith(TIMESTAMPS):
                stamps[drive] = text.split()
            elif parts[-2] == folder and m.name.endswith(RECORD):
                frames.setdefault(drive, {})[parts[-1]] = text.split()
    return frames, stamps
