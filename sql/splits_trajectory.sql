-- Trajectory split (paper, section 7.2.1, made leak-free for validation too): 20 % of the
-- trajectories are test, 20 % of the others validation (at least one of each where there
-- are enough), the rest train. Every trajectory lends its windows to exactly one split, so
-- neither early stopping nor the test sees a drive (and its phone pose) that training saw.
-- The paper shuffles the non-test *windows* 8:2 into train and validation; that lets
-- validation share drives with training and hides placement overfitting (docs/datasets.md).
-- Assignment is seeded with md5_number, which (unlike hash()) is stable across DuckDB
-- versions. Reads `candidate_windows`. Parameters: $seed (INTEGER).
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
sized AS (
    SELECT
        trajectory_id,
        r,
        greatest(round(0.2 * n), CASE WHEN n > 1 THEN 1 ELSE 0 END) AS n_test,
        n
    FROM ranked
),
assigned AS (
    SELECT
        trajectory_id,
        CASE
            WHEN r <= n_test THEN 'test'
            WHEN r <= n_test + greatest(round(0.2 * (n - n_test)),
                                        CASE WHEN n - n_test > 1 THEN 1 ELSE 0 END) THEN 'val'
            ELSE 'train'
        END AS split
    FROM sized
)
SELECT w.trajectory_id, w.start_sec, a.split
FROM candidate_windows AS w
JOIN assigned AS a USING (trajectory_id);
