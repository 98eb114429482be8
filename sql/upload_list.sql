-- Every upload of the manifest, the newest day first: its status, format, trajectories and
-- seconds, the reason code of a quarantine, and the flags its trajectories carry (`dvse
-- uploads list`). Parameters: none.
SELECT
    u.upload_hash,
    u.day,
    u.status,
    u.source_format,
    u.n_trajectories,
    u.n_seconds,
    u.reason_code,
    coalesce(bool_or(t.evaluation_only), false) AS evaluation_only,
    coalesce(bool_or(t.training_only), false) AS training_only,
    coalesce(bool_or(t.simulated), false) AS simulated
FROM uploads AS u
LEFT JOIN trajectories AS t USING (upload_hash)
GROUP BY ALL
ORDER BY u.day DESC, u.upload_hash;
