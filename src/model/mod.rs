//! Models are data: an ONNX file plus a [card](card) saying how to feed it and read it.
//!
//! [`LoadedModel`] is a checked model ready for frames: its card, its file's sha256 (recorded
//! with every result), and a pool of ONNX Runtime sessions, one per worker thread, so that
//! several frames are decoded and inferred at once without sharing a session (`ort` runs
//! take `&mut Session`). [`LoadedModel::class_shares`] turns one decoded frame into per-class
//! pixel shares; everything after the model's raw outputs is the pure code in
//! [`vision`](crate::vision).

pub mod card;
pub mod runtime;

use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::{Condvar, Mutex};

use fast_image_resize as fir;
use ort::session::{Session, SessionOutputs};
use ort::value::{DynValue, TensorElementType, TensorRef};
use sha2::{Digest, Sha256};

pub use card::{Card, CardError, ModelCard};
pub use runtime::{ExecutionProvider, ModelError, SessionOptions};

use crate::model::card::{BoxFormat, OutputSpec, ResizePolicy};
use crate::vision::coverage::{self, Coverage, NO_CLASS, PixelBox};
use crate::vision::logit_grid::LogitGrid;
use crate::vision::preprocess::{self, InputTensor, Tile};
use crate::vision::{ClassMap, ClassShares, RgbFrame};

/// The sha256 of a file, as lowercase hex.
/// The file's sha256; when `expected` is given and differs, the error `changed(sha256,
/// expected)` describes.
pub(crate) fn verified_sha256(
    path: &Path,
    expected: Option<&str>,
    changed: impl FnOnce(&str, &str) -> String,
) -> Result<String, ModelError> {
    let sha256 =
        file_sha256(path).map_err(|e| ModelError::Load { path: path.display().to_string(), reason: e.to_string() })?;
    match expected {
        Some(expected) if expected != sha256 => Err(ModelError::Other(changed(&sha256, expected))),
        _ => Ok(sha256),
    }
}

/// The number of sessions a model stage opens when its configuration does not say: one per
/// CPU.
pub fn default_sessions(configured: Option<usize>) -> usize {
    configured.unwrap_or_else(|| std::thread::available_parallelism().map_or(2, usize::from))
}

pub fn file_sha256(path: &Path) -> std::io::Result<String> {
    let mut file = std::fs::File::open(path)?;
    let mut hasher = Sha256::new();
    let mut buffer = vec![0_u8; 1 << 20];
    loop {
        let read = file.read(&mut buffer)?;
        if read == 0 {
            break;
        }
        hasher.update(&buffer[..read]);
    }
    Ok(hasher.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// A model checked against its card, with sessions for the workers.
pub struct LoadedModel {
    pub card: Card,
    pub path: PathBuf,
    pub sha256: String,
    pool: SessionPool,
}

impl std::fmt::Debug for LoadedModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LoadedModel").field("card", &self.card.name()).field("path", &self.path).finish()
    }
}

impl LoadedModel {
    /// Opens `path`, checks it against `card` (declared inputs and outputs, then one run on
    /// a grey frame whose outputs must have the shapes the card implies), and keeps the
    /// session. `expected_sha256`: the file must still be the one registered.
    pub fn open(
        path: &Path,
        card: Card,
        expected_sha256: Option<&str>,
        options: SessionOptions,
        sessions: usize,
    ) -> Result<LoadedModel, ModelError> {
        let sha256 = verified_sha256(path, expected_sha256, |sha256, expected| {
            format!(
                "{}: the file changed since it was registered (sha256 {sha256}, registered {expected}); \
                 register it again with `drivemeta model add {} --card CARD`",
                path.display(),
                path.display()
            )
        })?;
        let mut first = runtime::open_session(path, options)?;
        let label = format!("{} ({})", card.name(), path.display());
        runtime::check_signature(&first, &card, &label)?;
        // A dry run catches what declared shapes leave open (dynamic class counts, ranks).
        let input = &card.card.input;
        let probe = RgbFrame::filled(input.width, input.height, [128, 128, 128]);
        let tile = preprocess::plan_tiles(probe.width, probe.height, input)[0];
        let tensor = preprocess::fill_input(&probe, &tile, input, &mut fir::Resizer::new());
        let dry_run = |session: &mut Session| {
            run_tile(&card, session, &tensor, &tile, &mut Coverage::new(probe.width, probe.height))
        };
        dry_run(&mut first).map_err(|problem| ModelError::Mismatch {
            model: label,
            problems: vec![format!("on a test frame: {problem}")],
        })?;
        let pool = SessionPool::filled(first, path, options, sessions, dry_run)?;
        Ok(LoadedModel { card, path: path.to_path_buf(), sha256, pool })
    }

