-- Every committed trajectory with what building its dataset shard needs (model.shards.build):
-- its upload and day (the rows of imu and gnss are read by both) and its length in seconds,
-- grouped by upload, in segment order. Parameters: none.
SELECT trajectory_id, upload_hash, day, n_seconds
FROM trajectories
ORDER BY upload_hash, segment_index;
