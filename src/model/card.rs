//! Model cards: what a model file expects and what its outputs mean, as data (TOML or JSON).
//!
//! A card says how to feed the model (input name, layout, dtype, size, resize policy,
//! normalisation), how to read its outputs (semantic logits, a label map, detection boxes or
//! instance masks), the class names, and which classes form the `dynamic` and `construction`
//! groups. Everything here is pure: parsing and validation, no runtime. Checking a card
//! against the model file itself is [`runtime`](super::runtime)'s job.
//!
//! ```toml
//! name = "ssd_mobilenet_v2_coco"
//! [input]
//! name = "image_tensor:0"
//! layout = "nhwc"          # or "nchw"
//! dtype = "uint8"          # or "float32"
//! width = 300
//! height = 300
//! resize = "stretch"       # "letterbox" (keep aspect, pad), "tiles" (square-ish crops of wide
//!                          # frames) or "sliding" (overlapping windows at the frame's scale,
//!                          # logits summed; with `overlap` and `max_logits_mib`)
//! channels = "rgb"         # or "bgr"
//! scale = 1.0              # value = (pixel * scale - mean[c]) / std[c]
//! mean = [0.0, 0.0, 0.0]
//! std = [1.0, 1.0, 1.0]
//! [output]
//! kind = "boxes"           # "logits" [N,C,h,w] | "labels" [N,h,w] | "boxes" | "masks"
//! boxes = "detection_boxes:0"
//! scores = "detection_scores:0"
//! classes = "detection_classes:0"
//! count = "num_detections:0"
//! format = "yxyx_normalized"
//! min_score = 0.5
//! [classes]                # a list (index = class id) or a table of id = name
//! 1 = "person"
//! 3 = "car"
//! [groups]
//! dynamic = ["person", "car"]
//! construction = []        # none: construction_pct is NULL with the reason
//! ```

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use serde::{Deserialize, Serialize};

pub use crate::vision::input::{ChannelOrder, InputDtype, InputSpec, Layout, ResizePolicy};

/// A card that cannot be used, with what to change.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("model card {card}: {problem}")]
pub struct CardError {
    pub card: String,
    pub problem: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelCard {
    /// The name results carry (`image.model`, `labels.image_model`).
    pub name: String,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub description: String,
    pub input: InputSpec,
    pub output: OutputSpec,
    pub classes: ClassNames,
    pub groups: Groups,
}

/// How detection boxes are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BoxFormat {
    /// (ymin, xmin, ymax, xmax) in 0..1 of the input (TensorFlow Object Detection API).
    YxyxNormalized,
    /// (xmin, ymin, xmax, ymax) in 0..1 of the input.
    XyxyNormalized,
    /// (xmin, ymin, xmax, ymax) in pixels of the model input (torchvision, YOLO exports).
    XyxyPixels,
}

// Read through a flat struct, not `#[serde(tag = "kind")]`: internally tagged enums buffer
// numbers as `serde_json::Value`s, which would read a card's `f32`s through `f64`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RawOutput", into = "RawOutput")]
pub enum OutputSpec {
    /// Semantic logits `[N, C, h, w]` (C = number of classes); each pixel takes the argmax.
    Logits { name: String },
    /// A label map `[N, h, w]` of class ids (any integer type).
    Labels { name: String },
    /// Detection boxes `[N, K, 4]`, scores `[N, K]`, classes `[N, K]` (float or integer ids),
    /// optionally a detection count `[N]`; boxes are rasterised to pixels, higher scores on top.
    Boxes { boxes: String, scores: String, classes: String, count: Option<String>, format: BoxFormat, min_score: f32 },
    /// Instance masks `[K, 1, h, w]` (or `[N, K, h, w]`) over the model input, with scores
    /// `[K]` and classes `[K]`; a pixel belongs to the highest-scoring instance covering it.
    Masks {
        masks: String,
        scores: String,
        classes: String,
        min_score: f32,
        /// Mask probability above which a pixel is inside the instance.
        threshold: f32,
    },
}

