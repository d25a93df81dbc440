//! Which share of a frame each class covers, from any model output kind.
//!
//! Dense outputs (logits, label maps, instance masks) are counted per output pixel whose
//! centre falls inside the tile's content (letterbox padding is never counted), each pixel
//! standing for its share of the tile's frame pixels. Detection boxes are mapped back to frame
//! pixels and rasterised over the whole frame (a pixel is covered when its centre is inside
//! a box; where boxes overlap the higher score wins), so tiles never count a pixel twice.

use std::collections::BTreeMap;

use crate::vision::class_map::ClassMap;
use crate::vision::preprocess::Tile;

/// "No class" in a label map (background of boxes and masks).
pub const NO_CLASS: u32 = u32::MAX;

/// Shares of a frame's pixels by class id, 0..1; classes absent are 0.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ClassShares(pub BTreeMap<u32, f64>);

impl ClassShares {
    /// The total share of the classes `in_group` selects.
    pub fn group_share(&self, in_group: impl Fn(u32) -> bool) -> f64 {
        self.0.iter().filter(|(class, _)| in_group(**class)).map(|(_, share)| share).sum::<f64>().min(1.0)
    }
}

/// Accumulates one frame's coverage over its tiles.
#[derive(Debug, Clone)]
pub struct Coverage {
    frame: (u32, u32),
    frame_area: f64,
    /// Frame pixels per class (dense outputs).
    pixels: BTreeMap<u32, f64>,
    /// Boxes in frame pixel coordinates, rasterised at the end.
    boxes: Vec<PixelBox>,
    /// The per-pixel classes, when asked for ([`Coverage::keeping_class_map`]).
    class_map: Option<ClassMap>,
    /// Objects per class (boxes, instance masks), and how many tiles gave objects.
    instances: BTreeMap<u32, u32>,
    object_tiles: u32,
}

/// A detection box with its score and class, in pixels: of the model input as the model
/// gives it ([`Coverage::add_boxes`]), of the frame once mapped back ([`rasterise_boxes`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelBox {
    pub x0: f64,
    pub y0: f64,
    pub x1: f64,
    pub y1: f64,
    pub score: f32,
    pub class: u32,
}

impl Coverage {
    pub fn new(frame_width: u32, frame_height: u32) -> Coverage {
        Coverage {
            frame: (frame_width, frame_height),
            frame_area: f64::from(frame_width) * f64::from(frame_height),
            pixels: BTreeMap::new(),
            boxes: Vec::new(),
            class_map: None,
            instances: BTreeMap::new(),
            object_tiles: 0,
        }
    }

    /// Objects per class: the boxes that keep an area on the frame, or the instance masks,
    /// above the card's score. `None` where the model gives no objects (a semantic model),
    /// or gave them for several tiles of the frame: an object across two tiles would be
    /// counted twice, so several tiles are not counted at all.
    pub fn objects(&self) -> Option<&BTreeMap<u32, u32>> {
        (self.object_tiles == 1).then_some(&self.instances)
    }

    /// Adds a tile's instances (instance masks above the score, by class).
    pub fn add_instances(&mut self, classes: impl IntoIterator<Item = u32>) {
        self.object_tiles += 1;
        for class in classes {
            *self.instances.entry(class).or_default() += 1;
        }
    }

    /// The frame's width and height in pixels.
    pub fn frame_size(&self) -> (u32, u32) {
        self.frame
    }

    /// A coverage that also keeps where each class is ([`Coverage::finish_with_map`]).
    pub fn keeping_class_map(frame_width: u32, frame_height: u32) -> Coverage {
        Coverage {
            class_map: Some(ClassMap::new(frame_width, frame_height)),
            ..Coverage::new(frame_width, frame_height)
        }
    }

    /// Adds a tile's label map (`out_w` x `out_h`, over the whole model input of
    /// `input_w` x `input_h`).
    pub fn add_label_map(&mut self, tile: &Tile, labels: &[u32], out_w: usize, out_h: usize, input: (u32, u32)) {
        assert_eq!(labels.len(), out_w * out_h, "label map size");
        if let Some(map) = &mut self.class_map {
            map.add_label_map(tile, labels, out_w, out_h, input);
        }
        let (cols, rows) = (
            content_range(tile.content.x, tile.content.width, input.0, out_w),
            content_range(tile.content.y, tile.content.height, input.1, out_h),
        );
        let counted = (cols.len() * rows.len()) as f64;
        if counted == 0.0 {
            return;
        }
        let mut counts: BTreeMap<u32, u64> = BTreeMap::new();
        for row in rows {
            let line = &labels[row * out_w..(row + 1) * out_w];
            // Runs of one label are common: count them without a map lookup per pixel.
            let mut run_label = NO_CLASS;
            let mut run = 0_u64;
            for &label in &line[cols.clone()] {
                if label == run_label {
                    run += 1;
                } else {
                    if run > 0 {
                        *counts.entry(run_label).or_default() += run;
                    }
                    (run_label, run) = (label, 1);
                }
            }
            if run > 0 {
                *counts.entry(run_label).or_default() += run;
            }
        }
        let weight = tile.source.area() as f64 / counted;
        for (label, count) in counts {
            if label != NO_CLASS {
                *self.pixels.entry(label).or_default() += count as f64 * weight;
            }
        }
    }

