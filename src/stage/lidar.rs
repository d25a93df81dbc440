//! The LiDAR stage: the share of a sweep's points on dynamic objects, by one of two methods.
//!
//! - `range-model`: a LiDAR segmentation model on the sweep's range image
//!   (RangeNet++/SalsaNext contract; see `lidar::range_image`). A point takes its pixel's
//!   class where it won the pixel, and its neighbours' vote where a nearer point hid it
//!   (`[lidar.hidden_points]`); the share is over the points so labelled.
//! - `camera`: each point is projected into the cameras calibrated with the LiDAR
//!   (`drivemeta calibration add`) and takes the class the image stage's class map has
//!   there, in the camera frame nearest in time (within `max_time_offset_s`). The share is
//!   over the points in view; the camera frames used are recorded. A sweep waits (retryable
//!   failure) until every matched camera frame has an image result with a class map from
//!   the configured image model, so the result never depends on the order of runs. Points
//!   inside a dynamic box or mask count only where the depth gate (`lidar::depth_gate`) puts
//!   them on the object.
//!
//! Like the image stage, each batch is one blocking task; unreadable, truncated or
//! non-finite sweeps and non-finite model outputs become failures with the reason.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use anyhow::Context;
use serde::{Deserialize, Serialize};

use crate::contract::{
    BatchError, Column, ColumnRef, Frame, FrameKind, FrameOutcome, Index, Measure, StageTable, Value, guarded,
};
use crate::lidar::camera::{CameraLabeller, count_through_cameras};
use crate::lidar::camera_views::{CameraView, CameraViewSource, ImageResult};
use crate::lidar::card::CheckedLidarCard;
use crate::lidar::depth_gate::{DepthGate, ObjectPrior, prior_for_class};
use crate::lidar::model::LidarModel;
use crate::lidar::range_image::HiddenPoints;
use crate::lidar::read_sweep;
use crate::limits::InputLimits;
use crate::model::{ExecutionProvider, ModelRegistry, RegisteredModel, SessionOptions, default_sessions, file_sha256};
use crate::stage::Stage;
use crate::stage::image::{ImageConfig, configured_model};
use crate::vision::ClassMap;

/// Version 1: range image (nearest point wins), model, every point its pixel's class; camera
/// method: every in-view point inside a dynamic box or mask counts.
/// Version 2: camera method through the depth gate (`lidar::depth_gate`); range method with
/// hidden points labelled by their neighbours (`lidar::range_image::RangeImage::resolve_hidden`).
/// Version 3: the gate for crowded scenes (ghost returns below the road are no ground, a box's
/// object is the nearest cluster spanning it, boxes in occlusion order, a mask keeps an object
/// behind another), and `gated_pct` / `ambiguous_pct`.
pub const LIDAR_STAGE_VERSION: u32 = 3;

/// The `class_counts` key of hidden points no neighbour labels (range method).
pub const UNRESOLVED: &str = "unresolved";

/// A sweep whose share holds at least this many percentage points counted on a guess says so
/// in its note.
pub const UNCERTAIN_PP: f64 = 1.0;

/// `class_counts` keys of the points the depth gate set aside.
pub const GATED_GROUND: &str = "gated:ground";
pub const GATED_DEPTH: &str = "gated:depth";

