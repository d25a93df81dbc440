//! LiDAR occlusion by the camera method against ground truth on every KITTI object frame in
//! ../shared: the share of in-view points inside the 3D boxes of dynamic objects (the numpy
//! oracle, tests/data/oracle/kitti_lidar.csv), for three image inputs:
//!
//! - the 2D boxes of KITTI's own labels (label_2), as a perfect detector would give them;
//! - the real SSD MobileNet v2 detector (../shared/models), run by ONNX Runtime;
//! - generated masks: a quarter-resolution label map (the output of a SegFormer-like model)
//!   made from where the object's points fall, grown by an output pixel, so that the mask is
//!   coarse at its edges and bleeds onto what lies behind, as real masks do.
//!
//! Each is counted with the depth gate and without it (the method before it). Run with
//! `cargo test --test integration lidar_accuracy -- --nocapture` to print the table docs/lidar.md
//! quotes; set `DRIVEMETA_KITTI_OBJECT` to another KITTI `object/training` folder to measure on
//! its frames.

use std::path::Path;

use drivemeta::lidar::calibration::{Box3d, DYNAMIC_KITTI_TYPES, KittiCalibration};
use drivemeta::lidar::camera::{CameraCount, CameraLabeller, count_through_cameras};
use drivemeta::lidar::depth_gate::{DepthGate, ObjectPrior, prior_for_class};
use drivemeta::limits::InputLimits;
use drivemeta::model::{Card, LoadedModel, SessionOptions};
use drivemeta::vision::coverage::{NO_CLASS, PixelBox};
use drivemeta::vision::{ClassMap, PixelRect, Tile};

use crate::util::shared;

const KITTI: &str = "datasets/kitti/object/training";

/// One KITTI object frame: its sweep, camera-2 calibration and image size, and its labels.
struct KittiFrame {
    name: String,
    points: Vec<[f32; 3]>,
    calibration: KittiCalibration,
    width: u32,
    height: u32,
    /// Dynamic objects: type, 2D box (float32, as a model would give it), 3D box.
    objects: Vec<(String, [f64; 4], Box3d)>,
    /// The oracle's in-view points and in-view points inside the dynamic 3D boxes.
    truth: (u64, u64),
}

fn png_size(path: &Path) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap();
    let at = |i: usize| u32::from_be_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
    (at(16), at(20))
}

