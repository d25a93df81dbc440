//! The stage contract: a stage turns a batch of frames into one output row per frame.
//!
//! A stage knows nothing of claiming, concurrency, retries, progress, cancellation or the
//! database: the [`runner`](crate::runner) owns those, and what a stage needs from the
//! catalogue (registered models, camera views, the weather cache, its pending frames) comes
//! as narrow traits handed to it when the [`pipeline`](crate::pipeline) builds it. It declares
//! its output table ([`StageTable`]: typed columns, which of them `labels` shows, the earlier
//! stages' columns it reads), and the catalogue makes the table, the `labels` view, the copy
//! and export columns from the declarations in [`TABLES`]. Adding a stage is one module
//! implementing [`Stage`] with its table, its table in [`TABLES`] and its builder in
//! [`pipeline::STAGES`](crate::pipeline::STAGES) (docs/architecture.md walks through it).

pub mod image;
pub mod lidar;
pub mod quality;
pub mod sun;
pub mod weather;

use std::sync::Arc;

use crate::contract::{BatchError, Frame, FrameKind, FrameOutcome, Selection, StageTable};

/// Every stage's table, in the order the stages run (later stages may read earlier ones'
/// columns) and their columns appear in `labels`. The one list of stages: the catalogue's
/// schema, copy and rollup are made from it.
pub static TABLES: &[&StageTable] =
    &[&sun::SUN_TABLE, &weather::WEATHER_TABLE, &image::IMAGE_TABLE, &lidar::LIDAR_TABLE, &quality::QUALITY_TABLE];

/// The declared tables of every stage, in pipeline order.
pub fn tables() -> impl Iterator<Item = &'static StageTable> {
    TABLES.iter().copied()
}

/// The names `--stages` accepts, in the order they run.
pub fn stage_names() -> Vec<&'static str> {
    tables().map(|table| table.name).collect()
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
    /// Batches this stage computes at once, at most (the run's `workers` caps it too). A
    /// stage whose computation is light beside its claims and writes, which have a thread
    /// each, wants one: on a 2-core machine a second batch computing at once only takes a
    /// core from the writer, which bounds the run (the weather stage over the Dark Sky
    /// cache: 17 % faster with one, docs/performance.md). `None`: as many as `workers`.
    fn batches_at_once(&self) -> Option<usize> {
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

pub(crate) fn check_known(names: &[String]) -> Result<(), UnknownStage> {
    let known = stage_names();
    match names.iter().find(|name| !known.contains(&name.as_str())) {
        Some(name) => Err(UnknownStage { name: name.clone(), known: known.join(", ") }),
        None => Ok(()),
    }
}
