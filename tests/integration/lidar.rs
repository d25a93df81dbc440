//! LiDAR: readers on real sweeps and on damaged copies, and the KITTI ground truth (points
//! inside dynamic objects' 3D boxes) against the numpy oracle in tests/data/oracle.

use std::path::Path;

use drivemeta::lidar::calibration::{Box3d, KittiCalibration, dynamic_share};
use drivemeta::lidar::{SweepError, read_sweep};
use drivemeta::limits::InputLimits;

use crate::util::{fixture, shared};

const KITTI: &str = "datasets/kitti/object/training";

#[test]
fn real_pit30m_and_kitti_sweeps_read_whole() {
    let Some(pit30m) = shared("datasets/pit30m") else { return };
    for (file, points) in [("00.pcd", 53_353), ("04.pcd", 79_661), ("09.pcd", 79_165)] {
        let sweep = read_sweep(&pit30m.join(file), &InputLimits::default()).unwrap();
        assert_eq!(sweep.points.len(), points, "{file}");
        assert_eq!(sweep.intensity, None, "{file}: x y z only");
    }
    let far = read_sweep(&pit30m.join("04.pcd"), &InputLimits::default())
        .unwrap()
        .points
        .iter()
        .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt())
        .fold(0.0, f32::max);
    assert!(far > 100.0 && far <= 109.6, "04.pcd range ≤ 109.5 m: {far}");
    let Some(kitti) = shared(KITTI) else { return };
    for (frame, points) in [("000000", 115_384), ("000001", 120_268), ("000002", 126_891)] {
        let sweep = read_sweep(&kitti.join(format!("velodyne/{frame}.bin")), &InputLimits::default()).unwrap();
        assert_eq!(sweep.points.len(), points);
        let reflectance = sweep.intensity.unwrap();
        assert!(reflectance.iter().all(|r| (0.0..=1.0).contains(r)));
    }
}

#[test]
fn pit30m_npz_lz4_and_pcd_fixtures_hold_the_same_points() {
    let lz4 = read_sweep(&fixture("lidar/pit30m_04_every20.npz.lz4"), &InputLimits::default()).unwrap();
    let ascii = read_sweep(&fixture("lidar/pit30m_04_every20.pcd"), &InputLimits::default()).unwrap();
    assert_eq!(lz4.points.len(), 3_984);
    assert_eq!(lz4.points, ascii.points, "%.9g keeps float32 exactly");
    assert_eq!(lz4.points[0], [-1.199_024, 13.744_985, -0.363_447_82]);
    let Some(pit30m) = shared("datasets/pit30m/04.pcd") else { return };
    let original = read_sweep(&pit30m, &InputLimits::default()).unwrap();
    let every20: Vec<[f32; 3]> = original.points.iter().step_by(20).copied().collect();
    assert_eq!(lz4.points, every20);
}

fn damaged(dir: &Path, name: &str, bytes: &[u8]) -> SweepError {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    let error = read_sweep(&path, &InputLimits::default()).unwrap_err();
    assert!(!error.retryable(), "{error}");
    error
}

