//! A frame to a model input: where each part of the frame goes (the resize policy), the
//! resampling, and the tensor layout, dtype, channel order and normalisation the card asks for.

use fast_image_resize as fir;

use super::input::{ChannelOrder, InputDtype, InputSpec, Layout, ResizePolicy};
use crate::vision::RgbFrame;

/// An axis-aligned rectangle of whole pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PixelRect {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

impl PixelRect {
    pub fn area(&self) -> u64 {
        u64::from(self.width) * u64::from(self.height)
    }
}

/// One model run: the part of the frame it sees (`source`) and where that part lands in the
/// model input (`content`); input pixels outside `content` are padding and never counted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tile {
    pub source: PixelRect,
    pub content: PixelRect,
}

/// The model runs a frame of `width` x `height` takes under the card's resize policy.
pub fn plan_tiles(width: u32, height: u32, input: &InputSpec) -> Vec<Tile> {
    let (in_w, in_h) = (input.width, input.height);
    let whole = PixelRect { x: 0, y: 0, width, height };
    let full_input = PixelRect { x: 0, y: 0, width: in_w, height: in_h };
    match input.resize {
        ResizePolicy::Stretch => vec![Tile { source: whole, content: full_input }],
        ResizePolicy::Letterbox => {
            let scale = (f64::from(in_w) / f64::from(width)).min(f64::from(in_h) / f64::from(height));
            let content_w = ((f64::from(width) * scale).round() as u32).clamp(1, in_w);
            let content_h = ((f64::from(height) * scale).round() as u32).clamp(1, in_h);
            let content =
                PixelRect { x: (in_w - content_w) / 2, y: (in_h - content_h) / 2, width: content_w, height: content_h };
            vec![Tile { source: whole, content }]
        }
        ResizePolicy::Sliding => crate::vision::logit_grid::plan_windows(width, height, in_w, in_h, input.overlap()),
        ResizePolicy::Tiles => {
            // As many side-by-side tiles as make each about the input's aspect ratio.
            let frame_aspect = f64::from(width) / f64::from(height);
            let input_aspect = f64::from(in_w) / f64::from(in_h);
            let count = ((frame_aspect / input_aspect).round() as u32).clamp(1, width);
            (0..count)
                .map(|i| {
                    let x0 = (u64::from(i) * u64::from(width) / u64::from(count)) as u32;
                    let x1 = (u64::from(i + 1) * u64::from(width) / u64::from(count)) as u32;
                    Tile { source: PixelRect { x: x0, y: 0, width: x1 - x0, height }, content: full_input }
                })
                .collect()
        }
    }
}

/// A model input tensor: shape `[1, 3, H, W]` (NCHW) or `[1, H, W, 3]` (NHWC).
#[derive(Debug, Clone, PartialEq)]
pub enum InputTensor {
    Uint8 { shape: [usize; 4], data: Vec<u8> },
    Float32 { shape: [usize; 4], data: Vec<f32> },
}

impl InputTensor {
    pub fn shape(&self) -> [usize; 4] {
        match self {
            InputTensor::Uint8 { shape, .. } | InputTensor::Float32 { shape, .. } => *shape,
        }
    }

    /// How many inputs the tensor stacks on its batch axis.
    pub fn batch(&self) -> usize {
        self.shape()[0]
    }

    /// Stacks `next` (an input of the same model) after this one on the batch axis: one
    /// session call then runs both.
    pub fn stack(&mut self, next: &InputTensor) {
        let (ours, theirs) = (self.shape(), next.shape());
        assert_eq!(ours[1..], theirs[1..], "stacked inputs of one model have one shape");
        match (self, next) {
            (InputTensor::Uint8 { shape, data }, InputTensor::Uint8 { data: more, .. }) => {
                data.extend_from_slice(more);
                shape[0] += theirs[0];
            }
            (InputTensor::Float32 { shape, data }, InputTensor::Float32 { data: more, .. }) => {
                data.extend_from_slice(more);
                shape[0] += theirs[0];
            }
            _ => panic!("stacked inputs of one model have one dtype"),
        }
    }
}

