//! Models are data: an ONNX file plus a [card] saying how to feed it and read it.
//!
//! [`LoadedModel`] is a checked model ready for frames: its card, its file's sha256 (recorded
//! with every result), and a pool of ONNX Runtime sessions, one per worker thread, so that
//! several frames are decoded and inferred at once without sharing a session (`ort` runs
//! take `&mut Session`). [`LoadedModel::segment_frames`] turns decoded frames into per-class
//! pixel shares, stacking up to `inputs_per_call` model inputs (frames, or a frame's
//! windows) on the batch axis of one session call; reading each input's part of the outputs
//! is `outputs`, and everything after the model's raw outputs is the pure code in
//! [`vision`](crate::vision).

pub mod card;
mod outputs;
pub mod registry;
pub mod runtime;

use std::borrow::Borrow;
use std::collections::{BTreeMap, VecDeque};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::{Condvar, Mutex};

use fast_image_resize as fir;
use ort::session::{Session, SessionOutputs};
use ort::value::TensorRef;
use sha2::{Digest, Sha256};

pub use card::{Card, CardError, ModelCard};
pub(crate) use outputs::OutputItem;
pub use registry::{ModelRegistry, RegisteredModel};
pub use runtime::{ExecutionProvider, ModelError, SessionOptions};

use crate::model::card::ResizePolicy;
use crate::model::outputs::{add_window_logits, interpret};
use crate::vision::coverage::Coverage;
use crate::vision::logit_grid::LogitGrid;
use crate::vision::preprocess::{self, InputTensor, Tile};
use crate::vision::{ClassMap, ClassShares, RgbFrame};

/// The most model inputs one session call may stack: a bound on the memory of a call
/// (64 inputs of a 1024x1024 float32 model are 800 MB before any activation).
pub const MAX_INPUTS_PER_CALL: usize = 64;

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

/// The sha256 of a file, as lowercase hex.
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
    inputs_per_call: usize,
}

impl std::fmt::Debug for LoadedModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LoadedModel").field("card", &self.card.name()).field("path", &self.path).finish()
    }
}

/// A frame for [`LoadedModel::segment_frames`]: its pixels (owned or borrowed), whether to
/// keep its class map, and what the caller wants back with its result.
pub struct FrameJob<F, T> {
    pub frame: F,
    pub keep_map: bool,
    pub tag: T,
}

/// What the model says of one frame: its pixel shares by class, where each class is when
/// the class map was asked for, and its objects per class where the model separates them
/// ([`crate::vision::coverage::Coverage::objects`]).
#[derive(Debug, PartialEq)]
pub struct Segmentation {
    pub shares: ClassShares,
    pub class_map: Option<ClassMap>,
    pub objects: Option<BTreeMap<u32, u32>>,
}

impl LoadedModel {
    /// Opens `path`, checks it against `card` (declared inputs and outputs, then one run on
    /// a grey frame whose outputs must have the shapes the card implies, and with
    /// `inputs_per_call` above 1 a run on that many stacked inputs), and keeps `sessions`
    /// sessions. `expected_sha256`: the file must still be the one registered.
    pub fn open(
        path: &Path,
        card: Card,
        expected_sha256: Option<&str>,
        options: SessionOptions,
        sessions: usize,
        inputs_per_call: usize,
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
        let mismatch = |problem: String| ModelError::Mismatch { model: label.clone(), problems: vec![problem] };
        // A dry run catches what declared shapes leave open (dynamic class counts, ranks).
        let input = &card.card.input;
        let probe = RgbFrame::filled(input.width, input.height, [128, 128, 128]);
        let tile = preprocess::plan_tiles(probe.width, probe.height, input)[0];
        let single = preprocess::fill_input(&probe, &tile, input, &mut fir::Resizer::new());
        let dry_run = |session: &mut Session, tensor: &InputTensor| {
            let outputs = run_raw(&card, session, tensor).map_err(|e| format!("inference failed: {e}"))?;
            (0..tensor.batch()).try_for_each(|i| {
                let item = OutputItem::of(&outputs, i, tensor.batch());
                interpret(&card, item, &tile, &mut Coverage::new(probe.width, probe.height))
            })
        };
        dry_run(&mut first, &single).map_err(|problem| mismatch(format!("on a test frame: {problem}")))?;
        // What the sessions will run from now on: `inputs_per_call` inputs stacked.
        let mut stacked = single.clone();
        if inputs_per_call > 1 {
            runtime::check_batching(&first, &card).map_err(|problem| mismatch(one_per_call(problem)))?;
            (1..inputs_per_call).for_each(|_| stacked.stack(&single));
            dry_run(&mut first, &stacked).map_err(|problem| {
                mismatch(one_per_call(format!("on {inputs_per_call} stacked test frames: {problem}")))
            })?;
        }
        let pool = SessionPool::filled(first, path, options, sessions, |session| dry_run(session, &stacked))?;
        Ok(LoadedModel { card, path: path.to_path_buf(), sha256, pool, inputs_per_call })
    }

