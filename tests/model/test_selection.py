"""Data selections of an evaluation, and the split a training uses."""

import pytest

from model.runs import selected_trajectories
from pipeline.errors import DvseError
from pipeline.splits import assign, resolve, write
from tests.pipeline.splits.conftest import make_lake


@pytest.fixture
def lake(tmp_path):
    return make_lake(tmp_path / "lake", n_traj=12, evaluation_only=frozenset({0, 5}))


def test_selections_are_filters_that_all_hold(lake):
    digest = write(lake, assign(lake, "trajectory", seed=1))
    test = selected_trajectories(lake, digest, "test")
    assert test and not {"t000", "t005"} & set(test)  # evaluation-only: in no split
    assert selected_trajectories(lake, digest, "evaluation") == ["t000", "t005"]
    assert selected_trajectories(lake, digest, "evaluation,format=canonical") == ["t000", "t005"]
    assert selected_trajectories(lake, digest, "evaluation, frame=vehicle") == []
    assert len(selected_trajectories(lake, digest, "format=canonical")) == 12
    for bad in ("train", "format=", "evaluation,speed=3"):
        with pytest.raises(DvseError, match="is not one of test, val, evaluation"):
            selected_trajectories(lake, digest, bad)


def test_validation_and_origin_select_the_real_drives_of_a_split(tmp_path):
    """`val` is the validation split; `real` / `simulated` the drives' origin: the real
    validation and test blocks of the benchmark are `val,real` and `test,real`."""
    real = frozenset({1, 2, 3, 4, 5})
    lake = make_lake(tmp_path / "lake", n_traj=25, real=real)
    digest = write(lake, assign(lake, "trajectory", seed=2))
    rows = (
        lake.connect()
        .sql(
            "SELECT DISTINCT trajectory_id, split FROM splits WHERE digest = $d",
            params={"d": digest},
        )
        .fetchall()
    )
    split_of = dict(rows)
    real_ids = {f"t{i:03d}" for i in real}
    for part in ("val", "test"):
        expect = sorted(t for t, s in split_of.items() if s == part and t in real_ids)
        assert expect and selected_trajectories(lake, digest, f"{part},real") == expect
        sim = selected_trajectories(lake, digest, f"{part},simulated")
        assert sim and not set(sim) & real_ids
        assert sorted(sim + expect) == selected_trajectories(lake, digest, part)


def test_training_uses_the_latest_split_a_digest_or_a_seed(lake):
    made, how = resolve(lake)  # nothing made yet: seed 0, and it becomes the latest
    assert "no split made yet" in how and lake.latest_split()["digest"] == made
    other = write(lake, assign(lake, "traditional", seed=4), latest=True)
    assert resolve(lake) == (
        other,
        f"split traditional seed 4 {other[:16]} (the latest `dvse splits`)",
    )
    assert resolve(lake, digest=made[:8])[0] == made
    seeded, how = resolve(lake, seed=9)
    assert "--split-seed" in how and lake.latest_split()["digest"] == other  # unchanged
    with pytest.raises(DvseError, match="0 stored splits match"):
        resolve(lake, digest="ffff0000")
    assert seeded not in (made, other)
