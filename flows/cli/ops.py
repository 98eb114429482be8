"""Operations: the resolved settings, the Prefect flows run now or served on schedules."""

from __future__ import annotations

import json
import os

import click

from flows.cli.options import CONTEXT, State, json_or_text, pairs
from pipeline.constants import FLOW_NAMES


@click.group(context_settings=CONTEXT)
def config() -> None:
    """Inspect the resolved settings."""


@config.command("show", context_settings=CONTEXT)
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of TOML.")
@click.pass_obj
def config_show(state: State, as_json: bool) -> None:
    """Print the resolved settings and where they came from."""
    import tomli_w

    from pipeline.settings import config_file_path

    settings = state.settings()
    data = settings.model_dump(mode="json", exclude_none=True)
    data["resolved"] = {
        "mlflow_tracking_uri": settings.resolved_mlflow_uri,
        "lake": settings.lake_store().uri,
        "quarantine": settings.quarantine_store().uri,
        "workspace": {k: str(v) for k, v in settings.workspace.folders().items()},
    }
    if as_json:
        click.echo(json.dumps(data, indent=2))
        return
    src = config_file_path(state.settings_file)
    env = sorted(k for k in os.environ if k.startswith("DVSE_"))
    click.echo(f"# settings file: {src if src else 'none'}")
    click.echo(f"# environment: {', '.join(env) if env else 'no DVSE_* variables'}")
    click.echo(tomli_w.dumps(data), nl=False)


@click.command(context_settings=CONTEXT)
@click.pass_obj
def init(state: State) -> None:
    """Make the workspace (--workdir, DVSE_WORKDIR or ./dvse-work): its folders and its
    marker file, dvse-workspace.json. Every command that reads a workspace refuses a
    folder without one (exit 2), so that a mistyped --workdir trains or queries nothing;
    simulate, ingest, demo and api make one too. Idempotent."""
    ws = state.settings().workspace
    existed = ws.exists()
    ws.ensure()
    click.echo(f"workspace {ws.root.resolve()}: {'ready (it existed)' if existed else 'made'}")


@click.command("flow", context_settings=CONTEXT)
@click.argument("name", type=click.Choice(FLOW_NAMES))
@click.option(
    "--param",
    "params",
    multiple=True,
    metavar="KEY=VALUE",
    help="A flow parameter (VALUE as JSON where it parses, else a string), e.g. "
    "--param epochs=3 --param overrides='{\"lr\": 3e-4}'.",
)
@click.pass_obj
def flow_cmd(state: State, name: str, params: tuple[str, ...]) -> None:
    """Run one Prefect flow now (flows/orchestration.py), tracked by the Prefect server
    of the settings (embedded: an ephemeral one with its state in the workspace)."""
    from flows.environment import prefect_environment

    settings = state.settings()
    prefect_environment(settings)  # before Prefect is imported: it reads them at import
    _hand_settings_file_to_flows(state)
    import inspect

    from flows.orchestration import FLOWS, run_flow

    accepted = inspect.signature(FLOWS[name].fn).parameters
    kwargs: dict = {}
    for key, value in pairs(params, "--param"):
        if key not in accepted:
            raise click.BadParameter(
                f"{key!r}: flow {name} takes {', '.join(accepted)}", param_hint="--param"
            )
        kwargs[key] = json_or_text(value)
    if name == "ingest":  # makes a workspace on purpose, as `dvse ingest` does
        settings.workspace.ensure()
    else:
        settings.workspace.require()
    if state.workdir is not None:
        kwargs.setdefault("workdir", str(state.workdir))
    result = run_flow(name, settings, **kwargs)
    click.echo(json.dumps(result, indent=2, default=str))


@click.command(context_settings=CONTEXT)
@click.option(
    "--ingest-every",
    type=click.IntRange(min=1),
    default=900,
    show_default=True,
    help="Seconds between ingestion runs.",
)
@click.option(
    "--nightly-cron", default="0 2 * * *", show_default=True, help="When the nightly flow runs."
)
@click.pass_obj
def serve(state: State, ingest_every: int, nightly_cron: str) -> None:
    """Serve the deployments of prefect.yaml from this process, with no work pool: ingest
    every 15 minutes, nightly at 02:00 (the production stack runs the same flows from a
    `process` work pool instead). Runs until interrupted."""
    from flows.environment import prefect_environment

    settings = state.settings()
    settings.workspace.ensure()  # its ingestion makes one on purpose, as `dvse ingest`
    prefect_environment(settings)
    _hand_settings_file_to_flows(state)
    from prefect import serve as prefect_serve

    from flows.orchestration import ingest_flow, nightly_flow, task_runner

    ingest_flow = ingest_flow.with_options(task_runner=task_runner(settings))

    workdir = {"workdir": str(state.workdir)} if state.workdir is not None else {}
    click.echo(f"serving ingest (every {ingest_every} s) and nightly ({nightly_cron})")
    prefect_serve(
        ingest_flow.to_deployment(name="ingest", interval=ingest_every, parameters=workdir),
        nightly_flow.to_deployment(name="nightly", cron=nightly_cron, parameters=workdir),
    )


def _hand_settings_file_to_flows(state: State) -> None:
    """Flows resolve their settings themselves (from plain parameters, as a deployment
    runs them): a ``dvse --settings FILE`` reaches the flows run or served by this command
    as ``DVSE_SETTINGS``, set here, in the command, for its own process only."""
    if state.settings_file is not None:
        os.environ["DVSE_SETTINGS"] = str(state.settings_file.resolve())
