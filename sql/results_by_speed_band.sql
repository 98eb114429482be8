-- Each model's latest test evaluation broken down by speed band (60 s against GNSS;
-- the `windows` column says how many 60 s windows each figure rests on).
SELECT model, split_kind, group_value AS speed_band, vel_mae_60s, dist_mae_60s, windows, run_id
FROM latest_breakdown('speed_band')
ORDER BY model, speed_band;
