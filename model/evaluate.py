"""Scoring the outage protocol (model.outage, docs/metrics.md).

Every evaluation scores three estimators on exactly the same windows and seconds:

* the model, streamed over context and outage (model.outage.rollout);
* ``constant_speed``: the GNSS speed of the outage start, held (the zero-information floor
  a model must beat);
* ``true_pose_integration``: plain integration of the forward specific force after the
  *true* phone pose (where the source knows it: simulator, KITTI as recorded).

Metrics per horizon ``h`` (30, 60) and reference speed (``gnss``, and ``truth`` where the
source has ground truth), over the windows whose reference is known in every second:

* ``vel_mae_<h>s``, ``vel_p80_<h>s``: mean and 80th percentile of ``|v_hat - v|`` over all
  seconds of all windows; ``dist_mae_<h>s``, ``dist_p80_<h>s``: the same for
  ``|sum v_hat - sum v|`` at each window's end (metres, 1 s steps);
* ``skill_<h>s``: ``1 - vel_mae / vel_mae(constant_speed)`` on the same windows (positive:
  better than holding the speed);
* ``*_lo95`` / ``*_hi95`` of ``vel_mae``, ``dist_mae`` and ``skill``: 95 % bootstrap
  intervals over drives (model.confidence), paired across estimators;
* ``windows_<h>s``, ``trajectories_<h>s``, ``drives_<h>s``: what a figure rests on;
* for a model that reports a standard deviation with its speed (DVSE: model.uncertainty),
  its calibration: ``within_1sd_<h>s`` and ``within_2sd_<h>s``, the fraction of outage
  seconds whose error is inside one and two reported deviations (0.683 and 0.954 for a
  calibrated Gaussian), and ``sd_mean_<h>s``, the mean reported deviation (m/s).
"""

from __future__ import annotations

import warnings
from collections import defaultdict
from dataclasses import dataclass
from itertools import pairwise

import numpy as np
import torch

from model.confidence import DriveBootstrap, interval
from model.outage import OutageProtocol, WindowSet, outage_windows, rollout
from model.placement import Placement
from model.progress import Progress, bound
from model.shards import Shards
from model.streaming import MAX_SPEED
from pipeline.constants import CONSTANT, TRUE_POSE
from pipeline.errors import DvseError
from pipeline.lake import SCHEMAS

REFERENCES = ("gnss", "truth")
SPEED_BANDS = (0.0, 5.0, 15.0, 25.0)  # m/s: lower edges, as sql/stats_split_hours.sql
# a window's errors as the lake's window_errors table has them (pipeline.lake.SCHEMAS,
# whose comments say what each is), but the run's own keys, which the run adds
WINDOW_COLUMNS = tuple(
    n
    for n in SCHEMAS["window_errors"].names
    if n not in ("run_id", "model", "selection", "dataset_digest", "evaluated_at")
)


@dataclass(frozen=True)
class Evaluation:
    """``results``: the JSON of a run's evaluation (``model``, ``protocol`` with window
    counts, ``scores[estimator][reference][metric]``, ``breakdown[group][estimator]...``);
    ``windows``: per-window errors in long form (:data:`WINDOW_COLUMNS`), for paired
    comparisons across runs (model.benchmark)."""

    results: dict
    windows: dict[str, list]


def model_scores(results: dict, reference: str = "gnss") -> dict[str, float]:
    """The evaluated model's metrics against ``reference``."""
    return results["scores"].get(results["model"], {}).get(reference, {})


def metrics(v_hat: np.ndarray, ref: np.ndarray, horizon: int) -> dict[str, float]:
    """Point metrics over the windows whose reference is known in every second."""
    ok = np.isfinite(ref).all(axis=1) & np.isfinite(v_hat).all(axis=1)
    if not ok.any():
        return {}
    err = np.abs(v_hat[ok] - ref[ok])
    dist = np.abs(v_hat[ok].sum(axis=1) - ref[ok].sum(axis=1))
    return {
        f"vel_mae_{horizon}s": float(err.mean()),
        f"vel_p80_{horizon}s": float(np.percentile(err, 80)),
        f"dist_mae_{horizon}s": float(dist.mean()),
        f"dist_p80_{horizon}s": float(np.percentile(dist, 80)),
        f"windows_{horizon}s": float(ok.sum()),
    }


def spread_metrics(v_hat: np.ndarray, sd: np.ndarray, ref: np.ndarray, h: int) -> dict:
    """How well reported deviations ``sd`` describe the errors of ``v_hat`` against
    ``ref`` (all ``(N, h)``), over the seconds where all three are known; empty where the
    model reports none."""
    ok = np.isfinite(sd) & np.isfinite(v_hat) & np.isfinite(ref)
    if not ok.any():
        return {}
    err = np.abs(v_hat[ok] - ref[ok])
    return {
        f"within_1sd_{h}s": float((err <= sd[ok]).mean()),
        f"within_2sd_{h}s": float((err <= 2 * sd[ok]).mean()),
        f"sd_mean_{h}s": float(sd[ok].mean()),
    }