fn frames(kitti: &Path) -> Vec<KittiFrame> {
    let oracle =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/oracle/kitti_lidar.csv"))
            .unwrap();
    let mut names: Vec<String> = std::fs::read_dir(kitti.join("velodyne"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().trim_end_matches(".bin").to_string())
        .collect();
    names.sort();
    names
        .into_iter()
        .map(|name| {
            let sweep =
                drivemeta::lidar::read_sweep(&kitti.join(format!("velodyne/{name}.bin")), &InputLimits::default())
                    .unwrap();
            let calib = std::fs::read_to_string(kitti.join(format!("calib/{name}.txt"))).unwrap();
            let calibration = KittiCalibration::parse_object(&calib, 2).unwrap();
            let (width, height) = png_size(&kitti.join(format!("image_2/{name}.png")));
            let labels = std::fs::read_to_string(kitti.join(format!("label_2/{name}.txt"))).unwrap();
            let boxes = Box3d::parse_labels(&labels).unwrap();
            let objects = labels
                .lines()
                .filter(|l| !l.trim().is_empty())
                .zip(boxes)
                .filter(|(_, b)| DYNAMIC_KITTI_TYPES.contains(&b.kind.as_str()))
                .map(|(line, b)| {
                    let f: Vec<f64> =
                        line.split_whitespace().skip(4).take(4).map(|v| v.parse::<f32>().unwrap() as f64).collect();
                    (b.kind.clone(), [f[0], f[1], f[2], f[3]], b)
                })
                .collect();
            let mut frame =
                KittiFrame { name, points: sweep.points, calibration, width, height, objects, truth: (0, 0) };
            frame.truth = truth(&frame);
            // The frames the numpy oracle covers must agree with it point for point.
            if let Some(row) = oracle.lines().find(|l| l.starts_with(&format!("{},", frame.name))) {
                let f: Vec<&str> = row.split(',').collect();
                assert_eq!(
                    frame.truth,
                    (f[4].parse().unwrap(), f[5].parse().unwrap()),
                    "{}: truth vs oracle",
                    frame.name
                );
            }
            frame
        })
        .collect()
}

/// In-view points (camera 2), and those of them inside a dynamic object's 3D box.
fn truth(frame: &KittiFrame) -> (u64, u64) {
    let mut counts = (0, 0);
    for point in &frame.points {
        let velo = point.map(f64::from);
        if frame.calibration.project(velo, frame.width, frame.height).is_some() {
            counts.0 += 1;
            let rect = frame.calibration.velo_to_rect(velo);
            counts.1 += u64::from(frame.objects.iter().any(|(_, _, b)| b.contains_rect(rect)));
        }
    }
    counts
}

/// The KITTI object training folder: ../shared's, or `DRIVEMETA_KITTI_OBJECT` (any folder with
/// `velodyne`, `calib`, `label_2` and `image_2`) to measure on more frames.
fn kitti_folder() -> Option<std::path::PathBuf> {
    match std::env::var_os("DRIVEMETA_KITTI_OBJECT") {
        Some(folder) => Some(folder.into()),
        None => shared(KITTI),
    }
}

/// The classes of the label_2 and mask inputs: KITTI's dynamic types, by index.
fn kitti_prior(class: u32) -> Option<ObjectPrior> {
    DYNAMIC_KITTI_TYPES.get(class as usize).map(|kind| prior_for_class(kind))
}

fn class_of(kind: &str) -> u32 {
    DYNAMIC_KITTI_TYPES.iter().position(|k| *k == kind).unwrap() as u32
}

fn label_2_boxes(frame: &KittiFrame) -> ClassMap {
    let mut map = ClassMap::new(frame.width, frame.height);
    let boxes: Vec<PixelBox> = frame
        .objects
        .iter()
        .map(|(kind, [x0, y0, x1, y1], _)| PixelBox {
            x0: *x0,
            y0: *y0,
            x1: *x1,
            y1: *y1,
            score: 1.0,
            class: class_of(kind),
        })
        .collect();
    map.set_boxes(&boxes);
    map
}

/// A quarter-resolution label map (the output of a SegFormer-like model): the output pixels that
/// the points inside each dynamic object's 3D box fall in, grown by one output pixel on every
/// side. The growth closes the gaps between LiDAR rows and is the mask's bleed: a rim of 4 frame
/// pixels onto whatever lies beside and behind the object.
fn truth_masks(frame: &KittiFrame) -> ClassMap {
    let (out_w, out_h) = (frame.width.div_ceil(4) as usize, frame.height.div_ceil(4) as usize);
    let mut seeds = vec![NO_CLASS; out_w * out_h];
    for point in &frame.points {
        let velo = point.map(f64::from);
        let Some(at) = frame.calibration.project(velo, frame.width, frame.height) else { continue };
        let rect = frame.calibration.velo_to_rect(velo);
        if let Some((kind, _, _)) = frame.objects.iter().find(|(_, _, b)| b.contains_rect(rect)) {
            seeds[(at.v / 4.0) as usize * out_w + (at.u / 4.0) as usize] = class_of(kind);
        }
    }
    let mut labels = seeds.clone();
    for row in 0..out_h {
        for column in 0..out_w {
            let class = seeds[row * out_w + column];
            if class == NO_CLASS {
                continue;
            }
            for r in row.saturating_sub(1)..(row + 2).min(out_h) {
                for c in column.saturating_sub(1)..(column + 2).min(out_w) {
                    if labels[r * out_w + c] == NO_CLASS {
                        labels[r * out_w + c] = class;
                    }
                }
            }
        }
    }
    let whole = PixelRect { x: 0, y: 0, width: frame.width, height: frame.height };
    let tile = Tile { source: whole, content: whole };
    let mut map = ClassMap::new(frame.width, frame.height);
    map.add_label_map(&tile, &labels, out_w, out_h, (out_w as u32 * 4, out_h as u32 * 4));
    map
}

fn share(count: &CameraCount) -> f64 {
    100.0 * count.dynamic as f64 / count.in_view as f64
}

/// Gated and ungated shares of one frame through one class map.
fn shares(frame: &KittiFrame, map: &ClassMap, prior: &dyn Fn(u32) -> Option<ObjectPrior>) -> (f64, f64) {
    let labeller = CameraLabeller { calibration: &frame.calibration, map };
    let gated = count_through_cameras(&frame.points, &[labeller], prior, &DepthGate::default());
    let ungated =
        count_through_cameras(&frame.points, &[labeller], prior, &DepthGate { enabled: false, ..DepthGate::default() });
    assert_eq!(gated.in_view, frame.truth.0, "{}: in-view points differ from the oracle's", frame.name);
    (share(&gated), share(&ungated))
}

/// The gated share (percent) and dynamic points of one frame through its label_2 boxes, as the
/// library counts them (the end-to-end test compares the stage's row with it).
pub fn label_2_share(kitti: &Path, name: &str) -> (f64, u64) {
    let frame = frames(kitti).into_iter().find(|f| f.name == name).expect("the frame");
    let map = label_2_boxes(&frame);
    let labeller = CameraLabeller { calibration: &frame.calibration, map: &map };
    let count = count_through_cameras(&frame.points, &[labeller], kitti_prior, &DepthGate::default());
    (share(&count), count.dynamic)
}

#[test]
fn lidar_accuracy_of_the_camera_method_on_kitti_against_3d_box_truth() {
    let Some(kitti) = kitti_folder() else { return };
    let frames = frames(&kitti);
    assert!(!frames.is_empty());
    let ssd = if crate::image::runtime_available() {
        let model = shared("models/ssd_mobilenet_v2_coco.onnx").expect("the SSD is in ../shared with KITTI");
        let card =
            Card::from_file(&Path::new(env!("CARGO_MANIFEST_DIR")).join("cards/ssd_mobilenet_v2_coco.toml")).unwrap();
        Some(LoadedModel::open(&model, card, None, SessionOptions::default(), 1, 1).unwrap())
    } else {
        None
    };
    println!("| frame | truth % | label_2 boxes | gated | SSD | gated | masks | gated |");
    println!("|---|---|---|---|---|---|---|---|");
    let mut ssd_errors = Vec::new();
    let mut ungated_box_errors = Vec::new();
    for frame in &frames {
        let truth = 100.0 * frame.truth.1 as f64 / frame.truth.0 as f64;
        let (boxes, boxes_ungated) = shares(frame, &label_2_boxes(frame), &kitti_prior);
        let (masks, masks_ungated) = shares(frame, &truth_masks(frame), &kitti_prior);
        let ssd_cells = match &ssd {
            Some(model) => {
                let bytes = std::fs::read(kitti.join(format!("image_2/{}.png", frame.name))).unwrap();
                let image = drivemeta::vision::decode::decode(&bytes).unwrap();
                let map = model.segment(&image, &mut fast_image_resize::Resizer::new(), true).unwrap().class_map;
                let card = &model.card;
                let prior = |class: u32| {
                    card.dynamic
                        .get(class as usize)
                        .copied()
                        .unwrap_or(false)
                        .then(|| prior_for_class(&card.class_key(class as usize)))
                };
                let (gated, ungated) = shares(frame, &map.unwrap(), &prior);
                ssd_errors.push((gated - truth).abs());
                format!("{ungated:.3} | {gated:.3}")
            }
            None => "- | -".into(),
        };
        ungated_box_errors.push((boxes_ungated - truth).abs());
        println!(
            "| {} | {truth:.3} | {boxes_ungated:.3} | {boxes:.3} | {ssd_cells} | {masks_ungated:.3} | {masks:.3} |",
            frame.name
        );
        // The targets: perfect boxes within 1.0 pp of the truth on every frame (goal
        // 0.3 pp); the masks likewise.
        assert!((boxes - truth).abs() <= 1.0, "{}: label_2 boxes {boxes:.3} % vs truth {truth:.3} %", frame.name);
        assert!((masks - truth).abs() <= 1.0, "{}: masks {masks:.3} % vs truth {truth:.3} %", frame.name);
    }
    if !ssd_errors.is_empty() {
        let mean = ssd_errors.iter().sum::<f64>() / ssd_errors.len() as f64;
        println!("SSD mean absolute error: {mean:.3} pp");
        assert!(mean <= 2.0, "SSD mean error {mean:.3} pp");
    }
    let ungated = ungated_box_errors.iter().cloned().fold(0.0, f64::max);
    println!("label_2 boxes without the gate: worst error {ungated:.3} pp");
}

/// The range method's own bias, apart from any model: with perfect pixel labels (each pixel
/// labelled as the point that won it truly is), how far the share of dynamic points lands from
/// the truth when hidden points take their pixel's label, and when their neighbours vote.
#[test]
fn range_method_bias_with_perfect_pixel_labels_on_kitti() {
    use drivemeta::lidar::range_image::{HiddenPoints, RangeImageSpec};
    let Some(kitti) = shared(KITTI) else { return };
    let mut wrong = (0, 0);
    println!("| frame | hidden points | truth % | pixel's label % (wrong) | neighbours' vote % (wrong) | unresolved |");
    println!("|---|---|---|---|---|---|");
    for frame in frames(&kitti) {
        let truth: Vec<bool> = frame
            .points
            .iter()
            .map(|p| {
                let rect = frame.calibration.velo_to_rect(p.map(f64::from));
                frame.objects.iter().any(|(_, _, b)| b.contains_rect(rect))
            })
            .collect();
        let image = RangeImageSpec::default().project(&frame.points, None, 0.0);
        let labels: Vec<u32> = image.winner.iter().map(|&w| u32::from(w != u32::MAX && truth[w as usize])).collect();
        let projected = image.pixel_of_point.iter().filter(|&&p| p != u32::MAX).count();
        let hidden = (0..frame.points.len())
            .filter(|&i| {
                image.pixel_of_point[i] != u32::MAX && image.winner[image.pixel_of_point[i] as usize] != i as u32
            })
            .count();
        let true_pct = 100.0
            * truth.iter().zip(&image.pixel_of_point).filter(|(t, p)| **t && **p != u32::MAX).count() as f64
            / projected as f64;
        // The share, the points labelled against their truth, and the points left unresolved.
        let share = |how: &HiddenPoints| {
            let labelled = image.resolve_hidden(&frame.points, &labels, how);
            let resolved = labelled.iter().flatten().count();
            let dynamic = labelled.iter().flatten().filter(|l| **l == 1).count();
            let wrong = labelled.iter().zip(&truth).filter(|(l, t)| l.is_some_and(|l| (l == 1) != **t)).count();
            (100.0 * dynamic as f64 / resolved as f64, wrong, projected - resolved)
        };
        let (pixel, pixel_wrong, _) = share(&HiddenPoints { vote: false, ..HiddenPoints::default() });
        let (voted, voted_wrong, unresolved) = share(&HiddenPoints::default());
        println!(
            "| {} | {hidden} ({:.1} %) | {true_pct:.3} | {pixel:.3} ({pixel_wrong}) | {voted:.3} ({voted_wrong}) | {unresolved} |",
            frame.name,
            100.0 * hidden as f64 / projected as f64
        );
        assert!((voted - true_pct).abs() < 0.02, "{}: {voted:.3} vs {true_pct:.3}", frame.name);
        wrong.0 += pixel_wrong;
        wrong.1 += voted_wrong;
    }
    // Ground points right under a car's bumper can join the car's vote (a range within 1 m); over
    // the sweeps, the vote still mislabels far fewer points than the pixel's label.
    println!("hidden points labelled wrong: {} by their pixel's label, {} by the vote", wrong.0, wrong.1);
    assert!(wrong.1 * 2 < wrong.0, "{wrong:?}");
}
