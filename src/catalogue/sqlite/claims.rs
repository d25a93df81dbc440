//! SQLite's claims: pending frames in `frame_id` order after the run's cursor, on the
//! claimer's own connection.
//!
//! Past the stage's horizon (the highest frame id with a row or a failure of the stage when
//! the stage starts) every applicable frame is pending, so claims and counts there read
//! `frames` alone ([`horizon_sql`]).
//!
//! The claim statements are prepared once per stage run and kept with the connection
//! ([`Reader`]); their rows are read through SQLite's C API (`raw_query`), which took the
//! sun step from 2,632 M to 2,490 M instructions and the weather step from 4,418 M to
//! 4,181 M (-5.4 % each, 200,000 frames).

use std::collections::HashMap;
use std::ffi::c_int;
use std::sync::Arc;
use std::sync::atomic::Ordering;

use rusqlite::Connection;
use rusqlite::types::Type;

use super::raw_query::{Parameter, RawStatement};
use super::wal_restart::passive_checkpoint;
use super::{Inner, open_connection};
use crate::catalogue::stage_store::{ClaimedFrame, StageStoreError};
use crate::contract::Selection;
use crate::contract::{Frame, FrameKind, PendingPosition};
use crate::timescale::UtcNanos;

/// Committed rows between WAL checkpoints: about 4,000 pages of 100-byte stage rows (16 MB of
/// WAL), four times SQLite's default of 1,000 pages. A checkpoint copies the last version of
/// each page once, and every commit rewrites the table's last, unfilled leaf: the longer
/// interval copies those pages a quarter as often (the sun stage: 9 % less CPU, 5 % less wall
/// time than every 32,768 rows; docs/performance.md, "One thread per connection").
pub(super) const ROWS_PER_CHECKPOINT: u64 = 131_072;

/// The highest `frame_id` that has a row or a failure row of the stage (any configuration),
/// 0 when none does. Parameter: ?2 stage name.
///
/// Past it no frame can be excluded, so pending frames there are claimed without joining the
/// stage's table and the failures: a fresh stage, or a nightly run over newly ingested frames
/// (which get higher ids), costs one scan of `frames`. Rows that the run itself writes lie
/// behind its cursor, so the horizon taken at the start stays valid.
pub(super) fn horizon_sql(selection: &Selection) -> String {
    format!(
        "SELECT max(coalesce((SELECT max(frame_id) FROM {table}), 0),
                    coalesce((SELECT max(frame_id) FROM failures WHERE stage = ?2), 0))",
        table = selection.table.name
    )
}

/// The `FROM ... WHERE` for frames past the horizon (?5; see [`horizon_sql`]).
fn lean_from_where(selection: &Selection, with_upstream: bool) -> String {
    format!(
        "FROM frames f {upstream} WHERE f.frame_id > ?5 {kinds} {trips}",
        upstream = selection.upstream_joins(with_upstream),
        kinds = kinds_sql(selection),
        trips = trips_sql(selection),
    )
}

/// `AND f.kind IN (...)`, or nothing for a stage of every kind: the frames table's check
/// admits no other, and without the test SQLite counts the frames past the horizon by their
/// keys alone (half the time of reading each frame's kind) and claims compare nothing.
fn kinds_sql(selection: &Selection) -> String {
    if FrameKind::ALL.iter().all(|kind| selection.kinds.contains(kind)) {
        return String::new();
    }
    format!("AND f.kind IN ({})", selection.kinds_sql())
}

fn trips_sql(selection: &Selection) -> String {
    // Unary `+` keeps SQLite from choosing the trip index and sorting every batch.
    selection.trips_sql("+f.trip_pk")
}

/// The `FROM ... WHERE` shared by the claim and count queries before the horizon.
/// Parameters: ?1 config id, ?2 stage name, ?3 max attempts, ?4 retry all failures.
/// `with_upstream`: also join the needed upstream tables ([`Selection::upstream_joins`]).
fn sql_from_where(selection: &Selection, with_upstream: bool) -> String {
    format!(
        "FROM frames f
         LEFT JOIN {table} o ON o.frame_id = f.frame_id
         LEFT JOIN failures x ON x.frame_id = f.frame_id AND x.stage = ?2 {upstream}
         WHERE (o.frame_id IS NULL OR o.config_id IS NOT ?1)
           AND (x.frame_id IS NULL OR x.config_id IS NOT ?1 OR ?4 OR (x.retryable AND x.attempts < ?3))
           {kinds} {trips}",
        table = selection.table.name,
        kinds = kinds_sql(selection),
        trips = trips_sql(selection),
        upstream = selection.upstream_joins(with_upstream),
    )
}

