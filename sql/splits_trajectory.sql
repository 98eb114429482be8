-- Trajectory split (paper, section 7.2.1): 20 % of the trajectories are test; the windows
-- of the others are shuffled and divided 8:2 into train and validation. No trajectory has
-- windows in test and in train/val. Assignment is seeded with md5_number, which (unlike
-- hash()) is stable across DuckDB versions. Parameters: $seed (INTEGER).
WITH trajectory AS (
    SELECT DISTINCT trajectory_id FROM candidate_windows
),
ranked AS (
    SELECT
        trajectory_id,
        row_number() OVER (ORDER BY md5_number($seed::VARCHAR || ':' || trajectory_id),
                           trajectory_id) AS r,
        count(*) OVER () AS n
    FROM trajectory
),
test_trajectory AS (
    SELECT trajectory_id FROM ranked
    WHERE r <= greatest(round(0.2 * n), CASE WHEN n > 1 THEN 1 ELSE 0 END)  -- at least one
),
rest AS (
    SELECT
        w.trajectory_id,
        w.start_sec,
        row_number() OVER (ORDER BY md5_number($seed::VARCHAR || ':' || w.trajectory_id || ':'
                                               || w.start_sec::VARCHAR),
                           w.trajectory_id, w.start_sec) AS r,
        count(*) OVER () AS n
    FROM candidate_windows AS w
    ANTI JOIN test_trajectory AS t ON t.trajectory_id = w.trajectory_id
)
SELECT w.trajectory_id, w.start_sec, 'test' AS split
FROM candidate_windows AS w
SEMI JOIN test_trajectory AS t ON t.trajectory_id = w.trajectory_id
UNION ALL
SELECT trajectory_id, start_sec, CASE WHEN r <= round(0.8 * n) THEN 'train' ELSE 'val' END
FROM rest;
