//! The city-scale benchmark (`bench/city.py`, issue #8) cannot rot: its generator and result
//! writer pass their unit tests, and a small run of the whole benchmark (a few thousand
//! frames, every step) completes and writes its results.

use std::process::Command;

use crate::util::stderr;

/// Whether Python has what the benchmark's baselines import; CI installs them.
fn python_ready() -> bool {
    let imports = "import numpy, pvlib, skyfield, skyfield_data";
    let ok = Command::new("python3").args(["-c", imports]).output().is_ok_and(|o| o.status.success());
    if !ok {
        assert!(std::env::var_os("CI").is_none(), "CI needs: pip install -r tests/requirements.txt");
        crate::skips::skip(format!("python3 cannot `{imports}` (pip install -r tests/requirements.txt)"));
    }
    ok
}

/// Whether valgrind runs (`bench/instructions.sh` counts with it); CI installs it.
fn valgrind_installed() -> bool {
    if Command::new("valgrind").arg("--version").output().is_ok_and(|o| o.status.success()) {
        return true;
    }
    assert!(std::env::var_os("CI").is_none(), "CI needs valgrind (tests/debian-packages.txt)");
    crate::skips::skip("valgrind is not installed (tests/debian-packages.txt): bench/instructions.sh not run");
    false
}

#[test]
fn city_benchmark_unit_tests_and_a_small_run() {
    if !python_ready() || !crate::image::runtime_available() {
        return;
    }
    let root = env!("CARGO_MANIFEST_DIR");
    let output = Command::new("python3").arg(format!("{root}/bench/test_city.py")).output().unwrap();
    assert!(output.status.success(), "bench/test_city.py:\n{}", stderr(&output));

    let dir = tempfile::tempdir().unwrap();
    let results = dir.path().join("RESULTS.md");
    let output = Command::new("python3")
        .arg(format!("{root}/bench/city.py"))
        .args(["--scale", "0.0001", "--skyfield-frames", "200", "--image-frames", "40"])
        .arg("--out")
        .arg(dir.path().join("out"))
        .arg("--results")
        .arg(&results)
        .arg("--drivemeta")
        .arg(env!("CARGO_BIN_EXE_drivemeta"))
        .output()
        .unwrap();
    assert!(output.status.success(), "bench/city.py:\n{}", stderr(&output));
    let text = std::fs::read_to_string(&results).unwrap();
    for expected in
        ["| 100 | 1 |", "| 3,000 | 1 |", "## How cost grows", "bench/sun_skyfield.py", "--plan", "**extrapolated**"]
    {
        assert!(text.contains(expected), "{expected} not in:\n{text}");
    }
}

/// `bench/bounds.py` cannot rot either: on a small city it runs drivemeta's cheap steps and
/// `examples/bounds.rs` (which `cargo test` builds) and prints every step over its bound.
#[test]
fn bounds_benchmark_runs_on_a_small_city() {
    if !python_ready() {
        return;
    }
    let root = env!("CARGO_MANIFEST_DIR");
    let drivemeta = std::path::Path::new(env!("CARGO_BIN_EXE_drivemeta"));
    let bounds = drivemeta.parent().unwrap().join("examples").join("bounds");
    assert!(bounds.exists(), "{} is built by `cargo test`", bounds.display());
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    for (script, extra) in [
        ("foundation.py", vec![]),
        ("weather.py", vec!["--rounds", "1", "--as-left-by-a-command"]),
        ("bounds.py", vec!["--rounds", "1", "--bounds", bounds.to_str().unwrap()]),
    ] {
        let output = Command::new("python3")
            .arg(format!("{root}/bench/{script}"))
            .args(["--frames", "3000", "--out", out, "--drivemeta", drivemeta.to_str().unwrap()])
            .args(&extra)
            .output()
            .unwrap();
        assert!(output.status.success(), "bench/{script}:\n{}", stderr(&output));
    }
    let table = std::fs::read_to_string(dir.path().join("bounds.md")).unwrap();
    for step in ["| ingest |", "| sun |", "| weather |"] {
        let line = table.lines().find(|l| l.starts_with(step)).unwrap_or_else(|| panic!("{step} in {table}"));
        // drivemeta's time, the bound's, and the ratio (the median of the rounds' own, then
        // each round's: one here), all numbers.
        let cells: Vec<&str> = line.split('|').map(str::trim).collect();
        assert!(cells[2].ends_with(" s") && cells[3].ends_with(" s"), "{line}");
        let (median, each) =
            cells[4].strip_suffix(')').and_then(|c| c.split_once("x (")).unwrap_or_else(|| panic!("{line}"));
        assert!(median.parse::<f64>().is_ok() && each.parse::<f64>().is_ok(), "{line}");
    }
    // The weather rows' categories as integers, measured beside the rows as they are.
    let coded = table.lines().find(|l| l.starts_with("| (weather rows, each way")).unwrap_or_else(|| panic!("{table}"));
    assert!(coded.contains("condition, road_surface") && coded.ends_with(" s less |"), "{coded}");

    // `bench/stage_alone.sh` on the same city, a build against itself: each run's times, then
    // the medians and the per-round ratio.
    for stage in ["sun", "weather"] {
        let output = Command::new(format!("{root}/bench/stage_alone.sh"))
            .args([stage, "2"])
            .args([drivemeta, drivemeta])
            .env("OUT", out)
            .env("FRAMES", "3000")
            .output()
            .unwrap();
        assert!(output.status.success(), "bench/stage_alone.sh {stage}:\n{}", stderr(&output));
        let text = String::from_utf8_lossy(&output.stdout);
        assert_eq!(text.lines().filter(|l| l.starts_with("round ")).count(), 4, "{text}");
        let summary: Vec<&str> = text.lines().filter(|l| l.contains(": median wall ")).collect();
        assert_eq!(summary.len(), 2, "{text}");
        let ratio = summary[1].rsplit_once("median ").and_then(|(_, r)| r.split_once(' ')).map(|(r, _)| r);
        assert!(ratio.is_some_and(|r| r.parse::<f64>().is_ok()), "{text}");
    }

    // `bench/instructions.sh` on the same city: each step's instructions, in millions and per
    // frame (valgrind: tests/debian-packages.txt).
    if !valgrind_installed() {
        return;
    }
    let manifest = dir.path().join("manifest-3000.csv");
    let output = Command::new(format!("{root}/bench/instructions.sh"))
        .args(["--out", out])
        .arg(&manifest)
        .arg(drivemeta)
        .output()
        .unwrap();
    assert!(output.status.success(), "bench/instructions.sh:\n{}", stderr(&output));
    let text = String::from_utf8_lossy(&output.stdout);
    let line = text.lines().find(|l| l.starts_with(drivemeta.to_str().unwrap())).unwrap_or_else(|| panic!("{text}"));
    let counts: Vec<(u64, u64)> = ["ingest", "sun", "weather"]
        .iter()
        .map(|step| {
            let after = line.split_once(&format!(" {step} ")).unwrap_or_else(|| panic!("{step}: {line}")).1;
            let (millions, per_frame) = after.split_once(" (").unwrap_or_else(|| panic!("{line}"));
            let per_frame = per_frame.split_once(')').unwrap_or_else(|| panic!("{line}")).0;
            (
                millions.parse().unwrap_or_else(|_| panic!("{line}")),
                per_frame.parse().unwrap_or_else(|_| panic!("{line}")),
            )
        })
        .collect();
    for (millions, per_frame) in counts {
        // Start-up alone is tens of millions; the per-frame figure is the count over 3,000.
        assert!(millions > 10 && per_frame == millions * 1_000_000 / 3000, "{line}");
    }
}