/// The claim query: frames before the horizon with the joins that can exclude them, past it
/// without (`lean`). Parameters as in [`sql_from_where`], then ?5 the cursor and ?6 the
/// batch size; the lean query uses only those two.
pub(super) fn claim_sql(selection: &Selection, lean: bool) -> String {
    let (had_failure, from_where) = if lean {
        ("0", lean_from_where(selection, selection.with_upstream))
    } else {
        (
            "x.frame_id IS NOT NULL",
            format!("{} AND f.frame_id > ?5", sql_from_where(selection, selection.with_upstream)),
        )
    };
    format!(
        "SELECT f.frame_id, f.trip_pk, f.sensor_pk, f.kind, f.time_ns, f.lat, f.lon, f.alt_m,
                f.heading_deg, {path}, {had_failure} {upstream}
         {from_where}
         ORDER BY f.frame_id LIMIT ?6",
        path = if selection.with_path { "f.path" } else { "NULL" },
        upstream = selection.upstream_columns(),
    )
}

/// The parameters of [`claim_sql`] and [`positions_sql`]: ?1 to ?4 as in
/// [`sql_from_where`], ?5 the cursor, ?6 the batch size.
fn claim_params(selection: &Selection, after: i64, limit: usize) -> [Parameter<'_>; 6] {
    [
        selection.config_id.map_or(Parameter::Null, Parameter::Integer),
        Parameter::Text(selection.stage),
        Parameter::Integer(i64::from(selection.max_attempts)),
        Parameter::Integer(i64::from(selection.retry_failed)),
        Parameter::Integer(after),
        Parameter::Integer(limit as i64),
    ]
}

/// [`claim_sql`]'s selection, reading only the frame's id, position and time.
pub(super) fn positions_sql(selection: &Selection, lean: bool) -> String {
    let from_where = if lean {
        lean_from_where(selection, false)
    } else {
        format!("{} AND f.frame_id > ?5", sql_from_where(selection, false))
    };
    format!("SELECT f.frame_id, f.lat, f.lon, f.time_ns {from_where} ORDER BY f.frame_id LIMIT ?6")
}

/// Pending frames up to the horizon (?5).
pub(super) fn count_to_horizon_sql(selection: &Selection) -> String {
    format!("SELECT count(*) {} AND f.frame_id <= ?5", sql_from_where(selection, false))
}

/// Pending frames past the horizon (?5): every applicable frame there.
pub(super) fn count_past_horizon_sql(selection: &Selection) -> String {
    format!("SELECT count(*) {}", lean_from_where(selection, false))
}

impl Inner {
    pub(super) fn pending_batch(&self, after: i64, limit: usize) -> Result<Vec<ClaimedFrame>, StageStoreError> {
        let mut reader = self.reader.lock().expect("not poisoned");
        let claimed = self.claim(&mut reader, after, limit).map_err(|e| self.error(e))?;
        let connection = &reader.connection;
        // Copies what the writer committed from the WAL into the database, off the writer's
        // thread; passive, so it never waits for the writer. About as often as SQLite's own
        // automatic checkpoint (every 1,000 pages): each one syncs the file.
        let committed = self.committed_rows.load(Ordering::Relaxed);
        if committed - self.checkpointed_rows.load(Ordering::Relaxed) >= self.rows_per_checkpoint {
            passive_checkpoint(connection).map_err(|e| self.error(e))?;
            self.checkpointed_rows.store(committed, Ordering::Relaxed);
            self.claimer_checkpointed.store(true, Ordering::Relaxed);
        }
        Ok(claimed)
    }

