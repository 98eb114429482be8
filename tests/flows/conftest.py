"""One Prefect test harness for every flow test (each entry costs about 15 s), and a
small simulated fleet to run the flows on."""

from __future__ import annotations

import os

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
