//! Pit30M logs, read as the public SDK (github.com/pit30m/pit30m) lays them out:
//!
//! ```text
//! <log uuid>/cameras/<hdcam name>/index/index_v02.npz   key "index", CAM_INDEX_V2_0_DTYPE
//! <log uuid>/lidars/hdl64e_12_middle_front_roof/index/index_v02.npz   LIDAR_INDEX_V2_0_DTYPE
//! <log uuid>/wgs84.npz                                  key "data": timestamp, heading, ...
//! ```
//!
//! - Times (`img_time`, `lidar_time`) are GPS seconds (float64, so microseconds are the
//!   precision kept); they become UTC through the leap-second table (18 s from 2017-01-01),
//!   never the machine's time zone.
//! - Positions are UTM zone 17N (`utm_x` easting, `utm_y` northing, `utm_z` altitude),
//!   turned into WGS84 by [`crate::projection`]. A reading whose pose is absent
//!   (`utm_present`/`utm_valid` false), NaN or zero (Pit30M's sanitised test queries) is
//!   rejected with the reason, never placed at (0, 0).
//! - Heading: the GPS record's `heading` (10 Hz, interpolated along the shorter arc) taken as
//!   degrees clockwise from north, the convention of the Applanix-style INS the SDK reads
//!   from (the SDK itself leaves the unit open: "TODO: Degrees or radians?"). A log whose
//!   headings all lie within ±2π is read as radians instead, with a warning. Each camera's
//!   optical axis is the vehicle heading plus its mount's nominal yaw, from the clock position
//!   in its name (12 = ahead, 02 = 60 deg right, 04 = 120 deg right, 08 = 120 deg left,
//!   10 = 60 deg left). LiDAR sweeps see all around and get no heading.
//! - `rel_path` is space-padded; LiDAR paths are stored cut to 15 characters
//!   (`CCCC/NNNNNN.npz`), so `.lz4` is appended, as the SDK's reader does.

use std::path::{Path, PathBuf};

use super::{DatasetRows, FolderError, SensorRows, heading_at};
use crate::catalogue::IngestRow;
use crate::contract::FrameKind;
use crate::ingest::manifest::RowResult;
use crate::npz::{ArrayError, NpyArray, read_npz_array};
use crate::projection::{UtmZone, utm_to_wgs84};
use crate::timescale::gps_to_utc;

/// The seven cameras of the Pit30M vehicle.
pub const CAMERAS: [&str; 7] = [
    "hdcam_02_starboard_front_roof_wide",
    "hdcam_04_starboard_rear_roof_wide",
    "hdcam_08_port_rear_roof_wide",
    "hdcam_10_port_front_roof_wide",
    "hdcam_12_middle_front_roof_narrow_left",
    "hdcam_12_middle_front_roof_narrow_right",
    "hdcam_12_middle_front_roof_wide",
];
pub const LIDAR: &str = "hdl64e_12_middle_front_roof";
const INDEX_FILE: &str = "index_v02.npz";
/// A GPS record further than this from a reading does not give it a heading.
const HEADING_SLACK_S: f64 = 0.5;

/// Nominal yaw of a camera's optical axis relative to the vehicle, clockwise, from the clock
/// position in its name.
pub fn mount_yaw_deg(camera: &str) -> f64 {
    match camera.get(6..8) {
        Some("02") => 60.0,
        Some("04") => 120.0,
        Some("08") => 240.0,
        Some("10") => 300.0,
        _ => 0.0,
    }
}

/// The vehicle's heading track from `wgs84.npz`.
struct HeadingTrack {
    times: Vec<f64>,
    degrees: Vec<f64>,
}

