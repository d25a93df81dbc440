//! SQLite's record of runs: one run writes at a time (the run lock), so a run recorded as
//! running while the lock is free is abandoned, and an ingest's liveness is its pid.

use std::time::Duration;

use sqlx::SqlitePool;

use crate::catalogue::runs::Runs;
use crate::catalogue::{now_text, process_alive};

#[async_trait::async_trait]
impl Runs for SqlitePool {
    async fn begin_run(&self, command: &str, config: &serde_json::Value) -> Result<i64, sqlx::Error> {
        sqlx::query_scalar(
            "INSERT INTO runs (command, status, started_at, drivemeta_version, pid, config)
             VALUES (?, 'running', ?, ?, ?, ?) RETURNING run_id",
        )
        .bind(command)
        .bind(now_text())
        .bind(env!("CARGO_PKG_VERSION"))
        .bind(i64::from(std::process::id()))
        .bind(config.to_string())
        .fetch_one(self)
        .await
    }

    async fn finish_run(&self, run_id: i64, status: &str, details: &serde_json::Value) -> Result<(), sqlx::Error> {
        sqlx::query("UPDATE runs SET status = ?, finished_at = ?, details = ? WHERE run_id = ?")
            .bind(status)
            .bind(now_text())
            .bind(details.to_string())
            .bind(run_id)
            .execute(self)
            .await?;
        Ok(())
    }

    /// Only called under the run lock: no other run can be alive.
    async fn mark_abandoned_runs(&self, except_run_id: i64, _lease: Duration) -> Result<u64, sqlx::Error> {
        let result = sqlx::query(
            "UPDATE runs SET status = 'abandoned' WHERE status = 'running' AND command = 'run' AND run_id <> ?",
        )
        .bind(except_run_id)
        .execute(self)
        .await?;
        Ok(result.rows_affected())
    }

    /// A local file: every ingest ran on this host, so its pid says whether it is alive (a
    /// pid reused since keeps its row `running`: a live ingest is never marked).
    async fn dead_ingests(&self, _silence: Duration) -> Result<Vec<i64>, sqlx::Error> {
        let running: Vec<(i64, i64)> =
            sqlx::query_as("SELECT run_id, pid FROM runs WHERE status = 'running' AND command = 'ingest'")
                .fetch_all(self)
                .await?;
        Ok(running
            .into_iter()
            .filter(|&(_, pid)| pid != i64::from(std::process::id()) && !process_alive(pid))
            .map(|(run_id, _)| run_id)
            .collect())
    }
}
