"""The adapters on real third-party recordings (../shared/data/real)."""

import numpy as np
import pyarrow.csv as pacsv
import pytest

from pipeline.formats import detect, gnsslogger
from pipeline.formats.source import Upload


def test_gnsslogger_v3_pixel7(real_data):
    path = real_data / "gnsslogger" / "pixel7_android14_gnsslogger_v3.txt"
    up = Upload.open(path)
    assert detect(up) is gnsslogger
    rec = gnsslogger.read(up)
    assert (rec.manufacturer, rec.model) == ("Google", "Pixel 7")
    assert len(rec.acc) == len(rec.gyro) == len(rec.mag) == 10  # the log holds 10 of each
    gps = [ln for ln in path.read_text().splitlines() if ln.startswith("Fix,GPS,")]
    assert len(rec.gnss) == len(gps) == 94  # GPS preferred over the fused FLP provider
    assert np.all(rec.gnss.speed >= 0) and np.all(np.isfinite(rec.gnss.t_ns))
    norm = np.linalg.norm(rec.acc.xyz, axis=1)
    assert 8.5 < np.median(norm) < 11.5


def test_gnsslogger_v2_pixel4_malformed_fix_is_dropped_and_counted(real_data):
    up = Upload.open(real_data / "gnsslogger" / "pixel4_gnsslogger_v2_malformed_fix.txt")
    rec = gnsslogger.read(up)
    assert rec.model == "Pixel 4" and len(rec.acc) == 22 and len(rec.gyro) == 22
    assert rec.dropped["Fix: malformed row"] == 1  # the "-29co.199999" altitude
    assert len(rec.gnss) == 2  # its two GPS fixes; v2 has no elapsedRealtimeNanos
    # v2 fixes are mapped onto the sensor clock through utcTimeMillis
    assert abs(rec.gnss.t_ns[0] - rec.acc.t_ns[0]) < 10e9


def test_real_gnsslogger_excerpts_are_quarantined_with_reasons(real_data, ws):
    logs = sorted((real_data / "gnsslogger").glob("*.txt"))
    res = {r.path.name: r for r in ws.ingest(*logs)}
    assert res["pixel7_android14_gnsslogger_v3.txt"].reason_code == "low_rate"  # 10 samples
    assert res["pixel4_gnsslogger_v2_malformed_fix.txt"].reason_code == "too_short"  # 0.1 s
    for r in res.values():
        assert r.status == "quarantined"
        kept = ws.quarantine / r.upload_hash / "original" / r.path.name
        assert kept.read_bytes() == r.path.read_bytes()


def test_sensorlogger_car_export_lake_speeds_match_location_csv(real_data, ws, tmp_path):
    from pipeline.ingest import Provenance, ingest_uploads
    from tests.pipeline.ingest.conftest import SECRET, Workspace

    src = real_data / "sensorlogger" / "android_s24_test_car"
    loc = pacsv.read_csv(src / "Location.csv").to_pydict()
    # a loop round the block: never 230 m from its start, and it ends 21 m from it, so
    # the 200 m privacy radius around both ends leaves nothing of a crowd upload
    lat, lon = np.radians(loc["latitude"]), np.radians(loc["longitude"])
    d0 = 6_371_000 * np.hypot(lat - lat[0], (lon - lon[0]) * np.cos(lat))
    assert d0.max() < 230 and d0[-1] < 25
    (private,) = ws.ingest(src)
    assert private.status == "ingested" and private.n_trajectories == 0
    # as the published recording it is, it is kept whole
    pub = Workspace(tmp_path / "published")
    (res,) = ingest_uploads(
        [src], pub.lake, pub.quarantine, SECRET, provenance=Provenance(published=True)
    )
    assert res.status == "ingested" and res.n_trajectories == 1, res.reason
    ws = pub
    v_loc = np.asarray(loc["speed"], dtype=np.float32)
    rows = ws.sql("SELECT sec, speed_mps, fix_offset_ms FROM gnss WHERE labeled ORDER BY sec")
    assert 180 < len(rows) <= 203  # the whole 203 s trip
    # every labeled second carries a speed that Location.csv reported, unchanged
    assert all(np.any(v_loc == np.float32(v)) for _, v, _ in rows)
    # and it is the fix nearest the second's epoch, in time order
    picked = [int(np.flatnonzero(v_loc == np.float32(v))[0]) for _, v, _ in rows]
    assert np.all(np.diff(picked) >= 0)
    assert all(abs(off) <= 500 for _, _, off in rows)
    speeds = np.array([v for _, v, _ in rows])
    assert speeds.max() == pytest.approx(v_loc.max(), abs=1.0)
    (fmt, dclass, rate) = ws.sql(
        "SELECT source_format, device_class, imu_rate_hz FROM trajectories"
    )[0]
    assert fmt == "sensorlogger" and dclass == "phone-50hz" and 55 < rate < 62


