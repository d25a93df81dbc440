//! The image stage: a registered ONNX model on every camera frame, giving the share of
//! pixels on dynamic objects (`occlusion_pct`), on construction elements (`construction_pct`)
//! and every class's share (`class_fractions`, for regrouping in SQL later).
//!
//! Work happens off the async threads: each batch is one blocking task that reads, decodes
//! and runs frames one after another on a session of its own (the model's pool holds one
//! per worker), so with `workers` batches in flight decoding and inference of different
//! frames overlap on all cores. A session call stacks up to `inputs_per_call` model inputs
//! of the batch's frames ([`LoadedModel::segment_frames`]). Blank frames (white, mean above `blank_threshold`) are
//! flagged and not run; unreadable, corrupt or wrongly-sized files become failures with the
//! reason.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use anyhow::Context;

use fast_image_resize as fir;
use serde::{Deserialize, Serialize};

use crate::contract::{
    BatchError, Column, ColumnRef, Frame, FrameKind, FrameOutcome, Index, Measure, StageTable, Value,
    catch_frame_panic, frame_panicked,
};
use crate::limits::{InputLimits, read_regular_file};
use crate::model::card::{OBJECT_GROUPS, ResizePolicy};
use crate::model::{
    Card, ExecutionProvider, FrameJob, InferenceError, LoadedModel, MAX_INPUTS_PER_CALL, ModelRegistry,
    RegisteredModel, Segmentation, SessionOptions, default_sessions, file_sha256,
};
use crate::stage::Stage;
use crate::vision::{RgbFrame, decode};

/// Version 1: decode (libwebp / image), resize (bilinear, antialiased), model, pixel shares.
/// Version 2: object counts per group (vehicles, pedestrians, cyclists, traffic lights and
/// signs) from detectors and instance-mask models.
pub const IMAGE_STAGE_VERSION: u32 = 2;

/// Occlusion and construction shares per camera frame, and every class's share of the
/// pixels, so that analysts can regroup classes in SQL without running the model again.
pub(crate) static IMAGE_TABLE: StageTable = StageTable {
    name: "image",
    columns: &[
        // Pixels on dynamic classes; NULL: see note.
        Column::real("occlusion_pct")
            .check("occlusion_pct BETWEEN 0 AND 100")
            .label("image_occlusion_pct")
            .titled("Image occlusion", "percent of pixels on dynamic objects")
            .domain(0.0, 100.0),
        // NULL: see construction_note (a model without construction classes).
        Column::real("construction_pct")
            .check("construction_pct BETWEEN 0 AND 100")
            .label("construction_pct")
            .titled("Construction", "percent of pixels on construction elements")
            .domain(0.0, 100.0),
        Column::text("construction_note"),
        // A blank (white) frame: not measured.
        Column::integer("blank").required().check("blank IN (0, 1)"),
        // Mean of all channels, 0..255.
        Column::real("mean_value"),
        Column::integer("width"),
        Column::integer("height"),
        // The model card's name.
        Column::text("model").required().label("image_model").titled("Image model", "model card"),
        Column::text("model_sha256").required(),
        // {"car": 0.12, ...}: shares 0..1, absent = 0.
        Column::json("class_fractions"),
        // Why occlusion_pct is NULL.
        Column::text("note"),
        // Where each class is (src/vision/class_map.rs), kept for the sensors [image]
        // class_maps names: the LiDAR camera method looks points up in it.
        Column::blob("class_map"),
        // Objects per group (the card's groups: OBJECT_GROUPS), counted from a detector's
        // boxes or an instance-mask model's masks above the card's score; NULL for a
        // semantic model, a group the card leaves out, or a tiled frame (objects_note says).
        Column::integer("vehicles").check("vehicles >= 0").label("vehicles").since(1).titled("Vehicles", "objects"),
        Column::integer("pedestrians")
            .check("pedestrians >= 0")
            .label("pedestrians")
            .since(1)
            .titled("Pedestrians", "objects"),
        Column::integer("cyclists").check("cyclists >= 0").label("cyclists").since(1).titled("Cyclists", "objects"),
        Column::integer("traffic_lights")
            .check("traffic_lights >= 0")
            .label("traffic_lights")
            .since(1)
            .titled("Traffic lights", "objects"),
        Column::integer("traffic_signs")
            .check("traffic_signs >= 0")
            .label("traffic_signs")
            .since(1)
            .titled("Traffic signs", "objects"),
        // Why object counts are NULL.
        Column::text("objects_note"),
    ],
    needs: &[],
    // Crowded: five pedestrians or more.
    measures: &[
        Measure::count("image_occlusion_frames", "occlusion_pct"),
        Measure::sum("image_occlusion_sum", "occlusion_pct"),
        Measure::count("image_heavy_occlusion_frames", "occlusion_pct").above(15.0),
        Measure::count("pedestrian_frames", "pedestrians"),
        Measure::sum("pedestrians_sum", "pedestrians"),
        Measure::count("crowded_frames", "pedestrians").above(4.5),
    ],
    indexes: &[
        // The crowded listings (docs/queries.sql: crowded_crossing_frames) page through these.
        Index::partial("image_crowded", "frame_id", "pedestrians >= 5"),
    ],
};

