//! A stage's claims and writes on PostgreSQL, shared by any number of workers.
//!
//! Workers lease *ranges* of frame ids, not frames: a claim takes the next pending frames
//! after a cursor the workers of a selection share (`claim_cursors`), records one lease for
//! the range from the first to the last of them (`leases`, with the selection and trips that
//! took it), and moves the cursor past it. Claims of one stage and selection are serialised
//! by a transaction-scoped advisory lock, so two claims never see the same frames; a frame is
//! pending only when it has no result, no excluding failure, and lies in no lease of its
//! trips. A claim thus costs one walk of `frames` in key order with primary-key probes, and
//! a write deletes one lease row per batch (a lease per frame, with row locks, cost 31 µs a
//! frame and made four workers slower than one).
//!
//! A lease is live while its run's heartbeat (sent every third of the run's lease time) is
//! fresh. A worker that dies stops beating; the first claim after its lease time takes its
//! ranges of the same selection over and does their frames that are still pending, and gives
//! back those of other selections. A write keeps only the batches whose lease the worker
//! still holds (deleting it in the same transaction), so each frame's result is written once.
//!
//! Nothing is left behind a cursor: leases given back unwritten (a shutdown's batches not
//! begun, a claim whose reply was lost, a dead worker's of another selection) and another
//! selection's leases walked past set the cursor's `rescan_from`, and a worker with nothing
//! left after the cursor waits while others hold live leases of its trips, then looks again
//! from there; only a look that finds nothing ends the selection. A run that starts while no
//! other worker is on the stage starts a new sweep from the first frame. Frames that failed
//! in a run are not claimed again by it (later runs retry them, as on SQLite).
//!
//! Every claim and write runs in a transaction whose idle time, statements and unacknowledged
//! sends the server bounds ([`crate::catalogue::SessionLimits`]), so a worker stopped or cut off inside
//! one frees its locks within about a lease; lost connections are retried with backoff for
//! `run.reconnect_s`.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use sqlx::postgres::PgPool;
use sqlx::{PgConnection, Row};

use super::dialect::POSTGRES;
use crate::catalogue::dialect::Dialect;
use crate::catalogue::outcomes::{BatchWrites, UPSERT_FAILURE};
use crate::catalogue::rollup::{self, CellDeltas, CellKey, StageMeasures};
use crate::catalogue::session::SessionLimits;
use crate::catalogue::stage_store::{ClaimedFrame, StageStore, StageStoreError};
use crate::catalogue::{Location, now_text};
use crate::contract::Selection;
use crate::contract::{
    Aggregate, Frame, FrameKind, FrameOutcome, PendingPosition, PendingScan, SqlType, StageTable, StoreError, Value,
    Written,
};
use crate::timescale::UtcNanos;

/// What a claim found.
enum Claim {
    /// A lease on `first..=last` and its pending frames.
    Frames(i64, i64, Vec<ClaimedFrame>),
    /// Nothing claimable now; other workers hold the rest.
    Wait,
    /// Nothing pending outside this worker's own leases.
    Done,
}

#[derive(Clone)]
pub struct PgStageStore {
    inner: Arc<Inner>,
}

struct Inner {
    pool: PgPool,
    catalogue: Location,
    selection: Selection,
    run_id: i64,
    lease: Duration,
    limits: SessionLimits,
    /// The selection's trips (None: every trip), recorded with each lease: a lease excludes
    /// only the frames of its trips from other claims.
    trips: Option<Vec<i64>>,
    /// Pending frames after `$5`, in key order, `$7` at most, outside every lease.
    scan_sql: String,
    /// Pending frames in `($5, $8]` (a dead worker's lease taken over).
    range_sql: String,
    count_sql: String,
    /// The advisory lock's key: one claimer at a time per stage and selection.
    lock_key: String,
    /// Which claims share a cursor: the configuration, trips and retry policy; recorded with
    /// each lease.
    selection_key: String,
    /// `::type` per stage column, for typed parameters (NULLs included).
    casts: Vec<&'static str>,
    /// [`UPSERT_FAILURE`] in PostgreSQL's placeholders.
    upsert_failure_sql: String,
    names: Mutex<HashMap<(bool, i64), Arc<str>>>,
    /// Leases claimed and not yet written (first id -> last id): this run's other leases
    /// are orphans (a claim whose reply a lost connection swallowed).
    in_flight: Mutex<BTreeMap<i64, i64>>,
    /// Frames claimed that have a row (of another configuration) to replace: only their
    /// write needs an upsert, which costs half as much again as a plain insert.
    with_rows: Mutex<HashSet<i64>>,
    /// How the stage's plain inserts add themselves to the rollup, where their deltas hold
    /// while others write ([`rollup::deltas_hold_when_shared`]); otherwise the insert
    /// trigger lists their trips as stale.
    deltas: Option<RollupDeltas>,
    heartbeat: tokio::task::JoinHandle<()>,
    /// Cancelled by the heartbeat once none has reached the server for the limits'
    /// reconnection time: this worker is cut off, and abandons what it is waiting for.
    cut_off: tokio_util::sync::CancellationToken,
}

/// A stage's rollup deltas on PostgreSQL (see [`rollup`]).
struct RollupDeltas {
    measures: StageMeasures,
    /// [`rollup::add_stage_sql`] in PostgreSQL's placeholders.
    add_cells_sql: String,
    /// [`rollup::mark_dependents_sql`], likewise.
    mark_dependents_sql: Option<String>,
}

impl RollupDeltas {
    fn of(table: &'static StageTable) -> Option<RollupDeltas> {
        rollup::deltas_hold_when_shared(table).then(|| RollupDeltas {
            measures: StageMeasures::new(table),
            add_cells_sql: POSTGRES.sql(&rollup::add_stage_sql(table)).0,
            mark_dependents_sql: rollup::mark_dependents_sql(&POSTGRES, table).map(|sql| POSTGRES.sql(&sql).0),
        })
    }

