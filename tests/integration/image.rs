//! The image stage end to end: tiny generated models with known answers for every output
//! kind and layout and resize policy, bad models refused before any frame is touched, bad
//! files recorded as failures, blank frames flagged, and the real SSD detector on KITTI.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use rusqlite::types::Value;

use crate::util::{TestCatalogue, assert_exit, fixture, shared, stderr, stdout};

const RED: [u8; 3] = [255, 0, 0]; // car
const ORANGE: [u8; 3] = [255, 128, 0]; // traffic_cone
const GREY: [u8; 3] = [128, 128, 128]; // road

/// Whether the ONNX Runtime library can be found; CI requires it (`.ci/run` installs it).
pub(crate) fn runtime_available() -> bool {
    static AVAILABLE: OnceLock<bool> = OnceLock::new();
    let available = *AVAILABLE.get_or_init(|| {
        let catalogue = TestCatalogue::new();
        let model = fixture("models/palette_labels_nhwc.onnx");
        let card = fixture("models/palette_labels_nhwc.toml");
        let output = catalogue.run(&["model", "check", "--file", path(&model), "--card", path(&card)]);
        if output.status.success() {
            return true;
        }
        let error = stderr(&output);
        assert!(error.contains("ONNX Runtime not available"), "model check failed for another reason:\n{error}");
        assert!(
            std::env::var_os("CI").is_none(),
            "CI needs the ONNX Runtime (pip install -r tests/requirements.txt):\n{error}"
        );
        eprintln!("{error}");
        false
    });
    if !available {
        crate::skips::skip("the ONNX Runtime is not installed (pip install -r tests/requirements.txt)");
    }
    available
}

fn path(p: &Path) -> &str {
    p.to_str().expect("UTF-8 test paths")
}

/// An image painted column by column: car red on the left half, traffic-cone orange on the
/// next quarter, road grey on the last quarter.
fn split_frame(width: u32, height: u32) -> image::RgbImage {
    image::RgbImage::from_fn(width, height, |x, _| {
        image::Rgb(if x < width / 2 {
            RED
        } else if x < width * 3 / 4 {
            ORANGE
        } else {
            GREY
        })
    })
}

fn save(image: &image::RgbImage, file: &Path) {
    image.save(file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
}

/// A catalogue with one camera frame per file, in order.
fn catalogue_with_images(files: &[PathBuf]) -> TestCatalogue {
    let catalogue = TestCatalogue::new();
    let mut manifest = String::from("trip_id,sensor,time,lat,lon,path,kind\n");
    for (i, file) in files.iter().enumerate() {
        manifest.push_str(&format!("trip,cam,{},40.44,-79.99,{},image\n", 1_500_000_000 + i, file.display()));
    }
    let manifest = catalogue.write("manifest.csv", &manifest);
    assert_exit(&catalogue.run(&["ingest", path(&manifest)]), 0);
    catalogue
}

/// Registers a fixture model (optionally with an edited card) and returns the config path.
fn register(catalogue: &TestCatalogue, model: &str, edit_card: impl Fn(String) -> String) -> PathBuf {
    register_with_card(catalogue, model, model, edit_card)
}

/// The same, with the card of another fixture model (`card`).
fn register_with_card(
    catalogue: &TestCatalogue,
    model: &str,
    card: &str,
    edit_card: impl Fn(String) -> String,
) -> PathBuf {
    let card_text = edit_card(std::fs::read_to_string(fixture(&format!("models/{card}.toml"))).unwrap());
    let card = catalogue.write(&format!("{card}.toml"), &card_text);
    let output = catalogue.run(&[
        "model",
        "add",
        path(&fixture(&format!("models/{model}.onnx"))),
        "--card",
        path(&card),
        "--replace",
    ]);
    assert_exit(&output, 0);
    let name = card_text.lines().find_map(|l| l.strip_prefix("name = ")).unwrap().trim_matches('"').to_string();
    catalogue.write("drivemeta.toml", &format!("[image]\nmodel = \"{name}\"\n"))
}

fn run_image(catalogue: &TestCatalogue, config: &Path) -> std::process::Output {
    catalogue.run(&["run", "--stages", "image", "--config", path(config)])
}

/// (occlusion_pct, construction_pct, class_fractions) per frame, in frame order.
fn results(catalogue: &TestCatalogue) -> Vec<(Option<f64>, Option<f64>, serde_json::Value)> {
    catalogue
        .query("SELECT occlusion_pct, construction_pct, class_fractions FROM image ORDER BY frame_id")
        .into_iter()
        .map(|row| {
            let real = |v: &Value| match v {
                Value::Real(r) => Some(*r),
                Value::Null => None,
                other => panic!("not a real: {other:?}"),
            };
            let fractions = match &row[2] {
                Value::Text(text) => serde_json::from_str(text).unwrap(),
                _ => serde_json::Value::Null,
            };
            (real(&row[0]), real(&row[1]), fractions)
        })
        .collect()
}

fn assert_close(actual: f64, expected: f64, what: &str) {
    assert!((actual - expected).abs() < 1e-9, "{what}: {actual} != {expected}");
}

/// One tiny model run on the split frame, and what it must give.
struct Case {
    model: &'static str,
    edit: Edit,
    occlusion: f64,
    construction: Option<f64>,
    fractions: &'static [(&'static str, f64)],
}

