-- The training-only trajectories (`dvse ingest --training-only`), whose windows a training
-- epoch repeats (model.experiment.training_mix). Parameters: none.
SELECT trajectory_id
FROM trajectories
WHERE training_only;
