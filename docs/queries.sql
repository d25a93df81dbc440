-- SQL recipes over the `labels` view (one row per frame) and `label_cells` (counts and sums
-- per trip, UTC hour and kind: the aggregates read it, see docs/catalogue.md) (SQLite).
-- Each query has a name line that tests/integration/queries.rs uses to run it against a
-- fixture catalogue.
--   sqlite3 drivemeta.sqlite < docs/queries.sql      (or paste one into any SQLite client)

-- name: low_sun_share_per_trip
-- Share of frames with the sun below 10 degrees (low sun, glare-prone), per trip. From
-- label_cells: the catalogue's counts per trip, UTC hour and kind, kept up to date by every
-- command that writes; it reads a few thousand cells, not every frame.
SELECT trip_id,
       sum(sun_frames) AS frames,
       round(1.0 * sum(sun_low_frames) / sum(sun_frames), 4) AS low_sun_share
FROM label_cells
GROUP BY trip_id
HAVING sum(sun_frames) > 0
ORDER BY low_sun_share DESC, trip_id;

-- name: time_of_day_share_per_trip
-- Shares of each trip's frames by time of day (the sun stage's time_of_day: day with the
-- sun's upper limb above the horizon, dawn and dusk in civil twilight, night below -6
-- degrees), as BDD100K and ZOD tag their frames. From label_cells: milliseconds at any size.
SELECT trip_id,
       sum(sun_frames) AS frames,
       round(1.0 * sum(sun_day_frames) / sum(sun_frames), 4) AS day_share,
       round(1.0 * sum(sun_dawn_frames) / sum(sun_frames), 4) AS dawn_share,
       round(1.0 * sum(sun_dusk_frames) / sum(sun_frames), 4) AS dusk_share,
       round(1.0 * sum(sun_night_frames) / sum(sun_frames), 4) AS night_share
FROM label_cells
GROUP BY trip_id
HAVING sum(sun_frames) > 0
ORDER BY trip_id;

-- name: sun_in_camera_view
-- Camera frames with the sun inside the field of view, with its angle from the optical
-- axis, in frame order (trip by trip as ingested; new frames come last, so a nightly job
-- can list only what is new). A page of 10,000 rows: at fleet scale they are millions, and
-- fetching them all takes the client some 5 us a row. For the next page, replace 0 with
-- the last row's frame_id. It walks the index of the in-view sun rows (CROSS JOIN keeps
-- that order for SQLite), so every page takes the same time whatever the catalogue's size.
-- To rank frames by the angle, narrow them first (AND l.sun_camera_angle_deg < 2) and
-- order by it.
SELECT l.trip_id, l.sensor, l.time_utc, l.sun_camera_angle_deg,
       round(l.sun_altitude_refracted_deg, 2) AS sun_altitude_refracted_deg, l.frame_id
FROM sun AS in_view
CROSS JOIN labels AS l ON l.frame_id = in_view.frame_id
WHERE in_view.in_fov = 1 AND in_view.frame_id > 0 AND l.kind = 'image'
ORDER BY in_view.frame_id
LIMIT 10000;

-- name: rainy_night_frames
-- Rainy night frames: precipitation above 0.1 mm/h with the sun more than 6 degrees below
-- the horizon (after civil dusk), in frame order (trip by trip as ingested; new frames come
-- last, so a nightly job can list only what is new). Needs the weather stage. A page of
-- 10,000 rows: for the next, replace 0 with the last row's frame_id. It walks the rainy
-- frames' index (CROSS JOIN keeps that order for SQLite), not every frame.
SELECT l.trip_id, l.sensor, l.time_utc, l.precipitation_mm_h,
       round(l.sun_altitude_deg, 1) AS sun_altitude_deg, l.frame_id
FROM weather AS rainy
CROSS JOIN labels AS l ON l.frame_id = rainy.frame_id
WHERE rainy.precipitation_mm_h > 0.1 AND rainy.frame_id > 0
  AND l.sun_altitude_deg < -6
ORDER BY rainy.frame_id
LIMIT 10000;

