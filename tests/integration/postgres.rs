//! The catalogue on PostgreSQL: the same results as SQLite, many workers sharing the work by
//! leases (two of four SIGKILLed mid-run), and a server restart in the middle of a run.
//!
//! The foundation's tests run on PostgreSQL too (`on_both_catalogues!`, on the test process's
//! shared server); the tests here are PostgreSQL's own.
//!
//! Each test here starts its own PostgreSQL server in a temporary folder (initdb + pg_ctl on a free
//! loopback port, as the `postgres` user when run as root), so tests can restart theirs.
//! Without PostgreSQL's programs the tests skip, unless DRIVEMETA_REQUIRE_POSTGRES is set
//! (`.ci/run` installs Debian's postgresql and sets it).

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::util::{TestCatalogue, assert_exit, fixture, stderr, stdout, synthetic_manifest};

/// A private PostgreSQL server, stopped when dropped.
pub struct PgServer {
    _dir: tempfile::TempDir,
    pub(crate) data: PathBuf,
    pub(crate) bin: PathBuf,
    pub(crate) port: u16,
    as_postgres_user: bool,
    /// For the shared server: the process that stops it after the tests (never waited for:
    /// it outlives them).
    watchdog: Option<std::process::Child>,
}

fn postgres_bin() -> Option<PathBuf> {
    let from_path = std::env::var_os("PATH")
        .into_iter()
        .flat_map(|paths| std::env::split_paths(&paths).collect::<Vec<_>>())
        .find(|dir| dir.join("initdb").is_file() && dir.join("pg_ctl").is_file())
        // /usr/local/bin may hold links to them: their own folder has psql too.
        .and_then(|dir| std::fs::canonicalize(dir.join("initdb")).ok())
        .and_then(|initdb| initdb.parent().map(PathBuf::from));
    from_path.or_else(|| {
        let mut versions: Vec<PathBuf> = std::fs::read_dir("/usr/lib/postgresql")
            .ok()?
            .filter_map(|e| e.ok().map(|e| e.path().join("bin")))
            .filter(|bin| bin.join("initdb").is_file())
            .collect();
        versions.sort();
        versions.pop()
    })
}

impl PgServer {
    /// Starts a fresh server, or `None` (with a message) where PostgreSQL is not installed.
    pub fn start() -> Option<PgServer> {
        let Some(bin) = postgres_bin() else {
            assert!(
                std::env::var_os("DRIVEMETA_REQUIRE_POSTGRES").is_none(),
                "PostgreSQL's initdb and pg_ctl are not installed (apt-get install postgresql: tests/debian-packages.txt)"
            );
            crate::skips::skip("PostgreSQL is not installed (apt-get install postgresql: tests/debian-packages.txt)");
            return None;
        };
        let dir = tempfile::tempdir().unwrap();
        let as_postgres_user = unsafe { libc::geteuid() } == 0;
        let data = dir.path().join("data");
        if as_postgres_user {
            // initdb refuses to run as root: the server runs as `postgres`, in a folder it owns.
            let status = Command::new("chown").arg("-R").arg("postgres").arg(dir.path()).status().unwrap();
            assert!(status.success(), "chown the server folder to postgres");
        }
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let server = PgServer { _dir: dir, data, bin, port, as_postgres_user, watchdog: None };
        let output = server
            .tool("initdb")
            .args(["-A", "trust", "-U", "postgres", "--no-sync", "-D"])
            .arg(&server.data)
            .output()
            .unwrap();
        assert!(output.status.success(), "initdb: {}", String::from_utf8_lossy(&output.stderr));
        server.pg_ctl(&["start", "-w"]);
        Some(server)
    }

    /// Leaves the server running for the rest of the test process, with a watchdog that
    /// stops it and removes its folder once the process has exited (however it ends).
    pub fn stop_when_the_tests_exit(mut self) -> PgServer {
        let script = format!(
            "while [ -d /proc/{pid} ]; do sleep 0.5; done; {pg_ctl} -D {data} stop -m immediate; rm -rf {dir}",
            pid = std::process::id(),
            pg_ctl = self.bin.join("pg_ctl").display(),
            data = self.data.display(),
            dir = self._dir.path().display(),
        );
        self.watchdog = Some(
            self.as_server_user("sh")
                .args(["-c", &script])
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .expect("start the watchdog"),
        );
        self
    }

    /// One of PostgreSQL's programs, run as the server's user.
    fn tool(&self, name: &str) -> Command {
        self.as_server_user(self.bin.join(name))
    }

    /// `program` as the user the server runs as (`postgres` when the tests run as root).
    fn as_server_user(&self, program: impl AsRef<std::ffi::OsStr>) -> Command {
        if self.as_postgres_user {
            let mut command = Command::new("runuser");
            command.args(["-u", "postgres", "--"]).arg(program);
            command
        } else {
            Command::new(program)
        }
    }

    fn pg_ctl(&self, action: &[&str]) {
        let options = format!(
            "-p {} -k {} -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections=100",
            self.port,
            self.data.parent().unwrap().display()
        );
        let output = self
            .tool("pg_ctl")
            .arg("-D")
            .arg(&self.data)
            .args(["-o", &options, "-l"])
            .arg(self.data.parent().unwrap().join("log"))
            .args(action)
            .stdout(Stdio::null())
            .output()
            .unwrap();
        assert!(output.status.success(), "pg_ctl {action:?}: {}", String::from_utf8_lossy(&output.stderr));
    }

