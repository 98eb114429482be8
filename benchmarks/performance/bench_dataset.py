"""Dataset building: vectorised per-second features against a naive pandas baseline.

    python benchmarks/performance/bench_dataset.py            # 1 h of 50 Hz seconds
    python benchmarks/performance/bench_dataset.py --quick

Features: ``model.features.per_second`` against ``DataFrame.groupby(second).apply`` with
``scipy.stats`` on the same resampled samples, in the same run (target: >= 20x faster).
Split assignment as the lake grows: ``benchmarks/performance/bench_lake.py``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from model.features import per_second
from pipeline.constants import GRAVITY


def naive_features(raw: np.ndarray):
    import pandas as pd
    from scipy import stats

    n, rate, _ = raw.shape
    df = pd.DataFrame(raw.reshape(n * rate, 6), columns=[f"c{i}" for i in range(6)])
    df["second"] = np.repeat(np.arange(n), rate)

    def one(g):
        out = []
        for sensor in (("c0", "c1", "c2"), ("c3", "c4", "c5")):
            v = g[list(sensor)].to_numpy()
            out += list(np.std(v, axis=0)) + list(v.max(axis=0)) + list(v.min(axis=0))
            out += list(np.sqrt(np.mean(v**2, axis=0)))
            out += list(stats.skew(v, axis=0)) + list(stats.kurtosis(v, axis=0))
        out += list(g[["c0", "c1", "c2"]].to_numpy().mean(axis=0))
        return pd.Series(out)

    return df.groupby("second").apply(one, include_groups=False).to_numpy()


def bench_features(seconds: int) -> None:
    rng = np.random.default_rng(0)
    raw = rng.normal(0, 1, (seconds, 50, 6)) + np.array([0, 0, GRAVITY, 0, 0, 0])
    t0 = time.perf_counter()
    fast = per_second(raw)
    t_fast = time.perf_counter() - t0
    t0 = time.perf_counter()
    slow = naive_features(raw)
    t_slow = time.perf_counter() - t0
    diff = np.abs(fast - slow).max()
    print(f"\nPer-second features, {seconds} s at 50 Hz\n")
    print("| implementation | wall s | seconds/s | speed-up |")
    print("|---|---|---|---|")
    print(f"| pandas groupby.apply + scipy.stats | {t_slow:.2f} | {seconds / t_slow:,.0f} | 1x |")
    print(
        f"| model.features (NumPy, vectorised) | {t_fast:.3f} | {seconds / t_fast:,.0f} | "
        f"{t_slow / t_fast:.0f}x |"
    )
    print(
        f"\nmax |difference| {diff:.1e} (float32 output); target >= 20x: "
        f"{'met' if t_slow / t_fast >= 20 else 'NOT met'}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    bench_features(600 if args.quick else 3600)


if __name__ == "__main__":
    main()
