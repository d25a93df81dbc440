//! `label_cells`, the rollup the aggregate recipes read: after every kind of write (ingest,
//! stages in either order, rows overwritten by a new configuration, edits and deletions by
//! hand, a run killed with SIGKILL) it equals the same counts and sums computed from `labels`
//! itself, on SQLite and PostgreSQL; commands that write leave no trip stale.

use std::time::Duration;

use rusqlite::types::Value;

use crate::on_both_catalogues;
use crate::util::{Db, TestCatalogue, assert_exit, fixture, kill_after, stdout, synthetic_manifest};

/// Per cell (trip, kind, hour start): counts, then sums, in a fixed order.
const CELL_COLUMNS: &str = "frames, sun_rows, sun_frames, sun_night_frames, sun_low_frames, weather_rows,
    precipitation_frames, rain_frames, temperature_frames, precipitation_sun_frames, rainy_night_frames,
    image_rows, image_occlusion_frames, image_heavy_occlusion_frames, lidar_rows, lidar_occlusion_frames,
    first_time_utc, last_time_utc, sun_altitude_sum, temperature_sum, image_occlusion_sum, lidar_occlusion_sum";

/// The same numbers straight from `labels` (and the stage tables for row counts).
const FROM_LABELS: &str = "
    SELECT l.trip_id, l.kind,
           (f.time_ns - ((f.time_ns % 3600000000000) + 3600000000000) % 3600000000000) / 1000000000 AS hour_start,
           count(*), count(sun.frame_id), count(l.sun_altitude_deg),
           count(CASE WHEN l.sun_altitude_deg < -6 THEN 1 END), count(CASE WHEN l.sun_altitude_deg < 10 THEN 1 END),
           count(weather.frame_id), count(l.precipitation_mm_h), count(CASE WHEN l.precipitation_mm_h > 0.1 THEN 1 END),
           count(l.temperature_c),
           count(CASE WHEN l.precipitation_mm_h IS NOT NULL AND l.sun_altitude_deg IS NOT NULL THEN 1 END),
           count(CASE WHEN l.precipitation_mm_h > 0.1 AND l.sun_altitude_deg < -6 THEN 1 END),
           count(image.frame_id), count(l.image_occlusion_pct), count(CASE WHEN l.image_occlusion_pct > 15 THEN 1 END),
           count(lidar.frame_id), count(l.lidar_occlusion_pct),
           min(l.time_utc), max(l.time_utc),
           coalesce(sum(l.sun_altitude_deg), 0), coalesce(sum(l.temperature_c), 0),
           coalesce(sum(l.image_occlusion_pct), 0), coalesce(sum(l.lidar_occlusion_pct), 0)
    FROM labels l JOIN frames f ON f.frame_id = l.frame_id
    LEFT JOIN sun ON sun.frame_id = l.frame_id LEFT JOIN weather ON weather.frame_id = l.frame_id
    LEFT JOIN image ON image.frame_id = l.frame_id LEFT JOIN lidar ON lidar.frame_id = l.frame_id
    GROUP BY l.trip_id, l.kind, hour_start
    ORDER BY 1, 2, 3";

fn as_f64(value: &Value) -> f64 {
    match value {
        Value::Integer(i) => *i as f64,
        Value::Real(x) => *x,
        other => panic!("not a number: {other:?}"),
    }
}

/// `label_cells` equals the numbers from `labels`: counts and times exactly, sums to 1e-9
/// relative (they are added up in another order). Returns the trips listed as stale.
fn assert_cells_exact(catalogue: &TestCatalogue, after: &str) -> i64 {
    let cells =
        catalogue.query(&format!("SELECT trip_id, kind, hour_start, {CELL_COLUMNS} FROM label_cells ORDER BY 1, 2, 3"));
    let expected = catalogue.query(FROM_LABELS);
    assert!(!expected.is_empty(), "{after}: no frames");
    assert_eq!(cells.len(), expected.len(), "{after}: cells");
    for (cell, want) in cells.iter().zip(&expected) {
        assert_eq!(cell[..cell.len() - 4], want[..want.len() - 4], "{after}: counts of {:?}", &want[..3]);
        for (got, want) in cell[cell.len() - 4..].iter().zip(&want[want.len() - 4..]) {
            let (got, want) = (as_f64(got), as_f64(want));
            assert!((got - want).abs() <= 1e-9 * want.abs().max(1.0), "{after}: sum {got} vs {want} in {cell:?}");
        }
    }
    catalogue.count("SELECT count(DISTINCT trip_pk) FROM label_rollup_stale")
}

/// [`assert_cells_exact`] after a command that wrote: nothing left stale, so the stored
/// cells themselves are the ones compared.
fn assert_stored_cells_exact(catalogue: &TestCatalogue, after: &str) {
    assert_eq!(assert_cells_exact(catalogue, after), 0, "{after}: trips left stale");
}

