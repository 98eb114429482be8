"""One Prefect test harness for every flow test (each entry costs about 15 s), and a
small simulated fleet to run the flows on."""

from __future__ import annotations

import os
import uuid

import pytest

from pipeline.simulate.config import FleetConfig, TripConfig

SMALL = FleetConfig(trips=TripConfig(minutes=(4.0, 6.0), min_minutes=3.0))


@pytest.fixture(scope="session")
def prefect_harness(tmp_path_factory):
    home = tmp_path_factory.mktemp("prefect-home")
    os.environ.setdefault("PREFECT_HOME", str(home))
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "true")
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=90):
        yield


@pytest.fixture(scope="session")
def fleet(tmp_path_factory):
    """Uploads of three simulated drivers (a quarter of an hour each), made once."""
    from pipeline.simulate.fleet import plan_fleet, simulate_fleet

    inbox = tmp_path_factory.mktemp("fleet")
    simulate_fleet(plan_fleet(3, 0.25, 5, "mixed", SMALL), SMALL, inbox, jobs=1)
    return inbox


@pytest.fixture(scope="session")
def dask_address():
    """The address of a Dask cluster of 2 worker processes, started once for the tests
    whose flows fan out on Dask (``orchestration.dask_address``): a flow on its own local
    cluster starts one per run, 2 processes that each import the platform anew (4 flow
    runs: 4 clusters). ``test_ingest_flow_on_a_local_dask_cluster`` keeps that path."""
    from distributed import LocalCluster

    cluster = LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    )
    yield cluster.scheduler_address
    cluster.close()


PG = "postgresql://postgres@127.0.0.1:5432"


@pytest.fixture
def postgres_db():
    """A fresh database on the machine's PostgreSQL (its URL), dropped afterwards; the
    test is skipped, saying so, where no PostgreSQL answers."""
    psycopg = pytest.importorskip("psycopg")
    name = f"dvse_test_{uuid.uuid4().hex[:10]}"
    try:
        admin = psycopg.connect(f"{PG}/postgres", connect_timeout=5, autocommit=True)
    except psycopg.OperationalError as exc:
        pytest.skip(f"no PostgreSQL at {PG}: {exc}")
    with admin.cursor() as cur:
        cur.execute(f"CREATE DATABASE {name}")
    yield f"{PG}/{name}"
    with admin.cursor() as cur:
        cur.execute(
            "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s", (name,)
        )
        cur.execute(f"DROP DATABASE IF EXISTS {name}")
    admin.close()
