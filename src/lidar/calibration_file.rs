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

use crate::lidar::calibration::{KittiCalibration, Matrix34};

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

/// Reads a KITTI object calibration file for camera `camera` (2: left colour).
pub fn read_kitti_object(path: &Path, camera: usize) -> Result<KittiCalibration, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    KittiCalibration::parse_object(&text, camera).map_err(|e| format!("{}: {e}", path.display()))
}

/// Reads a KITTI raw recording's calibration folder for camera `camera`.
pub fn read_kitti_raw(folder: &Path, camera: usize) -> Result<KittiCalibration, String> {
    let read = |name: &str| {
        let path = folder.join(name);
        std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))
    };
    KittiCalibration::parse_raw(&read("calib_cam_to_cam.txt")?, &read("calib_velo_to_cam.txt")?, camera)
        .map_err(|e| format!("{}: {e}", folder.display()))
}

/// Reads every `[[calibration]]` of a calibration TOML; the first bad entry is the error.
pub fn read_calibration_toml(path: &Path) -> Result<Vec<CalibrationSpec>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let file: CalibrationFile = toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    let base = path.parent().unwrap_or(Path::new("."));
    file.calibration
        .into_iter()
        .enumerate()
        .map(|(i, entry)| {
            let place = format!("{} [[calibration]] {} ({} -> {})", path.display(), i + 1, entry.lidar, entry.camera);
            let camera = entry.kitti_camera.unwrap_or(2);
            let (calibration, source) = match (&entry.kitti, &entry.kitti_raw, entry.projection, entry.lidar_to_camera) {
                (Some(kitti), None, None, None) => {
                    let file = base.join(kitti);
                    (read_kitti_object(&file, camera), format!("kitti:{} P{camera}", file.display()))
                }
                (None, Some(raw), None, None) => {
                    let folder = base.join(raw);
                    (read_kitti_raw(&folder, camera), format!("kitti-raw:{} P_rect_{camera:02}", folder.display()))
                }
                (None, None, Some(projection), Some(lidar_to_camera)) => (
                    KittiCalibration::from_matrices(projection, lidar_to_camera, entry.rectification),
                    format!("toml:{}", path.display()),
                ),
                _ => {
                    return Err(format!(
                        "{place}: give one of `kitti = FILE`, `kitti_raw = FOLDER`, or `projection` with `lidar_to_camera`"
                    ));
                }
            };
            if entry.rectification.is_some() && entry.projection.is_none() {
                return Err(format!("{place}: `rectification` goes with `projection` (KITTI files carry their own)"));
            }
            Ok(CalibrationSpec {
                trip: entry.trip,
                lidar_sensor: entry.lidar,
                camera_sensor: entry.camera,
                calibration: calibration.map_err(|e| format!("{place}: {e}"))?,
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
        assert!(read_calibration_toml(&toml).unwrap_err().contains("give one of"));
        std::fs::write(&toml, "[[calibration]]\nlidar = \"v\"\ncamera = \"c\"\nkitti = \"missing.txt\"\n").unwrap();
        assert!(read_calibration_toml(&toml).unwrap_err().contains("missing.txt"));
        std::fs::write(&toml, "[[calibration]]\nlidar = \"v\"\ncamera = \"c\"\nkiti = \"calib.txt\"\n").unwrap();
        assert!(read_calibration_toml(&toml).unwrap_err().contains("kiti"));
    }
}
