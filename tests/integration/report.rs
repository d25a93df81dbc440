//! `drivemeta report`: the page and its pictures, on a partly and a fully annotated catalogue,
//! opened in a real headless browser (Debian's chromium) that must render every picture. On
//! SQLite and PostgreSQL catalogues.

use std::path::Path;
use std::process::Command;

use crate::on_both_catalogues;
use crate::util::{Db, TestCatalogue, assert_exit, fixture, stderr, stdout};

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

fn report_renders_every_picture_in_a_browser(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    let manifest = fixture("demo/manifest.csv");
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    let out = catalogue.dir.path().join("report");
    // Before any stage ran: empty panels say what to do.
    assert_exit(&catalogue.run(&["report", "--out", out.to_str().unwrap()]), 0);
    let sun = std::fs::read_to_string(out.join("label_sun_altitude_deg.svg")).unwrap();
    assert!(sun.contains("no values yet: run `drivemeta run --stages sun`"), "{sun}");

    assert_exit(&catalogue.run(&["run"]), 0);
    let output = catalogue.run(&["report", "--out", out.to_str().unwrap()]);
    assert_exit(&output, 0);
    assert!(stdout(&output).contains("(17 pictures over 60 frames)"), "{}", stdout(&output));
    let html = std::fs::read_to_string(out.join("index.html")).unwrap();
    for picture in [
        "coverage.svg",
        "frames_per_trip.svg",
        "frames_per_hour.svg",
        "sun_over_day.svg",
        "map.svg",
        "weather_sources.svg",
        "label_sun_altitude_deg.svg",
        "label_visibility_km.svg",
        "label_lidar_occlusion_pct.svg",
    ] {
        assert!(html.contains(&format!("src=\"{picture}\"")), "{picture} not on the page");
        assert!(out.join(picture).exists(), "{picture} not written");
    }
    let sun = std::fs::read_to_string(out.join("label_sun_altitude_deg.svg")).unwrap();
    assert!(sun.contains("Sun altitude (60 frames)") && sun.matches("<rect").count() > 30, "{sun}");
    let weather = std::fs::read_to_string(out.join("label_temperature_c.svg")).unwrap();
    assert!(weather.contains("no values yet: run `drivemeta run --stages weather`"), "{weather}");

    if catalogue.is_postgres() {
        return; // the same pages: the browser check runs once, on SQLite
    }
    let Some(_) = chromium() else {
        assert!(std::env::var_os("CI").is_none(), "CI must install chromium (apt-get install chromium)");
        crate::skips::skip("the report's browser check: install Debian's chromium to run it (CI does)");
        return;
    };
    let page = format!("file://{}", out.join("index.html").display());
    let dom = browser(&["--dump-dom", &page], &catalogue.dir.path().join("profile-dom"));
    let dom = String::from_utf8_lossy(&dom.stdout);
    assert!(dom.contains("<title>drivemeta report: rendered 17 of 17 pictures</title>"), "{dom}");
    // A screenshot to look at (kept under target/ for people, checked here for content).
    let shot = Path::new(env!("CARGO_MANIFEST_DIR")).join("target").join("report-screenshot.png");
    let result = browser(
        &["--window-size=1280,2400", &format!("--screenshot={}", shot.display()), &page],
        &catalogue.dir.path().join("profile-shot"),
    );
    assert!(shot.exists(), "{}", String::from_utf8_lossy(&result.stderr));
    let png = std::fs::read(&shot).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    assert!(png.len() > 50_000, "a page of charts compresses to more than {} bytes", png.len());
}

fn report_for_chosen_trips_and_unknown_trips(db: Db) {
    let Some(catalogue) = TestCatalogue::on(db) else { return };
    let manifest = fixture("demo/manifest.csv");
    assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    let out = catalogue.dir.path().join("one");
    let output = catalogue.run(&["report", "--out", out.to_str().unwrap(), "--trip", "2017-12-05-noon-7c21"]);
    assert_exit(&output, 0);
    assert!(stdout(&output).contains("over 30 frames"), "{}", stdout(&output));
    let output = catalogue.run(&["report", "--out", out.to_str().unwrap(), "--trip", "nope"]);
    assert_exit(&output, 1);
    assert!(stderr(&output).contains("trip(s) not in the catalogue: nope"), "{}", stderr(&output));
}

on_both_catalogues!(report_renders_every_picture_in_a_browser, report_for_chosen_trips_and_unknown_trips);