    /// Adds `cells` to the rollup in key order (each upsert holds its cell's row until the
    /// transaction ends), and lists as stale the trips where another stage's measures read
    /// these rows' values.
    async fn add(
        &self,
        connection: &mut PgConnection,
        table: &StageTable,
        cells: &CellDeltas,
    ) -> Result<(), sqlx::Error> {
        for (key, values) in cells.cells_in_order() {
            let mut add = sqlx::query(sqlx::AssertSqlSafe(self.add_cells_sql.as_str()))
                .bind(key.trip_pk)
                .bind(key.hour_start)
                .bind(key.kind.as_str())
                .bind(values[0] as i64);
            for (measure, value) in table.measures.iter().zip(&values[1..]) {
                add = match measure.aggregate {
                    Aggregate::Count => add.bind(*value as i64),
                    Aggregate::Sum => add.bind(*value),
                };
            }
            add.execute(&mut *connection).await?;
            if let Some(sql) = &self.mark_dependents_sql {
                sqlx::query(sqlx::AssertSqlSafe(sql.as_str()))
                    .bind(key.trip_pk)
                    .bind(key.hour_start)
                    .bind(key.kind.as_str())
                    .execute(&mut *connection)
                    .await?;
            }
        }
        Ok(())
    }
}

impl Drop for Inner {
    fn drop(&mut self) {
        self.heartbeat.abort();
    }
}

impl PgStageStore {
    pub(in crate::catalogue) async fn new(
        pool: PgPool,
        limits: SessionLimits,
        catalogue: Location,
        selection: Selection,
        run_id: i64,
        lease: Duration,
    ) -> Result<PgStageStore, StageStoreError> {
        let error = |source| StageStoreError::Postgres { catalogue: catalogue.clone(), source };
        // The declared types (the catalogue made or checked the table from the declaration).
        let casts = selection.table.columns.iter().map(|column| crate::catalogue::schema::pg_cast(column.ty)).collect();
        // The first beat before the first claim: the run's lease time is what others judge by.
        super::retrying(&limits, "recording the worker's lease", || beat(&pool, run_id, selection.stage, lease))
            .await
            .map_err(error)?;
        let selection_key = format!(
            "config {:?} trips {:?} retry_failed {}",
            selection.config_id, selection.trip_keys, selection.retry_failed
        );
        let lock_key = format!("drivemeta claims {} {selection_key}", selection.stage);
        // Nobody else on this stage: a new sweep from the first frame (so that failures of
        // earlier runs behind the cursor are retried, as on SQLite).
        super::retrying(&limits, "starting the stage's sweep", || async {
            let mut transaction = super::begin_bounded(&pool, &limits).await?;
            super::advisory_xact_lock(&mut transaction, &lock_key).await?;
            sqlx::query(sqlx::AssertSqlSafe(format!(
                "DELETE FROM claim_cursors WHERE stage = $1 AND selection = $2
                   AND NOT EXISTS (SELECT 1 FROM runs h WHERE h.run_id <> $3 AND h.stage = $1 AND {LIVE})"
            )))
            .bind(selection.stage)
            .bind(&selection_key)
            .bind(run_id)
            .execute(&mut *transaction)
            .await?;
            transaction.commit().await
        })
        .await
        .map_err(error)?;
        let cut_off = tokio_util::sync::CancellationToken::new();
        let heartbeat =
            tokio::spawn(heartbeat(pool.clone(), limits.clone(), cut_off.clone(), run_id, selection.stage, lease));
        let trips = (!selection.trip_keys.is_empty()).then(|| selection.trip_keys.clone());
        let deltas = RollupDeltas::of(selection.table);
        Ok(PgStageStore {
            inner: Arc::new(Inner {
                scan_sql: scan_sql(&selection, false),
                range_sql: scan_sql(&selection, true),
                count_sql: count_sql(&selection),
                lock_key,
                selection_key,
                casts,
                upsert_failure_sql: POSTGRES.sql(UPSERT_FAILURE).0,
                pool,
                catalogue,
                selection,
                run_id,
                lease,
                limits: limits.clone(),
                trips,
                names: Mutex::default(),
                in_flight: Mutex::default(),
                with_rows: Mutex::default(),
                deltas,
                heartbeat,
                cut_off,
            }),
        })
    }

    fn error(&self, source: sqlx::Error) -> StageStoreError {
        StageStoreError::Postgres { catalogue: self.inner.catalogue.clone(), source }
    }

    /// Runs `attempt` until it succeeds, fails for another reason than a lost connection, or
    /// connections have been failing for the limits' reconnection time; an attempt without an
    /// answer within the statement limit counts as a lost connection.
    async fn retrying<T, F, Fut>(&self, what: &str, attempt: F) -> Result<T, StageStoreError>
    where
        F: FnMut() -> Fut,
        Fut: std::future::Future<Output = Result<T, sqlx::Error>>,
    {
        let limits = &self.inner.limits;
        tokio::select! {
            result = super::retrying(limits, what, attempt) => result.map_err(|e| self.error(e)),
            () = self.inner.cut_off.cancelled() => Err(self.error(sqlx::Error::Io(std::io::Error::new(
                std::io::ErrorKind::TimedOut,
                format!(
                    "{what}: no heartbeat of this worker reached PostgreSQL for {} s (run.reconnect_s): cut off, giving up",
                    limits.reconnect_for.as_secs()
                ),
            )))),
        }
    }

    /// The next batch for this worker (`after` is not needed: the cursor is shared); empty
    /// when every frame is done, or held by this worker.
    async fn pending_batch(&self, limit: usize) -> Result<Vec<ClaimedFrame>, StageStoreError> {
        loop {
            match self.retrying("claiming frames", || self.claim(limit)).await? {
                Claim::Frames(first, last, claimed) => {
                    self.inner.in_flight.lock().expect("not poisoned").insert(first, last);
                    return Ok(claimed);
                }
                Claim::Done => {
                    if self.release_orphans().await? == 0 {
                        return Ok(Vec::new());
                    }
                }
                Claim::Wait => {
                    tracing::debug!(stage = self.inner.selection.stage, "the rest is held by other workers; waiting");
                    let pause = (self.inner.lease / 4).clamp(Duration::from_millis(200), Duration::from_secs(2));
                    tokio::time::sleep(pause).await;
                }
            }
        }
    }

