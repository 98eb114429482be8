"""The platform's use cases: train, evaluate, export and benchmark a model, each logged to
MLflow (flows/tracking.py). The CLI, the Prefect flows and the demo call these; nothing
else composes model/ with MLflow.

Each training run records the full config (params), the git commit, the dataset digest,
per-epoch metrics with stable names (``train/loss``, ``val/loss``, ``val/vel_mae_10s``:
over the 10 s validation windows), the dataset and split as an MLflow input, and its
artifacts; each evaluation adds ``<selection>/<reference>_<metric>`` metrics
(``test/gnss_vel_mae_60s`` ...), its data as an input and a Markdown results table; an
export adds the ONNX files and their checks (``onnx/...``). Every MLflow metric is named
by flows.tracking.mlflow_metric_name, ``<group>/<metric>``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from flows.tracking import (
    BENCHMARK,
    TRAINING,
    connect_mlflow,
    epoch_metrics,
    experiment_id,
    flatten,
    git_commit,
    grouped_metrics,
    log_evaluation_data,
    log_split,
    logged_run,
    mlflow_metric_name,
    results_markdown,
)
from model.runs import RunPaths, TrainedRun, window_errors

if TYPE_CHECKING:
    from model.benchmark import BenchmarkConfig, Deployment, Outcome
    from model.export import ExportReport
    from model.export_step import StepReport
    from model.outage import OutageProtocol
    from model.progress import Progress
    from model.shards import BuildSummary
    from model.train import TrainConfig
    from pipeline.formats import StaleReader
    from pipeline.lake import Lake
    from pipeline.settings import Settings
    from pipeline.splits import Split

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ExportedRun:
    """What ``dvse export`` made of a run: the ONNX model and, for a model that streams
    per second, its step (one second and the state in; dv, the reported speed and its
    standard deviation, and the state out)."""

    onnx: ExportReport
    step: StepReport | None = None
    step_peak_memory_mb: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """As ``export.json`` holds it: the ONNX checks, the step's under ``step``."""
        out = asdict(self.onnx)
        if self.step is not None:
            out["step"] = {**asdict(self.step), "peak_memory_mb": self.step_peak_memory_mb}
        return out


@dataclass(frozen=True)
class BenchmarkReport:
    """One benchmark: its id, folder, every entry's outcome and the report's text."""

    id: str
    dir: Path
    outcomes: list[Outcome]
    text: str


def warn_stale_readers(lake: Lake) -> list[StaleReader]:
    """A warning (the CLI prints ``dvse: warning: ...``) for each format whose uploads in
    the lake an older version of its reader read (pipeline.formats): figures from such a
    lake do not compare with those of a lake read by the current readers. Once per lake
    and message in a process: a benchmark trains and evaluates many times."""
    from pipeline.ingest import stale_uploads

    stale = stale_uploads(lake)
    for s in stale:
        key = (lake.uri, s.message())
        if key not in _WARNED:
            _WARNED.add(key)
            log.warning(key[1])
    return stale


_WARNED: set[tuple[str, str]] = set()


def make_split(
    settings: Settings,
    kind: str = "trajectory",
    seed: int = 0,
    window_s: int | None = None,
    latest: bool = False,
) -> tuple[Split, str]:
    """Assign the lake's windows to train/val/test and store the split (pipeline.splits);
    with ``latest``, it becomes the one training uses by default. Returns the split and
    its digest; a lake without a window is an error that says why."""
    from pipeline.constants import WINDOW_S
    from pipeline.errors import DvseError
    from pipeline.splits import assign, write

    window_s = WINDOW_S if window_s is None else window_s
    lake = settings.open_lake().init()
    split = assign(lake, kind, seed, window_s)
    if split.table.num_rows == 0:
        raise DvseError(
            "no windows: the lake has no labeled trajectory long enough "
            f"(a {window_s} s window needs {window_s + 1} labeled seconds)"
        )
    return split, write(lake, split, latest=latest)


@dataclass(frozen=True)
class BuiltDataset:
    split: Split
    digest: str
    shards: BuildSummary


def build_dataset(
    settings: Settings,
    kind: str = "trajectory",
    seed: int = 0,
    latest: bool = False,
    on_trajectory: Callable | None = None,
) -> BuiltDataset:
    """Split, then build the dataset: :func:`make_split`, then the per-second shards of
    every trajectory that has none yet (model.shards.build, incremental;
    ``on_trajectory`` is called as each is done). The flows, the CLI and the demo take
    this one path."""
    from model.shards import build

    split, digest = make_split(settings, kind, seed, latest=latest)
    summary = build(settings.open_lake(), settings.workspace.shards, on_trajectory=on_trajectory)
    return BuiltDataset(split, digest, summary)


