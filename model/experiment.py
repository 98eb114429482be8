"""Runs: train a model on a split of the lake, evaluate it, keep everything in one folder.

    <workdir>/runs/<run_id>/config.json     the full TrainConfig, split digest, data
                           /checkpoints/    last.pt (resumable), best.pt (EMA weights)
                           /history.json    per-epoch metrics
                           /results.json    the evaluation of the test selection

The lake's ``results`` table receives every evaluation in long form, for analysts.
"""

from __future__ import annotations

import datetime as dt
import json
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from model.dataset import Shards, build
from model.evaluate import BREAKDOWN_KEY, REFERENCE_KEY, evaluate, model_predictor
from model.train import TrainConfig, train
from model.windows import WindowDataset
from model.zoo import build_model, model_name
from pipeline import atomic
from pipeline.errors import DvseError
from pipeline.lake import Lake

RATE = 50
WINDOW_S = 10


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
    def export_report(self) -> Path:
        return self.root / "export.json"

    def plots(self, selection: str) -> Path:
        return self.root / "plots" / selection_slug(selection)

    def results(self, selection: str) -> Path:
        return self.root / f"results-{selection_slug(selection)}.json"


def foreign_digest(digest: str | None, run_digest: str) -> str | None:
    """``digest`` when it names another split than the run's own, else ``None``."""
    return digest if digest is not None and digest != run_digest else None


def selection_label(selection: str, placement_seed: int | None, foreign: str | None = None) -> str:
    """How an evaluation's data is named in the lake, MLflow and the run folder: the
    selection, ``@<digest prefix>`` on another split's test set (``foreign``, see
    :func:`foreign_digest`), and the placement perturbation if any."""
    if foreign is not None:
        selection = f"{selection}@{foreign[:12]}"
    return selection if placement_seed is None else f"{selection};placement=random:{placement_seed}"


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
        raise DvseError(f"run {run!r}: {len(match)} runs match in {runs_dir} (expected one)")
    return match[0]


def train_run(
    lake: Lake,
    shards_root: Path,
    runs_dir: Path,
    cfg: TrainConfig,
    digest: str,
    on_epoch: Callable[[dict], None] | None = None,
    run_id: str | None = None,
    max_train_windows: int | None = None,
) -> Path:
    """Build features, train on the stored split ``digest``; returns the run folder.
    ``max_train_windows`` trains on a subsample (seeded by the training seed)."""
    build(lake, shards_root, RATE)
    alignment = build_model(cfg).alignment
    try:
        train_ds = WindowDataset.from_lake(lake, shards_root, digest, "train", alignment)
        val_ds = WindowDataset.from_lake(lake, shards_root, digest, "val", alignment)
    except LookupError as exc:
        raise DvseError(f"split {digest[:16]}: {exc} (simulate or ingest more data)") from None
    if max_train_windows is not None and len(train_ds) > max_train_windows:
        import random

        train_ds.windows = sorted(
            random.Random(cfg.seed).sample(train_ds.windows, max_train_windows)
        )
    paths = RunPaths(runs_dir / (run_id or new_run_id()))
    paths.root.mkdir(parents=True, exist_ok=True)
    atomic.write_bytes(
        paths.config,
        json.dumps(
            {
                "model": model_name(cfg),
                "train": cfg.model_dump(mode="json"),
                "dataset_digest": digest,
                "rate": RATE,
                "window_s": WINDOW_S,
                "n_train": len(train_ds),
                "n_val": len(val_ds),
            },
            indent=2,
        ).encode(),
    )
    result = train(cfg, train_ds, val_ds, paths.checkpoints, on_epoch=on_epoch)
    atomic.write_bytes(paths.history, json.dumps(result.history, indent=2).encode())
    return paths.root


def load_model(run_dir: Path) -> tuple[torch.nn.Module, dict]:
    paths = RunPaths(run_dir)
    meta = json.loads(paths.config.read_text())
    cfg = TrainConfig(**meta["train"])
    model = build_model(cfg)
    state = torch.load(paths.best, map_location="cpu", weights_only=False)
    model.load_state_dict(state["model"])
    return model.eval(), meta


