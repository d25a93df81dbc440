//! A stage's pending work and its results: the claim query and the batch writer.
//!
//! Pending for a stage = applicable frames without a row of the current configuration in the
//! stage's table, minus frames whose failure under the current configuration is permanent or
//! out of attempts (unless retrying failures). The runner walks pending frames in `frame_id`
//! order with a cursor, so one run never hands out a frame twice. Every batch of results is
//! one transaction that keeps this invariant: a frame has a result row or a failure row for a
//! stage, never both.

use sqlx::{Row, SqliteConnection};

use super::ingest::placeholders;
use super::{Catalogue, CatalogueError, now_text};
use crate::frame::{Frame, FrameKind};
use crate::stage::{FrameOutcome, StageTable, Value};
use crate::timescale::UtcNanos;

/// Which frames a stage run works on.
#[derive(Debug, Clone)]
pub struct Selection {
    pub stage: &'static str,
    pub table: &'static StageTable,
    /// The stage's current configuration; `None` when it never ran with it (status only).
    pub config_id: Option<i64>,
    pub kinds: &'static [FrameKind],
    /// Restrict to these trips (keys); empty means all.
    pub trip_keys: Vec<i64>,
    pub retry_failed: bool,
    pub max_attempts: u32,
}

impl Selection {
    /// The `FROM ... WHERE` shared by the claim and count queries. Parameters: ?1 config id,
    /// ?2 stage name, ?3 max attempts, ?4 retry all failures.
    fn from_where(&self) -> String {
        let kinds: Vec<String> = self.kinds.iter().map(|k| format!("'{}'", k.as_str())).collect();
        // Unary `+` keeps SQLite from choosing the trip index and sorting every batch.
        let trips = if self.trip_keys.is_empty() {
            String::new()
        } else {
            let keys: Vec<String> = self.trip_keys.iter().map(i64::to_string).collect();
            format!("AND +f.trip_pk IN ({})", keys.join(", "))
        };
        format!(
            "FROM frames f
             LEFT JOIN {table} o ON o.frame_id = f.frame_id
             LEFT JOIN failures x ON x.frame_id = f.frame_id AND x.stage = ?2
             WHERE f.kind IN ({kinds}) {trips}
               AND (o.frame_id IS NULL OR o.config_id IS NOT ?1)
               AND (x.frame_id IS NULL OR x.config_id IS NOT ?1 OR ?4 OR (x.retryable AND x.attempts < ?3))",
            table = self.table.name,
            kinds = kinds.join(", "),
        )
    }
}

/// A frame handed to a stage, and whether it carries a failure row to clear on success.
#[derive(Debug, Clone)]
pub struct ClaimedFrame {
    pub frame: Frame,
    pub had_failure: bool,
}

impl Catalogue {
    /// How many frames are pending for the selection.
    pub async fn count_pending(&self, selection: &Selection) -> Result<u64, CatalogueError> {
        let sql = format!("SELECT count(*) {}", selection.from_where());
        let count: i64 = sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
            .bind(selection.config_id)
            .bind(selection.stage)
            .bind(i64::from(selection.max_attempts))
            .bind(selection.retry_failed)
            .fetch_one(self.pool())
            .await
            .map_err(|e| self.sql_error(e))?;
        Ok(count as u64)
    }

    /// Up to `limit` pending frames with `frame_id > after`, in `frame_id` order.
    pub async fn pending_batch(
        &self,
        selection: &Selection,
        after: i64,
        limit: usize,
    ) -> Result<Vec<ClaimedFrame>, CatalogueError> {
        let sql = format!(
            "SELECT f.frame_id, t.trip_id, s.name, f.kind, f.time_ns, f.lat, f.lon, f.alt_m,
                    f.heading_deg, f.path, x.frame_id IS NOT NULL
             {} AND f.frame_id > ?5
             ORDER BY f.frame_id LIMIT ?6",
            selection
                .from_where()
                .replacen("FROM frames f", "FROM frames f JOIN trips t ON t.trip_pk = f.trip_pk JOIN sensors s ON s.sensor_pk = f.sensor_pk", 1)
        );
        let rows = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(selection.config_id)
            .bind(selection.stage)
            .bind(i64::from(selection.max_attempts))
            .bind(selection.retry_failed)
            .bind(after)
            .bind(limit as i64)
            .fetch_all(self.pool())
            .await
            .map_err(|e| self.sql_error(e))?;
        rows.iter()
            .map(|row| {
                let kind: String = row.get(3);
                Ok(ClaimedFrame {
                    frame: Frame {
                        frame_id: row.get(0),
                        trip_id: row.get(1),
                        sensor: row.get(2),
                        kind: kind.parse().map_err(|e: String| {
                            self.sql_error(sqlx::Error::Decode(e.into()))
                        })?,
                        time: UtcNanos(row.get(4)),
                        lat: row.get(5),
                        lon: row.get(6),
                        alt_m: row.get(7),
                        heading_deg: row.get(8),
                        path: row.get(9),
                    },
                    had_failure: row.get(10),
                })
            })
            .collect()
    }

