"""``dvse demo``: the whole platform once, on the embedded default."""

from __future__ import annotations

import click

from flows.cli.data import run_ingest, run_simulation
from flows.cli.options import CONTEXT, State, quiet_option
from flows.cli.render import print_ingest, print_query, print_results, print_simulation

LEADERBOARD_COLUMNS = (
    "model",
    "vel_mae_30s",
    "vel_mae_60s",
    "constant_speed_vel_mae_60s",
    "skill_60s",
    "dist_mae_60s",
)


@click.command(context_settings=CONTEXT)
@click.option("--drivers", type=click.IntRange(min=1), default=3, show_default=True)
@click.option(
    "--hours",
    type=click.FloatRange(min=0, min_open=True),
    default=0.2,
    show_default=True,
    help="Driving hours per driver.",
)
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option(
    "--epochs",
    type=click.IntRange(min=1),
    default=10,
    show_default=True,
    help="DVSE training epochs (the demo's model is not meant to be good).",
)
@quiet_option
@click.pass_obj
def demo(state: State, drivers: int, hours: float, seed: int, epochs: int, quiet: bool) -> None:
    """Run the whole platform once on the embedded default (local files only).

    Stage 1: simulate a small fleet (all three upload formats) into the workspace inbox.
    Stage 2: ingest the inbox into the lake and show what landed.
    Stage 3: assign the trajectory split and build the per-second training inputs.
    Stage 4: train DVSE briefly and the physics baseline (logged to MLflow), evaluate both
    with the outage protocol, export DVSE to ONNX and register it (the first one becomes
    the champion), print the leaderboard. The scheduled version of this chain is the
    nightly flow (`dvse flow nightly`, `dvse serve`).
    """
    from flows.cli.models import train_reporting
    from flows.cli.progress import Reporter
    from flows.registry import champion, promote, register
    from flows.services import build_dataset, tracked_evaluate, tracked_export, tracked_train
    from model.train import TrainConfig
    from pipeline.queries import sql_text

    settings = state.settings()
    ws = settings.workspace.ensure()
    click.echo(f"workspace: {ws.root.resolve()}")
    summary = run_simulation(
        settings, ws.inbox, drivers, hours, seed, "mixed", 0, False, None, quiet
    )
    print_simulation(summary, ws.inbox, False)
    results = run_ingest(settings, [ws.inbox], quiet)
    print_ingest(results, False)
    lake = settings.open_lake()
    con = lake.connect()
    hours_in_lake = con.sql(sql_text("trajectory_hours")).fetchall()[0][0]
    click.echo(f"lake: {hours_in_lake:.2f} h of trajectories in {lake.uri}")
    built = build_dataset(settings, "trajectory", seed, latest=True)
    digest, counts = built.digest, built.split.counts()
    click.echo(
        f"split: trajectory, seed {seed}, digest {digest[:16]}: "
        + ", ".join(f"{k} {counts.get(k, 0)} windows" for k in ("train", "val", "test"))
    )
    click.echo(
        f"dataset: {built.shards.built} trajectories built, {built.shards.skipped} already "
        f"there ({ws.shards})"
    )
    cfg = TrainConfig(epochs=epochs, batch_size=128, seed=seed)
    run_dir = train_reporting(settings, cfg, digest, quiet).run_dir
    click.echo(f"run {run_dir.name} ({epochs} epochs: a demo, not a trained model)")
    with Reporter("evaluate", quiet) as progress:
        dvse_results = tracked_evaluate(settings, run_dir, "test", progress=progress)
    print_results(run_dir.name, dvse_results)
    with Reporter("export", quiet) as progress:
        onnx = tracked_export(settings, run_dir, progress=progress).onnx
    click.echo(
        f"onnx: {onnx.path} ({onnx.parameters} parameters, max |onnx - torch| "
        f"{onnx.max_abs_diff_random:.1e})"
    )
    physics = tracked_train(settings, TrainConfig(arch="physics", seed=seed), digest).run_dir
    with Reporter("evaluate", quiet) as progress:
        tracked_evaluate(settings, physics, "test", progress=progress)
    click.echo(f"run {physics.name}: the physics baseline (PCA alignment, no learning)")
    version = register(settings, run_dir)
    if champion(settings) is None:
        promote(settings, version, "the demo's first DVSE")
    click.echo(f"registry: dvse version {version}; champion: version {champion(settings)[0]}")
    print_query(
        "leaderboard",
        "leaderboard: latest run per model, test split, against GNSS (m/s, m)",
        settings,
        LEADERBOARD_COLUMNS,
    )
    click.echo("demo: done (simulate, ingest, dataset, train DVSE and physics, evaluate, export).")
    click.echo("try: dvse query leaderboard | dvse query by_speed_band | dvse benchmark --quick")
    click.echo(f"     mlflow ui --backend-store-uri {settings.resolved_mlflow_uri}")
