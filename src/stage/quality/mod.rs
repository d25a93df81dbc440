//! The quality stage: what an analyst filtering for usable camera frames asks of each one
//! (exposure, sharpness, motion blur, glare), measured on the decoded frame's luma
//! ([`measure`]). No model: the frame is decoded as far as its luma (a lossy WebP to its Y
//! plane, anything else to RGB) and measured in one pass per statistic.
//!
//! It is the first stage built on the declared tables: this module, its table in
//! [`crate::stage::TABLES`] and its builder in [`crate::pipeline::STAGES`] are all it adds;
//! the catalogue makes its table and its `labels` columns from `QUALITY_TABLE`. Glare against the sun's position is a join in SQL
//! (`glare_pct > 0 AND sun_in_fov`, docs/queries.sql: `sun_glare_frames`).

pub mod measure;

use std::cell::RefCell;
use std::path::Path;
use std::sync::Arc;

use crate::contract::{BatchError, Column, ColumnRef, Frame, FrameKind, FrameOutcome, StageTable, Value, guarded};
use crate::limits::{InputLimits, read_regular_file};
use crate::stage::Stage;
use crate::vision::decode::{self, LumaBuffers};
use measure::{DEFAULT_THRESHOLDS, Quality, Thresholds, luma_of_source};

/// Version 1: BT.601 luma; exposure bands 16..239; Laplacian variance; 4-direction gradient
/// anisotropy; 4-connected saturated blobs from 0.05 % of the frame.
/// Version 2: a lossy WebP's luma is its own Y plane (stretched to full range), not the
/// luma of libwebp's RGB: the same statistic, less that conversion's rounding and clipping.
pub const QUALITY_STAGE_VERSION: u32 = 2;

/// One row per camera frame.
pub(crate) static QUALITY_TABLE: StageTable = StageTable {
    name: "quality",
    columns: &[
        // Mean BT.601 luma, 0..255.
        Column::real("luma_mean")
            .required()
            .check("luma_mean BETWEEN 0 AND 255")
            .label("luma_mean")
            .titled("Mean luma", "BT.601 luma, 0 to 255")
            .domain(0.0, 255.0),
        // Pixels with luma below 16 / above 239.
        Column::real("underexposed_pct")
            .required()
            .check("underexposed_pct BETWEEN 0 AND 100")
            .label("underexposed_pct")
            .titled("Underexposed pixels", "percent with luma below 16")
            .domain(0.0, 100.0),
        Column::real("overexposed_pct")
            .required()
            .check("overexposed_pct BETWEEN 0 AND 100")
            .label("overexposed_pct")
            .titled("Overexposed pixels", "percent with luma above 239")
            .domain(0.0, 100.0),
        // Variance of the 4-neighbour Laplacian of the luma (0: no detail).
        Column::real("sharpness")
            .required()
            .check("sharpness >= 0")
            .label("sharpness")
            .titled("Sharpness", "variance of the Laplacian"),
        // 1 - min/max directional gradient energy, 0..1; NULL: a flat frame.
        Column::real("motion_blur")
            .check("motion_blur BETWEEN 0 AND 1")
            .label("motion_blur")
            .titled("Motion blur", "0 none to 1 along one direction")
            .domain(0.0, 1.0),
        // Pixels in saturated blobs of the glare size, and how many such blobs.
        Column::real("glare_pct")
            .required()
            .check("glare_pct BETWEEN 0 AND 100")
            .label("glare_pct")
            .titled("Glare", "percent of pixels in saturated blobs")
            .domain(0.0, 100.0),
        Column::integer("glare_blobs")
            .required()
            .check("glare_blobs >= 0")
            .label("glare_blobs")
            .titled("Glare blobs", "blobs per frame"),
        Column::integer("width").required(),
        Column::integer("height").required(),
    ],
    needs: &[],
    measures: &[],
    indexes: &[],
};

pub struct QualityStage {
    limits: InputLimits,
    thresholds: Thresholds,
}

impl QualityStage {
    pub fn new(limits: &InputLimits) -> QualityStage {
        QualityStage { limits: *limits, thresholds: DEFAULT_THRESHOLDS }
    }
}

thread_local! {
    /// A worker thread's decode and luma buffers, kept between frames.
    static BUFFERS: RefCell<(LumaBuffers, Vec<u8>)> = const { RefCell::new((LumaBuffers::new(), Vec::new())) };
}