/// `[image]` in the configuration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImageConfig {
    /// A registered model's name (`drivemeta model list`). Unset: the only registered model.
    pub model: Option<String>,
    /// Or a model file and its card, used without registering (paths relative to the
    /// configuration file); checked at every run start.
    pub file: Option<PathBuf>,
    pub card: Option<PathBuf>,
    /// `cpu` or `cuda` (needs an onnxruntime build with CUDA).
    pub execution_provider: ExecutionProvider,
    /// Threads per inference. The default 1 with one session per worker uses every core
    /// and overlaps decoding with inference; raise it for GPU-less runs with few workers.
    pub intra_op_threads: usize,
    /// ONNX Runtime sessions, i.e. frames in inference at once (default: the CPU count;
    /// the run's `--workers` bounds how many are busy).
    pub sessions: Option<usize>,
    /// Frames per batch (a batch is one task on one worker).
    pub batch_size: usize,
    /// Model inputs stacked on the batch axis of one session call: whole frames (stretch,
    /// letterbox), or windows and tiles of frames (sliding, tiles). Above 1 the model needs
    /// a dynamic batch axis, and memory holds that many inputs' activations per session; it
    /// pays for some models and costs others (docs/image.md: measure with
    /// `bench/image.py --inputs-per-call N`).
    pub inputs_per_call: usize,
    /// A frame whose mean pixel value is above this is blank (Pit30M's white frames).
    pub blank_threshold: f64,
    /// Every camera frame must be this size (`[width, height]`); others fail.
    pub expected_size: Option<[u32; 2]>,
    /// Per-sensor sizes, overriding `expected_size`.
    pub sensors: BTreeMap<String, SensorImage>,
    /// Keep each frame's class map (where every class is) for the LiDAR stage's camera
    /// method: `true` for every camera, or a list of camera sensors. About 1 KB a frame
    /// for a detector, tens of KB for a segmentation model.
    pub class_maps: ClassMaps,
}

/// Which frames keep their class map: `class_maps = true | false | ["cam", ...]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ClassMaps {
    All(bool),
    Sensors(Vec<String>),
}

impl ClassMaps {
    pub fn keeps(&self, sensor: &str) -> bool {
        match self {
            ClassMaps::All(all) => *all,
            ClassMaps::Sensors(sensors) => sensors.iter().any(|s| s == sensor),
        }
    }

