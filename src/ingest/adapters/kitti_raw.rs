//! KITTI raw drives (`<date>/<date>_drive_<nnnn>_sync` or `_extract`):
//!
//! ```text
//! oxts/timestamps.txt, oxts/data/<nnnnnnnnnn>.txt     GPS/IMU: lat lon alt roll pitch yaw ...
//! image_0X/timestamps.txt, image_0X/data/<n>.png     cameras 00-03 (all look ahead)
//! velodyne_points/timestamps.txt, .../data/<n>.bin   HDL-64E sweeps
//! ```
//!
//! - Times are local wall-clock strings without a zone (`2011-09-26 13:02:25.964389445`).
//!   KITTI was recorded in Karlsruhe, so they are read as CEST (UTC+02:00) by default;
//!   `--utc-offset` changes that. The nanoseconds are kept.
//! - Each reading's position and heading are interpolated from the OXTS records at its time
//!   (within 0.2 s; further away the reading is rejected). KITTI's yaw is 0 = east,
//!   counter-clockwise, in radians; drivemeta's heading is clockwise from north in degrees:
//!   heading = 90 - yaw (degrees), wrapped to [0, 360). Cameras get the vehicle heading,
//!   LiDAR sweeps none.

use std::path::Path;

use chrono::{FixedOffset, NaiveDateTime, TimeZone};

use super::{AdapterOptions, DatasetRows, FolderError, SensorRows, heading_at, interpolate};
use crate::catalogue::IngestRow;
use crate::contract::FrameKind;
use crate::ingest::manifest::RowResult;
use crate::timescale::UtcNanos;

const OXTS_SLACK_S: f64 = 0.2;

/// KITTI yaw (radians, 0 = east, counter-clockwise) to heading (degrees clockwise from north).
pub fn heading_from_yaw(yaw_rad: f64) -> f64 {
    (90.0 - yaw_rad.to_degrees()).rem_euclid(360.0)
}

/// Parses a KITTI timestamp line in the given zone.
fn parse_timestamp(text: &str, offset: FixedOffset) -> Result<UtcNanos, String> {
    let naive = NaiveDateTime::parse_from_str(text.trim(), "%Y-%m-%d %H:%M:%S%.f")
        .map_err(|_| format!("unparsable timestamp '{}'", text.trim()))?;
    let local = offset.from_local_datetime(&naive).single().ok_or("ambiguous local time")?;
    local.timestamp_nanos_opt().map(UtcNanos).ok_or_else(|| "timestamp out of range".into())
}

struct Oxts {
    /// Unix seconds (for interpolation).
    times: Vec<f64>,
    lat: Vec<f64>,
    lon: Vec<f64>,
    alt: Vec<f64>,
    heading: Vec<f64>,
}

fn read_timestamps(path: &Path, offset: FixedOffset) -> Result<Vec<Result<UtcNanos, String>>, FolderError> {
    let text =
        std::fs::read_to_string(path).map_err(|error| FolderError::Unreadable { path: path.to_path_buf(), error })?;
    Ok(text.lines().filter(|l| !l.trim().is_empty()).map(|l| parse_timestamp(l, offset)).collect())
}

fn read_oxts(drive: &Path, offset: FixedOffset, errors: &mut Vec<String>) -> Result<Oxts, FolderError> {
    let stamps = drive.join("oxts").join("timestamps.txt");
    if !stamps.exists() {
        return Err(FolderError::NotADataset {
            path: drive.to_path_buf(),
            what: "not a KITTI raw drive (no oxts/timestamps.txt); point --from kitti-raw at a drive folder".into(),
        });
    }
    let mut oxts = Oxts { times: vec![], lat: vec![], lon: vec![], alt: vec![], heading: vec![] };
    for (i, time) in read_timestamps(&stamps, offset)?.into_iter().enumerate() {
        let record = drive.join("oxts").join("data").join(format!("{i:010}.txt"));
        let parsed = time.and_then(|time| {
            let text = std::fs::read_to_string(&record).map_err(|e| e.to_string())?;
            let values: Vec<f64> = text
                .split_whitespace()
                .take(6)
                .map(str::parse)
                .collect::<Result<_, _>>()
                .map_err(|_| "not numbers".to_string())?;
            if values.len() < 6 || values.iter().any(|v| !v.is_finite()) {
                return Err("fewer than 6 finite values (lat lon alt roll pitch yaw)".into());
            }
            if !(-90.0..=90.0).contains(&values[0]) || !(-180.0..=180.0).contains(&values[1]) {
                return Err(format!("lat/lon {} {} out of range", values[0], values[1]));
            }
            Ok((time, values))
        });
        match parsed {
            Ok((time, values)) => {
                oxts.times.push(time.unix_seconds());
                oxts.lat.push(values[0]);
                oxts.lon.push(values[1]);
                oxts.alt.push(values[2]);
                oxts.heading.push(heading_from_yaw(values[5]));
            }
            Err(error) => errors.push(format!("{}: {error}; record skipped", record.display())),
        }
    }
    if oxts.times.windows(2).any(|w| w[1] < w[0]) {
        return Err(FolderError::NotADataset { path: stamps, what: "timestamps go backwards".into() });
    }
    Ok(oxts)
}

