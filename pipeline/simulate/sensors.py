"""Sensor measurements of a phone riding in a simulated car: IMU, magnetometer and GNSS.

Measurement model (phone frame, per sample):

    acc  = Ka (R_p_v (f_v + vib_v + a_hand)) + offset(t) + n_a       quantised to the LSB
    gyro = Kg (R_p_v (w_v + vib_w) + w_rel) + bias(t) + n_g
    mag  = R_p_v (Ms R_v_w B_w + h_car + d(t)) + h_phone + n_m

``f_v`` is the specific force of the car body, ``w_v`` its angular rate, ``K`` scale and
misalignment, ``offset``/``bias`` the device's zero-g offset and zero-rate offset, each
with a thermal shift and a random walk. GNSS reports speed ``|v(t - delay) + n|`` at 1 Hz.
Times are float seconds since the trip start; exporters turn them into nanosecond clocks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, lfilter, sosfilt

from pipeline import rotations as rot
from pipeline.simulate.config import GnssConfig
from pipeline.simulate.devices import DPS, PhoneErrors
from pipeline.simulate.placement import VIBRATION_GAIN, PoseTimeline
from pipeline.simulate.vehicle import DT, Kinematics, cumtrapz, motion_at

GEAR_RATIOS = (13.5, 8.3, 5.8, 4.5, 3.6, 3.0)  # overall (gearbox x final drive)
# Road vibration at 15 m/s (m/s^2) and its growth with speed, fitted to the real phone
# recordings' per-second std of |acc| per speed band (benchmarks/diagnostics/sim_vs_real.py).
ROUGHNESS = (0.22, 0.62)
ROUGHNESS_SPEED_EXPONENT = 0.4
# The road's spectrum at the phone: body bounce (1-2.5 Hz), the seat and mount resonance
# (3-8 Hz) and wheel hop (8-18 Hz), amplitudes of unit-variance band noises whose power
# shares at speed (0.35, 0.18, 0.47) are the real phone recordings' median shares of |acc|
# power in 0.5-3, 3-8 and 8-25 Hz over their moving 4 s segments
# (benchmarks/diagnostics/sim_vs_real.py; the wheel hop alone with half a bounce, before
# 2026-12-17, put 0.75 above 8 Hz against the phones' 0.19-0.56). The total is as before
# (sqrt(1.25)) at every speed: the per-second level, fitted first, stays. Below
# ROAD_SPECTRUM_SPEED the higher bands fade as (v / ROAD_SPECTRUM_SPEED)^exponent against
# the bounce: a road's roughness is a spatial spectrum (ISO 8608), whose temporal
# frequencies are the speed times its wavenumbers, so a slow car feels less of the high
# ones (the phones below 5 m/s: 0.47-0.61 of the power under 3 Hz).
ROAD_SPECTRUM_SPEED = 8.0  # m/s
ROAD_SPECTRUM = {  # band: (low Hz, high Hz, amplitude at speed, exponent below it)
    "bounce": (1.0, 2.5, 0.661, 0.0),
    "mount": (3.0, 8.0, 0.474, 0.25),
    "wheel_hop": (8.0, 18.0, 0.766, 0.5),
}


@dataclass(frozen=True)
class VehicleProfile:
    electric: bool
    cylinders: int
    idle_rpm: float
    engine_amp: float  # m/s^2 at idle, before mount gain
    roughness: float  # m/s^2 of road vibration at 15 m/s
    tyre_radius: float  # m
    hard_iron: np.ndarray  # µT, vehicle frame
    soft_iron: np.ndarray  # (3, 3)

    @staticmethod
    def draw(rng: np.random.Generator, ev_fraction: float) -> VehicleProfile:
        return VehicleProfile(
            electric=bool(rng.random() < ev_fraction),
            cylinders=int(rng.choice([3, 4, 4, 4, 6])),
            idle_rpm=float(rng.uniform(700, 900)),
            engine_amp=float(rng.uniform(0.05, 0.20)),
            roughness=float(rng.uniform(ROUGHNESS[0], ROUGHNESS[1])),
            tyre_radius=float(rng.uniform(0.29, 0.34)),
            hard_iron=rng.normal(0, 8.0, 3),
            soft_iron=np.eye(3) + rng.normal(0, 0.03, (3, 3)),
        )


def sample_times(
    rng: np.random.Generator,
    duration_s: float,
    rate_hz: float,
    jitter_s: float,
    start_s: float = 0.0,
) -> np.ndarray:
    """Strictly increasing sample times: nominal period, clock skew and bounded jitter."""
    n = int(np.floor((duration_s - start_s) * rate_hz))
    period = 1.0 / rate_hz
    skew = 1.0 + rng.normal(0, 20e-6)  # crystal tolerance, ~20 ppm
    t = start_s + np.arange(n) * period * skew
    if jitter_s > 0:  # |jitter| < 0.45 period keeps the order
        t += np.clip(rng.normal(0, jitter_s, n), -0.45 * period, 0.45 * period)
    return t[(t >= 0) & (t <= duration_s)]


def _bandpass(rng: np.random.Generator, n: int, rate: float, lo: float, hi: float) -> np.ndarray:
    hi = min(hi, 0.45 * rate)
    sos = butter(2, [lo, hi], btype="band", fs=rate, output="sos")
    x = sosfilt(sos, rng.standard_normal((n, 3)), axis=0)
    return x / max(float(np.std(x)), 1e-12)


def _engine_frequency(speed: np.ndarray, veh: VehicleProfile) -> np.ndarray:
    """Firing frequency (Hz): the highest gear that keeps the engine above 1400 rpm."""
    wheel_rpm = speed / (2 * np.pi * veh.tyre_radius) * 60.0
    rpm = wheel_rpm * GEAR_RATIOS[0]
    for ratio in GEAR_RATIOS[1:]:
        candidate = wheel_rpm * ratio
        rpm = np.where(candidate >= 1400.0, candidate, rpm)
    return np.maximum(rpm, veh.idle_rpm) / 60.0 * veh.cylinders / 2.0


def vibration(
    rng: np.random.Generator,
    t: np.ndarray,
    speed: np.ndarray,
    accel: np.ndarray,
    veh: VehicleProfile,
    rate: float,
    placement: str,
) -> tuple[np.ndarray, np.ndarray]:
    """Engine and road vibration in the vehicle frame: (acceleration, angular rate)."""
    n = t.size
    gain = VIBRATION_GAIN[placement]
    acc = np.zeros((n, 3))
    gyr = np.zeros((n, 3))
    if n < 16:
        return acc, gyr
    if not veh.electric:
        f = _engine_frequency(speed, veh)
        phase = 2 * np.pi * np.concatenate([[0.0], np.cumsum(f[1:] * np.diff(t))])
        # the sensor's digital low-pass filter passes little above ~0.45 of its rate
        atten = 1.0 / np.sqrt(1.0 + (f / (0.45 * rate)) ** 8)
        load = 1.0 + 0.5 * np.clip(accel, 0.0, 3.0) / 3.0
        amp = veh.engine_amp * gain * atten * load
        direction = np.array([0.25, 0.35, 0.9]) / np.linalg.norm([0.25, 0.35, 0.9])
        wave = np.sin(phase) + 0.3 * np.sin(2 * phase + 1.0)
        acc += (amp * wave)[:, None] * direction
        gyr += (0.02 * amp * wave)[:, None] * direction[::-1]
    moving = np.clip(speed / 15.0, 0.0, 2.5) ** ROUGHNESS_SPEED_EXPONENT
    bands = {k: _bandpass(rng, n, rate, lo, hi) for k, (lo, hi, _, _) in ROAD_SPECTRUM.items()}
    slow = np.clip(speed / ROAD_SPECTRUM_SPEED, 0.0, 1.0)
    weights = {k: amp * slow**exponent for k, (_, _, amp, exponent) in ROAD_SPECTRUM.items()}
    # the same total at every speed (the level was fitted per speed band): the spectrum
    # moves, the power does not
    total = np.sqrt(sum(w**2 for w in weights.values()))
    at_speed = np.sqrt(sum(amp**2 for _, _, amp, _ in ROAD_SPECTRUM.values()))
    norm = at_speed / np.maximum(total, 1e-12)
    road = sum((w * norm)[:, None] * bands[k] for k, w in weights.items())
    axes = np.array([0.3, 0.4, 1.0])
    acc += (veh.roughness * gain * moving)[:, None] * road * axes
    turn = 0.5 * bands["wheel_hop"] + 0.5 * bands["mount"] + bands["bounce"]
    gyr += (0.04 * veh.roughness * gain * moving)[:, None] * turn
    return acc, gyr


def _random_walk(rng: np.random.Generator, t: np.ndarray, density: float) -> np.ndarray:
    """Three-axis random walk with the given density (unit/√s), sampled at ``t``."""
    if density <= 0 or t.size == 0:
        return np.zeros((t.size, 3))
    knots = np.arange(0.0, t[-1] + 2.0, 1.0)
    walk = np.cumsum(rng.normal(0, density, (knots.size, 3)), axis=0)
    walk -= walk[0]
    return np.stack([np.interp(t, knots, walk[:, i]) for i in range(3)], axis=-1)


def _quantise(x: np.ndarray, lsb: float) -> np.ndarray:
    return np.round(x / lsb) * lsb if lsb > 0 else x


@dataclass
class ImuStream:
    t: np.ndarray  # s since trip start
    acc: np.ndarray  # (N, 3) m/s^2, uncalibrated (includes offset)
    gyro_t: np.ndarray
    gyro: np.ndarray  # (N, 3) rad/s, uncalibrated (includes bias)
    acc_offset_estimate: np.ndarray  # (3,) what the OS would subtract for "calibrated"
    gyro_bias_estimate: np.ndarray  # (N, 3) the OS drift estimate at gyro times
    truth: dict[str, np.ndarray]  # at accelerometer times


def simulate_imu(
    rng: np.random.Generator,
    kin: Kinematics,
    poses: PoseTimeline,
    veh: VehicleProfile,
    err: PhoneErrors,
    vibration_on: bool,
) -> ImuStream:
    duration = kin.duration_s
    rate = err.rate_hz
    t_a = sample_times(rng, duration, rate, err.jitter_s)
    gyro_offset = float(rng.uniform(0.0, 0.3)) / rate  # gyro sampled a little later
    t_g = sample_times(rng, duration, rate, err.jitter_s, start_s=gyro_offset)

    m_a = motion_at(kin, t_a)
    R_wv = m_a.R_w_v()
    f_v = m_a.specific_force(R_wv)
    R_vp, _, a_hand, handling = poses.evaluate(t_a)
    if vibration_on:
        vib_a, _ = vibration(rng, t_a, m_a.speed, m_a.accel, veh, rate, poses.placement)
        tremor = _bandpass(rng, t_a.size, rate, 3.0, 8.0) if t_a.size >= 16 else 0.0
        vib_a = vib_a + 0.3 * handling[:, None] * tremor
    else:
        vib_a = 0.0
    acc_true = np.einsum("nji,nj->ni", R_vp, f_v + vib_a + a_hand)
    thermal = err.acc_thermal * (1.0 - np.exp(-t_a / 900.0))[:, None]
    drift = _random_walk(rng, t_a, err.acc_drift)
    acc = acc_true @ err.acc_gain.T + err.acc_offset + thermal + drift
    if err.acc_sigma > 0:
        acc += rng.normal(0, err.acc_sigma, acc.shape)
    acc = _quantise(acc, err.acc_lsb)

    m_g = motion_at(kin, t_g)
    w_v = m_g.angular_rate()
    R_vp_g, w_rel, _, handling_g = poses.evaluate(t_g)
    if vibration_on:
        _, vib_w = vibration(rng, t_g, m_g.speed, m_g.accel, veh, rate, poses.placement)
        if t_g.size >= 16:
            vib_w = vib_w + 0.15 * handling_g[:, None] * _bandpass(rng, t_g.size, rate, 3, 8)
    else:
        vib_w = 0.0
    gyro_true = np.einsum("nji,nj->ni", R_vp_g, w_v + vib_w) + w_rel
    bias = err.gyro_bias + _random_walk(rng, t_g, err.gyro_drift)
    gyro = gyro_true @ err.gyro_gain.T + bias
    if err.gyro_sigma > 0:
        gyro += rng.normal(0, err.gyro_sigma, gyro.shape)
    gyro = _quantise(gyro, err.gyro_lsb)

    # The OS's online calibration: gyro drift tracked with a lag and a residual error,
    # accelerometer offset rarely estimated well (many phones report zeros).
    resid = rng.normal(0, 0.05 * DPS, 3)
    lag = max(1, round(30.0 * rate))
    gyro_est = (
        np.vstack([np.repeat(bias[:1], min(lag, bias.shape[0]), axis=0), bias[:-lag]])[
            : bias.shape[0]
        ]
        + resid
    )
    acc_est = err.acc_offset * rng.uniform(0.0, 0.8) if rng.random() < 0.5 else np.zeros(3)

    q_vp = rot.matrix_to_quat(R_vp)
    truth = {
        "speed_mps": m_a.speed,
        "accel_mps2": m_a.accel,
        "distance_m": m_a.distance,
        "q_w": q_vp[:, 0],
        "q_x": q_vp[:, 1],
        "q_y": q_vp[:, 2],
        "q_z": q_vp[:, 3],
        "heading_rad": m_a.heading,
        "pitch_rad": m_a.pitch,
        "roll_rad": m_a.roll,
        "handling": handling,
    }
    return ImuStream(t_a, acc, t_g, gyro, acc_est, gyro_est, truth)


@dataclass(frozen=True)
class EarthField:
    total_ut: float
    inclination: float  # rad, positive downward (northern hemisphere)
    declination: float  # rad

    def world(self) -> np.ndarray:
        h = self.total_ut * np.cos(self.inclination)
        return np.array(
            [
                h * np.sin(self.declination),
                h * np.cos(self.declination),
                -self.total_ut * np.sin(self.inclination),
            ]
        )


@dataclass
class MagStream:
    t: np.ndarray
    mag: np.ndarray  # (N, 3) µT, uncalibrated (includes the phone's hard iron)
    hard_iron_estimate: np.ndarray  # (3,)


def simulate_mag(
    rng: np.random.Generator,
    kin: Kinematics,
    poses: PoseTimeline,
    veh: VehicleProfile,
    err: PhoneErrors,
    rate_hz: float,
    field: EarthField,
) -> MagStream:
    t = sample_times(rng, kin.duration_s, rate_hz, err.jitter_s)
    m = motion_at(kin, t)
    R_vp, *_ = poses.evaluate(t)
    b_v = np.einsum("nji,j->ni", m.R_w_v(), field.world()) @ veh.soft_iron.T + veh.hard_iron
    # in-car disturbances: passing trucks, bridges, rails; EV traction current
    n_events = rng.poisson(30.0 * kin.duration_s / 3600.0)
    for t0, width, vec in zip(
        rng.uniform(0, kin.duration_s, n_events),
        rng.uniform(0.5, 2.0, n_events),
        rng.normal(0, 6.0, (n_events, 3)),
        strict=True,
    ):
        i0, i1 = np.searchsorted(t, [t0 - 5 * width, t0 + 5 * width])
        b_v[i0:i1] += np.exp(-0.5 * ((t[i0:i1] - t0) / width) ** 2)[:, None] * vec
    if veh.electric:
        b_v += (4.0 * np.abs(m.accel))[:, None] * np.array([0.2, -0.6, 0.4])
    mag = np.einsum("nji,nj->ni", R_vp, b_v) + err.mag_hard_iron
    if err.mag_sigma > 0:
        mag += rng.normal(0, err.mag_sigma, mag.shape)
    mag = _quantise(mag, 0.15 if err.mag_sigma > 0 else 0.0)
    return MagStream(t, mag, err.mag_hard_iron + rng.normal(0, 2.0, 3))


@dataclass
class GnssStream:
    t: np.ndarray  # fix timestamps on the phone clock, s since trip start
    speed: np.ndarray  # m/s
    speed_accuracy: np.ndarray
    horizontal_accuracy: np.ndarray
    vertical_accuracy: np.ndarray
    bearing: np.ndarray  # deg clockwise from north, NaN when slow
    bearing_accuracy: np.ndarray
    east: np.ndarray  # m from the trip origin (exporters turn these into lat/lon)
    north: np.ndarray
    up: np.ndarray
    satellites: np.ndarray
    delay_s: float
    outages: list[tuple[float, float]]  # long outages (tunnels, garages)
    dropouts: list[tuple[float, float]]  # short gaps


def _intervals(
    rng: np.random.Generator,
    rate_per_hour: float,
    length: tuple[float, float],
    lo: float,
    hi: float,
) -> list[tuple[float, float]]:
    if hi <= lo:
        return []
    n = rng.poisson(rate_per_hour * (hi - lo) / 3600.0)
    out: list[tuple[float, float]] = []
    for start in np.sort(rng.uniform(lo, hi, n)):
        dur = float(rng.uniform(*length))
        end = min(float(start) + dur, hi)
        if out and start < out[-1][1] + 10.0:
            continue  # keep intervals apart so each stays visible
        out.append((float(start), end))
    return out


def _inside(t: np.ndarray, intervals: list[tuple[float, float]]) -> np.ndarray:
    mask = np.zeros(t.size, dtype=bool)
    for a, b in intervals:
        mask |= (t >= a) & (t < b)
    return mask


def simulate_gnss(
    rng: np.random.Generator, kin: Kinematics, cfg: GnssConfig, second_phase: float = 0.0
) -> GnssStream:
    """1 Hz fixes at whole UTC seconds (``second_phase``: UTC fraction at the trip start).

    The reported speed lags the motion by the trip's delay (receiver filtering), while its
    timestamp is the epoch: the lag is in the content, as on real phones.
    """
    duration = kin.duration_s
    delay = float(rng.uniform(*cfg.delay_s))
    sigma_v = float(rng.uniform(*cfg.speed_noise_mps))
    first_fix = float(rng.uniform(*cfg.first_fix_s))
    outages = _intervals(rng, cfg.outages_per_hour, cfg.outage_s, first_fix + 30.0, duration - 30.0)
    if rng.random() < cfg.garage_start_probability:
        garage_end = first_fix + float(rng.uniform(20.0, 90.0))
        outages = [(0.0, garage_end)] + [o for o in outages if o[0] > garage_end + 10.0]
    dropouts = [
        d
        for d in _intervals(rng, cfg.dropouts_per_hour, cfg.dropout_s, first_fix, duration - 5.0)
        if not _inside(np.array([d[0], d[1]]), outages).any()
    ]

    first_epoch = np.ceil(first_fix + second_phase) - second_phase
    t = first_epoch + np.arange(0.0, max(0.0, duration - first_epoch), 1.0)
    t = t + rng.normal(0, 0.002, t.size)  # delivery latency jitter
    keep = (t < duration) & ~_inside(t, outages) & ~_inside(t, dropouts)
    t = t[keep]
    m = motion_at(kin, np.clip(t - delay, 0.0, None))

    # accuracy degrades near outages (urban canyon at a tunnel mouth)
    near = np.zeros(t.size)
    for a, b in outages + dropouts:
        d = np.minimum(np.abs(t - a), np.abs(t - b))
        near = np.maximum(near, np.exp(-d / 8.0))
    base_h = float(rng.uniform(2.5, 5.0))
    hacc = base_h * (1.0 + 3.0 * near) * rng.uniform(0.8, 1.25, t.size)
    sig = sigma_v * (1.0 + 2.0 * near)
    speed = np.abs(m.speed + rng.normal(0, 1, t.size) * sig)
    static = (m.speed < 0.2) & (rng.random(t.size) < 0.7)  # receivers' static hold
    speed[static] = 0.0

    grid_east = cumtrapz(kin.speed * np.cos(kin.road_pitch) * -np.sin(kin.heading), DT)
    grid_north = cumtrapz(kin.speed * np.cos(kin.road_pitch) * np.cos(kin.heading), DT)
    grid_up = cumtrapz(kin.speed * np.sin(kin.road_pitch), DT)
    tq = np.clip(t - delay, 0.0, None)
    # position error: first-order Gauss-Markov, ~hacc/2, correlated over ~30 s
    a = np.exp(-1.0 / 30.0)
    err = lfilter([np.sqrt(1 - a * a)], [1.0, -a], rng.normal(0, 1, (t.size, 3)), axis=0)
    vacc = 1.8 * hacc
    bearing = np.mod(-np.rad2deg(m.heading), 360.0)
    bearing[m.speed < 0.5] = np.nan
    return GnssStream(
        t=t,
        speed=speed,
        speed_accuracy=0.05 + sig * rng.uniform(1.5, 3.0, t.size),  # phones over-report
        horizontal_accuracy=hacc,
        vertical_accuracy=vacc,
        bearing=bearing,
        bearing_accuracy=np.where(
            np.isnan(bearing), np.nan, np.clip(3.0 / np.maximum(m.speed, 0.5), 0.5, 45.0)
        ),
        east=np.interp(tq, kin.t, grid_east) + err[:, 0] * hacc / 2,
        north=np.interp(tq, kin.t, grid_north) + err[:, 1] * hacc / 2,
        up=np.interp(tq, kin.t, grid_up) + err[:, 2] * vacc / 2,
        satellites=np.clip(np.round(rng.normal(22, 4, t.size) * (1 - 0.5 * near)), 4, 40),
        delay_s=delay,
        outages=outages,
        dropouts=dropouts,
    )
