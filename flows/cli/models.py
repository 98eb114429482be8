"""Model commands: train, evaluate, promote, export, benchmark."""

from __future__ import annotations

import json
from pathlib import Path

import click

from flows.cli.options import (
    CONTEXT,
    State,
    json_option,
    json_or_text,
    pairs,
    quiet_option,
    run_option,
)
from flows.cli.render import json_values, print_results
from pipeline.constants import MAX_CONTEXT_S, MIN_CONTEXT_S, MODEL_NAMES, SUITES
from pipeline.errors import BadValue, DvseError


def train_config(config_file: Path | None, overrides: tuple[str, ...], **flags):
    """TrainConfig from a TOML/JSON file, then ``key.sub=value`` overrides, then flags."""
    import tomllib

    from model.train import TrainConfig

    data: dict = {}
    if config_file is not None:
        text = config_file.read_text()
        try:
            data = json.loads(text) if config_file.suffix == ".json" else tomllib.loads(text)
        except (ValueError, tomllib.TOMLDecodeError) as exc:
            raise BadValue(f"{config_file}: not valid TOML/JSON ({exc})") from None
    nested: dict = {}
    for key, value in pairs(overrides, "--set", dotted=True):
        node = nested
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = json_or_text(value)
    given = {k: v for k, v in flags.items() if v is not None}
    return TrainConfig.layered(data, nested, given)


@click.command(context_settings=CONTEXT)
@click.option(
    "--model",
    "model_name",
    type=click.Choice(MODEL_NAMES),
    default=None,
    help="Model to train: DVSE, or a baseline of model.baselines (physics, deeptrack, "
    "vetorch and aiimu are trained in a PCA frame from the trajectory's first 100 s and "
    "evaluated in one from each outage's context; deepvip in the world frame per second)  "
    "[default: the config's arch, dvse].",
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(path_type=Path, dir_okay=False, exists=True),
    default=None,
    help="TrainConfig as TOML or JSON.",
)
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override a config field, e.g. --set model.use_mtn=false --set lr=3e-4.",
)
@click.option("--epochs", type=click.IntRange(min=1), default=None)
@click.option("--seed", type=click.IntRange(min=0), default=None, help="Training seed.")
@click.option(
    "--split-seed",
    type=click.IntRange(min=0),
    default=None,
    help="Make (or reuse) the trajectory split of this seed instead of the latest split.",
)
@click.option(
    "--digest",
    default=None,
    help="Train on this stored split (a digest or a unique prefix of one).",
)
@click.option("-q", "--quiet", is_flag=True, help="No progress (the per-epoch lines).")
@click.pass_obj
def train(
    state: State, model_name, config_file, overrides, epochs, seed, split_seed, digest, quiet
) -> None:
    """Train a model; the run lands in <workdir>/runs/ and is logged to MLflow.

    The data is the split you made last with `dvse splits` (or --digest, or a new
    trajectory split with --split-seed); which one is printed first. Evaluation-only
    trajectories (`dvse ingest --evaluation-only`) are in no split. Each epoch's line
    (n/N, ETA, losses, validation errors, the epoch's learning rate) goes to stderr.
    """
    from pipeline.splits import resolve

    if digest is not None and split_seed is not None:
        raise click.UsageError("--digest and --split-seed name two different splits: pick one")
    cfg = train_config(config_file, overrides, epochs=epochs, seed=seed, arch=model_name)
    settings = state.existing()
    digest, how = resolve(settings.open_lake().init(), digest, split_seed)
    click.echo(f"data: {how}")
    run = train_reporting(settings, cfg, digest, quiet)
    click.echo(
        f"run {run.name}: {run.run_dir} ({run.n_train} training windows, {run.n_train_real} "
        f"of them real; {run.n_val + run.n_val_real} validation windows, {run.n_val_real} "
        "of them real and scored apart; logged to MLflow)"
    )


def train_reporting(settings, cfg, digest: str | None, quiet: bool):
    """``tracked_train`` with its epochs on the progress reporter (a line each)."""
    from flows.cli.progress import Reporter
    from flows.services import tracked_train

    with Reporter("train", quiet) as progress:
        return tracked_train(
            settings,
            cfg,
            digest,
            on_epoch=lambda m: progress.note(epoch_line(m)),
            progress=progress,
        )


def epoch_line(m: dict) -> str:
    """An epoch's metrics as its progress line shows them (the epoch and its count come
    before): losses, validation errors and the learning rate the epoch trained with."""
    real = f"val_real_loss {m['val_real_loss']:.4f}  " if "val_real_loss" in m else ""
    errors = "".join(
        f"{k} {v:.3f} m/s  " for k, v in m.items() if k.startswith(("val_vel", "val_real_vel"))
    )
    return (
        f"train_loss {m['train_loss']:.4f}  val_loss {m['val_loss']:.4f}  {real}{errors}"
        f"lr {m['lr']:.1e}"
    )