    /// One claim, in one transaction under the stage's advisory lock: a dead worker's lease
    /// first, else the frames after the shared cursor, else (nothing left there) wait for the
    /// others, or look again from the cursor's `rescan_from` where frames behind it may be
    /// pending; only then is the selection done.
    async fn claim(&self, limit: usize) -> Result<Claim, sqlx::Error> {
        let inner = &self.inner;
        let stage = inner.selection.stage;
        let mut transaction = super::begin_bounded(&inner.pool, &inner.limits).await?;
        super::advisory_xact_lock(&mut transaction, &inner.lock_key).await?;
        // A dead worker's leases: of this selection, its frames still pending there are ours
        // now; of another, the lease is given back (its frames may be another selection's,
        // which this one cannot do) and every cursor that passed it looks back.
        loop {
            let dead: Option<(i64, i64, bool)> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
                "SELECT l.first_id, l.last_id, coalesce(l.selection = $2, false)
                 FROM leases l LEFT JOIN runs h ON h.run_id = l.run_id
                 WHERE l.stage = $1 AND NOT coalesce({LIVE}, false) ORDER BY l.first_id LIMIT 1"
            )))
            .bind(stage)
            .bind(&inner.selection_key)
            .fetch_optional(&mut *transaction)
            .await?;
            let Some((first, last, ours)) = dead else { break };
            let frames =
                if ours { self.scan(&mut transaction, first - 1, last, i64::MAX, true).await? } else { Vec::new() };
            if frames.is_empty() {
                sqlx::query("DELETE FROM leases WHERE stage = $1 AND first_id = $2")
                    .bind(stage)
                    .bind(first)
                    .execute(&mut *transaction)
                    .await?;
                if !ours {
                    rewind_cursors(&mut transaction, stage, first - 1).await?;
                    tracing::info!(stage, first, last, "gave back a stopped worker's lease of another selection");
                }
                continue;
            }
            sqlx::query("UPDATE leases SET run_id = $3 WHERE stage = $1 AND first_id = $2")
                .bind(stage)
                .bind(first)
                .bind(inner.run_id)
                .execute(&mut *transaction)
                .await?;
            transaction.commit().await?;
            tracing::info!(stage, first, last, frames = frames.len(), "took over a stopped worker's lease");
            return Ok(Claim::Frames(first, last, frames));
        }
        // Locked until the claim commits: a worker giving back its leases meanwhile (it takes
        // no claim lock) rewinds the cursor after this claim's update, not under it.
        let cursor: Option<(i64, Option<i64>)> = sqlx::query_as(
            "SELECT next_id, rescan_from FROM claim_cursors WHERE stage = $1 AND selection = $2 FOR UPDATE",
        )
        .bind(stage)
        .bind(&inner.selection_key)
        .fetch_optional(&mut *transaction)
        .await?;
        // A new sweep starts at the first frame, so nothing is behind it yet.
        let (mut from, mut rescan_from) = cursor.unwrap_or((0, None));
        let mut frames = self.scan(&mut transaction, from, i64::MAX, limit as i64, false).await?;
        if frames.is_empty() {
            let others_live: bool = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
                "SELECT EXISTS (SELECT 1 FROM leases l JOIN runs h ON h.run_id = l.run_id
                                WHERE l.stage = $1 AND l.run_id <> $2 AND {LIVE} AND {OVERLAPS_TRIPS})"
            )))
            .bind(stage)
            .bind(inner.run_id)
            .bind(&inner.trips)
            .fetch_one(&mut *transaction)
            .await?;
            if others_live {
                // Another selection's leases ahead were walked past: look back once they end.
                let skipped = self.skipped_lease(&mut transaction, from, i64::MAX).await?;
                let rescan = earliest(rescan_from, skipped.map(|first| (first - 1).max(from)));
                if rescan != rescan_from {
                    self.move_cursor(&mut transaction, from, rescan).await?;
                }
                transaction.commit().await?;
                return Ok(Claim::Wait);
            }
            if let Some(behind) = rescan_from.take() {
                // Frames behind the cursor may be pending (leases given back, or another
                // selection's passed): look again from there.
                tracing::debug!(stage, from = behind, "looking again behind the cursor");
                from = behind;
                frames = self.scan(&mut transaction, from, i64::MAX, limit as i64, false).await?;
            }
            if frames.is_empty() {
                self.move_cursor(&mut transaction, from, None).await?;
                transaction.commit().await?;
                return Ok(Claim::Done);
            }
        }
        // Leases this claim's frames could lie in never nest (the batch stops before the next
        // one: a look from behind the cursor can find pending frames on both sides of
        // another worker's), so that taking a range over never reaches into another, and a
        // frame's lease is the last one starting at or before it. Leases of other trips do
        // not matter: they hold none of this selection's frames.
        let first = frames[0].frame.frame_id;
        let next_lease: Option<i64> = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
            "SELECT min(first_id) FROM leases l WHERE l.stage = $1 AND l.first_id > $2 AND {OVERLAPS_TRIPS}"
        )))
        .bind(stage)
        .bind(first)
        .bind(&inner.trips)
        .fetch_one(&mut *transaction)
        .await?;
        if let Some(next) = next_lease {
            frames.retain(|c| c.frame.frame_id < next);
        }
        let last = frames[frames.len() - 1].frame.frame_id;
        // The frames walked past inside another selection's leases are left behind the
        // cursor: once those leases end (written under another configuration, or given back)
        // they may be pending for this selection.
        let skipped = self.skipped_lease(&mut transaction, from, last).await?;
        let rescan = earliest(rescan_from, skipped.map(|first| (first - 1).max(from)));
        sqlx::query(
            "INSERT INTO leases (stage, first_id, last_id, run_id, selection, trips) VALUES ($1, $2, $3, $4, $5, $6)",
        )
        .bind(stage)
        .bind(first)
        .bind(last)
        .bind(inner.run_id)
        .bind(&inner.selection_key)
        .bind(&inner.trips)
        .execute(&mut *transaction)
        .await?;
        self.move_cursor(&mut transaction, last, rescan).await?;
        transaction.commit().await?;
        Ok(Claim::Frames(first, last, frames))
    }

    /// The first id of the earliest lease of another selection, of trips this one shares,
    /// that reaches into `(after, until]`: frames of this selection may lie in it.
    async fn skipped_lease(
        &self,
        connection: &mut PgConnection,
        after: i64,
        until: i64,
    ) -> Result<Option<i64>, sqlx::Error> {
        sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
            "SELECT min(first_id) FROM leases l
             WHERE l.stage = $1 AND l.selection IS DISTINCT FROM $2 AND {OVERLAPS_TRIPS}
               AND l.last_id > $4 AND l.first_id <= $5"
        )))
        .bind(self.inner.selection.stage)
        .bind(&self.inner.selection_key)
        .bind(&self.inner.trips)
        .bind(after)
        .bind(until)
        .fetch_one(&mut *connection)
        .await
    }

    async fn move_cursor(
        &self,
        connection: &mut PgConnection,
        next_id: i64,
        rescan_from: Option<i64>,
    ) -> Result<(), sqlx::Error> {
        sqlx::query(
            "INSERT INTO claim_cursors (stage, selection, next_id, rescan_from) VALUES ($1, $2, $3, $4)
             ON CONFLICT (stage, selection) DO UPDATE SET next_id = excluded.next_id, rescan_from = excluded.rescan_from",
        )
        .bind(self.inner.selection.stage)
        .bind(&self.inner.selection_key)
        .bind(next_id)
        .bind(rescan_from)
        .execute(&mut *connection)
        .await
        .map(drop)
    }

    /// Pending frames with `after < frame_id <= until`, at most `limit`, in key order; outside
    /// every lease unless `in_lease` (a dead worker's range, taken over).
    async fn scan(
        &self,
        connection: &mut PgConnection,
        after: i64,
        until: i64,
        limit: i64,
        in_lease: bool,
    ) -> Result<Vec<ClaimedFrame>, sqlx::Error> {
        let inner = &self.inner;
        let selection = &inner.selection;
        let sql = if in_lease { &inner.range_sql } else { &inner.scan_sql };
        let query = sqlx::query(sqlx::AssertSqlSafe(sql.as_str()))
            .bind(selection.config_id)
            .bind(selection.stage)
            .bind(i64::from(selection.max_attempts))
            .bind(selection.retry_failed)
            .bind(after)
            .bind(inner.run_id)
            .bind(limit);
        let rows = if in_lease { query.bind(until) } else { query }.fetch_all(&mut *connection).await?;
        let mut claimed = Vec::with_capacity(rows.len());
        let mut with_rows = Vec::new();
        let upstream_types = upstream_types(selection)?;
        for row in &rows {
            let kind: String = row.get(3);
            let kind = kind.parse::<FrameKind>().map_err(sqlx::Error::Protocol)?;
            claimed.push(ClaimedFrame {
                frame: Frame {
                    frame_id: row.get(0),
                    trip_pk: row.get(1),
                    trip_id: self.name(true, row.get(1)).await?,
                    sensor: self.name(false, row.get(2)).await?,
                    kind,
                    time: UtcNanos(row.get(4)),
                    lat: row.get(5),
                    lon: row.get(6),
                    alt_m: row.get(7),
                    heading_deg: row.get(8),
                    path: if selection.with_path { row.get(9) } else { None },
                    upstream: upstream_values(&upstream_types, row)?,
                },
                had_failure: row.get(10),
            });
            if row.get::<bool, _>(11) {
                with_rows.push(row.get::<i64, _>(0));
            }
        }
        if !with_rows.is_empty() {
            inner.with_rows.lock().expect("not poisoned").extend(with_rows);
        }
        Ok(claimed)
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

    /// Each other running worker on this stage and the frames it has written or failed in
    /// its run (all its stages: a worker's count since it came to this stage is the growth).
    async fn count_others(&self) -> Result<Vec<(i64, u64)>, StageStoreError> {
        let inner = &self.inner;
        let rows: Vec<(i64, i64)> = self
            .retrying("reading the other workers' progress", || {
                sqlx::query_as(
                    "SELECT run_id, processed + failed FROM runs
                     WHERE stage = $1 AND status = 'running' AND run_id <> $2 AND command = 'run'",
                )
                .bind(inner.selection.stage)
                .bind(inner.run_id)
                .fetch_all(&inner.pool)
            })
            .await?;
        Ok(rows.into_iter().map(|(run, frames)| (run, frames.max(0) as u64)).collect())
    }

    /// Pending frames now, less those other workers hold.
    async fn count_pending(&self) -> Result<u64, StageStoreError> {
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

    async fn write_batch(
        &self,
        outcomes: Vec<FrameOutcome>,
        frames: Vec<Arc<[Frame]>>,
        clear_failures: bool,
    ) -> Result<Written, StageStoreError> {
        let counts = self
            .retrying("writing results", || async {
                // Bounded as the claims are: a writer stopped mid-write holds the rows of the
                // leases it deletes, which a claim taking them over would wait for.
                let mut transaction = super::begin_bounded(&self.inner.pool, &self.inner.limits).await?;
                let counts = self.write_in(&mut transaction, &outcomes, &frames, clear_failures).await?;
                transaction.commit().await?;
                Ok(counts)
            })
            .await?;
        {
            let mut with_rows = self.inner.with_rows.lock().expect("not poisoned");
            if !with_rows.is_empty() {
                for outcome in &outcomes {
                    with_rows.remove(&outcome.frame_id());
                }
            }
        }
        let written = self.leases_of(&outcomes);
        let mut in_flight = self.inner.in_flight.lock().expect("not poisoned");
        for first in written {
            in_flight.remove(&first);
        }
        Ok(counts)
    }

    async fn write_in(
        &self,
        connection: &mut PgConnection,
        outcomes: &[FrameOutcome],
        frames: &[Arc<[Frame]>],
        clear_failures: bool,
    ) -> Result<Written, sqlx::Error> {
        let inner = &self.inner;
        let selection = &inner.selection;
        let table = selection.table;
        let config_id = selection.config_id.expect("a run has a stage configuration");
        // Only batches whose lease this run still holds: a lease taken over by another worker
        // (this one was taken for dead) is that worker's to write.
        let firsts: Vec<i64> = self.leases_of(outcomes).into_iter().collect();
        let held: HashSet<i64> = sqlx::query_scalar(
            "DELETE FROM leases WHERE stage = $1 AND run_id = $2 AND first_id = ANY($3) RETURNING first_id",
        )
        .bind(selection.stage)
        .bind(inner.run_id)
        .bind(&firsts)
        .fetch_all(&mut *connection)
        .await?
        .into_iter()
        .collect();
        if held.len() < firsts.len() {
            tracing::warn!(
                stage = selection.stage,
                batches = firsts.len() - held.len(),
                "results of batches no longer leased to this worker (taken over by another) are dropped"
            );
        }
        // Frames deleted since the claim have no row to attach a result to. The stage tables
        // have no foreign key to `frames` (its per-row lock was most of a write's cost): a
        // deletion of frames waits for the writers sharing this lock and removes their rows,
        // and a writer after it waits for it to end, then finds those frames gone.
        super::share_stage_writes_lock(connection).await?;
        let ids: Vec<i64> = outcomes.iter().map(FrameOutcome::frame_id).collect();
        // Where they lie, as they are now (an edit of `frames` waits for this lock, see
        // `rollup`): a stage adding its own deltas adds each row where its frame lies.
        let cells = frame_cells(connection, &ids).await?;
        let in_flight = inner.in_flight.lock().expect("not poisoned").clone();
        let held_frame = |id: i64| {
            cells.contains_key(&id) && in_flight.range(..=id).next_back().is_some_and(|(first, _)| held.contains(first))
        };
        let writes = BatchWrites::of(table, outcomes.iter().filter(|o| held_frame(o.frame_id())))?;
        let rows = &writes.rows;
        // Frames without a row get a plain insert; those with one (of an outdated
        // configuration) an upsert, whose trigger lists their trips as stale.
        let (outdated, fresh): (Vec<_>, Vec<_>) = {
            let with_rows = inner.with_rows.lock().expect("not poisoned");
            rows.iter().partition(|(id, _)| with_rows.contains(id))
        };
        if !outdated.is_empty() {
            self.write_rows(connection, &outdated, config_id, true).await?;
        }
        if !fresh.is_empty() {
            self.write_fresh(connection, &fresh, frames, &cells, config_id).await?;
        }
        if clear_failures && !rows.is_empty() {
            let done_ids: Vec<i64> = writes.done_ids().collect();
            sqlx::query("DELETE FROM failures WHERE stage = $1 AND frame_id = ANY($2)")
                .bind(selection.stage)
                .bind(&done_ids)
                .execute(&mut *connection)
                .await?;
        }
        if !writes.failures.is_empty() {
            // A frame this configuration cannot annotate loses its outdated row.
            let failed_ids: Vec<i64> = writes.failed_ids().collect();
            sqlx::query(sqlx::AssertSqlSafe(format!("DELETE FROM {} WHERE frame_id = ANY($1)", table.name)))
                .bind(&failed_ids)
                .execute(&mut *connection)
                .await?;
            let now = now_text();
            for failure in &writes.failures {
                sqlx::query(sqlx::AssertSqlSafe(inner.upsert_failure_sql.clone()))
                    .bind(failure.frame_id)
                    .bind(selection.stage)
                    .bind(config_id)
                    .bind(i64::from(failure.retryable))
                    .bind(failure.reason)
                    .bind(&now)
                    .bind(inner.run_id)
                    .bind(failure.attempts)
                    .execute(&mut *connection)
                    .await?;
            }
        }
        let Written { done, failed, .. } = writes.written;
        sqlx::query(
            "UPDATE runs SET processed = processed + $1, failed = failed + $2, heartbeat_at = now() WHERE run_id = $3",
        )
        .bind(done as i64)
        .bind(failed as i64)
        .bind(inner.run_id)
        .execute(&mut *connection)
        .await?;
        Ok(writes.written)
    }

    /// Inserts the rows of frames claimed without one. Where the stage's deltas hold, it adds
    /// them to the rollup's cells itself, sharing their trips' [`rollup::TRIP_LOCK`] with the
    /// other writers (a refresh takes it alone), and the insert trigger leaves their trips
    /// unlisted ([`rollup::DELTAS_SETTING`]); where a frame lies in another cell than it was
    /// claimed in (`cells`: where they lie now; an edit by hand), the trigger lists them.
    /// Should a row have appeared all the same, the inserts are undone to the savepoint (the
    /// setting with them) and upserted, and the trigger lists their trips.
    async fn write_fresh(
        &self,
        connection: &mut PgConnection,
        fresh: &[&(i64, &[Value])],
        frames: &[Arc<[Frame]>],
        cells: &HashMap<i64, CellKey>,
        config_id: i64,
    ) -> Result<(), sqlx::Error> {
        let deltas = self.inner.deltas.as_ref().and_then(|deltas| {
            let rows = fresh.iter().map(|(frame_id, values)| (*frame_id, *values));
            let added =
                CellDeltas::of_rows(&deltas.measures, rows, frames, |frame_id, key| cells.get(&frame_id) == Some(key))?;
            Some((deltas, added))
        });
        if let Some((_, added)) = &deltas {
            super::lock_rollup_trips(connection, &added.trips(), true).await?;
        }
        sqlx::query("SAVEPOINT fresh_rows").execute(&mut *connection).await?;
        if deltas.is_some() {
            set_rollup_deltas(connection, true).await?;
        }
        match self.write_rows(connection, fresh, config_id, false).await {
            Ok(()) => {
                if let Some((deltas, added)) = deltas {
                    set_rollup_deltas(connection, false).await?;
                    deltas.add(connection, self.inner.selection.table, &added).await?;
                }
                Ok(())
            }
            Err(sqlx::Error::Database(e)) if e.code().as_deref() == Some("23505") => {
                tracing::warn!(
                    stage = self.inner.selection.stage,
                    "a frame claimed without a row had one: upserting its batch"
                );
                sqlx::query("ROLLBACK TO SAVEPOINT fresh_rows").execute(&mut *connection).await?;
                self.write_rows(connection, fresh, config_id, true).await
            }
            Err(e) => Err(e),
        }
    }

    /// Inserts rows (`replace`: upserts them) with one statement of one array parameter per
    /// column (`unnest`): a statement of one parameter per value cost 39 µs a row, mostly in
    /// binding and parsing; an upsert's speculative insertion 2.5 µs a row more than an insert.
    async fn write_rows(
        &self,
        connection: &mut PgConnection,
        rows: &[&(i64, &[Value])],
        config_id: i64,
        replace: bool,
    ) -> Result<(), sqlx::Error> {
        let table = self.inner.selection.table;
        let casts = &self.inner.casts;
        let arrays: Vec<String> = (0..3)
            .map(|i| format!("${}::bigint[]", i + 1))
            .chain(casts.iter().enumerate().map(|(c, cast)| format!("${}{cast}[]", c + 4)))
            .collect();
        let updates: Vec<String> = ["config_id", "run_id"]
            .into_iter()
            .chain(table.column_names())
            .map(|c| format!("{c} = excluded.{c}"))
            .collect();
        let sql = format!(
            "INSERT INTO {name} (frame_id, config_id, run_id, {columns})
             SELECT * FROM unnest({arrays}) {conflict}",
            name = table.name,
            columns = table.column_names().collect::<Vec<_>>().join(", "),
            arrays = arrays.join(", "),
            conflict = if replace {
                format!("ON CONFLICT (frame_id) DO UPDATE SET {}", updates.join(", "))
            } else {
                String::new()
            },
        );
        let frame_ids: Vec<i64> = rows.iter().map(|(id, _)| *id).collect();
        let mut query = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(frame_ids)
            .bind(vec![config_id; rows.len()])
            .bind(vec![self.inner.run_id; rows.len()]);
        // One array per column, of the column's type (NULLs included).
        for (c, (cast, column)) in casts.iter().zip(table.column_names()).enumerate() {
            let mismatch = |value: &Value| {
                sqlx::Error::Protocol(format!("{}.{column} ({cast}) cannot hold {value:?}", table.name))
            };
            let values = rows.iter().map(|(_, row)| &row[c]);
            query = match *cast {
                "::bigint" => query.bind(
                    values
                        .map(|v| match v {
                            Value::Null => Ok(None),
                            Value::Integer(i) => Ok(Some(*i)),
                            other => Err(mismatch(other)),
                        })
                        .collect::<Result<Vec<Option<i64>>, _>>()?,
                ),
                "::double precision" => query.bind(
                    values
                        .map(|v| match v {
                            Value::Null => Ok(None),
                            Value::Real(r) => Ok(Some(*r)),
                            Value::Integer(i) => Ok(Some(*i as f64)),
                            other => Err(mismatch(other)),
                        })
                        .collect::<Result<Vec<Option<f64>>, _>>()?,
                ),
                "::text" => query.bind(
                    values
                        .map(|v| match v {
                            Value::Null => Ok(None),
                            Value::Text(t) => Ok(Some(t.to_string())),
                            other => Err(mismatch(other)),
                        })
                        .collect::<Result<Vec<Option<String>>, _>>()?,
                ),
                _ => query.bind(
                    values
                        .map(|v| match v {
                            Value::Null => Ok(None),
                            Value::Blob(b) => Ok(Some(b.to_vec())),
                            other => Err(mismatch(other)),
                        })
                        .collect::<Result<Vec<Option<Vec<u8>>>, _>>()?,
                ),
            };
        }
        query.execute(&mut *connection).await?;
        Ok(())
    }

    /// The first ids of the in-flight leases the outcomes' frames lie in.
    fn leases_of(&self, outcomes: &[FrameOutcome]) -> HashSet<i64> {
        let in_flight = self.inner.in_flight.lock().expect("not poisoned");
        outcomes
            .iter()
            .filter_map(|o| {
                let id = o.frame_id();
                in_flight.range(..=id).next_back().filter(|(_, last)| id <= **last).map(|(first, _)| *first)
            })
            .collect()
    }

    /// Gives back this run's leases that no batch in flight holds; how many.
    async fn release_orphans(&self) -> Result<usize, StageStoreError> {
        let inner = &self.inner;
        let mine: Vec<i64> = self
            .retrying("looking for orphaned leases", || {
                sqlx::query_scalar("SELECT first_id FROM leases WHERE stage = $1 AND run_id = $2")
                    .bind(inner.selection.stage)
                    .bind(inner.run_id)
                    .fetch_all(&inner.pool)
            })
            .await?;
        let orphans: Vec<i64> = {
            let in_flight = inner.in_flight.lock().expect("not poisoned");
            mine.into_iter().filter(|first| !in_flight.contains_key(first)).collect()
        };
        if !orphans.is_empty() {
            tracing::info!(stage = inner.selection.stage, leases = orphans.len(), "giving back leases of lost claims");
            self.give_back(Some(&orphans)).await?;
        }
        Ok(orphans.len())
    }

    /// Frees the leases this run still holds for the stage (batches abandoned by shutdown).
    async fn give_back_leases(&self) -> Result<(), StageStoreError> {
        self.give_back(None).await
    }

    /// Deletes this run's leases of the stage (those starting at `firsts`, or all), and makes
    /// every cursor that passed them look back: their frames are pending again, and a worker
    /// that ends now (SIGTERM) must not leave them behind the others' cursors.
    async fn give_back(&self, firsts: Option<&[i64]>) -> Result<(), StageStoreError> {
        let inner = &self.inner;
        self.retrying("giving back leases", || async {
            let mut transaction = super::begin_bounded(&inner.pool, &inner.limits).await?;
            let given_back: Option<i64> = sqlx::query_scalar(
                "WITH gone AS (DELETE FROM leases WHERE stage = $1 AND run_id = $2
                                 AND ($3::bigint[] IS NULL OR first_id = ANY($3)) RETURNING first_id)
                 SELECT min(first_id) FROM gone",
            )
            .bind(inner.selection.stage)
            .bind(inner.run_id)
            .bind(firsts)
            .fetch_one(&mut *transaction)
            .await?;
            if let Some(first) = given_back {
                rewind_cursors(&mut transaction, inner.selection.stage, first - 1).await?;
            }
            transaction.commit().await
        })
        .await
    }
}

