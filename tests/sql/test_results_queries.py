"""The analysts' queries (sql/results_*.sql) over a lake with known results."""

import datetime as dt

import pytest

from pipeline.lake import Lake
from pipeline.queries import named_query


def _write(
    lake, run, model, when, values, split_kind="trajectory", groups=None, floor=5.0, digest="d"
):
    """A model's evaluation and, in the same run, constant_speed's on the same windows."""
    rows = [(model, "gnss", m, v, "all", "") for m, v in values.items()]
    rows += [(model, "gnss", "skill_60s", 1 - values["vel_mae_60s"] / floor, "all", "")]
    rows += [(model, "truth", "vel_mae_60s", values["vel_mae_60s"] + 0.1, "all", "")]
    rows += [("constant_speed", "gnss", "vel_mae_60s", floor, "all", "")]
    rows += [("true_pose_integration", "gnss", "vel_mae_60s", floor - 0.5, "all", "")]
    for (breakdown, group), v in (groups or {}).items():
        rows += [(model, "gnss", "vel_mae_60s", v, breakdown, group)]
        rows += [(model, "gnss", "windows_60s", 7.0, breakdown, group)]
        rows += [("constant_speed", "gnss", "vel_mae_60s", floor + 1, breakdown, group)]
    n = len(rows)
    lake.write_results(
        run,
        "test",
        {
            "run_id": [run] * n,
            "model": [r[0] for r in rows],
            "selection": ["test"] * n,
            "dataset_digest": [digest * 64] * n,
            "reference": [r[1] for r in rows],
            "metric": [r[2] for r in rows],
            "value": [r[3] for r in rows],
            "split_kind": [split_kind] * n,
            "breakdown": [r[4] for r in rows],
            "group_value": [r[5] for r in rows],
            "evaluated_at": [when] * n,
        },
    )


@pytest.fixture
def lake(tmp_path):
    lake = Lake(tmp_path / "lake").init()
    t0 = dt.datetime(2026, 12, 1, tzinfo=dt.UTC)
    day = dt.timedelta(days=1)
    _write(lake, "r1", "dvse", t0, {"vel_mae_60s": 3.0, "dist_mae_60s": 150.0})
    _write(
        lake,
        "r2",
        "dvse",
        t0 + day,
        {"vel_mae_60s": 2.5, "dist_mae_60s": 120.0},
        groups={("device_class", "phone_low"): 3.5, ("device_class", "phone_high"): 2.0},
    )
    _write(lake, "r3", "physics", t0, {"vel_mae_60s": 2.8, "dist_mae_60s": 140.0}, floor=4.0)
    _write(lake, "r4", "dvse", t0, {"vel_mae_60s": 1.2, "dist_mae_60s": 60.0}, "traditional")
    return lake


def _rows(lake, name):
    rel = lake.connect().sql(named_query(name))
    return [dict(zip(rel.columns, r, strict=True)) for r in rel.fetchall()]


def test_leaderboard_ranks_each_models_latest_run_per_split_kind(lake):
    rows = _rows(lake, "leaderboard")
    assert [(r["model"], r["split_kind"], r["run_id"]) for r in rows] == [
        ("dvse", "traditional", "r4"),
        ("dvse", "trajectory", "r2"),  # the latest dvse run, not its better-or-worse past
        ("physics", "trajectory", "r3"),
    ]  # the references are not ranked as models: they stand beside each model
    assert rows[1]["vel_mae_60s"] == 2.5 and rows[1]["truth_vel_mae_60s"] == 2.6
    # each beside the floor of its own evaluation, and its skill
    assert rows[1]["constant_speed_vel_mae_60s"] == 5.0 and rows[1]["skill_60s"] == 0.5
    assert rows[1]["true_pose_vel_mae_60s"] == 4.5
    assert rows[2]["constant_speed_vel_mae_60s"] == 4.0 and rows[2]["skill_60s"] == 0.3


def test_change_compares_the_latest_run_with_the_one_before(lake):
    assert {r["model"] for r in _rows(lake, "change")} == {"dvse"}
    rows = {r["metric"]: r for r in _rows(lake, "change")}
    assert rows["vel_mae_60s"]["previous"] == 3.0 and rows["vel_mae_60s"]["latest"] == 2.5
    assert rows["vel_mae_60s"]["change"] == -0.5 and rows["dist_mae_60s"]["change_pct"] == -20.0
    assert {r["run_id"] for r in rows.values()} == {"r2"}
    assert not [r for r in _rows(lake, "change") if r["model"] == "physics"]  # no run before
    assert all(r["note"] is None for r in _rows(lake, "change"))


def test_change_compares_only_evaluations_on_the_same_test_set(lake):
    """physics learns nothing: on a new test set it "changes" all the same. Such a pair is
    refused, saying so; an earlier evaluation on the same test set is compared instead."""
    t = dt.datetime(2026, 12, 5, tzinfo=dt.UTC)
    _write(lake, "r5", "physics", t, {"vel_mae_60s": 3.7, "dist_mae_60s": 190.0}, digest="e")
    (row,) = [r for r in _rows(lake, "change") if r["model"] == "physics"]
    assert row["metric"] is None and row["change"] is None
    assert "not compared: the test sets differ" in row["note"] and "r3" in row["note"]
    _write(
        lake, "r6", "physics", t + dt.timedelta(days=1), {"vel_mae_60s": 2.6, "dist_mae_60s": 130.0}
    )
    rows = {r["metric"]: r for r in _rows(lake, "change") if r["model"] == "physics"}
    assert rows["vel_mae_60s"]["previous_run_id"] == "r3"  # the same test set, not r5's
    assert rows["vel_mae_60s"]["change"] == pytest.approx(-0.2)
    assert "r5 came between, on another test set" in rows["vel_mae_60s"]["note"]


def test_breakdown_by_device_class(lake):
    rows = _rows(lake, "by_device_class")
    assert [(r["device_class"], r["vel_mae_60s"], r["windows"]) for r in rows] == [
        ("phone_high", 2.0, 7),
        ("phone_low", 3.5, 7),
    ]
    assert {r["constant_speed_vel_mae_60s"] for r in rows} == {6.0}


def test_breakdown_by_speed_band_is_empty_without_such_rows(lake):
    assert _rows(lake, "by_speed_band") == []


def test_named_queries_refuse_paths():
    assert named_query("../catalog") is None and named_query("leaderboard") is not None


def test_speed_bands_come_in_order_of_speed_not_of_text(tmp_path):
    """0-5, 5-15, 15-25, 25+ (as text they sort 0-5, 15-25, 25+, 5-15: checked on the
    previous commit)."""
    lake = Lake(tmp_path / "lake").init()
    bands = {
        ("speed_band", b): v for b, v in (("15-25", 2.0), ("25+", 3.0), ("0-5", 1.0), ("5-15", 1.5))
    }
    when = dt.datetime(2026, 12, 1, tzinfo=dt.UTC)
    _write(lake, "r1", "dvse", when, {"vel_mae_60s": 2.0, "dist_mae_60s": 90.0}, groups=bands)
    rows = _rows(lake, "by_speed_band")
    assert [r["speed_band"] for r in rows] == ["0-5", "5-15", "15-25", "25+"]
