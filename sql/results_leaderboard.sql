-- Leaderboard: every model's latest evaluation on its test split, best first by 60 s
-- velocity MAE against GNSS (the paper's headline metric). One row per (model, split kind):
-- a model trained on the traditional split is not ranked against the trajectory split.
SELECT
    l.model,
    l.split_kind,
    round(max(r.value) FILTER (WHERE r.reference = 'gnss' AND r.metric = 'vel_mae_30s'), 3)
        AS vel_mae_30s,
    round(max(r.value) FILTER (WHERE r.reference = 'gnss' AND r.metric = 'vel_mae_60s'), 3)
        AS vel_mae_60s,
    round(max(r.value) FILTER (WHERE r.reference = 'gnss' AND r.metric = 'vel_p80_60s'), 3)
        AS vel_p80_60s,
    round(max(r.value) FILTER (WHERE r.reference = 'gnss' AND r.metric = 'dist_mae_60s'), 1)
        AS dist_mae_60s,
    round(max(r.value) FILTER (WHERE r.reference = 'truth' AND r.metric = 'vel_mae_60s'), 3)
        AS truth_vel_mae_60s,
    l.run_id,
    left(l.dataset_digest, 16) AS digest,
    l.evaluated_at
FROM test_evaluations AS l
JOIN results AS r
    ON r.run_id = l.run_id AND r.model = l.model AND r.selection = 'test'
   AND coalesce(r.breakdown, 'all') = 'all'
WHERE l.n = 1
GROUP BY l.model, l.split_kind, l.run_id, l.dataset_digest, l.evaluated_at
ORDER BY vel_mae_60s NULLS LAST, l.model;
