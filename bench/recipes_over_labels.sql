-- The recipes of docs/queries.sql as they were before label_cells and the rainy-frames
-- index (every one over `labels`, one row per frame): bench/city.py times them beside
-- today's recipes in the same run (the baseline) and requires the same answers.

-- name: low_sun_share_per_trip
-- Share of frames with the sun below 10 degrees (low sun, glare-prone), per trip.
SELECT trip_id,
       count(*) AS frames,
       round(avg(sun_altitude_deg < 10), 4) AS low_sun_share
FROM labels
WHERE sun_altitude_deg IS NOT NULL
GROUP BY trip_id
ORDER BY low_sun_share DESC, trip_id;

-- name: sun_in_camera_view
-- Camera frames with the sun inside the field of view, in frame order: the whole listing
-- at once (docs/queries.sql reads it a page at a time; city.py walks every page and
-- requires these rows).
SELECT trip_id, sensor, time_utc, sun_camera_angle_deg,
       round(sun_altitude_refracted_deg, 2) AS sun_altitude_refracted_deg, frame_id
FROM labels
WHERE kind = 'image' AND sun_in_fov = 1
ORDER BY frame_id;

-- name: rainy_night_frames
-- Rainy night frames: precipitation above 0.1 mm/h with the sun more than 6 degrees below
-- the horizon (after civil dusk), in frame order; the whole listing at once.
SELECT trip_id, sensor, time_utc, precipitation_mm_h, round(sun_altitude_deg, 1) AS sun_altitude_deg, frame_id
FROM labels
WHERE precipitation_mm_h > 0.1 AND sun_altitude_deg < -6
ORDER BY frame_id;

-- name: rainy_night_share
-- The same as a share of all annotated frames.
SELECT count(*) AS annotated,
       round(avg(precipitation_mm_h > 0.1 AND sun_altitude_deg < -6), 4) AS rainy_night_share
FROM labels
WHERE precipitation_mm_h IS NOT NULL AND sun_altitude_deg IS NOT NULL;

-- name: heavy_occlusion_by_hour
-- Camera frames with more than 15 percent of the image on dynamic objects, by UTC hour of day.
-- Needs the image stage.
SELECT CAST(strftime('%H', unix_time, 'unixepoch') AS INTEGER) AS hour_utc,
       count(*) AS frames,
       round(avg(image_occlusion_pct > 15), 4) AS heavy_occlusion_share
FROM labels
WHERE image_occlusion_pct >= 0  -- not NULL; as a comparison it lets SQLite start from the image table
GROUP BY hour_utc
ORDER BY hour_utc;

-- name: frames_per_hour_and_sun
-- Frames per UTC hour of day with their mean sun altitude.
SELECT CAST(strftime('%H', unix_time, 'unixepoch') AS INTEGER) AS hour_utc,
       count(*) AS frames,
       round(avg(sun_altitude_deg), 2) AS mean_sun_altitude_deg
FROM labels
GROUP BY hour_utc
ORDER BY hour_utc;

-- name: custom_occlusion_group
-- Recompute an occlusion share with your own class group from the per-class pixel fractions
-- the image stage stores (no model run): here vehicles only, leaving people out. Change the
-- IN list to any class names of your model's card. Blank frames have no fractions: left out.
SELECT l.frame_id, l.trip_id, l.time_utc,
       round(100 * coalesce((SELECT sum(c.value) FROM json_each(i.class_fractions) c
                             WHERE c.key IN ('car', 'truck', 'bus', 'train', 'motorcycle', 'bicycle')), 0), 3)
           AS vehicle_occlusion_pct,
       l.image_occlusion_pct
FROM labels l
JOIN image i ON i.frame_id = l.frame_id
WHERE NOT i.blank
ORDER BY l.frame_id;

-- name: sun_glare_frames
-- Camera frames with glare (saturated blobs of at least 0.05 % of the frame: the quality
-- stage) while the sun is in the camera's field of view (the sun stage): sun glare, worst
-- first. Glare with the sun out of view is a reflection, headlights or a blown-out sky.
-- Needs the quality stage: `drivemeta run --stages sun,quality`.
SELECT frame_id, trip_id, time_utc, glare_pct, glare_blobs, round(sun_camera_angle_deg, 1) AS sun_camera_angle_deg
FROM labels
WHERE kind = 'image' AND glare_pct > 0 AND sun_in_fov = 1
ORDER BY glare_pct DESC, frame_id;

-- name: label_distribution_per_month
-- The conditions per UTC month (the Pit30M paper's per-month figures): frames, the share at
-- night (sun below -6 degrees) and at low sun (below 10), the share with rain (above 0.1
-- mm/h), the mean temperature and occlusions. Shares and means are over the frames with a
-- value (NULL where no frame of the month has one yet).
SELECT strftime('%Y-%m', unix_time, 'unixepoch') AS month,
       count(*) AS frames,
       round(avg(sun_altitude_deg < -6), 4) AS night_share,
       round(avg(sun_altitude_deg < 10), 4) AS low_sun_share,
       round(avg(precipitation_mm_h > 0.1), 4) AS rain_share,
       round(avg(temperature_c), 2) AS mean_temperature_c,
       round(avg(image_occlusion_pct), 2) AS mean_image_occlusion_pct,
       round(avg(lidar_occlusion_pct), 2) AS mean_lidar_occlusion_pct
FROM labels
GROUP BY month
ORDER BY month;

-- name: rainy_night_occluded_frames
-- Several conditions at once: camera frames at night (sun below -6 degrees), in rain (above
-- 0.1 mm/h) with more than 10 percent of the image on dynamic objects. Needs the sun, weather
-- and image stages.
SELECT frame_id, trip_id, sensor, time_utc, precipitation_mm_h,
       round(sun_altitude_deg, 1) AS sun_altitude_deg,
       round(image_occlusion_pct, 1) AS image_occlusion_pct
FROM labels
WHERE kind = 'image' AND sun_altitude_deg < -6 AND precipitation_mm_h > 0.1 AND image_occlusion_pct > 10
ORDER BY frame_id;

-- name: trip_summary
-- One row per trip: frames by kind, first and last frame, duration, night and rain shares,
-- mean sun altitude and occlusions.
SELECT trip_id,
       count(*) AS frames,
       sum(kind = 'image') AS camera_frames,
       sum(kind = 'lidar') AS lidar_frames,
       min(time_utc) AS first_frame_utc,
       max(time_utc) AS last_frame_utc,
       round(max(unix_time) - min(unix_time), 1) AS duration_s,
       round(avg(sun_altitude_deg < -6), 4) AS night_share,
       round(avg(precipitation_mm_h > 0.1), 4) AS rain_share,
       round(avg(sun_altitude_deg), 2) AS mean_sun_altitude_deg,
       round(avg(image_occlusion_pct), 2) AS mean_image_occlusion_pct,
       round(avg(lidar_occlusion_pct), 2) AS mean_lidar_occlusion_pct
FROM labels
GROUP BY trip_id
ORDER BY trip_id;
