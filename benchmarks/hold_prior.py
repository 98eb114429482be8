"""What DVSE's hold prior (model.uncertainty) buys, on each data block of the benchmark:
the same trained runs evaluated with the hold and without it (the integration as it is),
beside ``constant_speed``, on the same windows, and how well the reported deviation
describes the errors (the fraction of seconds inside one and two of them).

    python benchmarks/hold_prior.py WORKDIR RUN_ID [RUN_ID ...]
    python benchmarks/hold_prior.py WORKDIR RUN_ID [RUN_ID ...] --grid

Several runs (training seeds) are averaged; the intervals are the benchmark's
(model.confidence: drives resampled, paired, seeds resampled too). ``--grid`` scores the
hold's constants (model.uncertainty.HoldConfig) on the validation split of the runs'
split instead, the data they were chosen on: the networks run once per run and block, the
hold is applied to their integration for every point of the grid.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np
import torch

from model.benchmark import BLOCKS, DataBlock
from model.confidence import DriveBootstrap, interval, seed_mean_replicates
from model.dataset import Shards
from model.evaluate import spread_metrics
from model.experiment import load_model, selected_trajectories
from model.outage import WindowSet, outage_windows
from model.perturb import random_placement
from model.streaming import stream
from model.uncertainty import HoldConfig, HoldPrior, report
from pipeline.lake import sql_text
from pipeline.settings import Workspace, load_settings

VALIDATION = DataBlock("validation", "", None, "validation split")
GRID = {
    "spread_scale": (1.0, 1.5, 2.0),
    "hold_rate": (0.005, 0.01, 0.02, 0.05),
    "change_rate": (2.0, 4.0, 8.0, 16.0),
    "holding": (0.3, 0.5, 0.7),
}


def windows(model, lake, root: Path, digest: str, block: DataBlock, horizon: int) -> WindowSet:
    if block is VALIDATION:
        rows = lake.connect().sql(
            sql_text("split_windows"), params={"digest": digest, "split": "val"}
        )
        tids = sorted({t for t, _, _ in rows.fetchall()})
    else:
        tids = selected_trajectories(lake, digest, block.selection)
    perturb = None if block.placement_seed is None else random_placement(block.placement_seed)
    return outage_windows(Shards(root), tids, horizon, perturb=perturb, alignment=model.alignment)


def streamed(model, w: WindowSet) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The integration's speeds ``(N, h)`` and the hold's inputs of every outage second
    (model.uncertainty.HoldPrior.encode), streamed as model.outage.rollout does."""
    speeds = np.full((len(w), w.horizon), np.nan)
    hold: dict[str, np.ndarray] = {}
    seen: list[dict] = []
    original = model.report

    def record(enc, j, v):
        if enc[3] is not None:  # the integration's own run has no hold
            seen.append({k: x[:, j].clone() for k, x in enc[3].items()})
        return original(enc, j, v)

    model.eval()
    model.report = record
    try:
        for c in np.unique(w.context):
            idx = np.flatnonzero(w.context == c)
            seen.clear()
            feats = torch.from_numpy(np.stack([w.features[i] for i in idx]))
            ctx = torch.from_numpy(np.stack([w.speeds[i] for i in idx]))
            stream(model, feats, ctx, int(c), clamp=True)
            with model.parts(hold=None):
                speeds[idx] = stream(model, feats, ctx, int(c)).numpy()
            for k in seen[0]:
                hold.setdefault(k, np.full((len(w), w.horizon), np.nan))
                hold[k][idx] = torch.stack([s[k] for s in seen], dim=1).numpy()
    finally:
        model.report = original
    return speeds, hold


def held(w: WindowSet, speeds: np.ndarray, hold: dict, cfg: HoldConfig, recorded: HoldConfig):
    """The hold of ``cfg`` applied to the integration: reported speeds and deviations
    (``hold`` as :func:`streamed` recorded it under ``recorded``)."""
    t = np.arange(1, w.horizon + 1)[None]
    pi = context_holding(w, cfg)[:, None]
    rescale = (cfg.spread_scale / recorded.spread_scale) ** 2
    inputs = {
        "v0": hold["v0"],
        "P": hold["P"] * rescale,
        "Qh": cfg.hold_rate * t + 0 * speeds,
        "Qc": cfg.change_rate * t + 0 * speeds,
        "holding": pi + 0 * speeds,
        "sd_scale": cfg.sd_scale + 0 * speeds,
    }
    flat = {
        k: torch.from_numpy(np.asarray(v, dtype=np.float64).reshape(-1, 1))
        for k, v in inputs.items()
    }
    v, sd = report(flat, 0, torch.from_numpy(speeds.reshape(-1)))
    return np.clip(v.numpy().reshape(speeds.shape), 0, None), sd.numpy().reshape(speeds.shape)


def context_holding(w: WindowSet, cfg: HoldConfig) -> np.ndarray:
    """``pi`` of every window from its context's GNSS, as HoldPrior computes it."""
    prior = HoldPrior(cfg)
    out = np.empty(len(w))
    for i, s in enumerate(w.speeds):
        g = np.asarray(s[1:], dtype=np.float64)  # at each context second's end
        d = g[cfg.lag_s :] - g[: -cfg.lag_s] if len(g) > cfg.lag_s else np.zeros(0)
        d = d[np.isfinite(d)]
        state = {
            "held": torch.tensor(float((np.abs(d) <= prior._held_within).sum())),
            "n": torch.tensor(float(len(d))),
        }
        out[i] = float(prior.holding(state))
    return out


