"""Runs: train a model on a split of the lake, evaluate it, keep everything in one folder.

    <workdir>/runs/<run_id>/config.json     the full TrainConfig, split digest, data
                           /checkpoints/    last.pt (resumable), best.pt (EMA weights);
                                            pretrain/: the first stage of a finetuned run
                           /history.json    per-epoch metrics
                           /results-<selection>.json     an evaluation (model.evaluate)
                           /plots/<selection>/           speed traces, error CDFs

The lake's ``results`` table receives every evaluation in long form, and its
``window_errors`` table every scored window, for analysts and paired comparisons.
"""

from __future__ import annotations

import datetime as dt
import json
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from model.dataset import WindowDataset
from model.evaluate import WINDOW_COLUMNS, evaluate
from model.outage import OutageProtocol
from model.placement import Placement
from model.progress import Progress
from model.shards import Shards, build
from model.train import TrainConfig, TrainResult, train
from model.zoo import build_model, model_name
from pipeline import atomic
from pipeline.constants import RATE, WINDOW_S
from pipeline.errors import BadValue, DvseError
from pipeline.lake import Lake
from pipeline.queries import sql_text


@dataclass(frozen=True)
class RunPaths:
    """The layout of one run folder: the only code that names its files."""

    root: Path

    @property
    def config(self) -> Path:
        return self.root / "config.json"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def best(self) -> Path:
        return self.checkpoints / "best.pt"

    @property
    def history(self) -> Path:
        return self.root / "history.json"

    @property
    def mlflow_link(self) -> Path:
        return self.root / "mlflow.json"

    @property
    def onnx(self) -> Path:
        return self.root / "model.onnx"

    @property
    def onnx_step(self) -> Path:
        """The streaming step (model.export_step): one second in, the state carried."""
        return self.root / "model_step.onnx"

    @property
    def export_report(self) -> Path:
        return self.root / "export.json"

    def plots(self, selection: str) -> Path:
        return self.root / "plots" / selection_slug(selection)

    def results(self, selection: str) -> Path:
        return self.root / f"results-{selection_slug(selection)}.json"

    def legacy_window_errors(self, selection: str) -> Path:
        """Where runs from before the lake's ``window_errors`` table kept their per-window
        errors (``dvse lake migrate`` imports them)."""
        return self.root / f"windows-{selection_slug(selection)}.parquet"


def foreign_digest(digest: str | None, run_digest: str) -> str | None:
    """``digest`` when it names another split than the run's own, else ``None``."""
    return digest if digest is not None and digest != run_digest else None


def selection_label(
    selection: str,
    placement_seed: int | None = None,
    foreign: str | None = None,
    protocol: OutageProtocol | None = None,
) -> str:
    """How an evaluation's data is named in the lake, MLflow and the run folder: the
    selection, ``@<digest prefix>`` on another split's test set (``foreign``, see
    :func:`foreign_digest`), the placement perturbation if any, and the outage protocol
    where it is not the default (``;context=10-120``)."""
    if foreign is not None:
        selection = f"{selection}@{foreign[:12]}"
    if placement_seed is not None:
        selection = f"{selection};placement=random:{placement_seed}"
    tag = protocol.label() if protocol is not None else ""
    return f"{selection};{tag}" if tag else selection


def new_run_id() -> str:
    return f"{dt.datetime.now(dt.UTC):%Y%m%d-%H%M%S}-{uuid.uuid4().hex[:6]}"


def resolve_run(runs_dir: Path, run: str) -> Path:
    """``latest`` or a run id (or a unique prefix of one) to its folder."""
    done = sorted(p for p in runs_dir.glob("*") if RunPaths(p).best.exists())
    if not done:
        raise DvseError(f"no trained run in {runs_dir} (run `dvse train` first)")
    if run == "latest":
        return done[-1]
    match = [p for p in done if p.name.startswith(run)]
    if len(match) != 1:
        raise BadValue(f"run {run!r}: {len(match)} runs match in {runs_dir} (expected one)")
    return match[0]


@dataclass(frozen=True)
class TrainedRun:
    """A finished training run: its folder and what it trained on."""

    run_dir: Path
    digest: str
    n_train: int
    n_train_real: int
    n_val: int  # the simulated ones where real ones are scored apart
    n_val_real: int = 0

    @property
    def name(self) -> str:
        return self.run_dir.name