# where each model's own network config sits in a TrainConfig (model.train)
ARCH_FIELDS = {"dvse": "model", "deeptrack": "deeptrack", "vetorch": "vetorch"}
ARCH_FIELDS |= {"aiimu": "aiimu", "deepvip": "deepvip"}


def trained_params(cfg: TrainConfig) -> dict:
    """The config of the model trained, as MLflow params: the other models' network
    configs (``aiimu.*`` on a DVSE run ...) left out."""
    data = cfg.model_dump(mode="json")
    own = ARCH_FIELDS.get(cfg.arch)
    return {k: v for k, v in data.items() if k not in ARCH_FIELDS.values() or k == own}


def tracked_train(
    settings: Settings,
    cfg: TrainConfig,
    digest: str,
    on_epoch: Callable[[dict], None] | None = None,
    experiment: str = TRAINING,
    max_train_windows: int | None = None,
    parent_run_id: str | None = None,
    progress: Progress | None = None,
) -> TrainedRun:
    """Train and log; with ``parent_run_id`` (a benchmark) the run nests under it.
    ``progress`` (model.progress: the CLI's bar, none by default): the epochs."""
    from model.runs import new_run_id, train_run
    from model.zoo import model_name

    mlflow = connect_mlflow(settings)
    ws = settings.workspace.require()
    lake = settings.open_lake().init()
    warn_stale_readers(lake)
    run_id = new_run_id()
    with mlflow.start_run(
        experiment_id=experiment_id(mlflow, settings, experiment),
        run_name=run_id,
        parent_run_id=parent_run_id,
        nested=mlflow.active_run() is not None,  # the parent, in this thread
    ) as active:
        mlflow.log_params(flatten(trained_params(cfg)))
        mlflow.set_tags({"git_commit": git_commit(), "model": model_name(cfg), "dvse_run": run_id})

        def log(metrics: dict) -> None:
            mlflow.log_metrics(epoch_metrics(metrics), step=int(metrics["epoch"]))
            if on_epoch:
                on_epoch(metrics)

        run = train_run(
            lake,
            ws.shards,
            ws.runs,
            cfg,
            digest,
            on_epoch=log,
            run_id=run_id,
            max_train_windows=max_train_windows,
            progress=progress,
        )
        mlflow.log_params(
            {
                "dataset_digest": run.digest,
                "n_train_windows": run.n_train,
                "n_train_real_windows": run.n_train_real,
                "n_val_windows": run.n_val,
                "n_val_real_windows": run.n_val_real,
            }
        )
        log_split(mlflow, lake, run.digest)
        paths = RunPaths(run.run_dir)
        mlflow.log_artifact(str(paths.config))
        mlflow.log_artifact(str(paths.history))
        mlflow.log_artifact(str(paths.best), "model")
        paths.mlflow_link.write_text(json.dumps({"run_id": active.info.run_id}))
    return run


def _log_window_errors(mlflow, lake: Lake, run_id: str, selection: str, where: str) -> None:
    """The evaluation's per-window errors (the lake's ``window_errors`` rows) as a Parquet
    artifact of its MLflow run."""
    import tempfile

    import pyarrow as pa
    import pyarrow.parquet as pq

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "window_errors.parquet"
        pq.write_table(pa.table(window_errors(lake, run_id, selection)), path)
        mlflow.log_artifact(str(path), where)


def tracked_evaluate(
    settings: Settings,
    run_dir: Path,
    selection: str,
    placement_seed: int | None = None,
    digest: str | None = None,
    protocol: OutageProtocol | None = None,
    progress: Progress | None = None,
) -> dict:
    """model.runs.evaluate_run (``progress``: its stages, then the logging; none
    by default), logged to the run's MLflow run: every estimator's
    metrics grouped by the selection (``test/gnss_vel_mae_60s`` for the model,
    ``test/constant_speed_gnss_...``, ``test/true_pose_gnss_...``,
    ``val_real/gnss_...``), the window counts of the protocol (``test/protocol_...``), the
    data scored as an input, a Markdown table, the plots and the per-window errors."""
    import math

    from model.evaluate import result_columns
    from model.runs import evaluate_run, selection_slug

    ws = settings.workspace.require()
    lake = settings.open_lake().init()
    warn_stale_readers(lake)
    results = evaluate_run(
        lake, ws.shards, run_dir, selection, placement_seed, digest, protocol, progress
    )
    selection = results["selection"]
    tick = progress or (lambda stage, done, total: None)
    tick("MLflow logging", 0, 1)
    mlflow = connect_mlflow(settings)
    logged = logged_run(mlflow, run_dir)
    if logged is not None:
        with logged:
            values = {
                f"{prefix}_{k}": v
                for _, prefix, ms in result_columns(results)
                for k, v in ms.items()
            }
            values |= {
                f"protocol_{k}": float(v)
                for k, v in results["protocol"].items()
                if k.startswith(("windows_", "no_fix_", "short_trajectories_"))
            }
            finite = {k: v for k, v in values.items() if math.isfinite(v)}
            mlflow.log_metrics(grouped_metrics(selection_slug(selection), finite))
            digest = json.loads(RunPaths(run_dir).config.read_text())["dataset_digest"]
            log_evaluation_data(mlflow, lake, selection, digest, results["protocol"])
            name = selection_slug(selection)
            mlflow.log_text(
                results_markdown(run_dir.name, selection, results), f"results/{name}.md"
            )
            _log_window_errors(mlflow, lake, run_dir.name, selection, f"results/{name}")
            plots = RunPaths(run_dir).plots(selection)
            if plots.is_dir():
                mlflow.log_artifacts(str(plots), f"plots/{name}")
    tick("MLflow logging", 1, 1)
    return results


