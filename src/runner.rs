//! The runner: the one place that knows about claiming, concurrency, retries, progress,
//! cancellation and writing. Stages only turn frames into rows.
//!
//! Per stage, in pipeline order:
//! ```text
//! claimer --(semaphore: at most `workers` batches in flight)--> batch tasks --> writer
//! ```
//! The claimer walks pending frames in `frame_id` order; each batch task runs the stage
//! (retrying transient batch errors with backoff and jitter); the single writer commits each
//! batch in one transaction. On shutdown the claimer stops, batches in flight finish and are
//! committed, and the run returns `interrupted`.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;

use tokio::sync::{Semaphore, mpsc};
use tokio::task::JoinSet;
use tokio_util::sync::CancellationToken;

use crate::catalogue::{Catalogue, ClaimedFrame, StageStore};
use crate::contract::{BatchError, Frame, FrameOutcome, RowChecks, Selection};
use crate::progress::Progress;
use crate::retry::jittered_backoff;
use crate::stage::Stage;

/// How a run works through the stages.
#[derive(Clone)]
pub struct RunOptions {
    pub stages: Vec<Arc<dyn Stage>>,
    pub trip_keys: Vec<i64>,
    pub workers: usize,
    pub batch_size: usize,
    /// Retryable frame failures are retried by later runs until they have this many attempts.
    pub max_attempts: u32,
    /// Retry every failed frame, permanent ones included.
    pub retry_failed: bool,
    /// Transient batch errors: attempts within this run, and the first backoff.
    pub batch_attempts: u32,
    pub backoff: Duration,
    /// PostgreSQL: how long a claim holds its frames without the worker's heartbeat.
    pub lease: Duration,
}

/// What a run did for one stage.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct StageSummary {
    pub stage: String,
    pub pending_at_start: u64,
    pub written: u64,
    pub failed: u64,
    /// Of `failed`, those a later run tries again (retryable): `drivemeta status` counts them
    /// as pending until they run out of attempts.
    pub retryable: u64,
    /// Frames whose inputs are not final yet (see [`FrameOutcome::Waiting`]): later runs
    /// try them again.
    pub waiting: u64,
    /// Why the stage stopped before its work was done (quota, interrupt), if it did.
    pub stopped: Option<String>,
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RunSummary {
    pub stages: Vec<StageSummary>,
    pub interrupted: bool,
}

impl RunSummary {
    pub fn failed(&self) -> u64 {
        self.stages.iter().map(|s| s.failed).sum()
    }
    /// Of [`RunSummary::failed`], those a later run tries again.
    pub fn retryable(&self) -> u64 {
        self.stages.iter().map(|s| s.retryable).sum()
    }
    pub fn written(&self) -> u64 {
        self.stages.iter().map(|s| s.written).sum()
    }
    pub fn stopped(&self) -> bool {
        self.stages.iter().any(|s| s.stopped.is_some())
    }
}

/// A run's setting (its batch size, its batches at once) capped by what the stage wants
/// ([`Stage::batch_size`], [`Stage::batches_at_once`]); at least one.
fn capped_by_stage(stage_wants: Option<usize>, run: usize) -> usize {
    stage_wants.map_or(run, |most| most.min(run)).max(1)
}

/// The writer merges batches waiting for it into one transaction up to about this many rows.
const MAX_ROWS_PER_COMMIT: usize = 16_384;

/// How often a worker on a shared (PostgreSQL) catalogue reads the other workers' counts for
/// the stage-wide progress.
const OTHERS_POLL: Duration = Duration::from_secs(2);

/// A stage's results for one batch, on their way to the writer.
struct BatchResult {
    outcomes: Vec<FrameOutcome>,
    /// The claimed frames, in the outcomes' order (batches merged for one commit append).
    frames: Vec<Arc<[Frame]>>,
    clear_failures: bool,
}

/// Runs the stages over their pending frames until done or `shutdown` is cancelled.
pub async fn run_stages(
    catalogue: &Catalogue,
    run_id: i64,
    options: &RunOptions,
    progress: &Progress,
    shutdown: &CancellationToken,
) -> anyhow::Result<RunSummary> {
    let mut summary = RunSummary::default();
    for stage in &options.stages {
        if shutdown.is_cancelled() {
            summary.interrupted = true;
            break;
        }
        let stage_summary = run_stage(catalogue, run_id, Arc::clone(stage), options, progress, shutdown).await?;
        summary.stages.push(stage_summary);
        if shutdown.is_cancelled() {
            summary.interrupted = true;
            break;
        }
    }
    Ok(summary)
}

