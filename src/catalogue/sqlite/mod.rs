//! The catalogue in a SQLite file: its [`super::backend::Backend`] (`backend`), opening and
//! migrating it (`open`), its integrity checks and run lock (`integrity`, `lock`), its SQL
//! and DDL (`sql`, `dialect`), ingest, copy and the reader's connection (`ingest`, `copy`,
//! `reader`), the record of runs (`runs`); and here, its side of a stage run
//! ([`SqliteStageStore`]): claims after the run's cursor (`claims`, their rows read through
//! SQLite's C API by `raw_query`) and the batch writer (`writer`, its rows bound through the
//! same by `bound_upsert`), each on its own connection and its own thread
//! ([`ConnectionThread`]).
//!
//! These two are the hot path (every frame crosses them twice), so they use rusqlite on the
//! same SQLite library as sqlx: sqlx's SQLite driver copies every value and hands each row
//! across threads, which cost 5 µs per claimed frame (more than computing the sun's
//! position); rusqlite reads and writes a frame in under 1 µs. Both connections use the
//! catalogue's pragmas; the writer's differ where it leaves work to others (foreign keys:
//! see `writer::deleted_frames`; WAL checkpoints: the claimer, and the writer only to start
//! the WAL again, `wal_restart`; `CHECK` constraints: the runner, where `checks` finds it
//! evaluates all the table's).
//!
//! One run writes a SQLite catalogue at a time (the run lock), so the run's cursor is all a
//! claim needs to never hand out a frame twice.

mod backend;
mod bound_upsert;
mod checks;
mod claims;
mod copy;
pub(super) mod dialect;
mod ingest;
pub(super) mod integrity;
pub(super) mod lock;
pub(super) mod open;
mod raw_query;
pub(super) mod reader;
mod runs;
mod sql;
mod wal_restart;
mod writer;

pub(super) use backend::SqliteBackend;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rusqlite::{Connection, OpenFlags, OptionalExtension, params};

use super::rollup::{self, StageMeasures};
use super::stage_store::{ClaimedFrame, StageStore, StageStoreError};
use crate::contract::{Frame, FrameOutcome, PendingPosition, PendingScan, RowChecks, Selection, StoreError, Written};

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
pub struct SqliteStageStore {
    inner: Arc<Inner>,
    /// Claims and the pending scan's positions (the reader connection).
    claimer: Arc<ConnectionThread<Inner>>,
    /// Batches' writes (the writer connection).
    writer: Arc<ConnectionThread<Inner>>,
}

struct Inner {
    selection: Selection,
    claim_sql: String,
    lean_claim_sql: String,
    /// The claim's selection, reading only where and when (`run --plan`, a stage's
    /// [`crate::stage::Stage::before_batches`]).
    positions_sql: String,
    lean_positions_sql: String,
    /// See [`claims::horizon_sql`]; taken when the stage's claiming starts.
    horizon: i64,
    upsert_one_sql: String,
    upsert_many_sql: String,
    reader: Mutex<claims::Reader>,
    writer: Mutex<writer::Writer>,
    /// `PRAGMA data_version` of the writer when the stage began; see `writer::deleted_frames`.
    writer_data_version: i64,
    others_wrote: AtomicBool,
    /// Rows the writer has committed, and how many of them the claimer had when it last
    /// checkpointed the WAL; the committed rows between its checkpoints.
    committed_rows: AtomicU64,
    checkpointed_rows: AtomicU64,
    rows_per_checkpoint: u64,
    /// Whether the claimer has checkpointed since the writer last looked (`wal_restart`).
    claimer_checkpointed: AtomicBool,
    names: Mutex<claims::Names>,
    /// The stage's measures, for the rollup's deltas.
    measures: StageMeasures,
    add_cells_sql: String,
    mark_dependents_sql: Option<String>,
    path: PathBuf,
}

impl Inner {
    fn error(&self, source: rusqlite::Error) -> StageStoreError {
        StageStoreError::Sqlite { path: self.path.clone(), source: source.into() }
    }
}

impl SqliteStageStore {
    /// Opens the claim and write connections for one stage run on the catalogue at `path`.
    pub(super) fn open(path: PathBuf, selection: Selection) -> Result<SqliteStageStore, StageStoreError> {
        SqliteStageStore::open_checkpointing(path, selection, claims::ROWS_PER_CHECKPOINT)
    }

