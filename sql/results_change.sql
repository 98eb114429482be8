-- The change of every metric (test split, against GNSS) between each model's latest
-- evaluation and the one before it on the same split kind: did the last run help?
WITH pairs AS (
    SELECT cur.model, cur.split_kind, cur.run_id AS run_id, prev.run_id AS previous_run_id
    FROM test_evaluations AS cur
    JOIN test_evaluations AS prev
        ON prev.model = cur.model AND coalesce(prev.split_kind, '') = coalesce(cur.split_kind, '')
       AND prev.n = 2
    WHERE cur.n = 1
),
metric AS (
    SELECT run_id, model, metric, value
    FROM results
    WHERE selection = 'test' AND coalesce(breakdown, 'all') = 'all' AND reference = 'gnss'
      AND metric NOT LIKE 'windows_%'
)
SELECT
    p.model,
    p.split_kind,
    c.metric,
    round(o.value, 3) AS previous,
    round(c.value, 3) AS latest,
    round(c.value - o.value, 3) AS change,
    round(100 * (c.value - o.value) / nullif(o.value, 0), 1) AS change_pct,
    p.previous_run_id,
    p.run_id
FROM pairs AS p
JOIN metric AS c ON c.run_id = p.run_id AND c.model = p.model
JOIN metric AS o ON o.run_id = p.previous_run_id AND o.model = p.model AND o.metric = c.metric
ORDER BY p.model, p.split_kind, c.metric;