/// Reads the other workers' counts on the stage into `counter`: `seen` holds each worker's
/// count when first seen (the baseline: it may have done other stages before) and now.
/// Workers that have ended keep what they did while this one watched.
async fn follow_others(
    io: &dyn StageStore,
    seen: &mut HashMap<i64, (u64, u64)>,
    counter: &mut crate::progress::Counter,
) {
    if let Ok(others) = io.others_on_stage().await {
        for (run, frames) in others {
            seen.entry(run).or_insert((frames, frames)).1 = frames;
        }
        counter.set_others(seen.values().map(|(first, last)| last.saturating_sub(*first)).sum());
    }
}

async fn run_stage(
    catalogue: &Catalogue,
    run_id: i64,
    stage: Arc<dyn Stage>,
    options: &RunOptions,
    progress: &Progress,
    shutdown: &CancellationToken,
) -> anyhow::Result<StageSummary> {
    let config_id = catalogue.stage_config_id(stage.name(), stage.version(), &stage.params()).await?;
    let selection = Arc::new(stage.selection(
        Some(config_id),
        options.trip_keys.clone(),
        options.retry_failed,
        options.max_attempts,
    ));
    let io = catalogue.stage_store(Selection::clone(&selection), run_id, options.lease).await?;
    // The frames the run's writes could change the count of are counted before any write;
    // the rest (on SQLite those past the horizon: a whole fresh stage, or a night's new
    // frames) while the work goes on. The progress total grows when that count arrives.
    let pending_before_writes = io.count_pending_before_writes().await?;
    let mut pending_unchanged_by_writes = {
        let io = Arc::clone(&io);
        tokio::spawn(async move { io.count_pending_unchanged_by_writes().await })
    };
    tracing::debug!(stage = stage.name(), pending_before_writes, horizon = io.horizon(), config_id, "stage starting");
    let mut counter = progress.frames(stage.name(), pending_before_writes);

    // Cancelled on shutdown, when the stage asks to stop, or when the writer fails.
    let stop = shutdown.child_token();
    let stop_reason: Arc<std::sync::Mutex<Option<String>>> = Arc::default();
    let (results, mut to_write) = mpsc::channel::<BatchResult>(2);

    let writer = {
        let io = io.clone();
        let selection = Arc::clone(&selection);
        let stop = stop.clone();
        tokio::spawn(async move {
            let (mut written, mut failed, mut retryable, mut waiting) = (0, 0, 0, 0);
            let mut writing = Duration::ZERO;
            let mut pending = None;
            // On a shared catalogue the others' progress counts too: polled, each worker's
            // count when first seen the baseline (it may have done other stages before).
            let mut others_polled = tokio::time::interval(OTHERS_POLL);
            let mut others_seen = HashMap::new();
            loop {
                let batch = tokio::select! {
                    _ = others_polled.tick(), if io.is_shared() => {
                        follow_others(&*io, &mut others_seen, &mut counter).await;
                        continue;
                    }
                    counted = &mut pending_unchanged_by_writes, if pending.is_none() => {
                        let total = pending_before_writes + counted.context("counting pending frames")??;
                        tracing::debug!(stage = selection.stage, pending = total, config_id, "stage pending frames counted");
                        counter.set_total(total);
                        pending = Some(total);
                        continue;
                    }
                    batch = to_write.recv() => batch,
                };
                let Some(mut batch) = batch else { break };
                // Batches that finished while the last commit ran share one transaction:
                // fewer commits, and fewer page-cache resets for the claimer.
                while batch.outcomes.len() < MAX_ROWS_PER_COMMIT
                    && let Ok(more) = to_write.try_recv()
                {
                    batch.outcomes.extend(more.outcomes);
                    batch.frames.extend(more.frames);
                    batch.clear_failures |= more.clear_failures;
                }
                let started = std::time::Instant::now();
                let result = io.write_outcomes(run_id, batch.outcomes, batch.frames, batch.clear_failures).await;
                writing += started.elapsed();
                match result {
                    Ok(counts) => {
                        written += counts.done;
                        failed += counts.failed;
                        retryable += counts.retryable;
                        waiting += counts.waiting;
                        counter.advance_frames(counts.done, counts.failed + counts.waiting);
                    }
                    Err(error) => {
                        stop.cancel();
                        counter.finish("write failed");
                        return Err(anyhow::Error::new(error).context("writing stage results"));
                    }
                }
            }
            if io.is_shared() {
                // The closing line with what the others did up to now.
                follow_others(&*io, &mut others_seen, &mut counter).await;
            }
            tracing::debug!(stage = selection.stage, "writer busy {:.2}s", writing.as_secs_f64());
            let pending = match pending {
                Some(pending) => pending,
                None => {
                    // The work finished before the count did (a small run).
                    let total = pending_before_writes
                        + pending_unchanged_by_writes.await.context("counting pending frames")??;
                    counter.set_total(total);
                    total
                }
            };
            Ok((written, failed, retryable, waiting, counter, pending))
        })
    };

    // The table's conditions, evaluated on each batch's thread before its rows reach the
    // writer (which, on SQLite, leaves its own checks off where these are all of them).
    let checks = Arc::new(RowChecks::of(stage.table()));
    let batch_size = capped_by_stage(stage.batch_size(), options.batch_size);
    let semaphore = Arc::new(Semaphore::new(capped_by_stage(stage.batches_at_once(), options.workers)));
    let mut tasks = JoinSet::new();
    let mut cursor = 0_i64;
    let mut claiming = Duration::ZERO;
    // What the stage decides for the whole selection (its remote requests) before any batch.
    let scan = Selection { with_path: false, with_upstream: false, ..Selection::clone(&selection) };
    if let Err(reason) = stage.before_batches(&scan).await {
        tracing::warn!("stage stopping: {reason}");
        stop_reason.lock().expect("not poisoned").get_or_insert(reason);
        stop.cancel();
    }
    let claim_result: anyhow::Result<()> = async {
        while !stop.is_cancelled() {
            // Claim first, then wait for a free worker: the claim query overlaps the work
            // in flight instead of idling a worker while it runs.
            let started = std::time::Instant::now();
            let batch = io.claim(cursor, batch_size).await.context("claiming frames")?;
            claiming += started.elapsed();
            let Some(last) = batch.last() else { break };
            cursor = last.frame.frame_id;
            let permit = tokio::select! {
                permit = Arc::clone(&semaphore).acquire_owned() => permit?,
                () = stop.cancelled() => break,
            };
            let stage = Arc::clone(&stage);
            let results = results.clone();
            let task_stop = stop.clone();
            let stop_reason = Arc::clone(&stop_reason);
            let options = options.clone();
            let checks = Arc::clone(&checks);
            tasks.spawn(async move {
                let _permit = permit;
                let stop = task_stop;
                match process_batch(stage.as_ref(), batch, &checks, &options, &stop).await {
                    Ok(Some(result)) => {
                        // The writer only goes away on error, which has cancelled `stop`.
                        let _ = results.send(result).await;
                    }
                    Ok(None) => {}
                    Err(reason) => {
                        tracing::warn!("stage stopping: {reason}");
                        stop_reason.lock().expect("not poisoned").get_or_insert(reason);
                        stop.cancel();
                    }
                }
            });
            // Reap finished tasks as we go so the set stays small.
            while let Some(joined) = tasks.try_join_next() {
                if let Err(error) = joined {
                    stop.cancel();
                    tracing::error!("a batch task failed: {error}");
                }
            }
        }
        Ok(())
    }
    .await;
    while let Some(joined) = tasks.join_next().await {
        if let Err(error) = joined {
            stop.cancel();
            tracing::error!("a batch task failed: {error}");
        }
    }
    drop(results);
    tracing::debug!(stage = stage.name(), "claimer busy {:.2}s", claiming.as_secs_f64());
    let (written, failed, retryable, waiting, mut counter, pending) = writer.await??;
    claim_result?;
    io.release().await?;

    let stopped = if shutdown.is_cancelled() {
        Some("interrupted".to_string())
    } else {
        stop_reason.lock().expect("not poisoned").clone()
    };
    counter.finish(stopped.as_deref().unwrap_or("done"));
    Ok(StageSummary {
        stage: stage.name().to_string(),
        pending_at_start: pending,
        written,
        failed,
        retryable,
        waiting,
        stopped,
    })
}

