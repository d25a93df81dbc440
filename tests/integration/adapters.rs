//! Dataset adapters end to end: fixture Pit30M logs and a KITTI raw drive (made by
//! `scripts/gen_fixture_datasets.py`), ingested, annotated by the sun stage, read in `labels`.

use std::path::Path;

use drivemeta::npz::read_npz_array;
use rusqlite::types::Value;

use crate::util::{TestCatalogue, assert_exit, fixture, stderr, stdout};

const LOG: &str = "pit30m/00682fa6-2183-4a0d-dcfe-bc38c448090f";
const DRIVE: &str = "kitti_raw/2011_09_26/2011_09_26_drive_0001_sync";

fn real(value: &Value) -> f64 {
    match value {
        Value::Real(v) => *v,
        other => panic!("expected a number, got {other:?}"),
    }
}

/// The fixture's GPS track, interpolated (what the projected poses were made from).
fn track(log: &Path) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
    let wgs84 = read_npz_array(&log.join("wgs84.npz"), "data").unwrap();
    let column = |name: &str| wgs84.numbers(name).unwrap();
    (column("timestamp"), column("latitude"), column("longitude"), column("heading"))
}

fn interp(xs: &[f64], ys: &[f64], x: f64) -> f64 {
    let i = xs.partition_point(|&v| v <= x).clamp(1, xs.len() - 1);
    ys[i - 1] + (x - xs[i - 1]) / (xs[i] - xs[i - 1]) * (ys[i] - ys[i - 1])
}

#[test]
fn pit30m_log_to_labels() {
    let catalogue = TestCatalogue::new();
    let log = fixture(LOG);
    let output = catalogue.run(&["ingest", "--from", "pit30m", log.to_str().unwrap()]);
    // Seven readings have missing, NaN or zero poses (as Pit30M's test queries): rejected.
    assert_exit(&output, 2);
    let out = stdout(&output);
    assert!(out.contains("hdcam_12_middle_front_roof_wide/index/index_v02.npz: 30 rows: 27 new frames"), "{out}");
    assert!(out.contains("index_v02.npz:6: pose missing or invalid (utm_present/utm_valid false)"), "{out}");
    assert!(out.contains("index_v02.npz:8: pose is NaN"), "{out}");
    assert!(out.contains("index_v02.npz:10: pose is zero"), "{out}");
    assert!(out.contains("lidars/hdl64e_12_middle_front_roof/index/index_v02.npz: 12 rows: 11 new frames"), "{out}");
    assert_eq!(catalogue.count("SELECT count(*) FROM frames"), 65);
    assert_eq!(catalogue.count("SELECT count(*) FROM frames WHERE lat IS NULL OR abs(lat) < 1"), 0);

    assert_exit(&catalogue.run(&["run"]), 0);
    let rows = catalogue.query(
        "SELECT l.sensor, l.kind, l.time_utc, l.unix_time, l.lat, l.lon, l.heading_deg, l.sun_altitude_deg, f.path
         FROM labels l JOIN frames f USING (frame_id) ORDER BY l.sensor, l.unix_time",
    );
    let (times, lats, lons, headings) = track(&log);
    let gps_epoch_unix = 315_964_800.0;
    for row in &rows {
        let Value::Text(sensor) = &row[0] else { panic!() };
        let unix = real(&row[3]);
        let gps = unix - gps_epoch_unix + 18.0;
        // Position: our UTM inverse undoes pyproj's forward to well under a centimetre.
        let (lat, lon) = (interp(&times, &lats, gps), interp(&times, &lons, gps));
        let north_m = (real(&row[4]) - lat) * 111_320.0;
        let east_m = (real(&row[5]) - lon) * 111_320.0 * lat.to_radians().cos();
        assert!(north_m.hypot(east_m) < 0.01, "{sensor} at {unix}: {north_m} m N, {east_m} m E");
        let Value::Text(path) = &row[8] else { panic!() };
        assert!(Path::new(path).is_absolute());
        match sensor.as_str() {
            "hdl64e_12_middle_front_roof" => {
                assert_eq!(row[6], Value::Null, "LiDAR has no heading");
                assert!(path.ends_with(".npz.lz4"), "{path}");
            }
            camera => {
                let mount = if camera == "hdcam_10_port_front_roof_wide" { 300.0 } else { 0.0 };
                let expected = (interp(&times, &headings, gps) + mount) % 360.0;
                assert!((real(&row[6]) - expected).abs() < 1e-4, "{camera}: {:?} vs {expected}", row[6]);
                assert!(path.ends_with(".day.webp") && !path.contains(' '), "{path}");
            }
        }
        assert!(real(&row[7]) > 10.0, "mid-afternoon in November: the sun is up");
    }
    // GPS time to UTC: 18 leap seconds, microseconds kept.
    assert_eq!(rows[0][2], Value::Text("2017-11-06T20:26:40.009000000Z".into()), "{:?}", rows[0]);

    let again = catalogue.run(&["ingest", "--from", "pit30m", log.to_str().unwrap()]);
    assert!(
        stdout(&again).contains("30 rows: 0 new frames, 27 already in the catalogue, 3 rejected"),
        "{}",
        stdout(&again)
    );
    assert_eq!(catalogue.count("SELECT count(*) FROM frames"), 65);
}

