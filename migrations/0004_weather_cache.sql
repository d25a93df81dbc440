-- Hourly weather fetched from remote providers (Open-Meteo), kept so that re-runs and
-- backfills request nothing twice. A (provider, location, UTC day) in weather_fetches has been
-- fetched, even if every value came back NULL; weather_hours holds the hours themselves.

CREATE TABLE weather_fetches (
    provider     TEXT NOT NULL,
    location_key TEXT NOT NULL,
    day          INTEGER NOT NULL,      -- Unix day number (UTC)
    fetched_at   TEXT NOT NULL,
    PRIMARY KEY (provider, location_key, day)
) WITHOUT ROWID;

CREATE TABLE weather_hours (
    provider           TEXT NOT NULL,
    location_key       TEXT NOT NULL,   -- e.g. the model grid point '40.40,-80.00'
    hour               INTEGER NOT NULL, -- Unix seconds, start of the UTC hour
    latitude           REAL NOT NULL,
    longitude          REAL NOT NULL,
    precipitation_mm_h REAL,            -- Open-Meteo: sum over the preceding hour
    visibility_km      REAL,
    uv_index           REAL,
    temperature_c      REAL,
    humidity_pct       REAL,
    cloud_cover_pct    REAL,
    wind_speed_m_s     REAL,
    PRIMARY KEY (provider, location_key, hour)
) WITHOUT ROWID;