def train_run(
    lake: Lake,
    shards_root: Path,
    runs_dir: Path,
    cfg: TrainConfig,
    digest: str,
    on_epoch: Callable[[dict], None] | None = None,
    run_id: str | None = None,
    max_train_windows: int | None = None,
    progress: Progress | None = None,
) -> TrainedRun:
    """Build features, train on the stored split ``digest``; returns the run.
    ``max_train_windows`` trains on a subsample (seeded by the training seed). The epoch
    mixes simulated and real windows (:func:`training_mix`); where validation holds both,
    the real windows are scored apart and weigh in model selection
    (``cfg.real_val_weight``); ``cfg.finetune`` adds a stage on the real drives alone
    (:func:`finetune`). ``progress`` (model.progress): the epochs (model.train.train),
    those of the finetuning stage as ``finetune epoch``."""
    build(lake, shards_root, RATE)
    alignment = build_model(cfg).alignment
    try:
        train_ds = WindowDataset.from_lake(
            lake, shards_root, digest, "train", alignment, placement_seed=cfg.seed
        )
        val_ds = WindowDataset.from_lake(
            lake, shards_root, digest, "val", alignment, placement_seed=cfg.seed
        )
    except LookupError as exc:
        raise DvseError(
            f"split {digest[:16]}: {exc} (a trajectory split needs at least 3 trajectories "
            "with windows: one each for train, validation and test; simulate or ingest more)"
        ) from None
    real = real_trajectories(lake)
    real_val_ds, sim_val = val_ds.where(real), val_ds.where(real, inside=False)
    if len(real_val_ds) and len(sim_val):  # both: selection weighs them (model.train)
        val_ds = sim_val
    else:  # one origin only: it is the validation
        real_val_ds = None
    pool = list(train_ds.windows)
    train_ds.windows, n_real = training_mix(real, pool, cfg, max_train_windows)
    paths = RunPaths(runs_dir / (run_id or new_run_id()))
    paths.root.mkdir(parents=True, exist_ok=True)
    facts = {
        "model": model_name(cfg),
        "train": cfg.model_dump(mode="json"),
        "dataset_digest": digest,
        "rate": RATE,
        "window_s": WINDOW_S,
        "n_train": len(train_ds),
        "n_train_real": n_real,
        "n_val": len(val_ds),
        "n_val_real": len(real_val_ds) if real_val_ds is not None else 0,
    }
    atomic.write_bytes(paths.config, json.dumps(facts, indent=2).encode())
    stage_dir = paths.checkpoints / "pretrain" if cfg.finetune else paths.checkpoints
    result = train(
        cfg,
        train_ds,
        val_ds,
        stage_dir,
        on_epoch=on_epoch,
        real_val_ds=real_val_ds,
        progress=progress,
    )
    history = result.history
    if cfg.finetune:
        history = finetune(
            real, cfg, result, train_ds, pool, val_ds, real_val_ds, paths, on_epoch, progress
        )
    atomic.write_bytes(paths.history, json.dumps(history, indent=2).encode())
    return TrainedRun(paths.root, digest, len(train_ds), n_real, len(val_ds), facts["n_val_real"])


def finetune(
    real: set[str],
    cfg: TrainConfig,
    first: TrainResult,
    train_ds: WindowDataset,
    pool: list[tuple[str, int]],
    val_ds: WindowDataset,
    real_val_ds: WindowDataset | None,
    paths: RunPaths,
    on_epoch: Callable[[dict], None] | None,
    progress: Progress | None = None,
) -> list[dict]:
    """The second stage of ``cfg.finetune``: from the first stage's best weights, the
    real training windows of ``pool`` alone, selected on the real validation windows
    (the simulated ones where there are none); its best is the run's. Returns the history
    of both stages, the second's epochs numbered on and marked ``stage`` 2."""
    f = cfg.finetune
    real_train, _ = training_mix(real, pool, cfg, real_only=True)
    if not real_train:
        raise DvseError(
            "finetune: the split has no real training windows (ingest real labelled drives "
            "without --evaluation-only, or train without finetune)"
        )
    stage = cfg.model_copy(
        update={
            "epochs": f.epochs,
            "lr": f.lr,
            "batch_size": f.batch_size,
            "patience": f.patience,
            "real_val_weight": 1.0,
            "finetune": None,
        }
    )
    offset = first.epochs_run

    def numbered(m: dict) -> dict:
        return {**m, "epoch": offset + m["epoch"], "stage": 2}  # numbers only: MLflow

    ds = train_ds.on(real_train)
    init = {k: v.detach().clone() for k, v in first.model.state_dict().items()}
    result = train(
        stage,
        ds,
        val_ds,
        paths.checkpoints,
        on_epoch=(lambda m: on_epoch(numbered(m))) if on_epoch else None,
        real_val_ds=real_val_ds,
        init=init,
        progress=(lambda s, done, n: progress(f"finetune {s}", done, n)) if progress else None,
    )
    return first.history + [numbered(m) for m in result.history]


