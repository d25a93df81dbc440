//! `drivemeta report`: one self-contained HTML file, on a partly and a fully annotated
//! catalogue and on a hundred trips with long shared-prefix names, opened in a real headless
//! browser (Debian's chromium) whose page script measures the layout: every chart drawn, no
//! two texts of a chart overlapping, none outside its chart, no map point outside the map,
//! every thumbnail decoded, nothing loaded from outside the file. The summary table's
//! numbers are checked against the catalogue's own values. On SQLite and PostgreSQL.

use std::path::Path;
use std::process::Command;

use rusqlite::types::Value;
use serde_json::Value as Json;

use crate::on_both_catalogues;
use crate::util::{Db, TestCatalogue, assert_exit, fixture, stderr, stdout, synthetic_manifest};

fn chromium() -> Option<&'static str> {
    ["/usr/bin/chromium", "/usr/bin/chromium-browser"].into_iter().find(|p| Path::new(p).exists())
}

fn browser(args: &[&str], profile: &Path) -> std::process::Output {
    let chromium = chromium().expect("checked");
    Command::new("timeout")
        .arg("120")
        .arg(chromium)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(args)
        .output()
        .expect("chromium runs")
}

/// The page's own measure of its layout (its script's `data-layout`), from the DOM the
/// browser dumps after the load event; `None` (and a visible skip) without a browser.
fn layout_in_browser(catalogue: &TestCatalogue, page: &Path) -> Option<Json> {
    let Some(_) = chromium() else {
        assert!(std::env::var_os("CI").is_none(), "CI must install chromium (tests/debian-packages.txt)");
        crate::skips::skip(
            "the report's browser check: install Debian's chromium to run it (tests/debian-packages.txt; CI does)",
        );
        return None;
    };
    let url = format!("file://{}", page.display());
    let profile = catalogue.dir.path().join(format!("profile-{}", page.file_stem().unwrap().to_string_lossy()));
    let dom = browser(&["--dump-dom", &url], &profile);
    let dom = String::from_utf8_lossy(&dom.stdout);
    let start = dom.find("data-layout=\"").unwrap_or_else(|| panic!("the page script did not run:\n{dom}")) + 13;
    let attribute = &dom[start..start + dom[start..].find('"').unwrap()];
    let json = attribute.replace("&quot;", "\"").replace("&amp;", "&").replace("&lt;", "<").replace("&gt;", ">");
    Some(serde_json::from_str(&json).unwrap_or_else(|e| panic!("{e}: {json}")))
}

/// Asserts what every report must be in a browser: `charts` charts drawn, text that neither
/// overlaps nor leaves its chart, points on the map, every picture rendered, nothing loaded.
fn assert_clean_layout(layout: &Json, charts: u64, images: u64) {
    assert_eq!(layout["charts"], charts, "{layout}");
    assert_eq!(layout["blank"], 0, "{layout}");
    assert_eq!(layout["overlaps"], Json::Array(vec![]), "texts overlap: {layout}");
    assert_eq!(layout["outside"], Json::Array(vec![]), "texts leave their chart: {layout}");
    assert_eq!(layout["offMap"], 0, "{layout}");
    assert_eq!((&layout["images"], &layout["rendered"]), (&Json::from(images), &Json::from(images)), "{layout}");
    assert_eq!(layout["loads"], 0, "the page loaded something: {layout}");
    assert!(layout["tooltips"].as_u64().unwrap() > 20, "{layout}");
}