fn demo(db: Db) -> Option<TestCatalogue> {
    let catalogue = TestCatalogue::on(db)?;
    let manifest = fixture("demo/manifest.csv");
    let backfill = fixture("demo/backfill.jsonl");
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap(), backfill.to_str().unwrap()]), 0);
    assert_stored_cells_exact(&catalogue, "ingest");
    Some(catalogue)
}

fn run_ok(catalogue: &TestCatalogue, args: &[&str]) {
    let config = fixture("demo/drivemeta.toml");
    let mut all = vec!["run", "--config", config.to_str().unwrap()];
    all.extend_from_slice(args);
    assert_exit(&catalogue.run(&all), 0);
}

fn every_write_keeps_the_cells_exact(db: Db) {
    let Some(catalogue) = demo(db) else { return };
    run_ok(&catalogue, &["--stages", "sun,weather"]);
    assert_stored_cells_exact(&catalogue, "sun, weather");

    // A new sun configuration: every sun row is overwritten.
    let config = catalogue.write("sun.toml", "[sun]\npressure_hpa = 900.0\n");
    assert_exit(&catalogue.run(&["run", "--stages", "sun", "--config", config.to_str().unwrap()]), 0);
    assert_stored_cells_exact(&catalogue, "sun rows overwritten");

    // Edits by hand: the cells are exact at once (the trips are computed at query time) and
    // stored again by the next command.
    catalogue.execute("UPDATE sun SET altitude_deg = altitude_deg - 40 WHERE frame_id % 3 = 0");
    assert!(assert_cells_exact(&catalogue, "sun edited by hand") > 0);
    catalogue.execute("DELETE FROM weather WHERE frame_id % 4 = 0");
    catalogue.execute("DELETE FROM frames WHERE frame_id % 7 = 0");
    assert!(assert_cells_exact(&catalogue, "rows and frames deleted by hand") > 0);
    assert_exit(&catalogue.run(&["catalogue", "cells"]), 0);
    assert_stored_cells_exact(&catalogue, "catalogue cells");

    // Rows inserted by hand: seen by PostgreSQL's triggers; on SQLite after `cells --all`.
    catalogue.execute(
        "INSERT INTO weather (frame_id, config_id, run_id, precipitation_mm_h, temperature_c, field_sources)
         SELECT frame_id, (SELECT max(config_id) FROM stage_configs WHERE stage = 'weather'), 1, 0.5, 1.0, 'd--d---'
         FROM frames WHERE frame_id % 4 = 0",
    );
    if catalogue.is_postgres() {
        assert!(assert_cells_exact(&catalogue, "rows inserted by hand") > 0);
    }
    assert_exit(&catalogue.run(&["catalogue", "cells", "--all"]), 0);
    assert_stored_cells_exact(&catalogue, "catalogue cells --all");

    // The frames come back: the re-ingest finds most of its rows there.
    let manifest = fixture("demo/manifest.csv");
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    assert_stored_cells_exact(&catalogue, "re-ingest");
}

/// The weather stage's rainy-night counts read the sun's altitude: when the sun comes after
/// the weather, the weather's cells are recomputed.
fn stages_in_either_order(db: Db) {
    let Some(catalogue) = demo(db) else { return };
    run_ok(&catalogue, &["--stages", "weather"]);
    assert_stored_cells_exact(&catalogue, "weather alone");
    assert_eq!(catalogue.count("SELECT sum(precipitation_sun_frames) FROM label_cells"), 0);
    run_ok(&catalogue, &["--stages", "sun"]);
    assert_stored_cells_exact(&catalogue, "sun after weather");
    assert!(catalogue.count("SELECT sum(precipitation_sun_frames) FROM label_cells") > 0);
}

/// SIGKILL during a run: the cells are exact right after (stale trips computed at query
/// time), and the rerun stores them.
fn killed_runs_leave_exact_cells(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    let manifest = catalogue.write("m.csv", &synthetic_manifest(40_000, 4));
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    let mut killed = 0;
    for delay_ms in [150, 300, 450, 600] {
        let command = catalogue.command(&["run", "--stages", "sun", "--batch-size", "500"]);
        if kill_after(command, Duration::from_millis(delay_ms)) {
            killed += 1;
            assert_cells_exact(&catalogue, &format!("killed after {delay_ms} ms"));
        }
    }
    let output = catalogue.run(&["run", "--stages", "sun"]);
    assert_exit(&output, 0);
    assert!(stdout(&output).contains("0 left pending"), "{}", stdout(&output));
    assert_stored_cells_exact(&catalogue, "rerun");
    assert!(killed > 0, "no run was killed: the kills came too late");
}

on_both_catalogues!(every_write_keeps_the_cells_exact, stages_in_either_order, killed_runs_leave_exact_cells);