/// How the test changes the model's card.
#[derive(Clone, Copy)]
enum Edit {
    None,
    Resize(&'static str),
}

#[test]
fn every_output_kind_layout_and_policy_gives_the_known_shares() {
    if !runtime_available() {
        return;
    }
    const SPLIT: &[(&str, f64)] = &[("car", 0.5), ("traffic_cone", 0.25), ("road", 0.25)];
    const BOXES: &[(&str, f64)] = &[("car", 0.25), ("person", 0.1875)];
    let cases = [
        Case {
            model: "palette_logits_nchw",
            edit: Edit::None,
            occlusion: 50.0,
            construction: Some(25.0),
            fractions: SPLIT,
        },
        Case {
            model: "palette_logits_half_nchw",
            edit: Edit::None,
            occlusion: 50.0,
            construction: Some(25.0),
            fractions: SPLIT,
        },
        Case {
            model: "palette_labels_nhwc",
            edit: Edit::None,
            occlusion: 50.0,
            construction: Some(25.0),
            fractions: SPLIT,
        },
        // Two 32x32 tiles, no resampling at all.
        Case {
            model: "palette_labels_nhwc",
            edit: Edit::Resize("tiles"),
            occlusion: 50.0,
            construction: Some(25.0),
            fractions: SPLIT,
        },
        // Letterboxed into rows 8..24; the black padding would read as "building" if counted.
        Case {
            model: "palette_logits_nchw",
            edit: Edit::Resize("letterbox"),
            occlusion: 50.0,
            construction: Some(25.0),
            fractions: SPLIT,
        },
        // Sliding windows at the frame's own scale, logits summed where they overlap: two
        // 32x32 windows (full-resolution logits), then half-resolution logits (stride 2)
        // with half-window overlap: the same shares, exactly.
        Case {
            model: "palette_logits_nchw",
            edit: Edit::Resize("sliding"),
            occlusion: 50.0,
            construction: Some(25.0),
            fractions: SPLIT,
        },
        Case {
            model: "palette_logits_half_nchw",
            // The policy's line, then the overlap on the next (the closing quote is a comment).
            edit: Edit::Resize("sliding\"\noverlap = 0.5\nmax_logits_mib = 1 #"),
            occlusion: 50.0,
            construction: Some(25.0),
            fractions: SPLIT,
        },
        // Instance masks: car and cone instances only (road is no instance).
        Case {
            model: "palette_masks",
            edit: Edit::None,
            occlusion: 50.0,
            construction: Some(25.0),
            fractions: &[("car", 0.5), ("traffic_cone", 0.25)],
        },
        // Constant boxes: car (0,0)-(32,16) px over person (16,8)-(48,24): union 896 of 2048 px.
        Case { model: "palette_boxes", edit: Edit::None, occlusion: 43.75, construction: None, fractions: BOXES },
        Case {
            model: "palette_boxes",
            edit: Edit::Resize("tiles"),
            occlusion: 43.75,
            construction: None,
            fractions: BOXES,
        },
    ];
    let dir = tempfile::tempdir().unwrap();
    // PNG and lossless WebP hold the colours exactly.
    let png = dir.path().join("split.png");
    let webp = dir.path().join("split.webp");
    save(&split_frame(64, 32), &png);
    save(&split_frame(64, 32), &webp);
    for Case { model, edit, occlusion, construction, fractions } in cases {
        let catalogue = catalogue_with_images(&[png.clone(), webp.clone()]);
        let config = register(&catalogue, model, |card| match edit {
            Edit::None => card,
            Edit::Resize(policy) => card.replace("resize = \"stretch\"", &format!("resize = \"{policy}\"")),
        });
        let output = run_image(&catalogue, &config);
        assert_exit(&output, 0);
        let rows = results(&catalogue);
        assert_eq!(rows.len(), 2, "{model}");
        for (got_occlusion, got_construction, got_fractions) in rows {
            assert_close(got_occlusion.unwrap(), occlusion, &format!("{model} occlusion"));
            match (got_construction, construction) {
                (Some(got), Some(want)) => assert_close(got, want, &format!("{model} construction")),
                (None, None) => {}
                other => panic!("{model} construction: {other:?}"),
            }
            let object = got_fractions.as_object().unwrap();
            assert_eq!(object.len(), fractions.len(), "{model}: {got_fractions}");
            for (class, share) in fractions {
                assert_close(object[*class].as_f64().unwrap(), *share, &format!("{model} {class}"));
            }
        }
        if construction.is_none() {
            let note: String = catalogue
                .connection()
                .query_row("SELECT construction_note FROM image LIMIT 1", [], |r| r.get(0))
                .unwrap();
            assert!(note.contains("has no construction classes"), "{note}");
        }
        // The labels view carries the stage's columns, and the model's identity.
        let labelled = catalogue
            .count("SELECT count(*) FROM labels WHERE image_occlusion_pct IS NOT NULL AND image_model IS NOT NULL");
        assert_eq!(labelled, 2, "{model}");
    }
}

#[test]
fn jpeg_frames_come_close() {
    if !runtime_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let jpeg = dir.path().join("split.jpg");
    save(&split_frame(256, 128), &jpeg);
    let catalogue = catalogue_with_images(&[jpeg]);
    let config = register(&catalogue, "palette_logits_nchw", |c| c);
    assert_exit(&run_image(&catalogue, &config), 0);
    let (occlusion, construction, _) = results(&catalogue).remove(0);
    // JPEG blurs colour edges a little: within one output column (1/32 = 3.1 %).
    assert!((occlusion.unwrap() - 50.0).abs() <= 3.2, "{occlusion:?}");
    assert!((construction.unwrap() - 25.0).abs() <= 3.2, "{construction:?}");
}

#[test]
fn bad_files_fail_with_reasons_blank_frames_are_flagged_and_a_rerun_retries() {
    if !runtime_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.png");
    save(&split_frame(64, 32), &good);
    let blank = dir.path().join("blank.webp");
    save(&image::RgbImage::from_pixel(64, 32, image::Rgb([253, 253, 253])), &blank);
    let truncated = dir.path().join("truncated.webp");
    let bytes = std::fs::read(webp_of(dir.path())).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let corrupt = dir.path().join("corrupt.jpg");
    std::fs::write(&corrupt, b"this is not a picture at all").unwrap();
    let wrong_size = dir.path().join("wrong_size.png");
    save(&split_frame(32, 32), &wrong_size);
    let missing = dir.path().join("arrives_later.png");
    let catalogue = catalogue_with_images(&[good, blank, truncated, corrupt, wrong_size, missing.clone()]);
    register(&catalogue, "palette_labels_nhwc", |c| c);
    let config = catalogue.write("drivemeta.toml", "[image]\nmodel = \"palette_labels\"\nexpected_size = [64, 32]\n");

    let output = run_image(&catalogue, &config);
    assert_exit(&output, 2);
    let failures =
        catalogue.query("SELECT frame_id, retryable, last_error FROM failures WHERE stage = 'image' ORDER BY frame_id");
    let reasons: Vec<String> =
        failures.iter().map(|r| if let Value::Text(t) = &r[2] { t.clone() } else { panic!() }).collect();
    assert_eq!(reasons.len(), 4, "{reasons:#?}");
    assert!(reasons[0].contains("truncated WebP"), "{}", reasons[0]);
    assert!(reasons[1].contains("not a JPEG, PNG or WebP"), "{}", reasons[1]);
    assert!(reasons[2].contains("is 32x32") && reasons[2].contains("64x32"), "{}", reasons[2]);
    assert!(reasons[3].contains("file not found"), "{}", reasons[3]);
    assert_eq!(failures[3][1], Value::Integer(1), "a missing file is retryable");
    assert_eq!(failures[0][1], Value::Integer(0), "a truncated file is not");
    // The blank frame has a row, flagged, with no occlusion; no wrong value was written.
    let blank_row =
        catalogue.query("SELECT blank, occlusion_pct, class_fractions, note, mean_value FROM image WHERE frame_id = 2");
    assert_eq!(blank_row[0][0], Value::Integer(1));
    assert_eq!(blank_row[0][1], Value::Null);
    assert_eq!(blank_row[0][2], Value::Null);
    assert!(matches!(&blank_row[0][3], Value::Text(t) if t.contains("blank frame")), "{blank_row:?}");
    assert_eq!(catalogue.count("SELECT count(*) FROM image"), 2);
    assert!(stderr(&output).contains("failed"), "{}", stderr(&output));

    // The missing file arrives: the next run picks it up (and only it).
    save(&split_frame(64, 32), &missing);
    let output = run_image(&catalogue, &config);
    assert_exit(&output, 0);
    assert_eq!(catalogue.count("SELECT count(*) FROM image"), 3);
    assert_eq!(catalogue.count("SELECT count(*) FROM image WHERE frame_id = 6 AND occlusion_pct = 50.0"), 1);
}

/// Frames of every kind in one batch: measured ones of different content, an unreadable one
/// and a blank one between them, so that stacked calls straddle frames and skip the two.
fn mixed_frames(dir: &Path) -> Vec<PathBuf> {
    let plain = |rgb: [u8; 3]| Some(image::RgbImage::from_pixel(64, 32, image::Rgb(rgb)));
    let files = [
        ("split.png", Some(split_frame(64, 32))),
        ("yellow.png", plain([255, 255, 0])),
        ("corrupt.png", None),
        ("dark.png", plain([40, 40, 40])),
        ("white.png", plain([255, 255, 255])),
        ("split.webp", Some(split_frame(64, 32))),
        ("yellow.webp", plain([255, 255, 0])),
    ];
    files
        .into_iter()
        .map(|(name, image)| {
            let file = dir.join(name);
            match image {
                Some(image) => save(&image, &file),
                None => std::fs::write(&file, b"not a picture").unwrap(),
            }
            file
        })
        .collect()
}

/// Every column of the image table, and the failures, by frame.
fn image_rows(catalogue: &TestCatalogue) -> (Vec<Vec<Value>>, Vec<Vec<Value>>) {
    let rows = catalogue.query("SELECT * FROM image ORDER BY frame_id");
    let failures = catalogue.query("SELECT frame_id, last_error FROM failures WHERE stage = 'image' ORDER BY frame_id");
    (rows, failures)
}

#[test]
fn stacked_session_calls_give_every_frame_its_own_result() {
    if !runtime_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let files = mixed_frames(dir.path());
    let run = |model: &str, card: &str, edit: &dyn Fn(String) -> String, settings: &str| {
        let catalogue = catalogue_with_images(&files);
        let config = register_with_card(&catalogue, model, card, edit);
        let text = std::fs::read_to_string(&config).unwrap();
        let config = catalogue.write("drivemeta.toml", &format!("{text}batch_size = 7\n{settings}"));
        assert_exit(&run_image(&catalogue, &config), 2);
        (image_rows(&catalogue), results(&catalogue))
    };
    let same = |card: String| card;

    // Boxes scored by each input's own brightness: the yellow frames keep the car and the
    // person (43.75 % of the frame), the split and dark ones nothing; the corrupt frame
    // fails and the white one is blank. Reading another input's slice of a call of three
    // would move a yellow frame's answer to a neighbour.
    for per_call in [1, 3, 7] {
        let settings = format!("inputs_per_call = {per_call}\n");
        let ((rows, failures), results) = run("palette_boxes_batched", "palette_boxes_batched", &same, &settings);
        let occlusion: Vec<Option<f64>> = results.into_iter().map(|(occlusion, ..)| occlusion).collect();
        assert_eq!(occlusion, [Some(0.0), Some(43.75), Some(0.0), None, Some(0.0), Some(43.75)], "{per_call} per call");
        assert_eq!(rows.len(), 6);
        assert_eq!(failures.len(), 1);
        assert_eq!(failures[0][0], Value::Integer(3), "the corrupt frame");
    }

    // Sliding windows (three per frame, half-window overlap) stacked three to a call, four
    // or one: windows of two frames share a call, and a frame's windows span two. Every
    // column, class maps included, is what one window per call gives.
    let sliding = |card: String| card.replace("resize = \"stretch\"", "resize = \"sliding\"\noverlap = 0.5");
    let one_per_call = run("palette_logits_half_batched", "palette_logits_half_nchw", &sliding, "class_maps = true\n");
    let split_shares = &one_per_call.1[0].2;
    assert_eq!(split_shares, &serde_json::json!({"car": 0.5, "traffic_cone": 0.25, "road": 0.25}));
    for per_call in [3, 4] {
        let settings = format!("class_maps = true\ninputs_per_call = {per_call}\n");
        let stacked = run("palette_logits_half_batched", "palette_logits_half_nchw", &sliding, &settings);
        assert_eq!(stacked.0, one_per_call.0, "{per_call} windows per call");
    }
}

#[test]
fn a_model_that_cannot_stack_inputs_is_refused_at_run_start() {
    if !runtime_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let frame = dir.path().join("split.png");
    save(&split_frame(64, 32), &frame);
    let cases = [
        ("palette_logits_half_nchw", "has a fixed batch of 1 [1, 3, 32, 32]"),
        ("palette_masks", "the instance-mask output 'masks' has no batch axis"),
    ];
    for (model, expected) in cases {
        let catalogue = catalogue_with_images(std::slice::from_ref(&frame));
        let config = register(&catalogue, model, |card| card);
        let text = std::fs::read_to_string(&config).unwrap();
        let config = catalogue.write("drivemeta.toml", &format!("{text}inputs_per_call = 2\n"));
        let output = run_image(&catalogue, &config);
        assert_exit(&output, 1);
        let error = stderr(&output);
        assert!(error.contains(expected), "{model}: {error}");
        assert!(error.contains("set image.inputs_per_call = 1"), "{model}: {error}");
        assert_eq!(catalogue.count("SELECT count(*) FROM image"), 0, "{model}: no frame touched");
        // With one input per call the same model runs.
        let config = catalogue.write("drivemeta.toml", &text);
        assert_exit(&run_image(&catalogue, &config), 0);
    }
    let catalogue = catalogue_with_images(std::slice::from_ref(&frame));
    let config = register(&catalogue, "palette_logits_half_nchw", |card| card);
    let text = std::fs::read_to_string(&config).unwrap();
    for bad in [0, 65] {
        let config = catalogue.write("drivemeta.toml", &format!("{text}inputs_per_call = {bad}\n"));
        let output = run_image(&catalogue, &config);
        assert!(!output.status.success());
        assert!(stderr(&output).contains("image.inputs_per_call must be within 1..=64"), "{}", stderr(&output));
    }
}

fn webp_of(dir: &Path) -> PathBuf {
    let file = dir.join("source.webp");
    // Noise does not compress: a large file whose half is clearly truncated.
    let noise = image::RgbImage::from_fn(64, 32, |x, y| {
        image::Rgb([(x * 37 + y * 11) as u8, (x * y) as u8, ((x ^ y) * 8) as u8])
    });
    save(&noise, &file);
    file
}

#[test]
fn bad_models_are_refused_at_check_and_at_run_start() {
    if !runtime_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let frame = dir.path().join("f.png");
    save(&split_frame(64, 32), &frame);
    let catalogue = catalogue_with_images(&[frame]);
    let card_text = std::fs::read_to_string(fixture("models/palette_labels_nhwc.toml")).unwrap();
    let model = fixture("models/palette_labels_nhwc.onnx");

    // Wrong input name.
    let wrong_name = catalogue.write("wrong_name.toml", &card_text.replace("name = \"pixels\"", "name = \"image\""));
    let output = catalogue.run(&["model", "check", "--file", path(&model), "--card", path(&wrong_name)]);
    assert_exit(&output, 1);
    assert!(
        stderr(&output)
            .contains("the card's input 'image' is not an input of the model (it has: pixels Uint8[1, 32, 32, 3])"),
        "{}",
        stderr(&output)
    );
    // Wrong rank.
    let rank_card = catalogue.write("rank.toml", &card_text.replace("name = \"pixels\"", "name = \"image\""));
    let output = catalogue.run(&["model", "add", path(&fixture("models/bad_rank3.onnx")), "--card", path(&rank_card)]);
    assert_exit(&output, 1);
    assert!(stderr(&output).contains("has rank 3 [32, 32, 3]"), "{}", stderr(&output));
    // A group naming a class the card does not have.
    let missing_class = catalogue
        .write("missing.toml", &card_text.replace("construction = [\"traffic_cone\"]", "construction = [\"cone\"]"));
    let output = catalogue.run(&["model", "check", "--file", path(&model), "--card", path(&missing_class)]);
    assert_exit(&output, 1);
    assert!(stderr(&output).contains("group 'construction' names class 'cone'"), "{}", stderr(&output));
    assert_eq!(catalogue.count("SELECT count(*) FROM models"), 0, "nothing registered");

    // At run start: each bad model given by the config is refused before any frame is touched.
    for (card, expected) in [
        (&wrong_name, "is not an input of the model"),
        (&missing_class, "names class 'cone'"),
        (&rank_card, "has rank 3"),
    ] {
        let file = if card == &rank_card { fixture("models/bad_rank3.onnx") } else { model.clone() };
        let config = catalogue
            .write("bad.toml", &format!("[image]\nfile = \"{}\"\ncard = \"{}\"\n", file.display(), card.display()));
        let output = run_image(&catalogue, &config);
        assert_exit(&output, 1);
        assert!(stderr(&output).contains(expected), "{expected}: {}", stderr(&output));
    }
    // A registered model whose file changed since is refused too.
    let copy = dir.path().join("model.onnx");
    std::fs::copy(&model, &copy).unwrap();
    let good_card = catalogue.write("good.toml", &card_text);
    assert_exit(&catalogue.run(&["model", "add", path(&copy), "--card", path(&good_card)]), 0);
    std::fs::copy(fixture("models/palette_logits_nchw.onnx"), &copy).unwrap();
    let output = catalogue.run(&["run", "--stages", "image"]);
    assert_exit(&output, 1);
    assert!(stderr(&output).contains("the file changed since it was registered"), "{}", stderr(&output));
    let output = catalogue.run(&["model", "check"]);
    assert_exit(&output, 1);
    assert_eq!(catalogue.count("SELECT count(*) FROM image") + catalogue.count("SELECT count(*) FROM failures"), 0);
}

#[test]
fn model_registration_is_idempotent_and_refuses_silent_replacement() {
    if !runtime_available() {
        return;
    }
    let catalogue = TestCatalogue::new();
    let model = fixture("models/palette_logits_nchw.onnx");
    let card = fixture("models/palette_logits_nchw.toml");
    let add = |model: &Path, extra: &[&str]| {
        let mut args = vec!["model", "add", path(model), "--card", path(&card)];
        args.extend_from_slice(extra);
        catalogue.run(&args)
    };
    assert!(stdout(&add(&model, &[])).contains("registered: model 'palette_logits'"));
    assert!(stdout(&add(&model, &[])).contains("already registered, unchanged"));
    // Another file under the same card name: refused, then replaced on request.
    let other = fixture("models/palette_logits_half_nchw.onnx");
    let output = add(&other, &[]);
    assert_exit(&output, 1);
    assert!(stderr(&output).contains("--replace"), "{}", stderr(&output));
    assert_exit(&add(&other, &["--replace"]), 0);
    let listed = stdout(&catalogue.run(&["model", "list", "--json"]));
    let listed: serde_json::Value = serde_json::from_str(&listed).unwrap();
    assert_eq!(listed.as_array().unwrap().len(), 1);
    assert!(listed[0]["path"].as_str().unwrap().ends_with("palette_logits_half_nchw.onnx"));
    assert_eq!(listed[0]["sha256"].as_str().unwrap().len(), 64);
}

#[test]
fn shipped_cards_parse_with_the_documented_classes() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let cards: Vec<PathBuf> = std::fs::read_dir(root.join("cards"))
        .unwrap()
        .chain(std::fs::read_dir(root.join("fixtures/models")).unwrap())
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    assert!(cards.len() >= 8, "{cards:?}");
    for card in &cards {
        // LiDAR cards describe a range image (the LiDAR stage's own format).
        if std::fs::read_to_string(card).unwrap().contains("fov_up_deg") {
            drivemeta::lidar::card::CheckedLidarCard::from_file(card).unwrap_or_else(|e| panic!("{e}"));
        } else {
            drivemeta::model::Card::from_file(card).unwrap_or_else(|e| panic!("{e}"));
        }
    }
    let kitti =
        drivemeta::lidar::card::CheckedLidarCard::from_file(&root.join("cards/semantickitti_rangenet.toml")).unwrap();
    assert_eq!(kitti.card.classes.len(), 20);
    assert_eq!(
        kitti.dynamic.iter().enumerate().filter(|(_, d)| **d).map(|(i, _)| i).collect::<Vec<_>>(),
        (1..=8).collect::<Vec<_>>()
    );
    let vistas = drivemeta::model::Card::from_file(&root.join("cards/mapillary_vistas_v2.toml")).unwrap();
    assert_eq!(vistas.class_count(), 124);
    let construction: Vec<String> = (0..124).filter(|&i| vistas.construction[i]).map(|i| vistas.class_key(i)).collect();
    assert_eq!(
        construction,
        [
            "construction--barrier--temporary",
            "object--traffic-cone",
            "object--traffic-sign--temporary-back",
            "object--traffic-sign--temporary-front"
        ]
    );
    let cityscapes = drivemeta::model::Card::from_file(&root.join("cards/cityscapes_segformer.toml")).unwrap();
    assert_eq!(cityscapes.class_count(), 19);
    assert!(!cityscapes.has_construction());
    let ssd = drivemeta::model::Card::from_file(&root.join("cards/ssd_mobilenet_v2_coco.toml")).unwrap();
    assert_eq!(ssd.names.iter().flatten().count(), 80);
    assert_eq!(ssd.class_key(3), "car");
    assert_eq!(ssd.class_key(90), "toothbrush");
}

