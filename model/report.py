"""The benchmark's report, from its outcomes (model.benchmark): pure functions, no I/O.

* :func:`markdown`: per suite, one table whose column blocks are the data blocks (test
  split, KITTI, real phone recordings), each metric the mean ± standard deviation over the
  entry's training seeds, with ``constant_speed`` (and the true-pose integration) scored
  on the same windows as rows of their own, and the window counts in the header;
* :func:`findings`: "A beats B" only where the 95 % interval of the difference says so: a
  bootstrap over drives, paired (the same windows for both), with the training seeds
  resampled too (model.confidence);
* :func:`long_rows`: every number in long form (one row per seed), for Parquet.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.benchmark import BLOCKS, Outcome, Scored
from model.confidence import DriveBootstrap, interval, seed_mean_replicates
from pipeline.constants import CONSTANT, OUTAGE_HORIZONS_S, SUITES, TRUE_POSE

TABLE_METRICS = ("vel_mae_30s", "vel_mae_60s", "dist_mae_60s", "skill_60s")
DEPLOYMENT = ("parameters", "onnx_kb", "peak_mem_mb", "latency_ms")


def seed_values(
    scored: list[Scored], estimator: str | None, reference: str, metric: str
) -> list[float]:
    """``metric`` of ``estimator`` (``None``: the run's model) in each run that has it."""
    out = []
    for s in scored:
        e = s.results["model"] if estimator is None else estimator
        v = s.results["scores"].get(e, {}).get(reference, {}).get(metric)
        if v is not None:
            out.append(v)
    return out


def _cell(values: list[float], metric: str) -> str:
    if not values:
        return "n/a"
    digits = 0 if metric.startswith("dist") else 2
    mean = float(np.mean(values))
    if len(values) == 1:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {float(np.std(values, ddof=1)):.{digits}f}"


def _first(outcomes: list[Outcome], block: str) -> list[Scored]:
    """One evaluation of ``block`` (the references are the same in every run of a split),
    as a one-element list; empty if no run has it."""
    return next(([s] for o in outcomes for s in o.scored(block)), [])


def _blocks_present(outcomes: list[Outcome]) -> list:
    """The blocks some run scored windows on (a block of drives too short for an outage
    window, such as real validation drives of 30-60 s, is left out)."""
    return [b for b in BLOCKS if any(_has_windows(s) for o in outcomes for s in o.scored(b.name))]


def _has_windows(s: Scored) -> bool:
    floor = s.results["scores"].get(CONSTANT, {})
    return any(ms.get(f"windows_{h}s", 0) > 0 for ms in floor.values() for h in OUTAGE_HORIZONS_S)


def _window_counts(outcomes: list[Outcome], block: str, reference: str) -> str:
    for o in outcomes:
        for s in o.scored(block):
            floor = s.results["scores"].get(CONSTANT, {}).get(reference, {})
            if floor:
                return (
                    f"{floor.get('windows_30s', 0):.0f} × 30 s / "
                    f"{floor.get('windows_60s', 0):.0f} × 60 s windows, "
                    f"{floor.get('trajectories_30s', 0):.0f} trajectories, "
                    f"{floor.get('drives_30s', 0):.0f} drives"
                )
    return "no windows"


def markdown(outcomes: list[Outcome], reference: str = "gnss") -> str:
    """One Markdown table per suite, metrics against ``reference``."""
    parts = []
    blocks = _blocks_present(outcomes)
    for suite in SUITES:
        rows = [o for o in outcomes if o.entry.suite == suite]
        if not rows:
            continue
        cols = [f"{b.name} {m}" for b in blocks for m in TABLE_METRICS]
        extra = list(DEPLOYMENT) if suite == "networks" else []
        parts += [f"### {suite} (against {reference}; mean ± std over training seeds)", ""]
        parts += [
            f"- {b.name}: {b.label}, {_window_counts(rows, b.name, reference)}" for b in blocks
        ]
        parts += [
            "",
            "| model | split | seeds | " + " | ".join(cols + extra) + " |",
            "|---|---|---|" + "---|" * (len(cols) + len(extra)),
        ]
        for split in dict.fromkeys(o.entry.split for o in rows if not o.skipped):
            same = [o for o in rows if o.entry.split == split]
            for estimator in (CONSTANT, TRUE_POSE):
                cells = [
                    _cell(seed_values(_first(same, b.name), estimator, reference, m), m)
                    for b in blocks
                    for m in TABLE_METRICS
                ]
                if any(c != "n/a" for c in cells):
                    parts.append(f"| {estimator} | {split} | | " + " | ".join(cells) + " |")
        for o in rows:
            if o.skipped:
                parts.append(f"| {o.entry.name} | {o.entry.split} | 0 | skipped: {o.skipped} |")
                continue
            cells = [
                _cell(seed_values(o.scored(b.name), None, reference, m), m)
                for b in blocks
                for m in TABLE_METRICS
            ]
            if extra:
                d = o.runs[0].deployment
                nan = float("nan")
                cells += [
                    f"{d.parameters if d else nan:.0f}",
                    f"{(d.file_bytes if d else nan) / 1024:.1f}",
                    f"{(d.peak_memory_mb if d else None) or nan:.1f}",
                    f"{d.latency_ms_per_window if d else nan:.3f}",
                ]
            parts.append(
                f"| {o.entry.name} | {o.entry.split} | {len(o.runs)} | " + " | ".join(cells) + " |"
            )
        parts.append("")
    return "\n".join(parts)


def _window_values(s: Scored, estimator: str, reference: str, metric: str) -> dict:
    """``{(trajectory, start): (value, drive)}`` of one run's windows: the window's mean
    speed error (``vel_mae``) or its distance error (``dist_mae``)."""
    kind, h = metric.rsplit("_", 1)
    horizon = int(h.rstrip("s"))
    w = s.windows
    drives = w.get("drive") or w.get("trajectory_id", [])
    out = {}
    for i in range(len(w.get("estimator", []))):
        if (w["estimator"][i], w["reference"][i], w["horizon_s"][i]) != (
            estimator,
            reference,
            horizon,
        ):
            continue
        value = w["vel_abs_err"][i] if kind == "vel_mae" else w["dist_abs_err"][i]
        out[(w["trajectory_id"][i], w["start_sec"][i])] = (value, drives[i])
    return out


def compare(
    a: list[Scored],
    b: list[Scored],
    metric: str = "vel_mae_60s",
    reference: str = "gnss",
    b_estimator: str | None = None,
    windows: set | None = None,
) -> dict | None:
    """Mean over seeds of ``metric`` for A and B on their common windows (those of
    ``windows`` only, ``(trajectory, start)`` pairs, where given), and the 95 % interval of
    A − B (paired bootstrap over drives, seeds resampled); B is ``b_estimator`` of B's runs
    (e.g. ``constant_speed``) or their model."""
    per_a = [_window_values(s, s.results["model"], reference, metric) for s in a]
    per_b = [_window_values(s, b_estimator or s.results["model"], reference, metric) for s in b]
    if not per_a or not per_b:
        return None
    keys = set.intersection(*(set(d) for d in per_a + per_b))
    keys = sorted(keys if windows is None else keys & windows)
    if not keys:
        return None
    boot = DriveBootstrap(np.asarray([per_a[0][k][1] for k in keys]))
    ones, mask = np.ones(len(keys)), np.ones(len(keys), dtype=bool)

    def side(per: list[dict], seed: int) -> tuple[float, np.ndarray]:
        points, reps = [], []
        for d in per:
            point, r = boot.ratio(np.asarray([d[k][0] for k in keys]), ones, mask)
            points.append(point)
            reps.append(r)
        return float(np.mean(points)), seed_mean_replicates(reps, seed)

    va, ra = side(per_a, 1)
    vb, rb = side(per_b, 2)
    lo, hi = interval(ra - rb)
    return {
        "a": va,
        "b": vb,
        "diff": va - vb,
        "lo": lo,
        "hi": hi,
        "windows": len(keys),
        "trajectories": len({k[0] for k in keys}),
        "drives": len(boot.ids),
        "seeds": (len(per_a), len(per_b)),
    }


def _verdict(c: dict) -> str:
    if c["hi"] < 0:
        return "beats"
    if c["lo"] > 0:
        return "is worse than"
    return "is not distinguishable from"


def _line(block: str, a: str, b: str, metric: str, c: dict) -> str:
    spread = (
        f"[{c['lo']:+.2f}, {c['hi']:+.2f}]"
        if np.isfinite(c["lo"])
        else f"no interval from {c['drives']} drive"
    )
    return (
        f"{block}: {a} {_verdict(c)} {b} on {metric}: {c['a']:.2f} vs {c['b']:.2f}, "
        f"difference {c['diff']:+.2f} {spread} "
        f"(95 %; {c['seeds'][0]}/{c['seeds'][1]} seeds, {c['windows']} windows, "
        f"{c['trajectories']} trajectories, {c['drives']} drives)"
    )


def findings(
    outcomes: list[Outcome],
    metrics: tuple[str, ...] = ("vel_mae_60s", "vel_mae_30s"),
    reference: str = "gnss",
) -> list[str]:
    """Per data block and metric: every accuracy and mix entry against ``constant_speed``,
    DVSE against each baseline, each ablation (and the simulator-only and finetuned DVSE
    of the mix) against full DVSE, the finetuned against the simulator-only one it starts
    from, each calibrated baseline against the same baseline in its own frame (what the
    calibration buys it); the verdict from the interval of the difference
    ("beats" only where all of it is below zero)."""
    lines = []
    by = {(o.entry.suite, o.entry.name): o for o in outcomes if not o.skipped}
    dvse = next(
        (by[(s, "dvse")] for s in ("accuracy", "ablations", "mix") if (s, "dvse") in by), None
    )
    for block in _blocks_present(outcomes):
        name = block.name
        for metric in metrics:
            for (suite, entry), o in by.items():
                if suite in ("accuracy", "mix") and (
                    c := compare(o.scored(name), o.scored(name), metric, reference, CONSTANT)
                ):
                    lines.append(_line(name, entry, CONSTANT, metric, c))
            if dvse is None:
                continue
            for (suite, entry), o in by.items():
                if entry == "dvse" or suite not in ("accuracy", "ablations", "mix"):
                    continue
                a, b = (dvse, o) if suite == "accuracy" else (o, dvse)
                c = compare(a.scored(name), b.scored(name), metric, reference)
                if c:
                    la, lb = ("dvse", entry) if suite == "accuracy" else (entry, "full dvse")
                    lines.append(_line(name, la, lb, metric, c))
            for (suite, entry), o in by.items():
                own = entry.removesuffix("[calibrated]")
                if suite == "accuracy" and own != entry and (suite, own) in by:
                    c = compare(o.scored(name), by[(suite, own)].scored(name), metric, reference)
                    if c:
                        lines.append(_line(name, entry, own, metric, c))
            # what the finetuning stage buys over the simulator-only model it starts from
            tuned, start = by.get(("mix", "finetune")), by.get(("mix", "sim_only"))
            if (
                tuned
                and start
                and (c := compare(tuned.scored(name), start.scored(name), metric, reference))
            ):
                lines.append(_line(name, "finetune", "sim_only", metric, c))
    return list(dict.fromkeys(lines))  # dvse in two suites: one line


def long_rows(outcomes: list[Outcome]) -> dict[str, list]:
    """Every metric of every run, estimator and block, one row each."""
    names = ("suite", "entry", "split_kind", "block", "seed", "run_id", "estimator")
    cols: dict[str, list] = {k: [] for k in (*names, "reference", "metric", "value")}
    for o in outcomes:
        for r in o.runs:
            for block, s in r.blocks.items():
                if not isinstance(s, Scored):
                    continue
                for e, by_ref in s.results["scores"].items():
                    for ref, ms in by_ref.items():
                        for m, v in sorted(ms.items()):
                            for k, x in zip(
                                names,
                                (
                                    o.entry.suite,
                                    o.entry.name,
                                    o.entry.split,
                                    block,
                                    r.seed,
                                    r.run_id,
                                    e,
                                ),
                                strict=True,
                            ):
                                cols[k].append(x)
                            cols["reference"].append(ref)
                            cols["metric"].append(m)
                            cols["value"].append(float(v))
    return cols


def bars(outcomes: list[Outcome], suite: str, metric: str = "vel_mae_60s") -> dict:
    """What the suite's bar chart shows: per block, each entry's mean and std over seeds
    against GNSS, and ``constant_speed`` on the same windows (a dashed line)."""
    out = {}
    for b in _blocks_present(outcomes):
        rows = [o for o in outcomes if o.entry.suite == suite and not o.skipped]
        entries = {}
        for o in rows:
            v = seed_values(o.scored(b.name), None, "gnss", metric)
            if v:
                entries[o.entry.name] = (float(np.mean(v)), float(np.std(v)) if len(v) > 1 else 0.0)
        floor = next(iter(seed_values(_first(rows, b.name), CONSTANT, "gnss", metric)), None)
        if entries:
            out[b.name] = {"entries": entries, "floor": floor}
    return out


REFERENCES = {"gnss": "GNSS", "truth": "ground truth"}


def body(outcomes: list[Outcome]) -> str:
    """The findings against GNSS and against ground truth (where the data have it: the
    simulator's true speed, KITTI's INS), then the tables against each, as Markdown."""
    parts = []
    for ref, label in REFERENCES.items():
        found = findings(outcomes, reference=ref)
        if found or ref == "gnss":
            parts.append(
                f"## Findings (velocity MAE against {label} at 60 s and 30 s; 95 % paired "
                "bootstrap intervals over drives, seeds resampled)\n\n"
                + "\n".join(f"- {line}" for line in found)
                + "\n"
            )
    for ref, label in REFERENCES.items():
        parts.append(f"## Against {label}\n\n" + markdown(outcomes, ref))
    chosen = selection(outcomes)
    if chosen:
        parts.append(chosen)
    return "\n".join(parts)


SELECTION_METRICS = ("val_vel_mae_10s", "val_real_vel_mae_10s")


def selection(outcomes: list[Outcome]) -> str:
    """What model selection read (model.train): per entry, the kept epoch and its
    validation velocity MAE over 10 s windows on the simulated and on the real drives,
    mean ± std over seeds; empty where no run scored real validation windows."""
    rows = [o for o in outcomes if not o.skipped and o.runs]
    if not any("val_real_vel_mae_10s" in r.kept for o in rows for r in o.runs):
        return ""
    parts = [
        "## Model selection (validation at the kept epoch, 10 s windows)",
        "",
        "| suite | model | seeds | kept epochs | val sim vel_mae_10s | val real vel_mae_10s |",
        "|---|---|---|---|---|---|",
    ]
    seen = set()
    for o in rows:
        if o.entry.training in seen:  # the same training in several tables
            continue
        seen.add(o.entry.training)
        kept = [r.kept for r in o.runs if r.kept]
        epochs = [float(k["epoch"]) for k in kept]
        cells = [", ".join(f"{e:.0f}" for e in epochs) or "n/a"]
        cells += [_cell([k[m] for k in kept if m in k], m) for m in SELECTION_METRICS]
        parts.append(
            f"| {o.entry.suite} | {o.entry.name} | {len(kept)} | " + " | ".join(cells) + " |"
        )
    return "\n".join(parts) + "\n"


def document(outcomes: list[Outcome], cfg, bench_id: str) -> str:
    """The benchmark's report as Markdown (``tables.md``): the setting, then :func:`body`.
    Pure: the same outcomes, the same text."""
    return (
        f"# Benchmark {bench_id}\n\n"
        f"{cfg.seeds} training seeds per entry (from {cfg.seed}), {cfg.epochs} epochs, "
        f"split seed {cfg.split_seed}; outage protocol of docs/metrics.md.\n\n" + body(outcomes)
    )


def save(out_dir: Path, outcomes: list[Outcome], text: str) -> None:
    """The report's files: ``tables.md``, ``tables.parquet`` (long rows) and one bar
    chart per suite."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from model import plots

    (out_dir / "tables.md").write_text(text)
    pq.write_table(pa.table(long_rows(outcomes)), out_dir / "tables.parquet")
    for suite in SUITES:
        plots.metric_bars(
            bars(outcomes, suite),
            f"{suite}: 60 s velocity MAE against GNSS (mean ± std over seeds)",
            out_dir / f"{suite}.png",
        )