    fn is_off(&self) -> bool {
        matches!(self, ClassMaps::All(false)) || matches!(self, ClassMaps::Sensors(s) if s.is_empty())
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorImage {
    pub expected_size: Option<[u32; 2]>,
}

impl Default for ImageConfig {
    fn default() -> Self {
        ImageConfig {
            model: None,
            file: None,
            card: None,
            execution_provider: ExecutionProvider::Cpu,
            intra_op_threads: 1,
            sessions: None,
            batch_size: 4,
            inputs_per_call: 1,
            blank_threshold: 250.0,
            expected_size: None,
            sensors: BTreeMap::new(),
            class_maps: ClassMaps::All(false),
        }
    }
}

impl ImageConfig {
    pub fn is_configured(&self) -> bool {
        self.model.is_some() || self.file.is_some()
    }

    /// Relative model paths are relative to the configuration file's folder.
    pub fn resolve_paths(&mut self, base: &Path) {
        crate::setting::resolve_relative(base, [&mut self.file, &mut self.card]);
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.file.is_some() == self.card.is_some(),
            "image.file and image.card go together (a model file and its card)"
        );
        anyhow::ensure!(
            self.model.is_none() || self.file.is_none(),
            "set image.model (a registered model) or image.file + image.card, not both"
        );
        anyhow::ensure!(self.intra_op_threads > 0, "image.intra_op_threads must be at least 1");
        anyhow::ensure!(self.batch_size > 0, "image.batch_size must be at least 1");
        anyhow::ensure!(
            (1..=MAX_INPUTS_PER_CALL).contains(&self.inputs_per_call),
            "image.inputs_per_call must be within 1..={MAX_INPUTS_PER_CALL}"
        );
        anyhow::ensure!(self.sessions != Some(0), "image.sessions must be at least 1");
        anyhow::ensure!(
            self.blank_threshold.is_finite() && (0.0..=255.0).contains(&self.blank_threshold),
            "image.blank_threshold must be within 0..255"
        );
        Ok(())
    }

    fn expected_size(&self, sensor: &str) -> Option<[u32; 2]> {
        self.sensors.get(sensor).and_then(|s| s.expected_size).or(self.expected_size)
    }
}

/// The image model `[image]` names: `file` + `card`, a registered `model`, else the only
/// registered one; `None` when there is none to choose. The file is not opened here.
pub(crate) async fn configured_model(
    config: &ImageConfig,
    models: &dyn ModelRegistry,
) -> anyhow::Result<Option<RegisteredModel>> {
    Ok(match (&config.model, &config.file, &config.card) {
        (_, Some(file), Some(card)) => {
            let card = Card::from_file(card)?;
            let sha256 = file_sha256(file).with_context(|| format!("image.file {}", file.display()))?;
            Some(RegisteredModel {
                name: card.name().to_string(),
                path: file.clone(),
                sha256,
                card,
                added_at: String::new(),
            })
        }
        (Some(name), ..) => Some(models.model(name).await?.ok_or_else(|| {
            anyhow::anyhow!(
                "image.model = \"{name}\" is not registered in {} (`drivemeta model list` shows what is; \
                 `drivemeta model add FILE --card CARD` registers one)",
                models.location()
            )
        })?),
        _ => {
            let mut registered = models.models().await?;
            if registered.len() == 1 { registered.pop() } else { None }
        }
    })
}

/// What an image stage without a model needs.
pub const NOT_CONFIGURED: &str = "it has no model: register one with `drivemeta model add FILE --card CARD` (and \
     name it in the config's [image] model = \"NAME\" when several are registered), or set [image] file and card";

pub struct ImageStage {
    config: ImageConfig,
    limits: InputLimits,
    /// `None`: no model registered or configured; the stage can report status, not run.
    registered: Option<RegisteredModel>,
    loaded: OnceLock<Arc<LoadedModel>>,
}

impl ImageStage {
    /// Looks up the model (`image.model`, else the only registered one). The model file is
    /// opened and checked by [`Stage::prepare`], before any frame is touched.
    pub async fn new(
        config: &ImageConfig,
        limits: &InputLimits,
        models: &dyn ModelRegistry,
    ) -> anyhow::Result<ImageStage> {
        config.validate()?;
        let registered = configured_model(config, models).await?;
        Ok(ImageStage { config: config.clone(), limits: *limits, registered, loaded: OnceLock::new() })
    }