/// The share of a sweep's points on dynamic objects, how it was measured, and the counts
/// behind it.
pub(crate) static LIDAR_TABLE: StageTable = StageTable {
    name: "lidar",
    columns: &[
        Column::text("method").required().check("method IN ('range-model', 'camera')"),
        // Dynamic / counted points; NULL: see note.
        Column::real("occlusion_pct")
            .check("occlusion_pct BETWEEN 0 AND 100")
            .label("lidar_occlusion_pct")
            .titled("LiDAR occlusion", "percent of points on dynamic objects")
            .domain(0.0, 100.0),
        // Points counted: range-model, every point that projects; camera, those in view.
        Column::integer("points").required().label("lidar_points").titled("LiDAR points counted", "points"),
        Column::integer("dynamic_points").required(),
        // Points in the file.
        Column::integer("sweep_points").required(),
        // {"car": 120, ...}: counted points per class, and those set aside.
        Column::json("class_counts").required(),
        // 'file', or 'filled:<raw value>' for sweeps without intensity (the card's).
        Column::text("intensity").required(),
        // The model card's name.
        Column::text("model").required().label("lidar_model").titled("LiDAR model", "model card"),
        Column::text("model_sha256").required(),
        // Why occlusion_pct is NULL.
        Column::text("note"),
        // Camera method: the camera frames used, [{"frame_id", "sensor", "offset_s",
        // "in_view", "calibration_pk"}]; NULL for the range-model method.
        Column::json("cameras"),
        // Camera method, how sure the share is: of the points inside dynamic boxes and masks,
        // the percent the depth gate set aside (ground and depth); and the percentage points
        // of occlusion_pct counted on a guess (points in two or more dynamic boxes, or kept
        // by a box whose object was ambiguous). NULL for the range-model method.
        Column::real("gated_pct")
            .check("gated_pct BETWEEN 0 AND 100")
            .label("lidar_gated_pct")
            .since(2)
            .titled("LiDAR points set aside by the depth gate", "percent of the points in dynamic boxes and masks")
            .domain(0.0, 100.0),
        Column::real("ambiguous_pct")
            .check("ambiguous_pct BETWEEN 0 AND 100")
            .label("lidar_ambiguous_pct")
            .since(2)
            .titled("LiDAR occlusion counted on a guess", "percentage points of LiDAR occlusion")
            .domain(0.0, 100.0),
    ],
    needs: &[],
    measures: &[
        Measure::count("lidar_occlusion_frames", "occlusion_pct"),
        Measure::sum("lidar_occlusion_sum", "occlusion_pct"),
    ],
    indexes: &[
        // The crowded listings (docs/queries.sql: crowded_lidar_frames) page through these.
        Index::partial("lidar_crowded", "frame_id", "occlusion_pct >= 10"),
    ],
};

/// How the stage labels points.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LidarMethod {
    /// A LiDAR segmentation model on the range image (`file` + `card`).
    RangeModel,
    /// The image stage's class maps through the calibrated cameras.
    Camera,
}

/// `[lidar]` in the configuration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LidarConfig {
    /// `range-model` or `camera`; default `range-model` (which needs `file` and `card`).
    pub method: LidarMethod,
    /// Range model: the ONNX model and its LiDAR card (paths relative to the configuration file).
    pub file: Option<PathBuf>,
    pub card: Option<PathBuf>,
    pub execution_provider: ExecutionProvider,
    pub intra_op_threads: usize,
    /// Sessions in the pool (default: the CPU count).
    pub sessions: Option<usize>,
    /// Sweeps per batch.
    pub batch_size: usize,
    /// Camera method: the most a camera frame's time may differ from the sweep's (seconds).
    /// The default, 0.05 s, is half a 10 Hz sweep.
    pub max_time_offset_s: f64,
    /// Camera method: which points inside a dynamic box or mask lie on the object.
    pub depth_gate: DepthGate,
    /// Range method: how points hidden behind a nearer one in their pixel are labelled.
    pub hidden_points: HiddenPoints,
}

impl Default for LidarConfig {
    fn default() -> Self {
        LidarConfig {
            method: LidarMethod::RangeModel,
            file: None,
            card: None,
            execution_provider: ExecutionProvider::Cpu,
            intra_op_threads: 1,
            sessions: None,
            batch_size: 4,
            max_time_offset_s: 0.05,
            depth_gate: DepthGate::default(),
            hidden_points: HiddenPoints::default(),
        }
    }
}

impl LidarConfig {
    pub fn is_configured(&self) -> bool {
        match self.method {
            LidarMethod::RangeModel => self.file.is_some(),
            LidarMethod::Camera => true,
        }
    }