    /// How many sessions the pool holds (frames in inference at once).
    pub fn sessions(&self) -> usize {
        self.pool.state.lock().expect("pool lock").len()
    }

    /// The model inputs of a frame: one tensor per tile.
    pub fn inputs(&self, frame: &RgbFrame, resizer: &mut fir::Resizer) -> Vec<(Tile, InputTensor)> {
        self.tile_inputs(frame, resizer).collect()
    }

    /// The same, each tile's tensor made when the iterator reaches it.
    fn tile_inputs<'a>(
        &'a self,
        frame: &'a RgbFrame,
        resizer: &'a mut fir::Resizer,
    ) -> impl Iterator<Item = (Tile, InputTensor)> + 'a {
        let input = &self.card.card.input;
        preprocess::plan_tiles(frame.width, frame.height, input)
            .into_iter()
            .map(move |tile| (tile, preprocess::fill_input(frame, &tile, input, resizer)))
    }

    /// Runs prepared inputs of a frame of `width` x `height` on a pooled session (blocking).
    pub fn infer(&self, width: u32, height: u32, inputs: &[(Tile, InputTensor)]) -> Result<ClassShares, String> {
        Ok(self.infer_into(Coverage::new(width, height), inputs.iter().map(|(tile, tensor)| (*tile, tensor)))?.0)
    }

    /// Runs the inputs one after the other as the iterator yields them, so a lazy iterator
    /// keeps one tile's tensor in memory at a time.
    fn infer_into<T: std::borrow::Borrow<InputTensor>>(
        &self,
        mut coverage: Coverage,
        inputs: impl IntoIterator<Item = (Tile, T)>,
    ) -> Result<(ClassShares, Option<ClassMap>), String> {
        let mut session = self.pool.take();
        if self.card.card.input.resize == ResizePolicy::Sliding {
            let (width, height) = coverage.frame_size();
            let mut grid: Option<LogitGrid> = None;
            for (tile, tensor) in inputs {
                let outputs = run_raw(&self.card, session.session(), tensor.borrow())?;
                add_window_logits(&self.card, &outputs, &tile, (width, height), &mut grid)?;
            }
            if let Some(grid) = grid {
                let (labels, w, h, tile, extent) = grid.finish(width, height);
                coverage.add_label_map(&tile, &labels, w, h, extent);
            }
        } else {
            for (tile, tensor) in inputs {
                run_tile(&self.card, session.session(), tensor.borrow(), &tile, &mut coverage)?;
            }
        }
        Ok(coverage.finish_with_map())
    }

    /// The frame's pixel shares by class (blocking: call from a worker thread).
    pub fn class_shares(&self, frame: &RgbFrame, resizer: &mut fir::Resizer) -> Result<ClassShares, String> {
        Ok(self.segment(frame, resizer, false)?.0)
    }

    /// The frame's pixel shares by class, and with `keep_map` where each class is (blocking).
    pub fn segment(
        &self,
        frame: &RgbFrame,
        resizer: &mut fir::Resizer,
        keep_map: bool,
    ) -> Result<(ClassShares, Option<ClassMap>), String> {
        // Each tile's tensor is made just before its run, not all up front: a 1920x1200 frame
        // under sliding 1024x640 windows has nine, 7.9 MB each as float32.
        let inputs = self.tile_inputs(frame, resizer);
        let coverage = if keep_map {
            Coverage::keeping_class_map(frame.width, frame.height)
        } else {
            Coverage::new(frame.width, frame.height)
        };
        self.infer_into(coverage, inputs)
    }
}

/// Runs one tile and adds what the outputs cover.
pub fn run_tile(
    card: &Card,
    session: &mut Session,
    tensor: &InputTensor,
    tile: &Tile,
    coverage: &mut Coverage,
) -> Result<(), String> {
    let outputs = run_raw(card, session, tensor)?;
    interpret(card, &outputs, tile, coverage)
}

/// One bare inference (what `drivemeta model bench` times without the counting).
pub fn run_raw<'s>(card: &Card, session: &'s mut Session, tensor: &InputTensor) -> Result<SessionOutputs<'s>, String> {
    let name = card.card.input.name.as_str();
    match tensor {
        InputTensor::Uint8 { shape, data } => {
            let value = TensorRef::from_array_view((*shape, data.as_slice())).map_err(|e| e.to_string())?;
            session.run(ort::inputs![name => value])
        }
        InputTensor::Float32 { shape, data } => {
            let value = TensorRef::from_array_view((*shape, data.as_slice())).map_err(|e| e.to_string())?;
            session.run(ort::inputs![name => value])
        }
    }
    .map_err(|e| format!("inference failed: {e}"))
}

