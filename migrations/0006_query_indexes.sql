-- Indexes for the selective recipes of docs/queries.sql on city-scale catalogues (issue #8,
-- bench/city.py): camera frames with the sun in view (a few percent of the sun rows), and
-- image frames by occlusion (recipes filter with `image_occlusion_pct >= 0` or a threshold,
-- which lets SQLite drive the query from the image table). Whole-catalogue aggregates scan
-- every frame whatever the indexes (bench/RESULTS.md).
CREATE INDEX IF NOT EXISTS sun_in_view ON sun (frame_id) WHERE in_fov = 1;
CREATE INDEX IF NOT EXISTS image_by_occlusion ON image (occlusion_pct);
