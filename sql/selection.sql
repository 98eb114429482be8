-- The trajectories an evaluation scores (model.runs.selected_trajectories): every
-- filter given holds. `test` / `val`: the test / validation split of the stored split
-- $digest; `evaluation`: the evaluation-only trajectories (`dvse ingest --evaluation-only`);
-- $origin: 'simulated' (made by pipeline.simulate) or 'real'; $format / $frame: the source
-- format (kitti, sensorlogger ...) or frame (phone, vehicle); NULL: any.
-- Parameters: $test (BOOLEAN), $val (BOOLEAN), $digest (VARCHAR), $evaluation (BOOLEAN),
-- $origin, $format, $frame.
SELECT t.trajectory_id
FROM trajectories AS t
WHERE (NOT $test OR t.trajectory_id IN (
          SELECT trajectory_id FROM splits WHERE digest = $digest AND split = 'test'))
  AND (NOT $val OR t.trajectory_id IN (
          SELECT trajectory_id FROM splits WHERE digest = $digest AND split = 'val'))
  AND (NOT $evaluation OR t.evaluation_only)
  AND ($origin IS NULL OR t.simulated = ($origin = 'simulated'))
  AND ($format IS NULL OR t.source_format = $format)
  AND ($frame IS NULL OR t.frame = $frame)
ORDER BY t.trajectory_id;
