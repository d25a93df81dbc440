//! A frame: one sensor reading (camera image, LiDAR sweep, other) with its time and place.

use std::fmt;
use std::str::FromStr;
use std::sync::Arc;

use super::Value;
use crate::timescale::UtcNanos;

/// What a frame's file holds. Stored as its lowercase name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FrameKind {
    Image,
    Lidar,
    Other,
}

impl FrameKind {
    pub const ALL: &'static [FrameKind] = &[FrameKind::Image, FrameKind::Lidar, FrameKind::Other];

    pub fn as_str(self) -> &'static str {
        match self {
            FrameKind::Image => "image",
            FrameKind::Lidar => "lidar",
            FrameKind::Other => "other",
        }
    }

    /// Infers the kind from a file name: camera formats are images, point-cloud formats
    /// (`.pcd`, KITTI `.bin`, Pit30M `.npz.lz4`, `.las`/`.laz`, `.ply`) are LiDAR, anything
    /// else is `other`.
    pub fn infer_from_path(path: &str) -> FrameKind {
        let name = path.rsplit(['/', '\\']).next().unwrap_or(path).to_ascii_lowercase();
        const IMAGE: &[&str] = &[".jpg", ".jpeg", ".png", ".webp", ".bmp", ".tif", ".tiff", ".ppm", ".pgm"];
        const LIDAR: &[&str] = &[".pcd", ".bin", ".npz.lz4", ".npz", ".las", ".laz", ".ply"];
        if IMAGE.iter().any(|ext| name.ends_with(ext)) {
            FrameKind::Image
        } else if LIDAR.iter().any(|ext| name.ends_with(ext)) {
            FrameKind::Lidar
        } else {
            FrameKind::Other
        }
    }
}

impl fmt::Display for FrameKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for FrameKind {
    type Err = String;
    fn from_str(text: &str) -> Result<Self, String> {
        match text {
            "image" => Ok(FrameKind::Image),
            "lidar" => Ok(FrameKind::Lidar),
            "other" => Ok(FrameKind::Other),
            _ => Err(format!("unknown kind '{text}' (expected image, lidar or other)")),
        }
    }
}

/// A frame as stages see it. Trip and sensor names are shared, not copied per frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub frame_id: i64,
    /// The trip's key in the catalogue (what the rollup's cells are keyed by).
    pub trip_pk: i64,
    pub trip_id: Arc<str>,
    pub sensor: Arc<str>,
    pub kind: FrameKind,
    pub time: UtcNanos,
    pub lat: Option<f64>,
    pub lon: Option<f64>,
    pub alt_m: Option<f64>,
    pub heading_deg: Option<f64>,
    /// The frame's file; `None` when absent, or when the stage said it does not read files.
    pub path: Option<String>,
    /// The earlier stages' columns the stage declared it needs
    /// ([`StageTable::needs`](super::StageTable::needs)), in that order; NULL where the
    /// earlier stage has no row for the frame.
    pub upstream: Vec<Value>,
}

impl Frame {
    /// The `index`th needed column as a number (NULL, or not a number: `None`).
    pub fn upstream_real(&self, index: usize) -> Option<f64> {
        match self.upstream.get(index)? {
            Value::Real(v) => Some(*v),
            Value::Integer(v) => Some(*v as f64),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_from_file_names() {
        assert_eq!(FrameKind::infer_from_path("cam/0001/000123.day.webp"), FrameKind::Image);
        assert_eq!(FrameKind::infer_from_path("IMG.JPG"), FrameKind::Image);
        assert_eq!(FrameKind::infer_from_path("lidars/x/0001/000001.npz.lz4"), FrameKind::Lidar);
        assert_eq!(FrameKind::infer_from_path("velodyne/000000.bin"), FrameKind::Lidar);
        assert_eq!(FrameKind::infer_from_path("04.pcd"), FrameKind::Lidar);
        assert_eq!(FrameKind::infer_from_path("gps.txt"), FrameKind::Other);
        assert_eq!(FrameKind::infer_from_path("noextension"), FrameKind::Other);
    }

    #[test]
    fn kind_names_round_trip() {
        for kind in FrameKind::ALL {
            assert_eq!(kind.as_str().parse::<FrameKind>(), Ok(*kind));
        }
        assert!("Image".parse::<FrameKind>().is_err());
        assert!("radar".parse::<FrameKind>().unwrap_err().contains("unknown kind 'radar'"));
    }
}