def kept_epoch(run_dir: Path) -> dict:
    """The metrics of the epoch a run kept (least ``val_select``, else ``val_loss`` for a
    run from before it; a finetuned run keeps the best of its second stage); ``{}``
    without a history."""
    paths = RunPaths(run_dir)
    if not paths.history.exists():
        return {}
    history = json.loads(paths.history.read_text())
    last = [m for m in history if m.get("stage") == 2] or history
    return min(last, key=lambda m: m.get("val_select", m["val_loss"])) if last else {}


def real_trajectories(lake: Lake) -> set[str]:
    """The lake's real trajectories: those not made by the simulator."""
    return {t for (t,) in lake.connect().sql(sql_text("real_trajectories")).fetchall()}


def training_mix(
    real_ids: set[str],
    windows: list[tuple[str, int]],
    cfg: TrainConfig,
    max_train_windows: int | None = None,
    real_only: bool = False,
) -> tuple[list[tuple[str, int]], int]:
    """The windows of one training epoch and how many of them are real: the simulated
    windows, subsampled to ``max_train_windows`` (seeded by the training seed), then every
    window of a real trajectory (``real_ids``, :func:`real_trajectories`: split into train,
    or ingested ``--training-only``) ``cfg.real_repeat`` times; ``real_only`` (the
    finetuning stage): the real ones alone, once each."""
    import random

    real = [w for w in windows if w[0] in real_ids]
    if real_only:
        return sorted(real), len(real)
    rest = [w for w in windows if w[0] not in real_ids]
    if max_train_windows is not None and len(rest) > max_train_windows:
        rest = sorted(random.Random(cfg.seed).sample(rest, max_train_windows))
    mixed = sorted(rest + real * cfg.real_repeat)
    return mixed, len(real) * cfg.real_repeat


def load_model(run_dir: Path) -> tuple[torch.nn.Module, dict]:
    paths = RunPaths(run_dir)
    meta = json.loads(paths.config.read_text())
    train = meta["train"]
    if train.get("arch", "dvse") == "dvse" and "calibrate" not in train.get("model", {}):
        # a run from before the pre-outage calibration: the paper's DVSE
        train = {**train, "model": {**train.get("model", {}), "calibrate": False}}
    elif train.get("arch", "dvse") == "dvse":
        # calibrated before the calibration fitted the GNSS delay and weighted its offset
        # toward the outage start (2026-12-15): GNSS on time, every second alike
        since = {"gnss_delay": False, "recent_offset": False}
        train = {**train, "model": {**since, **train["model"]}}
    if train.get("arch", "dvse") == "dvse" and "turns" not in train["model"]:
        # trained before the turn observer (model.turns, 2026-12-15): evaluated without it
        train = {**train, "model": {**train["model"], "turns": {"use": False}}}
    model = build_model(TrainConfig(**train))
    state = torch.load(paths.best, map_location="cpu", weights_only=False)
    missing, unexpected = model.load_state_dict(state["model"], strict=False)
    # input scaling came later, and the speed uncertainty (model.uncertainty: without it
    # the run reports its integration, as it did)
    if unexpected or any(".scale." not in k and not k.startswith("spread.") for k in missing):
        raise DvseError(
            f"run {paths.root.name}: its weights do not fit its model "
            f"(missing {missing[:3]}, unexpected {unexpected[:3]})"
        )
    return model.eval(), meta


def selection_filters(selection: str) -> dict:
    """A data selection's filters as the parameters of ``sql/selection.sql``: comma-
    separated filters that all hold, ``test`` / ``val`` (the test / validation split),
    ``evaluation`` (evaluation-only data), ``simulated`` / ``real`` (made by the simulator
    or not), ``format=NAME``, ``frame=phone|vehicle``; e.g. ``evaluation,format=kitti``,
    ``val,real``. Anything else is a :class:`BadValue` naming it."""
    params: dict = {"test": False, "val": False, "evaluation": False}
    params |= {"origin": None, "format": None, "frame": None}
    for part in selection.split(","):
        key, sep, value = part.strip().partition("=")
        if not sep and key in ("test", "val", "evaluation"):
            params[key] = True
        elif not sep and key in ("simulated", "real"):
            params["origin"] = key
        elif sep and key in ("format", "frame") and value:
            params[key] = value
        else:
            raise BadValue(
                f"data selection {selection!r}: {part!r} is not one of test, val, evaluation, "
                "simulated, real, format=NAME, frame=phone|vehicle (comma-separated filters)"
            )
    return params


