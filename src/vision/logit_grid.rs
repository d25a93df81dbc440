//! Sliding-window segmentation of frames larger than a model's input: where the windows go,
//! and the frame's logits summed over them before the argmax.
//!
//! Windows have the input's size and stay at the frame's own scale (no resampling, so a
//! model trained on 1024-pixel crops sees objects at the size it learned them). Neighbours
//! overlap by the card's share; positions are multiples of [`ALIGN`] pixels so that every
//! window's output pixels fall on one grid over the frame at the model's output stride (4
//! for SegFormer), and the last window along an axis ends at the frame's edge or just past
//! it (the part past the edge is padding and never counted). Where windows overlap, their
//! logits add up (the same argmax as their mean), so a pixel near a window's border, where a
//! model sees least context, is decided with its neighbour's view too.
//!
//! The summed logits are the memory this takes: classes x (width / stride) x (height /
//! stride) floats, 68 MiB for Mapillary Vistas' 124 classes on a 1920x1200 frame at stride
//! 4 (a full-resolution tensor would be 16 times that). A frame that would need more than
//! the card's budget fails with the reason instead.

use crate::vision::coverage::NO_CLASS;
use crate::vision::preprocess::{PixelRect, Tile};

/// Window positions are multiples of this many pixels (every output stride of common
/// segmentation models divides it: 1, 2, 4, 8, 16, 32).
pub const ALIGN: u32 = 32;

/// Start positions of windows of `window` pixels along an axis of `length`, neighbours
/// overlapping by about `overlap` of a window; the last one reaches the end.
pub fn window_starts(length: u32, window: u32, overlap: f64) -> Vec<u32> {
    if length <= window {
        return vec![0];
    }
    let span = length - window;
    let step = (f64::from(window) * (1.0 - overlap)).max(1.0);
    let count = (f64::from(span) / step).ceil() as u32 + 1;
    let last = span.div_ceil(ALIGN) * ALIGN;
    let mut starts: Vec<u32> = (0..count - 1)
        .map(|i| (u64::from(i) * u64::from(span) / u64::from(count - 1)) as u32 / ALIGN * ALIGN)
        .collect();
    starts.push(last);
    starts.dedup();
    starts
}

/// The windows over a `width` x `height` frame for a `window_w` x `window_h` input: each
/// window's content sits at the input's top left, padding after it where the frame ends.
pub fn plan_windows(width: u32, height: u32, window_w: u32, window_h: u32, overlap: f64) -> Vec<Tile> {
    let mut tiles = Vec::new();
    for &y in &window_starts(height, window_h, overlap) {
        for &x in &window_starts(width, window_w, overlap) {
            let (w, h) = (window_w.min(width - x), window_h.min(height - y));
            tiles.push(Tile {
                source: PixelRect { x, y, width: w, height: h },
                content: PixelRect { x: 0, y: 0, width: w, height: h },
            });
        }
    }
    tiles
}

/// A frame's logits summed over its windows, at the model's output stride.
#[derive(Debug)]
pub struct LogitGrid {
    classes: usize,
    stride: u32,
    /// Cells across and down.
    width: usize,
    height: usize,
    /// Class-major planes (`classes` x `height` x `width`), as a model's NCHW logits.
    sums: Vec<f32>,
    /// Windows that saw each cell.
    counts: Vec<u16>,
}

impl LogitGrid {
    /// A grid over a `frame_w` x `frame_h` frame for a model whose `classes` logits come at
    /// one output pixel per `stride` input pixels; refused past `max_bytes` of sums.
    pub(crate) fn new(
        frame_w: u32,
        frame_h: u32,
        stride: u32,
        classes: usize,
        max_bytes: u64,
    ) -> Result<LogitGrid, String> {
        if stride == 0 || !ALIGN.is_multiple_of(stride) {
            return Err(format!("sliding windows need an output stride that divides {ALIGN} pixels, not {stride}"));
        }
        let (width, height) = (frame_w.div_ceil(stride) as usize, frame_h.div_ceil(stride) as usize);
        let bytes = (classes * width * height * 4) as u64;
        if bytes > max_bytes {
            return Err(format!(
                "sliding windows over a {frame_w}x{frame_h} frame need {} MiB of logits ({classes} classes at 1/{stride} \
                 of the resolution), over the card's input.max_logits_mib = {}; raise it, or use resize = \"tiles\"",
                bytes.div_ceil(1 << 20),
                max_bytes >> 20
            ));
        }
        Ok(LogitGrid {
            classes,
            stride,
            width,
            height,
            sums: vec![0.0; classes * width * height],
            counts: vec![0; width * height],
        })
    }

