"""Typed configuration of the fleet simulator.

Every range is ``[low, high]`` and is drawn uniformly unless a docstring says otherwise.
Defaults follow published smartphone IMU data sheets and driving statistics; tests
narrow ranges (``low == high``) to place effects exactly where they check for them.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict, Field


def _ordered(v: tuple[float, float]) -> tuple[float, float]:
    if v[0] > v[1]:
        raise ValueError(f"range low {v[0]} is above high {v[1]}")
    return v


Range = Annotated[tuple[float, float], AfterValidator(_ordered)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TripConfig(_Strict):
    minutes: Range = Field((8.0, 40.0), description="trip length, minutes")
    min_minutes: float = Field(3.0, gt=0, description="shortest trip; shorter remainders merge")
    start_date: str = Field("2026-03-02", description="first day of the fleet's recordings (UTC)")
    days: int = Field(28, ge=1, description="days over which each driver's trips spread")


class GnssConfig(_Strict):
    delay_s: Range = Field(
        (0.0, 1.5), description="GNSS speed delay behind the IMU, per trip (docs/simulator.md)"
    )
    speed_noise_mps: Range = Field((0.1, 0.4), description="1-sigma speed noise, per trip")
    first_fix_s: Range = Field((2.0, 15.0), description="time to first fix after recording start")
    dropouts_per_hour: float = Field(10.0, ge=0, description="short dropouts (Poisson rate)")
    dropout_s: Range = Field((1.0, 5.0), description="short dropout length")
    outages_per_hour: float = Field(1.5, ge=0, description="tunnels and garages (Poisson rate)")
    outage_s: Range = Field((30.0, 150.0), description="long outage length")
    garage_start_probability: float = Field(0.15, ge=0, le=1)


class PlacementConfig(_Strict):
    weights: dict[str, float] = Field(
        default_factory=lambda: {
            "windshield": 0.30,
            "cupholder": 0.20,
            "seat": 0.15,
            "pocket": 0.15,
            "dashboard": 0.10,
            "any": 0.10,
        },
        description="relative frequency of each placement class",
    )
    place_at_start_probability: float = Field(
        0.5, ge=0, le=1, description="the trip starts with the phone being put in place"
    )
    handling_per_hour: float = Field(
        1.0, ge=0, description="mid-trip pose changes (phone picked up and put down)"
    )
    handling_s: Range = Field((2.0, 6.0), description="duration of one handling event")
    slips_per_hour: float = Field(
        2.0,
        ge=0,
        description="pose changes without a hand in loose placements (cupholder, seat, "
        "dashboard, pocket, any), too slow for segmentation to cut at",
    )
    slip_deg: Range = Field((5.0, 25.0), description="angle of one slip, degrees")


class SensorConfig(_Strict):
    imu_rate_hz: float | None = Field(
        None, gt=0, description="force one IMU rate for every device (default: per device)"
    )
    errors: bool = Field(True, description="bias, scale, misalignment, noise, quantisation")
    vibration: bool = Field(True, description="engine and road vibration")
    jitter: bool = Field(True, description="timestamp jitter")


class FleetConfig(_Strict):
    trips: TripConfig = Field(default_factory=TripConfig)
    gnss: GnssConfig = Field(default_factory=GnssConfig)
    placement: PlacementConfig = Field(default_factory=PlacementConfig)
    sensors: SensorConfig = Field(default_factory=SensorConfig)
    devices_per_driver: Range = Field((1.0, 2.0), description="phones a driver uses (integer)")
    ev_fraction: float = Field(0.2, ge=0, le=1, description="share of electric vehicles")