def selected_trajectories(lake: Lake, digest: str, selection: str) -> list[str]:
    """The trajectories of a data selection (:func:`selection_filters`) under the stored
    split ``digest``."""
    params = {**selection_filters(selection), "digest": digest}
    rows = lake.connect().sql(sql_text("selection"), params=params).fetchall()
    return [r[0] for r in rows]


def split_facts(lake: Lake, digest: str) -> tuple[str, str | None]:
    """A stored split's kind and the lake versions it was made from (JSON): what every
    evaluation on it records (``""`` and ``None`` for a digest the lake does not hold)."""
    rows = lake.connect().sql(sql_text("split_kind"), params={"digest": digest}).fetchall()
    return (rows[0][0], rows[0][1]) if rows else ("", None)


def result_rows(lake: Lake, meta: dict, run_id: str, selection: str, results: dict) -> dict:
    """The long-form rows of one evaluation for the lake's ``results`` table: every
    estimator (the model, ``constant_speed``, ``true_pose_integration``) overall and per
    breakdown group, with the split it was scored on and that split's lake versions."""
    rows = []  # (model, reference, metric, value as a float, breakdown, group)
    for e, by_ref in results["scores"].items():
        for ref, ms in by_ref.items():
            rows += [(e, ref, m, float(v), "all", "") for m, v in sorted(ms.items())]
    for group, by_estimator in results["breakdown"].items():
        breakdown, _, value = group.partition("=")
        for e, by_ref in by_estimator.items():
            for ref, ms in by_ref.items():
                rows += [(e, ref, m, float(v), breakdown, value) for m, v in sorted(ms.items())]
    kind, versions = split_facts(lake, meta["dataset_digest"])
    varying = ("model", "reference", "metric", "value", "breakdown", "group_value")
    return {
        "run_id": run_id,
        "selection": selection,
        "dataset_digest": meta["dataset_digest"],
        **{c: [r[i] for r in rows] for i, c in enumerate(varying)},
        "split_kind": kind,
        "evaluated_at": dt.datetime.now(dt.UTC),
        "lake_versions": versions,
    }


def window_rows(meta: dict, run_id: str, selection: str, windows: dict) -> dict:
    """One evaluation's per-window errors (model.evaluate.WINDOW_COLUMNS) as rows of the
    lake's ``window_errors`` table."""
    return {
        "run_id": run_id,
        "model": meta["model"],
        "selection": selection,
        "dataset_digest": meta["dataset_digest"],
        **{c: windows[c] for c in WINDOW_COLUMNS if c in windows},  # the rest: NULL
        "evaluated_at": dt.datetime.now(dt.UTC),
    }


def window_errors(lake: Lake, run_id: str, selection: str) -> dict[str, list]:
    """An evaluation's per-window errors from the lake (model.evaluate.WINDOW_COLUMNS)."""
    import pyarrow.compute as pc

    where = (pc.field("run_id") == run_id) & (pc.field("selection") == selection)
    return lake.read("window_errors", where, list(WINDOW_COLUMNS)).to_pydict()


def placement_of(lake: Lake, trajectories: list[str], seed: int) -> Placement:
    """The seeded random phone placement (model.placement) of an evaluation on
    ``trajectories``: every one but a real phone recording (a phone ride already) is
    placed; a simulated drive and a vehicle-frame one (KITTI) are."""
    vehicle = {t for (t,) in lake.connect().sql(sql_text("vehicle_frame_trajectories")).fetchall()}
    real = real_trajectories(lake)
    return Placement(seed, frozenset(t for t in trajectories if t not in real or t in vehicle))


def selection_slug(selection: str) -> str:
    """A selection label as a file name and MLflow key (letters, digits, ``-_.@``)."""
    return selection.translate(str.maketrans({"=": "-", ";": "_", ":": "-", ",": "_"}))


