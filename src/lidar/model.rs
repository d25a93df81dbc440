//! A LiDAR segmentation model (ONNX, range-image contract) checked against its card and held
//! as a pool of sessions: inputs and outputs as declared, and one run on an empty range image
//! whose output has the card's grid and class count, before any sweep is touched.

use std::path::{Path, PathBuf};

use ort::session::{Session, SessionOutputs};
use ort::value::{TensorElementType, TensorRef};

use super::card::{CheckedLidarCard, LidarOutput};
use super::range_image::RangeImage;
use crate::model::runtime::{self, ModelError, SessionOptions, shape_text, tensor_info};
use crate::model::{InferenceError, OutputItem, SessionPool, verified_sha256};
use crate::vision::coverage::argmax_logits;

pub struct LidarModel {
    pub card: CheckedLidarCard,
    pub path: PathBuf,
    pub sha256: String,
    pool: SessionPool,
}

impl std::fmt::Debug for LidarModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LidarModel").field("card", &self.card.name()).field("path", &self.path).finish()
    }
}

impl LidarModel {
    /// `expected_sha256`: the file must still be the one the run's configuration hashed.
    pub fn open(
        path: &Path,
        card: CheckedLidarCard,
        expected_sha256: Option<&str>,
        options: SessionOptions,
        sessions: usize,
    ) -> Result<LidarModel, ModelError> {
        let sha256 = verified_sha256(path, expected_sha256, |sha256, expected| {
            format!(
                "{}: the file changed while the run started (sha256 {sha256}, hashed {expected}); run again",
                path.display()
            )
        })?;
        let label = format!("{} ({})", card.name(), path.display());
        let mut first = runtime::open_session(path, options)?;
        check_signature(&first, &card, &label)?;
        // A dry run catches what declared shapes leave open (class count, output grid).
        let probe = card.card.input.grid.project(&[], None, card.card.input.missing_intensity);
        let dry_run = |session: &mut Session| {
            run(&card, session, &probe)
                .map_err(|e| InferenceError::call(&e, 1).to_string())
                .and_then(|outputs| pixel_labels(&card, &outputs).map(|_| ()))
        };
        dry_run(&mut first).map_err(|problem| ModelError::Mismatch {
            model: label.clone(),
            problems: vec![format!("on an empty range image: {problem}")],
        })?;
        let pool = SessionPool::filled(first, path, options, sessions, dry_run)?;
        Ok(LidarModel { card, path: path.to_path_buf(), sha256, pool })
    }

    /// The class of every pixel of a range image (blocking: call from a worker thread).
    pub fn segment(&self, image: &RangeImage) -> Result<Vec<u32>, InferenceError> {
        let mut session = self.pool.take();
        let outputs = run(&self.card, session.session(), image).map_err(|e| InferenceError::call(&e, 1))?;
        pixel_labels(&self.card, &outputs).map_err(InferenceError::Outputs)
    }
}

fn run<'s>(card: &CheckedLidarCard, session: &'s mut Session, image: &RangeImage) -> ort::Result<SessionOutputs<'s>> {
    let input = &card.card.input;
    let data = image.normalised(&input.means, &input.stds);
    let shape = [1_usize, 5, input.grid.height, input.grid.width];
    let value = TensorRef::from_array_view((shape, data.as_slice()))?;
    session.run(ort::inputs![input.name.as_str() => value])
}

fn pixel_labels(card: &CheckedLidarCard, outputs: &SessionOutputs<'_>) -> Result<Vec<u32>, String> {
    let grid = card.card.input.grid;
    let name = card.card.output.name();
    let item = OutputItem::only(outputs);
    let classes = card.card.classes.len();
    let labels = match &card.card.output {
        LidarOutput::Logits { .. } => {
            let (dims, logits) = item.floats(name, 4)?;
            if dims[1] != classes {
                return Err(format!("output '{name}' has {} classes, the card lists {classes}", dims[1]));
            }
            if (dims[2], dims[3]) != (grid.height, grid.width) {
                return Err(format!(
                    "output '{name}' is {}x{}, the range image {}x{}",
                    dims[2], dims[3], grid.height, grid.width
                ));
            }
            // NaN scores are an error there.
            argmax_logits(logits, classes, dims[2], dims[3])?
        }
        LidarOutput::Labels { .. } => {
            let (dims, ids) = item.integers(name)?;
            let (h, w) = match dims.as_slice() {
                [1, h, w] | [1, 1, h, w] => (*h, *w),
                _ => return Err(format!("output '{name}' has shape {dims:?}, expected [1, H, W]")),
            };
            if (h, w) != (grid.height, grid.width) {
                return Err(format!("output '{name}' is {h}x{w}, the range image {}x{}", grid.height, grid.width));
            }
            ids.iter()
                .map(|&id| {
                    u32::try_from(id)
                        .ok()
                        .filter(|&id| (id as usize) < classes)
                        .ok_or_else(|| format!("output '{name}' holds class {id}, the card lists {classes} classes"))
                })
                .collect::<Result<Vec<u32>, String>>()?
        }
    };
    Ok(labels)
}

fn check_signature(session: &Session, card: &CheckedLidarCard, model: &str) -> Result<(), ModelError> {
    let mut problems = Vec::new();
    let input = &card.card.input;
    let expected = [1, 5, input.grid.height as i64, input.grid.width as i64];
    match session.inputs().iter().find(|i| i.name() == input.name) {
        None => {
            let names: Vec<&str> = session.inputs().iter().map(|i| i.name()).collect();
            problems.push(format!(
                "the card's input '{}' is not an input of the model (it has: {})",
                input.name,
                names.join(", ")
            ));
        }
        Some(found) => match tensor_info(found.dtype()) {
            Some((TensorElementType::Float32, shape))
                if shape.len() == 4 && shape.iter().zip(expected).all(|(have, want)| *have < 0 || *have == want) => {}
            Some((ty, shape)) => problems.push(format!(
                "input '{}' is {ty:?}{}, the card implies Float32{} (range image [1, 5, H, W])",
                input.name,
                shape_text(&shape),
                shape_text(&expected)
            )),
            None => problems.push(format!("input '{}' is not a tensor", input.name)),
        },
    }
    for extra in session.inputs().iter().filter(|i| i.name() != input.name) {
        problems.push(format!("the model has an input '{}' the card does not feed", extra.name()));
    }
    let output = card.card.output.name();
    if !session.outputs().iter().any(|o| o.name() == output) {
        let names: Vec<&str> = session.outputs().iter().map(|o| o.name()).collect();
        problems
            .push(format!("the card's output '{output}' is not an output of the model (it has: {})", names.join(", ")));
    }
    if problems.is_empty() { Ok(()) } else { Err(ModelError::Mismatch { model: model.to_string(), problems }) }
}
