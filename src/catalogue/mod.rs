//! The catalogue: the SQLite file (or PostgreSQL database, `postgres`) that holds frames,
//! stage results, failures and runs. All SQL lives under this module; the rest of drivemeta
//! talks to [`Catalogue`] and, for a stage run, to a [`StageStore`] and does not know which
//! database it is. Each backend's claims and writer are in its own module (`sqlite`,
//! `postgres`); what they share is in `selection` and `outcomes`.
//!
//! Opening checks that the file is a drivemeta catalogue this version understands before
//! touching it, then applies the embedded migrations (`migrations/`). Connections use WAL
//! and `synchronous=NORMAL`: a commit survives a crash of the process; a power loss may
//! drop the last commits but never corrupts the file, and every write is an idempotent,
//! transactional batch, so running again finishes the work.

/// Runs the same sqlx code on whichever pool holds the catalogue (`$pool` is bound to it):
/// for SQL that reads the same in both dialects (no dialect functions), so that such queries
/// and their row mapping are written once. With `|pool, dialect|`, `dialect` is the
/// [`Dialect`] whose `sql` turns SQLite's placeholders into PostgreSQL's.
macro_rules! on_either_pool {
    ($catalogue:expr, |$pool:ident| $body:expr) => {
        on_either_pool!($catalogue, |$pool, _dialect| $body)
    };
    ($catalogue:expr, |$pool:ident, $dialect:ident| $body:expr) => {
        match &$catalogue.backend {
            Backend::Sqlite { pool: $pool, .. } => {
                let $dialect = $crate::catalogue::Dialect::Sqlite;
                $body
            }
            Backend::Postgres(pg) => {
                let $pool = &pg.pool;
                let $dialect = $crate::catalogue::Dialect::Postgres;
                $body
            }
        }
    };
}

/// The SQL dialect of the catalogue's database, for SQL written once in SQLite's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Dialect {
    Sqlite,
    Postgres,
}

impl Dialect {
    /// `sql` with SQLite's placeholders (`?` in order, or `?N`) as this dialect's: unchanged
    /// for SQLite, `$N` for PostgreSQL. Quoted text is left alone.
    pub(crate) fn sql(self, sql: &str) -> sqlx::AssertSqlSafe<String> {
        if self == Dialect::Sqlite {
            return sqlx::AssertSqlSafe(sql.to_string());
        }
        let mut out = String::with_capacity(sql.len() + 8);
        let (mut next, mut quoted) = (1, false);
        let mut chars = sql.chars().peekable();
        while let Some(c) = chars.next() {
            match c {
                '\'' => {
                    quoted = !quoted;
                    out.push(c);
                }
                '?' if !quoted => {
                    out.push('$');
                    if chars.peek().is_some_and(char::is_ascii_digit) {
                        while let Some(digit) = chars.next_if(char::is_ascii_digit) {
                            out.push(digit);
                        }
                    } else {
                        out.push_str(&next.to_string());
                        next += 1;
                    }
                }
                _ => out.push(c),
            }
        }
        sqlx::AssertSqlSafe(out)
    }
}

mod calibrations;
mod copy;
mod error_text;
mod ingest;
mod integrity;
mod location;
mod lock;
mod models;
mod outcomes;
mod postgres;
mod reader;
mod rollup;
mod runs;
mod schema;
mod selection;
mod sqlite;
mod stage_store;
mod status;
mod weather_cache;

pub use calibrations::{CalibrationChange, StoredCalibration};
pub use copy::CopyCounts;
pub use error_text::{error_chain_text, sql_text};
pub use ingest::{IngestRow, IngestWriter, Rejection};
pub use location::{Location, PostgresUrl};
pub use lock::{LockError, RunLock, lock_path};
pub use models::Registration;
pub use outcomes::WrongWidth;
pub use postgres::{SessionLimits, WorkerRecord};
pub use reader::{CatalogueReader, ReadError};
pub use schema::labels_columns;
pub use stage_store::{ClaimedFrame, StageStore, StageStoreError};
pub use status::{FailureReason, Readiness, RunRecord, StageStatus, Status, WeatherCoverage};
pub use weather_cache::{WeatherCache, WeatherCacheError};

use std::io::Read;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use sqlx::SqlitePool as Pool;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous};

/// Marks a SQLite file as a drivemeta catalogue (`PRAGMA application_id`, "DRMT").
pub const APPLICATION_ID: i32 = 0x4452_4D54;

static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations");