    /// Writes one batch of outcomes in one transaction: result rows upserted, failure rows
    /// upserted (attempts counted per configuration), the run's counts advanced.
    /// `clear_failures`: some frames of the batch had failure rows (delete them on success).
    pub async fn write_outcomes(
        &self,
        selection: &Selection,
        run_id: i64,
        outcomes: &[FrameOutcome],
        clear_failures: bool,
    ) -> Result<(u64, u64), CatalogueError> {
        let config_id = selection.config_id.expect("a run has a stage configuration");
        let mut connection = self.pool().acquire().await.map_err(|e| self.sql_error(e))?;
        let result = async {
            sqlx::query("BEGIN IMMEDIATE").execute(&mut *connection).await?;
            let written = write_in_transaction(&mut connection, selection, config_id, run_id, outcomes, clear_failures).await;
            match written {
                Ok(counts) => {
                    sqlx::query("COMMIT").execute(&mut *connection).await?;
                    Ok(counts)
                }
                Err(error) => {
                    let _ = sqlx::query("ROLLBACK").execute(&mut *connection).await;
                    Err(error)
                }
            }
        }
        .await;
        result.map_err(|e| self.sql_error(e))
    }
}

async fn write_in_transaction(
    connection: &mut SqliteConnection,
    selection: &Selection,
    config_id: i64,
    run_id: i64,
    outcomes: &[FrameOutcome],
    clear_failures: bool,
) -> Result<(u64, u64), sqlx::Error> {
    let table = selection.table;
    let columns = 3 + table.columns.len();
    let rows_per_statement = (30_000 / columns).min(1000);
    let done: Vec<(i64, &[Value])> = outcomes
        .iter()
        .filter_map(|o| match o {
            FrameOutcome::Done { frame_id, values } => Some((*frame_id, values.as_slice())),
            FrameOutcome::Failed { .. } => None,
        })
        .collect();
    let failed: Vec<(i64, &str, bool)> = outcomes
        .iter()
        .filter_map(|o| match o {
            FrameOutcome::Failed { frame_id, error, retryable } => Some((*frame_id, error.as_str(), *retryable)),
            FrameOutcome::Done { .. } => None,
        })
        .collect();

    let column_list = table.columns.join(", ");
    let updates: Vec<String> = ["config_id", "run_id"]
        .iter()
        .chain(table.columns)
        .map(|c| format!("{c} = excluded.{c}"))
        .collect();
    for chunk in done.chunks(rows_per_statement) {
        let sql = format!(
            "INSERT INTO {name} (frame_id, config_id, run_id, {column_list}) VALUES {values}
             ON CONFLICT (frame_id) DO UPDATE SET {updates}",
            name = table.name,
            values = placeholders(chunk.len(), columns),
            updates = updates.join(", "),
        );
        let mut query = sqlx::query(sqlx::AssertSqlSafe(sql));
        for (frame_id, values) in chunk {
            if values.len() != table.columns.len() {
                return Err(sqlx::Error::Protocol(format!(
                    "stage {} returned {} values for {} columns",
                    selection.stage,
                    values.len(),
                    table.columns.len()
                )));
            }
            query = query.bind(*frame_id).bind(config_id).bind(run_id);
            for value in *values {
                query = match value {
                    Value::Null => query.bind(None::<i64>),
                    Value::Integer(v) => query.bind(*v),
                    Value::Real(v) => query.bind(*v),
                    Value::Text(v) => query.bind(v.clone()),
                };
            }
        }
        query.execute(&mut *connection).await?;
    }
    if clear_failures && !done.is_empty() {
        for chunk in done.chunks(1000) {
            let ids: Vec<String> = chunk.iter().map(|(id, _)| id.to_string()).collect();
            let sql = format!("DELETE FROM failures WHERE stage = ? AND frame_id IN ({})", ids.join(", "));
            sqlx::query(sqlx::AssertSqlSafe(sql)).bind(selection.stage).execute(&mut *connection).await?;
        }
    }
    let now = now_text();
    for chunk in failed.chunks(1000) {
        let ids: Vec<String> = chunk.iter().map(|(id, _, _)| id.to_string()).collect();
        // A frame the current configuration cannot annotate loses its outdated row, so that
        // `labels` never shows a value this configuration would not produce.
        let sql = format!("DELETE FROM {} WHERE frame_id IN ({})", table.name, ids.join(", "));
        sqlx::query(sqlx::AssertSqlSafe(sql)).execute(&mut *connection).await?;
        let sql = format!(
            "INSERT INTO failures (frame_id, stage, config_id, attempts, retryable, last_error,
                                   first_failed_at, last_failed_at, last_run_id)
             VALUES {}
             ON CONFLICT (frame_id, stage) DO UPDATE SET
                 attempts = CASE WHEN failures.config_id = excluded.config_id
                                 THEN failures.attempts + 1 ELSE 1 END,
                 config_id = excluded.config_id,
                 retryable = excluded.retryable,
                 last_error = excluded.last_error,
                 last_failed_at = excluded.last_failed_at,
                 last_run_id = excluded.last_run_id",
            placeholders(chunk.len(), 9)
        );
        let mut query = sqlx::query(sqlx::AssertSqlSafe(sql));
        for (frame_id, error, retryable) in chunk {
            query = query
                .bind(*frame_id)
                .bind(selection.stage)
                .bind(config_id)
                .bind(1_i64)
                .bind(*retryable)
                .bind(error.to_string())
                .bind(now.clone())
                .bind(now.clone())
                .bind(run_id);
        }
        query.execute(&mut *connection).await?;
    }
    sqlx::query("UPDATE runs SET processed = processed + ?, failed = failed + ? WHERE run_id = ?")
        .bind(done.len() as i64)
        .bind(failed.len() as i64)
        .bind(run_id)
        .execute(&mut *connection)
        .await?;
    Ok((done.len() as u64, failed.len() as u64))
}
