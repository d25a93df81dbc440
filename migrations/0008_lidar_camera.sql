-- The LiDAR stage's camera method (issue #5): calibrations of LiDAR/camera sensor pairs, the
-- image stage's class maps that points are looked up in, and which camera frames labelled a
-- sweep.

-- Where each class is in a frame (drivemeta's class-map bytes, see src/vision/class_map.rs),
-- kept when [image] class_maps asks for the frame's sensor.
ALTER TABLE image ADD COLUMN class_map BLOB;

-- How a LiDAR sensor's points map into a camera's image: `drivemeta calibration add`.
-- trip_id '' is the pair's calibration for every trip that has none of its own.
CREATE TABLE calibrations (
    calibration_pk INTEGER PRIMARY KEY,
    trip_id        TEXT NOT NULL DEFAULT '',
    lidar_sensor   TEXT NOT NULL,
    camera_sensor  TEXT NOT NULL,
    calibration    TEXT NOT NULL CHECK (json_valid(calibration)), -- {"p": 3x4, "r0_rect": 3x3, "tr_velo_to_cam": 3x4}
    source         TEXT NOT NULL,                                 -- the file it came from
    added_at       TEXT NOT NULL,
    UNIQUE (trip_id, lidar_sensor, camera_sensor)
);

-- Camera method: the camera frames used, as [{"frame_id", "sensor", "offset_s", "in_view",
-- "calibration_pk"}]; NULL for the range-model method.
ALTER TABLE lidar ADD COLUMN cameras TEXT CHECK (cameras IS NULL OR json_valid(cameras));
