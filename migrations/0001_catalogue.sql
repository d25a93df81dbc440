-- drivemeta catalogue, schema version 1.
-- Times are UTC nanoseconds since 1970-01-01 (POSIX: leap seconds not counted); the `labels`
-- view renders them as RFC 3339 text and Unix seconds. Wall-clock bookkeeping columns
-- (*_at) are RFC 3339 text.

CREATE TABLE trips (
    trip_pk     INTEGER PRIMARY KEY,
    trip_id     TEXT NOT NULL UNIQUE,
    ingested_at TEXT NOT NULL
);

CREATE TABLE sensors (
    sensor_pk INTEGER PRIMARY KEY,
    name      TEXT NOT NULL UNIQUE
);

-- One row per sensor reading; (trip, sensor, time) identifies it.
CREATE TABLE frames (
    frame_id    INTEGER PRIMARY KEY,
    trip_pk     INTEGER NOT NULL REFERENCES trips (trip_pk),
    sensor_pk   INTEGER NOT NULL REFERENCES sensors (sensor_pk),
    time_ns     INTEGER NOT NULL,
    lat         REAL CHECK (lat BETWEEN -90 AND 90),
    lon         REAL CHECK (lon BETWEEN -180 AND 180),
    alt_m       REAL,
    heading_deg REAL CHECK (heading_deg >= 0 AND heading_deg < 360),
    path        TEXT,
    kind        TEXT NOT NULL CHECK (kind IN ('image', 'lidar', 'other')),
    UNIQUE (trip_pk, sensor_pk, time_ns)
);

-- One row per invocation of a command that changes the catalogue.
CREATE TABLE runs (
    run_id            INTEGER PRIMARY KEY,
    command           TEXT NOT NULL,
    status            TEXT NOT NULL CHECK (status IN ('running', 'completed', 'completed_with_failures', 'interrupted', 'failed', 'abandoned')),
    started_at        TEXT NOT NULL,
    finished_at       TEXT,
    drivemeta_version TEXT NOT NULL,
    pid               INTEGER NOT NULL,
    config            TEXT NOT NULL,      -- JSON: the options and configuration in effect
    processed         INTEGER NOT NULL DEFAULT 0, -- frames written (run) or rows ingested (ingest)
    failed            INTEGER NOT NULL DEFAULT 0, -- frames failed (run) or rows rejected (ingest)
    details           TEXT                -- JSON: per-stage or per-file counts
);

-- Manifest rows that `ingest` rejected, with where they came from and why.
CREATE TABLE rejected_rows (
    run_id INTEGER NOT NULL REFERENCES runs (run_id),
    file   TEXT NOT NULL,
    line   INTEGER NOT NULL,
    reason TEXT NOT NULL
);
CREATE INDEX rejected_rows_by_run ON rejected_rows (run_id);

-- Each distinct (algorithm version, parameters) a stage has run with. A stage row is up to date
-- when its config_id is the stage's current one.
CREATE TABLE stage_configs (
    config_id     INTEGER PRIMARY KEY,
    stage         TEXT NOT NULL,
    version       INTEGER NOT NULL,
    params        TEXT NOT NULL,          -- canonical JSON
    first_used_at TEXT NOT NULL,
    UNIQUE (stage, version, params)
);

-- Frames a stage could not annotate. Retryable failures are retried by later runs up to the
-- configured attempt count; permanent ones when the stage's configuration changes or with
-- `run --retry-failed`. A success deletes the frame's failure row.
CREATE TABLE failures (
    frame_id        INTEGER NOT NULL REFERENCES frames (frame_id) ON DELETE CASCADE,
    stage           TEXT NOT NULL,
    config_id       INTEGER NOT NULL REFERENCES stage_configs (config_id),
    attempts        INTEGER NOT NULL,
    retryable       INTEGER NOT NULL CHECK (retryable IN (0, 1)),
    last_error      TEXT NOT NULL,
    first_failed_at TEXT NOT NULL,
    last_failed_at  TEXT NOT NULL,
    last_run_id     INTEGER NOT NULL REFERENCES runs (run_id),
    PRIMARY KEY (frame_id, stage)
) WITHOUT ROWID;
CREATE INDEX failures_by_stage ON failures (stage, last_error);

-- Sun stage output: NREL SPA, topocentric, for the frame's time and place.
CREATE TABLE sun (
    frame_id               INTEGER PRIMARY KEY REFERENCES frames (frame_id) ON DELETE CASCADE,
    config_id              INTEGER NOT NULL REFERENCES stage_configs (config_id),
    run_id                 INTEGER NOT NULL REFERENCES runs (run_id),
    altitude_deg           REAL NOT NULL,  -- geometric (no refraction): Pit30M's sun altitude
    azimuth_deg            REAL NOT NULL,  -- clockwise from north
    altitude_refracted_deg REAL NOT NULL,  -- apparent, for the configured atmosphere
    camera_angle_deg       REAL,           -- sun vs optical axis; NULL without heading
    in_fov                 INTEGER         -- 0/1; NULL without heading
);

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
    CAST(NULL AS REAL) AS image_occlusion_pct,
    CAST(NULL AS REAL) AS construction_pct,
    CAST(NULL AS TEXT) AS image_model,
    CAST(NULL AS REAL) AS lidar_occlusion_pct,
    CAST(NULL AS INTEGER) AS lidar_points,
    CAST(NULL AS TEXT) AS lidar_model
FROM frames f
JOIN trips t ON t.trip_pk = f.trip_pk
JOIN sensors s ON s.sensor_pk = f.sensor_pk
LEFT JOIN sun ON sun.frame_id = f.frame_id;