fn half() -> f32 {
    0.5
}

/// `[output]` as written: `kind` and the fields of every kind.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawOutput {
    kind: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    name: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    boxes: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    masks: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    scores: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    classes: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    count: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    format: Option<BoxFormat>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    min_score: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    threshold: Option<f32>,
}

impl TryFrom<RawOutput> for OutputSpec {
    type Error = String;

    fn try_from(raw: RawOutput) -> Result<OutputSpec, String> {
        let kind = raw.kind.clone();
        let given: Vec<&str> = [
            ("name", raw.name.is_some()),
            ("boxes", raw.boxes.is_some()),
            ("masks", raw.masks.is_some()),
            ("scores", raw.scores.is_some()),
            ("classes", raw.classes.is_some()),
            ("count", raw.count.is_some()),
            ("format", raw.format.is_some()),
            ("min_score", raw.min_score.is_some()),
            ("threshold", raw.threshold.is_some()),
        ]
        .into_iter()
        .filter_map(|(field, present)| present.then_some(field))
        .collect();
        let allowed: &[&str] = match kind.as_str() {
            "logits" | "labels" => &["name"],
            "boxes" => &["boxes", "scores", "classes", "count", "format", "min_score"],
            "masks" => &["masks", "scores", "classes", "min_score", "threshold"],
            other => return Err(format!("output.kind '{other}' is not one of logits, labels, boxes, masks")),
        };
        if let Some(extra) = given.iter().find(|f| !allowed.contains(f)) {
            return Err(format!(
                "output.{extra} does not apply to kind = \"{kind}\" (it takes {})",
                allowed.join(", ")
            ));
        }
        let need =
            |field: Option<String>, what: &str| field.ok_or_else(|| format!("output kind = \"{kind}\" needs `{what}`"));
        Ok(match kind.as_str() {
            "logits" => OutputSpec::Logits { name: need(raw.name, "name")? },
            "labels" => OutputSpec::Labels { name: need(raw.name, "name")? },
            "boxes" => OutputSpec::Boxes {
                boxes: need(raw.boxes, "boxes")?,
                scores: need(raw.scores, "scores")?,
                classes: need(raw.classes, "classes")?,
                count: raw.count,
                format: raw.format.ok_or_else(|| "output kind = \"boxes\" needs `format`".to_string())?,
                min_score: raw.min_score.unwrap_or_else(half),
            },
            _ => OutputSpec::Masks {
                masks: need(raw.masks, "masks")?,
                scores: need(raw.scores, "scores")?,
                classes: need(raw.classes, "classes")?,
                min_score: raw.min_score.unwrap_or_else(half),
                threshold: raw.threshold.unwrap_or_else(half),
            },
        })
    }
}

impl From<OutputSpec> for RawOutput {
    fn from(spec: OutputSpec) -> RawOutput {
        let kind = spec.kind().to_string();
        match spec {
            OutputSpec::Logits { name } | OutputSpec::Labels { name } => {
                RawOutput { kind, name: Some(name), ..RawOutput::default() }
            }
            OutputSpec::Boxes { boxes, scores, classes, count, format, min_score } => RawOutput {
                kind,
                boxes: Some(boxes),
                scores: Some(scores),
                classes: Some(classes),
                count,
                format: Some(format),
                min_score: Some(min_score),
                ..RawOutput::default()
            },
            OutputSpec::Masks { masks, scores, classes, min_score, threshold } => RawOutput {
                kind,
                masks: Some(masks),
                scores: Some(scores),
                classes: Some(classes),
                min_score: Some(min_score),
                threshold: Some(threshold),
                ..RawOutput::default()
            },
        }
    }
}

