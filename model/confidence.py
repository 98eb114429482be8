"""95 % bootstrap intervals over drives.

Windows of one drive are not independent (one phone, one pose, one road; a drive cut into
several trajectories at an outage or a handling event is still one drive), so the unit
resampled is the drive (the upload): a replicate draws as many drives as there are, with
replacement, and recomputes a metric from their windows. Every estimator scored on the
same windows uses the same draws, so differences and ratios (the skill against
``constant_speed``, "A beats B") get paired intervals. Seeded: the same windows give the
same intervals.
"""

from __future__ import annotations

import numpy as np

N_REPLICATES = 1000
SEED = 0
LEVEL = 95.0
MIN_UNITS = 2  # fewer drives: no interval (NaN), rather than a point posing as one


class DriveBootstrap:
    """Draws over the drives of a set of windows (``unit``: the drive of each window)."""

    def __init__(self, unit: np.ndarray, n: int = N_REPLICATES, seed: int = SEED) -> None:
        self.ids, self.inverse = np.unique(np.asarray(unit, dtype=str), return_inverse=True)
        t = len(self.ids)
        rng = np.random.default_rng(seed)
        self.counts = rng.multinomial(t, np.full(t, 1.0 / t), size=n) if t else np.zeros((n, 0))

    def sums(self, values: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Per-drive sums ``(D,)`` of per-window ``values`` over the ``mask``ed windows."""
        w = np.where(mask, np.asarray(values, dtype=np.float64), 0.0)
        return np.bincount(self.inverse, weights=w, minlength=len(self.ids))

    def ratio(self, num: np.ndarray, den: np.ndarray, mask: np.ndarray) -> tuple[float, np.ndarray]:
        """``sum(num) / sum(den)`` over the masked windows, and its replicates ``(n,)``
        (NaN where a replicate drew none of them; all NaN with fewer than
        :data:`MIN_UNITS` drives)."""
        s, c = self.sums(num, mask), self.sums(den, mask)
        with np.errstate(invalid="ignore", divide="ignore"):
            point = float(s.sum() / c.sum())
            if ((c > 0).sum()) < MIN_UNITS:  # one drive says nothing of the spread
                return point, np.full(len(self.counts), np.nan)
            return point, (self.counts @ s) / (self.counts @ c)


def interval(replicates: np.ndarray) -> tuple[float, float]:
    """The central 95 % of the replicates (NaN, NaN where none is finite)."""
    r = np.asarray(replicates, dtype=np.float64)
    r = r[np.isfinite(r)]
    if not r.size:
        return float("nan"), float("nan")
    lo, hi = np.percentile(r, [(100 - LEVEL) / 2, 100 - (100 - LEVEL) / 2])
    return float(lo), float(hi)


def seed_mean_replicates(per_seed: list[np.ndarray], seed: int = SEED) -> np.ndarray:
    """Replicates of the mean over training seeds: per replicate the seeds are drawn with
    replacement too (a hierarchical bootstrap), so seed-to-seed spread widens the
    interval. ``per_seed``: one replicate array per seed, over the same draws."""
    reps = np.stack([np.asarray(r, dtype=np.float64) for r in per_seed])  # (K, n)
    k, n = reps.shape
    pick = np.random.default_rng(seed + 1).integers(0, k, size=(n, k))
    return reps[pick, np.arange(n)[:, None]].mean(axis=1)
