"""What the commands share: the context, the state the group hands down, the options
declared once, ``KEY=VALUE`` parsing and the progress bar."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

CONTEXT = {"help_option_names": ["-h", "--help"], "max_content_width": 100}


class State:
    """What the group resolves for its commands: the workdir and the settings file."""

    def __init__(self, workdir: Path | None, settings_file: Path | None = None) -> None:
        self.workdir = workdir
        self.settings_file = settings_file

    def settings(self, **overrides: Any):
        from pipeline.settings import load_settings

        return load_settings(settings_file=self.settings_file, workdir=self.workdir, **overrides)

    def existing(self, **overrides: Any):
        """The settings of a workspace that must exist already (pipeline.settings.
        Workspace.require: any other folder is refused, exit 2, nothing created)."""
        settings = self.settings(**overrides)
        settings.workspace.require()
        return settings

    def of_lake(self):
        """The settings of a command that reads only the lake: the workspace must exist
        where the lake is the workspace's own (``lake.uri`` unset); a lake configured
        elsewhere (``s3://...``, a folder) is checked by opening it."""
        settings = self.settings()
        if settings.lake.uri is None:
            settings.workspace.require()
        return settings


def run_option(
    help_text: str = "'latest', 'champion' (the registry's alias) or a run id "
    "(or a unique prefix).",
):
    return click.option("--run", "run", default="latest", show_default=True, help=help_text)


json_option = click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
quiet_option = click.option("-q", "--quiet", is_flag=True, help="No progress bar.")


def pairs(items: tuple[str, ...], hint: str, dotted: bool = False) -> list[tuple[str, str]]:
    """``KEY=VALUE`` items as (key, value) text; a key is an identifier (``dotted``: a
    dotted path of them, ``model.use_mtn``). A malformed item is a usage error naming
    ``hint``, the option."""
    out = []
    for item in items:
        key, sep, value = item.partition("=")
        parts = key.split(".") if dotted else [key]
        if not sep or not all(p.isidentifier() for p in parts):
            raise click.BadParameter(f"{item!r}: expected KEY=VALUE", param_hint=hint)
        out.append((key, value))
    return out


def json_or_text(value: str) -> Any:
    """A value as JSON where it parses (``3``, ``true``, ``{"lr": 3e-4}``), else the text."""
    try:
        return json.loads(value)
    except ValueError:
        return value


def progress(label: str, quiet: bool, *columns, remaining: bool = False, auto_refresh=True):
    """The house progress bar on stderr: label, bar, done/total, ``columns``, elapsed
    (flows/cli/progress.py, where the commands' progress lives)."""
    from flows.cli.progress import bar

    return bar(label, quiet, *columns, remaining=remaining, auto_refresh=auto_refresh)