def tracked_export(
    settings: Settings, run_dir: Path, progress: Progress | None = None
) -> ExportedRun:
    """ONNX export of a run, checked on random inputs and on 30 s of its test data; for a
    model that streams per second (DVSE), also its step (model.export_step), checked
    closed loop over a whole test trajectory (GNSS in its first half, at most 120 s).
    Written to the run's ``export.json``. ``progress`` (model.progress; none by default):
    the stages of model.export.export and model.export_step.export_step, the peak memory
    and the logging."""
    import numpy as np

    from model.export import export, peak_memory_mb
    from model.export_step import export_step, streams_per_second, trajectory_inputs
    from model.runs import load_model, selected_trajectories
    from model.shards import Shards

    ws = settings.workspace.require()
    model, meta = load_model(run_dir)
    lake = settings.open_lake().init()
    real = v_r = raw = shard = None
    tids = selected_trajectories(lake, meta["dataset_digest"], "test")
    if tids:
        shard = Shards(ws.shards).get(tids[0])
        n = min(30, shard["features"].shape[0])
        real = np.asarray(shard["features"][:n])[None]
        raw = np.asarray(shard["raw"][:n])[None]
        v_r = np.nan_to_num(np.asarray(shard["labels"][:1, 0]), nan=0.0).reshape(1, 1)
    paths = RunPaths(run_dir)
    onnx = export(model, paths.onnx, real, v_r, real_raw=raw, progress=progress)
    step = step_peak = None
    tick = progress or (lambda stage, done, total: None)
    if shard is not None and streams_per_second(model):
        features, context = trajectory_inputs(model, shard)
        step = export_step(model, paths.onnx_step, features, context, progress=progress)
        tick("step peak memory", 0, 1)
        step_peak = peak_memory_mb(paths.onnx_step)
        tick("step peak memory", 1, 1)
    tick("MLflow logging", 0, 1)
    exported = ExportedRun(onnx, step, step_peak)
    report = exported.to_dict()
    paths.export_report.write_text(json.dumps(report, indent=2))
    mlflow = connect_mlflow(settings)
    logged = logged_run(mlflow, run_dir)
    if logged is not None:
        with logged:
            mlflow.log_artifact(str(paths.onnx), "onnx")
            step = report.get("step", {})
            if step:
                mlflow.log_artifact(str(paths.onnx_step), "onnx")
            mlflow.log_metrics(
                grouped_metrics("onnx", {k: v for k, v in report.items() if _number(v)})
                | grouped_metrics("onnx_step", {k: v for k, v in step.items() if _number(v)})
            )
    tick("MLflow logging", 1, 1)
    return exported


def _number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _deployment_rows(run: TrainedRun, model: str, split: str, d: Deployment) -> dict[str, list]:
    """The network table's deployment figures as rows of the lake's results table."""
    import datetime as dt

    metrics = ["parameters", "file_bytes", "peak_memory_mb", "latency_ms"]
    values = [
        float(d.parameters),
        float(d.file_bytes),
        float(d.peak_memory_mb or float("nan")),
        float(d.latency_ms_per_window),
    ]
    return {  # rows of the lake's results table (pipeline.lake.arrow_table)
        "run_id": run.name,
        "model": model,
        "selection": "deployment",
        "dataset_digest": run.digest,
        "reference": "onnxruntime_cpu",
        "metric": metrics,
        "value": values,
        "split_kind": split,
        "breakdown": "all",
        "group_value": "",
        "evaluated_at": dt.datetime.now(dt.UTC),
    }


