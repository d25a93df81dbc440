//! The recipes in `docs/queries.sql` (SQLite) and `docs/queries_postgres.sql` (PostgreSQL),
//! run against the demo catalogue on each database with the same known answers.

use rusqlite::types::Value;

use crate::on_both_catalogues;
use crate::util::{Db, TestCatalogue, assert_exit, fixture};

/// (name, SQL) for each recipe of the database's recipe file.
fn recipes(db: Db) -> Vec<(String, String)> {
    let file = match db {
        Db::Sqlite => "docs/queries.sql",
        Db::Postgres => "docs/queries_postgres.sql",
    };
    let text = std::fs::read_to_string(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(file)).unwrap();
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

fn every_recipe_runs_and_gives_the_known_answers(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    let manifest = fixture("demo/manifest.csv");
    let backfill = fixture("demo/backfill.jsonl");
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap(), backfill.to_str().unwrap()]), 0);
    assert_exit(&catalogue.run(&["run"]), 0);

    let recipes = recipes(db);
    assert_eq!(recipes.len(), 17, "{:?}", recipes.iter().map(|r| &r.0).collect::<Vec<_>>());
    let run = |name: &str| -> Vec<Vec<Value>> {
        let (_, sql) = recipes.iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("no recipe {name}"));
        catalogue.query(sql)
    };
    let text = |s: &str| Value::Text(s.into());
    let zero = || Value::Real(0.0);

    // Dawn and dusk trips: every frame at low sun; the noon trip: none.
    assert_eq!(
        run("low_sun_share_per_trip"),
        vec![
            vec![text("2017-02-14-dusk-aa90"), Value::Integer(10), Value::Real(1.0)],
            vec![text("2017-06-21-dawn-0f3a"), Value::Integer(30), Value::Real(1.0)],
            vec![text("2017-12-05-noon-7c21"), Value::Integer(30), Value::Real(0.0)],
        ]
    );
    // The demo's frames are all by day (its dawn trip starts ten minutes after sunrise).
    let all_day =
        |trip: &str, frames| vec![text(trip), Value::Integer(frames), Value::Real(1.0), zero(), zero(), zero()];
    assert_eq!(
        run("time_of_day_share_per_trip"),
        vec![
            all_day("2017-02-14-dusk-aa90", 10),
            all_day("2017-06-21-dawn-0f3a", 30),
            all_day("2017-12-05-noon-7c21", 30)
        ]
    );
    // The dawn camera looks east-north-east into the rising sun, the dusk one west-south-west
    // into the setting sun: 15 + 10 frames; the noon camera faces south under a 27-degree sun,
    // above its 26.25-degree half-height.
    let in_view = run("sun_in_camera_view");
    assert_eq!(in_view.len(), 25);
    assert!(in_view.iter().all(|row| row[1] == text("hdcam_12_middle_front_roof_wide")));
    assert_eq!(in_view[0][0], text("2017-06-21-dawn-0f3a"));
    // Page by page, as the recipe says: pages of 4 rows, each after the last row's key,
    // give the same rows in the same order.
    let sun_pages = walk(&catalogue, &recipes, "sun_in_camera_view", "in_view.frame_id > 0", |row| {
        format!("in_view.frame_id > {}", frame_id(&row[5]))
    });
    assert_eq!(sun_pages, in_view);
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
    // Weather recipes run; they have no rows until the weather stage fills its columns.
    assert!(run("rainy_night_frames").is_empty());
    assert_eq!(run("rainy_night_share"), vec![vec![Value::Integer(0), Value::Null]]);
    assert!(run("heavy_occlusion_by_hour").is_empty());

    // Image stage rows, in the shape the `image` table documents (migrations/0002), for three
    // camera frames: two at dawn (10 UTC), one at noon (17 UTC).
    catalogue.execute(
            "INSERT INTO stage_configs (stage, version, params, first_used_at) VALUES ('image', 1, '{}', 'now');
             INSERT INTO image (frame_id, config_id, run_id, occlusion_pct, construction_pct, construction_note, model, model_sha256, class_fractions)
             VALUES (1, (SELECT config_id FROM stage_configs WHERE stage = 'image'), 1, 18.0, NULL, 'no construction classes', 'segformer-b0-cityscapes', 'ab12', '{\"car\": 0.10, \"person\": 0.08, \"road\": 0.5}'),
                    (3, (SELECT config_id FROM stage_configs WHERE stage = 'image'), 1, 21.0, NULL, 'no construction classes', 'segformer-b0-cityscapes', 'ab12', '{\"truck\": 0.2, \"bicycle\": 0.01}'),
                    (31, (SELECT config_id FROM stage_configs WHERE stage = 'image'), 1, 0.0, NULL, 'no construction classes', 'segformer-b0-cityscapes', 'ab12', '{\"road\": 0.9}');",
    );
    // Rows inserted by hand: no SQLite trigger sees them (PostgreSQL's do); label_cells is
    // told, as its documentation says.
    assert_exit(&catalogue.run(&["catalogue", "cells", "--all"]), 0);
    let custom = run("custom_occlusion_group");
    let vehicles: Vec<(Value, Value, Value)> =
        custom.iter().map(|r| (r[0].clone(), r[3].clone(), r[4].clone())).collect();
    assert_eq!(
        vehicles,
        vec![
            (Value::Integer(1), Value::Real(10.0), Value::Real(18.0)),
            (Value::Integer(3), Value::Real(21.0), Value::Real(21.0)),
            (Value::Integer(31), Value::Real(0.0), Value::Real(0.0)),
        ],
        "vehicles only: frame 1 loses its 8% of people"
    );
    let custom_pages = walk(&catalogue, &recipes, "custom_occlusion_group", "i.frame_id > 0", |row| {
        format!("i.frame_id > {}", frame_id(&row[0]))
    });
    assert_eq!(custom_pages, custom);
    assert_eq!(
        run("heavy_occlusion_by_hour"),
        vec![
            vec![Value::Integer(10), Value::Integer(2), Value::Real(1.0)],
            vec![Value::Integer(17), Value::Integer(1), Value::Real(0.0)]
        ]
    );
    assert_eq!(catalogue.count("SELECT count(*) FROM labels WHERE image_model = 'segformer-b0-cityscapes'"), 3);
    // Object counts as a detector's row has them: frame 3 crowded (5 exactly), frame 31 not.
    assert!(run("crowded_crossing_frames").is_empty());
    catalogue.execute(
        "UPDATE image SET pedestrians = 5, cyclists = 1, vehicles = 2 WHERE frame_id = 3;
         UPDATE image SET pedestrians = 4, cyclists = 0, vehicles = 7 WHERE frame_id = 31;",
    );
    let crowded = run("crowded_crossing_frames");
    let counts: Vec<&[Value]> = crowded.iter().map(|row| &row[3..]).collect();
    assert_eq!(counts, [[Value::Integer(5), Value::Integer(1), Value::Integer(2), Value::Integer(3)]]);
    // Crowded sweeps and how sure their shares are, as the camera method writes them: two sweeps
    // at 12 % (one of them 3 points a guess), one at 9 %.
    assert!(run("crowded_lidar_frames").is_empty());
    let sweeps: Vec<i64> = catalogue
        .query("SELECT frame_id FROM frames WHERE kind = 'lidar' ORDER BY frame_id LIMIT 3")
        .iter()
        .map(|row| match row[0] {
            Value::Integer(id) => id,
            ref other => panic!("{other:?}"),
        })
        .collect();
    assert_eq!(sweeps.len(), 3, "the demo's LiDAR sweeps");
    let row = |frame: i64, share: f64, gated: f64, ambiguous: f64| {
        format!(
            "({frame}, (SELECT config_id FROM stage_configs WHERE stage = 'lidar'), 1, 'camera', {share}, 1000, \
             {share:.0}0, 1500, '{{}}', 'unused', 'boxes', 'x', {gated}, {ambiguous})"
        )
    };
    catalogue.execute(&format!(
        "INSERT INTO stage_configs (stage, version, params, first_used_at) VALUES ('lidar', 3, '{{}}', 'now');
         INSERT INTO lidar (frame_id, config_id, run_id, method, occlusion_pct, points, dynamic_points, sweep_points,
                            class_counts, intensity, model, model_sha256, gated_pct, ambiguous_pct)
         VALUES {}, {}, {};",
        row(sweeps[0], 12.0, 60.0, 0.5),
        row(sweeps[1], 9.0, 0.0, 0.0),
        row(sweeps[2], 12.0, 40.0, 3.0)
    ));
    let crowded = run("crowded_lidar_frames");
    let sure: Vec<&[Value]> = crowded.iter().map(|row| &row[3..6]).collect();
    assert_eq!(
        sure,
        [
            [Value::Real(12.0), Value::Real(0.5), Value::Real(60.0)],
            [Value::Real(12.0), Value::Real(3.0), Value::Real(40.0)]
        ]
    );
    // Gone again: the recipes below count the demo's rows.
    catalogue.execute("DELETE FROM lidar; DELETE FROM stage_configs WHERE stage = 'lidar';");

    // Several conditions at once, per month and per trip: three camera frames moved to night
    // (sun at -12 degrees) with weather rows. Frame 1 is at night, in rain (0.5 mm/h) and 18 %
    // occluded; frame 3 is at night and occluded but dry (0.05 mm/h); frame 31 is at night in
    // rain but not occluded (0 %).
    catalogue.execute(
        "UPDATE sun SET altitude_deg = -12.0 WHERE frame_id IN (1, 3, 31);
         INSERT INTO stage_configs (stage, version, params, first_used_at) VALUES ('weather', 1, '{}', 'now');
         INSERT INTO weather (frame_id, config_id, run_id, precipitation_mm_h, temperature_c, field_sources)
         VALUES (1, (SELECT config_id FROM stage_configs WHERE stage = 'weather'), 1, 0.5, 12.0, 'd--d---'),
                (3, (SELECT config_id FROM stage_configs WHERE stage = 'weather'), 1, 0.05, 14.0, 'd--d---'),
                (31, (SELECT config_id FROM stage_configs WHERE stage = 'weather'), 1, 0.5, 3.0, 'd--d---');",
    );
    assert_exit(&catalogue.run(&["catalogue", "cells", "--all"]), 0);
    // Rainy night frames: 1 and 31 (3 is dry), in frame order; page by page the same.
    let rainy = run("rainy_night_frames");
    let ids: Vec<&Value> = rainy.iter().map(|row| &row[5]).collect();
    assert_eq!(ids, [&Value::Integer(1), &Value::Integer(31)]);
    assert_eq!((&rainy[0][3], &rainy[0][4]), (&Value::Real(0.5), &Value::Real(-12.0)));
    let rainy_pages = walk(&catalogue, &recipes, "rainy_night_frames", "rainy.frame_id > 0", |row| {
        format!("rainy.frame_id > {}", frame_id(&row[5]))
    });
    assert_eq!(rainy_pages, rainy);
    let occluded = run("rainy_night_occluded_frames");
    let occluded_pages = walk(&catalogue, &recipes, "rainy_night_occluded_frames", "rainy.frame_id > 0", |row| {
        format!("rainy.frame_id > {}", frame_id(&row[0]))
    });
    assert_eq!(occluded_pages, occluded);
    assert_eq!(
        occluded,
        vec![vec![
            Value::Integer(1),
            text("2017-06-21-dawn-0f3a"),
            text("hdcam_12_middle_front_roof_wide"),
            text("2017-06-21T10:00:00.000000000Z"),
            Value::Real(0.5),
            Value::Real(-12.0),
            Value::Real(18.0),
        ]]
    );
    let (null, real) = (Value::Null, Value::Real);
    assert_eq!(
        run("label_distribution_per_month"),
        vec![
            vec![
                text("2017-02"),
                Value::Integer(10),
                real(0.0),
                real(1.0),
                null.clone(),
                null.clone(),
                null.clone(),
                null.clone()
            ],
            vec![
                text("2017-06"),
                Value::Integer(30),
                real(0.0667),
                real(1.0),
                real(0.5),
                real(13.0),
                real(19.5),
                null.clone()
            ],
            vec![
                text("2017-12"),
                Value::Integer(30),
                real(0.0333),
                real(0.0333),
                real(1.0),
                real(3.0),
                real(0.0),
                null.clone()
            ],
        ]
    );
    let trips = run("trip_summary");
    assert_eq!(
        trips[1],
        vec![
            text("2017-06-21-dawn-0f3a"),
            Value::Integer(30),
            Value::Integer(15),
            Value::Integer(15),
            text("2017-06-21T10:00:00.000000000Z"),
            text("2017-06-21T10:00:01.450000000Z"),
            real(1.4),
            real(0.0667),
            real(0.5),
            real(-0.05),
            real(19.5),
            null.clone(),
        ]
    );
    let dusk: Vec<Value> = trips[0][..4].to_vec();
    assert_eq!(dusk, vec![text("2017-02-14-dusk-aa90"), Value::Integer(10), Value::Integer(10), Value::Integer(0)]);
    assert_eq!((&trips[0][6], &trips[0][9]), (&real(9.0), &real(1.75)));
    assert_eq!((&trips[2][7], &trips[2][9]), (&real(0.0333), &real(25.75)));
    assert_eq!(trips.len(), 3);
}

