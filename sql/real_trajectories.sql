-- The real trajectories (not made by the simulator: trajectories.simulated), whose
-- training windows a training epoch repeats (model.runs.training_mix) and whose
-- validation windows model selection reads apart (model.train). Parameters: none.
SELECT trajectory_id
FROM trajectories
WHERE NOT simulated;
