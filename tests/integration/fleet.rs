//! A fleet of workers on one PostgreSQL catalogue when things go wrong (issue #36): a worker
//! terminated mid-run, workers of different trips whose frame ids interleave, a worker
//! stopped (SIGSTOP) inside a claim, one cut off from the server, workers of different
//! leases; and a chaos run of all of these at random moments, compared with one SQLite run.
//!
//! A worker is cut off by a TCP proxy on 127.0.0.1 between it and the server that stops
//! forwarding (and reading) its connections, as a network partition does: what was sent
//! waits in the sockets' buffers, nothing is lost, nothing arrives.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::process::{Child, Output};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crate::postgres::{
    PgServer, ingest_synthetic, on, spawn_workers, sun_by_frame_postgres, sun_by_frame_sqlite, wait_until,
};
use crate::util::{TestCatalogue, assert_exit, stderr, stdout, synthetic_manifest};

/// A TCP proxy to the server's port that can stop forwarding, as a partition would: `cut`
/// holds what either side sends until `heal` (nothing lost: TCP rides a short partition out),
/// `blackhole` also throws away what the server sends, as a lost link does where the server's
/// packets still leave (its session goes idle instead of waiting to send).
struct Proxy {
    port: u16,
    cut: Arc<AtomicBool>,
    blackhole: Arc<AtomicBool>,
    closed: Arc<AtomicBool>,
}

impl Proxy {
    fn start(upstream: u16) -> Proxy {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        listener.set_nonblocking(true).unwrap();
        let flag = || Arc::new(AtomicBool::new(false));
        let (cut, blackhole, closed) = (flag(), flag(), flag());
        let flags = (Arc::clone(&cut), Arc::clone(&blackhole), Arc::clone(&closed));
        std::thread::spawn(move || {
            while !flags.2.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((client, _)) => {
                        client.set_nonblocking(false).unwrap();
                        let Ok(server) = TcpStream::connect(("127.0.0.1", upstream)) else { continue };
                        let directions =
                            [(client.try_clone().unwrap(), server.try_clone().unwrap(), false), (server, client, true)];
                        for (from, to, from_server) in directions {
                            let (cut, blackhole, closed) =
                                (Arc::clone(&flags.0), Arc::clone(&flags.1), Arc::clone(&flags.2));
                            std::thread::spawn(move || pump(from, to, from_server, &cut, &blackhole, &closed));
                        }
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(10)),
                }
            }
        });
        Proxy { port, cut, blackhole, closed }
    }

    /// `url` (a database's, on the server's port) through this proxy.
    fn url(&self, url: &str, server: &PgServer) -> String {
        url.replace(&format!(":{}/", server.port), &format!(":{}/", self.port))
    }

    fn cut(&self) {
        self.cut.store(true, Ordering::Relaxed);
    }

    fn heal(&self) {
        self.cut.store(false, Ordering::Relaxed);
    }

    fn blackhole(&self) {
        self.blackhole.store(true, Ordering::Relaxed);
        self.cut.store(true, Ordering::Relaxed);
    }
}

impl Drop for Proxy {
    fn drop(&mut self) {
        self.closed.store(true, Ordering::Relaxed);
    }
}

/// Copies `from` to `to` until either closes; while cut, reads nothing, except that the
/// server's bytes are read and dropped in a blackhole.
fn pump(
    mut from: TcpStream,
    mut to: TcpStream,
    from_server: bool,
    cut: &AtomicBool,
    blackhole: &AtomicBool,
    closed: &AtomicBool,
) {
    from.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
    let mut buffer = [0_u8; 16 * 1024];
    while !closed.load(Ordering::Relaxed) {
        let dropping = from_server && blackhole.load(Ordering::Relaxed);
        if cut.load(Ordering::Relaxed) && !dropping {
            std::thread::sleep(Duration::from_millis(20));
            continue;
        }
        match from.read(&mut buffer) {
            Ok(0) => break,
            Ok(_) if dropping => {}
            Ok(n) => {
                if to.write_all(&buffer[..n]).is_err() {
                    break;
                }
            }
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
            Err(_) => break,
        }
    }
    let _ = from.shutdown(std::net::Shutdown::Both);
    let _ = to.shutdown(std::net::Shutdown::Both);
}

fn signal(child: &Child, signal: i32) {
    unsafe { libc::kill(child.id() as i32, signal) };
}

fn output_text(output: &Output) -> String {
    format!("stdout:\n{}\nstderr:\n{}", stdout(output), stderr(output))
}