    /// Turns TLS on, with a certificate for 127.0.0.1 signed by a fresh test CA, and accepts
    /// TCP connections only over TLS (`hostssl`), so a client that connects at all encrypts.
    /// Restarts the server; returns the CA's certificate (what a client's `sslrootcert` names).
    pub fn require_tls(&self) -> PathBuf {
        let pki = self._dir.path().join("pki");
        std::fs::create_dir_all(&pki).unwrap();
        let ca = make_test_ca(&pki, "ca");
        std::fs::write(pki.join("san.ext"), "subjectAltName=IP:127.0.0.1,DNS:localhost\n").unwrap();
        sign_with_test_ca(&pki, "server", "/CN=127.0.0.1", Some("san.ext"));
        for file in ["server.crt", "server.key"] {
            let to = self.data.join(file);
            std::fs::copy(pki.join(file), &to).unwrap();
            // The server refuses a key others can read.
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&to, std::fs::Permissions::from_mode(0o600)).unwrap();
            if self.as_postgres_user {
                assert!(Command::new("chown").arg("postgres").arg(&to).status().unwrap().success());
            }
        }
        let conf = self.data.join("postgresql.conf");
        let mut text = std::fs::read_to_string(&conf).unwrap();
        text.push_str("\nssl = on\nssl_cert_file = 'server.crt'\nssl_key_file = 'server.key'\n");
        std::fs::write(&conf, text).unwrap();
        std::fs::write(
            self.data.join("pg_hba.conf"),
            "local all all trust\nhostssl all all 127.0.0.1/32 trust\nhostssl all all ::1/128 trust\n",
        )
        .unwrap();
        self.restart();
        ca
    }

    /// Stops the server (fast: every connection is cut), until [`PgServer::start_again`].
    pub fn stop(&self) {
        self.pg_ctl(&["stop", "-w", "-m", "fast"]);
    }

    pub fn start_again(&self) {
        self.pg_ctl(&["start", "-w"]);
    }

    /// Restarts the server (every connection is cut).
    pub fn restart(&self) {
        self.pg_ctl(&["restart", "-w", "-m", "fast"]);
    }

    /// A new empty database's URL.
    pub fn database(&self, name: &str) -> String {
        self.psql("postgres", &format!("CREATE DATABASE {name}"));
        format!("postgres://postgres@127.0.0.1:{}/{name}", self.port)
    }

    /// Runs SQL with psql; the rows as `|`-separated lines.
    pub fn psql(&self, database: &str, sql: &str) -> Vec<String> {
        let output = self.try_psql(database, sql).unwrap();
        assert!(output.status.success(), "psql {sql}: {}", String::from_utf8_lossy(&output.stderr));
        String::from_utf8(output.stdout).unwrap().lines().map(str::to_string).collect()
    }

    /// Runs SQL with psql, whatever comes of it (for clean-ups, which must not panic).
    pub fn try_psql(&self, database: &str, sql: &str) -> std::io::Result<std::process::Output> {
        Command::new(self.bin.join("psql"))
            .args(["-h", "127.0.0.1", "-p", &self.port.to_string(), "-U", "postgres", "-d", database])
            .args(["-X", "-A", "-t", "-q", "-v", "ON_ERROR_STOP=1", "-c", sql])
            .output()
    }

    pub fn count(&self, database: &str, sql: &str) -> i64 {
        self.psql(database, sql)[0].parse().unwrap()
    }
}

impl Drop for PgServer {
    fn drop(&mut self) {
        let _ = self.tool("pg_ctl").arg("-D").arg(&self.data).args(["stop", "-m", "immediate"]).output();
    }
}

/// Whether the `openssl` command runs (the TLS test makes its certificates with it); where it
/// does not, the test skips with a message, unless DRIVEMETA_REQUIRE_POSTGRES is set (`.ci/run`
/// installs it).
fn openssl_installed() -> bool {
    if Command::new("openssl").arg("version").output().is_ok_and(|o| o.status.success()) {
        return true;
    }
    assert!(
        std::env::var_os("DRIVEMETA_REQUIRE_POSTGRES").is_none(),
        "the TLS test needs the openssl command (tests/debian-packages.txt)"
    );
    crate::skips::skip("the openssl command is not installed (tests/debian-packages.txt)");
    false
}

/// Runs openssl in `folder`.
pub(crate) fn openssl(folder: &std::path::Path, args: &[&str]) {
    let output = Command::new("openssl").current_dir(folder).args(args).output().expect("openssl is installed");
    assert!(output.status.success(), "openssl {args:?}: {}", String::from_utf8_lossy(&output.stderr));
}

/// A new key and certificate for `subject` in `folder` (`NAME.key`, `NAME.crt`), signed by the
/// test CA there (`ca.pem`, `ca.key`); `extfile` names its extensions (without, openssl makes
/// an X.509 version 1 certificate).
fn sign_with_test_ca(folder: &std::path::Path, name: &str, subject: &str, extfile: Option<&str>) {
    let (key, csr, crt) = (format!("{name}.key"), format!("{name}.csr"), format!("{name}.crt"));
    openssl(
        folder,
        &[
            "req",
            "-new",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-subj",
            subject,
            "-keyout",
            &key,
            "-out",
            &csr,
        ],
    );
    let mut sign =
        vec!["x509", "-req", "-in", &csr, "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-days", "2"];
    if let Some(extfile) = extfile {
        sign.extend(["-extfile", extfile]);
    }
    sign.extend(["-out", crt.as_str()]);
    openssl(folder, &sign);
}

/// A self-signed test CA in `folder` (`NAME.key`, `NAME.pem`); its certificate's path.
pub(crate) fn make_test_ca(folder: &std::path::Path, name: &str) -> PathBuf {
    let subject = format!("/CN=drivemeta test {name}");
    let (key, pem) = (format!("{name}.key"), format!("{name}.pem"));
    openssl(
        folder,
        &[
            "req",
            "-x509",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-days",
            "2",
            "-subj",
            &subject,
            "-keyout",
            &key,
            "-out",
            &pem,
        ],
    );
    folder.join(pem)
}

