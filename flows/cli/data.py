"""Data commands: simulate a fleet, ingest uploads, make splits, build the per-second
dataset (querying the lake: flows/cli/query.py)."""

from __future__ import annotations

import json
from pathlib import Path

import click

from flows.cli.options import CONTEXT, State, json_option, progress, quiet_option
from flows.cli.render import print_ingest, print_simulation
from pipeline.constants import SIM_FORMATS, SPLIT_KINDS, WINDOW_S
from pipeline.errors import DvseError


def run_simulation(
    settings,
    out: Path,
    drivers: int,
    hours: float,
    seed: int,
    fmt: str,
    jobs: int,
    as_zip: bool,
    imu_rate: float | None,
    quiet: bool,
):
    from pipeline.simulate.fleet import plan_fleet, simulate_fleet

    fleet_cfg = settings.simulate.fleet
    if imu_rate is not None:
        fleet_cfg = fleet_cfg.model_copy(
            update={"sensors": fleet_cfg.sensors.model_copy(update={"imu_rate_hz": imu_rate})}
        )
    specs = plan_fleet(drivers, hours, seed, fmt, fleet_cfg)
    # No auto-refresh thread: workers are forked from this process.
    with progress(
        "simulating",
        quiet,
        "trips · {task.fields[hours]:.2f} h simulated",
        remaining=True,
        auto_refresh=False,
    ) as bar:
        task = bar.add_task("sim", total=len(specs), hours=0.0)
        done_h = [0.0]

        def tick(res) -> None:
            done_h[0] += res.duration_s / 3600.0
            bar.update(task, advance=1, hours=done_h[0])
            bar.refresh()

        return simulate_fleet(specs, fleet_cfg, out, as_zip=as_zip, jobs=jobs, on_trip=tick)


@click.command(context_settings=CONTEXT)
@click.option(
    "--out",
    type=click.Path(path_type=Path, file_okay=False),
    default=None,
    help="Folder for the uploads [default: the workspace inbox].",
)
@click.option(
    "--drivers",
    type=click.IntRange(min=1),
    default=None,
    help="Number of drivers [settings: simulate.drivers].",
)
@click.option(
    "--hours",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Driving hours per driver, split into trips [settings: simulate.hours].",
)
@click.option(
    "--seed",
    type=click.IntRange(min=0),
    default=None,
    help="Seed of every random choice: same seed, same bytes.",
)
@click.option(
    "--format",
    "fmt",
    type=click.Choice(SIM_FORMATS),
    default=None,
    help="Upload format; 'mixed' gives each phone one of the three apps in turn.",
)
@click.option(
    "--zip",
    "as_zip",
    is_flag=True,
    help="Zip folder uploads (canonical, sensorlogger) as the apps' share sheets do.",
)
@click.option(
    "--imu-rate",
    type=click.FloatRange(min=20, max=1000),
    default=None,
    help="Force one IMU rate (Hz) for every phone [default: per device].",
)
@click.option(
    "--jobs",
    type=click.IntRange(min=0),
    default=None,
    help="Worker processes (0: one per CPU core).",
)
@json_option
@quiet_option
@click.pass_obj
def simulate(
    state: State, out, drivers, hours, seed, fmt, as_zip, imu_rate, jobs, as_json, quiet
) -> None:
    """Simulate a fleet of drivers and write one upload per trip, as phone apps would.

    Each upload gets an evaluation-only sidecar NAME.truth.parquet (true speed and
    phone pose at IMU rate); GnssLogger and Sensor Logger uploads also get the
    uploader's envelope NAME.upload.json (driver and device ids). Uploads already
    present are kept. See docs/upload-format.md and docs/simulator.md.
    """
    settings = state.settings()
    sim = settings.simulate
    out = out or settings.workspace.ensure().inbox
    summary = run_simulation(
        settings,
        out,
        drivers or sim.drivers,
        hours or sim.hours,
        sim.seed if seed is None else seed,
        fmt or sim.format,
        sim.jobs if jobs is None else jobs,
        as_zip,
        imu_rate,
        quiet or as_json,
    )
    print_simulation(summary, out, as_json)


def run_ingest(settings, paths: list[Path], quiet: bool, provenance=None):
    from pipeline.ingest import discover, ingest_uploads

    ws = settings.workspace.ensure()
    secret = settings.secret_bytes()
    cfg = settings.ingest
    try:
        uploads = discover(paths or [ws.inbox])
    except FileNotFoundError as exc:
        raise DvseError(str(exc)) from None
    with progress("ingesting", quiet, "{task.fields[name]}") as bar:
        task = bar.add_task("ingest", total=len(uploads), name="")
        return ingest_uploads(
            uploads,
            settings.open_lake(),
            settings.quarantine_store(),
            secret,
            cfg,
            on_upload=lambda p: bar.update(task, name=p.name[:40]),
            on_result=lambda _: bar.advance(task),
            provenance=provenance,
            batching=settings.batching(),
        )