/// The ground truth's dynamic-object share of a KITTI frame: the union of its `label_2` boxes
/// of moving classes, rasterised like detections (pixel centres inside a box).
fn kitti_truth_pct(label_file: &Path, width: u32, height: u32) -> f64 {
    const DYNAMIC: &[&str] = &["Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram"];
    let boxes: Vec<drivemeta::vision::coverage::PixelBox> = std::fs::read_to_string(label_file)
        .unwrap()
        .lines()
        .filter_map(|line| {
            let fields: Vec<&str> = line.split_whitespace().collect();
            DYNAMIC.contains(&fields[0]).then(|| {
                let v: Vec<f64> = fields[4..8].iter().map(|f| f.parse().unwrap()).collect();
                drivemeta::vision::coverage::PixelBox { x0: v[0], y0: v[1], x1: v[2], y1: v[3], score: 1.0, class: 0 }
            })
        })
        .collect();
    let covered: u64 = drivemeta::vision::coverage::rasterise_boxes(&boxes).values().sum();
    100.0 * covered as f64 / (f64::from(width) * f64::from(height))
}

#[test]
fn kitti_ground_truth_shares_are_what_the_boxes_say() {
    // Checked by hand from label_2: 000000 has one Pedestrian (712.40, 143.00)-(810.73, 307.92)
    // in a 1224x370 frame: pixel columns 712..=810 (99) by rows 143..=307 (165) = 16,335 px
    // = 3.6070 %. 000002's Car (657.39, 190.13)-(700.07, 223.39) is columns 657..=699 (43) by
    // rows 190..=222 (33) = 1,419 px of 1242x375 = 0.3047 %; its Misc box does not count.
    let Some(labels) = shared("datasets/kitti/object/training/label_2") else { return };
    assert_close(kitti_truth_pct(&labels.join("000000.txt"), 1224, 370), 100.0 * 16_335.0 / (1224.0 * 370.0), "000000");
    assert_close(kitti_truth_pct(&labels.join("000002.txt"), 1242, 375), 100.0 * 1_419.0 / (1242.0 * 375.0), "000002");
}