/// A lease is live (SQL, over the holder's run `h`): running, and its heartbeat fresh.
const LIVE: &str = "(h.status = 'running' AND h.heartbeat_at >= now() - make_interval(secs => h.lease_s))";

/// The lease `l` may hold frames of this selection, whose trips are `$3` (SQL; NULL, and a
/// lease's NULL: every trip).
const OVERLAPS_TRIPS: &str = "(l.trips IS NULL OR $3::bigint[] IS NULL OR l.trips && $3::bigint[])";

/// Sets [`rollup::DELTAS_SETTING`] until the transaction ends (or the savepoint it was set
/// after is rolled back to).
async fn set_rollup_deltas(connection: &mut PgConnection, on: bool) -> Result<(), sqlx::Error> {
    sqlx::query("SELECT set_config($1, $2, true)")
        .bind(rollup::DELTAS_SETTING)
        .bind(if on { "on" } else { "off" })
        .execute(connection)
        .await
        .map(drop)
}

/// The earlier of two optional frame ids.
fn earliest(a: Option<i64>, b: Option<i64>) -> Option<i64> {
    match (a, b) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    }
}

/// Makes every cursor of `stage` that has passed `after` look again from there before its
/// selection is done: the frames after it were in leases given back unwritten.
pub(super) async fn rewind_cursors(connection: &mut PgConnection, stage: &str, after: i64) -> Result<(), sqlx::Error> {
    sqlx::query(
        "UPDATE claim_cursors SET rescan_from = least(coalesce(rescan_from, $2), $2) WHERE stage = $1 AND next_id > $2",
    )
    .bind(stage)
    .bind(after)
    .execute(&mut *connection)
    .await
    .map(drop)
}

