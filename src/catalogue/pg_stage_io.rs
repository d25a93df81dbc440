//! A stage's claims and writes on PostgreSQL, shared by any number of workers.
//!
//! A claim takes pending frames with `FOR NO KEY UPDATE SKIP LOCKED` (claimers running at the
//! same moment skip each other's candidates instead of waiting) and records a lease per frame
//! in `leases`; the lease table's primary key is what decides, so a frame is never held by two
//! workers at once. A lease is live while its run's heartbeat (sent every third of the run's
//! lease) is fresh: a worker that dies stops beating, and once its lease time has passed its
//! frames are claimable again. The heartbeat updates the run's one row, never the leases, so
//! it cannot deadlock with claims and writes. A write keeps only the frames the worker still
//! holds (deleting their leases in the same transaction), so each frame's result is written
//! once.
//!
//! A worker first walks the pending frames past its cursor, as on SQLite; when none is left
//! there it looks again from the start (frames whose lease ran out), and while other workers
//! hold live leases it waits for them, so that a killed worker's frames are finished by the
//! survivors. Frames that failed in this run are not claimed again by it (later runs retry
//! them, as on SQLite). Lost connections (a server restart) are retried with backoff.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use sqlx::postgres::PgPool;
use sqlx::{PgConnection, Row};

use super::now_text;
use super::stage_io::{ClaimedFrame, Selection, StageIoError};
use crate::frame::{Frame, FrameKind};
use crate::stage::{FrameOutcome, Value};
use crate::timescale::UtcNanos;

/// Result rows per INSERT (PostgreSQL allows 65,535 parameters).
const MAX_PARAMETERS: usize = 60_000;
/// How long a lost connection is retried before the run gives up.
const RECONNECT_FOR: Duration = Duration::from_secs(120);

#[derive(Clone)]
pub struct PgStageIo {
    inner: Arc<Inner>,
}

struct Inner {
    pool: PgPool,
    path: PathBuf,
    selection: Selection,
    run_id: i64,
    lease: Duration,
    claim_sql: String,
    /// Which of the claimed frames ($5) are no longer pending, seen afresh.
    done_sql: String,
    /// Whether any frame is pending, leased or not.
    remaining_sql: String,
    count_sql: String,
    /// `::type` per stage column, for typed parameters (NULLs included).
    casts: Vec<&'static str>,
    names: Mutex<HashMap<(bool, i64), Arc<str>>>,
    /// Frames claimed and not yet written: this run's leases on other frames are orphans
    /// (a claim whose reply a lost connection swallowed).
    in_flight: Mutex<std::collections::HashSet<i64>>,
    heartbeat: tokio::task::JoinHandle<()>,
}

impl Drop for Inner {
    fn drop(&mut self) {
        self.heartbeat.abort();
    }
}

/// Whether an error means the connection went away (worth retrying), not a bad query.
fn is_connection_loss(error: &sqlx::Error) -> bool {
    match error {
        sqlx::Error::Io(_) | sqlx::Error::PoolTimedOut | sqlx::Error::PoolClosed | sqlx::Error::Protocol(_) => true,
        sqlx::Error::Database(e) => {
            // Class 08: connection exceptions; 57P01-57P03: the server shutting down or starting.
            e.code().is_some_and(|code| code.starts_with("08") || matches!(&*code, "57P01" | "57P02" | "57P03"))
        }
        _ => false,
    }
}

