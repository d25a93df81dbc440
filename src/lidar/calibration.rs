//! LiDAR-to-camera geometry: KITTI calibration files, projecting points into an image, and
//! KITTI `label_2` 3D boxes (to count the points inside them).
//!
//! Conventions are KITTI's: the velodyne frame (x forward, y left, z up) goes to the
//! reference camera by `Tr_velo_to_cam`, is rectified by `R0_rect`, and projected by the
//! camera's `P` matrix (3 x 4, pixels). Boxes are in rectified camera coordinates: location
//! is the bottom centre, `rotation_y` turns about the camera's y axis (down).

/// Why a text or a set of matrices is not a camera calibration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    /// The file has no line for a key the calibration needs.
    #[error("no '{key}:' line")]
    MissingEntry { key: String },
    /// A key's line does not hold the expected count of finite numbers.
    #[error("{message}")]
    BadEntry { key: String, message: String },
    /// Values that cannot be a camera calibration: not finite, rotations that are not
    /// rotations, a projection that is not a rectified pinhole camera's.
    #[error("{0}")]
    NotACalibration(String),
}

/// A line of a KITTI `label_2` file that is not an object.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("label line {line}: {problem}")]
pub struct LabelError {
    /// 1-based.
    pub line: usize,
    pub problem: String,
}

/// A 3 x 4 matrix, rows first.
pub type Matrix34 = [[f64; 4]; 3];

/// The calibration that takes velodyne points into one camera's image.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct KittiCalibration {
    /// The camera's projection (rectified camera to pixels).
    pub p: Matrix34,
    /// Rectifying rotation of the reference camera.
    pub r0_rect: [[f64; 3]; 3],
    /// Velodyne to reference camera.
    pub tr_velo_to_cam: Matrix34,
}

/// Where a point falls in an image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImagePoint {
    pub u: f64,
    pub v: f64,
    /// Distance along the optical axis (metres, > 0: in front of the camera).
    pub depth: f64,
}

impl KittiCalibration {
    /// Parses a KITTI object calibration file (`P0:`..`P3:`, `R0_rect:`, `Tr_velo_to_cam:`)
    /// for camera `camera` (2 = left colour).
    pub fn parse_object(text: &str, camera: usize) -> Result<KittiCalibration, CalibrationError> {
        let p = matrix34(&entry(text, &format!("P{camera}"), 12)?);
        let r0_rect = matrix33(&entry(text, "R0_rect", 9)?);
        let tr_velo_to_cam = matrix34(&entry(text, "Tr_velo_to_cam", 12)?);
        KittiCalibration { p, r0_rect, tr_velo_to_cam }.validated()
    }

    /// Parses a KITTI raw recording's `calib_cam_to_cam.txt` (`P_rect_0N:`, `R_rect_00:`)
    /// and `calib_velo_to_cam.txt` (`R:`, `T:`) for camera `camera`.
    pub fn parse_raw(cam_to_cam: &str, velo_to_cam: &str, camera: usize) -> Result<KittiCalibration, CalibrationError> {
        let p = matrix34(&entry(cam_to_cam, &format!("P_rect_{camera:02}"), 12)?);
        let r0_rect = matrix33(&entry(cam_to_cam, "R_rect_00", 9)?);
        let r = entry(velo_to_cam, "R", 9)?;
        let t = entry(velo_to_cam, "T", 3)?;
        let tr_velo_to_cam = [[r[0], r[1], r[2], t[0]], [r[3], r[4], r[5], t[1]], [r[6], r[7], r[8], t[2]]];
        KittiCalibration { p, r0_rect, tr_velo_to_cam }.validated()
    }

    /// A calibration from explicit matrices: `projection` (3 x 4, rectified camera to
    /// pixels), `lidar_to_camera` (3 x 4 rotation and translation, metres) and an optional
    /// rectifying rotation (identity when absent).
    pub fn from_matrices(
        projection: Matrix34,
        lidar_to_camera: Matrix34,
        rectification: Option<[[f64; 3]; 3]>,
    ) -> Result<KittiCalibration, CalibrationError> {
        let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        KittiCalibration { p: projection, r0_rect: rectification.unwrap_or(identity), tr_velo_to_cam: lidar_to_camera }
            .validated()
    }