-- name: rainy_night_share
-- The same as a share of all frames with both a sun and a precipitation value.
SELECT coalesce(sum(precipitation_sun_frames), 0) AS annotated,
       round(1.0 * sum(rainy_night_frames) / nullif(sum(precipitation_sun_frames), 0), 4) AS rainy_night_share
FROM label_cells;

-- name: snowy_night_frames
-- Frames in falling snow at night (the weather stage's condition 'snow', the sun stage's
-- time_of_day 'night': the sun more than 6 degrees below the horizon), with the snow on the
-- ground, in frame order (new frames come last). A page of 10,000 rows: for the next,
-- replace 0 with the last row's frame_id. It walks the snowy frames' index (migration
-- 0014), not every weather row (CROSS JOIN keeps that order for SQLite).
SELECT l.trip_id, l.sensor, l.time_utc, l.snowfall_cm_h, l.snow_depth_cm,
       round(l.sun_altitude_deg, 1) AS sun_altitude_deg, l.frame_id
FROM weather AS snowy
CROSS JOIN labels AS l ON l.frame_id = snowy.frame_id
WHERE snowy.condition = 'snow' AND snowy.frame_id > 0
  AND l.time_of_day = 'night'
ORDER BY snowy.frame_id
LIMIT 10000;

-- name: wet_road_low_sun_frames
-- Camera frames on a wet road with the sun up but low (below 10 degrees): the glare off wet
-- asphalt that blinds cameras, in frame order. A page of 10,000 rows: for the next, replace
-- 0 with the last row's frame_id.
SELECT l.trip_id, l.sensor, l.time_utc, l.condition,
       round(l.sun_altitude_deg, 1) AS sun_altitude_deg, l.sun_in_fov, l.frame_id
FROM weather AS wet
CROSS JOIN labels AS l ON l.frame_id = wet.frame_id
WHERE wet.road_surface = 'wet' AND wet.frame_id > 0
  AND l.kind = 'image' AND l.time_of_day = 'day' AND l.sun_altitude_deg < 10
ORDER BY wet.frame_id
LIMIT 10000;

-- name: conditions_per_month
-- Per month: how many frames have a condition class and a road surface, and the shares of
-- snow, fog and of wet, snowy and icy roads among them. From label_cells: milliseconds at
-- any size. Every class at once: SELECT condition, count(*) FROM labels GROUP BY condition
-- (which reads every frame).
SELECT strftime('%Y-%m', hour_start, 'unixepoch') AS month,
       sum(condition_frames) AS classified,
       round(1.0 * sum(snow_frames) / nullif(sum(condition_frames), 0), 4) AS snow_share,
       round(1.0 * sum(fog_frames) / nullif(sum(condition_frames), 0), 4) AS fog_share,
       sum(road_surface_frames) AS road_classified,
       round(1.0 * sum(wet_road_frames) / nullif(sum(road_surface_frames), 0), 4) AS wet_road_share,
       round(1.0 * sum(snowy_road_frames) / nullif(sum(road_surface_frames), 0), 4) AS snowy_road_share,
       round(1.0 * sum(icy_road_frames) / nullif(sum(road_surface_frames), 0), 4) AS icy_road_share
FROM label_cells
GROUP BY month
HAVING sum(condition_frames) + sum(road_surface_frames) > 0
ORDER BY month;

-- name: crowded_crossing_frames
-- Camera frames with five pedestrians or more (the image stage's count, from a detector or an
-- instance-mask model whose card groups pedestrians: docs/image.md), with the cyclists and
-- vehicles beside them, in frame order. A page of 10,000 rows: for the next, replace 0 with
-- the last row's frame_id. It walks the crowded frames' index (the image table's
-- image_crowded), not every image row.
SELECT l.trip_id, l.sensor, l.time_utc, l.pedestrians, l.cyclists, l.vehicles, l.frame_id
FROM image AS crowded
CROSS JOIN labels AS l ON l.frame_id = crowded.frame_id
WHERE crowded.pedestrians >= 5 AND crowded.frame_id > 0
ORDER BY crowded.frame_id
LIMIT 10000;