impl OutputSpec {
    pub fn kind(&self) -> &'static str {
        match self {
            OutputSpec::Logits { .. } => "logits",
            OutputSpec::Labels { .. } => "labels",
            OutputSpec::Boxes { .. } => "boxes",
            OutputSpec::Masks { .. } => "masks",
        }
    }

    /// The output tensor names the card reads, in a fixed order.
    pub fn tensor_names(&self) -> Vec<&str> {
        match self {
            OutputSpec::Logits { name } | OutputSpec::Labels { name } => vec![name],
            OutputSpec::Boxes { boxes, scores, classes, count, .. } => {
                let mut names = vec![boxes.as_str(), scores, classes];
                names.extend(count.as_deref());
                names
            }
            OutputSpec::Masks { masks, scores, classes, .. } => vec![masks, scores, classes],
        }
    }
}

/// Class names: a list (position = class id) or a table `id = "name"` for sparse id spaces
/// such as COCO's 90.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ClassNames {
    List(Vec<String>),
    Table(BTreeMap<String, String>),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Groups {
    pub dynamic: Vec<String>,
    #[serde(default)]
    pub construction: Vec<String>,
    /// The classes counted as objects per frame ([`OBJECT_GROUPS`]), by a detector or an
    /// instance-mask model; a group left out is not counted (NULL). Left out of the card's
    /// JSON when empty, so that the cards catalogues recorded before print the same.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub vehicles: Vec<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pedestrians: Vec<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cyclists: Vec<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub traffic_lights: Vec<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub traffic_signs: Vec<String>,
}

/// The object groups a card may name, in the image stage's column order.
pub const OBJECT_GROUPS: [&str; 5] = ["vehicles", "pedestrians", "cyclists", "traffic_lights", "traffic_signs"];

impl Groups {
    /// The object groups' members, in [`OBJECT_GROUPS`] order.
    pub fn objects(&self) -> [&Vec<String>; 5] {
        [&self.vehicles, &self.pedestrians, &self.cyclists, &self.traffic_lights, &self.traffic_signs]
    }
}

/// A validated card, with the class table resolved for counting.
#[derive(Debug, Clone, PartialEq)]
pub struct Card {
    pub card: ModelCard,
    /// Class name by id; `None` for ids the card leaves out.
    pub names: Vec<Option<String>>,
    /// Per class id: in the dynamic group, in the construction group.
    pub dynamic: Vec<bool>,
    pub construction: Vec<bool>,
    /// Per class id, the object group it is counted in ([`OBJECT_GROUPS`]' index).
    pub object_group: Vec<Option<usize>>,
}

