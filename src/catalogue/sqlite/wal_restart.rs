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
//! syncs), and its next transaction finds the WAL copied whole and starts it again. Where
//! the checkpoint could not copy every frame (a reader was in the WAL since before the
//! writer's commit: the claimer mid-claim, an analyst's query), the writer tries again after
//! its next commit, a bounded number of times. A reader that begins once the WAL is copied
//! whole reads the database alone and does not hold the restart back; one that began
//! between the commit and the checkpoint's end and still reads at the next commit does, and
//! the WAL then grows until the claimer's next checkpoint, as it always did before.

/// Tries after one of the claimer's checkpoints before the writer leaves the WAL to the
/// next: each is a checkpoint of one batch's pages.
const TRIES: u32 = 8;

/// The writer's side of the restart, kept with its connection.
#[derive(Debug, Default)]
pub(super) struct WalRestart {
    /// How many tries the writer has made since the claimer's last checkpoint, while it is
    /// trying.
    trying: Option<u32>,
}

/// What a passive checkpoint reports (`PRAGMA wal_checkpoint`'s last two columns).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Checkpointed {
    /// The WAL's length in frames.
    pub log: i64,
    /// Of them, how many are in the database now.
    pub copied: i64,
}

/// A passive checkpoint on `connection`: copies what it can of the WAL into the database
/// without waiting for any reader or writer. The claimer's and the writer's both.
pub(super) fn passive_checkpoint(connection: &rusqlite::Connection) -> rusqlite::Result<Checkpointed> {
    connection.query_row("PRAGMA wal_checkpoint(PASSIVE)", [], |row| {
        Ok(Checkpointed { log: row.get(1)?, copied: row.get(2)? })
    })
}

impl WalRestart {
    /// After each of the writer's commits: `claimer_checkpointed` says whether the claimer
    /// has checkpointed since the last call; `checkpoint` runs a passive checkpoint on the
    /// writer's connection. Returns whether it ran one.
    pub fn after_commit<E>(
        &mut self,
        claimer_checkpointed: bool,
        checkpoint: impl FnOnce() -> Result<Checkpointed, E>,
    ) -> Result<bool, E> {
        let tries = match self.trying {
            None if !claimer_checkpointed => return Ok(false),
            None => 0,
            Some(tries) => tries,
        };
        let Checkpointed { log, copied } = checkpoint()?;
        self.trying = if copied >= log {
            // Not checked by a further checkpoint: a reader that begins now reads the
            // database alone and cannot hold the restart back, and each checkpoint is two
            // syncs on the thread that every frame waits for.
            tracing::trace!(tries, log, "the WAL copied whole: the next transaction starts it again");
            None
        } else if tries + 1 >= TRIES {
            tracing::debug!(log, copied, "the WAL not copied whole after {TRIES} tries: readers in it");
            None
        } else {
            Some(tries + 1)
        };
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn after(restart: &mut WalRestart, claimer: bool, log: i64, copied: i64) -> bool {
        restart.after_commit::<()>(claimer, || Ok(Checkpointed { log, copied })).unwrap()
    }

    #[test]
    fn the_writer_checkpoints_after_the_claimer_did_until_the_wal_is_copied_whole() {
        let mut restart = WalRestart::default();
        assert!(!after(&mut restart, false, 900, 0), "nothing asked");
        assert!(after(&mut restart, true, 1_000, 990), "the claimer checkpointed");
        // A reader was in the WAL: the frames after its snapshot stayed, so the writer tries
        // again after its next commit, and copies it whole.
        assert!(after(&mut restart, false, 1_010, 1_010));
        assert!(!after(&mut restart, false, 12, 0), "done until the claimer's next checkpoint");
        assert!(!after(&mut restart, false, 30, 0));
        assert!(after(&mut restart, true, 1_200, 1_200));
        assert!(!after(&mut restart, false, 10, 0), "copied whole at the first try");
    }

    #[test]
    fn the_writer_gives_up_after_its_tries_and_an_empty_wal_needs_none() {
        let mut restart = WalRestart::default();
        let runs: Vec<bool> = (0..12).map(|k| after(&mut restart, k == 0, 1_000 + k, 500)).collect();
        assert_eq!(runs.iter().filter(|ran| **ran).count(), TRIES as usize);
        assert!(!after(&mut restart, false, 2_000, 500));
        assert!(after(&mut restart, true, 0, 0));
        assert!(!after(&mut restart, false, 0, 0), "an empty WAL starts from its beginning anyway");
    }

    #[test]
    fn a_failed_checkpoint_is_passed_on() {
        let mut restart = WalRestart::default();
        assert_eq!(restart.after_commit(true, || Err("disk I/O error")), Err("disk I/O error"));
    }
}