    fn model(&self) -> Result<&Arc<LoadedModel>, BatchError> {
        self.loaded
            .get()
            .ok_or_else(|| BatchError::Stop("the image stage's model was not loaded (prepare not called)".into()))
    }
}

thread_local! {
    /// The resizer keeps scratch buffers between frames of one worker thread.
    static RESIZER: RefCell<fir::Resizer> = RefCell::new(fir::Resizer::new());
    /// So does the decoder's pixel buffer (see `decode::decode_into`).
    static PIXELS: RefCell<Vec<u8>> = const { RefCell::new(Vec::new()) };
}

/// A batch's outcomes. Frames are read and decoded one at a time, as the model asks for
/// its next input; those it need not see (unreadable, wrongly sized, blank) are done at
/// once, and decoded pixel buffers go back to the worker for the next frame.
fn annotate_batch(
    frames: &[Frame],
    model: &LoadedModel,
    config: &ImageConfig,
    limits: &InputLimits,
) -> Vec<FrameOutcome> {
    let outcomes: RefCell<Vec<Option<FrameOutcome>>> = RefCell::new(frames.iter().map(|_| None).collect());
    let jobs = frames.iter().enumerate().filter_map(|(index, frame)| {
        let buffer = PIXELS.with(|b| std::mem::take(&mut *b.borrow_mut()));
        match catch_frame_panic(frame, || prepare(frame, config, limits, buffer)) {
            Ok(Prepared::Segment { image, mean }) => {
                let keep_map = config.class_maps.keeps(&frame.sensor);
                let tag = SegmentTag { index, mean, size: (image.width, image.height) };
                Some(FrameJob { frame: image, keep_map, tag })
            }
            Ok(Prepared::Done { outcome, buffer }) => {
                PIXELS.with(|b| *b.borrow_mut() = buffer);
                outcomes.borrow_mut()[index] = Some(outcome.into_outcome(frame.frame_id, model));
                None
            }
            Err(panicked) => {
                outcomes.borrow_mut()[index] = Some(panicked);
                None
            }
        }
    });
    let recycle = |image: RgbFrame| PIXELS.with(|b| *b.borrow_mut() = image.into_pixels());
    let done = |tag: SegmentTag, result: Result<Segmentation, InferenceError>| {
        let index = tag.index;
        outcomes.borrow_mut()[index] = Some(measured(&frames[index], model, tag, result));
    };
    // The model's code runs for several frames at once: a panic there fails those whose
    // outcome is not known yet, each with the message.
    let batch = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        RESIZER.with(|resizer| model.segment_frames(jobs, &mut resizer.borrow_mut(), recycle, done))
    }));
    if let Ok(calls) = &batch {
        tracing::debug!(
            frames = frames.len(),
            session_calls = calls.calls,
            inputs = calls.inputs,
            "image batch inferred"
        );
    }
    let panic = batch.err();
    let outcomes = outcomes.into_inner();
    outcomes
        .into_iter()
        .zip(frames)
        .map(|(outcome, frame)| {
            outcome.unwrap_or_else(|| {
                let message = panic.as_deref().map_or_else(|| "no result".to_string(), crate::contract::panic_message);
                frame_panicked(frame, &message)
            })
        })
        .collect()
}

/// A decoded frame's place in its batch and what its row needs besides the model's answer.
struct SegmentTag {
    index: usize,
    mean: f64,
    size: (u32, u32),
}

/// A frame read and checked: for the model, or done without it.
enum Prepared {
    Segment { image: RgbFrame, mean: f64 },
    Done { outcome: Unmeasured, buffer: Vec<u8> },
}

/// Why a frame is done without the model.
enum Unmeasured {
    Failed { error: String, retryable: bool },
    Blank { mean: f64, size: (u32, u32), note: String },
}

