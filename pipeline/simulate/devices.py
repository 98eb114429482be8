"""Phone models and their sensor error characteristics.

Numbers per model sit inside the ranges of consumer MEMS data sheets (Bosch BMI260/
BMI270, ST LSM6DSO/LSM6DSR, TDK ICM-42605 families): accelerometer noise density
75-180 µg/√Hz, zero-g offset up to ±60 mg, gyroscope noise 0.003-0.008 °/s/√Hz.
A *device* is one physical phone: it draws its own offsets and biases from its model's
ranges once, and keeps them over all its trips (plus a small per-trip thermal shift).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.constants import GRAVITY
from pipeline.simulate.config import SensorConfig

G = GRAVITY  # standard gravity, m/s^2
MG = G / 1000.0  # one milli-g, m/s^2
DPS = np.pi / 180.0  # one degree per second, rad/s
# Accelerometer offset random walk: ~0.1 mg over a minute, 0.6 mg over an hour, the order
# of the bias instability that Allan-variance studies find for consumer MEMS parts
# (36 µg for an MPU-6000, Greenheck 2009; below ~0.1 mg for Android phones).
ACC_DRIFT_MG_PER_SQRT_S = 0.01


@dataclass(frozen=True)
class PhoneModel:
    manufacturer: str
    model: str
    marketing_name: str
    android: int
    acc_noise_ug: float  # accelerometer noise density, µg/√Hz
    acc_offset_mg: float  # zero-g offset bound per axis, mg
    acc_scale: float  # scale error bound (fraction)
    gyro_noise_dps: float  # gyroscope noise density, °/s/√Hz
    gyro_bias_dps: float  # zero-rate offset bound per axis, °/s
    gyro_drift_dps_per_sqrt_s: float  # bias random walk
    rates_hz: tuple[float, ...]  # IMU rates the phone offers
    mag_rate_hz: float
    jitter_ms: float  # timestamp jitter, 1 sigma
    acc_lsb: float  # accelerometer resolution, m/s^2
    gyro_lsb: float  # gyroscope resolution, rad/s
    gnsslogger_version: str  # what the phone's GnssLogger build writes
    has_uncalibrated: bool


CATALOGUE: tuple[PhoneModel, ...] = (
    PhoneModel(
        "Google",
        "Pixel 7",
        "Pixel 7",
        14,
        120,
        40,
        0.010,
        0.0040,
        0.5,
        0.004,
        (100, 200, 400),
        50,
        0.3,
        0.0024,
        0.00027,
        "v3.0.6.4",
        True,
    ),
    PhoneModel(
        "Google",
        "Pixel 4",
        "Pixel 4",
        10,
        160,
        60,
        0.020,
        0.0060,
        1.0,
        0.006,
        (50, 100, 200),
        50,
        0.8,
        0.0048,
        0.00053,
        "v2.0.4.2",
        False,
    ),
    PhoneModel(
        "samsung",
        "SM-S926U1",
        "Galaxy S24+",
        14,
        90,
        30,
        0.008,
        0.0030,
        0.4,
        0.003,
        (100, 200, 400),
        100,
        0.2,
        0.0024,
        0.00027,
        "v3.0.6.4",
        True,
    ),
    PhoneModel(
        "samsung",
        "SM-A515F",
        "Galaxy A51",
        12,
        180,
        60,
        0.030,
        0.0080,
        1.5,
        0.008,
        (50, 100),
        50,
        1.5,
        0.0048,
        0.00107,
        "v3.0.6.4",
        True,
    ),
    PhoneModel(
        "Xiaomi",
        "M2101K6G",
        "Redmi Note 10 Pro",
        13,
        150,
        50,
        0.020,
        0.0070,
        1.0,
        0.007,
        (50, 100, 200),
        50,
        1.0,
        0.0048,
        0.00053,
        "v3.0.6.4",
        True,
    ),
    PhoneModel(
        "OnePlus",
        "CPH2449",
        "OnePlus 11",
        14,
        100,
        35,
        0.010,
        0.0045,
        0.6,
        0.004,
        (100, 200, 400),
        100,
        0.3,
        0.0024,
        0.00027,
        "v3.0.6.4",
        True,
    ),
    PhoneModel(
        "motorola",
        "moto g(8) power",
        "moto g8 power",
        11,
        175,
        60,
        0.030,
        0.0080,
        1.5,
        0.008,
        (50, 100),
        50,
        2.0,
        0.0048,
        0.00107,
        "v2.0.4.2",
        False,
    ),
    PhoneModel(
        "samsung",
        "SM-G991B",
        "Galaxy S21",
        14,
        110,
        40,
        0.012,
        0.0040,
        0.6,
        0.004,
        (100, 200, 400),
        100,
        0.4,
        0.0024,
        0.00027,
        "v3.0.6.4",
        True,
    ),
)


@dataclass(frozen=True)
class PhoneErrors:
    """The error state of one physical phone on one trip (SI units)."""

    rate_hz: float
    acc_sigma: float  # white noise per sample, m/s^2
    acc_offset: np.ndarray  # (3,) m/s^2
    acc_thermal: np.ndarray  # (3,) m/s^2, offset shift reached as the phone warms up
    acc_drift: float  # offset random-walk density, m/s^2/√s
    acc_gain: np.ndarray  # (3, 3) scale and misalignment, applied to the true value
    gyro_sigma: float  # white noise per sample, rad/s
    gyro_bias: np.ndarray  # (3,) rad/s at trip start
    gyro_drift: float  # random-walk density, rad/s/√s
    gyro_gain: np.ndarray  # (3, 3)
    jitter_s: float
    acc_lsb: float
    gyro_lsb: float
    mag_hard_iron: np.ndarray  # (3,) µT, phone's own magnetisation (phone frame)
    mag_sigma: float  # µT per sample

    def as_dict(self) -> dict:
        out = {}
        for k, v in self.__dict__.items():
            out[k] = v.tolist() if isinstance(v, np.ndarray) else v
        return out


def draw_device_constants(rng: np.random.Generator, model: PhoneModel) -> dict:
    """Constants of one physical phone, kept over all its trips."""
    return {
        "acc_offset": rng.uniform(-1, 1, 3) * model.acc_offset_mg * MG,
        "acc_scale": rng.uniform(-1, 1, 3) * model.acc_scale,
        "acc_misalign": rng.normal(0, 0.004, (3, 3)),
        "gyro_bias": rng.uniform(-1, 1, 3) * model.gyro_bias_dps * DPS,
        "gyro_scale": rng.uniform(-1, 1, 3) * 0.01,
        "gyro_misalign": rng.normal(0, 0.003, (3, 3)),
        "mag_hard_iron": rng.normal(0, 25.0, 3),
        "rate_hz": float(rng.choice(model.rates_hz)),
    }


def _gain(scale: np.ndarray, misalign: np.ndarray) -> np.ndarray:
    m = misalign.copy()
    np.fill_diagonal(m, 0.0)
    return np.diag(1.0 + scale) + m


def trip_errors(
    rng: np.random.Generator, model: PhoneModel, const: dict, cfg: SensorConfig
) -> PhoneErrors:
    """The phone's error state for one trip: device constants plus a thermal shift."""
    rate = float(cfg.imu_rate_hz or const["rate_hz"])
    if not cfg.errors:
        return PhoneErrors(
            rate_hz=rate,
            acc_sigma=0.0,
            acc_offset=np.zeros(3),
            acc_thermal=np.zeros(3),
            acc_drift=0.0,
            acc_gain=np.eye(3),
            gyro_sigma=0.0,
            gyro_bias=np.zeros(3),
            gyro_drift=0.0,
            gyro_gain=np.eye(3),
            jitter_s=model.jitter_ms * 1e-3 if cfg.jitter else 0.0,
            acc_lsb=0.0,
            gyro_lsb=0.0,
            mag_hard_iron=np.zeros(3),
            mag_sigma=0.0,
        )
    bandwidth = rate / 2.0
    thermal_acc = rng.normal(0, 3.0 * MG, 3)
    thermal_gyro = rng.normal(0, 0.05 * DPS, 3)
    return PhoneErrors(
        rate_hz=rate,
        acc_sigma=model.acc_noise_ug * 1e-6 * G * np.sqrt(bandwidth),
        acc_offset=np.clip(const["acc_offset"] + thermal_acc, -58 * MG, 58 * MG),
        acc_thermal=np.clip(rng.normal(0, 1.0 * MG, 3), -2 * MG, 2 * MG),
        acc_drift=ACC_DRIFT_MG_PER_SQRT_S * MG,
        acc_gain=_gain(const["acc_scale"], const["acc_misalign"]),
        gyro_sigma=model.gyro_noise_dps * DPS * np.sqrt(bandwidth),
        gyro_bias=const["gyro_bias"] + thermal_gyro,
        gyro_drift=model.gyro_drift_dps_per_sqrt_s * DPS,
        gyro_gain=_gain(const["gyro_scale"], const["gyro_misalign"]),
        jitter_s=model.jitter_ms * 1e-3 if cfg.jitter else 0.0,
        acc_lsb=model.acc_lsb,
        gyro_lsb=model.gyro_lsb,
        mag_hard_iron=np.asarray(const["mag_hard_iron"]),
        mag_sigma=0.4,
    )
