//! What a batch of outcomes writes, whatever the database: the part of the result-or-failure
//! invariant both backends share. A done frame gets its row (and loses its failure row); a
//! failed or waiting frame gets a failure row (and loses its row of an outdated
//! configuration, so that `labels` never shows a value the current configuration would not
//! produce). The backends differ only in how they send these to their database.

use crate::contract::{FrameOutcome, StageTable, Value, Written};

/// The failure row upsert, in SQLite's placeholders (through [`super::dialect::Dialect::sql`] on
/// PostgreSQL). Attempts add up while the configuration stays the same and start again
/// when it changes. Parameters: ?1 frame, ?2 stage, ?3 configuration, ?4 retryable, ?5 the
/// reason, ?6 now, ?7 run, ?8 the attempts it counts.
pub(super) const UPSERT_FAILURE: &str = "INSERT INTO failures (frame_id, stage, config_id, attempts, retryable, \
                                           last_error, first_failed_at, last_failed_at, last_run_id)
     VALUES (?1, ?2, ?3, ?8, ?4, ?5, ?6, ?6, ?7)
     ON CONFLICT (frame_id, stage) DO UPDATE SET
         attempts = CASE WHEN failures.config_id = excluded.config_id
                         THEN failures.attempts + excluded.attempts ELSE excluded.attempts END,
         config_id = excluded.config_id,
         retryable = excluded.retryable,
         last_error = excluded.last_error,
         last_failed_at = excluded.last_failed_at,
         last_run_id = excluded.last_run_id";

/// A failure row to upsert with [`UPSERT_FAILURE`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct FailureRow<'a> {
    pub frame_id: i64,
    pub reason: &'a str,
    pub retryable: bool,
    /// The attempts it counts: 1 for a failure, 0 for a frame waiting for its data (it
    /// stays pending whatever the number of runs).
    pub attempts: i64,
}

/// A batch's outcomes sorted into what they write.
#[derive(Debug, Default)]
pub(super) struct BatchWrites<'a> {
    /// Result rows: the frame and its values in the declared columns' order.
    pub rows: Vec<(i64, &'a [Value])>,
    pub failures: Vec<FailureRow<'a>>,
    pub written: Written,
}

/// A stage returned a row whose width is not its table's (a bug in the stage: the batch is
/// not written).
#[derive(Debug, thiserror::Error)]
#[error("a row of {given} values for the {declared} columns of {table}")]
pub struct WrongWidth {
    pub table: &'static str,
    pub given: usize,
    pub declared: usize,
}

impl<'a> BatchWrites<'a> {
    /// Sorts `outcomes` (those the backend still writes: of frames that exist and that it
    /// holds) into rows and failures, and counts them. A frame given twice (one worker's two
    /// batches of one lease, taken over again after an outage hid its own heartbeat) is
    /// written once, by its last outcome: one statement cannot write a row twice, and the
    /// outcomes are of the same frame, stage and configuration.
    pub fn of(table: &StageTable, outcomes: impl IntoIterator<Item = &'a FrameOutcome>) -> Result<Self, WrongWidth> {
        let mut outcomes: Vec<&FrameOutcome> = outcomes.into_iter().collect();
        // Batches come in frame order: only where they do not is a frame looked for twice.
        if !outcomes.windows(2).all(|w| w[0].frame_id() < w[1].frame_id()) {
            let mut seen = std::collections::HashSet::with_capacity(outcomes.len());
            outcomes = outcomes.into_iter().rev().filter(|outcome| seen.insert(outcome.frame_id())).collect();
            outcomes.reverse();
        }
        let mut writes = BatchWrites::default();
        for outcome in outcomes {
            match outcome {
                FrameOutcome::Done { frame_id, values } => {
                    if values.len() != table.columns.len() {
                        return Err(WrongWidth {
                            table: table.name,
                            given: values.len(),
                            declared: table.columns.len(),
                        });
                    }
                    writes.rows.push((*frame_id, values));
                    writes.written.done += 1;
                }
                FrameOutcome::Failed { frame_id, error, retryable } => {
                    writes.failures.push(FailureRow {
                        frame_id: *frame_id,
                        reason: error,
                        retryable: *retryable,
                        attempts: 1,
                    });
                    writes.written.failed += 1;
                    writes.written.retryable += u64::from(*retryable);
                }
                FrameOutcome::Waiting { frame_id, reason } => {
                    writes.failures.push(FailureRow { frame_id: *frame_id, reason, retryable: true, attempts: 0 });
                    writes.written.waiting += 1;
                }
            }
        }
        Ok(writes)
    }