fn read_heading_track(log: &Path, errors: &mut Vec<String>) -> Option<HeadingTrack> {
    let path = log.join("wgs84.npz");
    if !path.exists() {
        errors.push(format!("{}: missing; camera frames get no heading", path.display()));
        return None;
    }
    let result = read_npz_array(&path, "data").map_err(|e| e.to_string()).and_then(|array| {
        let times = array.numbers("timestamp").map_err(|e| format!("{}: {e}", path.display()))?;
        let headings = array.numbers("heading").map_err(|e| format!("{}: {e}", path.display()))?;
        Ok((times, headings))
    });
    let (times, mut headings) = match result {
        Ok(columns) => columns,
        Err(error) => {
            errors.push(format!("{error}; camera frames get no heading"));
            return None;
        }
    };
    let mut order: Vec<usize> = (0..times.len()).filter(|&i| times[i].is_finite() && headings[i].is_finite()).collect();
    order.sort_by(|&a, &b| times[a].total_cmp(&times[b]));
    let span = headings.iter().copied().filter(|h| h.is_finite()).fold(0.0_f64, |m, h| m.max(h.abs()));
    if span <= std::f64::consts::TAU + 1e-9 && headings.len() > 10 {
        tracing::warn!("{}: every heading lies within ±2π: reading them as radians", path.display());
        headings.iter_mut().for_each(|h| *h = h.to_degrees());
    }
    Some(HeadingTrack {
        times: order.iter().map(|&i| times[i]).collect(),
        degrees: order.iter().map(|&i| headings[i]).collect(),
    })
}

/// Reads a Pit30M log folder.
pub fn read_log(log: &Path) -> Result<DatasetRows, FolderError> {
    let log = &log.canonicalize().map_err(|error| FolderError::Unreadable { path: log.to_path_buf(), error })?;
    let trip_id = log.file_name().map(|n| n.to_string_lossy().into_owned()).ok_or_else(|| {
        FolderError::NotADataset { path: log.to_path_buf(), what: "cannot name the log from its folder".into() }
    })?;
    let mut result = DatasetRows::default();
    let mut sensors: Vec<(PathBuf, &str, FrameKind)> = Vec::new();
    for camera in CAMERAS {
        sensors.push((log.join("cameras").join(camera), camera, FrameKind::Image));
    }
    sensors.push((log.join("lidars").join(LIDAR), LIDAR, FrameKind::Lidar));
    let present: Vec<&(PathBuf, &str, FrameKind)> = sensors.iter().filter(|(dir, _, _)| dir.is_dir()).collect();
    if present.is_empty() {
        return Err(FolderError::NotADataset {
            path: log.to_path_buf(),
            what: format!(
                "not a Pit30M log (no cameras/hdcam_*/ or lidars/{LIDAR}/ folder); point --from pit30m at a log's folder"
            ),
        });
    }
    let track = read_heading_track(log, &mut result.errors);
    for (dir, sensor, kind) in present {
        let index = dir.join("index").join(INDEX_FILE);
        if !index.exists() {
            result
                .errors
                .push(format!("{}: no index/{INDEX_FILE}; this sensor's readings were not registered", dir.display()));
            continue;
        }
        match read_index(&index, dir, &trip_id, sensor, *kind, track.as_ref()) {
            Ok(rows) => result.sensors.push(SensorRows {
                sensor: sensor.to_string(),
                origin: index.display().to_string(),
                rows,
            }),
            Err(error) => result.errors.push(format!("{error}; this sensor's readings were not registered")),
        }
    }
    Ok(result)
}

fn read_index(
    index: &Path,
    sensor_dir: &Path,
    trip_id: &str,
    sensor: &str,
    kind: FrameKind,
    track: Option<&HeadingTrack>,
) -> Result<Vec<RowResult>, String> {
    let array = read_npz_array(index, "index").map_err(|e| e.to_string())?;
    let wrong = |e: ArrayError| format!("{}: {e} (expected the Pit30M SDK's index_v02 dtype)", index.display());
    let time_field = if kind == FrameKind::Lidar { "lidar_time" } else { "img_time" };
    let columns = Columns::read(&array, time_field).map_err(wrong)?;
    let mount = mount_yaw_deg(sensor);
    Ok((0..array.len())
        .map(|i| {
            let line = i as u64 + 1;
            columns.row(i, trip_id, sensor, kind, sensor_dir, track, mount).map_err(|reason| (line, reason))
        })
        .collect())
}

