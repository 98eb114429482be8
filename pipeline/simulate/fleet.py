"""A fleet of drivers, phones and trips: planned from one seed, simulated in parallel.

Planning is cheap and sequential; each trip then carries its own seed
``(seed, driver, trip)``, so the bytes written do not depend on the number of workers
or on the order in which trips finish.
"""

from __future__ import annotations

import datetime as dt
import json
import multiprocessing as mp
import os
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from pipeline.errors import DvseError
from pipeline.files import tree_size
from pipeline.simulate.config import FleetConfig
from pipeline.simulate.devices import CATALOGUE, draw_device_constants
from pipeline.simulate.export import FORMATS, WRITERS, upload_name
from pipeline.simulate.export.common import sidecar_path
from pipeline.simulate.sensors import VehicleProfile
from pipeline.simulate.trip import CITIES, Device, Driver, TripSpec, simulate_trip
from pipeline.simulate.vehicle import DriverStyle

FIRST_NAMES = (
    "anna",
    "ben",
    "chen",
    "dana",
    "emre",
    "fatima",
    "gia",
    "hugo",
    "ines",
    "jonas",
    "kofi",
    "lena",
    "mateo",
    "nora",
    "omar",
    "priya",
    "quinn",
    "rosa",
    "sven",
    "tara",
)
LAST_NAMES = (
    "schmidt",
    "martin",
    "garcia",
    "tanaka",
    "rao",
    "nguyen",
    "kowalski",
    "okafor",
    "silva",
    "novak",
    "haddad",
    "johansson",
    "moreau",
    "kim",
    "weber",
    "costa",
)


def _hex(rng: np.random.Generator, n: int) -> str:
    return rng.bytes(n).hex()


def _uuid(rng: np.random.Generator) -> str:
    h = _hex(rng, 16)
    return f"{h[:8]}-{h[8:12]}-4{h[13:16]}-{h[16:20]}-{h[20:32]}"


def _driver(rng: np.random.Generator, i: int, ev_fraction: float) -> Driver:
    first, last = str(rng.choice(FIRST_NAMES)), str(rng.choice(LAST_NAMES))
    digits = "".join(str(d) for d in rng.integers(0, 10, 8))
    city = CITIES[int(rng.integers(len(CITIES)))]
    return Driver(
        index=i,
        driver_id=f"drv-{_hex(rng, 6)}",
        handle=f"{first[0]}{last}{i}",
        email=f"{first}.{last}{i}@example.com",
        phone=f"+49 15{digits[:1]} {digits[1:]}",
        city=city,
        style=DriverStyle.draw(rng),
        vehicle=VehicleProfile.draw(rng, ev_fraction),
    )


def _trip_lengths(rng: np.random.Generator, hours: float, cfg: FleetConfig) -> list[float]:
    remaining = hours * 3600.0
    lo, hi = cfg.trips.minutes
    shortest = cfg.trips.min_minutes * 60.0
    out: list[float] = []
    while remaining > 1e-6:
        d = float(rng.uniform(lo, hi)) * 60.0
        if remaining - d < shortest:
            d = remaining
        out.append(d)
        remaining -= d
    return out


def _kind(rng: np.random.Generator, seconds: float) -> str:
    if seconds < 12 * 60:
        return str(rng.choice(["urban", "suburban"], p=[0.7, 0.3]))
    return str(rng.choice(["urban", "suburban", "commute", "highway"], p=[0.2, 0.25, 0.4, 0.15]))


def plan_fleet(
    drivers: int, hours: float, seed: int, fmt: str, cfg: FleetConfig | None = None
) -> list[TripSpec]:
    """Draw drivers, their phones and vehicles, and every trip's schedule.

    ``hours`` is each driver's total driving time; ``fmt`` is an upload format or
    ``mixed`` (each phone records with one app, the apps taking turns over the fleet).
    """
    cfg = cfg or FleetConfig()
    if fmt != "mixed" and fmt not in FORMATS:
        raise DvseError(f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}, mixed")
    day0 = dt.datetime.fromisoformat(cfg.trips.start_date).replace(tzinfo=dt.UTC)
    specs: list[TripSpec] = []
    for i in range(drivers):
        rng = np.random.default_rng(np.random.SeedSequence([seed, 1, i]))
        driver = _driver(rng, i, cfg.ev_fraction)
        lo, hi = cfg.devices_per_driver
        n_dev = int(rng.integers(int(lo), int(hi) + 1))
        devices = []
        for k in range(n_dev):
            model = CATALOGUE[int(rng.integers(len(CATALOGUE)))]
            app = FORMATS[(i + k) % len(FORMATS)] if fmt == "mixed" else fmt
            devices.append(Device(_uuid(rng), model, draw_device_constants(rng, model), app))
        lengths = _trip_lengths(rng, hours, cfg)
        days = np.sort(rng.integers(0, cfg.trips.days, len(lengths)))
        prev_end = None
        for j, (seconds, day) in enumerate(zip(lengths, days, strict=True)):
            hour = float(
                rng.choice(
                    [rng.uniform(6.5, 9.0), rng.uniform(16.0, 19.0), rng.uniform(9.0, 22.0)],
                    p=[0.35, 0.35, 0.3],
                )
            )
            start = day0 + dt.timedelta(days=int(day), hours=hour - driver.city.utc_offset_h)
            if prev_end is not None and start < prev_end + dt.timedelta(minutes=20):
                start = prev_end + dt.timedelta(minutes=float(rng.uniform(20, 180)))
            start_ms = int(start.timestamp() * 1000) + int(rng.integers(0, 1000))
            prev_end = start + dt.timedelta(seconds=seconds + 120)
            radius = rng.uniform(0, 0.05, 2)
            specs.append(
                TripSpec(
                    driver=driver,
                    device=devices[int(rng.integers(n_dev))] if rng.random() < 0.9 else devices[0],
                    trip_index=j,
                    seed=(seed, 2, i, j),
                    start_utc_ms=start_ms,
                    boot_ns=int(rng.integers(3_600, 20 * 86_400)) * 1_000_000_000
                    + int(rng.integers(0, 1_000_000_000)),
                    duration_s=seconds,
                    kind=_kind(rng, seconds),
                    origin=(driver.city.lat + radius[0], driver.city.lon + radius[1]),
                )
            )
    return specs