/// Adds one sliding window's logits to the frame's grid, made at the first window once the
/// model's output stride is known (the input's width over the logits' width).
fn add_window_logits(
    card: &Card,
    outputs: &SessionOutputs<'_>,
    tile: &Tile,
    (frame_w, frame_h): (u32, u32),
    grid: &mut Option<LogitGrid>,
) -> Result<(), String> {
    let OutputSpec::Logits { name } = &card.card.output else {
        return Err("resize = \"sliding\" needs logits outputs".into());
    };
    let (logits, classes, h, w) = logits_of(card, outputs, name)?;
    let input = &card.card.input;
    let stride = input.width as usize / w.max(1);
    if w == 0 || h == 0 || stride * w != input.width as usize || stride * h != input.height as usize {
        return Err(format!(
            "output '{name}' is {w}x{h} for a {}x{} input: sliding windows need a whole output stride",
            input.width, input.height
        ));
    }
    if grid.is_none() {
        *grid = Some(LogitGrid::new(frame_w, frame_h, stride as u32, classes, input.max_logits_bytes())?);
    }
    grid.as_mut().expect("just made").add_window(tile, logits, h, w)
}

/// A logits output `[1, C, h, w]` whose class count is the card's: (values, C, h, w).
fn logits_of<'o>(
    card: &Card,
    outputs: &'o SessionOutputs<'_>,
    name: &str,
) -> Result<(&'o [f32], usize, usize, usize), String> {
    let output = outputs.get(name).ok_or_else(|| format!("the model gave no output '{name}'"))?;
    let (shape, logits) = output.try_extract_tensor::<f32>().map_err(|e| format!("output '{name}': {e}"))?;
    let dims = batch_of_one(name, shape, 4)?;
    let (classes, h, w) = (dims[1], dims[2], dims[3]);
    if classes != card.class_count() {
        return Err(format!("output '{name}' has {classes} classes, the card lists {}", card.class_count()));
    }
    Ok((logits, classes, h, w))
}