-- name: crowded_lidar_frames
-- LiDAR sweeps with 10 percent of their points or more on dynamic objects (the LiDAR stage), with
-- how sure each share is: lidar_ambiguous_pct is the percentage points of it counted on a guess
-- (points in overlapping boxes, or in a box around two objects); under 1, the share stands to
-- about a point. lidar_gated_pct: of the points in dynamic boxes and masks, the percent the
-- depth gate set aside. The camera method only (the range method leaves both NULL):
-- docs/lidar.md. A page of 10,000 rows: for the next, replace 0 with the last row's frame_id.
-- It walks the crowded sweeps' index (the LiDAR table's lidar_crowded), not every sweep.
SELECT l.trip_id, l.sensor, l.time_utc, l.lidar_occlusion_pct, l.lidar_ambiguous_pct, l.lidar_gated_pct, l.frame_id
FROM lidar AS crowded
CROSS JOIN labels AS l ON l.frame_id = crowded.frame_id
WHERE crowded.occlusion_pct >= 10 AND crowded.frame_id > 0
ORDER BY crowded.frame_id
LIMIT 10000;

-- name: heavy_occlusion_by_hour
-- Camera frames with more than 15 percent of the image on dynamic objects, by UTC hour of day.
-- Needs the image stage.
SELECT CAST(strftime('%H', hour_start, 'unixepoch') AS INTEGER) AS hour_utc,
       sum(image_occlusion_frames) AS frames,
       round(1.0 * sum(image_heavy_occlusion_frames) / sum(image_occlusion_frames), 4) AS heavy_occlusion_share
FROM label_cells
GROUP BY hour_utc
HAVING sum(image_occlusion_frames) > 0
ORDER BY hour_utc;

-- name: frames_per_hour_and_sun
-- Frames per UTC hour of day with their mean sun altitude.
SELECT CAST(strftime('%H', hour_start, 'unixepoch') AS INTEGER) AS hour_utc,
       sum(frames) AS frames,
       round(sum(sun_altitude_sum) / nullif(sum(sun_frames), 0), 2) AS mean_sun_altitude_deg
FROM label_cells
GROUP BY hour_utc
ORDER BY hour_utc;

-- name: custom_occlusion_group
-- Recompute an occlusion share with your own class group from the per-class pixel fractions
-- the image stage stores (no model run): here vehicles only, leaving people out. Change the
-- IN list to any class names of your model's card. Blank frames have no fractions: left out.
-- A page of 10,000 rows in frame order: for the next, replace 0 with the last row's
-- frame_id. It walks the image rows (CROSS JOIN keeps that order for SQLite), not every frame.
SELECT l.frame_id, l.trip_id, l.time_utc,
       round(100 * coalesce((SELECT sum(c.value) FROM json_each(i.class_fractions) c
                             WHERE c.key IN ('car', 'truck', 'bus', 'train', 'motorcycle', 'bicycle')), 0), 3)
           AS vehicle_occlusion_pct,
       l.image_occlusion_pct
FROM image AS i
CROSS JOIN labels AS l ON l.frame_id = i.frame_id
WHERE NOT i.blank AND i.frame_id > 0
ORDER BY i.frame_id
LIMIT 10000;

-- name: sun_glare_frames
-- Camera frames with glare (saturated blobs of at least 0.05 % of the frame: the quality
-- stage) while the sun is in the camera's field of view (the sun stage): sun glare, worst
-- first. Glare with the sun out of view is a reflection, headlights or a blown-out sky.
-- Needs the quality stage: `drivemeta run --stages sun,quality`.
-- (It starts from the frames with glare: the IN list tells SQLite where to begin.)
SELECT frame_id, trip_id, time_utc, glare_pct, glare_blobs, round(sun_camera_angle_deg, 1) AS sun_camera_angle_deg
FROM labels
WHERE frame_id IN (SELECT frame_id FROM quality WHERE glare_pct > 0)
  AND kind = 'image' AND glare_pct > 0 AND sun_in_fov = 1
