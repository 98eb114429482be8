"""The phyphox export: the real sample in ../shared, zipped, with and without meta/."""

from __future__ import annotations

import shutil
import zipfile

import numpy as np
import pytest

from pipeline.ingest import Provenance, ingest_uploads
from tests.pipeline.ingest.conftest import SECRET, Workspace


@pytest.fixture
def export(tmp_path, real_data):
    src = real_data / "phyphox" / "iphone_car_road_survey"
    dst = tmp_path / "inbox" / "drive"
    shutil.copytree(src, dst)
    return dst


def _ingest(ws, *paths, published=True):
    return ingest_uploads(
        list(paths), ws.lake, ws.quarantine, SECRET, provenance=Provenance(published=published)
    )


def test_the_real_phyphox_export_lands_as_phone_trajectories(tmp_path, export):
    ws = Workspace(tmp_path / "ws")
    (res,) = _ingest(ws, export)
    assert res.status == "ingested" and res.source_format == "phyphox", res.reason
    assert res.dropped["Location.csv: unknown velocity (-1)"] > 0
    rows = ws.sql(
        "SELECT frame, device_class, day, n_seconds, n_labeled FROM trajectories ORDER BY n_seconds"
    )
    assert {(f, c, d) for f, c, d, _, _ in rows} == {("phone", "phone-100hz", "unknown")}
    assert rows[-1][3] >= 200 and rows[-1][4] >= 0.9 * rows[-1][3]  # the long drive
    speed = np.array(ws.sql("SELECT speed_mps FROM gnss WHERE labeled"), dtype=float)[:, 0]
    assert 5.0 < np.median(speed) < 20.0 and speed.min() >= 0.0
    acc = np.array(ws.sql("SELECT x, y, z FROM imu WHERE sensor = 'acc'"), dtype=float)
    assert 9.0 < np.median(np.linalg.norm(acc, axis=1)) < 10.6  # with g, in m/s²


def test_a_zipped_export_is_the_same_upload_content(tmp_path, export):
    z = tmp_path / "drive.zip"
    with zipfile.ZipFile(z, "w") as zf:
        for p in sorted(export.rglob("*")):
            zf.write(p, f"drive/{p.relative_to(export)}")
    a, b = Workspace(tmp_path / "a"), Workspace(tmp_path / "b")
    (ra,), (rb,) = _ingest(a, export), _ingest(b, z)
    assert ra.status == rb.status == "ingested"
    assert (ra.n_trajectories, ra.n_seconds) == (rb.n_trajectories, rb.n_seconds)


def test_meta_time_gives_the_day_and_a_bad_one_is_refused(tmp_path, export):
    meta = export / "meta"
    meta.mkdir()
    (meta / "time.csv").write_text(
        '"event","experiment time","system time","system time text"\n'
        '"START",0.000000000E0,1.773158400E9,"2026-03-10 16:00:00.000 UTC+00:00"\n'
    )
    (meta / "device.csv").write_text('"property","value"\n"deviceModel","iPhone14,2"\n')
    ws = Workspace(tmp_path / "ws")
    (res,) = _ingest(ws, export)
    assert res.status == "ingested"
    assert {d for (d,) in ws.sql("SELECT DISTINCT day FROM trajectories")} == {"2026-03-10"}
    assert "iPhone" not in str(ws.sql("SELECT * FROM trajectories"))  # no model in the lake
    (meta / "time.csv").write_text('"event","experiment time","system time"\n"START",0,2.8e16\n')
    (bad,) = _ingest(Workspace(tmp_path / "ws2"), export)
    assert (bad.status, bad.reason_code) == ("quarantined", "implausible_time")


def test_an_export_without_gyroscope_is_refused_with_what_is_expected(tmp_path, export):
    (export / "Gyroscope.csv").unlink()
    (res,) = _ingest(Workspace(tmp_path / "ws"), export)
    assert (res.status, res.reason_code) == ("quarantined", "missing_stream")
    assert "Gyroscope.csv" in res.reason


def test_fixes_with_a_nan_velocity_or_time_are_dropped_and_counted(tmp_path, export):
    loc = export / "Location.csv"
    lines = loc.read_text().splitlines(keepends=True)
    cols = lines[0].strip().split(",")
    v, t = cols.index('"Velocity (m/s)"'), cols.index('"Time (s)"')

    def blank(line: str, col: int, value: str) -> str:
        f = line.rstrip("\n").split(",")
        f[col] = value
        return ",".join(f) + "\n"

    body = lines[1:]
    body[10] = blank(body[10], v, "NaN")
    body[11] = blank(body[11], v, "")
    body[12] = blank(body[12], t, "nan")
    loc.write_text(lines[0] + "".join(body))
    (res,) = _ingest(Workspace(tmp_path / "ws"), export)
    assert res.status == "ingested", res.reason
    assert res.dropped["Location.csv: velocity or time not a number"] == 2
    assert res.dropped["Location.csv: malformed row"] == 1  # the empty velocity