#[async_trait::async_trait]
impl StageStore for PgStageStore {
    /// The next batch for this worker (`after` is not needed: the cursor is shared); empty
    /// when every frame is done, or held by this worker.
    async fn claim(&self, _after: i64, limit: usize) -> Result<Vec<ClaimedFrame>, StageStoreError> {
        self.pending_batch(limit).await
    }

    /// Every pending frame (other workers' writes change the count anyway).
    async fn count_pending_before_writes(&self) -> Result<u64, StageStoreError> {
        self.count_pending().await
    }

    fn is_shared(&self) -> bool {
        true
    }

    async fn others_on_stage(&self) -> Result<Vec<(i64, u64)>, StageStoreError> {
        self.count_others().await
    }

    /// Only the frames this run still holds leases on; `run_id` is the store's own. The
    /// claimed frames give the rows' cells, for the rollup's deltas.
    async fn write_outcomes(
        &self,
        _run_id: i64,
        outcomes: Vec<FrameOutcome>,
        frames: Vec<Arc<[Frame]>>,
        clear_failures: bool,
    ) -> Result<Written, StageStoreError> {
        self.write_batch(outcomes, frames, clear_failures).await
    }

    /// Gives back the leases of abandoned batches.
    async fn release(&self) -> Result<(), StageStoreError> {
        self.give_back_leases().await
    }
}

