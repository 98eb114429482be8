"""Upload files: same seed same bytes, and faithful to the real apps' formats."""

import hashlib
import json
import re
import zipfile
from pathlib import Path

import numpy as np
import pyarrow.csv as pacsv
import pytest

from pipeline.simulate.config import FleetConfig, TripConfig
from pipeline.simulate.export import gnsslogger
from pipeline.simulate.fleet import plan_fleet, simulate_fleet

SMALL = FleetConfig(trips=TripConfig(minutes=(2.0, 4.0), min_minutes=1.0))


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _fleet(
    out: Path,
    seed: int = 0,
    fmt: str = "mixed",
    jobs: int = 1,
    as_zip: bool = False,
    drivers: int = 3,
    hours: float = 0.08,
):
    specs = plan_fleet(drivers, hours, seed, fmt, SMALL)
    return simulate_fleet(specs, SMALL, out, jobs=jobs, as_zip=as_zip)


def test_same_seed_same_bytes_whatever_the_worker_count(tmp_path):
    a = _fleet(tmp_path / "a", jobs=1)
    _fleet(tmp_path / "b", jobs=2)
    da, db = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    assert da == db and len(da) > 10
    assert {t.format for t in a.trips} >= {"canonical", "gnsslogger"}
    _fleet(tmp_path / "c", seed=1)
    dc = _digest(tmp_path / "c")
    empty = hashlib.sha256(b"").hexdigest()  # Sensor Logger's empty Annotation.csv
    assert set(dc.values()).isdisjoint(set(da.values()) - {empty})


def test_zips_are_deterministic_and_hold_the_folder(tmp_path):
    _fleet(tmp_path / "a", fmt="sensorlogger", as_zip=True, drivers=1, hours=0.04)
    _fleet(tmp_path / "b", fmt="sensorlogger", as_zip=True, drivers=1, hours=0.04)
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    zips = sorted((tmp_path / "a").glob("*.zip"))
    assert zips
    with zipfile.ZipFile(zips[0]) as zf:
        names = zf.namelist()
    stem = zips[0].name[:-4]
    assert f"{stem}/Location.csv" in names and f"{stem}/Metadata.csv" in names


def test_rerun_keeps_existing_uploads_and_leaves_no_temporaries(tmp_path):
    first = _fleet(tmp_path, drivers=2)
    before = _digest(tmp_path)
    again = _fleet(tmp_path, drivers=2)
    assert all(t.skipped for t in again.trips) and len(again.trips) == len(first.trips)
    assert _digest(tmp_path) == before
    assert not list(tmp_path.glob(".tmp-*"))


def _header_columns(lines: list[str]) -> dict[str, list[str]]:
    cols = {}
    for line in lines:
        m = re.match(r"#\s*(\w+),(.*)$", line.strip())
        if m and m.group(1) not in ("Header", "Version"):
            cols[m.group(1)] = m.group(2).split(",")
    return cols


@pytest.mark.parametrize(
    ("real_file", "model_name"),
    [
        ("pixel7_android14_gnsslogger_v3.txt", "Pixel 7"),
        ("pixel4_gnsslogger_v2_malformed_fix.txt", "Pixel 4"),
    ],
)
def test_gnsslogger_matches_the_real_app(tmp_path, real_data, real_file, model_name):
    real = (real_data / "gnsslogger" / real_file).read_text().splitlines()
    real_cols = _header_columns([x for x in real if x.startswith("#")])
    specs = [
        s
        for s in plan_fleet(12, 0.05, 4, "gnsslogger", SMALL)
        if s.device.model.model == model_name
    ][:1]
    assert specs, f"no {model_name} in the test fleet"
    simulate_fleet(specs, SMALL, tmp_path, jobs=1)
    log = next(tmp_path.glob("*.txt")).read_text().splitlines()
    ours = _header_columns([x for x in log if x.startswith("#")])
    version = re.search(
        r"Version: (v[\d.]+) Platform: \d+ Manufacturer: (\S+) Model: (.+)$",
        "\n".join(log[:6]),
        re.M,
    )
    assert version and version.group(3) == model_name
    records = [x.split(",") for x in log if x and not x.startswith("#")]
    kinds = {r[0] for r in records}
    for kind in kinds:  # every record type we write has the real app's columns
        assert ours[kind] == real_cols[kind], kind
        width = len(real_cols[kind]) + 1
        assert all(len(r) == width for r in records if r[0] == kind), kind
    expected = (
        {"UncalAccel", "UncalGyro", "UncalMag", "Fix"}
        if version.group(1).startswith("v3")
        else {"Accel", "Gyro", "Mag", "Fix"}
    )
    assert kinds == expected
    # records in time order on elapsedRealtimeNanos, as the app writes them
    col = 2 if "v3" in version.group(1) else None
    if col:
        ns = [int(r[col]) if r[0] != "Fix" else int(r[11]) for r in records]
        assert ns == sorted(ns)