    pub fn resolve_paths(&mut self, base: &Path) {
        crate::setting::resolve_relative(base, [&mut self.file, &mut self.card]);
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.file.is_some() == self.card.is_some(),
            "lidar.file and lidar.card go together (a model file and its LiDAR card)"
        );
        anyhow::ensure!(self.intra_op_threads > 0, "lidar.intra_op_threads must be at least 1");
        anyhow::ensure!(self.batch_size > 0, "lidar.batch_size must be at least 1");
        anyhow::ensure!(self.sessions != Some(0), "lidar.sessions must be at least 1");
        anyhow::ensure!(
            self.method == LidarMethod::RangeModel || self.file.is_none(),
            "lidar.file and lidar.card are the range-model method's; the camera method uses the image stage's model \
             ([image]); remove them or set lidar.method = \"range-model\""
        );
        anyhow::ensure!(
            self.max_time_offset_s.is_finite() && (0.0..=60.0).contains(&self.max_time_offset_s),
            "lidar.max_time_offset_s must be within 0..60 seconds"
        );
        self.depth_gate.validate()?;
        self.hidden_points.validate()?;
        Ok(())
    }
}

/// The model as configured: file, checked card, and the file's hash (part of the stage's
/// configuration, so a new model file re-annotates every sweep).
struct ConfiguredModel {
    file: PathBuf,
    card: CheckedLidarCard,
    sha256: String,
}

/// The camera method's inputs: the image model whose class maps it reads.
struct CameraMethod {
    image_model: RegisteredModel,
    /// Per class id of the image model, the size prior of a dynamic class (`None`: static).
    dynamic_priors: Vec<Option<ObjectPrior>>,
    gate: DepthGate,
    max_offset_ns: i64,
    views: Arc<dyn CameraViewSource>,
}

/// What a LiDAR stage with neither a model nor the camera method needs.
pub const NOT_CONFIGURED: &str = "it has no model: set [lidar] file = \"MODEL.onnx\" and card = \"CARD.toml\" in \
     the configuration file (cards/semantickitti_rangenet.toml describes a RangeNet++/SalsaNext export), or method = \
     \"camera\" to label points through calibrated cameras";

pub struct LidarStage {
    config: LidarConfig,
    limits: InputLimits,
    configured: Option<ConfiguredModel>,
    camera: Option<Arc<CameraMethod>>,
    loaded: OnceLock<Arc<LidarModel>>,
}

impl LidarStage {
    pub async fn new(
        config: &LidarConfig,
        image: &ImageConfig,
        limits: &InputLimits,
        models: &dyn ModelRegistry,
        views: Arc<dyn CameraViewSource>,
    ) -> anyhow::Result<LidarStage> {
        config.validate()?;
        let configured = match (&config.file, &config.card) {
            (Some(file), Some(card)) => Some(ConfiguredModel {
                file: file.clone(),
                card: CheckedLidarCard::from_file(card).map_err(|e| anyhow::anyhow!("lidar.card {e}"))?,
                sha256: file_sha256(file).with_context(|| format!("lidar.file {}", file.display()))?,
            }),
            _ => None,
        };
        let camera = match config.method {
            LidarMethod::RangeModel => None,
            LidarMethod::Camera => {
                let image_model = configured_model(image, models).await?.ok_or_else(|| {
                    anyhow::anyhow!(
                        "the LiDAR camera method labels points with the image stage's model, and there is none: \
                         register one with `drivemeta model add FILE --card CARD` (or set [image] file and card)"
                    )
                })?;
                let card = &image_model.card;
                let dynamic_priors = (0..card.dynamic.len())
                    .map(|class| card.dynamic[class].then(|| prior_for_class(&card.class_key(class))))
                    .collect();
                Some(Arc::new(CameraMethod {
                    image_model,
                    dynamic_priors,
                    gate: config.depth_gate,
                    max_offset_ns: (config.max_time_offset_s * 1e9).round() as i64,
                    views,
                }))
            }
        };
        Ok(LidarStage { config: config.clone(), limits: *limits, configured, camera, loaded: OnceLock::new() })
    }

    fn model(&self) -> Result<&Arc<LidarModel>, BatchError> {
        self.loaded
            .get()
            .ok_or_else(|| BatchError::Stop("the LiDAR stage's model was not loaded (prepare not called)".into()))
    }
}

