-- SQLite schema 10 (migrations/0010_weather_coverage.sql): what each fetched (provider,
-- location, UTC day) really holds. missing_hours: of its 24 hours, how many came back absent
-- or with a null; fetched_at_s: fetched_at in Unix seconds. A day fetched while younger than
-- `recheck_days` and not complete is requested again by later runs.
ALTER TABLE weather_fetches ADD COLUMN missing_hours BIGINT NOT NULL DEFAULT 0;
ALTER TABLE weather_fetches ADD COLUMN fetched_at_s DOUBLE PRECISION;

UPDATE weather_fetches SET fetched_at_s = extract(epoch FROM fetched_at::timestamptz);

UPDATE weather_fetches f SET missing_hours = 24 - (
    SELECT count(*) FROM weather_hours h
    WHERE h.provider = f.provider AND h.location_key = f.location_key
      AND h.hour >= f.day * 86400 AND h.hour < (f.day + 1) * 86400
      AND h.temperature_c IS NOT NULL AND h.humidity_pct IS NOT NULL AND h.precipitation_mm_h IS NOT NULL
      AND h.cloud_cover_pct IS NOT NULL AND h.wind_speed_m_s IS NOT NULL
)
WHERE f.provider = 'open-meteo';
