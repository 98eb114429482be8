-- Leaderboard: every model's latest evaluation on its test split, best first by 60 s
-- velocity MAE against GNSS (the paper's headline metric), beside the floor: the
-- constant_speed of the same evaluation (the same windows; and the true-pose
-- integration where the pose is known), and the skill
-- 1 - vel_mae / vel_mae(constant_speed) with its 95 % bootstrap interval (positive: better
-- than holding the speed). One row per (model, split kind): a model trained on the
-- traditional split is not ranked against the trajectory split.
WITH latest AS (
    SELECT * FROM test_evaluations WHERE n = 1
),
gnss AS (
    SELECT run_id, model, metric, value
    FROM results
    WHERE selection = 'test' AND coalesce(breakdown, 'all') = 'all' AND reference = 'gnss'
)
SELECT
    l.model,
    l.split_kind,
    round(max(g.value) FILTER (WHERE g.metric = 'vel_mae_30s'), 3) AS vel_mae_30s,
    round(max(g.value) FILTER (WHERE g.metric = 'vel_mae_60s'), 3) AS vel_mae_60s,
    round(max(g.value) FILTER (WHERE g.metric = 'vel_p80_60s'), 3) AS vel_p80_60s,
    round(max(g.value) FILTER (WHERE g.metric = 'dist_mae_60s'), 1) AS dist_mae_60s,
    round(max(f.value), 3) AS constant_speed_vel_mae_60s,
    round(max(p.value), 3) AS true_pose_vel_mae_60s,
    round(max(g.value) FILTER (WHERE g.metric = 'skill_60s'), 3) AS skill_60s,
    round(max(g.value) FILTER (WHERE g.metric = 'skill_60s_lo95'), 3) AS skill_60s_lo95,
    round(max(g.value) FILTER (WHERE g.metric = 'skill_60s_hi95'), 3) AS skill_60s_hi95,
    max(g.value) FILTER (WHERE g.metric = 'windows_60s')::INTEGER AS windows_60s,
    round(max(t.value), 3) AS truth_vel_mae_60s,
    l.run_id,
    left(l.dataset_digest, 16) AS digest,
    l.evaluated_at
FROM latest AS l
JOIN gnss AS g ON g.run_id = l.run_id AND g.model = l.model
LEFT JOIN gnss AS f
    ON f.run_id = l.run_id AND f.model = 'constant_speed' AND f.metric = 'vel_mae_60s'
LEFT JOIN gnss AS p
    ON p.run_id = l.run_id AND p.model = 'true_pose_integration' AND p.metric = 'vel_mae_60s'
LEFT JOIN results AS t
    ON t.run_id = l.run_id AND t.model = l.model AND t.selection = 'test'
   AND coalesce(t.breakdown, 'all') = 'all' AND t.reference = 'truth' AND t.metric = 'vel_mae_60s'
GROUP BY l.model, l.split_kind, l.run_id, l.dataset_digest, l.evaluated_at
ORDER BY vel_mae_60s NULLS LAST, l.model, l.split_kind;