impl Card {
    /// Reads a card from a `.toml` or `.json` file.
    pub fn from_file(path: &Path) -> Result<Card, CardError> {
        let label = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| CardError { card: label.clone(), problem: format!("cannot read it: {e}") })?;
        let is_json = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("json"));
        Card::parse(&text, is_json, &label)
    }

    /// Parses and validates card text (`json` false: TOML).
    pub fn parse(text: &str, json: bool, label: &str) -> Result<Card, CardError> {
        let err = |problem: String| CardError { card: label.to_string(), problem };
        let card: ModelCard = if json {
            serde_json::from_str(text).map_err(|e| err(e.to_string()))?
        } else {
            toml::from_str(text).map_err(|e| err(e.to_string().trim_end().to_string()))?
        };
        Card::validate(card).map_err(err)
    }

    /// Checks what can be checked without the model file.
    pub(crate) fn validate(card: ModelCard) -> Result<Card, String> {
        if card.name.trim().is_empty() {
            return Err("`name` is empty".into());
        }
        let input = &card.input;
        if input.name.is_empty() {
            return Err("`input.name` is empty".into());
        }
        if input.width == 0 || input.height == 0 || input.width > 16384 || input.height > 16384 {
            return Err(format!("input size {}x{} is out of range (1..16384)", input.width, input.height));
        }
        if !(input.scale.is_finite() && input.scale > 0.0) {
            return Err(format!("input.scale must be a positive number, not {}", input.scale));
        }
        if input.std.iter().any(|s| !s.is_finite() || *s == 0.0) || input.mean.iter().any(|m| !m.is_finite()) {
            return Err("input.mean must be finite and input.std finite and non-zero".into());
        }
        if input.resize == ResizePolicy::Sliding {
            if !matches!(card.output, OutputSpec::Logits { .. }) {
                return Err("resize = \"sliding\" averages logits where windows overlap: it needs output.kind = \"logits\" (use \"tiles\" for other outputs)".into());
            }
            let align = crate::vision::logit_grid::ALIGN;
            if input.width < align || input.height < align {
                return Err(format!("resize = \"sliding\" needs an input of at least {align}x{align} pixels"));
            }
            if !(0.0..=0.9).contains(&input.overlap()) {
                return Err(format!("input.overlap must be within 0..0.9, not {}", input.overlap()));
            }
            if input.max_logits_mib == Some(0) {
                return Err("input.max_logits_mib must be at least 1".into());
            }
        } else if input.overlap.is_some() || input.max_logits_mib.is_some() {
            return Err("input.overlap and input.max_logits_mib apply to resize = \"sliding\" only".into());
        }
        match &card.output {
            OutputSpec::Boxes { min_score, .. } | OutputSpec::Masks { min_score, .. }
                if !(0.0..=1.0).contains(min_score) =>
            {
                return Err(format!("output.min_score must be within 0..1, not {min_score}"));
            }
            OutputSpec::Masks { threshold, .. } if !(0.0..1.0).contains(threshold) => {
                return Err(format!("output.threshold must be within 0..1, not {threshold}"));
            }
            _ => {}
        }
        let names = resolve_names(&card.classes)?;
        let mut by_name: HashMap<&str, usize> = HashMap::new();
        for (id, name) in names.iter().enumerate() {
            if let Some(name) = name {
                if name.trim().is_empty() {
                    return Err(format!("class {id} has an empty name"));
                }
                if let Some(first) = by_name.insert(name, id) {
                    return Err(format!("class name '{name}' is used twice (ids {first} and {id})"));
                }
            }
        }
        let group = |group: &str, members: &[String]| -> Result<Vec<bool>, String> {
            let mut flags = vec![false; names.len()];
            for member in members {
                let Some(&id) = by_name.get(member.as_str()) else {
                    return Err(format!(
                        "group '{group}' names class '{member}', which is not among the card's {} classes{}",
                        by_name.len(),
                        suggestion(member, by_name.keys().copied())
                    ));
                };
                flags[id] = true;
            }
            Ok(flags)
        };
        if card.groups.dynamic.is_empty() {
            return Err("groups.dynamic is empty: occlusion needs at least one dynamic class".into());
        }
        let dynamic = group("dynamic", &card.groups.dynamic)?;
        let construction = group("construction", &card.groups.construction)?;
        if let Some(id) = (0..names.len()).find(|&id| dynamic[id] && construction[id]) {
            return Err(format!(
                "class '{}' is in both the dynamic and the construction group",
                names[id].as_deref().unwrap_or("?")
            ));
        }
        let mut object_group = vec![None; names.len()];
        for (g, members) in card.groups.objects().into_iter().enumerate() {
            for (id, member) in group(OBJECT_GROUPS[g], members)?.into_iter().enumerate() {
                if !member {
                    continue;
                }
                if let Some(other) = object_group[id] {
                    return Err(format!(
                        "class '{}' is in both the {} and the {} group",
                        names[id].as_deref().unwrap_or("?"),
                        OBJECT_GROUPS[other],
                        OBJECT_GROUPS[g]
                    ));
                }
                object_group[id] = Some(g);
            }
        }
        Ok(Card { card, names, dynamic, construction, object_group })
    }

    /// Whether the card names any class for object group `g` ([`OBJECT_GROUPS`]' index).
    pub fn counts_group(&self, g: usize) -> bool {
        self.object_group.contains(&Some(g))
    }

    /// Whether the model separates objects (boxes or instance masks), so that they can be
    /// counted; a semantic model (logits, label maps) gives only their pixels.
    pub fn separates_objects(&self) -> bool {
        matches!(self.card.output, OutputSpec::Boxes { .. } | OutputSpec::Masks { .. })
    }

    pub fn name(&self) -> &str {
        &self.card.name
    }

    /// Whether the model can measure construction at all.
    pub fn has_construction(&self) -> bool {
        self.construction.iter().any(|c| *c)
    }

    /// The name a class id is stored under in `class_fractions`.
    pub fn class_key(&self, id: usize) -> String {
        match self.names.get(id) {
            Some(Some(name)) => name.clone(),
            _ => format!("class_{id}"),
        }
    }

    /// The number of classes a logits output must have (its C dimension).
    pub fn class_count(&self) -> usize {
        self.names.len()
    }

    /// The card as canonical JSON: what the catalogue stores and stage provenance hashes.
    pub fn to_json(&self) -> serde_json::Value {
        crate::json::to_value(&self.card)
    }
}

