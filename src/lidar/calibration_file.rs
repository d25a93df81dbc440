//! The calibration TOML (`drivemeta calibration add --toml FILE`): one `[[calibration]]` per
//! LiDAR/camera pair, from a KITTI file or explicit matrices. Paths are relative to the
//! TOML's folder.
//!
//! ```toml
//! [[calibration]]
//! lidar = "velodyne"
//! camera = "image_2"
//! trip = "kitti-000001"        # optional: absent = every trip without its own
//! kitti = "calib/000001.txt"   # a KITTI object calibration file, P2 (kitti_camera = 2)
//!
//! [[calibration]]
//! lidar = "hdl64e_12_middle_front_roof"
//! camera = "hdcam_12_middle_front_roof_wide"
//! projection = [[1400.0, 0.0, 960.0, 0.0], [0.0, 1400.0, 600.0, 0.0], [0.0, 0.0, 1.0, 0.0]]
//! lidar_to_camera = [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.3], [1.0, 0.0, 0.0, -1.2]]
//! # rectification = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
//! ```
//!
//! `kitti_raw = "2011_09_26"` names a raw recording's folder instead (its
//! `calib_cam_to_cam.txt` and `calib_velo_to_cam.txt`).

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::lidar::calibration::{CalibrationError, KittiCalibration, Matrix34};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CalibrationFile {
    calibration: Vec<Entry>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Entry {
    lidar: String,
    camera: String,
    trip: Option<String>,
    kitti: Option<PathBuf>,
    kitti_raw: Option<PathBuf>,
    kitti_camera: Option<usize>,
    projection: Option<Matrix34>,
    lidar_to_camera: Option<Matrix34>,
    rectification: Option<[[f64; 3]; 3]>,
}

/// One calibration read from a file, ready to store.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationSpec {
    pub trip: Option<String>,
    pub lidar_sensor: String,
    pub camera_sensor: String,
    pub calibration: KittiCalibration,
    /// Where it came from, for `calibration list`.
    pub source: String,
}

/// Why a calibration file (KITTI's, or a calibration TOML) gave no calibration.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationFileError {
    #[error("{}: {error}", path.display())]
    Unreadable { path: PathBuf, error: std::io::Error },
    #[error("{}: {error}", path.display())]
    NotToml { path: PathBuf, error: Box<toml::de::Error> },
    /// The file (or for KITTI raw, the folder) read, but is no calibration.
    #[error("{}: {error}", path.display())]
    Invalid { path: PathBuf, error: CalibrationError },
    /// A `[[calibration]]` entry of a TOML (`place` names it) whose file or matrices failed.
    #[error("{place}: {error}")]
    Entry { place: String, error: Box<CalibrationFileError> },
    /// A `[[calibration]]` entry's explicit matrices are no calibration.
    #[error("{place}: {error}")]
    Matrices { place: String, error: CalibrationError },
    /// A `[[calibration]]` entry's keys do not go together.
    #[error("{place}: {problem}")]
    Keys { place: String, problem: &'static str },
}

fn read_text(path: &Path) -> Result<String, CalibrationFileError> {
    std::fs::read_to_string(path).map_err(|error| CalibrationFileError::Unreadable { path: path.to_path_buf(), error })
}

/// Reads a KITTI object calibration file for camera `camera` (2: left colour).
pub fn read_kitti_object(path: &Path, camera: usize) -> Result<KittiCalibration, CalibrationFileError> {
    KittiCalibration::parse_object(&read_text(path)?, camera)
        .map_err(|error| CalibrationFileError::Invalid { path: path.to_path_buf(), error })
}

/// Reads a KITTI raw recording's calibration folder for camera `camera`.
pub fn read_kitti_raw(folder: &Path, camera: usize) -> Result<KittiCalibration, CalibrationFileError> {
    let read = |name: &str| read_text(&folder.join(name));
    KittiCalibration::parse_raw(&read("calib_cam_to_cam.txt")?, &read("calib_velo_to_cam.txt")?, camera)
        .map_err(|error| CalibrationFileError::Invalid { path: folder.to_path_buf(), error })
}