/// One frame's row, or why there is none.
fn annotate(frame: &Frame, limits: &InputLimits, thresholds: &Thresholds) -> FrameOutcome {
    let frame_id = frame.frame_id;
    guarded(frame, || {
        let failed = |error: String, retryable: bool| FrameOutcome::Failed { frame_id, error, retryable };
        let Some(path) = frame.path.as_deref() else {
            return failed("the frame has no file (manifest `path` is empty)".into(), false);
        };
        // A missing file may be a sync in progress (retryable); too big, not a file: for good.
        let bytes = match read_regular_file(Path::new(path), limits.max_file_bytes) {
            Ok(bytes) => bytes,
            Err(e) => return failed(e.message, e.retryable),
        };
        BUFFERS.with(|buffers| {
            let (decoded, luma) = &mut *buffers.borrow_mut();
            let source = match decode::decode_luma_source(&bytes, decoded, limits.max_pixels) {
                Ok(source) => source,
                Err(e) => return failed(format!("{path}: {e}"), false),
            };
            let (width, height, luma) = luma_of_source(source, luma);
            let quality = measure::measure(luma, width as usize, height as usize, thresholds);
            FrameOutcome::Done { frame_id, values: row(&quality, width, height) }
        })
    })
}

fn row(q: &Quality, width: u32, height: u32) -> Vec<Value> {
    let mut row = QUALITY_TABLE.row();
    row.set(LUMA_MEAN, Value::Real(q.luma_mean))
        .set(UNDEREXPOSED, Value::Real(q.underexposed_pct))
        .set(OVEREXPOSED, Value::Real(q.overexposed_pct))
        .set(SHARPNESS, Value::Real(q.sharpness))
        .set(MOTION_BLUR, q.motion_blur)
        .set(GLARE, Value::Real(q.glare_pct))
        .set(GLARE_BLOBS, Value::Integer(i64::from(q.glare_blobs)))
        .set(WIDTH, Value::Integer(i64::from(width)))
        .set(HEIGHT, Value::Integer(i64::from(height)));
    row.finish()
}

// The quality table's columns, by name.
const LUMA_MEAN: ColumnRef = QUALITY_TABLE.column("luma_mean");
const UNDEREXPOSED: ColumnRef = QUALITY_TABLE.column("underexposed_pct");
const OVEREXPOSED: ColumnRef = QUALITY_TABLE.column("overexposed_pct");
const SHARPNESS: ColumnRef = QUALITY_TABLE.column("sharpness");
const MOTION_BLUR: ColumnRef = QUALITY_TABLE.column("motion_blur");
const GLARE: ColumnRef = QUALITY_TABLE.column("glare_pct");
const GLARE_BLOBS: ColumnRef = QUALITY_TABLE.column("glare_blobs");
const WIDTH: ColumnRef = QUALITY_TABLE.column("width");
const HEIGHT: ColumnRef = QUALITY_TABLE.column("height");

#[async_trait::async_trait]
impl Stage for QualityStage {
    fn table(&self) -> &'static StageTable {
        &QUALITY_TABLE
    }

    fn version(&self) -> u32 {
        QUALITY_STAGE_VERSION
    }

    fn params(&self) -> serde_json::Value {
        serde_json::json!({ "thresholds": crate::json::to_value(&self.thresholds) })
    }

    fn kinds(&self) -> &'static [FrameKind] {
        &[FrameKind::Image]
    }

    /// Decoding is 30 ms a Pit30M frame: small batches keep progress and shutdown prompt,
    /// and keep the cores evenly busy to the last batch.
    fn batch_size(&self) -> Option<usize> {
        Some(4)
    }

    async fn process(&self, frames: Arc<[Frame]>) -> Result<Vec<FrameOutcome>, BatchError> {
        let (limits, thresholds) = (self.limits, self.thresholds);
        tokio::task::spawn_blocking(move || frames.iter().map(|frame| annotate(frame, &limits, &thresholds)).collect())
            .await
            .map_err(|e| BatchError::Fail(format!("the quality worker failed: {e}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_row_holds_a_value_per_declared_column() {
        let q = measure::measure(&[128; 16], 4, 4, &DEFAULT_THRESHOLDS);
        assert_eq!(row(&q, 4, 4).len(), QUALITY_TABLE.columns.len());
    }
}
