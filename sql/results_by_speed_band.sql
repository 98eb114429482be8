-- Each model's latest test evaluation broken down by speed band (60 s against GNSS),
-- beside constant_speed on the same windows and the skill; `windows` says how many 60 s
-- windows each figure rests on. Bands in order of speed (0-5, 5-15, 15-25, 25+), by
-- their lower bound as a number.
SELECT model, split_kind, group_value AS speed_band, vel_mae_60s, constant_speed_vel_mae_60s,
       skill_60s, dist_mae_60s, windows, run_id
FROM latest_breakdown('speed_band')
ORDER BY model, TRY_CAST(regexp_extract(speed_band, '^[0-9.]+') AS DOUBLE), speed_band;