    /// How many sessions the pool holds (frames in inference at once).
    pub fn sessions(&self) -> usize {
        self.pool.state.lock().expect("pool lock").len()
    }

    /// The model inputs of a frame: one tensor per tile.
    pub fn inputs(&self, frame: &RgbFrame, resizer: &mut fir::Resizer) -> Vec<(Tile, InputTensor)> {
        let input = &self.card.card.input;
        preprocess::plan_tiles(frame.width, frame.height, input)
            .into_iter()
            .map(|tile| (tile, preprocess::fill_input(frame, &tile, input, resizer)))
            .collect()
    }

    /// Runs prepared inputs of a frame of `width` x `height` on a pooled session, one call
    /// per input (blocking): what `drivemeta model bench` times.
    pub fn infer(
        &self,
        width: u32,
        height: u32,
        inputs: &[(Tile, InputTensor)],
    ) -> Result<ClassShares, InferenceError> {
        let mut session = self.pool.take();
        let mut frame = FrameInFlight::new((), Coverage::new(width, height), inputs.len());
        for (tile, tensor) in inputs {
            match run_raw(&self.card, session.session(), tensor) {
                Ok(outputs) => frame.add(&self.card, OutputItem::only(&outputs), tile),
                Err(error) => frame.fail(InferenceError::call(&error, 1)),
            }
        }
        frame.finish().1.map(|segmentation| segmentation.shares)
    }

    /// The frame's pixel shares by class, and with `keep_map` where each class is (blocking).
    pub fn segment(
        &self,
        frame: &RgbFrame,
        resizer: &mut fir::Resizer,
        keep_map: bool,
    ) -> Result<Segmentation, InferenceError> {
        let mut result = None;
        self.segment_frames([FrameJob { frame, keep_map, tag: () }], resizer, |_| {}, |(), r| result = Some(r));
        result.expect("every frame is done")
    }