#[test]
fn broken_pit30m_logs_give_clear_errors() {
    let broken = fixture("pit30m_broken");
    let cases = [
        ("missing-index", "hdcam_12_middle_front_roof_wide: no index/index_v02.npz"),
        ("truncated-index", "not a readable .npz (zip) archive"),
        ("wrong-dtype", "field 'img_time' has dtype <U32, expected a number"),
        ("../demo", "not a Pit30M log (no cameras/hdcam_*/ or lidars/hdl64e_12_middle_front_roof/ folder)"),
    ];
    for (folder, message) in cases {
        let catalogue = TestCatalogue::new();
        let output = catalogue.run(&["ingest", "--from", "pit30m", broken.join(folder).to_str().unwrap()]);
        assert_exit(&output, 1);
        assert!(stdout(&output).contains(message), "{folder}: missing {message:?} in\n{}", stdout(&output));
        // The sensors that could be read are still registered.
        if folder != "../demo" {
            assert!(catalogue.count("SELECT count(*) FROM frames") >= 38, "{folder}");
        }
    }
    let catalogue = TestCatalogue::new();
    // A path that is not there at all is refused before the catalogue is made.
    let output = catalogue.run(&["ingest", "--from", "pit30m", "/no/such/log"]);
    assert_exit(&output, 1);
    assert!(stderr(&output).contains("no such file or folder: /no/such/log"), "{}", stderr(&output));
}

#[test]
fn kitti_raw_drive_to_labels() {
    let catalogue = TestCatalogue::new();
    let drive = fixture(DRIVE);
    let output = catalogue.run(&["ingest", "--from", "kitti-raw", drive.to_str().unwrap()]);
    assert_exit(&output, 0);
    assert!(stdout(&output).contains("image_02/timestamps.txt: 108 rows: 108 new frames"), "{}", stdout(&output));
    assert_exit(&catalogue.run(&["run"]), 0);
    let first = catalogue.query(
        "SELECT trip_id, sensor, kind, time_utc, lat, lon, alt_m, heading_deg, sun_altitude_deg FROM labels
         WHERE sensor = 'kitti_image_02' ORDER BY unix_time LIMIT 1",
    );
    let row = &first[0];
    assert_eq!(row[0], Value::Text("2011_09_26_drive_0001_sync".into()));
    assert_eq!(row[2], Value::Text("image".into()));
    // Local 13:02:25.961661696 CEST = 11:02:25.961661696 UTC, nanoseconds kept.
    assert_eq!(row[3], Value::Text("2011-09-26T11:02:25.961661696Z".into()));
    // The real OXTS record of frame 0 (camera frame 0 is 2.7 ms earlier: clamped to it).
    assert!((real(&row[4]) - 49.015003823272).abs() < 1e-9 && (real(&row[5]) - 8.4342971002335).abs() < 1e-9);
    // Heading from KITTI's yaw (-2.6087 rad, 0 = east, counter-clockwise) is 239.47 deg; the
    // same record's real velocity (vn -6.81, ve -11.28 m/s) points along 238.9 deg.
    let heading = real(&row[7]);
    assert!((heading - 239.468).abs() < 0.01, "{heading}");
    let track = (-11.275641809511_f64).atan2(-6.811441479104).to_degrees().rem_euclid(360.0);
    assert!((heading - track).abs() < 2.0, "{heading} vs velocity track {track}");
    assert_eq!(
        catalogue.count("SELECT count(*) FROM labels WHERE sensor = 'kitti_velodyne_points' AND heading_deg IS NULL"),
        108
    );

    // Another time zone moves every reading by the difference.
    let utc = TestCatalogue::new();
    assert_exit(&utc.run(&["ingest", "--from", "kitti-raw", "--utc-offset", "+00:00", drive.to_str().unwrap()]), 0);
    let shifted = utc.query("SELECT time_utc FROM labels WHERE sensor = 'kitti_image_02' ORDER BY unix_time LIMIT 1");
    assert_eq!(shifted[0][0], Value::Text("2011-09-26T13:02:25.961661696Z".into()));
    let bad = utc.run(&["ingest", "--from", "kitti-raw", "--utc-offset", "CEST", drive.to_str().unwrap()]);
    assert_exit(&bad, 64); // a usage error
    assert!(stderr(&bad).contains("'CEST' is not a UTC offset like +02:00"), "{}", stderr(&bad));
    // A folder that is not a drive.
    let output = utc.run(&["ingest", "--from", "kitti-raw", fixture("demo").to_str().unwrap()]);
    assert_exit(&output, 1);
    assert!(stdout(&output).contains("not a KITTI raw drive (no oxts/timestamps.txt)"), "{}", stdout(&output));
}
