-- The kind (trajectory, traditional, device, driver) of a stored split and the Delta
-- versions of the lake's tables it was made from (JSON), one row, none for an unknown
-- digest (what an evaluation's results record of its split, model.runs).
-- Parameters: $digest (VARCHAR: the split's full digest).
SELECT DISTINCT kind, lake_versions
FROM splits
WHERE digest = $digest;
