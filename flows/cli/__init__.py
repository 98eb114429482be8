"""The ``dvse`` command line (the group and its entry point: flows/cli/app.py)."""

from flows.cli.app import cli, main

__all__ = ["cli", "main"]
