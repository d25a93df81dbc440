//! A frame's per-pixel classes, as the image model saw them: what the LiDAR stage's camera
//! method looks up for each point that projects into the frame.
//!
//! The map keeps the model's own outputs, not a frame-sized raster: dense outputs (logits,
//! label maps, instance masks) as each tile's label map at the model's output resolution
//! with the tile's geometry, detections as boxes in frame pixels. [`ClassMap::class_at`]
//! follows the same conventions as [`Coverage`](super::Coverage): a frame pixel belongs to the
//! output pixel its centre falls in, letterbox padding belongs to no class, a pixel is inside
//! a box when its centre is, and overlapping boxes go to the higher score (then the earlier).
//!
//! Stored in the catalogue as bytes ([`ClassMap::to_bytes`]): a small JSON header and each
//! tile's labels LZ4-compressed (runs of one class compress well).

use serde::{Deserialize, Serialize};

use crate::vision::coverage::{NO_CLASS, PixelBox};
use crate::vision::preprocess::{PixelRect, Tile};

/// Marks the stored form and its version.
const MAGIC: &[u8; 6] = b"DMCM1\n";

/// One tile's dense output: labels `out_width` x `out_height` over a model input of
/// `input_width` x `input_height`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DenseTile {
    pub source: [u32; 4],
    pub content: [u32; 4],
    pub input_width: u32,
    pub input_height: u32,
    pub out_width: u32,
    pub out_height: u32,
    #[serde(skip)]
    pub labels: Vec<u32>,
}

/// Where a frame position falls in a dense output: tile, output pixel (`row * width + column`)
/// and its class.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DenseHit {
    pub tile: usize,
    pub cell: usize,
    pub label: u32,
}

impl DenseTile {
    /// Connected regions of one class (4-neighbours, at the output's resolution): per output
    /// pixel, its region's number, or `u32::MAX` where `keep` rejects the class.
    pub fn regions(&self, keep: impl Fn(u32) -> bool) -> Vec<u32> {
        let (w, h) = (self.out_width as usize, self.out_height as usize);
        let mut region = vec![u32::MAX; self.labels.len()];
        let mut next = 0_u32;
        let mut stack = Vec::new();
        for start in 0..self.labels.len() {
            let label = self.labels[start];
            if region[start] != u32::MAX || label == NO_CLASS || !keep(label) {
                continue;
            }
            region[start] = next;
            stack.push(start);
            while let Some(at) = stack.pop() {
                let (x, y) = (at % w, at / w);
                let neighbours = [
                    (x > 0).then(|| at - 1),
                    (x + 1 < w).then(|| at + 1),
                    (y > 0).then(|| at - w),
                    (y + 1 < h).then(|| at + w),
                ];
                for n in neighbours.into_iter().flatten() {
                    if region[n] == u32::MAX && self.labels[n] == label {
                        region[n] = next;
                        stack.push(n);
                    }
                }
            }
            next += 1;
        }
        region
    }
}

/// Where each class is in one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassMap {
    pub width: u32,
    pub height: u32,
    pub dense: Vec<DenseTile>,
    /// Detections in frame pixels, best first (stable for equal scores).
    pub boxes: Vec<[f64; 4]>,
    pub box_classes: Vec<u32>,
}

fn rect(r: PixelRect) -> [u32; 4] {
    [r.x, r.y, r.width, r.height]
}

impl ClassMap {
    pub fn new(width: u32, height: u32) -> ClassMap {
        ClassMap { width, height, dense: Vec::new(), boxes: Vec::new(), box_classes: Vec::new() }
    }

    /// Adds a tile's label map (see [`Coverage::add_label_map`](super::Coverage::add_label_map)).
    pub fn add_label_map(&mut self, tile: &Tile, labels: &[u32], out_w: usize, out_h: usize, input: (u32, u32)) {
        assert_eq!(labels.len(), out_w * out_h, "label map size");
        self.dense.push(DenseTile {
            source: rect(tile.source),
            content: rect(tile.content),
            input_width: input.0,
            input_height: input.1,
            out_width: out_w as u32,
            out_height: out_h as u32,
            labels: labels.to_vec(),
        });
    }