/// One sweep's row, or why it has none.
fn annotate(frame: &Frame, model: &LidarModel, hidden: &HiddenPoints, limits: &InputLimits) -> FrameOutcome {
    let frame_id = frame.frame_id;
    let failed = |error: String, retryable: bool| FrameOutcome::Failed { frame_id, error, retryable };
    let Some(path) = frame.path.as_deref() else {
        return failed("the frame has no file (manifest `path` is empty)".into(), false);
    };
    let sweep = match read_sweep(Path::new(path), limits) {
        Ok(sweep) => sweep,
        Err(e) => return failed(e.to_string(), e.retryable()),
    };
    let input = &model.card.card.input;
    let image = input.grid.project(&sweep.points, sweep.intensity.as_deref(), input.missing_intensity);
    let pixel_labels = match model.segment(&image) {
        Ok(labels) => labels,
        Err(e) => return failed(format!("{path}: {e}"), false),
    };
    let classes = &model.card.card.classes;
    let mut per_class = vec![0_u64; classes.len()];
    let mut unresolved = 0_u64;
    for label in image.resolve_hidden(&sweep.points, &pixel_labels, hidden) {
        match label {
            Some(label) => per_class[label as usize] += 1,
            None => unresolved += 1,
        }
    }
    // Points at the origin project nowhere and are neither.
    let unresolved = unresolved - image.pixel_of_point.iter().filter(|&&p| p == u32::MAX).count() as u64;
    let points: u64 = per_class.iter().sum();
    let dynamic: u64 = per_class.iter().zip(&model.card.dynamic).filter(|(_, d)| **d).map(|(n, _)| n).sum();
    let mut counts: BTreeMap<&str, u64> =
        classes.iter().zip(&per_class).filter(|(_, n)| **n > 0).map(|(c, n)| (c.as_str(), *n)).collect();
    if unresolved > 0 {
        *counts.entry(UNRESOLVED).or_default() += unresolved;
    }
    let (occlusion, note) = if points == 0 && unresolved == 0 {
        (Value::Null, Value::Text("no point of the sweep projects (all at the origin)".into()))
    } else if points == 0 {
        (Value::Null, Value::Text(format!("none of the {unresolved} points could be labelled").into()))
    } else {
        let note = (unresolved > 0).then(|| {
            Value::Text(
                format!(
                    "{unresolved} hidden {} with no pixel near {} range around {} left out of the share",
                    if unresolved == 1 { "point" } else { "points" },
                    if unresolved == 1 { "its" } else { "their" },
                    if unresolved == 1 { "it is" } else { "them are" },
                )
                .into(),
            )
        });
        (Value::Real(100.0 * dynamic as f64 / points as f64), note.unwrap_or(Value::Null))
    };
    let intensity =
        if sweep.intensity.is_some() { "file".to_string() } else { format!("filled:{}", input.missing_intensity) };
    let mut row = LIDAR_TABLE.row();
    row.set(METHOD, Value::Text("range-model".into()))
        .set(OCCLUSION, occlusion)
        .set(POINTS, Value::Integer(points as i64))
        .set(DYNAMIC_POINTS, Value::Integer(dynamic as i64))
        .set(SWEEP_POINTS, Value::Integer(sweep.points.len() as i64))
        .set(CLASS_COUNTS, Value::Text(serde_json::to_string(&counts).expect("counts serialise").into()))
        .set(INTENSITY, Value::Text(intensity.into()))
        .set(MODEL, Value::Text(model.card.name().into()))
        .set(MODEL_SHA256, Value::Text(model.sha256.as_str().into()))
        .set(NOTE, note)
        // The camera method's columns.
        .set(CAMERAS, Value::Null)
        .set(GATED, Value::Null)
        .set(AMBIGUOUS, Value::Null);
    FrameOutcome::Done { frame_id, values: row.finish() }
}