/// Every page of a paged listing recipe, 4 rows a page: its first page's key (`first`, as
/// the recipe text has it) replaced by `after(last row)` until a page comes back empty.
fn walk(
    catalogue: &TestCatalogue,
    recipes: &[(String, String)],
    name: &str,
    first: &str,
    after: impl Fn(&[Value]) -> String,
) -> Vec<Vec<Value>> {
    let (_, sql) = recipes.iter().find(|(n, _)| n == name).unwrap();
    assert_eq!(sql.matches(first).count(), 1, "{name}: its key {first}");
    assert_eq!(sql.matches("LIMIT 10000").count(), 1, "{name}: its page size");
    let page_sql = sql.replace("LIMIT 10000", "LIMIT 4");
    let (mut rows, mut key, mut pages) = (Vec::new(), first.to_string(), 0);
    loop {
        let page = catalogue.query(&page_sql.replace(first, &key));
        let Some(last) = page.last() else { break };
        assert!(page.len() <= 4);
        key = after(last);
        rows.extend(page);
        pages += 1;
    }
    assert_eq!(pages, rows.len().div_ceil(4), "{name}: full pages until the last");
    rows
}

/// A row's frame_id, the listings' page key.
fn frame_id(value: &Value) -> i64 {
    match value {
        Value::Integer(id) => *id,
        other => panic!("not a frame_id: {other:?}"),
    }
}

