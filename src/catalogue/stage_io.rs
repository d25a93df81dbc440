//! A stage's pending work and its results: the claim query and the batch writer.
//!
//! These two are the hot path (every frame crosses them twice), so they use rusqlite on
//! the same SQLite library as sqlx, each on its own connection in a blocking thread: sqlx's
//! SQLite driver copies every value and hands each row across threads, which cost 5 µs per
//! claimed frame (more than computing the sun's position); rusqlite reads and writes a
//! frame in under 1 µs. Both connections use the catalogue's pragmas; the writer's differ
//! where it leaves work to others (foreign keys: [`deleted_frames`]; WAL checkpoints: the
//! claimer).
//!
//! Pending for a stage = applicable frames without a row of the current configuration in the
//! stage's table, minus frames whose failure under the current configuration is permanent or
//! out of attempts (unless retrying failures). The runner walks pending frames in `frame_id`
//! order with a cursor, so one run never hands out a frame twice. Every batch of results is
//! one transaction that keeps this invariant: a frame has a result row or a failure row for a
//! stage, never both.
//!
//! Past the stage's horizon (the highest frame id with a row or a failure of the stage when
//! the stage starts) every applicable frame is pending, so claims and counts there read
//! `frames` alone ([`Selection::horizon_sql`]).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rusqlite::types::ToSqlOutput;
use rusqlite::{Connection, OpenFlags, TransactionBehavior, params};

use super::pg_stage_io::PgStageIo;
use super::rollup::{self, CellDeltas, CellKey, STALE, StageMeasures};
use super::{Backend, Catalogue, now_text};
use crate::frame::{Frame, FrameKind};
use crate::stage::{Aggregate, FrameOutcome, StageTable, Value, Written};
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
    /// Claim the earlier stages' columns the stage needs ([`StageTable::needs`]).
    pub with_upstream: bool,
    /// Restrict to these trips (keys); empty means all.
    pub trip_keys: Vec<i64>,
    pub retry_failed: bool,
    pub max_attempts: u32,
}