/// Reads the outputs of one run into the frame's coverage.
fn interpret(card: &Card, outputs: &SessionOutputs<'_>, tile: &Tile, coverage: &mut Coverage) -> Result<(), String> {
    let input = (card.card.input.width, card.card.input.height);
    let get = |name: &str| outputs.get(name).ok_or_else(|| format!("the model gave no output '{name}'"));
    match &card.card.output {
        OutputSpec::Logits { name } => {
            let (logits, classes, h, w) = logits_of(card, outputs, name)?;
            let labels = coverage::argmax_logits(logits, classes, h, w)?;
            coverage.add_label_map(tile, &labels, w, h, input);
        }
        OutputSpec::Labels { name } => {
            let (shape, ids) = integers(get(name)?, name)?;
            let dims = batch_of_one(name, &shape, shape.len())?;
            let (h, w) = match dims.as_slice() {
                [1, h, w] | [1, 1, h, w] => (*h, *w),
                _ => return Err(format!("output '{name}' has shape {shape:?}, expected [1, h, w]")),
            };
            let labels: Vec<u32> = ids.iter().map(|&id| u32::try_from(id).unwrap_or(NO_CLASS)).collect();
            coverage.add_label_map(tile, &labels, w, h, input);
        }
        OutputSpec::Boxes { boxes, scores, classes, count, format, min_score } => {
            let (box_shape, box_values) =
                get(boxes)?.try_extract_tensor::<f32>().map_err(|e| format!("output '{boxes}': {e}"))?;
            let dims = batch_of_one(boxes, box_shape, 3)?;
            let k = dims[1];
            if dims[2] != 4 {
                return Err(format!("output '{boxes}' has shape {dims:?}, expected [1, K, 4]"));
            }
            let (_, score_values) = numbers(get(scores)?, scores)?;
            let (_, class_values) = numbers(get(classes)?, classes)?;
            if score_values.len() != k || class_values.len() != k {
                return Err(format!("{k} boxes but {} scores and {} classes", score_values.len(), class_values.len()));
            }
            let valid = match count {
                Some(count) => {
                    let (_, n) = numbers(get(count)?, count)?;
                    let n = n.first().copied().unwrap_or(0.0);
                    if !(n.is_finite() && n >= 0.0) {
                        return Err(format!("output '{count}' is {n}"));
                    }
                    (n as usize).min(k)
                }
                None => k,
            };
            let (in_w, in_h) = (f64::from(input.0), f64::from(input.1));
            let mut found = Vec::new();
            for i in 0..valid {
                let score = score_values[i] as f32;
                if score.is_nan() {
                    return Err("the model produced a NaN score".into());
                }
                if score < *min_score {
                    continue;
                }
                let v: Vec<f64> = box_values[i * 4..i * 4 + 4].iter().map(|&x| f64::from(x)).collect();
                if v.iter().any(|x| !x.is_finite()) {
                    return Err("the model produced a non-finite box".into());
                }
                let (x0, y0, x1, y1) = match format {
                    BoxFormat::YxyxNormalized => (v[1] * in_w, v[0] * in_h, v[3] * in_w, v[2] * in_h),
                    BoxFormat::XyxyNormalized => (v[0] * in_w, v[1] * in_h, v[2] * in_w, v[3] * in_h),
                    BoxFormat::XyxyPixels => (v[0], v[1], v[2], v[3]),
                };
                found.push(PixelBox { x0, y0, x1, y1, score, class: class_id(class_values[i])? });
            }
            coverage.add_boxes(tile, found);
        }
        OutputSpec::Masks { masks, scores, classes, min_score, threshold } => {
            let (mask_shape, mask_values) =
                get(masks)?.try_extract_tensor::<f32>().map_err(|e| format!("output '{masks}': {e}"))?;
            let dims: Vec<usize> = mask_shape.iter().map(|&d| d.max(0) as usize).collect();
            let (k, h, w) = match dims.as_slice() {
                [k, 1, h, w] | [1, k, h, w] | [k, h, w] => (*k, *h, *w),
                _ => return Err(format!("output '{masks}' has shape {dims:?}, expected [K, 1, h, w]")),
            };
            let (_, score_values) = numbers(get(scores)?, scores)?;
            let (_, class_values) = numbers(get(classes)?, classes)?;
            if score_values.len() != k || class_values.len() != k {
                return Err(format!("{k} masks but {} scores and {} classes", score_values.len(), class_values.len()));
            }
            let mut kept_masks = Vec::new();
            let mut instances = Vec::new();
            for i in 0..k {
                let score = score_values[i] as f32;
                if score.is_nan() {
                    return Err("the model produced a NaN score".into());
                }
                if score >= *min_score {
                    instances.push((class_id(class_values[i])?, score));
                    kept_masks.extend_from_slice(&mask_values[i * h * w..(i + 1) * h * w]);
                }
            }
            let labels = coverage::label_masks(&kept_masks, &instances, h, w, *threshold)?;
            coverage.add_label_map(tile, &labels, w, h, input);
        }
    }
    Ok(())
}

fn class_id(value: f64) -> Result<u32, String> {
    if value.is_finite() && value >= 0.0 && value < f64::from(u32::MAX) {
        Ok(value.round() as u32)
    } else {
        Err(format!("the model produced the class id {value}"))
    }
}

/// The dimensions of an output that must have `rank` dimensions and a batch of one.
pub(crate) fn batch_of_one(name: &str, shape: &[i64], rank: usize) -> Result<Vec<usize>, String> {
    if shape.len() != rank || shape.first() != Some(&1) {
        return Err(format!("output '{name}' has shape {shape:?}, expected rank {rank} with a batch of 1"));
    }
    Ok(shape.iter().map(|&d| d.max(0) as usize).collect())
}

/// Any integer tensor as i64 values.
pub(crate) fn integers(value: &DynValue, name: &str) -> Result<(Vec<i64>, Vec<i64>), String> {
    let ty = value.dtype().tensor_type();
    let err = |e: ort::Error| format!("output '{name}': {e}");
    macro_rules! read {
        ($t:ty) => {{
            let (shape, data) = value.try_extract_tensor::<$t>().map_err(err)?;
            (shape.to_vec(), data.iter().map(|&v| v as i64).collect())
        }};
    }
    Ok(match ty {
        Some(TensorElementType::Int64) => read!(i64),
        Some(TensorElementType::Int32) => read!(i32),
        Some(TensorElementType::Int16) => read!(i16),
        Some(TensorElementType::Int8) => read!(i8),
        Some(TensorElementType::Uint8) => read!(u8),
        Some(TensorElementType::Uint16) => read!(u16),
        Some(TensorElementType::Uint32) => read!(u32),
        other => return Err(format!("output '{name}' is {other:?}, expected integer class ids")),
    })
}

