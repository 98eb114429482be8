"""Evaluation plots: speed traces of the worst and median windows, and error CDFs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.constants import CONSTANT, TRUE_POSE


def _plt():
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    return plt


def speed_traces(
    w,
    est: dict[str, np.ndarray],
    ref: np.ndarray,
    ok: np.ndarray,
    name: str,
    label: str,
    path: Path,
) -> Path | None:
    """The median and the worst window of the model (by distance error at the window end):
    the context (GNSS known: ``label`` speed before 0) and the outage, the model's
    estimate, ``constant_speed`` and, where known, the true-pose integration."""
    if not ok.any():
        return None
    v_hat = est[name]
    dist = np.abs(v_hat.sum(axis=1) - np.nan_to_num(ref).sum(axis=1))
    idx = np.flatnonzero(ok)
    order = idx[np.argsort(dist[idx])]
    picks = {"median": order[len(order) // 2], "worst": order[-1]}
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
    h = w.horizon
    t = np.arange(1, h + 1)
    for ax, (which, i) in zip(axes, picks.items(), strict=True):
        c = int(w.context[i])
        ax.axvspan(0, h, color="0.92", lw=0)
        ax.plot(np.arange(-c, 1), w.speeds[i], color="tab:green", lw=1.2)
        ax.plot(t, ref[i], label=f"{label} (scored)", color="tab:green", ls="--")
        ax.plot(t, est[CONSTANT][i], label="constant speed", color="tab:gray")
        if np.isfinite(est[TRUE_POSE][i]).all():
            ax.plot(t, est[TRUE_POSE][i], label="true pose", color="tab:orange", lw=0.9)
        ax.plot(np.r_[0, t], np.r_[w.v0[i], v_hat[i]], label=name, color="tab:blue", lw=1.6)
        ax.set_title(f"{which} window: distance error {dist[i]:.0f} m", fontsize=10)
        ax.set_xlabel("seconds since GNSS lost (shaded: the outage; before 0: context)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("speed (m/s)")
    axes[0].legend(fontsize=8)
    fig.subplots_adjust(
        left=0.05, right=0.99, bottom=0.13, top=0.91, wspace=0.04
    )  # not tight_layout: a draw less
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def error_cdfs(errors: dict[int, dict[str, np.ndarray]], label: str, path: Path) -> Path | None:
    """CDF of |v_hat - v| over all seconds: one colour per horizon, solid for the model,
    dashed for ``constant_speed``."""
    if not errors:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4))
    colours = ("tab:blue", "tab:red", "tab:purple")
    for colour, (h, by_estimator) in zip(colours, sorted(errors.items()), strict=False):
        for e, err in by_estimator.items():
            if e == TRUE_POSE:
                continue
            err = np.sort(err[np.isfinite(err)])
            if err.size:
                style = "--" if e == CONSTANT else "-"
                ax.plot(
                    err,
                    np.arange(1, err.size + 1) / err.size,
                    style,
                    color=colour,
                    label=f"{e}, {h} s outage",
                )
    ax.axhline(0.8, color="grey", lw=0.8, ls=":")
    ax.set_xlabel(f"|speed error| vs {label} (m/s)")
    ax.set_ylabel("fraction of seconds")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.subplots_adjust(
        left=0.1, right=0.98, bottom=0.12, top=0.97
    )  # not tight_layout: a draw less
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def metric_bars(data: dict, title: str, path: Path) -> Path | None:
    """One panel per data block: each entry's mean (bar) and standard deviation over
    training seeds (whisker), ``constant_speed`` on the same windows as a dashed line
    (model.report.bars gives ``{block: {"entries": {name: (mean, std)}, "floor": v}}``)."""
    if not data:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, len(data), figsize=(4.5 * len(data), 3.8), squeeze=False)
    for ax, (block, d) in zip(axes[0], data.items(), strict=True):
        names = list(d["entries"])
        means = [d["entries"][n][0] for n in names]
        stds = [d["entries"][n][1] for n in names]
        ax.bar(range(len(names)), means, yerr=stds, capsize=3, color="tab:blue")
        if d["floor"] is not None:
            ax.axhline(d["floor"], color="tab:gray", ls="--", lw=1.2, label="constant speed")
            ax.legend(fontsize=8)
        ax.set_xticks(range(len(names)), names, rotation=35, ha="right", fontsize=8)
        ax.set_title(block, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