impl Selection {
    /// The highest `frame_id` that has a row or a failure row of the stage (any
    /// configuration), 0 when none does. Parameter: ?2 stage name.
    ///
    /// Past it no frame can be excluded, so pending frames there are claimed without joining
    /// the stage's table and the failures: a fresh stage, or a nightly run over newly ingested
    /// frames (which get higher ids), costs one scan of `frames`. Rows that the run itself
    /// writes lie behind its cursor, so the horizon taken at the start stays valid.
    fn horizon_sql(&self) -> String {
        format!(
            "SELECT max(coalesce((SELECT max(frame_id) FROM {table}), 0),
                        coalesce((SELECT max(frame_id) FROM failures WHERE stage = ?2), 0))",
            table = self.table.name
        )
    }

    /// The `FROM ... WHERE` for frames past the horizon (see [`Self::horizon_sql`]).
    fn lean_from_where(&self, with_upstream: bool) -> String {
        format!(
            "FROM frames f {upstream} WHERE f.kind IN ({kinds}) {trips}",
            upstream = self.upstream_joins(with_upstream),
            kinds = self.kinds_sql(),
            trips = self.trips_sql(),
        )
    }

    /// The joins of the needed upstream tables (`n0`, `n1`, ...; a join costs half what a
    /// scalar subquery per frame does), if `with_upstream`.
    pub(super) fn upstream_joins(&self, with_upstream: bool) -> String {
        if !with_upstream {
            return String::new();
        }
        let joins: Vec<String> = (self.table.needs.iter().enumerate())
            .map(|(i, need)| format!("LEFT JOIN {table} n{i} ON n{i}.frame_id = f.frame_id", table = need.table))
            .collect();
        joins.join(" ")
    }

    /// The claimed upstream columns, after the frame's (`, n0.col, ...`; empty without).
    pub(super) fn upstream_columns(&self) -> String {
        if !self.with_upstream {
            return String::new();
        }
        (self.table.needs.iter().enumerate()).map(|(i, need)| format!(", n{i}.{}", need.column)).collect()
    }

    /// How many upstream columns a claimed row carries.
    pub(super) fn upstream_count(&self) -> usize {
        if self.with_upstream { self.table.needs.len() } else { 0 }
    }

    pub(super) fn kinds_sql(&self) -> String {
        let kinds: Vec<String> = self.kinds.iter().map(|k| format!("'{}'", k.as_str())).collect();
        kinds.join(", ")
    }

    pub(super) fn trips_sql(&self) -> String {
        // Unary `+` keeps SQLite from choosing the trip index and sorting every batch.
        if self.trip_keys.is_empty() {
            String::new()
        } else {
            let keys: Vec<String> = self.trip_keys.iter().map(i64::to_string).collect();
            format!("AND +f.trip_pk IN ({})", keys.join(", "))
        }
    }

    /// The `FROM ... WHERE` shared by the claim and count queries before the horizon.
    /// Parameters: ?1 config id, ?2 stage name, ?3 max attempts, ?4 retry all failures.
    /// `with_upstream`: also join the needed upstream tables ([`Self::upstream_joins`]).
    fn sql_from_where(&self, with_upstream: bool) -> String {
        format!(
            "FROM frames f
             LEFT JOIN {table} o ON o.frame_id = f.frame_id
             LEFT JOIN failures x ON x.frame_id = f.frame_id AND x.stage = ?2 {upstream}
             WHERE f.kind IN ({kinds}) {trips}
               AND (o.frame_id IS NULL OR o.config_id IS NOT ?1)
               AND (x.frame_id IS NULL OR x.config_id IS NOT ?1 OR ?4 OR (x.retryable AND x.attempts < ?3))",
            table = self.table.name,
            kinds = self.kinds_sql(),
            trips = self.trips_sql(),
            upstream = self.upstream_joins(with_upstream),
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
pub enum StageIoError {
    #[error("catalogue {path}: {source}")]
    Sqlite { path: PathBuf, source: rusqlite::Error },
    #[error("catalogue {path}: {source}")]
    Postgres { path: PathBuf, source: sqlx::Error },
}

/// Claims and writes for one stage run, on whichever database holds the catalogue; cheap to
/// clone into tasks.
#[derive(Clone)]
pub enum StageIo {
    Sqlite(SqliteStageIo),
    Postgres(PgStageIo),
}

impl StageIo {
    /// Up to `limit` pending frames in `frame_id` order: on SQLite past `after`; on
    /// PostgreSQL the next batch of the stage's shared cursor (or a stopped worker's).
    pub async fn pending_batch(&self, after: i64, limit: usize) -> Result<Vec<ClaimedFrame>, StageIoError> {
        match self {
            StageIo::Sqlite(io) => io.pending_batch(after, limit).await,
            StageIo::Postgres(io) => io.pending_batch(after, limit).await,
        }
    }

    /// See [`Selection::horizon_sql`] (0 on PostgreSQL, which claims by leases).
    pub fn horizon(&self) -> i64 {
        match self {
            StageIo::Sqlite(io) => io.horizon(),
            StageIo::Postgres(_) => 0,
        }
    }

    pub async fn count_pending_to_horizon(&self) -> Result<u64, StageIoError> {
        match self {
            StageIo::Sqlite(io) => io.count_pending_to_horizon().await,
            StageIo::Postgres(io) => io.count_pending().await,
        }
    }

    pub async fn count_pending_past_horizon(&self) -> Result<u64, StageIoError> {
        match self {
            StageIo::Sqlite(io) => io.count_pending_past_horizon().await,
            StageIo::Postgres(_) => Ok(0),
        }
    }

    /// Whether other workers may share the stage (a PostgreSQL catalogue).
    pub fn is_postgres(&self) -> bool {
        matches!(self, StageIo::Postgres(_))
    }

    /// The frames (written or failed) of each other worker on this stage now, by run id, for
    /// the stage-wide progress of a shared catalogue; `None` where a run is alone (SQLite).
    pub async fn others_on_stage(&self) -> Option<Result<Vec<(i64, u64)>, StageIoError>> {
        match self {
            StageIo::Sqlite(_) => None,
            StageIo::Postgres(io) => Some(io.others_on_stage().await),
        }
    }

    /// Writes one batch of outcomes in one transaction (see [`SqliteStageIo::write_outcomes`]);
    /// on PostgreSQL only the frames this run still holds leases on. `frames`: the claimed
    /// frames the outcomes are for, in their order.
    pub async fn write_outcomes(
        &self,
        run_id: i64,
        outcomes: Vec<FrameOutcome>,
        frames: Vec<Arc<[Frame]>>,
        clear_failures: bool,
    ) -> Result<Written, StageIoError> {
        match self {
            StageIo::Sqlite(io) => io.write_outcomes(run_id, outcomes, frames, clear_failures).await,
            StageIo::Postgres(io) => io.write_outcomes(outcomes, clear_failures).await,
        }
    }

    /// Gives back what the run still holds (PostgreSQL leases of abandoned batches).
    pub async fn release(&self) -> Result<(), StageIoError> {
        match self {
            StageIo::Sqlite(_) => Ok(()),
            StageIo::Postgres(io) => io.release().await,
        }
    }
}

impl Catalogue {
    /// Opens the claim and write connections for one stage run by `run_id`. `lease`: how
    /// long a PostgreSQL claim holds its frames without a heartbeat.
    pub async fn stage_io(&self, selection: Selection, run_id: i64, lease: Duration) -> Result<StageIo, StageIoError> {
        match &self.backend {
            Backend::Sqlite(_) => self.sqlite_stage_io(selection).map(StageIo::Sqlite),
            Backend::Postgres(pg) => {
                PgStageIo::new(pg.pool.clone(), self.path().to_path_buf(), selection, run_id, lease)
                    .await
                    .map(StageIo::Postgres)
            }
        }
    }
}

/// Where and when a pending frame was taken (what `run --plan` needs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PendingPosition {
    pub frame_id: i64,
    pub lat: Option<f64>,
    pub lon: Option<f64>,
    pub unix_seconds: f64,
}

/// A read-only walk over a stage's pending frames (`run --plan`): nothing is claimed or
/// leased, and on PostgreSQL the frames other workers hold are included.
pub enum PendingScan {
    Sqlite(SqliteStageIo),
    Postgres { pool: sqlx::PgPool, selection: Selection, path: PathBuf },
}

impl PendingScan {
    /// Up to `limit` pending frames after `after`, in key order.
    pub async fn positions(&self, after: i64, limit: usize) -> Result<Vec<PendingPosition>, StageIoError> {
        match self {
            PendingScan::Sqlite(io) => {
                let inner = Arc::clone(&io.inner);
                let result = tokio::task::spawn_blocking(move || inner.positions(after, limit)).await;
                result.unwrap_or_else(|e| std::panic::resume_unwind(e.into_panic()))
            }
            PendingScan::Postgres { pool, selection, path } => {
                super::pg_stage_io::pending_positions(pool, selection, after, limit)
                    .await
                    .map_err(|source| StageIoError::Postgres { path: path.clone(), source })
            }
        }
    }
}

impl Catalogue {
    pub fn pending_scan(&self, selection: Selection) -> Result<PendingScan, StageIoError> {
        match &self.backend {
            Backend::Sqlite(_) => self.sqlite_stage_io(selection).map(PendingScan::Sqlite),
            Backend::Postgres(pg) => {
                Ok(PendingScan::Postgres { pool: pg.pool.clone(), selection, path: self.path().to_path_buf() })
            }
        }
    }
}

impl Catalogue {
    /// Opens the claim and write connections for one stage run.
    fn sqlite_stage_io(&self, selection: Selection) -> Result<SqliteStageIo, StageIoError> {
        let path = self.path().to_path_buf();
        let open = || -> rusqlite::Result<_> {
            let reader = open_connection(&path)?;
            let writer = open_connection(&path)?;
            // See `deleted_frames` for why the writer does not enforce foreign keys itself.
            writer.pragma_update(None, "foreign_keys", "OFF")?;
            // The claimer checkpoints instead (see `StageIoInner::pending_batch`): the
            // writer is the one thread that every frame waits for.
            writer.pragma_update(None, "wal_autocheckpoint", 0)?;
            let writer_data_version: i64 = writer.query_row("PRAGMA data_version", [], |row| row.get(0))?;
            // ?1 (the configuration) is not used by the horizon query.
            let horizon: i64 =
                reader.query_row(&selection.horizon_sql(), params![rusqlite::types::Null, selection.stage], |row| {
                    row.get(0)
                })?;
            Ok((reader, writer, writer_data_version, horizon))
        };
        let (reader, writer, writer_data_version, horizon) =
            open().map_err(|source| StageIoError::Sqlite { path: path.clone(), source })?;
        Ok(SqliteStageIo {
            inner: Arc::new(StageIoInner {
                claim_sql: claim_sql(&selection, false),
                lean_claim_sql: claim_sql(&selection, true),
                positions_sql: positions_sql(&selection, false),
                lean_positions_sql: positions_sql(&selection, true),
                horizon,
                upsert_one_sql: upsert_sql(selection.table, 1),
                upsert_many_sql: upsert_sql(selection.table, ROWS_PER_INSERT),
                measures: StageMeasures::new(selection.table),
                add_cells_sql: rollup::add_stage_sql(selection.table),
                mark_dependents_sql: rollup::mark_dependents_sql(selection.table),
                selection,
                reader: Mutex::new(reader),
                writer: Mutex::new(writer),
                writer_data_version,
                others_wrote: AtomicBool::new(false),
                committed_rows: AtomicU64::new(0),
                checkpointed_rows: AtomicU64::new(0),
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

/// Claims and writes for one stage on SQLite; cheap to clone into tasks.
#[derive(Clone)]
pub struct SqliteStageIo {
    inner: Arc<StageIoInner>,
}

struct StageIoInner {
    selection: Selection,
    claim_sql: String,
    lean_claim_sql: String,
    /// The claim's selection, reading only where and when (`run --plan`, a stage's
    /// [`crate::stage::Stage::before_batches`]).
    positions_sql: String,
    lean_positions_sql: String,
    /// See [`Selection::horizon_sql`]; taken when the stage's claiming starts.
    horizon: i64,
    upsert_one_sql: String,
    upsert_many_sql: String,
    reader: Mutex<Connection>,
    writer: Mutex<Connection>,
    /// `PRAGMA data_version` of the writer when the stage began; see [`deleted_frames`].
    writer_data_version: i64,
    others_wrote: AtomicBool,
    /// Rows the writer has committed, and how many of them the claimer had when it last
    /// checkpointed the WAL.
    committed_rows: AtomicU64,
    checkpointed_rows: AtomicU64,
    /// Trip and sensor names by key (they never change once a key exists).
    names: Mutex<Names>,
    /// The stage's measures, for the rollup's deltas.
    measures: StageMeasures,
    add_cells_sql: String,
    mark_dependents_sql: Option<String>,
    path: PathBuf,
}

#[derive(Default)]
struct Names {
    trips: NameCache,
    sensors: NameCache,
}

#[derive(Default)]
struct NameCache {
    by_key: HashMap<i64, Arc<str>>,
    last: Option<(i64, Arc<str>)>,
}

/// The claim query: frames before the horizon with the joins that can exclude them, past it
/// without (`lean`). Parameters as in [`Selection::sql_from_where`], then ?5 the cursor and ?6
/// the batch size; the lean query uses only those two.
fn claim_sql(selection: &Selection, lean: bool) -> String {
    let (had_failure, from_where) = if lean {
        ("0", selection.lean_from_where(selection.with_upstream))
    } else {
        ("x.frame_id IS NOT NULL", selection.sql_from_where(selection.with_upstream))
    };
    format!(
        "SELECT f.frame_id, f.trip_pk, f.sensor_pk, f.kind, f.time_ns, f.lat, f.lon, f.alt_m,
                f.heading_deg, {path}, {had_failure} {upstream}
         {from_where} AND f.frame_id > ?5
         ORDER BY f.frame_id LIMIT ?6",
        path = if selection.with_path { "f.path" } else { "NULL" },
        upstream = selection.upstream_columns(),
    )
}

/// The parameters of [`claim_sql`] and [`positions_sql`]: ?1 to ?4 as in
/// [`Selection::sql_from_where`], ?5 the cursor, ?6 the batch size.
fn claim_params<'a>(selection: &'a Selection, after: &'a i64, limit: &'a i64) -> [&'a dyn rusqlite::ToSql; 6] {
    [&selection.config_id, &selection.stage, &selection.max_attempts, &selection.retry_failed, after, limit]
}

/// [`claim_sql`]'s selection, reading only the frame's id, position and time.
fn positions_sql(selection: &Selection, lean: bool) -> String {
    let from_where = if lean { selection.lean_from_where(false) } else { selection.sql_from_where(false) };
    format!("SELECT f.frame_id, f.lat, f.lon, f.time_ns {from_where} AND f.frame_id > ?5 ORDER BY f.frame_id LIMIT ?6")
}

/// An upsert of `rows` rows into the stage's table.
fn upsert_sql(table: &StageTable, rows: usize) -> String {
    let updates: Vec<String> = ["config_id", "run_id"]
        .into_iter()
        .chain(table.column_names())
        .map(|c| format!("{c} = excluded.{c}"))
        .collect();
    let row = format!("({})", vec!["?"; 3 + table.columns.len()].join(", "));
    format!(
        "INSERT INTO {name} (frame_id, config_id, run_id, {columns}) VALUES {values}
         ON CONFLICT (frame_id) DO UPDATE SET {updates}",
        name = table.name,
        columns = table.column_names().collect::<Vec<_>>().join(", "),
        values = vec![row; rows].join(", "),
        updates = updates.join(", "),
    )
}

/// A claimed SQLite value as a stage value.
fn value_of(value: rusqlite::types::ValueRef<'_>) -> Value {
    use rusqlite::types::ValueRef;
    match value {
        ValueRef::Null => Value::Null,
        ValueRef::Integer(v) => Value::Integer(v),
        ValueRef::Real(v) => Value::Real(v),
        ValueRef::Text(v) => Value::Text(String::from_utf8_lossy(v).into()),
        ValueRef::Blob(v) => Value::Blob(v.into()),
    }
}

impl rusqlite::ToSql for Value {
    fn to_sql(&self) -> rusqlite::Result<ToSqlOutput<'_>> {
        Ok(match self {
            Value::Null => ToSqlOutput::from(rusqlite::types::Null),
            Value::Integer(v) => ToSqlOutput::from(*v),
            Value::Real(v) => ToSqlOutput::from(*v),
            Value::Text(v) => ToSqlOutput::from(&**v),
            Value::Blob(v) => ToSqlOutput::from(&**v),
        })
    }
}

impl SqliteStageIo {
    /// Up to `limit` pending frames with `frame_id > after`, in `frame_id` order.
    pub async fn pending_batch(&self, after: i64, limit: usize) -> Result<Vec<ClaimedFrame>, StageIoError> {
        let inner = Arc::clone(&self.inner);
        let result = tokio::task::spawn_blocking(move || inner.pending_batch(after, limit)).await;
        result.unwrap_or_else(|e| std::panic::resume_unwind(e.into_panic()))
    }

    /// The highest frame id with a row or a failure of the stage when it started (0: none).
    pub fn horizon(&self) -> i64 {
        self.inner.horizon
    }

    /// Pending frames up to the horizon, counted now, before the run writes anything.
    pub async fn count_pending_to_horizon(&self) -> Result<u64, StageIoError> {
        let inner = Arc::clone(&self.inner);
        let sql = format!("SELECT count(*) {} AND f.frame_id <= ?5", inner.selection.sql_from_where(false));
        self.count(sql).await
    }

    /// Pending frames past the horizon: every applicable frame there, which the run's own
    /// writes cannot change, so this count may overlap the work (it is a scan of `frames`).
    pub async fn count_pending_past_horizon(&self) -> Result<u64, StageIoError> {
        let sql = format!("SELECT count(*) {} AND f.frame_id > ?5", self.inner.selection.lean_from_where(false));
        self.count(sql).await
    }

    /// Runs a count on a connection of its own, so that claims do not wait for it.
    async fn count(&self, sql: String) -> Result<u64, StageIoError> {
        let inner = Arc::clone(&self.inner);
        let result = tokio::task::spawn_blocking(move || {
            let selection = &inner.selection;
            let count = |connection: Connection| -> rusqlite::Result<i64> {
                connection.query_row(
                    &sql,
                    params![
                        selection.config_id,
                        selection.stage,
                        selection.max_attempts,
                        selection.retry_failed,
                        inner.horizon,
                    ],
                    |row| row.get(0),
                )
            };
            open_connection(&inner.path).and_then(count).map(|n| n as u64).map_err(|e| inner.error(e))
        })
        .await;
        result.unwrap_or_else(|e| std::panic::resume_unwind(e.into_panic()))
    }

    /// Writes one batch of outcomes in one transaction: result rows upserted, failure rows
    /// upserted (attempts counted per configuration), the run's counts advanced.
    /// `clear_failures`: some frames of the batch had failure rows (deleted on success).
    /// `frames`: the claimed frames, in the outcomes' order; each Done row's cell in the
    /// rollup comes from its frame (a row without one has its trip recomputed).
    pub async fn write_outcomes(
        &self,
        run_id: i64,
        outcomes: Vec<FrameOutcome>,
        frames: Vec<Arc<[Frame]>>,
        clear_failures: bool,
    ) -> Result<Written, StageIoError> {
        let inner = Arc::clone(&self.inner);
        let result =
            tokio::task::spawn_blocking(move || inner.write_outcomes(run_id, &outcomes, &frames, clear_failures)).await;
        result.unwrap_or_else(|e| std::panic::resume_unwind(e.into_panic()))
    }
}

impl StageIoInner {
    fn error(&self, source: rusqlite::Error) -> StageIoError {
        StageIoError::Sqlite { path: self.path.clone(), source }
    }

    fn pending_batch(&self, after: i64, limit: usize) -> Result<Vec<ClaimedFrame>, StageIoError> {
        let connection = self.reader.lock().expect("not poisoned");
        let claimed = self.claim(&connection, after, limit).map_err(|e| self.error(e))?;
        // Copies what the writer committed from the WAL into the database, off the writer's
        // thread; passive, so it never waits for the writer. About as often as SQLite's own
        // automatic checkpoint (every 1,000 pages): each one syncs the file.
        let committed = self.committed_rows.load(Ordering::Relaxed);
        if committed - self.checkpointed_rows.load(Ordering::Relaxed) >= ROWS_PER_CHECKPOINT {
            connection.query_row("PRAGMA wal_checkpoint(PASSIVE)", [], |_| Ok(())).map_err(|e| self.error(e))?;
            self.checkpointed_rows.store(committed, Ordering::Relaxed);
        }
        Ok(claimed)
    }

    fn positions(&self, after: i64, limit: usize) -> Result<Vec<PendingPosition>, StageIoError> {
        let selection = &self.selection;
        let connection = self.reader.lock().expect("not poisoned");
        let sql = if after >= self.horizon { &self.lean_positions_sql } else { &self.positions_sql };
        let read = || -> rusqlite::Result<Vec<PendingPosition>> {
            let mut statement = connection.prepare_cached(sql)?;
            let rows = statement.query_map(claim_params(selection, &after, &(limit as i64)), |row| {
                Ok(PendingPosition {
                    frame_id: row.get(0)?,
                    lat: row.get(1)?,
                    lon: row.get(2)?,
                    unix_seconds: UtcNanos(row.get(3)?).unix_seconds(),
                })
            })?;
            rows.collect()
        };
        read().map_err(|e| self.error(e))
    }

    fn claim(&self, connection: &Connection, after: i64, limit: usize) -> rusqlite::Result<Vec<ClaimedFrame>> {
        let selection = &self.selection;
        let sql = if after >= self.horizon { &self.lean_claim_sql } else { &self.claim_sql };
        let mut statement = connection.prepare_cached(sql)?;
        let mut rows = statement.query(claim_params(selection, &after, &(limit as i64)))?;
        let mut names = self.names.lock().expect("not poisoned");
        let mut claimed = Vec::with_capacity(limit);
        let upstream = selection.upstream_count();
        while let Some(row) = rows.next()? {
            let kind = row
                .get_ref(3)?
                .as_str()?
                .parse::<FrameKind>()
                .map_err(|e| rusqlite::Error::FromSqlConversionFailure(3, rusqlite::types::Type::Text, e.into()))?;
            claimed.push(ClaimedFrame {
                frame: Frame {
                    frame_id: row.get(0)?,
                    trip_pk: row.get(1)?,
                    trip_id: names.trip(connection, row.get(1)?)?,
                    sensor: names.sensor(connection, row.get(2)?)?,
                    kind,
                    time: UtcNanos(row.get(4)?),
                    lat: row.get(5)?,
                    lon: row.get(6)?,
                    alt_m: row.get(7)?,
                    heading_deg: row.get(8)?,
                    path: row.get(9)?,
                    upstream: (0..upstream)
                        .map(|i| Ok(value_of(row.get_ref(11 + i)?)))
                        .collect::<rusqlite::Result<_>>()?,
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
        frames: &[Arc<[Frame]>],
        clear_failures: bool,
    ) -> Result<Written, StageIoError> {
        let mut connection = self.writer.lock().expect("not poisoned");
        let transaction =
            connection.transaction_with_behavior(TransactionBehavior::Immediate).map_err(|e| self.error(e))?;
        let counts =
            self.write_in(&transaction, run_id, outcomes, frames, clear_failures).map_err(|e| self.error(e))?;
        transaction.commit().map_err(|e| self.error(e))?;
        self.committed_rows.fetch_add(outcomes.len() as u64, Ordering::Relaxed);
        Ok(counts)
    }

    fn write_in(
        &self,
        transaction: &rusqlite::Transaction<'_>,
        run_id: i64,
        outcomes: &[FrameOutcome],
        frames: &[Arc<[Frame]>],
        clear_failures: bool,
    ) -> rusqlite::Result<Written> {
        let selection = &self.selection;
        let table = selection.table;
        let config_id = selection.config_id.expect("a run has a stage configuration");
        let gone = if self.others_wrote(transaction)? { deleted_frames(transaction, outcomes)? } else { Vec::new() };
        if !gone.is_empty() {
            tracing::warn!(
                stage = selection.stage,
                frames = gone.len(),
                "frames deleted during the run; their results are dropped"
            );
        }
        let (mut done, mut failed, mut waiting) = (0_u64, 0_u64, 0_u64);
        let mut rows: Vec<(i64, &[Value])> = Vec::with_capacity(ROWS_PER_INSERT);
        let mut clear = transaction.prepare_cached("DELETE FROM failures WHERE frame_id = ? AND stage = ?")?;
        let now = now_text();
        let mut cells = CellDeltas::default();
        // The claimed frames, in the outcomes' order (one outcome per frame, see the runner).
        let mut claimed = frames.iter().flat_map(|batch| batch.iter()).peekable();
        for outcome in outcomes {
            let frame = claimed.next_if(|frame| frame.frame_id == outcome.frame_id());
            if gone.contains(&outcome.frame_id()) {
                continue;
            }
            match outcome {
                FrameOutcome::Done { frame_id, values } => {
                    if values.len() != table.columns.len() {
                        return Err(rusqlite::Error::InvalidParameterCount(values.len() + 3, table.columns.len() + 3));
                    }
                    match frame {
                        // The upstream values are those the frame was claimed with: the run
                        // lock keeps other runs from changing them before this write.
                        Some(frame) if self.measures.any() => {
                            let key = CellKey::of(frame.trip_pk, frame.time.0, frame.kind);
                            cells.add_row(&self.measures, key, values, &frame.upstream);
                        }
                        // Written without its frame: its trip is recomputed instead.
                        None if self.measures.any() => {
                            transaction
                                .prepare_cached(&format!(
                                    "INSERT OR IGNORE INTO {STALE} (trip_pk) SELECT trip_pk FROM frames WHERE frame_id = ?"
                                ))?
                                .execute([frame_id])?;
                        }
                        _ => {}
                    }
                    rows.push((*frame_id, values));
                    if rows.len() == ROWS_PER_INSERT {
                        self.upsert(transaction, &self.upsert_many_sql, &rows, config_id, run_id)?;
                        rows.clear();
                    }
                    if clear_failures {
                        clear.execute(params![frame_id, selection.stage])?;
                    }
                    done += 1;
                }
                FrameOutcome::Failed { .. } | FrameOutcome::Waiting { .. } => {
                    let (frame_id, error, retryable, attempt) = match outcome {
                        FrameOutcome::Failed { frame_id, error, retryable } => (frame_id, error, *retryable, 1),
                        FrameOutcome::Waiting { frame_id, reason } => (frame_id, reason, true, 0),
                        FrameOutcome::Done { .. } => unreachable!("matched above"),
                    };
                    // A frame the current configuration cannot annotate loses its outdated
                    // row, so that `labels` never shows a value this configuration would
                    // not produce.
                    transaction
                        .prepare_cached(&format!("DELETE FROM {} WHERE frame_id = ?", table.name))?
                        .execute([frame_id])?;
                    // A waiting frame's row counts no attempt (`attempt` 0).
                    transaction
                        .prepare_cached(
                            "INSERT INTO failures (frame_id, stage, config_id, attempts, retryable, last_error,
                                                   first_failed_at, last_failed_at, last_run_id)
                             VALUES (?1, ?2, ?3, ?8, ?4, ?5, ?6, ?6, ?7)
                             ON CONFLICT (frame_id, stage) DO UPDATE SET
                                 attempts = CASE WHEN failures.config_id = excluded.config_id
                                                 THEN failures.attempts + excluded.attempts ELSE excluded.attempts END,
                                 config_id = excluded.config_id,
                                 retryable = excluded.retryable,
                                 last_error = excluded.last_error,
                                 last_failed_at = excluded.last_failed_at,
                                 last_run_id = excluded.last_run_id",
                        )?
                        .execute(params![
                            frame_id,
                            selection.stage,
                            config_id,
                            retryable,
                            error,
                            now,
                            run_id,
                            attempt
                        ])?;
                    if attempt == 0 {
                        waiting += 1;
                    } else {
                        failed += 1;
                    }
                }
            }
        }
        for row in rows.chunks(1) {
            self.upsert(transaction, &self.upsert_one_sql, row, config_id, run_id)?;
        }
        self.add_cells(transaction, &cells)?;
        transaction
            .prepare_cached("UPDATE runs SET processed = processed + ?, failed = failed + ? WHERE run_id = ?")?
            .execute(params![done as i64, failed as i64, run_id])?;
        Ok(Written { done, failed, waiting })
    }

    /// Adds a batch's rows to the rollup's cells (their overwrites and deletions list the
    /// trip as stale by trigger), and lists as stale the trips where another stage's
    /// measures read the values just written.
    fn add_cells(&self, transaction: &rusqlite::Transaction<'_>, cells: &CellDeltas) -> rusqlite::Result<()> {
        if cells.is_empty() {
            return Ok(());
        }
        let mut add = transaction.prepare_cached(&self.add_cells_sql)?;
        for (key, values) in cells.cells() {
            let mut params: Vec<rusqlite::types::Value> =
                vec![key.trip_pk.into(), key.hour_start.into(), key.kind.as_str().to_string().into()];
            let measures = self.selection.table.measures;
            params.push((values[0] as i64).into());
            for (measure, value) in measures.iter().zip(&values[1..]) {
                params.push(match measure.aggregate {
                    Aggregate::Count => (*value as i64).into(),
                    Aggregate::Sum => (*value).into(),
                });
            }
            add.execute(rusqlite::params_from_iter(params))?;
            if let Some(sql) = &self.mark_dependents_sql {
                transaction.prepare_cached(sql)?.execute(params![key.trip_pk, key.hour_start, key.kind.as_str()])?;
            }
        }
        Ok(())
    }

    /// Whether another connection has committed since the stage began (then a frame may have
    /// been deleted after its claim; see [`deleted_frames`]). Once true, it stays true.
    fn others_wrote(&self, transaction: &rusqlite::Transaction<'_>) -> rusqlite::Result<bool> {
        // Only the writer (one thread, under its connection's lock) reads and sets it.
        if !self.others_wrote.load(Ordering::Relaxed) {
            let version: i64 = transaction.query_row("PRAGMA data_version", [], |row| row.get(0))?;
            self.others_wrote.store(version != self.writer_data_version, Ordering::Relaxed);
        }
        Ok(self.others_wrote.load(Ordering::Relaxed))
    }

    /// Upserts `rows` with one statement written for exactly that many rows.
    fn upsert(
        &self,
        transaction: &rusqlite::Transaction<'_>,
        sql: &str,
        rows: &[(i64, &[Value])],
        config_id: i64,
        run_id: i64,
    ) -> rusqlite::Result<()> {
        let mut statement = transaction.prepare_cached(sql)?;
        let mut index = 1;
        for (frame_id, values) in rows {
            statement.raw_bind_parameter(index, frame_id)?;
            statement.raw_bind_parameter(index + 1, config_id)?;
            statement.raw_bind_parameter(index + 2, run_id)?;
            index += 3;
            for value in *values {
                statement.raw_bind_parameter(index, value)?;
                index += 1;
            }
        }
        statement.raw_execute()?;
        Ok(())
    }
}

/// Committed rows between WAL checkpoints: stage rows are about 100 bytes, so this is roughly
/// SQLite's default of 1,000 pages.
const ROWS_PER_CHECKPOINT: u64 = 32_768;

/// Rows per multi-row upsert. SQLite's per-statement work (step, reset, halt) is paid once
/// per this many rows instead of once per row; 32 rows of the widest table stay far below
/// the bound-parameter limit.
const ROWS_PER_INSERT: usize = 32;

/// The frames of a batch that no longer exist (deleted by someone else's SQL after they were
/// claimed; drivemeta itself never deletes frames). Usually none.
///
/// The write connection runs with foreign-key enforcement off, because SQLite's per-row
/// checks of three parent keys were a third of the writer's time. The same guarantee for
/// `frame_id` costs nothing while no other connection commits (`PRAGMA data_version` is
/// unchanged since the stage began: no frame can have gone) and this one query per batch
/// once one has. `config_id` and `run_id` are this run's own rows, which nothing deletes.
/// Deletes elsewhere still cascade: enforcement is a property of the deleting connection.
fn deleted_frames(transaction: &rusqlite::Transaction<'_>, outcomes: &[FrameOutcome]) -> rusqlite::Result<Vec<i64>> {
    let mut ids = String::with_capacity(outcomes.len() * 8 + 2);
    ids.push('[');
    for (i, outcome) in outcomes.iter().enumerate() {
        if i > 0 {
            ids.push(',');
        }
        ids.push_str(&outcome.frame_id().to_string());
    }
    ids.push(']');
    let mut statement = transaction.prepare_cached(
        "SELECT j.value FROM json_each(?1) j WHERE NOT EXISTS (SELECT 1 FROM frames f WHERE f.frame_id = j.value)",
    )?;
    statement.query_map([ids], |row| row.get(0))?.collect()
}

impl Names {
    fn trip(&mut self, connection: &Connection, key: i64) -> rusqlite::Result<Arc<str>> {
        Self::lookup(&mut self.trips, connection, "SELECT trip_id FROM trips WHERE trip_pk = ?", key)
    }

    fn sensor(&mut self, connection: &Connection, key: i64) -> rusqlite::Result<Arc<str>> {
        Self::lookup(&mut self.sensors, connection, "SELECT name FROM sensors WHERE sensor_pk = ?", key)
    }

    fn lookup(cache: &mut NameCache, connection: &Connection, sql: &str, key: i64) -> rusqlite::Result<Arc<str>> {
        // Consecutive frames nearly always share their trip and sensor.
        if let Some((last, name)) = &cache.last
            && *last == key
        {
            return Ok(Arc::clone(name));
        }
        let name = match cache.by_key.get(&key) {
            Some(name) => Arc::clone(name),
            None => {
                let name: String = connection.prepare_cached(sql)?.query_row([key], |row| row.get(0))?;
                let name: Arc<str> = Arc::from(name);
                cache.by_key.insert(key, Arc::clone(&name));
                name
            }
        };
        cache.last = Some((key, Arc::clone(&name)));
        Ok(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::sun::SUN_TABLE;

    /// A fresh catalogue holding `frames` image frames (ids 1..=frames) of one trip, a run
    /// and a sun configuration.
    async fn catalogue(frames: i64) -> (tempfile::TempDir, Catalogue, i64, i64) {
        let dir = tempfile::tempdir().unwrap();
        let catalogue = Catalogue::open(&dir.path().join("c.sqlite")).await.unwrap();
        let connection = Connection::open(catalogue.path()).unwrap();
        connection
            .execute_batch(
                "INSERT INTO trips (trip_pk, trip_id, ingested_at) VALUES (1, 'trip-a', 'now');
                 INSERT INTO sensors (sensor_pk, name) VALUES (1, 'cam');",
            )
            .unwrap();
        let mut insert = connection
            .prepare("INSERT INTO frames (frame_id, trip_pk, sensor_pk, time_ns, lat, lon, kind) VALUES (?, 1, 1, ?, 40.4, -80.0, 'image')")
            .unwrap();
        for id in 1..=frames {
            insert.execute(params![id, id * 1_000_000_000]).unwrap();
        }
        let run_id = catalogue.begin_run("run", &serde_json::json!({})).await.unwrap();
        let config_id = catalogue.stage_config_id("sun", 1, &serde_json::json!({})).await.unwrap();
        (dir, catalogue, run_id, config_id)
    }

    fn selection(config_id: i64) -> Selection {
        Selection {
            stage: "sun",
            table: &SUN_TABLE,
            config_id: Some(config_id),
            kinds: &[FrameKind::Image],
            with_path: false,
            with_upstream: false,
            trip_keys: Vec::new(),
            retry_failed: false,
            max_attempts: 3,
        }
    }

    fn done(frame_id: i64) -> FrameOutcome {
        let values =
            vec![Value::Real(frame_id as f64), Value::Real(1.0), Value::Real(2.0), Value::Null, Value::Integer(0)];
        FrameOutcome::Done { frame_id, values }
    }

    fn failed(frame_id: i64, retryable: bool) -> FrameOutcome {
        FrameOutcome::Failed { frame_id, error: "bad".into(), retryable }
    }

    async fn claim_all(io: &SqliteStageIo, limit: usize) -> Vec<i64> {
        let (mut ids, mut cursor) = (Vec::new(), 0);
        loop {
            let batch = io.pending_batch(cursor, limit).await.unwrap();
            let Some(last) = batch.last() else { return ids };
            cursor = last.frame.frame_id;
            ids.extend(batch.iter().map(|c| c.frame.frame_id));
        }
    }

    #[tokio::test]
    async fn claims_before_and_past_the_horizon_agree_with_the_rows() {
        let (_dir, catalogue, run_id, config_id) = catalogue(100).await;
        let io = catalogue.sqlite_stage_io(selection(config_id)).unwrap();
        assert_eq!(io.inner.horizon, 0, "a fresh stage has no horizon");
        // Done 1..=40 except 7; 7 failed for good, 8 failed retryably; 50 done with an old
        // configuration (pending again); 60 failed for good under an old configuration.
        let mut outcomes: Vec<FrameOutcome> = (1..=40).filter(|id| *id != 7 && *id != 8).map(done).collect();
        outcomes.extend([failed(7, false), failed(8, true), done(50), failed(60, false)]);
        io.write_outcomes(run_id, outcomes, Vec::new(), false).await.unwrap();
        let old = catalogue.stage_config_id("sun", 1, &serde_json::json!({"old": true})).await.unwrap();
        let connection = Connection::open(catalogue.path()).unwrap();
        connection.execute("UPDATE sun SET config_id = ? WHERE frame_id = 50", [old]).unwrap();
        connection.execute("UPDATE failures SET config_id = ? WHERE frame_id = 60", [old]).unwrap();
        drop(io);

        let expected: Vec<i64> = std::iter::once(8).chain(41..=100).collect();
        let io = catalogue.sqlite_stage_io(selection(config_id)).unwrap();
        assert_eq!(io.horizon(), 60);
        // 8 and 41..=60 up to the horizon; 61..=100 past it.
        assert_eq!(io.count_pending_to_horizon().await.unwrap(), 21);
        assert_eq!(io.count_pending_past_horizon().await.unwrap(), 40);
        // Batches that straddle the horizon and batches wholly past it.
        for limit in [1, 7, 1000] {
            assert_eq!(claim_all(&io, limit).await, expected, "batches of {limit}");
        }
        // The frame with a failure row says so (its failure is cleared on success).
        let first = io.pending_batch(0, 1).await.unwrap();
        assert!(first[0].had_failure);
        let past = io.pending_batch(60, 1).await.unwrap();
        assert_eq!((past[0].frame.frame_id, past[0].had_failure), (61, false));
    }

    #[tokio::test]
    async fn multi_row_upserts_replace_outdated_rows_and_count() {
        let (_dir, catalogue, run_id, config_id) = catalogue(100).await;
        let io = catalogue.sqlite_stage_io(selection(config_id)).unwrap();
        // 70 rows: two full multi-row statements and a remainder of 6, one failure between.
        let mut outcomes: Vec<FrameOutcome> = (1..=70).map(done).collect();
        outcomes[40] = failed(41, true);
        assert_eq!(
            io.write_outcomes(run_id, outcomes, Vec::new(), false).await.unwrap(),
            Written { done: 69, failed: 1, waiting: 0 }
        );
        // Rewritten: the same frames' rows are replaced, the failure cleared.
        let outcomes: Vec<FrameOutcome> = (1..=70).map(done).collect();
        assert_eq!(
            io.write_outcomes(run_id, outcomes, Vec::new(), true).await.unwrap(),
            Written { done: 70, failed: 0, waiting: 0 }
        );
        let connection = Connection::open(catalogue.path()).unwrap();
        let (rows, sum): (i64, f64) = connection
            .query_row("SELECT count(*), sum(altitude_deg) FROM sun", [], |r| Ok((r.get(0)?, r.get(1)?)))
            .unwrap();
        assert_eq!((rows, sum), (70, (1..=70).sum::<i64>() as f64));
        let failures: i64 = connection.query_row("SELECT count(*) FROM failures", [], |r| r.get(0)).unwrap();
        assert_eq!(failures, 0);
        let processed: i64 =
            connection.query_row("SELECT processed FROM runs WHERE run_id = ?", [run_id], |r| r.get(0)).unwrap();
        assert_eq!(processed, 139);
    }

    #[tokio::test]
    async fn waiting_frames_stay_pending_whatever_the_number_of_runs() {
        let (_dir, catalogue, run_id, config_id) = catalogue(3).await;
        let io = catalogue.sqlite_stage_io(selection(config_id)).unwrap();
        let waiting = |frame_id| FrameOutcome::Waiting { frame_id, reason: "no data yet".into() };
        // More runs than max_attempts (3): a waiting frame is still pending, a failing one not.
        for _ in 0..5 {
            let written =
                io.write_outcomes(run_id, vec![waiting(1), failed(2, true), done(3)], Vec::new(), true).await.unwrap();
            assert_eq!(written, Written { done: 1, failed: 1, waiting: 1 });
        }
        drop(io);
        let io = catalogue.sqlite_stage_io(selection(config_id)).unwrap();
        assert_eq!(claim_all(&io, 10).await, vec![1]);
        let connection = Connection::open(catalogue.path()).unwrap();
        let (attempts, retryable, error): (i64, bool, String) = connection
            .query_row("SELECT attempts, retryable, last_error FROM failures WHERE frame_id = 1", [], |r| {
                Ok((r.get(0)?, r.get(1)?, r.get(2)?))
            })
            .unwrap();
        assert_eq!((attempts, retryable, error.as_str()), (0, true, "no data yet"));
        let failed_counted: i64 =
            connection.query_row("SELECT failed FROM runs WHERE run_id = ?", [run_id], |r| r.get(0)).unwrap();
        assert_eq!(failed_counted, 5, "waiting is not failing");
        // Once its data is there, it is done and its failure row goes.
        io.write_outcomes(run_id, vec![done(1)], Vec::new(), true).await.unwrap();
        let left: i64 =
            connection.query_row("SELECT count(*) FROM failures WHERE frame_id = 1", [], |r| r.get(0)).unwrap();
        assert_eq!(left, 0);
    }

    #[tokio::test]
    async fn results_for_frames_deleted_after_their_claim_are_dropped() {
        let (_dir, catalogue, run_id, config_id) = catalogue(10).await;
        let io = catalogue.sqlite_stage_io(selection(config_id)).unwrap();
        let claimed = io.pending_batch(0, 10).await.unwrap();
        assert_eq!(claimed.len(), 10);
        // Someone else's SQL deletes two claimed frames (cascading to nothing yet).
        let connection = Connection::open(catalogue.path()).unwrap();
        connection.execute("DELETE FROM frames WHERE frame_id IN (3, 9)", []).unwrap();
        let outcomes: Vec<FrameOutcome> = claimed
            .iter()
            .map(|c| if c.frame.frame_id == 9 { failed(9, true) } else { done(c.frame.frame_id) })
            .collect();
        assert_eq!(
            io.write_outcomes(run_id, outcomes, Vec::new(), false).await.unwrap(),
            Written { done: 8, failed: 0, waiting: 0 }
        );
        let orphans: i64 = connection
            .query_row(
                "SELECT (SELECT count(*) FROM sun WHERE frame_id NOT IN (SELECT frame_id FROM frames))
                      + (SELECT count(*) FROM failures WHERE frame_id NOT IN (SELECT frame_id FROM frames))",
                [],
                |r| r.get(0),
            )
            .unwrap();
        assert_eq!(orphans, 0);
        let rows: i64 = connection.query_row("SELECT count(*) FROM sun", [], |r| r.get(0)).unwrap();
        assert_eq!(rows, 8);
    }
}