impl PgStageIo {
    pub(super) async fn new(
        pool: PgPool,
        path: PathBuf,
        selection: Selection,
        run_id: i64,
        lease: Duration,
    ) -> Result<PgStageIo, StageIoError> {
        let error = |source| StageIoError::Postgres { path: path.clone(), source };
        let types: Vec<(String, String)> = sqlx::query(
            "SELECT column_name::text, data_type::text FROM information_schema.columns
             WHERE table_schema = current_schema() AND table_name = $1",
        )
        .bind(selection.table.name)
        .fetch_all(&pool)
        .await
        .map_err(error)?
        .iter()
        .map(|row| (row.get(0), row.get(1)))
        .collect();
        let casts = selection
            .table
            .columns
            .iter()
            .map(|column| match types.iter().find(|(name, _)| name == column).map(|(_, t)| t.as_str()) {
                Some("bigint") => Ok("::bigint"),
                Some("double precision") => Ok("::double precision"),
                Some("text") => Ok("::text"),
                Some("bytea") => Ok("::bytea"),
                other => Err(error(sqlx::Error::Protocol(format!(
                    "column {}.{column} has type {other:?}, which the PostgreSQL writer does not know",
                    selection.table.name
                )))),
            })
            .collect::<Result<Vec<_>, _>>()?;
        // The first beat before the first claim: the run's lease time is what others judge by.
        beat(&pool, run_id, selection.stage, lease).await.map_err(error)?;
        let heartbeat = tokio::spawn(heartbeat(pool.clone(), run_id, selection.stage, lease));
        Ok(PgStageIo {
            inner: Arc::new(Inner {
                claim_sql: claim_sql(&selection),
                done_sql: done_sql(&selection),
                remaining_sql: remaining_sql(&selection),
                count_sql: format!("SELECT count(*) {}", where_with_run(&selection, "$5", None)),
                casts,
                pool,
                path,
                selection,
                run_id,
                lease,
                names: Mutex::default(),
                in_flight: Mutex::default(),
                heartbeat,
            }),
        })
    }

    fn error(&self, source: sqlx::Error) -> StageIoError {
        StageIoError::Postgres { path: self.inner.path.clone(), source }
    }

    /// Runs `attempt` until it succeeds, fails for another reason than a lost connection,
    /// or connections have been failing for [`RECONNECT_FOR`].
    async fn retrying<T, F, Fut>(&self, what: &str, mut attempt: F) -> Result<T, StageIoError>
    where
        F: FnMut() -> Fut,
        Fut: std::future::Future<Output = Result<T, sqlx::Error>>,
    {
        let started = std::time::Instant::now();
        let mut delay = Duration::from_millis(200);
        loop {
            match attempt().await {
                Ok(value) => return Ok(value),
                Err(e) if is_connection_loss(&e) && started.elapsed() < RECONNECT_FOR => {
                    tracing::warn!("{what}: the connection to PostgreSQL was lost ({e}); retrying in {delay:?}");
                    tokio::time::sleep(delay).await;
                    delay = (delay * 2).min(Duration::from_secs(5));
                }
                Err(e) => return Err(self.error(e)),
            }
        }
    }

    pub(super) async fn pending_batch(&self, after: i64, limit: usize) -> Result<Vec<ClaimedFrame>, StageIoError> {
        let mut after = after;
        // Whether this pass started from the first frame (then reaching the end means no frame
        // is claimable now).
        let mut from_start = after == 0;
        loop {
            let (claimed, scanned_to) = self.retrying("claiming frames", || self.claim(after, limit)).await?;
            if !claimed.is_empty() {
                self.inner.in_flight.lock().expect("not poisoned").extend(claimed.iter().map(|c| c.frame.frame_id));
                return Ok(claimed);
            }
            if let Some(last) = scanned_to {
                after = last; // every candidate went to another worker: look further
                continue;
            }
            if !from_start {
                // Frames behind the cursor whose lease ran out, or that others gave back.
                (after, from_start) = (0, true);
                continue;
            }
            if self.release_orphans().await? > 0 {
                (after, from_start) = (0, true);
                continue;
            }
            // Nothing claimable now. Done when nothing is pending at all; otherwise the rest
            // is held by other workers (done when they write it, ours once their heartbeat
            // stops) or was being claimed at this very moment (skipped as locked).
            let inner = &self.inner;
            let selection = &inner.selection;
            let remaining: bool = self
                .retrying("looking for pending frames", || {
                    sqlx::query_scalar(sqlx::AssertSqlSafe(inner.remaining_sql.as_str()))
                        .bind(selection.config_id)
                        .bind(selection.stage)
                        .bind(i64::from(selection.max_attempts))
                        .bind(selection.retry_failed)
                        .bind(inner.run_id)
                        .fetch_one(&inner.pool)
                })
                .await?;
            if !remaining {
                return Ok(Vec::new());
            }
            tracing::debug!(stage = selection.stage, "pending frames are held by other workers; waiting");
            tokio::time::sleep((inner.lease / 4).clamp(Duration::from_millis(200), Duration::from_secs(2))).await;
            (after, from_start) = (0, true);
        }
    }

