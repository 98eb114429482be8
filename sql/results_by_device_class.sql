-- Each model's latest test evaluation broken down by device class (60 s against GNSS),
-- beside constant_speed on the same windows and the skill; `windows` says how many 60 s
-- windows each figure rests on.
SELECT model, split_kind, group_value AS device_class, vel_mae_60s, constant_speed_vel_mae_60s,
       skill_60s, dist_mae_60s, windows, run_id
FROM latest_breakdown('device_class')
ORDER BY model, device_class;
