//! A worker's session with a shared catalogue: the limits its transactions, statements and
//! reconnections carry ([`SessionLimits`]), and which errors are a lost connection, worth
//! retrying once the server is back ([`is_connection_loss`]). The backends' sessions apply
//! them (`postgres::session`); a SQLite file has one local writer, which the defaults do not
//! constrain.

use std::time::Duration;

/// How long a worker's statements and transactions may take on a shared catalogue, so that
/// one stopped (SIGSTOP), stalled or cut-off worker costs the others at most about a lease
/// and itself gives up instead of hanging.
///
/// Claims and the weather cache's bookkeeping serialise the fleet with transaction-scoped
/// advisory locks: a worker stopped inside such a transaction used to hold the lock, and
/// every other worker waited for it, for as long as it was stopped. Now, within those
/// transactions, the server ends one left idle longer than `idle_in_transaction` (its locks
/// freed; the worker's next statement fails as a lost connection, and it retries), gives up
/// sending to a client that acknowledges nothing for as long (`tcp_user_timeout`: a host
/// cut off mid-answer), and cancels any statement after `statement`; the client gives up on
/// an answer after `answer`, just after the server's own cancel. A statement may be long (a
/// worker's first claim on a large catalogue walks the frames done before), so a partitioned
/// host learns it from its heartbeats instead: where none has reached the server for
/// `reconnect_for`, the worker's work in flight is abandoned and it gives up. Connections
/// lost (a restart, an outage) are retried for `reconnect_for`, then the command fails.
#[derive(Debug, Clone)]
pub struct SessionLimits {
    pub idle_in_transaction: Duration,
    pub statement: Duration,
    pub answer: Duration,
    pub reconnect_for: Duration,
    /// Since when connections have been failing, for every operation of the process at
    /// once: in an outage the first one to notice starts the clock, and the others give up
    /// with it instead of each waiting out its own reconnection time.
    failing_since: std::sync::Arc<std::sync::Mutex<Option<std::time::Instant>>>,
}

impl SessionLimits {
    /// The limits of a worker whose leases last `lease` (`run.lease_s`), retrying lost
    /// connections for `reconnect_for` (`run.reconnect_s`): idle in a transaction at most a
    /// lease (at least a second: a loaded host between two statements), a statement at most
    /// ten minutes (a worker's first claim on 30 million frames walks them in about three),
    /// an answer 5 s more.
    pub fn for_lease(lease: Duration, reconnect_for: Duration) -> SessionLimits {
        let statement = Duration::from_secs(600);
        SessionLimits {
            idle_in_transaction: lease.max(Duration::from_secs(1)),
            statement,
            answer: statement + Duration::from_secs(5),
            reconnect_for,
            failing_since: Default::default(),
        }
    }

    /// How long the next attempt may wait for an answer: `answer`, or in an outage what is
    /// left of the reconnection time (at least a second), so that an attempt waiting for a
    /// pool connection that cannot be made does not outlast it.
    pub(crate) fn attempt_deadline(&self) -> Duration {
        match *self.failing_since.lock().unwrap_or_else(|e| e.into_inner()) {
            None => self.answer,
            Some(since) => {
                self.reconnect_for.saturating_sub(since.elapsed()).max(Duration::from_secs(1)).min(self.answer)
            }
        }
    }

    /// An attempt failed for a lost connection: whether to try again (the reconnection time,
    /// counted from the first failure of the outage, is not over).
    pub(crate) fn connection_failed(&self) -> bool {
        let since =
            *self.failing_since.lock().unwrap_or_else(|e| e.into_inner()).get_or_insert_with(std::time::Instant::now);
        since.elapsed() < self.reconnect_for
    }

    /// An attempt succeeded: whatever outage there was is over.
    pub(crate) fn connection_works(&self) {
        *self.failing_since.lock().unwrap_or_else(|e| e.into_inner()) = None;
    }
}

impl Default for SessionLimits {
    fn default() -> SessionLimits {
        let run = crate::config::RunSection::default();
        SessionLimits::for_lease(Duration::from_secs_f64(run.lease_s), Duration::from_secs_f64(run.reconnect_s))
    }
}

/// Whether an error means the connection went away (worth retrying), not a bad query.
pub(super) fn is_connection_loss(error: &sqlx::Error) -> bool {
    match error {
        sqlx::Error::Io(_) | sqlx::Error::PoolTimedOut | sqlx::Error::PoolClosed | sqlx::Error::Protocol(_) => true,
        sqlx::Error::Database(e) => {
            // Class 08: connection exceptions; 57P01-57P03: the server shutting down or
            // starting; 25P03: the server ended a transaction left idle too long (this worker
            // was stopped or cut off inside it); 57014: a statement over `statement_timeout`;
            // 40P01 and 40001: a deadlock or serialisation failure, which the server resolved
            // by rolling this transaction back (claims rewinding each other's cursors).
            e.code().is_some_and(|code| {
                code.starts_with("08")
                    || matches!(&*code, "57P01" | "57P02" | "57P03" | "25P03" | "57014" | "40P01" | "40001")
            })
        }
        _ => false,
    }
}
