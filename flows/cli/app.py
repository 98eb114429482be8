"""The ``dvse`` command line: one entry point to every stage of the platform.

Each command is a thin shell over functions in ``pipeline/``, ``model/`` and
``flows/services.py``; heavy imports happen inside the commands so that ``dvse --help``
stays instant. The commands live by group: data.py (simulate, ingest, splits, dataset),
query.py, models.py (train, evaluate, promote, export, benchmark), ops.py (config, flow,
serve), lake.py (the lake's tables), uploads.py (api, devices), decisions.py (uploads,
quarantine), drivers.py, demo.py; render.py prints, options.py holds what they share.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import click

from flows.cli import data, decisions, demo, drivers, lake, models, ops, query, uploads
from flows.cli.options import CONTEXT, State
from pipeline.errors import DvseError


@click.group(context_settings=CONTEXT)
@click.option(
    "--workdir",
    type=click.Path(path_type=Path, file_okay=False),
    default=None,
    help="Workspace folder for all state [env DVSE_WORKDIR; default ./dvse-work].",
)
@click.option(
    "--settings",
    "settings_file",
    type=click.Path(path_type=Path, dir_okay=False),
    default=None,
    help="Settings file, TOML [env DVSE_SETTINGS; default ./dvse.toml if present] "
    "(not a training config: that is `dvse train --config`).",
)
@click.option(
    "--config",
    "old_config",
    hidden=True,
    default=None,
    help="Renamed --settings.",
)
@click.version_option(package_name="dvse-platform", prog_name="dvse")
@click.pass_context
def cli(
    ctx: click.Context, workdir: Path | None, settings_file: Path | None, old_config: str | None
) -> None:
    """DVSE Platform: smartphone drives in, a vehicle-speed model and benchmarks out.

    Settings resolve from flags, then DVSE_* environment variables, then dvse.toml,
    then defaults; `dvse config show` prints the result.
    """
    if old_config is not None:
        raise click.UsageError(
            "the settings file is `dvse --settings FILE` now (`--config` belongs to "
            "`dvse train`: a training config)"
        )
    ctx.obj = State(workdir, settings_file)


for command in (
    ops.init,
    ops.config,
    data.simulate,
    data.ingest,
    data.splits,
    data.dataset,
    models.train,
    models.evaluate,
    models.promote,
    models.export_cmd,
    query.query,
    lake.lake,
    ops.flow_cmd,
    ops.serve,
    uploads.api,
    uploads.devices,
    decisions.uploads,
    decisions.quarantine,
    drivers.drivers,
    models.benchmark,
    demo.demo,
):
    cli.add_command(command)


def _log_warnings_to_stderr() -> None:
    """The platform's warnings (``logging``) as the CLI prints them: ``dvse: warning: ...``."""
    log = logging.getLogger("flows")
    if not any(getattr(h, "dvse", False) for h in log.handlers):
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("dvse: warning: %(message)s"))
        handler.dvse = True
        handler.setLevel(logging.WARNING)
        log.addHandler(handler)


def main(argv: list[str] | None = None) -> int:
    """Entry point: user errors print one line and exit non-zero, without a traceback."""
    args = sys.argv[1:] if argv is None else argv
    _log_warnings_to_stderr()
    try:
        rv = cli.main(args=args, prog_name="dvse", standalone_mode=False)
    except click.exceptions.NoArgsIsHelpError as exc:
        click.echo(exc.ctx.get_help() if exc.ctx else str(exc))
        return 0
    except click.UsageError as exc:
        cmd = exc.ctx.command_path if exc.ctx else "dvse"
        hint = f" (see '{cmd} --help')"
        click.echo(f"{cmd}: error: {exc.format_message()}{hint}", err=True)
        return exc.exit_code
    except click.ClickException as exc:
        click.echo(f"dvse: error: {exc.format_message()}", err=True)
        return exc.exit_code
    except click.exceptions.Abort:
        click.echo("dvse: aborted", err=True)
        return 130
    except DvseError as exc:
        click.echo(f"dvse: error: {exc}", err=True)
        return exc.exit_code
    except KeyboardInterrupt:
        click.echo("dvse: interrupted", err=True)
        return 130
    finally:
        if "pipeline.lake" in sys.modules:  # no Arrow scanner thread left to abort the exit
            sys.modules["pipeline.lake"].release()
    return rv if isinstance(rv, int) else 0
