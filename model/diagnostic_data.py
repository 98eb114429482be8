"""The data blocks the research scripts of benchmarks/diagnostics/ score on, by short name
(``NAME:HORIZON`` on their command lines): calibration_fit.py and turn_observer.py.

``test`` (a split's test trajectories), ``val`` (its validation trajectories: those with a
window in the split's ``val``), ``kitti`` (the evaluation-only KITTI drives) and ``phone``
(the evaluation-only real phone recordings); a data selection of
:func:`model.runs.selected_trajectories` each, but ``val``.
"""

from __future__ import annotations

from model.runs import selected_trajectories
from pipeline.lake import Lake
from pipeline.queries import sql_text

DATA = {
    "test": "test",
    "val": "val",
    "kitti": "evaluation,format=kitti",
    "phone": "evaluation,frame=phone",
}


def trajectories(lake: Lake, digest: str, name: str) -> list[str]:
    """The trajectories of the data block ``name`` (a key of :data:`DATA`) under the
    stored split ``digest``."""
    if name == "val":
        params = {"digest": digest, "split": "val"}
        rows = lake.connect().sql(sql_text("split_windows"), params=params).fetchall()
        return sorted({r[0] for r in rows})
    return selected_trajectories(lake, digest, DATA[name])