/// Any numeric tensor as f64 values (small outputs: scores, classes, counts).
fn numbers(value: &DynValue, name: &str) -> Result<(Vec<i64>, Vec<f64>), String> {
    match value.dtype().tensor_type() {
        Some(TensorElementType::Float32) => {
            let (shape, data) = value.try_extract_tensor::<f32>().map_err(|e| format!("output '{name}': {e}"))?;
            Ok((shape.to_vec(), data.iter().map(|&v| f64::from(v)).collect()))
        }
        Some(TensorElementType::Float64) => {
            let (shape, data) = value.try_extract_tensor::<f64>().map_err(|e| format!("output '{name}': {e}"))?;
            Ok((shape.to_vec(), data.to_vec()))
        }
        _ => integers(value, name).map(|(shape, data)| (shape, data.into_iter().map(|v| v as f64).collect())),
    }
}

/// Sessions for worker threads, taken one at a time.
pub(crate) struct SessionPool {
    state: Mutex<Vec<Session>>,
    freed: Condvar,
}

/// A session on loan; it goes back to the pool when dropped.
pub(crate) struct PooledSession<'a> {
    pool: &'a SessionPool,
    session: Option<Session>,
}

impl PooledSession<'_> {
    pub(crate) fn session(&mut self) -> &mut Session {
        self.session.as_mut().expect("present until dropped")
    }
}

impl Drop for PooledSession<'_> {
    fn drop(&mut self) {
        if let Some(session) = self.session.take() {
            self.pool.state.lock().expect("pool lock").push(session);
            self.pool.freed.notify_one();
        }
    }
}

impl SessionPool {
    /// `first` (the checked session) and `sessions - 1` more of the same file. Opening a
    /// session can take seconds (graph partitioning), and so can its first run (ONNX Runtime
    /// sizes its buffers then; CUDA picks its kernels): the others open and make their first
    /// run (`warm_up`, the dry run `first` made) at once, in parallel, so that no worker
    /// waits for either mid-run, and a session that cannot run fails before any frame.
    pub(crate) fn filled(
        first: Session,
        path: &Path,
        options: SessionOptions,
        sessions: usize,
        warm_up: impl Fn(&mut Session) -> Result<(), String> + Sync,
    ) -> Result<SessionPool, ModelError> {
        let mut idle = vec![first];
        let open = || {
            let mut session = runtime::open_session(path, options)?;
            warm_up(&mut session).map_err(|problem| {
                ModelError::Other(format!("{}: another session's first run failed: {problem}", path.display()))
            })?;
            Ok(session)
        };
        let others: Vec<Result<Session, ModelError>> = std::thread::scope(|scope| {
            let handles: Vec<_> = (1..sessions.max(1)).map(|_| scope.spawn(open)).collect();
            handles.into_iter().map(|h| h.join().expect("session thread")).collect()
        });
        for session in others {
            idle.push(session?);
        }
        Ok(SessionPool { state: Mutex::new(idle), freed: Condvar::new() })
    }

    pub(crate) fn take(&self) -> PooledSession<'_> {
        let mut idle = self.state.lock().expect("pool lock");
        loop {
            if let Some(session) = idle.pop() {
                return PooledSession { pool: self, session: Some(session) };
            }
            idle = self.freed.wait(idle).expect("pool lock");
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicUsize, Ordering};

    use super::*;

    fn fixture(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/models").join(name)
    }

    #[test]
    fn every_pooled_session_makes_its_first_run_before_the_pool_is_ready() {
        let path = fixture("palette_labels_any_size.onnx");
        let options = SessionOptions::default();
        let runs = AtomicUsize::new(0);
        let first = runtime::open_session(&path, options).unwrap();
        let pool = SessionPool::filled(first, &path, options, 3, |_| {
            runs.fetch_add(1, Ordering::SeqCst);
            Ok(())
        })
        .unwrap();
        // The first session made its dry run before; the two others make theirs here.
        assert_eq!(runs.load(Ordering::SeqCst), 2);
        assert_eq!(pool.state.lock().unwrap().len(), 3);
        // A session whose first run fails fails the pool, with the reason.
        let first = runtime::open_session(&path, options).unwrap();
        let error = SessionPool::filled(first, &path, options, 2, |_| Err("out of device memory".into()))
            .err()
            .expect("refused")
            .to_string();
        assert!(error.contains("another session's first run failed: out of device memory"), "{error}");
    }
}
