-- Weather stage output: the seven Pit30M weather labels per frame, where each came from.

CREATE TABLE weather (
    frame_id           INTEGER PRIMARY KEY REFERENCES frames (frame_id) ON DELETE CASCADE,
    config_id          INTEGER NOT NULL REFERENCES stage_configs (config_id),
    run_id             INTEGER NOT NULL REFERENCES runs (run_id),
    precipitation_mm_h REAL,
    visibility_km      REAL,
    uv_index           REAL,
    temperature_c      REAL,
    humidity_pct       REAL,
    cloud_cover_pct    REAL,
    wind_speed_m_s     REAL,
    source             TEXT,            -- providers used, e.g. 'darksky+isd+computed'; NULL: none covers the frame
    -- One letter per field, in the order precipitation, visibility, uv, temperature, humidity,
    -- cloud cover, wind: d = darksky, i = isd, o = open-meteo, c = computed (clear sky x cloud factor),
    -- s = computed (clear sky, cloud cover unknown), - = none. Compact: 30M frames x 7 bytes.
    field_sources      TEXT NOT NULL CHECK (length(field_sources) = 7),
    note               TEXT             -- why fields are NULL (provider coverage)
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
    CAST(NULL AS REAL) AS lidar_occlusion_pct,
    CAST(NULL AS INTEGER) AS lidar_points,
    CAST(NULL AS TEXT) AS lidar_model
FROM frames f
JOIN trips t ON t.trip_pk = f.trip_pk
JOIN sensors s ON s.sensor_pk = f.sensor_pk
LEFT JOIN sun ON sun.frame_id = f.frame_id
LEFT JOIN image ON image.frame_id = f.frame_id
LEFT JOIN weather ON weather.frame_id = f.frame_id;
