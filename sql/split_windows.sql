-- The windows of one part of a stored split (model.dataset.WindowDataset.from_lake): each
-- window's trajectory, start second and length (the split's window_s), in order.
-- Parameters: $digest (VARCHAR: the split's full digest), $split (VARCHAR: train, val, test).
SELECT trajectory_id, start_sec, window_s
FROM splits
WHERE digest = $digest AND split = $split
ORDER BY trajectory_id, start_sec;