/// Frames through a night and a day in Pittsburgh around the 2017 summer solstice (sunset
/// 00:53 UTC, civil dusk until 01:27, civil dawn from 09:17, sunrise 09:50: skyfield), from a
/// camera looking at the sun's azimuth and pitched down 10 degrees: before sunrise the sun's
/// direction is inside its image, but the sun is below the horizon.
fn time_of_day_and_the_sun_in_view_through_a_night(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    // (time, heading: the sun's azimuth then, within a degree, from skyfield)
    let frames = [
        ("2017-06-22T00:40:00Z", 300.0), // day, just before sunset
        ("2017-06-22T01:10:00Z", 305.0), // dusk, civil
        ("2017-06-22T01:20:00Z", 307.0), // dusk, civil
        ("2017-06-22T01:45:00Z", 311.0), // night, nautical
        ("2017-06-22T02:30:00Z", 320.0), // night, astronomical
        ("2017-06-22T05:30:00Z", 2.0),   // night, below -18
        ("2017-06-22T09:20:00Z", 53.0),  // dawn, civil
        ("2017-06-22T09:40:00Z", 56.0),  // dawn, civil: the centre projects into the image
        ("2017-06-22T09:55:00Z", 58.5),  // day: the sun is up and in view
        ("2017-06-22T16:00:00Z", 180.0), // day, a 66-degree sun above the image
    ];
    let mut manifest = String::from("trip_id,sensor,time,lat,lon,alt_m,heading_deg\n");
    for (time, heading) in frames {
        manifest.push_str(&format!("night,cam,{time},40.4406,-79.9959,260.0,{heading}\n"));
    }
    let manifest = catalogue.write("night.csv", &manifest);
    let config = catalogue
        .write("drivemeta.toml", "[sun.sensors.cam]\nhorizontal_deg = 90.0\nvertical_deg = 60.0\npitch_deg = -10.0\n");
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    assert_exit(&catalogue.run(&["run", "--config", config.to_str().unwrap()]), 0);
    let rows = catalogue.query(
        "SELECT time_of_day, coalesce(twilight, '-'), sun_in_fov, round(sun_altitude_deg) FROM labels ORDER BY frame_id",
    );
    let texts: Vec<String> =
        rows.iter().map(|row| format!("{:?} {:?} {:?} {:?}", row[0], row[1], row[2], row[3])).collect();
    let expected = [
        ("day", "-", 1),
        ("dusk", "civil", 0),
        ("dusk", "civil", 0),
        ("night", "nautical", 0),
        ("night", "astronomical", 0),
        ("night", "-", 0),
        ("dawn", "civil", 0),
        ("dawn", "civil", 0),
        ("day", "-", 1),
        ("day", "-", 0),
    ];
    assert_eq!(rows.len(), expected.len(), "{texts:#?}");
    for (row, (time_of_day, twilight, in_view)) in rows.iter().zip(expected) {
        assert_eq!(row[0], Value::Text(time_of_day.into()), "{texts:#?}");
        assert_eq!(row[1], Value::Text(twilight.into()), "{texts:#?}");
        assert_eq!(row[2], Value::Integer(in_view), "{texts:#?}");
    }
    let recipes = recipes(db);
    let (_, sql) = recipes.iter().find(|(n, _)| n == "time_of_day_share_per_trip").unwrap();
    // 3 of 10 by day, 2 at dawn, 2 at dusk, 3 at night; from label_cells.
    assert_eq!(
        catalogue.query(sql),
        vec![vec![
            Value::Text("night".into()),
            Value::Integer(10),
            Value::Real(0.3),
            Value::Real(0.2),
            Value::Real(0.2),
            Value::Real(0.3)
        ]]
    );
}

