"""Vehicle motion: speed profiles, road geometry and the resulting rigid-body kinematics.

The speed profile is planned as piecewise-constant acceleration phases (accelerate to a
speed, hold, brake to a full stop, dwell) whose speeds are exact at every phase end, so a
planned stop is exactly 0 m/s. The acceleration is then smoothed twice by a box filter
(width per driver): convolution with a non-negative kernel keeps speed >= 0 and exact
zeros during stops, and bounds jerk by max|Δa| / width. Speed is the running trapezoid
integral of that acceleration, so the two are consistent by construction.

Geometry lives in distance: turns and curves are curvature events (clothoid ramps in and
out) and road grade is a sum of sinusoids in distance. The body pitches with
longitudinal and rolls with lateral acceleration (suspension, first-order lag).

Frames: world ENU (x east, y north, z up); vehicle x right, y forward, z up;
``R_w_v = Rz(heading) Rx(pitch) Ry(roll)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import minimum_filter1d, uniform_filter1d
from scipy.signal import lfilter

from pipeline import rotations as rot
from pipeline.simulate.devices import G

DT = 0.01  # physics grid step, s
# Suspension pitch per m/s^2 of longitudinal acceleration, degrees: centred on the KITTI
# car's (a VW Passat measured by its OXTS RT3003; benchmarks/diagnostics/sim_vs_real.py),
# docs/simulator.md.
BODY_PITCH_DEG_PER_MPS2 = (0.20, 0.45)
MAX_ACCEL = 4.0  # |longitudinal acceleration| bound, m/s^2


@dataclass(frozen=True)
class RoadProfile:
    code: int
    cruise: tuple[float, float]  # m/s
    wander: float  # std of speed changes around cruise, m/s
    hold_s: tuple[float, float]
    stop_probability: float  # per manoeuvre
    dwell_s: tuple[float, float]
    turn_probability: float  # 90-degree turn when pulling away from a stop
    curve_probability: float  # per hold
    curve_radius: tuple[float, float]  # m
    slowdown_probability: float  # congestion wave on fast roads


ROADS: dict[str, RoadProfile] = {
    "urban": RoadProfile(0, (8.0, 14.0), 1.5, (4, 25), 0.35, (3, 45), 0.5, 0.15, (40, 150), 0.0),
    "arterial": RoadProfile(
        1, (13.0, 20.0), 2.0, (8, 40), 0.15, (5, 60), 0.3, 0.2, (100, 400), 0.03
    ),
    "highway": RoadProfile(
        2, (24.0, 33.0), 2.5, (15, 90), 0.0, (0, 0), 0.0, 0.25, (400, 1500), 0.06
    ),
    "congested": RoadProfile(3, (2.0, 8.0), 1.5, (2, 10), 0.4, (2, 15), 0.05, 0.05, (30, 100), 0.0),
}

TRIP_KINDS: dict[str, list[tuple[str, float]]] = {
    # road type and its share of the trip
    "urban": [("urban", 0.45), ("congested", 0.1), ("urban", 0.45)],
    "commute": [
        ("urban", 0.15),
        ("arterial", 0.15),
        ("highway", 0.4),
        ("arterial", 0.15),
        ("urban", 0.15),
    ],
    "highway": [("arterial", 0.1), ("highway", 0.8), ("arterial", 0.1)],
    "suburban": [("urban", 0.3), ("arterial", 0.4), ("urban", 0.3)],
}


@dataclass(frozen=True)
class DriverStyle:
    accel: float  # typical acceleration, m/s^2
    decel: float  # typical braking, m/s^2
    smoothing_s: float  # acceleration smoothing width (bounds jerk)

    @staticmethod
    def draw(rng: np.random.Generator) -> DriverStyle:
        return DriverStyle(
            accel=float(rng.uniform(1.0, 2.5)),
            decel=float(rng.uniform(1.2, 3.0)),
            smoothing_s=float(rng.uniform(0.8, 2.0)),
        )


@dataclass(frozen=True)
class CurveEvent:
    """A curvature event: starts at distance ``s0`` (m), spans ``length`` m, turns ``angle``."""

    s0: float
    length: float
    angle: float  # rad, positive = left

    def kappa(self, s: np.ndarray) -> np.ndarray:
        ramp = min(0.25 * self.length, 15.0)
        peak = self.angle / (self.length - ramp)  # so that the integral is exactly `angle`
        u = s - self.s0
        k = np.clip(np.minimum(u, self.length - u) / ramp, 0.0, 1.0)
        return peak * k


@dataclass
class _Planner:
    rng: np.random.Generator
    style: DriverStyle
    steps: list[int] = field(default_factory=list)
    accels: list[float] = field(default_factory=list)
    codes: list[int] = field(default_factory=list)
    parked: list[bool] = field(default_factory=list)
    events: list[CurveEvent] = field(default_factory=list)
    v: float = 0.0
    s: float = 0.0
    n: int = 0
    code: int = 0

    @property
    def t(self) -> float:
        return self.n * DT

    def _push(self, n: int, a: float) -> None:
        dur = n * DT
        self.s += self.v * dur + 0.5 * a * dur * dur
        self.steps.append(n)
        self.accels.append(a)
        self.codes.append(self.code)
        self.parked.append(a == 0.0 and self.v == 0.0)
        self.n += n

    def ramp(self, v_to: float, a_mag: float) -> None:
        dv = v_to - self.v
        if abs(dv) < 1e-12:
            return
        a_mag = min(a_mag, MAX_ACCEL)
        n = max(1, math.ceil(abs(dv) / (a_mag * DT)))
        self._push(n, dv / (n * DT))
        self.v = v_to

    def hold(self, seconds: float) -> None:
        self._push(max(1, round(seconds / DT)), 0.0)

    def cruise(self, seconds: float, wander: float) -> None:
        """Hold a speed the way people do: small, slow corrections around it."""
        end = self.t + seconds
        while self.t < end - 0.5:
            self.ramp(max(1.0, self.v + self.rng.normal(0.0, wander)), self.rng.uniform(0.1, 0.4))
            self.hold(min(self.rng.uniform(1.0, 6.0), max(0.5, end - self.t)))

    def accel_for(self, v_to: float) -> float:
        r = self.rng
        if v_to > self.v:
            fade = max(0.35, 1.0 - 0.5 * (self.v + v_to) / 45.0)  # engines pull less when fast
            return self.style.accel * r.uniform(0.5, 1.0) * fade
        return self.style.decel * r.uniform(0.3, 0.7)


def plan_speed(
    rng: np.random.Generator, legs: list[tuple[str, float]], style: DriverStyle
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[CurveEvent]]:
    """Piecewise-constant acceleration on the grid, road code and parked flag per step,
    and the curvature events."""
    p = _Planner(rng, style)
    p.code = ROADS[legs[0][0]].code
    p.hold(rng.uniform(3.0, 15.0))  # engine on, phone being placed
    t_end = 0.0
    for road, seconds in legs:
        prof = ROADS[road]
        p.code = prof.code
        cruise = rng.uniform(*prof.cruise)
        t_end += seconds  # leg ends on the trip's clock: overshoots do not add up
        while p.t < t_end:
            if p.v == 0.0:
                if rng.random() < prof.turn_probability:
                    radius = rng.uniform(10.0, 25.0)
                    angle = np.deg2rad(rng.uniform(80, 100)) * rng.choice([-1.0, 1.0])
                    ev = CurveEvent(p.s + 2.0, radius * abs(angle), float(angle))
                    p.events.append(ev)
                    v_turn = min(math.sqrt(2.5 * radius), cruise)
                    p.ramp(v_turn, style.accel * 0.6)
                    remaining = ev.s0 + ev.length - p.s
                    p.hold(max(0.5, remaining / v_turn + 0.5))
                else:
                    target = rng.uniform(0.6, 1.0) * cruise
                    p.ramp(target, p.accel_for(target))
                continue
            if rng.random() < prof.stop_probability:
                decel = style.decel * rng.uniform(0.7, 1.15)
                if rng.random() < 0.01:  # hard braking
                    decel = rng.uniform(3.5, MAX_ACCEL)
                p.ramp(0.0, decel)
                p.hold(rng.uniform(*prof.dwell_s))
                continue
            if rng.random() < prof.slowdown_probability:
                target = rng.uniform(6.0, 16.0)
            else:
                lo, hi = prof.cruise
                target = float(np.clip(cruise + rng.normal(0, prof.wander), 0.6 * lo, 1.1 * hi))
            p.ramp(target, p.accel_for(target))
            hold = rng.uniform(*prof.hold_s)
            if rng.random() < prof.curve_probability:
                radius = max(rng.uniform(*prof.curve_radius), p.v * p.v / 1.8)
                angle = np.deg2rad(rng.uniform(10, 60)) * rng.choice([-1.0, 1.0])
                ev = CurveEvent(p.s, radius * abs(angle), float(angle))
                p.events.append(ev)
                hold = max(hold, ev.length / max(p.v, 0.1) + 1.0)
            p.cruise(hold, 0.3 * prof.wander)
    p.ramp(0.0, style.decel * 0.8)
    p.hold(rng.uniform(5.0, 20.0))  # parked, recording still on
    steps = np.asarray(p.steps)
    accel = np.repeat(np.asarray(p.accels), steps)
    codes = np.repeat(np.asarray(p.codes, dtype=np.int8), steps)
    parked = np.repeat(np.asarray(p.parked), steps)
    return accel, codes, parked, p.events


def cumtrapz(y: np.ndarray, dt: float) -> np.ndarray:
    """Running trapezoid integral starting at 0, same length as ``y``."""
    out = np.empty_like(y, dtype=float)
    out[0] = 0.0
    np.cumsum((y[1:] + y[:-1]) * (0.5 * dt), out=out[1:])
    return out


@dataclass
class Kinematics:
    """Scalar motion signals on the uniform grid ``t = k * DT`` (SI units)."""

    speed: np.ndarray  # forward speed along the road, m/s
    accel: np.ndarray  # d(speed)/dt, m/s^2
    distance: np.ndarray  # m
    curvature: np.ndarray  # 1/m, positive = left
    heading: np.ndarray  # rad, counter-clockwise from north (unwrapped)
    road_pitch: np.ndarray  # rad, positive uphill
    road_pitch_rate: np.ndarray  # rad/s
    body_pitch: np.ndarray  # rad, suspension
    body_roll: np.ndarray  # rad, suspension
    road_code: np.ndarray  # int8, see ROADS
    events: list[CurveEvent]

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.speed.size) * DT

    @property
    def duration_s(self) -> float:
        return (self.speed.size - 1) * DT


def _grade(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    amp = rng.uniform(0.005, 0.06) * rng.dirichlet(np.ones(3))
    wavelength = rng.uniform(300.0, 3000.0, 3)
    phase = rng.uniform(0, 2 * np.pi, 3)
    return amp, 2 * np.pi / wavelength, phase


def _lag(x: np.ndarray, tau: float) -> np.ndarray:
    alpha = DT / (tau + DT)
    return lfilter([alpha], [1.0, alpha - 1.0], x)


def simulate_kinematics(
    rng: np.random.Generator, legs: list[tuple[str, float]], style: DriverStyle
) -> Kinematics:
    a_plan, codes, parked, events = plan_speed(rng, legs, style)
    width = max(2, round(style.smoothing_s / DT))
    width2 = max(2, width // 2)
    a = uniform_filter1d(a_plan, size=width, mode="constant")
    a = uniform_filter1d(a, size=width2, mode="constant")
    speed = cumtrapz(a, DT)
    # Where the whole smoothing support lies in a parked phase the car stands still:
    # remove the float dust (~1e-11 m/s) that the running sum accumulates.
    still = minimum_filter1d(parked.astype(np.uint8), size=width + width2 + 3) == 1
    speed[still] = 0.0
    a[still] = 0.0
    speed = np.maximum(speed, 0.0)
    distance = cumtrapz(speed, DT)

    kappa = np.zeros_like(speed)
    for ev in events:
        i0, i1 = np.searchsorted(distance, [ev.s0, ev.s0 + ev.length])
        if i1 > i0:
            kappa[i0:i1] = ev.kappa(distance[i0:i1])
    heading = rng.uniform(0, 2 * np.pi) + cumtrapz(speed * kappa, DT)

    amp, k, ph = _grade(rng)
    arg = distance[:, None] * k + ph
    g = np.sin(arg) @ amp
    dg_ds = (np.cos(arg) * k) @ amp
    road_pitch = np.arctan(g)
    road_pitch_rate = speed * dg_ds / (1.0 + g * g)

    # suspension: nose up under acceleration, lean out of turns
    k_pitch = np.deg2rad(rng.uniform(*BODY_PITCH_DEG_PER_MPS2))  # rad per m/s^2
    k_roll = np.deg2rad(rng.uniform(0.5, 1.0))
    tau = rng.uniform(0.2, 0.5)
    body_pitch = _lag(k_pitch * a, tau)
    body_roll = _lag(k_roll * speed * speed * kappa, tau)
    return Kinematics(
        speed,
        a,
        distance,
        kappa,
        heading,
        road_pitch,
        road_pitch_rate,
        body_pitch,
        body_roll,
        codes,
        events,
    )


@dataclass
class MotionState:
    """Kinematics interpolated at arbitrary times, with derived frames and forces."""

    speed: np.ndarray
    accel: np.ndarray
    distance: np.ndarray
    heading: np.ndarray
    yaw_rate: np.ndarray
    pitch: np.ndarray  # road + body
    pitch_rate: np.ndarray
    roll: np.ndarray
    roll_rate: np.ndarray
    road_pitch: np.ndarray
    road_pitch_rate: np.ndarray

    def R_w_v(self) -> np.ndarray:
        return rot.zxy_to_matrix(self.heading, self.pitch, self.roll)

    def road_tangent(self) -> np.ndarray:
        """Unit direction of travel in the world frame."""
        c = np.cos(self.road_pitch)
        return np.stack(
            [-np.sin(self.heading) * c, np.cos(self.heading) * c, np.sin(self.road_pitch)],
            axis=-1,
        )

    def world_accel(self) -> np.ndarray:
        """d/dt (speed * tangent), m/s^2 in the world frame."""
        ps, pc = np.sin(self.road_pitch), np.cos(self.road_pitch)
        hs, hc = np.sin(self.heading), np.cos(self.heading)
        d_dpsi = np.stack([-hc * pc, -hs * pc, np.zeros_like(hc)], axis=-1)
        d_dtheta = np.stack([hs * ps, -hc * ps, pc], axis=-1)
        v = self.speed[:, None]
        return self.accel[:, None] * self.road_tangent() + v * (
            self.yaw_rate[:, None] * d_dpsi + self.road_pitch_rate[:, None] * d_dtheta
        )

    def specific_force(self, R_w_v: np.ndarray) -> np.ndarray:
        """What an ideal accelerometer fixed to the body measures, vehicle frame."""
        f_w = self.world_accel()
        f_w[:, 2] += G
        return np.einsum("nji,nj->ni", R_w_v, f_w)

    def angular_rate(self) -> np.ndarray:
        """Body angular velocity in the vehicle frame for ``Rz(psi) Rx(theta) Ry(phi)``."""
        zero = np.zeros_like(self.heading)
        yaw = np.stack([zero, zero, self.yaw_rate], axis=-1)
        w = rot.apply(np.swapaxes(rot.rot_x(self.pitch), -1, -2), yaw)
        w[:, 0] += self.pitch_rate
        w = rot.apply(np.swapaxes(rot.rot_y(self.roll), -1, -2), w)
        w[:, 1] += self.roll_rate
        return w


def motion_at(kin: Kinematics, t: np.ndarray) -> MotionState:
    """Interpolate the grid signals at times ``t`` (s since trip start)."""
    grid = kin.t

    def at(x: np.ndarray) -> np.ndarray:
        return np.interp(t, grid, x)

    pitch = kin.road_pitch + kin.body_pitch
    pitch_rate = kin.road_pitch_rate + np.gradient(kin.body_pitch, DT)
    return MotionState(
        speed=at(kin.speed),
        accel=at(kin.accel),
        distance=at(kin.distance),
        heading=at(kin.heading),
        yaw_rate=at(kin.speed * kin.curvature),
        pitch=at(pitch),
        pitch_rate=at(pitch_rate),
        roll=at(kin.body_roll),
        roll_rate=at(np.gradient(kin.body_roll, DT)),
        road_pitch=at(kin.road_pitch),
        road_pitch_rate=at(kin.road_pitch_rate),
    )


def legs_for(rng: np.random.Generator, kind: str, seconds: float) -> list[tuple[str, float]]:
    shares = TRIP_KINDS[kind]
    jitter = rng.uniform(0.7, 1.3, len(shares))
    w = np.array([s for _, s in shares]) * jitter
    w = w / w.sum()
    return [(road, float(seconds * share)) for (road, _), share in zip(shares, w, strict=True)]
