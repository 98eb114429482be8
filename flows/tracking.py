"""MLflow wiring: runs of ``model.experiment`` logged to the tracking store of the settings.

The embedded default is ``sqlite:///<workdir>/mlflow.db`` with artifacts under
``<workdir>/mlartifacts``; the tracking URI is set when a command runs, never at import.
Each training run records the full config (params), the git commit, the dataset digest,
per-epoch metrics with stable names (``train_loss``, ``val_loss``,
``val_vel_mae_window``), and its artifacts; each evaluation adds ``<reference>_<metric>``
metrics (``gnss_vel_mae_60s`` ...) and a Markdown results table.
"""

from __future__ import annotations

import json
import os
import subprocess
from collections.abc import Callable
from pathlib import Path

from model.experiment import RunPaths, selection_label

TRAINING = "training"
for _key, _value in (("DO_NOT_TRACK", "true"), ("MLFLOW_DISABLE_TELEMETRY", "true")):
    os.environ.setdefault(_key, _value)


def _mlflow(settings):
    import logging

    import mlflow

    logging.getLogger("mlflow").setLevel(logging.WARNING)  # no schema-migration chatter

    mlflow.set_tracking_uri(settings.resolved_mlflow_uri)
    return mlflow


def _experiment(mlflow, settings, name: str) -> str:
    found = mlflow.get_experiment_by_name(name)
    if found is not None:
        return found.experiment_id
    location = None
    if settings.mlflow_tracking_uri is None:  # embedded: artifacts in the workspace
        location = settings.workspace.mlartifacts.resolve().as_uri()
    return mlflow.create_experiment(name, artifact_location=location)


def _flatten(d: dict, prefix: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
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


def tracked_train(
    settings,
    cfg,
    split_seed: int,
    digest: str | None,
    on_epoch: Callable[[dict], None] | None = None,
) -> Path:
    from model.experiment import RATE, new_run_id, train_run
    from model.zoo import model_name
    from pipeline.lake import Lake

    mlflow = _mlflow(settings)
    ws = settings.workspace.ensure()
    lake = Lake(ws.lake).init()
    run_id = new_run_id()
    with mlflow.start_run(
        experiment_id=_experiment(mlflow, settings, TRAINING), run_name=run_id
    ) as active:
        mlflow.log_params(_flatten(cfg.model_dump(mode="json")))
        mlflow.set_tags({"git_commit": git_commit(), "model": model_name(cfg), "dvse_run": run_id})

        def log(metrics: dict) -> None:
            mlflow.log_metrics(
                {k: float(v) for k, v in metrics.items() if k != "epoch"},
                step=int(metrics["epoch"]),
            )
            if on_epoch:
                on_epoch(metrics)

        run_dir = train_run(
            lake,
            ws.datasets / f"rate{RATE}",
            ws.runs,
            cfg,
            split_seed,
            digest,
            on_epoch=log,
            run_id=run_id,
        )
        paths = RunPaths(run_dir)
        meta = json.loads(paths.config.read_text())
        mlflow.log_params(
            {
                "dataset_digest": meta["dataset_digest"],
                "n_train_windows": meta["n_train"],
                "n_val_windows": meta["n_val"],
            }
        )
        mlflow.log_artifact(str(paths.config))
        mlflow.log_artifact(str(paths.history))
        mlflow.log_artifact(str(paths.best), "model")
        paths.mlflow_link.write_text(json.dumps({"run_id": active.info.run_id}))
    return run_dir


def _logged_run(mlflow, run_dir: Path):
    """The MLflow run a run folder was logged to, resumed; ``None`` (with a warning) when
    the folder has none or the tracking store does not know it (a copied run folder)."""
    import sys

    link = RunPaths(run_dir).mlflow_link
    if not link.exists():
        return None
    run_id = json.loads(link.read_text())["run_id"]
    try:
        mlflow.get_run(run_id)
    except mlflow.exceptions.MlflowException:
        print(
            f"dvse: warning: MLflow run {run_id} of {run_dir.name} is not in "
            f"{mlflow.get_tracking_uri()}; not logging there",
            file=sys.stderr,
        )
        return None
    return mlflow.start_run(run_id=run_id)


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


def tracked_evaluate(
    settings, run_dir: Path, selection: str, placement_seed: int | None = None
) -> dict:
    from model.evaluate import result_columns
    from model.experiment import RATE, evaluate_run, selection_slug
    from pipeline.lake import Lake

    ws = settings.workspace.ensure()
    results = evaluate_run(
        Lake(ws.lake).init(), ws.datasets / f"rate{RATE}", run_dir, selection, placement_seed
    )
    selection = selection_label(selection, placement_seed)
    mlflow = _mlflow(settings)
    logged = _logged_run(mlflow, run_dir)
    if logged is not None:
        with logged:
            tag = "" if selection == "test" else selection_slug(selection) + "_"
            mlflow.log_metrics(
                {
                    f"{tag}{prefix}_{k}": v
                    for _, prefix, ms in result_columns(results)
                    for k, v in ms.items()
                }
            )
            name = selection_slug(selection)
            mlflow.log_text(
                results_markdown(run_dir.name, selection, results), f"results/{name}.md"
            )
            plots = RunPaths(run_dir).plots(selection)
            if plots.is_dir():
                mlflow.log_artifacts(str(plots), f"plots/{name}")
    return results


def tracked_export(settings, run_dir: Path) -> dict:
    """ONNX export of a run, checked on random inputs and on 30 s of its test data."""
    import numpy as np

    from model.dataset import Shards
    from model.experiment import RATE, load_model, selected_trajectories
    from model.export import export, report_dict
    from pipeline.lake import Lake

    ws = settings.workspace.ensure()
    model, meta = load_model(run_dir)
    lake = Lake(ws.lake).init()
    real = v_r = raw = None
    tids = selected_trajectories(lake, meta["dataset_digest"], "test")
    if tids:
        s = Shards(ws.datasets / f"rate{RATE}").get(tids[0])
        n = min(30, s["features"].shape[0])
        real = np.asarray(s["features"][:n])[None]
        raw = np.asarray(s["raw"][:n])[None]
        v_r = np.nan_to_num(np.asarray(s["labels"][:1, 0]), nan=0.0).reshape(1, 1)
    paths = RunPaths(run_dir)
    report = report_dict(export(model, paths.onnx, real, v_r, real_raw=raw))
    paths.export_report.write_text(json.dumps(report, indent=2))
    mlflow = _mlflow(settings)
    logged = _logged_run(mlflow, run_dir)
    if logged is not None:
        with logged:
            mlflow.log_artifact(str(paths.onnx), "onnx")
            mlflow.log_metrics(
                {
                    f"onnx_{k}": float(v)
                    for k, v in report.items()
                    if isinstance(v, int | float) and v is not None
                }
            )
    return report