/// Runs the stage on one batch, retrying transient errors, and holds its rows to `checks`.
/// `Ok(None)`: abandoned because of shutdown (frames stay pending). `Err(reason)`: the stage
/// asked to stop.
async fn process_batch(
    stage: &dyn Stage,
    batch: Vec<ClaimedFrame>,
    checks: &RowChecks,
    options: &RunOptions,
    stop: &CancellationToken,
) -> Result<Option<BatchResult>, String> {
    let clear_failures = batch.iter().any(|c| c.had_failure);
    // Shared, so that a retry hands the stage the same frames without copying them.
    let frames: Arc<[Frame]> = batch.into_iter().map(|c| c.frame).collect();
    let ids: Vec<i64> = frames.iter().map(|f| f.frame_id).collect();
    let all_failed = |error: &str, retryable: bool| -> Vec<FrameOutcome> {
        ids.iter().map(|&frame_id| FrameOutcome::Failed { frame_id, error: error.to_string(), retryable }).collect()
    };
    let mut attempt = 1;
    let outcomes = loop {
        match stage.process(Arc::clone(&frames)).await {
            Ok(outcomes) => break checked(complete(&ids, outcomes), checks),
            Err(BatchError::Stop(reason)) => return Err(reason),
            Err(BatchError::Fail(reason)) => break all_failed(&reason, false),
            Err(BatchError::Retry(reason)) if attempt >= options.batch_attempts => {
                break all_failed(&format!("{reason} (after {attempt} attempts)"), true);
            }
            Err(BatchError::Retry(reason)) => {
                let delay = backoff(options.backoff, attempt);
                tracing::warn!(stage = stage.name(), attempt, "{reason}; retrying in {:.1}s", delay.as_secs_f64());
                tokio::select! {
                    () = tokio::time::sleep(delay) => {}
                    () = stop.cancelled() => return Ok(None),
                }
                attempt += 1;
            }
        }
    };
    Ok(Some(BatchResult { outcomes, frames: vec![frames], clear_failures }))
}

