-- Catalog views over the lake's Delta tables. Each table is registered as `_raw_<table>`
-- (pipeline.lake.Lake.connect: its pyarrow dataset at the version read). The manifest
-- (`uploads`) is the commit point: the data of an upload whose ingestion was interrupted
-- (or that lost a race to a copy of its recording) may sit in a table until the next
-- ingest completes or removes it, but never shows here.

CREATE OR REPLACE VIEW uploads AS
SELECT * FROM _raw_uploads;

CREATE OR REPLACE VIEW quarantine AS
SELECT q.*
FROM _raw_quarantine AS q
SEMI JOIN uploads AS u ON u.upload_hash = q.upload_hash AND u.status = 'quarantined';

-- `evaluation_only` and `training_only` came after schema 1: rows migrated from before
-- them read false. `simulated` came on 2026-12-18: before it, the simulator's drives were
-- the only phone-frame drives with a ground truth.
CREATE OR REPLACE VIEW trajectories AS
SELECT t.* REPLACE (coalesce(t.evaluation_only, false) AS evaluation_only,
                    coalesce(t.training_only, false) AS training_only,
                    coalesce(t.simulated, t.has_truth AND t.frame = 'phone') AS simulated)
FROM _raw_trajectories AS t
SEMI JOIN uploads AS u ON u.upload_hash = t.upload_hash AND u.status = 'ingested';

CREATE OR REPLACE VIEW imu AS
SELECT i.*
FROM _raw_imu AS i
SEMI JOIN trajectories AS t ON t.trajectory_id = i.trajectory_id;

CREATE OR REPLACE VIEW gnss AS
SELECT g.*
FROM _raw_gnss AS g
SEMI JOIN trajectories AS t ON t.trajectory_id = g.trajectory_id;

-- The GNSS tracks of the ingested uploads as opaque keys (pipeline.tracks): how one drive
-- sent through two apps is recognised; no time or place can be read from them.
CREATE OR REPLACE VIEW tracks AS
SELECT k.*
FROM _raw_tracks AS k
SEMI JOIN uploads AS u ON u.upload_hash = k.upload_hash AND u.status = 'ingested';

-- Dataset splits, one digest per (kind, seed, window length, lake content), with the
-- Delta versions of the tables each was made from (`lake_versions`, JSON).
CREATE OR REPLACE VIEW splits AS
SELECT * FROM _raw_splits;

-- Evaluation results in long form: one row per (run, data selection, reference, metric,
-- breakdown group), each with the split it was scored on and that split's lake versions.
CREATE OR REPLACE VIEW results AS
SELECT * FROM _raw_results;

-- Per-window errors of every evaluation: one row per (run, estimator, reference, horizon,
-- window), signed and absolute, for paired comparisons and error analysis.
CREATE OR REPLACE VIEW window_errors AS
SELECT * FROM _raw_window_errors;

-- Every evaluation of a run's own test split, one row per (run, model), ranked newest first
-- per model and split kind (n = 1: the latest). The references every evaluation scores
-- beside its model (constant_speed, true_pose_integration) are not models: the queries
-- show them beside each model, from that model's own evaluation. The analysts' queries
-- (sql/results_*.sql) start here.
CREATE OR REPLACE VIEW test_evaluations AS
SELECT *, row_number() OVER (
    PARTITION BY model, coalesce(split_kind, '')
    ORDER BY evaluated_at DESC NULLS LAST, run_id DESC
) AS n
FROM (
    SELECT DISTINCT run_id, model, split_kind, dataset_digest, evaluated_at
    FROM results
    WHERE selection = 'test' AND coalesce(breakdown, 'all') = 'all'
      AND model NOT IN ('constant_speed', 'true_pose_integration')
);

-- Each model's latest test evaluation per group of one breakdown ('device_class',
-- 'speed_band'), 60 s against GNSS, beside constant_speed on the same windows of the same
-- evaluation and the skill; `windows` says how many 60 s windows a figure rests on.
CREATE OR REPLACE MACRO latest_breakdown(kind) AS TABLE
SELECT
    l.model,
    l.split_kind,
    r.group_value,
    round(max(r.value) FILTER (WHERE r.metric = 'vel_mae_60s'), 3) AS vel_mae_60s,
    round(max(c.value), 3) AS constant_speed_vel_mae_60s,
    round(max(r.value) FILTER (WHERE r.metric = 'skill_60s'), 3) AS skill_60s,
    round(max(r.value) FILTER (WHERE r.metric = 'dist_mae_60s'), 1) AS dist_mae_60s,
    max(r.value) FILTER (WHERE r.metric = 'windows_60s')::INTEGER AS windows,
    l.run_id
FROM test_evaluations AS l
JOIN results AS r
    ON r.run_id = l.run_id AND r.model = l.model AND r.selection = 'test'
   AND r.breakdown = kind AND r.reference = 'gnss'
LEFT JOIN results AS c
    ON c.run_id = l.run_id AND c.model = 'constant_speed' AND c.selection = 'test'
   AND c.breakdown = kind AND c.group_value = r.group_value AND c.reference = 'gnss'
   AND c.metric = 'vel_mae_60s'
WHERE l.n = 1
GROUP BY l.model, l.split_kind, r.group_value, l.run_id;