    /// Adds a tile's detections (model input pixels), mapped back to the frame and clipped
    /// to the tile's source.
    pub fn add_boxes(&mut self, tile: &Tile, boxes: impl IntoIterator<Item = PixelBox>) {
        let (s, c) = (tile.source, tile.content);
        let sx = f64::from(s.width) / f64::from(c.width);
        let sy = f64::from(s.height) / f64::from(c.height);
        let map_x =
            |x: f64| (f64::from(s.x) + (x - f64::from(c.x)) * sx).clamp(f64::from(s.x), f64::from(s.x + s.width));
        let map_y =
            |y: f64| (f64::from(s.y) + (y - f64::from(c.y)) * sy).clamp(f64::from(s.y), f64::from(s.y + s.height));
        self.object_tiles += 1;
        for b in boxes {
            let mapped = PixelBox {
                x0: map_x(b.x0),
                y0: map_y(b.y0),
                x1: map_x(b.x1),
                y1: map_y(b.y1),
                score: b.score,
                class: b.class,
            };
            // A box wholly in a letterbox's padding (or inverted) is no object on the frame.
            if mapped.x1 > mapped.x0 && mapped.y1 > mapped.y0 {
                *self.instances.entry(mapped.class).or_default() += 1;
            }
            self.boxes.push(mapped);
        }
    }

    /// The frame's shares by class.
    pub fn finish(self) -> ClassShares {
        self.finish_with_map().0
    }

    /// The frame's shares by class, and its class map if this coverage keeps one.
    pub fn finish_with_map(mut self) -> (ClassShares, Option<ClassMap>) {
        let mut class_map = self.class_map.take();
        if let Some(map) = &mut class_map {
            map.set_boxes(&self.boxes);
        }
        for (class, pixels) in rasterise_boxes(&self.boxes) {
            *self.pixels.entry(class).or_default() += pixels as f64;
        }
        let area = self.frame_area;
        let shares = ClassShares(
            self.pixels.into_iter().filter(|(_, p)| *p > 0.0).map(|(class, p)| (class, (p / area).min(1.0))).collect(),
        );
        (shares, class_map)
    }
}

/// The output pixel indices (of `out_len`) whose centres fall within `start..start + len`
/// of an input axis `input_len` long.
fn content_range(start: u32, len: u32, input_len: u32, out_len: usize) -> std::ops::Range<usize> {
    let scale = out_len as f64 / f64::from(input_len);
    // Centre of output pixel i, in input pixels: (i + 0.5) / scale. Inside when
    // start <= centre < start + len.
    let first = (f64::from(start) * scale - 0.5).ceil().max(0.0) as usize;
    let end = ((f64::from(start + len) * scale - 0.5).ceil().max(0.0) as usize).min(out_len);
    first..end.max(first)
}

/// Pixels covered per class by boxes in frame coordinates: a pixel (px, py) is covered when
/// its centre is inside the box; overlaps go to the higher score (then the earlier box).
/// Exact and independent of the frame size: the plane is cut at the box edges and each cell
/// takes the best box covering it.
pub fn rasterise_boxes(boxes: &[PixelBox]) -> BTreeMap<u32, u64> {
    // Pixel index ranges [first, end) with centres inside [x0, x1).
    let span = |lo: f64, hi: f64| -> (i64, i64) { ((lo - 0.5).ceil() as i64, (hi - 0.5).ceil() as i64) };
    let mut ranked: Vec<(i64, i64, i64, i64, f32, u32)> = boxes
        .iter()
        .filter(|b| b.x1 > b.x0 && b.y1 > b.y0)
        .map(|b| {
            let (x0, x1) = span(b.x0, b.x1);
            let (y0, y1) = span(b.y0, b.y1);
            (x0, x1, y0, y1, b.score, b.class)
        })
        .filter(|r| r.1 > r.0 && r.3 > r.2)
        .collect();
    // Stable: equal scores keep the model's order.
    ranked.sort_by(|a, b| b.4.total_cmp(&a.4));
    let mut xs: Vec<i64> = ranked.iter().flat_map(|r| [r.0, r.1]).collect();
    let mut ys: Vec<i64> = ranked.iter().flat_map(|r| [r.2, r.3]).collect();
    xs.sort_unstable();
    xs.dedup();
    ys.sort_unstable();
    ys.dedup();
    let mut covered: BTreeMap<u32, u64> = BTreeMap::new();
    for yw in ys.windows(2) {
        for xw in xs.windows(2) {
            if let Some(best) = ranked.iter().find(|r| r.0 <= xw[0] && xw[1] <= r.1 && r.2 <= yw[0] && yw[1] <= r.3) {
                *covered.entry(best.5).or_default() += ((xw[1] - xw[0]) * (yw[1] - yw[0])) as u64;
            }
        }
    }
    covered
}