def tracked_benchmark(
    settings: Settings,
    cfg: BenchmarkConfig,
    on_entry: Callable[[int, int, str], None] | None = None,
    execute=None,
) -> BenchmarkReport:
    """Every selected entry of model.benchmark trained with each seed and evaluated on
    every data block the lake has (model.benchmark.BLOCKS; for the network table also
    exported), as nested MLflow runs under one parent in the ``benchmark`` experiment;
    the report (model.report: tables as Markdown and Parquet, findings, bar charts) in
    ``<workdir>/benchmarks/<id>/`` and logged to the parent. ``on_entry(done, total,
    what)`` as each training starts (``done`` of the ``total`` trainings started before
    it, ``what`` this one: ``accuracy/dvse seed 0 (trajectory split)``), and ``(total,
    total, "")`` once all are done."""
    from model import benchmark, report
    from model.export import peak_memory_mb
    from model.runs import kept_epoch, new_run_id, selected_trajectories
    from pipeline.errors import DvseError

    mlflow = connect_mlflow(settings)
    ws = settings.workspace.require()
    lake = settings.open_lake().init()
    warn_stale_readers(lake)
    bench_id = new_run_id()
    out_dir = ws.benchmarks / bench_id
    out_dir.mkdir(parents=True, exist_ok=True)
    digests: dict[str, str] = {}
    # evaluation-only blocks take part where the lake holds such data; a block of a
    # split where the run's split gives it drives (else its reason says none)
    blocks = [
        b for b in benchmark.BLOCKS if b.of_split or selected_trajectories(lake, "", b.selection)
    ]

    def digest_for(kind: str) -> str:
        if kind not in digests:
            digests[kind] = make_split(settings, kind, cfg.split_seed)[1]
        return digests[kind]

    def evaluate_block(run_dir: Path, block) -> benchmark.Scored | str:
        try:
            results = tracked_evaluate(settings, run_dir, block.selection, block.placement_seed)
        except DvseError as exc:
            return str(exc)
        windows = window_errors(lake, run_dir.name, results["selection"])
        return benchmark.Scored(results, windows)

    total = len({(e.training, s) for e in benchmark.selected(cfg) for s in benchmark.seeds(e, cfg)})
    started: list[str] = []

    def runner(entry, train_cfg, digest):
        what = f"{entry.suite}/{entry.name} seed {train_cfg.seed} ({entry.split} split)"
        if on_entry:  # run one after another: those started before have finished
            on_entry(len(started), total, what)
        started.append(what)
        run = tracked_train(
            settings,
            train_cfg,
            digest,
            experiment=BENCHMARK,
            max_train_windows=entry.max_train_windows(cfg),
            parent_run_id=parent_id,
        )
        scored = {b.name: evaluate_block(run.run_dir, b) for b in blocks}
        deployment = None
        if entry.suite == "networks" and train_cfg.seed == cfg.seed:
            onnx = tracked_export(settings, run.run_dir).onnx
            deployment = benchmark.Deployment(
                onnx.parameters,
                onnx.file_bytes,
                peak_memory_mb(RunPaths(run.run_dir).onnx),
                onnx.latency_ms_per_window,
            )
            rows = _deployment_rows(run, entry.name, entry.split, deployment)
            lake.write_results(run.name, "deployment", rows)
        kept = kept_epoch(run.run_dir)
        return benchmark.SeedRun(train_cfg.seed, run.name, scored, deployment, kept)

    with mlflow.start_run(
        experiment_id=experiment_id(mlflow, settings, BENCHMARK), run_name=f"benchmark-{bench_id}"
    ) as parent:
        parent_id = parent.info.run_id
        mlflow.log_params(flatten(cfg.model_dump(mode="json")))
        mlflow.set_tags({"git_commit": git_commit(), "benchmark": bench_id})
        outcomes = benchmark.run(cfg, digest_for, runner, execute or benchmark.sequential)
        if on_entry:
            on_entry(total, total, "")
        text = report.document(outcomes, cfg, bench_id)
        report.save(out_dir, outcomes, text)
        mlflow.log_artifacts(str(out_dir))
        means = {}
        for o in outcomes:
            for b in blocks:
                for m in ("vel_mae_60s", "dist_mae_60s", "skill_60s"):
                    v = report.seed_values(o.scored(b.name), None, "gnss", m)
                    if v:  # per block: test_split/accuracy.dvse.vel_mae_60s
                        key = mlflow_metric_name(b.name, f"{o.entry.suite}.{o.entry.name}.{m}")
                        means[key] = sum(v) / len(v)
        mlflow.log_metrics(means)
    return BenchmarkReport(bench_id, out_dir, outcomes, text)