    /// Refuses what cannot be a camera calibration: values that are not finite, rotations
    /// that are not rotations (a transposed or mistyped matrix), a projection whose third
    /// row does not measure depth along the optical axis.
    fn validated(self) -> Result<KittiCalibration, CalibrationError> {
        use CalibrationError::NotACalibration;
        let values =
            self.p.iter().flatten().chain(self.r0_rect.iter().flatten()).chain(self.tr_velo_to_cam.iter().flatten());
        if values.into_iter().any(|v| !v.is_finite()) {
            return Err(NotACalibration("a calibration value is not finite".into()));
        }
        let rotation_of =
            |m: &Matrix34| [[m[0][0], m[0][1], m[0][2]], [m[1][0], m[1][1], m[1][2]], [m[2][0], m[2][1], m[2][2]]];
        for (name, r) in [
            ("the rectifying rotation", self.r0_rect),
            ("the LiDAR-to-camera rotation", rotation_of(&self.tr_velo_to_cam)),
        ] {
            let worst = (0..3)
                .flat_map(|i| (0..3).map(move |j| (i, j)))
                .map(|(i, j)| {
                    let dot: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
                    (dot - if i == j { 1.0 } else { 0.0 }).abs()
                })
                .fold(0.0, f64::max);
            if worst > 1e-3 || det3(&r) <= 0.0 {
                return Err(NotACalibration(format!(
                    "{name} is not a rotation (rows must be orthonormal with determinant +1; off by {worst:.2e})"
                )));
            }
        }
        if self.p[2][0] != 0.0 || self.p[2][1] != 0.0 || self.p[2][2] <= 0.0 {
            return Err(NotACalibration(
                "the projection's third row must be [0, 0, s, t] with s > 0 (a rectified pinhole camera)".into(),
            ));
        }
        Ok(self)
    }

    /// A velodyne point in rectified camera coordinates.
    pub fn velo_to_rect(&self, point: [f64; 3]) -> [f64; 3] {
        let reference = apply34(&self.tr_velo_to_cam, point);
        let r = &self.r0_rect;
        std::array::from_fn(|i| r[i][0] * reference[0] + r[i][1] * reference[1] + r[i][2] * reference[2])
    }

    /// Where a velodyne point falls in the image; `None` behind the camera or outside a
    /// `width` x `height` image.
    pub fn project(&self, point: [f64; 3], width: u32, height: u32) -> Option<ImagePoint> {
        let rect = self.velo_to_rect(point);
        let [u, v, w] = apply34(&self.p, rect);
        if rect[2] <= 0.0 || w <= 0.0 {
            return None;
        }
        let (u, v) = (u / w, v / w);
        (u >= 0.0 && v >= 0.0 && u < f64::from(width) && v < f64::from(height)).then_some(ImagePoint {
            u,
            v,
            depth: rect[2],
        })
    }
}

impl KittiCalibration {
    /// Pixels per unit of height over depth along the optical axis: an object `h` tall at depth
    /// `z` spans `focal_y() * h / z` rows (the projection's third row is `[0, 0, s, t]`).
    pub fn focal_y(&self) -> f64 {
        self.p[1][1] / self.p[2][2]
    }

    /// The velodyne point seen at pixel `(u, v)` at `depth` along the optical axis (the
    /// inverse of [`Self::project`]: rectified camera, then reference camera, then velodyne).
    pub fn back_project(&self, u: f64, v: f64, depth: f64) -> Option<[f64; 3]> {
        let p = &self.p;
        if p[2][0] != 0.0 || p[2][1] != 0.0 {
            return None; // not a camera matrix of the rectified frame (KITTI's third row is [0 0 1 t])
        }
        // P [x y z 1]' = w [u v 1]' with z = depth: w from the third row, then x and y from
        // the first two (a 2 x 2 system).
        let w = p[2][2] * depth + p[2][3];
        let (a, b, c) = (p[0][0], p[0][1], u * w - p[0][2] * depth - p[0][3]);
        let (d, e, f) = (p[1][0], p[1][1], v * w - p[1][2] * depth - p[1][3]);
        let det = a * e - b * d;
        if det.abs() < 1e-12 {
            return None;
        }
        let rect = [(c * e - b * f) / det, (a * f - c * d) / det, depth];
        let reference = solve3(&self.r0_rect, rect)?;
        let t = &self.tr_velo_to_cam;
        let rotation = [[t[0][0], t[0][1], t[0][2]], [t[1][0], t[1][1], t[1][2]], [t[2][0], t[2][1], t[2][2]]];
        solve3(&rotation, [reference[0] - t[0][3], reference[1] - t[1][3], reference[2] - t[2][3]])
    }
}