/// A read-only walk over a stage's pending frames on PostgreSQL: no lease is taken, and the
/// frames other workers hold are included.
pub(in crate::catalogue) struct PgPendingScan {
    pub pool: PgPool,
    pub selection: Selection,
    pub catalogue: Location,
}

#[async_trait::async_trait]
impl PendingScan for PgPendingScan {
    async fn positions(&self, after: i64, limit: usize) -> Result<Vec<PendingPosition>, StoreError> {
        pending_positions(&self.pool, &self.selection, after, limit)
            .await
            .map_err(|source| StageStoreError::Postgres { catalogue: self.catalogue.clone(), source }.into())
    }
}

async fn beat(pool: &PgPool, run_id: i64, stage: &str, lease: Duration) -> Result<(), sqlx::Error> {
    sqlx::query("UPDATE runs SET heartbeat_at = now(), stage = $2, lease_s = $3 WHERE run_id = $1")
        .bind(run_id)
        .bind(stage)
        .bind(lease.as_secs_f64())
        .execute(pool)
        .await
        .map(drop)
}

/// Keeps the run's heartbeat fresh until the stage's I/O is dropped. Each beat's outcome
/// feeds the process's outage clock (see [`SessionLimits`]); where no beat has reached the
/// server for the reconnection time, `cut_off` is cancelled: a partitioned worker's query in
/// flight may never return, and this is how it learns to give up.
async fn heartbeat(
    pool: PgPool,
    limits: SessionLimits,
    cut_off: tokio_util::sync::CancellationToken,
    run_id: i64,
    stage: &'static str,
    lease: Duration,
) {
    let period = (lease / 3).max(Duration::from_millis(100));
    let mut last_beat = std::time::Instant::now();
    loop {
        tokio::time::sleep(period).await;
        // A beat without an answer within a period is late anyway: the next one is due.
        let wait = period.max(Duration::from_secs(1));
        match tokio::time::timeout(wait, beat(&pool, run_id, stage, lease)).await {
            Ok(Ok(())) => {
                last_beat = std::time::Instant::now();
                limits.connection_works();
                continue;
            }
            Ok(Err(e)) => {
                tracing::warn!("heartbeat to PostgreSQL failed ({}); retrying", crate::catalogue::sql_text(&e))
            }
            Err(_) => tracing::warn!(
                "heartbeat to PostgreSQL had no answer within {wait:?}; retrying (others take this worker's batches \
                 once its heartbeat is older than its lease, {lease:?})"
            ),
        }
        limits.connection_failed();
        if last_beat.elapsed() >= limits.reconnect_for && !cut_off.is_cancelled() {
            tracing::error!(
                "no heartbeat of this worker reached PostgreSQL for {} s (run.reconnect_s): cut off, giving up",
                limits.reconnect_for.as_secs()
            );
            cut_off.cancel();
        }
    }
}

