//! Shared test helpers: a fresh catalogue in a temporary folder per test, the built binary,
//! and direct SQL on the catalogue file.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use rusqlite::types::Value;

/// A test's own catalogue (`spawn_app`-style): a temp dir holding `catalogue.sqlite`.
pub struct TestCatalogue {
    pub dir: tempfile::TempDir,
    pub path: PathBuf,
}

impl TestCatalogue {
    pub fn new() -> TestCatalogue {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("catalogue.sqlite");
        TestCatalogue { dir, path }
    }

    /// A `drivemeta` command on this catalogue, progress as plain log lines.
    pub fn command(&self, args: &[&str]) -> Command {
        let mut command = Command::new(env!("CARGO_BIN_EXE_drivemeta"));
        command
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

    pub fn connection(&self) -> rusqlite::Connection {
        rusqlite::Connection::open(&self.path).expect("open catalogue")
    }

    /// All rows of a query, as SQL values.
    pub fn query(&self, sql: &str) -> Vec<Vec<Value>> {
        let connection = self.connection();
        let mut statement = connection.prepare(sql).expect("valid SQL");
        let columns = statement.column_count();
        statement
            .query_map([], |row| (0..columns).map(|i| row.get::<_, Value>(i)).collect())
            .expect("query")
            .map(|row| row.expect("row"))
            .collect()
    }

    /// A single integer.
    pub fn count(&self, sql: &str) -> i64 {
        self.connection().query_row(sql, [], |row| row.get(0)).expect("scalar")
    }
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
    eprintln!("skipping: {} is absent (../shared)", path.display());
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
