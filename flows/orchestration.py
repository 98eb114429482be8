"""Prefect flows: thin wrappers that schedule the plain functions of pipeline/ and model/
(each works without Prefect) and report what they did.

    ingest          scan the inbox, one task per upload (retries, bounded concurrency),
                    a summary table artifact; counts logged to MLflow ("ingestion")
    lake-maintenance  compact and Z-order the lake's tables, then vacuum what no version
                    of the retention period reads (``dvse lake optimize``, ``vacuum``)
    build-dataset   the trajectory split of what the lake holds now, and the shards
    train           one model config per run (MLflow "training")
    evaluate        the outage protocol on a run
    benchmark       model.benchmark's entries fanned out as parallel tasks
    nightly         lake-maintenance, build-dataset, train DVSE, evaluate, and promote it
                    to the registry alias "champion" only if it beats the champion on
                    the same test split

Flow parameters are plain values (``workdir`` and the like), so deployments can schedule
them; the settings resolve inside the flow as the CLI resolves them (env, dvse.toml).
The task runner is a setting (``orchestration.task_runner``): threads by default, or
prefect-dask's ``DaskTaskRunner`` (a local cluster, or ``orchestration.dask_address``);
:func:`run_flow` applies it, and so does flows/deployments.py for the deployments of
prefect.yaml. Importing this module resolves nothing (no settings, no environment).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.cache_policies import NONE
from prefect.task_runners import ThreadPoolTaskRunner

from flows.environment import prefect_environment
from pipeline.settings import Settings, load_settings

INGESTION = "ingestion"


def task_runner(settings: Settings):
    o = settings.orchestration
    if o.task_runner == "dask":
        from prefect_dask import DaskTaskRunner

        if o.dask_address:
            return DaskTaskRunner(address=o.dask_address)
        return DaskTaskRunner(cluster_kwargs={"n_workers": o.max_workers, "threads_per_worker": 1})
    return ThreadPoolTaskRunner(max_workers=o.max_workers)


def _settings(workdir: str | None) -> Settings:
    settings = load_settings(workdir=Path(workdir) if workdir else None)
    prefect_environment(settings)
    return settings


# ------------------------------------------------------------------------------ ingest
@task(name="ingest-upload", cache_policy=NONE, retries=2, retry_delay_seconds=5)
def ingest_upload(path: str, settings: Settings) -> dict:
    """One upload into the lake (or quarantine); a transient error (disk, lock) raises and
    the task is retried; a bad upload is not an error: it is quarantined."""
    from pipeline.ingest import ingest_path

    worker_threads(settings)
    res = ingest_path(
        Path(path),
        settings.open_lake(),
        settings.quarantine_store(),
        settings.secret_bytes(),
        settings.ingest,
    )
    return {
        "upload": Path(path).name,
        "status": res.status,
        "format": res.source_format or "",
        "trajectories": res.n_trajectories,
        "seconds": res.n_seconds,
        "reason_code": res.reason_code or "",
    }


@task(name="ingest-service-upload", cache_policy=NONE, retries=2, retry_delay_seconds=5)
def ingest_service_upload(upload_id: str, settings: Settings) -> dict:
    """One upload of the upload service, by its id (flows/upload_service/ingestion.py)."""
    from flows.upload_service.ingestion import ingest_upload_id

    worker_threads(settings)
    return {**ingest_upload_id(upload_id, settings), "process": os.getpid()}


@flow(name="ingest", task_runner=ThreadPoolTaskRunner(max_workers=4))
def ingest_flow(
    paths: list[str] | None = None, workdir: str | None = None, uploads: list[str] | None = None
) -> dict:
    """Ingest ``uploads`` (the upload service's ids: what completing an upload triggers),
    else ``paths``, else what is new: the service's queue and ``incoming/`` (one listing,
    keys and ETags, nothing hashed) and the inbox, whose decided entries then move out to
    ``ingested/`` (or are removed: ``uploads.keep_originals_hours``). One task per upload,
    with retries, mapped over the task runner (a Dask cluster: orchestration.task_runner)."""
    from pipeline.anonymize import key_fingerprint
    from pipeline.ingest import discover, stale_uploads

    settings = _settings(workdir)
    ws = settings.workspace.ensure()
    lake = settings.open_lake().init()
    lake.check_key(key_fingerprint(settings.secret_bytes()))
    log = get_run_logger()
    drain = not paths and uploads is None
    if uploads is not None:
        service, files = list(uploads), []
    elif paths:
        service, files = [], discover([Path(p) for p in paths])
    else:
        from flows.upload_service.ingestion import scan

        found = scan(settings)
        for name in found.unknown[:20]:
            log.warning("incoming/%s: no upload of the service has this id (left alone)", name)
        service, files = found.queued, discover([ws.inbox])
    o = settings.orchestration
    one = ingest_upload.with_options(retries=o.retries, retry_delay_seconds=o.retry_delay_s)
    by_id = ingest_service_upload.with_options(
        retries=o.retries, retry_delay_seconds=o.retry_delay_s
    )
    jobs = [(u.name, one.submit(str(u), settings), u) for u in files]
    jobs += [(i, by_id.submit(i, settings), None) for i in service]
    rows = []
    for name, f, path in jobs:
        try:
            rows.append(f.result())
        except Exception as exc:  # retries exhausted: report it with the others, then fail
            rows.append(
                {
                    "upload": name,
                    "status": "failed",
                    "reason_code": "task_failed",
                    "reason": f"{type(exc).__name__}: {exc}"[:200],
                }
            )
            continue
        if drain and path is not None and rows[-1]["status"] not in ("waiting", "skipped"):
            _move_out_of_inbox(path, ws, settings.uploads.keep_originals_hours)
    counts = {
        s: sum(r["status"] == s for r in rows)
        for s in ("ingested", "duplicate", "quarantined", "waiting", "failed", "skipped")
    }
    if rows:
        create_table_artifact(
            key="ingest-summary",
            table=rows,
            description=f"{len(rows)} uploads: " + ", ".join(f"{n} {s}" for s, n in counts.items()),
        )
    _log_counts(settings, counts, len(rows))
    log.info("ingest: %s", counts)
    for stale in stale_uploads(lake):
        log.warning(stale.message())
    if counts["failed"]:
        raise RuntimeError(
            f"{counts['failed']} of {len(rows)} uploads failed after retries (the lake holds "
            "none of them half-written; the next run retries them)"
        )
    return {"uploads": len(rows), **counts}


def _move_out_of_inbox(path: Path, ws, keep_hours: int | None) -> None:
    """A decided inbox entry and its side files: to ``<workdir>/ingested/inbox/`` (the
    next scan does not read them again), or removed where originals are not kept."""
    import shutil

    from pipeline.formats.source import SIDE_SUFFIXES, side_file

    entries = [path, *(side_file(path, s) for s in SIDE_SUFFIXES)]
    kept = ws.root / "ingested" / "inbox"
    for entry in entries:
        if not entry.exists() and not entry.is_symlink():
            continue
        if keep_hours == 0:
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry, ignore_errors=True)
            else:
                entry.unlink(missing_ok=True)
            continue
        kept.mkdir(parents=True, exist_ok=True)
        target = kept / entry.name
        if target.exists():  # the same name again: keep both
            target = kept / f"{entry.name}.{time.time_ns()}"
        os.replace(entry, target)


def worker_threads(settings: Settings) -> None:
    """On a Dask worker, torch's threads are the cores shared out among the workers (a
    worker process per core by default: one thread each), never one pool per core each."""
    try:
        from distributed import get_worker

        get_worker()
    except (ImportError, ValueError):
        return
    import torch

    n = settings.orchestration.torch_threads or max(
        1, (os.cpu_count() or 1) // max(1, settings.orchestration.max_workers)
    )
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


def _log_counts(settings: Settings, counts: dict, n: int) -> None:
    from flows.tracking import connect_mlflow, experiment_id, grouped_metrics

    mlflow = connect_mlflow(settings)
    with mlflow.start_run(experiment_id=experiment_id(mlflow, settings, INGESTION)):
        # uploads/ingested, uploads/quarantined ..., uploads/total
        mlflow.log_metrics(grouped_metrics("uploads", {**counts, "total": n}))


# ------------------------------------------------------------------- lake-maintenance
@flow(name="lake-maintenance")
def lake_maintenance_flow(workdir: str | None = None) -> dict:
    """``dvse lake optimize`` then ``dvse lake vacuum`` (retention: the settings'
    ``lake.retention_hours``), with a table artifact of what each did."""
    settings = _settings(workdir)
    lake = settings.open_lake().init()
    optimized = lake.optimize()
    vacuumed = lake.vacuum(settings.lake.retention_hours)
    rows = [{**o, **v} for o, v in zip(optimized, vacuumed, strict=True)]
    create_table_artifact(key="lake-maintenance", table=rows, description=f"lake {lake.uri}")
    get_run_logger().info(
        "lake: %d files compacted into %d, %d deleted",
        sum(o["files_removed"] for o in optimized),
        sum(o["files_added"] for o in optimized),
        sum(v["files_deleted"] for v in vacuumed),
    )
    return {"optimize": optimized, "vacuum": vacuumed}


# ---------------------------------------------------------------------- build-dataset
@flow(name="build-dataset")
def build_dataset_flow(
    split_seed: int = 0, kind: str = "trajectory", workdir: str | None = None
) -> str:
    """The split of everything the lake holds now (new trajectories change its digest)
    and the shards of the trajectories that have none; returns the digest."""
    from flows.services import build_dataset

    settings = _settings(workdir)
    settings.workspace.require()
    built = build_dataset(settings, kind, split_seed)
    get_run_logger().info(
        "split %s %s; shards: %d built, %d there",
        kind,
        built.digest[:16],
        built.shards.built,
        built.shards.skipped,
    )
    return built.digest


# ------------------------------------------------------------------ train / evaluate
@flow(name="train")
def train_flow(
    arch: str = "dvse",
    overrides: dict | None = None,
    epochs: int | None = None,
    split_seed: int | None = None,
    digest: str | None = None,
    workdir: str | None = None,
) -> str:
    """Train one model config (``overrides``: TrainConfig fields, nested dicts) on the
    split ``digest``, else the trajectory split of ``split_seed``, else the latest split
    (pipeline.splits.resolve)."""
    from model.train import TrainConfig
    from pipeline.splits import resolve

    settings = _settings(workdir)
    cfg = TrainConfig.layered(
        {"arch": arch}, overrides or {}, {} if epochs is None else {"epochs": epochs}
    )
    digest, how = resolve(settings.open_lake().init(), digest, split_seed)
    get_run_logger().info("train: %s", how)
    return train_run.submit(settings, cfg, digest).result()


@task(name="train-run", cache_policy=NONE)
def train_run(settings: Settings, cfg, digest: str) -> str:
    """The training itself, on the task runner (a Dask worker: its share of the cores)."""
    from flows.services import tracked_train

    worker_threads(settings)
    return tracked_train(settings, cfg, digest).name


@flow(name="evaluate")
def evaluate_flow(run: str = "latest", selection: str = "test", workdir: str | None = None) -> dict:
    from flows.registry import run_folder
    from flows.services import tracked_evaluate
    from flows.tracking import results_markdown

    settings = _settings(workdir)
    run_dir = run_folder(settings, run)
    results = tracked_evaluate(settings, run_dir, selection)
    create_markdown_artifact(
        key="evaluation", markdown=results_markdown(run_dir.name, selection, results)
    )
    return results


# -------------------------------------------------------------------------- benchmark
@task(name="benchmark-entry", cache_policy=NONE)
def benchmark_entry(runner, entry, train_cfg, digest, settings=None):
    if settings is not None:
        worker_threads(settings)
    return runner(entry, train_cfg, digest)


@flow(name="benchmark", task_runner=ThreadPoolTaskRunner(max_workers=4))
def benchmark_flow(
    quick: bool = True,
    suites: list[str] | None = None,
    entries: list[str] | None = None,
    epochs: int | None = None,
    seeds: int | None = None,
    workdir: str | None = None,
) -> str:
    """model.benchmark's entries as parallel tasks (one per distinct training and seed)."""
    from flows.services import tracked_benchmark
    from model.benchmark import BenchmarkConfig
    from pipeline.constants import SUITES
    from pipeline.errors import DvseError

    settings = _settings(workdir)
    kw = {"suites": tuple(suites or SUITES), **({"epochs": epochs} if epochs else {})}
    if seeds:
        kw["seeds"] = seeds
    if entries:
        kw["entries"] = tuple(entries)
    cfg = BenchmarkConfig.quick(**kw) if quick else BenchmarkConfig(**kw)

    def parallel(runner, jobs):
        futures = [benchmark_entry.submit(runner, *job, settings) for job in jobs]
        out = []
        for f in futures:
            try:
                out.append(f.result())
            except DvseError as exc:
                out.append(exc)
        return out

    out = tracked_benchmark(settings, cfg, execute=parallel)
    create_markdown_artifact(key="benchmark", markdown=out.text)
    return out.id


