//! The record of commands' runs where the backends differ: PostgreSQL's runs carry their
//! host and a heartbeat (many workers on many hosts share the catalogue), SQLite's are alone
//! under the run lock. Each backend implements [`Runs`] in its module; [`super::Catalogue`]
//! calls it through one accessor. Runs' SQL that reads the same in both dialects (stage
//! configurations, counts) is written once over [`super::sql::Sql`] instead.

use std::time::Duration;

#[async_trait::async_trait]
pub(super) trait Runs: Send + Sync {
    /// Records the start of a command; returns its run id.
    async fn begin_run(&self, command: &str, config: &serde_json::Value) -> Result<i64, sqlx::Error>;

    /// Records the end of a command, and frees what it still held.
    async fn finish_run(&self, run_id: i64, status: &str, details: &serde_json::Value) -> Result<(), sqlx::Error>;

    /// Marks `run` commands still recorded as running, other than `except_run_id`, as
    /// abandoned where they cannot be alive (see [`super::Catalogue::mark_abandoned_runs`]).
    async fn mark_abandoned_runs(&self, except_run_id: i64, lease: Duration) -> Result<u64, sqlx::Error>;

    /// The ingests recorded as running whose process is gone (read only); `silence`: how long
    /// an ingest of another host may record nothing before it counts as gone.
    async fn dead_ingests(&self, silence: Duration) -> Result<Vec<i64>, sqlx::Error>;
}

/// This machine's name (for `status`), from the kernel.
pub(super) fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|name| name.trim().to_string())
        .ok()
        .filter(|name| !name.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "unknown".into())
}