#[derive(Debug, thiserror::Error)]
pub enum CatalogueError {
    /// `--trip` names a trip the catalogue does not hold (a usage error: exit 64).
    #[error("trip(s) not in the catalogue: {0} (`drivemeta status` lists what is there; ingest the trip first)")]
    UnknownTrips(String),
    #[error(
        "{path} is not a SQLite file; drivemeta left it untouched. Use --catalogue with a new file name or an existing catalogue"
    )]
    NotSqlite { path: PathBuf },
    #[error(
        "{path} is a SQLite database but not a drivemeta catalogue (tables: {tables}); drivemeta left it untouched. Use --catalogue with a new file name"
    )]
    NotCatalogue { path: PathBuf, tables: String },
    #[error(
        "{catalogue}: schema {schema} holds tables that are not a drivemeta catalogue's ({tables}); drivemeta left them untouched. Use a new database (createdb) or another schema (add ?options=-csearch_path%3DNAME to the URL)"
    )]
    NotPgCatalogue { catalogue: Location, schema: String, tables: String },
    #[error(
        "{catalogue} was migrated by a newer drivemeta (schema version {found}; this drivemeta {version} knows up to {known}); nothing was changed. Upgrade drivemeta"
    )]
    TooNew { catalogue: Location, found: i64, known: i64, version: &'static str },
    #[error("cannot open the catalogue {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error(
        "cannot create the catalogue {path}: the folder {folder} does not exist; create it (mkdir -p {folder}) or give --catalogue a path in an existing folder"
    )]
    NoFolder { path: PathBuf, folder: PathBuf },
    #[error(
        "there is no catalogue at {path}; check --catalogue (or DRIVEMETA_CATALOGUE). A new catalogue is made by `drivemeta ingest`"
    )]
    Missing { path: PathBuf },
    #[error("catalogue {catalogue}: {}{hint}", sql_text(source), hint = integrity::damage_hint(source, catalogue))]
    Sql { catalogue: Location, source: sqlx::Error },
    #[error(
        "catalogue {path} is damaged ({problems}); nothing was written. Restore it from a backup, or salvage what SQLite can still read: `sqlite3 {path} .recover | sqlite3 NEW.sqlite`"
    )]
    Damaged { path: PathBuf, problems: String },
    #[error(
        "catalogue {path} has {links} names (hard links); SQLite keeps its journal beside the name it is given, so two names can corrupt it. Keep one: remove the other links, or copy the file"
    )]
    HardLinked { path: PathBuf, links: u64 },
    #[error(
        "catalogue {path} cannot be written here (a read-only filesystem, or no write permission on the file or its folder). {command} writes to it; status, export, report and the list commands work read-only"
    )]
    ReadOnly { path: PathBuf, command: String },
    #[error(
        "catalogue {catalogue} is at schema version {found}{declared}, and this drivemeta (version {version}) reads version {known}; the commands that only read do not upgrade a catalogue. Upgrade it once where it can be written, with `drivemeta --catalogue {catalogue} catalogue migrate` (ingest and run upgrade it too), then read it"
    )]
    Outdated { catalogue: Location, found: i64, known: i64, declared: &'static str, version: &'static str },
    #[error("catalogue {catalogue}: {why}")]
    Unreachable { catalogue: Location, why: String },
    #[error("catalogue {catalogue}: migration failed: {source}")]
    Migrate { catalogue: Location, source: sqlx::migrate::MigrateError },
    #[error("{what} works on SQLite catalogues only so far; {hint}")]
    SqliteOnly { what: &'static str, hint: &'static str },
}

/// An open catalogue. Cheap to clone (the pool is shared).
#[derive(Debug, Clone)]
pub struct Catalogue {
    backend: Backend,
    /// The SQLite file or PostgreSQL database it was opened from.
    location: Location,
    /// Opened to read only ([`Catalogue::open_for_reading`]): nothing may be written.
    read_only: bool,
}

/// The refusal of a read-only command to read a catalogue older than this binary.
fn outdated(catalogue: Location, found: i64, known: i64, columns_missing: bool) -> CatalogueError {
    CatalogueError::Outdated {
        catalogue,
        found,
        known,
        declared: if columns_missing { " without every column this drivemeta's stages declare" } else { "" },
        version: env!("CARGO_PKG_VERSION"),
    }
}

/// Which database holds the catalogue. Only this module knows.
#[derive(Debug, Clone)]
enum Backend {
    /// `found_whole`: this command found the file whole before writing (checked, or unchanged
    /// since it last was), so closing it records its [`integrity::Seal`].
    Sqlite {
        pool: Pool,
        file: PathBuf,
        found_whole: Arc<AtomicBool>,
    },
    Postgres(postgres::PgCatalogue),
}

/// Process-wide SQLite settings, applied once before SQLite's first use:
/// - no memory-usage statistics, which SQLite otherwise keeps under one global mutex taken by
///   every allocation (the claimer and the writer contended for it on every page);
/// - its allocations served by mimalloc (the binary's allocator too): the claimer's page
///   cache is emptied by every commit of the writer and refilled, and glibc's malloc
///   returned that memory to the kernel and faulted it back in each time.
fn configure_sqlite() {
    static CONFIGURED: std::sync::Once = std::sync::Once::new();
    CONFIGURED.call_once(|| {
        use rusqlite::ffi;
        // SQLite copies the methods before sqlite3_config returns.
        let mimalloc = ffi::sqlite3_mem_methods {
            xMalloc: Some(sqlite_memory::malloc),
            xFree: Some(sqlite_memory::free),
            xRealloc: Some(sqlite_memory::realloc),
            xSize: Some(sqlite_memory::size),
            xRoundup: Some(sqlite_memory::roundup),
            xInit: Some(sqlite_memory::init),
            xShutdown: Some(sqlite_memory::shutdown),
            pAppData: std::ptr::null_mut(),
        };
        // SAFETY: sqlite3_config before any connection exists (Once, from the first open);
        // MEMSTATUS takes an int, MALLOC a pointer to the methods. Were SQLite
        // initialised already, both return SQLITE_MISUSE and change nothing.
        let codes = unsafe {
            [
                ffi::sqlite3_config(ffi::SQLITE_CONFIG_MEMSTATUS, 0 as std::ffi::c_int),
                ffi::sqlite3_config(ffi::SQLITE_CONFIG_MALLOC, &raw const mimalloc),
            ]
        };
        if codes.iter().any(|&code| code != ffi::SQLITE_OK) {
            tracing::debug!(?codes, "SQLite was initialised before its memory could be configured");
        }
    });
}