def evaluate_run(
    lake: Lake,
    shards_root: Path,
    run_dir: Path,
    selection: str = "test",
    placement_seed: int | None = None,
    digest: str | None = None,
    protocol: OutageProtocol | None = None,
    progress: Progress | None = None,
) -> dict:
    """Evaluate on ``selection`` (:func:`selected_trajectories`) under the outage
    ``protocol``; with ``placement_seed`` every trajectory but a real phone recording (a
    phone ride already) first gets a seeded random phone pose and phone-grade noise
    (model.placement); with ``digest``, the test split is that
    split's instead of the run's own (champion against challenger on the challenger's
    split). Writes the results (JSON, plots) to the run folder, and to the lake's
    ``results`` and ``window_errors`` tables, under :func:`selection_label`. ``progress``:
    model.evaluate.evaluate's."""
    model, meta = load_model(run_dir)
    if placement_seed is not None and model.alignment == "world":
        raise DvseError(
            f"{meta['model']}: --placement random rotates the IMU but not the magnetometer, "
            "so a world-aligned model cannot be evaluated that way"
        )
    protocol = protocol or OutageProtocol()
    foreign = foreign_digest(digest, meta["dataset_digest"])
    if foreign is not None:
        meta = {**meta, "dataset_digest": foreign}
    trajectories = selected_trajectories(lake, meta["dataset_digest"], selection)
    selection = selection_label(selection, placement_seed, foreign, protocol)
    if not trajectories:
        raise DvseError(f"data selection {selection!r}: no trajectory")
    build(lake, shards_root, meta["rate"])
    paths = RunPaths(run_dir)
    plots_dir = paths.plots(selection)
    plots_dir.mkdir(parents=True, exist_ok=True)
    facts = lake.connect().sql(sql_text("trajectory_groups")).fetchall()
    placement = None if placement_seed is None else placement_of(lake, trajectories, placement_seed)
    evaluation = evaluate(
        model,
        Shards(shards_root),
        trajectories,
        protocol,
        name=meta["model"],
        plots_dir=plots_dir,
        placement=placement,
        alignment=model.alignment,
        with_raw=model.uses_raw,
        device_class={t: c for t, c, _ in facts},
        drive={t: u for t, _, u in facts},
        progress=progress,
    )
    results = {"selection": selection, **evaluation.results}
    lake.write_results(
        run_dir.name, selection, result_rows(lake, meta, run_dir.name, selection, results)
    )
    lake.write_window_errors(
        run_dir.name, selection, window_rows(meta, run_dir.name, selection, evaluation.windows)
    )
    atomic.write_bytes(paths.results(selection), json.dumps(results, indent=2).encode())
    return results


def import_legacy_window_errors(lake: Lake, runs_root: Path) -> int:
    """The per-window errors that runs from before the lake's ``window_errors`` table
    kept in their folder (``windows-<selection>.parquet``: absolute errors only, the
    velocity one summed over the outage) into the lake; an evaluation the lake holds
    already is left as it is. Returns how many evaluations were imported."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    if not runs_root.is_dir():
        return 0
    t = lake.read("window_errors", columns=["run_id", "selection"])
    held = set(zip(t.column("run_id").to_pylist(), t.column("selection").to_pylist(), strict=True))
    n = 0
    for run_dir in sorted(p for p in runs_root.iterdir() if p.is_dir()):
        paths = RunPaths(run_dir)
        if not paths.config.is_file():
            continue
        meta = json.loads(paths.config.read_text())
        for result in sorted(run_dir.glob("results-*.json")):
            selection = json.loads(result.read_text()).get("selection")
            legacy = paths.legacy_window_errors(selection) if selection else None
            if legacy is None or not legacy.is_file() or (run_dir.name, selection) in held:
                continue
            t = pq.read_table(legacy)
            if "abs_err_sum" not in t.column_names:
                continue
            horizon = pc.cast(t.column("horizon_s"), "float64")
            rows = {c: t.column(c) for c in t.column_names if c in WINDOW_COLUMNS}
            rows["vel_abs_err"] = pc.divide(pc.cast(t.column("abs_err_sum"), "float64"), horizon)
            rows["dist_abs_err"] = t.column("dist_err")  # it was the absolute one
            rows.pop("dist_err", None)
            when = dt.datetime.fromtimestamp(legacy.stat().st_mtime, dt.UTC)
            out = window_rows(meta, run_dir.name, selection, rows)
            out["evaluated_at"] = [when] * t.num_rows
            lake.write_window_errors(run_dir.name, selection, out)
            n += 1
    return n