#[test]
fn damaged_sweeps_are_clear_permanent_errors() {
    let dir = tempfile::tempdir().unwrap();
    let lz4 = std::fs::read(fixture("lidar/pit30m_04_every20.npz.lz4")).unwrap();
    let pcd = std::fs::read(fixture("lidar/pit30m_04_every20.pcd")).unwrap();
    let bin: Vec<u8> = (0..400).flat_map(|i| (i as f32 * 0.25).to_le_bytes()).collect();

    let error = damaged(dir.path(), "cut.npz.lz4", &lz4[..lz4.len() / 2]).to_string();
    assert!(error.contains("LZ4"), "{error}");
    let error = damaged(dir.path(), "cut.pcd", &pcd[..pcd.len() - 100]).to_string();
    assert!(error.contains("cut short"), "{error}");
    let error = damaged(dir.path(), "cut.bin", &bin[..bin.len() - 6]).to_string();
    assert!(error.contains("cut short"), "{error}");
    let mut nan = bin.clone();
    nan[16 * 7..16 * 7 + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let error = damaged(dir.path(), "nan.bin", &nan).to_string();
    assert!(error.contains("NaN or infinite coordinate (the first is point 7"), "{error}");
    let error = damaged(dir.path(), "empty.bin", &[]).to_string();
    assert!(error.contains("no points"), "{error}");
    let error = damaged(dir.path(), "garbage.pcd", b"hello\n").to_string();
    assert!(error.contains("unknown PCD header line"), "{error}");

    let missing = read_sweep(&dir.path().join("gone.bin"), &InputLimits::default()).unwrap_err();
    assert!(missing.retryable(), "a missing file may appear: {missing}");
}

/// The oracle row of a KITTI frame: (points, dynamic points, in-view points, dynamic in view).
fn oracle(frame: &str) -> (usize, usize, usize, usize) {
    let text =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/oracle/kitti_lidar.csv")).unwrap();
    let line = text.lines().find(|l| l.starts_with(frame)).unwrap();
    let f: Vec<&str> = line.split(',').collect();
    (f[1].parse().unwrap(), f[2].parse().unwrap(), f[4].parse().unwrap(), f[5].parse().unwrap())
}

#[test]
fn kitti_ground_truth_matches_the_numpy_oracle() {
    let Some(kitti) = shared(KITTI) else { return };
    for frame in ["000000", "000001", "000002"] {
        let sweep = read_sweep(&kitti.join(format!("velodyne/{frame}.bin")), &InputLimits::default()).unwrap();
        let calibration = KittiCalibration::parse_object(
            &std::fs::read_to_string(kitti.join(format!("calib/{frame}.txt"))).unwrap(),
            2,
        )
        .unwrap();
        let boxes =
            Box3d::parse_labels(&std::fs::read_to_string(kitti.join(format!("label_2/{frame}.txt"))).unwrap()).unwrap();
        let (share, inside) = dynamic_share(&sweep.points, &boxes, &calibration);
        let (points, dynamic, in_view, dynamic_in_view) = oracle(frame);
        assert_eq!((sweep.points.len(), inside), (points, dynamic), "{frame}");
        assert!((share - 100.0 * dynamic as f64 / points as f64).abs() < 1e-9);
        let (width, height) = if frame == "000000" { (1224, 370) } else { (1242, 375) };
        let viewed: Vec<bool> =
            sweep.points.iter().map(|p| calibration.project(p.map(f64::from), width, height).is_some()).collect();
        assert_eq!(viewed.iter().filter(|&&v| v).count(), in_view, "{frame}");
        // Every point in view back-projects from its pixel and depth to where it was.
        for point in sweep.points.iter().map(|p| p.map(f64::from)) {
            if let Some(seen) = calibration.project(point, width, height) {
                let back = calibration.back_project(seen.u, seen.v, seen.depth).unwrap();
                let error = point.iter().zip(back).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt();
                assert!(error < 1e-6, "{frame}: {point:?} came back as {back:?}");
            }
        }
        let dynamic_viewed = sweep
            .points
            .iter()
            .zip(&viewed)
            .filter(|(p, v)| {
                **v && boxes.iter().any(|b| {
                    drivemeta::lidar::calibration::DYNAMIC_KITTI_TYPES.contains(&b.kind.as_str())
                        && b.contains_rect(calibration.velo_to_rect(p.map(f64::from)))
                })
            })
            .count();
        assert_eq!(dynamic_viewed, dynamic_in_view, "{frame}");
    }
}

#[test]
fn the_pedestrian_of_kitti_000000_by_hand() {
    // label_2/000000.txt: Pedestrian h 1.89 w 0.48 l 1.20 at (1.84, 1.47, 8.41), ry 0.01.
    let pedestrian = &Box3d::parse_labels(
        "Pedestrian 0.00 0 -0.20 712.40 143.00 810.73 307.92 1.89 0.48 1.20 1.84 1.47 8.41 0.01\n",
    )
    .unwrap()[0];
    // Its centre (half its height above the bottom), and just inside each face.
    assert!(pedestrian.contains_rect([1.84, 1.47 - 0.945, 8.41]));
    assert!(pedestrian.contains_rect([1.84 + 0.59, 1.0, 8.41]), "0.59 m along its 1.20 m length");
    assert!(!pedestrian.contains_rect([1.84 + 0.62, 1.0, 8.41]));
    assert!(pedestrian.contains_rect([1.84, 1.0, 8.41 + 0.23]), "0.23 m across its 0.48 m width");
    assert!(!pedestrian.contains_rect([1.84, 1.0, 8.41 + 0.26]));
    assert!(!pedestrian.contains_rect([1.84, 1.47 - 1.90, 8.41]), "above its head");
}

/// A catalogue with one LiDAR frame per file, and a configuration using a tiny range model.
fn catalogue_with_sweeps(
    files: &[std::path::PathBuf],
    model: &str,
) -> (crate::util::TestCatalogue, std::path::PathBuf) {
    let catalogue = crate::util::TestCatalogue::new();
    let mut manifest = String::from("trip_id,sensor,time,lat,lon,path,kind\n");
    for (i, file) in files.iter().enumerate() {
        manifest.push_str(&format!("trip,velo,{},40.44,-79.99,{},lidar\n", 1_500_000_000 + i, file.display()));
    }
    let manifest = catalogue.write("manifest.csv", &manifest);
    crate::util::assert_exit(&catalogue.run(&["ingest", manifest.to_str().unwrap()]), 0);
    let config = catalogue.write(
        "drivemeta.toml",
        &format!(
            "[lidar]\nfile = \"{}\"\ncard = \"{}\"\n",
            fixture(&format!("models/{model}.onnx")).display(),
            fixture(&format!("models/{model}.toml")).display()
        ),
    );
    (catalogue, config)
}

fn kitti_bin(points: &[[f32; 4]]) -> Vec<u8> {
    points.iter().flatten().flat_map(|v| v.to_le_bytes()).collect()
}

/// Eleven points in distinct pixels of the tiny card's 8 x 32 grid but one (20 m straight
/// ahead, hidden behind the point at 10 m, with no pixel near its range around it: left
/// unresolved), and one at the origin: 6 of the 10 labelled are ahead (x > 0: cars).
const HAND_SWEEP: [[f32; 4]; 12] = [
    [10.0, 0.0, 0.0, 0.3],
    [20.0, 0.0, 0.0, 0.3],
    [10.0, 3.0, 0.0, 0.3],
    [10.0, -3.0, 0.0, 0.3],
    [0.5, 10.0, 0.0, 0.3],
    [0.5, -10.0, 0.0, 0.3],
    [5.0, 5.0, 0.0, 0.3],
    [-10.0, 0.1, 0.0, 0.3],
    [-10.0, -0.1, 0.0, 0.3],
    [-5.0, 5.0, 0.0, 0.3],
    [-5.0, -5.0, 0.0, 0.3],
    [0.0, 0.0, 0.0, 0.3],
];

#[test]
fn range_model_counts_exactly_and_bad_sweeps_fail_with_reasons() {
    if !crate::image::runtime_available() {
        return;
    }
    for model in ["tiny_range_logits", "tiny_range_labels"] {
        let dir = tempfile::tempdir().unwrap();
        let hand = dir.path().join("hand.bin");
        std::fs::write(&hand, kitti_bin(&HAND_SWEEP)).unwrap();
        let cut = dir.path().join("cut.bin");
        std::fs::write(&cut, &kitti_bin(&HAND_SWEEP)[..100]).unwrap();
        let mut with_nan = HAND_SWEEP;
        with_nan[3][1] = f32::NAN;
        let nan = dir.path().join("nan.bin");
        std::fs::write(&nan, kitti_bin(&with_nan)).unwrap();
        let files = [hand, fixture("lidar/pit30m_04_every20.pcd"), cut, nan, dir.path().join("missing.bin")];
        let (catalogue, config) = catalogue_with_sweeps(&files, model);
        let output = catalogue.run(&["run", "--stages", "lidar", "--config", config.to_str().unwrap()]);
        crate::util::assert_exit(&output, 2);
        assert!(
            crate::util::stdout(&output).contains("lidar: 2 frames annotated, 3 failed"),
            "{}",
            crate::util::stdout(&output)
        );

        let rows = catalogue.query(
            "SELECT method, occlusion_pct, points, dynamic_points, sweep_points, class_counts, intensity, model, note
             FROM lidar ORDER BY frame_id",
        );
        use rusqlite::types::Value::{Integer, Null, Real, Text};
        assert_eq!(rows[0][0], Text("range-model".into()));
        assert_eq!(rows[0][1], Real(60.0), "{model}");
        assert_eq!(rows[0][2..5], [Integer(10), Integer(6), Integer(12)]);
        assert_eq!(rows[0][5], Text(r#"{"car":6,"road":4,"unresolved":1}"#.into()));
        assert_eq!(rows[0][6], Text("file".into()));
        assert_eq!(rows[0][7], Text(model.into()));
        assert_eq!(
            rows[0][8],
            Text("1 hidden point with no pixel near its range around it is left out of the share".into())
        );
        // The PCD has no intensity: filled as the card says, and recorded.
        assert_eq!(rows[1][6], Text("filled:0.5".into()));
        assert_eq!(rows[1][4], Integer(3_984));
        let labels = catalogue.query(
            "SELECT lidar_occlusion_pct, lidar_points, lidar_model FROM labels WHERE kind = 'lidar' ORDER BY frame_id",
        );
        assert_eq!(labels[0], vec![Real(60.0), Integer(10), Text(model.into())]);
        assert_eq!(labels[2], vec![Null, Null, Null], "a failed sweep has no values");

        let failures =
            catalogue.query("SELECT retryable, last_error FROM failures WHERE stage = 'lidar' ORDER BY frame_id");
        let reason = |i: usize| match &failures[i][1] {
            Text(t) => t.clone(),
            other => panic!("{other:?}"),
        };
        assert!(reason(0).contains("cut short") && failures[0][0] == Integer(0), "{}", reason(0));
        assert!(reason(1).contains("NaN or infinite coordinate (the first is point 3"), "{}", reason(1));
        assert!(failures[2][0] == Integer(1), "a missing file is retryable: {}", reason(2));
    }
}

#[test]
fn a_range_model_that_does_not_match_its_card_is_refused_before_any_sweep() {
    if !crate::image::runtime_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let hand = dir.path().join("hand.bin");
    std::fs::write(&hand, kitti_bin(&HAND_SWEEP)).unwrap();
    let (catalogue, _) = catalogue_with_sweeps(&[hand], "tiny_range_logits");
    let card = std::fs::read_to_string(fixture("models/tiny_range_logits.toml")).unwrap();
    for (edit, expected) in [
        (card.replace("height = 8", "height = 64"), "the card implies Float32[1, 5, 64, 32]"),
        (card.replace("name = \"range_image\"", "name = \"input\""), "the card's input 'input' is not an input"),
        (
            card.replace("classes = [\"unlabeled\", \"car\", \"road\"]", "classes = [\"unlabeled\", \"car\"]"),
            "has 3 classes, the card lists 2",
        ),
        (card.replace("dynamic = [\"car\"]", "dynamic = [\"truck\"]"), "groups.dynamic names 'truck'"),
    ] {
        let card = catalogue.write("card.toml", &edit);
        let config = catalogue.write(
            "bad.toml",
            &format!(
                "[lidar]\nfile = \"{}\"\ncard = \"{}\"\n",
                fixture("models/tiny_range_logits.onnx").display(),
                card.display()
            ),
        );
        let output = catalogue.run(&["run", "--stages", "lidar", "--config", config.to_str().unwrap()]);
        assert!(!output.status.success());
        assert!(crate::util::stderr(&output).contains(expected), "{expected}:\n{}", crate::util::stderr(&output));
        // `model check` says the same before any run.
        let model = fixture("models/tiny_range_logits.onnx");
        let check =
            catalogue.run(&["model", "check", "--file", model.to_str().unwrap(), "--card", card.to_str().unwrap()]);
        assert!(
            !check.status.success() && crate::util::stderr(&check).contains(expected),
            "{}",
            crate::util::stderr(&check)
        );
        assert_eq!(catalogue.count("SELECT count(*) FROM lidar") + catalogue.count("SELECT count(*) FROM failures"), 0);
    }
    let (model, card) = (fixture("models/tiny_range_logits.onnx"), fixture("models/tiny_range_logits.toml"));
    let (model, card) = (model.to_str().unwrap(), card.to_str().unwrap());
    let check = catalogue.run(&["model", "check", "--file", model, "--card", card]);
    crate::util::assert_exit(&check, 0);
    assert!(crate::util::stdout(&check).contains("matches its LiDAR card: input 'range_image' [1, 5, 8, 32]"));
    let add = catalogue.run(&["model", "add", model, "--card", card]);
    assert!(
        !add.status.success() && crate::util::stderr(&add).contains("is a LiDAR card"),
        "{}",
        crate::util::stderr(&add)
    );
}

/// Runs `command` to its end; its stdout, exit code and peak RSS (MiB), that process's own
/// (`wait4`), not the test process's other children.
fn run_measured(mut command: std::process::Command) -> (String, i32, f64) {
    use std::io::Read;
    command.stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::piped());
    // Reaped by `wait4` below, which gives its own peak RSS.
    #[allow(clippy::zombie_processes)]
    let mut child = command.spawn().unwrap();
    let (mut out, mut err) = (child.stdout.take().unwrap(), child.stderr.take().unwrap());
    let stderr = std::thread::spawn(move || {
        let mut text = String::new();
        err.read_to_string(&mut text).unwrap();
        text
    });
    let mut stdout = String::new();
    out.read_to_string(&mut stdout).unwrap();
    let (mut status, mut usage) = (0, unsafe { std::mem::zeroed::<libc::rusage>() });
    // SAFETY: the child's pid, valid pointers; the child is reaped here, not by `Child`.
    let reaped = unsafe { libc::wait4(child.id() as libc::pid_t, &mut status, 0, &mut usage) };
    assert_eq!(reaped, child.id() as libc::pid_t);
    let stderr = stderr.join().unwrap();
    assert!(libc::WIFEXITED(status), "{stderr}");
    (stdout + &stderr, libc::WEXITSTATUS(status), usage.ru_maxrss as f64 / 1024.0)
}

#[test]
fn hostile_sweeps_fail_alone_and_memory_stays_bounded() {
    if !crate::image::runtime_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, bytes: &[u8]| {
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).unwrap();
        path
    };
    let good = vec![
        write("hand.bin", &kitti_bin(&HAND_SWEEP)),
        fixture("lidar/pit30m_04_every20.pcd"),
        fixture("lidar/pit30m_04_every20.npz.lz4"),
    ];
    let xyz = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n";
    // 600 MiB of zeros in a 2.4 MB LZ4 frame: past the 256 MiB decompression limit.
    let mut encoder = lz4_flex::frame::FrameEncoder::new(Vec::new());
    let zeros = vec![0_u8; 1 << 20];
    for _ in 0..600 {
        std::io::Write::write_all(&mut encoder, &zeros).unwrap();
    }
    let bomb = encoder.finish().unwrap();
    let fifo = dir.path().join("fifo.pcd");
    let c_path = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c_path.as_ptr(), 0o600) }, 0);
    std::fs::create_dir(dir.path().join("folder.bin")).unwrap();
    let hostile = vec![
        (
            write(
                "huge_ascii.pcd",
                format!("{xyz}COUNT 1 1 1\nPOINTS 100000000000000\nDATA ascii\n1 2 3\n").as_bytes(),
            ),
            "over the limit of 10000000 (limits.max_points)",
        ),
        (
            write("count0.pcd", format!("{xyz}COUNT 0 0 0\nPOINTS 1\nDATA binary\n0123456789ab").as_bytes()),
            "has COUNT 0",
        ),
        (
            write(
                "huge_binary.pcd",
                format!("{xyz}COUNT 1 1 1\nPOINTS 1152921504606846976\nDATA binary\n0123456789ab").as_bytes(),
            ),
            "over the limit",
        ),
        (write("bomb.npz.lz4", &bomb), "expands past the limit of 268435456 bytes"),
        (std::path::PathBuf::from("/dev/zero"), "not a regular file"),
        (fifo, "not a regular file"),
        (dir.path().join("folder.bin"), "is a directory"),
    ];
    // Good and hostile frames interleaved, all in one batch.
    let mut files = Vec::new();
    for (i, (path, _)) in hostile.iter().enumerate() {
        files.push(path.clone());
        if let Some(g) = good.get(i) {
            files.push(g.clone());
        }
    }
    let (mixed, config) = catalogue_with_sweeps(&files, "tiny_range_logits");
    let (output, code, peak_mib) =
        run_measured(mixed.command(&["run", "--stages", "lidar", "--config", config.to_str().unwrap()]));
    assert_eq!(code, 2, "{output}");
    assert!(output.contains("lidar: 3 frames annotated, 7 failed"), "{output}");
    eprintln!("mixed run: peak RSS {peak_mib:.0} MiB");
    assert!(peak_mib < 1024.0, "peak RSS {peak_mib:.0} MiB");
    // One permanent failure per hostile file, naming it and why.
    for (path, why) in &hostile {
        let rows = mixed.query(&format!(
            "SELECT x.retryable, x.last_error FROM failures x JOIN frames f USING (frame_id) WHERE f.path = '{}'",
            path.display()
        ));
        assert_eq!(rows.len(), 1, "{}", path.display());
        let rusqlite::types::Value::Text(reason) = &rows[0][1] else { panic!("{rows:?}") };
        assert!(reason.contains(&path.display().to_string()) && reason.contains(why), "{reason}");
        assert_eq!(rows[0][0], rusqlite::types::Value::Integer(0), "{reason}");
    }
    // The good sweeps' rows are those of a run without the hostile ones.
    let (alone, config) = catalogue_with_sweeps(&good, "tiny_range_logits");
    crate::util::assert_exit(&alone.run(&["run", "--stages", "lidar", "--config", config.to_str().unwrap()]), 0);
    let rows = |catalogue: &crate::util::TestCatalogue| {
        catalogue.query(
            "SELECT f.path, l.occlusion_pct, l.points, l.dynamic_points, l.sweep_points, l.class_counts, l.note
             FROM lidar l JOIN frames f USING (frame_id) ORDER BY f.path",
        )
    };
    assert_eq!(rows(&mixed), rows(&alone));
}