    /// Claims up to `limit` frames past `after`; also returns the last candidate's id, `None`
    /// when there was no candidate (the frames a claim lost to other workers' concurrent
    /// claims, or found done, are behind it).
    async fn claim(&self, after: i64, limit: usize) -> Result<(Vec<ClaimedFrame>, Option<i64>), sqlx::Error> {
        let inner = &self.inner;
        let selection = &inner.selection;
        let mut transaction = inner.pool.begin().await?;
        let mut rows = sqlx::query(sqlx::AssertSqlSafe(inner.claim_sql.as_str()))
            .bind(selection.config_id)
            .bind(selection.stage)
            .bind(i64::from(selection.max_attempts))
            .bind(selection.retry_failed)
            .bind(after)
            .bind(limit as i64)
            .bind(inner.run_id)
            .fetch_all(&mut *transaction)
            .await?;
        let scanned_to = rows.last().map(|row| row.get::<i64, _>(0));
        rows.retain(|row| row.get::<bool, _>(12));
        // The claim's snapshot is as old as the statement: another worker may have claimed,
        // annotated and released a frame after it was taken, so the frame looked free. A second
        // statement sees everything committed before it (READ COMMITTED), and a frame whose
        // lease this claim could insert had been released before: its result, if any, is
        // visible now. Those frames are given back.
        if !rows.is_empty() {
            let ids: Vec<i64> = rows.iter().map(|row| row.get::<i64, _>(0)).collect();
            let done: std::collections::HashSet<i64> = sqlx::query_scalar(sqlx::AssertSqlSafe(inner.done_sql.as_str()))
                .bind(selection.config_id)
                .bind(selection.stage)
                .bind(i64::from(selection.max_attempts))
                .bind(selection.retry_failed)
                .bind(&ids)
                .bind(inner.run_id)
                .fetch_all(&mut *transaction)
                .await?
                .into_iter()
                .collect();
            if !done.is_empty() {
                let done_ids: Vec<i64> = done.iter().copied().collect();
                sqlx::query("DELETE FROM leases WHERE stage = $1 AND run_id = $2 AND frame_id = ANY($3)")
                    .bind(selection.stage)
                    .bind(inner.run_id)
                    .bind(&done_ids)
                    .execute(&mut *transaction)
                    .await?;
                rows.retain(|row| !done.contains(&row.get::<i64, _>(0)));
            }
        }
        transaction.commit().await?;
        let mut claimed = Vec::with_capacity(rows.len());
        for row in &rows {
            let kind: String = row.get(3);
            let kind = kind.parse::<FrameKind>().map_err(sqlx::Error::Protocol)?;
            claimed.push(ClaimedFrame {
                frame: Frame {
                    frame_id: row.get(0),
                    trip_id: self.name(true, row.get(1)).await?,
                    sensor: self.name(false, row.get(2)).await?,
                    kind,
                    time: UtcNanos(row.get(4)),
                    lat: row.get(5),
                    lon: row.get(6),
                    alt_m: row.get(7),
                    heading_deg: row.get(8),
                    path: if selection.with_path { row.get(9) } else { None },
                    sun_altitude_deg: if selection.with_sun { row.get(11) } else { None },
                },
                had_failure: row.get(10),
            });
        }
        Ok((claimed, scanned_to))
    }

    /// A trip's or sensor's name by key (they never change once a key exists).
    async fn name(&self, trip: bool, key: i64) -> Result<Arc<str>, sqlx::Error> {
        if let Some(name) = self.inner.names.lock().expect("not poisoned").get(&(trip, key)) {
            return Ok(Arc::clone(name));
        }
        let sql = if trip {
            "SELECT trip_id FROM trips WHERE trip_pk = $1"
        } else {
            "SELECT name FROM sensors WHERE sensor_pk = $1"
        };
        let name: String = sqlx::query_scalar(sql).bind(key).fetch_one(&self.inner.pool).await?;
        let name: Arc<str> = name.into();
        self.inner.names.lock().expect("not poisoned").insert((trip, key), Arc::clone(&name));
        Ok(name)
    }