ORDER BY glare_pct DESC, frame_id;

-- name: label_distribution_per_month
-- The conditions per UTC month (the Pit30M paper's per-month figures): frames, the share at
-- night (sun below -6 degrees) and at low sun (below 10), the share with rain (above 0.1
-- mm/h), the mean temperature and occlusions. Shares and means are over the frames with a
-- value (NULL where no frame of the month has one yet).
SELECT strftime('%Y-%m', hour_start, 'unixepoch') AS month,
       sum(frames) AS frames,
       round(1.0 * sum(sun_night_frames) / nullif(sum(sun_frames), 0), 4) AS night_share,
       round(1.0 * sum(sun_low_frames) / nullif(sum(sun_frames), 0), 4) AS low_sun_share,
       round(1.0 * sum(rain_frames) / nullif(sum(precipitation_frames), 0), 4) AS rain_share,
       round(sum(temperature_sum) / nullif(sum(temperature_frames), 0), 2) AS mean_temperature_c,
       round(sum(image_occlusion_sum) / nullif(sum(image_occlusion_frames), 0), 2) AS mean_image_occlusion_pct,
       round(sum(lidar_occlusion_sum) / nullif(sum(lidar_occlusion_frames), 0), 2) AS mean_lidar_occlusion_pct
FROM label_cells
GROUP BY month
ORDER BY month;

-- name: rainy_night_occluded_frames
-- Several conditions at once: camera frames at night (sun below -6 degrees), in rain (above
-- 0.1 mm/h) with more than 10 percent of the image on dynamic objects. Needs the sun, weather
-- and image stages. A page of 10,000 rows in frame order: for the next, replace 0 with the
-- last row's frame_id. It walks the rainy frames' index and tests the image and sun rows
-- (their tables, not the view) before it builds a row of `labels`: CROSS JOIN keeps that
-- order for SQLite, so a page costs the rainy frames it passes, not every frame.
SELECT l.frame_id, l.trip_id, l.sensor, l.time_utc, l.precipitation_mm_h,
       round(l.sun_altitude_deg, 1) AS sun_altitude_deg,
       round(l.image_occlusion_pct, 1) AS image_occlusion_pct
FROM weather AS rainy
CROSS JOIN image AS occluded ON occluded.frame_id = rainy.frame_id
CROSS JOIN sun AS night ON night.frame_id = rainy.frame_id
CROSS JOIN labels AS l ON l.frame_id = rainy.frame_id
WHERE rainy.precipitation_mm_h > 0.1 AND rainy.frame_id > 0
  AND occluded.occlusion_pct > 10 AND night.altitude_deg < -6
  AND l.kind = 'image'
ORDER BY rainy.frame_id
LIMIT 10000;

-- name: trip_summary
-- One row per trip: frames by kind, first and last frame, duration, night and rain shares,
-- mean sun altitude and occlusions.
SELECT trip_id,
       sum(frames) AS frames,
       sum(CASE WHEN kind = 'image' THEN frames ELSE 0 END) AS camera_frames,
       sum(CASE WHEN kind = 'lidar' THEN frames ELSE 0 END) AS lidar_frames,
       min(first_time_utc) AS first_frame_utc,
       max(last_time_utc) AS last_frame_utc,
       round(max(last_unix_time) - min(first_unix_time), 1) AS duration_s,
       round(1.0 * sum(sun_night_frames) / nullif(sum(sun_frames), 0), 4) AS night_share,
       round(1.0 * sum(rain_frames) / nullif(sum(precipitation_frames), 0), 4) AS rain_share,
       round(sum(sun_altitude_sum) / nullif(sum(sun_frames), 0), 2) AS mean_sun_altitude_deg,
       round(sum(image_occlusion_sum) / nullif(sum(image_occlusion_frames), 0), 2) AS mean_image_occlusion_pct,
       round(sum(lidar_occlusion_sum) / nullif(sum(lidar_occlusion_frames), 0), 2) AS mean_lidar_occlusion_pct
FROM label_cells
GROUP BY trip_id
ORDER BY trip_id;
