//! The weather stage on the demo trips, from the offline Dark Sky and ISD data in
//! `fixtures/demo/weather` (made by `scripts/gen_fixture_weather.py`).

use rusqlite::types::Value;

use crate::util::{TestCatalogue, assert_exit, fixture, stderr, stdout};

fn demo_with_weather() -> TestCatalogue {
    let catalogue = TestCatalogue::new();
    let manifest = fixture("demo/manifest.csv");
    let backfill = fixture("demo/backfill.jsonl");
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap(), backfill.to_str().unwrap()]), 0);
    let config = fixture("demo/drivemeta.toml");
    let output = catalogue.run(&["run", "--config", config.to_str().unwrap()]);
    assert_exit(&output, 0);
    assert!(stdout(&output).contains("weather: 70 frames annotated, 0 failed, 0 left pending"), "{}", stdout(&output));
    catalogue
}

fn row(catalogue: &TestCatalogue, frame_id: i64) -> Vec<Value> {
    catalogue
        .query(&format!(
            "SELECT l.temperature_c, l.visibility_km, l.uv_index, l.cloud_cover_pct, l.precipitation_mm_h,
                    l.weather_source, w.field_sources, w.note
             FROM labels l JOIN weather w USING (frame_id) WHERE frame_id = {frame_id}"
        ))
        .remove(0)
}

fn real(value: &Value) -> f64 {
    match value {
        Value::Real(v) => *v,
        other => panic!("{other:?}"),
    }
}

#[test]
fn fields_come_from_their_priority_providers() {
    let catalogue = demo_with_weather();
    // Dawn, 2017-06-21T10:00Z: Dark Sky for most fields, visibility from ISD (priority
    // override) from the last valid report at or before 10:00, the 09:51 one (12,875 m): the
    // 10:13 special report is later, the 10:00 daily summary is not an observation.
    let dawn = row(&catalogue, 1);
    assert!((real(&dawn[0]) - (21.0 + 4.0 * (std::f64::consts::TAU / 24.0).sin())).abs() < 0.01, "{dawn:?}");
    assert_eq!(dawn[1], Value::Real(12.875));
    assert_eq!(dawn[2], Value::Real(0.0), "Dark Sky's uvIndex at 10:00");
    assert_eq!(dawn[5], Value::Text("darksky+isd".into()));
    // Per field (precipitation, visibility, uv, temperature, humidity, cloud, wind).
    assert_eq!(dawn[6], Value::Text("diddddd".into()));
    // Between hours: interpolated (frame 2 is 50 ms later).
    assert!(real(&row(&catalogue, 2)[0]) > real(&dawn[0]));

    // Noon, 2017-12-05T17:00Z: no uvIndex in that response, no ISD report near: computed UV.
    let noon = row(&catalogue, 31);
    assert_eq!(noon[5], Value::Text("darksky+computed".into()));
    assert_eq!(noon[6], Value::Text("ddcdddd".into()));
    let expected_uv = drivemeta::weather::uv::uv_index(27.05, Some(61.0), 300.0);
    assert!((real(&noon[2]) - expected_uv).abs() < 0.01, "{noon:?} vs {expected_uv}");
    assert!(matches!(&noon[7], Value::Text(note) if note.contains("isd: no report of station 72520094823")));

    // Dusk, 2017-02-14T22:40Z: no Dark Sky day; ISD's 21:51 report (6.1 C, 0.3 mm in the hour,
    // 3 oktas), with humidity from the dew point.
    let dusk = row(&catalogue, 61);
    assert_eq!(
        (dusk[0].clone(), dusk[1].clone(), dusk[3].clone(), dusk[4].clone()),
        (Value::Real(6.1), Value::Real(16.093), Value::Real(37.5), Value::Real(0.3))
    );
    assert_eq!(dusk[5], Value::Text("isd+computed".into()));
    assert_eq!(dusk[6], Value::Text("iiciiii".into()));
    let humidity = catalogue.count("SELECT CAST(humidity_pct * 10 AS INTEGER) FROM labels WHERE frame_id = 61");
    let expected = (drivemeta::weather::relative_humidity_pct(6.1, -3.9) * 10.0) as i64;
    assert_eq!(humidity, expected);
}

#[test]
fn frames_outside_coverage_get_nulls_with_reasons_not_failures() {
    let catalogue = TestCatalogue::new();
    let far = catalogue.write("far.csv", "trip_id,sensor,time,lat,lon\nla,cam,2017-06-21T10:00:00Z,34.05,-118.25\n");
    assert_exit(&catalogue.run(&["ingest", far.to_str().unwrap()]), 0);
    let config = fixture("demo/drivemeta.toml");
    let output = catalogue.run(&["run", "--config", config.to_str().unwrap()]);
    assert_exit(&output, 0);
    let row = catalogue.query("SELECT temperature_c, visibility_km, weather_source FROM labels");
    // UV is still computed from the sun; nothing else is known there.
    assert_eq!((row[0][0].clone(), row[0][1].clone()), (Value::Null, Value::Null));
    assert_eq!(row[0][2], Value::Text("computed".into()));
    let note: String = catalogue.connection().query_row("SELECT note FROM weather", [], |r| r.get(0)).unwrap();
    assert!(
        note.contains("nearest Dark Sky location is") && note.contains("nearest ISD station 72520094823 is"),
        "{note}"
    );
    assert_eq!(catalogue.count("SELECT count(*) FROM failures"), 0);
}

#[test]
fn unconfigured_or_misconfigured_weather() {
    let catalogue = TestCatalogue::new();
    let manifest = fixture("demo/manifest.csv");
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    // A plain run without [weather] runs the sun stage only.
    let output = catalogue.run(&["run"]);
    assert_exit(&output, 0);
    assert!(!stdout(&output).contains("weather:"), "{}", stdout(&output));
    // Asked for explicitly, it stops cleanly, frames pending, and says what to configure.
    let output = catalogue.run(&["run", "--stages", "weather"]);
    assert_exit(&output, 2);
    assert!(
        stdout(&output).contains(
            "weather: 0 frames annotated, 0 failed, 60 left pending (stopped: weather: no weather providers configured"
        ),
        "{}",
        stdout(&output)
    );
    let bad = catalogue.write("bad.toml", "[weather]\nproviders = [\"darksky\", \"openweather\"]\n");
    let output = catalogue.run(&["run", "--config", bad.to_str().unwrap()]);
    assert_exit(&output, 1);
    assert!(
        stderr(&output).contains("weather: unknown provider 'openweather' (known: darksky, isd, open-meteo)"),
        "{}",
        stderr(&output)
    );
    let missing = catalogue.write("missing.toml", "[weather]\nproviders = [\"isd\"]\n");
    let output = catalogue.run(&["run", "--config", missing.to_str().unwrap()]);
    assert_exit(&output, 1);
    assert!(stderr(&output).contains("provider isd needs [weather.isd] path"), "{}", stderr(&output));
}
