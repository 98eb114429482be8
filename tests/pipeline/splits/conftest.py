"""A synthetic lake whose trajectories, devices and labels are known exactly
(pipeline.simulate.synthetic_lake, re-exported here for the split tests)."""

from __future__ import annotations

import pytest

from pipeline.simulate.synthetic_lake import make_lake

__all__ = ["make_lake", "synthetic_lake"]


@pytest.fixture(scope="module")
def synthetic_lake(tmp_path_factory):
    return make_lake(tmp_path_factory.mktemp("lake"))