/// Waits for `child`, killing it (and failing) after `limit`.
fn wait_within(mut child: Child, limit: Duration, what: &str) -> Output {
    // Read while it runs: a child whose pipe fills up would block on its log.
    let drain = |pipe: Option<Box<dyn Read + Send>>| {
        std::thread::spawn(move || {
            let mut bytes = Vec::new();
            if let Some(mut pipe) = pipe {
                let _ = pipe.read_to_end(&mut bytes);
            }
            bytes
        })
    };
    let stdout = drain(child.stdout.take().map(|p| Box::new(p) as Box<dyn Read + Send>));
    let stderr = drain(child.stderr.take().map(|p| Box::new(p) as Box<dyn Read + Send>));
    let started = Instant::now();
    let mut timed_out = false;
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > limit {
            timed_out = true;
            let _ = child.kill();
            break child.wait().unwrap();
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let output = Output { status, stdout: stdout.join().unwrap(), stderr: stderr.join().unwrap() };
    assert!(!timed_out, "{what} did not end within {limit:?}\n{}", output_text(&output));
    output
}

/// Every frame done once, nothing held, nothing failed, and the rows equal one SQLite run's.
fn assert_exact(server: &PgServer, database: &str, folder: &TestCatalogue, frames: usize, trips: usize) {
    assert_eq!(server.count(database, "SELECT count(*) FROM sun"), frames as i64, "every frame done");
    assert_eq!(server.count(database, "SELECT count(*) FROM leases"), 0, "every lease given back");
    assert_eq!(server.count(database, "SELECT count(*) FROM failures"), 0);
    assert_eq!(
        server.count(database, "SELECT sum(processed) FROM runs WHERE command = 'run'"),
        frames as i64,
        "no frame written twice"
    );
    let sqlite = TestCatalogue::new();
    let manifest = folder.write("same.csv", &synthetic_manifest(frames, trips));
    assert_exit(&sqlite.run(&["ingest", manifest.to_str().unwrap()]), 0);
    assert_exit(&sqlite.run(&["run", "--stages", "sun"]), 0);
    let (expected, found) = (sun_by_frame_sqlite(&sqlite), sun_by_frame_postgres(server, database));
    assert_eq!(found.len(), expected.len());
    assert!(found == expected, "PostgreSQL rows differ from SQLite's");
}

/// The pid of the worker holding a claim's advisory lock now, by its application name.
fn claim_holder(server: &PgServer, database: &str) -> Option<u32> {
    let holders = server.psql(
        database,
        "SELECT a.application_name FROM pg_locks l JOIN pg_stat_activity a ON a.pid = l.pid
         WHERE l.locktype = 'advisory' AND l.granted AND l.mode = 'ExclusiveLock'
           AND a.application_name LIKE 'drivemeta %'",
    );
    holders.first().and_then(|name| name.strip_prefix("drivemeta ")?.split('@').next()?.parse().ok())
}

const LEASE: &str = "[run]\nlease_s = 2.0\n";

/// A worker terminated (SIGTERM) mid-run gives back the batch it had claimed and not begun;
/// the others, whose shared cursor is past it, come back for it before they end.
#[test]
fn a_terminated_worker_leaves_no_frame_behind_the_others() {
    let Some(server) = PgServer::start() else { return };
    let url = server.database("terminated");
    let folder = TestCatalogue::new();
    let frames = 60_000;
    ingest_synthetic(&url, &folder, frames, 4);
    let config = folder.write("drivemeta.toml", LEASE);
    let run = [
        "run",
        "-v",
        "--stages",
        "sun",
        "--batch-size",
        "1000",
        "--workers",
        "1",
        "--config",
        config.to_str().unwrap(),
    ];
    let mut workers = spawn_workers(&url, &folder, &run, 3);
    wait_until(Duration::from_secs(120), "the first batches", || {
        server.count("terminated", "SELECT count(*) FROM sun") >= 5_000
    });
    let victim = workers.remove(0);
    signal(&victim, libc::SIGTERM);
    let victim = wait_within(victim, Duration::from_secs(60), "the terminated worker");
    assert_eq!(victim.status.code(), Some(130), "{}", output_text(&victim));
    for worker in workers {
        let output = wait_within(worker, Duration::from_secs(120), "a worker");
        assert_eq!(output.status.code(), Some(0), "{}", output_text(&output));
        assert!(stdout(&output).contains(", 0 left pending"), "{}", output_text(&output));
    }
    assert_exact(&server, "terminated", &folder, frames, 4);
}

/// Two workers split by `--trip` over trips whose frame ids interleave: each one's leases
/// span the other's frames, which the other still does.
#[test]
fn workers_split_by_trip_over_interleaved_frames_do_all_of_them() {
    let Some(server) = PgServer::start() else { return };
    let url = server.database("split");
    let folder = TestCatalogue::new();
    let frames = 40_000;
    ingest_synthetic(&url, &folder, frames, 2);
    let base = ["run", "--stages", "sun", "--batch-size", "1000", "--workers", "1"];
    let workers: Vec<Child> = ["trip-000", "trip-001"]
        .iter()
        .map(|trip| {
            let mut args = base.to_vec();
            args.extend(["--trip", trip]);
            on(&url, &folder, &args)
                .stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for worker in workers {
        let output = wait_within(worker, Duration::from_secs(120), "a worker");
        assert_eq!(output.status.code(), Some(0), "{}", output_text(&output));
        assert!(stdout(&output).contains("20000 frames annotated"), "{}", output_text(&output));
        assert!(stdout(&output).contains(", 0 left pending"), "{}", output_text(&output));
    }
    assert_exact(&server, "split", &folder, frames, 2);
}

/// A worker stopped (SIGSTOP) while it holds the claims' lock holds up the others for at
/// most about a lease: the server ends its idle transaction, the others claim on, and the
/// stopped worker, continued, retries and ends with the rest.
#[test]
fn a_worker_stopped_inside_a_claim_holds_up_the_others_at_most_a_lease() {
    let Some(server) = PgServer::start() else { return };
    let url = server.database("stopped");
    let folder = TestCatalogue::new();
    let frames = 120_000;
    ingest_synthetic(&url, &folder, frames, 4);
    let config = folder.write("drivemeta.toml", LEASE);
    let run = ["run", "--stages", "sun", "--batch-size", "500", "--workers", "1", "--config", config.to_str().unwrap()];
    let workers = spawn_workers(&url, &folder, &run, 3);
    wait_until(Duration::from_secs(120), "the first batches", || {
        server.count("stopped", "SELECT count(*) FROM sun") >= 3_000
    });
    // Stop the worker holding the lock; where it let go first, continue it and try again.
    let mut stopped = None;
    wait_until(Duration::from_secs(60), "a worker stopped inside a claim", || {
        let Some(pid) = claim_holder(&server, "stopped") else { return false };
        let Some(worker) = workers.iter().find(|w| w.id() == pid) else { return false };
        signal(worker, libc::SIGSTOP);
        if claim_holder(&server, "stopped") == Some(pid) {
            stopped = Some(pid);
            true
        } else {
            signal(worker, libc::SIGCONT);
            false
        }
    });
    let before = server.count("stopped", "SELECT count(*) FROM sun");
    let started = Instant::now();
    wait_until(Duration::from_secs(20), "the others' next batches", || {
        server.count("stopped", "SELECT count(*) FROM sun") >= before + 2_000
    });
    let held_up = started.elapsed();
    // The lease (2 s) and the batches' own time; before, nothing moved while it was stopped.
    assert!(held_up < Duration::from_secs(8), "the others waited {held_up:?} for the stopped worker");
    std::thread::sleep(Duration::from_secs(5).saturating_sub(started.elapsed()));
    for worker in &workers {
        signal(worker, libc::SIGCONT);
    }
    for worker in workers {
        let was_stopped = Some(worker.id()) == stopped;
        let output = wait_within(worker, Duration::from_secs(120), "a worker");
        assert_eq!(output.status.code(), Some(0), "stopped: {was_stopped}\n{}", output_text(&output));
    }
    assert_exact(&server, "stopped", &folder, frames, 4);
}

/// A worker cut off from the server (its queries never answered) gives up with exit 1 once
/// `run.reconnect_s` has passed, and the others take its batches and finish meanwhile.
#[test]
fn a_worker_cut_off_gives_up_while_the_others_finish() {
    let Some(server) = PgServer::start() else { return };
    let url = server.database("cutoff");
    let folder = TestCatalogue::new();
    let frames = 80_000;
    ingest_synthetic(&url, &folder, frames, 4);
    let config = folder.write("drivemeta.toml", "[run]\nlease_s = 2.0\nreconnect_s = 5.0\n");
    let run = ["run", "--stages", "sun", "--batch-size", "500", "--workers", "1", "--config", config.to_str().unwrap()];
    let proxy = Proxy::start(server.port);
    let cut_off = on(&proxy.url(&url, &server), &folder, &run)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let others = spawn_workers(&url, &folder, &run, 2);
    // Cut off inside a claim, its query in flight: only its heartbeats can tell it the rest.
    // Past its start first (opening takes advisory locks too: the migrations' and the schema's).
    let holds_lease =
        format!("SELECT count(*) FROM leases l JOIN runs r USING (run_id) WHERE r.pid = {}", cut_off.id());
    wait_until(Duration::from_secs(120), "the cut-off worker's first claim", || {
        server.count("cutoff", &holds_lease) > 0
    });
    wait_until(Duration::from_secs(120), "the cut-off worker inside a claim", || {
        claim_holder(&server, "cutoff") == Some(cut_off.id())
    });
    proxy.blackhole();
    let started = Instant::now();
    for worker in others {
        let output = wait_within(worker, Duration::from_secs(120), "a connected worker");
        assert_eq!(output.status.code(), Some(0), "{}", output_text(&output));
        assert!(stdout(&output).contains(", 0 left pending"), "{}", output_text(&output));
    }
    let output = wait_within(cut_off, Duration::from_secs(150), "the cut-off worker");
    assert_eq!(output.status.code(), Some(1), "{}", output_text(&output));
    assert!(stderr(&output).contains("giving up"), "{}", output_text(&output));
    // An unanswered statement (35 s at least) twice, and the reconnection time.
    assert!(started.elapsed() < Duration::from_secs(110), "gave up after {:?}", started.elapsed());
    // The cut-off worker's run is over; its frames are all done by the others.
    assert_eq!(server.count("cutoff", "SELECT count(*) FROM sun"), frames as i64);
    assert_eq!(
        server.count("cutoff", "SELECT count(*) FROM leases l JOIN runs r USING (run_id) WHERE r.status = 'running'"),
        0
    );
    drop(proxy);
}

/// Each worker is judged by its own lease: a run started with a short `run.lease_s` does not
/// mark a live worker of a longer lease abandoned.
#[test]
fn a_shorter_lease_does_not_bury_a_live_worker_of_a_longer_one() {
    let Some(server) = PgServer::start() else { return };
    let url = server.database("leases");
    let folder = TestCatalogue::new();
    ingest_synthetic(&url, &folder, 100, 1);
    // A live worker elsewhere: a 60 s lease, its last heartbeat 10 s ago.
    server.psql(
        "leases",
        "INSERT INTO runs (command, status, started_at, drivemeta_version, pid, config, host, heartbeat_at, stage, lease_s)
         VALUES ('run', 'running', '2026-12-24T00:00:00Z', 'test', 4000003, '{}', 'elsewhere',
                 now() - make_interval(secs => 10), 'sun', 60.0)",
    );
    let config = folder.write("drivemeta.toml", LEASE);
    let output = on(&url, &folder, &["run", "--stages", "sun", "--config", config.to_str().unwrap()]).output().unwrap();
    assert_exit(&output, 0);
    assert_eq!(server.psql("leases", "SELECT status FROM runs WHERE pid = 4000003"), ["running"]);
    // One whose heartbeat is older than its own lease is gone.
    server.psql("leases", "UPDATE runs SET heartbeat_at = now() - make_interval(secs => 61) WHERE pid = 4000003");
    assert_exit(
        &on(&url, &folder, &["run", "--stages", "sun", "--config", config.to_str().unwrap()]).output().unwrap(),
        0,
    );
    assert_eq!(server.psql("leases", "SELECT status FROM runs WHERE pid = 4000003"), ["abandoned"]);
}

/// A small deterministic random source (the seed is printed, to replay a failure).
struct Random(u64);

impl Random {
    fn next(&mut self) -> u64 {
        // xorshift64*
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

/// Four workers, each through its own proxy, stopped and continued, terminated (and
/// replaced), and cut off for a while at random moments for up to a minute; then left to
/// finish. Every frame is done once, and the rows equal one SQLite run's.
#[test]
fn chaos_of_stops_terminations_and_partitions_ends_exact() {
    let Some(server) = PgServer::start() else { return };
    let url = server.database("chaos");
    let folder = TestCatalogue::new();
    let frames = 150_000;
    ingest_synthetic(&url, &folder, frames, 6);
    let config = folder.write("drivemeta.toml", "[run]\nlease_s = 2.0\nreconnect_s = 60.0\n");
    let config = config.to_str().unwrap().to_string();
    let seed = std::env::var("DRIVEMETA_CHAOS_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or_else(|| {
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64 | 1
    });
    eprintln!("chaos seed {seed} (DRIVEMETA_CHAOS_SEED replays it)");
    let mut random = Random(seed);
    let proxies: Vec<Proxy> = (0..4).map(|_| Proxy::start(server.port)).collect();
    let spawn = |proxy: &Proxy| {
        let run = ["run", "--stages", "sun", "--batch-size", "500", "--workers", "1", "--config", config.as_str()];
        on(&proxy.url(&url, &server), &folder, &run)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let mut workers: Vec<Child> = proxies.iter().map(spawn).collect();
    let mut finished: Vec<(Output, bool)> = Vec::new();
    let chaos_started = Instant::now();
    let mut events = Vec::new();
    while chaos_started.elapsed() < Duration::from_secs(60)
        && server.count("chaos", "SELECT count(*) FROM sun") < frames as i64
    {
        std::thread::sleep(Duration::from_millis(300 + random.below(1_500)));
        let victim = random.below(4) as usize;
        match random.below(3) {
            0 => {
                let pause = Duration::from_millis(300 + random.below(4_000));
                events.push(format!("stop {victim} for {pause:?}"));
                signal(&workers[victim], libc::SIGSTOP);
                std::thread::sleep(pause);
                signal(&workers[victim], libc::SIGCONT);
            }
            1 => {
                events.push(format!("terminate {victim}"));
                signal(&workers[victim], libc::SIGTERM);
                let replacement = spawn(&proxies[victim]);
                let terminated = std::mem::replace(&mut workers[victim], replacement);
                finished.push((wait_within(terminated, Duration::from_secs(120), "a terminated worker"), true));
            }
            _ => {
                let pause = Duration::from_millis(500 + random.below(8_000));
                events.push(format!("cut {victim} for {pause:?}"));
                proxies[victim].cut();
                std::thread::sleep(pause);
                proxies[victim].heal();
            }
        }
    }
    eprintln!("chaos events: {events:?}");
    for worker in workers {
        finished.push((wait_within(worker, Duration::from_secs(180), "a worker after the chaos"), false));
    }
    for (output, terminated) in &finished {
        // A terminated worker ends 130 (or 0, had it finished first); the others 0.
        let allowed: &[i32] = if *terminated { &[0, 130] } else { &[0] };
        let code = output.status.code().unwrap_or(-1);
        assert!(allowed.contains(&code), "seed {seed}, events {events:?}: exit {code}\n{}", output_text(output));
    }
    assert_exact(&server, "chaos", &folder, frames, 6);
}

/// An outage longer than `run.reconnect_s` ends the worker with exit 1, and its message says
/// first what failed (claiming or writing, and why), then that recording the failure failed
/// too: it used to lead with "(and recording the failure failed: ...)".
#[test]
fn an_outage_longer_than_the_reconnection_time_says_what_failed_first() {
    let Some(server) = PgServer::start() else { return };
    let url = server.database("outage");
    let folder = TestCatalogue::new();
    ingest_synthetic(&url, &folder, 200_000, 4);
    let config = folder.write("drivemeta.toml", "[run]\nlease_s = 2.0\nreconnect_s = 2.0\n");
    let run = ["run", "--stages", "sun", "--batch-size", "500", "--workers", "1", "--config", config.to_str().unwrap()];
    let worker = spawn_workers(&url, &folder, &run, 1).pop().unwrap();
    wait_until(Duration::from_secs(120), "the first batches", || {
        server.count("outage", "SELECT count(*) FROM sun") >= 2_000
    });
    server.stop();
    let output = wait_within(worker, Duration::from_secs(120), "the worker");
    server.start_again();
    assert_eq!(output.status.code(), Some(1), "{}", output_text(&output));
    let error = stderr(&output).lines().find(|l| l.starts_with("drivemeta: error:")).unwrap_or_default().to_string();
    assert!(error.contains("stage results") || error.contains("claiming") || error.contains("PostgreSQL"), "{error}");
    let recording = error.find("recording the failure").unwrap_or(usize::MAX);
    let cause = error.find("catalogue postgres://").unwrap_or(usize::MAX);
    assert!(cause < recording, "the cause first: {error}");
    assert!(!error.contains(" at line "), "{error}");
}