def test_sensorlogger_matches_the_real_export(tmp_path, real_data):
    real_dir = real_data / "sensorlogger" / "android_s24_test_car"
    specs = [
        s for s in plan_fleet(12, 0.05, 4, "sensorlogger", SMALL) if s.device.model.has_uncalibrated
    ][:1]
    simulate_fleet(specs, SMALL, tmp_path, jobs=1)
    ours = next(p for p in tmp_path.iterdir() if p.is_dir())
    for f in sorted(ours.glob("*.csv")):
        real_f = real_dir / f.name
        if not real_f.exists():
            continue  # the real export has no magnetometer files
        real_header = real_f.read_text().splitlines()[:1]
        assert f.read_text().splitlines()[:1] == real_header, f.name
    assert {
        "AccelerometerUncalibrated.csv",
        "GyroscopeUncalibrated.csv",
        "Location.csv",
        "Metadata.csv",
        "MagnetometerUncalibrated.csv",
    } <= {p.name for p in ours.iterdir()}
    acc = pacsv.read_csv(ours / "AccelerometerUncalibrated.csv").to_pydict()
    t = np.asarray(acc["time"], dtype=np.int64)
    assert np.all(np.diff(t) > 0)
    np.testing.assert_allclose(
        (t - t[0]) / 1e9, np.asarray(acc["seconds_elapsed"]) - acc["seconds_elapsed"][0], atol=1e-6
    )
    norm = np.linalg.norm(np.stack([acc["x"], acc["y"], acc["z"]]), axis=0)
    assert 9.0 < np.median(norm) < 10.6
    env = json.loads((tmp_path / f"{ours.name}.upload.json").read_text())
    assert env["driver_id"].startswith("drv-") and env["device_id"]


def test_canonical_upload_carries_identifiers_to_remove(tmp_path):
    _fleet(tmp_path, fmt="canonical", drivers=1, hours=0.04)
    up = next(p for p in tmp_path.iterdir() if p.is_dir())
    meta = json.loads((up / "metadata.json").read_text())
    assert meta["format"] == "dvse-upload" and meta["format_version"] == 1
    assert meta["driver"]["id"] and "@" in meta["driver"]["email"] and meta["device"]["model"]
    assert meta["driver"]["id"].split("-")[0] == "drv"
    gnss = pacsv.read_csv(up / "gnss.csv").to_pydict()
    assert {"latitude_deg", "longitude_deg", "speed_mps", "t_ns"} <= set(gnss)
    for sensor in ("accelerometer", "gyroscope", "magnetometer"):
        cols = pacsv.read_csv(up / f"{sensor}.csv").column_names
        assert cols == ["t_ns", "x", "y", "z"]


def test_gnsslogger_text_is_time_ordered_across_streams(tmp_path):
    """As the app writes its log: every record in the order it reached the app, by the
    phone's monotonic clock (`elapsedRealtimeNanos`, where each header line puts it), the
    sensors' and the fixes' records interleaved (a fix's own `UnixTimeMillis` is the GNSS
    epoch, earlier than its arrival)."""
    specs = plan_fleet(1, 0.03, 9, "gnsslogger", SMALL)
    simulate_fleet(specs, SMALL, tmp_path, jobs=1)
    text = (tmp_path / gnsslogger.name(specs[0])).read_text()
    where = {}  # record type -> index of its time column, from the header lines
    for line in text.splitlines():
        if line.startswith("# ") and "," in line:
            cols = line[2:].split(",")
            if "elapsedRealtimeNanos" in cols:
                where[cols[0]] = cols.index("elapsedRealtimeNanos")
    times, kinds = [], []
    for line in text.splitlines():
        fields = line.split(",")
        if line and not line.startswith("#") and fields[0] in where:
            times.append(int(fields[where[fields[0]]]))
            kinds.append(fields[0])
    assert {"UncalAccel", "UncalGyro", "Fix"} <= set(kinds)  # as the Pixel's log has them
    assert times == sorted(times)  # time-ordered
    first_fix = kinds.index("Fix")
    assert "UncalAccel" in kinds[:first_fix] and "UncalAccel" in kinds[first_fix:]