@dataclass
class TripResult:
    upload: str
    format: str
    driver_id: str
    device_id: str
    device_model: str
    duration_s: float
    imu_rate_hz: float
    placement: str
    handling_events: int
    gnss_outages: int
    bytes: int
    skipped: bool = False


@dataclass
class FleetSummary:
    trips: list[TripResult] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def written(self) -> list[TripResult]:
        return [t for t in self.trips if not t.skipped]

    @property
    def hours(self) -> float:
        return sum(t.duration_s for t in self.trips) / 3600.0

    @property
    def bytes(self) -> int:
        return sum(t.bytes for t in self.written)

    def counts(self, attr: str) -> Counter:
        """How many trips have each value of ``attr``."""
        return Counter(getattr(t, attr) for t in self.trips)


def _result(spec: TripSpec, meta: dict, nbytes: int, skipped: bool) -> TripResult:
    """A trip's summary from its spec and its truth metadata (fresh or read back)."""
    return TripResult(
        upload_name(spec),
        spec.format,
        spec.driver.driver_id,
        spec.device.device_id,
        spec.device.model.model,
        meta["duration_s"],
        meta["imu_rate_hz"],
        meta["placement"],
        len(meta["handling_s"]),
        len(meta["gnss_outages_s"]),
        nbytes,
        skipped,
    )


def run_trip(spec: TripSpec, cfg: FleetConfig, out_dir: Path, as_zip: bool) -> TripResult:
    """Simulate and write one trip (the unit of parallel work)."""
    trip = simulate_trip(spec, cfg)
    paths = WRITERS[spec.format](trip, out_dir, as_zip)
    return _result(spec, trip.truth_metadata(), sum(tree_size(p) for p in paths), False)


def _skip(spec: TripSpec, out_dir: Path) -> TripResult | None:
    """Uploads already in ``out_dir`` are kept as they are (same seed, same bytes)."""
    name = upload_name(spec)
    sidecar = sidecar_path(out_dir, name)
    if not sidecar.exists():
        return None
    if not any((out_dir / n).exists() for n in (name, name + ".zip")):
        return None
    meta = json.loads(pq.read_schema(sidecar).metadata[b"dvse.truth"])
    return _result(spec, meta, 0, skipped=True)


def simulate_fleet(
    specs: list[TripSpec],
    cfg: FleetConfig,
    out_dir: Path,
    *,
    as_zip: bool = False,
    jobs: int = 0,
    on_trip: Callable[[TripResult], None] | None = None,
) -> FleetSummary:
    """Simulate and write every trip of ``specs`` into ``out_dir`` with ``jobs`` processes."""
    import time

    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DvseError(f"cannot create output folder {out_dir}: {exc.strerror}") from None
    if not os.access(out_dir, os.W_OK):
        raise DvseError(f"output folder {out_dir} is not writable")
    t0 = time.perf_counter()
    summary = FleetSummary()
    todo = []
    for spec in specs:
        skipped = _skip(spec, out_dir)
        if skipped:
            summary.trips.append(skipped)
            if on_trip:
                on_trip(skipped)
        else:
            todo.append(spec)
    jobs = jobs or os.cpu_count() or 1
    if jobs == 1 or len(todo) <= 1:
        for spec in todo:
            res = run_trip(spec, cfg, out_dir, as_zip)
            summary.trips.append(res)
            if on_trip:
                on_trip(res)
    else:
        # fork: works from any script (no __main__ guard needed); callers keep no threads
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        with ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=ctx) as pool:
            futures = [pool.submit(run_trip, s, cfg, out_dir, as_zip) for s in todo]
            for fut in as_completed(futures):
                res = fut.result()
                summary.trips.append(res)
                if on_trip:
                    on_trip(res)
    summary.trips.sort(key=lambda r: r.upload)
    summary.wall_s = time.perf_counter() - t0
    return summary
