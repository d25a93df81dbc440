-- What each fetched (provider, location, UTC day) really holds (issue #16). A day is
-- complete when all 24 of its hours came back with a value for every requested variable;
-- otherwise missing_hours says how many did not. A day fetched while it was younger than
-- `[weather.open_meteo] recheck_days` (the archive's last days are provisional or not there
-- yet) and not complete is requested again by later runs; once fetched when older, its
-- missing hours are final. fetched_at_s is fetched_at in Unix seconds, to compare ages.
ALTER TABLE weather_fetches ADD COLUMN missing_hours INTEGER NOT NULL DEFAULT 0;
ALTER TABLE weather_fetches ADD COLUMN fetched_at_s REAL;

UPDATE weather_fetches SET fetched_at_s = CAST(strftime('%s', fetched_at) AS REAL);

-- Days fetched before this migration were marked fetched whatever came back: count what the
-- cache holds for them, so that the gaps of recent days are requested again.
UPDATE weather_fetches SET missing_hours = 24 - (
    SELECT count(*) FROM weather_hours h
    WHERE h.provider = weather_fetches.provider AND h.location_key = weather_fetches.location_key
      AND h.hour >= weather_fetches.day * 86400 AND h.hour < (weather_fetches.day + 1) * 86400
      AND h.temperature_c IS NOT NULL AND h.humidity_pct IS NOT NULL AND h.precipitation_mm_h IS NOT NULL
      AND h.cloud_cover_pct IS NOT NULL AND h.wind_speed_m_s IS NOT NULL
)
WHERE provider = 'open-meteo';
