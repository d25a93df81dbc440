//! The WAL started again from its beginning during a stage run, so that it stays the size
//! of one checkpoint interval instead of growing by every page the run writes.
//!
//! SQLite appends each commit's pages to the WAL and starts it again from its first frame
//! only when a writer begins a transaction while every frame in it has been copied into the
//! database, and no reader is using it. The claimer's passive checkpoints (see
//! `claims::ROWS_PER_CHECKPOINT`) copy what was committed when they ran, but the writer
//! commits again before its next transaction begins, so the WAL was never copied whole at
//! that moment and never restarted: it grew to about the size of the stage's table (172 MB in
//! a weather run of 1,000,000 frames; gigabytes at 30 million), each page a new block of the
//! file, all of it deleted when the last connection closed.
//!
//! So after each of the claimer's checkpoints, the writer, right after its next commit,
//! copies what it committed since (a passive checkpoint of its own: a batch's pages, and two
//! syncs), and its next transaction finds the WAL copied whole. Whether SQLite then
//! restarted it shows in the next checkpoint's length of the WAL: shorter than before, it
//! did; otherwise a reader was in the WAL at that moment and the writer tries again after
//! its next commit, a bounded number of times.

/// Tries after one of the claimer's checkpoints before the writer leaves the WAL to the
/// next: each is a checkpoint of one batch's pages.
const TRIES: u32 = 8;

/// The writer's side of the restart, kept with its connection.
#[derive(Debug, Default)]
pub(super) struct WalRestart {
    /// The WAL's length after the writer's last try, and how many tries it has made.
    trying: Option<(i64, u32)>,
}

impl WalRestart {
    /// After each of the writer's commits: `claimer_checkpointed` says whether the claimer
    /// has checkpointed since the last call; `checkpoint` runs a passive checkpoint on the
    /// writer's connection and returns the WAL's length in frames. Returns whether it ran
    /// one.
    pub fn after_commit<E>(
        &mut self,
        claimer_checkpointed: bool,
        checkpoint: impl FnOnce() -> Result<i64, E>,
    ) -> Result<bool, E> {
        let tries = match self.trying {
            None if !claimer_checkpointed => return Ok(false),
            None => 0,
            Some((_, tries)) => tries,
        };
        let log = checkpoint()?;
        self.trying = match self.trying {
            // Shorter than at the last try, which every commit since made longer: the
            // transaction after that try started the WAL again.
            Some((log_before, _)) if log <= log_before => {
                tracing::trace!(tries, log_before, log, "the WAL started again");
                None
            }
            _ if log == 0 => None,
            _ if tries + 1 >= TRIES => {
                tracing::debug!(log, "the WAL not started again after {TRIES} tries: readers in it");
                None
            }
            _ => Some((log, tries + 1)),
        };
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn after(restart: &mut WalRestart, claimer: bool, log: i64) -> bool {
        restart.after_commit::<()>(claimer, || Ok(log)).unwrap()
    }

    #[test]
    fn the_writer_checkpoints_after_the_claimer_did_until_the_wal_is_shorter() {
        let mut restart = WalRestart::default();
        assert!(!after(&mut restart, false, 900), "nothing asked");
        assert!(after(&mut restart, true, 1_000), "the claimer checkpointed");
        // A reader was in the WAL: it went on growing, so the writer tries again.
        assert!(after(&mut restart, false, 1_010));
        // Restarted: 12 frames of one transaction.
        assert!(after(&mut restart, false, 12));
        assert!(!after(&mut restart, false, 30), "done until the claimer's next checkpoint");
        assert!(after(&mut restart, true, 1_200));
    }

    #[test]
    fn the_writer_gives_up_after_its_tries_and_an_empty_wal_needs_none() {
        let mut restart = WalRestart::default();
        let runs: Vec<bool> = (0..12).map(|k| after(&mut restart, k == 0, 1_000 + k)).collect();
        assert_eq!(runs.iter().filter(|ran| **ran).count(), TRIES as usize);
        assert!(!after(&mut restart, false, 2_000));
        assert!(after(&mut restart, true, 0));
        assert!(!after(&mut restart, false, 0), "an empty WAL starts from its beginning anyway");
    }

    #[test]
    fn a_failed_checkpoint_is_passed_on() {
        let mut restart = WalRestart::default();
        assert_eq!(restart.after_commit(true, || Err("disk I/O error")), Err("disk I/O error"));
    }
}