    /// Adds one window's logits (`classes` x `out_h` x `out_w`, the model's output over the
    /// whole input): the output pixels over the window's content, at their cells.
    pub(crate) fn add_window(&mut self, tile: &Tile, logits: &[f32], out_h: usize, out_w: usize) -> Result<(), String> {
        if logits.len() != self.classes * out_h * out_w {
            return Err(format!("logits hold {} values, expected {} x {out_h} x {out_w}", logits.len(), self.classes));
        }
        if logits.iter().any(|v| v.is_nan()) {
            return Err("the model produced NaN logits".into());
        }
        let s = self.stride;
        let (x0, y0) = ((tile.source.x / s) as usize, (tile.source.y / s) as usize);
        // Output pixels whose centre lies in the content (the rest is padding).
        let cols = (tile.content.width.div_ceil(s) as usize).min(out_w).min(self.width.saturating_sub(x0));
        let rows = (tile.content.height.div_ceil(s) as usize).min(out_h).min(self.height.saturating_sub(y0));
        let plane = self.width * self.height;
        for class in 0..self.classes {
            for row in 0..rows {
                let from = &logits[(class * out_h + row) * out_w..][..cols];
                let at = class * plane + (y0 + row) * self.width + x0;
                for (sum, value) in self.sums[at..at + cols].iter_mut().zip(from) {
                    *sum += value;
                }
            }
        }
        for row in 0..rows {
            let at = (y0 + row) * self.width + x0;
            for count in &mut self.counts[at..at + cols] {
                *count = count.saturating_add(1);
            }
        }
        Ok(())
    }

