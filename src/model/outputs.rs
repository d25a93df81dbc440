//! Reading a session call's outputs: each input's part of the batch, and what that part
//! says the tile covers.
//!
//! A call stacks `count` inputs on the batch axis, so every output the card names has
//! `count` as its first dimension (instance masks excepted: they have no batch axis, and a
//! masks model takes one input per call). [`OutputItem`] is input `index`'s slice of each
//! output, shaped as a batch of one, so that the interpretation below is written once for
//! a single input and a stacked call alike (the LiDAR model reads its output through it
//! too).

use ort::session::SessionOutputs;
use ort::value::{DynValue, TensorElementType};

use crate::model::card::{BoxFormat, Card, OutputSpec};
use crate::vision::coverage::{self, Coverage, NO_CLASS, PixelBox};
use crate::vision::logit_grid::LogitGrid;
use crate::vision::preprocess::Tile;

/// Input `index` of the `count` a call stacked: its part of the call's outputs.
#[derive(Clone, Copy)]
pub(crate) struct OutputItem<'o, 's> {
    outputs: &'o SessionOutputs<'s>,
    index: usize,
    count: usize,
}

impl<'o, 's> OutputItem<'o, 's> {
    /// Input `index` of a call on `count` stacked inputs.
    pub(crate) fn of(outputs: &'o SessionOutputs<'s>, index: usize, count: usize) -> OutputItem<'o, 's> {
        debug_assert!(index < count, "input {index} of {count}");
        OutputItem { outputs, index, count }
    }

    /// The outputs of a call on one input.
    pub(crate) fn only(outputs: &'o SessionOutputs<'s>) -> OutputItem<'o, 's> {
        OutputItem::of(outputs, 0, 1)
    }

    fn get(&self, name: &str) -> Result<&'o DynValue, String> {
        self.outputs.get(name).ok_or_else(|| format!("the model gave no output '{name}'"))
    }

    /// This input's float32 values of output `name` of rank `rank`, with its dimensions
    /// (the batch as 1).
    pub(crate) fn floats(&self, name: &str, rank: usize) -> Result<(Vec<usize>, &'o [f32]), String> {
        let (shape, data) = self.get(name)?.try_extract_tensor::<f32>().map_err(|e| format!("output '{name}': {e}"))?;
        if shape.len() != rank {
            return Err(format!("output '{name}' has shape {shape:?}, expected rank {rank}"));
        }
        part_of_batch(name, shape, data, self.index, self.count)
    }

    /// This input's integer values of output `name` (any integer type), with its dimensions.
    pub(crate) fn integers(&self, name: &str) -> Result<(Vec<usize>, Vec<i64>), String> {
        let (shape, data) = integers(self.get(name)?, name)?;
        let (dims, part) = part_of_batch(name, &shape, &data, self.index, self.count)?;
        Ok((dims, part.to_vec()))
    }

    /// This input's values of a small numeric output (scores, classes, counts).
    fn numbers(&self, name: &str) -> Result<Vec<f64>, String> {
        let (shape, data) = numbers(self.get(name)?, name)?;
        Ok(part_of_batch(name, &shape, &data, self.index, self.count)?.1.to_vec())
    }

    /// The whole of output `name`, for outputs with no batch axis (instance masks, whose
    /// first axis counts instances), which only a call on one input may read.
    fn unbatched(&self, name: &str) -> Result<&'o DynValue, String> {
        if self.count != 1 {
            return Err(format!("output '{name}' has no batch axis: the model takes one input per call"));
        }
        self.get(name)
    }

    fn unbatched_floats(&self, name: &str) -> Result<(Vec<usize>, &'o [f32]), String> {
        let (shape, data) =
            self.unbatched(name)?.try_extract_tensor::<f32>().map_err(|e| format!("output '{name}': {e}"))?;
        Ok((shape.iter().map(|&d| d.max(0) as usize).collect(), data))
    }

    fn unbatched_numbers(&self, name: &str) -> Result<Vec<f64>, String> {
        Ok(numbers(self.unbatched(name)?, name)?.1)
    }
}

/// Item `index` of a tensor whose first axis is a batch of `count`: its dimensions (the
/// batch as 1) and its values. Refuses a tensor whose batch is not `count` or whose values
/// do not fill its shape.
pub(crate) fn part_of_batch<'d, V>(
    name: &str,
    shape: &[i64],
    data: &'d [V],
    index: usize,
    count: usize,
) -> Result<(Vec<usize>, &'d [V]), String> {
    let mut dims: Vec<usize> = shape.iter().map(|&d| d.max(0) as usize).collect();
    let batch = if count == 1 { "a batch of 1".to_string() } else { format!("a batch of {count} (one per input)") };
    if dims.first() != Some(&count) {
        return Err(format!("output '{name}' has shape {shape:?}, expected {batch}"));
    }
    let per_item: usize = dims[1..].iter().product();
    if per_item.checked_mul(count) != Some(data.len()) {
        return Err(format!("output '{name}' has {} values for shape {shape:?}", data.len()));
    }
    dims[0] = 1;
    Ok((dims, &data[index * per_item..(index + 1) * per_item]))
}