# ---------------------------------------------------------------------------- nightly
@flow(name="nightly")
def nightly_flow(
    split_seed: int = 0,
    epochs: int | None = None,
    overrides: dict | None = None,
    workdir: str | None = None,
) -> dict:
    """Champion/challenger: keep the lake compact (lake-maintenance), build the dataset,
    train DVSE, evaluate it and the champion on the same (new) test split, promote the
    challenger only if it is better."""
    from flows import registry
    from flows.services import tracked_evaluate, tracked_export
    from model.evaluate import model_scores

    settings = _settings(workdir)
    log = get_run_logger()
    metric = settings.orchestration.nightly_metric
    lake_maintenance_flow(workdir=workdir)
    digest = build_dataset_flow(split_seed=split_seed, workdir=workdir)
    run_id = train_flow(overrides=overrides, epochs=epochs, digest=digest, workdir=workdir)
    runs = settings.workspace.runs
    challenger = model_scores(tracked_evaluate(settings, runs / run_id, "test")).get(metric)
    current = registry.champion(settings)
    champion_score = None
    if current is not None:
        version, champ_run = current
        champion_results = tracked_evaluate(settings, runs / champ_run, "test", digest=digest)
        champion_score = model_scores(champion_results).get(metric)
    decision = registry.decide(challenger, champion_score, metric)
    tracked_export(settings, runs / run_id)
    version = registry.register(settings, runs / run_id)
    if decision.promote:
        registry.promote(settings, version, decision.reason)
    log.info("nightly: run %s (version %s): %s", run_id, version, decision.reason)
    create_markdown_artifact(
        key="nightly",
        markdown=f"run `{run_id}`, registry version {version}: **{decision.reason}**",
    )
    return {
        "run": run_id,
        "version": version,
        "promoted": decision.promote,
        "reason": decision.reason,
        "challenger": challenger,
        "champion": champion_score,
    }


def run_flow(name: str, settings: Settings, **params):
    """Run flow ``name`` now with the task runner of ``settings``."""
    prefect_environment(settings)
    return FLOWS[name].with_options(task_runner=task_runner(settings))(**params)


FLOWS = {
    "ingest": ingest_flow,
    "lake-maintenance": lake_maintenance_flow,
    "build-dataset": build_dataset_flow,
    "train": train_flow,
    "evaluate": evaluate_flow,
    "benchmark": benchmark_flow,
    "nightly": nightly_flow,
}
