//! What the LiDAR stage's camera method reads for a batch of sweeps: each sweep's calibrated
//! cameras, the camera frame nearest in time for each, and that frame's image-stage result
//! ([`CameraView`]), from a [`CameraViewSource`] (the catalogue implements it).

use super::calibration::KittiCalibration;

/// A camera frame that can label a sweep, and the state of its image-stage result.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraView {
    pub camera_sensor: String,
    pub calibration_pk: i64,
    pub calibration: KittiCalibration,
    /// The camera frame nearest in time, within the allowed offset; `None`: there is none.
    pub frame: Option<CameraFrame>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    pub frame_id: i64,
    /// Camera time minus sweep time.
    pub offset_ns: i64,
    pub image: ImageResult,
}

/// The image stage's result for a camera frame.
#[derive(Debug, Clone, PartialEq)]
pub enum ImageResult {
    /// No image row yet.
    Missing,
    /// A row from another model than the one configured now.
    OtherModel {
        sha256: String,
    },
    Blank,
    /// A row without a class map (`[image] class_maps` was off for this sensor).
    NoClassMap,
    ClassMap(Vec<u8>),
}

/// Where the camera method finds what it reads for a batch of sweeps: the catalogue
/// (one read per batch). A trait, so that the stage holds no database handle.
#[async_trait::async_trait]
pub trait CameraViewSource: Send + Sync {
    /// Each sweep's calibrated cameras with their nearest frames and image results, in the
    /// sweeps' order.
    async fn camera_views(
        &self,
        sweeps: &[i64],
        max_offset_ns: i64,
        model_sha256: &str,
    ) -> anyhow::Result<Vec<Vec<CameraView>>>;

    async fn has_calibrations(&self) -> anyhow::Result<bool>;
}
