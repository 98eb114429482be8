"""Android GnssLogger ``.txt`` logs, as versions 2.0.4.2 and 3.0.6.4 of the app write them.

v3 phones log ``UncalAccel``/``UncalGyro``/``UncalMag`` (with the OS bias estimates) and
``Fix`` with ``elapsedRealtimeNanos``; v2 phones log calibrated ``Accel``/``Gyro``/``Mag``
and a ``Fix`` without it. Records are interleaved in time order, as the app writes them.
The app itself knows nothing of drivers: the uploader adds an envelope file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline import atomic
from pipeline.simulate.export.common import (
    envelope,
    envelope_path,
    json_bytes,
    lat_lon,
    sidecar_path,
    truth_columns,
    utc_datetime,
    write_truth,
)
from pipeline.simulate.trip import SimulatedTrip, TripSpec

RECORDS_V3 = {
    "Raw": "utcTimeMillis,TimeNanos,LeapSecond,TimeUncertaintyNanos,FullBiasNanos,BiasNanos,"
    "BiasUncertaintyNanos,DriftNanosPerSecond,DriftUncertaintyNanosPerSecond,"
    "HardwareClockDiscontinuityCount,Svid,TimeOffsetNanos,State,ReceivedSvTimeNanos,"
    "ReceivedSvTimeUncertaintyNanos,Cn0DbHz,PseudorangeRateMetersPerSecond,"
    "PseudorangeRateUncertaintyMetersPerSecond,AccumulatedDeltaRangeState,"
    "AccumulatedDeltaRangeMeters,AccumulatedDeltaRangeUncertaintyMeters,"
    "CarrierFrequencyHz,CarrierCycles,CarrierPhase,CarrierPhaseUncertainty,"
    "MultipathIndicator,SnrInDb,ConstellationType,AgcDb,BasebandCn0DbHz,"
    "FullInterSignalBiasNanos,FullInterSignalBiasUncertaintyNanos,"
    "SatelliteInterSignalBiasNanos,SatelliteInterSignalBiasUncertaintyNanos,CodeType,"
    "ChipsetElapsedRealtimeNanos",
    "UncalAccel": "utcTimeMillis,elapsedRealtimeNanos,UncalAccelXMps2,UncalAccelYMps2,"
    "UncalAccelZMps2,BiasXMps2,BiasYMps2,BiasZMps2",
    "UncalGyro": "utcTimeMillis,elapsedRealtimeNanos,UncalGyroXRadPerSec,UncalGyroYRadPerSec,"
    "UncalGyroZRadPerSec,DriftXRadPerSec,DriftYRadPerSec,DriftZRadPerSec",
    "UncalMag": "utcTimeMillis,elapsedRealtimeNanos,UncalMagXMicroT,UncalMagYMicroT,"
    "UncalMagZMicroT,BiasXMicroT,BiasYMicroT,BiasZMicroT",
    "Fix": "Provider,LatitudeDegrees,LongitudeDegrees,AltitudeMeters,SpeedMps,AccuracyMeters,"
    "BearingDegrees,UnixTimeMillis,SpeedAccuracyMps,BearingAccuracyDegrees,"
    "elapsedRealtimeNanos,VerticalAccuracyMeters,MockLocation,NumberOfUsedSignals,"
    "VerticalSpeedAccuracyMps,SolutionType",
    "Status": "UnixTimeMillis,SignalCount,SignalIndex,ConstellationType,Svid,"
    "CarrierFrequencyHz,Cn0DbHz,AzimuthDegrees,ElevationDegrees,UsedInFix,"
    "HasAlmanacData,HasEphemerisData,BasebandCn0DbHz",
}
RECORDS_V2 = {
    "Raw": RECORDS_V3["Raw"].rsplit(",", 7)[0],
    "Accel": "utcTimeMillis,elapsedRealtimeNanos,AccelXMps2,AccelYMps2,AccelZMps2",
    "Gyro": "utcTimeMillis,elapsedRealtimeNanos,GyroXRadPerSec,GyroYRadPerSec,GyroZRadPerSec",
    "Mag": "utcTimeMillis,elapsedRealtimeNanos,MagXmicroT,MagYmicroT,MagZmicroT",
    "Fix": "Provider,LatitudeDegrees,LongitudeDegrees,AltitudeMeters,SpeedMps,AccuracyMeters,"
    "BearingDegrees,UnixTimeMillis,SpeedAccuracyMps,BearingAccuracyDegrees",
    "Nav": "Svid,Type,Status,MessageId,Sub-messageId,Data(Bytes)",
    "Status": "UnixTimeMillis,SignalCount,SignalIndex,ConstellationType,Svid,"
    "CarrierFrequencyHz,Cn0DbHz,AzimuthDegrees,ElevationDegrees,UsedInFix,"
    "HasAlmanacData,HasEphemerisData",
}


def name(spec: TripSpec) -> str:
    local = utc_datetime(spec.start_utc_ms, spec.driver.city.utc_offset_h)
    return f"{spec.driver.handle}_gnss_log_{local:%Y_%m_%d_%H_%M_%S}.txt"


def header(spec: TripSpec) -> str:
    m = spec.device.model
    records = RECORDS_V3 if m.gnsslogger_version.startswith("v3") else RECORDS_V2
    lines = [
        "# ",
        "# Header Description:",
        "# ",
        f"# Version: {m.gnsslogger_version} Platform: {m.android} "
        f"Manufacturer: {m.manufacturer} Model: {m.model}",
        "# ",
    ]
    for rec, cols in records.items():
        lines += [f"# {rec},{cols}", "# "]
    return "\n".join(lines) + "\n"


def _str(values: np.ndarray | pa.Array) -> pa.Array:
    arr = values if isinstance(values, pa.Array) else pa.array(values, from_pandas=True)
    return pc.cast(arr, pa.large_string())


def _lines(prefix: str, columns: list[np.ndarray | pa.Array]) -> pa.Array:
    opts = pc.JoinOptions(null_handling="replace", null_replacement="")

    def lit(x: str) -> pa.Scalar:
        return pa.scalar(x, pa.large_string())

    joined = pc.binary_join_element_wise(
        lit(prefix), *[_str(c) for c in columns], lit(","), options=opts
    )
    return pc.binary_join_element_wise(joined, lit(""), lit("\n"))


def _sensor(
    trip: SimulatedTrip, rec: str, t: np.ndarray, xyz: np.ndarray, extra: np.ndarray | None
) -> tuple[np.ndarray, pa.Array]:
    ns = trip.imu_ns(t)
    cols: list = [trip.utc_ms(t), ns] + [xyz[:, i].astype(np.float32) for i in range(3)]
    if extra is not None:
        extra = np.broadcast_to(extra, xyz.shape).astype(np.float32)
        cols += [extra[:, i] for i in range(3)]
    return ns, _lines(rec, cols)


def _fix(trip: SimulatedTrip, v3: bool) -> tuple[np.ndarray, pa.Array]:
    g = trip.gnss
    lat, lon = lat_lon(trip.spec.origin, g.east, g.north)
    ns = trip.imu_ns(g.t)
    unix_ms = np.round((trip.spec.start_utc_ms + g.t * 1e3) / 1e3).astype(np.int64) * 1000
    n = g.t.size
    cols: list = [
        pa.array(["GPS"] * n),
        _str(np.round(lat, 10)),
        _str(np.round(lon, 10)),
        _str(np.round(420.0 + g.up, 6)),
        g.speed.astype(np.float32),
        g.horizontal_accuracy.astype(np.float32),
        g.bearing.astype(np.float32),
        unix_ms,
        g.speed_accuracy.astype(np.float32),
        g.bearing_accuracy.astype(np.float32),
    ]
    if v3:
        cols += [
            ns,
            g.vertical_accuracy.astype(np.float32),
            np.zeros(n, np.int64),
            pa.nulls(n, pa.int64()),
            pa.nulls(n, pa.float32()),
            pa.nulls(n, pa.int64()),
        ]
    return ns, _lines("Fix", cols)


def text(trip: SimulatedTrip) -> bytes:
    """The whole log as the app writes it: header, then records in time order."""
    imu, mag = trip.imu, trip.mag
    v3 = trip.spec.device.model.gnsslogger_version.startswith("v3")
    if v3:
        parts = [
            _sensor(trip, "UncalAccel", imu.t, imu.acc, imu.acc_offset_estimate),
            _sensor(trip, "UncalGyro", imu.gyro_t, imu.gyro, imu.gyro_bias_estimate),
            _sensor(trip, "UncalMag", mag.t, mag.mag, mag.hard_iron_estimate),
        ]
    else:
        parts = [
            _sensor(trip, "Accel", imu.t, imu.acc - imu.acc_offset_estimate, None),
            _sensor(trip, "Gyro", imu.gyro_t, imu.gyro - imu.gyro_bias_estimate, None),
            _sensor(trip, "Mag", mag.t, mag.mag - mag.hard_iron_estimate, None),
        ]
    parts.append(_fix(trip, v3))
    keys = np.concatenate([k for k, _ in parts])
    lines = pa.concat_arrays([a for _, a in parts]).take(pa.array(np.argsort(keys, kind="stable")))
    offsets = np.frombuffer(lines.buffers()[1], dtype=np.int64)[lines.offset :]
    data = lines.buffers()[2].to_pybytes()[offsets[0] : offsets[len(lines)]]
    return header(trip.spec).encode() + data


def write(trip: SimulatedTrip, out_dir: Path, as_zip: bool = False) -> list[Path]:
    upload = name(trip.spec)
    truth = write_truth(
        sidecar_path(out_dir, upload),
        truth_columns(trip.imu.truth, trip.imu_ns(trip.imu.t)),
        trip.truth_metadata(),
    )
    submitted = trip.spec.start_utc_ms + int(trip.duration_s * 1000) + 60_000
    env = envelope_path(out_dir, upload)
    atomic.write_bytes(env, json_bytes(envelope(trip.spec, upload, submitted)))
    log = out_dir / upload
    with atomic.file(log) as tmp:
        tmp.write_bytes(text(trip))
    return [truth, env, log]