/// The listings that page through a stage table's rare rows and the index each table
/// declares for them: (recipe, the table's alias in it, index).
const LISTING_INDEXES: [(&str, &str, &str); 3] = [
    ("snowy_night_frames", "snowy", "weather_snowy"),
    ("crowded_crossing_frames", "crowded", "image_crowded"),
    ("crowded_lidar_frames", "crowded", "lidar_crowded"),
];

/// Each declared index of a table's rare rows exists on a new catalogue, comes back when a
/// catalogue lacks it (one made before the declaration), and is what its listing walks on
/// SQLite, not every row of the table.
fn the_listings_walk_their_declared_indexes(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    let manifest = fixture("demo/manifest.csv");
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    let count = |index: &str| {
        catalogue.count(&if catalogue.is_postgres() {
            format!("SELECT count(*) FROM pg_indexes WHERE indexname = '{index}' AND indexdef LIKE '%WHERE%'")
        } else {
            format!(
                "SELECT count(*) FROM sqlite_master WHERE type = 'index' AND name = '{index}' AND sql LIKE '%WHERE%'"
            )
        })
    };
    for (_, _, index) in LISTING_INDEXES {
        assert_eq!(count(index), 1, "{index}");
        catalogue.execute(&format!("DROP INDEX {index}"));
        assert_eq!(count(index), 0);
    }
    // A command that only reads reads it as it is: a missing index makes listings slower,
    // nothing wrong.
    assert_exit(&catalogue.run(&["status"]), 0);
    assert_exit(&catalogue.run(&["export", "--out", "l.csv"]), 0);
    for (_, _, index) in LISTING_INDEXES {
        assert_eq!(count(index), 0, "read-only commands add nothing");
    }
    assert_exit(&catalogue.run(&["run", "--stages", "sun"]), 0);
    for (_, _, index) in LISTING_INDEXES {
        assert_eq!(count(index), 1, "a writing command adds the declared index a catalogue lacks: {index}");
    }
    if !catalogue.is_postgres() {
        let recipes = recipes(db);
        for (recipe, alias, index) in LISTING_INDEXES {
            let (_, sql) = recipes.iter().find(|(name, _)| name == recipe).unwrap();
            let plan: Vec<String> = catalogue
                .query(&format!("EXPLAIN QUERY PLAN {sql}"))
                .into_iter()
                .map(|row| match row.last() {
                    Some(Value::Text(step)) => step.clone(),
                    other => panic!("{other:?}"),
                })
                .collect();
            assert!(
                plan[0].starts_with(&format!("SEARCH {alias} USING")) && plan[0].contains(&format!("INDEX {index}")),
                "{recipe}: {plan:?}"
            );
        }
    }
}

