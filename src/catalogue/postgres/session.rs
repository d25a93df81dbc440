//! How long a worker's PostgreSQL work may take: the limits a worker's transactions carry to
//! the server, the client's deadline on every answer, and the retrying of lost connections
//! with one outage clock per process.

use std::time::Duration;

use sqlx::postgres::PgPool;

use crate::catalogue::session::{SessionLimits, is_connection_loss};

/// Runs `attempt` until it succeeds, fails for another reason than a lost connection, or
/// connections have been failing for `limits.reconnect_for` (the process's outage clock, see
/// [`SessionLimits`]). Each attempt that has no answer within its deadline counts as a lost
/// connection (a partitioned host's socket never says so). `what` names the work for the log.
pub(in crate::catalogue) async fn retrying<T, F, Fut>(
    limits: &SessionLimits,
    what: &str,
    mut attempt: F,
) -> Result<T, sqlx::Error>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, sqlx::Error>>,
{
    let mut delay = Duration::from_millis(200);
    loop {
        let deadline = limits.attempt_deadline();
        let result = match tokio::time::timeout(deadline, attempt()).await {
            Ok(result) => result,
            Err(_) => Err(sqlx::Error::Io(std::io::Error::new(
                std::io::ErrorKind::TimedOut,
                format!("no answer from PostgreSQL within {} s", deadline.as_secs()),
            ))),
        };
        match result {
            Ok(value) => {
                limits.connection_works();
                return Ok(value);
            }
            Err(e) if is_connection_loss(&e) && limits.connection_failed() => {
                tracing::warn!(
                    "{what}: the connection to PostgreSQL was lost ({}); retrying in {delay:?}",
                    crate::catalogue::sql_text(&e)
                );
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
            }
            Err(e) if is_connection_loss(&e) => {
                tracing::error!(
                    "{what}: no working connection to PostgreSQL for {} s (run.reconnect_s); giving up",
                    limits.reconnect_for.as_secs()
                );
                return Err(e);
            }
            Err(e) => return Err(e),
        }
    }
}

/// Begins a transaction whose idle time and statements the server bounds by `limits` (see
/// [`SessionLimits`]): for the transactions that hold locks other workers wait for.
pub(in crate::catalogue) async fn begin_bounded(
    pool: &PgPool,
    limits: &SessionLimits,
) -> Result<sqlx::Transaction<'static, sqlx::Postgres>, sqlx::Error> {
    let mut transaction = pool.begin().await?;
    sqlx::query(
        "SELECT set_config('idle_in_transaction_session_timeout', $1, true), set_config('statement_timeout', $2, true),
                set_config('tcp_user_timeout', $1, true)",
    )
    .bind(format!("{}ms", limits.idle_in_transaction.as_millis()))
    .bind(format!("{}ms", limits.statement.as_millis()))
    .execute(&mut *transaction)
    .await?;
    Ok(transaction)
}
