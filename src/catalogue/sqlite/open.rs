//! Opening a SQLite catalogue: the checks before SQLite touches a file (its header, that it
//! is a drivemeta catalogue not newer than this binary, that it can be written and has one
//! name), the pool with the catalogue's pragmas, and the embedded migrations with the stages'
//! declared schema; read-only for the commands that only read.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::{Arc, LazyLock};
use std::time::Duration;

use sqlx::SqlitePool;
use sqlx::migrate::Migrator;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};

use super::SqliteBackend;
use super::{integrity, lock, reader};
use crate::catalogue::backend::Opener;
use crate::catalogue::migrations::{self, File, embedded};
use crate::catalogue::reader::{ReadConnection, ReadError};
use crate::catalogue::{APPLICATION_ID, Catalogue, CatalogueError, Location, outdated, schema};

/// The page size of a catalogue this binary creates, four times SQLite's default. A stage
/// writes its rows in long appends and a claim reads `frames` in order: with 16 KiB pages the
/// same rows take a quarter of the page writes, reads and checkpoint copies (each a system
/// call), and fewer B-tree pages to split (docs/performance.md, *16 KiB pages*). A catalogue
/// made with other pages keeps them: in WAL mode SQLite changes the page size only by a
/// `VACUUM` out of WAL (docs/catalogue.md, *Page size*).
const NEW_CATALOGUE_PAGE_SIZE: u32 = 16_384;

/// The SQLite catalogue's migrations (`migrations/`).
pub(in crate::catalogue) const MIGRATIONS: &[File] = embedded!("migrations":
    "0001_catalogue.sql",
    "0002_image_table.sql",
    "0003_weather_table.sql",
    "0004_weather_cache.sql",
    "0005_image_models.sql",
    "0006_query_indexes.sql",
    "0007_lidar.sql",
    "0008_lidar_camera.sql",
    "0009_weather_calls.sql",
    "0010_weather_coverage.sql",
    "0011_rainy_frames_index.sql",
    "0012_weather_cache_conditions.sql",
    "0013_scoped_leases.sql",
);

static MIGRATOR: LazyLock<Migrator> = LazyLock::new(|| migrations::migrator(MIGRATIONS));

/// The newest migration this binary knows.
fn known_version() -> i64 {
    MIGRATOR.iter().map(|m| m.version).max().unwrap_or(0)
}

/// Opens the SQLite catalogues (see [`Opener`]): the file at its path.
pub(in crate::catalogue) struct SqliteOpener(pub(in crate::catalogue) PathBuf);

#[async_trait::async_trait]
impl Opener for SqliteOpener {
    async fn open(&self) -> Result<Catalogue, CatalogueError> {
        open(self.0.clone()).await
    }

    /// A path where no file is is refused, never created empty (a mistyped path would
    /// otherwise show 0 frames and leave files behind).
    fn refuse_missing(&self) -> Result<(), CatalogueError> {
        if self.0.exists() { Ok(()) } else { Err(CatalogueError::Missing { path: self.0.clone() }) }
    }

    async fn open_for_reading(&self) -> Result<Catalogue, CatalogueError> {
        open_for_reading(&self.0).await
    }

    async fn open_for_checking(&self) -> Result<Catalogue, CatalogueError> {
        open_for_checking(&self.0).await
    }

    fn open_reader(&self) -> Result<Box<dyn ReadConnection>, ReadError> {
        reader::open(&self.0, &Location::Sqlite(self.0.clone()))
    }
}

/// Opens (creating if missing) and migrates the catalogue file at `path`.
async fn open(path: PathBuf) -> Result<Catalogue, CatalogueError> {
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
        // Before WAL: it applies to a new file only, and is a no-op on any other.
        .page_size(NEW_CATALOGUE_PAGE_SIZE)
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
    let backend = SqliteBackend::new(pool, path);
    migrate(&backend).await?;
    Ok(Catalogue::with_backend(Arc::new(backend), false))
}

/// For the commands that only read: the file opened read-only, never migrated; one older than
/// this binary (migrations or stage columns it lacks) is refused with what to run, a missing
/// one too, never created.
async fn open_for_reading(path: &Path) -> Result<Catalogue, CatalogueError> {
    let location = Location::Sqlite(path.to_path_buf());
    if !path.exists() {
        return Err(CatalogueError::Missing { path: path.to_path_buf() });
    }
    let backend = open_read_only(path).await?;
    let error = |source| CatalogueError::Sql { catalogue: location.clone(), source };
    let found = crate::catalogue::backend::Backend::schema_version(&backend).await.map_err(error)?;
    let known = known_version();
    if found > known {
        let version = env!("CARGO_PKG_VERSION");
        return Err(CatalogueError::TooNew { catalogue: location, found, known, version });
    }
    // A declared index it lacks only makes a listing slower: read it as it is (the next
    // writing command adds the index).
    let outdated_tables = !schema::changes_needed(&backend.pool).await.map_err(error)?.readable();
    if found < known || outdated_tables {
        return Err(outdated(location, found, known, outdated_tables));
    }
    if !integrity::writable(path) {
        tracing::debug!("{} cannot be written here: opened read-only", path.display());
    }
    Ok(Catalogue::with_backend(Arc::new(backend), true))
}

/// For `catalogue check`: the file opened read-only as it is (no migrations, which would read
/// the pages being checked).
async fn open_for_checking(path: &Path) -> Result<Catalogue, CatalogueError> {
    if !path.exists() {
        return Err(CatalogueError::Missing { path: path.to_path_buf() });
    }
    Ok(Catalogue::with_backend(Arc::new(open_read_only(path).await?), true))
}

async fn open_read_only(path: &Path) -> Result<SqliteBackend, CatalogueError> {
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
    Ok(SqliteBackend::new(pool, path.to_path_buf()))
}

async fn migrate(backend: &SqliteBackend) -> Result<(), CatalogueError> {
    let pool = &backend.pool;
    let location = &backend.location;
    let error = |source| CatalogueError::Sql { catalogue: location.clone(), source };
    let application_id: i32 = sqlx::query_scalar("PRAGMA application_id").fetch_one(pool).await.map_err(error)?;
    if application_id == 0 {
        sqlx::query(sqlx::AssertSqlSafe(format!("PRAGMA application_id = {APPLICATION_ID}")))
            .execute(pool)
            .await
            .map_err(error)?;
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
            Err(failure) if attempt < MIGRATION_ATTEMPTS => {
                tokio::time::sleep(Duration::from_millis(50 * attempt as u64)).await;
                // Someone else's work shows as a known race error, or as migrations
                // applied meanwhile; anything else is a real failure.
                if !lost_a_migration_race(&failure) && applied_migrations(pool).await == applied_before {
                    return Err(CatalogueError::Migrate { catalogue: location.clone(), source: failure });
                }
                tracing::debug!("another process is migrating {location}; trying again: {failure}");
            }
            Err(source) => return Err(CatalogueError::Migrate { catalogue: location.clone(), source }),
        }
    }
    // The stages' tables, the labels view and the rollup, from their declarations.
    schema::ensure(pool).await.map_err(error)
}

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
        let known = known_version();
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