/// How many entries PostgreSQL's stale list (a log) has ever been given.
fn stale_entries_ever(catalogue: &TestCatalogue) -> i64 {
    catalogue.count("SELECT CASE WHEN is_called THEN last_value ELSE 0 END FROM label_rollup_stale_entry_seq")
}

/// PostgreSQL: the sun stage adds its rows to the cells itself (nothing listed as stale,
/// nothing for the refresh to recompute); the weather stage, whose measures read the sun's
/// altitude another worker may write meanwhile, lists its trips; a sun row inserted by hand
/// is still seen at once.
#[test]
fn postgres_sun_rows_are_added_to_the_cells_by_their_writer() {
    let Some(catalogue) = demo(Db::Postgres) else { return };
    let before = stale_entries_ever(&catalogue);
    run_ok(&catalogue, &["--stages", "sun"]);
    assert_stored_cells_exact(&catalogue, "sun");
    assert_eq!(stale_entries_ever(&catalogue), before, "the sun stage's writes listed trips as stale");

    run_ok(&catalogue, &["--stages", "weather"]);
    assert_stored_cells_exact(&catalogue, "weather");
    assert!(stale_entries_ever(&catalogue) > before, "the weather stage's writes listed no trip");

    catalogue.execute("CREATE TABLE kept AS SELECT * FROM sun WHERE frame_id % 5 = 0");
    catalogue.execute("DELETE FROM sun WHERE frame_id % 5 = 0");
    assert_exit(&catalogue.run(&["catalogue", "cells"]), 0);
    assert_stored_cells_exact(&catalogue, "sun rows deleted by hand");
    catalogue.execute("INSERT INTO sun SELECT * FROM kept");
    assert!(assert_cells_exact(&catalogue, "sun rows inserted by hand") > 0, "an insert by hand was not seen");
}

/// A transaction of the test's own on a PostgreSQL catalogue, holding what `sql` took until
/// it is released.
struct HeldTransaction {
    release: std::sync::mpsc::Sender<()>,
    thread: std::thread::JoinHandle<()>,
}

impl HeldTransaction {
    fn start(catalogue: &TestCatalogue, sql: &str) -> HeldTransaction {
        use sqlx::Connection;
        let (url, sql) = (catalogue.path.to_str().unwrap().to_string(), sql.to_string());
        let (held, is_held) = std::sync::mpsc::channel();
        let (release, released) = std::sync::mpsc::channel::<()>();
        let thread = std::thread::spawn(move || {
            let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
            runtime.block_on(async {
                let mut connection = sqlx::PgConnection::connect(&url).await.expect("connect");
                let mut transaction = connection.begin().await.expect("begin");
                sqlx::raw_sql(sqlx::AssertSqlSafe(sql)).execute(&mut *transaction).await.expect("held SQL");
                held.send(()).unwrap();
                let _ = released.recv();
                transaction.commit().await.expect("commit");
            });
        });
        is_held.recv().expect("the transaction holds its locks");
        HeldTransaction { release, thread }
    }

    fn release(self) {
        self.release.send(()).unwrap();
        self.thread.join().unwrap();
    }
}