/// A failure of frame `f` that keeps it from being claimed: failed in this run, or under
/// this configuration permanently or out of attempts (unless all failures are retried).
fn excluding_failure(run: &str) -> String {
    format!("SELECT 1 FROM failures x WHERE x.frame_id = f.frame_id AND x.stage = $2 AND {}", failure_excludes(run))
}

/// Whether the failure row `x` keeps its frame from being claimed (see [`excluding_failure`]).
fn failure_excludes(run: &str) -> String {
    format!("(x.last_run_id = {run} OR (x.config_id = $1 AND NOT $4 AND NOT (x.retryable = 1 AND x.attempts < $3)))")
}

/// The declared types of the upstream columns a claim reads, looked up once per claim.
fn upstream_types(selection: &Selection) -> Result<Vec<SqlType>, sqlx::Error> {
    (selection.table.needs[..selection.upstream_count()].iter())
        .map(|need| {
            crate::catalogue::schema::need_type(need).ok_or_else(|| {
                sqlx::Error::Protocol(format!(
                    "stage {} needs {}.{}, which no stage declares",
                    selection.stage, need.table, need.column
                ))
            })
        })
        .collect()
}

/// A claimed row's upstream columns (after the frame's eleven and whether it has a row),
/// read as their declared types.
fn upstream_values(types: &[SqlType], row: &sqlx::postgres::PgRow) -> Result<Vec<Value>, sqlx::Error> {
    (types.iter().enumerate())
        .map(|(i, ty)| {
            let index = 12 + i;
            Ok(match ty {
                SqlType::Integer => row.try_get::<Option<i64>, _>(index)?.map_or(Value::Null, Value::Integer),
                SqlType::Real => row.try_get::<Option<f64>, _>(index)?.map_or(Value::Null, Value::Real),
                SqlType::Text | SqlType::Json => {
                    row.try_get::<Option<String>, _>(index)?.map_or(Value::Null, |v| Value::Text(v.into()))
                }
                SqlType::Blob => {
                    row.try_get::<Option<Vec<u8>>, _>(index)?.map_or(Value::Null, |v| Value::Blob(v.into()))
                }
            })
        })
        .collect()
}

fn trips_sql(selection: &Selection) -> String {
    selection.trips_sql("f.trip_pk")
}

