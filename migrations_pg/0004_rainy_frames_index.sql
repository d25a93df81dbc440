-- The rainy frames (precipitation above 0.1 mm/h, the recipes' rain) with their
-- precipitation, in frame order: the rainy-night listings of docs/queries.sql start from them
-- instead of scanning every frame (bench/RESULTS.md). Aggregates read label_cells instead.
CREATE INDEX IF NOT EXISTS weather_rainy ON weather (frame_id, precipitation_mm_h) WHERE precipitation_mm_h > 0.1;
