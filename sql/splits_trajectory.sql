-- Trajectory split (paper, section 7.2.1, made leak-free): whole drives (uploads) are
-- assigned, 20 % of them to test, 20 % of the others to validation (at least one of each
-- where there are enough), the rest to train. A drive cut into several trajectories (at a
-- GNSS outage, a handling event) keeps its pieces in one split: they share a phone, a
-- pose, a driver and a road. So neither early stopping nor the test sees a drive that
-- training saw. The paper shuffles the non-test *windows* 8:2 into train and validation;
-- that lets validation share drives with training and hides placement overfitting
-- (docs/datasets.md). Simulated and real drives are assigned apart, each 20/20/60, so
-- that a lake with a few real drives among many simulated ones has real drives in
-- validation (model selection reads them: model.train) and in test; a lake of one origin
-- is assigned as before. Assignment is seeded with md5_number, which (unlike hash()) is
-- stable across DuckDB versions. Reads `candidate_windows`. Parameters: $seed (INTEGER).
WITH drive AS (
    SELECT DISTINCT upload_hash, simulated FROM candidate_windows
),
ranked AS (
    SELECT
        upload_hash,
        row_number() OVER (PARTITION BY simulated
                           ORDER BY md5_number($seed::VARCHAR || ':' || upload_hash),
                                    upload_hash) AS r,
        count(*) OVER (PARTITION BY simulated) AS n
    FROM drive
),
sized AS (
    SELECT
        upload_hash,
        r,
        greatest(round(0.2 * n), CASE WHEN n > 1 THEN 1 ELSE 0 END) AS n_test,
        n
    FROM ranked
),
assigned AS (
    SELECT
        upload_hash,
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
JOIN assigned AS a USING (upload_hash);
