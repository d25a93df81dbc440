//! Crash safety: `run` and `ingest` SIGKILLed at random moments, then run again, must leave a
//! catalogue equal to an uninterrupted run's: every frame exactly once, the same values. On
//! SQLite and on PostgreSQL (where a killed run's leases are taken over once its heartbeat is
//! older than its lease: the test's lease is half a second).

use std::time::{Duration, Instant};

use rusqlite::types::Value;

use crate::on_both_catalogues;
use crate::util::{Db, TestCatalogue, assert_exit, synthetic_manifest};

const FRAMES: usize = 40_000;
const TRIALS: usize = 12;

/// The sun rows that must not depend on how the run went (no run ids, no timestamps).
fn sun_rows(catalogue: &TestCatalogue) -> Vec<Vec<Value>> {
    catalogue.query(
        "SELECT frame_id, config_id, altitude_deg, azimuth_deg, altitude_refracted_deg, camera_angle_deg, in_fov
         FROM sun ORDER BY frame_id",
    )
}

fn frames(catalogue: &TestCatalogue) -> Vec<Vec<Value>> {
    catalogue.query(
        "SELECT t.trip_id, s.name, f.time_ns, f.lat, f.lon, f.alt_m, f.heading_deg, f.path, f.kind
         FROM frames f JOIN trips t USING (trip_pk) JOIN sensors s USING (sensor_pk)
         ORDER BY t.trip_id, s.name, f.time_ns",
    )
}

/// Starts `args` on the catalogue and SIGKILLs it after `delay` (if it has not finished by then).
fn kill_after(catalogue: &TestCatalogue, args: &[&str], delay: Duration) -> bool {
    crate::util::kill_after(catalogue.command(args), delay)
}

/// A killed run's leases (PostgreSQL) are taken over once its heartbeat is this old.
const LEASE: &str = "[run]\nlease_s = 0.5\n";
/// Longer than the lease.
const STALE: Duration = Duration::from_millis(600);

fn sigkilled_runs_resume_to_the_uninterrupted_result(db: Db) {
    let Some(reference) = TestCatalogue::on(db) else { return };
    let manifest = reference.write("m.csv", &synthetic_manifest(FRAMES, 8));
    let manifest = manifest.to_str().unwrap();
    let config = reference.write("drivemeta.toml", LEASE);
    let run = ["run", "--stages", "sun", "--batch-size", "1000", "--config", config.to_str().unwrap()];
    assert_exit(&reference.run(&["ingest", manifest]), 0);
    let started = Instant::now();
    assert_exit(&reference.run(&run), 0);
    let full_run = started.elapsed();
    let expected = sun_rows(&reference);
    assert_eq!(expected.len(), FRAMES);

    let Some(crashed) = TestCatalogue::on(db) else { return };
    assert_exit(&crashed.run(&["ingest", manifest]), 0);
    let mut rng = fastrand::Rng::with_seed(20_261_214);
    let mut killed = 0;
    let mut recorded = 0_i64;
    let mut progress = Vec::new();
    for trial in 0..TRIALS {
        // Leave at least half of the work, as a resumed run after a crash would find it
        // (committed batches stay; the test only forgets some, to keep every trial mid-run).
        if trial > 0 {
            let cut = rng.i64(0..FRAMES as i64 / 2);
            crashed.execute(&format!("DELETE FROM sun WHERE frame_id > {cut}"));
            if crashed.is_postgres() {
                // The next run then both takes over the killed one's leases and starts a new sweep.
                std::thread::sleep(STALE);
            }
        }
        // Anywhere from start-up to well before the remaining work could finish.
        let delay = full_run.mul_f64(rng.f64() * 0.45);
        let runs_before = crashed.count("SELECT count(*) FROM runs WHERE command = 'run'");
        if kill_after(&crashed, &run, delay) {
            killed += 1;
            // Killed after it recorded itself (not while starting up): the next run must mark
            // it abandoned.
            if crashed.count("SELECT count(*) FROM runs WHERE command = 'run'") > runs_before {
                recorded += 1;
            }
        }
        progress.push(crashed.count("SELECT count(*) FROM sun"));
        // Invariants hold after every kill: whole batches, no failures, no strays.
        assert_eq!(crashed.count("SELECT count(*) FROM failures"), 0);
        assert_eq!(crashed.count("SELECT count(*) FROM sun WHERE frame_id NOT IN (SELECT frame_id FROM frames)"), 0);
        let committed: Vec<Vec<Value>> = crashed.query(
            "SELECT frame_id, config_id, altitude_deg, azimuth_deg, altitude_refracted_deg, camera_angle_deg, in_fov
             FROM sun ORDER BY frame_id",
        );
        for row in &committed {
            let Value::Integer(id) = row[0] else { panic!() };
            assert_eq!(row, &expected[id as usize - 1], "a committed row differs from the reference");
        }
    }
    assert!(killed >= 10, "only {killed} of {TRIALS} runs were killed mid-way (progress {progress:?})");
    assert!(progress.iter().any(|&n| n > 0 && n < FRAMES as i64), "no kill landed mid-run: {progress:?}");
    std::thread::sleep(if crashed.is_postgres() { STALE } else { Duration::ZERO });
    assert_exit(&crashed.run(&run), 0);
    assert_eq!(sun_rows(&crashed), expected);
    if crashed.is_postgres() {
        assert_eq!(crashed.count("SELECT count(*) FROM leases"), 0, "every lease was given back or taken over");
    }
    // Every killed run that had recorded itself is marked abandoned by the run that followed
    // (one killed while starting, before its row, leaves none), and enough had for that to
    // be tested. How many did depends on how long start-up takes on the machine (a loaded
    // one kills more runs while they start), so the count is compared, not guessed.
    assert_eq!(crashed.count("SELECT count(*) FROM runs WHERE command = 'run' AND status = 'running'"), 0);
    let abandoned = crashed.count("SELECT count(*) FROM runs WHERE command = 'run' AND status = 'abandoned'");
    let unfinished = crashed.count("SELECT count(*) FROM runs WHERE command = 'run' AND status <> 'completed'");
    assert_eq!(abandoned, unfinished);
    assert_eq!(
        abandoned, recorded,
        "{abandoned} abandoned, {recorded} of {killed} killed runs had recorded themselves"
    );
    assert!(recorded >= 3, "only {recorded} of {killed} killed runs had recorded themselves");
}

fn sigkilled_ingest_resumes_to_the_uninterrupted_result(db: Db) {
    let Some(reference) = TestCatalogue::on(db) else { return };
    let manifest = reference.write("m.csv", &synthetic_manifest(FRAMES, 8));
    let manifest = manifest.to_str().unwrap();
    let started = Instant::now();
    assert_exit(&reference.run(&["ingest", "--batch-size", "2000", manifest]), 0);
    let full_ingest = started.elapsed();
    let expected = frames(&reference);

    let Some(crashed) = TestCatalogue::on(db) else { return };
    let mut rng = fastrand::Rng::with_seed(7);
    for _ in 0..5 {
        kill_after(&crashed, &["ingest", "--batch-size", "2000", manifest], full_ingest.mul_f64(rng.f64()));
    }
    let output = crashed.run(&["ingest", "--batch-size", "2000", manifest]);
    assert_exit(&output, 0);
    assert_eq!(frames(&crashed), expected);
}

on_both_catalogues!(
    sigkilled_runs_resume_to_the_uninterrupted_result,
    sigkilled_ingest_resumes_to_the_uninterrupted_result
);
