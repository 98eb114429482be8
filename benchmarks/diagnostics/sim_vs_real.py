"""The simulator beside real recordings: body pitch and vibration, measured the same way.

    python benchmarks/diagnostics/sim_vs_real.py [--hours 2] [--seed 1] \\
        [--plot docs/img/sim_vs_real.png]

Two numbers fix the simulator's car and phone (docs/simulator.md says how they are used):

- **Body pitch gradient** (degrees of suspension pitch per m/s² of longitudinal acceleration)
  from the KITTI OXTS drives (a VW Passat with an OXTS RT3003 INS; Geiger et al., "Vision
  meets Robotics: The KITTI Dataset", IJRR 2013): the INS pitch and the forward acceleration
  d(vf)/dt, both high-passed (5 s moving mean removed, which takes the road grade out),
  regressed per drive; the same estimator on simulated trips recovers the simulator's own.
- **Vibration**: the per-second standard deviation of |acc| (accelerometer magnitude, raw
  sample rate) in speed bands, for the real phone recordings (Sensor Logger, phyphox) and
  the simulated fleet, printed as quantiles and drawn side by side.
- **Vibration spectrum**: the power of |acc| (resampled to 50 Hz, 4 s Hann segments,
  each segment's mean taken out) in speed bands: the share in 0.5-3 Hz (body bounce,
  driving), 3-8 Hz (seat and mount resonance) and 8-25 Hz (wheel hop, engine), printed
  as medians over segments, and the median spectra drawn (``--spectrum-plot``).

Everything is computed here from ``../shared/data/real`` and a fleet simulated in this run.
"""

from __future__ import annotations

import argparse
import csv
import functools
from pathlib import Path

import numpy as np

from pipeline.constants import MAX_SPEED_MPS
from pipeline.formats.kitti_archive import oxts_records

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"
BANDS = ((0.0, 0.5), (0.5, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, MAX_SPEED_MPS))  # m/s


