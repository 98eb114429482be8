-- Traditional split (paper, section 7.2.1): all windows shuffled and divided 7:1:2 into
-- train, validation and test. Windows of one trajectory land in every split: this is the
-- leaky protocol of earlier work, kept to measure how much it flatters a model.
-- Reads `candidate_windows` (windows(window_s), materialised once by pipeline.splits).
-- Parameters: $seed (INTEGER).
WITH ranked AS (
    SELECT
        trajectory_id,
        start_sec,
        row_number() OVER (ORDER BY md5_number($seed::VARCHAR || ':' || trajectory_id || ':'
                                               || start_sec::VARCHAR),
                           trajectory_id, start_sec) AS r,
        count(*) OVER () AS n
    FROM candidate_windows
)
SELECT
    trajectory_id,
    start_sec,
    CASE WHEN r <= round(0.7 * n) THEN 'train'
         WHEN r <= round(0.8 * n) THEN 'val'
         ELSE 'test' END AS split
FROM ranked;
