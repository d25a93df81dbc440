-- Camera frames with the sun in view in the order of docs/queries.sql's sun_in_camera_view
-- (closest to the optical axis first, then frame_id): the recipe reads one page of it at a
-- time, after the last row's key, so a page costs the same at any catalogue size. About one
-- sun row in ten is in view.
CREATE INDEX IF NOT EXISTS sun_in_view_by_angle ON sun (camera_angle_deg, frame_id) WHERE in_fov = 1;