    pub(super) fn positions(&self, after: i64, limit: usize) -> Result<Vec<PendingPosition>, StageStoreError> {
        let selection = &self.selection;
        let reader = self.reader.lock().expect("not poisoned");
        let connection = &reader.connection;
        let sql = if after >= self.horizon { &self.lean_positions_sql } else { &self.positions_sql };
        let read = || -> rusqlite::Result<Vec<PendingPosition>> {
            let mut statement = connection.prepare_cached(sql)?;
            let rows =
                statement.query_map(rusqlite::params_from_iter(claim_params(selection, after, limit)), |row| {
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

    /// Runs a count (`sql`: parameters ?1 to ?4 as in [`sql_from_where`], ?5 the horizon) on
    /// a connection of its own, so that claims do not wait for it.
    pub(super) fn count(&self, sql: &str) -> Result<u64, StageStoreError> {
        let selection = &self.selection;
        let count = |connection: Connection| -> rusqlite::Result<i64> {
            connection.query_row(
                sql,
                rusqlite::params![
                    selection.config_id,
                    selection.stage,
                    selection.max_attempts,
                    selection.retry_failed,
                    self.horizon,
                ],
                |row| row.get(0),
            )
        };
        open_connection(&self.path).and_then(count).map(|n| n as u64).map_err(|e| self.error(e))
    }

    fn claim(&self, reader: &mut Reader, after: i64, limit: usize) -> rusqlite::Result<Vec<ClaimedFrame>> {
        let selection = &self.selection;
        let lean = after >= self.horizon;
        let Reader { lean_claim, claim, connection } = reader;
        let (slot, sql) = if lean { (lean_claim, &self.lean_claim_sql) } else { (claim, &self.claim_sql) };
        let statement = match slot {
            Some(statement) => statement,
            // SAFETY: the statement is kept in `Reader` beside its connection, declared
            // before it, so it is finalized first.
            None => slot.insert(unsafe { RawStatement::prepare(connection, sql)? }),
        };
        let mut rows = statement.query(&claim_params(selection, after, limit))?;
        let mut names = self.names.lock().expect("not poisoned");
        let mut claimed = Vec::with_capacity(limit);
        let upstream = selection.upstream_count() as c_int;
        // The columns in `claim_sql`'s order.
        while let Some(row) = rows.next()? {
            let kind = match row.text_or_null(3)? {
                Some(b"image") => FrameKind::Image,
                Some(b"lidar") => FrameKind::Lidar,
                Some(b"other") => FrameKind::Other,
                // The frames table's check admits no other (and `kind` is NOT NULL).
                found => {
                    let error = String::from_utf8_lossy(found.unwrap_or_default()).parse::<FrameKind>().err();
                    let error = error.unwrap_or_else(|| "a kind read as another".into());
                    return Err(rusqlite::Error::FromSqlConversionFailure(3, Type::Text, error.into()));
                }
            };
            let trip_pk = row.integer(1)?;
            let path = match row.text_or_null(9)? {
                Some(path) => Some(std::str::from_utf8(path).map_err(|e| rusqlite::Error::Utf8Error(9, e))?.to_owned()),
                None => None,
            };
            claimed.push(ClaimedFrame {
                frame: Frame {
                    frame_id: row.rowid(0),
                    trip_pk,
                    trip_id: names.trip(connection, trip_pk)?,
                    sensor: names.sensor(connection, row.integer(2)?)?,
                    kind,
                    time: UtcNanos(row.integer(4)?),
                    lat: row.real_or_null(5)?,
                    lon: row.real_or_null(6)?,
                    alt_m: row.real_or_null(7)?,
                    heading_deg: row.real_or_null(8)?,
                    path,
                    upstream: (0..upstream).map(|i| row.value(11 + i)).collect(),
                },
                had_failure: row.integer(10)? != 0,
            });
        }
        Ok(claimed)
    }
}

/// The claimer's connection and its two claim statements (past the horizon and before it),
/// each prepared at its first claim. The statements come first, so that they are dropped
/// (finalized) before the connection closes.
pub(super) struct Reader {
    lean_claim: Option<RawStatement>,
    claim: Option<RawStatement>,
    pub connection: Connection,
}

impl Reader {
    pub fn new(connection: Connection) -> Reader {
        Reader { lean_claim: None, claim: None, connection }
    }
}

/// Trip and sensor names by key (they never change once a key exists).
#[derive(Default)]
pub(super) struct Names {
    trips: NameCache,
    sensors: NameCache,
}

#[derive(Default)]
struct NameCache {
    by_key: HashMap<i64, Arc<str>>,
    last: Option<(i64, Arc<str>)>,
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