impl Unmeasured {
    fn into_outcome(self, frame_id: i64, model: &LoadedModel) -> FrameOutcome {
        match self {
            Unmeasured::Failed { error, retryable } => FrameOutcome::Failed { frame_id, error, retryable },
            Unmeasured::Blank { mean, size, note } => {
                FrameOutcome::Done { frame_id, values: row(model, size, mean, None, Some(note)) }
            }
        }
    }
}

/// Reads, decodes and checks one frame (`buffer`: the worker's pixel buffer to decode into).
fn prepare(frame: &Frame, config: &ImageConfig, limits: &InputLimits, buffer: Vec<u8>) -> Prepared {
    let failed = |error: String, retryable: bool, buffer: Vec<u8>| Prepared::Done {
        outcome: Unmeasured::Failed { error, retryable },
        buffer,
    };
    let Some(path) = frame.path.as_deref() else {
        return failed("the frame has no file (manifest `path` is empty)".into(), false, buffer);
    };
    // A missing file may be a sync still in progress: later runs try again. A directory, a
    // FIFO or a file over the limit: for good.
    let bytes = match read_regular_file(Path::new(path), limits.max_file_bytes) {
        Ok(bytes) => bytes,
        Err(e) => return failed(e.message, e.retryable, buffer),
    };
    let image = match decode::decode_into(&bytes, buffer, limits.max_pixels) {
        Ok(image) => image,
        Err(e) => return failed(format!("{path}: {e}"), false, Vec::new()),
    };
    if let Some([width, height]) = config.expected_size(&frame.sensor)
        && (image.width, image.height) != (width, height)
    {
        let error = format!(
            "{path}: the image is {}x{}, sensor {} frames must be {width}x{height} (image.expected_size)",
            image.width, image.height, frame.sensor
        );
        return failed(error, false, image.into_pixels());
    }
    let mean = image.mean_value();
    if mean > config.blank_threshold {
        let note = format!("blank frame: mean pixel value {mean:.1} > {}", config.blank_threshold);
        let outcome = Unmeasured::Blank { mean, size: (image.width, image.height), note };
        return Prepared::Done { outcome, buffer: image.into_pixels() };
    }
    Prepared::Segment { image, mean }
}

/// The row of a frame the model ran on, or why there is none.
fn measured(
    frame: &Frame,
    model: &LoadedModel,
    tag: SegmentTag,
    result: Result<Segmentation, InferenceError>,
) -> FrameOutcome {
    let frame_id = frame.frame_id;
    match result {
        Ok(segmentation) => {
            FrameOutcome::Done { frame_id, values: row(model, tag.size, tag.mean, Some(&segmentation), None) }
        }
        Err(e) => FrameOutcome::Failed {
            frame_id,
            error: format!("{}: model {}: {e}", frame.path.as_deref().unwrap_or("(no file)"), model.card.name()),
            retryable: false,
        },
    }
}

// The image table's columns, by name.
const OCCLUSION: ColumnRef = IMAGE_TABLE.column("occlusion_pct");
const CONSTRUCTION: ColumnRef = IMAGE_TABLE.column("construction_pct");
const CONSTRUCTION_NOTE: ColumnRef = IMAGE_TABLE.column("construction_note");
const BLANK: ColumnRef = IMAGE_TABLE.column("blank");
const MEAN_VALUE: ColumnRef = IMAGE_TABLE.column("mean_value");
const WIDTH: ColumnRef = IMAGE_TABLE.column("width");
const HEIGHT: ColumnRef = IMAGE_TABLE.column("height");
const MODEL: ColumnRef = IMAGE_TABLE.column("model");
const MODEL_SHA256: ColumnRef = IMAGE_TABLE.column("model_sha256");
const CLASS_FRACTIONS: ColumnRef = IMAGE_TABLE.column("class_fractions");
const NOTE: ColumnRef = IMAGE_TABLE.column("note");
const CLASS_MAP: ColumnRef = IMAGE_TABLE.column("class_map");
/// The object counts, in [`OBJECT_GROUPS`] order.
const OBJECT_COUNTS: [ColumnRef; 5] = [
    IMAGE_TABLE.column("vehicles"),
    IMAGE_TABLE.column("pedestrians"),
    IMAGE_TABLE.column("cyclists"),
    IMAGE_TABLE.column("traffic_lights"),
    IMAGE_TABLE.column("traffic_signs"),
];
const OBJECTS_NOTE: ColumnRef = IMAGE_TABLE.column("objects_note");

