//! The stage contract: a stage turns a batch of frames into one output row per frame.
//!
//! A stage knows nothing of claiming, concurrency, retries, progress, cancellation or the
//! database: the [`runner`](crate::runner) owns those. It declares its output table
//! ([`StageTable`]: typed columns, which of them `labels` shows, the earlier stages' columns it
//! reads), and the catalogue makes the table, the `labels` view, the copy and export columns
//! from the declarations. Adding a stage is one module implementing [`Stage`] with its table,
//! and one entry in [`STAGES`] (docs/architecture.md walks through it).

pub mod image;
pub mod lidar;
pub mod quality;
pub mod sun;
pub mod table;
pub mod weather;

use std::sync::Arc;

use futures_util::future::BoxFuture;

use crate::catalogue::{Catalogue, Selection};
use crate::config::Config;
use crate::frame::{Frame, FrameKind};
pub use table::{Aggregate, Column, Label, LabelType, Measure, Need, Shown, SqlType, StageTable, Test};

/// Builds a stage from the configuration (it may read registered models from the catalogue).
pub type BuildStage = for<'a> fn(&'a Config, &'a Catalogue) -> BoxFuture<'a, anyhow::Result<Arc<dyn Stage>>>;

/// A stage as the pipeline knows it before any configuration is read.
pub struct StageEntry {
    /// The stage's table; its name is the stage's name (`--stages`, `failures.stage`).
    pub table: &'static StageTable,
    /// Whether a plain `run` (no `--stages`, no `[run] stages`) runs it.
    pub runs_by_default: fn(&Config) -> bool,
    pub build: BuildStage,
}

/// Every stage, in the order they run (later stages may read earlier ones' columns) and
/// their columns appear in `labels`. The one list of stages.
pub static STAGES: &[StageEntry] = &[
    StageEntry {
        table: &sun::SUN_TABLE,
        runs_by_default: |_| true,
        build: |config, _| Box::pin(async { Ok(Arc::new(sun::SunStage::new(&config.sun)?) as Arc<dyn Stage>) }),
    },
    StageEntry {
        table: &weather::WEATHER_TABLE,
        // It needs its providers.
        runs_by_default: |config| config.weather.is_configured(),
        build: |config, catalogue| {
            Box::pin(async { Ok(Arc::new(weather::WeatherStage::new(&config.weather, catalogue)?) as Arc<dyn Stage>) })
        },
    },
    StageEntry {
        table: &image::IMAGE_TABLE,
        // It needs a model.
        runs_by_default: |config| config.image.is_configured(),
        build: |config, catalogue| {
            Box::pin(async {
                Ok(Arc::new(image::ImageStage::new(&config.image, &config.limits, catalogue).await?) as Arc<dyn Stage>)
            })
        },
    },
    StageEntry {
        table: &lidar::LIDAR_TABLE,
        // It needs a model, or calibrations and the image stage's class maps.
        runs_by_default: |config| config.lidar.is_configured(),
        build: |config, catalogue| {
            Box::pin(async {
                Ok(Arc::new(lidar::LidarStage::new(&config.lidar, &config.image, &config.limits, catalogue).await?)
                    as Arc<dyn Stage>)
            })
        },
    },
    StageEntry {
        table: &quality::QUALITY_TABLE,
        // It decodes every camera frame: asked for by name.
        runs_by_default: |_| false,
        build: |config, _| {
            Box::pin(async { Ok(Arc::new(quality::QualityStage::new(&config.limits)) as Arc<dyn Stage>) })
        },
    },
];

/// The declared tables of every stage, in pipeline order.
pub fn tables() -> impl Iterator<Item = &'static StageTable> {
    STAGES.iter().map(|entry| entry.table)
}

/// The names `--stages` accepts, in the order they run.
pub fn stage_names() -> Vec<&'static str> {
    tables().map(|table| table.name).collect()
}

/// One SQL value of a stage row.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Null,
    Integer(i64),
    Real(f64),
    /// Shared: many rows of a batch often carry the same text (a source summary).
    Text(Arc<str>),
    Blob(Arc<[u8]>),
}

impl From<Option<f64>> for Value {
    fn from(value: Option<f64>) -> Self {
        value.map_or(Value::Null, Value::Real)
    }
}

impl From<Option<bool>> for Value {
    fn from(value: Option<bool>) -> Self {
        value.map_or(Value::Null, |b| Value::Integer(i64::from(b)))
    }
}