#[test]
fn ssd_detector_on_kitti_agrees_with_the_ground_truth_boxes() {
    let (Some(model), Some(kitti)) =
        (shared("models/ssd_mobilenet_v2_coco.onnx"), shared("datasets/kitti/object/training"))
    else {
        return;
    };
    if !runtime_available() {
        return;
    }
    let ids = ["000000", "000001", "000002"];
    let images: Vec<PathBuf> = ids.iter().map(|id| kitti.join(format!("image_2/{id}.png"))).collect();
    let catalogue = catalogue_with_images(&images);
    let card = Path::new(env!("CARGO_MANIFEST_DIR")).join("cards/ssd_mobilenet_v2_coco.toml");
    assert_exit(&catalogue.run(&["model", "add", path(&model), "--card", path(&card)]), 0);
    let output = catalogue.run(&["run", "--stages", "image"]);
    assert_exit(&output, 0);
    let rows = catalogue
        .query("SELECT occlusion_pct, width, height, class_fractions, model_sha256 FROM image ORDER BY frame_id");
    assert_eq!(rows.len(), 3);
    eprintln!("frame   detected %  ground truth %  error (pp)");
    for (id, row) in ids.iter().zip(&rows) {
        let (Value::Real(detected), Value::Integer(width), Value::Integer(height)) = (&row[0], &row[1], &row[2]) else {
            panic!("{row:?}")
        };
        let truth = kitti_truth_pct(&kitti.join(format!("label_2/{id}.txt")), *width as u32, *height as u32);
        eprintln!("{id}  {detected:>10.3}  {truth:>14.3}  {:>+10.3}", detected - truth);
        // The bound: SSD sees the frame at 300x300, where KITTI's distant cars, trucks and
        // cyclists (20-35 px tall, under 0.5 % of the frame each) are mostly missed, so the
        // error of a frame is at most the share of such objects: 1 percentage point covers
        // them with margin, while a detector that saw nothing, or boxes the whole road,
        // fails it on 000000 (truth 3.6 %).
        assert!((detected - truth).abs() <= 1.0, "{id}: detected {detected:.3} % vs truth {truth:.3} %");
    }
    // The large pedestrian of 000000 (165 px tall) is found as a person, its box within 20 %
    // of the labelled box's area.
    let Value::Text(fractions) = &rows[0][3] else { panic!() };
    let fractions: serde_json::Value = serde_json::from_str(fractions).unwrap();
    let person = 100.0 * fractions["person"].as_f64().expect("a person in 000000");
    let truth = kitti_truth_pct(&kitti.join("label_2/000000.txt"), 1224, 370);
    assert!((person / truth - 1.0).abs() <= 0.2, "person {person:.3} % vs truth {truth:.3} %");
    assert_eq!(rows[0][4], Value::Text("9bf34d7351a5eee2ba1ea97dc7cf2b9e31487d2908d379075a43d78bd57222a0".into()));
    // Its objects, by the card's groups: eprintln'd against label_2 for the record.
    let counts = catalogue
        .query("SELECT vehicles, pedestrians, cyclists, traffic_lights, traffic_signs FROM image ORDER BY frame_id");
    eprintln!("frame   vehicles pedestrians cyclists lights signs (SSD) | label_2: vehicles pedestrians cyclists");
    for (id, row) in ids.iter().zip(&counts) {
        let labels = std::fs::read_to_string(kitti.join(format!("label_2/{id}.txt"))).unwrap();
        let truth =
            |types: &[&str]| labels.lines().filter(|l| types.contains(&l.split_whitespace().next().unwrap())).count();
        eprintln!(
            "{id}  {row:?} | {} {} {}",
            truth(&["Car", "Van", "Truck", "Tram"]),
            truth(&["Pedestrian", "Person_sitting"]),
            truth(&["Cyclist"])
        );
        assert!(row.iter().all(|v| matches!(v, Value::Integer(n) if *n >= 0)), "{id}: {row:?}");
    }
    // 000000's one pedestrian (165 px tall) is counted, alone.
    assert_eq!(counts[0][1], Value::Integer(1));

    // The detector has a dynamic batch axis: the three frames in one session call give the
    // same rows, to float rounding (a batched convolution may sum in another order).
    let one_per_call = results(&catalogue);
    catalogue.connection().execute("DELETE FROM image", []).unwrap();
    let config = catalogue.write("drivemeta.toml", "[image]\ninputs_per_call = 3\n");
    assert_exit(&run_image(&catalogue, &config), 0);
    let stacked = results(&catalogue);
    assert_eq!(stacked.len(), 3);
    for ((occlusion, _, fractions), (want, _, want_fractions)) in stacked.iter().zip(&one_per_call) {
        assert!((occlusion.unwrap() - want.unwrap()).abs() < 1e-4, "{occlusion:?} vs {want:?}");
        let (got, want) = (fractions.as_object().unwrap(), want_fractions.as_object().unwrap());
        assert_eq!(got.keys().collect::<Vec<_>>(), want.keys().collect::<Vec<_>>());
        for (class, share) in got {
            assert!((share.as_f64().unwrap() - want[class].as_f64().unwrap()).abs() < 1e-6, "{class}");
        }
    }
}

