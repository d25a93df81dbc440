-- Image stage, as built (issue #4): registered models, and the image table rebuilt so that
-- blank frames (Pit30M's white frames) are flagged with a NULL occlusion instead of counting
-- as unoccluded, with the frame's size and brightness kept for analysis.

-- `drivemeta model add FILE --card CARD`: the file (absolute path), its sha256 and the card
-- as canonical JSON. Results carry the card's name and the sha256.
CREATE TABLE models (
    model_pk   INTEGER PRIMARY KEY,
    name       TEXT NOT NULL UNIQUE,
    path       TEXT NOT NULL,
    sha256     TEXT NOT NULL CHECK (length(sha256) = 64),
    card       TEXT NOT NULL CHECK (json_valid(card)),
    added_at   TEXT NOT NULL
);

DROP VIEW labels;

CREATE TABLE image_rebuilt (
    frame_id          INTEGER PRIMARY KEY REFERENCES frames (frame_id) ON DELETE CASCADE,
    config_id         INTEGER NOT NULL REFERENCES stage_configs (config_id),
    run_id            INTEGER NOT NULL REFERENCES runs (run_id),
    occlusion_pct     REAL CHECK (occlusion_pct BETWEEN 0 AND 100),         -- pixels on dynamic classes; NULL: see note
    construction_pct  REAL CHECK (construction_pct BETWEEN 0 AND 100),      -- NULL: see construction_note
    construction_note TEXT,                                                 -- why construction_pct is NULL
    blank             INTEGER NOT NULL DEFAULT 0 CHECK (blank IN (0, 1)),   -- a blank (white) frame: not measured
    mean_value        REAL,                                                 -- mean of all channels, 0..255
    width             INTEGER,
    height            INTEGER,
    model             TEXT NOT NULL,                                        -- the model card's name
    model_sha256      TEXT NOT NULL,
    class_fractions   TEXT CHECK (class_fractions IS NULL OR json_valid(class_fractions)), -- {"car": 0.12, ...}: shares 0..1, absent = 0
    note              TEXT                                                  -- why occlusion_pct is NULL
);

INSERT INTO image_rebuilt (frame_id, config_id, run_id, occlusion_pct, construction_pct, construction_note,
                           model, model_sha256, class_fractions)
SELECT frame_id, config_id, run_id, occlusion_pct, construction_pct, construction_note, model, model_sha256, class_fractions
FROM image;
DROP TABLE image;
ALTER TABLE image_rebuilt RENAME TO image;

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
    CAST(NULL AS REAL) AS lidar_occlusion_pct,
    CAST(NULL AS INTEGER) AS lidar_points,
    CAST(NULL AS TEXT) AS lidar_model
FROM frames f
JOIN trips t ON t.trip_pk = f.trip_pk
JOIN sensors s ON s.sensor_pk = f.sensor_pk
LEFT JOIN sun ON sun.frame_id = f.frame_id
LEFT JOIN image ON image.frame_id = f.frame_id
LEFT JOIN weather ON weather.frame_id = f.frame_id;
