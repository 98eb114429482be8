-- Hours of training windows per split, per device class and per speed band, for one
-- split version. A window starts every second, so window starts / 3600 = hours covered.
-- Parameters: $digest (VARCHAR: the split's digest, or a unique prefix of it).
WITH w AS (
    SELECT s.split, s.trajectory_id, s.start_sec
    FROM splits AS s
    WHERE s.digest LIKE $digest || '%'
),
banded AS (
    SELECT
        w.split,
        t.device_class,
        CASE WHEN g.speed_mps < 5 THEN '0-5 m/s'
             WHEN g.speed_mps < 15 THEN '5-15 m/s'
             WHEN g.speed_mps < 25 THEN '15-25 m/s'
             ELSE '25+ m/s' END AS speed_band
    FROM w
    JOIN trajectories AS t ON t.trajectory_id = w.trajectory_id
    JOIN gnss AS g ON g.trajectory_id = w.trajectory_id AND g.sec = w.start_sec
)
SELECT split, device_class, speed_band, round(count(*) / 3600.0, 3) AS hours,
       count(*) AS windows
FROM banded
GROUP BY ALL
ORDER BY split, device_class, speed_band;