/// Reads every `[[calibration]]` of a calibration TOML; the first bad entry is the error.
pub fn read_calibration_toml(path: &Path) -> Result<Vec<CalibrationSpec>, CalibrationFileError> {
    let text = read_text(path)?;
    let file: CalibrationFile = toml::from_str(&text)
        .map_err(|error| CalibrationFileError::NotToml { path: path.to_path_buf(), error: Box::new(error) })?;
    let base = path.parent().unwrap_or(Path::new("."));
    file.calibration
        .into_iter()
        .enumerate()
        .map(|(i, entry)| {
            let place = format!("{} [[calibration]] {} ({} -> {})", path.display(), i + 1, entry.lidar, entry.camera);
            let camera = entry.kitti_camera.unwrap_or(2);
            let in_file = |error| CalibrationFileError::Entry { place: place.clone(), error: Box::new(error) };
            let keys = |problem| CalibrationFileError::Keys { place: place.clone(), problem };
            let (calibration, source) = match (&entry.kitti, &entry.kitti_raw, entry.projection, entry.lidar_to_camera)
            {
                (Some(kitti), None, None, None) => {
                    let file = base.join(kitti);
                    (read_kitti_object(&file, camera).map_err(in_file), format!("kitti:{} P{camera}", file.display()))
                }
                (None, Some(raw), None, None) => {
                    let folder = base.join(raw);
                    let source = format!("kitti-raw:{} P_rect_{camera:02}", folder.display());
                    (read_kitti_raw(&folder, camera).map_err(in_file), source)
                }
                (None, None, Some(projection), Some(lidar_to_camera)) => (
                    KittiCalibration::from_matrices(projection, lidar_to_camera, entry.rectification)
                        .map_err(|error| CalibrationFileError::Matrices { place: place.clone(), error }),
                    format!("toml:{}", path.display()),
                ),
                _ => {
                    return Err(keys(
                        "give one of `kitti = FILE`, `kitti_raw = FOLDER`, or `projection` with `lidar_to_camera`",
                    ));
                }
            };
            if entry.rectification.is_some() && entry.projection.is_none() {
                return Err(keys("`rectification` goes with `projection` (KITTI files carry their own)"));
            }
            Ok(CalibrationSpec {
                trip: entry.trip,
                lidar_sensor: entry.lidar,
                camera_sensor: entry.camera,
                calibration: calibration?,
                source,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explicit_and_kitti_entries_read_and_mistakes_are_named() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join("calib.txt"),
            "P2: 700 0 600 45 0 700 170 0.2 0 0 1 0.003\nR0_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_to_cam: 0 -1 0 0 0 0 -1 -0.08 1 0 0 -0.27\n",
        )
        .unwrap();
        let toml = dir.path().join("calibration.toml");
        std::fs::write(
            &toml,
            r#"
[[calibration]]
lidar = "velodyne"
camera = "image_2"
trip = "t1"
kitti = "calib.txt"

[[calibration]]
lidar = "velodyne"
camera = "front"
projection = [[100.0, 0.0, 50.0, 0.0], [0.0, 100.0, 40.0, 0.0], [0.0, 0.0, 1.0, 0.0]]
lidar_to_camera = [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]]
"#,
        )
        .unwrap();
        let specs = read_calibration_toml(&toml).unwrap();
        assert_eq!(specs.len(), 2);
        assert_eq!(specs[0].trip.as_deref(), Some("t1"));
        assert_eq!(specs[0].calibration.p[0], [700.0, 0.0, 600.0, 45.0]);
        assert!(specs[0].source.starts_with("kitti:"));
        assert_eq!(specs[1].trip, None);
        assert_eq!(specs[1].calibration.project([10.0, 0.0, 0.0], 100, 80).map(|p| (p.u, p.v)), Some((50.0, 40.0)));

        std::fs::write(&toml, "[[calibration]]\nlidar = \"v\"\ncamera = \"c\"\n").unwrap();
        let refused = read_calibration_toml(&toml).unwrap_err();
        assert!(matches!(&refused, CalibrationFileError::Keys { problem, .. } if problem.contains("give one of")));
        std::fs::write(&toml, "[[calibration]]\nlidar = \"v\"\ncamera = \"c\"\nkitti = \"missing.txt\"\n").unwrap();
        let refused = read_calibration_toml(&toml).unwrap_err();
        let CalibrationFileError::Entry { place, error } = &refused else { panic!("{refused:?}") };
        assert!(place.contains("[[calibration]] 1 (v -> c)"), "{place}");
        assert!(
            matches!(&**error, CalibrationFileError::Unreadable { path, .. } if path.ends_with("missing.txt")),
            "{error:?}"
        );
        assert!(refused.to_string().contains("missing.txt"), "{refused}");
        std::fs::write(&toml, "[[calibration]]\nlidar = \"v\"\ncamera = \"c\"\nkiti = \"calib.txt\"\n").unwrap();
        let refused = read_calibration_toml(&toml).unwrap_err();
        assert!(matches!(&refused, CalibrationFileError::NotToml { .. }) && refused.to_string().contains("kiti"));
        // A KITTI file without the camera's matrix: the key is named.
        std::fs::write(dir.path().join("calib.txt"), "R0_rect: 1 0 0 0 1 0 0 0 1\n").unwrap();
        let refused = read_kitti_object(&dir.path().join("calib.txt"), 2).unwrap_err();
        assert!(
            matches!(&refused, CalibrationFileError::Invalid { error: CalibrationError::MissingEntry { key }, .. } if key == "P2"),
            "{refused:?}"
        );
        assert!(refused.to_string().ends_with("calib.txt: no 'P2:' line"), "{refused}");
    }
}