    /// Sets the detections, already in frame pixels.
    pub fn set_boxes(&mut self, boxes: &[PixelBox]) {
        let mut ranked: Vec<&PixelBox> = boxes.iter().filter(|b| b.x1 > b.x0 && b.y1 > b.y0).collect();
        ranked.sort_by(|a, b| b.score.total_cmp(&a.score));
        self.boxes = ranked.iter().map(|b| [b.x0, b.y0, b.x1, b.y1]).collect();
        self.box_classes = ranked.iter().map(|b| b.class).collect();
    }

    /// The class at frame position `(u, v)` (pixels, continuous: pixel `(i, j)` spans
    /// `i..i+1`, `j..j+1`); `None` outside the frame, in padding, or where nothing was found.
    pub fn class_at(&self, u: f64, v: f64) -> Option<u32> {
        if let Some(first) = self.boxes_at(u, v).next() {
            return Some(self.box_classes[first]);
        }
        self.dense_at(u, v).map(|hit| hit.label)
    }

    /// The boxes whose area holds the pixel at `(u, v)` (its centre inside), best first.
    pub fn boxes_at(&self, u: f64, v: f64) -> impl Iterator<Item = usize> + '_ {
        let centre = self.pixel_centre(u, v);
        self.boxes.iter().enumerate().filter_map(move |(i, b)| {
            let (cx, cy) = centre?;
            (b[0] <= cx && cx < b[2] && b[1] <= cy && cy < b[3]).then_some(i)
        })
    }

    /// The centre of the frame pixel holding `(u, v)`; `None` outside the frame.
    fn pixel_centre(&self, u: f64, v: f64) -> Option<(f64, f64)> {
        (u >= 0.0 && v >= 0.0 && u < f64::from(self.width) && v < f64::from(self.height))
            .then(|| (u.floor() + 0.5, v.floor() + 0.5))
    }

    /// The dense output pixel that frame position `(u, v)` falls in, and its class; `None`
    /// outside the frame, in padding, or where the output has no class.
    pub fn dense_at(&self, u: f64, v: f64) -> Option<DenseHit> {
        let (cx, cy) = self.pixel_centre(u, v)?;
        let (px, py) = (cx as u32, cy as u32);
        let (index, tile) = self.dense.iter().enumerate().find(|(_, t)| {
            let [x, y, w, h] = t.source;
            px >= x && px < x + w && py >= y && py < y + h
        })?;
        let ([sx, sy, sw, sh], [ix, iy, iw, ih]) = (tile.source, tile.content);
        // The pixel centre in model input pixels, then the output pixel it falls in.
        let input_x = f64::from(ix) + (cx - f64::from(sx)) * f64::from(iw) / f64::from(sw);
        let input_y = f64::from(iy) + (cy - f64::from(sy)) * f64::from(ih) / f64::from(sh);
        let out_x = (input_x * f64::from(tile.out_width) / f64::from(tile.input_width)).floor();
        let out_y = (input_y * f64::from(tile.out_height) / f64::from(tile.input_height)).floor();
        if out_x < 0.0 || out_y < 0.0 || out_x >= f64::from(tile.out_width) || out_y >= f64::from(tile.out_height) {
            return None;
        }
        let cell = out_y as usize * tile.out_width as usize + out_x as usize;
        let label = tile.labels[cell];
        (label != NO_CLASS).then_some(DenseHit { tile: index, cell, label })
    }

    /// The stored form: magic, header length (u32 LE), JSON header, then per dense tile its
    /// compressed labels' length (u32 LE) and the LZ4 block (size-prepended) of u32 LE labels.
    pub fn to_bytes(&self) -> Vec<u8> {
        let header = serde_json::to_vec(self).expect("a class map serialises");
        let mut bytes = Vec::with_capacity(header.len() + 64);
        bytes.extend_from_slice(MAGIC);
        bytes.extend_from_slice(&(header.len() as u32).to_le_bytes());
        bytes.extend_from_slice(&header);
        for tile in &self.dense {
            let raw: Vec<u8> = tile.labels.iter().flat_map(|l| l.to_le_bytes()).collect();
            let packed = lz4_flex::compress_prepend_size(&raw);
            bytes.extend_from_slice(&(packed.len() as u32).to_le_bytes());
            bytes.extend_from_slice(&packed);
        }
        bytes
    }

    /// Reads [`Self::to_bytes`]'s form back, checking every size.
    pub(crate) fn from_bytes(bytes: &[u8]) -> Result<ClassMap, String> {
        let rest = bytes.strip_prefix(MAGIC.as_slice()).ok_or("not a drivemeta class map (bad magic)")?;
        let (header, mut rest) = take_sized(rest).ok_or("class map: header cut short")?;
        let mut map: ClassMap = serde_json::from_slice(header).map_err(|e| format!("class map header: {e}"))?;
        if map.boxes.len() != map.box_classes.len() {
            return Err("class map: boxes and classes differ in number".into());
        }
        for tile in &mut map.dense {
            let (packed, after) = take_sized(rest).ok_or("class map: labels cut short")?;
            rest = after;
            let raw = lz4_flex::decompress_size_prepended(packed).map_err(|e| format!("class map labels: {e}"))?;
            let expected = tile.out_width as usize * tile.out_height as usize;
            if raw.len() != expected * 4 {
                return Err(format!("class map: {} label bytes, expected {}", raw.len(), expected * 4));
            }
            let [_, _, sw, sh] = tile.source;
            if sw == 0 || sh == 0 || tile.input_width == 0 || tile.input_height == 0 {
                return Err("class map: a tile has no area".into());
            }
            tile.labels = raw.chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        }
        if !rest.is_empty() {
            return Err("class map: trailing bytes".into());
        }
        Ok(map)
    }
}