on_both_catalogues!(
    every_recipe_runs_and_gives_the_known_answers,
    time_of_day_and_the_sun_in_view_through_a_night,
    snow_and_a_wet_road_through_a_winter_day,
    the_listings_walk_their_declared_indexes
);

/// A winter day in Pittsburgh from one ISD station's hourly METARs (written here, in ISD's
/// format): snow at -5 C in the night with 10 cm lying, a dry afternoon at +3 C after the
/// snow depth went to 0, rain before sunset (22:26 UTC), then dry. The frames: in the
/// snowy night, at noon, in the rain with the sun low, and an hour after the rain.
fn snow_and_a_wet_road_through_a_winter_day(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    let mut isd = String::from(
        "\"STATION\",\"DATE\",\"REPORT_TYPE\",\"LATITUDE\",\"LONGITUDE\",\"TMP\",\"AA1\",\"MW1\",\"AJ1\",\"AL1\"\n",
    );
    for h in 0..24 {
        let (tmp, aa1, mw1, aj1, al1) = match h {
            0 => ("-0050,1", "01,0010,9,1", "71,1", "0010,1,1,000000,9,9", "01,001,9,1"),
            1..=4 => ("-0050,1", "01,0010,9,1", "71,1", "", "01,001,9,1"),
            5..=11 => ("-0030,1", "01,0000,9,1", "", "", ""),
            12 => ("+0030,1", "01,0000,9,1", "", "0000,1,1,000000,9,9", ""),
            20 | 21 => ("+0030,1", "01,0020,9,1", "61,1", "", ""),
            _ => ("+0030,1", "01,0000,9,1", "", "", ""),
        };
        isd.push_str(&format!(
            "\"72520094823\",\"2019-01-20T{h:02}:51:00\",\"FM-15\",\"40.355\",\"-79.922\",\"{tmp}\",\"{aa1}\",\"{mw1}\",\"{aj1}\",\"{al1}\"\n"
        ));
    }
    catalogue.write("72520094823.csv", &isd);
    let mut manifest = String::from("trip_id,sensor,kind,time,lat,lon,alt_m,heading_deg\n");
    for time in ["2019-01-20T03:55:00Z", "2019-01-20T17:55:00Z", "2019-01-20T21:55:00Z", "2019-01-20T23:30:00Z"] {
        manifest.push_str(&format!("winter,cam,image,{time},40.4406,-79.9959,260.0,90.0\n"));
    }
    let manifest = catalogue.write("winter.csv", &manifest);
    let config = catalogue.write(
        "drivemeta.toml",
        "[weather]\nproviders = [\"isd\"]\nisd = { path = \"72520094823.csv\", max_distance_km = 30, max_age_minutes = 90 }\n",
    );
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    assert_exit(&catalogue.run(&["run", "--stages", "sun,weather", "--config", config.to_str().unwrap()]), 0);
    let rows = catalogue.query(
        "SELECT l.time_of_day, l.precip_type, l.weather_code, l.weather_code_table, l.condition, l.snowfall_cm_h,
                l.snow_depth_cm, l.road_surface, w.condition_sources
         FROM labels l JOIN weather w USING (frame_id) ORDER BY frame_id",
    );
    let text = |s: &str| Value::Text(s.into());
    let (null, real) = (Value::Null, Value::Real);
    let expected = [
        // 03:55: the 03:51 report's snow (4677 71), 10 cm lying since 00:51.
        vec![text("night"), text("snow"), Value::Integer(71), text("wmo4677"), text("snow"), real(1.0), real(10.0)],
        // 17:55: dry at +3 C, the snow gone (0 cm at 12:51); no cloud cover reported: no class.
        vec![text("day"), text("none"), null.clone(), null.clone(), null.clone(), null.clone(), real(0.0)],
        // 21:55: the 21:51 report's rain.
        vec![text("day"), text("rain"), Value::Integer(61), text("wmo4677"), text("rain"), null.clone(), real(0.0)],
        vec![text("night"), text("none"), null.clone(), null.clone(), null.clone(), null.clone(), real(0.0)],
    ];
    let conditions: Vec<Vec<Value>> = rows.iter().map(|row| row[..7].to_vec()).collect();
    assert_eq!(conditions, expected);
    let roads: Vec<&Value> = rows.iter().map(|row| &row[7]).collect();
    assert_eq!(roads, [&text("snow"), &text("dry"), &text("wet"), &text("wet")]);
    let sources: Vec<&Value> = rows.iter().map(|row| &row[8]).collect();
    // Present weather from ISD where a report has a code; the dry hours' "none" is the amount's.
    assert_eq!(sources, [&text("iiii"), &text("--ii"), &text("i-ii"), &text("--ii")]);

    let recipes = recipes(db);
    let run = |name: &str| -> Vec<Vec<Value>> {
        let (_, sql) = recipes.iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("no recipe {name}"));
        catalogue.query(sql)
    };
    let frame_ids = |rows: Vec<Vec<Value>>| -> Vec<Value> { rows.into_iter().map(|row| row[6].clone()).collect() };
    assert_eq!(frame_ids(run("snowy_night_frames")), [Value::Integer(1)]);
    assert_eq!(frame_ids(run("wet_road_low_sun_frames")), [Value::Integer(3)]);
    // One month: of the 2 frames with a class one is snow (the other rain); of 4 roads 2 wet, 1 snowy.
    let months = run("conditions_per_month");
    let zero = || real(0.0);
    assert_eq!(
        months,
        vec![vec![
            text("2019-01"),
            Value::Integer(2),
            real(0.5),
            zero(),
            Value::Integer(4),
            real(0.5),
            real(0.25),
            zero()
        ]]
    );
}
