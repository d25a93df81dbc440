//! The built binary against a real catalogue: ingest, run, status, `labels`, bad input. The
//! tests in `on_both_catalogues!` run on SQLite and on PostgreSQL; the others are about
//! SQLite files (refusing other files, the run lock, old schemas).

use std::process::{Command, Stdio};

use rusqlite::types::Value;

use crate::on_both_catalogues;
use crate::util::{Db, TestCatalogue, assert_exit, fixture, stderr, stdout, synthetic_manifest};

/// The view lists the labels added after it landed at its end (`Column::since`), so that
/// PostgreSQL can replace it under the views analysts built on it.
const LABELS_COLUMNS: [&str; 53] = [
    "frame_id",
    "trip_id",
    "sensor",
    "kind",
    "time_utc",
    "unix_time",
    "lat",
    "lon",
    "alt_m",
    "heading_deg",
    "sun_altitude_deg",
    "sun_azimuth_deg",
    "sun_altitude_refracted_deg",
    "sun_camera_angle_deg",
    "sun_in_fov",
    "precipitation_mm_h",
    "visibility_km",
    "uv_index",
    "temperature_c",
    "humidity_pct",
    "cloud_cover_pct",
    "wind_speed_m_s",
    "weather_source",
    "image_occlusion_pct",
    "construction_pct",
    "image_model",
    "lidar_occlusion_pct",
    "lidar_points",
    "lidar_model",
    "luma_mean",
    "underexposed_pct",
    "overexposed_pct",
    "sharpness",
    "motion_blur",
    "glare_pct",
    "glare_blobs",
    "time_of_day",
    "twilight",
    "precip_type",
    "weather_code",
    "weather_code_table",
    "condition",
    "snowfall_cm_h",
    "snow_depth_cm",
    "road_surface",
    "vehicles",
    "pedestrians",
    "cyclists",
    "traffic_lights",
    "traffic_signs",
    "lidar_gated_pct",
    "lidar_ambiguous_pct",
    "path",
];

fn demo(catalogue: &TestCatalogue) {
    let manifest = fixture("demo/manifest.csv");
    let output = catalogue.run(&["ingest", manifest.to_str().unwrap()]);
    assert_exit(&output, 0);
}

fn ingest_run_and_read_labels(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    demo(&catalogue);
    let config = fixture("demo/drivemeta.toml");
    let output = catalogue.run(&["run", "--stages", "sun", "--config", config.to_str().unwrap()]);
    assert_exit(&output, 0);
    assert!(stdout(&output).contains("sun: 60 frames annotated, 0 failed, 0 left pending"), "{}", stdout(&output));
    // Not a terminal: plain progress lines for cron.
    assert!(stderr(&output).contains("sun: 60/60 frames (100.0%)"), "{}", stderr(&output));

    assert_eq!(catalogue.columns("labels"), LABELS_COLUMNS);

    let rows = catalogue.query(
        "SELECT time_utc, unix_time, kind, sun_altitude_deg, sun_altitude_refracted_deg, sun_camera_angle_deg,
                sun_in_fov, precipitation_mm_h, image_occlusion_pct, lidar_points, heading_deg
         FROM labels ORDER BY frame_id",
    );
    assert_eq!(rows.len(), 60);
    assert_eq!(rows[0][0], Value::Text("2017-06-21T10:00:00.000000000Z".into()));
    assert_eq!(rows[0][1], Value::Real(1_498_039_200.0));
    assert_eq!(rows[1][0], Value::Text("2017-06-21T10:00:00.050000000Z".into()));
    for row in &rows {
        let (Value::Real(altitude), Value::Real(refracted)) = (&row[3], &row[4]) else { panic!("{row:?}") };
        assert!(refracted >= altitude);
        // Later stages' columns stay NULL until they run.
        assert_eq!((&row[7], &row[8], &row[9]), (&Value::Null, &Value::Null, &Value::Null));
        // Camera columns exactly where there is a heading.
        let has_heading = row[10] != Value::Null;
        assert_eq!(row[5] != Value::Null, has_heading, "{row:?}");
        assert_eq!(row[6] != Value::Null, has_heading, "{row:?}");
    }
    // Dawn in Pittsburgh on the solstice: the sun just above the horizon, ahead of a camera
    // looking east-north-east, so inside its field of view.
    assert_eq!(rows[0][2], Value::Text("image".into()));
    assert_eq!(rows[0][6], Value::Integer(1));
    assert_eq!(rows[1][2], Value::Text("lidar".into()));
    // Each row leads back to its file: the path as the manifest gave it (relative paths made
    // absolute against the manifest's folder at ingest), the same as `frames` holds.
    let paths = catalogue.query("SELECT l.path, f.path FROM labels l JOIN frames f USING (frame_id) ORDER BY frame_id");
    assert!(paths.iter().all(|row| row[0] == row[1]), "{paths:?}");
    let Value::Text(first) = &paths[0][0] else { panic!("{:?}", paths[0]) };
    assert!(std::path::Path::new(first).is_absolute() && std::path::Path::new(first).is_file(), "{first}");
}

fn reingest_adds_nothing_and_backfills_add_only_new_trips(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    demo(&catalogue);
    let manifest = fixture("demo/manifest.csv");
    let again = catalogue.run(&["ingest", manifest.to_str().unwrap()]);
    assert_exit(&again, 0);
    assert!(
        stdout(&again).contains("60 rows: 0 new frames, 60 already in the catalogue, 0 rejected"),
        "{}",
        stdout(&again)
    );
    assert_eq!(catalogue.count("SELECT count(*) FROM frames"), 60);
    // Nothing added, nothing recomputed (nor said).
    assert!(!stderr(&again).contains("recomputed"), "{}", stderr(&again));

    let backfill = fixture("demo/backfill.jsonl");
    let output = catalogue.run(&["ingest", manifest.to_str().unwrap(), backfill.to_str().unwrap()]);
    assert_exit(&output, 0);
    assert!(stdout(&output).contains("10 rows: 10 new frames"), "{}", stdout(&output));
    assert_eq!(catalogue.count("SELECT count(*) FROM frames"), 70);
    assert_eq!(catalogue.count("SELECT count(*) FROM trips"), 3);
    // RFC 3339 input lands on the same UTC nanoseconds.
    assert_eq!(
        catalogue.count("SELECT time_ns FROM frames WHERE path LIKE '%000003.night.webp'"),
        1_487_112_003_000_000_000
    );
}

