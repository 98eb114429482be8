-- Grouped split: whole groups (devices or drivers, by pseudonym) go to one split, 20 % of
-- the groups to test, 20 % of the rest to validation, so no device (or driver) is in two
-- splits. Trajectories without a pseudonym (public benchmarks) form groups of their own.
-- Reads `candidate_windows` (windows(window_s), materialised once by pipeline.splits).
-- Parameters: $seed (INTEGER), $group (VARCHAR: 'device' or 'driver').
WITH keyed AS (
    SELECT
        trajectory_id,
        start_sec,
        coalesce(CASE WHEN $group = 'driver' THEN driver_pseudonym ELSE device_pseudonym END,
                 'trajectory:' || trajectory_id) AS grp
    FROM candidate_windows
),
groups AS (
    SELECT
        grp,
        row_number() OVER (ORDER BY md5_number($seed::VARCHAR || ':' || grp), grp) AS r,
        count(*) OVER () AS n
    FROM (SELECT DISTINCT grp FROM keyed)
)
SELECT
    k.trajectory_id,
    k.start_sec,
    CASE WHEN g.r <= round(0.2 * g.n) THEN 'test'
         WHEN g.r <= round(0.2 * g.n) + round(0.2 * (g.n - round(0.2 * g.n))) THEN 'val'
         ELSE 'train' END AS split
FROM keyed AS k
JOIN groups AS g USING (grp);
