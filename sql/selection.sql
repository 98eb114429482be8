-- The trajectories an evaluation scores (model.experiment.selected_trajectories): every
-- filter given holds. `test`: the test split of the stored split $digest; `evaluation`:
-- the evaluation-only trajectories (`dvse ingest --evaluation-only`); $format / $frame:
-- the source format (kitti, sensorlogger ...) or frame (phone, vehicle); NULL: any.
-- Parameters: $test (BOOLEAN), $digest (VARCHAR), $evaluation (BOOLEAN), $format, $frame.
SELECT t.trajectory_id
FROM trajectories AS t
WHERE (NOT $test OR t.trajectory_id IN (
          SELECT trajectory_id FROM splits WHERE digest = $digest AND split = 'test'))
  AND (NOT $evaluation OR t.evaluation_only)
  AND ($format IS NULL OR t.source_format = $format)
  AND ($frame IS NULL OR t.frame = $frame)
ORDER BY t.trajectory_id;