/// Resamples one tile of a frame into a model input. `resizer` keeps its scratch buffers
/// between calls (one per worker thread).
pub fn fill_input(frame: &RgbFrame, tile: &Tile, input: &InputSpec, resizer: &mut fir::Resizer) -> InputTensor {
    let content = resample(frame, tile, resizer);
    let (in_w, in_h) = (input.width as usize, input.height as usize);
    let channel_of = |c: usize| match input.channels {
        ChannelOrder::Rgb => c,
        ChannelOrder::Bgr => 2 - c,
    };
    let shape = match input.layout {
        Layout::Nchw => [1, 3, in_h, in_w],
        Layout::Nhwc => [1, in_h, in_w, 3],
    };
    let index = |y: usize, x: usize, c: usize| match input.layout {
        Layout::Nchw => (c * in_h + y) * in_w + x,
        Layout::Nhwc => (y * in_w + x) * 3 + c,
    };
    let (cx, cy, cw, ch) =
        (tile.content.x as usize, tile.content.y as usize, tile.content.width as usize, tile.content.height as usize);
    // The value of input channel `c` at input pixel (x, y): padding outside the content.
    let pixel = |y: usize, x: usize, c: usize| -> u8 {
        if x >= cx && x < cx + cw && y >= cy && y < cy + ch {
            content[((y - cy) * cw + (x - cx)) * 3 + channel_of(c)]
        } else {
            input.pad_value
        }
    };
    match input.dtype {
        InputDtype::Uint8 => {
            let mut data = vec![0_u8; in_w * in_h * 3];
            if input.layout == Layout::Nhwc && input.channels == ChannelOrder::Rgb && cw == in_w && ch == in_h {
                data.copy_from_slice(&content);
            } else {
                for y in 0..in_h {
                    for x in 0..in_w {
                        for c in 0..3 {
                            data[index(y, x, c)] = pixel(y, x, c);
                        }
                    }
                }
            }
            InputTensor::Uint8 { shape, data }
        }
        InputDtype::Float32 => {
            // value = (pixel * scale - mean) / std, as a lookup table per channel.
            let tables: Vec<[f32; 256]> = (0..3)
                .map(|c| std::array::from_fn(|v| (v as f32 * input.scale - input.mean[c]) / input.std[c]))
                .collect();
            let mut data = vec![0_f32; in_w * in_h * 3];
            for y in 0..in_h {
                for x in 0..in_w {
                    for c in 0..3 {
                        data[index(y, x, c)] = tables[c][usize::from(pixel(y, x, c))];
                    }
                }
            }
            InputTensor::Float32 { shape, data }
        }
    }
}