    /// The frames of the result rows (whose failure rows go).
    pub fn done_ids(&self) -> impl Iterator<Item = i64> + '_ {
        self.rows.iter().map(|(id, _)| *id)
    }

    /// The frames of the failure rows (whose stage rows go).
    pub fn failed_ids(&self) -> impl Iterator<Item = i64> + '_ {
        self.failures.iter().map(|f| f.frame_id)
    }
}

impl From<WrongWidth> for sqlx::Error {
    /// An encoding error, which the PostgreSQL writer does not retry (unlike a protocol
    /// error, which may be a lost connection).
    fn from(error: WrongWidth) -> Self {
        sqlx::Error::Encode(Box::new(error))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::sun::SUN_TABLE;

    fn done(frame_id: i64, width: usize) -> FrameOutcome {
        FrameOutcome::Done { frame_id, values: vec![Value::Real(1.0); width] }
    }

    #[test]
    fn outcomes_sort_into_rows_and_failures_with_their_attempts() {
        let width = SUN_TABLE.columns.len();
        let outcomes = vec![
            done(1, width),
            FrameOutcome::Failed { frame_id: 2, error: "corrupt".into(), retryable: false },
            FrameOutcome::Waiting { frame_id: 3, reason: "not final".into() },
            done(4, width),
            FrameOutcome::Failed { frame_id: 5, error: "429".into(), retryable: true },
        ];
        let writes = BatchWrites::of(&SUN_TABLE, &outcomes).unwrap();
        assert_eq!(writes.done_ids().collect::<Vec<_>>(), [1, 4]);
        assert_eq!(writes.failed_ids().collect::<Vec<_>>(), [2, 3, 5]);
        assert_eq!(writes.written, Written { done: 2, failed: 2, retryable: 1, waiting: 1 });
        assert_eq!(
            writes.failures,
            [
                FailureRow { frame_id: 2, reason: "corrupt", retryable: false, attempts: 1 },
                FailureRow { frame_id: 3, reason: "not final", retryable: true, attempts: 0 },
                FailureRow { frame_id: 5, reason: "429", retryable: true, attempts: 1 },
            ]
        );
        assert_eq!(writes.rows[1].1.len(), width);
    }

    #[test]
    fn a_frame_given_twice_is_written_once_by_its_last_outcome() {
        // One worker's two batches of one lease after an outage: PostgreSQL refuses an upsert
        // that names a row twice ("cannot affect row a second time").
        let width = SUN_TABLE.columns.len();
        let outcomes = vec![
            done(1, width),
            FrameOutcome::Failed { frame_id: 2, error: "timed out".into(), retryable: true },
            done(1, width),
            done(2, width),
        ];
        let writes = BatchWrites::of(&SUN_TABLE, &outcomes).unwrap();
        assert_eq!(writes.done_ids().collect::<Vec<_>>(), [1, 2]);
        assert!(writes.failures.is_empty());
        assert_eq!(writes.written, Written { done: 2, failed: 0, retryable: 0, waiting: 0 });
    }

    #[test]
    fn a_row_of_the_wrong_width_is_refused_with_the_table() {
        let outcomes = vec![done(1, SUN_TABLE.columns.len()), done(2, 2)];
        let error = BatchWrites::of(&SUN_TABLE, &outcomes).unwrap_err();
        assert_eq!(error.to_string(), format!("a row of 2 values for the {} columns of sun", SUN_TABLE.columns.len()));
    }
}