    /// [`SqliteStageStore::open`], the claimer checkpointing every `rows_per_checkpoint`
    /// committed rows.
    fn open_checkpointing(
        path: PathBuf,
        selection: Selection,
        rows_per_checkpoint: u64,
    ) -> Result<SqliteStageStore, StageStoreError> {
        let open = || -> rusqlite::Result<_> {
            let reader = open_connection(&path)?;
            let writer = open_connection(&path)?;
            // See `writer::deleted_frames` for why the writer does not enforce foreign keys
            // itself.
            writer.pragma_update(None, "foreign_keys", "OFF")?;
            // The claimer checkpoints instead (see `Inner::pending_batch`): the writer is the
            // one thread that every frame waits for. It copies only what it committed since
            // the claimer's last checkpoint, so that the WAL starts again (`wal_restart`).
            writer.pragma_update(None, "wal_autocheckpoint", 0)?;
            // For the same reason, SQLite's per-row CHECKs are left to the runner where it
            // evaluates every one the table holds (see `checks`). The pragma is the
            // connection's: its other writes lose no check that could fail (the failures'
            // `retryable` is bound from a bool; the runs' counters, the rollup's cells and
            // the stale trips have none).
            let create: Option<String> = writer
                .query_row(
                    "SELECT sql FROM sqlite_master WHERE type = 'table' AND name = ?",
                    [selection.table.name],
                    |row| row.get(0),
                )
                .optional()?;
            let unchecked =
                create.is_some_and(|create| checks::all_evaluated(&create, &RowChecks::of(selection.table)));
            if unchecked {
                writer.pragma_update(None, "ignore_check_constraints", "ON")?;
            }
            tracing::debug!(
                stage = selection.stage,
                "rows checked {}",
                if unchecked { "by the runner alone" } else { "by the runner and SQLite" }
            );
            let writer_data_version: i64 = writer.query_row("PRAGMA data_version", [], |row| row.get(0))?;
            // ?1 (the configuration) is not used by the horizon query.
            let horizon: i64 = reader.query_row(
                &claims::horizon_sql(&selection),
                params![rusqlite::types::Null, selection.stage],
                |row| row.get(0),
            )?;
            Ok((reader, writer, writer_data_version, horizon))
        };
        let (reader, writer, writer_data_version, horizon) =
            open().map_err(|source| StageStoreError::Sqlite { path: path.clone(), source: source.into() })?;
        let inner = Arc::new(Inner {
            claim_sql: claims::claim_sql(&selection, false),
            lean_claim_sql: claims::claim_sql(&selection, true),
            positions_sql: claims::positions_sql(&selection, false),
            lean_positions_sql: claims::positions_sql(&selection, true),
            horizon,
            upsert_one_sql: writer::upsert_sql(selection.table, 1),
            upsert_many_sql: writer::upsert_sql(selection.table, writer::ROWS_PER_INSERT),
            measures: StageMeasures::new(selection.table),
            add_cells_sql: rollup::add_stage_sql(selection.table),
            mark_dependents_sql: rollup::mark_dependents_sql(&dialect::SQLITE, selection.table),
            selection,
            reader: Mutex::new(claims::Reader::new(reader)),
            writer: Mutex::new(writer::Writer::new(writer)),
            writer_data_version,
            others_wrote: AtomicBool::new(false),
            committed_rows: AtomicU64::new(0),
            checkpointed_rows: AtomicU64::new(0),
            rows_per_checkpoint,
            claimer_checkpointed: AtomicBool::new(false),
            names: Mutex::default(),
            path,
        });
        let thread = |role: &str| {
            ConnectionThread::start(role, Arc::clone(&inner))
                .map(Arc::new)
                .map_err(|e| StageStoreError::Sqlite { path: inner.path.clone(), source: Box::new(e) })
        };
        Ok(SqliteStageStore { claimer: thread("sqlite-claims")?, writer: thread("sqlite-writes")?, inner })
    }

    /// Runs `work` on the store in a blocking thread of tokio's pool (rusqlite blocks),
    /// passing its panic on: for the counts, which open connections of their own.
    async fn blocking<T: Send + 'static>(&self, work: impl FnOnce(&Inner) -> T + Send + 'static) -> T {
        let inner = Arc::clone(&self.inner);
        let result = tokio::task::spawn_blocking(move || work(&inner)).await;
        result.unwrap_or_else(|e| std::panic::resume_unwind(e.into_panic()))
    }
}