def test_kitti_drives_import_as_vehicle_frame_benchmark_with_truth(kitti_drives, ws):
    assert len(kitti_drives) >= 3
    results = ws.ingest(*kitti_drives)
    ok = [r for r in results if r.status == "ingested"]
    assert ok and all(r.source_format == "kitti" for r in results)
    for r in results:
        assert r.status == "ingested" or r.reason_code in ("too_short",), r.reason
    frames = ws.sql("SELECT DISTINCT frame, device_class, has_truth FROM trajectories")
    assert frames == [("vehicle", "vehicle-10hz", True)]
    stored = ws.lake.read("trajectories", columns=["simulated"]).column(0).to_pylist()
    assert set(stored) == {False}  # a ground truth, and real
    rows = np.array(ws.sql("SELECT speed_mps, truth_speed_mps FROM gnss WHERE labeled"))
    moving = rows[:, 1] > 2.0
    assert moving.sum() > 20
    # horizontal GNSS-like speed and the forward ground truth agree in a car
    assert np.abs(rows[moving, 0] - rows[moving, 1]).mean() < 0.3
    # the vehicle-frame accelerometer reads gravity on z (up)
    z = np.array(ws.sql("SELECT avg(z) FROM imu WHERE sensor = 'acc'"))[0, 0]
    assert z == pytest.approx(9.8, abs=0.3)


def test_kitti_reads_the_body_frame_where_pitch_leaks_gravity_forward(kitti_drives):
    """A sensor bolted to the car (a phone in its mount) measures in the body frame, where
    road grade and body pitch put gravity on the forward axis: the adapter reads OXTS's
    ``ax ay az``/``wx wy wz``, not its level-frame ``af al au``/``wf wl wu``, from which
    the INS has taken the attitude out (``ax ≈ af - sin(pitch) au``)."""
    from pipeline.formats import kitti

    drive = next(d for d in kitti_drives if "0009" in d.name)
    rec = kitti.read(Upload.open(drive))
    rows = np.array([np.loadtxt(f) for f in sorted((drive / "data").glob("*.txt"))])
    pitch, af, au = rows[:, 4], rows[:, 14], rows[:, 16]
    forward = rec.acc.xyz[:, 1]
    leak = np.sin(pitch) * au  # the gravity the level frame has taken out
    assert np.std(leak) > 0.02  # the drive pitches: the two frames differ
    # (approximately: the level frame also takes the roll out)
    assert np.abs(forward - (af - leak)).mean() < 0.02
    assert np.abs(forward - af).mean() > 5 * np.abs(forward - (af - leak)).mean()
    # the angular rates in the platform's frame (x right, y forward, z up): the gyroscope's
    # up axis turns with the INS's yaw (counter-clockwise), its right axis with the nose up
    # (OXTS pitch is positive nose down)
    dt = np.diff(rec.gyro.t_ns) / 1e9
    yaw_rate = np.diff(np.unwrap(rows[:, 5])) / dt
    nose_down_rate = np.diff(pitch) / dt
    assert np.corrcoef(yaw_rate, rec.gyro.xyz[1:, 2])[0, 1] > 0.99
    assert np.corrcoef(nose_down_rate, rec.gyro.xyz[1:, 0])[0, 1] < -0.8
