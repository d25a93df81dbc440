//! The catalogue in PostgreSQL: opening and migrating it (`migrations_pg/`), runs with their
//! host and heartbeat, and the workers `status` shows; its [`super::backend::Backend`]
//! (`backend`), its SQL and DDL (`sql`, `dialect`, `follow_deletions`), sessions bounded by
//! the worker's limits (`session`), ingest, copy and the reader's session (`ingest`, `copy`,
//! `reader`), leased stage claims (`stage_store`) and the weather cache's claims
//! (`weather_claims`).
//!
//! Many `drivemeta run` processes on many hosts share one PostgreSQL catalogue; there is no
//! run lock. Each run is a worker: it claims frames with leases (`stage_store`) and keeps
//! its heartbeat (and its leases) fresh while it works, so that a worker killed mid-batch
//! is recognised (heartbeat older than its lease) and its frames picked up by the others.

mod backend;
mod copy;
pub(super) mod dialect;
pub(super) mod follow_deletions;
mod ingest;
pub(super) mod reader;
mod session;
mod sql;
pub(super) mod stage_store;
mod weather_claims;

pub(super) use session::{begin_bounded, retrying};

use std::time::Duration;

use sqlx::postgres::{PgConnectOptions, PgPool, PgPoolOptions, PgSslMode};
use sqlx::{ConnectOptions, PgConnection, Row};

use std::sync::{Arc, LazyLock};

use sqlx::migrate::Migrator;

use super::backend::Opener;
use super::location::{Location, PostgresUrl};
use super::migrations::{self, File, embedded};
use super::reader::{ReadConnection, ReadError};
use super::runs::{Runs, host_name};
use super::session::SessionLimits;
use super::status::WorkerRecord;
use super::{Catalogue, CatalogueError, now_text};

/// The PostgreSQL catalogue's migrations (`migrations_pg/`).
pub(super) const MIGRATIONS: &[File] = embedded!("migrations_pg":
    "0001_catalogue.sql",
    "0002_weather_sharing.sql",
    "0003_weather_coverage.sql",
    "0004_rainy_frames_index.sql",
    "0005_weather_cache_conditions.sql",
    "0006_scoped_leases.sql",
);

static MIGRATOR: LazyLock<Migrator> = LazyLock::new(|| migrations::migrator(MIGRATIONS));

/// The SQLite schema version `migrations_pg/0001` matches (it is the SQLite catalogue at this
/// version); each later PostgreSQL migration matches the next SQLite one (`migrations_pg/0002`
/// is SQLite's 0009), so both report the same schema version.
const SQLITE_SCHEMA_VERSION: i64 = 8;

/// A PostgreSQL catalogue (see [`backend`]).
#[derive(Debug, Clone)]
pub(super) struct PgBackend {
    pub(super) pool: PgPool,
    pub(super) location: Location,
    /// How long this process's transactions, statements and reconnections may take.
    pub(super) limits: SessionLimits,
}

/// How long the first connection to the server may take.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);

fn tls_failure(why: &dyn std::fmt::Display, where_to: &str) -> String {
    format!(
        "the TLS handshake with {where_to} failed: {why} (sslmode=verify-ca and verify-full check the server's \
         certificate against the CA that sslrootcert names, or against the system's CAs without it; sslmode=require \
         encrypts without checking it)"
    )
}

/// The certificate files the URL (or libpq's environment variables) names, checked before
/// connecting: sqlx reports a missing one as "No such file or directory" from the connection,
/// which reads as an unreachable server.
fn check_certificate_files(url: &str) -> Result<(), String> {
    let parsed = url::Url::parse(url).map_err(|e| format!("not a PostgreSQL URL: {e}"))?;
    let from_url = |names: &[&str]| {
        parsed.query_pairs().find(|(key, _)| names.contains(&key.as_ref())).map(|(_, value)| value.into_owned())
    };
    let files = [
        (
            from_url(&["sslrootcert", "ssl-root-cert", "ssl-ca"]),
            "PGSSLROOTCERT",
            "sslrootcert",
            "the CA certificate (PEM)",
        ),
        (from_url(&["sslcert", "ssl-cert"]), "PGSSLCERT", "sslcert", "the client certificate (PEM)"),
        (from_url(&["sslkey", "ssl-key"]), "PGSSLKEY", "sslkey", "the client certificate's key (PEM)"),
    ];
    for (in_url, variable, name, what) in files {
        let Some(file) = in_url.or_else(|| std::env::var(variable).ok()) else { continue };
        if name == "sslrootcert" && file == "system" {
            return Err("sslrootcert=system (libpq's name for the system's CAs) is not understood here: leave \
                        sslrootcert out, and the system's CAs are used"
                .to_string());
        }
        if let Err(error) = std::fs::metadata(&file) {
            return Err(format!("{name} {file} ({what}): {error}"));
        }
        // rustls takes only X.509 version 3 certificates; a version 1 client certificate
        // (what `openssl x509 -req` makes without extensions) failed the handshake with a
        // message that read as the server's fault.
        if name == "sslcert" && std::fs::read_to_string(&file).ok().as_deref().and_then(pem_is_x509_v1) == Some(true) {
            return Err(format!(
                "sslcert {file} ({what}) is an X.509 version 1 certificate, which drivemeta's TLS (rustls) does not \
                 accept: issue it again as version 3 (openssl x509 -req ... -extfile with its extensions, e.g. \
                 extendedKeyUsage=clientAuth)"
            ));
        }
    }
    Ok(())
}

