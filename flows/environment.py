"""Prefect's environment, set before Prefect is imported (its settings read the
environment at import): home in the workspace, API from the settings or the ephemeral
server, telemetry off, a startup timeout that a fresh database needs."""

from __future__ import annotations

import os

from pipeline.settings import Settings


def prefect_environment(settings: Settings) -> None:
    """Prefect's home in the workspace, its API the configured one (else the ephemeral
    server), telemetry off, and a startup timeout a fresh database needs."""
    ws = settings.workspace  # made or required by the command or flow that runs
    os.environ.setdefault("PREFECT_HOME", str(ws.prefect_home.resolve()))
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "true")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "90")
    if settings.prefect_api_url:
        os.environ["PREFECT_API_URL"] = settings.prefect_api_url
