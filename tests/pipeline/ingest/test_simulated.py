"""Simulated uploads in every format land identically; duplicates are no-ops."""

import numpy as np

from pipeline.formats.source import Upload
from pipeline.recording import Recording
from pipeline.segment import SegmentConfig, handling_intervals
from pipeline.simulate.config import PlacementConfig, SensorConfig
from tests.pipeline.ingest.conftest import simulate
from tests.pipeline.simulate.helpers import config, trip


def _summary(ws):
    return ws.sql(
        "SELECT count(*), sum(n_seconds), sum(n_labeled), count(DISTINCT "
        "driver_pseudonym), count(DISTINCT device_pseudonym) FROM trajectories"
    )[0]


def test_all_three_formats_of_the_same_fleet_give_the_same_lake(same_fleet, tmp_path):
    from tests.pipeline.ingest.conftest import Workspace

    summaries, speeds = {}, {}
    for fmt, inbox in same_fleet.items():
        ws = Workspace(tmp_path / fmt)
        results = ws.ingest(inbox)
        assert results and all(r.status == "ingested" for r in results), [r.reason for r in results]
        summaries[fmt] = _summary(ws)
        speeds[fmt] = np.array(
            ws.sql(
                "SELECT speed_mps FROM gnss JOIN trajectories USING "
                "(trajectory_id, day) WHERE labeled ORDER BY day, "
                "driver_pseudonym, segment_index, sec"
            )
        )[:, 0]
    n_traj, n_sec, n_lab, drivers, devices = summaries["canonical"]
    assert n_traj >= 2 and n_sec > 300 and 0.8 * n_sec < n_lab <= n_sec and drivers == 2
    assert devices >= drivers
    assert summaries["canonical"] == summaries["gnsslogger"] == summaries["sensorlogger"]
    np.testing.assert_allclose(speeds["canonical"], speeds["gnsslogger"], atol=1e-5)
    np.testing.assert_allclose(speeds["canonical"], speeds["sensorlogger"], atol=1e-5)


def test_zipped_uploads_and_truth_sidecars(tmp_path, ws):
    inbox = simulate(tmp_path / "zips", "sensorlogger", drivers=1, hours=0.08, seed=4, as_zip=True)
    results = ws.ingest(inbox)
    assert all(r.status == "ingested" for r in results) and results
    assert all(r.path.suffix == ".zip" for r in results)
    rows = np.array(ws.sql("SELECT speed_mps, truth_speed_mps FROM gnss WHERE labeled"))
    assert np.isfinite(rows[:, 1]).all()
    assert np.abs(rows[:, 0] - rows[:, 1]).mean() < 1.0  # GNSS noise and delay, no more
    # the sidecar says the simulator made it: stored, not only inferred by the catalog
    assert set(ws.lake.read("trajectories", columns=["simulated"]).column(0).to_pylist()) == {True}


def test_ingesting_again_is_a_no_op(sim_inboxes, ws):
    first = ws.ingest(sim_inboxes["canonical"])
    files = sorted(p.relative_to(ws.root) for p in ws.root.rglob("*.parquet"))
    again = ws.ingest(sim_inboxes["canonical"])
    assert [r.status for r in again] == ["duplicate"] * len(first)
    assert [r.upload_hash for r in again] == [r.upload_hash for r in first]
    assert sorted(p.relative_to(ws.root) for p in ws.root.rglob("*.parquet")) == files


def test_seconds_align_to_gnss_epochs_and_bins_hold_their_samples(sim_inboxes, ws):
    ws.ingest(sim_inboxes["canonical"])
    bad = ws.sql("SELECT count(*) FROM imu WHERE sec != t_ns // 1000000000 OR t_ns < 0")
    assert bad == [(0,)]
    offsets = np.array(ws.sql("SELECT fix_offset_ms FROM gnss WHERE labeled"))[:, 0]
    assert np.abs(offsets).max() <= 10  # fixes sit on the epochs (latency jitter only)
    per_sec = ws.sql(
        "SELECT min(n), max(n) FROM (SELECT trajectory_id, sec, count(*) n "
        "FROM imu WHERE sensor = 'acc' GROUP BY ALL)"
    )[0]
    assert per_sec[0] >= 45  # every second has its samples (50 Hz phones and up)


def test_short_outages_stay_unlabeled_long_ones_cut(tmp_path, ws):
    import dataclasses

    from pipeline.simulate.config import GnssConfig
    from pipeline.simulate.fleet import plan_fleet, simulate_fleet
    from tests.pipeline.ingest.conftest import FLEET

    cfg = FLEET.model_copy(
        update={
            "gnss": GnssConfig(
                dropouts_per_hour=60.0,
                dropout_s=(3.0, 6.0),
                outages_per_hour=20.0,
                outage_s=(40.0, 50.0),
            )
        }
    )
    specs = [
        dataclasses.replace(s, duration_s=900.0) for s in plan_fleet(1, 0.1, 5, "canonical", cfg)
    ]
    simulate_fleet(specs[:1], cfg, tmp_path / "in", jobs=1)
    (res,) = ws.ingest(tmp_path / "in")
    assert res.status == "ingested" and res.n_trajectories >= 2
    cuts = [c for (c,) in ws.sql("SELECT cut_after FROM trajectories ORDER BY segment_index")]
    assert "gnss_outage" in cuts
    # the last piece ends at the privacy zone unless an outage covers the trip's end
    assert cuts[-1] == "privacy_zone" or cuts[-1] == "gnss_outage"
    before = [c for (c,) in ws.sql("SELECT cut_before FROM trajectories ORDER BY segment_index")]
    assert before[0] == "privacy_zone" and set(before[1:]) <= {"gnss_outage", "handling"}
    unlabeled = ws.sql("SELECT count(*) FROM gnss WHERE NOT labeled")[0][0]
    assert unlabeled >= 3  # dropouts shorter than max_gnss_gap_s stay in, unlabeled


