//! The sun stage's geometry against skyfield (the tool Pit30M used), on the committed oracle
//! table `tests/data/oracle/sun_skyfield.csv` (made by `scripts/oracle_sun_skyfield.py`).

use drivemeta::solar::{Atmosphere, sun_position};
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
    for record in reader.records() {
        let record = record.unwrap();
        if &record[0] != group {
            continue;
        }
        let number = |i: usize| record[i].parse::<f64>().unwrap();
        let time = UtcNanos::parse_rfc3339(&record[1]).unwrap();
        let sun = sun_position(Ut1JulianDate::from_utc(time), number(2), number(3), number(4), Atmosphere::default())
            .unwrap();
        errors.altitude = errors.altitude.max((sun.altitude_deg - number(5)).abs());
        // Azimuth is ill-defined near the zenith; weight its error by the horizontal component.
        let azimuth_error = ((sun.azimuth_deg - number(6) + 540.0) % 360.0 - 180.0).abs();
        errors.azimuth = errors.azimuth.max(azimuth_error * number(5).to_radians().cos());
        // skyfield refracts down to -1 deg, SPA stops at -0.83337: compare above that band.
        if number(5) > 0.0 {
            errors.refracted = errors.refracted.max((sun.altitude_refracted_deg - number(7)).abs());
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
