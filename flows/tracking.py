"""MLflow plumbing: the tracking store of the settings, experiments, the run a run folder
was logged to, and how configs, splits and results are written there.

The embedded default is ``sqlite:///<workdir>/mlflow.db`` with artifacts under
``<workdir>/mlartifacts``; the tracking URI (and telemetry off) is set when a command
connects, never at import. The use cases that log here live in flows/services.py; every
metric they log is named by :func:`mlflow_metric_name`, ``<group>/<metric>``
(docs/tracking.md).
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
from pathlib import Path

from model.runs import RunPaths

TRAINING = "training"
BENCHMARK = "benchmark"
log = logging.getLogger(__name__)


def connect_mlflow(settings):
    """MLflow, pointed at the settings' tracking store (its telemetry off unless the
    environment says otherwise)."""
    for key in ("DO_NOT_TRACK", "MLFLOW_DISABLE_TELEMETRY"):
        os.environ.setdefault(key, "true")  # before mlflow is imported
    import mlflow

    logging.getLogger("mlflow").setLevel(logging.WARNING)  # no schema-migration chatter

    if settings.mlflow_tracking_uri is None and settings.workspace.mlflow_db.is_file():
        relocate_artifacts(settings.workspace.mlflow_db, settings.workspace.mlartifacts)
    mlflow.set_tracking_uri(settings.resolved_mlflow_uri)
    return mlflow


# Where the embedded store (SQLite) records artifact locations: absolute file URIs
ARTIFACT_COLUMNS = (
    ("experiments", "artifact_location"),
    ("runs", "artifact_uri"),
    ("logged_models", "artifact_location"),
    ("model_versions", "source"),
    ("model_versions", "storage_location"),
)


def relocate_artifacts(db: Path, mlartifacts: Path) -> int:
    """Re-point the embedded store's artifact locations at this workspace's
    ``mlartifacts`` where they name another one's (the workspace was copied or moved:
    MLflow stores absolute locations, and would write the copy's artifacts into the
    original). Returns the rows changed; 0, touching nothing, where all are here."""
    import sqlite3

    new = mlartifacts.resolve().as_uri()
    con = sqlite3.connect(db)
    try:
        tables = {t for (t,) in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if "experiments" not in tables:
            return 0
        olds = {
            loc
            for (loc,) in con.execute("SELECT artifact_location FROM experiments")
            if loc and loc.startswith("file://") and loc.endswith("/mlartifacts") and loc != new
        }
        changed = 0
        with con:
            for old in olds:
                for table, column in ARTIFACT_COLUMNS:
                    if table not in tables or column not in {
                        c for _, c, *_ in con.execute(f"PRAGMA table_info({table})")
                    }:
                        continue
                    cur = con.execute(
                        f"UPDATE {table} SET {column} = ? || substr({column}, ?) "
                        f"WHERE substr({column}, 1, ?) = ?",
                        (new, len(old) + 1, len(old), old),
                    )
                    changed += cur.rowcount
        return changed
    finally:
        con.close()


def experiment_id(mlflow, settings, name: str) -> str:
    found = mlflow.get_experiment_by_name(name)
    if found is not None:
        return found.experiment_id
    location = None
    if settings.mlflow_tracking_uri is None:  # embedded: artifacts in the workspace
        location = settings.workspace.mlartifacts.resolve().as_uri()
    return mlflow.create_experiment(name, artifact_location=location)


def mlflow_metric_name(group: str, metric: str) -> str:
    """The name every metric the platform logs to MLflow has: ``<group>/<metric>``, where
    the group is the data the number is of (an evaluation's selection ``test``,
    ``val_real``, ``evaluation_format-kitti_placement-random-1``; the per-epoch ``train``,
    ``val``, ``val_real``; a benchmark block ``test_split``) or the thing measured
    (``onnx``, ``onnx_step``, ``uploads``): MLflow's UI charts each group in a section of
    its own. Characters MLflow refuses are replaced (``dvse@traditional`` ->
    ``dvse_at_traditional``, ``deeptrack[calibrated]`` -> ``deeptrack_calibrated``), and
    the group holds no ``/`` of its own."""

    def clean(part: str) -> str:
        return part.replace("@", "_at_").replace("[", "_").replace("]", "")

    return f"{clean(group).replace('/', '_')}/{clean(metric)}"


def grouped_metrics(group: str, values: dict) -> dict[str, float]:
    """``values`` (metric -> number) named by :func:`mlflow_metric_name`."""
    return {mlflow_metric_name(group, k): float(v) for k, v in values.items()}


# A training epoch's history keys (model.train) by group: ``val_real_loss`` ->
# ``val_real/loss``, ``val_vel_mae_10s`` -> ``val/vel_mae_10s``, ``train_loss`` ->
# ``train/loss``; the rest (``lr``, ``stage``) are the training's: ``train/lr``
EPOCH_GROUPS = ("val_real", "val", "train")


def epoch_metrics(metrics: dict) -> dict[str, float]:
    """One epoch of the training history as MLflow metrics (its ``epoch`` is the step)."""
    out: dict[str, float] = {}
    for key, value in metrics.items():
        if key == "epoch":
            continue
        group = next((g for g in EPOCH_GROUPS if key.startswith(f"{g}_")), "train")
        out |= grouped_metrics(group, {key.removeprefix(f"{group}_"): value})
    return out


def flatten(d: dict, prefix: str = "") -> dict[str, str]:
    """A nested config as MLflow params: ``model.use_mtn`` -> ``"True"``."""
    out: dict[str, str] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = json.dumps(v) if isinstance(v, list | tuple) else str(v)
    return out


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).resolve().parents[1],
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return out.stdout.strip() or "unknown"


def log_split(mlflow, lake, digest: str) -> None:
    """The dataset version as an MLflow input: the lake's ``splits`` Delta table at the
    version that holds the split, the split kind, its digest and the lake versions it
    was made from."""
    from mlflow.data.delta_dataset_source import DeltaDatasetSource
    from mlflow.data.meta_dataset import MetaDataset

    from pipeline.queries import sql_text

    rows = lake.connect().sql(sql_text("split_summary"), params={"digest": digest}).fetchall()
    kind, seed, window_s, versions = rows[0][:4] if rows else ("unknown", -1, -1, None)
    ds = MetaDataset(
        source=DeltaDatasetSource(
            path=lake.table_uri("splits"), delta_table_version=lake.version("splits")
        ),
        name=f"{kind}-split-seed{seed}",
        digest=digest[:16],
    )
    tags = {"split_kind": kind, "split_seed": str(seed), "window_s": str(window_s)}
    tags["lake_versions"] = versions or ""
    tags.update({f"windows_{r[4]}": str(r[5]) for r in rows})
    mlflow.log_input(ds, context="training", tags={**tags, "split_digest": digest})


def log_evaluation_data(mlflow, lake, selection: str, digest: str, protocol: dict) -> None:
    """The data an evaluation scored as an MLflow input (``context="evaluation"``): the
    lake's ``trajectories`` Delta table at the version read, the data selection, the split
    it draws on and the protocol's window counts."""
    import hashlib

    from mlflow.data.delta_dataset_source import DeltaDatasetSource
    from mlflow.data.meta_dataset import MetaDataset

    ds = MetaDataset(
        source=DeltaDatasetSource(
            path=lake.table_uri("trajectories"),
            delta_table_version=lake.version("trajectories"),
        ),
        name=f"evaluation-{selection}",
        digest=hashlib.sha256(f"{selection}:{digest}".encode()).hexdigest()[:16],
    )
    tags = {"selection": selection, "split_digest": digest}
    tags |= {k: str(v) for k, v in protocol.items() if k.startswith("windows_")}
    mlflow.log_input(ds, context="evaluation", tags=tags)