/// Waits until `child` waits for an advisory lock (as `pg_locks` shows); `Err` with its exit
/// status where it finished first. Fails after a minute of neither.
fn until_waiting_for_a_lock(
    catalogue: &TestCatalogue,
    child: &mut std::process::Child,
    what: &str,
) -> Result<(), std::process::ExitStatus> {
    let started = std::time::Instant::now();
    loop {
        if catalogue.count("SELECT count(*) FROM pg_locks WHERE locktype = 'advisory' AND NOT granted") > 0 {
            return Ok(());
        }
        if let Some(status) = child.try_wait().unwrap() {
            return Err(status);
        }
        assert!(started.elapsed() < Duration::from_secs(60), "{what}: neither waited nor finished");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Starts `args` while `held` holds a lock the command needs (the rollup's trip locks, or
/// the stage writers' lock), waits until the command waits for an advisory lock (failing if
/// it finishes first), then releases it; the command must then finish well.
fn waits_for_the_trip_lock(catalogue: &TestCatalogue, held: HeldTransaction, args: &[&str], what: &str) {
    let mut child = (catalogue.command(args).stdout(std::process::Stdio::piped()))
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("drivemeta starts");
    if let Err(status) = until_waiting_for_a_lock(catalogue, &mut child, what) {
        held.release();
        panic!("{what}: finished ({status}) without waiting for the trips' lock");
    }
    held.release();
    let output = child.wait_with_output().unwrap();
    assert_exit(&output, 0);
}

/// PostgreSQL: the refresh never computes a trip while a writer's deltas to it are in
/// flight. Held here by a transaction standing in for each: a refresh waits for a writer
/// sharing the trips' lock, and a writer for a refresh holding it alone.
#[test]
fn postgres_refreshes_and_delta_writers_take_turns_on_a_trip() {
    let Some(catalogue) = demo(Db::Postgres) else { return };
    let lock = |take: &str| {
        format!("SELECT count({take}(hashtext('drivemeta rollup trip'), (trip_pk % 2147483647)::integer)) FROM trips")
    };
    let writer = HeldTransaction::start(&catalogue, &lock("pg_advisory_xact_lock_shared"));
    waits_for_the_trip_lock(&catalogue, writer, &["catalogue", "cells", "--all"], "a refresh");
    assert_stored_cells_exact(&catalogue, "the refresh after the writer");

    let refresh = HeldTransaction::start(&catalogue, &lock("pg_advisory_xact_lock"));
    let config = fixture("demo/drivemeta.toml");
    let run = ["run", "--config", config.to_str().unwrap(), "--stages", "sun"];
    waits_for_the_trip_lock(&catalogue, refresh, &run, "a sun writer");
    assert_stored_cells_exact(&catalogue, "the sun writer after the refresh");
}

/// Starts a `drivemeta` command in the background, its output discarded.
fn start_quietly(catalogue: &TestCatalogue, args: &[&str]) -> std::process::Child {
    (catalogue.command(args).stdout(std::process::Stdio::null()))
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("drivemeta starts")
}

/// PostgreSQL: a refresh stopped (SIGSTOP) while it holds its trips' lock alone holds up the
/// sun writers of those trips for about a lease, not for as long as it is stopped: its
/// transaction is bounded like the writers' own.
#[test]
fn postgres_a_refresh_stopped_inside_its_transaction_frees_the_trips_within_a_lease() {
    let Some(catalogue) = demo(Db::Postgres) else { return };
    let darksky = fixture("demo/weather/darksky");
    let config = catalogue.write(
        "short-lease.toml",
        &format!(
            "[run]\nlease_s = 1.0\n[weather]\nproviders = [\"darksky\"]\ndarksky = {{ path = {:?}, max_distance_km = 10 }}\n",
            darksky.to_str().unwrap()
        ),
    );
    let config = config.to_str().unwrap();
    // The weather stage's writes list its trips, which its run's refresh then takes alone;
    // held here until the refresh waits for them, and stopped there.
    let writer = HeldTransaction::start(
        &catalogue,
        "SELECT count(pg_advisory_xact_lock_shared(hashtext('drivemeta rollup trip'), (trip_pk % 2147483647)::integer)) FROM trips",
    );
    let mut weather = start_quietly(&catalogue, &["run", "--config", config, "--stages", "weather"]);
    let what = "the weather run's refresh";
    if let Err(status) = until_waiting_for_a_lock(&catalogue, &mut weather, what) {
        panic!("{what}: finished ({status}) without waiting for the trips");
    }
    unsafe { libc::kill(weather.id() as i32, libc::SIGSTOP) };
    writer.release();
    // The stopped refresh now holds the trips' lock alone, idle in its transaction; the
    // server ends that transaction after a lease (1 s), and the sun's writers go on.
    let mut sun = start_quietly(&catalogue, &["run", "--config", config, "--stages", "sun"]);
    let started = std::time::Instant::now();
    let finished = loop {
        if let Some(status) = sun.try_wait().unwrap() {
            break Some(status);
        }
        if started.elapsed() > Duration::from_secs(30) {
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    // A stopped process's connections close when it dies, whatever its transaction.
    unsafe { libc::kill(weather.id() as i32, libc::SIGKILL) };
    let _ = weather.wait();
    let Some(status) = finished else {
        let _ = sun.kill();
        panic!("the sun run waited 30 s for a stopped refresh's trips");
    };
    assert!(status.success(), "the sun run failed: {status}");
    assert_cells_exact(&catalogue, "after a stopped refresh");
}

/// PostgreSQL: an edit by hand that moves frames to another trip and hour waits for the sun
/// writers adding deltas, and they for it; the cells are exact after either.
#[test]
fn postgres_frames_edited_by_hand_while_the_sun_writes_keep_exact_cells() {
    let Some(catalogue) = demo(Db::Postgres) else { return };
    let edit = HeldTransaction::start(
        &catalogue,
        "UPDATE frames SET trip_pk = (SELECT max(trip_pk) FROM trips), time_ns = time_ns + 7200000000000
         WHERE frame_id % 3 = 0",
    );
    let config = fixture("demo/drivemeta.toml");
    let run = ["run", "--config", config.to_str().unwrap(), "--stages", "sun"];
    waits_for_the_trip_lock(&catalogue, edit, &run, "a sun writer after an edit of frames");
    assert_stored_cells_exact(&catalogue, "sun after frames were moved");
}
