"""The platform's own upload format (see docs/upload-format.md), version 1."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.simulate.export.common import (
    csv_bytes,
    json_bytes,
    lat_lon,
    sidecar_path,
    truth_columns,
    utc_datetime,
    write_folder_or_zip,
    write_truth,
)
from pipeline.simulate.trip import SimulatedTrip, TripSpec

FORMAT = "dvse-upload"
FORMAT_VERSION = 1
APP_VERSION = "1.4.2"


def name(spec: TripSpec) -> str:
    start = utc_datetime(spec.start_utc_ms)
    return f"{start:%Y%m%d-%H%M%S}_{spec.driver.handle}_trip{spec.trip_index:03d}"


def _xyz(t_ns: np.ndarray, v: np.ndarray) -> dict[str, np.ndarray]:
    v = v.astype(np.float32)
    return {"t_ns": t_ns, "x": v[:, 0], "y": v[:, 1], "z": v[:, 2]}


def metadata(trip: SimulatedTrip) -> dict:
    s = trip.spec
    m = s.device.model
    start = utc_datetime(s.start_utc_ms, s.driver.city.utc_offset_h)
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "app": {"name": "DVSE Recorder", "version": APP_VERSION},
        "driver": {"id": s.driver.driver_id, "email": s.driver.email, "phone": s.driver.phone},
        "device": {
            "id": s.device.device_id,
            "manufacturer": m.manufacturer,
            "model": m.model,
            "os": f"Android {m.android}",
        },
        "recording": {
            "start_local": start.isoformat(timespec="milliseconds"),
            "start_utc_ms": int(s.start_utc_ms),
            "timezone": s.driver.city.timezone,
            "clock": "elapsedRealtimeNanos",
            "clock_at_start_ns": int(s.boot_ns),
        },
        "sensors": {
            "accelerometer": {
                "file": "accelerometer.csv",
                "unit": "m/s^2",
                "calibrated": False,
                "rate_hz": trip.errors.rate_hz,
                "bias_estimate": np.round(trip.imu.acc_offset_estimate, 6).tolist(),
            },
            "gyroscope": {
                "file": "gyroscope.csv",
                "unit": "rad/s",
                "calibrated": False,
                "rate_hz": trip.errors.rate_hz,
                "bias_estimate": np.round(trip.imu.gyro_bias_estimate[0], 7).tolist(),
            },
            "magnetometer": {
                "file": "magnetometer.csv",
                "unit": "uT",
                "calibrated": False,
                "rate_hz": m.mag_rate_hz,
                "bias_estimate": np.round(trip.mag.hard_iron_estimate, 3).tolist(),
            },
            "gnss": {"file": "gnss.csv", "rate_hz": 1.0},
        },
    }


def files(trip: SimulatedTrip) -> dict[str, bytes]:
    g = trip.gnss
    lat, lon = lat_lon(trip.spec.origin, g.east, g.north)
    gnss = {
        "t_ns": trip.imu_ns(g.t),
        "utc_ms": np.round((trip.spec.start_utc_ms + g.t * 1e3) / 1e3).astype(np.int64) * 1000,
        "latitude_deg": np.round(lat, 7),
        "longitude_deg": np.round(lon, 7),
        "altitude_m": np.round(420.0 + g.up, 2),
        "speed_mps": g.speed.astype(np.float32),
        "speed_accuracy_mps": g.speed_accuracy.astype(np.float32),
        "horizontal_accuracy_m": g.horizontal_accuracy.astype(np.float32),
        "vertical_accuracy_m": g.vertical_accuracy.astype(np.float32),
        "bearing_deg": g.bearing.astype(np.float32),
        "bearing_accuracy_deg": g.bearing_accuracy.astype(np.float32),
        "satellites": g.satellites.astype(np.int32),
    }
    return {
        "metadata.json": json_bytes(metadata(trip)),
        "accelerometer.csv": csv_bytes(_xyz(trip.imu_ns(trip.imu.t), trip.imu.acc)),
        "gyroscope.csv": csv_bytes(_xyz(trip.imu_ns(trip.imu.gyro_t), trip.imu.gyro)),
        "magnetometer.csv": csv_bytes(_xyz(trip.imu_ns(trip.mag.t), trip.mag.mag)),
        "gnss.csv": csv_bytes(gnss),
    }


def write(trip: SimulatedTrip, out_dir: Path, as_zip: bool) -> list[Path]:
    upload = name(trip.spec)
    truth = write_truth(
        sidecar_path(out_dir, upload),
        truth_columns(trip.imu.truth, trip.imu_ns(trip.imu.t)),
        trip.truth_metadata(),
    )
    return [truth, write_folder_or_zip(out_dir / upload, files(trip), as_zip)]