/// Adds what one tile's outputs cover to its frame's coverage.
pub(crate) fn interpret(
    card: &Card,
    item: OutputItem<'_, '_>,
    tile: &Tile,
    coverage: &mut Coverage,
) -> Result<(), String> {
    let input = (card.card.input.width, card.card.input.height);
    match &card.card.output {
        OutputSpec::Logits { name } => {
            let (logits, classes, h, w) = logits_of(card, item, name)?;
            let labels = coverage::argmax_logits(logits, classes, h, w)?;
            coverage.add_label_map(tile, &labels, w, h, input);
        }
        OutputSpec::Labels { name } => {
            let (dims, ids) = item.integers(name)?;
            let (h, w) = match dims.as_slice() {
                [1, h, w] | [1, 1, h, w] => (*h, *w),
                _ => return Err(format!("output '{name}' has shape {dims:?} per input, expected [1, h, w]")),
            };
            let labels: Vec<u32> = ids.iter().map(|&id| u32::try_from(id).unwrap_or(NO_CLASS)).collect();
            coverage.add_label_map(tile, &labels, w, h, input);
        }
        OutputSpec::Boxes { boxes, scores, classes, count, format, min_score } => {
            let (dims, box_values) = item.floats(boxes, 3)?;
            let k = dims[1];
            if dims[2] != 4 {
                return Err(format!("output '{boxes}' has shape {dims:?} per input, expected [1, K, 4]"));
            }
            let score_values = item.numbers(scores)?;
            let class_values = item.numbers(classes)?;
            if score_values.len() != k || class_values.len() != k {
                return Err(format!("{k} boxes but {} scores and {} classes", score_values.len(), class_values.len()));
            }
            let valid = match count {
                Some(count) => {
                    let n = item.numbers(count)?.first().copied().unwrap_or(0.0);
                    if !(n.is_finite() && n >= 0.0) {
                        return Err(format!("output '{count}' is {n}"));
                    }
                    (n as usize).min(k)
                }
                None => k,
            };
            let (in_w, in_h) = (f64::from(input.0), f64::from(input.1));
            let mut found = Vec::new();
            for i in 0..valid {
                let score = score_values[i] as f32;
                if score.is_nan() {
                    return Err("the model produced a NaN score".into());
                }
                if score < *min_score {
                    continue;
                }
                let v: Vec<f64> = box_values[i * 4..i * 4 + 4].iter().map(|&x| f64::from(x)).collect();
                if v.iter().any(|x| !x.is_finite()) {
                    return Err("the model produced a non-finite box".into());
                }
                let (x0, y0, x1, y1) = match format {
                    BoxFormat::YxyxNormalized => (v[1] * in_w, v[0] * in_h, v[3] * in_w, v[2] * in_h),
                    BoxFormat::XyxyNormalized => (v[0] * in_w, v[1] * in_h, v[2] * in_w, v[3] * in_h),
                    BoxFormat::XyxyPixels => (v[0], v[1], v[2], v[3]),
                };
                found.push(PixelBox { x0, y0, x1, y1, score, class: class_id(class_values[i])? });
            }
            coverage.add_boxes(tile, found);
        }
        OutputSpec::Masks { masks, scores, classes, min_score, threshold } => {
            let (dims, mask_values) = item.unbatched_floats(masks)?;
            let (k, h, w) = match dims.as_slice() {
                [k, 1, h, w] | [1, k, h, w] | [k, h, w] => (*k, *h, *w),
                _ => return Err(format!("output '{masks}' has shape {dims:?}, expected [K, 1, h, w]")),
            };
            let score_values = item.unbatched_numbers(scores)?;
            let class_values = item.unbatched_numbers(classes)?;
            if score_values.len() != k || class_values.len() != k {
                return Err(format!("{k} masks but {} scores and {} classes", score_values.len(), class_values.len()));
            }
            let mut kept_masks = Vec::new();
            let mut instances = Vec::new();
            for i in 0..k {
                let score = score_values[i] as f32;
                if score.is_nan() {
                    return Err("the model produced a NaN score".into());
                }
                if score >= *min_score {
                    instances.push((class_id(class_values[i])?, score));
                    kept_masks.extend_from_slice(&mask_values[i * h * w..(i + 1) * h * w]);
                }
            }
            let labels = coverage::label_masks(&kept_masks, &instances, h, w, *threshold)?;
            coverage.add_label_map(tile, &labels, w, h, input);
            // An instance counts as an object where its mask covers any pixel.
            let shown = instances
                .iter()
                .enumerate()
                .filter(|(j, _)| kept_masks[j * h * w..(j + 1) * h * w].iter().any(|&p| p > *threshold));
            coverage.add_instances(shown.map(|(_, (class, _))| *class).collect::<Vec<_>>());
        }
    }
    Ok(())
}