/// What became of one frame.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameOutcome {
    /// The row, values in the order of [`StageTable::columns`].
    Done { frame_id: i64, values: Vec<Value> },
    /// The frame could not be annotated; `retryable` says whether trying again can help
    /// (a timeout can; a corrupt file cannot).
    Failed { frame_id: i64, error: String, retryable: bool },
    /// Its inputs are not final yet (a weather archive's latest days): no row, and a
    /// retryable failure row with the reason that does not count as an attempt, so every
    /// later run tries again until they are.
    Waiting { frame_id: i64, reason: String },
}

impl FrameOutcome {
    pub fn frame_id(&self) -> i64 {
        match self {
            FrameOutcome::Done { frame_id, .. }
            | FrameOutcome::Failed { frame_id, .. }
            | FrameOutcome::Waiting { frame_id, .. } => *frame_id,
        }
    }
}

/// What a caught panic said (`panic!`'s text), for the failure it becomes.
pub fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "no message".into())
}

/// Runs one frame's work, turning a panic (a reader's bug on a hostile file) into that
/// frame's permanent failure naming its file, so that the batch's other frames keep theirs.
pub fn guarded(frame: &Frame, work: impl FnOnce() -> FrameOutcome) -> FrameOutcome {
    catch_frame_panic(frame, work).unwrap_or_else(|failed| failed)
}

/// `work`'s result, or the failure of `frame` when it panics.
pub fn catch_frame_panic<R>(frame: &Frame, work: impl FnOnce() -> R) -> Result<R, FrameOutcome> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(work))
        .map_err(|panic| frame_panicked(frame, &panic_message(panic.as_ref())))
}

/// The failure of a frame whose work panicked with `message`.
pub fn frame_panicked(frame: &Frame, message: &str) -> FrameOutcome {
    FrameOutcome::Failed {
        frame_id: frame.frame_id,
        error: format!(
            "{}: drivemeta failed on this file ({message}); please report it with the file",
            frame.path.as_deref().unwrap_or("(no file)")
        ),
        retryable: false,
    }
}

/// What one write of outcomes recorded.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Written {
    pub done: u64,
    pub failed: u64,
    /// Of `failed`, those a later run tries again (retryable; `status` counts them as pending
    /// until they run out of attempts).
    pub retryable: u64,
    pub waiting: u64,
}

/// A whole batch went wrong; the runner decides what to do.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BatchError {
    /// Transient (network, overload): retried with backoff, then its frames recorded as
    /// retryable failures.
    #[error("{0}")]
    Retry(String),
    /// The stage cannot go on in this run (a daily API quota): it stops cleanly, its
    /// frames stay pending for the next run.
    #[error("{0}")]
    Stop(String),
    /// Every frame of the batch fails with this reason.
    #[error("{0}")]
    Fail(String),
}

/// A pipeline stage. Implementations are cheap to share (`Arc`) across workers.
#[async_trait::async_trait]
pub trait Stage: Send + Sync + 'static {
    /// The output table.
    fn table(&self) -> &'static StageTable;
    /// The name in `--stages`, `failures.stage` and `stage_configs.stage`: its table's.
    fn name(&self) -> &'static str {
        self.table().name
    }
    /// Algorithm version: bump it whenever the same inputs would give different rows, and
    /// every existing row becomes outdated and is recomputed by the next run.
    fn version(&self) -> u32;
    /// The parameters that change results (as JSON); a change also outdates rows.
    fn params(&self) -> serde_json::Value;
    /// The kinds of frame the stage annotates.
    fn kinds(&self) -> &'static [FrameKind] {
        FrameKind::ALL
    }
    /// Whether the stage reads frames' files (if not, claims skip the path column).
    fn reads_files(&self) -> bool {
        true
    }
    /// The frames of this stage under configuration `config_id`, as the catalogue selects
    /// them (for claims, counts and status), with what the stage reads.
    fn selection(
        &self,
        config_id: Option<i64>,
        trip_keys: Vec<i64>,
        retry_failed: bool,
        max_attempts: u32,
    ) -> Selection {
        Selection {
            stage: self.name(),
            table: self.table(),
            config_id,
            kinds: self.kinds(),
            with_path: self.reads_files(),
            with_upstream: true,
            trip_keys,
            retry_failed,
            max_attempts,
        }
    }
    /// Frames per batch this stage prefers (slow stages want small batches, so progress,
    /// shutdown and crash recovery stay fine-grained); the run's batch size caps it.
    fn batch_size(&self) -> Option<usize> {
        None
    }
    /// What the stage lacks to run at all, as its configuration and the catalogue tell
    /// (no weather provider, no model): the setting that would set it up. `None`: nothing
    /// (the same thing [`Stage::prepare`] refuses with [`NotConfigured`]). `status` and the
    /// report show its frames as not configured rather than pending.
    fn not_configured(&self) -> Option<String> {
        None
    }
    /// Loads and checks what the stage needs (a model) before any frame is touched. A
    /// stage that can report status without it defers the work to here.
    async fn prepare(&self) -> anyhow::Result<()> {
        Ok(())
    }
    /// Called once per run before the first batch with the run's selection of pending
    /// frames: a stage that fetches remote data decides its requests for all of them here,
    /// so that they do not depend on how frames fall into batches. `Err`: the stage stops
    /// (its frames stay pending) with this reason.
    async fn before_batches(&self, _pending: &Selection) -> Result<(), String> {
        Ok(())
    }
    /// What the run summary adds to the stage's line, if anything (how many rows carry no
    /// value, say), counted over this process's batches.
    fn summary_note(&self) -> Option<String> {
        None
    }
    /// Annotates a batch. CPU-heavy stages must do their work off the async threads
    /// (`spawn_blocking`). Returns one outcome per frame, in any order.
    async fn process(&self, frames: Arc<[Frame]>) -> Result<Vec<FrameOutcome>, BatchError>;
}