def constant_speed(w: WindowSet) -> np.ndarray:
    """The speed of the outage start, held for the whole outage ``(N, h)``."""
    return np.repeat(w.v0[:, None], w.horizon, axis=1)


def true_pose_integration(w: WindowSet, clamp: bool = True) -> np.ndarray:
    """``v0 + cumsum((R_v_p I) . [0, 1, 0])`` with the true pose, no noise model (gravity
    leaking through grade and body pitch, offsets and noise left in); NaN rows where the
    pose is unknown."""
    v = w.v0.copy()
    out = np.empty((len(w), w.horizon))
    for k in range(w.horizon):
        v = v + w.true_pose_dv[:, k]
        if clamp:
            v = np.clip(v, 0.0, MAX_SPEED)  # NaN stays NaN
        out[:, k] = v
    return out


def evaluate(
    model: torch.nn.Module,
    shards: Shards,
    trajectories: list[str],
    protocol: OutageProtocol | None = None,
    name: str = "model",
    plots_dir=None,
    placement: Placement | None = None,
    alignment: str | None = None,
    with_raw: bool = False,
    device_class: dict[str, str] | None = None,
    drive: dict[str, str] | None = None,
    progress: Progress | None = None,
) -> Evaluation:
    """Score ``model`` (named ``name``) beside the two references on ``trajectories``;
    with ``plots_dir``, speed traces and error CDFs as PNG files there; breakdowns per
    speed band (the window's mean GNSS speed) and, given ``device_class``, per device
    class. ``drive`` (trajectory to upload) names the unit the intervals resample; without
    it every trajectory is its own drive. ``progress`` (model.progress), per horizon:
    the windows read (per trajectory), the model streamed over them (per window), every
    estimator scored (the model, constant_speed, the true pose; per reference speed); then
    the error CDFs."""
    from model import plots

    protocol = protocol or OutageProtocol()
    names = (name, CONSTANT, TRUE_POSE)
    scores: dict = {e: {r: {} for r in REFERENCES} for e in names}
    groups: dict = {}
    counts: dict[str, int] = {}
    rows: dict[str, list] = defaultdict(list)
    errors: dict[str, dict] = {r: {} for r in REFERENCES}
    for h in protocol.horizons:
        w = outage_windows(
            shards,
            trajectories,
            h,
            protocol,
            placement,
            alignment,
            with_raw,
            progress=bound(progress, f"{h} s windows: trajectory"),
        )
        counts.update(
            {
                f"windows_{h}s": len(w),
                f"no_fix_{h}s": w.no_fix,
                f"short_trajectories_{h}s": w.short_trajectories,
            }
        )
        if not len(w):
            continue
        v_model, sd_model = rollout(
            model,
            w,
            protocol,
            with_sd=True,
            progress=bound(progress, f"{h} s outages, {name} streamed: window"),
        )
        if not np.isfinite(v_model).all():
            bad = int((~np.isfinite(v_model)).any(axis=1).sum())
            raise DvseError(f"{name}: non-finite speed estimates in {bad} of the {h} s outages")
        est = {name: v_model, CONSTANT: constant_speed(w), TRUE_POSE: true_pose_integration(w)}
        units = np.asarray([(drive or {}).get(t, t) for t in w.trajectory], dtype=object)
        scoring = bound(progress, f"{h} s scores of {', '.join(est)}: reference")
        for i, ref in enumerate(REFERENCES):
            if scoring is not None:
                scoring(i, len(REFERENCES))
            values = getattr(w, ref)
            ok = np.isfinite(values).all(axis=1)
            if not ok.any():
                continue
            _score(est, values, ok, w, units, scores, ref, rows)
            scores[name][ref].update(spread_metrics(v_model[ok], sd_model[ok], values[ok], h))
            for group, mask in _groups(w, device_class).items():
                g = groups.setdefault(group, {e: {r: {} for r in REFERENCES} for e in names})
                if (ok & mask).any():
                    _score(est, values, ok & mask, w, units, g, ref)
            if plots_dir is not None:
                errors[ref][h] = {e: np.abs(v[ok] - values[ok]).ravel() for e, v in est.items()}
                plots.speed_traces(
                    w, est, values, ok, name, ref, plots_dir / f"traces_{ref}_{h}s.png"
                )
        if scoring is not None:
            scoring(len(REFERENCES), len(REFERENCES))
    if plots_dir is not None:
        cdfs = bound(progress, "error CDFs: reference")
        for i, (ref, errs) in enumerate(errors.items()):
            if cdfs is not None:
                cdfs(i, len(errors))
            plots.error_cdfs(errs, ref, plots_dir / f"error_cdf_{ref}.png")
        if cdfs is not None:
            cdfs(len(errors), len(errors))
    results = {
        "model": name,
        "protocol": {**protocol.model_dump(mode="json"), **counts},
        "scores": _drop_empty(scores),
        "breakdown": {k: _drop_empty(v) for k, v in sorted(groups.items())},
    }
    return Evaluation(results, dict(rows))