    /// Pending frames now, less those other workers hold.
    pub(super) async fn count_pending(&self) -> Result<u64, StageIoError> {
        let inner = &self.inner;
        let selection = &inner.selection;
        let count: i64 = self
            .retrying("counting pending frames", || {
                sqlx::query_scalar(sqlx::AssertSqlSafe(inner.count_sql.as_str()))
                    .bind(selection.config_id)
                    .bind(selection.stage)
                    .bind(i64::from(selection.max_attempts))
                    .bind(selection.retry_failed)
                    .bind(inner.run_id)
                    .fetch_one(&inner.pool)
            })
            .await?;
        Ok(count as u64)
    }

    pub(super) async fn write_outcomes(
        &self,
        outcomes: Vec<FrameOutcome>,
        clear_failures: bool,
    ) -> Result<(u64, u64), StageIoError> {
        let counts = self
            .retrying("writing results", || async {
                let mut transaction = self.inner.pool.begin().await?;
                let counts = self.write_in(&mut transaction, &outcomes, clear_failures).await?;
                transaction.commit().await?;
                Ok(counts)
            })
            .await?;
        let mut in_flight = self.inner.in_flight.lock().expect("not poisoned");
        for outcome in &outcomes {
            in_flight.remove(&outcome.frame_id());
        }
        Ok(counts)
    }