    /// The label of every cell (`NO_CLASS` where no window reached it), cells across and
    /// down, and the tile over the frame that places them: its input is the grid's extent
    /// in frame pixels, as [`Coverage::add_label_map`](crate::vision::Coverage::add_label_map)
    /// takes it.
    pub fn finish(self, frame_w: u32, frame_h: u32) -> (Vec<u32>, usize, usize, Tile, (u32, u32)) {
        let plane = self.width * self.height;
        let mut best = vec![f32::NEG_INFINITY; plane];
        let mut labels = vec![NO_CLASS; plane];
        for class in 0..self.classes {
            let channel = &self.sums[class * plane..(class + 1) * plane];
            for (((value, best), label), count) in channel.iter().zip(&mut best).zip(&mut labels).zip(&self.counts) {
                if *count > 0 && *value > *best {
                    *best = *value;
                    *label = class as u32;
                }
            }
        }
        let whole = PixelRect { x: 0, y: 0, width: frame_w, height: frame_h };
        let extent = (self.width as u32 * self.stride, self.height as u32 * self.stride);
        (labels, self.width, self.height, Tile { source: whole, content: whole }, extent)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_cover_the_frame_aligned_and_overlapping() {
        // Pit30M's 1920 x 1200 under SegFormer's 1024 x 1024 windows, a quarter overlap.
        assert_eq!(window_starts(1920, 1024, 0.25), [0, 448, 896]);
        assert_eq!(window_starts(1200, 1024, 0.25), [0, 192]);
        // The stand-ins' 1024 x 640 input.
        assert_eq!(window_starts(1200, 640, 0.25), [0, 256, 576]);
        for (length, window, overlap) in [(1920, 1024, 0.25), (1200, 640, 0.5), (1000, 300, 0.0), (64, 32, 0.25)] {
            let starts = window_starts(length, window, overlap);
            assert!(starts.iter().all(|s| s % ALIGN == 0), "{starts:?}");
            // No gap between neighbours, and the last reaches the end.
            for pair in starts.windows(2) {
                assert!(pair[1] <= pair[0] + window, "{starts:?}");
            }
            assert!(starts.last().unwrap() + window >= length, "{starts:?}");
            assert!(*starts.last().unwrap() < length, "{starts:?}");
        }
        // A frame no larger than the window: one window, padded.
        assert_eq!(window_starts(500, 640, 0.25), [0]);
        let tiles = plan_windows(500, 300, 640, 640, 0.25);
        assert_eq!(tiles.len(), 1);
        assert_eq!((tiles[0].source.width, tiles[0].content.width, tiles[0].content.height), (500, 500, 300));
    }

    /// Logits `classes` x h x w, each pixel voting `class` by `strength`.
    fn votes(classes: usize, h: usize, w: usize, class: usize, strength: f32) -> Vec<f32> {
        let mut logits = vec![0.0; classes * h * w];
        logits[class * h * w..(class + 1) * h * w].fill(strength);
        logits
    }

    #[test]
    fn overlapping_windows_sum_their_logits() {
        // A 96 x 32 frame, windows of 64 x 32 at x = 0 and 32, stride 1 (full-resolution
        // logits). The left window says class 0 (strength 1), the right class 1 (strength 2):
        // columns 0..32 are 0, 32..64 (both) 1 (2 > 1), 64..96 are 1.
        let tiles = plan_windows(96, 32, 64, 32, 0.5);
        assert_eq!(tiles.iter().map(|t| t.source.x).collect::<Vec<_>>(), [0, 32]);
        let mut grid = LogitGrid::new(96, 32, 1, 2, u64::MAX).unwrap();
        grid.add_window(&tiles[0], &votes(2, 32, 64, 0, 1.0), 32, 64).unwrap();
        grid.add_window(&tiles[1], &votes(2, 32, 64, 1, 2.0), 32, 64).unwrap();
        let (labels, w, h, tile, extent) = grid.finish(96, 32);
        assert_eq!((w, h, extent), (96, 32, (96, 32)));
        assert_eq!(tile.source, PixelRect { x: 0, y: 0, width: 96, height: 32 });
        let row: Vec<u32> = labels[..96].to_vec();
        assert!(row[..32].iter().all(|&l| l == 0) && row[32..].iter().all(|&l| l == 1), "{row:?}");
        // The same at stride 4 (quarter-resolution logits): 24 x 8 cells.
        let mut grid = LogitGrid::new(96, 32, 4, 2, u64::MAX).unwrap();
        grid.add_window(&tiles[0], &votes(2, 8, 16, 1, 1.0), 8, 16).unwrap();
        grid.add_window(&tiles[1], &votes(2, 8, 16, 0, 3.0), 8, 16).unwrap();
        let (labels, w, _, _, _) = grid.finish(96, 32);
        assert_eq!(w, 24);
        assert!(labels[..8].iter().all(|&l| l == 1) && labels[8..24].iter().all(|&l| l == 0), "{labels:?}");
    }

    #[test]
    fn padding_is_never_counted_and_memory_is_bounded() {
        // A 40-pixel-wide frame in a 64-wide window: only 40 columns reach the grid.
        let tiles = plan_windows(40, 32, 64, 32, 0.25);
        let mut grid = LogitGrid::new(40, 32, 1, 2, u64::MAX).unwrap();
        grid.add_window(&tiles[0], &votes(2, 32, 64, 1, 1.0), 32, 64).unwrap();
        let (labels, w, _, _, _) = grid.finish(40, 32);
        assert_eq!(w, 40);
        assert!(labels.iter().all(|&l| l == 1));
        // 124 classes over 1920 x 1200 at stride 4: 68.1 MiB, within 512 MiB, not within 64.
        assert!(LogitGrid::new(1920, 1200, 4, 124, 512 << 20).is_ok());
        let refused = LogitGrid::new(1920, 1200, 4, 124, 64 << 20).unwrap_err();
        assert!(refused.contains("need 69 MiB of logits") && refused.contains("max_logits_mib = 64"), "{refused}");
        assert!(LogitGrid::new(96, 32, 3, 2, u64::MAX).unwrap_err().contains("output stride"));
        let mut nan = LogitGrid::new(64, 32, 1, 2, u64::MAX).unwrap();
        let mut logits = votes(2, 32, 64, 0, 1.0);
        logits[5] = f32::NAN;
        assert!(nan.add_window(&plan_windows(64, 32, 64, 32, 0.0)[0], &logits, 32, 64).unwrap_err().contains("NaN"));
    }
}
