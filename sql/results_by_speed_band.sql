-- Each model's latest test evaluation broken down by speed band (60 s against GNSS;
-- the `windows` column says how many 60 s windows each figure rests on).
WITH evaluations AS (
    SELECT DISTINCT run_id, model, split_kind, evaluated_at
    FROM results
    WHERE selection = 'test' AND breakdown = 'speed_band'
),
latest AS (
    SELECT *, row_number() OVER (
        PARTITION BY model, coalesce(split_kind, '')
        ORDER BY evaluated_at DESC NULLS LAST, run_id DESC
    ) AS n
    FROM evaluations
)
SELECT
    l.model,
    l.split_kind,
    r.group_value AS speed_band,
    round(max(r.value) FILTER (WHERE r.metric = 'vel_mae_60s'), 3) AS vel_mae_60s,
    round(max(r.value) FILTER (WHERE r.metric = 'dist_mae_60s'), 1) AS dist_mae_60s,
    max(r.value) FILTER (WHERE r.metric = 'windows_60s')::INTEGER AS windows,
    l.run_id
FROM latest AS l
JOIN results AS r
    ON r.run_id = l.run_id AND r.model = l.model AND r.selection = 'test'
   AND r.breakdown = 'speed_band' AND r.reference = 'gnss'
WHERE l.n = 1
GROUP BY l.model, l.split_kind, r.group_value, l.run_id
ORDER BY l.model, speed_band;