/// Work on one connection of a [`SqliteStageStore`], run on a thread of its own in the order
/// asked.
///
/// On tokio's blocking pool each call went to whichever pooled thread woke first, so a
/// connection's work hopped between half a dozen threads, and a batch's rows (allocated where
/// the stage computed them) were freed wherever its write happened to run: each thread's heap
/// kept reaching for fresh pages. With one thread per connection a run of the sun stage uses
/// less CPU (see docs/performance.md, "One thread per connection").
struct ConnectionThread<S> {
    jobs: Option<std::sync::mpsc::Sender<Job<S>>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

type Job<S> = Box<dyn FnOnce(&S) + Send>;

impl<S: Send + Sync + 'static> ConnectionThread<S> {
    /// A thread named `name` that runs each job on `state` (the store's connections).
    fn start(name: &str, state: Arc<S>) -> std::io::Result<ConnectionThread<S>> {
        let (jobs, queue) = std::sync::mpsc::channel::<Job<S>>();
        let thread = std::thread::Builder::new().name(name.to_string()).spawn(move || {
            // Ends when the store's last handle is dropped (see `Drop`).
            for job in queue {
                job(&state);
            }
        })?;
        Ok(ConnectionThread { jobs: Some(jobs), thread: Some(thread) })
    }

    /// Runs `work` on the thread and waits for it without blocking the async runtime; a panic
    /// in `work` is passed on to the caller, and the thread goes on with the next job. As with
    /// `spawn_blocking`, `work` runs to its end even if the caller stops waiting.
    async fn run<T: Send + 'static>(&self, work: impl FnOnce(&S) -> T + Send + 'static) -> T {
        let (reply, answer) = tokio::sync::oneshot::channel();
        let job: Job<S> = Box::new(move |state| {
            let _ = reply.send(std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| work(state))));
        });
        let jobs = self.jobs.as_ref().expect("present until dropped");
        jobs.send(job).expect("the thread runs until its sender is dropped");
        match answer.await.expect("the thread answers every job it takes") {
            Ok(value) => value,
            Err(panic) => std::panic::resume_unwind(panic),
        }
    }
}

impl<S> Drop for ConnectionThread<S> {
    /// Waits for the thread to finish its last job and let go of its handle on the store, so
    /// that the store's connections are closed when the stage is (the command then seals or
    /// checks a file no connection still holds).
    fn drop(&mut self) {
        drop(self.jobs.take());
        if let Some(thread) = self.thread.take()
            && thread.join().is_err()
        {
            tracing::debug!("a SQLite connection thread ended in a panic");
        }
    }
}

#[async_trait::async_trait]
impl StageStore for SqliteStageStore {
    /// Up to `limit` pending frames with `frame_id > after`, in `frame_id` order.
    async fn claim(&self, after: i64, limit: usize) -> Result<Vec<ClaimedFrame>, StageStoreError> {
        self.claimer.run(move |inner| inner.pending_batch(after, limit)).await
    }

    /// Pending frames up to the horizon, counted now, before the run writes anything.
    async fn count_pending_before_writes(&self) -> Result<u64, StageStoreError> {
        let sql = claims::count_to_horizon_sql(&self.inner.selection);
        self.blocking(move |inner| inner.count(&sql)).await
    }

    /// Pending frames past the horizon: every applicable frame there, which the run's own
    /// writes cannot change, so this count may overlap the work (it is a scan of `frames`).
    async fn count_pending_unchanged_by_writes(&self) -> Result<u64, StageStoreError> {
        let sql = claims::count_past_horizon_sql(&self.inner.selection);
        self.blocking(move |inner| inner.count(&sql)).await
    }

    fn horizon(&self) -> Option<i64> {
        Some(self.inner.horizon)
    }

    async fn write_outcomes(
        &self,
        run_id: i64,
        outcomes: Vec<FrameOutcome>,
        frames: Vec<Arc<[Frame]>>,
        clear_failures: bool,
    ) -> Result<Written, StageStoreError> {
        self.writer.run(move |inner| inner.write_outcomes(run_id, &outcomes, &frames, clear_failures)).await
    }
}

