-- The trajectories recorded in the vehicle frame (frame = 'vehicle': sensors aligned with
-- the car, e.g. KITTI), which a training dataset gives a seeded random phone pose and
-- phone-grade noise (model.dataset.PlacedShards). Parameters: none.
SELECT trajectory_id
FROM trajectories
WHERE frame = 'vehicle';
