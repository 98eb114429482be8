-- The change of every metric (test split, against GNSS) between each model's latest
-- evaluation and its latest earlier one ON THE SAME TEST SET (the same split digest, so
-- the same windows), per split kind: did the last run help? Evaluations on another test
-- set are not compared (a model that learns nothing "changes" when the windows do): where
-- the evaluation right before the latest was on another test set, the row says so in
-- `note`, and where no earlier evaluation shares the test set, a row with only that note.
-- An evaluation without a split digest (rows from before it was recorded) shares no test
-- set: "unknown".
WITH latest AS (
    SELECT * FROM test_evaluations WHERE n = 1
),
earlier AS (
    SELECT l.model, l.split_kind, l.run_id, p.run_id AS previous_run_id,
           coalesce(p.dataset_digest = l.dataset_digest, false) AS same_test_set,
           row_number() OVER (
               PARTITION BY l.model, l.split_kind,
                            coalesce(p.dataset_digest = l.dataset_digest, false)
               ORDER BY p.n
           ) AS k,
           p.n AS previous_n,
           coalesce(left(l.dataset_digest, 16), 'unknown') AS test_set,
           coalesce(left(p.dataset_digest, 16), 'unknown') AS previous_test_set
    FROM latest AS l
    JOIN test_evaluations AS p
        ON p.model = l.model AND coalesce(p.split_kind, '') = coalesce(l.split_kind, '')
       AND p.n > 1
),
compared AS (  -- the latest earlier evaluation on the same test set
    SELECT * FROM earlier WHERE same_test_set AND k = 1
),
other AS (  -- the evaluation right before the latest, when it was on another test set
    SELECT * FROM earlier WHERE NOT same_test_set AND previous_n = 2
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
    p.run_id,
    p.test_set,
    CASE WHEN x.run_id IS NOT NULL THEN
        'compared with ' || p.previous_run_id || ' on the same test set; ' || x.previous_run_id
        || ' came between, on another test set (' || x.previous_test_set || '), not compared'
    END AS note
FROM compared AS p
JOIN metric AS c ON c.run_id = p.run_id AND c.model = p.model
JOIN metric AS o ON o.run_id = p.previous_run_id AND o.model = p.model AND o.metric = c.metric
LEFT JOIN other AS x ON x.model = p.model AND coalesce(x.split_kind, '') = coalesce(p.split_kind, '')
UNION ALL
SELECT
    x.model, x.split_kind, NULL, NULL, NULL, NULL, NULL, x.previous_run_id, x.run_id, x.test_set,
    'not compared: the test sets differ (' || x.run_id || ' on ' || x.test_set || ', '
    || x.previous_run_id || ' on ' || x.previous_test_set || ') and no earlier evaluation '
    || 'shares this one''s test set'
FROM other AS x
WHERE NOT EXISTS (
    SELECT 1 FROM compared AS p
    WHERE p.model = x.model AND coalesce(p.split_kind, '') = coalesce(x.split_kind, '')
)
ORDER BY 1, 2, 3 NULLS FIRST;
