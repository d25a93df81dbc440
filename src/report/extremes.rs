//! The camera frames at the labels' extremes (the most occluded, the sun nearest the image
//! centre, the darkest night, the heaviest rain, ...), kept during the report's one pass
//! (a few per kind, so memory is flat), and their thumbnails: each file read within the
//! input limits, decoded, shrunk and embedded as a JPEG `data:` URL, so that the report
//! stays one file. A file that cannot be read here (moved, on another machine) gets its
//! reason in place of the picture.

use std::path::Path;

use base64::Engine;

use crate::limits::{InputLimits, read_regular_file};
use crate::vision::decode::decode_into;

/// Frames kept per kind of extreme.
pub const PER_EXTREME: usize = 4;
/// Thumbnails fit in this box (pixels), keeping the frame's aspect.
const THUMBNAIL_BOX: (u32, u32) = (320, 200);

/// A kind of extreme: the camera frames with the highest (or lowest) value of `label`,
/// among those whose `when` label holds the given value and whose value is above `above`.
#[derive(Debug, Clone, Copy)]
pub struct Extreme {
    pub title: &'static str,
    pub label: &'static str,
    pub highest: bool,
    pub when: Option<(&'static str, f64)>,
    pub above: Option<f64>,
}

pub const EXTREMES: &[Extreme] = &[
    Extreme { title: "Most occluded", label: "image_occlusion_pct", highest: true, when: None, above: Some(0.0) },
    Extreme {
        title: "Sun in view (nearest the image centre)",
        label: "sun_camera_angle_deg",
        highest: false,
        when: Some(("sun_in_fov", 1.0)),
        above: None,
    },
    Extreme {
        title: "Lowest sun (night, where there is any)",
        label: "sun_altitude_deg",
        highest: false,
        when: None,
        above: None,
    },
    Extreme { title: "Heaviest rain", label: "precipitation_mm_h", highest: true, when: None, above: Some(0.0) },
    // What snow does to cameras: falling (flakes, streaks) and lying (white roads and edges).
    Extreme { title: "Heaviest snowfall", label: "snowfall_cm_h", highest: true, when: None, above: Some(0.0) },
    Extreme { title: "Most snow on the ground", label: "snow_depth_cm", highest: true, when: None, above: Some(0.0) },
    Extreme { title: "Most pedestrians", label: "pedestrians", highest: true, when: None, above: Some(0.0) },
    Extreme { title: "Most construction", label: "construction_pct", highest: true, when: None, above: Some(0.0) },
    Extreme { title: "Most glare", label: "glare_pct", highest: true, when: None, above: Some(0.0) },
    Extreme { title: "Least sharp", label: "sharpness", highest: false, when: None, above: None },
];

/// A frame in the running: its value and where to find it again.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    pub value: f64,
    pub frame_id: i64,
    pub trip: usize,
    pub unix_time: f64,
}

/// The best [`PER_EXTREME`] frames of one kind so far, best first; ties go to the lower
/// frame id, so that the choice does not depend on the order rows arrive in.
#[derive(Debug, Clone, Default)]
pub struct Leaders {
    pub best: Vec<Candidate>,
}

impl Leaders {
    pub fn offer(&mut self, highest: bool, candidate: Candidate) {
        let better = |a: &Candidate, b: &Candidate| {
            let by_value = if highest { b.value.total_cmp(&a.value) } else { a.value.total_cmp(&b.value) };
            by_value.then(a.frame_id.cmp(&b.frame_id))
        };
        if self.best.len() == PER_EXTREME
            && self.best.last().is_some_and(|last| better(&candidate, last) != std::cmp::Ordering::Less)
        {
            return;
        }
        let at = self.best.partition_point(|kept| better(kept, &candidate) == std::cmp::Ordering::Less);
        self.best.insert(at, candidate);
        self.best.truncate(PER_EXTREME);
    }
}

