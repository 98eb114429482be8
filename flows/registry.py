"""The MLflow model registry: DVSE versions and the ``champion`` alias.

Every registered version is the run's ONNX graph (model.export), logged with the ONNX
flavour to the run's own MLflow run and tagged with the run folder's id (``dvse_run``),
so ``dvse evaluate --run champion`` finds the folder the champion came from. Promotion
is champion/challenger (:func:`decide`): a challenger takes the alias only if it beats the
champion on the same test split.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from flows.tracking import connect_mlflow, logged_run
from model.runs import RunPaths
from pipeline.errors import DvseError

MODEL_NAME = "dvse"
CHAMPION = "champion"


def register(settings, run_dir: Path, name: str = MODEL_NAME) -> str:
    """Log the run's ONNX model and register it as a new version of ``name``: with its
    signature and an input example (one 10 s window), ONNX Runtime on the CPU as its
    provider, and the streaming step model (``model_step.onnx``, model.export_step) as an
    extra file of the same version, where the run has one."""
    import onnx
    from mlflow.models import infer_signature

    from model.export import example_inputs

    paths = RunPaths(run_dir)
    if not paths.onnx.exists():
        raise DvseError(f"run {run_dir.name}: no ONNX export yet (run `dvse export` first)")
    mlflow = connect_mlflow(settings)
    logged = logged_run(mlflow, run_dir)
    if logged is None:
        raise DvseError(f"run {run_dir.name}: not in the tracking store, cannot register it")
    example, outputs = example_inputs(paths.onnx)
    step = [str(paths.onnx_step)] if paths.onnx_step.exists() else None
    with logged:
        info = mlflow.onnx.log_model(
            onnx.load(paths.onnx),
            name="model",
            registered_model_name=name,
            signature=infer_signature(example, outputs),
            input_example=example,
            onnx_execution_providers=["CPUExecutionProvider"],
            extra_files=step,
        )
    version = str(info.registered_model_version)
    client = mlflow.MlflowClient()
    client.set_model_version_tag(name, version, "dvse_run", run_dir.name)
    return version


def champion(settings, name: str = MODEL_NAME) -> tuple[str, str] | None:
    """``(version, run folder id)`` of the champion, or ``None`` when there is none."""
    mlflow = connect_mlflow(settings)
    client = mlflow.MlflowClient()
    try:
        mv = client.get_model_version_by_alias(name, CHAMPION)
    except mlflow.exceptions.MlflowException:
        return None
    return str(mv.version), mv.tags.get("dvse_run", "")


def promote(settings, version: str, reason: str, name: str = MODEL_NAME) -> None:
    mlflow = connect_mlflow(settings)
    client = mlflow.MlflowClient()
    client.set_registered_model_alias(name, CHAMPION, version)
    client.set_model_version_tag(name, version, "promoted_because", reason)


def champion_run(settings, runs_dir: Path) -> Path:
    """The run folder of the champion (for ``--run champion``)."""
    found = champion(settings)
    if found is None:
        raise DvseError(
            f"no '{CHAMPION}' in the registry (model {MODEL_NAME!r}): run the nightly flow "
            "or `dvse promote --run RUN`"
        )
    version, run_id = found
    run_dir = runs_dir / run_id
    if not RunPaths(run_dir).best.exists():
        raise DvseError(f"champion version {version} names run {run_id!r}, not in {runs_dir}")
    return run_dir


def run_folder(settings, run: str) -> Path:
    """``latest``, ``champion`` or a run id (or unique prefix) to the run folder."""
    from model.runs import resolve_run

    runs = settings.workspace.require().runs
    return champion_run(settings, runs) if run == "champion" else resolve_run(runs, run)


@dataclass(frozen=True)
class Decision:
    promote: bool
    reason: str


def decide(challenger: float | None, current: float | None, metric: str) -> Decision:
    """Champion/challenger on one metric, lower is better; a tie keeps the champion."""
    if challenger is None:
        return Decision(False, f"the challenger has no {metric} (no test window?)")
    if current is None:
        return Decision(True, f"no champion yet; challenger {metric} {challenger:.3f}")
    if challenger < current:
        return Decision(True, f"challenger {metric} {challenger:.3f} beats champion {current:.3f}")
    return Decision(
        False,
        f"challenger {metric} {challenger:.3f} does not beat champion {current:.3f}: "
        "keeping the champion",
    )
