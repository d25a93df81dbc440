//! A stage's pending work and its results: the claim query and the batch writer.
//!
//! These two are the hot path (every frame crosses them twice), so they use rusqlite on
//! the same SQLite library as sqlx, each on its own connection in a blocking thread: sqlx's
//! SQLite driver copies every value and hands each row across threads, which cost 5 µs per
//! claimed frame (more than computing the sun's position); rusqlite reads and writes a
//! frame in under 1 µs. Both connections use the catalogue's pragmas.
//!
//! Pending for a stage = applicable frames without a row of the current configuration in the
//! stage's table, minus frames whose failure under the current configuration is permanent or
//! out of attempts (unless retrying failures). The runner walks pending frames in `frame_id`
//! order with a cursor, so one run never hands out a frame twice. Every batch of results is
//! one transaction that keeps this invariant: a frame has a result row or a failure row for a
//! stage, never both.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rusqlite::types::ToSqlOutput;
use rusqlite::{Connection, OpenFlags, TransactionBehavior, params};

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
    /// Claim frames' file paths (stages that read files).
    pub with_path: bool,
    /// Claim the sun stage's altitude (stages that use it).
    pub with_sun: bool,
    /// Restrict to these trips (keys); empty means all.
    pub trip_keys: Vec<i64>,
    pub retry_failed: bool,
    pub max_attempts: u32,
}