def test_handling_detection_finds_simulated_pose_changes():
    placement = PlacementConfig(place_at_start_probability=0.0, handling_per_hour=20.0)
    cfg = config(minutes=15.0, placement=placement, sensors=SensorConfig(imu_rate_hz=100.0))
    n_events = 0
    for seed in (1, 2, 3):
        tr = trip(cfg, seed=seed)
        rec = Recording("canonical", acc=_stream(tr, "acc"), gyro=_stream(tr, "gyro"), gnss=None)  # type: ignore[arg-type]
        found = handling_intervals(rec, SegmentConfig())
        events = [
            (tr.imu_ns(np.array([e.t0]))[0], tr.imu_ns(np.array([e.t1]))[0])
            for e in tr.poses.handling_events
        ]
        n_events += len(events)
        hit = [any(a <= e1 and b >= e0 for a, b in found) for e0, e1 in events]
        assert all(hit), f"seed {seed}: missed {hit.count(False)} of {len(events)} events"
        handled = sum(b - a for a, b in found) / 1e9
        assert (
            handled < sum(e.duration + 4 for e in tr.poses.handling_events) + 20
        )  # few false alarms
    assert n_events >= 5


def _stream(tr, which):
    from pipeline.recording import Stream

    if which == "acc":
        return Stream(tr.imu_ns(tr.imu.t), tr.imu.acc)
    return Stream(tr.imu_ns(tr.imu.gyro_t), tr.imu.gyro)


def test_upload_hash_is_content_not_name(tmp_path):
    from pipeline.ingest import upload_hash

    a = tmp_path / "a.txt"
    b = tmp_path / "b.txt"
    a.write_bytes(b"same")
    b.write_bytes(b"same")
    assert upload_hash(a) == upload_hash(b)
    assert Upload.open(a).content_hash() == upload_hash(a)


def test_slips_change_the_pose_inside_a_trajectory_without_a_cut(tmp_path, ws):
    """A phone shifting by itself is too slow for the handling detector: the lake keeps
    trajectories whose true pose changes inside them, as real drives have."""
    from pipeline import rotations as rot
    from pipeline.simulate.fleet import plan_fleet, simulate_fleet
    from pipeline.simulate.placement import SLIP_MAX_RATE

    placement = PlacementConfig(
        weights={"seat": 1.0},
        place_at_start_probability=0.0,
        handling_per_hour=0.0,
        slips_per_hour=30.0,
        slip_deg=(15.0, 25.0),
    )
    cfg = config(minutes=12.0, placement=placement, sensors=SensorConfig(imu_rate_hz=100.0))
    tr = trip(cfg, seed=3)
    assert len(tr.poses.slips) >= 3 and not tr.poses.handling_events
    rec = Recording("canonical", acc=_stream(tr, "acc"), gyro=_stream(tr, "gyro"), gnss=None)  # type: ignore[arg-type]
    assert sum(b - a for a, b in handling_intervals(rec, SegmentConfig())) / 1e9 < 10.0
    _, w_rel, _, handling = tr.poses.evaluate(np.arange(0.0, tr.duration_s, 0.01))
    assert not handling.any() and np.linalg.norm(w_rel, axis=1).max() <= SLIP_MAX_RATE + 1e-9

    simulate_fleet(plan_fleet(1, 0.2, 3, "canonical", cfg), cfg, tmp_path / "in", jobs=1)
    assert all(r.status == "ingested" for r in ws.ingest(tmp_path / "in"))
    rows = ws.sql(
        "SELECT trajectory_id, truth_qx, truth_qy, truth_qz FROM gnss "
        "WHERE truth_qx IS NOT NULL AND NOT isnan(truth_qx) ORDER BY trajectory_id, sec"
    )
    q = np.array([r[1:] for r in rows], dtype=float)
    tid = np.array([r[0] for r in rows])
    R = rot.quat_vector_to_matrix(q)
    changed = [
        float(np.degrees(rot.geodesic_angle(R[tid == t][0], R[tid == t][-1]))) for t in set(tid)
    ]
    assert max(changed) > 10.0, changed


def test_ingesting_again_with_other_flags_says_the_stored_ones_stay(sim_inboxes, ws):
    """Before, a re-ingest with --evaluation-only (after forgetting the flag) was a
    silent duplicate and the drive stayed in the training pool (checked)."""
    from pipeline.ingest import Provenance, discover, ingest_uploads
    from tests.pipeline.ingest.conftest import SECRET

    first = ws.ingest(sim_inboxes["canonical"])
    again = ingest_uploads(
        discover([sim_inboxes["canonical"]]),
        ws.lake,
        ws.quarantine,
        SECRET,
        provenance=Provenance(evaluation_only=True),
    )
    assert [r.status for r in again] == ["duplicate"] * len(first)
    assert all(
        r.reason == "ingested before with neither --evaluation-only nor --training-only, now "
        "given --evaluation-only: the stored flags stay (an upload is never ingested twice)"
        for r in again
    )
    same = ws.ingest(sim_inboxes["canonical"])
    assert all(r.reason is None for r in same)  # a plain rerun: a plain duplicate
    assert ws.sql("SELECT DISTINCT evaluation_only FROM trajectories") == [(False,)]
