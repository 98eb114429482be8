-- Training windows as a table macro: every `window_s`-second span of a trajectory, at a
-- 1 s stride, whose `window_s + 1` epochs are all labeled (n seconds have n speed
-- changes). Use: SELECT * FROM windows(10). Evaluation-only and training-only trajectories
-- are listed too (flagged); splits leave the first out and put the second in train
-- (sql/candidate_windows.sql, sql/training_only_windows.sql); `simulated`: made by the
-- simulator (the trajectory split assigns those and the real ones apart).
CREATE OR REPLACE MACRO windows(window_s) AS TABLE
WITH per_second AS (
    SELECT
        g.trajectory_id::VARCHAR AS trajectory_id,
        g.sec,
        count(*) OVER w AS n_epochs,
        sum(g.labeled::INTEGER) OVER w AS n_labeled
    FROM gnss AS g
    WINDOW w AS (PARTITION BY g.trajectory_id ORDER BY g.sec
                 ROWS BETWEEN CURRENT ROW AND window_s FOLLOWING)
)
SELECT
    p.trajectory_id,
    p.sec AS start_sec,
    t.upload_hash,
    t.device_pseudonym,
    t.driver_pseudonym,
    t.evaluation_only,
    t.training_only,
    t.simulated
FROM per_second AS p
JOIN trajectories AS t ON t.trajectory_id = p.trajectory_id
WHERE p.n_epochs = window_s + 1 AND p.n_labeled = window_s + 1;