impl Selection {
    /// The `FROM ... WHERE` shared by the claim and count queries. Parameters: ?1 config id,
    /// ?2 stage name, ?3 max attempts, ?4 retry all failures.
    fn sql_from_where(&self) -> String {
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

#[derive(Debug, thiserror::Error)]
#[error("catalogue {path}: {source}")]
pub struct StageIoError {
    path: PathBuf,
    source: rusqlite::Error,
}

impl Catalogue {
    /// How many frames are pending for the selection.
    pub async fn count_pending(&self, selection: &Selection) -> Result<u64, CatalogueError> {
        let sql = format!("SELECT count(*) {}", selection.sql_from_where());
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

    /// Opens the claim and write connections for one stage run.
    pub fn stage_io(&self, selection: Selection) -> Result<StageIo, StageIoError> {
        let path = self.path().to_path_buf();
        let open = || open_connection(&path).map_err(|source| StageIoError { path: path.clone(), source });
        Ok(StageIo {
            inner: Arc::new(StageIoInner {
                claim_sql: claim_sql(&selection),
                upsert_sql: upsert_sql(selection.table),
                selection,
                reader: Mutex::new(open()?),
                writer: Mutex::new(open()?),
                names: Mutex::default(),
                path: path.clone(),
            }),
        })
    }
}

pub(super) fn open_connection(path: &Path) -> rusqlite::Result<Connection> {
    let connection =
        Connection::open_with_flags(path, OpenFlags::SQLITE_OPEN_READ_WRITE | OpenFlags::SQLITE_OPEN_NO_MUTEX)?;
    connection.busy_timeout(Duration::from_secs(60))?;
    connection.pragma_update(None, "synchronous", "NORMAL")?;
    connection.pragma_update(None, "foreign_keys", "ON")?;
    connection.pragma_update(None, "cache_size", "-32000")?;
    Ok(connection)
}

/// Claims and writes for one stage; cheap to clone into tasks.
#[derive(Clone)]
pub struct StageIo {
    inner: Arc<StageIoInner>,
}

struct StageIoInner {
    selection: Selection,
    claim_sql: String,
    upsert_sql: String,
    reader: Mutex<Connection>,
    writer: Mutex<Connection>,
    /// Trip and sensor names by key (they never change once a key exists).
    names: Mutex<Names>,
    path: PathBuf,
}

#[derive(Default)]
struct Names {
    trips: HashMap<i64, Arc<str>>,
    sensors: HashMap<i64, Arc<str>>,
}

fn claim_sql(selection: &Selection) -> String {
    format!(
        "SELECT f.frame_id, f.trip_pk, f.sensor_pk, f.kind, f.time_ns, f.lat, f.lon, f.alt_m,
                f.heading_deg, {path}, x.frame_id IS NOT NULL, {sun}
         {from_where} AND f.frame_id > ?5
         ORDER BY f.frame_id LIMIT ?6",
        path = if selection.with_path { "f.path" } else { "NULL" },
        sun =
            if selection.with_sun { "(SELECT altitude_deg FROM sun WHERE sun.frame_id = f.frame_id)" } else { "NULL" },
        from_where = selection.sql_from_where(),
    )
}

fn upsert_sql(table: &StageTable) -> String {
    let updates: Vec<String> =
        ["config_id", "run_id"].iter().chain(table.columns).map(|c| format!("{c} = excluded.{c}")).collect();
    format!(
        "INSERT INTO {name} (frame_id, config_id, run_id, {columns}) VALUES ({marks})
         ON CONFLICT (frame_id) DO UPDATE SET {updates}",
        name = table.name,
        columns = table.columns.join(", "),
        marks = vec!["?"; 3 + table.columns.len()].join(", "),
        updates = updates.join(", "),
    )
}

impl rusqlite::ToSql for Value {
    fn to_sql(&self) -> rusqlite::Result<ToSqlOutput<'_>> {
        Ok(match self {
            Value::Null => ToSqlOutput::from(rusqlite::types::Null),
            Value::Integer(v) => ToSqlOutput::from(*v),
            Value::Real(v) => ToSqlOutput::from(*v),
            Value::Text(v) => ToSqlOutput::from(v.as_str()),
        })
    }
}

impl StageIo {
    /// Up to `limit` pending frames with `frame_id > after`, in `frame_id` order.
    pub async fn pending_batch(&self, after: i64, limit: usize) -> Result<Vec<ClaimedFrame>, StageIoError> {
        let inner = Arc::clone(&self.inner);
        let result = tokio::task::spawn_blocking(move || inner.pending_batch(after, limit)).await;
        result.unwrap_or_else(|e| std::panic::resume_unwind(e.into_panic()))
    }

    /// Writes one batch of outcomes in one transaction: result rows upserted, failure rows
    /// upserted (attempts counted per configuration), the run's counts advanced.
    /// `clear_failures`: some frames of the batch had failure rows (deleted on success).
    pub async fn write_outcomes(
        &self,
        run_id: i64,
        outcomes: Vec<FrameOutcome>,
        clear_failures: bool,
    ) -> Result<(u64, u64), StageIoError> {
        let inner = Arc::clone(&self.inner);
        let result = tokio::task::spawn_blocking(move || inner.write_outcomes(run_id, &outcomes, clear_failures)).await;
        result.unwrap_or_else(|e| std::panic::resume_unwind(e.into_panic()))
    }
}

impl StageIoInner {
    fn error(&self, source: rusqlite::Error) -> StageIoError {
        StageIoError { path: self.path.clone(), source }
    }

    fn pending_batch(&self, after: i64, limit: usize) -> Result<Vec<ClaimedFrame>, StageIoError> {
        let connection = self.reader.lock().expect("not poisoned");
        let claimed = self.claim(&connection, after, limit).map_err(|e| self.error(e))?;
        Ok(claimed)
    }

    fn claim(&self, connection: &Connection, after: i64, limit: usize) -> rusqlite::Result<Vec<ClaimedFrame>> {
        let selection = &self.selection;
        let mut statement = connection.prepare_cached(&self.claim_sql)?;
        let mut rows = statement.query(params![
            selection.config_id,
            selection.stage,
            selection.max_attempts,
            selection.retry_failed,
            after,
            limit as i64
        ])?;
        let mut names = self.names.lock().expect("not poisoned");
        let mut claimed = Vec::with_capacity(limit);
        while let Some(row) = rows.next()? {
            let kind: String = row.get(3)?;
            let kind = kind
                .parse::<FrameKind>()
                .map_err(|e| rusqlite::Error::FromSqlConversionFailure(3, rusqlite::types::Type::Text, e.into()))?;
            claimed.push(ClaimedFrame {
                frame: Frame {
                    frame_id: row.get(0)?,
                    trip_id: names.trip(connection, row.get(1)?)?,
                    sensor: names.sensor(connection, row.get(2)?)?,
                    kind,
                    time: UtcNanos(row.get(4)?),
                    lat: row.get(5)?,
                    lon: row.get(6)?,
                    alt_m: row.get(7)?,
                    heading_deg: row.get(8)?,
                    path: row.get(9)?,
                    sun_altitude_deg: row.get(11)?,
                },
                had_failure: row.get(10)?,
            });
        }
        Ok(claimed)
    }

    fn write_outcomes(
        &self,
        run_id: i64,
        outcomes: &[FrameOutcome],
        clear_failures: bool,
    ) -> Result<(u64, u64), StageIoError> {
        let mut connection = self.writer.lock().expect("not poisoned");
        let transaction =
            connection.transaction_with_behavior(TransactionBehavior::Immediate).map_err(|e| self.error(e))?;
        let counts = self.write_in(&transaction, run_id, outcomes, clear_failures).map_err(|e| self.error(e))?;
        transaction.commit().map_err(|e| self.error(e))?;
        Ok(counts)
    }

    fn write_in(
        &self,
        transaction: &rusqlite::Transaction<'_>,
        run_id: i64,
        outcomes: &[FrameOutcome],
        clear_failures: bool,
    ) -> rusqlite::Result<(u64, u64)> {
        let selection = &self.selection;
        let table = selection.table;
        let config_id = selection.config_id.expect("a run has a stage configuration");
        let (mut done, mut failed) = (0_u64, 0_u64);
        let mut upsert = transaction.prepare_cached(&self.upsert_sql)?;
        let mut clear = transaction.prepare_cached("DELETE FROM failures WHERE frame_id = ? AND stage = ?")?;
        let now = now_text();
        for outcome in outcomes {
            match outcome {
                FrameOutcome::Done { frame_id, values } => {
                    if values.len() != table.columns.len() {
                        return Err(rusqlite::Error::InvalidParameterCount(values.len() + 3, table.columns.len() + 3));
                    }
                    let head: [&dyn rusqlite::ToSql; 3] = [frame_id, &config_id, &run_id];
                    upsert.execute(rusqlite::params_from_iter(
                        head.into_iter().chain(values.iter().map(|v| v as &dyn rusqlite::ToSql)),
                    ))?;
                    if clear_failures {
                        clear.execute(params![frame_id, selection.stage])?;
                    }
                    done += 1;
                }
                FrameOutcome::Failed { frame_id, error, retryable } => {
                    // A frame the current configuration cannot annotate loses its outdated
                    // row, so that `labels` never shows a value this configuration would
                    // not produce.
                    transaction
                        .prepare_cached(&format!("DELETE FROM {} WHERE frame_id = ?", table.name))?
                        .execute([frame_id])?;
                    transaction
                        .prepare_cached(
                            "INSERT INTO failures (frame_id, stage, config_id, attempts, retryable, last_error,
                                                   first_failed_at, last_failed_at, last_run_id)
                             VALUES (?1, ?2, ?3, 1, ?4, ?5, ?6, ?6, ?7)
                             ON CONFLICT (frame_id, stage) DO UPDATE SET
                                 attempts = CASE WHEN failures.config_id = excluded.config_id
                                                 THEN failures.attempts + 1 ELSE 1 END,
                                 config_id = excluded.config_id,
                                 retryable = excluded.retryable,
                                 last_error = excluded.last_error,
                                 last_failed_at = excluded.last_failed_at,
                                 last_run_id = excluded.last_run_id",
                        )?
                        .execute(params![frame_id, selection.stage, config_id, retryable, error, now, run_id])?;
                    failed += 1;
                }
            }
        }
        transaction
            .prepare_cached("UPDATE runs SET processed = processed + ?, failed = failed + ? WHERE run_id = ?")?
            .execute(params![done as i64, failed as i64, run_id])?;
        Ok((done, failed))
    }
}

impl Names {
    fn trip(&mut self, connection: &Connection, key: i64) -> rusqlite::Result<Arc<str>> {
        Self::lookup(&mut self.trips, connection, "SELECT trip_id FROM trips WHERE trip_pk = ?", key)
    }

    fn sensor(&mut self, connection: &Connection, key: i64) -> rusqlite::Result<Arc<str>> {
        Self::lookup(&mut self.sensors, connection, "SELECT name FROM sensors WHERE sensor_pk = ?", key)
    }

    fn lookup(
        cache: &mut HashMap<i64, Arc<str>>,
        connection: &Connection,
        sql: &str,
        key: i64,
    ) -> rusqlite::Result<Arc<str>> {
        if let Some(name) = cache.get(&key) {
            return Ok(Arc::clone(name));
        }
        let name: String = connection.prepare_cached(sql)?.query_row([key], |row| row.get(0))?;
        let name: Arc<str> = Arc::from(name);
        cache.insert(key, Arc::clone(&name));
        Ok(name)
    }
}