/// `drivemeta` on a PostgreSQL catalogue, from a test catalogue's folder (for its files).
pub fn on(url: &str, folder: &TestCatalogue, args: &[&str]) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_drivemeta"));
    command
        .current_dir(folder.dir.path())
        .arg("--catalogue")
        .arg(url)
        .args(["--progress", "log"])
        .args(args)
        .env_remove("DRIVEMETA_CATALOGUE")
        .env_remove("DRIVEMETA_CONFIG")
        .env_remove("RUST_LOG");
    command
}

/// Ingests a synthetic manifest of `frames` over `trips` into the catalogue at `url`.
pub(crate) fn ingest_synthetic(url: &str, folder: &TestCatalogue, frames: usize, trips: usize) {
    let manifest = folder.write("m.csv", &synthetic_manifest(frames, trips));
    assert_exit(&on(url, folder, &["ingest", manifest.to_str().unwrap()]).output().unwrap(), 0);
}

/// `count` workers running `args` at once, their output captured.
pub(crate) fn spawn_workers(
    url: &str,
    folder: &TestCatalogue,
    args: &[&str],
    count: usize,
) -> Vec<std::process::Child> {
    (0..count).map(|_| on(url, folder, args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap()).collect()
}

/// Every `labels` row, keyed by (trip, sensor, time), values as text that round-trips: from
/// SQLite through rusqlite, from PostgreSQL through psql's shortest exact float output.
fn labels_sqlite(catalogue: &TestCatalogue) -> HashMap<String, Vec<Option<String>>> {
    use rusqlite::types::Value;
    let rows = catalogue.query("SELECT * FROM labels");
    rows.into_iter()
        .map(|row| {
            let text: Vec<Option<String>> = row
                .iter()
                .map(|v| match v {
                    Value::Null => None,
                    Value::Integer(i) => Some(i.to_string()),
                    Value::Real(r) => Some(format!("{r:?}")),
                    Value::Text(t) => Some(t.clone()),
                    Value::Blob(_) => Some("blob".into()),
                })
                .collect();
            (format!("{:?}|{:?}|{:?}", text[1], text[2], text[4]), text[1..].to_vec())
        })
        .collect()
}

fn labels_postgres(server: &PgServer, database: &str, columns: usize) -> HashMap<String, Vec<Option<String>>> {
    // One row per line, fields separated by a unit separator, NULL spelled out.
    let fields: Vec<String> = (1..=columns).map(|i| format!("coalesce(c{i}::text, '<NULL>')")).collect();
    let names: Vec<String> = (1..=columns).map(|i| format!("c{i}")).collect();
    let sql = format!(
        "SELECT concat_ws(chr(31), {}) FROM (SELECT * FROM labels) AS l ({})",
        fields.join(", "),
        names.join(", ")
    );
    server
        .psql(database, &sql)
        .into_iter()
        .map(|line| {
            let text: Vec<Option<String>> =
                line.split('\u{1f}').map(|f| (f != "<NULL>").then(|| f.to_string())).collect();
            (format!("{:?}|{:?}|{:?}", text[1], text[2], text[4]), text[1..].to_vec())
        })
        .collect()
}

/// Equal values: the same text, or numbers that parse to the same double (PostgreSQL prints
/// the double 260.0 as `260`; both print the shortest text that reads back exactly).
fn same(a: &[Option<String>], b: &[Option<String>]) -> bool {
    a.len() == b.len()
        && a.iter().zip(b).all(|(a, b)| match (a, b) {
            (None, None) => true,
            (Some(a), Some(b)) => a == b || matches!((a.parse::<f64>(), b.parse::<f64>()), (Ok(x), Ok(y)) if x == y),
            _ => false,
        })
}

#[test]
fn the_demo_on_postgresql_gives_the_same_labels_as_on_sqlite() {
    if !crate::image::runtime_available() {
        return;
    }
    let Some(server) = PgServer::start() else { return };
    let url = server.database("demo");
    let config = fixture("demo/drivemeta.toml");
    let config = config.to_str().unwrap();
    let manifests = [fixture("demo/manifest.csv"), fixture("demo/backfill.jsonl")];
    let manifests: Vec<&str> = manifests.iter().map(|p| p.to_str().unwrap()).collect();

    let sqlite = TestCatalogue::new();
    let mut ingest = vec!["ingest"];
    ingest.extend(&manifests);
    assert_exit(&sqlite.run(&ingest), 0);
    assert_exit(&sqlite.run(&["run", "--config", config]), 0);

    let pg = TestCatalogue::new();
    assert_exit(&on(&url, &pg, &ingest).output().unwrap(), 0);
    // Ingesting again changes nothing, as on SQLite.
    let again = on(&url, &pg, &ingest).output().unwrap();
    assert_exit(&again, 0);
    assert!(stdout(&again).contains("0 new frames"), "{}", stdout(&again));
    assert_exit(&on(&url, &pg, &["run", "--config", config]).output().unwrap(), 0);

    let expected = labels_sqlite(&sqlite);
    let columns = 1 + expected.values().next().unwrap().len();
    let found = labels_postgres(&server, "demo", columns);
    assert_eq!(found.len(), expected.len());
    for (key, row) in &expected {
        let other = found.get(key).unwrap_or_else(|| panic!("{key} missing on PostgreSQL"));
        assert!(same(row, other), "{key}:\n  SQLite     {row:?}\n  PostgreSQL {other:?}");
    }
    // A second run finds nothing to do; status agrees with SQLite's.
    let rerun = on(&url, &pg, &["run", "--config", config]).output().unwrap();
    assert_exit(&rerun, 0);
    assert!(stdout(&rerun).contains("sun: 0 frames annotated"), "{}", stdout(&rerun));
    let status =
        |output: std::process::Output| -> serde_json::Value { serde_json::from_str(&stdout(&output)).unwrap() };
    let pg_status = status(on(&url, &pg, &["status", "--json", "--config", config]).output().unwrap());
    let sqlite_status = status(sqlite.run(&["status", "--json", "--config", config]));
    assert_eq!(pg_status["stages"], sqlite_status["stages"]);
    assert_eq!(pg_status["frames"], sqlite_status["frames"]);
    assert_eq!(pg_status["schema_version"], sqlite_status["schema_version"]);
    assert!(pg_status["catalogue"].as_str().unwrap().starts_with("postgres://"));

    // `catalogue copy`: PostgreSQL back into SQLite gives the SQLite run's labels exactly, and
    // SQLite into a new PostgreSQL database leaves nothing to do there.
    let back = TestCatalogue::new();
    let copy = on(&url, &pg, &["catalogue", "copy", &url, back.path.to_str().unwrap()]).output().unwrap();
    assert_exit(&copy, 0);
    assert!(stdout(&copy).contains("frames: 70 rows"), "{}", stdout(&copy));
    let mut copied = back.query("SELECT * FROM labels ORDER BY trip_id, sensor, time_utc");
    let mut original = sqlite.query("SELECT * FROM labels ORDER BY trip_id, sensor, time_utc");
    for row in copied.iter_mut().chain(original.iter_mut()) {
        row.remove(0); // frame ids follow each catalogue's ingest order
    }
    assert_eq!(copied, original);
    let second = server.database("second");
    let copy = on(&second, &pg, &["catalogue", "copy", sqlite.path.to_str().unwrap(), &second]).output().unwrap();
    assert_exit(&copy, 0);
    let rerun = on(&second, &pg, &["run", "--config", config]).output().unwrap();
    assert_exit(&rerun, 0);
    for stage in ["sun", "weather", "image", "lidar"] {
        assert!(stdout(&rerun).contains(&format!("{stage}: 0 frames annotated")), "{}", stdout(&rerun));
    }
    let refused = on(&second, &pg, &["catalogue", "copy", sqlite.path.to_str().unwrap(), &second]).output().unwrap();
    assert_exit(&refused, 1);
    assert!(crate::util::stderr(&refused).contains("copy into a new, empty catalogue"));
}

const WORKER_FRAMES: usize = 200_000;

/// The sun rows by (trip, sensor, time), as exact text.
pub(crate) fn sun_by_frame_sqlite(catalogue: &TestCatalogue) -> Vec<String> {
    let mut rows: Vec<String> = catalogue
        .query(
            "SELECT t.trip_id, s.name, f.time_ns, sun.altitude_deg, sun.azimuth_deg, sun.altitude_refracted_deg,
                    sun.camera_angle_deg, sun.in_fov
             FROM sun JOIN frames f USING (frame_id) JOIN trips t USING (trip_pk) JOIN sensors s USING (sensor_pk)",
        )
        .into_iter()
        .map(|row| {
            use rusqlite::types::Value;
            row.iter()
                .map(|v| match v {
                    Value::Null => "-".to_string(),
                    Value::Integer(i) => i.to_string(),
                    Value::Real(r) => format!("{r:?}"),
                    Value::Text(t) => t.clone(),
                    Value::Blob(_) => unreachable!(),
                })
                .collect::<Vec<_>>()
                .join("|")
        })
        .collect();
    rows.sort();
    rows
}

pub(crate) fn sun_by_frame_postgres(server: &PgServer, database: &str) -> Vec<String> {
    let mut rows: Vec<String> = server
        .psql(
            database,
            "SELECT t.trip_id, s.name, f.time_ns, sun.altitude_deg, sun.azimuth_deg, sun.altitude_refracted_deg,
                    coalesce(sun.camera_angle_deg::text, '-'), coalesce(sun.in_fov::text, '-')
             FROM sun JOIN frames f USING (frame_id) JOIN trips t USING (trip_pk) JOIN sensors s USING (sensor_pk)",
        )
        .into_iter()
        .map(|line| {
            let fields: Vec<String> = line
                .split('|')
                .enumerate()
                .map(|(i, f)| {
                    if (3..=6).contains(&i) && f != "-" {
                        format!("{:?}", f.parse::<f64>().unwrap())
                    } else {
                        f.to_string()
                    }
                })
                .collect();
            fields.join("|")
        })
        .collect();
    rows.sort();
    rows
}

/// Waits until `condition` holds, or panics after `limit`.
pub(crate) fn wait_until(limit: Duration, what: &str, mut condition: impl FnMut() -> bool) {
    let started = Instant::now();
    while !condition() {
        assert!(started.elapsed() < limit, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn four_workers_share_the_work_and_two_killed_ones_are_finished_by_the_others() {
    let Some(server) = PgServer::start() else { return };
    let url = server.database("fleet");
    let folder = TestCatalogue::new();
    let manifest = folder.write("m.csv", &synthetic_manifest(WORKER_FRAMES, 8));
    let manifest = manifest.to_str().unwrap();
    // A short lease, so that the killed workers' frames are taken over within seconds.
    let config = folder.write("drivemeta.toml", "[run]\nlease_s = 2.0\n");
    let config = config.to_str().unwrap();
    assert_exit(&on(&url, &folder, &["ingest", manifest]).output().unwrap(), 0);

    let run = ["run", "--stages", "sun", "--batch-size", "2000", "--workers", "1", "--config", config];
    let mut workers = spawn_workers(&url, &folder, &run, 4);
    // Kill two once the work is well under way, each at a moment when it holds claimed frames
    // (leases live briefly: waiting for both at once made the test depend on timing).
    wait_until(Duration::from_secs(120), "a fifth of the frames", || {
        server.count("fleet", "SELECT count(*) FROM sun") >= (WORKER_FRAMES / 5) as i64
    });
    for worker in &mut workers[..2] {
        let pid = worker.id();
        let holds_lease = format!("SELECT count(*) FROM leases l JOIN runs r USING (run_id) WHERE r.pid = {pid}");
        // Frozen (SIGSTOP) where it holds one, then SIGKILLed; else let go on and tried again.
        wait_until(Duration::from_secs(120), "the victim frozen holding a lease", || {
            unsafe { libc::kill(pid as i32, libc::SIGSTOP) };
            let holds = server.count("fleet", &holds_lease) > 0;
            if !holds {
                unsafe { libc::kill(pid as i32, libc::SIGCONT) };
            }
            holds
        });
        worker.kill().unwrap(); // SIGKILL
        worker.wait().unwrap();
    }
    for worker in workers.drain(2..) {
        let output = worker.wait_with_output().unwrap();
        assert_eq!(
            output.status.code(),
            Some(0),
            "stdout:\n{}\nstderr:\n{}",
            String::from_utf8_lossy(&output.stdout),
            String::from_utf8_lossy(&output.stderr)
        );
        // What is left is counted in the catalogue, not inferred from this worker's share.
        assert!(stdout(&output).contains(", 0 left pending"), "{}", stdout(&output));
    }
    assert_eq!(server.count("fleet", "SELECT count(*) FROM sun"), WORKER_FRAMES as i64);
    assert_eq!(server.count("fleet", "SELECT count(*) FROM leases"), 0, "every lease given back");
    assert_eq!(server.count("fleet", "SELECT count(*) FROM failures"), 0);
    // Each frame's result was written once: the runs' written counts add up to the frames.
    assert_eq!(
        server.count("fleet", "SELECT sum(processed) FROM runs WHERE command = 'run'"),
        WORKER_FRAMES as i64,
        "no frame written twice"
    );
    let status = on(&url, &folder, &["status"]).output().unwrap();
    assert!(
        stdout(&status).contains("worker(s) running") || stdout(&status).contains("no worker"),
        "{}",
        stdout(&status)
    );

    // The same frames through one SQLite run give the same rows.
    let sqlite = TestCatalogue::new();
    assert_exit(&sqlite.run(&["ingest", manifest]), 0);
    assert_exit(&sqlite.run(&["run", "--stages", "sun"]), 0);
    let expected = sun_by_frame_sqlite(&sqlite);
    let found = sun_by_frame_postgres(&server, "fleet");
    assert_eq!(found.len(), expected.len());
    assert!(found == expected, "PostgreSQL rows differ from SQLite's");
}

#[test]
fn workers_ride_out_a_server_restart() {
    let Some(server) = PgServer::start() else { return };
    let url = server.database("restart");
    let folder = TestCatalogue::new();
    let frames = 60_000;
    ingest_synthetic(&url, &folder, frames, 4);
    let run = ["run", "--stages", "sun", "--batch-size", "500", "--workers", "1"];
    let workers = spawn_workers(&url, &folder, &run, 2);
    wait_until(Duration::from_secs(120), "the first batches", || {
        server.count("restart", "SELECT count(*) FROM sun") >= 2_000
    });
    server.restart();
    for worker in workers {
        let output = worker.wait_with_output().unwrap();
        assert_eq!(
            output.status.code(),
            Some(0),
            "stdout:\n{}\nstderr:\n{}",
            String::from_utf8_lossy(&output.stdout),
            String::from_utf8_lossy(&output.stderr)
        );
    }
    assert_eq!(server.count("restart", "SELECT count(*) FROM sun"), frames as i64);
    assert_eq!(server.count("restart", "SELECT count(*) FROM leases"), 0);
    assert_eq!(server.count("restart", "SELECT sum(processed) FROM runs WHERE command = 'run'"), frames as i64);
}

/// `status` judges a worker by its heartbeat against its own lease: one killed with -9 (its
/// row still `running`) shows as gone, not as running.
#[test]
fn status_shows_a_worker_without_heartbeat_as_gone() {
    let Some(server) = PgServer::start() else { return };
    let url = server.database("liveness");
    let folder = TestCatalogue::new();
    ingest_synthetic(&url, &folder, 10, 1);
    for (pid, age_s) in [(4_000_001, 60), (4_000_002, 1)] {
        server.psql(
            "liveness",
            &format!(
                "INSERT INTO runs (command, status, started_at, drivemeta_version, pid, config, host, heartbeat_at, stage, lease_s)
                 VALUES ('run', 'running', '2026-12-15T00:00:00Z', 'test', {pid}, '{{}}', 'elsewhere',
                         now() - make_interval(secs => {age_s}), 'sun', 30.0)"
            ),
        );
    }
    let status = on(&url, &folder, &["status"]).output().unwrap();
    assert_exit(&status, 0);
    let text = stdout(&status);
    assert!(text.contains("1 worker(s) running, 1 gone (no heartbeat within its lease)"), "{text}");
    let gone = text.lines().find(|l| l.contains(":4000001")).unwrap();
    assert!(gone.contains("GONE: no heartbeat for longer than its lease (30 s)"), "{gone}");
    let alive = text.lines().find(|l| l.contains(":4000002")).unwrap();
    assert!(!alive.contains("GONE"), "{alive}");
}

/// A server that cannot be used says where and why at once: refused, no such database, no
/// such role; not "pool timed out" after 30 s.
#[test]
fn connection_failures_say_where_and_why() {
    let Some(server) = PgServer::start() else { return };
    let folder = TestCatalogue::new();
    let free_port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let cases = [
        (
            format!("postgres://postgres@127.0.0.1:{free_port}/x"),
            format!("127.0.0.1:{free_port} refused the connection"),
        ),
        (server.database("exists").replace("/exists", "/nosuch"), "has no database 'nosuch': create it".to_string()),
        (
            server.database("exists2").replace("postgres@", "nobody@"),
            "rejected the credentials of user 'nobody': role \"nobody\" does not exist".to_string(),
        ),
    ];
    for (url, expected) in cases {
        let started = std::time::Instant::now();
        let output = on(&url, &folder, &["status"]).output().unwrap();
        assert_exit(&output, 1);
        assert!(crate::util::stderr(&output).contains(&expected), "{url}: {}", crate::util::stderr(&output));
        assert!(started.elapsed() < Duration::from_secs(8), "{url}: took {:?}", started.elapsed());
    }
}

/// TLS as libpq users write it: `sslmode=require` encrypts, `verify-full` with `sslrootcert`
/// checks the server's certificate against the CA, and a wrong CA or a plain connection to a
/// server that takes only TLS fails at once with what to change.
#[test]
fn tls_with_sslmode_and_sslrootcert() {
    let Some(server) = PgServer::start() else { return };
    if !openssl_installed() {
        return;
    }
    let ca = server.require_tls();
    let other_ca = make_test_ca(ca.parent().unwrap(), "other");
    let url = server.database("tls");
    let folder = TestCatalogue::new();
    let manifest = folder.write("m.csv", &synthetic_manifest(50, 2));
    let with = |query: &str| format!("{url}?{query}");
    let require = with("sslmode=require");
    assert_exit(&on(&require, &folder, &["ingest", manifest.to_str().unwrap()]).output().unwrap(), 0);
    let verified = with(&format!("sslmode=verify-full&sslrootcert={}", ca.display()));
    assert_exit(&on(&verified, &folder, &["run", "--stages", "sun"]).output().unwrap(), 0);
    assert_eq!(server.count("tls", "SELECT count(*) FROM sun"), 50);
    // Every session the runs opened was encrypted (the server took no other), and this one is.
    let encrypted = server.psql("tls", "SELECT ssl FROM pg_stat_ssl WHERE pid = pg_backend_pid()");
    assert_eq!(encrypted, ["t"]);
    let status = on(&verified, &folder, &["status"]).output().unwrap();
    assert_exit(&status, 0);
    assert!(stdout(&status).contains("50 frames"), "{}", stdout(&status));
    // Every sslmode that encrypts connects: verify-ca (the CA, not the host name) used to
    // panic for want of a process-wide crypto provider. allow tries TLS after the server
    // refuses the plain connection, as libpq does.
    for mode in [
        "prefer".to_string(),
        "require".to_string(),
        format!("verify-ca&sslrootcert={}", ca.display()),
        format!("verify-full&sslrootcert={}", ca.display()),
    ] {
        let output = on(&with(&format!("sslmode={mode}")), &folder, &["status"]).output().unwrap();
        assert_eq!(output.status.code(), Some(0), "sslmode={mode}: {}", crate::util::stderr(&output));
        assert!(stdout(&output).contains("50 frames"), "sslmode={mode}: {}", stdout(&output));
    }
    // The reader (export) connects the same way.
    let out = folder.dir.path().join("labels.csv");
    let export = on(&verified, &folder, &["export", "--out", out.to_str().unwrap()]).output().unwrap();
    assert_exit(&export, 0);
    assert_eq!(std::fs::read_to_string(&out).unwrap().lines().count(), 51);

    // A client certificate of X.509 version 1 (`openssl x509 -req` without extensions),
    // which rustls refuses: said as the client's, before connecting.
    let pki = ca.parent().unwrap();
    let client = |name: &str| pki.join(name).display().to_string();
    sign_with_test_ca(pki, "client", "/CN=postgres", None);
    let v1_client = with(&format!(
        "sslmode=verify-full&sslrootcert={}&sslcert={}&sslkey={}",
        ca.display(),
        client("client.crt"),
        client("client.key")
    ));
    let cases = [
        (v1_client, "is an X.509 version 1 certificate"),
        (with(&format!("sslmode=verify-full&sslrootcert={}", other_ca.display())), "TLS handshake with 127.0.0.1:"),
        (with(&format!("sslmode=verify-full&sslrootcert={}", other_ca.display())), "sslrootcert"),
        (with("sslmode=disable"), "no encryption"),
        (with("sslmode=disable"), "sslmode"),
        (with("sslmode=verify-full&sslrootcert=/nonexistent/ca.pem"), "sslrootcert /nonexistent/ca.pem (the CA"),
    ];
    for (url, expected) in cases {
        let started = Instant::now();
        let output = on(&url, &folder, &["status"]).output().unwrap();
        assert_exit(&output, 1);
        let text = crate::util::stderr(&output);
        assert!(text.contains(expected), "{url}: expected {expected:?} in\n{text}");
        assert!(started.elapsed() < Duration::from_secs(8), "{url}: took {:?}", started.elapsed());
    }
}

/// A database whose schema holds an extension's views (pg_stat_statements) is a catalogue's
/// home; one with another application's table is left untouched, and the message says so in
/// PostgreSQL's words (database, schema), not a SQLite file's.
#[test]
fn extensions_are_welcome_and_foreign_tables_refused() {
    let Some(server) = PgServer::start() else { return };
    let folder = TestCatalogue::new();
    let manifest = folder.write("m.csv", &synthetic_manifest(20, 1));
    let with_extension = server.database("with_extension");
    server.psql("with_extension", "CREATE EXTENSION pg_stat_statements");
    assert_exit(&on(&with_extension, &folder, &["ingest", manifest.to_str().unwrap()]).output().unwrap(), 0);
    assert_exit(&on(&with_extension, &folder, &["run", "--stages", "sun"]).output().unwrap(), 0);
    assert_eq!(server.count("with_extension", "SELECT count(*) FROM sun"), 20);

    let foreign = server.database("foreign_app");
    server.psql("foreign_app", "CREATE TABLE invoices (id int)");
    let output = on(&foreign, &folder, &["ingest", manifest.to_str().unwrap()]).output().unwrap();
    assert_exit(&output, 1);
    let text = crate::util::stderr(&output);
    assert!(
        text.contains(
            "schema public holds tables that are not a drivemeta catalogue's (invoices); drivemeta left them untouched"
        ),
        "{text}"
    );
    assert!(!text.contains("SQLite"), "{text}");
    assert_eq!(server.psql("foreign_app", "SELECT count(*) FROM pg_tables WHERE schemaname = 'public'"), ["1"]);
}

/// The stage tables have no foreign key to `frames` (its per-row lock was a third of the
/// server's CPU per frame); a deletion of frames still removes their rows, also when it
/// happens while a worker is writing results for them: the writer waits for it and then
/// leaves the deleted frames out, so no row outlives its frame.
#[test]
fn deleted_frames_take_their_rows_along_even_mid_run() {
    let Some(server) = PgServer::start() else { return };
    let url = server.database("deletes");
    let folder = TestCatalogue::new();
    ingest_synthetic(&url, &folder, 400, 2);
    let foreign_keys = "SELECT count(*) FROM pg_constraint WHERE contype = 'f' AND confrelid = 'frames'::regclass
                        AND conrelid::regclass::text IN ('sun', 'weather', 'image', 'lidar', 'quality')";
    assert_eq!(server.count("deletes", foreign_keys), 0);
    assert_exit(&on(&url, &folder, &["run", "--stages", "sun"]).output().unwrap(), 0);
    server.psql("deletes", "DELETE FROM frames WHERE frame_id <= 10");
    assert_eq!(server.count("deletes", "SELECT count(*) FROM sun"), 390);

    // A deletion that holds its transaction open while a run claims, computes and writes.
    server.psql("deletes", "TRUNCATE sun; DELETE FROM claim_cursors");
    let mut deleter = Command::new(server.bin.join("psql"))
        .args(["-h", "127.0.0.1", "-p", &server.port.to_string(), "-U", "postgres", "-d", "deletes", "-X", "-q"])
        .args(["-c", "BEGIN; DELETE FROM frames WHERE frame_id BETWEEN 100 AND 149; SELECT pg_sleep(4); COMMIT;"])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    wait_until(Duration::from_secs(10), "the deletion's lock", || {
        server.count("deletes", "SELECT count(*) FROM pg_locks WHERE locktype = 'advisory' AND mode = 'ExclusiveLock'")
            == 1
    });
    let started = Instant::now();
    let run = on(&url, &folder, &["run", "--stages", "sun", "--batch-size", "64"]).output().unwrap();
    assert!(deleter.wait().unwrap().success());
    assert_exit(&run, 0);
    assert!(started.elapsed() > Duration::from_secs(2), "the writer waited for the deletion");
    let orphans = "SELECT count(*) FROM sun s WHERE NOT EXISTS (SELECT 1 FROM frames f WHERE f.frame_id = s.frame_id)";
    assert_eq!(server.count("deletes", orphans), 0);
    assert_eq!(server.count("deletes", "SELECT count(*) FROM sun"), 340);
    assert_eq!(server.count("deletes", "SELECT count(*) FROM frames"), 340);
}

/// Workers sharing a stage each show the stage's progress (their own share beside it), not
/// their share against the whole stage's count: the last line of each says how much the
/// other did, and their own shares add up to the stage's frames.
#[test]
fn each_worker_shows_the_stage_progress_and_its_share() {
    let Some(server) = PgServer::start() else { return };
    let url = server.database("shares");
    let folder = TestCatalogue::new();
    // Enough frames that the two overlap even when one starts late on a loaded machine (at
    // 40,000 one worker sometimes did them all before the other's first claim).
    let frames = 120_000;
    ingest_synthetic(&url, &folder, frames, 4);
    let run = ["run", "--stages", "sun", "--batch-size", "200", "--workers", "1"];
    let workers = spawn_workers(&url, &folder, &run, 2);
    let mut shares = Vec::new();
    for worker in workers {
        let output = worker.wait_with_output().unwrap();
        assert_exit(&output, 0);
        let text = crate::util::stderr(&output);
        let last = text.lines().rfind(|l| l.contains("INFO sun: ")).unwrap_or_else(|| panic!("{text}")).to_string();
        shares.push(last);
    }
    assert_eq!(server.count("shares", "SELECT count(*) FROM sun"), frames as i64);
    // "sun: P/T frames (this worker A, the others B) (S%) ..."
    let number = |line: &str, after: &str| -> u64 {
        let rest = &line[line.find(after).unwrap_or_else(|| panic!("{after:?} in {line}")) + after.len()..];
        rest.split(|c: char| !c.is_ascii_digit()).next().unwrap().parse().unwrap()
    };
    let mine: Vec<u64> = shares.iter().map(|l| number(l, "(this worker ")).collect();
    assert_eq!(mine.iter().sum::<u64>(), frames as u64, "{shares:?}");
    for (line, own) in shares.iter().zip(&mine) {
        assert!(*own < frames as u64 && *own > 0, "both workers shared the work: {line}");
        let position = number(line, "INFO sun: ");
        assert_eq!(position, own + number(line, "the others "), "{line}");
        assert!(position > *own, "the others' frames count: {line}");
    }
    // A worker counts another's frames from when it first saw it (its baseline), so it may
    // show less than the stage did, never more.
    for line in &shares {
        assert!(number(line, "INFO sun: ") <= frames as u64, "{line}");
    }
}

/// A live worker's lease holds its frames: another worker's claims walk past them (in a
/// claim of every pending frame, as one statement), wait while the lease lives, and do them
/// only once it has stopped (its heartbeat older than its lease) and the lease is given back.
/// The order shows in the rows' transactions: the leased frames' rows come after all others.
/// `trips`: the lease's trips (SQL), NULL for every trip.
fn a_live_lease_is_walked_past_until_it_stops(database: &str, trips: &str) {
    let Some(server) = PgServer::start() else { return };
    let url = server.database(database);
    let folder = TestCatalogue::new();
    ingest_synthetic(&url, &folder, 200, 1);
    // Another selection's worker, elsewhere, alive for 6 s more (time for this one to start
    // on a loaded machine), holding frames 41 to 80.
    let run_id = server.count(
        database,
        "INSERT INTO runs (command, status, started_at, drivemeta_version, pid, config, host, heartbeat_at, lease_s, stage)
         VALUES ('run', 'running', 'now', 'test', 1, '{}', 'elsewhere', now(), 6, 'sun') RETURNING run_id",
    );
    server.psql(
        database,
        &format!(
            "INSERT INTO leases (stage, first_id, last_id, run_id, selection, trips)
             VALUES ('sun', 41, 80, {run_id}, 'another', {trips})"
        ),
    );
    let started = Instant::now();
    let run = on(&url, &folder, &["run", "--stages", "sun", "--batch-size", "1000", "-v"]).output().unwrap();
    assert_exit(&run, 0);
    assert!(started.elapsed() > Duration::from_secs(2), "it waited for the lease to end");
    assert_eq!(server.count(database, "SELECT count(*) FROM sun"), 200);
    let order = "SELECT (SELECT max(xmin::text::bigint) FROM sun WHERE frame_id NOT BETWEEN 41 AND 80)
                      < (SELECT min(xmin::text::bigint) FROM sun WHERE frame_id BETWEEN 41 AND 80)";
    assert_eq!(
        server.psql(database, order),
        ["t"],
        "the leased frames were written after every other\n{}",
        stderr(&run)
    );
    assert!(stderr(&run).contains("gave back a stopped worker's lease of another selection"), "{}", stderr(&run));
}

#[test]
fn a_live_workers_lease_of_every_trip_is_walked_past_until_it_stops() {
    a_live_lease_is_walked_past_until_it_stops("leased_all", "NULL");
}

#[test]
fn a_live_workers_lease_of_its_trips_is_walked_past_until_it_stops() {
    a_live_lease_is_walked_past_until_it_stops("leased_trips", "(SELECT array_agg(trip_pk) FROM trips)");
}

/// A role that may only SELECT reads the catalogue with status, export and report: the
/// commands that only read open it read-only and migrate nothing (they used to fail with
/// "permission denied for schema public"). An outdated catalogue is refused with what to run.
#[test]
fn a_role_that_may_only_select_reads_with_status_export_and_report() {
    let Some(server) = PgServer::start() else { return };
    let url = server.database("selectonly");
    let folder = TestCatalogue::new();
    ingest_synthetic(&url, &folder, 300, 3);
    assert_exit(&on(&url, &folder, &["run", "--stages", "sun"]).output().unwrap(), 0);
    server.psql(
        "selectonly",
        "CREATE ROLE analyst LOGIN; REVOKE CREATE ON SCHEMA public FROM PUBLIC;
         GRANT USAGE ON SCHEMA public TO analyst; GRANT SELECT ON ALL TABLES IN SCHEMA public TO analyst",
    );
    let reader = url.replace("postgres@", "analyst@");
    let status = on(&reader, &folder, &["status"]).output().unwrap();
    assert_exit(&status, 0);
    assert!(stdout(&status).contains("300 frames in 3 trips"), "{}", stdout(&status));
    let csv = folder.dir.path().join("labels.csv");
    assert_exit(
        &on(&reader, &folder, &["export", "--format", "csv", "--out", csv.to_str().unwrap()]).output().unwrap(),
        0,
    );
    assert_eq!(std::fs::read_to_string(&csv).unwrap().lines().count(), 301);
    let report = folder.dir.path().join("report.html");
    assert_exit(&on(&reader, &folder, &["report", "--out", report.to_str().unwrap()]).output().unwrap(), 0);
    // Nothing written by the readers: no run recorded, the tables as the writer left them.
    assert_eq!(server.count("selectonly", "SELECT count(*) FROM runs WHERE command NOT IN ('ingest', 'run')"), 0);
    // A migration this catalogue lacks: the readers say to migrate, and do not try.
    server
        .psql("selectonly", "DELETE FROM _sqlx_migrations WHERE version = (SELECT max(version) FROM _sqlx_migrations)");
    let refused = on(&reader, &folder, &["status"]).output().unwrap();
    assert_exit(&refused, 1);
    let text = crate::util::stderr(&refused);
    assert!(text.contains("catalogue migrate") && !text.contains("permission denied"), "{text}");
}

/// A Unix socket as libpq users name it: a user and no host, the socket's folder in `host`
/// (sqlx's URL parser refused it as "empty host").
#[test]
fn a_unix_socket_url_with_a_user_and_no_host_connects() {
    let Some(server) = PgServer::start() else { return };
    let url = server.database("sockets");
    let folder = TestCatalogue::new();
    ingest_synthetic(&url, &folder, 20, 1);
    let socket =
        format!("postgres://postgres@/sockets?host={}&port={}", server.data.parent().unwrap().display(), server.port);
    let status = on(&socket, &folder, &["status"]).output().unwrap();
    assert_exit(&status, 0);
    assert!(
        stdout(&status).contains("20 frames in 1 trips") || stdout(&status).contains("20 frames in 1 trip"),
        "{}",
        stdout(&status)
    );
    assert!(stdout(&status).contains("postgres://postgres@/sockets?host="), "{}", stdout(&status));
}
