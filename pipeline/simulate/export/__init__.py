"""Writers that turn a :class:`~pipeline.simulate.trip.SimulatedTrip` into upload files.

One module per format; each writes atomically into the output folder and returns the
paths it wrote. The truth sidecar is written before the upload, so an upload that is
visible always has its sidecar.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from pipeline.simulate.export import canonical, gnsslogger, sensorlogger
from pipeline.simulate.trip import SimulatedTrip, TripSpec

WRITERS: dict[str, Callable[[SimulatedTrip, Path, bool], list[Path]]] = {
    "canonical": canonical.write,
    "gnsslogger": gnsslogger.write,
    "sensorlogger": sensorlogger.write,
}

FORMATS = tuple(WRITERS)


NAMERS: dict[str, Callable[[TripSpec], str]] = {
    "canonical": canonical.name,
    "gnsslogger": gnsslogger.name,
    "sensorlogger": sensorlogger.name,
}


def upload_name(spec: TripSpec) -> str:
    """The upload's file or folder name (without ``.zip``)."""
    return NAMERS[spec.format](spec)
