"""The outage evaluation protocol (docs/metrics.md).

Every test trajectory is tiled into consecutive windows of ``horizon`` seconds (30 and 60;
a partial window at the end is skipped). In each, GNSS is taken away: the estimate starts
from the GNSS speed at the window start and the model rolls out recursively in chunks of
its training length, each chunk's reference velocity ``V_r`` being the model's own
estimate at the chunk start (paper, section 4.3), every second clamped to ``[0, 70]`` m/s.

Metrics per horizon, against a reference speed (``gnss`` as the paper does, and ``truth``
where the source has ground truth):

* ``vel_mae_<h>s``, ``vel_p80_<h>s``: mean and 80th percentile of ``|v_hat - v|`` over all
  seconds of all windows;
* ``dist_mae_<h>s``, ``dist_p80_<h>s``: the same for ``|sum v_hat - sum v|`` (metres, 1 s
  steps) at each window's end.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from itertools import pairwise

import numpy as np
import torch

from model.dataset import Shards

HORIZONS = (30, 60)
MAX_SPEED = 70.0

# A rollout model: (features (B, T, 39), v_r (B, 1), raw (B, T, rate, 6) or None) -> dv (B, T)
Predictor = Callable[[torch.Tensor, torch.Tensor, torch.Tensor | None], torch.Tensor]


@dataclass(frozen=True)
class Windows:
    """Outage windows of one horizon: inputs, start speed and references per second."""

    features: np.ndarray  # (N, H, 39)
    v0: np.ndarray  # (N,) GNSS speed at the window start
    gnss: np.ndarray  # (N, H) GNSS speed at the end of each second (NaN: unlabeled)
    truth: np.ndarray  # (N, H) ground truth at the end of each second (NaN: unknown)
    pose: np.ndarray  # (N, H, 3) true phone pose per second, quaternion (x, y, z), w >= 0
    raw: np.ndarray | None = None  # (N, H, rate, 6) resampled samples, for raw models
    trajectory: np.ndarray | None = None  # (N,) trajectory id of each window


def outage_windows(
    shards: Shards,
    trajectories: list[str],
    horizon: int,
    perturb=None,
    alignment: str | None = None,
    with_raw: bool = False,
) -> Windows:
    """Windows of ``horizon`` seconds; ``perturb(tid, raw, rate)`` (model.perturb) makes
    the raw samples a phone's, ``alignment`` then rotates them into the frame a baseline
    expects (model.baselines.alignment: ``pca`` from the trajectory's first 100 s, ``world``
    per second), before the per-second inputs are recomputed; ``with_raw`` keeps the
    samples too."""
    from model.baselines.alignment import align_raw
    from model.features import per_second

    feats, v0, gnss, truth, pose, raws, tids = [], [], [], [], [], [], []
    for tid in trajectories:
        s = shards.get(tid)
        labels = np.asarray(s["labels"])
        features, raw = s["features"], s["raw"]
        if perturb is not None or alignment is not None:
            raw = np.asarray(raw, dtype=np.float64)
            if perturb is not None:
                raw = perturb(tid, raw, raw.shape[1])
            if alignment is not None:
                raw = align_raw(raw, labels[:, 0], np.asarray(s["mag"]), alignment)
            features = per_second(raw)
        n = labels.shape[0] - 1  # seconds with a speed at their end
        moved = perturb is not None or alignment is not None  # the stored pose is not this frame's
        for start in range(0, n - horizon + 1, horizon):
            if not np.isfinite(labels[start, 0]):
                continue  # no GNSS at the start: nothing to start from
            feats.append(np.asarray(features[start : start + horizon]))
            v0.append(labels[start, 0])
            gnss.append(labels[start + 1 : start + horizon + 1, 0])
            truth.append(labels[start + 1 : start + horizon + 1, 2])
            q = labels[start : start + horizon, 3:6]
            pose.append(np.full_like(q, np.nan) if moved else q)
            if with_raw:
                raws.append(np.asarray(raw[start : start + horizon], dtype=np.float32))
            tids.append(tid)
    if not feats:
        empty = np.zeros((0, horizon))
        return Windows(
            np.zeros((0, horizon, 39), np.float32),
            np.zeros(0),
            empty,
            empty,
            np.zeros((0, horizon, 3)),
            np.zeros((0, horizon, 1, 6), np.float32) if with_raw else None,
        )
    return Windows(
        np.stack(feats),
        np.asarray(v0),
        np.stack(gnss),
        np.stack(truth),
        np.stack(pose),
        np.stack(raws) if with_raw else None,
        np.asarray(tids),
    )


def rollout(predict: Predictor, w: Windows, chunk: int, clamp: bool = True) -> np.ndarray:
    """Estimated speed ``(N, H)`` at the end of every second, GNSS withheld."""
    n, h = w.v0.shape[0], w.features.shape[1]
    v = torch.as_tensor(w.v0, dtype=torch.float32).reshape(n, 1)
    feats = torch.as_tensor(w.features, dtype=torch.float32)
    raw = None if w.raw is None else torch.as_tensor(w.raw, dtype=torch.float32)
    out = torch.empty(n, h)
    with torch.no_grad():
        for c0 in range(0, h, chunk):
            sl = slice(c0, c0 + chunk)
            dv = predict(feats[:, sl], v, None if raw is None else raw[:, sl])
            for k in range(dv.shape[1]):  # per second, so that the clamp acts at once
                v = v + dv[:, k : k + 1]
                if clamp:
                    v = v.clamp(0.0, MAX_SPEED)
                out[:, c0 + k] = v[:, 0]
    return out.numpy()


def metrics(v_hat: np.ndarray, ref: np.ndarray, horizon: int) -> dict[str, float]:
    """Velocity and distance errors; windows with any unknown reference second are left
    out (their distance cannot be compared)."""
    ok = np.isfinite(ref).all(axis=1)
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


def evaluate(
    predict: Predictor,
    shards: Shards,
    trajectories: list[str],
    chunk: int,
    clamp: bool = True,
    plots_dir=None,
    perturb=None,
    reference: bool = False,
    alignment: str | None = None,
    with_raw: bool = False,
    device_class: dict[str, str] | None = None,
) -> dict[str, dict[str, float]]:
    """``{"gnss": {...}, "truth": {...}}`` over both horizons; with ``plots_dir``, also
    speed traces (worst and median window) and error CDFs as PNG files there; with
    ``reference``, also the true-pose integration under :data:`REFERENCE_KEY`, scored on
    the same windows; under :data:`BREAKDOWN_KEY` the same metrics per speed band (mean
    GNSS speed of the window) and, given ``device_class`` (trajectory to class), per
    device class: ``{"speed_band=10-20": {"gnss": {...}, ...}, ...}``."""
    from model import plots

    out: dict = {"gnss": {}, "truth": {}}
    if reference:
        out[REFERENCE_KEY] = {"gnss": {}, "truth": {}}
    errors: dict[str, dict[int, np.ndarray]] = {"gnss": {}, "truth": {}}
    groups: dict[str, dict] = {}
    out[BREAKDOWN_KEY] = groups
    for h in HORIZONS:
        w = outage_windows(shards, trajectories, h, perturb, alignment, with_raw)
        if not len(w.v0):
            continue
        v_hat = rollout(predict, w, chunk, clamp)
        if reference:
            _score_reference(w, h, clamp, out[REFERENCE_KEY])
        for name, mask in _groups(w, device_class).items():
            g = groups.setdefault(name, {"gnss": {}, "truth": {}})
            for ref, values in (("gnss", w.gnss), ("truth", w.truth)):
                g[ref].update(metrics(v_hat[mask], values[mask], h))
        for ref, values in (("gnss", w.gnss), ("truth", w.truth)):
            out[ref].update(metrics(v_hat, values, h))
            ok = np.isfinite(values).all(axis=1)
            if plots_dir is not None and ok.any():
                errors[ref][h] = np.abs(v_hat[ok] - values[ok]).ravel()
                plots.speed_traces(v_hat, values, h, ref, plots_dir / f"traces_{ref}_{h}s.png")
    if plots_dir is not None:
        for ref, errs in errors.items():
            plots.error_cdfs(errs, ref, plots_dir / f"error_cdf_{ref}.png")
    return out


SPEED_BANDS = (0.0, 5.0, 15.0, 25.0)  # m/s: lower edges, as sql/stats_split_hours.sql
BREAKDOWN_KEY = "breakdown"


def _groups(w: Windows, device_class: dict[str, str] | None) -> dict[str, np.ndarray]:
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
    if device_class and w.trajectory is not None:
        classes = np.asarray([device_class.get(t, "unknown") for t in w.trajectory])
        for c in sorted(set(classes)):
            out[f"device_class={c}"] = classes == c
    return out


def true_pose_integration(w: Windows, clamp: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The reference of plain integration after the *true* phone-to-vehicle rotation:
    ``dv_k = (R_v_p I_k) . [0, 1, 0]``, no noise model, gravity leaks (grade, body pitch)
    left in. Returns the speeds ``(M, H)`` and which windows had a known pose ``(N,)``."""
    from pipeline.rotations import quat_to_matrix

    known = (
        np.isfinite(w.pose).all(axis=(1, 2))
        if w.pose.shape[-1] == 3
        else np.zeros(len(w.v0), dtype=bool)
    )
    q_vec = w.pose[known]
    q_w = np.sqrt(np.clip(1.0 - (q_vec**2).sum(-1, keepdims=True), 0.0, 1.0))
    R = quat_to_matrix(np.concatenate([q_w, q_vec], axis=-1))  # (M, H, 3, 3)
    dv = np.einsum("mhj,mhj->mh", R[..., 1, :], w.features[known][..., 36:39])
    v = w.v0[known].astype(np.float64).copy()
    out = np.empty(dv.shape)
    for k in range(dv.shape[1]):
        v = v + dv[:, k]
        if clamp:
            v = np.clip(v, 0.0, MAX_SPEED)
        out[:, k] = v
    return out, known