    async fn write_in(
        &self,
        connection: &mut PgConnection,
        outcomes: &[FrameOutcome],
        clear_failures: bool,
    ) -> Result<(u64, u64), sqlx::Error> {
        let inner = &self.inner;
        let selection = &inner.selection;
        let table = selection.table;
        let config_id = selection.config_id.expect("a run has a stage configuration");
        // Only frames this run still holds: a frame whose lease ran out and was claimed by
        // another worker is that worker's to write (and a deleted frame has no lease).
        let ids: Vec<i64> = outcomes.iter().map(FrameOutcome::frame_id).collect();
        let held: std::collections::HashSet<i64> = sqlx::query_scalar(
            "DELETE FROM leases WHERE stage = $1 AND run_id = $2 AND frame_id = ANY($3) RETURNING frame_id",
        )
        .bind(selection.stage)
        .bind(inner.run_id)
        .bind(&ids)
        .fetch_all(&mut *connection)
        .await?
        .into_iter()
        .collect();
        if held.len() < ids.len() {
            tracing::warn!(
                stage = selection.stage,
                frames = ids.len() - held.len(),
                "results for frames no longer leased to this worker (lease ran out, or frame deleted) are dropped"
            );
        }
        let mut rows: Vec<(i64, &[Value])> = Vec::new();
        let mut done_ids = Vec::new();
        let mut failed: Vec<(i64, &str, bool)> = Vec::new();
        for outcome in outcomes.iter().filter(|o| held.contains(&o.frame_id())) {
            match outcome {
                FrameOutcome::Done { frame_id, values } => {
                    if values.len() != table.columns.len() {
                        return Err(sqlx::Error::Protocol(format!(
                            "{} values for the {} columns of {}",
                            values.len(),
                            table.columns.len(),
                            table.name
                        )));
                    }
                    rows.push((*frame_id, values));
                    done_ids.push(*frame_id);
                }
                FrameOutcome::Failed { frame_id, error, retryable } => failed.push((*frame_id, error, *retryable)),
            }
        }
        let per_row = 3 + table.columns.len();
        for chunk in rows.chunks((MAX_PARAMETERS / per_row).max(1)) {
            self.upsert(connection, chunk, config_id).await?;
        }
        if clear_failures && !done_ids.is_empty() {
            sqlx::query("DELETE FROM failures WHERE stage = $1 AND frame_id = ANY($2)")
                .bind(selection.stage)
                .bind(&done_ids)
                .execute(&mut *connection)
                .await?;
        }
        if !failed.is_empty() {
            // As on SQLite: a frame this configuration cannot annotate loses its outdated row.
            let failed_ids: Vec<i64> = failed.iter().map(|f| f.0).collect();
            sqlx::query(sqlx::AssertSqlSafe(format!("DELETE FROM {} WHERE frame_id = ANY($1)", table.name)))
                .bind(&failed_ids)
                .execute(&mut *connection)
                .await?;
            let now = now_text();
            for (frame_id, error, retryable) in &failed {
                sqlx::query(
                    "INSERT INTO failures (frame_id, stage, config_id, attempts, retryable, last_error,
                                           first_failed_at, last_failed_at, last_run_id)
                     VALUES ($1, $2, $3, 1, $4, $5, $6, $6, $7)
                     ON CONFLICT (frame_id, stage) DO UPDATE SET
                         attempts = CASE WHEN failures.config_id = excluded.config_id
                                         THEN failures.attempts + 1 ELSE 1 END,
                         config_id = excluded.config_id,
                         retryable = excluded.retryable,
                         last_error = excluded.last_error,
                         last_failed_at = excluded.last_failed_at,
                         last_run_id = excluded.last_run_id",
                )
                .bind(frame_id)
                .bind(selection.stage)
                .bind(config_id)
                .bind(i64::from(*retryable))
                .bind(*error)
                .bind(&now)
                .bind(inner.run_id)
                .execute(&mut *connection)
                .await?;
            }
        }
        let (done, failed) = (done_ids.len() as u64, failed.len() as u64);
        sqlx::query(
            "UPDATE runs SET processed = processed + $1, failed = failed + $2, heartbeat_at = now() WHERE run_id = $3",
        )
        .bind(done as i64)
        .bind(failed as i64)
        .bind(inner.run_id)
        .execute(&mut *connection)
        .await?;
        Ok((done, failed))
    }

    async fn upsert(
        &self,
        connection: &mut PgConnection,
        rows: &[(i64, &[Value])],
        config_id: i64,
    ) -> Result<(), sqlx::Error> {
        let table = self.inner.selection.table;
        let per_row = 3 + table.columns.len();
        let values: Vec<String> = (0..rows.len())
            .map(|r| {
                let base = r * per_row;
                let mut row = vec![
                    format!("${}::bigint", base + 1),
                    format!("${}::bigint", base + 2),
                    format!("${}::bigint", base + 3),
                ];
                row.extend(self.inner.casts.iter().enumerate().map(|(c, cast)| format!("${}{cast}", base + 4 + c)));
                format!("({})", row.join(", "))
            })
            .collect();
        let updates: Vec<String> =
            ["config_id", "run_id"].iter().chain(table.columns).map(|c| format!("{c} = excluded.{c}")).collect();
        let sql = format!(
            "INSERT INTO {name} (frame_id, config_id, run_id, {columns}) VALUES {values}
             ON CONFLICT (frame_id) DO UPDATE SET {updates}",
            name = table.name,
            columns = table.columns.join(", "),
            values = values.join(", "),
            updates = updates.join(", "),
        );
        let mut query = sqlx::query(sqlx::AssertSqlSafe(sql));
        // Each parameter is bound as its column's type, NULLs included: a prepared statement is
        // reused for every batch of the same size, so its parameter types must not change.
        for (frame_id, row) in rows {
            query = query.bind(*frame_id).bind(config_id).bind(self.inner.run_id);
            for ((value, cast), column) in row.iter().zip(&self.inner.casts).zip(table.columns) {
                let mismatch =
                    || sqlx::Error::Protocol(format!("{}.{column} ({cast}) cannot hold {value:?}", table.name));
                query = match (*cast, value) {
                    ("::bigint", Value::Null) => query.bind(None::<i64>),
                    ("::bigint", Value::Integer(v)) => query.bind(Some(*v)),
                    ("::double precision", Value::Null) => query.bind(None::<f64>),
                    ("::double precision", Value::Real(v)) => query.bind(Some(*v)),
                    ("::double precision", Value::Integer(v)) => query.bind(Some(*v as f64)),
                    ("::text", Value::Null) => query.bind(None::<String>),
                    ("::text", Value::Text(v)) => query.bind(Some(v.to_string())),
                    ("::bytea", Value::Null) => query.bind(None::<Vec<u8>>),
                    ("::bytea", Value::Blob(v)) => query.bind(Some(v.to_vec())),
                    _ => return Err(mismatch()),
                };
            }
        }
        query.execute(&mut *connection).await?;
        Ok(())
    }

    /// Gives back this run's leases on frames it is not working on; how many.
    async fn release_orphans(&self) -> Result<usize, StageIoError> {
        let inner = &self.inner;
        let mine: Vec<i64> = self
            .retrying("looking for orphaned leases", || {
                sqlx::query_scalar("SELECT frame_id FROM leases WHERE stage = $1 AND run_id = $2")
                    .bind(inner.selection.stage)
                    .bind(inner.run_id)
                    .fetch_all(&inner.pool)
            })
            .await?;
        let orphans: Vec<i64> = {
            let in_flight = inner.in_flight.lock().expect("not poisoned");
            mine.into_iter().filter(|id| !in_flight.contains(id)).collect()
        };
        if !orphans.is_empty() {
            tracing::info!(stage = inner.selection.stage, frames = orphans.len(), "giving back leases of lost claims");
            self.retrying("giving back orphaned leases", || {
                sqlx::query("DELETE FROM leases WHERE stage = $1 AND run_id = $2 AND frame_id = ANY($3)")
                    .bind(inner.selection.stage)
                    .bind(inner.run_id)
                    .bind(&orphans)
                    .execute(&inner.pool)
            })
            .await?;
        }
        Ok(orphans.len())
    }

    /// Frees the leases this run still holds for the stage (batches abandoned by shutdown).
    pub(super) async fn release(&self) -> Result<(), StageIoError> {
        self.retrying("releasing leases", || async {
            sqlx::query("DELETE FROM leases WHERE stage = $1 AND run_id = $2")
                .bind(self.inner.selection.stage)
                .bind(self.inner.run_id)
                .execute(&self.inner.pool)
                .await
                .map(drop)
        })
        .await
    }
}