#[test]
fn sigkilled_image_runs_resume_to_the_uninterrupted_result() {
    if !runtime_available() {
        return;
    }
    use std::time::{Duration, Instant};
    const FRAMES: u32 = 600;
    let dir = tempfile::tempdir().unwrap();
    // Frames with different shares: car columns grow with the frame number.
    let files: Vec<PathBuf> = (0..FRAMES)
        .map(|i| {
            let file = dir.path().join(format!("{i:04}.png"));
            let cars = 16 * (i % 16);
            let image = image::RgbImage::from_fn(512, 256, |x, _| {
                image::Rgb(if x < cars {
                    RED
                } else if x < 384 {
                    GREY
                } else {
                    ORANGE
                })
            });
            save(&image, &file);
            file
        })
        .collect();
    let config_text = "[image]\nmodel = \"palette_labels\"\nsessions = 1\nbatch_size = 8\n";
    let rows = |catalogue: &TestCatalogue| {
        catalogue.query("SELECT frame_id, config_id, occlusion_pct, construction_pct, class_fractions, model_sha256 FROM image ORDER BY frame_id")
    };
    let reference = catalogue_with_images(&files);
    register(&reference, "palette_labels_nhwc", |c| c);
    let config = reference.write("drivemeta.toml", config_text);
    let started = Instant::now();
    assert_exit(&run_image(&reference, &config), 0);
    let full_run = started.elapsed();
    let expected = rows(&reference);
    assert_eq!(expected.len(), FRAMES as usize);

    let crashed = catalogue_with_images(&files);
    register(&crashed, "palette_labels_nhwc", |c| c);
    let config = crashed.write("drivemeta.toml", config_text);
    let mut rng = fastrand::Rng::with_seed(4);
    let mut killed_mid_run = 0;
    // At least five trials, and more (up to twelve) until three kills have landed mid-run: the
    // reference run's time sets the sleeps, and under the load of other tests it may have
    // been slow enough that a later run finishes before its kill.
    for trial in 0..12 {
        if trial >= 5 && killed_mid_run >= 3 {
            break;
        }
        let before = crashed.count("SELECT count(*) FROM image");
        let mut child = crashed
            .command(&["run", "--stages", "image", "--config", path(&config)])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(full_run.mul_f64(0.2 + 0.5 * rng.f64()).min(Duration::from_secs(20)));
        let finished = child.try_wait().unwrap().is_some();
        child.kill().ok(); // SIGKILL
        child.wait().unwrap();
        let after = crashed.count("SELECT count(*) FROM image");
        if !finished && after < FRAMES as i64 {
            killed_mid_run += 1;
        }
        assert!(after >= before);
        assert_eq!(crashed.count("SELECT count(*) FROM failures"), 0);
        // Forget some committed work so the next trial is mid-run again.
        crashed
            .connection()
            .execute("DELETE FROM image WHERE frame_id > ?", [rng.i64(0..i64::from(FRAMES) / 2)])
            .unwrap();
    }
    assert!(killed_mid_run >= 3, "only {killed_mid_run} kills landed mid-run");
    assert_exit(&run_image(&crashed, &config), 0);
    assert_eq!(rows(&crashed), expected);
}