/// Adds one sliding window's logits to the frame's grid, made at the first window once the
/// model's output stride is known (the input's width over the logits' width).
pub(crate) fn add_window_logits(
    card: &Card,
    item: OutputItem<'_, '_>,
    tile: &Tile,
    (frame_w, frame_h): (u32, u32),
    grid: &mut Option<LogitGrid>,
) -> Result<(), String> {
    let OutputSpec::Logits { name } = &card.card.output else {
        return Err("resize = \"sliding\" needs logits outputs".into());
    };
    let (logits, classes, h, w) = logits_of(card, item, name)?;
    let input = &card.card.input;
    let stride = input.width as usize / w.max(1);
    if w == 0 || h == 0 || stride * w != input.width as usize || stride * h != input.height as usize {
        return Err(format!(
            "output '{name}' is {w}x{h} for a {}x{} input: sliding windows need a whole output stride",
            input.width, input.height
        ));
    }
    if grid.is_none() {
        *grid = Some(LogitGrid::new(frame_w, frame_h, stride as u32, classes, input.max_logits_bytes())?);
    }
    grid.as_mut().expect("just made").add_window(tile, logits, h, w)
}

/// A logits output `[N, C, h, w]` whose class count is the card's: this input's (values,
/// C, h, w).
fn logits_of<'o>(
    card: &Card,
    item: OutputItem<'o, '_>,
    name: &str,
) -> Result<(&'o [f32], usize, usize, usize), String> {
    let (dims, logits) = item.floats(name, 4)?;
    let (classes, h, w) = (dims[1], dims[2], dims[3]);
    if classes != card.class_count() {
        return Err(format!("output '{name}' has {classes} classes, the card lists {}", card.class_count()));
    }
    Ok((logits, classes, h, w))
}

fn class_id(value: f64) -> Result<u32, String> {
    if value.is_finite() && value >= 0.0 && value < f64::from(u32::MAX) {
        Ok(value.round() as u32)
    } else {
        Err(format!("the model produced the class id {value}"))
    }
}

/// Any integer tensor as i64 values.
fn integers(value: &DynValue, name: &str) -> Result<(Vec<i64>, Vec<i64>), String> {
    let ty = value.dtype().tensor_type();
    let err = |e: ort::Error| format!("output '{name}': {e}");
    macro_rules! read {
        ($t:ty) => {{
            let (shape, data) = value.try_extract_tensor::<$t>().map_err(err)?;
            (shape.to_vec(), data.iter().map(|&v| v as i64).collect())
        }};
    }
    Ok(match ty {
        Some(TensorElementType::Int64) => read!(i64),
        Some(TensorElementType::Int32) => read!(i32),
        Some(TensorElementType::Int16) => read!(i16),
        Some(TensorElementType::Int8) => read!(i8),
        Some(TensorElementType::Uint8) => read!(u8),
        Some(TensorElementType::Uint16) => read!(u16),
        Some(TensorElementType::Uint32) => read!(u32),
        other => return Err(format!("output '{name}' is {other:?}, expected integer class ids")),
    })
}

/// Any numeric tensor as f64 values (small outputs: scores, classes, counts).
fn numbers(value: &DynValue, name: &str) -> Result<(Vec<i64>, Vec<f64>), String> {
    match value.dtype().tensor_type() {
        Some(TensorElementType::Float32) => {
            let (shape, data) = value.try_extract_tensor::<f32>().map_err(|e| format!("output '{name}': {e}"))?;
            Ok((shape.to_vec(), data.iter().map(|&v| f64::from(v)).collect()))
        }
        Some(TensorElementType::Float64) => {
            let (shape, data) = value.try_extract_tensor::<f64>().map_err(|e| format!("output '{name}': {e}"))?;
            Ok((shape.to_vec(), data.to_vec()))
        }
        _ => integers(value, name).map(|(shape, data)| (shape, data.into_iter().map(|v| v as f64).collect())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_input_reads_its_own_slice_of_a_stacked_output() {
        // Three inputs' [1, 2, 2] outputs stacked: input i holds 10 * i + 0..4.
        let data: Vec<i32> = (0..3).flat_map(|i| (0..4).map(move |v| 10 * i + v)).collect();
        for index in 0..3 {
            let (dims, part) = part_of_batch("logits", &[3, 2, 2], &data, index, 3).unwrap();
            assert_eq!(dims, [1, 2, 2]);
            let first = 10 * index as i32;
            assert_eq!(part, [first, first + 1, first + 2, first + 3]);
        }
        // A one-dimensional output (a detection count per input).
        let counts = [4.0, 0.0, 2.0];
        assert_eq!(part_of_batch("num", &[3], &counts, 2, 3).unwrap(), (vec![1], &counts[2..]));
    }

    #[test]
    fn an_output_whose_batch_is_not_the_calls_is_refused() {
        let data = [0.0_f32; 8];
        let error = part_of_batch("logits", &[1, 2, 4], &data, 0, 2).unwrap_err();
        assert!(error.contains("expected a batch of 2 (one per input)"), "{error}");
        let error = part_of_batch("logits", &[2, 1, 4], &data, 0, 1).unwrap_err();
        assert!(error.contains("expected a batch of 1"), "{error}");
        // A shape the values do not fill (a runtime bug, or a lying custom op).
        let error = part_of_batch("logits", &[2, 2, 4], &data, 1, 2).unwrap_err();
        assert!(error.contains("8 values for shape [2, 2, 4]"), "{error}");
    }
}