/// Installs the process's rustls crypto provider, once. Two are linked in (ring through sqlx,
/// aws-lc-rs through reqwest), so rustls cannot pick one by itself, and sqlx's verifier for
/// `sslmode=verify-ca` asks for the process's: without this, that sslmode panicked.
pub(super) fn install_crypto_provider() {
    static INSTALLED: std::sync::Once = std::sync::Once::new();
    INSTALLED.call_once(|| {
        // Err: another part of the process installed one first, which serves as well.
        let _ = rustls::crypto::aws_lc_rs::default_provider().install_default();
    });
}

/// Whether the first certificate of a PEM text is X.509 version 1: its `tbsCertificate`
/// starts with the serial number instead of the explicit `[0]` version field. `None` where
/// the text holds no certificate that parses this far.
fn pem_is_x509_v1(pem: &str) -> Option<bool> {
    use base64::Engine;
    const BEGIN: &str = "-----BEGIN CERTIFICATE-----";
    let start = pem.find(BEGIN)? + BEGIN.len();
    let end = start + pem[start..].find("-----END CERTIFICATE-----")?;
    let body: String = pem[start..end].split_whitespace().collect();
    let der = base64::engine::general_purpose::STANDARD.decode(body).ok()?;
    // A DER SEQUENCE's header: the tag, then a short or long length.
    let sequence_header = |bytes: &[u8]| -> Option<usize> {
        if *bytes.first()? != 0x30 {
            return None;
        }
        let length = *bytes.get(1)?;
        Some(if length < 0x80 { 2 } else { 2 + usize::from(length & 0x7f) })
    };
    let tbs = der.get(sequence_header(&der)?..)?;
    Some(*tbs.get(sequence_header(tbs)?)? != 0xA0)
}

/// Why a first connection failed, in the words an operator acts on.
fn connect_failure(error: &sqlx::Error, where_to: &str, options: &PgConnectOptions) -> String {
    let user = options.get_username();
    let database = options.get_database().unwrap_or(user);
    match error {
        sqlx::Error::Io(io) if io.kind() == std::io::ErrorKind::ConnectionRefused => format!(
            "{where_to} refused the connection: is PostgreSQL running there, and listening on that address \
             (listen_addresses, port)?"
        ),
        // sqlx hands rustls's verdict on the server's certificate back as an I/O error.
        sqlx::Error::Io(io) if io.get_ref().is_some_and(|inner| inner.is::<rustls::Error>()) => {
            tls_failure(io, where_to)
        }
        sqlx::Error::Io(io) => format!("cannot reach {where_to}: {io}"),
        sqlx::Error::Tls(why) => tls_failure(why, where_to),
        // pg_hba.conf rejects a plain connection where the server takes only TLS ("hostssl"),
        // with the same code as an unknown role: say both.
        sqlx::Error::Database(db)
            if db.code().as_deref() == Some("28000")
                && matches!(options.get_ssl_mode(), PgSslMode::Disable | PgSslMode::Allow) =>
        {
            format!(
                "the server at {where_to} refused user '{user}' on an unencrypted connection: {} (where pg_hba.conf \
                 takes only TLS, hostssl, set sslmode=require, or verify-full with sslrootcert, in the URL or PGSSLMODE)",
                db.message()
            )
        }
        sqlx::Error::Database(db) => match db.code().as_deref() {
            Some("28P01" | "28000") => format!(
                "the server at {where_to} rejected the credentials of user '{user}': {} (check the password in the URL, \
                 PGPASSWORD or ~/.pgpass, and pg_hba.conf)",
                db.message()
            ),
            Some("3D000") => {
                format!(
                    "the server at {where_to} has no database '{database}': create it (createdb {database}) or fix the URL"
                )
            }
            _ => format!("the server at {where_to} refused the connection: {}", db.message()),
        },
        other => format!("connecting to {where_to}: {other}"),
    }
}

