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

/// Why a LiDAR card cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum LidarCardError {
    #[error("{}: {error}", path.display())]
    Unreadable { path: std::path::PathBuf, error: std::io::Error },
    /// Not TOML, or a key the card format does not have (the parser's message names it).
    #[error("{0}")]
    NotACard(Box<toml::de::Error>),
    /// A value the model cannot be run with: what to change.
    #[error("{0}")]
    Invalid(String),
    /// A card file's problem, with the file named.
    #[error("{}: {error}", path.display())]
    InFile { path: std::path::PathBuf, error: Box<LidarCardError> },
}

/// A card checked for use: the dynamic group as a flag per class id.
#[derive(Debug, Clone)]
pub struct CheckedLidarCard {
    pub card: LidarCard,
    pub dynamic: Vec<bool>,
}

impl CheckedLidarCard {
    pub fn from_file(path: &Path) -> Result<CheckedLidarCard, LidarCardError> {
        let text = std::fs::read_to_string(path)
            .map_err(|error| LidarCardError::Unreadable { path: path.to_path_buf(), error })?;
        Self::parse(&text).map_err(|error| LidarCardError::InFile { path: path.to_path_buf(), error: Box::new(error) })
    }

    pub fn parse(text: &str) -> Result<CheckedLidarCard, LidarCardError> {
        use LidarCardError::Invalid;
        let card: LidarCard = toml::from_str(text).map_err(|e| LidarCardError::NotACard(Box::new(e)))?;
        let grid = &card.input.grid;
        if grid.height == 0 || grid.width == 0 {
            return Err(Invalid("input height and width must be positive".into()));
        }
        if grid.fov_up_deg <= grid.fov_down_deg {
            return Err(Invalid(format!(
                "fov_up_deg ({}) must be above fov_down_deg ({})",
                grid.fov_up_deg, grid.fov_down_deg
            )));
        }
        if card.input.stds.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(Invalid("every input std must be a positive number".into()));
        }
        if card.classes.is_empty() {
            return Err(Invalid("the card lists no classes".into()));
        }
        let mut dynamic = vec![false; card.classes.len()];
        for name in &card.groups.dynamic {
            let id = card.classes.iter().position(|c| c == name).ok_or_else(|| {
                Invalid(format!(
                    "groups.dynamic names '{name}', which is not among the classes ({})",
                    card.classes.join(", ")
                ))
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

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> String {
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("cards/semantickitti_rangenet.toml"))
            .unwrap()
    }

    #[test]
    fn what_is_wrong_with_a_card_is_told_by_kind() {
        let card = shipped();
        assert!(CheckedLidarCard::parse(&card).is_ok());
        let invalid = |text: &str| match CheckedLidarCard::parse(text) {
            Err(LidarCardError::Invalid(problem)) => problem,
            other => panic!("{other:?}"),
        };
        let first_class = card.lines().find(|l| l.starts_with("dynamic")).unwrap();
        let problem = invalid(&card.replace(first_class, "dynamic = [\"unicorn\"]"));
        assert!(problem.starts_with("groups.dynamic names 'unicorn', which is not among the classes"), "{problem}");
        let fov_up = card.lines().find(|l| l.starts_with("fov_up_deg")).unwrap();
        assert!(invalid(&card.replace(fov_up, "fov_up_deg = -90.0")).contains("must be above fov_down_deg"));
        // Not TOML, or a key cards do not have: the parser's own message.
        assert!(matches!(CheckedLidarCard::parse("name = "), Err(LidarCardError::NotACard(_))));
        let unknown = CheckedLidarCard::parse(&format!("colour = 1\n{card}")).unwrap_err();
        assert!(matches!(&unknown, LidarCardError::NotACard(_)) && unknown.to_string().contains("colour"), "{unknown}");
        // From a file: the file is named before the problem.
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("card.toml");
        std::fs::write(&file, card.replace(fov_up, "fov_up_deg = -90.0")).unwrap();
        let refused = CheckedLidarCard::from_file(&file).unwrap_err();
        assert!(
            matches!(&refused, LidarCardError::InFile { error, .. } if matches!(**error, LidarCardError::Invalid(_)))
        );
        assert!(refused.to_string().starts_with(&format!("{}: fov_up_deg (-90)", file.display())), "{refused}");
        let missing = CheckedLidarCard::from_file(&dir.path().join("gone.toml")).unwrap_err();
        assert!(matches!(missing, LidarCardError::Unreadable { .. }), "{missing:?}");
    }
}
