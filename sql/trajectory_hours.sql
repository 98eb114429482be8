-- The hours of committed trajectories in the lake, 0 for an empty one, one row
-- (`dvse demo`). Parameters: none.
SELECT coalesce(sum(n_seconds), 0) / 3600.0
FROM trajectories;