/// A u32 LE length and that many bytes; the rest after them.
fn take_sized(bytes: &[u8]) -> Option<(&[u8], &[u8])> {
    let (length, rest) = bytes.split_first_chunk::<4>()?;
    let length = u32::from_le_bytes(*length) as usize;
    (rest.len() >= length).then(|| rest.split_at(length))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::Coverage;
    use std::collections::BTreeMap;

    fn full(width: u32, height: u32) -> PixelRect {
        PixelRect { x: 0, y: 0, width, height }
    }

    #[test]
    fn dense_lookup_follows_tiles_and_padding() {
        // An 8x4 frame letterboxed into a 4x4 input (content rows 1..3), output at half
        // resolution: output row 0 (centre at input row 1) is content, row 1 is padding.
        let tile = Tile { source: full(8, 4), content: PixelRect { x: 0, y: 1, width: 4, height: 2 } };
        let mut map = ClassMap::new(8, 4);
        map.add_label_map(&tile, &[5, 6, NO_CLASS, NO_CLASS], 2, 2, (4, 4));
        // Frame x 0..4 -> input x 0..2 -> output column 0; frame rows 0..2 -> input rows 1..2.
        assert_eq!(map.class_at(0.2, 0.2), Some(5));
        assert_eq!(map.class_at(3.9, 1.9), Some(5));
        assert_eq!(map.class_at(4.0, 0.0), Some(6));
        // Frame rows 2..4 map to input rows 2..3: output row 1, whose labels are no class.
        assert_eq!(map.class_at(1.0, 3.0), None);
        assert_eq!(map.class_at(-0.1, 0.0), None);
        assert_eq!(map.class_at(8.0, 0.0), None);
    }

    #[test]
    fn lookup_agrees_with_the_counted_shares() {
        // Two side-by-side tiles; the share of each class over every frame pixel's lookup
        // equals what Coverage counts when output and frame pixels line up.
        let left = Tile { source: PixelRect { x: 0, y: 0, width: 2, height: 2 }, content: full(2, 2) };
        let right = Tile { source: PixelRect { x: 2, y: 0, width: 4, height: 2 }, content: full(2, 2) };
        let (l, r) = ([1, 1, 1, 1], [1, 2, 2, NO_CLASS]);
        let mut map = ClassMap::new(6, 2);
        let mut coverage = Coverage::new(6, 2);
        for (tile, labels) in [(left, &l), (right, &r)] {
            map.add_label_map(&tile, labels, 2, 2, (2, 2));
            coverage.add_label_map(&tile, labels, 2, 2, (2, 2));
        }
        let mut looked_up: BTreeMap<u32, u32> = BTreeMap::new();
        for y in 0..2 {
            for x in 0..6 {
                if let Some(class) = map.class_at(f64::from(x) + 0.5, f64::from(y) + 0.5) {
                    *looked_up.entry(class).or_default() += 1;
                }
            }
        }
        let shares: BTreeMap<u32, f64> = looked_up.into_iter().map(|(c, n)| (c, f64::from(n) / 12.0)).collect();
        assert_eq!(shares, coverage.finish().0);
    }

    #[test]
    fn boxes_by_pixel_centre_and_score() {
        let mut map = ClassMap::new(20, 20);
        let b = |x0, y0, x1, y1, score, class| PixelBox { x0, y0, x1, y1, score, class };
        map.set_boxes(&[
            b(0.0, 0.0, 10.0, 10.0, 0.5, 1),
            b(5.0, 5.0, 15.0, 15.0, 0.9, 2),
            b(3.0, 3.0, 3.0, 9.0, 1.0, 9),
        ]);
        assert_eq!(map.class_at(1.0, 1.0), Some(1));
        assert_eq!(map.class_at(7.0, 7.0), Some(2)); // overlap: the higher score
        assert_eq!(map.class_at(16.0, 16.0), None);
        // Pixel 9 (centre 9.5) is inside 0..10; pixel 10 is not, even at u = 10.0.
        assert_eq!(map.class_at(9.99, 1.0), Some(1));
        assert_eq!(map.class_at(10.0, 1.0), None);
        // The same rule as the rasteriser: a box from 0.6 to 1.4 holds no pixel centre.
        map.set_boxes(&[b(0.6, 0.0, 1.4, 1.0, 1.0, 3)]);
        assert_eq!(map.class_at(0.9, 0.5), None);
        assert_eq!(map.class_at(1.1, 0.5), None);
        // Every box holding a pixel, best first.
        map.set_boxes(&[b(0.0, 0.0, 10.0, 10.0, 0.5, 1), b(5.0, 5.0, 15.0, 15.0, 0.9, 2)]);
        assert_eq!(map.boxes_at(7.0, 7.0).collect::<Vec<_>>(), vec![0, 1]);
        assert_eq!(map.boxes_at(1.0, 1.0).collect::<Vec<_>>(), vec![1]);
        assert_eq!(map.boxes_at(-1.0, 1.0).count(), 0);
    }

    #[test]
    fn regions_join_touching_pixels_of_one_class() {
        // 4 x 3: class 1 in two blobs (touching only diagonally), class 2 beside one of them.
        let labels = vec![1, 1, NO_CLASS, 1, /* */ NO_CLASS, NO_CLASS, 1, NO_CLASS, /* */ 2, 2, NO_CLASS, 1];
        let tile = DenseTile {
            source: [0, 0, 4, 3],
            content: [0, 0, 4, 3],
            input_width: 4,
            input_height: 3,
            out_width: 4,
            out_height: 3,
            labels,
        };
        let r = tile.regions(|class| class == 1);
        let none = u32::MAX;
        assert_eq!(r, vec![0, 0, none, 1, none, none, 2, none, none, none, none, 3]);
        let r = tile.regions(|_| true);
        assert_eq!(r[8..10], [3, 3], "class 2 is its own region");
        assert_ne!(r[0], r[6], "diagonal pixels do not touch");
    }

    #[test]
    fn bytes_round_trip_and_damage_is_an_error() {
        let mut map = ClassMap::new(8, 4);
        let tile = Tile { source: full(8, 4), content: full(4, 2) };
        let labels: Vec<u32> = (0..8).map(|i| if i < 5 { 3 } else { NO_CLASS }).collect();
        map.add_label_map(&tile, &labels, 4, 2, (4, 2));
        map.set_boxes(&[PixelBox { x0: 1.0, y0: 1.0, x1: 2.0, y1: 2.0, score: 0.7, class: 4 }]);
        let bytes = map.to_bytes();
        assert_eq!(ClassMap::from_bytes(&bytes).unwrap(), map);
        assert!(ClassMap::from_bytes(&bytes[..bytes.len() - 1]).is_err());
        assert!(ClassMap::from_bytes(b"PNG...").unwrap_err().contains("magic"));
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(ClassMap::from_bytes(&longer).unwrap_err().contains("trailing"));
    }
}
