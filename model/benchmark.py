"""The paper's comparison tables from one run: baselines, network variants, ablations and
the generalization study (paper, section 7), each entry trained and evaluated by the same
harness (model.runs) on the same split.

Tables (``SUITES``):

* ``accuracy``: the physics baseline, VeTorch, DeepTrack, DeepVIP, AI-IMU and DVSE, and
  each baseline again in DVSE's pre-outage calibrated frame (``deeptrack[calibrated]``
  ...: model.train.TrainConfig.calibrated), so the table separates what the networks buy
  from what the calibration buys;
* ``networks``: the noise network's sequence core as GRU, LSTM (one layer, 128 units),
  TCN (128 kernels, receptive field 10) and attention (4 heads, width 64), with parameter
  count, ONNX size, peak memory and per-window latency (ONNX Runtime, one CPU thread);
* ``ablations``: DVSE without the noise network, without MTN, with the paper's loss
  matching (which the calibrated DVSE leaves out: model.losses), without the hold (the
  integration reported as it is, not weighed against holding: model.uncertainty),
  without both networks (the pre-outage calibration alone, nothing learned), with a
  calibration that takes GNSS as on time (no delay fit), weighs every context second's
  offset alike (no recent offset) or both (the calibration before 2026-12-15), and without
  the calibration: the paper's DVSE on the phone's axes, with and without its random
  rotation augmentation (which a calibrated frame makes moot: calibrating rotated inputs
  finds the same frame);
* ``generalization``: DVSE and DeepTrack on the traditional split against the trajectory
  split, and DVSE on the device-grouped split;
* ``mix``: DVSE trained on the simulated fleet plus the lake's real labelled drives
  (model.train.REAL_REPEAT), against DVSE on the simulator only, DVSE whose epoch the
  real validation drives weigh in selecting (``real_selected``) and DVSE trained on the
  simulator then finetuned on the real drives alone, scored on the real columns above all
  (docs/datasets.md).

Each entry trains with ``seeds`` training seeds and every run is evaluated on each data
block (``BLOCKS``) the lake has: the simulated drives of the test split of its split kind,
the real drives of its validation split (what model selection read) and of its test split,
the evaluation-only KITTI drives, the evaluation-only real phone recordings (vehicle-frame
drives in a seeded random phone pose). Every
evaluation scores ``constant_speed`` and the true-pose integration on the same windows
(model.evaluate); model.report turns the outcomes into tables and findings.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from pipeline.constants import SUITES

PAPER_RNN = {"gru_hidden": [128]}  # the network table: one layer, 128 hidden units
AIIMU_DEFAULT_WINDOWS = 20000  # the share's base when the benchmark sets no cap


@dataclass(frozen=True)
class Entry:
    name: str
    suite: str
    overrides: dict = field(default_factory=dict)
    split: str = "trajectory"
    window_share: float = 1.0  # of the training windows; AI-IMU's filter is ~50x dearer
    seeded: bool = True  # False: nothing is learned, one run says it all (physics)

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
    Entry("physics", "accuracy", {"arch": "physics"}, seeded=False),
    Entry("vetorch", "accuracy", {"arch": "vetorch"}),
    Entry("deeptrack", "accuracy", {"arch": "deeptrack"}),
    Entry("deepvip", "accuracy", {"arch": "deepvip"}),
    Entry("aiimu", "accuracy", {"arch": "aiimu"}, window_share=0.25),
    Entry("dvse", "accuracy"),
    # the same baselines in DVSE's pre-outage calibrated frame: what the calibration buys
    Entry("physics[calibrated]", "accuracy", {"arch": "physics", "calibrated": True}, seeded=False),
    Entry("vetorch[calibrated]", "accuracy", {"arch": "vetorch", "calibrated": True}),
    Entry("deeptrack[calibrated]", "accuracy", {"arch": "deeptrack", "calibrated": True}),
    Entry("deepvip[calibrated]", "accuracy", {"arch": "deepvip", "calibrated": True}),
    Entry(
        "aiimu[calibrated]", "accuracy", {"arch": "aiimu", "calibrated": True}, window_share=0.25
    ),
    Entry("gru", "networks", {"model": {"noise": {"kind": "gru", **PAPER_RNN}}}),
    Entry("lstm", "networks", {"model": {"noise": {"kind": "lstm", **PAPER_RNN}}}),
    Entry("tcn", "networks", {"model": {"noise": {"kind": "tcn"}}}),
    Entry("attention", "networks", {"model": {"noise": {"kind": "attention"}}}),
    Entry("dvse", "ablations"),
    Entry("no_noise", "ablations", {"model": {"use_noise": False}}),
    Entry("no_mtn", "ablations", {"model": {"use_mtn": False}}),
    # the calibrated DVSE does not match the GNSS delay in its loss (model.losses): the
    # paper's matching is the ablation
    Entry("matching", "ablations", {"loss": {"matching": True}}),
    Entry("no_turns", "ablations", {"model": {"turns": {"use": False}}}),
    # the same training (the spread never moves the estimate), reported as integrated
    Entry("no_hold", "ablations", {"model": {"hold": {"use": False}}}),
    Entry(
        "calibration_only",
        "ablations",
        {"model": {"use_noise": False, "use_mtn": False}},
        seeded=False,
    ),
    Entry("gnss_on_time", "ablations", {"model": {"gnss_delay": False}}),
    Entry("flat_offset", "ablations", {"model": {"recent_offset": False}}),
    Entry(
        "gnss_on_time_flat_offset",
        "ablations",
        {"model": {"gnss_delay": False, "recent_offset": False}},
    ),
    Entry("uncalibrated", "ablations", {"model": {"calibrate": False}}),
    Entry(
        "uncalibrated_no_augment", "ablations", {"model": {"calibrate": False}, "augment": False}
    ),
    Entry("dvse", "generalization"),
    Entry("deeptrack", "generalization", {"arch": "deeptrack"}),
    Entry("dvse@traditional", "generalization", split="traditional"),
    Entry("deeptrack@traditional", "generalization", {"arch": "deeptrack"}, "traditional"),
    Entry("dvse@device", "generalization", split="device"),
    Entry("dvse", "mix"),
    Entry("sim_only", "mix", {"real_repeat": 0}),
    # trained as DVSE, the epoch kept by the real validation drives' loss weighed half
    Entry("real_selected", "mix", {"real_val_weight": 0.5}),
    # the simulator, then the real training drives alone (model.train.FinetuneConfig)
    Entry("finetune", "mix", {"real_repeat": 0, "finetune": {}}),
)


@dataclass(frozen=True)
class DataBlock:
    """Data a run is evaluated on: a selection (model.runs.selected_trajectories)
    and, for vehicle-frame sources, a seeded random phone placement."""

    name: str
    selection: str
    placement_seed: int | None = None
    label: str = ""

    @property
    def of_split(self) -> bool:
        """Whether it reads a run's split (``test``, ``val``), whose drives each run's
        own split decides, rather than data that no split holds."""
        return bool({"test", "val"} & {f.strip() for f in self.selection.split(",")})

    def placement(self, lake, trajectories: list[str]):
        """The phone placement (model.placement.Placement) its evaluation applies to
        ``trajectories`` (model.runs.placement_of); None for a block without a seed."""
        from model.runs import placement_of

        if self.placement_seed is None:
            return None
        return placement_of(lake, trajectories, self.placement_seed)


BLOCKS: tuple[DataBlock, ...] = (
    DataBlock("test_split", "test,simulated", None, "test split, simulated drives"),
    DataBlock("real_val", "val,real", 1, "validation split, real drives (model selection)"),
    DataBlock("real_test", "test,real", 1, "test split, real drives"),
    DataBlock("kitti", "evaluation,format=kitti", 1, "KITTI, random phone pose (seed 1)"),
    DataBlock("phone", "evaluation,frame=phone", None, "real phone recordings"),
)
BLOCK = {b.name: b for b in BLOCKS}


class BenchmarkConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    suites: tuple[str, ...] = Field(SUITES, description="which tables to build")
    entries: tuple[str, ...] | None = Field(
        None, description="only these entries of those tables (None: every entry)"
    )
    epochs: int = Field(30, ge=1)
    max_train_windows: int | None = Field(
        None, ge=1, description="seeded subsample of each split's training windows"
    )
    seed: int = Field(0, ge=0, description="first training seed of every entry")
    seeds: int = Field(3, ge=1, description="training seeds per entry: seed, seed + 1, ...")
    split_seed: int = Field(0, ge=0)

    @classmethod
    def quick(cls, **kw) -> BenchmarkConfig:
        """Every table, small: a few epochs on a few thousand windows, one seed."""
        return cls(**{"epochs": 3, "max_train_windows": 3000, "seeds": 1, **kw})


def selected(cfg: BenchmarkConfig) -> list[Entry]:
    unknown = set(cfg.suites) - set(SUITES)
    if unknown:
        raise ValueError(f"unknown suites {sorted(unknown)}; expected some of {list(SUITES)}")
    chosen = [e for e in ENTRIES if e.suite in cfg.suites]
    if cfg.entries is not None:
        offered = {e.name for e in chosen}
        missing = [n for n in cfg.entries if n not in offered]
        if missing:
            raise ValueError(
                f"entries {missing} are not in the tables {list(cfg.suites)}; "
                f"those hold {sorted(offered)}"
            )
        chosen = [e for e in chosen if e.name in cfg.entries]
    return chosen


def train_config(entry: Entry, cfg: BenchmarkConfig, seed: int | None = None):
    from model.train import TrainConfig

    seed = cfg.seed if seed is None else seed
    return TrainConfig.layered({"epochs": cfg.epochs, "seed": seed}, entry.overrides)


def seeds(entry: Entry, cfg: BenchmarkConfig) -> list[int]:
    return list(range(cfg.seed, cfg.seed + (cfg.seeds if entry.seeded else 1)))


@dataclass
class Scored:
    """One run evaluated on one data block: the results (model.evaluate) and the
    per-window errors (``model.evaluate.WINDOW_COLUMNS``), for paired comparisons."""

    results: dict
    windows: dict[str, list]


@dataclass
class SeedRun:
    seed: int
    run_id: str
    blocks: dict[str, Scored | str]  # a str says why the block has no numbers
    deployment: Deployment | None = None
    kept: dict = field(default_factory=dict)  # the kept epoch's metrics (kept_epoch)


@dataclass(frozen=True)
class Deployment:
    """What the network table says of an exported model (ONNX Runtime on the CPU)."""

    parameters: int
    file_bytes: int
    peak_memory_mb: float | None  # None where it could not be measured
    latency_ms_per_window: float


@dataclass
class Outcome:
    entry: Entry
    runs: list[SeedRun] = field(default_factory=list)
    skipped: str | None = None  # why the entry has no numbers (e.g. an empty split)

    def scored(self, block: str) -> list[Scored]:
        return [r.blocks[block] for r in self.runs if isinstance(r.blocks.get(block), Scored)]


def runs_of(workdir: Path, which: str) -> list[Path]:
    """Run folders of ``workdir/runs`` (finished: with a config), oldest first: every run
    of the model ``which`` as results call it (``dvse``, ``dvse[no_mtn]``), else those
    whose id starts with one of the comma-separated prefixes of ``which``."""
    runs = sorted(d for d in (workdir / "runs").iterdir() if (d / "config.json").exists())
    by_model = [d for d in runs if json.loads((d / "config.json").read_text())["model"] == which]
    if by_model:
        return by_model
    picked = [d for d in runs if any(d.name.startswith(p) for p in which.split(","))]
    if not picked:
        raise LookupError(f"{workdir}/runs: no run of model {which!r} and none starting so")
    return picked


def seed_run_from(run_dir, lake) -> SeedRun:
    """A finished run's evaluations on every data block, read back from its folder
    (model.runs.RunPaths) and its per-window errors from the lake, for tables from
    runs of earlier benchmarks or trainings."""
    from model.runs import RunPaths, kept_epoch, selection_label, window_errors

    paths = RunPaths(run_dir)
    meta = json.loads(paths.config.read_text())
    blocks: dict[str, Scored | str] = {}
    for b in BLOCKS:
        sel = selection_label(b.selection, b.placement_seed)
        if paths.results(sel).exists():
            results = json.loads(paths.results(sel).read_text())
            blocks[b.name] = Scored(results, window_errors(lake, paths.root.name, sel))
        else:
            blocks[b.name] = "not evaluated on this block"
    return SeedRun(meta["train"]["seed"], paths.root.name, blocks, kept=kept_epoch(run_dir))


# (entry, TrainConfig, digest) -> SeedRun
Runner = Callable[[Entry, object, str], SeedRun]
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
    """Train and evaluate every selected entry with each of its seeds (``dvse`` appears
    in three tables and trains once per seed); ``digest_for(kind)`` gives the stored split
    of each kind, ``runner`` trains and evaluates one seed. An entry the data cannot
    support (a split with no validation windows) is reported as skipped, with the reason,
    and the others go on."""
    from pipeline.errors import DvseError

    keyed: dict[tuple, Entry] = {}
    for e in selected(cfg):
        keyed.setdefault(e.training, e)
    done: dict[tuple, Outcome] = {key: Outcome(e) for key, e in keyed.items()}
    jobs, job_keys = [], []
    for key, e in keyed.items():
        try:
            digest = digest_for(e.split)
        except DvseError as exc:
            done[key].skipped = str(exc)
            continue
        for seed in seeds(e, cfg):
            jobs.append((e, train_config(e, cfg, seed), digest))
            job_keys.append(key)
    for key, res in zip(job_keys, execute(runner, jobs), strict=True):
        if isinstance(res, Exception):
            done[key].skipped = done[key].skipped or str(res)
        else:
            done[key].runs.append(res)
    out = []
    for e in selected(cfg):
        o = done[e.training]
        skipped = o.skipped if not o.runs else None
        out.append(Outcome(e, o.runs, skipped))
    return out