/// A lease is live (SQL, over the holder's run `h`): running, and its heartbeat fresh.
const LIVE: &str = "(h.status = 'running' AND h.heartbeat_at >= now() - make_interval(secs => h.lease_s))";

async fn beat(pool: &PgPool, run_id: i64, stage: &str, lease: Duration) -> Result<(), sqlx::Error> {
    sqlx::query("UPDATE runs SET heartbeat_at = now(), stage = $2, lease_s = $3 WHERE run_id = $1")
        .bind(run_id)
        .bind(stage)
        .bind(lease.as_secs_f64())
        .execute(pool)
        .await
        .map(drop)
}

/// Keeps the run's heartbeat fresh until the stage's I/O is dropped.
async fn heartbeat(pool: PgPool, run_id: i64, stage: &'static str, lease: Duration) {
    let period = (lease / 3).max(Duration::from_millis(100));
    loop {
        tokio::time::sleep(period).await;
        if let Err(e) = beat(&pool, run_id, stage, lease).await {
            tracing::warn!("heartbeat to PostgreSQL failed ({e}); retrying");
        }
    }
}

/// The pending frames' `FROM ... WHERE`: as on SQLite, and not leased by a live worker,
/// and not failed in this very run. Parameters: $1 config id, $2 stage, $3 max attempts,
/// $4 retry all failures, and `run` the run id's (the count's $5, the claim's $7).
///
/// With a `cursor` (claims), each `NOT EXISTS` is kept a per-frame primary-key probe
/// (`OFFSET 0` stops the planner from turning it into a join), so a claim walks `frames` in
/// key order from the cursor and stops at its limit, whatever the statistics say. Left to
/// itself the planner hashed whole tables (300 ms a claim at 200,000 frames), or, planning
/// while `leases` looked empty, scanned every lease for every frame.
fn where_with_run(selection: &Selection, run: &str, cursor: Option<&str>) -> String {
    let probe = if cursor.is_some() { "OFFSET 0" } else { "" };
    let trips = trips_sql(selection);
    format!(
        "FROM frames f
         WHERE f.kind IN ({kinds}) {trips}
           AND NOT EXISTS (SELECT 1 FROM {table} o WHERE o.frame_id = f.frame_id AND o.config_id = $1 {probe})
           AND NOT EXISTS ({excluding_failure} {probe})
           AND NOT EXISTS (SELECT 1 FROM leases l JOIN runs h ON h.run_id = l.run_id
                           WHERE l.stage = $2 AND l.frame_id = f.frame_id AND {LIVE} {probe})",
        table = selection.table.name,
        kinds = selection.kinds_sql(),
        excluding_failure = excluding_failure(run),
    )
}

