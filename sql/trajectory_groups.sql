-- Every committed trajectory's device class and upload (its drive): the groups of an
-- evaluation's device-class breakdown and of its intervals over drives
-- (model.runs.evaluate_run). Parameters: none.
SELECT trajectory_id, device_class, upload_hash
FROM trajectories;
