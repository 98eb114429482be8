-- The number of committed trajectories, one row (`dvse dataset build`: its progress bar's
-- total). Parameters: none.
SELECT count(*)
FROM trajectories;
