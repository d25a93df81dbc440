//! Dataset adapters: register every reading of a dataset folder as frames, without a
//! manifest. Each adapter turns a folder into one [`SensorRows`] per sensor index, validated
//! like manifest rows (rejections carry the index file and its row number), and the ingest
//! path writes them exactly as it writes manifests: idempotent, resumable.

pub mod kitti_raw;
pub mod pit30m;

use std::path::{Path, PathBuf};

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

/// Why a dataset folder as a whole cannot be read; its sensors' own problems are
/// [`DatasetRows::errors`].
#[derive(Debug, thiserror::Error)]
pub enum FolderError {
    #[error("{}: not a folder", .0.display())]
    NotAFolder(PathBuf),
    #[error("manifests are files, not folders")]
    ManifestSource,
    #[error("{}: {error}", path.display())]
    Unreadable { path: PathBuf, error: std::io::Error },
    /// Not a recording of the dataset named: `what` says what is missing, and what to do.
    #[error("{}: {what}", path.display())]
    NotADataset { path: PathBuf, what: String },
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
pub fn read_folder(source: Source, folder: &Path, options: &AdapterOptions) -> Result<DatasetRows, FolderError> {
    if !folder.is_dir() {
        return Err(FolderError::NotAFolder(folder.to_path_buf()));
    }
    match source {
        Source::Pit30m => pit30m::read_log(folder),
        Source::KittiRaw => kitti_raw::read_drive(folder, options),
        Source::Manifest => Err(FolderError::ManifestSource),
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
    fn a_folder_that_is_no_recording_is_refused_by_kind() {
        let dir = tempfile::tempdir().unwrap();
        let options = AdapterOptions::default();
        let file = dir.path().join("frames.csv");
        std::fs::write(&file, "x").unwrap();
        assert!(matches!(read_folder(Source::Pit30m, &file, &options), Err(FolderError::NotAFolder(p)) if p == file));
        assert!(matches!(read_folder(Source::Manifest, dir.path(), &options), Err(FolderError::ManifestSource)));
        for source in [Source::Pit30m, Source::KittiRaw] {
            let refused = read_folder(source, dir.path(), &options).unwrap_err();
            let FolderError::NotADataset { what, .. } = &refused else { panic!("{refused:?}") };
            assert!(what.starts_with("not a ") && what.contains("; point --from"), "{refused}");
        }
        // A drive whose timestamps cannot be read: the file is named.
        std::fs::create_dir_all(dir.path().join("oxts/timestamps.txt")).unwrap();
        let refused = read_folder(Source::KittiRaw, dir.path(), &options).unwrap_err();
        assert!(
            matches!(&refused, FolderError::Unreadable { path, .. } if path.ends_with("oxts/timestamps.txt")),
            "{refused:?}"
        );
    }

    #[test]
    fn linear_interpolation() {
        assert_eq!(interpolate(&[0.0, 2.0], &[10.0, 20.0], 0.5, 0.0), Some(12.5));
        assert_eq!(interpolate(&[0.0, 2.0], &[10.0, 20.0], -1.0, 0.5), None);
    }
}
