//! Pure image computation for the image stage: decoding camera files to RGB, turning a frame
//! into a model's input tensor (resize policies, layouts, normalisation), and counting which
//! share of a frame's pixels each class covers (label maps, logits, boxes, instance masks),
//! and sliding windows over frames larger than a model's input.
//!
//! Nothing here touches the catalogue or the ONNX Runtime: the stage
//! ([`stage::image`](crate::stage::image)) and the model runtime
//! ([`model::runtime`](crate::model::runtime)) do the I/O.

pub mod class_map;
pub mod coverage;
pub mod decode;
pub mod input;
pub mod logit_grid;
pub mod preprocess;

pub use class_map::ClassMap;
pub use coverage::{ClassShares, Coverage};
pub use decode::{DecodeError, RgbFrame};
pub use preprocess::{InputTensor, PixelRect, Tile};
