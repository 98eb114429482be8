"""One drive, many uploads: sent through three apps, cut short and then sent whole. The
lake holds the drive once (pipeline.tracks), and says what it did at each step."""

from __future__ import annotations

import pytest

from pipeline.simulate.same_drive import cut_upload, lake_state, simulate_drive, upload_of


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """One simulated drive exported by three apps (same fleet seed: the same drive)."""
    return simulate_drive(tmp_path_factory.mktemp("drive"))


def test_one_drive_through_three_apps_is_one_upload(drive, ws):
    steps = []
    first = None
    for fmt in ("canonical", "gnsslogger", "sensorlogger"):
        (res,) = ws.ingest(upload_of(drive[fmt]))
        first = first or res.upload_hash
        steps.append((fmt, res.status, lake_state(ws.lake)))
        if fmt != "canonical":
            assert res.status == "duplicate" and first[:12] in res.reason, (fmt, res.reason)
    after_first = steps[0][2]
    assert steps[0][1] == "ingested" and after_first["trajectories"] >= 1
    for _, _, state in steps[1:]:  # the lake did not grow
        assert {k: v for k, v in state.items() if k != "uploads"} == {
            k: v for k, v in after_first.items() if k != "uploads"
        }
    assert steps[-1][2]["uploads"] == {"ingested": 1, "duplicate": 2}


def test_a_drive_cut_short_then_sent_whole_lands_once(drive, tmp_path, ws):
    """Every file cut at 60 % (the app stopped early: nothing to tell it is cut) lands;
    the whole drive, sent later, adds only the seconds the lake lacks; a third copy is a
    duplicate. No GNSS second is held twice."""
    src = upload_of(drive["canonical"])
    short = cut_upload(src, tmp_path / "short", 0.6)
    (a,) = ws.ingest(short)
    assert a.status == "ingested"
    after_short = lake_state(ws.lake)
    (b,) = ws.ingest(src)
    assert b.status == "ingested", b.reason
    assert b.dropped["accelerometer: samples of a drive another upload holds"] > 0
    after_whole = lake_state(ws.lake)
    assert after_whole["seconds"] > after_short["seconds"] and after_whole["repeated"] == 0
    whole_alone = _state_of_one(src, tmp_path / "alone")
    # never more than the drive: each part is a trip of its own, whose ends lose their
    # privacy zones (at the cut too: the platform cannot tell a cut from an arrival)
    assert after_short["seconds"] < after_whole["seconds"] <= whole_alone["seconds"]
    (c,) = ws.ingest(cut_upload(src, tmp_path / "again", 0.95))
    assert c.status == "duplicate" and "same drive" in c.reason
    assert lake_state(ws.lake)["seconds"] == after_whole["seconds"]


def test_a_stream_cut_short_is_truncated_and_the_whole_copy_lands(drive, tmp_path, ws):
    src = upload_of(drive["canonical"])
    (a,) = ws.ingest(cut_upload(src, tmp_path / "acc-cut", 0.7, only=("accelerometer.csv",)))
    assert (a.status, a.reason_code) == ("quarantined", "truncated")
    assert "accelerometer ends" in a.reason and "before the gyroscope" in a.reason
    assert lake_state(ws.lake)["trajectories"] == 0
    (b,) = ws.ingest(src)
    assert b.status == "ingested" and not b.dropped
    assert lake_state(ws.lake)["seconds"] == _state_of_one(src, tmp_path / "alone")["seconds"]


def test_the_whole_drive_first_then_a_cut_copy_is_a_duplicate(drive, tmp_path, ws):
    src = upload_of(drive["canonical"])
    (a,) = ws.ingest(src)
    (b,) = ws.ingest(cut_upload(src, tmp_path / "short", 0.5))
    assert (a.status, b.status) == ("ingested", "duplicate")
    assert a.upload_hash[:12] in b.reason


def _state_of_one(upload, root) -> dict:
    from tests.pipeline.ingest.conftest import Workspace

    w = Workspace(root)
    w.ingest(upload)
    return lake_state(w.lake)