fn bad_rows_are_rejected_with_line_and_reason(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    let manifest = catalogue.write(
        "bad.csv",
        "trip_id,sensor,time,lat,lon,heading_deg,kind\n\
         t1,cam,2017-01-01T00:00:00Z,40.4,-79.9,10,image\n\
         ,cam,2017-01-01T00:00:01Z,40.4,-79.9,10,image\n\
         t1,cam,yesterday,40.4,-79.9,10,image\n\
         t1,cam,2017-01-01T00:00:03Z,NaN,-79.9,10,image\n\
         t1,cam,2017-01-01T00:00:04Z,40.4,200,10,image\n\
         t1,cam,2017-01-01T00:00:05Z,40.4,-79.9,10,radar\n\
         t1,cam,2017-01-01T00:00:00Z,40.5,-79.9,10,image\n\
         t1,cam,2017-01-01T00:00:00Z,40.4,-79.9,10,image\n\
         t1,cam,2017-01-01T00:00:06Z,40.4\n\
         t1,cam,2017-01-01T00:00:07Z,40.4,-79.9,,\n",
    );
    let output = catalogue.run(&["ingest", manifest.to_str().unwrap()]);
    assert_exit(&output, 2);
    let out = stdout(&output);
    let file = manifest.display().to_string();
    for expected in [
        format!("{file}:3: missing required column 'trip_id'"),
        format!("{file}:4: unparsable time 'yesterday'"),
        format!("{file}:5: lat is NaN"),
        format!("{file}:6: lon 200 is out of range [-180, 180]"),
        format!("{file}:7: unknown kind 'radar' (expected image, lidar or other)"),
        format!("{file}:8: duplicate of frame 1 (same trip_id, sensor and time) with different lat"),
        format!("{file}:10: row has 4 fields but the header has 7"),
    ] {
        assert!(out.contains(&expected), "missing {expected:?} in:\n{out}");
    }
    // Line 9 repeats line 2 exactly: not an error, just nothing new.
    assert!(out.contains("10 rows: 2 new frames, 1 already in the catalogue, 7 rejected"), "{out}");
    assert_eq!(catalogue.count("SELECT count(*) FROM frames"), 2);
    assert_eq!(catalogue.count("SELECT count(*) FROM rejected_rows"), 7);
    assert_eq!(catalogue.count("SELECT failed FROM runs WHERE command = 'ingest'"), 7);
}

fn a_row_contradicting_the_catalogue_is_rejected(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    demo(&catalogue);
    let changed = catalogue.write(
        "changed.jsonl",
        "{\"trip_id\":\"2017-06-21-dawn-0f3a\",\"sensor\":\"hdl64e_12_middle_front_roof\",\"time\":1498039200.05,\
          \"lat\":40.4406,\"lon\":-79.9959,\"alt_m\":999,\"path\":\"elsewhere.pcd\"}\n",
    );
    let output = catalogue.run(&["ingest", changed.to_str().unwrap()]);
    assert_exit(&output, 2);
    assert!(
        stdout(&output).contains(":1: duplicate of frame 2 (same trip_id, sensor and time) with different alt_m, path"),
        "{}",
        stdout(&output)
    );
    assert_eq!(catalogue.count("SELECT count(*) FROM frames WHERE alt_m = 999"), 0);
}

fn strict_ingests_nothing_when_a_row_is_bad(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    let manifest = catalogue
        .write("m.csv", "trip_id,sensor,time,lat,lon\nt1,cam,1.5,40,-80\nt1,cam,2.5,95,-80\nt1,cam,3.5,40,-80\n");
    let output = catalogue.run(&["ingest", "--strict", manifest.to_str().unwrap()]);
    assert_exit(&output, 2);
    assert!(stdout(&output).contains("nothing was ingested"), "{}", stdout(&output));
    assert!(stdout(&output).contains(":3: lat 95 is out of range [-90, 90]"), "{}", stdout(&output));
    assert_eq!(catalogue.count("SELECT count(*) FROM frames"), 0);
    assert_eq!(catalogue.count("SELECT count(*) FROM trips"), 0);
    assert_eq!(catalogue.count("SELECT count(*) FROM rejected_rows"), 1);
    // Without --strict the good rows go in.
    let output = catalogue.run(&["ingest", manifest.to_str().unwrap()]);
    assert_exit(&output, 2);
    assert_eq!(catalogue.count("SELECT count(*) FROM frames"), 2);
}

fn gps_time_base_and_missing_header_columns(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    let manifest = catalogue.write("gps.csv", "trip_id,sensor,time,lat,lon,extra\nt,lidar,1167264018.25,40,-80,x\n");
    let output = catalogue.run(&["ingest", "--time-base", "gps", manifest.to_str().unwrap()]);
    assert_exit(&output, 0);
    assert!(stderr(&output).contains("ignoring column(s) not in the manifest format: extra"), "{}", stderr(&output));
    let rows = catalogue.query("SELECT time_utc FROM labels");
    assert_eq!(rows[0][0], Value::Text("2017-01-01T00:00:00.250000000Z".into()));

    let no_lat = catalogue.write("nolat.csv", "trip_id,sensor,time,latitude,lon\nt,cam,1,40,-80\n");
    let output = catalogue.run(&["ingest", no_lat.to_str().unwrap()]);
    assert_exit(&output, 1);
    assert!(stdout(&output).contains("the header has no 'lat' column"), "{}", stdout(&output));
    // Said once: in the summary, not again as a log line.
    assert!(!stderr(&output).contains("the header has no 'lat' column"), "{}", stderr(&output));
}

#[test]
fn refuses_files_that_are_not_catalogues_and_changes_nothing() {
    let catalogue = TestCatalogue::new();
    let text = b"trip_id,sensor\nthis is a manifest, not a catalogue\n".repeat(10);
    std::fs::write(&catalogue.path, &text).unwrap();
    let output = catalogue.run(&["status"]);
    assert_exit(&output, 1);
    assert!(stderr(&output).contains("is not a SQLite file; drivemeta left it untouched"), "{}", stderr(&output));
    assert_eq!(std::fs::read(&catalogue.path).unwrap(), text);

    let other = TestCatalogue::new();
    {
        let connection = other.connection();
        connection
            .execute_batch("CREATE TABLE photos (id INTEGER PRIMARY KEY); INSERT INTO photos VALUES (1);")
            .unwrap();
    }
    let before = std::fs::read(&other.path).unwrap();
    let output = other.run(&["ingest", fixture("demo/manifest.csv").to_str().unwrap()]);
    assert_exit(&output, 1);
    assert!(
        stderr(&output).contains("is a SQLite database but not a drivemeta catalogue (tables: photos)"),
        "{}",
        stderr(&output)
    );
    assert_eq!(std::fs::read(&other.path).unwrap(), before);
}