/// A failure of frame `f` that keeps it from being claimed: failed in this run, or under
/// this configuration permanently or out of attempts (unless all failures are retried).
fn excluding_failure(run: &str) -> String {
    format!(
        "SELECT 1 FROM failures x WHERE x.frame_id = f.frame_id AND x.stage = $2
             AND (x.last_run_id = {run} OR (x.config_id = $1 AND NOT $4 AND NOT (x.retryable = 1 AND x.attempts < $3)))"
    )
}

/// Whether a frame is pending, leases aside. $1-$4 as in [`where_with_run`], $5 the run id.
fn remaining_sql(selection: &Selection) -> String {
    format!(
        "SELECT EXISTS (SELECT 1 FROM frames f WHERE f.kind IN ({kinds}) {trips}
             AND NOT EXISTS (SELECT 1 FROM {table} o WHERE o.frame_id = f.frame_id AND o.config_id = $1)
             AND NOT EXISTS ({excluding_failure}))",
        kinds = selection.kinds_sql(),
        trips = trips_sql(selection),
        table = selection.table.name,
        excluding_failure = excluding_failure("$5"),
    )
}

fn trips_sql(selection: &Selection) -> String {
    if selection.trip_keys.is_empty() {
        String::new()
    } else {
        let keys: Vec<String> = selection.trip_keys.iter().map(i64::to_string).collect();
        format!("AND f.trip_pk IN ({})", keys.join(", "))
    }
}

/// Of the frames $5, those no longer pending (a result of this configuration, or a failure
/// that excludes them). $1-$4 as in [`where_with_run`], $6 the run id.
fn done_sql(selection: &Selection) -> String {
    format!(
        "SELECT f.frame_id FROM frames f
         WHERE f.frame_id = ANY($5)
           AND (EXISTS (SELECT 1 FROM {table} o WHERE o.frame_id = f.frame_id AND o.config_id = $1)
                OR EXISTS ({excluding_failure}))",
        table = selection.table.name,
        excluding_failure = excluding_failure("$6"),
    )
}

/// The claim: candidates locked with SKIP LOCKED, leased (the lease's key decides between
/// racing workers: a lease row another worker has just taken over is live, and stays its),
/// returned with what the stage reads. $5 cursor, $6 limit, $7 run id.
fn claim_sql(selection: &Selection) -> String {
    format!(
        "WITH candidates AS (
             SELECT f.frame_id,
                    EXISTS (SELECT 1 FROM failures x WHERE x.frame_id = f.frame_id AND x.stage = $2) AS had_failure
             {from_where} AND f.frame_id > $5
             ORDER BY f.frame_id LIMIT $6
             FOR NO KEY UPDATE OF f SKIP LOCKED
         ), leased AS (
             INSERT INTO leases (stage, frame_id, run_id)
             SELECT $2, frame_id, $7 FROM candidates
             ON CONFLICT (stage, frame_id) DO UPDATE SET run_id = excluded.run_id
                 WHERE NOT EXISTS (SELECT 1 FROM runs h WHERE h.run_id = leases.run_id AND {LIVE})
             RETURNING frame_id
         )
         SELECT f.frame_id, f.trip_pk, f.sensor_pk, f.kind, f.time_ns, f.lat, f.lon, f.alt_m, f.heading_deg,
                f.path, c.had_failure, {sun}, leased.frame_id IS NOT NULL
         FROM candidates c JOIN frames f ON f.frame_id = c.frame_id
         LEFT JOIN leased ON leased.frame_id = c.frame_id
         {sun_join}
         ORDER BY f.frame_id",
        from_where = where_with_run(selection, "$7", Some("$5")),
        sun = if selection.with_sun { "s.altitude_deg" } else { "NULL::double precision" },
        sun_join = if selection.with_sun { "LEFT JOIN sun s ON s.frame_id = f.frame_id" } else { "" },
    )
}
