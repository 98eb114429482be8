"""Small trips for the simulator tests."""

from __future__ import annotations

from pipeline.simulate.config import (
    FleetConfig,
    GnssConfig,
    PlacementConfig,
    SensorConfig,
    TripConfig,
)
from pipeline.simulate.fleet import plan_fleet
from pipeline.simulate.trip import SimulatedTrip, simulate_trip


def config(minutes: float = 6.0, rate: float | None = 100.0, **parts) -> FleetConfig:
    parts.setdefault("trips", TripConfig(minutes=(minutes, minutes), min_minutes=1.0))
    parts.setdefault("sensors", SensorConfig(imu_rate_hz=rate))
    return FleetConfig(**parts)


def ideal(minutes: float = 6.0, **parts) -> FleetConfig:
    """No sensor errors, vibration, jitter or hand motion: the physics alone."""
    parts.setdefault(
        "sensors", SensorConfig(imu_rate_hz=100.0, errors=False, vibration=False, jitter=False)
    )
    parts.setdefault(
        "placement", PlacementConfig(place_at_start_probability=0.0, handling_per_hour=0.0)
    )
    return config(minutes, **parts)


def trip(
    cfg: FleetConfig, seed: int = 0, fmt: str = "canonical", kind: str | None = None
) -> SimulatedTrip:
    minutes = cfg.trips.minutes[0]
    spec = plan_fleet(1, minutes / 60.0, seed, fmt, cfg)[0]
    if kind is not None:
        import dataclasses

        spec = dataclasses.replace(spec, kind=kind)
    return simulate_trip(spec, cfg)


__all__ = ["GnssConfig", "PlacementConfig", "SensorConfig", "config", "ideal", "trip"]