fn refuses_a_catalogue_from_a_newer_version(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    demo(&catalogue);
    catalogue.execute(if catalogue.is_postgres() {
        "INSERT INTO _sqlx_migrations (version, description, success, checksum, execution_time)
         VALUES (9999, 'from the future', true, '\\x00', 0)"
    } else {
        "INSERT INTO _sqlx_migrations (version, description, success, checksum, execution_time)
         VALUES (9999, 'from the future', 1, x'00', 0)"
    });
    let frames_before = catalogue.count("SELECT count(*) FROM frames");
    let output = catalogue.run(&["run"]);
    assert_exit(&output, 1);
    assert!(stderr(&output).contains("was migrated by a newer drivemeta (schema version 9999"), "{}", stderr(&output));
    assert!(stderr(&output).contains("Upgrade drivemeta"));
    assert_eq!(catalogue.count("SELECT count(*) FROM sun"), 0);
    assert_eq!(catalogue.count("SELECT count(*) FROM frames"), frames_before);
}

#[test]
fn a_second_run_is_refused_while_one_holds_the_catalogue() {
    let catalogue = TestCatalogue::new();
    demo(&catalogue);
    let lock = drivemeta::catalogue::RunLock::acquire(&catalogue.path, false).unwrap();
    let output = catalogue.run(&["run"]);
    assert_exit(&output, 1);
    assert!(stderr(&output).contains("another `drivemeta run` is working on"), "{}", stderr(&output));
    assert!(stderr(&output).contains(&format!("pid {}", std::process::id())), "{}", stderr(&output));
    assert_eq!(catalogue.count("SELECT count(*) FROM sun"), 0);
    let status = catalogue.run(&["status"]);
    assert!(stdout(&status).contains("a run is working now"), "{}", stdout(&status));

    // --wait queues behind the holder instead.
    let mut waiting = catalogue
        .command(&["run", "--wait"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(700));
    assert!(waiting.try_wait().unwrap().is_none(), "the waiting run should still be waiting");
    drop(lock);
    assert!(waiting.wait().unwrap().success());
    assert_eq!(catalogue.count("SELECT count(*) FROM sun"), 60);
}

#[test]
fn processes_creating_one_catalogue_at_once_all_succeed() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = fixture("demo/manifest.csv");
    for round in 0..6 {
        let path = dir.path().join(format!("new-{round}.sqlite"));
        let children: Vec<std::process::Child> = (0..3)
            .map(|_| {
                let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_drivemeta"));
                command.arg("--catalogue").arg(&path).args(["--progress", "none"]);
                // Three ingests of one manifest: each may be the one that creates it.
                command.arg("ingest").arg(&manifest);
                command.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::piped()).spawn().unwrap()
            })
            .collect();
        for child in children {
            let output = child.wait_with_output().unwrap();
            assert!(output.status.success(), "round {round}: {}", String::from_utf8_lossy(&output.stderr));
        }
        let catalogue = rusqlite::Connection::open(&path).unwrap();
        let frames: i64 = catalogue.query_row("SELECT count(*) FROM frames", [], |r| r.get(0)).unwrap();
        assert_eq!(frames, 60);
    }
}

#[test]
fn a_catalogue_in_a_missing_folder_names_the_folder() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("no/such/folder/catalogue.sqlite");
    let output = std::process::Command::new(env!("CARGO_BIN_EXE_drivemeta"))
        .arg("--catalogue")
        .arg(&path)
        .arg("ingest")
        .arg(fixture("demo/manifest.csv"))
        .output()
        .unwrap();
    assert_exit(&output, 1);
    assert!(
        stderr(&output).contains(&format!("the folder {} does not exist", path.parent().unwrap().display())),
        "{}",
        stderr(&output)
    );
    assert!(stderr(&output).contains("mkdir -p"), "{}", stderr(&output));
}

#[test]
fn the_run_lock_holds_through_a_symlink_and_another_spelling() {
    let catalogue = TestCatalogue::new();
    demo(&catalogue);
    let link = catalogue.dir.path().join("link.sqlite");
    std::os::unix::fs::symlink(&catalogue.path, &link).unwrap();
    let _lock = drivemeta::catalogue::RunLock::acquire(&catalogue.path, false).unwrap();
    let dotted = catalogue.dir.path().join(".").join(catalogue.path.file_name().unwrap());
    for other in [link, dotted] {
        let output = std::process::Command::new(env!("CARGO_BIN_EXE_drivemeta"))
            .arg("--catalogue")
            .arg(&other)
            .args(["--progress", "none", "run"])
            .output()
            .unwrap();
        assert_exit(&output, 1);
        assert!(stderr(&output).contains("another `drivemeta run` is working on"), "{}", stderr(&output));
        let status = std::process::Command::new(env!("CARGO_BIN_EXE_drivemeta"))
            .arg("--catalogue")
            .arg(&other)
            .arg("status")
            .output()
            .unwrap();
        assert!(stdout(&status).contains("a run is working now"), "{}", stdout(&status));
    }
    assert_eq!(catalogue.count("SELECT count(*) FROM sun"), 0);
}

fn a_configuration_change_outdates_rows_and_run_recomputes_them(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    demo(&catalogue);
    assert_exit(&catalogue.run(&["run"]), 0);
    let before = catalogue.query("SELECT frame_id, altitude_deg, altitude_refracted_deg FROM sun ORDER BY frame_id");

    let thin_air = catalogue.write("thin.toml", "[sun]\npressure_hpa = 700.0\ntemperature_c = -20.0\n");
    let status = catalogue.run(&["status", "--json", "--config", thin_air.to_str().unwrap()]);
    assert_exit(&status, 0);
    let json: serde_json::Value = serde_json::from_str(&stdout(&status)).unwrap();
    let sun = &json["stages"][0];
    assert_eq!(
        (sun["stage"].as_str(), sun["outdated"].as_u64(), sun["pending"].as_u64()),
        (Some("sun"), Some(60), Some(60))
    );

    let output = catalogue.run(&["run", "--config", thin_air.to_str().unwrap()]);
    assert_exit(&output, 0);
    assert!(stdout(&output).contains("sun: 60 frames annotated"), "{}", stdout(&output));
    let after = catalogue.query("SELECT frame_id, altitude_deg, altitude_refracted_deg FROM sun ORDER BY frame_id");
    for (old, new) in before.iter().zip(&after) {
        assert_eq!(old[1], new[1], "geometric altitude does not depend on the atmosphere");
    }
    assert!(before.iter().zip(&after).any(|(old, new)| old[2] != new[2]), "refraction changed");
    assert_eq!(catalogue.count("SELECT count(DISTINCT config_id) FROM sun"), 1);
    // Nothing left to do.
    let again = catalogue.run(&["run", "--config", thin_air.to_str().unwrap()]);
    assert!(stdout(&again).contains("sun: 0 frames annotated"), "{}", stdout(&again));
}