def selected_trajectories(lake: Lake, digest: str, selection: str) -> list[str]:
    """``test``: the split's test trajectories; ``format=NAME``: every trajectory of a
    source format (e.g. ``format=kitti``)."""
    con = lake.connect()
    if selection == "test":
        sql = "SELECT DISTINCT trajectory_id FROM splits WHERE digest = $d AND split = 'test'"
        rows = con.sql(sql, params={"d": digest}).fetchall()
    elif selection.startswith("format="):
        rows = con.sql(
            "SELECT trajectory_id FROM trajectories WHERE source_format = $f",
            params={"f": selection.split("=", 1)[1]},
        ).fetchall()
    else:
        raise DvseError(f"data selection {selection!r}: expected 'test' or 'format=NAME'")
    return sorted(r[0] for r in rows)


def result_rows(lake: Lake, meta: dict, run_id: str, selection: str, results: dict) -> dict:
    """The long-form rows of one evaluation for the lake's ``results`` table: the model,
    the true-pose reference, and the model per breakdown group."""
    rows = []  # (model, reference, metric, value, breakdown, group)
    for key, ms in results.items():
        if key in (REFERENCE_KEY, BREAKDOWN_KEY):
            continue
        rows += [(meta["model"], key, m, v, "all", "") for m, v in sorted(ms.items())]
    for ref, ms in results.get(REFERENCE_KEY, {}).items():
        rows += [("true_pose_integration", ref, m, v, "all", "") for m, v in sorted(ms.items())]
    for group, by_ref in results.get(BREAKDOWN_KEY, {}).items():
        breakdown, _, value = group.partition("=")
        for ref, ms in by_ref.items():
            rows += [(meta["model"], ref, m, v, breakdown, value) for m, v in sorted(ms.items())]
    kinds = (
        lake.connect()
        .sql(
            "SELECT DISTINCT kind FROM splits WHERE digest = $d",
            params={"d": meta["dataset_digest"]},
        )
        .fetchall()
    )
    n = len(rows)
    return {
        "run_id": [run_id] * n,
        "model": [r[0] for r in rows],
        "selection": [selection] * n,
        "dataset_digest": [meta["dataset_digest"]] * n,
        "reference": [r[1] for r in rows],
        "metric": [r[2] for r in rows],
        "value": [float(r[3]) for r in rows],
        "split_kind": [kinds[0][0] if kinds else ""] * n,
        "breakdown": [r[4] for r in rows],
        "group_value": [r[5] for r in rows],
        "evaluated_at": [dt.datetime.now(dt.UTC)] * n,
    }


def selection_slug(selection: str) -> str:
    return selection.replace("=", "-").replace(";", "_").replace(":", "-")


def evaluate_run(
    lake: Lake,
    shards_root: Path,
    run_dir: Path,
    selection: str = "test",
    placement_seed: int | None = None,
    digest: str | None = None,
) -> dict[str, dict[str, float]]:
    """Evaluate on ``selection``; with ``placement_seed`` every trajectory first gets a
    seeded random phone pose and phone-grade noise (model.perturb); with ``digest``, the
    test split is that split's instead of the run's own (champion against challenger on
    the challenger's split); it is then named ``test@<digest prefix>``."""
    from model.perturb import random_placement

    model, meta = load_model(run_dir)
    if placement_seed is not None and model.alignment == "world":
        raise DvseError(
            f"{meta['model']}: --placement random rotates the IMU but not the magnetometer, "
            "so a world-aligned model cannot be evaluated that way"
        )
    foreign = foreign_digest(digest, meta["dataset_digest"])
    if foreign is not None:
        meta = {**meta, "dataset_digest": foreign}
    trajectories = selected_trajectories(lake, meta["dataset_digest"], selection)
    selection = selection_label(selection, placement_seed, foreign)
    if not trajectories:
        raise DvseError(f"data selection {selection!r}: no trajectory")
    build(lake, shards_root, meta["rate"])
    plots_dir = RunPaths(run_dir).plots(selection)
    plots_dir.mkdir(parents=True, exist_ok=True)
    results = evaluate(
        model_predictor(model),
        Shards(shards_root),
        trajectories,
        chunk=meta["window_s"],
        plots_dir=plots_dir,
        perturb=None if placement_seed is None else random_placement(placement_seed),
        reference=placement_seed is None,  # the reference needs the true pose
        alignment=model.alignment,
        with_raw=model.uses_raw,
        device_class=dict(
            lake.connect().sql("SELECT trajectory_id, device_class FROM trajectories").fetchall()
        ),
    )
    lake.write_results(
        run_dir.name, selection, result_rows(lake, meta, run_dir.name, selection, results)
    )
    atomic.write_bytes(
        RunPaths(run_dir).results(selection),
        json.dumps(results, indent=2).encode(),
    )
    return results
