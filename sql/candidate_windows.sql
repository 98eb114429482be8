-- The windows a split assigns (read by sql/splits_*.sql): every training window of
-- windows($window_s) except those of evaluation-only trajectories (`dvse ingest
-- --evaluation-only`), which no split ever puts in train, validation or test: they are
-- evaluated as their own data selection (`dvse evaluate --data evaluation`).
-- Parameters: $window_s (INTEGER).
CREATE TEMP TABLE candidate_windows AS
SELECT * EXCLUDE (evaluation_only)
FROM windows($window_s)
WHERE NOT evaluation_only;