def _selection(value: str) -> str:
    """``--data`` checked as it is parsed: a bad filter is a usage error (exit 2)."""
    from model.runs import selection_filters

    try:
        selection_filters(value)
    except DvseError as exc:
        raise click.BadParameter(str(exc), param_hint="--data") from None
    return value


@click.command(context_settings=CONTEXT)
@run_option()
@click.option(
    "--data",
    "selection",
    default="test",
    show_default=True,
    help="Comma-separated filters: 'test' / 'val' (the run's test / validation split), "
    "'evaluation' (evaluation-only data), 'real' / 'simulated' (the drives' origin), "
    "'format=NAME', 'frame=phone|vehicle'; e.g. evaluation,format=kitti or test,real.",
    callback=lambda ctx, param, value: _selection(value),
)
@click.option(
    "--placement",
    type=click.Choice(["as-recorded", "random"]),
    default="as-recorded",
    show_default=True,
    help="random: a seeded random phone pose and phone-grade noise per trajectory "
    "(tests placement robustness on vehicle-frame sources such as KITTI); a real phone "
    "recording, already a phone ride, stays as recorded.",
)
@click.option(
    "--seed",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="Seed of --placement random.",
)
@click.option(
    "--min-context",
    type=click.IntRange(min=0),
    default=MIN_CONTEXT_S,
    show_default=True,
    help="Seconds of IMU + GNSS a window needs before GNSS goes.",
)
@click.option(
    "--max-context",
    type=click.IntRange(min=0),
    default=MAX_CONTEXT_S,
    show_default=True,
    help="Seconds of context a model gets, at most.",
)
@click.option(
    "--grid-offset",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="Shift the grid of outage windows by this many seconds.",
)
@json_option
@quiet_option
@click.pass_obj
def evaluate(
    state: State,
    run: str,
    selection: str,
    placement: str,
    seed: int,
    min_context: int,
    max_context: int,
    grid_offset: int,
    as_json: bool,
    quiet: bool,
) -> None:
    """Outage protocol (docs/metrics.md): GNSS withheld for 30 s and 60 s after a context
    of IMU + GNSS; the model streamed second by second, beside constant_speed (the GNSS
    speed of the outage start, held) and the true-pose integration, on the same windows.

    Results go to the lake's results table: `dvse query leaderboard`. Progress (each
    stage per horizon: windows, the model streamed, the scores; n/N, ETA) goes to stderr.
    """
    from pydantic import ValidationError

    from flows.cli.progress import Reporter
    from flows.registry import run_folder
    from flows.services import tracked_evaluate
    from model.outage import OutageProtocol

    try:
        protocol = OutageProtocol(
            min_context_s=min_context, max_context_s=max_context, grid_offset_s=grid_offset
        )
    except ValidationError as exc:
        raise click.BadParameter(exc.errors()[0]["msg"], param_hint="--max-context") from None
    settings = state.existing()
    run_dir = run_folder(settings, run)
    placement_seed = seed if placement == "random" else None
    with Reporter("evaluate", quiet) as progress:
        results = tracked_evaluate(
            settings, run_dir, selection, placement_seed, protocol=protocol, progress=progress
        )
    if as_json:
        out = {"run": run_dir.name, "data": results["selection"], **results}
        click.echo(json.dumps(json_values(out), allow_nan=False))  # no NaN: null
        return
    print_results(run_dir.name, results)


@click.command(context_settings=CONTEXT)
@run_option("'latest' or a run id (or a unique prefix).")
@quiet_option
@click.pass_obj
def promote(state: State, run: str, quiet: bool) -> None:
    """Register a run's model (ONNX, exported first if needed) and make it the champion,
    whatever the current champion scores: the manual override of the nightly flow's
    champion/challenger rule. Progress (the export's stages, if it exports) goes to
    stderr."""
    from flows.cli.progress import Reporter
    from flows.registry import promote as set_champion
    from flows.registry import register, run_folder
    from flows.services import tracked_export
    from model.runs import RunPaths

    settings = state.existing()
    run_dir = run_folder(settings, run)
    with Reporter("promote", quiet) as progress:
        if not RunPaths(run_dir).onnx.exists():
            tracked_export(settings, run_dir, progress=progress)
        progress("MLflow registry", 0, 1)
        version = register(settings, run_dir)
        progress("MLflow registry", 1, 1)
    set_champion(settings, version, "promoted by hand (dvse promote)")
    click.echo(f"run {run_dir.name}: registered as dvse version {version}, now the champion")