#[test]
fn a_missing_runtime_says_how_to_install_it() {
    let catalogue = TestCatalogue::new();
    let model = fixture("models/palette_labels_nhwc.onnx");
    let card = fixture("models/palette_labels_nhwc.toml");
    let output = catalogue
        .command(&["model", "check", "--file", path(&model), "--card", path(&card)])
        .env("ORT_DYLIB_PATH", catalogue.dir.path().join("no-such-libonnxruntime.so"))
        .output()
        .unwrap();
    assert_exit(&output, 1);
    let error = stderr(&output);
    assert!(error.contains("ONNX Runtime not available"), "{error}");
    assert!(error.contains("is not a file") && error.contains("pip install onnxruntime==1.31.1"), "{error}");
    assert!(!error.contains("panicked"), "{error}");
}

/// The Mapillary Vistas SegFormer-B0 stand-in (the real architecture and export signature,
/// random weights) with the shipped card in sliding windows over a Pit30M-size frame (a
/// photo from the Pit30M site at 1920x1200): nine 1024x640 windows, 124-class logits at a
/// quarter of the resolution summed where they overlap. Its labels are meaningless, but every
/// pixel must be counted exactly once (the class shares add up to 1), and a logits budget
/// too small for the frame fails that frame with the reason.
#[test]
fn sliding_windows_of_the_segformer_stand_in_over_a_pit30m_frame() {
    if !runtime_available() {
        return;
    }
    let (Some(model), Some(photo)) =
        (shared("models/standins/segformer_b0_vistas_standin.onnx"), shared("datasets/pit30m/hero_bg.jpg"))
    else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let frame = dir.path().join("pit30m.png");
    let photo = image::open(&photo).unwrap().to_rgb8();
    save(&image::imageops::resize(&photo, 1920, 1200, image::imageops::FilterType::Triangle), &frame);
    let card_text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("cards/mapillary_vistas_v2.toml"))
            .unwrap()
            .replace("\nresize = \"stretch\"\n", "\nresize = \"sliding\"\n");
    assert!(card_text.contains("\nresize = \"sliding\"\n"));
    for (budget, expect_done) in [(None, true), (Some(16), false)] {
        let catalogue = catalogue_with_images(std::slice::from_ref(&frame));
        let card_text = match budget {
            Some(mib) => {
                // The policy's own line (the card's comments mention "sliding" too).
                card_text
                    .replace("\nresize = \"sliding\"\n", &format!("\nresize = \"sliding\"\nmax_logits_mib = {mib}\n"))
            }
            None => card_text.clone(),
        };
        let card = catalogue.write("vistas.toml", &card_text);
        let config = catalogue
            .write("drivemeta.toml", &format!("[image]\nfile = {:?}\ncard = {:?}\n", path(&model), path(&card)));
        let output = run_image(&catalogue, &config);
        if expect_done {
            assert_exit(&output, 0);
            let rows = results(&catalogue);
            let (occlusion, construction, fractions) = &rows[0];
            assert!((0.0..=100.0).contains(&occlusion.unwrap()) && (0.0..=100.0).contains(&construction.unwrap()));
            let total: f64 = fractions.as_object().unwrap().values().map(|v| v.as_f64().unwrap()).sum();
            assert!((total - 1.0).abs() < 1e-9, "the shares add up to {total}: a pixel counted twice or not at all");
            let size = catalogue.query("SELECT width, height FROM image");
            assert_eq!(size, vec![vec![Value::Integer(1920), Value::Integer(1200)]]);
        } else {
            assert_exit(&output, 2);
            let reason = catalogue.text("SELECT last_error FROM failures");
            assert!(reason.contains("need 69 MiB of logits") && reason.contains("max_logits_mib = 16"), "{reason}");
        }
    }
}

