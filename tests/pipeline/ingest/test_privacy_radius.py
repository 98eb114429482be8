"""The privacy zones are a radius around the trip's first and last position, measured here
against the positions the uploads themselves report."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from pipeline.formats import detect
from pipeline.formats.source import Upload
from pipeline.recording import Fixes, Recording, Stream
from pipeline.segment import NS, SegmentConfig, segment
from pipeline.simulate.config import FleetConfig, TripConfig
from pipeline.simulate.fleet import plan_fleet, simulate_fleet

# one worker sets the module's workspace up once (`--dist loadgroup`): split over two,
# each would make its own
pytestmark = pytest.mark.xdist_group("privacy_radius")

R_EARTH = 6_371_000.0


def _metres(lat, lon, lat0, lon0):
    la, lo, la0, lo0 = map(np.radians, (lat, lon, lat0, lon0))
    return R_EARTH * np.hypot(la - la0, (lo - lo0) * np.cos(la0))


@pytest.fixture(scope="module")
def uploads(tmp_path_factory):
    out = tmp_path_factory.mktemp("trips")
    cfg = FleetConfig(trips=TripConfig(minutes=(8.0, 14.0), min_minutes=4.0))
    simulate_fleet(plan_fleet(3, 0.5, 11, "canonical", cfg), cfg, out, jobs=1)
    return sorted(p for p in out.iterdir() if p.is_dir())


def _parse(path):
    up = Upload.open(path)
    try:
        return detect(up).read(up)
    finally:
        up.close()


def _kept_distances(rec, gnss_csv, cfg):
    rows = list(csv.DictReader(gnss_csv.open()))
    t = np.array([int(r["t_ns"]) for r in rows])
    lat = np.array([float(r["latitude_deg"]) for r in rows])
    lon = np.array([float(r["longitude_deg"]) for r in rows])
    pieces = segment(rec, cfg)
    out = []
    for p in pieces:
        inside = (t >= p.start_ns) & (t <= p.end_ns)
        out.append(
            np.minimum(
                _metres(lat[inside], lon[inside], lat[0], lon[0]),
                _metres(lat[inside], lon[inside], lat[-1], lon[-1]),
            )
        )
    return pieces, out


def test_no_kept_second_lies_within_the_radius_of_either_end(uploads):
    cfg = SegmentConfig()
    kept = 0
    for path in uploads:
        pieces, dists = _kept_distances(_parse(path), path / "gnss.csv", cfg)
        for p, d in zip(pieces, dists, strict=True):
            assert d.size and d.min() >= cfg.privacy_zone_m, (path.name, p, d.min())
            kept += p.n_seconds
    assert kept > 600  # the check is not vacuous: plenty of driving stays


def test_a_speed_that_lies_does_not_shrink_the_zone(uploads):
    """Speeds x18 (a unit error) made a path-length zone 18x too short (data kept 51 m
    from home); the radius does not read speeds."""
    cfg = SegmentConfig()
    for path in uploads[:3]:
        rec = _parse(path)
        rec.gnss = Fixes(
            rec.gnss.t_ns,
            rec.gnss.speed * 18.0,
            rec.gnss.speed_accuracy,
            rec.gnss.horizontal_accuracy,
            rec.gnss.lat_deg,
            rec.gnss.lon_deg,
        )
        _, dists = _kept_distances(rec, path / "gnss.csv", cfg)
        assert all(d.min() >= cfg.privacy_zone_m for d in dists)


def test_passing_home_mid_trip_is_cut_too():
    """Out 1 km, back past the start, out again: the pass is removed wherever it is."""
    n = 600
    t = np.arange(n) * NS
    x = np.concatenate([np.linspace(0, 1000, 200), np.linspace(1000, -1000, 200),
                        np.linspace(-1000, 1500, 200)])  # fmt: skip
    lat0, lon0 = 48.0, 11.0
    lat = lat0 + np.degrees(x / R_EARTH)
    lon = np.full(n, lon0)
    speed = np.abs(np.gradient(x))
    imu_t = np.arange(n * 50) * (NS // 50)
    acc = np.tile([0.0, 0.0, 9.81], (imu_t.size, 1))
    rec = Recording(
        "canonical",
        acc=Stream(imu_t, acc),
        gyro=Stream(imu_t, np.zeros_like(acc)),
        gnss=Fixes(t, speed, np.full(n, 0.3), np.full(n, 3.0), lat, lon),
    )
    cfg = SegmentConfig()
    pieces = segment(rec, cfg)
    for p in pieces:
        i = np.flatnonzero((t >= p.start_ns) & (t <= p.end_ns))
        d_start = np.abs(x[i] - x[0])
        d_end = np.abs(x[i] - x[-1])
        assert np.minimum(d_start, d_end).min() >= cfg.privacy_zone_m
    crossing = int(np.argmin(np.abs(x[200:400]))) + 200  # where it passes the start
    assert not any(p.start_ns <= t[crossing] <= p.end_ns for p in pieces)
    assert len(pieces) >= 2  # driving on both sides of the pass is kept
