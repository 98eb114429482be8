"""Where the phone's pose moves inside the outage: what the MTN is for.

    python benchmarks/diagnostics/pose_change.py WORKDIR \\
        --entry dvse=dvse --entry no_mtn='dvse[no_mtn]'

DVSE's pre-outage calibration fixes the phone-to-vehicle frame from the context; a phone
that slips or is handled during the outage makes that frame stale, and only the MTN (which
sees every second's inputs) can follow. Over the whole test split such windows are few,
so an ablation's difference there drowns in the others. This splits the simulator's test
windows (whose true pose the shards keep) by how far the true forward axis turns inside
the outage, at most, from where it points at the outage start: more than ``--moved-deg``
(default 5°) or not, and compares each entry with the first on each group (velocity MAE
against GNSS; 95 % paired bootstrap over drives, seeds resampled; model.report.compare).

``--entry NAME=WHICH``: runs of WORKDIR/runs, one per training seed, picked as
benchmarks/diagnostics/tables_from_runs.py does (a model name as results call it, or
run-id prefixes). The runs must share the test windows (same lake, same `dvse splits`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from model.benchmark import runs_of, seed_run_from
from model.outage import POSE_MOVED_DEG, true_forward_turn
from model.report import compare
from model.shards import Shards
from pipeline.settings import Workspace, load_settings


def turns(workdir: Path, keys, horizon: int) -> dict:
    """``{(trajectory, start): degrees}`` the true forward axis turns, at most, inside each
    of the given outage windows (model.outage.true_forward_turn; NaN past a shard's end)."""
    shards = Shards(Workspace(workdir).shards)
    out = {}
    for t, s in keys:
        q = np.asarray(shards.get(t)["labels"][s : s + horizon, 3:6])
        out[(t, s)] = true_forward_turn(q) if len(q) == horizon else float("nan")
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("workdir", type=Path)
    ap.add_argument("--entry", action="append", required=True, metavar="NAME=WHICH")
    ap.add_argument("--horizon", type=int, default=60, choices=(30, 60))
    ap.add_argument("--moved-deg", type=float, default=POSE_MOVED_DEG)
    args = ap.parse_args(argv)
    entries = []
    lake = load_settings(workdir=args.workdir).open_lake()
    for spec in args.entry:
        name, _, which = spec.partition("=")
        if not which:
            raise SystemExit(f"--entry {spec!r}: expected NAME=WHICH")
        try:
            runs = runs_of(args.workdir, which)
            scored = [seed_run_from(d, lake).blocks["test_split"] for d in runs]
        except LookupError as e:
            raise SystemExit(str(e)) from None
        if any(isinstance(s, str) for s in scored):
            raise SystemExit(f"--entry {spec!r}: a run without a test-split evaluation")
        entries.append((name, scored))
    metric = f"vel_mae_{args.horizon}s"
    w = entries[0][1][0].windows
    keys = {
        (t, s)
        for t, s, h, r in zip(
            w["trajectory_id"], w["start_sec"], w["horizon_s"], w["reference"], strict=True
        )
        if h == args.horizon and r == "gnss"
    }
    deg = turns(args.workdir, keys, args.horizon)
    known = {k for k, d in deg.items() if np.isfinite(d)}
    groups = {
        f"pose moved > {args.moved_deg:g}°": {k for k in known if deg[k] > args.moved_deg},
        f"pose held (≤ {args.moved_deg:g}°)": {k for k in known if deg[k] <= args.moved_deg},
    }
    base, base_runs = entries[0]
    print(f"{metric} against GNSS on the test split, by the true forward axis' turn in the outage")
    print()
    others = " | ".join(f"{n} − {base}" for n, _ in entries[1:])
    print(f"| windows | n | drives | {base} | {others} |")
    print("|---" * (4 + len(entries) - 1) + "|")
    for label, keep in groups.items():
        cells, head = [], None
        for _, runs in entries[1:]:
            c = compare(runs, base_runs, metric, windows=keep)
            if c is None:
                cells.append("n/a")
                continue
            head = head or c
            cells.append(f"{c['a']:.2f}: {c['diff']:+.2f} [{c['lo']:+.2f}, {c['hi']:+.2f}]")
        if head is None:
            print(f"| {label} | 0 | | | " + " | ".join(cells) + " |")
            continue
        print(
            f"| {label} | {head['windows']} | {head['drives']} | {head['b']:.2f} | "
            + " | ".join(cells)
            + " |"
        )


if __name__ == "__main__":
    main()
