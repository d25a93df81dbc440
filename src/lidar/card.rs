//! The card of a LiDAR segmentation model: what its range image looks like (grid, field of
//! view, normalisation, what to put where a sweep has no intensity), what it outputs, and
//! which classes are dynamic. TOML, like the image stage's cards.

use std::path::Path;

use super::range_image::RangeImageSpec;

#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct LidarCard {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// Class names by class id.
    pub classes: Vec<String>,
    pub input: LidarInput,
    pub output: LidarOutput,
    pub groups: LidarGroups,
}

#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct LidarInput {
    /// The input tensor's name; shape `[1, 5, height, width]`, float32.
    pub name: String,
    #[serde(flatten)]
    pub grid: RangeImageSpec,
    /// Per channel (range, x, y, z, remission): value = (raw - mean) / std.
    pub means: [f32; 5],
    pub stds: [f32; 5],
    /// The raw remission given to every point of a sweep without intensity (PCD x y z).
    pub missing_intensity: f32,
}

#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum LidarOutput {
    /// `[1, classes, height, width]` scores; the highest wins.
    Logits { name: String },
    /// `[1, height, width]` (or `[1, 1, height, width]`) class ids, any integer type.
    Labels { name: String },
}

impl LidarOutput {
    pub fn name(&self) -> &str {
        match self {
            LidarOutput::Logits { name } | LidarOutput::Labels { name } => name,
        }
    }
}

#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct LidarGroups {
    pub dynamic: Vec<String>,
}

/// A card checked for use: the dynamic group as a flag per class id.
#[derive(Debug, Clone)]
pub struct CheckedLidarCard {
    pub card: LidarCard,
    pub dynamic: Vec<bool>,
}

impl CheckedLidarCard {
    pub fn from_file(path: &Path) -> Result<CheckedLidarCard, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        Self::parse(&text).map_err(|e| format!("{}: {e}", path.display()))
    }

    pub fn parse(text: &str) -> Result<CheckedLidarCard, String> {
        let card: LidarCard = toml::from_str(text).map_err(|e| e.to_string())?;
        let grid = &card.input.grid;
        if grid.height == 0 || grid.width == 0 {
            return Err("input height and width must be positive".into());
        }
        if grid.fov_up_deg <= grid.fov_down_deg {
            return Err(format!("fov_up_deg ({}) must be above fov_down_deg ({})", grid.fov_up_deg, grid.fov_down_deg));
        }
        if card.input.stds.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err("every input std must be a positive number".into());
        }
        if card.classes.is_empty() {
            return Err("the card lists no classes".into());
        }
        let mut dynamic = vec![false; card.classes.len()];
        for name in &card.groups.dynamic {
            let id = card.classes.iter().position(|c| c == name).ok_or_else(|| {
                format!("groups.dynamic names '{name}', which is not among the classes ({})", card.classes.join(", "))
            })?;
            dynamic[id] = true;
        }
        Ok(CheckedLidarCard { card, dynamic })
    }

    pub fn name(&self) -> &str {
        &self.card.name
    }
}

/// Whether a card file describes a range image (a LiDAR card) rather than an image input.
pub fn is_lidar_card(path: &Path) -> bool {
    let Ok(text) = std::fs::read_to_string(path) else { return false };
    let Ok(value) = text.parse::<toml::Table>() else { return false };
    value.get("input").and_then(|input| input.get("fov_up_deg")).is_some()
}