    /// Segments the frames `jobs` yields, in order, on one pooled session (blocking: call
    /// from a worker thread). Each call stacks up to `inputs_per_call` model inputs, which
    /// may come from several frames (or be several windows of one); each tile's tensor is
    /// made just before its call, and a frame goes back through `recycle` once its last
    /// tensor is made, so memory holds one call's inputs and the frames still in a call,
    /// whatever the number of jobs. `done` gets every frame's result with its tag, in order.
    /// A failed call fails the frames in it, with the reason; the others go on. Returns
    /// the session calls made and the inputs they ran.
    pub fn segment_frames<F: Borrow<RgbFrame>, T>(
        &self,
        jobs: impl IntoIterator<Item = FrameJob<F, T>>,
        resizer: &mut fir::Resizer,
        mut recycle: impl FnMut(F),
        mut done: impl FnMut(T, Result<Segmentation, InferenceError>),
    ) -> Calls {
        let mut calls = Calls::default();
        let input = &self.card.card.input;
        let mut jobs = jobs.into_iter();
        let mut session = self.pool.take();
        // Frames with tiles in a call or still to make, oldest first; `first` is the number
        // of the oldest, so frame `n` is `in_flight[n - first]`.
        let mut in_flight: VecDeque<FrameInFlight<T>> = VecDeque::new();
        let (mut first, mut next) = (0_usize, 0_usize);
        // The frame whose tiles are being made: its number, pixels and tiles to go.
        let mut current: Option<(usize, F, std::vec::IntoIter<Tile>)> = None;
        loop {
            let mut stacked: Option<InputTensor> = None;
            let mut call: Vec<(usize, Tile)> = Vec::with_capacity(self.inputs_per_call);
            while call.len() < self.inputs_per_call {
                if current.is_none() {
                    let Some(FrameJob { frame, keep_map, tag }) = jobs.next() else { break };
                    let (width, height) = (frame.borrow().width, frame.borrow().height);
                    let tiles = preprocess::plan_tiles(width, height, input);
                    let coverage = if keep_map {
                        Coverage::keeping_class_map(width, height)
                    } else {
                        Coverage::new(width, height)
                    };
                    in_flight.push_back(FrameInFlight::new(tag, coverage, tiles.len()));
                    current = Some((next, frame, tiles.into_iter()));
                    next += 1;
                }
                let (number, frame, tiles) = current.as_mut().expect("just set");
                if let Some(tile) = tiles.next() {
                    let tensor = preprocess::fill_input((*frame).borrow(), &tile, input, resizer);
                    match &mut stacked {
                        Some(stacked) => stacked.stack(&tensor),
                        None => stacked = Some(tensor),
                    }
                    call.push((*number, tile));
                }
                if tiles.len() == 0 {
                    let (_, frame, _) = current.take().expect("present");
                    recycle(frame);
                }
            }
            if let Some(stacked) = stacked {
                let count = call.len();
                calls.calls += 1;
                calls.inputs += count;
                match run_raw(&self.card, session.session(), &stacked) {
                    Ok(outputs) => {
                        for (index, (number, tile)) in call.iter().enumerate() {
                            in_flight[number - first].add(&self.card, OutputItem::of(&outputs, index, count), tile);
                        }
                    }
                    Err(error) => {
                        let error = InferenceError::call(&error, count);
                        for (number, _) in &call {
                            in_flight[number - first].fail(error.clone());
                        }
                    }
                }
            }
            while in_flight.front().is_some_and(|frame| frame.tiles_left == 0) {
                let (tag, result) = in_flight.pop_front().expect("present").finish();
                first += 1;
                done(tag, result);
            }
            if call.is_empty() {
                debug_assert!(in_flight.is_empty() && current.is_none(), "every frame finished");
                return calls;
            }
        }
    }
}

/// Why a frame's inference gave no result: the frame fails with it, the run goes on.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum InferenceError {
    /// The runtime's call failed (out of memory, a kernel's error); `inputs`: how many
    /// model inputs were stacked in the call, each frame of which fails with it.
    #[error("inference failed: {message}{}", stacked(*inputs))]
    Call { message: String, inputs: usize },
    /// The call's outputs are not what the card says (shapes, types, values).
    #[error("{0}")]
    Outputs(String),
}

impl InferenceError {
    /// The runtime's failed call of `inputs` stacked model inputs.
    pub fn call(error: &ort::Error, inputs: usize) -> InferenceError {
        InferenceError::Call { message: error.to_string(), inputs }
    }
}

fn stacked(inputs: usize) -> String {
    if inputs > 1 { format!(" (a call of {inputs} stacked inputs)") } else { String::new() }
}

/// What [`LoadedModel::segment_frames`] ran: session calls, and model inputs in them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Calls {
    pub calls: usize,
    pub inputs: usize,
}

/// One frame between its first tile's call and its last: what its outputs covered so far.
struct FrameInFlight<T> {
    tag: T,
    coverage: Coverage,
    /// Sliding windows' logits, summed where windows overlap; made at the first window.
    grid: Option<LogitGrid>,
    tiles_left: usize,
    /// The first thing that went wrong; later outputs of the frame are not read.
    error: Option<InferenceError>,
}

impl<T> FrameInFlight<T> {
    fn new(tag: T, coverage: Coverage, tiles: usize) -> FrameInFlight<T> {
        FrameInFlight { tag, coverage, grid: None, tiles_left: tiles, error: None }
    }

    /// Adds one tile's part of a call's outputs.
    fn add(&mut self, card: &Card, item: OutputItem<'_, '_>, tile: &Tile) {
        self.tiles_left -= 1;
        if self.error.is_some() {
            return;
        }
        let added = if card.card.input.resize == ResizePolicy::Sliding {
            add_window_logits(card, item, tile, self.coverage.frame_size(), &mut self.grid)
        } else {
            interpret(card, item, tile, &mut self.coverage)
        };
        if let Err(error) = added {
            self.error = Some(InferenceError::Outputs(error));
        }
    }

    /// One tile's call failed.
    fn fail(&mut self, error: InferenceError) {
        self.tiles_left -= 1;
        self.error.get_or_insert(error);
    }