def logged_run_id(run_dir: Path) -> str | None:
    """The MLflow run id a run folder was logged to (``None``: never logged)."""
    link = RunPaths(run_dir).mlflow_link
    return json.loads(link.read_text())["run_id"] if link.exists() else None


def logged_run(mlflow, run_dir: Path):
    """The MLflow run a run folder was logged to, resumed; ``None`` (with a warning) when
    the folder has none or the tracking store does not know it (a copied run folder)."""
    run_id = logged_run_id(run_dir)
    if run_id is None:
        return None
    try:
        mlflow.get_run(run_id)
    except mlflow.exceptions.MlflowException:
        log.warning(
            "MLflow run %s of %s is not in %s; not logging there",
            run_id,
            run_dir.name,
            mlflow.get_tracking_uri(),
        )
        return None
    return mlflow.start_run(run_id=run_id, nested=mlflow.active_run() is not None)


def results_markdown(run: str, selection: str, results: dict) -> str:
    from model.evaluate import result_columns

    cols = result_columns(results)
    lines = [
        f"### run {run}, data {selection}",
        "",
        "| metric | " + " | ".join(label for label, _, _ in cols) + " |",
        "|---|" + "---|" * len(cols),
    ]
    for k in sorted({k for _, _, ms in cols for k in ms}):
        lines.append(
            f"| {k} | " + " | ".join(f"{ms.get(k, float('nan')):.3f}" for _, _, ms in cols) + " |"
        )
    return "\n".join(lines) + "\n"