/// `m x = b` by Cramer's rule; `None` for a singular matrix.
fn solve3(m: &[[f64; 3]; 3], b: [f64; 3]) -> Option<[f64; 3]> {
    let whole = det3(m);
    if whole.abs() < 1e-12 {
        return None;
    }
    Some(std::array::from_fn(|column| {
        let mut replaced = *m;
        for row in 0..3 {
            replaced[row][column] = b[row];
        }
        det3(&replaced) / whole
    }))
}

/// The values after `key:` on the file's line for it; exactly `n` finite numbers.
fn entry(text: &str, key: &str, n: usize) -> Result<Vec<f64>, CalibrationError> {
    let bad = |message: String| CalibrationError::BadEntry { key: key.to_string(), message };
    let line = text
        .lines()
        .find_map(|l| l.trim().strip_prefix(key).and_then(|rest| rest.strip_prefix(':')))
        .ok_or_else(|| CalibrationError::MissingEntry { key: key.to_string() })?;
    let values: Vec<f64> = line
        .split_whitespace()
        .map(|v| v.parse::<f64>().map_err(|_| bad(format!("'{key}': '{v}' is not a number"))))
        .collect::<Result<_, _>>()?;
    if values.len() != n {
        return Err(bad(format!("'{key}' has {} values, expected {n}", values.len())));
    }
    if values.iter().any(|v| !v.is_finite()) {
        return Err(bad(format!("'{key}' has a value that is not finite")));
    }
    Ok(values)
}

fn det3(m: &[[f64; 3]; 3]) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

fn matrix33(v: &[f64]) -> [[f64; 3]; 3] {
    [[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]]
}

fn matrix34(v: &[f64]) -> Matrix34 {
    [[v[0], v[1], v[2], v[3]], [v[4], v[5], v[6], v[7]], [v[8], v[9], v[10], v[11]]]
}

fn apply34(m: &Matrix34, p: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| m[i][0] * p[0] + m[i][1] * p[1] + m[i][2] * p[2] + m[i][3])
}

/// One KITTI `label_2` object with a 3D box.
#[derive(Debug, Clone, PartialEq)]
pub struct Box3d {
    pub kind: String,
    /// Height, width, length (metres).
    pub dimensions: [f64; 3],
    /// Bottom centre in rectified camera coordinates.
    pub location: [f64; 3],
    pub rotation_y: f64,
}

/// The `label_2` types whose points are dynamic objects (vehicles, people, riders).
pub const DYNAMIC_KITTI_TYPES: &[&str] = &["Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram"];

impl Box3d {
    /// Parses a `label_2` file: one object per line (DontCare and Misc included).
    pub fn parse_labels(text: &str) -> Result<Vec<Box3d>, LabelError> {
        text.lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
            .map(|(i, line)| {
                let fields: Vec<&str> = line.split_whitespace().collect();
                if fields.len() < 15 {
                    return Err(LabelError { line: i + 1, problem: format!("{} fields, expected 15", fields.len()) });
                }
                let number = |k: usize| {
                    fields[k]
                        .parse::<f64>()
                        .map_err(|_| LabelError { line: i + 1, problem: format!("'{}' is not a number", fields[k]) })
                };
                Ok(Box3d {
                    kind: fields[0].to_string(),
                    dimensions: [number(8)?, number(9)?, number(10)?],
                    location: [number(11)?, number(12)?, number(13)?],
                    rotation_y: number(14)?,
                })
            })
            .collect()
    }

