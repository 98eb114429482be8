"""Fixtures: small simulated inboxes (session-scoped: simulated once) and a lake factory."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from pipeline.ingest import discover, ingest_uploads
from pipeline.lake import Lake
from pipeline.simulate.config import FleetConfig, GnssConfig, TripConfig
from pipeline.simulate.fleet import plan_fleet, simulate_fleet

SECRET = b"test-secret-0123456789abcdef-0123456789"
FLEET = FleetConfig(
    trips=TripConfig(minutes=(4.0, 6.0), min_minutes=2.0), gnss=GnssConfig(outages_per_hour=6.0)
)


def simulate(
    out: Path, fmt: str, drivers: int = 2, hours: float = 0.1, seed: int = 0, as_zip: bool = False
) -> Path:
    simulate_fleet(plan_fleet(drivers, hours, seed, fmt, FLEET), FLEET, out, jobs=1, as_zip=as_zip)
    return out


@pytest.fixture(scope="session")
def same_fleet(tmp_path_factory) -> dict[str, Path]:
    """The same fleet (its drives) exported in every format (seed 1: over 300 s of
    trajectories past the privacy zones, which these 6-minute drives mostly are)."""
    base = tmp_path_factory.mktemp("same")
    return {
        fmt: simulate(base / fmt, fmt, seed=1)
        for fmt in ("canonical", "gnsslogger", "sensorlogger")
    }


@pytest.fixture(scope="session")
def sim_inboxes(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("sim")
    """One fleet per format, each of other drives (the same drive through two apps is one
    upload: pipeline.tracks); ``same_fleet`` has one fleet in every format."""
    return {
        fmt: simulate(base / fmt, fmt, seed=seed)
        for seed, fmt in enumerate(("canonical", "gnsslogger", "sensorlogger"))
    }


class Workspace:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.lake = Lake(root / "lake").init()
        self.quarantine = root / "quarantine"

    def ingest(self, *paths: Path):
        return ingest_uploads(discover(paths), self.lake, self.quarantine, SECRET)

    def sql(self, query: str):
        return self.lake.connect().sql(query).fetchall()


@pytest.fixture
def ws(tmp_path) -> Workspace:
    return Workspace(tmp_path / "ws")


def copy_upload(src: Path, dst_dir: Path) -> Path:
    dst_dir.mkdir(parents=True, exist_ok=True)
    dst = dst_dir / src.name
    if src.is_dir():
        shutil.copytree(src, dst)
    else:
        shutil.copy2(src, dst)
    return dst