/// Reads a KITTI raw drive folder.
pub fn read_drive(drive: &Path, options: &AdapterOptions) -> Result<DatasetRows, FolderError> {
    let drive = &drive.canonicalize().map_err(|error| FolderError::Unreadable { path: drive.to_path_buf(), error })?;
    let trip_id = drive.file_name().map(|n| n.to_string_lossy().into_owned()).ok_or_else(|| {
        FolderError::NotADataset { path: drive.to_path_buf(), what: "cannot name the drive from its folder".into() }
    })?;
    let offset = options.kitti_utc_offset;
    let mut result = DatasetRows::default();
    let oxts = read_oxts(drive, offset, &mut result.errors)?;
    let sensors = [
        ("image_00", FrameKind::Image, "png"),
        ("image_01", FrameKind::Image, "png"),
        ("image_02", FrameKind::Image, "png"),
        ("image_03", FrameKind::Image, "png"),
        ("velodyne_points", FrameKind::Lidar, "bin"),
    ];
    for (sensor, kind, extension) in sensors {
        let stamps = drive.join(sensor).join("timestamps.txt");
        if !drive.join(sensor).is_dir() {
            continue;
        }
        let times = match read_timestamps(&stamps, offset) {
            Ok(times) => times,
            Err(error) => {
                result.errors.push(format!("{error}; this sensor's readings were not registered"));
                continue;
            }
        };
        let rows: Vec<RowResult> = times
            .into_iter()
            .enumerate()
            .map(|(i, time)| {
                let line = i as u64 + 1;
                let time = time.map_err(|e| (line, e))?;
                let t = time.unix_seconds();
                let at = |values: &[f64]| interpolate(&oxts.times, values, t, OXTS_SLACK_S);
                let (Some(lat), Some(lon)) = (at(&oxts.lat), at(&oxts.lon)) else {
                    return Err((line, format!("no OXTS record within {OXTS_SLACK_S} s: cannot be placed")));
                };
                let heading_deg = match kind {
                    FrameKind::Image => heading_at(&oxts.times, &oxts.heading, t, OXTS_SLACK_S),
                    _ => None,
                };
                let path = drive.join(sensor).join("data").join(format!("{i:010}.{extension}"));
                Ok(IngestRow {
                    line,
                    trip_id: trip_id.clone(),
                    sensor: format!("kitti_{sensor}"),
                    time,
                    lat,
                    lon,
                    alt_m: at(&oxts.alt),
                    heading_deg,
                    path: Some(path.to_string_lossy().into_owned()),
                    kind,
                })
            })
            .collect();
        result.sensors.push(SensorRows {
            sensor: format!("kitti_{sensor}"),
            origin: stamps.display().to_string(),
            rows,
        });
    }
    if result.sensors.is_empty() {
        result.errors.push(format!("{}: no image_0X/ or velodyne_points/ folder with timestamps.txt", drive.display()));
    }
    Ok(result)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaw_to_heading() {
        assert_eq!(heading_from_yaw(0.0), 90.0); // east
        assert!((heading_from_yaw(std::f64::consts::FRAC_PI_2)).abs() < 1e-12); // north
        assert!((heading_from_yaw(std::f64::consts::PI) - 270.0).abs() < 1e-12); // west
        assert!((heading_from_yaw(-std::f64::consts::FRAC_PI_2) - 180.0).abs() < 1e-12); // south
    }

    #[test]
    fn local_timestamps_become_utc() {
        let cest = FixedOffset::east_opt(7200).unwrap();
        let time = parse_timestamp("2011-09-26 13:02:25.964389445", cest).unwrap();
        assert_eq!(time.to_string(), "2011-09-26T11:02:25.964389445Z");
        assert!(parse_timestamp("26/09/2011", cest).is_err());
    }
}