/// One connection to the server at `url` (parsed into `options`), or why not in the words an
/// operator acts on: where to, and whether it was refused, timed out, failed TLS or rejected
/// the credentials, within `CONNECT_TIMEOUT`.
pub(super) async fn connect_once(url: &str, options: &PgConnectOptions) -> Result<PgConnection, String> {
    install_crypto_provider();
    check_certificate_files(url)?;
    let where_to = format!("{}:{}", options.get_host(), options.get_port());
    let first = <PgConnection as sqlx::Connection>::connect_with(options);
    match tokio::time::timeout(CONNECT_TIMEOUT, first).await {
        Err(_) => Err(format!(
            "no answer from {where_to} within {} s (the wrong host or port, or a firewall dropping the packets)",
            CONNECT_TIMEOUT.as_secs()
        )),
        Ok(Err(error)) => Err(connect_failure(&error, &where_to, options)),
        Ok(Ok(connection)) => Ok(connection),
    }
}

/// Connects the pool of a catalogue at `url` (`read_only`: every transaction read-only) and
/// checks what the database holds: nothing, or a drivemeta catalogue not newer than this
/// binary. Returns the pool and whether the catalogue's tables exist.
async fn connect(url: &PostgresUrl, read_only: bool) -> Result<(PgPool, bool), CatalogueError> {
    let location = Location::Postgres(url.clone());
    let url = url.connect_to();
    let url = url.as_ref();
    let sql_error = |source| CatalogueError::Sql { catalogue: location.clone(), source };
    // Statements are not logged: a batch's upsert is tens of kilobytes of SQL.
    // JIT off: the claim's per-frame probes make the planner's cost estimate large enough to
    // JIT-compile it, which took 700 ms of a 20 ms claim. Custom plans: a generic plan of the
    // claim (chosen after five runs of the prepared statement) cannot see the cursor.
    // Sequential scans off: a query planned while a stage's table was nearly empty probed it
    // per frame with a sequential scan, and as other workers filled it the plan went
    // quadratic (a worker's count of pending frames took 96 s instead of 0.1 s with four
    // workers on 200,000 frames); every query a worker runs has an index to go by.
    let options: PgConnectOptions = url
        .parse::<PgConnectOptions>()
        .map_err(sql_error)?
        .disable_statement_logging()
        .options([("jit", "off"), ("plan_cache_mode", "force_custom_plan"), ("enable_seqscan", "off")])
        // The server notices a client host that vanished (no FIN, no RST) within a minute and
        // ends its session, freeing what it held; on Unix sockets these do nothing.
        .options([
            ("tcp_keepalives_idle", "20"),
            ("tcp_keepalives_interval", "5"),
            ("tcp_keepalives_count", "4"),
            ("tcp_user_timeout", "40000"),
        ]);
    // The commands that only read cannot write by mistake, whatever the role may do.
    let options = if read_only { options.options([("default_transaction_read_only", "on")]) } else { options };
    // pg_stat_activity and pg_locks name the worker (pid and host, as `status` does), unless
    // the URL names the application itself.
    let options = if options.get_application_name().is_none() {
        let name: String = format!("drivemeta {}@{}", std::process::id(), host_name()).chars().take(63).collect();
        options.application_name(&name)
    } else {
        options
    };
    // One connection first: where it fails, say where to and why. The pool's own error would
    // be "pool timed out while waiting for an open connection" after 30 s, with no cause.
    let first = connect_once(url, &options)
        .await
        .map_err(|why| CatalogueError::Unreachable { catalogue: location.clone(), why })?;
    let _ = sqlx::Connection::close(first).await;
    // A worker needs few connections: the claimer, the writer, a heartbeat and the counts.
    let pool = PgPoolOptions::new()
        .max_connections(6)
        .acquire_timeout(Duration::from_secs(30))
        .connect_with(options)
        .await
        .map_err(sql_error)?;
    // Tables and views in the schema, but not an extension's (pg_stat_statements' views,
    // PostGIS's spatial_ref_sys): those belong to the database, not to a foreign application.
    let tables: Vec<String> = sqlx::query_scalar(
        "SELECT c.relname::text FROM pg_class c JOIN pg_namespace n ON n.oid = c.relnamespace
         WHERE n.nspname = current_schema() AND c.relkind IN ('r', 'p', 'v', 'm', 'f')
           AND NOT EXISTS (SELECT 1 FROM pg_depend d
                           WHERE d.classid = 'pg_class'::regclass AND d.objid = c.oid AND d.deptype = 'e')
         ORDER BY 1",
    )
    .fetch_all(&pool)
    .await
    .map_err(sql_error)?;
    if !tables.is_empty() && !tables.iter().any(|t| t == "_sqlx_migrations") {
        let schema: String =
            sqlx::query_scalar("SELECT current_schema()::text").fetch_one(&pool).await.map_err(sql_error)?;
        return Err(CatalogueError::NotPgCatalogue { catalogue: location.clone(), schema, tables: tables.join(", ") });
    }
    let exists = tables.iter().any(|t| t == "_sqlx_migrations");
    if exists {
        let found: Option<i64> = sqlx::query_scalar("SELECT max(version) FROM _sqlx_migrations")
            .fetch_one(&pool)
            .await
            .map_err(sql_error)?;
        let known = MIGRATOR.iter().map(|m| m.version).max().unwrap_or(0);
        if let Some(found) = found.filter(|&found| found > known) {
            return Err(CatalogueError::TooNew {
                catalogue: location.clone(),
                found,
                known,
                version: env!("CARGO_PKG_VERSION"),
            });
        }
    }
    Ok((pool, exists))
}

