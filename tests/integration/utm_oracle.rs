//! The UTM inverse against PROJ (pyproj), on the committed table
//! `tests/data/oracle/utm_pyproj.csv` (made by `scripts/oracle_utm_pyproj.py`).

use drivemeta::projection::{UtmZone, approx_distance_m, utm_to_wgs84};

#[test]
fn utm_inverse_within_a_millimetre_of_proj() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/oracle/utm_pyproj.csv");
    let mut reader = csv::Reader::from_path(path).expect("oracle table");
    let (mut worst_pittsburgh, mut worst_zone, mut pittsburgh_rows) = (0.0_f64, 0.0_f64, 0);
    for record in reader.records() {
        let record = record.unwrap();
        let number = |i: usize| record[i].parse::<f64>().unwrap();
        let ours = utm_to_wgs84(number(1), number(2), UtmZone::PIT30M).unwrap();
        let error = approx_distance_m(ours, (number(3), number(4)));
        if &record[0] == "pittsburgh" {
            worst_pittsburgh = worst_pittsburgh.max(error);
            pittsburgh_rows += 1;
        } else {
            worst_zone = worst_zone.max(error);
        }
    }
    eprintln!("UTM inverse vs PROJ: max {worst_pittsburgh:.2e} m over Pittsburgh, {worst_zone:.2e} m over zone 17N");
    assert!(pittsburgh_rows >= 1000);
    assert!(worst_pittsburgh < 0.001, "{worst_pittsburgh} m");
    assert!(worst_zone < 0.001, "{worst_zone} m");
}