fn trip_filter_and_unknown_trips(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    demo(&catalogue);
    let output = catalogue.run(&["run", "--trip", "2017-12-05-noon-7c21"]);
    assert_exit(&output, 0);
    assert_eq!(catalogue.count("SELECT count(*) FROM labels WHERE sun_altitude_deg IS NOT NULL"), 30);
    assert_eq!(
        catalogue.count(
            "SELECT count(*) FROM labels WHERE sun_altitude_deg IS NOT NULL AND trip_id <> '2017-12-05-noon-7c21'"
        ),
        0
    );
    let output = catalogue.run(&["run", "--trip", "no-such-trip"]);
    assert_exit(&output, 64);
    assert!(stderr(&output).contains("trip(s) not in the catalogue: no-such-trip"), "{}", stderr(&output));
    let output = catalogue.run(&["run", "--stages", "sun,moon"]);
    assert_exit(&output, 64);
    assert!(stderr(&output).contains("unknown stage 'moon'; known stages: sun, weather"), "{}", stderr(&output));
}

fn failed_frames_are_recorded_reported_and_retried_on_request(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    demo(&catalogue);
    // A frame without a position, as a dataset adapter may register one.
    catalogue.execute("UPDATE frames SET lat = NULL, lon = NULL WHERE frame_id = 5");
    let output = catalogue.run(&["run"]);
    assert_exit(&output, 2);
    assert!(stdout(&output).contains("sun: 59 frames annotated, 1 failed, 0 left pending"), "{}", stdout(&output));
    // For good (not retryable): `status` counts it as failed, and --retry-failed is the way back.
    assert!(
        stdout(&output).contains("1 failed for good (status: failed): retry them with drivemeta run --retry-failed"),
        "{}",
        stdout(&output)
    );
    let failure = catalogue.query("SELECT frame_id, stage, attempts, retryable, last_error FROM failures");
    assert_eq!(
        failure,
        vec![vec![
            Value::Integer(5),
            Value::Text("sun".into()),
            Value::Integer(1),
            Value::Integer(0),
            Value::Text("frame has no position (lat/lon)".into())
        ]]
    );
    let status = catalogue.run(&["status"]);
    assert!(stdout(&status).contains("1 x frame has no position (lat/lon)"), "{}", stdout(&status));

    // A permanent failure is not retried by a plain run...
    let output = catalogue.run(&["run"]);
    assert_exit(&output, 0);
    assert!(stdout(&output).contains("sun: 0 frames annotated, 0 failed"), "{}", stdout(&output));
    // ...but is with --retry-failed, counting the attempt.
    let output = catalogue.run(&["run", "--retry-failed"]);
    assert_exit(&output, 2);
    assert_eq!(catalogue.count("SELECT attempts FROM failures WHERE frame_id = 5"), 2);
    // Fixed input: the retry succeeds and the failure row goes away.
    catalogue.execute("UPDATE frames SET lat = 40.44, lon = -79.99 WHERE frame_id = 5");
    let output = catalogue.run(&["run", "--retry-failed"]);
    assert_exit(&output, 0);
    assert_eq!(catalogue.count("SELECT count(*) FROM failures"), 0);
    assert_eq!(catalogue.count("SELECT count(*) FROM sun"), 60);
}

