//! The recipes in `docs/queries.sql`, run against the demo catalogue with known answers.

use rusqlite::types::Value;

use crate::util::{TestCatalogue, assert_exit, fixture};

/// (name, SQL) for each recipe of docs/queries.sql.
fn recipes() -> Vec<(String, String)> {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/queries.sql")).unwrap();
    let mut recipes: Vec<(String, String)> = Vec::new();
    for line in text.lines() {
        if let Some(name) = line.strip_prefix("-- name: ") {
            recipes.push((name.trim().to_string(), String::new()));
        } else if let Some((_, sql)) = recipes.last_mut()
            && !line.starts_with("--")
        {
            sql.push_str(line);
            sql.push('\n');
        }
    }
    recipes
}

#[test]
fn every_recipe_runs_and_gives_the_known_answers() {
    let catalogue = TestCatalogue::new();
    let manifest = fixture("demo/manifest.csv");
    let backfill = fixture("demo/backfill.jsonl");
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap(), backfill.to_str().unwrap()]), 0);
    assert_exit(&catalogue.run(&["run"]), 0);

    let recipes = recipes();
    assert_eq!(recipes.len(), 6, "{:?}", recipes.iter().map(|r| &r.0).collect::<Vec<_>>());
    let run = |name: &str| -> Vec<Vec<Value>> {
        let (_, sql) = recipes.iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("no recipe {name}"));
        catalogue.query(sql)
    };
    let text = |s: &str| Value::Text(s.into());

    // Dawn and dusk trips: every frame at low sun; the noon trip: none.
    assert_eq!(
        run("low_sun_share_per_trip"),
        vec![
            vec![text("2017-02-14-dusk-aa90"), Value::Integer(10), Value::Real(1.0)],
            vec![text("2017-06-21-dawn-0f3a"), Value::Integer(30), Value::Real(1.0)],
            vec![text("2017-12-05-noon-7c21"), Value::Integer(30), Value::Real(0.0)],
        ]
    );
    // The dawn camera looks east-north-east into the rising sun, the dusk one west-south-west
    // into the setting sun: 15 + 10 frames; the noon camera faces south under a 27-degree sun,
    // above its 26.25-degree half-height.
    let in_view = run("sun_in_camera_view");
    assert_eq!(in_view.len(), 25);
    assert!(in_view.iter().all(|row| row[1] == text("hdcam_12_middle_front_roof_wide")));
    assert_eq!(in_view[0][0], text("2017-06-21-dawn-0f3a"));
    // Per hour: 10 UTC (dawn, 30 frames), 17 UTC (noon, 30), 22 UTC (dusk, 10).
    let hours = run("frames_per_hour_and_sun");
    let summary: Vec<(Value, Value)> = hours.iter().map(|r| (r[0].clone(), r[1].clone())).collect();
    assert_eq!(
        summary,
        vec![
            (Value::Integer(10), Value::Integer(30)),
            (Value::Integer(17), Value::Integer(30)),
            (Value::Integer(22), Value::Integer(10))
        ]
    );
    // Weather and image recipes run; they have no rows until those stages fill their columns.
    assert!(run("rainy_night_frames").is_empty());
    assert_eq!(run("rainy_night_share"), vec![vec![Value::Integer(0), Value::Null]]);
    assert!(run("heavy_occlusion_by_hour").is_empty());
}