/// Per-pixel argmax of NCHW logits `[1, C, h, w]`: a label map. NaN logits are an error
/// (a broken model must not produce a measurement).
pub(crate) fn argmax_logits(logits: &[f32], classes: usize, height: usize, width: usize) -> Result<Vec<u32>, String> {
    let plane = height * width;
    if logits.len() != classes * plane {
        return Err(format!("logits hold {} values, expected {classes} x {height} x {width}", logits.len()));
    }
    let mut best = logits[..plane].to_vec();
    let mut labels = vec![0_u32; plane];
    // NaN is looked for in the same pass (the logits can be tens of megabytes).
    let mut nan = best.iter().any(|v| v.is_nan());
    for class in 1..classes {
        let channel = &logits[class * plane..(class + 1) * plane];
        for ((value, best), label) in channel.iter().zip(best.iter_mut()).zip(labels.iter_mut()) {
            nan |= value.is_nan();
            if *value > *best {
                *best = *value;
                *label = class as u32;
            }
        }
    }
    if nan {
        return Err("the model produced NaN logits".into());
    }
    Ok(labels)
}

/// A label map from instance masks `[K, h, w]`: each pixel takes the class of the
/// highest-scoring instance whose mask exceeds `threshold` there.
pub(crate) fn label_masks(
    masks: &[f32],
    instances: &[(u32, f32)],
    height: usize,
    width: usize,
    threshold: f32,
) -> Result<Vec<u32>, String> {
    let plane = height * width;
    if masks.len() != instances.len() * plane {
        return Err(format!("masks hold {} values, expected {} x {height} x {width}", masks.len(), instances.len()));
    }
    let mut order: Vec<usize> = (0..instances.len()).collect();
    order.sort_by(|&a, &b| instances[b].1.total_cmp(&instances[a].1));
    let mut labels = vec![NO_CLASS; plane];
    // Lowest score first, so higher scores overwrite.
    for &k in order.iter().rev() {
        let mask = &masks[k * plane..(k + 1) * plane];
        if mask.iter().any(|v| v.is_nan()) {
            return Err("the model produced NaN mask values".into());
        }
        for (label, value) in labels.iter_mut().zip(mask) {
            if *value > threshold {
                *label = instances[k].0;
            }
        }
    }
    Ok(labels)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::preprocess::PixelRect;

    fn full_rect(width: u32, height: u32) -> PixelRect {
        PixelRect { x: 0, y: 0, width, height }
    }

    fn b(x0: f64, y0: f64, x1: f64, y1: f64, score: f32, class: u32) -> PixelBox {
        PixelBox { x0, y0, x1, y1, score, class }
    }

    #[test]
    fn boxes_union_and_overlap_priority() {
        // Two 10x10 boxes overlapping in a 5x5 corner; the higher score takes the overlap.
        let covered = rasterise_boxes(&[b(0.0, 0.0, 10.0, 10.0, 0.5, 1), b(5.0, 5.0, 15.0, 15.0, 0.9, 2)]);
        assert_eq!(covered, BTreeMap::from([(1, 75), (2, 100)]));
        // Pixel centres decide: a box from 0.4 to 1.6 covers pixel 0 (centre 0.5) and 1 (1.5).
        assert_eq!(rasterise_boxes(&[b(0.4, 0.0, 1.6, 1.0, 1.0, 3)]), BTreeMap::from([(3, 2)]));
        assert_eq!(rasterise_boxes(&[b(0.6, 0.0, 1.4, 1.0, 1.0, 3)]), BTreeMap::new());
        // A box inside another with a lower score adds nothing.
        let covered = rasterise_boxes(&[b(0.0, 0.0, 4.0, 4.0, 0.9, 1), b(1.0, 1.0, 2.0, 2.0, 0.1, 2)]);
        assert_eq!(covered, BTreeMap::from([(1, 16)]));
    }

    #[test]
    fn label_maps_count_content_only() {
        // 4x4 input, letterboxed content in rows 1..3; the output is at half resolution.
        let tile = Tile { source: full_rect(8, 4), content: PixelRect { x: 0, y: 1, width: 4, height: 2 } };
        // Output 2x2: centres at input rows 1 and 3 -> only output row 0 (centre 1.0) is inside 1..3.
        let labels = [5, 6, 9, 9];
        let mut coverage = Coverage::new(8, 4);
        coverage.add_label_map(&tile, &labels, 2, 2, (4, 4));
        let shares = coverage.finish();
        assert_eq!(shares.0, BTreeMap::from([(5, 0.5), (6, 0.5)]));
    }

    #[test]
    fn tiles_add_up_to_the_frame() {
        let mut coverage = Coverage::new(6, 2);
        let left = Tile { source: PixelRect { x: 0, y: 0, width: 2, height: 2 }, content: full_rect(2, 2) };
        let right = Tile { source: PixelRect { x: 2, y: 0, width: 4, height: 2 }, content: full_rect(2, 2) };
        coverage.add_label_map(&left, &[1, 1, 1, 1], 2, 2, (2, 2));
        coverage.add_label_map(&right, &[1, 2, 2, NO_CLASS], 2, 2, (2, 2));
        let shares = coverage.finish();
        assert_eq!(shares.0, BTreeMap::from([(1, 6.0 / 12.0), (2, 4.0 / 12.0)]));
        assert!((shares.group_share(|c| c == 1 || c == 2) - 10.0 / 12.0).abs() < 1e-15);
    }

    #[test]
    fn objects_are_the_boxes_on_the_frame_of_one_tile() {
        let tile = Tile { source: full_rect(100, 50), content: full_rect(100, 50) };
        let mut coverage = Coverage::new(100, 50);
        assert_eq!(coverage.objects(), None, "no detections added: not a detector");
        let b = |x0: f64, x1: f64, class: u32| PixelBox { x0, y0: 0.0, x1, y1: 10.0, score: 0.9, class };
        // Two cars, one person; a box wholly outside the frame is no object.
        coverage.add_boxes(&tile, [b(0.0, 10.0, 3), b(20.0, 30.0, 3), b(40.0, 45.0, 1), b(150.0, 160.0, 3)]);
        assert_eq!(coverage.objects(), Some(&BTreeMap::from([(1, 1), (3, 2)])));
        // A second tile: an object across both would count twice, so nothing is counted.
        coverage.add_boxes(&tile, [b(0.0, 10.0, 3)]);
        assert_eq!(coverage.objects(), None);
        let mut masks = Coverage::new(100, 50);
        masks.add_instances([1, 1, 2]);
        assert_eq!(masks.objects(), Some(&BTreeMap::from([(1, 2), (2, 1)])));
    }

    #[test]
    fn boxes_map_back_through_the_tile() {
        // Right half of a 200x100 frame stretched into a 50x50 input.
        let tile = Tile { source: PixelRect { x: 100, y: 0, width: 100, height: 100 }, content: full_rect(50, 50) };
        let mut coverage = Coverage::new(200, 100);
        coverage.add_boxes(&tile, [PixelBox { x0: 0.0, y0: 0.0, x1: 25.0, y1: 50.0, score: 1.0, class: 7 }]);
        // Boxes leaving the tile are clipped to it.
        coverage.add_boxes(&tile, [PixelBox { x0: -10.0, y0: 0.0, x1: 0.0, y1: 50.0, score: 1.0, class: 8 }]);
        assert_eq!(coverage.finish().0, BTreeMap::from([(7, 0.25)]));
    }

    #[test]
    fn argmax_and_masks() {
        // 2 classes over 1x3 pixels.
        let logits = [0.0, 5.0, 1.0, 1.0, 2.0, 1.0];
        assert_eq!(argmax_logits(&logits, 2, 1, 3).unwrap(), vec![1, 0, 0]);
        assert!(argmax_logits(&[f32::NAN, 0.0], 2, 1, 1).is_err());
        assert!(argmax_logits(&logits, 3, 1, 3).is_err());
        let masks = [0.9, 0.9, 0.1, /* second */ 0.0, 0.8, 0.8];
        let labels = label_masks(&masks, &[(3, 0.5), (4, 0.9)], 1, 3, 0.5).unwrap();
        assert_eq!(labels, vec![3, 4, 4]);
    }
}