/// Opens the PostgreSQL catalogues (see [`Opener`]): the database at its URL.
pub(super) struct PgOpener(pub(super) PostgresUrl);

#[async_trait::async_trait]
impl Opener for PgOpener {
    async fn open(&self) -> Result<Catalogue, CatalogueError> {
        open(&self.0).await
    }

    async fn open_for_reading(&self) -> Result<Catalogue, CatalogueError> {
        open_for_reading(&self.0).await
    }

    fn open_reader(&self) -> Result<Box<dyn ReadConnection>, ReadError> {
        reader::open(&self.0, &Location::Postgres(self.0.clone()))
    }
}

async fn open(url: &PostgresUrl) -> Result<Catalogue, CatalogueError> {
    let location = Location::Postgres(url.clone());
    let sql_error = |source| CatalogueError::Sql { catalogue: location.clone(), source };
    let (pool, _) = connect(url, false).await?;
    // Workers starting together all migrate: sqlx takes an advisory lock, so one does it.
    MIGRATOR.run(&pool).await.map_err(|source| CatalogueError::Migrate { catalogue: location.clone(), source })?;
    let pg = PgBackend { pool, location: location.clone(), limits: SessionLimits::default() };
    // The stages' tables, the labels view and the rollup, from their declarations.
    super::schema::ensure(&pg).await.map_err(sql_error)?;
    // In a transaction of its own after the schema's: it is looked at again by every open,
    // so a process killed between the two leaves at most a new, empty stage table outside the
    // trigger's list, until the next open.
    follow_deletions::ensure(&pg.pool).await.map_err(sql_error)?;
    Ok(Catalogue::with_backend(Arc::new(pg), false))
}

/// The catalogue at `url` for the commands that only read: every transaction read-only,
/// nothing migrated or made (a role that may only SELECT can do it); one older than this
/// binary, or a database without a catalogue, is refused with what to run.
async fn open_for_reading(url: &PostgresUrl) -> Result<Catalogue, CatalogueError> {
    let location = Location::Postgres(url.clone());
    let sql_error = |source| CatalogueError::Sql { catalogue: location.clone(), source };
    let (pool, exists) = connect(url, true).await?;
    let pg = PgBackend { pool, location: location.clone(), limits: SessionLimits::default() };
    let known = MIGRATOR.iter().map(|m| m.version).max().unwrap_or(0);
    let applied: Vec<i64> = if exists {
        sqlx::query_scalar("SELECT version FROM _sqlx_migrations WHERE success")
            .fetch_all(&pg.pool)
            .await
            .map_err(sql_error)?
    } else {
        Vec::new()
    };
    let complete = MIGRATOR.iter().all(|m| applied.contains(&m.version));
    let up_to_date = complete && super::schema::changes_needed(&pg).await.map_err(sql_error)?.readable();
    if !up_to_date {
        let found = if exists { pg.schema_version().await.map_err(sql_error)? } else { 0 };
        return Err(super::outdated(location, found, SQLITE_SCHEMA_VERSION + known - 1, complete));
    }
    Ok(Catalogue::with_backend(Arc::new(pg), true))
}