#[async_trait::async_trait]
impl PendingScan for SqliteStageStore {
    async fn positions(&self, after: i64, limit: usize) -> Result<Vec<PendingPosition>, StoreError> {
        Ok(self.claimer.run(move |inner| inner.positions(after, limit)).await?)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::catalogue::Catalogue;
    use crate::contract::FrameKind;
    use crate::contract::{FrameOutcome, Value, Written};
    use crate::stage::sun::SUN_TABLE;
    use rusqlite::params;

    /// A fresh catalogue holding `frames` image frames (ids 1..=frames) of one trip, a run
    /// and a sun configuration (also the runner's tests').
    pub(crate) async fn catalogue(frames: i64) -> (tempfile::TempDir, Catalogue, i64, i64) {
        let dir = tempfile::tempdir().unwrap();
        let catalogue = Catalogue::open(&dir.path().join("c.sqlite")).await.unwrap();
        let connection = Connection::open(catalogue.sqlite_file().unwrap()).unwrap();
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
        let values = vec![
            Value::Real(frame_id as f64),
            Value::Real(1.0),
            Value::Real(2.0),
            Value::Null,
            Value::Integer(0),
            Value::Text("day".into()),
            Value::Null,
        ];
        FrameOutcome::Done { frame_id, values }
    }

    fn failed(frame_id: i64, retryable: bool) -> FrameOutcome {
        FrameOutcome::Failed { frame_id, error: "bad".into(), retryable }
    }

    async fn claim_all(io: &SqliteStageStore, limit: usize) -> Vec<i64> {
        let (mut ids, mut cursor) = (Vec::new(), 0);
        loop {
            let batch = io.claim(cursor, limit).await.unwrap();
            let Some(last) = batch.last() else { return ids };
            cursor = last.frame.frame_id;
            ids.extend(batch.iter().map(|c| c.frame.frame_id));
        }
    }

    #[tokio::test]
    async fn claims_before_and_past_the_horizon_agree_with_the_rows() {
        let (_dir, catalogue, run_id, config_id) = catalogue(100).await;
        let io = SqliteStageStore::open(catalogue.sqlite_file().unwrap().to_path_buf(), selection(config_id)).unwrap();
        assert_eq!(io.inner.horizon, 0, "a fresh stage has no horizon");
        // Done 1..=40 except 7; 7 failed for good, 8 failed retryably; 50 done with an old
        // configuration (pending again); 60 failed for good under an old configuration.
        let mut outcomes: Vec<FrameOutcome> = (1..=40).filter(|id| *id != 7 && *id != 8).map(done).collect();
        outcomes.extend([failed(7, false), failed(8, true), done(50), failed(60, false)]);
        io.write_outcomes(run_id, outcomes, Vec::new(), false).await.unwrap();
        let old = catalogue.stage_config_id("sun", 1, &serde_json::json!({"old": true})).await.unwrap();
        let connection = Connection::open(catalogue.sqlite_file().unwrap()).unwrap();
        connection.execute("UPDATE sun SET config_id = ? WHERE frame_id = 50", [old]).unwrap();
        connection.execute("UPDATE failures SET config_id = ? WHERE frame_id = 60", [old]).unwrap();
        drop(io);

        let expected: Vec<i64> = std::iter::once(8).chain(41..=100).collect();
        let io = SqliteStageStore::open(catalogue.sqlite_file().unwrap().to_path_buf(), selection(config_id)).unwrap();
        assert_eq!(io.horizon(), Some(60));
        // 8 and 41..=60 up to the horizon; 61..=100 past it.
        assert_eq!(io.count_pending_before_writes().await.unwrap(), 21);
        assert_eq!(io.count_pending_unchanged_by_writes().await.unwrap(), 40);
        // Batches that straddle the horizon and batches wholly past it.
        for limit in [1, 7, 1000] {
            assert_eq!(claim_all(&io, limit).await, expected, "batches of {limit}");
        }
        // The frame with a failure row says so (its failure is cleared on success).
        let first = io.claim(0, 1).await.unwrap();
        assert!(first[0].had_failure);
        let past = io.claim(60, 1).await.unwrap();
        assert_eq!((past[0].frame.frame_id, past[0].had_failure), (61, false));
    }

    #[tokio::test]
    async fn a_stage_of_some_kinds_claims_and_counts_only_those_and_one_of_every_kind_all() {
        let (_dir, catalogue, run_id, config_id) = catalogue(100).await;
        let connection = Connection::open(catalogue.sqlite_file().unwrap()).unwrap();
        // Every third frame a LiDAR sweep, every fifth of the rest another kind.
        connection.execute("UPDATE frames SET kind = 'lidar' WHERE frame_id % 3 = 0", []).unwrap();
        connection
            .execute("UPDATE frames SET kind = 'other' WHERE frame_id % 3 <> 0 AND frame_id % 5 = 0", [])
            .unwrap();
        let path = catalogue.sqlite_file().unwrap().to_path_buf();
        // Rows up to 30 make a horizon, so both the joined and the lean claims are walked.
        let io = SqliteStageStore::open(path.clone(), selection(config_id)).unwrap();
        io.write_outcomes(run_id, (1..=30).map(done).collect(), Vec::new(), false).await.unwrap();
        // 1..=20 written under an older configuration: pending again, before the horizon.
        let old = catalogue.stage_config_id("sun", 1, &serde_json::json!({"old": true})).await.unwrap();
        connection.execute("UPDATE sun SET config_id = ? WHERE frame_id <= 20", [old]).unwrap();
        drop(io);
        let of_kinds = |kinds: &[&str]| -> Vec<i64> {
            let kinds: Vec<String> = kinds.iter().map(|k| format!("'{k}'")).collect();
            let sql = format!("SELECT frame_id FROM frames WHERE kind IN ({}) ORDER BY frame_id", kinds.join(", "));
            let mut statement = connection.prepare(&sql).unwrap();
            statement.query_map([], |row| row.get(0)).unwrap().map(Result::unwrap).collect()
        };
        let pending = |ids: Vec<i64>| -> Vec<i64> { ids.into_iter().filter(|id| !(21..=30).contains(id)).collect() };
        for (kinds, names) in [
            (&[FrameKind::Image][..], &["image"][..]),
            (&[FrameKind::Image, FrameKind::Lidar][..], &["image", "lidar"][..]),
            (FrameKind::ALL, &["image", "lidar", "other"][..]),
        ] {
            let selection = Selection { kinds, ..selection(config_id) };
            let io = SqliteStageStore::open(path.clone(), selection).unwrap();
            assert_eq!(io.horizon(), Some(30));
            let expected = pending(of_kinds(names));
            for limit in [1, 7, 1000] {
                assert_eq!(claim_all(&io, limit).await, expected, "{names:?}, batches of {limit}");
            }
            let counted =
                io.count_pending_before_writes().await.unwrap() + io.count_pending_unchanged_by_writes().await.unwrap();
            assert_eq!(counted, expected.len() as u64, "{names:?}");
            let positions = io.positions(0, 1000).await.unwrap();
            assert_eq!(positions.iter().map(|p| p.frame_id).collect::<Vec<_>>(), expected, "{names:?}");
        }
    }

    #[tokio::test]
    async fn a_connection_thread_passes_panics_on_and_is_joined_when_dropped() {
        use std::sync::atomic::Ordering;
        /// Says when the thread has let go of it.
        struct State(Arc<AtomicBool>);
        impl Drop for State {
            fn drop(&mut self) {
                self.0.store(true, Ordering::SeqCst);
            }
        }
        let dropped = Arc::new(AtomicBool::new(false));
        let thread = Arc::new(ConnectionThread::start("test", Arc::new(State(Arc::clone(&dropped)))).unwrap());

        // A job's panic reaches its caller, and the thread goes on with the next job.
        let t = Arc::clone(&thread);
        let panicked = tokio::spawn(async move { t.run(|_| panic!("a job's panic")).await }).await;
        assert!(panicked.unwrap_err().is_panic());
        assert_eq!(thread.run(|_| 7).await, 7);

        // A job runs to its end though its caller stops waiting, and dropping the last handle
        // waits for it: the state is let go of when the drop returns.
        let (started, has_started) = std::sync::mpsc::channel();
        let t = Arc::clone(&thread);
        let slow = tokio::spawn(async move {
            t.run(move |_| {
                started.send(()).unwrap();
                // Long enough that the checks below run while it sleeps, even on a loaded machine.
                std::thread::sleep(Duration::from_secs(1));
            })
            .await
        });
        tokio::task::spawn_blocking(move || has_started.recv().unwrap()).await.unwrap();
        slow.abort();
        assert!(slow.await.unwrap_err().is_cancelled());
        assert!(!dropped.load(Ordering::SeqCst), "the job is still running");
        drop(thread);
        assert!(dropped.load(Ordering::SeqCst), "the thread still held the state after the drop");
    }

    #[tokio::test]
    async fn multi_row_upserts_replace_outdated_rows_and_count() {
        let (_dir, catalogue, run_id, config_id) = catalogue(100).await;
        let io = SqliteStageStore::open(catalogue.sqlite_file().unwrap().to_path_buf(), selection(config_id)).unwrap();
        // 70 rows: two full multi-row statements and a remainder of 6, one failure between.
        let mut outcomes: Vec<FrameOutcome> = (1..=70).map(done).collect();
        outcomes[40] = failed(41, true);
        assert_eq!(
            io.write_outcomes(run_id, outcomes, Vec::new(), false).await.unwrap(),
            Written { done: 69, failed: 1, retryable: 1, waiting: 0 }
        );
        // Rewritten: the same frames' rows are replaced, the failure cleared.
        let outcomes: Vec<FrameOutcome> = (1..=70).map(done).collect();
        assert_eq!(
            io.write_outcomes(run_id, outcomes, Vec::new(), true).await.unwrap(),
            Written { done: 70, failed: 0, retryable: 0, waiting: 0 }
        );
        let connection = Connection::open(catalogue.sqlite_file().unwrap()).unwrap();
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
        let io = SqliteStageStore::open(catalogue.sqlite_file().unwrap().to_path_buf(), selection(config_id)).unwrap();
        let waiting = |frame_id| FrameOutcome::Waiting { frame_id, reason: "no data yet".into() };
        // More runs than max_attempts (3): a waiting frame is still pending, a failing one not.
        for _ in 0..5 {
            let written =
                io.write_outcomes(run_id, vec![waiting(1), failed(2, true), done(3)], Vec::new(), true).await.unwrap();
            assert_eq!(written, Written { done: 1, failed: 1, retryable: 1, waiting: 1 });
        }
        drop(io);
        let io = SqliteStageStore::open(catalogue.sqlite_file().unwrap().to_path_buf(), selection(config_id)).unwrap();
        assert_eq!(claim_all(&io, 10).await, vec![1]);
        let connection = Connection::open(catalogue.sqlite_file().unwrap()).unwrap();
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
    async fn the_wal_starts_again_after_each_checkpoint_instead_of_growing_with_the_run() {
        let (_dir, catalogue, run_id, config_id) = catalogue(0).await;
        let path = catalogue.sqlite_file().unwrap().to_path_buf();
        let mut connection = Connection::open(&path).unwrap();
        let insert = connection.transaction().unwrap();
        for id in 1..=40_000_i64 {
            insert
                .execute(
                    "INSERT INTO frames (frame_id, trip_pk, sensor_pk, time_ns, lat, lon, kind) VALUES (?, 1, 1, ?, 40.4, -80.0, 'image')",
                    params![id, id * 1_000_000_000],
                )
                .unwrap();
        }
        insert.commit().unwrap();
        // The frames copied into the database and the WAL emptied, as after an ingest.
        connection.query_row("PRAGMA wal_checkpoint(TRUNCATE)", [], |_| Ok(())).unwrap();
        drop(connection);
        // A checkpoint every 2,000 rows: the run's 40,000 rows in 160 batches of 250, claimed
        // two at a time. In a run the claimer checkpoints while the writer's transaction is
        // open, which then commits pages the checkpoint has not copied before the writer's
        // next transaction begins; here another connection's transaction, open while each
        // pair is claimed and committed after, does the same.
        let io = SqliteStageStore::open_checkpointing(path.clone(), selection(config_id), 2_000).unwrap();
        let mut other = Connection::open(&path).unwrap();
        let wal = path.with_extension("sqlite-wal");
        let (mut cursor, mut sizes) = (0, Vec::new());
        for pair in 0.. {
            let open = other.transaction_with_behavior(rusqlite::TransactionBehavior::Immediate).unwrap();
            open.execute("INSERT INTO sensors (name) VALUES (?)", [format!("sensor-{pair}")]).unwrap();
            let mut batches = Vec::new();
            for _ in 0..2 {
                let batch = io.claim(cursor, 250).await.unwrap();
                if let Some(last) = batch.last() {
                    cursor = last.frame.frame_id;
                    batches.push(batch);
                }
            }
            open.commit().unwrap();
            if batches.is_empty() {
                break;
            }
            for batch in batches {
                let outcomes = batch.iter().map(|claimed| done(claimed.frame.frame_id)).collect();
                io.write_outcomes(run_id, outcomes, Vec::new(), false).await.unwrap();
                sizes.push(std::fs::metadata(&wal).unwrap().len());
            }
        }
        assert_eq!(sizes.len(), 160);
        // Grown for the first checkpoints' rows, then written again from its beginning: the
        // file is no longer after the last batch than after the first fifth of them.
        let early = *sizes[..32].iter().max().unwrap();
        let last = *sizes.last().unwrap();
        assert!(last <= early, "the WAL grew from {early} to {last} bytes");
        let rows: i64 =
            Connection::open(&path).unwrap().query_row("SELECT count(*) FROM sun", [], |row| row.get(0)).unwrap();
        assert_eq!(rows, 40_000);
    }

    #[tokio::test]
    async fn a_reader_in_the_wal_makes_the_writer_try_again_until_the_wal_is_copied_whole() {
        let (_dir, catalogue, run_id, config_id) = catalogue(1_000).await;
        let path = catalogue.sqlite_file().unwrap().to_path_buf();
        Connection::open(&path).unwrap().query_row("PRAGMA wal_checkpoint(TRUNCATE)", [], |_| Ok(())).unwrap();
        // Batches of 30 rows, the claimer checkpointing every 100: at the fifth claim (120
        // rows committed) and then not before the ninth.
        let io = SqliteStageStore::open_checkpointing(path.clone(), selection(config_id), 100).unwrap();
        async fn write_next(io: &SqliteStageStore, run_id: i64, cursor: &mut i64) {
            let claimed = io.claim(*cursor, 30).await.unwrap();
            *cursor = claimed.last().unwrap().frame.frame_id;
            let outcomes = claimed.iter().map(|claimed| done(claimed.frame.frame_id)).collect();
            io.write_outcomes(run_id, outcomes, Vec::new(), false).await.unwrap();
        }
        let mut cursor = 0;
        for _ in 0..4 {
            write_next(&io, run_id, &mut cursor).await;
        }
        // An analyst's transaction begins while those batches are in the WAL only: it reads
        // them from there, up to the fourth.
        let mut analyst = Connection::open(&path).unwrap();
        let reading = analyst.transaction().unwrap();
        let _: i64 = reading.query_row("SELECT count(*) FROM sun", [], |row| row.get(0)).unwrap();
        // The fifth claim checkpoints up to the analyst's snapshot; the writer's checkpoint
        // after the fifth batch cannot copy that batch past it.
        write_next(&io, run_id, &mut cursor).await;
        reading.commit().unwrap();
        // The analyst gone, the writer's try after the sixth batch copies the WAL whole, and
        // the seventh batch's transaction starts it from its beginning: written over its
        // first frames, the file does not grow.
        write_next(&io, run_id, &mut cursor).await;
        let wal = path.with_extension("sqlite-wal");
        let before = std::fs::metadata(&wal).unwrap().len();
        write_next(&io, run_id, &mut cursor).await;
        let after = std::fs::metadata(&wal).unwrap().len();
        assert_eq!(after, before, "the WAL grew from {before} to {after} bytes: not started again");
    }

    #[tokio::test]
    async fn results_for_frames_deleted_after_their_claim_are_dropped() {
        let (_dir, catalogue, run_id, config_id) = catalogue(10).await;
        let io = SqliteStageStore::open(catalogue.sqlite_file().unwrap().to_path_buf(), selection(config_id)).unwrap();
        let claimed = io.claim(0, 10).await.unwrap();
        assert_eq!(claimed.len(), 10);
        // Someone else's SQL deletes two claimed frames (cascading to nothing yet).
        let connection = Connection::open(catalogue.sqlite_file().unwrap()).unwrap();
        connection.execute("DELETE FROM frames WHERE frame_id IN (3, 9)", []).unwrap();
        let outcomes: Vec<FrameOutcome> = claimed
            .iter()
            .map(|c| if c.frame.frame_id == 9 { failed(9, true) } else { done(c.frame.frame_id) })
            .collect();
        assert_eq!(
            io.write_outcomes(run_id, outcomes, Vec::new(), false).await.unwrap(),
            Written { done: 8, failed: 0, retryable: 0, waiting: 0 }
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

    #[tokio::test]
    async fn a_claimed_frame_holds_each_column_as_stored_and_a_column_of_another_type_fails_the_claim() {
        use crate::stage::weather::WEATHER_TABLE;
        use crate::timescale::UtcNanos;
        let (_dir, catalogue, run_id, sun_config) = catalogue(3).await;
        let connection = Connection::open(catalogue.sqlite_file().unwrap()).unwrap();
        connection
            .execute_batch(
                "INSERT INTO trips (trip_pk, trip_id, ingested_at) VALUES (2, 'trip-b', 'now');
                 INSERT INTO sensors (sensor_pk, name) VALUES (2, 'lidar-top');
                 UPDATE frames SET trip_pk = 2, sensor_pk = 2, kind = 'lidar', lat = NULL, lon = NULL
                  WHERE frame_id = 2;
                 UPDATE frames SET alt_m = 251.5, heading_deg = 359.5, path = 'trip-a/cam/1.jpg', lat = 40.25,
                                   lon = -79.75, time_ns = 1500000000123456789
                  WHERE frame_id = 1;",
            )
            .unwrap();
        // The sun's altitude is frame 1's upstream value; frame 2 has no sun row.
        let sun =
            SqliteStageStore::open(catalogue.sqlite_file().unwrap().to_path_buf(), selection(sun_config)).unwrap();
        let mut sun_row = done(1);
        if let FrameOutcome::Done { values, .. } = &mut sun_row {
            values[0] = Value::Real(-12.5);
        }
        sun.write_outcomes(run_id, vec![sun_row, failed(3, true)], Vec::new(), false).await.unwrap();
        drop(sun);
        let weather_config = catalogue.stage_config_id("weather", 1, &serde_json::json!({})).await.unwrap();
        connection
            .execute(
                "INSERT INTO failures (frame_id, stage, config_id, attempts, retryable, last_error, first_failed_at,
                                       last_failed_at, last_run_id)
                 VALUES (1, 'weather', ?, 1, 1, 'timed out', 'now', 'now', ?)",
                params![weather_config, run_id],
            )
            .unwrap();
        let weather = Selection {
            stage: "weather",
            table: &WEATHER_TABLE,
            config_id: Some(weather_config),
            kinds: FrameKind::ALL,
            with_path: true,
            with_upstream: true,
            trip_keys: Vec::new(),
            retry_failed: false,
            max_attempts: 3,
        };
        let io = SqliteStageStore::open(catalogue.sqlite_file().unwrap().to_path_buf(), weather.clone()).unwrap();
        let claimed = io.claim(0, 2).await.unwrap();
        let expected = [
            ClaimedFrame {
                frame: Frame {
                    frame_id: 1,
                    trip_pk: 1,
                    trip_id: "trip-a".into(),
                    sensor: "cam".into(),
                    kind: FrameKind::Image,
                    time: UtcNanos(1_500_000_000_123_456_789),
                    lat: Some(40.25),
                    lon: Some(-79.75),
                    alt_m: Some(251.5),
                    heading_deg: Some(359.5),
                    path: Some("trip-a/cam/1.jpg".into()),
                    upstream: vec![Value::Real(-12.5)],
                },
                had_failure: true,
            },
            ClaimedFrame {
                frame: Frame {
                    frame_id: 2,
                    trip_pk: 2,
                    trip_id: "trip-b".into(),
                    sensor: "lidar-top".into(),
                    kind: FrameKind::Lidar,
                    time: UtcNanos(2_000_000_000),
                    lat: None,
                    lon: None,
                    alt_m: None,
                    heading_deg: None,
                    path: None,
                    upstream: vec![Value::Null],
                },
                had_failure: false,
            },
        ];
        assert_eq!(claimed.len(), 2);
        for (claimed, expected) in claimed.iter().zip(&expected) {
            assert_eq!((&claimed.frame, claimed.had_failure), (&expected.frame, expected.had_failure));
        }
        // A hand-edited frame whose latitude is text: the claim fails and says which column,
        // as rusqlite's reads did, instead of handing the stage a made-up position.
        connection
            .execute_batch("PRAGMA ignore_check_constraints = ON; UPDATE frames SET lat = 'north' WHERE frame_id = 3;")
            .unwrap();
        let error = io.claim(2, 10).await.unwrap_err().to_string();
        assert!(error.contains("column 5") && error.contains("Text"), "{error}");
        // The statement is usable again after the failed claim.
        assert_eq!(io.claim(0, 1).await.unwrap()[0].frame.frame_id, 1);
    }
}