// The LiDAR table's columns, by name.
const METHOD: ColumnRef = LIDAR_TABLE.column("method");
const OCCLUSION: ColumnRef = LIDAR_TABLE.column("occlusion_pct");
const POINTS: ColumnRef = LIDAR_TABLE.column("points");
const DYNAMIC_POINTS: ColumnRef = LIDAR_TABLE.column("dynamic_points");
const SWEEP_POINTS: ColumnRef = LIDAR_TABLE.column("sweep_points");
const CLASS_COUNTS: ColumnRef = LIDAR_TABLE.column("class_counts");
const INTENSITY: ColumnRef = LIDAR_TABLE.column("intensity");
const MODEL: ColumnRef = LIDAR_TABLE.column("model");
const MODEL_SHA256: ColumnRef = LIDAR_TABLE.column("model_sha256");
const NOTE: ColumnRef = LIDAR_TABLE.column("note");
const CAMERAS: ColumnRef = LIDAR_TABLE.column("cameras");
const GATED: ColumnRef = LIDAR_TABLE.column("gated_pct");
const AMBIGUOUS: ColumnRef = LIDAR_TABLE.column("ambiguous_pct");

/// One sweep's row by the camera method, from the views the catalogue gave (or why the
/// sweep has none, or must wait).
fn annotate_by_camera(
    frame: &Frame,
    views: &[CameraView],
    method: &CameraMethod,
    limits: &InputLimits,
) -> FrameOutcome {
    let frame_id = frame.frame_id;
    let failed = |error: String, retryable: bool| FrameOutcome::Failed { frame_id, error, retryable };
    if views.is_empty() {
        return failed(
            format!(
                "no camera is calibrated with LiDAR sensor {} for trip {}; add one with `drivemeta calibration add`, \
                 then run again with --retry-failed",
                frame.sensor, frame.trip_id
            ),
            true,
        );
    }
    // Every matched camera frame must be ready, so the result does not depend on run order.
    let model = &method.image_model;
    let mut waiting = Vec::new();
    for view in views {
        let Some(camera) = &view.frame else { continue };
        let sensor = &view.camera_sensor;
        match &camera.image {
            ImageResult::Missing => waiting.push(format!("{sensor} frame {} has no image result yet", camera.frame_id)),
            ImageResult::OtherModel { sha256 } => waiting.push(format!(
                "{sensor} frame {} was segmented by another model (sha256 {})",
                camera.frame_id,
                &sha256[..12.min(sha256.len())]
            )),
            ImageResult::NoClassMap => waiting.push(format!(
                "{sensor} frame {} has no class map (set [image] class_maps = true, or list {sensor}, and run the image stage)",
                camera.frame_id
            )),
            ImageResult::Blank | ImageResult::ClassMap(_) => {}
        }
    }
    if !waiting.is_empty() {
        return failed(
            format!(
                "waiting for the image stage ({} model {}): {}; run `drivemeta run --stages image,lidar --retry-failed`",
                model.name,
                &model.sha256[..12],
                waiting.join("; ")
            ),
            true,
        );
    }
    let mut matched: Vec<&CameraView> = views.iter().filter(|v| v.frame.is_some()).collect();
    if matched.is_empty() {
        let cameras: Vec<&str> = views.iter().map(|v| v.camera_sensor.as_str()).collect();
        return failed(
            format!(
                "no frame of camera {} within {} s of the sweep (lidar.max_time_offset_s)",
                cameras.join(", "),
                method.max_offset_ns as f64 / 1e9
            ),
            true,
        );
    }
    // Nearest in time first: where cameras overlap, the nearest labels the point.
    matched.sort_by_key(|v| (v.frame.as_ref().map(|f| f.offset_ns.unsigned_abs()), v.camera_sensor.clone()));
    let mut maps: Vec<(&CameraView, ClassMap)> = Vec::new();
    for view in &matched {
        let camera = view.frame.as_ref().expect("matched views have a frame");
        if let ImageResult::ClassMap(bytes) = &camera.image {
            match ClassMap::from_bytes(bytes) {
                Ok(map) => maps.push((view, map)),
                Err(e) => {
                    return failed(
                        format!(
                            "{} frame {}: the stored class map is unreadable ({e}); run the image stage again for it",
                            view.camera_sensor, camera.frame_id
                        ),
                        false,
                    );
                }
            }
        }
    }
    let Some(path) = frame.path.as_deref() else {
        return failed("the frame has no file (manifest `path` is empty)".into(), false);
    };
    let sweep = match read_sweep(Path::new(path), limits) {
        Ok(sweep) => sweep,
        Err(e) => return failed(e.to_string(), e.retryable()),
    };
    let labellers: Vec<CameraLabeller<'_>> =
        maps.iter().map(|(view, map)| CameraLabeller { calibration: &view.calibration, map }).collect();
    let card = &model.card;
    let prior = |class: u32| method.dynamic_priors.get(class as usize).copied().flatten();
    let count = count_through_cameras(&sweep.points, &labellers, prior, &method.gate);
    let cameras: Vec<serde_json::Value> = matched
        .iter()
        .map(|view| {
            let camera = view.frame.as_ref().expect("matched views have a frame");
            let in_view = maps.iter().position(|(v, _)| std::ptr::eq(*v, *view)).map(|i| count.per_camera[i]);
            serde_json::json!({
                "frame_id": camera.frame_id,
                "sensor": view.camera_sensor,
                "offset_s": camera.offset_ns as f64 / 1e9,
                "in_view": in_view,
                "blank": camera.image == ImageResult::Blank,
                "calibration_pk": view.calibration_pk,
            })
        })
        .collect();
    let mut counts: BTreeMap<String, u64> =
        count.per_class.iter().map(|(class, n)| (card.class_key(*class as usize), *n)).collect();
    // Added to (not replacing) a class that happens to bear one of these names.
    for (key, n) in
        [("unlabelled", count.unlabelled), (GATED_GROUND, count.gated_ground), (GATED_DEPTH, count.gated_depth)]
    {
        if n > 0 {
            *counts.entry(key.into()).or_default() += n;
        }
    }
    let gated = count.gated_ground + count.gated_depth;
    let in_regions = count.dynamic + gated;
    let gated_pct = if in_regions == 0 { 0.0 } else { 100.0 * gated as f64 / in_regions as f64 };
    let ambiguous_pct = if count.in_view == 0 { 0.0 } else { 100.0 * count.ambiguous as f64 / count.in_view as f64 };
    let (occlusion, note) = if maps.is_empty() {
        (Value::Null, Value::Text("every matched camera frame is blank".into()))
    } else if count.in_view == 0 {
        (Value::Null, Value::Text("no point of the sweep falls in a camera's view".into()))
    } else {
        let mut notes = Vec::new();
        if gated > 0 {
            notes.push(format!(
                "depth gate: {gated} points in dynamic boxes or masks set aside ({} on the ground, {} off the \
                 object's depth)",
                count.gated_ground, count.gated_depth
            ));
        }
        if ambiguous_pct >= UNCERTAIN_PP {
            notes.push(format!(
                "uncertain: {} of the {} dynamic points ({ambiguous_pct:.1} pp of the share) lie in overlapping boxes \
                 or in boxes whose object was ambiguous",
                count.ambiguous, count.dynamic
            ));
        }
        let note = if notes.is_empty() { Value::Null } else { Value::Text(notes.join("; ").into()) };
        (Value::Real(100.0 * count.dynamic as f64 / count.in_view as f64), note)
    };
    // Nothing counted (blank cameras, no point in view): no share to be sure of.
    let counted = !matches!(occlusion, Value::Null);
    let sure = |pct: f64| if counted { Value::Real(pct) } else { Value::Null };
    let mut row = LIDAR_TABLE.row();
    row.set(METHOD, Value::Text("camera".into()))
        .set(OCCLUSION, occlusion)
        .set(POINTS, Value::Integer(count.in_view as i64))
        .set(DYNAMIC_POINTS, Value::Integer(count.dynamic as i64))
        .set(SWEEP_POINTS, Value::Integer(sweep.points.len() as i64))
        .set(CLASS_COUNTS, Value::Text(serde_json::to_string(&counts).expect("counts serialise").into()))
        .set(INTENSITY, Value::Text("unused".into()))
        .set(MODEL, Value::Text(model.name.as_str().into()))
        .set(MODEL_SHA256, Value::Text(model.sha256.as_str().into()))
        .set(NOTE, note)
        .set(CAMERAS, Value::Text(serde_json::Value::Array(cameras).to_string().into()))
        .set(GATED, sure(gated_pct))
        .set(AMBIGUOUS, sure(ambiguous_pct));
    FrameOutcome::Done { frame_id, values: row.finish() }
}

