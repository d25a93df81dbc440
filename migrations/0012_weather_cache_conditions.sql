-- The weather cache's present weather and snow (issue #34): Open-Meteo's weather_code (WMO
-- 4677), snowfall (cm over the preceding hour) and snow_depth (cm on the ground).
-- weather_fetches.variables is the set of variables a day was fetched with: 1, the five
-- fields of 0004 (the days cached before this migration); 2, with these three. A day fetched
-- with an older set is requested again (`drivemeta run --plan` counts them).
ALTER TABLE weather_hours ADD COLUMN weather_code INTEGER;
ALTER TABLE weather_hours ADD COLUMN snowfall_cm_h REAL;
ALTER TABLE weather_hours ADD COLUMN snow_depth_cm REAL;
ALTER TABLE weather_fetches ADD COLUMN variables INTEGER NOT NULL DEFAULT 1;