/// The object counts of a frame, in [`OBJECT_GROUPS`] order, and why any is NULL.
fn object_counts(card: &Card, segmentation: Option<&Segmentation>) -> ([Value; 5], Value) {
    let Some(segmentation) = segmentation else {
        return (std::array::from_fn(|_| Value::Null), Value::Text("blank frame".into()));
    };
    if !card.separates_objects() {
        let note = format!("model {} is a semantic segmentation: it does not separate objects", card.name());
        return (std::array::from_fn(|_| Value::Null), Value::Text(note.into()));
    }
    let Some(objects) = &segmentation.objects else {
        let note = "the frame ran as several tiles: an object across two would count twice";
        return (std::array::from_fn(|_| Value::Null), Value::Text(note.into()));
    };
    let mut counts = [0_i64; 5];
    for (class, n) in objects {
        if let Some(Some(g)) = card.object_group.get(*class as usize) {
            counts[*g] += i64::from(*n);
        }
    }
    let missing: Vec<&str> = (0..5).filter(|&g| !card.counts_group(g)).map(|g| OBJECT_GROUPS[g]).collect();
    let values = std::array::from_fn(|g| if card.counts_group(g) { Value::Integer(counts[g]) } else { Value::Null });
    let note = if missing.is_empty() {
        Value::Null
    } else {
        Value::Text(format!("model {} counts no {}", card.name(), missing.join(", ")).into())
    };
    (values, note)
}

/// The table row: measured (`segmentation`) or blank (`note`).
fn row(
    model: &LoadedModel,
    (width, height): (u32, u32),
    mean: f64,
    segmentation: Option<&Segmentation>,
    note: Option<String>,
) -> Vec<Value> {
    let card = &model.card;
    let shares = segmentation.map(|s| &s.shares);
    let pct = |share: f64| Value::Real((share * 100.0).clamp(0.0, 100.0));
    let (occlusion, construction, construction_note, fractions) = match shares {
        Some(shares) => {
            let occlusion = pct(shares.group_share(|c| card.dynamic.get(c as usize).copied().unwrap_or(false)));
            let (construction, construction_note) = if card.has_construction() {
                (pct(shares.group_share(|c| card.construction.get(c as usize).copied().unwrap_or(false))), Value::Null)
            } else {
                (Value::Null, Value::Text(format!("model {} has no construction classes", card.name()).into()))
            };
            let fractions: serde_json::Map<String, serde_json::Value> = shares
                .0
                .iter()
                .map(|(class, share)| (card.class_key(*class as usize), serde_json::json!(share)))
                .collect();
            (
                occlusion,
                construction,
                construction_note,
                Value::Text(serde_json::Value::Object(fractions).to_string().into()),
            )
        }
        None => (Value::Null, Value::Null, Value::Text("blank frame".into()), Value::Null),
    };
    let (objects, objects_note) = object_counts(card, segmentation);
    // Kept where the image stage keeps class maps (the LiDAR camera method reads them).
    let class_map = segmentation.and_then(|s| s.class_map.as_ref());
    let mut row = IMAGE_TABLE.row();
    row.set(OCCLUSION, occlusion)
        .set(CONSTRUCTION, construction)
        .set(CONSTRUCTION_NOTE, construction_note)
        .set(BLANK, Value::Integer(i64::from(shares.is_none())))
        .set(MEAN_VALUE, Value::Real((mean * 1000.0).round() / 1000.0))
        .set(WIDTH, Value::Integer(i64::from(width)))
        .set(HEIGHT, Value::Integer(i64::from(height)))
        .set(MODEL, Value::Text(card.name().into()))
        .set(MODEL_SHA256, Value::Text(model.sha256.as_str().into()))
        .set(CLASS_FRACTIONS, fractions)
        .set(NOTE, note.map_or(Value::Null, |note| Value::Text(note.into())))
        .set(CLASS_MAP, class_map.map_or(Value::Null, |map| Value::Blob(map.to_bytes().into())))
        .set(OBJECTS_NOTE, objects_note);
    for (column, count) in OBJECT_COUNTS.into_iter().zip(objects) {
        row.set(column, count);
    }
    row.finish()
}