/// SQLite's `sqlite3_mem_methods` over mimalloc.
mod sqlite_memory {
    use std::ffi::{c_int, c_void};

    use libmimalloc_sys as mi;

    pub unsafe extern "C" fn malloc(size: c_int) -> *mut c_void {
        // SAFETY: mimalloc's malloc accepts any size; SQLite never asks for a negative one.
        unsafe { mi::mi_malloc(size.max(0) as usize) }
    }
    pub unsafe extern "C" fn free(pointer: *mut c_void) {
        // SAFETY: SQLite frees only what `malloc`/`realloc` above returned.
        unsafe { mi::mi_free(pointer) }
    }
    pub unsafe extern "C" fn realloc(pointer: *mut c_void, size: c_int) -> *mut c_void {
        // SAFETY: as for `free`; SQLite's sizes are non-negative.
        unsafe { mi::mi_realloc(pointer, size.max(0) as usize) }
    }
    pub unsafe extern "C" fn size(pointer: *mut c_void) -> c_int {
        // SAFETY: as for `free`; SQLite's allocations stay below 2 GiB.
        unsafe { mi::mi_usable_size(pointer) as c_int }
    }
    pub unsafe extern "C" fn roundup(size: c_int) -> c_int {
        // SAFETY: a pure size computation.
        unsafe { mi::mi_good_size(size.max(0) as usize) as c_int }
    }
    pub unsafe extern "C" fn init(_: *mut c_void) -> c_int {
        rusqlite::ffi::SQLITE_OK
    }
    pub unsafe extern "C" fn shutdown(_: *mut c_void) {}
}

/// Now as RFC 3339 text (the bookkeeping columns' format).
pub(crate) fn now_text() -> String {
    chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Millis, true)
}