/// The claim's scan. $1 config id, $2 stage, $3 max attempts, $4 retry all failures, $5 after,
/// $6 run id, $7 limit; `in_range`: also $8 until, and leases are not looked at (the range is
/// a dead worker's lease being taken over).
///
/// Each `NOT EXISTS` stays a per-frame primary-key probe (`OFFSET 0` keeps the planner from
/// turning it into a join), so a claim walks `frames` in key order from the cursor and stops
/// at its limit, whatever the statistics say; a join plan hashed whole tables. The scan from
/// the cursor has no upper bound: with one, the planner estimated the range at 800 rows,
/// collected and probed all 100,000 frames past the cursor, and sorted them (460 ms).
fn scan_sql(selection: &Selection, in_range: bool) -> String {
    let (until, leases) = if in_range {
        ("AND f.frame_id <= $8", String::new())
    } else {
        (
            "",
            // Another worker's lease holds the frame. The leases of every trip are read once
            // per statement, as an array of ranges (a probe of `leases` per frame cost more
            // than the rest of the claim); only where a lease of some trips exists is it
            // looked for per frame.
            "AND NOT coalesce(f.frame_id <@ ANY (coalesce((SELECT array_agg(int8range(l.first_id, l.last_id, '[]'))
                                                           FROM leases l WHERE l.stage = $2 AND l.trips IS NULL),
                                                          '{}')), false)
             AND NOT ((SELECT EXISTS (SELECT 1 FROM leases l WHERE l.stage = $2 AND l.trips IS NOT NULL))
                      AND EXISTS (SELECT 1 FROM leases l WHERE l.stage = $2 AND l.trips IS NOT NULL
                                  AND l.first_id <= f.frame_id AND l.last_id >= f.frame_id
                                  AND f.trip_pk = ANY(l.trips) OFFSET 0))"
                .to_string(),
        )
    };
    // One probe of the stage's table and one of `failures` per frame, each kept a per-frame
    // lookup by LATERAL ... OFFSET 0 (a join the planner may turn into a scan of the whole
    // table): whether the frame has a row, of which configuration, and its failure if any.
    // Past the highest frame a table holds (its horizon, read once per statement, in the
    // statement's own snapshot) a frame has no row there: the probe is skipped (a one-time
    // filter before it), so new frames, appended past every row, cost a walk of `frames`.
    format!(
        "SELECT f.frame_id, f.trip_pk, f.sensor_pk, f.kind, f.time_ns, f.lat, f.lon, f.alt_m, f.heading_deg,
                {path}, x.stage IS NOT NULL, o.config_id IS NOT NULL {upstream}
         FROM frames f {upstream_joins}
         LEFT JOIN LATERAL (SELECT o.config_id FROM {table} o
                            WHERE o.frame_id = f.frame_id AND f.frame_id <= (SELECT max(frame_id) FROM {table})
                            OFFSET 0) o ON true
         LEFT JOIN LATERAL (SELECT x.stage, x.last_run_id, x.config_id, x.retryable, x.attempts FROM failures x
                            WHERE x.frame_id = f.frame_id AND x.stage = $2
                              AND f.frame_id <= (SELECT max(frame_id) FROM failures)
                            OFFSET 0) x ON true
         WHERE f.frame_id > $5 {until} AND f.kind IN ({kinds}) {trips}
           AND NOT coalesce(o.config_id = $1, false)
           AND NOT coalesce({excluded}, false)
           {leases}
         ORDER BY f.frame_id LIMIT $7",
        path = if selection.with_path { "f.path" } else { "NULL::text" },
        upstream = selection.upstream_columns(),
        upstream_joins = selection.upstream_joins(selection.with_upstream),
        kinds = selection.kinds_sql(),
        trips = trips_sql(selection),
        table = selection.table.name,
        excluded = failure_excludes("$6"),
    )
}

/// Pending frames after `after`, leases aside, read-only (`run --plan`).
async fn pending_positions(
    pool: &PgPool,
    selection: &Selection,
    after: i64,
    limit: usize,
) -> Result<Vec<PendingPosition>, sqlx::Error> {
    // The range form without an upper bound: no lease is excluded; run id 0 is nobody's.
    let rows = sqlx::query(sqlx::AssertSqlSafe(scan_sql(selection, true)))
        .bind(selection.config_id)
        .bind(selection.stage)
        .bind(i64::from(selection.max_attempts))
        .bind(selection.retry_failed)
        .bind(after)
        .bind(0_i64)
        .bind(limit as i64)
        .bind(i64::MAX)
        .fetch_all(pool)
        .await?;
    Ok(rows
        .iter()
        .map(|row| PendingPosition {
            frame_id: row.get(0),
            lat: row.get(5),
            lon: row.get(6),
            unix_seconds: UtcNanos(row.get(4)).unix_seconds(),
        })
        .collect())
}

/// Pending frames, leases aside. $1-$4 as in [`scan_sql`], $5 the run id.
fn count_sql(selection: &Selection) -> String {
    format!(
        "SELECT count(*) FROM frames f WHERE f.kind IN ({kinds}) {trips}
             AND NOT EXISTS (SELECT 1 FROM {table} o WHERE o.frame_id = f.frame_id AND o.config_id = $1)
             AND NOT EXISTS ({excluding_failure})",
        kinds = selection.kinds_sql(),
        trips = trips_sql(selection),
        table = selection.table.name,
        excluding_failure = excluding_failure("$5"),
    )
}

/// Which of the batch's frames `ids` still exist, with the rollup cell each lies in. A batch's
/// frames lie in a range of ids: where that range is dense (the usual batch, a lease), one
/// range scan of the key reads them, instead of a probe per id (retried failures).
async fn frame_cells(connection: &mut PgConnection, ids: &[i64]) -> Result<HashMap<i64, CellKey>, sqlx::Error> {
    let (Some(&low), Some(&high)) = (ids.iter().min(), ids.iter().max()) else { return Ok(HashMap::new()) };
    let wanted: HashSet<i64> = ids.iter().copied().collect();
    let rows: Vec<(i64, i64, i64, String)> = if high.abs_diff(low) < 4 * ids.len() as u64 {
        sqlx::query_as("SELECT frame_id, trip_pk, time_ns, kind FROM frames WHERE frame_id BETWEEN $1 AND $2")
            .bind(low)
            .bind(high)
            .fetch_all(&mut *connection)
            .await?
    } else {
        sqlx::query_as("SELECT frame_id, trip_pk, time_ns, kind FROM frames WHERE frame_id = ANY($1)")
            .bind(ids)
            .fetch_all(&mut *connection)
            .await?
    };
    rows.into_iter()
        .filter(|(frame_id, ..)| wanted.contains(frame_id))
        .map(|(frame_id, trip_pk, time_ns, kind)| {
            let kind = kind.parse::<FrameKind>().map_err(|e| sqlx::Error::Decode(e.into()))?;
            Ok((frame_id, CellKey::of(trip_pk, time_ns, kind)))
        })
        .collect()
}