    fn finish(self) -> (T, Result<Segmentation, InferenceError>) {
        let FrameInFlight { tag, mut coverage, grid, error, .. } = self;
        if let Some(error) = error {
            return (tag, Err(error));
        }
        if let Some(grid) = grid {
            let (width, height) = coverage.frame_size();
            let (labels, w, h, tile, extent) = grid.finish(width, height);
            coverage.add_label_map(&tile, &labels, w, h, extent);
        }
        let objects = coverage.objects().cloned();
        let (shares, class_map) = coverage.finish_with_map();
        (tag, Ok(Segmentation { shares, class_map, objects }))
    }
}

/// Says how to go on when a model cannot take several inputs per call.
fn one_per_call(problem: String) -> String {
    format!("{problem}; set image.inputs_per_call = 1 (one input per session call) for this model")
}

/// One bare inference (what `drivemeta model bench` times without the counting).
pub fn run_raw<'s>(card: &Card, session: &'s mut Session, tensor: &InputTensor) -> ort::Result<SessionOutputs<'s>> {
    let name = card.card.input.name.as_str();
    match tensor {
        InputTensor::Uint8 { shape, data } => {
            let value = TensorRef::from_array_view((*shape, data.as_slice()))?;
            session.run(ort::inputs![name => value])
        }
        InputTensor::Float32 { shape, data } => {
            let value = TensorRef::from_array_view((*shape, data.as_slice()))?;
            session.run(ort::inputs![name => value])
        }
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
    fn a_failed_call_names_the_inputs_stacked_in_it() {
        let one = InferenceError::Call { message: "out of memory".into(), inputs: 1 };
        assert_eq!(one.to_string(), "inference failed: out of memory");
        let three = InferenceError::Call { message: "out of memory".into(), inputs: 3 };
        assert_eq!(three.to_string(), "inference failed: out of memory (a call of 3 stacked inputs)");
        assert_eq!(InferenceError::Outputs("output 'x' is empty".into()).to_string(), "output 'x' is empty");
    }

    #[test]
    fn frames_share_calls_of_up_to_inputs_per_call_inputs_and_keep_their_own_results() {
        let path = fixture("palette_logits_half_batched.onnx");
        let mut card = Card::from_file(&fixture("palette_logits_half_nchw.toml")).unwrap();
        let colours: [[u8; 3]; 5] = [[255, 0, 0], [0, 160, 0], [255, 255, 0], [128, 128, 128], [255, 128, 0]];
        let frames: Vec<RgbFrame> = colours.iter().map(|&rgb| RgbFrame::filled(64, 32, rgb)).collect();
        let segment = |model: &LoadedModel| {
            let jobs = frames.iter().enumerate().map(|(tag, frame)| FrameJob { frame, keep_map: false, tag });
            let mut results = Vec::new();
            let calls = model.segment_frames(jobs, &mut fir::Resizer::new(), |_| {}, |tag, r| results.push((tag, r)));
            (calls, results)
        };
        let options = SessionOptions::default();
        for (resize, tiles_per_frame) in [(ResizePolicy::Stretch, 1), (ResizePolicy::Sliding, 2)] {
            card.card.input.resize = resize;
            let inputs = frames.len() * tiles_per_frame;
            let one = LoadedModel::open(&path, card.clone(), None, options, 1, 1).unwrap();
            let (calls, expected) = segment(&one);
            assert_eq!(calls, Calls { calls: inputs, inputs });
            // Each frame is one colour: all of it the colour's class (red car, green
            // vegetation, yellow person, grey road, orange cone), in frame order.
            let classes: Vec<u32> =
                expected.iter().map(|(_, r)| *r.as_ref().unwrap().shares.0.keys().next().unwrap()).collect();
            assert_eq!(classes, [3, 1, 4, 0, 5], "{resize:?}");
            for per_call in [2, 3, 4] {
                let stacked = LoadedModel::open(&path, card.clone(), None, options, 1, per_call).unwrap();
                let (calls, results) = segment(&stacked);
                assert_eq!(
                    calls,
                    Calls { calls: inputs.div_ceil(per_call), inputs },
                    "{resize:?}, {per_call} per call"
                );
                assert_eq!(results, expected, "{resize:?}, {per_call} per call");
            }
        }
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