fn ctrl_c_commits_what_is_in_flight_and_exits_130(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    let manifest = catalogue.write("big.csv", &synthetic_manifest(60_000, 4));
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    let child = catalogue
        .command(&["run", "--batch-size", "500", "--workers", "1"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Wait for the run to have committed something, then interrupt it.
    let started = std::time::Instant::now();
    while catalogue.count("SELECT count(*) FROM sun") == 0 {
        assert!(started.elapsed().as_secs() < 60, "run never committed");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let kill = std::process::Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    assert!(kill.success());
    let output = child.wait_with_output().unwrap();
    assert_exit(&output, 130);
    assert!(stdout(&output).contains("interrupted: committed work is kept"), "{}", stdout(&output));
    let done = catalogue.count("SELECT count(*) FROM sun");
    assert!(done > 0 && done < 60_000, "{done}");
    assert_eq!(done % 500, 0, "whole batches only");
    let status = catalogue.query("SELECT status, processed FROM runs WHERE command = 'run'");
    assert_eq!(status, vec![vec![Value::Text("interrupted".into()), Value::Integer(done)]]);
    // Running again finishes the rest.
    assert_exit(&catalogue.run(&["run"]), 0);
    assert_eq!(catalogue.count("SELECT count(*) FROM sun"), 60_000);
}

fn two_runs_started_together_never_do_the_same_work(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    let manifest = catalogue.write("big.csv", &synthetic_manifest(30_000, 3));
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    let spawn = || {
        catalogue
            .command(&["run", "--batch-size", "1000"])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (first, second) = (spawn(), spawn());
    let outputs = [first.wait_with_output().unwrap(), second.wait_with_output().unwrap()];
    let codes: Vec<Option<i32>> = outputs.iter().map(|o| o.status.code()).collect();
    // SQLite: either the second was refused while the first worked, or one finished before
    // the other began (which then found nothing to do). PostgreSQL: both work, sharing the
    // frames. Never the same frame twice.
    for output in &outputs {
        match output.status.code() {
            Some(0) => {}
            Some(1) if !catalogue.is_postgres() => {
                assert!(stderr(output).contains("another `drivemeta run` is working on"), "{}", stderr(output))
            }
            other => panic!("unexpected exit {other:?}: {}", stderr(output)),
        }
    }
    if catalogue.is_postgres() {
        assert_eq!(codes, [Some(0), Some(0)]);
    }
    assert!(codes.contains(&Some(0)), "{codes:?}");
    let annotated: i64 = outputs
        .iter()
        .filter_map(|o| {
            let text = stdout(o);
            let rest = text.split("sun: ").nth(1)?;
            rest.split(' ').next()?.parse::<i64>().ok()
        })
        .sum();
    assert_eq!(annotated, 30_000, "frames annotated by the two runs together");
    assert_eq!(catalogue.count("SELECT count(*) FROM sun"), 30_000);
    assert_eq!(catalogue.count("SELECT sum(processed) FROM runs WHERE command = 'run'"), 30_000);
}

#[test]
fn a_schema_1_catalogue_is_migrated_when_asked_and_keeps_its_data() {
    use sha2::Digest;
    let catalogue = TestCatalogue::new();
    // A catalogue as the first release left it: migration 1 applied, recorded as sqlx does.
    let first = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/migrations/0001_catalogue.sql")).unwrap();
    {
        let connection = catalogue.connection();
        connection.pragma_update(None, "application_id", drivemeta::catalogue::APPLICATION_ID).unwrap();
        connection.execute_batch(&first).unwrap();
        connection
            .execute_batch(
                "CREATE TABLE _sqlx_migrations (version BIGINT PRIMARY KEY, description TEXT NOT NULL,
                 installed_on TIMESTAMP NOT NULL DEFAULT CURRENT_TIMESTAMP, success BOOLEAN NOT NULL,
                 checksum BLOB NOT NULL, execution_time BIGINT NOT NULL);",
            )
            .unwrap();
        connection
            .execute(
                "INSERT INTO _sqlx_migrations (version, description, success, checksum, execution_time) VALUES (1, 'catalogue', 1, ?, 0)",
                [sha2::Sha384::digest(first.as_bytes()).to_vec()],
            )
            .unwrap();
        connection
            .execute_batch(
                "INSERT INTO trips (trip_id, ingested_at) VALUES ('old-trip', '2026-01-01T00:00:00Z');
                 INSERT INTO sensors (name) VALUES ('cam');
                 INSERT INTO frames (trip_pk, sensor_pk, time_ns, lat, lon, kind) VALUES (1, 1, 1490000000000000000, 40.4, -80.0, 'image');",
            )
            .unwrap();
    }
    // The commands that only read never migrate: they say how to.
    let refused = catalogue.run(&["status", "--json"]);
    assert_exit(&refused, 1);
    let text = crate::util::stderr(&refused);
    assert!(text.contains("is at schema version 1") && text.contains("catalogue migrate"), "{text}");
    let migrated = catalogue.run(&["catalogue", "migrate"]);
    assert_exit(&migrated, 0);
    assert!(stdout(&migrated).contains("schema version 13, up to date"), "{}", stdout(&migrated));
    let output = catalogue.run(&["status", "--json"]);
    assert_exit(&output, 0);
    let json: serde_json::Value = serde_json::from_str(&stdout(&output)).unwrap();
    assert_eq!(json["schema_version"], 13);
    assert_eq!(json["frames"], 1);
    assert_exit(&catalogue.run(&["run"]), 0);
    let rows = catalogue.query("SELECT trip_id, sun_altitude_deg IS NOT NULL, image_occlusion_pct FROM labels");
    assert_eq!(rows, vec![vec![Value::Text("old-trip".into()), Value::Integer(1), Value::Null]]);
}

/// One rule for every command: a command line that asks for what cannot be (an unknown flag
/// or value, a trip, stage or column the catalogue or the code does not have, a stage named
/// that its configuration cannot set up, an invalid filter) exits 64 with one line saying
/// why, and does nothing: no run recorded, no file written.
fn a_bad_command_line_exits_64_everywhere(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    demo(&catalogue);
    let runs = catalogue.count("SELECT count(*) FROM runs");
    let out = catalogue.dir.path().join("out.csv");
    let out = out.to_str().unwrap();
    let report = catalogue.dir.path().join("report.html");
    let report = report.to_str().unwrap();
    let no_lidar_model = catalogue.write("lidar.toml", "[lidar]\nmethod = \"range-model\"\n");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["run", "--stages", "suun"], "unknown stage 'suun'; known stages: sun, weather, image, lidar, quality"),
        (vec!["run", "--trip", "nope"], "trip(s) not in the catalogue: nope"),
        (vec!["run", "--stages", "weather"], "the weather stage is not configured: add [weather] providers"),
        (vec!["run", "--stages", "sun,image"], "the image stage is not configured: it has no model"),
        (
            vec!["run", "--stages", "lidar", "--config", no_lidar_model.to_str().unwrap()],
            "the lidar stage is not configured: it has no model",
        ),
        (vec!["run", "--workers", "many"], "invalid value 'many' for '--workers <WORKERS>'"),
        (vec!["run", "--workers", "0"], "--workers must be at least 1"),
        (vec!["status", "--colour"], "unexpected argument '--colour'"),
        (vec!["export", "--format", "csv", "--out", out, "--columns", "nope"], "unknown column(s) nope"),
        (vec!["export", "--format", "csv", "--out", out, "--where", "((("], "invalid --where expression"),
        (vec!["export", "--format", "xlsx", "--out", out], "invalid value 'xlsx' for '--format"),
        (vec!["report", "--out", report, "--trip", "nope"], "trip(s) not in the catalogue: nope"),
        (vec!["ingest", "--from", "nuscenes", "x"], "invalid value 'nuscenes' for '--from"),
        (vec!["calibration", "add", "--lidar", "velodyne"], "required arguments were not provided"),
        (vec!["run", "--progress", "loud"], "invalid value 'loud' for '--progress"),
    ];
    for (args, says) in cases {
        let output = catalogue.run(&args);
        assert_exit(&output, 64);
        let said = stderr(&output);
        assert!(said.contains(says), "{args:?}: {said}");
        // Said once (clap adds its usage lines; drivemeta's own errors are one line).
        assert_eq!(said.matches(says).count(), 1, "{args:?}: {said}");
        assert!(stdout(&output).is_empty(), "{args:?}: nothing on stdout: {}", stdout(&output));
    }
    assert_eq!(catalogue.count("SELECT count(*) FROM runs"), runs, "no command recorded a run");
    assert!(!std::path::Path::new(out).exists() && !std::path::Path::new(report).exists(), "no file written");
}

/// `status` tells apart what a run would do (pending) from what nothing would run: a stage
/// its configuration cannot set up (not configured, with the key that would) and one a plain
/// `run` leaves out (not asked for); frames of kinds a stage never annotates are neither.
fn status_tells_not_configured_and_not_asked_for_from_pending(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    demo(&catalogue);
    let images = catalogue.count("SELECT count(*) FROM frames WHERE kind = 'image'") as u64;
    let sweeps = catalogue.count("SELECT count(*) FROM frames WHERE kind = 'lidar'") as u64;
    assert!(images > 0 && sweeps > 0 && images + sweeps == 60);
    let status = |args: &[&str]| -> Vec<serde_json::Value> {
        let output = catalogue.run(&[&["status", "--json"], args].concat());
        assert_exit(&output, 0);
        let json: serde_json::Value = serde_json::from_str(&stdout(&output)).unwrap();
        json["stages"].as_array().unwrap().clone()
    };
    let stage = |stages: &[serde_json::Value], name: &str| -> serde_json::Value {
        stages.iter().find(|s| s["stage"] == name).unwrap().clone()
    };
    let stages = status(&[]);
    let sun = stage(&stages, "sun");
    assert_eq!((sun["readiness"].as_str(), sun["pending"].as_u64()), (Some("ready"), Some(60)), "{sun}");
    assert!(sun.get("setup").is_none() && sun["other_kinds"] == 0, "{sun}");
    for (name, readiness, says, applicable, other_kinds) in [
        ("weather", "not_configured", "[weather] providers = [\"open-meteo\"]", 60, 0),
        ("image", "not_configured", "drivemeta model add FILE --card CARD", images, sweeps),
        ("lidar", "not_configured", "[lidar] file = \"MODEL.onnx\"", sweeps, images),
        ("quality", "not_requested", "drivemeta run --stages sun,quality", images, sweeps),
    ] {
        let s = stage(&stages, name);
        assert_eq!(s["readiness"], readiness, "{s}");
        assert!(s["setup"].as_str().unwrap().contains(says), "{s}");
        assert_eq!(
            (s["applicable"].as_u64(), s["pending"].as_u64(), s["idle"].as_u64(), s["other_kinds"].as_u64()),
            (Some(applicable), Some(0), Some(applicable), Some(other_kinds)),
            "{s}"
        );
    }
    let table = stdout(&catalogue.run(&["status"]));
    assert!(table.contains("weather: not configured (60 frames idle): add [weather] providers"), "{table}");
    assert!(table.contains(&format!("quality: not asked for ({images} frames idle)")), "{table}");
    assert!(table.lines().any(|l| l.starts_with("image") && l.contains("not configured")), "{table}");

    // The demo's configuration sets up every stage but quality, which its [run] stages leaves out.
    let config = fixture("demo/drivemeta.toml");
    let stages = status(&["--config", config.to_str().unwrap()]);
    for (name, pending) in [("weather", 60), ("image", images), ("lidar", sweeps)] {
        let s = stage(&stages, name);
        assert_eq!(
            (s["readiness"].as_str(), s["pending"].as_u64(), s["idle"].as_u64()),
            (Some("ready"), Some(pending), Some(0)),
            "{s}"
        );
    }
    assert_eq!(stage(&stages, "quality")["readiness"], "not_requested");

    // Once a run asked for it, the quality stage is judged by that run (no --config needed).
    assert_exit(&catalogue.run(&["run", "--stages", "sun,quality"]), 0);
    let stages = status(&[]);
    let quality = stage(&stages, "quality");
    assert_eq!(
        (quality["readiness"].as_str(), quality["done"].as_u64(), quality["pending"].as_u64()),
        (Some("ready"), Some(images), Some(0)),
        "{quality}"
    );
    assert_eq!(stage(&stages, "weather")["readiness"], "not_configured");
    // A stage a run has set up is judged by that run's configuration: not "not configured"
    // because this status has no --config.
    assert_exit(&catalogue.run(&["run", "--stages", "weather", "--config", config.to_str().unwrap()]), 0);
    let weather = stage(&status(&[]), "weather");
    assert_eq!((weather["readiness"].as_str(), weather["done"].as_u64()), (Some("ready"), Some(60)), "{weather}");
}

on_both_catalogues!(
    a_bad_command_line_exits_64_everywhere,
    status_tells_not_configured_and_not_asked_for_from_pending,
    output_into_a_closed_pipe_ends_quietly,
    ingest_run_and_read_labels,
    reingest_adds_nothing_and_backfills_add_only_new_trips,
    bad_rows_are_rejected_with_line_and_reason,
    a_row_contradicting_the_catalogue_is_rejected,
    strict_ingests_nothing_when_a_row_is_bad,
    gps_time_base_and_missing_header_columns,
    refuses_a_catalogue_from_a_newer_version,
    a_configuration_change_outdates_rows_and_run_recomputes_them,
    trip_filter_and_unknown_trips,
    failed_frames_are_recorded_reported_and_retried_on_request,
    ctrl_c_commits_what_is_in_flight_and_exits_130,
    two_runs_started_together_never_do_the_same_work,
    status_shows_dead_ingests_abandoned_and_writers_mark_them,
);

/// Ingests recorded `running` whose process is gone are marked by `status`: on this host by
/// their pid; on PostgreSQL, one of another host by 30 minutes without a batch recorded.
fn status_shows_dead_ingests_abandoned_and_writers_mark_them(db: crate::util::Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    let manifest = catalogue.write("m.csv", &crate::util::synthetic_manifest(10, 1));
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    let mut gone = std::process::Command::new("true").spawn().unwrap();
    gone.wait().unwrap();
    let (dead, alive) = (gone.id(), std::process::id());
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap().trim().to_string();
    if catalogue.is_postgres() {
        for (pid, host, age_s) in
            [(dead, host.as_str(), 0), (alive, "elsewhere", 7200), (alive, "elsewhere", 5), (alive, host.as_str(), 0)]
        {
            catalogue.execute(&format!(
                "INSERT INTO runs (command, status, started_at, drivemeta_version, pid, config, host, heartbeat_at)
                 VALUES ('ingest', 'running', '2026-12-15T00:00:00Z', 'test', {pid}, '{{}}', '{host}', now() - make_interval(secs => {age_s}))"
            ));
        }
    } else {
        for pid in [dead, alive] {
            catalogue.execute(&format!(
                "INSERT INTO runs (command, status, started_at, drivemeta_version, pid, config)
                 VALUES ('ingest', 'running', '2026-12-15T00:00:00Z', 'test', {pid}, '{{}}')"
            ));
        }
    }
    let expected: &[&str] = if catalogue.is_postgres() {
        &["abandoned", "abandoned", "running", "running"]
    } else {
        &["abandoned", "running"]
    };
    // status only reads: it shows the dead ones as abandoned and leaves the rows as they are.
    let output = catalogue.run(&["status", "--json"]);
    assert_exit(&output, 0);
    let json: serde_json::Value = serde_json::from_str(&stdout(&output)).unwrap();
    let mut shown: Vec<(i64, String)> = json["recent_runs"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|run| run["drivemeta_version"] == "test")
        .map(|run| (run["run_id"].as_i64().unwrap(), run["status"].as_str().unwrap().to_string()))
        .collect();
    shown.sort();
    assert_eq!(shown.iter().map(|(_, s)| s.as_str()).collect::<Vec<_>>(), expected);
    assert_eq!(catalogue.count("SELECT count(*) FROM runs WHERE status = 'abandoned'"), 0);
    // The next command that writes marks them.
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    let statuses: Vec<String> = catalogue
        .query("SELECT status FROM runs WHERE drivemeta_version = 'test' ORDER BY run_id")
        .into_iter()
        .map(|row| match &row[0] {
            rusqlite::types::Value::Text(t) => t.clone(),
            other => panic!("{other:?}"),
        })
        .collect();
    assert_eq!(statuses, expected);
}

#[test]
fn an_ingest_killed_midway_is_marked_abandoned_by_the_next_command() {
    let catalogue = TestCatalogue::new();
    let manifest = catalogue.write("big.csv", &crate::util::synthetic_manifest(400_000, 4));
    let mut killed = false;
    for delay_ms in [400, 800, 1600] {
        let ingest = catalogue.command(&["ingest", manifest.to_str().unwrap(), "--batch-size", "1000"]);
        if crate::util::kill_after(ingest, std::time::Duration::from_millis(delay_ms))
            && catalogue.count("SELECT count(*) FROM runs WHERE command = 'ingest' AND status = 'running'") == 1
        {
            killed = true;
            break;
        }
    }
    assert!(killed, "no ingest was caught running");
    // The next ingest (or run, or status) marks the dead one.
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    assert_eq!(catalogue.count("SELECT count(*) FROM runs WHERE command = 'ingest' AND status = 'running'"), 0);
    assert!(catalogue.count("SELECT count(*) FROM runs WHERE command = 'ingest' AND status = 'abandoned'") >= 1);
    assert_eq!(catalogue.count("SELECT count(*) FROM frames"), 400_000);
}

#[test]
fn sigterm_while_a_model_loads_exits_130_and_touches_nothing() {
    let (Some(model), Some(image)) = (
        crate::util::shared("models/ssd_mobilenet_v2_coco.onnx"),
        crate::util::shared("datasets/kitti/object/training/image_2/000000.png"),
    ) else {
        return;
    };
    if !crate::image::runtime_available() {
        return;
    }
    let catalogue = TestCatalogue::new();
    let manifest = catalogue
        .write("m.csv", &format!("trip_id,sensor,time,lat,lon,path\nk,cam,1500000000,40,-80,{}\n", image.display()));
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    let card = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("cards/ssd_mobilenet_v2_coco.toml");
    assert_exit(&catalogue.run(&["model", "add", model.to_str().unwrap(), "--card", card.to_str().unwrap()]), 0);
    let child = catalogue
        .command(&["run", "--stages", "image"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // The SSD's 70 MB are hashed and two sessions built: seconds in a test build.
    std::thread::sleep(std::time::Duration::from_millis(1500));
    // SAFETY: our child's pid.
    assert_eq!(unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) }, 0);
    let output = child.wait_with_output().unwrap();
    assert_exit(&output, 130);
    assert!(stdout(&output).contains("interrupted while the image stage was starting"), "{}", stdout(&output));
    assert_eq!(catalogue.count("SELECT count(*) FROM runs WHERE status = 'running'"), 0);
    assert_eq!(catalogue.count("SELECT count(*) FROM image"), 0);
}

#[test]
fn usage_errors_exit_64_help_exits_0() {
    let catalogue = TestCatalogue::new();
    for args in [&["run", "--no-such-flag"][..], &["run", "--batch-size", "many"], &["frobnicate"]] {
        let output = catalogue.run(args);
        assert_exit(&output, 64);
        assert!(stderr(&output).starts_with("error:"), "{}", stderr(&output));
    }
    let help = catalogue.run(&["run", "--help"]);
    assert_exit(&help, 0);
    assert!(stdout(&help).contains("--batch-size"), "{}", stdout(&help));
    assert_exit(&catalogue.run(&["--version"]), 0);
    assert!(!catalogue.path.exists(), "a usage error touches nothing");
}

#[test]
fn commands_that_read_refuse_a_missing_catalogue_and_create_nothing() {
    let catalogue = TestCatalogue::new();
    let out = catalogue.dir.path().join("out.csv");
    let report = catalogue.dir.path().join("report");
    for args in [
        vec!["status"],
        vec!["run"],
        vec!["run", "--plan"],
        vec!["export", "--format", "csv", "--out", out.to_str().unwrap()],
        vec!["report", "--out", report.to_str().unwrap()],
        vec!["model", "list"],
    ] {
        let output = catalogue.run(&args);
        assert_exit(&output, 1);
        assert!(stderr(&output).contains("no catalogue at"), "{args:?}: {}", stderr(&output));
        assert!(stderr(&output).contains("ingest"), "{}", stderr(&output));
    }
    let left: Vec<_> = std::fs::read_dir(catalogue.dir.path()).unwrap().flatten().map(|e| e.file_name()).collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn completions_man_page_and_help_with_examples() {
    let catalogue = TestCatalogue::new();
    let bash = catalogue.run(&["completions", "bash"]);
    assert_exit(&bash, 0);
    let script = crate::util::stdout(&bash);
    assert!(script.contains("_drivemeta()") && script.contains("catalogue") && script.contains("--retry-failed"));
    // The script is valid bash.
    let file = catalogue.write("drivemeta.bash", &script);
    let checked = std::process::Command::new("bash").arg("-n").arg(&file).output().unwrap();
    assert!(checked.status.success(), "{}", String::from_utf8_lossy(&checked.stderr));
    for shell in ["zsh", "fish"] {
        assert_exit(&catalogue.run(&["completions", shell]), 0);
    }
    assert_exit(&catalogue.run(&["completions", "tcsh"]), 64);
    // After --stages: the stage names.
    let after_stages = &script[script.find("--stages)").expect("--stages completes")..];
    assert!(
        after_stages.lines().nth(1).unwrap().contains(r#"compgen -W "sun weather image lidar quality""#),
        "{}",
        &after_stages[..200]
    );
    let man = catalogue.run(&["man"]);
    assert_exit(&man, 0);
    let page = crate::util::stdout(&man);
    assert!(page.contains(".TH drivemeta 1") && page.contains("postgres://"), "{}", &page[..page.len().min(400)]);
    // One page per command, each naming only pages that are there.
    let pages = catalogue.dir.path().join("man1");
    let written = catalogue.run(&["man", "--out-dir", pages.to_str().unwrap()]);
    assert_exit(&written, 0);
    let mut names: Vec<String> =
        std::fs::read_dir(&pages).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    for wanted in ["drivemeta.1", "drivemeta-run.1", "drivemeta-model-add.1", "drivemeta-catalogue-copy.1"] {
        assert!(names.iter().any(|n| n == wanted), "{wanted} in {names:?}");
    }
    assert_eq!(crate::util::stdout(&written).lines().count(), names.len());
    let run_page = std::fs::read_to_string(pages.join("drivemeta-run.1")).unwrap();
    assert!(run_page.contains("\\-\\-stages") && run_page.contains("EXIT STATUS"), "{run_page}");
    let one = catalogue.run(&["man", "run"]);
    assert_exit(&one, 0);
    assert_eq!(crate::util::stdout(&one), run_page);
    let unknown = catalogue.run(&["man", "runn"]);
    assert_exit(&unknown, 64);
    assert!(stderr(&unknown).contains("no page for 'runn'; pages: ingest, run,"), "{}", stderr(&unknown));
    let help = crate::util::stdout(&catalogue.run(&["run", "--help"]));
    assert!(
        help.contains("sun, weather, image, lidar, quality")
            && help.contains("Examples:")
            && help.contains("64 usage error")
    );
    let help = crate::util::stdout(&catalogue.run(&["--help"]));
    assert!(help.contains("postgres://USER@HOST/DB"), "{help}");
    assert!(!catalogue.path.exists(), "none of these touch the catalogue");
}

#[test]
fn one_row_and_one_frame_read_in_the_singular() {
    let catalogue = TestCatalogue::new();
    let manifest = catalogue.write("one.csv", "trip_id,sensor,time,lat,lon\nq,cam,2020-01-01T12:00:00Z,40.4,-79.9\n");
    let output = catalogue.run(&["ingest", manifest.to_str().unwrap()]);
    assert_exit(&output, 0);
    assert!(
        crate::util::stdout(&output).contains("one.csv: 1 row: 1 new frame, 0 already"),
        "{}",
        crate::util::stdout(&output)
    );
    // The log line counts rejected rows once, as rejected.
    assert!(
        crate::util::stderr(&output).contains("0 rejected - 1 new, 0 already there"),
        "{}",
        crate::util::stderr(&output)
    );
    let output = catalogue.run(&["run", "--stages", "sun"]);
    assert!(
        crate::util::stdout(&output).contains("sun: 1 frame annotated, 0 failed"),
        "{}",
        crate::util::stdout(&output)
    );
    assert!(!crate::util::stderr(&output).contains("pending_to_horizon"), "internals stay at debug level");
}

#[test]
fn a_provider_section_without_a_providers_list_is_refused_up_front_once() {
    let catalogue = TestCatalogue::new();
    let manifest = catalogue.write("one.csv", "trip_id,sensor,time,lat,lon\nq,cam,2020-01-01T12:00:00Z,40.4,-79.9\n");
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    let config = catalogue.write("w.toml", "[weather.open_meteo]\nbase_url = \"http://127.0.0.1:9\"\n");
    let output = catalogue.run(&["run", "--config", config.to_str().unwrap()]);
    assert_exit(&output, 1);
    let error = crate::util::stderr(&output);
    assert_eq!(error.matches("lists no providers").count(), 1, "{error}");
    assert!(error.contains("[weather.open_meteo] is set") && error.contains("providers = [\"open-meteo\"]"), "{error}");
    assert_eq!(catalogue.count("SELECT count(*) FROM sun"), 0, "nothing ran");
}

/// `--help` never shows the catalogue URL from DRIVEMETA_CATALOGUE, which may hold a password
/// (from a Kubernetes secret, as docs/postgres.md suggests).
#[test]
fn help_does_not_show_the_catalogue_url_from_the_environment() {
    for args in [vec!["--help"], vec!["run", "--help"], vec!["status", "--help"], vec!["export", "--help"]] {
        let output = Command::new(env!("CARGO_BIN_EXE_drivemeta"))
            .args(&args)
            .env("DRIVEMETA_CATALOGUE", "postgres://etl:hunter2@db.internal/fleet")
            .output()
            .unwrap();
        assert_exit(&output, 0);
        let text = stdout(&output);
        assert!(text.contains("DRIVEMETA_CATALOGUE"), "{args:?}: {text}");
        assert!(!text.contains("hunter2") && !text.contains("db.internal"), "{args:?}: {text}");
    }
}

/// A command whose standard output is closed early (`drivemeta status | head -1`, `| true`)
/// ends quietly with its own exit code, on both catalogues; it used to panic (exit 101).
fn output_into_a_closed_pipe_ends_quietly(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    let manifest = catalogue.write("m.csv", &synthetic_manifest(50, 2));
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    for args in [vec!["status"], vec!["export", "--format", "csv", "--out", "-"], vec!["run", "--stages", "sun"]] {
        let mut command = catalogue.command(&args);
        let mut child = command.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
        // The reader goes away before the first line.
        drop(child.stdout.take());
        let output = child.wait_with_output().unwrap();
        assert_eq!(output.status.code(), Some(0), "{args:?}: {}", stderr(&output));
        assert!(!stderr(&output).contains("panicked"), "{args:?}: {}", stderr(&output));
    }
    assert_eq!(catalogue.count("SELECT count(*) FROM sun"), 50, "the run did its work all the same");
}

/// A first `ingest` of a file that is not there leaves nothing behind: no empty catalogue, no
/// lock file; a file that is there beside a missing one is ingested, the missing one named.
#[test]
fn ingesting_only_missing_files_creates_no_catalogue() {
    let folder = tempfile::tempdir().unwrap();
    let ingest = |files: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_drivemeta"))
            .current_dir(folder.path())
            .args(["--progress", "log", "ingest"])
            .args(files)
            .env_remove("DRIVEMETA_CATALOGUE")
            .env_remove("DRIVEMETA_CONFIG")
            .output()
            .unwrap()
    };
    let output = ingest(&["nope.csv"]);
    assert_exit(&output, 1);
    assert!(stderr(&output).contains("no such file or folder: nope.csv"), "{}", stderr(&output));
    let left: Vec<_> = std::fs::read_dir(folder.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert!(left.is_empty(), "{left:?}");

    std::fs::write(folder.path().join("m.csv"), synthetic_manifest(5, 1)).unwrap();
    let output = ingest(&["nope.csv", "m.csv"]);
    assert!(stdout(&output).contains("nope.csv: not ingested"), "{}", stdout(&output));
    assert!(folder.path().join("drivemeta.sqlite").exists());
}
