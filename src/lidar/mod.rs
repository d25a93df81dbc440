//! LiDAR sweeps: reading them ([`sweep`]), the range image a segmentation model sees
//! ([`range_image`]), and the geometry that ties a sweep to cameras and labelled boxes
//! ([`calibration`]). Pure computation and file parsing, and what the camera method reads for
//! a batch of sweeps as a trait the catalogue implements ([`camera_views`]); the stage that
//! runs them lives in `stage::lidar`.

pub mod calibration;
pub mod calibration_file;
pub mod camera;
pub mod camera_views;
pub mod card;
pub mod depth_gate;
pub mod model;
pub mod range_image;
pub mod sweep;

pub use calibration::{Box3d, KittiCalibration};
pub use range_image::{RangeImage, RangeImageSpec};
pub use sweep::{Sweep, SweepError, SweepFormatError, read_sweep};
