"""What DVSE's hold prior (model.uncertainty) buys, on each data block of the benchmark:
the same trained runs evaluated with the hold and without it (the integration as it is),
beside ``constant_speed``, on the same windows, and how well the reported deviation
describes the errors (the fraction of seconds inside one and two of them).

    python benchmarks/diagnostics/hold_prior.py WORKDIR RUN_ID [RUN_ID ...]
    python benchmarks/diagnostics/hold_prior.py WORKDIR RUN_ID [RUN_ID ...] --grid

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
from model.evaluate import spread_metrics
from model.outage import WindowSet, outage_windows
from model.runs import load_model, selected_trajectories
from model.shards import Shards
from model.streaming import MAX_SPEED, stream
from model.uncertainty import HoldConfig, HoldPrior, report
from pipeline.queries import sql_text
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
    placement = block.placement(lake, tids)
    return outage_windows(
        Shards(root), tids, horizon, placement=placement, alignment=model.alignment
    )


def streamed(model, w: WindowSet) -> tuple[np.ndarray, list[tuple]]:
    """The integration's speeds ``(N, h)``, streamed as model.outage.rollout does, and
    what the model's hold prior was given over each window's context and outage, per
    batch of one context length: ``(windows, context, gnss, sigma, beta, turn gains)``,
    the last four (B, context + h) (gains None without a turn observer)."""
    speeds = np.full((len(w), w.horizon), np.nan)
    batches: list[tuple] = []
    seen: list[tuple] = []
    hold = model.hold
    original = hold.encode

    def record(state, gnss, sigma, beta, gains):
        seen.append((gnss, sigma, beta, gains))
        return original(state, gnss, sigma, beta, gains)

    def joined(k: int):
        parts = [s[k] for s in seen]
        return None if parts[0] is None else torch.cat(parts, dim=1)

    model.eval()
    hold.encode = record
    try:
        for c in np.unique(w.context):
            idx = np.flatnonzero(w.context == c)
            seen.clear()
            feats = torch.from_numpy(np.stack([w.features[i] for i in idx]))
            ctx = torch.from_numpy(np.stack([w.speeds[i] for i in idx]))
            stream(model, feats, ctx, int(c), clamp=True)
            batches.append((idx, int(c), *(joined(k) for k in range(4))))
            with model.parts(hold=None):
                speeds[idx] = stream(model, feats, ctx, int(c)).numpy()
    finally:
        del hold.encode  # the class's method again
    return speeds, batches


def held(w: WindowSet, speeds: np.ndarray, batches: list[tuple], cfg: HoldConfig):
    """The hold of ``cfg`` (model.uncertainty, the model's own code) run on what the
    model's hold was given, applied to the integration: reported speeds and deviations,
    clamped as the stream clamps them."""
    v_out = np.full(speeds.shape, np.nan)
    sd_out = np.full(speeds.shape, np.nan)
    for idx, c, gnss, sigma, beta, gains in batches:
        _, hold = HoldPrior(cfg).encode(None, gnss, sigma, beta, gains)
        v_int = torch.from_numpy(speeds[idx])
        for j in range(w.horizon):
            v, sd = report(hold, c + j, v_int[:, j].to(sigma.dtype))
            v_out[idx, j] = v.clamp(0.0, MAX_SPEED).numpy()
            sd_out[idx, j] = sd.numpy()
    return v_out, sd_out


def block_errors(model, lake, root, digest, block, h, cfg: HoldConfig):
    w = windows(model, lake, root, digest, block, h)
    ok = np.isfinite(w.gnss).all(axis=1) if len(w) else np.zeros(0, dtype=bool)
    if not ok.any():
        return None
    speeds, batches = streamed(model, w)
    v, sd = held(w, speeds, batches, cfg)
    gnss = w.gnss[ok]
    err = {
        "constant_speed": np.abs(w.v0[ok, None] - gnss).mean(axis=1),
        "integration": np.abs(speeds[ok] - gnss).mean(axis=1),
        "held": np.abs(v[ok] - gnss).mean(axis=1),
    }
    drive = {t: u for t, _, u in lake.connect().sql(sql_text("trajectory_groups")).fetchall()}
    units = np.asarray([drive.get(t, t) for t in w.trajectory[ok]], dtype=object)
    return err, units, spread_metrics(v[ok], sd[ok], gnss, h), (w, speeds, batches, ok)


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
        for (_, h), (_, _, _, (w, speeds, batches, ok)) in data.items():
            v, sd = held(w, speeds, batches, cfg)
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
    for _, (_, _, _, (w, speeds, batches, ok)) in data.items():
        v, sd = held(w, speeds, batches, cfg)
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
