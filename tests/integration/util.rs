//! Shared test helpers: a fresh catalogue per test, on SQLite (a file in a temporary folder)
//! or on PostgreSQL (a new database on the test process's server), the built binary, and
//! direct SQL on the catalogue.
//!
//! Foundation tests are written once over a [`Db`] and run on both catalogues by
//! [`on_both_catalogues!`]: a test function `fn name(db: Db)` gets `sqlite::name` and
//! `postgres::name` test cases.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use rusqlite::types::Value;

use crate::postgres::PgServer;

/// Which database a test's catalogue is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Db {
    Sqlite,
    Postgres,
}

/// Generates `sqlite::NAME` and `postgres::NAME` test cases for each `fn NAME(db: Db)`;
/// `async` ones are `async fn NAME(db: Db)` run by `#[tokio::test]`.
#[macro_export]
macro_rules! on_both_catalogues {
    (async: $($name:ident),* $(,)?) => {
        mod sqlite {
            $( #[tokio::test(flavor = "multi_thread")] async fn $name() { super::$name($crate::util::Db::Sqlite).await } )*
        }
        mod postgres {
            $( #[tokio::test(flavor = "multi_thread")] async fn $name() { super::$name($crate::util::Db::Postgres).await } )*
        }
    };
    ($($name:ident),* $(,)?) => {
        mod sqlite {
            $( #[test] fn $name() { super::$name($crate::util::Db::Sqlite) } )*
        }
        mod postgres {
            $( #[test] fn $name() { super::$name($crate::util::Db::Postgres) } )*
        }
    };
}

/// A test's own catalogue (`spawn_app`-style): a temp dir for its files, and
/// `catalogue.sqlite` in it or a fresh PostgreSQL database.
pub struct TestCatalogue {
    pub dir: tempfile::TempDir,
    /// The SQLite file, or the PostgreSQL URL: what `--catalogue` gets.
    pub path: PathBuf,
    /// The PostgreSQL database's name.
    database: Option<String>,
}

impl TestCatalogue {
    /// A fresh SQLite catalogue.
    pub fn new() -> TestCatalogue {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("catalogue.sqlite");
        TestCatalogue { dir, path, database: None }
    }

    /// A fresh catalogue on `db`; `None` (the test skips, with a message) where PostgreSQL
    /// is not installed and not required.
    pub fn on(db: Db) -> Option<TestCatalogue> {
        match db {
            Db::Sqlite => Some(TestCatalogue::new()),
            Db::Postgres => {
                let Some(server) = shared_server() else {
                    crate::skips::skip(
                        "PostgreSQL is not installed (apt-get install postgresql: tests/debian-packages.txt)",
                    );
                    return None;
                };
                static NEXT: AtomicUsize = AtomicUsize::new(0);
                let name = format!("test_{}", NEXT.fetch_add(1, Ordering::SeqCst));
                let url = server.database(&name);
                let dir = tempfile::tempdir().expect("temp dir");
                Some(TestCatalogue { dir, path: PathBuf::from(url), database: Some(name) })
            }
        }
    }

    pub fn is_postgres(&self) -> bool {
        self.database.is_some()
    }

    /// A `drivemeta` command on this catalogue, progress as plain log lines, run in the
    /// test's folder.
    pub fn command(&self, args: &[&str]) -> Command {
        let mut command = Command::new(env!("CARGO_BIN_EXE_drivemeta"));
        command
            .current_dir(self.dir.path())
            .arg("--catalogue")
            .arg(&self.path)
            .arg("--progress")
            .arg("log")
            .args(args)
            .env_remove("DRIVEMETA_CATALOGUE")
            .env_remove("DRIVEMETA_CONFIG")
            .env_remove("RUST_LOG");
        command
    }

    /// Runs `drivemeta` to completion.
    pub fn run(&self, args: &[&str]) -> Output {
        self.command(args).output().expect("drivemeta runs")
    }

    /// Writes a file into the test's folder and returns its path.
    pub fn write(&self, name: &str, contents: &str) -> PathBuf {
        let path = self.dir.path().join(name);
        std::fs::write(&path, contents).expect("write test file");
        path
    }

    /// A direct connection to a SQLite catalogue (SQLite-only tests).
    pub fn connection(&self) -> rusqlite::Connection {
        assert!(!self.is_postgres(), "connection() is for SQLite catalogues; use query/execute");
        rusqlite::Connection::open(&self.path).expect("open catalogue")
    }

    /// All rows of a query, as SQLite values on either database (PostgreSQL's booleans as
    /// 0/1, its numerics as integers where whole).
    pub fn query(&self, sql: &str) -> Vec<Vec<Value>> {
        if self.is_postgres() {
            return postgres_query(&self.path, sql);
        }
        let connection = self.connection();
        let mut statement = connection.prepare(sql).expect("valid SQL");
        let columns = statement.column_count();
        statement
            .query_map([], |row| (0..columns).map(|i| row.get::<_, Value>(i)).collect())
            .expect("query")
            .map(|row| row.expect("row"))
            .collect()
    }

    /// The column names of a table or view, in order.
    pub fn columns(&self, table: &str) -> Vec<String> {
        let sql = if self.is_postgres() {
            format!(
                "SELECT column_name::text FROM information_schema.columns
                 WHERE table_schema = current_schema() AND table_name = '{table}' ORDER BY ordinal_position"
            )
        } else {
            format!("SELECT name FROM pragma_table_info('{table}') ORDER BY cid")
        };
        self.query(&sql)
            .into_iter()
            .map(|row| match &row[0] {
                Value::Text(name) => name.clone(),
                other => panic!("column name {other:?}"),
            })
            .collect()
    }

    /// A single integer.
    pub fn count(&self, sql: &str) -> i64 {
        match self.query(sql).first().and_then(|row| row.first()) {
            Some(Value::Integer(i)) => *i,
            other => panic!("{sql}: expected an integer, got {other:?}"),
        }
    }

    /// A single text.
    pub fn text(&self, sql: &str) -> String {
        match self.query(sql).first().and_then(|row| row.first()) {
            Some(Value::Text(text)) => text.clone(),
            other => panic!("{sql}: expected a text, got {other:?}"),
        }
    }

    /// Runs SQL that changes the catalogue.
    pub fn execute(&self, sql: &str) {
        if self.is_postgres() {
            postgres_query(&self.path, sql);
        } else {
            self.connection().execute_batch(sql).expect("valid SQL");
        }
    }
}

impl Drop for TestCatalogue {
    fn drop(&mut self) {
        if let (Some(name), Some(server)) = (&self.database, SHARED_SERVER.get().and_then(Option::as_ref)) {
            // Never panics (it may run while a failed test unwinds); a database left behind
            // goes with the server at the end.
            let _ = server.try_psql("postgres", &format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)"));
        }
    }
}

static SHARED_SERVER: OnceLock<Option<PgServer>> = OnceLock::new();

/// The test process's PostgreSQL server, started on first use and stopped (its folder
/// removed) by a watchdog once the test process has exited.
fn shared_server() -> Option<&'static PgServer> {
    SHARED_SERVER.get_or_init(|| PgServer::start().map(PgServer::stop_when_the_tests_exit)).as_ref()
}

/// Runs SQL on a PostgreSQL catalogue in the simple query protocol (text results, so every
/// type reads), on a thread of its own (tests may be inside a runtime already).
fn postgres_query(url: &Path, sql: &str) -> Vec<Vec<Value>> {
    use sqlx::{Column, Connection, Row, TypeInfo, ValueRef};
    let (url, sql) = (url.to_str().unwrap().to_string(), sql.to_string());
    std::thread::spawn(move || {
        let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        runtime.block_on(async {
            let mut connection = sqlx::PgConnection::connect(&url).await.expect("connect to the test database");
            let rows = sqlx::raw_sql(sqlx::AssertSqlSafe(sql.clone()))
                .fetch_all(&mut connection)
                .await
                .unwrap_or_else(|e| panic!("{sql}: {e}"));
            rows.iter()
                .map(|row| {
                    (0..row.len())
                        .map(|i| {
                            let raw = row.try_get_raw(i).unwrap();
                            if raw.is_null() {
                                return Value::Null;
                            }
                            let text = raw.as_str().expect("text results").to_string();
                            match row.column(i).type_info().name() {
                                "INT2" | "INT4" | "INT8" => Value::Integer(text.parse().unwrap()),
                                "NUMERIC" if !text.contains('.') => Value::Integer(text.parse().unwrap()),
                                "FLOAT4" | "FLOAT8" | "NUMERIC" => Value::Real(text.parse().unwrap()),
                                "BOOL" => Value::Integer(i64::from(text == "t")),
                                "BYTEA" => Value::Blob(
                                    (2..text.len())
                                        .step_by(2)
                                        .map(|at| u8::from_str_radix(&text[at..at + 2], 16).unwrap())
                                        .collect(),
                                ),
                                _ => Value::Text(text),
                            }
                        })
                        .collect()
                })
                .collect()
        })
    })
    .join()
    .expect("query thread")
}

pub fn fixture(relative: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures").join(relative)
}

pub fn stdout(output: &Output) -> String {
    String::from_utf8_lossy(&output.stdout).into_owned()
}

pub fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

/// Asserts the exit code, showing the output when it differs.
pub fn assert_exit(output: &Output, code: i32) {
    assert_eq!(
        output.status.code(),
        Some(code),
        "exit status {:?}\nstdout:\n{}\nstderr:\n{}",
        output.status,
        stdout(output),
        stderr(output)
    );
}

/// A synthetic manifest of `frames` rows over `trips` trips at 10 Hz near Pittsburgh.
pub fn synthetic_manifest(frames: usize, trips: usize) -> String {
    let mut text = String::from("trip_id,sensor,time,lat,lon,alt_m,heading_deg,path,kind\n");
    for i in 0..frames {
        let trip = i % trips;
        let step = (i / trips) as f64;
        let time = 1_490_000_000.0 + trip as f64 * 86_400.0 * 7.3 + step * 0.1;
        let lat = 40.44 + trip as f64 * 0.001 + step * 1e-6;
        let lon = -79.99 + step * 1.3e-6;
        let heading = (step * 0.7) % 360.0;
        text.push_str(&format!(
            "trip-{trip:03},hdcam_12_middle_front_roof_wide,{time:.1},{lat:.7},{lon:.7},260.0,{heading:.2},cam/{i}.webp,\n"
        ));
    }
    text
}

/// A file under `../shared` (real datasets and model weights), or `None` with a message
/// where it is absent; `.ci/run` sets DRIVEMETA_REQUIRE_SHARED, making its absence a failure.
pub fn shared(relative: &str) -> Option<PathBuf> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("shared").join(relative);
    if path.exists() {
        return Some(path);
    }
    assert!(std::env::var_os("DRIVEMETA_REQUIRE_SHARED").is_none(), "{} is missing", path.display());
    crate::skips::skip(format!("{} is absent (../shared)", path.display()));
    None
}

/// Starts `command` and SIGKILLs it after `delay`; whether it was still running then.
pub fn kill_after(mut command: Command, delay: Duration) -> bool {
    let mut child = command.stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let started = Instant::now();
    while started.elapsed() < delay {
        if child.try_wait().unwrap().is_some() {
            return false;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    true
}

/// Fails where a recorded stage parameter (`stage_configs.params`) holds an `f32` widened to
/// an `f64`'s digits (`0.30000001192092896` for a card's 0.3): parameters must print as
/// catalogues recorded them (`src/json.rs`), or a rebuild would make every row outdated.
pub fn assert_parameters_keep_short_numbers(catalogue: &TestCatalogue) {
    let rows = catalogue.query("SELECT stage, params FROM stage_configs");
    assert!(!rows.is_empty(), "no stage configuration recorded");
    for row in rows {
        let (Value::Text(stage), Value::Text(params)) = (&row[0], &row[1]) else { panic!("{row:?}") };
        let numbers = params
            .split(|c: char| !(c.is_ascii_digit() || matches!(c, '.' | '-' | '+' | 'e' | 'E')))
            .filter(|token| token.contains('.'));
        for token in numbers {
            let Ok(number) = token.parse::<f64>() else { continue };
            let narrow = number as f32;
            assert!(
                f64::from(narrow) != number || format!("{narrow:?}").len() >= token.len(),
                "stage {stage}: {token} is the f32 {narrow:?} widened to f64: {params}"
            );
        }
    }
}