#[async_trait::async_trait]
impl Stage for LidarStage {
    fn table(&self) -> &'static StageTable {
        &LIDAR_TABLE
    }

    fn version(&self) -> u32 {
        LIDAR_STAGE_VERSION
    }

    fn kinds(&self) -> &'static [FrameKind] {
        &[FrameKind::Lidar]
    }

    fn reads_files(&self) -> bool {
        true
    }

    fn batch_size(&self) -> Option<usize> {
        Some(self.config.batch_size)
    }

    fn params(&self) -> serde_json::Value {
        if let Some(camera) = &self.camera {
            return serde_json::json!({
                "method": "camera",
                "image_model": { "name": camera.image_model.name, "sha256": camera.image_model.sha256 },
                "max_time_offset_ns": camera.max_offset_ns,
                "depth_gate": crate::json::to_value(&camera.gate),
            });
        }
        let model = self.configured.as_ref().map(|m| {
            serde_json::json!({
                "method": "range-model",
                "sha256": m.sha256,
                "card": crate::json::to_value(&m.card.card),
                "hidden_points": crate::json::to_value(&self.config.hidden_points),
            })
        });
        serde_json::json!({ "model": model })
    }

    fn not_configured(&self) -> Option<String> {
        (self.camera.is_none() && self.configured.is_none()).then(|| NOT_CONFIGURED.to_string())
    }

    async fn prepare(&self) -> anyhow::Result<()> {
        if let Some(camera) = &self.camera {
            if !camera.views.has_calibrations().await? {
                tracing::warn!(
                    "the LiDAR camera method has no calibration in the catalogue: every sweep will wait; \
                     add them with `drivemeta calibration add`"
                );
            }
            return Ok(());
        }
        let Some(configured) = &self.configured else {
            return Err(crate::stage::NotConfigured { stage: "lidar", what: NOT_CONFIGURED.into() }.into());
        };
        let (file, card, expected) = (configured.file.clone(), configured.card.clone(), configured.sha256.clone());
        let options =
            SessionOptions { provider: self.config.execution_provider, intra_op_threads: self.config.intra_op_threads };
        let sessions = default_sessions(self.config.sessions);
        let loaded =
            tokio::task::spawn_blocking(move || LidarModel::open(&file, card, Some(&expected), options, sessions))
                .await??;
        tracing::info!(model = loaded.card.name(), path = %loaded.path.display(), "LiDAR model ready");
        let _ = self.loaded.set(Arc::new(loaded));
        Ok(())
    }

    async fn process(&self, frames: Arc<[Frame]>) -> Result<Vec<FrameOutcome>, BatchError> {
        if let Some(camera) = &self.camera {
            let sweeps: Vec<i64> = frames.iter().map(|frame| frame.frame_id).collect();
            let views = (camera.views)
                .camera_views(&sweeps, camera.max_offset_ns, &camera.image_model.sha256)
                .await
                .map_err(|e| BatchError::Retry(format!("reading the camera frames of the sweeps: {e:#}")))?;
            let (method, limits) = (Arc::clone(camera), self.limits);
            return tokio::task::spawn_blocking(move || {
                frames
                    .iter()
                    .zip(&views)
                    .map(|(frame, views)| guarded(frame, || annotate_by_camera(frame, views, &method, &limits)))
                    .collect()
            })
            .await
            .map_err(|e| BatchError::Fail(format!("the LiDAR worker failed: {e}")));
        }
        let (model, limits, hidden) = (Arc::clone(self.model()?), self.limits, self.config.hidden_points);
        tokio::task::spawn_blocking(move || {
            frames.iter().map(|frame| guarded(frame, || annotate(frame, &model, &hidden, &limits))).collect()
        })
        .await
        .map_err(|e| BatchError::Fail(format!("the LiDAR worker failed: {e}")))
    }
}