struct Columns {
    rel_path: Vec<String>,
    time: Vec<f64>,
    time_field: &'static str,
    utm_present: Vec<f64>,
    utm_valid: Vec<f64>,
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
}

impl Columns {
    fn read(array: &NpyArray, time_field: &'static str) -> Result<Columns, ArrayError> {
        Ok(Columns {
            rel_path: array.strings("rel_path")?,
            time: array.numbers(time_field)?,
            time_field,
            utm_present: array.numbers("utm_present")?,
            utm_valid: array.numbers("utm_valid")?,
            x: array.numbers("utm_x")?,
            y: array.numbers("utm_y")?,
            z: array.numbers("utm_z")?,
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn row(
        &self,
        i: usize,
        trip_id: &str,
        sensor: &str,
        kind: FrameKind,
        sensor_dir: &Path,
        track: Option<&HeadingTrack>,
        mount_yaw: f64,
    ) -> Result<IngestRow, String> {
        let gps = self.time[i];
        if !gps.is_finite() || gps <= 0.0 {
            return Err(format!("{} {gps} is not a GPS time", self.time_field));
        }
        // An f64 GPS time near 1.2e9 s resolves 0.24 µs: keep whole microseconds, not float noise.
        let time = gps_to_utc((gps * 1e6).round() as i64 * 1000)
            .ok_or_else(|| format!("{} {gps} is out of range", self.time_field))?;
        if self.utm_present[i] == 0.0 || self.utm_valid[i] == 0.0 {
            return Err("pose missing or invalid (utm_present/utm_valid false): cannot be placed".into());
        }
        let (x, y, z) = (self.x[i], self.y[i], self.z[i]);
        if !x.is_finite() || !y.is_finite() {
            return Err("pose is NaN (a sanitised test query?): cannot be placed".into());
        }
        if x == 0.0 && y == 0.0 {
            return Err("pose is zero (a sanitised test query?): cannot be placed".into());
        }
        let (lat, lon) = utm_to_wgs84(x, y, UtmZone::PIT30M).ok_or("pose cannot be projected")?;
        if !(-90.0..=90.0).contains(&lat) || !(-180.0..=180.0).contains(&lon) {
            return Err(format!("UTM {x}, {y} is outside zone 17N"));
        }
        let heading_deg = match (kind, track) {
            (FrameKind::Image, Some(track)) => heading_at(&track.times, &track.degrees, gps, HEADING_SLACK_S)
                .map(|h| (h + mount_yaw).rem_euclid(360.0)),
            _ => None,
        };
        let relative = self.rel_path[i].trim();
        if relative.is_empty() {
            return Err("empty rel_path".into());
        }
        let relative = if kind == FrameKind::Lidar && !relative.ends_with(".lz4") {
            format!("{relative}.lz4")
        } else {
            relative.to_string()
        };
        Ok(IngestRow {
            line: i as u64 + 1,
            trip_id: trip_id.to_string(),
            sensor: sensor.to_string(),
            time,
            lat,
            lon,
            alt_m: z.is_finite().then_some(z),
            heading_deg,
            path: Some(sensor_dir.join(relative).to_string_lossy().into_owned()),
            kind,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mount_yaw_from_clock_position() {
        assert_eq!(mount_yaw_deg("hdcam_12_middle_front_roof_wide"), 0.0);
        assert_eq!(mount_yaw_deg("hdcam_02_starboard_front_roof_wide"), 60.0);
        assert_eq!(mount_yaw_deg("hdcam_04_starboard_rear_roof_wide"), 120.0);
        assert_eq!(mount_yaw_deg("hdcam_08_port_rear_roof_wide"), 240.0);
        assert_eq!(mount_yaw_deg("hdcam_10_port_front_roof_wide"), 300.0);
    }
}