/// The tile's source pixels resampled to the content size (RGB, row-major).
fn resample(frame: &RgbFrame, tile: &Tile, resizer: &mut fir::Resizer) -> Vec<u8> {
    let (source, content) = (tile.source, tile.content);
    let whole_frame = source.x == 0 && source.y == 0 && source.width == frame.width && source.height == frame.height;
    if whole_frame && content.width == frame.width && content.height == frame.height {
        return frame.pixels.clone();
    }
    let src = fir::images::ImageRef::new(frame.width, frame.height, &frame.pixels, fir::PixelType::U8x3)
        .expect("an RgbFrame's buffer matches its size");
    let mut dst = fir::images::Image::new(content.width, content.height, fir::PixelType::U8x3);
    let options = fir::ResizeOptions::new().resize_alg(fir::ResizeAlg::Convolution(fir::FilterType::Bilinear)).crop(
        f64::from(source.x),
        f64::from(source.y),
        f64::from(source.width),
        f64::from(source.height),
    );
    resizer.resize(&src, &mut dst, &options).expect("U8x3 to U8x3 with a valid crop");
    dst.into_vec()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(layout: Layout, dtype: InputDtype, width: u32, height: u32, resize: ResizePolicy) -> InputSpec {
        InputSpec {
            name: "x".into(),
            layout,
            dtype,
            width,
            height,
            resize,
            channels: ChannelOrder::Rgb,
            scale: 1.0,
            mean: [0.0; 3],
            std: [1.0; 3],
            pad_value: 0,
            overlap: None,
            max_logits_mib: None,
        }
    }

    #[test]
    fn tiles_letterbox_and_stretch_geometry() {
        let square = spec(Layout::Nchw, InputDtype::Float32, 300, 300, ResizePolicy::Tiles);
        // KITTI 1242x375: three tiles side by side, covering every column once.
        let tiles = plan_tiles(1242, 375, &square);
        assert_eq!(tiles.len(), 3);
        assert_eq!(tiles.iter().map(|t| t.source.width).sum::<u32>(), 1242);
        assert_eq!(tiles[1].source.x, 414);
        // Pit30M 1920x1200 (1.6:1): two tiles.
        assert_eq!(plan_tiles(1920, 1200, &square).len(), 2);
        // A frame narrower than the input: one tile.
        assert_eq!(plan_tiles(300, 600, &square).len(), 1);

        let letterbox = spec(Layout::Nchw, InputDtype::Float32, 32, 32, ResizePolicy::Letterbox);
        let tile = plan_tiles(64, 32, &letterbox)[0];
        assert_eq!(tile.content, PixelRect { x: 0, y: 8, width: 32, height: 16 });
        let tile =
            plan_tiles(1920, 1200, &spec(Layout::Nchw, InputDtype::Float32, 640, 640, ResizePolicy::Letterbox))[0];
        assert_eq!(tile.content, PixelRect { x: 0, y: 120, width: 640, height: 400 });
    }

    #[test]
    fn layouts_channels_and_normalisation() {
        // A 2x1 frame: red, then blue.
        let frame = RgbFrame::new(2, 1, vec![255, 0, 0, 0, 0, 255]);
        let mut resizer = fir::Resizer::new();
        let mut input = spec(Layout::Nchw, InputDtype::Float32, 2, 1, ResizePolicy::Stretch);
        input.scale = 1.0 / 255.0;
        input.mean = [0.5; 3];
        input.std = [0.5; 3];
        let tile = plan_tiles(2, 1, &input)[0];
        let InputTensor::Float32 { shape, data } = fill_input(&frame, &tile, &input, &mut resizer) else { panic!() };
        assert_eq!(shape, [1, 3, 1, 2]);
        assert_eq!(data, vec![1.0, -1.0, -1.0, -1.0, -1.0, 1.0]);

        input.layout = Layout::Nhwc;
        input.channels = ChannelOrder::Bgr;
        let InputTensor::Float32 { shape, data } = fill_input(&frame, &tile, &input, &mut resizer) else { panic!() };
        assert_eq!(shape, [1, 1, 2, 3]);
        assert_eq!(data, vec![-1.0, -1.0, 1.0, 1.0, -1.0, -1.0]);

        let raw = spec(Layout::Nhwc, InputDtype::Uint8, 2, 1, ResizePolicy::Stretch);
        assert_eq!(
            fill_input(&frame, &tile, &raw, &mut resizer),
            InputTensor::Uint8 { shape: [1, 1, 2, 3], data: frame.pixels.clone() }
        );
    }

    #[test]
    fn stacked_inputs_follow_each_other_on_the_batch_axis() {
        let mut batch = InputTensor::Float32 { shape: [1, 3, 1, 2], data: vec![0.0; 6] };
        batch.stack(&InputTensor::Float32 { shape: [1, 3, 1, 2], data: vec![1.0; 6] });
        batch.stack(&InputTensor::Float32 { shape: [1, 3, 1, 2], data: vec![2.0; 6] });
        assert_eq!(batch.batch(), 3);
        let InputTensor::Float32 { shape, data } = batch else { panic!() };
        assert_eq!(shape, [3, 3, 1, 2]);
        assert_eq!(data, [[0.0; 6], [1.0; 6], [2.0; 6]].concat());
    }

    #[test]
    fn letterbox_pads_and_resamples() {
        // 4x2 uniform grey into a 2x2 input: one row of content, one of padding... centred.
        let frame = RgbFrame::filled(4, 2, [100, 100, 100]);
        let mut input = spec(Layout::Nhwc, InputDtype::Uint8, 2, 2, ResizePolicy::Letterbox);
        input.pad_value = 7;
        let tile = plan_tiles(4, 2, &input)[0];
        assert_eq!(tile.content, PixelRect { x: 0, y: 0, width: 2, height: 1 });
        let InputTensor::Uint8 { data, .. } = fill_input(&frame, &tile, &input, &mut fir::Resizer::new()) else {
            panic!()
        };
        assert_eq!(data, vec![100, 100, 100, 100, 100, 100, 7, 7, 7, 7, 7, 7]);
    }
}
