"""Evaluation plots: speed traces of the worst and median windows, and error CDFs."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    return plt


def speed_traces(
    v_hat: np.ndarray, ref: np.ndarray, horizon: int, label: str, path: Path
) -> Path | None:
    """The worst and the median window by distance error at the window end."""
    ok = np.isfinite(ref).all(axis=1)
    if not ok.any():
        return None
    v_hat, ref = v_hat[ok], ref[ok]
    dist = np.abs(v_hat.sum(axis=1) - ref.sum(axis=1))
    order = np.argsort(dist)
    picks = {"median": order[len(order) // 2], "worst": order[-1]}
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharey=True)
    t = np.arange(1, horizon + 1)
    for ax, (name, i) in zip(axes, picks.items(), strict=True):
        ax.plot(t, ref[i], label=label, color="tab:green")
        ax.plot(t, v_hat[i], label="estimate (no GNSS)", color="tab:blue")
        ax.set_title(f"{name} window: distance error {dist[i]:.0f} m")
        ax.set_xlabel("seconds since GNSS lost")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("speed (m/s)")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def error_cdfs(errors: dict[int, np.ndarray], label: str, path: Path) -> Path | None:
    """CDF of |v_hat - v| over all seconds, one curve per horizon."""
    if not errors:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    for h, e in sorted(errors.items()):
        e = np.sort(e[np.isfinite(e)])
        if e.size:
            ax.plot(e, np.arange(1, e.size + 1) / e.size, label=f"{h} s outage")
    ax.axhline(0.8, color="grey", lw=0.8, ls="--")
    ax.set_xlabel(f"|speed error| vs {label} (m/s)")
    ax.set_ylabel("fraction of seconds")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def metric_bars(values: dict[str, dict[str, float]], title: str, path: Path) -> Path:
    """Grouped bars: one group per metric, one bar per model (``{model: {metric: v}}``)."""
    plt = _plt()
    metrics = sorted({m for ms in values.values() for m in ms})
    fig, axes = plt.subplots(1, len(metrics), figsize=(4 * len(metrics), 3.5), squeeze=False)
    for ax, m in zip(axes[0], metrics, strict=True):
        names = [n for n in values if m in values[n]]
        ax.bar(range(len(names)), [values[n][m] for n in names], color="tab:blue")
        ax.set_xticks(range(len(names)), names, rotation=35, ha="right", fontsize=8)
        ax.set_title(m, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
