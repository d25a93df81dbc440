//! What a model's input is, as its card's `[input]` section says: the tensor's name, layout,
//! dtype and size, how a frame is resized to it and how its pixels are normalised. Declared
//! here, beside the code that builds the tensor ([`super::preprocess`]); the card
//! ([`crate::model::card`]) reads and checks it.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputSpec {
    pub name: String,
    pub layout: Layout,
    pub dtype: InputDtype,
    pub width: u32,
    pub height: u32,
    #[serde(default)]
    pub resize: ResizePolicy,
    #[serde(default)]
    pub channels: ChannelOrder,
    #[serde(default = "one")]
    pub scale: f32,
    #[serde(default = "zeros")]
    pub mean: [f32; 3],
    #[serde(default = "ones")]
    pub std: [f32; 3],
    /// The pixel value (before normalisation) of letterbox padding.
    #[serde(default)]
    pub pad_value: u8,
    /// `resize = "sliding"`: the share of a window its neighbour overlaps, 0 to 0.9
    /// (default 0.25). Absent from cards that do not slide, so that their parameters (and the
    /// rows made with them) stay as they were.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub overlap: Option<f64>,
    /// `resize = "sliding"`: the most memory one frame's summed logits may take, MiB
    /// (default 512); a larger frame fails with the reason instead of taking more.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_logits_mib: Option<u64>,
}

impl InputSpec {
    pub const DEFAULT_OVERLAP: f64 = 0.25;
    pub const DEFAULT_MAX_LOGITS_MIB: u64 = 512;

    pub fn overlap(&self) -> f64 {
        self.overlap.unwrap_or(Self::DEFAULT_OVERLAP)
    }

    pub fn max_logits_bytes(&self) -> u64 {
        self.max_logits_mib.unwrap_or(Self::DEFAULT_MAX_LOGITS_MIB).saturating_mul(1 << 20)
    }
}

fn one() -> f32 {
    1.0
}
fn zeros() -> [f32; 3] {
    [0.0; 3]
}
fn ones() -> [f32; 3] {
    [1.0; 3]
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    Nchw,
    Nhwc,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InputDtype {
    Uint8,
    Float32,
}

/// How a frame becomes the model's fixed-size input.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ResizePolicy {
    /// Scale each axis to the input size (aspect ratio not kept).
    #[default]
    Stretch,
    /// Scale to fit, keeping the aspect ratio, and pad; padding is not counted.
    Letterbox,
    /// Cut wide frames into side-by-side tiles of about the input's aspect ratio, each
    /// stretched to the input size; small objects in wide frames stay visible.
    Tiles,
    /// Windows of the input's size over the frame at its own scale, overlapping by
    /// `overlap`, their logits summed where they overlap before the argmax (how SegFormer
    /// and most segmentation models are evaluated on frames larger than their crops).
    /// Logits outputs only.
    Sliding,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ChannelOrder {
    #[default]
    Rgb,
    Bgr,
}
