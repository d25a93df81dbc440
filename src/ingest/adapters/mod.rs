//! Dataset adapters: register every reading of a dataset folder as frames, without a
//! manifest. Each adapter turns a folder into one [`SensorRows`] per sensor index, validated
//! like manifest rows (rejections carry the index file and its row number), and the ingest
//! path writes them exactly as it writes manifests: idempotent, resumable.

pub mod kitti_raw;
pub mod pit30m;

use std::path::Path;

use crate::ingest::manifest::RowResult;

/// Which layout a folder has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Source {
    /// Manifest files (CSV or JSON Lines).
    Manifest,
    /// Pit30M log folders (`<log uuid>/cameras/*/index/index_v02.npz`, `lidars/...`, `wgs84.npz`).
    Pit30m,
    /// KITTI raw drive folders (`<date>_drive_<nnnn>_sync/oxts`, `image_0X`, `velodyne_points`).
    KittiRaw,
}

/// The readings of one sensor, from one index file.
#[derive(Debug)]
pub struct SensorRows {
    /// The sensor's name (as stored in `sensors`).
    pub sensor: String,
    /// Where they came from (the index or timestamps file), for messages and `rejected_rows`.
    pub origin: String,
    pub rows: Vec<RowResult>,
}

/// What an adapter found in a folder: per-sensor rows, and per-sensor errors (a sensor whose
/// index is missing or unreadable) that do not stop the other sensors.
#[derive(Debug, Default)]
pub struct DatasetRows {
    pub sensors: Vec<SensorRows>,
    pub errors: Vec<String>,
}

/// Options the adapters share.
#[derive(Debug, Clone)]
pub struct AdapterOptions {
    /// KITTI raw timestamps are local time strings; this is their UTC offset.
    pub kitti_utc_offset: chrono::FixedOffset,
}

impl Default for AdapterOptions {
    fn default() -> Self {
        // Karlsruhe in late September 2011: CEST.
        AdapterOptions { kitti_utc_offset: chrono::FixedOffset::east_opt(2 * 3600).expect("valid offset") }
    }
}

/// Reads a dataset folder. `Err` means the folder as a whole is not usable (not a log of that
/// dataset, unreadable); per-sensor problems are in [`DatasetRows::errors`].
pub fn read_folder(source: Source, folder: &Path, options: &AdapterOptions) -> Result<DatasetRows, String> {
    if !folder.is_dir() {
        return Err(format!("{}: not a folder", folder.display()));
    }
    match source {
        Source::Pit30m => pit30m::read_log(folder),
        Source::KittiRaw => kitti_raw::read_drive(folder, options),
        Source::Manifest => Err("manifests are files, not folders".into()),
    }
}

/// Where `time` falls among sorted sample `times`: the two samples around it and the weight
/// of the second. `None` outside the samples' span with `slack` seconds of tolerance; beyond
/// either end (within the slack) the end sample is used.
fn bracket(times: &[f64], time: f64, slack: f64) -> Option<(usize, usize, f64)> {
    let (&first, &last) = (times.first()?, times.last()?);
    if time < first - slack || time > last + slack {
        return None;
    }
    let i = times.partition_point(|&t| t <= time);
    if i == 0 {
        return Some((0, 0, 0.0));
    }
    if i == times.len() {
        return Some((i - 1, i - 1, 0.0));
    }
    let (t0, t1) = (times[i - 1], times[i]);
    Some((i - 1, i, if t1 > t0 { (time - t0) / (t1 - t0) } else { 0.0 }))
}

/// Interpolates a heading (degrees, any wrap) at `time` along the shorter arc.
pub(crate) fn heading_at(times: &[f64], headings: &[f64], time: f64, slack: f64) -> Option<f64> {
    let (i0, i1, weight) = bracket(times, time, slack)?;
    let delta = (headings[i1] - headings[i0] + 540.0).rem_euclid(360.0) - 180.0;
    Some((headings[i0] + weight * delta).rem_euclid(360.0))
}

/// Linear interpolation of `values` at `time`.
pub(crate) fn interpolate(times: &[f64], values: &[f64], time: f64, slack: f64) -> Option<f64> {
    let (i0, i1, weight) = bracket(times, time, slack)?;
    Some(values[i0] + weight * (values[i1] - values[i0]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn headings_interpolate_the_short_way_round() {
        let times = [0.0, 1.0];
        assert_eq!(heading_at(&times, &[350.0, 10.0], 0.5, 0.0), Some(0.0));
        assert_eq!(heading_at(&times, &[10.0, 350.0], 0.25, 0.0), Some(5.0));
        assert_eq!(heading_at(&times, &[-90.0, -80.0], 0.5, 0.0), Some(275.0));
        assert_eq!(heading_at(&times, &[0.0, 10.0], 1.05, 0.1), Some(10.0));
        assert_eq!(heading_at(&times, &[0.0, 10.0], 1.5, 0.1), None);
        assert_eq!(heading_at(&[], &[], 0.0, 1.0), None);
    }

    #[test]
    fn linear_interpolation() {
        assert_eq!(interpolate(&[0.0, 2.0], &[10.0, 20.0], 0.5, 0.0), Some(12.5));
        assert_eq!(interpolate(&[0.0, 2.0], &[10.0, 20.0], -1.0, 0.5), None);
    }
}
