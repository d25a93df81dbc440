//! The modules of src/ import each other in layers, never in a circle (docs/architecture.md,
//! "Layers"): `scripts/import_graph.py --check` fails on a circle.

use std::process::Command;

#[test]
fn the_modules_import_each_other_in_no_circle() {
    let root = env!("CARGO_MANIFEST_DIR");
    let output =
        Command::new("python3").arg(format!("{root}/scripts/import_graph.py")).arg("--check").output().unwrap();
    let text = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "a circle among the modules:\n{text}{}", String::from_utf8_lossy(&output.stderr));
    assert!(text.contains("no circle") && text.contains("layer 0:"), "{text}");
}