/// The stages a plain `run` runs: every stage that needs no configuration, and the others
/// once configured (weather needs its providers, image and LiDAR a model).
pub fn default_stage_names(config: &Config) -> Vec<String> {
    STAGES.iter().filter(|entry| (entry.runs_by_default)(config)).map(|entry| entry.table.name.to_string()).collect()
}

/// The stages a `run` without `--stages` runs: `[run] stages`, else [`default_stage_names`].
pub fn requested_stage_names(config: &Config) -> Vec<String> {
    config.run.stages.clone().unwrap_or_else(|| default_stage_names(config))
}

/// `--stages` (or `[run] stages`) names a stage that does not exist (a usage error: exit 64).
#[derive(Debug, thiserror::Error)]
#[error("unknown stage '{name}'; known stages: {known}")]
pub struct UnknownStage {
    pub name: String,
    pub known: String,
}

/// A stage named to run that its configuration cannot set up: no weather provider, no model
/// (a usage error: exit 64, nothing done). `what` says what to add.
#[derive(Debug, thiserror::Error)]
#[error("the {stage} stage is not configured: {what}")]
pub struct NotConfigured {
    pub stage: &'static str,
    pub what: String,
}

/// Stages named to run (`--stages`, `[run] stages`) that do not exist, or that their
/// configuration cannot set up as far as it tells (a model registered in the catalogue is
/// checked when the stage prepares): the weather stage without providers.
/// Unknown names first ([`UnknownStage`]).
pub fn check_requested(names: &[String], config: &Config) -> anyhow::Result<()> {
    check_known(names)?;
    if names.iter().any(|n| n == weather::WEATHER_TABLE.name) && !config.weather.is_configured() {
        return Err(NotConfigured { stage: "weather", what: weather::NOT_CONFIGURED.into() }.into());
    }
    Ok(())
}

pub(crate) fn check_known(names: &[String]) -> Result<(), UnknownStage> {
    let known = stage_names();
    match names.iter().find(|name| !known.contains(&name.as_str())) {
        Some(name) => Err(UnknownStage { name: name.clone(), known: known.join(", ") }),
        None => Ok(()),
    }
}

/// Builds the named stages from the configuration, in pipeline order.
pub async fn registry(names: &[String], config: &Config, catalogue: &Catalogue) -> anyhow::Result<Vec<Arc<dyn Stage>>> {
    check_known(names)?;

    let mut stages: Vec<Arc<dyn Stage>> = Vec::new();
    for entry in STAGES {
        if names.iter().any(|n| n == entry.table.name) {
            stages.push((entry.build)(config, catalogue).await?);
        }
    }
    Ok(stages)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::timescale::UtcNanos;

    #[test]
    fn a_panic_fails_its_own_frame_naming_the_file() {
        let frame = Frame {
            frame_id: 7,
            trip_pk: 1,
            trip_id: "t".into(),
            sensor: "velo".into(),
            kind: FrameKind::Lidar,
            time: UtcNanos(0),
            lat: None,
            lon: None,
            alt_m: None,
            heading_deg: None,
            path: Some("/data/x.pcd".into()),
            upstream: Vec::new(),
        };
        let outcome = guarded(&frame, || panic!("chunk size must be non-zero"));
        assert_eq!(
            outcome,
            FrameOutcome::Failed {
                frame_id: 7,
                error: "/data/x.pcd: drivemeta failed on this file (chunk size must be non-zero); please report it with the file"
                    .into(),
                retryable: false
            }
        );
        let done = FrameOutcome::Done { frame_id: 7, values: vec![] };
        assert_eq!(guarded(&frame, || done.clone()), done);
    }
}