/// Whether a process with this pid exists on this machine (`kill(pid, 0)`; EPERM means it
/// exists under another user).
fn process_alive(pid: i64) -> bool {
    let Ok(pid) = libc::pid_t::try_from(pid) else { return false };
    if pid <= 0 {
        return false;
    }
    // SAFETY: signal 0 sends nothing; it only checks that the process exists.
    let result = unsafe { libc::kill(pid, 0) };
    result == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// A PostgreSQL ingest on another host that recorded no batch for this long is taken as dead.
const INGEST_SILENCE: Duration = Duration::from_secs(30 * 60);

/// How often a migration that lost a race with another process is tried (about 8 s in all).
const MIGRATION_ATTEMPTS: u32 = 18;

/// How many migrations the catalogue records as applied (0 before the first).
async fn applied_migrations(pool: &SqlitePool) -> i64 {
    sqlx::query_scalar("SELECT count(*) FROM _sqlx_migrations WHERE success").fetch_one(pool).await.unwrap_or(0)
}

/// Whether a migration failed because another process was applying the same one.
fn lost_a_migration_race(error: &sqlx::migrate::MigrateError) -> bool {
    let text = error.to_string();
    // A table, index or column another process has just added; a lock it holds.
    ["already exists", "duplicate column", "locked", "busy", "UNIQUE"].iter().any(|sign| text.contains(sign))
}

impl Catalogue {
    /// The same catalogue with a worker's limits on its PostgreSQL transactions, statements
    /// and reconnections (see [`SessionLimits`]); nothing changes on SQLite. Set before the
    /// stages take their clones.
    pub fn with_session_limits(mut self, limits: SessionLimits) -> Catalogue {
        if let Backend::Postgres(pg) = &mut self.backend {
            pg.limits = limits;
        }
        self
    }

    /// Opens (creating if missing) and migrates the catalogue at `location`: a SQLite file, or
    /// a PostgreSQL database.
    pub async fn open(location: impl Into<Location>) -> Result<Catalogue, CatalogueError> {
        let path = match location.into() {
            Location::Postgres(url) => return postgres::open(&url).await,
            Location::Sqlite(path) => path,
        };
        configure_sqlite();
        if let Some(folder) = path.parent().filter(|f| !f.as_os_str().is_empty())
            && !folder.is_dir()
        {
            return Err(CatalogueError::NoFolder { path: path.clone(), folder: folder.to_path_buf() });
        }
        // Processes opening one catalogue take turns from the checks to the end of the
        // migrations: one creating it is never seen half made, nor migrated twice at once.
        // Best effort: where the lock file cannot be made or locked (a read-only folder, a
        // filesystem without record locks), opening goes on, and migrations that lose a race
        // try again (see `migrate`).
        let _opening = {
            let path = path.clone();
            tokio::task::spawn_blocking(move || lock::OpeningLock::acquire(&path))
                .await
                .unwrap_or_else(|e| std::panic::resume_unwind(e.into_panic()))
        }
        .inspect_err(|e| tracing::debug!("opening {} without the opening lock: {e}", path.display()))
        .ok();
        check_sqlite_header(&path)?;
        check_fit_for_writing(&path)?;
        check_is_our_catalogue(&path)?;
        let options = SqliteConnectOptions::from_str("sqlite:")
            .map_err(|source| CatalogueError::Sql { catalogue: Location::Sqlite(path.clone()), source })?
            .filename(&path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(Duration::from_secs(60))
            .foreign_keys(true)
            .pragma("temp_store", "memory")
            .pragma("cache_size", "-32000")
            .row_buffer_size(8192);
        let pool = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(options)
            .await
            .map_err(|source| CatalogueError::Sql { catalogue: Location::Sqlite(path.clone()), source })?;
        let location = Location::Sqlite(path.clone());
        let backend = Backend::Sqlite { pool, file: path, found_whole: Arc::default() };
        let catalogue = Catalogue { backend, location, read_only: false };
        catalogue.migrate().await?;
        Ok(catalogue)
    }

    /// [`Catalogue::open`] for commands that need frames already there (`status`, `run`,
    /// `export`, `report`, listings): a SQLite path where no file is is refused, never
    /// created empty (a mistyped path would otherwise show 0 frames and leave files behind).
    pub async fn open_existing(location: impl Into<Location>) -> Result<Catalogue, CatalogueError> {
        let location = location.into();
        if let Location::Sqlite(path) = &location
            && !path.exists()
        {
            return Err(CatalogueError::Missing { path: path.clone() });
        }
        Catalogue::open(location).await
    }

    /// For the commands that only read (`status`, `export`, `report`, the listings): the
    /// catalogue opened read-only, never migrated, so that they work on a read-only mount, a
    /// full disk and with a PostgreSQL role that may only SELECT. One older than this binary
    /// (migrations or stage columns it lacks) is refused with what to run; a missing SQLite
    /// file too, never created.
    pub async fn open_for_reading(location: impl Into<Location>) -> Result<Catalogue, CatalogueError> {
        let location = location.into();
        let path = match &location {
            Location::Postgres(url) => return postgres::open_for_reading(url).await,
            Location::Sqlite(path) => path,
        };
        if !path.exists() {
            return Err(CatalogueError::Missing { path: path.clone() });
        }
        let catalogue = Catalogue::open_read_only(path).await?;
        let (found, known) = (catalogue.schema_version().await?, MIGRATOR.iter().map(|m| m.version).max().unwrap_or(0));
        if found > known {
            let version = env!("CARGO_PKG_VERSION");
            return Err(CatalogueError::TooNew { catalogue: location, found, known, version });
        }
        let Backend::Sqlite { pool, .. } = &catalogue.backend else { unreachable!("opened as SQLite") };
        let mut connection = pool.acquire().await.map_err(|e| catalogue.sql_error(e))?;
        let changes = schema::sqlite_changes(&mut connection).await.map_err(|e| catalogue.sql_error(e))?;
        drop(connection);
        // A declared index it lacks only makes a listing slower: read it as it is (the next
        // writing command adds the index).
        let outdated_tables = !changes.needed.is_empty();
        if found < known || outdated_tables {
            return Err(outdated(location, found, known, outdated_tables));
        }
        if !integrity::writable(path) {
            tracing::debug!("{} cannot be written here: opened read-only", path.display());
        }
        Ok(catalogue)
    }

    /// For `catalogue check`: a SQLite catalogue opened read-only as it is (no migrations,
    /// which would read the pages being checked); a PostgreSQL one as always.
    pub async fn open_for_checking(location: impl Into<Location>) -> Result<Catalogue, CatalogueError> {
        let location = location.into();
        let Location::Sqlite(path) = &location else { return Catalogue::open(location).await };
        if !path.exists() {
            return Err(CatalogueError::Missing { path: path.to_path_buf() });
        }
        Catalogue::open_read_only(path).await
    }

    async fn open_read_only(path: &Path) -> Result<Catalogue, CatalogueError> {
        check_sqlite_header(path)?;
        check_is_our_catalogue(path)?;
        let error = |source| CatalogueError::Sql { catalogue: Location::Sqlite(path.to_path_buf()), source };
        let open = |immutable: bool| {
            let options = SqliteConnectOptions::from_str("sqlite:").map(|options| {
                options
                    .filename(path)
                    .read_only(true)
                    .immutable(immutable)
                    .busy_timeout(Duration::from_secs(60))
                    .pragma("temp_store", "memory")
                    .pragma("cache_size", "-32000")
                    .row_buffer_size(8192)
            });
            async move {
                let pool = SqlitePoolOptions::new().max_connections(2).connect_with(options?).await?;
                // Reading the WAL's index may need its `-shm` made first: fail here, not later.
                sqlx::query("SELECT count(*) FROM sqlite_master").execute(&pool).await?;
                Ok::<_, sqlx::Error>(pool)
            }
        };
        // No `-shm` can be made here: immutable, unless a WAL's commits must be read.
        let pool = match open(!integrity::writable(path) && !integrity::wal_waiting(path)).await {
            Ok(pool) => pool,
            // A full disk has no room for a new `-shm` either: where no WAL waits, nothing
            // has the file open in WAL mode, and immutable reads it as it is.
            Err(first) if !integrity::wal_waiting(path) => {
                let pool = open(true).await.map_err(|_| error(first))?;
                tracing::info!("{}: no room for SQLite's shared-memory file here; read as it is", path.display());
                pool
            }
            Err(first) => return Err(error(first)),
        };
        Ok(Catalogue {
            backend: Backend::Sqlite { pool, file: path.to_path_buf(), found_whole: Arc::default() },
            location: Location::Sqlite(path.to_path_buf()),
            read_only: true,
        })
    }

    /// Whether the catalogue was opened read-only ([`Catalogue::open_for_reading`]).
    pub fn is_read_only(&self) -> bool {
        self.read_only
    }

    /// Before a command writes: a SQLite catalogue small enough to check quickly (up to
    /// 256 MiB, or `DRIVEMETA_CHECK_UP_TO_MIB`) must pass `PRAGMA quick_check`, unless it is
    /// exactly as the last command that found it whole left it ([`integrity::Seal`]); a larger
    /// one is checked on demand (`drivemeta catalogue check`), since its check reads every page.
    pub async fn check_before_writing(&self) -> Result<(), CatalogueError> {
        let Backend::Sqlite { pool, file, found_whole } = &self.backend else { return Ok(()) };
        let size = std::fs::metadata(file).map(|m| m.len()).unwrap_or(0);
        if size > integrity::quick_check_up_to() {
            tracing::debug!(
                "{} is {} MiB: its integrity is checked by `drivemeta catalogue check`, not at every start",
                file.display(),
                size >> 20
            );
            return Ok(());
        }
        if integrity::Seal::now(file).is_some_and(|now| integrity::Seal::recorded(file) == Some(now)) {
            tracing::debug!("{} is as the last command that found it whole left it: not checked again", file.display());
            found_whole.store(true, Ordering::Relaxed);
            return Ok(());
        }
        tracing::debug!("{}: quick_check before writing (changed since it was last found whole)", file.display());
        let problems = integrity::check(pool, true, 5).await.map_err(|e| self.sql_error(e))?;
        if problems != ["ok"] {
            return Err(CatalogueError::Damaged { path: file.clone(), problems: problems.join("; ") });
        }
        found_whole.store(true, Ordering::Relaxed);
        Ok(())
    }

    /// After `drivemeta catalogue check` found it whole: records so beside the file, as it is
    /// now, so that the next writing command need not check it again.
    pub fn record_found_whole(&self) {
        if let Backend::Sqlite { file, .. } = &self.backend
            && let Some(seal) = integrity::Seal::now(file)
        {
            seal.record(file);
        }
    }

    /// SQLite's full check of every page and index (`quick`: without matching indexes to
    /// tables): `["ok"]`, or the problems found (at most `limit`).
    pub async fn check(&self, quick: bool, limit: u32) -> Result<Vec<String>, CatalogueError> {
        let pool = self.sqlite_pool("`catalogue check`")?;
        integrity::check(pool, quick, limit).await.map_err(|e| self.sql_error(e))
    }

    /// The SQLite file or PostgreSQL database it was opened from (`Display` hides a password).
    pub fn location(&self) -> &Location {
        &self.location
    }

    /// The SQLite file; `None` on PostgreSQL.
    pub fn sqlite_file(&self) -> Option<&Path> {
        match &self.backend {
            Backend::Sqlite { file, .. } => Some(file),
            Backend::Postgres(_) => None,
        }
    }

    /// Whether the catalogue is a PostgreSQL database (many workers; no run lock).
    pub fn is_postgres(&self) -> bool {
        matches!(self.backend, Backend::Postgres(_))
    }

    /// The SQLite pool, or an error naming what is not available on PostgreSQL yet.
    pub(crate) fn sqlite_pool(&self, what: &'static str) -> Result<&SqlitePool, CatalogueError> {
        match &self.backend {
            Backend::Sqlite { pool, .. } => Ok(pool),
            Backend::Postgres(_) => Err(CatalogueError::SqliteOnly {
                what,
                hint: "run it on a SQLite catalogue (`drivemeta catalogue copy` moves one between the two)",
            }),
        }
    }

    pub(crate) fn pool(&self) -> Result<&SqlitePool, CatalogueError> {
        self.sqlite_pool("this command")
    }

    fn sql_error(&self, source: sqlx::Error) -> CatalogueError {
        // A file SQLite finds damaged is not recorded whole at close, whatever it was at open.
        if let Backend::Sqlite { found_whole, .. } = &self.backend
            && integrity::is_damage(&source)
        {
            found_whole.store(false, Ordering::Relaxed);
        }
        CatalogueError::Sql { catalogue: self.location.clone(), source }
    }

    async fn migrate(&self) -> Result<(), CatalogueError> {
        let pool = self.pool()?;
        let application_id: i32 =
            sqlx::query_scalar("PRAGMA application_id").fetch_one(pool).await.map_err(|e| self.sql_error(e))?;
        if application_id == 0 {
            sqlx::query(sqlx::AssertSqlSafe(format!("PRAGMA application_id = {APPLICATION_ID}")))
                .execute(pool)
                .await
                .map_err(|e| self.sql_error(e))?;
        }
        // SQLite's migrator takes no lock across processes. The opening lock makes openers take
        // turns; where it could not be had, one that lost the race (a table another just
        // created, the database busy) tries again, and then finds the migrations applied.
        let mut attempt = 0;
        loop {
            attempt += 1;
            let applied_before = applied_migrations(pool).await;
            match MIGRATOR.run(pool).await {
                Ok(()) => break,
                Err(error) if attempt < MIGRATION_ATTEMPTS => {
                    tokio::time::sleep(Duration::from_millis(50 * attempt as u64)).await;
                    // Someone else's work shows as a known race error, or as migrations
                    // applied meanwhile; anything else is a real failure.
                    if !lost_a_migration_race(&error) && applied_migrations(pool).await == applied_before {
                        return Err(CatalogueError::Migrate { catalogue: self.location.clone(), source: error });
                    }
                    tracing::debug!("another process is migrating {}; trying again: {error}", self.location);
                }
                Err(source) => return Err(CatalogueError::Migrate { catalogue: self.location.clone(), source }),
            }
        }
        // The stages' tables and the labels view, from their declarations.
        let mut connection = pool.acquire().await.map_err(|e| self.sql_error(e))?;
        schema::ensure_sqlite(&mut connection).await.map_err(|e| self.sql_error(e))
    }

    /// How the stage tables differ from the stages' declarations (empty: they match).
    pub async fn schema_differences(&self) -> Result<Vec<String>, CatalogueError> {
        match &self.backend {
            Backend::Sqlite { pool, .. } => {
                let mut connection = pool.acquire().await.map_err(|e| self.sql_error(e))?;
                schema::sqlite_differences(&mut connection).await
            }
            Backend::Postgres(pg) => {
                let mut connection = pg.pool.acquire().await.map_err(|e| self.sql_error(e))?;
                schema::postgres_differences(&mut connection).await
            }
        }
        .map_err(|e| self.sql_error(e))
    }

    /// The schema version: the SQLite migrations' number the catalogue is at (a PostgreSQL
    /// catalogue's single migration holds schema version 8).
    pub async fn schema_version(&self) -> Result<i64, CatalogueError> {
        match &self.backend {
            Backend::Sqlite { pool, .. } => {
                sqlx::query_scalar("SELECT coalesce(max(version), 0) FROM _sqlx_migrations")
                    .fetch_one(pool)
                    .await
                    .map_err(|e| self.sql_error(e))
            }
            Backend::Postgres(pg) => pg.schema_version().await.map_err(|e| self.sql_error(e)),
        }
    }

    /// Records the start of a command; returns its run id.
    pub async fn begin_run(&self, command: &str, config: &serde_json::Value) -> Result<i64, CatalogueError> {
        self.runs().begin_run(command, config).await.map_err(|e| self.sql_error(e))
    }

    /// Recomputes the `label_cells` cells of the trips that writes left stale (see
    /// [`rollup`]); returns how many trips it recomputed. Commands that write call it before
    /// they end; until then (or after a kill) `label_cells` computes those trips' cells at
    /// query time, so its answers never depend on it.
    pub async fn refresh_cells(&self) -> Result<u64, CatalogueError> {
        let started = std::time::Instant::now();
        let trips = rollup::refresh(self).await.map_err(|e| self.sql_error(e))?;
        if trips > 0 {
            tracing::info!(
                trips,
                seconds = started.elapsed().as_secs_f64(),
                "label_cells: recomputed the cells of changed trips"
            );
        }
        Ok(trips)
    }

    /// Lists every trip as stale, for the next [`Catalogue::refresh_cells`]: after writes
    /// that no trigger sees (rows inserted by hand into a SQLite catalogue, a copy).
    pub async fn mark_all_cells_stale(&self) -> Result<(), CatalogueError> {
        on_either_pool!(self, |pool, dialect| {
            let stale = rollup::mark_all_stale_sql(dialect);
            sqlx::query(sqlx::AssertSqlSafe(stale)).execute(pool).await.map(drop)
        })
        .map_err(|e| self.sql_error(e))
    }

    /// [`Catalogue::refresh_cells`] where a failure should not fail the command (its writes
    /// are committed; the cells stay stale and exact, and the next command recomputes them).
    pub async fn refresh_cells_or_warn(&self) {
        if let Err(e) = self.refresh_cells().await {
            tracing::warn!(
                "label_cells: the changed trips' cells were not recomputed ({e}); queries compute them until the next command does"
            );
        }
    }

    /// Records the end of a command. Counts already added by batches stay; `details` is a
    /// JSON summary.
    pub async fn finish_run(
        &self,
        run_id: i64,
        status: &str,
        details: &serde_json::Value,
    ) -> Result<(), CatalogueError> {
        self.runs().finish_run(run_id, status, details).await.map_err(|e| self.sql_error(e))
    }

    /// Records that a command ended with an error, and passes the error on.
    pub async fn fail_run(&self, run_id: i64, error: anyhow::Error) -> anyhow::Error {
        let details = serde_json::json!({ "error": format!("{error:#}") });
        match self.finish_run(run_id, "failed", &details).await {
            Ok(()) => error,
            // The run's own error first: it is what went wrong, and likely why recording failed.
            Err(recording) => anyhow::anyhow!(
                "{} (and recording the failure in the catalogue failed too: {recording})",
                error_chain_text(&error)
            ),
        }
    }

    /// Marks `run` commands still recorded as running as abandoned. SQLite: only call while
    /// holding the run lock, so that none of them can be alive. PostgreSQL: the runs whose
    /// heartbeat is older than `lease` (other workers may be alive).
    pub async fn mark_abandoned_runs(&self, except_run_id: i64, lease: Duration) -> Result<u64, CatalogueError> {
        self.runs().mark_abandoned_runs(except_run_id, lease).await.map_err(|e| self.sql_error(e))
    }

    /// Marks ingests recorded as running whose process is gone (killed, or out of disk) as
    /// abandoned; an ingest takes no lock, so its liveness is its process. On SQLite (a local
    /// file) and for a PostgreSQL ingest of this host, the recorded pid: a process that is
    /// alive, or a pid reused since, keeps its row `running`, so a live ingest is never marked.
    /// A PostgreSQL ingest of another host is gone when it recorded no batch for 30 minutes.
    pub async fn mark_dead_ingests_abandoned(&self) -> Result<u64, CatalogueError> {
        let mut marked = 0;
        for run_id in self.dead_ingests().await? {
            marked += on_either_pool!(self, |pool, dialect| {
                sqlx::query(dialect.sql("UPDATE runs SET status = 'abandoned' WHERE run_id = ? AND status = 'running'"))
                    .bind(run_id)
                    .execute(pool)
                    .await
                    .map(|done| done.rows_affected())
            })
            .map_err(|e| self.sql_error(e))?;
        }
        Ok(marked)
    }

    /// The ingests recorded as running whose process is gone (see
    /// [`Catalogue::mark_dead_ingests_abandoned`]), found without writing: what `status`
    /// shows as abandoned, since it only reads.
    pub async fn dead_ingests(&self) -> Result<Vec<i64>, CatalogueError> {
        self.runs().dead_ingests(INGEST_SILENCE).await.map_err(|e| self.sql_error(e))
    }

    /// The backend's record of runs (see [`runs::Runs`]).
    fn runs(&self) -> &dyn runs::Runs {
        match &self.backend {
            Backend::Sqlite { pool, .. } => pool,
            Backend::Postgres(pg) => pg,
        }
    }

    /// The id of a stage configuration (version + parameters), registering it if new.
    pub async fn stage_config_id(
        &self,
        stage: &str,
        version: u32,
        params: &serde_json::Value,
    ) -> Result<i64, CatalogueError> {
        let params = params.to_string();
        on_either_pool!(self, |pool, dialect| {
            sqlx::query(dialect.sql(
                "INSERT INTO stage_configs (stage, version, params, first_used_at) VALUES (?, ?, ?, ?)
                 ON CONFLICT (stage, version, params) DO NOTHING",
            ))
            .bind(stage)
            .bind(i64::from(version))
            .bind(&params)
            .bind(now_text())
            .execute(pool)
            .await
            .map(drop)
        })
        .map_err(|e| self.sql_error(e))?;
        self.find_stage_config(stage, version, &params).await.map(|id| id.expect("just inserted"))
    }

    /// The id of a stage configuration if it was ever used.
    pub async fn find_stage_config(
        &self,
        stage: &str,
        version: u32,
        params: &str,
    ) -> Result<Option<i64>, CatalogueError> {
        on_either_pool!(self, |pool, dialect| {
            sqlx::query_scalar(
                dialect.sql("SELECT config_id FROM stage_configs WHERE stage = ? AND version = ? AND params = ?"),
            )
            .bind(stage)
            .bind(i64::from(version))
            .bind(params)
            .fetch_optional(pool)
            .await
        })
        .map_err(|e| self.sql_error(e))
    }

    /// The most recently registered configuration of a stage at `version` (what the last
    /// run used), for `status` when no configuration file is given.
    pub async fn latest_stage_config(&self, stage: &str, version: u32) -> Result<Option<i64>, CatalogueError> {
        on_either_pool!(self, |pool, dialect| {
            sqlx::query_scalar(dialect.sql("SELECT max(config_id) FROM stage_configs WHERE stage = ? AND version = ?"))
                .bind(stage)
                .bind(i64::from(version))
                .fetch_one(pool)
                .await
        })
        .map_err(|e| self.sql_error(e))
    }

    /// Resolves trip ids to their keys; unknown trips are an error naming them.
    pub async fn trip_keys(&self, trip_ids: &[String]) -> anyhow::Result<Vec<i64>> {
        let mut keys = Vec::with_capacity(trip_ids.len());
        let mut unknown = Vec::new();
        for trip_id in trip_ids {
            let key: Option<i64> = on_either_pool!(self, |pool, dialect| {
                sqlx::query_scalar(dialect.sql("SELECT trip_pk FROM trips WHERE trip_id = ?"))
                    .bind(trip_id)
                    .fetch_optional(pool)
                    .await
            })
            .map_err(|e| self.sql_error(e))?;
            match key {
                Some(key) => keys.push(key),
                None => unknown.push(trip_id.as_str()),
            }
        }
        if !unknown.is_empty() {
            return Err(CatalogueError::UnknownTrips(unknown.join(", ")).into());
        }
        Ok(keys)
    }

    /// Closes the connections. A SQLite file this command found whole before writing gets its
    /// seal (see [`Catalogue::check_before_writing`]): once closed, the write-ahead log is
    /// folded in, and what the file is then is what the next command compares.
    pub async fn close(&self) {
        match &self.backend {
            Backend::Sqlite { pool, file, found_whole } => {
                pool.close().await;
                if found_whole.load(Ordering::Relaxed)
                    && !self.read_only
                    && let Some(seal) = integrity::Seal::now(file)
                {
                    seal.record(file);
                }
            }
            Backend::Postgres(pg) => pg.pool.close().await,
        }
    }
}

/// Refuses an existing SQLite file that is not a drivemeta catalogue, or one migrated by a
/// newer drivemeta. Reads through a read-only connection, so that a refused file is left
/// byte-for-byte as it was (a read-write open would already switch it to WAL).
fn check_is_our_catalogue(path: &Path) -> Result<(), CatalogueError> {
    if std::fs::metadata(path).map_or(true, |meta| meta.len() == 0) {
        return Ok(());
    }
    let sql_error = |e: rusqlite::Error| CatalogueError::Sql {
        catalogue: Location::Sqlite(path.to_path_buf()),
        source: sqlx::Error::Protocol(e.to_string()),
    };
    let connection = reader::open_sqlite_read_only(path).map_err(sql_error)?;
    // Another process may be creating it this moment.
    connection.busy_timeout(Duration::from_secs(10)).map_err(sql_error)?;
    let application_id: i32 = connection.query_row("PRAGMA application_id", [], |row| row.get(0)).map_err(sql_error)?;
    let tables: Vec<String> = connection
        .prepare("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")
        .and_then(|mut statement| statement.query_map([], |row| row.get(0))?.collect())
        .map_err(sql_error)?;
    if application_id != APPLICATION_ID && (application_id != 0 || !tables.is_empty()) {
        return Err(CatalogueError::NotCatalogue { path: path.to_path_buf(), tables: tables.join(", ") });
    }
    if tables.iter().any(|t| t == "_sqlx_migrations") {
        let found: Option<i64> = connection
            .query_row("SELECT max(version) FROM _sqlx_migrations", [], |row| row.get(0))
            .map_err(sql_error)?;
        let known = MIGRATOR.iter().map(|m| m.version).max().unwrap_or(0);
        if let Some(found) = found.filter(|&found| found > known) {
            return Err(CatalogueError::TooNew {
                catalogue: Location::Sqlite(path.to_path_buf()),
                found,
                known,
                version: env!("CARGO_PKG_VERSION"),
            });
        }
    }
    Ok(())
}

/// Refuses, before anything is written, a catalogue with several names or one that cannot be
/// written where it lies (see [`integrity`]).
fn check_fit_for_writing(path: &Path) -> Result<(), CatalogueError> {
    let links = integrity::links(path);
    if links > 1 {
        return Err(CatalogueError::HardLinked { path: path.to_path_buf(), links });
    }
    if !integrity::writable(path) {
        return Err(CatalogueError::ReadOnly { path: path.to_path_buf(), command: "This command".into() });
    }
    Ok(())
}

/// Refuses a non-empty file that is not SQLite before SQLite can touch it.
fn check_sqlite_header(path: &Path) -> Result<(), CatalogueError> {
    let io_error = |source| CatalogueError::Io { path: path.to_path_buf(), source };
    match std::fs::metadata(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(io_error(e)),
        Ok(meta) if meta.is_dir() => {
            return Err(io_error(std::io::Error::other("it is a directory; give a file path")));
        }
        Ok(meta) if meta.len() == 0 => return Ok(()),
        Ok(_) => {}
    }
    let mut header = [0_u8; 16];
    let mut file = std::fs::File::open(path).map_err(io_error)?;
    let read = file.read(&mut header).map_err(io_error)?;
    if read < 16 || &header != b"SQLite format 3\0" {
        return Err(CatalogueError::NotSqlite { path: path.to_path_buf() });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::Dialect;

    #[test]
    fn placeholders_in_either_dialect() {
        let sql = "SELECT '?' FROM t WHERE a = ? AND b = ? AND c IN (?)";
        assert_eq!(Dialect::Sqlite.sql(sql).0, sql);
        assert_eq!(Dialect::Postgres.sql(sql).0, "SELECT '?' FROM t WHERE a = $1 AND b = $2 AND c IN ($3)");
        assert_eq!(Dialect::Postgres.sql("x BETWEEN ?3 - ?4 AND ?3 + ?12").0, "x BETWEEN $3 - $4 AND $3 + $12");
    }
}
