"""The in-memory recording every format adapter returns: SI units, one clock, no files."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Stream:
    """Samples of one three-axis sensor: ``t_ns`` int64 on the recording clock, ``xyz`` (N, 3)."""

    t_ns: np.ndarray
    xyz: np.ndarray
    utc_ms: np.ndarray | None = None  # wall clock per sample, where the format logs it

    def __post_init__(self) -> None:
        self.t_ns = np.asarray(self.t_ns, dtype=np.int64)
        self.xyz = np.asarray(self.xyz, dtype=np.float64).reshape(-1, 3)

    def __len__(self) -> int:
        return int(self.t_ns.size)

    def take(self, idx: np.ndarray) -> Stream:
        utc = None if self.utc_ms is None else self.utc_ms[idx]
        return Stream(self.t_ns[idx], self.xyz[idx], utc)

    def _stride(self) -> int:
        return max(1, len(self) // SAMPLE)

    def rate_hz(self) -> float:
        """Nominal rate: the median sampling interval, from at most ~20k spread intervals."""
        if len(self) < 3:
            return 0.0
        step = self._stride()
        d = self.t_ns[1::step] - self.t_ns[:-1:step][: len(self.t_ns[1::step])]
        return 1e9 / float(np.median(d))

    def median_norm(self) -> float:
        return float(np.median(np.linalg.norm(self.xyz[:: self._stride()], axis=1)))

    def median_xyz(self) -> np.ndarray:
        return np.median(self.xyz[:: self._stride()], axis=0)


SAMPLE = 20_000  # samples enough for a robust median


EARTH_M = 6_371_000.0  # mean Earth radius


def ground_distance_m(lat_a, lon_a, lat_b, lon_b) -> np.ndarray:
    """Straight-line distance (m) between WGS84 positions in degrees, equirectangular:
    under 0.1 % off within a few km, which is all a trip's checks need."""
    la, lb = np.radians(lat_a), np.radians(lat_b)
    dx = np.radians(np.asarray(lon_a) - np.asarray(lon_b)) * np.cos((la + lb) / 2)
    return EARTH_M * np.hypot(la - lb, dx)


@dataclass
class Fixes:
    """GNSS fixes: time on the recording clock and what the receiver reported (SI units).

    Positions live only in memory, for the privacy zones (pipeline.segment); nothing
    here reaches the lake but speed and accuracies.
    """

    t_ns: np.ndarray
    speed: np.ndarray  # m/s
    speed_accuracy: np.ndarray  # m/s, NaN when not reported
    horizontal_accuracy: np.ndarray  # m, NaN when not reported
    lat_deg: np.ndarray | None = None  # WGS84, NaN (or None) when not reported
    lon_deg: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.t_ns = np.asarray(self.t_ns, dtype=np.int64)
        for name in ("speed", "speed_accuracy", "horizontal_accuracy"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        for name in ("lat_deg", "lon_deg"):
            v = getattr(self, name)
            v = np.full(self.t_ns.size, np.nan) if v is None else np.asarray(v, dtype=np.float64)
            setattr(self, name, v)

    def __len__(self) -> int:
        return int(self.t_ns.size)

    def take(self, idx: np.ndarray) -> Fixes:
        return Fixes(
            self.t_ns[idx],
            self.speed[idx],
            self.speed_accuracy[idx],
            self.horizontal_accuracy[idx],
            self.lat_deg[idx],
            self.lon_deg[idx],
        )


@dataclass
class Recording:
    """One upload, parsed. ``frame`` is ``phone`` (Android axes) or ``vehicle`` (x right,
    y forward, z up: public benchmarks whose IMU is mounted in the car)."""

    source_format: str
    acc: Stream  # specific force, m/s^2 (includes gravity)
    gyro: Stream  # rad/s
    gnss: Fixes
    mag: Stream | None = None  # µT
    truth_speed: Stream | None = None  # ground-truth forward speed in xyz[:, 0], if known
    truth_pose: Stream | None = None  # true R_v_p as quaternion (x, y, z), w >= 0 implied
    frame: str = "phone"
    driver_id: str | None = None  # raw identifiers: pseudonymised before the lake
    device_id: str | None = None
    manufacturer: str | None = None
    model: str | None = None
    start_utc_ms: int | None = None  # wall clock at the start: only the day reaches the lake
    public_benchmark: bool = False  # published data set: no privacy zones to cut
    simulated: bool = False  # made by pipeline.simulate (its truth sidecar): not a real drive
    dropped: Counter = field(default_factory=Counter)  # rows dropped while parsing, by reason

    def streams(self) -> dict[str, Stream]:
        out = {"acc": self.acc, "gyro": self.gyro}
        if self.mag is not None:
            out["mag"] = self.mag
        return out
