-- One stored split as logged to MLflow (flows.tracking): its kind, seed, window length and
-- the lake versions it was made from, and the number of windows of each part, one row per
-- part (train, test, val). Parameters: $digest (VARCHAR: the split's full digest).
SELECT kind, seed, window_s, lake_versions, split, count(*)
FROM splits
WHERE digest = $digest
GROUP BY ALL
ORDER BY split;
