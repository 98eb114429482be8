"""The paper's comparison tables from one run: baselines, network variants, ablations and
the generalization study (paper, section 7), each entry trained and evaluated by the same
harness (model.experiment) on the same split.

Tables (``SUITES``):

* ``accuracy``: the physics baseline, VeTorch, DeepTrack, DeepVIP, AI-IMU and DVSE;
* ``networks``: the noise network's sequence core as GRU, LSTM (one layer, 128 units),
  TCN (128 kernels, receptive field 10) and attention (4 heads, width 64), with parameter
  count, ONNX size, peak memory and per-window latency (ONNX Runtime, one CPU thread);
* ``ablations``: DVSE without the noise network, without MTN, without augmentation,
  without loss matching;
* ``generalization``: DVSE and DeepTrack on the traditional split against the trajectory
  split, and DVSE on the device-grouped split.

"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field

from pydantic import BaseModel, ConfigDict, Field

SUITES = ("accuracy", "networks", "ablations", "generalization")
PAPER_RNN = {"gru_hidden": [128]}  # the network table: one layer, 128 hidden units
AIIMU_DEFAULT_WINDOWS = 20000  # the share's base when the benchmark sets no cap


@dataclass(frozen=True)
class Entry:
    name: str
    suite: str
    overrides: dict = field(default_factory=dict)
    split: str = "trajectory"
    window_share: float = 1.0  # of the training windows; AI-IMU's filter is ~50x dearer

    @property
    def training(self) -> tuple[str, str]:
        """What makes two entries the same training (``dvse`` shows in three tables)."""
        return json.dumps(self.overrides, sort_keys=True), self.split

    def max_train_windows(self, cfg: BenchmarkConfig) -> int | None:
        """This entry's cap on training windows: the benchmark's, times its share."""
        if self.window_share >= 1.0:
            return cfg.max_train_windows
        base = cfg.max_train_windows or AIIMU_DEFAULT_WINDOWS
        return max(1, int(base * self.window_share))


ENTRIES: tuple[Entry, ...] = (
    Entry("physics", "accuracy", {"arch": "physics"}),
    Entry("vetorch", "accuracy", {"arch": "vetorch"}),
    Entry("deeptrack", "accuracy", {"arch": "deeptrack"}),
    Entry("deepvip", "accuracy", {"arch": "deepvip"}),
    Entry("aiimu", "accuracy", {"arch": "aiimu"}, window_share=0.25),
    Entry("dvse", "accuracy"),
    Entry("gru", "networks", {"model": {"noise": {"kind": "gru", **PAPER_RNN}}}),
    Entry("lstm", "networks", {"model": {"noise": {"kind": "lstm", **PAPER_RNN}}}),
    Entry("tcn", "networks", {"model": {"noise": {"kind": "tcn"}}}),
    Entry("attention", "networks", {"model": {"noise": {"kind": "attention"}}}),
    Entry("dvse", "ablations"),
    Entry("no_noise", "ablations", {"model": {"use_noise": False}}),
    Entry("no_mtn", "ablations", {"model": {"use_mtn": False}}),
    Entry("no_augment", "ablations", {"augment": False}),
    Entry("no_matching", "ablations", {"loss": {"matching": False}}),
    Entry("dvse", "generalization"),
    Entry("deeptrack", "generalization", {"arch": "deeptrack"}),
    Entry("dvse@traditional", "generalization", split="traditional"),
    Entry("deeptrack@traditional", "generalization", {"arch": "deeptrack"}, "traditional"),
    Entry("dvse@device", "generalization", split="device"),
)


class BenchmarkConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    suites: tuple[str, ...] = Field(SUITES, description="which tables to build")
    epochs: int = Field(30, ge=1)
    max_train_windows: int | None = Field(
        None, ge=1, description="seeded subsample of each split's training windows"
    )
    seed: int = Field(0, ge=0, description="training seed of every entry")
    split_seed: int = Field(0, ge=0)

    @classmethod
    def quick(cls, **kw) -> BenchmarkConfig:
        """Every table, small: a few epochs on a few thousand windows (2 cores, minutes)."""
        return cls(**{"epochs": 3, "max_train_windows": 3000, **kw})


def selected(cfg: BenchmarkConfig) -> list[Entry]:
    unknown = set(cfg.suites) - set(SUITES)
    if unknown:
        raise ValueError(f"unknown suites {sorted(unknown)}; expected some of {list(SUITES)}")
    return [e for e in ENTRIES if e.suite in cfg.suites]


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


def train_config(entry: Entry, cfg: BenchmarkConfig):
    from model.train import TrainConfig

    return TrainConfig(**_merge({"epochs": cfg.epochs, "seed": cfg.seed}, entry.overrides))


@dataclass
class Outcome:
    entry: Entry
    run_id: str
    results: dict
    deployment: dict | None = None
    skipped: str | None = None  # why the entry has no numbers (e.g. an empty split)


# (entry, TrainConfig, digest) -> (run id, results, deployment or None)
Runner = Callable[[Entry, object, str], tuple[str, dict, dict | None]]
# (runner, jobs) -> one result per job, or the DvseError that stopped it; sequential by
# default, a Prefect flow fans the jobs out as parallel tasks
Executor = Callable[[Runner, list[tuple]], list]


def sequential(runner: Runner, jobs: list[tuple]) -> list:
    from pipeline.errors import DvseError

    out = []
    for job in jobs:
        try:
            out.append(runner(*job))
        except DvseError as exc:
            out.append(exc)
    return out


def run(
    cfg: BenchmarkConfig,
    digest_for: Callable[[str], str],
    runner: Runner,
    execute: Executor = sequential,
) -> list[Outcome]:
    """Train and evaluate every selected entry once (``dvse`` appears in three tables and
    trains once); ``digest_for(kind)`` gives the stored split of each kind, ``runner``
    trains, evaluates (and for the network table exports). An entry the data cannot
    support (a split with no validation windows) is reported as skipped, with the reason,
    and the others go on."""
    from pipeline.errors import DvseError

    keyed: dict[tuple, Entry] = {}
    for e in selected(cfg):
        keyed.setdefault(e.training, e)
    done: dict[tuple, Outcome] = {}
    jobs, job_keys = [], []
    for key, e in keyed.items():
        try:
            jobs.append((e, train_config(e, cfg), digest_for(e.split)))
            job_keys.append(key)
        except DvseError as exc:
            done[key] = Outcome(e, "", {}, None, skipped=str(exc))
    for key, res in zip(job_keys, execute(runner, jobs), strict=True):
        if isinstance(res, Exception):
            done[key] = Outcome(keyed[key], "", {}, None, skipped=str(res))
        else:
            done[key] = Outcome(keyed[key], *res)
    out = []
    for e in selected(cfg):
        o = done[e.training]
        out.append(Outcome(e, o.run_id, o.results, o.deployment, o.skipped))
    return out


METRICS = ("vel_mae", "vel_p80", "dist_mae", "dist_p80")


def markdown(outcomes: list[Outcome], reference: str = "gnss") -> str:
    """One Markdown table per suite, metrics against ``reference``."""
    parts = []
    for suite in SUITES:
        rows = [o for o in outcomes if o.entry.suite == suite]
        if not rows:
            continue
        cols = [f"{m}_{h}s" for h in (30, 60) for m in METRICS]
        extra = (
            ["parameters", "onnx_kb", "peak_mem_mb", "latency_ms"] if suite == "networks" else []
        )
        parts += [
            f"### {suite} (against {reference}, test split of each entry's split kind)",
            "",
            "| model | split | " + " | ".join(cols + extra) + " |",
            "|---|---|" + "---|" * (len(cols) + len(extra)),
        ]
        for o in rows:
            if o.skipped:
                parts.append(f"| {o.entry.name} | {o.entry.split} | skipped: {o.skipped} |")
                continue
            ms = o.results.get(reference, {})
            cells = [f"{ms[c]:.2f}" if c in ms else "n/a" for c in cols]
            if extra:
                d = o.deployment or {}
                cells += [
                    f"{d.get('parameters', float('nan')):.0f}",
                    f"{d.get('file_bytes', float('nan')) / 1024:.1f}",
                    f"{d.get('peak_memory_mb', float('nan')):.1f}",
                    f"{d.get('latency_ms_per_window', float('nan')):.3f}",
                ]
            parts.append(f"| {o.entry.name} | {o.entry.split} | " + " | ".join(cells) + " |")
        parts.append("")
    return "\n".join(parts)


def findings(outcomes: list[Outcome], metric: str = "vel_mae_60s") -> list[str]:
    """The paper's orderings, measured: does DVSE beat each baseline, is each ablation
    worse than full DVSE (on ``metric`` against GNSS)."""
    by = {(o.entry.suite, o.entry.name): o.results.get("gnss", {}).get(metric) for o in outcomes}
    lines = []
    dvse = by.get(("accuracy", "dvse")) or by.get(("ablations", "dvse"))
    if dvse is None:
        return lines
    for (suite, name), v in by.items():
        if v is None or name == "dvse":
            continue
        if suite == "accuracy":
            verdict = "beats" if dvse < v else "does NOT beat"
            lines.append(f"DVSE ({dvse:.2f}) {verdict} {name} ({v:.2f}) on {metric}")
        if suite == "ablations":
            verdict = "worse" if v > dvse else "NOT worse"
            lines.append(f"{name} ({v:.2f}) is {verdict} than full DVSE ({dvse:.2f})")
    return lines
