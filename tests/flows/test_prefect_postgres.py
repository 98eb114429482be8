"""Prefect on PostgreSQL, as the production stack runs it: a flow run from a fresh process
whose Prefect server keeps its state in the machine's PostgreSQL."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest


@pytest.mark.slow
def test_a_flow_run_is_recorded_in_postgres(postgres_db, tmp_path):
    import psycopg

    env = {
        **{k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "DVSE_"))},
        "PREFECT_HOME": str(tmp_path / "prefect"),
        "PREFECT_API_DATABASE_CONNECTION_URL": postgres_db.replace(
            "postgresql://", "postgresql+asyncpg://"
        ),
        "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "90",
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        "DO_NOT_TRACK": "true",
        "DVSE_WORKDIR": str(tmp_path / "w"),
    }
    res = subprocess.run(
        [sys.executable, "-m", "flows.cli", "flow", "ingest"],
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
        check=False,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert '"uploads": 0' in res.stdout  # an empty inbox: nothing to do, done
    with psycopg.connect(postgres_db, autocommit=True) as con:
        rows = con.execute(
            "SELECT f.name, r.state_type FROM flow_run r JOIN flow f ON f.id = r.flow_id"
        ).fetchall()
    assert rows == [("ingest", "COMPLETED")]
