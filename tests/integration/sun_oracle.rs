//! The sun stage's geometry against skyfield (the tool Pit30M used), on the committed oracle
//! table `tests/data/oracle/sun_skyfield.csv` (made by `scripts/oracle_sun_skyfield.py`), and
//! its time of day and twilight against skyfield's phases (`sun_twilight_skyfield.csv`).

use drivemeta::solar::{Atmosphere, Ephemeris, TimeOfDay, Twilight, sun_is_up, sun_position};
use drivemeta::timescale::{Ut1JulianDate, UtcNanos};

struct Errors {
    altitude: f64,
    azimuth: f64,
    refracted: f64,
    rows: usize,
}

fn compare(group: &str) -> Errors {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/oracle/sun_skyfield.csv");
    let mut reader = csv::Reader::from_path(path).expect("oracle table");
    let mut errors = Errors { altitude: 0.0, azimuth: 0.0, refracted: 0.0, rows: 0 };
    let mut ephemeris = Ephemeris::new();
    for record in reader.records() {
        let record = record.unwrap();
        if &record[0] != group {
            continue;
        }
        let number = |i: usize| record[i].parse::<f64>().unwrap();
        let time = UtcNanos::parse_rfc3339(&record[1]).unwrap();
        let time = Ut1JulianDate::from_utc(time);
        let (lat, lon, height) = (number(2), number(3), number(4));
        // SPA itself, and the sun stage's way (SPA's time-dependent part between minutes).
        let exact = sun_position(time, lat, lon, height, Atmosphere::default()).unwrap();
        let stage = ephemeris.sun_position(time, lat, lon, height, Atmosphere::default()).unwrap();
        for sun in [exact, stage] {
            errors.altitude = errors.altitude.max((sun.altitude_deg - number(5)).abs());
            // Azimuth is ill-defined near the zenith; weight its error by the horizontal component.
            let azimuth_error = ((sun.azimuth_deg - number(6) + 540.0) % 360.0 - 180.0).abs();
            errors.azimuth = errors.azimuth.max(azimuth_error * number(5).to_radians().cos());
            // skyfield refracts down to -1 deg, SPA stops at -0.83337: compare above that band.
            if number(5) > 0.0 {
                errors.refracted = errors.refracted.max((sun.altitude_refracted_deg - number(7)).abs());
            }
        }
        errors.rows += 1;
    }
    errors
}

#[test]
fn geometric_altitude_within_0_0003_deg_of_skyfield_worldwide() {
    let errors = compare("world");
    assert!(errors.rows >= 2000, "oracle has {} world rows", errors.rows);
    eprintln!(
        "world: max |altitude error| {:.6} deg, azimuth {:.6} deg, refracted (sun up) {:.4} deg over {} rows",
        errors.altitude, errors.azimuth, errors.refracted, errors.rows
    );
    assert!(errors.altitude < 0.0003, "max altitude error {}", errors.altitude);
    assert!(errors.azimuth < 0.0003, "max azimuth error {}", errors.azimuth);
    // Different refraction models (SPA's vs skyfield's Bennett); close above the horizon.
    assert!(errors.refracted < 0.005, "max refracted error {}", errors.refracted);
}

#[test]
fn geometric_altitude_within_0_0003_deg_of_skyfield_in_pittsburgh_2017_2018() {
    let errors = compare("pittsburgh");
    assert!(errors.rows >= 500);
    eprintln!(
        "pittsburgh: max |altitude error| {:.6} deg, azimuth {:.6} deg, refracted (sun up) {:.4} deg over {} rows",
        errors.altitude, errors.azimuth, errors.refracted, errors.rows
    );
    assert!(errors.altitude < 0.0003, "max altitude error {}", errors.altitude);
    assert!(errors.azimuth < 0.0003, "max azimuth error {}", errors.azimuth);
    // Different refraction models (SPA's vs skyfield's Bennett); close above the horizon.
    assert!(errors.refracted < 0.005, "max refracted error {}", errors.refracted);
}

/// skyfield's `dark_twilight_day` phase (0 dark .. 4 day) as drivemeta's time of day and
/// twilight, with whether the sun is rising.
fn expected_time_of_day(phase: u8, rising: bool) -> (TimeOfDay, Option<Twilight>) {
    match phase {
        4 => (TimeOfDay::Day, None),
        3 if rising => (TimeOfDay::Dawn, Some(Twilight::Civil)),
        3 => (TimeOfDay::Dusk, Some(Twilight::Civil)),
        2 => (TimeOfDay::Night, Some(Twilight::Nautical)),
        1 => (TimeOfDay::Night, Some(Twilight::Astronomical)),
        0 => (TimeOfDay::Night, None),
        other => panic!("skyfield phase {other}"),
    }
}

/// Time of day and twilight against skyfield's phases around every sunrise, sunset and
/// twilight edge of 64 days at eight latitudes (0 to 78 N, and 34 S), midsummer and midwinter
/// included: the table `tests/data/oracle/sun_twilight_skyfield.csv`, made by
/// `scripts/oracle_twilight_skyfield.py`, leaves out instants within 5 s of a change.
#[test]
fn time_of_day_and_twilight_equal_skyfields_phases_at_every_latitude() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/oracle/sun_twilight_skyfield.csv");
    let mut reader = csv::Reader::from_path(path).expect("oracle table");
    let (mut rows, mut wrong) = (0, Vec::new());
    let mut per_class = std::collections::BTreeMap::<&str, usize>::new();
    let mut ephemeris = Ephemeris::new();
    for record in reader.records() {
        let record = record.unwrap();
        let number = |i: usize| record[i].parse::<f64>().unwrap();
        let time = UtcNanos::parse_rfc3339(&record[1]).unwrap();
        // The sun stage's way: SPA's time-dependent part between whole minutes.
        let sun = ephemeris
            .sun_position(Ut1JulianDate::from_utc(time), number(2), number(3), number(4), Atmosphere::default())
            .unwrap();
        let expected = expected_time_of_day(record[6].parse().unwrap(), &record[7] == "1");
        let got = (TimeOfDay::of(sun.altitude_deg, sun.azimuth_deg), Twilight::of(sun.altitude_deg));
        // The sun is in view (above the horizon) exactly by skyfield's day.
        assert_eq!(sun_is_up(sun.altitude_deg), expected.0 == TimeOfDay::Day, "{record:?}");
        if got != expected {
            wrong.push(format!("{record:?}: got {got:?}, skyfield {expected:?}"));
        }
        *per_class.entry(got.0.as_str()).or_default() += 1;
        rows += 1;
    }
    eprintln!("time of day against skyfield: {rows} rows ({per_class:?}), {} differ", wrong.len());
    assert!(rows >= 3000, "oracle has {rows} rows");
    assert!(per_class.values().all(|&n| n >= 300), "every class is well represented: {per_class:?}");
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
}