/// PostgreSQL's record of runs: each carries its host and a heartbeat, since workers on
/// other hosts share the catalogue and no lock says which are alive.
#[async_trait::async_trait]
impl Runs for PgBackend {
    async fn begin_run(&self, command: &str, config: &serde_json::Value) -> Result<i64, sqlx::Error> {
        let started_at = now_text();
        retrying(&self.limits, "recording the run", || {
            sqlx::query_scalar(
                "INSERT INTO runs (command, status, started_at, drivemeta_version, pid, config, host, heartbeat_at)
                 VALUES ($1, 'running', $2, $3, $4, $5, $6, now()) RETURNING run_id",
            )
            .bind(command)
            .bind(&started_at)
            .bind(env!("CARGO_PKG_VERSION"))
            .bind(i64::from(std::process::id()))
            .bind(config.to_string())
            .bind(host_name())
            .fetch_one(&self.pool)
        })
        .await
    }

    async fn finish_run(&self, run_id: i64, status: &str, details: &serde_json::Value) -> Result<(), sqlx::Error> {
        let finished_at = now_text();
        retrying(&self.limits, "recording the end of the run", || async {
            let mut transaction = begin_bounded(&self.pool, &self.limits).await?;
            sqlx::query(
                "UPDATE runs SET status = $1, finished_at = $2, details = $3, heartbeat_at = now() WHERE run_id = $4",
            )
            .bind(status)
            .bind(&finished_at)
            .bind(details.to_string())
            .bind(run_id)
            .execute(&mut *transaction)
            .await?;
            // Whatever it still held is free at once (an interrupted run's batches in flight),
            // and the cursors that passed it look back: the others must not end without them.
            let given_back: Vec<(String, i64)> = sqlx::query_as(
                "WITH gone AS (DELETE FROM leases WHERE run_id = $1 RETURNING stage, first_id)
                 SELECT stage, min(first_id) FROM gone GROUP BY stage",
            )
            .bind(run_id)
            .fetch_all(&mut *transaction)
            .await?;
            for (stage, first) in given_back {
                stage_store::rewind_cursors(&mut transaction, &stage, first - 1).await?;
            }
            transaction.commit().await
        })
        .await
    }

    async fn mark_abandoned_runs(&self, except_run_id: i64, lease: Duration) -> Result<u64, sqlx::Error> {
        let result = sqlx::query(
            // Each run by its own lease (its heartbeats record it): a worker started with a
            // shorter `run.lease_s` must not take a live worker of a longer one for dead.
            "UPDATE runs SET status = 'abandoned' WHERE status = 'running' AND command = 'run' AND run_id <> $1
               AND (heartbeat_at IS NULL OR heartbeat_at < now() - make_interval(secs => coalesce(lease_s, $2)))",
        )
        .bind(except_run_id)
        .bind(lease.as_secs_f64())
        .execute(&self.pool)
        .await?;
        Ok(result.rows_affected())
    }

    /// Ingests recorded `running` whose process is gone: on this host, a pid no longer alive;
    /// on another, no batch recorded for `silence` (an ingest records one every few seconds).
    async fn dead_ingests(&self, silence: Duration) -> Result<Vec<i64>, sqlx::Error> {
        let running: Vec<(i64, i64, Option<String>, Option<f64>)> = sqlx::query_as(
            "SELECT run_id, pid, host, extract(epoch FROM now() - heartbeat_at)::double precision
               FROM runs WHERE status = 'running' AND command = 'ingest'",
        )
        .fetch_all(&self.pool)
        .await?;
        let here = host_name();
        Ok(running
            .into_iter()
            .filter(|(_, pid, host, silent_s)| {
                if host.as_deref() == Some(here.as_str()) {
                    *pid != i64::from(std::process::id()) && !super::process_alive(*pid)
                } else {
                    silent_s.is_none_or(|s| s > silence.as_secs_f64())
                }
            })
            .map(|(run_id, ..)| run_id)
            .collect())
    }
}

impl PgBackend {
    pub(super) async fn schema_version(&self) -> Result<i64, sqlx::Error> {
        let applied: i64 =
            sqlx::query_scalar("SELECT count(*) FROM _sqlx_migrations WHERE success").fetch_one(&self.pool).await?;
        Ok(SQLITE_SCHEMA_VERSION + applied - 1)
    }