def _moving_mean(x: np.ndarray, n: int) -> np.ndarray:
    k = np.ones(n) / n
    pad = np.pad(x, (n // 2, n - 1 - n // 2), mode="edge")
    return np.convolve(pad, k, mode="valid")


def pitch_gradient(t: np.ndarray, pitch_up: np.ndarray, speed: np.ndarray) -> tuple[float, int]:
    """Degrees of nose-up pitch per m/s² of forward acceleration, and the samples used.

    ``pitch_up`` is the body's pitch (rad, nose up positive) at times ``t`` (s), ``speed`` the
    forward speed. Both are high-passed over 5 s; only moving samples (> 2 m/s) count.
    """
    dt = float(np.median(np.diff(t)))
    n = max(3, round(5.0 / dt))
    smooth = max(1, round(0.5 / dt))
    a = np.gradient(_moving_mean(speed, smooth), t)
    p = pitch_up - _moving_mean(pitch_up, n)
    a = a - _moving_mean(a, n)
    ok = speed > 2.0
    if ok.sum() < n or np.std(a[ok]) < 0.05:
        return float("nan"), 0
    slope = float(np.sum(p[ok] * a[ok]) / np.sum(a[ok] * a[ok]))
    return float(np.degrees(slope)), int(ok.sum())


def kitti_drives(tar_path: Path) -> dict[str, dict[str, np.ndarray]]:
    """Per KITTI drive: t (s), pitch_up (rad, nose up), vf (m/s), at 10 Hz."""
    frames, stamps = oxts_records(tar_path)
    out = {}
    for drive, by_name in frames.items():
        names = sorted(by_name)
        if drive not in stamps or len(names) < 100:
            continue
        clock = [s.split(" ")[-1] if " " in s else s for s in _pair(stamps[drive])]
        t = np.array([_seconds(c) for c in clock[: len(names)]])
        vals = np.array([[float(by_name[k][4]), float(by_name[k][8])] for k in names[: len(t)]])
        # OXTS pitch: positive = front down
        out[drive] = {"t": t - t[0], "pitch_up": -vals[:, 0], "vf": vals[:, 1]}
    return out


def _pair(tokens: list[str]) -> list[str]:
    return [f"{a} {b}" for a, b in zip(tokens[::2], tokens[1::2], strict=False)]


def _seconds(clock: str) -> float:
    h, m, s = clock.split(":")
    return int(h) * 3600 + int(m) * 60 + float(s)


def per_second_vibration(
    t: np.ndarray, acc: np.ndarray, t_speed: np.ndarray, speed: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per whole second: std of |acc| over the second's samples, and the speed then."""
    mag = np.linalg.norm(acc, axis=1)
    sec = np.floor(t - t[0]).astype(int)
    n = np.bincount(sec)
    s1 = np.bincount(sec, mag)
    s2 = np.bincount(sec, mag * mag)
    keep = n >= 10
    std = np.sqrt(np.maximum(s2[keep] / n[keep] - (s1[keep] / n[keep]) ** 2, 0.0))
    mid = t[0] + np.flatnonzero(keep) + 0.5
    return std, np.interp(mid, t_speed, speed)


def _read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], np.array([[float(x) for x in r] for r in rows[1:] if r], dtype=float)


@functools.lru_cache(maxsize=1)
def real_recordings() -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Per real phone recording: accelerometer times (s) and samples (n, 3), GNSS fix
    times (s) and speeds (m/s, the phyphox fixes without one dropped)."""
    out = {}
    sl = REAL / "sensorlogger" / "android_s24_test_car"
    if sl.is_dir():
        head, acc = _read_csv(sl / "AccelerometerUncalibrated.csv")
        lh, loc = _read_csv(sl / "Location.csv")
        out["Sensor Logger, Samsung S24+"] = (
            acc[:, head.index("time")] * 1e-9,
            acc[:, [head.index(k) for k in ("x", "y", "z")]],
            loc[:, lh.index("time")] * 1e-9,
            loc[:, lh.index("speed")],
        )
    ph = REAL / "phyphox" / "iphone_car_road_survey"
    if ph.is_dir():
        _, acc = _read_csv(ph / "Accelerometer.csv")
        lh, loc = _read_csv(ph / "Location.csv")
        v = loc[:, lh.index("Velocity (m/s)")]
        ok = v >= 0
        out["phyphox, iPhone"] = (acc[:, 0], acc[:, 1:4], loc[ok, 0], v[ok])
    return out


def real_phones() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per real phone recording: per-second std of |acc| and speed."""
    return {name: per_second_vibration(*rec) for name, rec in real_recordings().items()}


@functools.lru_cache(maxsize=1)
def simulated_trips(hours: float, seed: int) -> tuple:
    """The simulated fleet's trips (canonical, 30 min each), simulated once per run."""
    from pipeline.simulate.config import FleetConfig
    from pipeline.simulate.fleet import plan_fleet
    from pipeline.simulate.trip import simulate_trip

    cfg = FleetConfig()
    specs = plan_fleet(max(1, round(hours / 0.5)), 0.5, seed, "canonical", cfg)
    return tuple(simulate_trip(spec, cfg) for spec in specs)


def simulated(hours: float, seed: int) -> tuple[tuple[np.ndarray, np.ndarray], list[float]]:
    """The simulated fleet: per-second vibration and speed, and each trip's pitch gradient
    measured like KITTI's (from the true body pitch and speed)."""
    from pipeline.simulate.vehicle import DT

    stds, speeds, gradients = [], [], []
    for tr in simulated_trips(hours, seed):
        imu = tr.imu
        s, v = per_second_vibration(imu.t, imu.acc, imu.t, imu.truth["speed_mps"])
        stds.append(s)
        speeds.append(v)
        step = max(1, round(tr.errors.rate_hz / 10.0))  # 10 Hz like the OXTS files
        body = tr.kinematics.body_pitch
        t_k = np.arange(body.size) * DT
        t10 = imu.t[::step]
        g, _ = pitch_gradient(t10, np.interp(t10, t_k, body), imu.truth["speed_mps"][::step])
        if np.isfinite(g):
            gradients.append(g)
    return (np.concatenate(stds), np.concatenate(speeds)), gradients


SPECTRUM_RATE = 50.0  # Hz: every recording resampled to it (the S24 logs ~59 Hz)
SEGMENT_S = 4.0
FREQ_BANDS = ((0.5, 3.0), (3.0, 8.0), (8.0, 25.0))  # Hz: bounce, mount, wheel hop


def spectrum_segments(
    t: np.ndarray, acc: np.ndarray, t_speed: np.ndarray, speed: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """|acc| resampled to :data:`SPECTRUM_RATE`, cut into :data:`SEGMENT_S` segments: the
    frequencies, each segment's power spectrum (Hann window, mean removed) and its speed."""
    mag = np.linalg.norm(acc, axis=1)
    grid = np.arange(t[0], t[-1], 1.0 / SPECTRUM_RATE)
    n = int(SEGMENT_S * SPECTRUM_RATE)
    k = grid.size // n
    x = np.interp(grid[: k * n], t, mag).reshape(k, n)
    x = (x - x.mean(axis=1, keepdims=True)) * np.hanning(n)
    power = np.abs(np.fft.rfft(x, axis=1)) ** 2
    v = np.interp(grid[: k * n].reshape(k, n).mean(axis=1), t_speed, speed)
    return np.fft.rfftfreq(n, 1.0 / SPECTRUM_RATE), power, v


def power_shares(f: np.ndarray, power: np.ndarray) -> np.ndarray:
    """Each segment's share of its 0.5-25 Hz power in each of :data:`FREQ_BANDS` (k, 3)."""
    total = power[:, (f >= FREQ_BANDS[0][0]) & (f < FREQ_BANDS[-1][1])].sum(axis=1)
    parts = [power[:, (f >= lo) & (f < hi)].sum(axis=1) for lo, hi in FREQ_BANDS]
    return np.stack(parts, axis=1) / np.maximum(total, 1e-12)[:, None]


def real_phone_spectra() -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per real phone recording: :func:`spectrum_segments`."""
    return {name: spectrum_segments(*rec) for name, rec in real_recordings().items()}


def simulated_spectra(hours: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`spectrum_segments` of the simulated fleet's trips."""
    parts = [
        spectrum_segments(tr.imu.t, tr.imu.acc, tr.imu.t, tr.imu.truth["speed_mps"])
        for tr in simulated_trips(hours, seed)
    ]
    return parts[0][0], np.concatenate([p[1] for p in parts]), np.concatenate([p[2] for p in parts])


def spectrum_table(series: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]) -> str:
    heads = " | ".join(f"{lo:g}–{hi:g} Hz" for lo, hi in FREQ_BANDS)
    lines = [f"| source | speed band (m/s) | segments of 4 s | {heads} |", "|---" * 6 + "|"]
    for name, (f, power, v) in series.items():
        shares = power_shares(f, power)
        for lo, hi in BANDS:
            m = (v >= lo) & (v < hi)
            if m.sum() < 5:
                continue
            cells = " | ".join(f"{x:.2f}" for x in np.median(shares[m], axis=0))
            lines.append(f"| {name} | {lo:g}–{hi:g} | {int(m.sum())} | {cells} |")
    return "\n".join(lines)


def spectrum_plot(series: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], path: Path) -> None:
    """The median power spectrum of |acc| per speed band, each source normalised to its
    0.5-25 Hz power, on log axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bands = [
        (lo, hi)
        for lo, hi in BANDS[1:]
        if any(((v >= lo) & (v < hi)).sum() >= 5 for *_, v in series.values())
    ]
    fig, axes = plt.subplots(1, len(bands), figsize=(3.6 * len(bands), 3.4), sharey=True)
    axes = np.atleast_1d(axes)
    for ax, (lo, hi) in zip(axes, bands, strict=True):
        for color, (name, (f, power, v)) in enumerate(series.items()):
            m = (v >= lo) & (v < hi)
            if m.sum() < 5:
                continue
            keep = (f >= FREQ_BANDS[0][0]) & (f < FREQ_BANDS[-1][1])
            p = power[m][:, keep]
            p = p / p.sum(axis=1, keepdims=True)
            label = f"{name} ({int(m.sum())})"
            ax.loglog(f[keep], np.median(p, axis=0), label=label, lw=1.2, color=f"C{color}")
        for edge in (3.0, 8.0):
            ax.axvline(edge, color="grey", lw=0.6, ls=":")
        ax.set_title(f"{lo:g}–{hi:g} m/s", fontsize=9)
        ax.set_xlabel("Hz")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=6)
    axes[0].set_ylabel("share of power per bin")
    fig.suptitle(
        "Vibration spectrum of |acc| (median of 4 s segments, each normalised to its "
        "0.5–25 Hz power): simulator vs real phones",
        fontsize=10,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def band_table(series: dict[str, tuple[np.ndarray, np.ndarray]]) -> str:
    lines = [
        "| source | speed band (m/s) | seconds | mean | p10 | p50 | p90 |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, (std, v) in series.items():
        for lo, hi in BANDS:
            x = std[(v >= lo) & (v < hi)]
            if x.size < 5:
                continue
            q = np.quantile(x, [0.1, 0.5, 0.9])
            lines.append(
                f"| {name} | {lo:g}–{hi:g} | {x.size} | {x.mean():.3f} | "
                f"{q[0]:.3f} | {q[1]:.3f} | {q[2]:.3f} |"
            )
    return "\n".join(lines)


def plot(series: dict[str, tuple[np.ndarray, np.ndarray]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bands = [
        (lo, hi)
        for lo, hi in BANDS
        if any(((v >= lo) & (v < hi)).sum() >= 5 for _, v in series.values())
    ]
    fig, axes = plt.subplots(1, len(bands), figsize=(3.2 * len(bands), 3.4), sharey=True)
    axes = np.atleast_1d(axes)
    for ax, (lo, hi) in zip(axes, bands, strict=True):
        data, names = [], []
        for name, (std, v) in series.items():
            x = std[(v >= lo) & (v < hi)]
            if x.size >= 5:
                data.append(x)
                names.append(name.replace(", ", "\n"))
        ax.boxplot(data, whis=(10, 90), showfliers=False)
        ax.set_xticks(range(1, len(names) + 1), names, fontsize=7)
        ax.set_title(f"{lo:g}–{hi:g} m/s", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("per-second std of |acc| (m/s²)")
    fig.suptitle(
        "Vibration: simulator vs real phones (box: quartiles, whiskers: p10–p90)", fontsize=10
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--hours", type=float, default=2.0, help="simulated driver-hours")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--plot", type=Path, default=None, help="write the vibration plot here")
    ap.add_argument("--spectrum-plot", type=Path, default=None, help="write the spectrum plot here")
    args = ap.parse_args(argv)

    tar = next((REAL / "kitti_oxts").glob("*.tar.gz"), None)
    if tar is not None:
        rows = []
        for drive, d in sorted(kitti_drives(tar).items()):
            g, n = pitch_gradient(d["t"], d["pitch_up"], d["vf"])
            if n:
                rows.append((drive, g, n))
        w = np.array([n for _, _, n in rows], dtype=float)
        g = np.array([x for _, x, _ in rows])
        print(f"KITTI body pitch gradient, {len(rows)} moving drives ({w.sum() / 10:.0f} s):")
        print(
            f"  median {np.median(g):.3f} °/(m/s²), weighted mean {np.average(g, weights=w):.3f}, "
            f"p10 {np.quantile(g, 0.1):.3f}, p90 {np.quantile(g, 0.9):.3f}"
        )
    sim, sim_gradients = simulated(args.hours, args.seed)
    print(
        f"simulator body pitch gradient, {len(sim_gradients)} trips: median "
        f"{np.median(sim_gradients):.3f} °/(m/s²) (same estimator)"
    )
    series = {**real_phones(), f"simulator ({args.hours:g} h)": sim}
    print()
    print(band_table(series))
    if args.plot:
        plot(series, args.plot)
        print(f"\nplot: {args.plot}")
    spectra = {
        **real_phone_spectra(),
        f"simulator ({args.hours:g} h)": simulated_spectra(args.hours, args.seed),
    }
    print()
    print(spectrum_table(spectra))
    if args.spectrum_plot:
        spectrum_plot(spectra, args.spectrum_plot)
        print(f"\nplot: {args.spectrum_plot}")


if __name__ == "__main__":
    main()
