//! Which frames a stage run works on ([`Selection`]), and a read-only walk over a stage's
//! pending frames ([`PendingScan`]) for the stages that plan their work before the first
//! batch (the weather stage's Open-Meteo requests, `run --plan`). The catalogue backends
//! implement the walk; the SQL a selection becomes is theirs (`catalogue::selection`).

use super::{FrameKind, StageTable};

/// Which frames a stage run works on.
#[derive(Debug, Clone)]
pub struct Selection {
    pub stage: &'static str,
    pub table: &'static StageTable,
    /// The stage's current configuration; `None` when it never ran with it (status only).
    pub config_id: Option<i64>,
    pub kinds: &'static [FrameKind],
    /// Claim frames' file paths (stages that read files).
    pub with_path: bool,
    /// Claim the earlier stages' columns the stage needs ([`StageTable::needs`]).
    pub with_upstream: bool,
    /// Restrict to these trips (keys); empty means all.
    pub trip_keys: Vec<i64>,
    pub retry_failed: bool,
    pub max_attempts: u32,
}

/// Where and when a pending frame was taken (what `run --plan` needs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PendingPosition {
    pub frame_id: i64,
    pub lat: Option<f64>,
    pub lon: Option<f64>,
    pub unix_seconds: f64,
}

/// A read-only walk over a stage's pending frames (`run --plan`, the weather stage's
/// planning): nothing is claimed, and frames other workers hold are included.
#[async_trait::async_trait]
pub trait PendingScan: Send + Sync {
    /// Up to `limit` pending frames after `after`, in `frame_id` order.
    async fn positions(&self, after: i64, limit: usize) -> Result<Vec<PendingPosition>, StoreError>;
}

/// Opens [`PendingScan`]s: what a stage that plans its work is handed when it is built.
pub trait PendingFrames: Send + Sync {
    fn pending_scan(&self, selection: Selection) -> Result<Box<dyn PendingScan>, StoreError>;
}

/// A store behind one of the contract's traits (the catalogue) did not answer: its message
/// (which names the store), and whether the connection to it was lost (worth retrying)
/// rather than the statement refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{message}")]
pub struct StoreError {
    pub message: String,
    pub connection_lost: bool,
}