def block_errors(model, lake, root, digest, block, h, cfg: HoldConfig):
    w = windows(model, lake, root, digest, block, h)
    ok = np.isfinite(w.gnss).all(axis=1) if len(w) else np.zeros(0, dtype=bool)
    if not ok.any():
        return None
    speeds, hold = streamed(model, w)
    v, sd = held(w, speeds, hold, cfg, model.hold.cfg)
    gnss = w.gnss[ok]
    err = {
        "constant_speed": np.abs(w.v0[ok, None] - gnss).mean(axis=1),
        "integration": np.abs(speeds[ok] - gnss).mean(axis=1),
        "held": np.abs(v[ok] - gnss).mean(axis=1),
    }
    drive = {t: u for t, _, u in lake.connect().sql(sql_text("trajectory_groups")).fetchall()}
    units = np.asarray([drive.get(t, t) for t in w.trajectory[ok]], dtype=object)
    return err, units, spread_metrics(v[ok], sd[ok], gnss, h), (w, speeds, hold, ok)


def table(models, lake, root) -> None:
    cfg = HoldConfig()
    print(
        "| block | h | windows | drives | constant_speed | integration | held | "
        "held − integration [95 %] | held − constant [95 %] | within 1 sd | within 2 sd |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for block in (VALIDATION, *BLOCKS):
        for h in (30, 60):
            per_seed = [
                block_errors(m, lake, root, meta["dataset_digest"], block, h, cfg)
                for m, meta in models
            ]
            if any(p is None for p in per_seed):
                continue
            units = per_seed[0][1]
            boot = DriveBootstrap(units)
            ones, every = np.ones(len(units)), np.ones(len(units), dtype=bool)
            means = {k: np.mean([p[0][k].mean() for p in per_seed]) for k in per_seed[0][0]}
            diffs = {}
            for other in ("integration", "constant_speed"):
                reps = [
                    boot.ratio(p[0]["held"], ones, every)[1]
                    - boot.ratio(p[0][other], ones, every)[1]
                    for p in per_seed
                ]
                lo, hi = interval(seed_mean_replicates(reps))
                diffs[other] = f"{means['held'] - means[other]:+.2f} [{lo:+.2f}, {hi:+.2f}]"
            cal = {
                k: np.mean([p[2][f"{k}_{h}s"] for p in per_seed])
                for k in ("within_1sd", "within_2sd")
            }
            print(
                f"| {block.name} | {h} | {len(units)} | {len(set(units))} | "
                f"{means['constant_speed']:.2f} | {means['integration']:.2f} | "
                f"**{means['held']:.2f}** | {diffs['integration']} | {diffs['constant_speed']} | "
                f"{cal['within_1sd']:.2f} | {cal['within_2sd']:.2f} |"
            )


def grid(models, lake, root) -> None:
    """Velocity MAE against GNSS on the validation split for every point of :data:`GRID`,
    mean over runs and both horizons' seconds (30 s and 60 s apart)."""
    data = {
        (i, h): block_errors(m, lake, root, meta["dataset_digest"], VALIDATION, h, HoldConfig())
        for i, (m, meta) in enumerate(models)
        for h in (30, 60)
    }
    base = {
        h: np.mean([d[0]["integration"].mean() for (i, hh), d in data.items() if hh == h])
        for h in (30, 60)
    }
    print(f"validation, integration alone: 30 s {base[30]:.3f}, 60 s {base[60]:.3f}")
    print("| " + " | ".join(GRID) + " | 30 s | 60 s | within 1 sd (60 s) |")
    print("|---" * (len(GRID) + 3) + "|")
    for values in itertools.product(*GRID.values()):
        cfg = HoldConfig(**dict(zip(GRID, values, strict=True)))
        mae, cover = {30: [], 60: []}, []
        for (i, h), (_, _, _, (w, speeds, hold, ok)) in data.items():
            v, sd = held(w, speeds, hold, cfg, models[i][0].hold.cfg)
            mae[h].append(np.abs(v[ok] - w.gnss[ok]).mean())
            if h == 60:
                cover.append(spread_metrics(v[ok], sd[ok], w.gnss[ok], h)["within_1sd_60s"])
        cells = " | ".join(f"{x:g}" for x in values)
        print(
            f"| {cells} | {np.mean(mae[30]):.3f} | {np.mean(mae[60]):.3f} | {np.mean(cover):.2f} |"
        )
    # the reported deviation's calibration under the defaults: the factor that puts 68.3 %
    # of the validation seconds inside one deviation (HoldConfig.sd_scale)
    cfg = HoldConfig(sd_scale=1.0)
    ratios = []
    for (i, _), (_, _, _, (w, speeds, hold, ok)) in data.items():
        v, sd = held(w, speeds, hold, cfg, models[i][0].hold.cfg)
        r = np.abs(v[ok] - w.gnss[ok]) / sd[ok]
        ratios.append(r[np.isfinite(r)])
    r = np.concatenate(ratios)
    print(
        f"defaults: sd_scale {np.quantile(r, 0.683):.3f} puts 68.3 % of the {r.size} validation "
        f"seconds inside one deviation (then {np.mean(r <= 2 * np.quantile(r, 0.683)):.3f} "
        "inside two)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("workdir", type=Path)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--grid", action="store_true", help="score HoldConfig's grid on validation")
    args = ap.parse_args()
    lake = load_settings(workdir=args.workdir).open_lake().init()
    root = Workspace(args.workdir).shards
    models = [load_model(args.workdir / "runs" / r) for r in args.runs]
    for m, _ in models:
        if not m.holds:
            raise SystemExit("a run without a trained spread: nothing to weigh (model.uncertainty)")
    (grid if args.grid else table)(models, lake, root)


if __name__ == "__main__":
    main()
