//! The interface between the runner and a catalogue backend for one stage run: claims of
//! pending frames and the batch writer ([`StageStore`]), and a read-only walk over pending
//! frames ([`PendingScan`], declared in the contract). `sqlite` and `postgres` implement both,
//! and each backend hands out its own ([`super::backend::Backend::stage_store`]); the runner
//! and the stages see only these traits.
//!
//! Pending for a stage = applicable frames without a row of the current configuration in the
//! stage's table, minus frames whose failure under the current configuration is permanent or
//! out of attempts (unless retrying failures). Claims come in `frame_id` order and one run
//! never gets a frame twice. Every write of a batch's outcomes is one transaction that keeps
//! the invariant: a frame has a result row or a failure row for a stage, never both
//! ([`super::outcomes`] is the part of it both backends share).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use super::{Catalogue, Location};
use crate::contract::{Frame, FrameOutcome, PendingFrames, PendingScan, Selection, StoreError, Written};

/// A frame handed to a stage, and whether it carries a failure row to clear on success.
#[derive(Debug, Clone)]
pub struct ClaimedFrame {
    pub frame: Frame,
    pub had_failure: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum StageStoreError {
    /// A SQLite file's error (its source is the SQLite library's, which only `sqlite` knows).
    #[error("catalogue {path}: {source}")]
    Sqlite { path: PathBuf, source: Box<dyn std::error::Error + Send + Sync> },
    #[error("catalogue {catalogue}: {}", super::sql_text(source))]
    Postgres { catalogue: Location, source: sqlx::Error },
}

impl From<StageStoreError> for StoreError {
    fn from(error: StageStoreError) -> StoreError {
        let connection_lost = match &error {
            StageStoreError::Sqlite { .. } => false,
            StageStoreError::Postgres { source, .. } => super::session::is_connection_loss(source),
        };
        StoreError { message: error.to_string(), connection_lost }
    }
}

/// Claims and writes for one stage run. A backend's store is shared by the run's tasks
/// (`Arc<dyn StageStore>`): the claimer, the workers' writer and the progress.
#[async_trait::async_trait]
pub trait StageStore: Send + Sync {
    /// Up to `limit` pending frames in `frame_id` order. `after` is the run's cursor (the
    /// last frame it was handed); a backend whose workers share a cursor may ignore it.
    /// Empty when nothing is left for this run.
    async fn claim(&self, after: i64, limit: usize) -> Result<Vec<ClaimedFrame>, StageStoreError>;

    /// The pending frames whose number this run's own writes could change, counted before
    /// the first write: the progress bar's first total.
    async fn count_pending_before_writes(&self) -> Result<u64, StageStoreError>;

    /// The pending frames no write of this run can change, counted while the work goes on
    /// (it may be a long scan); 0 where the first count holds them all.
    async fn count_pending_unchanged_by_writes(&self) -> Result<u64, StageStoreError> {
        Ok(0)
    }

    /// For the log: the frame id past which claims read `frames` alone, where a backend has
    /// one (SQLite's horizon).
    fn horizon(&self) -> Option<i64> {
        None
    }

    /// Whether other workers may work on the stage at the same time (then the run's
    /// progress follows theirs through [`Self::others_on_stage`]).
    fn is_shared(&self) -> bool {
        false
    }

    /// The frames (written or failed) of each other worker on this stage now, by run id.
    async fn others_on_stage(&self) -> Result<Vec<(i64, u64)>, StageStoreError> {
        Ok(Vec::new())
    }

    /// Writes one batch of outcomes in one transaction: result rows upserted, failure rows
    /// upserted (attempts counted per configuration, a failed frame's outdated row deleted),
    /// the run's counts advanced. `frames`: the claimed frames the outcomes are for, in their
    /// order (each row's cell in the rollup comes from its frame). `clear_failures`: some
    /// frames of the batch had failure rows (deleted on success). A backend that shares the
    /// stage writes only what this run still holds.
    async fn write_outcomes(
        &self,
        run_id: i64,
        outcomes: Vec<FrameOutcome>,
        frames: Vec<Arc<[Frame]>>,
        clear_failures: bool,
    ) -> Result<Written, StageStoreError>;

    /// Gives back what the run still holds (claims of batches it abandoned).
    async fn release(&self) -> Result<(), StageStoreError> {
        Ok(())
    }
}

impl Catalogue {
    /// Opens the claims and the writer for one stage run by `run_id`. `lease`: how long a
    /// claim on a shared catalogue holds its frames without a heartbeat.
    pub async fn stage_store(
        &self,
        selection: Selection,
        run_id: i64,
        lease: Duration,
    ) -> Result<Arc<dyn StageStore>, StageStoreError> {
        self.backend.stage_store(selection, run_id, lease).await
    }

    pub fn pending_scan(&self, selection: Selection) -> Result<Box<dyn PendingScan>, StageStoreError> {
        self.backend.pending_scan(selection)
    }
}

/// What the weather stage plans its requests from: the catalogue's pending frames.
impl PendingFrames for Catalogue {
    fn pending_scan(&self, selection: Selection) -> Result<Box<dyn PendingScan>, StoreError> {
        Catalogue::pending_scan(self, selection).map_err(StoreError::from)
    }
}