/// `outcomes` with each row that breaks its table's conditions (or types) turned into its
/// frame's failure, which says so: a stage's bug, so trying again cannot help. The other
/// frames of the batch keep their rows (in the database the broken check failed the whole
/// batch's transaction, and with it the run).
fn checked(mut outcomes: Vec<FrameOutcome>, checks: &RowChecks) -> Vec<FrameOutcome> {
    for outcome in &mut outcomes {
        if let FrameOutcome::Done { frame_id, values } = outcome
            && let Some(why) = checks.violation(values)
        {
            tracing::warn!(frame_id = *frame_id, "{why}");
            *outcome = FrameOutcome::Failed {
                frame_id: *frame_id,
                error: format!(
                    "{why}: the stage made a value its table does not admit (a drivemeta bug: please report it)"
                ),
                retryable: false,
            };
        }
    }
    outcomes
}

/// Exponential backoff with full jitter, capped at a minute.
fn backoff(base: Duration, attempt: u32) -> Duration {
    jittered_backoff(base, attempt, Duration::from_secs(60))
}

/// Exactly one outcome per claimed frame: extra or duplicate outcomes are dropped, missing
/// ones become retryable failures. A stage bug must not write rows for frames it was not given.
fn complete(ids: &[i64], outcomes: Vec<FrameOutcome>) -> Vec<FrameOutcome> {
    // The usual case, one outcome per frame in claim order, needs no map.
    if outcomes.len() == ids.len() && outcomes.iter().zip(ids).all(|(outcome, &id)| outcome.frame_id() == id) {
        return outcomes;
    }
    let mut by_id: std::collections::HashMap<i64, FrameOutcome> = std::collections::HashMap::with_capacity(ids.len());
    for outcome in outcomes {
        let id = outcome.frame_id();
        if ids.binary_search(&id).is_ok() {
            by_id.entry(id).or_insert(outcome);
        } else {
            tracing::warn!(frame_id = id, "stage returned a result for a frame it was not given; ignored");
        }
    }
    ids.iter()
        .map(|&frame_id| {
            by_id.remove(&frame_id).unwrap_or_else(|| FrameOutcome::Failed {
                frame_id,
                error: "stage returned no result for this frame".into(),
                retryable: true,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::contract::Value;

    #[test]
    fn complete_fills_gaps_and_drops_strangers() {
        let ids = [1, 2, 3];
        let done = |frame_id| FrameOutcome::Done { frame_id, values: vec![Value::Null] };
        let outcomes = complete(&ids, vec![done(3), done(1), done(9), done(1)]);
        assert_eq!(outcomes.len(), 3);
        assert_eq!(outcomes[0], done(1));
        assert!(matches!(outcomes[1], FrameOutcome::Failed { frame_id: 2, retryable: true, .. }));
        assert_eq!(outcomes[2], done(3));
    }

    /// A sun stage whose row for frame 2 names a time of day its table does not admit.
    struct OneBadRow;

    #[async_trait::async_trait]
    impl Stage for OneBadRow {
        fn table(&self) -> &'static crate::contract::StageTable {
            &crate::stage::sun::SUN_TABLE
        }
        fn version(&self) -> u32 {
            1
        }
        fn params(&self) -> serde_json::Value {
            serde_json::json!({})
        }
        fn reads_files(&self) -> bool {
            false
        }
        async fn process(&self, frames: Arc<[Frame]>) -> Result<Vec<FrameOutcome>, BatchError> {
            Ok(frames
                .iter()
                .map(|frame| {
                    let time_of_day = if frame.frame_id == 2 { "noon" } else { "day" };
                    let values = vec![
                        Value::Real(10.0),
                        Value::Real(180.0),
                        Value::Real(10.1),
                        Value::Null,
                        Value::Null,
                        Value::Text(time_of_day.into()),
                        Value::Null,
                    ];
                    FrameOutcome::Done { frame_id: frame.frame_id, values }
                })
                .collect())
        }
    }

    /// The row that breaks a condition fails its frame, with the column, the value and the
    /// condition; the batch's other rows are written and the run goes on. On SQLite the
    /// writer leaves the sun table's checks to the runner, so without the runner's the row
    /// would be stored.
    #[tokio::test]
    async fn a_row_its_table_does_not_admit_fails_its_frame_alone() {
        let (_dir, catalogue, run_id, _) = crate::catalogue::test_catalogue_of_image_frames(3).await;
        let connection = rusqlite::Connection::open(catalogue.sqlite_file().unwrap()).unwrap();
        let options = RunOptions {
            stages: vec![Arc::new(OneBadRow)],
            trip_keys: Vec::new(),
            workers: 1,
            batch_size: 10,
            max_attempts: 3,
            retry_failed: false,
            batch_attempts: 1,
            backoff: Duration::from_millis(1),
            lease: Duration::from_secs(60),
        };
        let progress = Progress::new(crate::progress::ProgressMode::None, Duration::from_secs(60));
        let summary = run_stages(&catalogue, run_id, &options, &progress, &CancellationToken::new()).await.unwrap();
        let stage = &summary.stages[0];
        assert_eq!((stage.written, stage.failed, stage.retryable), (2, 1, 0), "{stage:?}");
        let written: Vec<(i64, String)> = connection
            .prepare("SELECT frame_id, time_of_day FROM sun ORDER BY frame_id")
            .unwrap()
            .query_map([], |row| Ok((row.get(0)?, row.get(1)?)))
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(written, [(1, "day".to_string()), (3, "day".to_string())]);
        let (frame, error): (i64, String) = connection
            .query_row("SELECT frame_id, last_error FROM failures WHERE stage = 'sun'", [], |row| {
                Ok((row.get(0)?, row.get(1)?))
            })
            .unwrap();
        assert_eq!(frame, 2);
        assert!(error.starts_with("sun.time_of_day = 'noon': breaks CHECK (time_of_day = 'day' OR"), "{error}");
    }

    #[test]
    fn a_stage_caps_the_run_s_setting_and_never_below_one() {
        assert_eq!(capped_by_stage(None, 4), 4);
        assert_eq!(capped_by_stage(Some(1), 4), 1);
        assert_eq!(capped_by_stage(Some(8), 2), 2);
        assert_eq!(capped_by_stage(Some(0), 2), 1);
        assert_eq!(capped_by_stage(None, 0), 1);
    }

    #[test]
    fn backoff_grows_and_is_capped() {
        let base = Duration::from_millis(100);
        for attempt in 1..30 {
            let delay = backoff(base, attempt);
            let ceiling = base.saturating_mul(1 << attempt.min(16)).min(Duration::from_secs(60));
            assert!(delay <= ceiling && delay >= ceiling / 2, "{attempt}: {delay:?}");
        }
    }
}