fn resolve_names(classes: &ClassNames) -> Result<Vec<Option<String>>, String> {
    match classes {
        ClassNames::List(list) => {
            if list.is_empty() {
                return Err("`classes` is empty".into());
            }
            Ok(list.iter().cloned().map(Some).collect())
        }
        ClassNames::Table(table) => {
            let mut names: Vec<Option<String>> = Vec::new();
            for (key, name) in table {
                let id: usize = key
                    .parse()
                    .ok()
                    .filter(|id| *id < 65536)
                    .ok_or_else(|| format!("class id '{key}' is not a number below 65536"))?;
                if names.len() <= id {
                    names.resize(id + 1, None);
                }
                names[id] = Some(name.clone());
            }
            if names.is_empty() {
                return Err("`classes` is empty".into());
            }
            Ok(names)
        }
    }
}

/// ", did you mean 'x'?" when a class name is close to a known one.
fn suggestion<'a>(wanted: &str, known: impl Iterator<Item = &'a str>) -> String {
    let wanted_lower = wanted.to_lowercase();
    let normalise = |s: &str| s.to_lowercase().replace(['_', '-', ' '], "");
    known
        .filter(|k| normalise(k) == normalise(&wanted_lower) || k.to_lowercase().contains(&wanted_lower))
        .min_by_key(|k| k.len())
        .map(|k| format!("; did you mean '{k}'?"))
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    const CARD: &str = r#"
        name = "palette"
        classes = ["road", "car", "traffic_cone"]
        [input]
        name = "image"
        layout = "nchw"
        dtype = "float32"
        width = 32
        height = 32
        scale = 0.00392156862745098
        [output]
        kind = "logits"
        name = "logits"
        [groups]
        dynamic = ["car"]
        construction = ["traffic_cone"]
    "#;

    #[test]
    fn parses_a_list_card() {
        let card = Card::parse(CARD, false, "t").unwrap();
        assert_eq!(card.names.len(), 3);
        assert_eq!(card.dynamic, vec![false, true, false]);
        assert_eq!(card.construction, vec![false, false, true]);
        assert!(card.has_construction());
        assert_eq!(card.card.input.resize, ResizePolicy::Stretch);
        assert_eq!(card.card.input.std, [1.0; 3]);
    }

    #[test]
    fn parses_a_sparse_table_and_json() {
        let json = r#"{"name":"det","input":{"name":"x","layout":"nhwc","dtype":"uint8","width":300,"height":300},
            "output":{"kind":"boxes","boxes":"b","scores":"s","classes":"c","format":"yxyx_normalized","min_score":0.25},
            "classes":{"1":"person","3":"car"},"groups":{"dynamic":["person","car"]}}"#;
        let card = Card::parse(json, true, "t").unwrap();
        assert_eq!(card.names, vec![None, Some("person".into()), None, Some("car".into())]);
        assert!(!card.has_construction());
        assert_eq!(card.class_key(2), "class_2");
        let OutputSpec::Boxes { min_score, count, .. } = &card.card.output else { panic!() };
        assert_eq!((*min_score, count.clone()), (0.25, None));
        // The stored JSON reads back to the same card.
        let back = Card::validate(serde_json::from_value(card.to_json()).unwrap()).unwrap();
        assert_eq!(back, card);
    }

    #[test]
    fn rejects_unknown_group_members_with_a_hint() {
        let json = r#"{"name":"det","input":{"name":"x","layout":"nhwc","dtype":"uint8","width":3,"height":3},
            "output":{"kind":"labels","name":"l"},
            "classes":["road","traffic_cone"],"groups":{"dynamic":["road"],"construction":["traffic-cone"]}}"#;
        let error = Card::parse(json, true, "c.json").unwrap_err().to_string();
        assert!(error.contains("group 'construction' names class 'traffic-cone'"), "{error}");
        assert!(error.contains("did you mean 'traffic_cone'"), "{error}");
    }

    #[test]
    fn rejects_bad_fields() {
        let base = r#"{"name":"m","input":{"name":"x","layout":"nhwc","dtype":"uint8","width":3,"height":3},
            "output":{"kind":"labels","name":"l"},"classes":["a","b"],"groups":{"dynamic":["a"]}}"#;
        let cases = [
            (base.replace("\"width\":3", "\"width\":0"), "out of range"),
            (base.replace("nhwc", "hwc"), "unknown variant"),
            (base.replace("\"a\",\"b\"", "\"a\",\"a\""), "used twice"),
            (base.replace("\"dynamic\":[\"a\"]", "\"dynamic\":[]"), "groups.dynamic is empty"),
            (base.replace("\"dynamic\":[\"a\"]", "\"dynamic\":[\"a\"],\"construction\":[\"a\"]"), "both"),
            (base.replace("\"name\":\"l\"", "\"name\":\"l\",\"extra\":1"), "unknown field"),
            (base.replace("\"name\":\"l\"", "\"name\":\"l\",\"min_score\":0.3"), "does not apply"),
            (base.replace("\"labels\"", "\"segments\""), "not one of"),
        ];
        for (text, expected) in cases {
            let error = Card::parse(&text, true, "t").unwrap_err().to_string();
            assert!(error.contains(expected), "{expected}: {error}");
        }
    }

    #[test]
    fn object_groups_name_card_classes_once() {
        let base = r#"{"name":"d","input":{"name":"i","layout":"nhwc","dtype":"uint8","width":8,"height":8},
            "output":{"kind":"boxes","boxes":"b","scores":"s","classes":"c","format":"xyxy_pixels","min_score":0.5},
            "classes":["person","car","bicycle"],"groups":{"dynamic":["person","car"]GROUPS}}"#;
        let card = |groups: &str| Card::parse(&base.replace("GROUPS", groups), true, "t");
        let counted = card(r#","pedestrians":["person"],"vehicles":["car"],"cyclists":["bicycle"]"#).unwrap();
        assert_eq!(counted.object_group, vec![Some(1), Some(0), Some(2)]);
        assert!(counted.counts_group(0) && counted.counts_group(1) && !counted.counts_group(3));
        assert!(counted.separates_objects());
        // Only what the card names is counted; nothing named: no group counts.
        let none = card("").unwrap();
        assert!((0..5).all(|g| !none.counts_group(g)));
        let error = card(r#","pedestrians":["pedestrian"]"#).unwrap_err().to_string();
        assert!(error.contains("group 'pedestrians' names class 'pedestrian'"), "{error}");
        let error = card(r#","pedestrians":["person"],"cyclists":["person"]"#).unwrap_err().to_string();
        assert!(error.contains("class 'person' is in both the pedestrians and the cyclists group"), "{error}");
    }
}