/// The JSON copy of the summary the page carries.
fn summary(html: &str) -> Json {
    let start = html.find(r#"<script type="application/json" id="drivemeta-summary">"#).expect("summary") + 55;
    let end = start + html[start..].find("</script>").unwrap();
    serde_json::from_str(&html[start..end]).unwrap()
}

/// (charts, thumbnails, frames) from `report`'s closing line.
fn counts(output: &std::process::Output) -> (u64, u64, u64) {
    let line = stdout(output);
    let numbers: Vec<u64> =
        line.split(|c: char| !c.is_ascii_digit()).filter(|s| !s.is_empty()).map(|s| s.parse().unwrap()).collect();
    assert!(line.contains(" charts and ") && numbers.len() >= 3, "{line}");
    let n = numbers.len();
    (numbers[n - 3], numbers[n - 2], numbers[n - 1])
}

/// The nearest-rank quantile of the catalogue's own values (numpy's inverted_cdf).
fn nearest_rank(sorted: &[f64], q: f64) -> f64 {
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

fn report_is_one_file_that_renders_in_a_browser(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    let manifest = fixture("demo/manifest.csv");
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    let out = catalogue.dir.path().join("before.html");
    // Before any stage ran: empty charts say what to do.
    assert_exit(&catalogue.run(&["report", "--out", out.to_str().unwrap()]), 0);
    let before = std::fs::read_to_string(&out).unwrap();
    assert!(before.contains("no values yet: run `drivemeta run --stages sun`"), "{before}");
    assert!(before.contains("No camera frame has this label yet."));

    assert_exit(&catalogue.run(&["run"]), 0);
    let out = catalogue.dir.path().join("report.html");
    // The files beside the catalogue's own (its -wal and -shm come and go with readers).
    let files = || -> Vec<String> {
        let names = std::fs::read_dir(catalogue.dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned());
        names.filter(|name| !name.starts_with("catalogue.sqlite")).collect()
    };
    let files_before = files();
    let output = catalogue.run(&["report", "--out", out.to_str().unwrap()]);
    assert_exit(&output, 0);
    let (charts, thumbnails, frames) = counts(&output);
    assert_eq!(frames, 60);
    // One file and nothing else (no folder of pictures, no partial file left).
    let files_after = files();
    assert_eq!(files_after.len(), files_before.len() + 1, "{files_after:?}");
    let html = std::fs::read_to_string(&out).unwrap();
    assert!(html.contains("Content-Security-Policy\" content=\"default-src 'none'; img-src data:"));
    assert_eq!(html.matches("<svg ").count() as u64, charts);
    // Thumbnails of real camera frames (the sun stage's extremes: darkest, sun in view), embedded.
    assert!(thumbnails >= 4, "{}", stdout(&output));
    assert_eq!(html.matches("<img src=\"data:image/jpeg;base64,").count() as u64, thumbnails);
    assert!(!html.contains("src=\"http") && !html.contains("<link") && !html.contains(".svg\""));
    // Names in full: trip ids were cut to 10 characters before.
    assert!(html.contains(">2017-06-21-dawn-0f3a</text>") && html.contains(">2017-12-05-noon-7c21</text>"));
    // A chart's marks carry tooltips, inline.
    assert!(html.contains("<title>2017-06-21-dawn-0f3a: 30 frames</title>"), "bar tooltips");
    // Labels of stages that did not run say which stage to run; the quality stage's labels
    // are there without the report naming them (they come from its declaration).
    assert!(html.contains("no values: the weather stage is not configured (see the coverage)"), "{html}");
    // Coverage tells what nothing runs from a backlog, and frames of other kinds from both.
    let images = catalogue.count("SELECT count(*) FROM frames WHERE kind = 'image'");
    assert!(
        html.contains("weather: 0 done, 0 failed, 60 not configured (add [weather] providers")
            && html
                .contains(&format!("quality: 0 done, 0 failed, {images} not asked for (a plain `run` leaves it out"))
            && html.contains(&format!("{} of other kinds (image only)", 60 - images)),
        "{html}"
    );
    assert!(html.contains("id=\"label-glare_pct\"") && html.contains("id=\"stage-quality\""));
    // A per-trip table, every trip.
    assert_eq!(html.matches("<tr><td>2017-").count(), 2);

    // The summary agrees with the catalogue's own values.
    let summary = summary(&html);
    assert_eq!(summary["frames"], 60);
    let sun = &summary["labels"]["sun_altitude_deg"];
    let mut values: Vec<f64> = catalogue
        .query("SELECT sun_altitude_deg FROM labels WHERE sun_altitude_deg IS NOT NULL")
        .into_iter()
        .map(|row| match row[0] {
            Value::Real(v) => v,
            ref other => panic!("{other:?}"),
        })
        .collect();
    values.sort_by(f64::total_cmp);
    assert_eq!(sun["values"], 60);
    for (name, q) in [("p5", 0.05), ("p25", 0.25), ("median", 0.5), ("p75", 0.75), ("p95", 0.95)] {
        let expected = nearest_rank(&values, q);
        let found = sun[name].as_f64().unwrap();
        assert!((found - expected).abs() <= 1e-12 * expected.abs().max(1.0), "{name}: {found} vs {expected}");
        assert_eq!(sun[format!("{name}_exact")], true);
    }
    let mean = values.iter().sum::<f64>() / values.len() as f64;
    assert!((sun["mean"].as_f64().unwrap() - mean).abs() < 1e-9);
    assert_eq!(sun["min"].as_f64().unwrap(), values[0]);
    assert_eq!(sun["max"].as_f64().unwrap(), values[59]);
    // The sun's azimuth is an angle: its mean is the mean direction (atan2 of the summed unit
    // vectors, computed here from the catalogue's values), not the arithmetic mean.
    let azimuths: Vec<f64> = catalogue
        .query("SELECT sun_azimuth_deg FROM labels WHERE sun_azimuth_deg IS NOT NULL")
        .into_iter()
        .map(|row| match row[0] {
            Value::Real(v) => v.to_radians(),
            ref other => panic!("{other:?}"),
        })
        .collect();
    let (sin, cos) = azimuths.iter().fold((0.0, 0.0), |(s, c), a| (s + a.sin(), c + a.cos()));
    let direction = sin.atan2(cos).to_degrees().rem_euclid(360.0);
    let azimuth = &summary["labels"]["sun_azimuth_deg"];
    assert_eq!(azimuth["circular"], true);
    assert!((azimuth["mean"].as_f64().unwrap() - direction).abs() < 1e-9, "{azimuth} vs {direction}");
    let in_view = catalogue.count("SELECT count(*) FROM labels WHERE sun_in_fov = 1");
    assert_eq!(summary["labels"]["sun_in_fov"]["true"], in_view);
    assert_eq!(summary["labels"]["temperature_c"]["values"], 0);

    // An existing report is kept unless --force; a folder is refused with the way out.
    let again = catalogue.run(&["report", "--out", out.to_str().unwrap()]);
    assert_exit(&again, 1);
    assert!(stderr(&again).contains("exists; pass --force to replace it"), "{}", stderr(&again));
    assert_exit(&catalogue.run(&["report", "--out", out.to_str().unwrap(), "--force"]), 0);
    let folder = catalogue.run(&["report", "--out", catalogue.dir.path().to_str().unwrap()]);
    assert_exit(&folder, 1);
    assert!(stderr(&folder).contains("is a folder; the report is one HTML file now"), "{}", stderr(&folder));

    // Missing is of the frames a label's stage annotates: once the quality stage ran on every
    // camera frame, its labels miss nothing, though half the frames are LiDAR sweeps.
    assert_exit(&catalogue.run(&["run", "--stages", "quality"]), 0);
    let after = catalogue.dir.path().join("after.html");
    assert_exit(&catalogue.run(&["report", "--out", after.to_str().unwrap()]), 0);
    let after = std::fs::read_to_string(&after).unwrap();
    let row = |label: &str| -> String {
        let start = after.find(&format!("<tr id=\"label-{label}\">")).unwrap();
        after[start..start + after[start..].find("</tr>").unwrap()].to_string()
    };
    for (label, missing) in [("glare_pct", "0"), ("temperature_c", "100")] {
        let row = row(label);
        assert!(row.contains(&format!("data-sort=\"{missing}\" title=")), "{label}: {row}");
    }

    if catalogue.is_postgres() {
        return; // the same page: the browser check runs once, on SQLite
    }
    let Some(layout) = layout_in_browser(&catalogue, &out) else { return };
    assert_clean_layout(&layout, charts, thumbnails);
    // A screenshot to look at (kept under target/ for people, checked here for content).
    let shot = Path::new(env!("CARGO_MANIFEST_DIR")).join("target").join("report-screenshot.png");
    // Absent where the build's outputs go elsewhere (CARGO_TARGET_DIR); a screenshot of an
    // earlier run must not pass for this one's.
    std::fs::create_dir_all(shot.parent().unwrap()).unwrap();
    let _ = std::fs::remove_file(&shot);
    let result = browser(
        &["--window-size=1280,2400", &format!("--screenshot={}", shot.display()), &format!("file://{}", out.display())],
        &catalogue.dir.path().join("profile-shot"),
    );
    assert!(shot.exists(), "{}", String::from_utf8_lossy(&result.stderr));
    let png = std::fs::read(&shot).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    assert!(png.len() > 50_000, "a page of charts compresses to more than {} bytes", png.len());
}

/// A hundred trips named as fleets name them: long, sharing a prefix, differing at the end.
fn hundred_trip_manifest() -> (String, Vec<String>) {
    let names: Vec<String> = (0..100)
        .map(|i| {
            if i % 10 == 9 {
                format!("synthetic-city-pittsburgh-strip-district-to-oakland-evening-{i:03}")
            } else {
                format!("synthetic-city-2019-07-route-{i:03}")
            }
        })
        .collect();
    // Trips of different sizes (1 to 7 frames), so that "the largest" is well defined.
    let mut text = String::from("trip_id,sensor,time,lat,lon,alt_m,heading_deg,path,kind\n");
    let base = synthetic_manifest(1, 1);
    let row = base.lines().nth(1).unwrap();
    let fields: Vec<&str> = row.split(',').collect();
    for (i, name) in names.iter().enumerate() {
        for f in 0..(i % 7 + 1) {
            let time = 1_490_000_000.0 + i as f64 * 3_600.0 * 5.3 + f as f64;
            let lat = 40.40 + (i % 10) as f64 * 0.01 + f as f64 * 1e-4;
            let lon = -80.02 + (i / 10) as f64 * 0.01;
            text.push_str(&format!("{name},{},{time:.1},{lat:.6},{lon:.6},260.0,90.0,cam/{i}-{f}.webp,\n", fields[1]));
        }
    }
    (text, names)
}

fn report_of_a_hundred_trips_keeps_names_whole_and_apart(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    let (manifest, names) = hundred_trip_manifest();
    let manifest = catalogue.write("hundred.csv", &manifest);
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    assert_exit(&catalogue.run(&["run", "--stages", "sun"]), 0);
    let out = catalogue.dir.path().join("hundred.html");
    let output = catalogue.run(&["report", "--out", out.to_str().unwrap()]);
    assert_exit(&output, 0);
    let (charts, thumbnails, _) = counts(&output);
    let html = std::fs::read_to_string(&out).unwrap();
    // The 40 largest trips as bars under their whole names (or with an ellipsis in the
    // middle past 40 characters), every trip in the table.
    let largest = &names[6]; // 7 frames, the first of the largest by name
    assert!(html.contains(&format!(">{largest}</text>")), "{largest} not shown whole");
    assert!(
        html.contains("synthetic-city-pittsbu\u{2026}oakland-evening-069") || html.contains("\u{2026}oakland-evening-")
    );
    assert_eq!(html.matches("<tr><td>synthetic-city-").count(), 100);
    assert_eq!(
        html.matches("<g><title>synthetic-city-").count(),
        40 + 8 + 8,
        "40 bars, 8 map and 8 sun legend entries"
    );
    // Eight colours, each once per legend; the other trips grey, named as a group.
    assert!(html.contains(">92 other trips</text>"), "the legend names the rest");
    assert_eq!(summary(&html)["trips"].as_array().unwrap().len(), 100);
    // Missing files: the extremes say why instead of a picture.
    assert!(html.contains("no picture: ") && html.contains("file not found"));
    assert_eq!(thumbnails, 0);

    if catalogue.is_postgres() {
        return;
    }
    let Some(layout) = layout_in_browser(&catalogue, &out) else { return };
    assert_clean_layout(&layout, charts, 0);
}

fn report_for_chosen_trips_and_unknown_trips(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    let manifest = fixture("demo/manifest.csv");
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    let out = catalogue.dir.path().join("one.html");
    let output = catalogue.run(&["report", "--out", out.to_str().unwrap(), "--trip", "2017-12-05-noon-7c21"]);
    assert_exit(&output, 0);
    assert!(stdout(&output).contains("over 30 frames"), "{}", stdout(&output));
    let output = catalogue.run(&["report", "--out", out.to_str().unwrap(), "--force", "--trip", "nope"]);
    assert_exit(&output, 64);
    assert!(stderr(&output).contains("trip(s) not in the catalogue: nope"), "{}", stderr(&output));
}

on_both_catalogues!(
    report_is_one_file_that_renders_in_a_browser,
    report_of_a_hundred_trips_keeps_names_whole_and_apart,
    report_for_chosen_trips_and_unknown_trips
);