@click.command("export", context_settings=CONTEXT)
@run_option()
@quiet_option
@click.pass_obj
def export_cmd(state: State, run: str, quiet: bool) -> None:
    """Export a run to ONNX (per-second inputs in, dv and v out; see model/export.py),
    checked against PyTorch with ONNX Runtime; DVSE also as its streaming step
    (model_step.onnx: one second and the state in; dv, the speed to show, its standard
    deviation and the state out; see
    model/export_step.py), checked closed loop over a whole test trajectory, GNSS in its
    first half (at most 120 s). Progress (each stage, the checks per window and per
    second; n/N, ETA) goes to stderr."""
    from flows.cli.progress import Reporter
    from flows.registry import run_folder
    from flows.services import tracked_export

    settings = state.existing()
    run_dir = run_folder(settings, run)
    with Reporter("export", quiet) as progress:
        r = tracked_export(settings, run_dir, progress=progress)
    o = r.onnx
    real = "n/a" if o.max_abs_diff_real is None else f"{o.max_abs_diff_real:.1e}"
    click.echo(
        f"{o.path}: {o.parameters} parameters, {o.file_bytes / 1e3:.0f} kB, "
        f"max |onnx - torch| {o.max_abs_diff_random:.1e} (random), {real} (real), "
        f"{o.latency_ms_per_window:.2f} ms per 10 s window (ONNX Runtime, 1 thread)"
    )
    if r.step is not None:
        s, peak = r.step, r.step_peak_memory_mb
        click.echo(
            f"{s.path}: step of one second, {s.state_floats} state values in "
            f"{s.state_tensors} tensors, max |onnx - torch| {s.max_abs_diff_speed:.1e} m/s "
            f"over {s.seconds_checked} s closed loop, {s.latency_ms_per_second:.2f} ms "
            f"per second, peak memory {peak or float('nan'):.1f} MiB"
        )


@click.command(context_settings=CONTEXT)
@click.option("--quick", is_flag=True, help="Every table, small: 3 epochs on 3000 windows.")
@click.option(
    "--suite",
    "suites",
    multiple=True,
    type=click.Choice(SUITES),
    help="Build only these tables (repeatable) [default: all].",
)
@click.option(
    "--entry",
    "entries",
    multiple=True,
    metavar="NAME",
    help="Only these entries of the tables (repeatable), e.g. --suite ablations "
    "--entry dvse --entry no_mtn [default: every entry].",
)
@click.option("--epochs", type=click.IntRange(min=1), default=None, help="Epochs per entry.")
@click.option(
    "--max-train-windows",
    type=click.IntRange(min=1),
    default=None,
    help="Seeded subsample of each training split.",
)
@click.option(
    "--seed", type=click.IntRange(min=0), default=0, show_default=True, help="First seed."
)
@click.option(
    "--seeds",
    type=click.IntRange(min=1),
    default=None,
    help="Training seeds per entry (seed, seed + 1, ...)  [default: 3; --quick: 1].",
)
@click.option("--split-seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.pass_obj
def benchmark(
    state: State, quick, suites, entries, epochs, max_train_windows, seed, seeds, split_seed
) -> None:
    """The paper's tables from one command: baselines, network variants, ablations,
    generalization (model.benchmark), each beside constant_speed.

    Every entry is trained with each seed and evaluated by the same harness (the outage
    protocol of docs/metrics.md) on the test split and on the evaluation-only data the
    lake holds (KITTI in a random phone pose, real phone recordings: `dvse ingest
    --evaluation-only`); nested MLflow runs under one parent in the 'benchmark'
    experiment; results in the lake's results table. Tables (mean ± std over seeds;
    Markdown, Parquet), findings (only where 95 % intervals say so) and bar charts go to
    <workdir>/benchmarks/ID/. Progress (n/N trainings, ETA, the one starting) goes to
    stderr.
    """
    from flows.cli.progress import Reporter
    from flows.services import tracked_benchmark
    from model.benchmark import BenchmarkConfig, selected

    kw = {
        k: v
        for k, v in {
            "epochs": epochs,
            "max_train_windows": max_train_windows,
            "seed": seed,
            "seeds": seeds,
            "split_seed": split_seed,
            "suites": tuple(suites) or SUITES,
            "entries": tuple(entries) or None,
        }.items()
        if v is not None
    }
    cfg = BenchmarkConfig.quick(**kw) if quick else BenchmarkConfig(**kw)
    try:
        selected(cfg)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--entry") from None
    with Reporter("benchmark") as progress:
        out = tracked_benchmark(
            state.existing(),
            cfg,
            on_entry=lambda done, total, what: progress(
                "trainings", done, total, note=f"next: {what}" if what else None
            ),
        )
    click.echo(out.text)
    click.echo(f"benchmark {out.id}: {out.dir}")