    /// The runs still marked running, with their leases.
    pub(super) async fn workers(&self) -> Result<Vec<WorkerRecord>, sqlx::Error> {
        let rows = sqlx::query(
            "SELECT r.run_id, r.host, r.pid, r.stage, r.started_at,
                    extract(epoch FROM now() - r.heartbeat_at)::double precision, r.processed, r.failed,
                    (SELECT count(*) FROM leases l WHERE l.run_id = r.run_id), r.lease_s
             FROM runs r WHERE r.status = 'running' AND r.command = 'run' ORDER BY r.run_id",
        )
        .fetch_all(&self.pool)
        .await?;
        Ok(rows
            .iter()
            .map(|row| {
                let heartbeat_age_s: Option<f64> = row.get(5);
                // Each heartbeat records the worker's lease; before its first, the default's.
                let lease_s: Option<f64> = row.get(9);
                let lease = lease_s.unwrap_or(crate::config::RunSection::default().lease_s);
                WorkerRecord {
                    run_id: row.get(0),
                    host: row.get(1),
                    pid: row.get(2),
                    stage: row.get(3),
                    started_at: row.get(4),
                    heartbeat_age_s,
                    processed: row.get(6),
                    failed: row.get(7),
                    leased: row.get(8),
                    lease_s,
                    alive: heartbeat_age_s.is_some_and(|age| age <= lease),
                }
            })
            .collect())
    }
}

/// Holds the advisory lock of `key` for the rest of the transaction on `connection`: how
/// PostgreSQL workers serialise their claims.
pub(super) async fn advisory_xact_lock(connection: &mut PgConnection, key: &str) -> Result<(), sqlx::Error> {
    sqlx::query("SELECT pg_advisory_xact_lock(hashtext($1))").bind(key).execute(connection).await.map(drop)
}

/// The transaction-scoped advisory lock that stage writers share and that a deletion of frames
/// takes alone (`schema::FORGET_DELETED_FRAMES`): the stage tables' rows follow their frames
/// without a foreign key, whose per-row lock on `frames` cost 12 µs of server CPU a frame.
pub(super) const STAGE_WRITES_LOCK: &str = "drivemeta stage writes";

/// Shares [`STAGE_WRITES_LOCK`] until the transaction ends: taken by a stage writer before
/// it checks which of its frames still exist.
pub(super) async fn share_stage_writes_lock(connection: &mut PgConnection) -> Result<(), sqlx::Error> {
    sqlx::query("SELECT pg_advisory_xact_lock_shared(hashtext($1))")
        .bind(STAGE_WRITES_LOCK)
        .execute(connection)
        .await
        .map(drop)
}

/// Takes the rollup's lock on each of `trips` ([`crate::catalogue::rollup::TRIP_LOCK`]:
/// `shared` by a writer adding deltas, alone by the refresh) until the transaction ends, in
/// trip order, so that two takers never wait for each other.
pub(super) async fn lock_rollup_trips(
    connection: &mut PgConnection,
    trips: &[i64],
    shared: bool,
) -> Result<(), sqlx::Error> {
    let take = if shared { "pg_advisory_xact_lock_shared" } else { "pg_advisory_xact_lock" };
    // The subquery keeps the order: the outer call is made row by row as it is read.
    let sql = format!(
        "SELECT count({take}(hashtext($1), (t % 2147483647)::integer))
         FROM (SELECT t FROM unnest($2::bigint[]) t ORDER BY t OFFSET 0) ordered"
    );
    sqlx::query(sqlx::AssertSqlSafe(sql))
        .bind(crate::catalogue::rollup::TRIP_LOCK)
        .bind(trips)
        .execute(connection)
        .await
        .map(drop)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn x509_versions_are_told_apart() {
        use base64::Engine;
        let pem = |der: &[u8]| {
            format!(
                "-----BEGIN CERTIFICATE-----\n{}\n-----END CERTIFICATE-----\n",
                base64::engine::general_purpose::STANDARD.encode(der)
            )
        };
        // Certificate { tbsCertificate { [0] version, serial ... } } against one without [0].
        let v3 = [0x30, 0x0a, 0x30, 0x08, 0xa0, 0x03, 0x02, 0x01, 0x02, 0x02, 0x01, 0x01];
        let v1 = [0x30, 0x05, 0x30, 0x03, 0x02, 0x01, 0x01];
        assert_eq!(pem_is_x509_v1(&pem(&v3)), Some(false));
        assert_eq!(pem_is_x509_v1(&pem(&v1)), Some(true));
        assert_eq!(pem_is_x509_v1("not a certificate"), None);
    }
}