/// Every shipped segmentation card matches the architecture-true stand-in of the model it
/// is for (the real export signatures: SegFormer through Optimum, SalsaNext through
/// torch.onnx), as `drivemeta model check` tells a user before a run; a card paired with
/// the wrong model is refused with the mismatch.
#[test]
fn shipped_cards_match_the_stand_ins_of_their_models() {
    if !runtime_available() {
        return;
    }
    let cards = Path::new(env!("CARGO_MANIFEST_DIR")).join("cards");
    let catalogue = TestCatalogue::new();
    for (model, card) in [
        ("segformer_b0_cityscapes_standin.onnx", "cityscapes_segformer.toml"),
        ("segformer_b0_vistas_standin.onnx", "mapillary_vistas_v2.toml"),
        ("salsanext_semantickitti_standin.onnx", "semantickitti_rangenet.toml"),
    ] {
        let Some(model) = shared(&format!("models/standins/{model}")) else { return };
        let output = catalogue.run(&["model", "check", "--file", path(&model), "--card", path(&cards.join(card))]);
        assert_exit(&output, 0);
        assert!(stdout(&output).starts_with("ok: "), "{card}: {}", stdout(&output));
    }
    let Some(cityscapes) = shared("models/standins/segformer_b0_cityscapes_standin.onnx") else { return };
    let wrong = catalogue.run(&[
        "model",
        "check",
        "--file",
        path(&cityscapes),
        "--card",
        path(&cards.join("mapillary_vistas_v2.toml")),
    ]);
    assert_exit(&wrong, 1);
    assert!(stderr(&wrong).contains("19 logit channels, but the card lists 124 classes"), "{}", stderr(&wrong));
}