    /// Whether a point in rectified camera coordinates is inside the box (faces included).
    pub fn contains_rect(&self, point: [f64; 3]) -> bool {
        let [h, w, l] = self.dimensions;
        let (dx, dy, dz) = (point[0] - self.location[0], point[1] - self.location[1], point[2] - self.location[2]);
        let (sin, cos) = self.rotation_y.sin_cos();
        // Into the box's frame: undo the rotation about y (x' = cos dx - sin dz, z' = sin dx + cos dz).
        let (x, z) = (cos * dx - sin * dz, sin * dx + cos * dz);
        x.abs() <= l / 2.0 && z.abs() <= w / 2.0 && dy <= 0.0 && dy >= -h
    }
}

/// The share of points (percent) inside the dynamic objects' boxes, and how many are inside:
/// the ground truth of a sweep's LiDAR occlusion.
pub fn dynamic_share(points: &[[f32; 3]], boxes: &[Box3d], calibration: &KittiCalibration) -> (f64, usize) {
    let dynamic: Vec<&Box3d> = boxes.iter().filter(|b| DYNAMIC_KITTI_TYPES.contains(&b.kind.as_str())).collect();
    let inside = points
        .iter()
        .filter(|p| {
            let rect = calibration.velo_to_rect(p.map(f64::from));
            dynamic.iter().any(|b| b.contains_rect(rect))
        })
        .count();
    (100.0 * inside as f64 / points.len().max(1) as f64, inside)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_box_contains_its_centre_and_not_past_its_faces() {
        // A car 4 m long along the camera's x after a quarter turn: its length lies along z.
        let car = Box3d {
            kind: "Car".into(),
            dimensions: [1.5, 2.0, 4.0],
            location: [1.0, 1.6, 20.0],
            rotation_y: std::f64::consts::FRAC_PI_2,
        };
        assert!(car.contains_rect([1.0, 1.0, 20.0]), "middle, 0.6 m above the bottom");
        assert!(car.contains_rect([1.0, 1.0, 21.9]), "1.9 m along its length");
        assert!(!car.contains_rect([1.0, 1.0, 22.1]));
        assert!(car.contains_rect([1.9, 1.0, 20.0]), "0.9 m across its width");
        assert!(!car.contains_rect([2.1, 1.0, 20.0]));
        assert!(!car.contains_rect([1.0, 1.7, 20.0]), "below the bottom (y points down)");
        assert!(!car.contains_rect([1.0, 0.0, 20.0]), "above the roof");
    }

    #[test]
    fn identity_calibration_projects_through_the_pinhole() {
        // Velodyne x forward, y left, z up -> camera x right, y down, z forward.
        let calibration = KittiCalibration {
            p: [[100.0, 0.0, 50.0, 0.0], [0.0, 100.0, 40.0, 0.0], [0.0, 0.0, 1.0, 0.0]],
            r0_rect: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            tr_velo_to_cam: [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]],
        };
        let ahead = calibration.project([10.0, 0.0, 0.0], 100, 80).unwrap();
        assert_eq!((ahead.u, ahead.v, ahead.depth), (50.0, 40.0, 10.0));
        // 1 m to the left at 10 m: 10 pixels left of centre; 1 m up: 10 pixels up.
        let left_up = calibration.project([10.0, 1.0, 1.0], 100, 80).unwrap();
        assert_eq!((left_up.u, left_up.v), (40.0, 30.0));
        assert_eq!(calibration.project([-10.0, 0.0, 0.0], 100, 80), None, "behind");
        assert_eq!(calibration.project([10.0, 6.0, 0.0], 100, 80), None, "outside the image");
    }

    #[test]
    fn back_projection_inverts_projection() {
        let calibration = KittiCalibration {
            p: [[700.0, 0.0, 600.0, 45.0], [0.0, 700.0, 170.0, 0.2], [0.0, 0.0, 1.0, 0.003]],
            r0_rect: [[0.9999, 0.0101, -0.0085], [-0.0101, 0.9999, -0.0015], [0.0085, 0.0016, 0.9999]],
            tr_velo_to_cam: [
                [0.0069, -0.9999, -0.0028, -0.0249],
                [-0.0012, 0.0028, -0.9999, -0.0617],
                [0.9999, 0.0069, -0.0012, -0.2656],
            ],
        };
        for point in [[10.0, 0.0, 0.0], [25.0, -4.0, 1.5], [6.0, 2.5, -1.7]] {
            let seen = calibration.project(point, 1242, 375).unwrap();
            let back = calibration.back_project(seen.u, seen.v, seen.depth).unwrap();
            for (a, b) in point.iter().zip(back) {
                assert!((a - b).abs() < 1e-9, "{point:?} -> {seen:?} -> {back:?}");
            }
        }
    }

    #[test]
    fn object_calibration_files_parse() {
        let text = "P0: 1 0 0 0 0 1 0 0 0 0 1 0\nP2: 700 0 600 45 0 700 170 0.2 0 0 1 0.003\nR0_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_to_cam: 0 -1 0 0 0 0 -1 -0.08 1 0 0 -0.27\n\n";
        let calibration = KittiCalibration::parse_object(text, 2).unwrap();
        assert_eq!(calibration.p[0], [700.0, 0.0, 600.0, 45.0]);
        assert_eq!(calibration.tr_velo_to_cam[2], [1.0, 0.0, 0.0, -0.27]);
        let missing = KittiCalibration::parse_object(text, 3).unwrap_err();
        assert_eq!(missing, CalibrationError::MissingEntry { key: "P3".into() });
        assert_eq!(missing.to_string(), "no 'P3:' line");
        let short = KittiCalibration::parse_object("P2: 1 2\n", 2).unwrap_err();
        assert_eq!(
            short,
            CalibrationError::BadEntry { key: "P2".into(), message: "'P2' has 2 values, expected 12".into() }
        );
        // A translation typed into the rotation is refused.
        let bad = text.replace("Tr_velo_to_cam: 0 -1 0 0", "Tr_velo_to_cam: 0 -1 0.5 0");
        let refused = KittiCalibration::parse_object(&bad, 2).unwrap_err();
        assert!(
            matches!(&refused, CalibrationError::NotACalibration(m) if m.contains("not a rotation")),
            "{refused:?}"
        );
    }

    #[test]
    fn raw_recording_calibration_equals_the_object_file_of_the_same_day() {
        // KITTI object frame 000001 comes from a 2011-09-26 drive: its calibration file holds
        // the raw recording's matrices, merged.
        let shared = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/datasets/kitti");
        let read = |p: &str| std::fs::read_to_string(shared.join(p));
        let (Ok(cam), Ok(velo), Ok(object)) = (
            read("raw/2011_09_26/calib_cam_to_cam.txt"),
            read("raw/2011_09_26/calib_velo_to_cam.txt"),
            read("object/training/calib/000001.txt"),
        ) else {
            crate::test_skips::skip("../shared/datasets/kitti is absent");
            return;
        };
        let raw = KittiCalibration::parse_raw(&cam, &velo, 2).unwrap();
        assert_eq!(raw, KittiCalibration::parse_object(&object, 2).unwrap());
        let missing = KittiCalibration::parse_raw(&cam, &velo, 7).unwrap_err();
        assert_eq!(missing, CalibrationError::MissingEntry { key: "P_rect_07".into() });
    }

    #[test]
    fn explicit_matrices_default_to_no_rectification() {
        let p = [[100.0, 0.0, 50.0, 0.0], [0.0, 100.0, 40.0, 0.0], [0.0, 0.0, 1.0, 0.0]];
        let tr = [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]];
        let calibration = KittiCalibration::from_matrices(p, tr, None).unwrap();
        assert_eq!(calibration.r0_rect, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
        let mirrored = [[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]];
        let refused = KittiCalibration::from_matrices(p, mirrored, None).unwrap_err();
        assert!(matches!(&refused, CalibrationError::NotACalibration(m) if m.contains("determinant")), "{refused:?}");
        let flat = [[100.0, 0.0, 50.0, 0.0], [0.0, 100.0, 40.0, 0.0], [0.0, 0.0, 0.0, 1.0]];
        let refused = KittiCalibration::from_matrices(flat, tr, None).unwrap_err();
        assert!(matches!(&refused, CalibrationError::NotACalibration(m) if m.contains("third row")), "{refused:?}");
    }
}