#[async_trait::async_trait]
impl Stage for ImageStage {
    fn table(&self) -> &'static StageTable {
        &IMAGE_TABLE
    }

    fn version(&self) -> u32 {
        IMAGE_STAGE_VERSION
    }

    fn kinds(&self) -> &'static [FrameKind] {
        &[FrameKind::Image]
    }

    fn batch_size(&self) -> Option<usize> {
        Some(self.config.batch_size)
    }

    fn params(&self) -> serde_json::Value {
        let model = self
            .registered
            .as_ref()
            .map(|m| serde_json::json!({ "name": m.name, "sha256": m.sha256, "card": m.card.to_json() }));
        let sizes: BTreeMap<&String, [u32; 2]> =
            self.config.sensors.iter().filter_map(|(name, s)| s.expected_size.map(|size| (name, size))).collect();
        let mut params = serde_json::json!({
            "model": model,
            "blank_threshold": self.config.blank_threshold,
            "expected_size": self.config.expected_size,
            "sensor_sizes": sizes,
        });
        // Only when on, so that catalogues annotated before class maps existed stay up to date.
        if !self.config.class_maps.is_off() {
            params["class_maps"] = crate::json::to_value(&self.config.class_maps);
        }
        params
    }

    fn not_configured(&self) -> Option<String> {
        self.registered.is_none().then(|| NOT_CONFIGURED.to_string())
    }

    async fn prepare(&self) -> anyhow::Result<()> {
        let Some(registered) = self.registered.clone() else {
            return Err(crate::stage::NotConfigured { stage: "image", what: NOT_CONFIGURED.into() }.into());
        };
        let options =
            SessionOptions { provider: self.config.execution_provider, intra_op_threads: self.config.intra_op_threads };
        let sessions = default_sessions(self.config.sessions);
        let per_call = self.config.inputs_per_call;
        // A call stacks inputs of one batch's frames only: with one input per frame, more
        // per call than frames per batch is never reached.
        let one_input_per_frame =
            matches!(registered.card.card.input.resize, ResizePolicy::Stretch | ResizePolicy::Letterbox);
        if one_input_per_frame && per_call > self.config.batch_size {
            tracing::warn!(
                "image.inputs_per_call = {per_call} stacks at most image.batch_size = {} frames of this model per call; \
                 raise image.batch_size to stack more",
                self.config.batch_size
            );
        }
        let loaded = tokio::task::spawn_blocking(move || {
            LoadedModel::open(&registered.path, registered.card, Some(&registered.sha256), options, sessions, per_call)
        })
        .await??;
        tracing::info!(
            model = loaded.card.name(),
            path = %loaded.path.display(),
            sessions = loaded.sessions(),
            inputs_per_call = per_call,
            "image model ready"
        );
        let _ = self.loaded.set(Arc::new(loaded));
        Ok(())
    }

    async fn process(&self, frames: Arc<[Frame]>) -> Result<Vec<FrameOutcome>, BatchError> {
        let model = Arc::clone(self.model()?);
        let (config, limits) = (self.config.clone(), self.limits);
        tokio::task::spawn_blocking(move || annotate_batch(&frames, &model, &config, &limits))
            .await
            .map_err(|e| BatchError::Fail(format!("the image worker failed: {e}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_object_counts_are_the_cards_groups_in_order() {
        let columns: Vec<&str> = OBJECT_COUNTS.iter().map(|c| c.column().name).collect();
        assert_eq!(columns, OBJECT_GROUPS);
    }
}
