-- Image stage output (issue #4 fills it): occlusion and construction shares per camera frame,
-- and every class's share of the pixels, so that analysts can regroup classes in SQL without
-- running the model again (docs/queries.sql: custom_occlusion_group).

CREATE TABLE image (
    frame_id          INTEGER PRIMARY KEY REFERENCES frames (frame_id) ON DELETE CASCADE,
    config_id         INTEGER NOT NULL REFERENCES stage_configs (config_id),
    run_id            INTEGER NOT NULL REFERENCES runs (run_id),
    occlusion_pct     REAL NOT NULL CHECK (occlusion_pct BETWEEN 0 AND 100),   -- pixels on dynamic classes
    construction_pct  REAL CHECK (construction_pct BETWEEN 0 AND 100),         -- NULL: model has no construction classes
    construction_note TEXT,                                                    -- why construction_pct is NULL
    model             TEXT NOT NULL,                                           -- the model card's name
    model_sha256      TEXT NOT NULL,
    class_fractions   TEXT NOT NULL CHECK (json_valid(class_fractions))        -- {"car": 0.12, "road": 0.41, ...}, shares 0..1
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
    CAST(NULL AS REAL) AS precipitation_mm_h,
    CAST(NULL AS REAL) AS visibility_km,
    CAST(NULL AS REAL) AS uv_index,
    CAST(NULL AS REAL) AS temperature_c,
    CAST(NULL AS REAL) AS humidity_pct,
    CAST(NULL AS REAL) AS cloud_cover_pct,
    CAST(NULL AS REAL) AS wind_speed_m_s,
    CAST(NULL AS TEXT) AS weather_source,
    image.occlusion_pct AS image_occlusion_pct,
    image.construction_pct AS construction_pct,
    image.model AS image_model,
    CAST(NULL AS REAL) AS lidar_occlusion_pct,
    CAST(NULL AS INTEGER) AS lidar_points,
    CAST(NULL AS TEXT) AS lidar_model
FROM frames f
JOIN trips t ON t.trip_pk = f.trip_pk
JOIN sensors s ON s.sensor_pk = f.sensor_pk
LEFT JOIN sun ON sun.frame_id = f.frame_id
LEFT JOIN image ON image.frame_id = f.frame_id;