def _score(est, values, ok, w: WindowSet, units, scores, ref, rows=None) -> None:
    """Point metrics, bootstrap intervals and skill of every estimator against ``values``
    on the windows ``ok`` (and, for the true pose, where the pose is known); with ``rows``,
    the per-window errors are appended there. The intervals resample the drives
    (``units``) of those windows, the same draws for every estimator (paired)."""
    h = w.horizon
    idx = np.flatnonzero(ok)
    values = values[idx]
    boot = DriveBootstrap(units[idx])
    seconds, ones = np.full(len(idx), float(h)), np.ones(len(idx))
    sums = {e: np.nan_to_num(np.abs(v[idx] - values)).sum(axis=1) for e, v in est.items()}
    for e, v in est.items():
        v = v[idx]
        mask = np.isfinite(v).all(axis=1)
        if not mask.any():
            continue
        signed_dist = np.nan_to_num(v).sum(axis=1) - values.sum(axis=1)
        dist = np.abs(signed_dist)
        m = metrics(v[mask], values[mask], h)
        vel, vel_reps = boot.ratio(sums[e], seconds, mask)
        _, dist_reps = boot.ratio(dist, ones, mask)
        # the floor on the same windows as this estimator, for its skill
        c_vel, c_reps = boot.ratio(sums[CONSTANT], seconds, mask)
        with np.errstate(invalid="ignore", divide="ignore"):
            skill_reps = 1.0 - vel_reps / c_reps
        m[f"skill_{h}s"] = 1.0 - vel / c_vel if c_vel > 0 else float("nan")
        m[f"trajectories_{h}s"] = float(len(set(w.trajectory[idx][mask])))
        m[f"drives_{h}s"] = float(len(set(units[idx][mask])))
        for key, reps in (("vel_mae", vel_reps), ("dist_mae", dist_reps), ("skill", skill_reps)):
            m[f"{key}_{h}s_lo95"], m[f"{key}_{h}s_hi95"] = interval(reps)
        scores[e][ref].update(m)
        if rows is None:
            continue
        sel = idx[mask]
        n = len(sel)
        rows["estimator"] += [e] * n
        rows["reference"] += [ref] * n
        rows["horizon_s"] += [h] * n
        rows["trajectory_id"] += [str(t) for t in w.trajectory[sel]]
        rows["drive"] += [str(u) for u in units[sel]]
        rows["start_sec"] += [int(s) for s in w.start[sel]]
        rows["context_s"] += [int(c) for c in w.context[sel]]
        signed = np.nan_to_num(v[mask] - values[mask]).sum(axis=1)
        rows["vel_err"] += [float(x) / h for x in signed]
        rows["vel_abs_err"] += [float(x) / h for x in sums[e][mask]]
        rows["dist_err"] += [float(x) for x in signed_dist[mask]]
        rows["dist_abs_err"] += [float(x) for x in dist[mask]]


def _drop_empty(by_estimator: dict) -> dict:
    return {
        e: {r: ms for r, ms in by_ref.items() if ms}
        for e, by_ref in by_estimator.items()
        if any(by_ref.values())
    }


def _groups(w: WindowSet, device_class: dict[str, str] | None) -> dict[str, np.ndarray]:
    """Window masks per ``speed_band=LO-HI`` and ``device_class=NAME``."""
    out = {}
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a window without any GNSS: NaN
        mean = np.nanmean(w.gnss, axis=1)
    for lo, hi in pairwise([*SPEED_BANDS, np.inf]):
        label = f"{lo:g}-{hi:g}" if np.isfinite(hi) else f"{lo:g}+"
        mask = (mean >= lo) & (mean < hi)
        if mask.any():
            out[f"speed_band={label}"] = mask
    if device_class:
        classes = np.asarray([device_class.get(t, "unknown") for t in w.trajectory])
        for c in sorted(set(classes)):
            out[f"device_class={c}"] = classes == c
    return out


def result_columns(results: dict) -> list[tuple[str, str, dict[str, float]]]:
    """``(column label, metric prefix, metrics)`` of the model, ``constant_speed`` and the
    true-pose reference against each reference speed (non-empty only)."""
    prefixes = {results["model"]: "", CONSTANT: "constant_speed_", TRUE_POSE: "true_pose_"}
    labels = {
        results["model"]: results["model"],
        CONSTANT: "constant speed",
        TRUE_POSE: "true pose",
    }
    cols = []
    for ref in REFERENCES:
        for e, prefix in prefixes.items():
            ms = results["scores"].get(e, {}).get(ref)
            if ms:
                cols.append((f"{labels[e]} vs {ref}", f"{prefix}{ref}", ms))
    return cols