/// A thumbnail as a `data:` URL, or why there is none. A decoder that panics on a hostile
/// file costs that thumbnail, not the report (as [`crate::contract::guarded`] does for a frame).
pub fn thumbnail(path: &Path, limits: &InputLimits) -> Result<String, String> {
    match std::panic::catch_unwind(|| make_thumbnail(path, limits)) {
        Ok(made) => made,
        Err(panic) => {
            let message = crate::contract::panic_message(panic.as_ref());
            Err(format!(
                "{}: drivemeta failed on this file ({message}); please report it with the file",
                path.display()
            ))
        }
    }
}

fn make_thumbnail(path: &Path, limits: &InputLimits) -> Result<String, String> {
    let bytes = read_regular_file(path, limits.max_file_bytes).map_err(|e| e.to_string())?;
    let frame = decode_into(&bytes, Vec::new(), limits.max_pixels).map_err(|e| format!("{}: {e}", path.display()))?;
    let (width, height) = (frame.width, frame.height);
    let image = image::RgbImage::from_raw(width, height, frame.into_pixels())
        .ok_or_else(|| format!("{}: the decoded pixels do not fill {width}x{height}", path.display()))?;
    let scale = f64::min(f64::from(THUMBNAIL_BOX.0) / f64::from(width), f64::from(THUMBNAIL_BOX.1) / f64::from(height))
        .min(1.0);
    let (w, h) =
        (((f64::from(width) * scale).round() as u32).max(1), ((f64::from(height) * scale).round() as u32).max(1));
    let small = image::imageops::thumbnail(&image, w, h);
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 80)
        .encode_image(&small)
        .map_err(|e| format!("{}: the thumbnail could not be encoded: {e}", path.display()))?;
    Ok(format!("data:image/jpeg;base64,{}", base64::engine::general_purpose::STANDARD.encode(jpeg)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn candidate(value: f64, frame_id: i64) -> Candidate {
        Candidate { value, frame_id, trip: 0, unix_time: 0.0 }
    }

    #[test]
    fn leaders_keep_the_best_few_whatever_the_order() {
        let values = [(3.0, 1), (9.0, 2), (1.0, 3), (9.0, 0), (7.0, 4), (8.0, 5), (2.0, 6)];
        let mut forward = Leaders::default();
        let mut backward = Leaders::default();
        for &(v, id) in &values {
            forward.offer(true, candidate(v, id));
        }
        for &(v, id) in values.iter().rev() {
            backward.offer(true, candidate(v, id));
        }
        let ids = |l: &Leaders| l.best.iter().map(|c| c.frame_id).collect::<Vec<_>>();
        assert_eq!(ids(&forward), [0, 2, 5, 4]);
        assert_eq!(ids(&forward), ids(&backward));
        let mut lowest = Leaders::default();
        for &(v, id) in &values {
            lowest.offer(false, candidate(v, id));
        }
        assert_eq!(ids(&lowest), [3, 6, 1, 4]);
    }

    #[test]
    fn a_thumbnail_is_a_small_jpeg_or_a_reason() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("frame.png");
        image::RgbImage::from_pixel(1920, 1200, image::Rgb([200, 30, 30])).save(&path).unwrap();
        let url = thumbnail(&path, &InputLimits::default()).unwrap();
        let jpeg = base64::engine::general_purpose::STANDARD
            .decode(url.strip_prefix("data:image/jpeg;base64,").unwrap())
            .unwrap();
        let small = image::load_from_memory(&jpeg).unwrap();
        assert_eq!((small.width(), small.height()), (320, 200));
        let missing = thumbnail(&dir.path().join("gone.webp"), &InputLimits::default()).unwrap_err();
        assert!(missing.contains("file not found"), "{missing}");
        let tight = InputLimits { max_pixels: 1000, ..InputLimits::default() };
        assert!(thumbnail(&path, &tight).unwrap_err().contains("limits.max_pixels"));
    }
}
