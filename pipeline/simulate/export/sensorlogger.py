"""Sensor Logger (tszheichoi/awesome-sensor-logger) Android exports: a folder (or zip) of
CSVs named per sensor, columns ``time`` (Unix ns), ``seconds_elapsed``, then ``z,y,x``.

``*Uncalibrated.csv`` hold raw values (with bias); ``TotalAcceleration.csv``,
``Gyroscope.csv`` and ``Magnetometer.csv`` the OS-calibrated ones. Phones without
uncalibrated sensors only write the calibrated files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline import atomic
from pipeline.simulate.export.common import (
    csv_bytes,
    envelope,
    envelope_path,
    json_bytes,
    lat_lon,
    sidecar_path,
    truth_columns,
    utc_datetime,
    write_folder_or_zip,
    write_truth,
)
from pipeline.simulate.trip import SimulatedTrip, TripSpec

APP_VERSION = "1.28"


def name(spec: TripSpec) -> str:
    local = utc_datetime(spec.start_utc_ms, spec.driver.city.utc_offset_h)
    return f"{spec.driver.handle}-{local:%Y-%m-%d_%H-%M-%S}"


def unix_ns(trip: SimulatedTrip, t: np.ndarray) -> np.ndarray:
    return trip.spec.start_utc_ms * 1_000_000 + np.round(t * 1e9).astype(np.int64)


def _zyx(trip: SimulatedTrip, t: np.ndarray, v: np.ndarray) -> bytes:
    v = v.astype(np.float32)
    return csv_bytes(
        {
            "time": unix_ns(trip, t),
            "seconds_elapsed": np.round(t, 9),
            "z": v[:, 2],
            "y": v[:, 1],
            "x": v[:, 0],
        }
    )


def files(trip: SimulatedTrip) -> dict[str, bytes]:
    s, imu, mag, g = trip.spec, trip.imu, trip.mag, trip.gnss
    m = s.device.model
    rate_ms = round(1000.0 / trip.errors.rate_hz)
    local = utc_datetime(s.start_utc_ms, s.driver.city.utc_offset_h)
    out = {
        "TotalAcceleration.csv": _zyx(trip, imu.t, imu.acc - imu.acc_offset_estimate),
        "Gyroscope.csv": _zyx(trip, imu.gyro_t, imu.gyro - imu.gyro_bias_estimate),
        "Magnetometer.csv": _zyx(trip, mag.t, mag.mag - mag.hard_iron_estimate),
        "Annotation.csv": b"",
    }
    sensors = ["TotalAcceleration", "Gyroscope", "Magnetometer", "Location", "Annotation"]
    if m.has_uncalibrated:
        out["AccelerometerUncalibrated.csv"] = _zyx(trip, imu.t, imu.acc)
        out["GyroscopeUncalibrated.csv"] = _zyx(trip, imu.gyro_t, imu.gyro)
        out["MagnetometerUncalibrated.csv"] = _zyx(trip, mag.t, mag.mag)
        sensors += [
            "AccelerometerUncalibrated",
            "GyroscopeUncalibrated",
            "MagnetometerUncalibrated",
        ]
    lat, lon = lat_lon(s.origin, g.east, g.north)
    out["Location.csv"] = csv_bytes(
        {
            "time": unix_ns(trip, g.t),
            "seconds_elapsed": np.round(g.t, 9),
            "bearingAccuracy": g.bearing_accuracy,
            "speedAccuracy": g.speed_accuracy,
            "verticalAccuracy": g.vertical_accuracy,
            "horizontalAccuracy": g.horizontal_accuracy,
            "speed": g.speed,
            "bearing": g.bearing,
            "altitude": np.round(420.0 + g.up, 4),
            "longitude": np.round(lon, 7),
            "latitude": np.round(lat, 7),
        }
    )
    rates = {"Location": "0", "Annotation": ""}
    meta = {
        "version": "3",
        "device name": m.model,
        "recording epoch time": str(s.start_utc_ms),
        "recording time": f"{local:%Y-%m-%d_%H-%M-%S}",
        "recording timezone": s.driver.city.timezone,
        "platform": "android",
        "appVersion": APP_VERSION,
        "device id": s.device.device_id,
        "sensors": "|".join(sensors),
        "sampleRateMs": "|".join(rates.get(x, str(rate_ms)) for x in sensors),
    }
    out["Metadata.csv"] = (",".join(meta) + "\n" + ",".join(meta.values())).encode()
    return out


def write(trip: SimulatedTrip, out_dir: Path, as_zip: bool) -> list[Path]:
    upload = name(trip.spec)
    truth = write_truth(
        sidecar_path(out_dir, upload),
        truth_columns(trip.imu.truth, unix_ns(trip, trip.imu.t)),
        trip.truth_metadata(),
    )
    submitted = trip.spec.start_utc_ms + int(trip.duration_s * 1000) + 60_000
    env = envelope_path(out_dir, upload)
    atomic.write_bytes(env, json_bytes(envelope(trip.spec, upload, submitted)))
    return [truth, env, write_folder_or_zip(out_dir / upload, files(trip), as_zip)]