def evaluate_reference(
    shards: Shards, trajectories: list[str], clamp: bool = True
) -> dict[str, dict[str, float]]:
    """:func:`true_pose_integration` scored like a model, where the pose is known."""
    out: dict[str, dict[str, float]] = {"gnss": {}, "truth": {}}
    for h in HORIZONS:
        w = outage_windows(shards, trajectories, h)
        if len(w.v0):
            _score_reference(w, h, clamp, out)
    return out


def _score_reference(w: Windows, horizon: int, clamp: bool, out: dict) -> None:
    v_hat, known = true_pose_integration(w, clamp)
    if known.any():
        out["gnss"].update(metrics(v_hat, w.gnss[known], horizon))
        out["truth"].update(metrics(v_hat, w.truth[known], horizon))


def model_predictor(model: torch.nn.Module) -> Predictor:
    model.eval()
    return lambda features, v_r, raw=None: model(features, v_r, raw)["dv"]


REFERENCE_KEY = "reference_true_pose"


def result_columns(results: dict) -> list[tuple[str, str, dict[str, float]]]:
    """``(column label, metric prefix, metrics)`` for the model and, when present, the
    true-pose integration reference, each against GNSS and truth (non-empty only)."""
    cols = [
        (f"model vs {ref}", ref, ms)
        for ref, ms in results.items()
        if ref not in (REFERENCE_KEY, BREAKDOWN_KEY) and ms
    ]
    for ref, ms in results.get(REFERENCE_KEY, {}).items():
        if ms:
            cols.append((f"true pose vs {ref}", f"true_pose_{ref}", ms))
    return cols