@click.command(context_settings=CONTEXT)
@click.argument("paths", nargs=-1, type=click.Path(path_type=Path, exists=True))
@click.option(
    "--evaluation-only",
    is_flag=True,
    help="Never train or validate on these uploads: no split takes their trajectories; "
    "evaluate on them with `dvse evaluate --data evaluation`.",
)
@click.option(
    "--training-only",
    is_flag=True,
    help="Real labelled drives to train on and never score (e.g. the KITTI drives too short "
    "for an outage window): every split puts their windows in train, none in validation or "
    "test; vehicle-frame ones ride in a random phone pose with phone-grade noise "
    "(docs/datasets.md).",
)
@click.option(
    "--published",
    is_flag=True,
    help="A published data set (e.g. KITTI, a public phone recording): no privacy zones "
    "are cut (they would eat short drives); pseudonyms as always.",
)
@json_option
@quiet_option
@click.pass_obj
def ingest(
    state: State,
    paths: tuple[Path, ...],
    evaluation_only: bool,
    training_only: bool,
    published: bool,
    as_json: bool,
    quiet: bool,
) -> None:
    """Ingest uploads into the lake; bad ones go to quarantine with their reason.

    PATHS are uploads or folders of uploads (default: the workspace inbox). An upload
    is identified by its content hash: ingesting it again does nothing (its flags
    included). A lake holding uploads that an older version of a format's reader read
    gets a warning saying what has changed since (rebuild it to compare). See
    docs/lake.md.
    """
    from pipeline.ingest import Provenance

    if evaluation_only and training_only:
        raise click.UsageError("--evaluation-only and --training-only exclude each other")
    provenance = Provenance(
        evaluation_only=evaluation_only, training_only=training_only, published=published
    )
    from flows.services import warn_stale_readers

    settings = state.settings()
    results = run_ingest(settings, list(paths), quiet or as_json, provenance)
    print_ingest(results, as_json, warn_stale_readers(settings.open_lake()))


@click.command(context_settings=CONTEXT)
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option(
    "--kind",
    type=click.Choice(SPLIT_KINDS),
    default="trajectory",
    show_default=True,
    help="trajectory: 20 % of the drives (uploads) test, 20 % of the rest validation, "
    "each drive whole; traditional: windows 7:1:2 (leaky, for comparison); "
    "device/driver: whole groups per split.",
)
@click.option(
    "--window",
    "window_s",
    type=click.IntRange(min=1),
    default=WINDOW_S,
    show_default=True,
    help="Window length, seconds (1 s stride).",
)
@json_option
@click.pass_obj
def splits(state: State, seed: int, kind: str, window_s: int, as_json: bool) -> None:
    """Assign the lake's windows to train/val/test and store the split under its digest.

    The digest names the dataset version: the same seed on the same lake gives the same
    digest. The split becomes the one `dvse train` uses. Evaluation-only trajectories
    (`dvse ingest --evaluation-only`) are in no split. Queries: `dvse query
    stats_split_hours --param digest=DIGEST`.
    """
    from flows.services import make_split

    split, digest = make_split(state.existing(), kind, seed, window_s, latest=True)
    counts = split.counts()
    if as_json:
        click.echo(
            json.dumps(
                {
                    "digest": digest,
                    "kind": kind,
                    "seed": seed,
                    "window_s": window_s,
                    "windows": counts,
                },
                indent=2,
            )
        )
        return
    click.echo(f"split {kind} seed {seed} window {window_s} s: digest {digest}")
    for name in ("train", "val", "test"):
        click.echo(f"  {name:5s} {counts.get(name, 0):8d} windows")


@click.group(context_settings=CONTEXT)
def dataset() -> None:
    """Per-second training inputs on disk (model.features)."""


@dataset.command("build", context_settings=CONTEXT)
@quiet_option
@click.pass_obj
def dataset_build(state: State, quiet: bool) -> None:
    """Build shards for every trajectory of the lake that has none yet (incremental), at
    the model's rate (50 Hz: the only one the models read)."""
    from flows.services import warn_stale_readers
    from model.shards import build
    from pipeline.queries import sql_text

    settings = state.existing()
    ws = settings.workspace
    lake = settings.open_lake().init()
    warn_stale_readers(lake)
    n = lake.connect().sql(sql_text("count_trajectories")).fetchall()[0][0]
    root = ws.shards
    with progress("features", quiet) as bar:
        task = bar.add_task("build", total=n)
        summary = build(lake, root, on_trajectory=lambda *_: bar.advance(task))
    click.echo(
        f"dataset {root}: {summary.built} trajectories built "
        f"({summary.seconds / 3600:.2f} h, {summary.bytes / 1e6:.1f} MB), "
        f"{summary.skipped} already there"
    )
