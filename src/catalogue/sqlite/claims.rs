//! SQLite's claims: pending frames in `frame_id` order after the run's cursor, on the
//! claimer's own connection.
//!
//! Past the stage's horizon (the highest frame id with a row or a failure of the stage when
//! the stage starts) every applicable frame is pending, so claims and counts there read
//! `frames` alone ([`horizon_sql`]).

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::Ordering;

use rusqlite::Connection;

use super::{Inner, open_connection};
use crate::catalogue::stage_store::{ClaimedFrame, StageStoreError};
use crate::contract::Selection;
use crate::contract::{Frame, FrameKind, PendingPosition, Value};
use crate::timescale::UtcNanos;

/// Committed rows between WAL checkpoints: about 4,000 pages of 100-byte stage rows (16 MB of
/// WAL), four times SQLite's default of 1,000 pages. A checkpoint copies the last version of
/// each page once, and every commit rewrites the table's last, unfilled leaf: the longer
/// interval copies those pages a quarter as often (the sun stage: 9 % less CPU, 5 % less wall
/// time than every 32,768 rows; docs/performance.md, "One thread per connection").
const ROWS_PER_CHECKPOINT: u64 = 131_072;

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
fn claim_params<'a>(selection: &'a Selection, after: &'a i64, limit: &'a i64) -> [&'a dyn rusqlite::ToSql; 6] {
    [&selection.config_id, &selection.stage, &selection.max_attempts, &selection.retry_failed, after, limit]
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

impl Inner {
    pub(super) fn pending_batch(&self, after: i64, limit: usize) -> Result<Vec<ClaimedFrame>, StageStoreError> {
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

    pub(super) fn positions(&self, after: i64, limit: usize) -> Result<Vec<PendingPosition>, StageStoreError> {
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
            let trip_pk = row.get(1)?;
            claimed.push(ClaimedFrame {
                frame: Frame {
                    frame_id: row.get(0)?,
                    trip_pk,
                    trip_id: names.trip(connection, trip_pk)?,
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
