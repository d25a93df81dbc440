//! JSON values made from Rust values, with every number as serde_json's writer prints it.
//!
//! `serde_json::to_value` widens an `f32` to `f64` first, so `0.1_f32` becomes
//! `0.10000000149011612`: the parameters a stage records (`stage_configs`) and the model cards
//! the catalogue stores would then spell a card's `min_score = 0.3` as a 17-digit number,
//! and any change to how they are built would make every row outdated. [`to_value`] goes
//! through the JSON text instead, where an `f32` prints as its shortest decimal, which reads
//! back as the `f64` of that decimal and prints the same again.

use serde::Serialize;

/// `value` as a JSON value whose numbers print as in `serde_json::to_string(value)`.
pub fn to_value<T: Serialize + ?Sized>(value: &T) -> serde_json::Value {
    let text = serde_json::to_string(value).expect("a value of drivemeta's own types serialises");
    serde_json::from_str(&text).expect("serde_json reads back what it wrote")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Serialize)]
    struct Card {
        min_score: f32,
        mean: [f32; 3],
        share: f64,
        classes: u32,
        name: &'static str,
        cutoff: Option<f32>,
    }

    #[test]
    fn f32_numbers_keep_their_shortest_decimal() {
        let card = Card {
            min_score: 0.3,
            mean: [0.485, 0.456, 0.406],
            share: 0.0005,
            classes: 19,
            name: "segformer",
            cutoff: Some(1.0),
        };
        // A value's object keys are sorted (serde_json's map), a struct's text keeps its order.
        let expected = r#"{"classes":19,"cutoff":1.0,"mean":[0.485,0.456,0.406],"min_score":0.3,"name":"segformer","share":0.0005}"#;
        assert_eq!(to_value(&card).to_string(), expected);
        assert_eq!(
            serde_json::to_string(&card).unwrap(),
            r#"{"min_score":0.3,"mean":[0.485,0.456,0.406],"share":0.0005,"classes":19,"name":"segformer","cutoff":1.0}"#
        );
        // What the widening does, which `to_value` avoids.
        assert_eq!(serde_json::json!(0.3_f32).to_string(), "0.30000001192092896");
    }

    /// The cards and parameters with `f32`s that catalogues record, each as `to_value` prints it.
    pub(super) fn recorded_texts() -> Vec<(String, String)> {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let mut texts = Vec::new();
        for card in [
            "cards/cityscapes_segformer.toml",
            "cards/mapillary_vistas_v2.toml",
            "cards/ssd_mobilenet_v2_coco.toml",
            "fixtures/models/kitti_000001_gt_boxes.toml",
            "fixtures/models/palette_boxes.toml",
            "fixtures/models/palette_logits_half_nchw.toml",
            "fixtures/models/palette_masks.toml",
        ] {
            let json = crate::model::card::Card::from_file(&root.join(card)).unwrap().to_json();
            texts.push((card.to_string(), json.to_string()));
        }
        for card in ["cards/semantickitti_rangenet.toml", "fixtures/models/tiny_range_logits.toml"] {
            let checked = crate::lidar::card::CheckedLidarCard::from_file(&root.join(card)).unwrap();
            texts.push((card.to_string(), to_value(&checked.card).to_string()));
        }
        texts.push(("lidar.depth_gate".into(), to_value(&crate::lidar::depth_gate::DEFAULT_GATE).to_string()));
        let hidden = crate::lidar::range_image::HiddenPoints::default();
        texts.push(("lidar.hidden_points".into(), to_value(&hidden).to_string()));
        let thresholds = crate::stage::quality::measure::DEFAULT_THRESHOLDS;
        texts.push(("quality.thresholds".into(), to_value(&thresholds).to_string()));
        texts
    }

    /// What catalogues recorded before this module existed (drivemeta at ed6d283, whose
    /// serde_json had `arbitrary_precision`, under which `serde_json::to_value` kept an
    /// `f32`'s shortest decimal). The texts must stay the same: a stage's rows are up to date
    /// only while its recorded parameters are. (The SSD card's line changed with its content:
    /// its object groups, added with the image stage's version 2, which outdates its rows
    /// anyway.)
    #[test]
    fn cards_and_parameters_print_as_catalogues_recorded_them() {
        let recorded = include_str!("../tests/data/recorded_parameters.tsv");
        let recorded: Vec<(String, String)> = (recorded.lines())
            .map(|line| {
                let (name, json) = line.split_once('\t').expect("name TAB json");
                (name.to_string(), json.to_string())
            })
            .collect();
        let texts = recorded_texts();
        assert_eq!(texts.len(), recorded.len());
        for ((name, text), (recorded_name, recorded_text)) in texts.iter().zip(&recorded) {
            assert_eq!(name, recorded_name);
            assert_eq!(text, recorded_text, "{name} prints differently from what catalogues recorded");
        }
    }

    #[test]
    fn extreme_numbers_read_back_as_written() {
        for (number, text) in [
            (f32::MAX, "3.4028235e+38"),
            (f32::MIN_POSITIVE, "1.1754944e-38"),
            (1e-7_f32, "1e-7"),
            (-0.0_f32, "-0.0"),
            (16_777_217.0_f32, "16777216.0"),
        ] {
            assert_eq!(to_value(&number).to_string(), text);
            assert_eq!(serde_json::to_string(&number).unwrap(), text);
        }
        assert_eq!(to_value(&u64::MAX).to_string(), "18446744073709551615");
        assert_eq!(to_value(&i64::MIN).to_string(), "-9223372036854775808");
        assert_eq!(to_value(&0.1_f64).to_string(), "0.1");
    }
}
