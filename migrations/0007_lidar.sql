-- LiDAR stage output (issue #5): the share of a sweep's points on dynamic objects, how it was
-- measured, and the counts behind it. The labels view gains its three LiDAR columns.

CREATE TABLE lidar (
    frame_id       INTEGER PRIMARY KEY REFERENCES frames (frame_id) ON DELETE CASCADE,
    config_id      INTEGER NOT NULL REFERENCES stage_configs (config_id),
    run_id         INTEGER NOT NULL REFERENCES runs (run_id),
    method         TEXT NOT NULL CHECK (method IN ('range-model', 'camera')),
    occlusion_pct  REAL CHECK (occlusion_pct BETWEEN 0 AND 100),  -- dynamic / counted points; NULL: see note
    points         INTEGER NOT NULL,   -- points counted: range-model, every point that projects; camera, those in view
    dynamic_points INTEGER NOT NULL,
    sweep_points   INTEGER NOT NULL,   -- points in the file
    class_counts   TEXT NOT NULL CHECK (json_valid(class_counts)), -- {"car": 120, ...}: counted points per class
    intensity      TEXT NOT NULL,      -- 'file', or 'filled:<raw value>' for sweeps without intensity (the card's)
    model          TEXT NOT NULL,      -- the model card's name
    model_sha256   TEXT NOT NULL,
    note           TEXT                -- why occlusion_pct is NULL
);

DROP VIEW labels;
CREATE VIEW labels AS
SELECT
    f.frame_id,
    t.trip_id,
    s.name AS sensor,
    f.kind,
    strftime('%Y-%m-%dT%H:%M:%S', f.time_ns / 1000000000 - (f.time_ns % 1000000000 < 0), 'unixepoch')
        || printf('.%09dZ', (f.time_ns % 1000000000 + 1000000000) % 1000000000) AS time_utc,
    f.time_ns / 1e9 AS unix_time,
    f.lat,
    f.lon,
    f.alt_m,
    f.heading_deg,
    sun.altitude_deg AS sun_altitude_deg,
    sun.azimuth_deg AS sun_azimuth_deg,
    sun.altitude_refracted_deg AS sun_altitude_refracted_deg,
    sun.camera_angle_deg AS sun_camera_angle_deg,
    sun.in_fov AS sun_in_fov,
    weather.precipitation_mm_h AS precipitation_mm_h,
    weather.visibility_km AS visibility_km,
    weather.uv_index AS uv_index,
    weather.temperature_c AS temperature_c,
    weather.humidity_pct AS humidity_pct,
    weather.cloud_cover_pct AS cloud_cover_pct,
    weather.wind_speed_m_s AS wind_speed_m_s,
    weather.source AS weather_source,
    image.occlusion_pct AS image_occlusion_pct,
    image.construction_pct AS construction_pct,
    image.model AS image_model,
    lidar.occlusion_pct AS lidar_occlusion_pct,
    lidar.points AS lidar_points,
    lidar.model AS lidar_model
FROM frames f
JOIN trips t ON t.trip_pk = f.trip_pk
JOIN sensors s ON s.sensor_pk = f.sensor_pk
LEFT JOIN sun ON sun.frame_id = f.frame_id
LEFT JOIN image ON image.frame_id = f.frame_id
LEFT JOIN weather ON weather.frame_id = f.frame_id
LEFT JOIN lidar ON lidar.frame_id = f.frame_id;
