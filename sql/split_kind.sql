-- The kind (trajectory, traditional, device, driver) of a stored split, one row, none for
-- an unknown digest (the split_kind of an evaluation's results, model.experiment).
-- Parameters: $digest (VARCHAR: the split's full digest).
SELECT DISTINCT kind
FROM splits
WHERE digest = $digest;