#[test]
fn model_bench_reports_what_the_cpu_feeds_and_what_a_session_infers() {
    if !runtime_available() {
        return;
    }
    let catalogue = TestCatalogue::new();
    let frame = catalogue.dir.path().join("frame.png");
    save(&split_frame(64, 48), &frame);
    let bench = |provider: &str| {
        catalogue.run(&[
            "model",
            "bench",
            "--file",
            path(&fixture("models/palette_labels_nhwc.onnx")),
            "--card",
            path(&fixture("models/palette_labels_nhwc.toml")),
            "--repeat",
            "1",
            "--json",
            "--no-bare",
            "--execution-provider",
            provider,
            path(&frame),
        ])
    };
    let output = bench("cpu");
    assert_exit(&output, 0);
    let figures: serde_json::Value = serde_json::from_str(&stdout(&output)).unwrap();
    assert_eq!(figures["execution_provider"], "cpu");
    let number = |key: &str| figures[key].as_f64().unwrap_or_else(|| panic!("{key} in {figures}"));
    // Decoding alone feeds more frames than decoding plus inference; one session's rate is
    // one over its wall seconds per frame.
    assert!(number("decode_frames_per_s") > number("bound_frames_per_s"), "{figures}");
    assert!((number("session_frames_per_s") * number("inference_wall_s") - 1.0).abs() < 1e-9, "{figures}");
    // An unknown provider is a usage error.
    assert_exit(&bench("tpu"), 64);
}

/// Object counts on KITTI object frame 000001 with a model that "detects" exactly its label_2
/// boxes (fixtures/models/kitti_000001_gt_boxes.onnx) and a card that groups KITTI's types:
/// each group's count is label_2's number of objects of those types (read from the file,
/// not written here); a group the card leaves out is NULL with the reason. A semantic model
/// (the KITTI mask models' label maps) counts nothing: NULL, said so.
#[test]
fn object_counts_equal_kitti_label_2_with_a_ground_truth_detector() {
    let Some(kitti) = shared("datasets/kitti/object/training") else { return };
    if !runtime_available() {
        return;
    }
    const GROUPS: [(&str, &[&str]); 3] = [
        ("vehicles", &["Car", "Van", "Truck", "Tram"]),
        ("pedestrians", &["Pedestrian", "Person_sitting"]),
        ("cyclists", &["Cyclist"]),
    ];
    let labels = std::fs::read_to_string(kitti.join("label_2/000001.txt")).unwrap();
    let truth = |types: &[&str]| {
        labels.lines().filter(|line| types.contains(&line.split_whitespace().next().unwrap_or(""))).count() as i64
    };
    let expected: Vec<Value> = GROUPS.iter().map(|(_, types)| Value::Integer(truth(types))).collect();
    assert_eq!(expected, [Value::Integer(2), Value::Integer(0), Value::Integer(1)], "label_2 of 000001 as read");

    let catalogue = catalogue_with_images(&[kitti.join("image_2/000001.png")]);
    // The fixture's card ends with its [groups]: the object groups go there.
    let mut card = std::fs::read_to_string(fixture("models/kitti_000001_gt_boxes.toml")).unwrap();
    for (group, types) in GROUPS {
        let names: Vec<String> = types.iter().map(|t| format!("\"{t}\"")).collect();
        card.push_str(&format!("{group} = [{}]\n", names.join(", ")));
    }
    let card = catalogue.write("kitti_counts.toml", &card);
    let model = fixture("models/kitti_000001_gt_boxes.onnx");
    let config = catalogue
        .write("drivemeta.toml", &format!("[image]\nfile = \"{}\"\ncard = \"{}\"\n", model.display(), card.display()));
    assert_exit(&run_image(&catalogue, &config), 0);
    let rows = catalogue.query(
        "SELECT vehicles, pedestrians, cyclists, traffic_lights, traffic_signs, objects_note FROM image ORDER BY frame_id",
    );
    assert_eq!(&rows[0][..3], expected.as_slice());
    assert_eq!((&rows[0][3], &rows[0][4]), (&Value::Null, &Value::Null));
    assert_eq!(rows[0][5], Value::Text("model kitti_000001_gt_boxes counts no traffic_lights, traffic_signs".into()));
    let labelled = catalogue.query("SELECT vehicles, pedestrians, cyclists FROM labels");
    assert_eq!(labelled[0], expected);

    // A semantic model: no counts, and why.
    let catalogue = catalogue_with_images(&[kitti.join("image_2/000001.png")]);
    let (model, card) = (fixture("models/kitti_000001_masks.onnx"), fixture("models/kitti_masks.toml"));
    let config = catalogue
        .write("drivemeta.toml", &format!("[image]\nfile = \"{}\"\ncard = \"{}\"\n", model.display(), card.display()));
    assert_exit(&run_image(&catalogue, &config), 0);
    let rows = catalogue.query("SELECT vehicles, pedestrians, cyclists, objects_note FROM image");
    assert_eq!(&rows[0][..3], [Value::Null, Value::Null, Value::Null]);
    let Value::Text(note) = &rows[0][3] else { panic!("{rows:?}") };
    assert!(note.contains("semantic segmentation: it does not separate objects"), "{note}");
}
