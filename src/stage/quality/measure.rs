//! Pure image-quality statistics of one frame's luma: exposure, sharpness, motion blur and
//! glare. No I/O; every statistic has a closed form on simple images (the tests) and a numpy
//! oracle on real ones (`scripts/oracle_quality.py`).
//!
//! - **Luma**: BT.601 weights in 8-bit fixed point, `(77 R + 150 G + 29 B + 128) >> 8`; of a
//!   lossy WebP, its own Y plane stretched from video range, `round(255 (Y - 16) / 219)`
//!   ([`luma_of_video_y`]: the same number without a round trip through RGB).
//! - **Exposure**: the mean luma, and the shares of pixels below [`Thresholds::dark_below`]
//!   (crushed shadows) and above [`Thresholds::bright_above`] (blown highlights).
//! - **Sharpness**: the variance of the 4-neighbour Laplacian over interior pixels
//!   (Pech-Pacheco et al., 2000): high for crisp edges, near 0 for a defocused or flat image.
//! - **Motion blur**: a blur along one direction removes the gradients along it. With `E(d)`
//!   the summed squared difference between neighbours in direction `d`, compared within
//!   each pair of perpendicular directions at the same distance (0 and 90 degrees; 45 and
//!   135): the larger of `1 - min E / max E` of the two pairs. Near 0 for isotropic detail,
//!   towards 1 for a frame streaked in any direction; NULL for a flat one. Scenes with
//!   strongly oriented structure (a fence) also score high, so it is a filter to look at
//!   frames with, not a verdict.
//! - **Glare**: blobs of saturated pixels (luma >= [`Thresholds::saturated_from`], joined
//!   4-connected) of at least [`Thresholds::glare_min_share`] of the frame: the sun, its
//!   reflections, headlights. Specular points below that size are not glare.

use crate::vision::decode::LumaSource;

/// What counts as under- and over-exposed and as glare. Part of the stage's parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Thresholds {
    /// Luma below this is under-exposed: below the nominal black (16) of video-range coding.
    pub dark_below: u8,
    /// Luma above this is over-exposed: above the nominal white (235) plus a margin.
    pub bright_above: u8,
    /// Luma at or above this is saturated (a glare blob's pixels).
    pub saturated_from: u8,
    /// A saturated blob is glare when it covers at least this share of the frame's pixels
    /// (0.0005: 1,152 pixels, about 34 x 34, of a 1920 x 1200 frame).
    pub glare_min_share: f64,
}

pub const DEFAULT_THRESHOLDS: Thresholds =
    Thresholds { dark_below: 16, bright_above: 239, saturated_from: 250, glare_min_share: 0.0005 };

/// Calls `$body(args)`, an `#[inline(always)]` integer loop, compiled for the best vector
/// extension this CPU has: AVX2, else SSE4.1, else the build's baseline. The loops are
/// written for the compiler to vectorise, and SSE2 lacks the 32-bit multiplies and widening
/// loads they need (measured on a 1920 x 1200 frame: the luma and gradient loops 4.1 ms
/// with SSE2, 2.0 ms with AVX2). Integer arithmetic only, so every variant gives the same
/// bits.
macro_rules! best_simd {
    ($body:ident ( $($arg:ident : $ty:ty),* ) -> $ret:ty) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx2")]
            fn avx2($($arg: $ty),*) -> $ret {
                $body($($arg),*)
            }
            #[target_feature(enable = "sse4.1")]
            fn sse41($($arg: $ty),*) -> $ret {
                $body($($arg),*)
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2, checked on the line above.
                unsafe { avx2($($arg),*) }
            } else if std::arch::is_x86_feature_detected!("sse4.1") {
                // SAFETY: the CPU has SSE4.1, checked on the line above.
                unsafe { sse41($($arg),*) }
            } else {
                $body($($arg),*)
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            $body($($arg),*)
        }
    }};
}

/// `$avx2` (a call into [`avx2`]) where the CPU has AVX2, else `$otherwise`. On other
/// architectures `$avx2` is not compiled.
macro_rules! avx2_or {
    ($avx2:expr, $otherwise:expr) => {{
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2, checked on the line above.
                unsafe { $avx2 }
            } else {
                $otherwise
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            $otherwise
        }
    }};
}

/// One frame's statistics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quality {
    pub luma_mean: f64,
    pub underexposed_pct: f64,
    pub overexposed_pct: f64,
    pub sharpness: f64,
    pub motion_blur: Option<f64>,
    pub glare_pct: f64,
    pub glare_blobs: u32,
}

/// BT.601 luma of RGB pixels (3 bytes each) into `luma` (resized to the pixel count).
pub fn luma_of_rgb(rgb: &[u8], luma: &mut Vec<u8>) {
    luma.clear();
    luma.resize(rgb.len() / 3, 0);
    let luma = luma.as_mut_slice();
    let done = avx2_or!(avx2::luma(rgb, luma), 0);
    let (rgb, luma) = (&rgb[done * 3..], &mut luma[done..]);
    best_simd!(luma_body(rgb: &[u8], luma: &mut [u8]) -> ())
}

#[inline(always)]
fn luma_body(rgb: &[u8], luma: &mut [u8]) {
    // In u16: the weights sum to 256, so the largest sum is 256 * 255 + 128 < 2^16. Narrow
    // lanes vectorise twice as wide as u32 ones.
    for (y, p) in luma.iter_mut().zip(rgb.chunks_exact(3)) {
        *y = ((77 * u16::from(p[0]) + 150 * u16::from(p[1]) + 29 * u16::from(p[2]) + 128) >> 8) as u8;
    }
}

/// Video-range BT.601 luma (16 black, 235 white: a lossy WebP's Y plane) to the full range
/// the statistics are defined on, in place: `round(255 (Y - 16) / 219)`, clamped to 0..255.
/// The same number, within 1, that [`luma_of_rgb`] gives of the RGB libwebp would make of
/// the planes, except where that RGB clips a saturated colour to the RGB cube (then the
/// plane keeps the luma the encoder wrote).
pub fn luma_of_video_y(y: &mut [u8]) {
    let done = avx2_or!(avx2::luma_of_video_y(y), 0);
    let y = &mut y[done..];
    best_simd!(video_y_body(y: &mut [u8]) -> ())
}

#[inline(always)]
fn video_y_body(y: &mut [u8]) {
    // 255 / 219 = 1 + 36 / 219, and 36 / 219 x 2^15 = 5386.5: with 5387, this rounding
    // shift gives round(255 x / 219) for every x in -16..=239 (the tests check all 256).
    for value in y {
        let x = i32::from(*value) - 16;
        *value = (x + ((x * 5387 + 16384) >> 15)).clamp(0, 255) as u8;
    }
}

/// A decoded frame's size and luma: a lossy WebP's Y plane stretched in place, or the
/// luma of its RGB written into `buffer`. What the stage measures, and what its bench times.
pub fn luma_of_source<'a>(source: LumaSource<'a>, buffer: &'a mut Vec<u8>) -> (u32, u32, &'a [u8]) {
    match source {
        LumaSource::VideoY { width, height, y } => {
            luma_of_video_y(y);
            (width, height, y)
        }
        LumaSource::Rgb { width, height, pixels } => {
            luma_of_rgb(pixels, buffer);
            (width, height, buffer)
        }
    }
}

/// The statistics of a `width` x `height` luma image (rows top to bottom, no padding).
pub fn measure(luma: &[u8], width: usize, height: usize, thresholds: &Thresholds) -> Quality {
    assert_eq!(luma.len(), width * height, "luma buffer size");
    let pixels = (width * height).max(1) as f64;
    let (dark_below, bright_above) = (thresholds.dark_below, thresholds.bright_above);
    let [sum, dark, bright] = exposure(luma, dark_below, bright_above);
    let (sharpness, motion_blur) = gradients(luma, width, height);
    let (glare_pixels, glare_blobs) = glare(luma, width, height, thresholds);
    Quality {
        luma_mean: sum as f64 / pixels,
        underexposed_pct: 100.0 * dark as f64 / pixels,
        overexposed_pct: 100.0 * bright as f64 / pixels,
        sharpness,
        motion_blur,
        glare_pct: 100.0 * glare_pixels as f64 / pixels,
        glare_blobs,
    }
}

/// Columns per block of a row whose sums fit `u32` accumulators (a squared Laplacian is at
/// most 1020^2): narrow integer lanes are what lets the loop vectorise.
const BLOCK: usize = 2048;

/// The luma's sum and the pixels below `dark_below` and above `bright_above`.
fn exposure(luma: &[u8], dark_below: u8, bright_above: u8) -> [u64; 3] {
    let (done, head) = avx2_or!(avx2::exposure_sums(luma, dark_below, bright_above), (0, [0; 3]));
    let luma = &luma[done..];
    let tail = best_simd!(exposure_sums(luma: &[u8], dark_below: u8, bright_above: u8) -> [u64; 3]);
    std::array::from_fn(|i| head[i] + tail[i])
}

/// The portable loop of [`exposure`].
#[inline(always)]
fn exposure_sums(luma: &[u8], dark_below: u8, bright_above: u8) -> [u64; 3] {
    let (mut sum, mut dark, mut bright) = (0_u64, 0_u64, 0_u64);
    // Chunks small enough for u32 sums (255 x 65536 < 2^32), whatever the frame's shape.
    for chunk in luma.chunks(1 << 16) {
        let (mut chunk_sum, mut chunk_dark, mut chunk_bright) = (0_u32, 0_u32, 0_u32);
        for &y in chunk {
            chunk_sum += u32::from(y);
            chunk_dark += u32::from(y < dark_below);
            chunk_bright += u32::from(y > bright_above);
        }
        sum += u64::from(chunk_sum);
        dark += u64::from(chunk_dark);
        bright += u64::from(chunk_bright);
    }
    [sum, dark, bright]
}

/// The Laplacian's variance over interior pixels, and the directional anisotropy of the
/// neighbour differences (see the module doc). One pass over three rows at a time.
fn gradients(luma: &[u8], width: usize, height: usize) -> (f64, Option<f64>) {
    if width < 3 || height < 3 {
        return (0.0, None);
    }
    let sums = avx2_or!(
        avx2::gradient_sums(luma, width, height),
        best_simd!(gradient_sums(luma: &[u8], width: usize, height: usize) -> GradientSums)
    );
    let GradientSums { lap_sum, lap_squares, energy } = sums;
    let n = ((width - 2) * (height - 2)) as f64;
    let mean = lap_sum as f64 / n;
    let variance = (lap_squares as f64 / n - mean * mean).max(0.0);
    // Directions are compared only with the perpendicular one at the same distance: how a
    // difference grows with distance depends on the texture (white noise: not at all).
    let anisotropy = |a: u64, b: u64| if a.max(b) == 0 { 0.0 } else { 1.0 - a.min(b) as f64 / a.max(b) as f64 };
    let blur =
        (energy.iter().any(|&e| e > 0)).then(|| anisotropy(energy[0], energy[1]).max(anisotropy(energy[2], energy[3])));
    (variance, blur)
}

/// The Laplacian's sum and sum of squares over interior pixels, and the squared neighbour
/// differences along 0 (x), 90 (y), 45 and 135 degrees.
#[derive(Debug, Default, PartialEq)]
struct GradientSums {
    lap_sum: i64,
    lap_squares: u64,
    energy: [u64; 4],
}

/// [`GradientSums`] of one block of at most [`BLOCK`] columns of a row, in the narrow
/// integers that fit it.
#[derive(Default)]
struct BlockSums {
    lap: i32,
    lap_squares: u32,
    energy: [u32; 4],
}

impl GradientSums {
    fn add(&mut self, block: &BlockSums) {
        self.lap_sum += i64::from(block.lap);
        self.lap_squares += u64::from(block.lap_squares);
        for (total, &part) in self.energy.iter_mut().zip(&block.energy) {
            *total += u64::from(part);
        }
    }
}

/// Calls `columns(above, row, below, start, end)` for each block of interior columns
/// `start..end` (at most [`BLOCK`]) of each interior row.
#[inline(always)]
fn for_each_block(
    luma: &[u8],
    width: usize,
    height: usize,
    mut columns: impl FnMut(&[u8], &[u8], &[u8], usize, usize),
) {
    for y in 1..height - 1 {
        let above = &luma[(y - 1) * width..y * width];
        let row = &luma[y * width..(y + 1) * width];
        let below = &luma[(y + 1) * width..(y + 2) * width];
        // Interior columns 1..width-1 in blocks; each pixel reads x-1..=x+1.
        let mut start = 1;
        while start < width - 1 {
            let end = (start + BLOCK).min(width - 1);
            columns(above, row, below, start, end);
            start = end;
        }
    }
}

/// Adds columns `start..end` of a row (`above` and `below` its neighbours) to `block`.
#[inline(always)]
fn add_columns(above: &[u8], row: &[u8], below: &[u8], start: usize, end: usize, block: &mut BlockSums) {
    let centre = row[start - 1..=end].windows(3);
    let lower = below[start - 1..=end].windows(3);
    for ((r, b), &a) in centre.zip(lower).zip(&above[start..end]) {
        let c = i32::from(r[1]);
        let lap = i32::from(a) + i32::from(b[1]) + i32::from(r[0]) + i32::from(r[2]) - 4 * c;
        block.lap += lap;
        block.lap_squares += (lap * lap) as u32;
        let dx = i32::from(r[2]) - c;
        let dy = i32::from(b[1]) - c;
        let d45 = i32::from(b[2]) - c;
        let d135 = i32::from(b[0]) - c;
        block.energy[0] += (dx * dx) as u32;
        block.energy[1] += (dy * dy) as u32;
        block.energy[2] += (d45 * d45) as u32;
        block.energy[3] += (d135 * d135) as u32;
    }
}

#[inline(always)]
fn gradient_sums(luma: &[u8], width: usize, height: usize) -> GradientSums {
    let mut sums = GradientSums::default();
    for_each_block(luma, width, height, |above, row, below, start, end| {
        let mut block = BlockSums::default();
        add_columns(above, row, below, start, end, &mut block);
        sums.add(&block);
    });
    sums
}

/// Hand-written AVX2 for the loops that cost most: measuring a 1920 x 1200 frame took 4.8 ms
/// with the compiler's vectorised loops and 3.1 ms with these (docs/performance.md). Each
/// gives the same integers as the portable loop (the tests compare them on random frames),
/// and leaves the columns or pixels past its last whole vector to it.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{BlockSums, GradientSums, add_columns, for_each_block};

    /// The luma of the first pixels of `rgb`, 32 at a time, into `luma`; returns how many
    /// it did. Each pixel's bytes become the pairs (R, G) and (G, B), weighted (77, 51) and
    /// (99, 29) by `pmaddubsw`: together 77 R + 150 G + 29 B, and neither pair's sum passes
    /// 128 x 255 < 2^15, where `pmaddubsw` would saturate.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn luma(rgb: &[u8], luma: &mut [u8]) -> usize {
        let spread = _mm256_setr_epi8(
            0, 1, 1, 2, 3, 4, 4, 5, 6, 7, 7, 8, 9, 10, 10, 11, 0, 1, 1, 2, 3, 4, 4, 5, 6, 7, 7, 8, 9, 10, 10, 11,
        );
        let weights = _mm256_setr_epi8(
            77, 51, 99, 29, 77, 51, 99, 29, 77, 51, 99, 29, 77, 51, 99, 29, 77, 51, 99, 29, 77, 51, 99, 29, 77, 51, 99,
            29, 77, 51, 99, 29,
        );
        let (ones, half) = (_mm256_set1_epi16(1), _mm256_set1_epi32(128));
        // Pixels 0-7 then 4 lanes after: 8 pixels from two 16-byte loads of which 12 bytes
        // are used, the last load reading 4 bytes past the 32 pixels.
        let order = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
        let mut done = 0;
        while (done + 32) * 3 + 4 <= rgb.len() && done + 32 <= luma.len() {
            // SAFETY: the loads read bytes done*3 .. done*3 + 100 of `rgb` and the store
            // writes luma[done .. done + 32], both within bounds by the loop's condition.
            unsafe {
                let at = rgb.as_ptr().add(done * 3);
                let eight = |k: usize| {
                    let low = _mm_loadu_si128(at.add(k * 24).cast());
                    let high = _mm_loadu_si128(at.add(k * 24 + 12).cast());
                    let pixels = _mm256_inserti128_si256::<1>(_mm256_castsi128_si256(low), high);
                    let pairs = _mm256_maddubs_epi16(_mm256_shuffle_epi8(pixels, spread), weights);
                    _mm256_srli_epi32::<8>(_mm256_add_epi32(_mm256_madd_epi16(pairs, ones), half))
                };
                // Each holds pixels 8k..8k+3 in its low lane, 8k+4..8k+7 in its high lane;
                // the packs keep lanes apart, so the dwords come out 0, 8, 16, 24 | 4, 12, ...
                let words = (_mm256_packus_epi32(eight(0), eight(1)), _mm256_packus_epi32(eight(2), eight(3)));
                let bytes = _mm256_packus_epi16(words.0, words.1);
                _mm256_storeu_si256(luma.as_mut_ptr().add(done).cast(), _mm256_permutevar8x32_epi32(bytes, order));
            }
            done += 32;
        }
        done
    }

    /// [`super::luma_of_video_y`] of the first values of `y`, 32 at a time, in place;
    /// returns how many it did. In 16-bit lanes: `pmulhrsw` is the portable loop's
    /// `(x * 5387 + 16384) >> 15`, and `packuswb` its clamp to 0..255.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn luma_of_video_y(y: &mut [u8]) -> usize {
        let (zero, black, stretch) = (_mm256_setzero_si256(), _mm256_set1_epi16(16), _mm256_set1_epi16(5387));
        let full_range = |bytes: __m256i| {
            let x = _mm256_sub_epi16(bytes, black);
            _mm256_add_epi16(x, _mm256_mulhrs_epi16(x, stretch))
        };
        let mut done = 0;
        while done + 32 <= y.len() {
            // SAFETY: reads and writes y[done .. done + 32], within bounds by the condition.
            unsafe {
                let at = y.as_mut_ptr().add(done);
                let bytes = _mm256_loadu_si256(at.cast());
                // Unpacking and packing both work within 128-bit lanes, so the bytes come
                // back in their order.
                let low = full_range(_mm256_unpacklo_epi8(bytes, zero));
                let high = full_range(_mm256_unpackhi_epi8(bytes, zero));
                _mm256_storeu_si256(at.cast(), _mm256_packus_epi16(low, high));
            }
            done += 32;
        }
        done
    }

    /// An integer a vector's lanes can be read as: every bit pattern is one of its values.
    trait Lane: Copy + Default {}
    impl Lane for i32 {}
    impl Lane for u64 {}

    /// A vector's lanes as `N` values of `T` (`N` of them fill 32 bytes).
    #[target_feature(enable = "avx2")]
    fn lanes<T: Lane, const N: usize>(v: __m256i) -> [T; N] {
        const { assert!(N * size_of::<T>() == 32) };
        let mut out = [T::default(); N];
        // SAFETY: `out` is 32 bytes, as checked at compile time.
        unsafe { _mm256_storeu_si256(out.as_mut_ptr().cast(), v) };
        out
    }

    /// [`super::exposure_sums`] of the first pixels of `luma`, 32 at a time: how many it
    /// did, and their sums. `psadbw` adds 8 bytes at a time into 64-bit lanes; a pixel
    /// past a threshold is a 0xFF byte of a comparison, counted in byte lanes that are
    /// emptied (added up) every 255 rounds, before they could wrap.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn exposure_sums(luma: &[u8], dark_below: u8, bright_above: u8) -> (usize, [u64; 3]) {
        let zero = _mm256_setzero_si256();
        // y < dark_below is y == min(y, dark_below - 1); y > bright_above is
        // y == max(y, bright_above + 1). A threshold no pixel can pass counts nothing.
        let (count_dark, count_bright) = (dark_below > 0, bright_above < 255);
        let dark_max = _mm256_set1_epi8(dark_below.saturating_sub(1) as i8);
        let bright_min = _mm256_set1_epi8(bright_above.saturating_add(1) as i8);
        let mut sum = zero;
        let bytes_in_lanes = |counts: __m256i| lanes::<u64, 4>(_mm256_sad_epu8(counts, zero)).iter().sum::<u64>();
        let (mut dark_total, mut bright_total) = (0_u64, 0_u64);
        let mut done = 0;
        while done + 32 <= luma.len() {
            let (mut dark_bytes, mut bright_bytes) = (zero, zero);
            let mut rounds = 0;
            while rounds < 255 && done + 32 <= luma.len() {
                // SAFETY: reads luma[done .. done + 32], within bounds by the condition.
                let y = unsafe { _mm256_loadu_si256(luma.as_ptr().add(done).cast()) };
                sum = _mm256_add_epi64(sum, _mm256_sad_epu8(y, zero));
                let is_dark = _mm256_cmpeq_epi8(_mm256_min_epu8(y, dark_max), y);
                let is_bright = _mm256_cmpeq_epi8(_mm256_max_epu8(y, bright_min), y);
                dark_bytes = _mm256_sub_epi8(dark_bytes, is_dark);
                bright_bytes = _mm256_sub_epi8(bright_bytes, is_bright);
                rounds += 1;
                done += 32;
            }
            dark_total += bytes_in_lanes(dark_bytes);
            bright_total += bytes_in_lanes(bright_bytes);
        }
        let dark_total = if count_dark { dark_total } else { 0 };
        let bright_total = if count_bright { bright_total } else { 0 };
        (done, [lanes::<u64, 4>(sum).iter().sum(), dark_total, bright_total])
    }

    /// [`super::gradient_sums`], 16 columns at a time in 16-bit lanes: the Laplacian and
    /// the differences fit (|lap| <= 1020), and `pmaddwd` squares and adds pairs of them
    /// into 32-bit lanes that a block of [`super::BLOCK`] columns cannot overflow.
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn gradient_sums(luma: &[u8], width: usize, height: usize) -> GradientSums {
        let mut sums = GradientSums::default();
        let ones = _mm256_set1_epi16(1);
        for_each_block(luma, width, height, |above, row, below, start, end| {
            let zero = _mm256_setzero_si256();
            let (mut lap_sum, mut lap_squares, mut energy) = (zero, zero, [zero; 4]);
            let mut x = start;
            // Columns x..x+16 read x-1..=x+16 < width: the block ends at width - 1 at most.
            while x + 16 <= end {
                // SAFETY: every load reads 16 bytes from x - 1, x or x + 1 of a row of
                // `width` bytes, and x + 17 <= end + 1 <= width.
                let load = |line: &[u8], from: usize| unsafe {
                    _mm256_cvtepu8_epi16(_mm_loadu_si128(line.as_ptr().add(from).cast()))
                };
                let (c, a) = (load(row, x), load(above, x));
                let (left, right) = (load(row, x - 1), load(row, x + 1));
                let (below_left, below_c, below_right) = (load(below, x - 1), load(below, x), load(below, x + 1));
                let neighbours = _mm256_add_epi16(_mm256_add_epi16(a, below_c), _mm256_add_epi16(left, right));
                let lap = _mm256_sub_epi16(neighbours, _mm256_slli_epi16::<2>(c));
                lap_sum = _mm256_add_epi32(lap_sum, _mm256_madd_epi16(lap, ones));
                lap_squares = _mm256_add_epi32(lap_squares, _mm256_madd_epi16(lap, lap));
                for (total, neighbour) in energy.iter_mut().zip([right, below_c, below_right, below_left]) {
                    let d = _mm256_sub_epi16(neighbour, c);
                    *total = _mm256_add_epi32(*total, _mm256_madd_epi16(d, d));
                }
                x += 16;
            }
            let lanes = lanes::<i32, 8>;
            // The lanes' sums fit the block's narrow sums (what the portable loop adds).
            let mut block = BlockSums {
                lap: lanes(lap_sum).iter().sum(),
                lap_squares: lanes(lap_squares).iter().map(|&v| v as u32).sum(),
                energy: energy.map(|e| lanes(e).iter().map(|&v| v as u32).sum()),
            };
            add_columns(above, row, below, x, end, &mut block);
            sums.add(&block);
        });
        sums
    }
}

/// Saturated pixels in blobs of at least the glare size, and how many such blobs: runs of
/// saturated pixels per row, joined with the runs they touch in the row above (union-find).
fn glare(luma: &[u8], width: usize, height: usize, thresholds: &Thresholds) -> (u64, u32) {
    struct Run {
        start: usize,
        end: usize, // exclusive
        set: usize,
    }
    let mut parent: Vec<usize> = Vec::new();
    let mut size: Vec<u64> = Vec::new();
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    let (mut previous, mut current): (Vec<Run>, Vec<Run>) = (Vec::new(), Vec::new());
    for y in 0..height {
        let row = &luma[y * width..(y + 1) * width];
        current.clear();
        // Most rows hold no saturated pixel: a row's maximum (one vectorised pass) says so.
        if row.iter().copied().max().unwrap_or(0) < thresholds.saturated_from {
            std::mem::swap(&mut previous, &mut current);
            continue;
        }
        let mut x = 0;
        let saturated = thresholds.saturated_from;
        while x < width {
            x = next_where(row, x, |v| v >= saturated);
            if x == width {
                break;
            }
            let start = x;
            x = next_where(row, x, |v| v < saturated);
            let set = parent.len();
            parent.push(set);
            size.push((x - start) as u64);
            current.push(Run { start, end: x, set });
        }
        // 4-connected: runs overlap in at least one column. Both lists are sorted by start.
        let mut j = 0;
        for run in &current {
            while j < previous.len() && previous[j].end <= run.start {
                j += 1;
            }
            let mut k = j;
            while k < previous.len() && previous[k].start < run.end {
                let (a, b) = (root(&mut parent, run.set), root(&mut parent, previous[k].set));
                if a != b {
                    let (big, small) = if size[a] >= size[b] { (a, b) } else { (b, a) };
                    parent[small] = big;
                    size[big] += size[small];
                }
                k += 1;
            }
        }
        std::mem::swap(&mut previous, &mut current);
    }
    let min_pixels = (thresholds.glare_min_share * (width * height) as f64).ceil().max(1.0) as u64;
    let (mut pixels, mut blobs) = (0_u64, 0_u32);
    for i in 0..parent.len() {
        if parent[i] == i && size[i] >= min_pixels {
            pixels += size[i];
            blobs += 1;
        }
    }
    (pixels, blobs)
}

/// The first index from `from` on whose pixel passes `test` (`row.len()`: none). Skips
/// 32 pixels at a time where none passes: a fixed-size block is checked with vector
/// instructions, a pixel at a time is not (the loop exits early).
#[inline(always)]
fn next_where(row: &[u8], from: usize, test: impl Fn(u8) -> bool + Copy) -> usize {
    let mut x = from;
    while let Some(block) = row.get(x..x + 32) {
        let block: &[u8; 32] = block.try_into().expect("32 pixels");
        if block.iter().fold(false, |any, &v| any | test(v)) {
            break;
        }
        x += 32;
    }
    x + row[x..].iter().position(|&v| test(v)).unwrap_or(row.len() - x)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quality(luma: &[u8], width: usize, height: usize) -> Quality {
        measure(luma, width, height, &DEFAULT_THRESHOLDS)
    }

    #[test]
    fn luma_weights_are_bt601() {
        let mut luma = Vec::new();
        luma_of_rgb(&[255, 0, 0, 0, 255, 0, 0, 0, 255, 255, 255, 255, 0, 0, 0, 10, 20, 30], &mut luma);
        // (77*255+128)>>8 = 77, (150*255+128)>>8 = 149, (29*255+128)>>8 = 29.
        assert_eq!(luma, [77, 149, 29, 255, 0, 18]); // (770 + 3000 + 870 + 128) >> 8 = 18
    }

    #[test]
    fn video_range_luma_is_stretched_to_full_range_and_rounded_for_every_value() {
        // round(255 x / 219) in integers, halves up: floor((510 x + 219) / 438).
        let expected = |y: u8| ((510 * (i32::from(y) - 16) + 219).div_euclid(438)).clamp(0, 255) as u8;
        // Every value, several times over (the vectorised body and its tail), at odd lengths.
        for length in [1, 255, 256, 1000, 4099] {
            let mut y: Vec<u8> = (0..length).map(|i| (i * 7 % 256) as u8).collect();
            let want: Vec<u8> = y.iter().map(|&v| expected(v)).collect();
            luma_of_video_y(&mut y);
            assert_eq!(y, want, "{length} values");
        }
        let mut ends = [0, 15, 16, 17, 125, 235, 236, 255];
        luma_of_video_y(&mut ends);
        assert_eq!(ends, [0, 0, 0, 1, 127, 255, 255, 255]); // 109 x 255 / 219 = 126.92
    }

    #[test]
    fn a_flat_frame_is_exposed_evenly_and_has_no_detail() {
        let q = quality(&[128; 64 * 48], 64, 48);
        assert_eq!(
            q,
            Quality {
                luma_mean: 128.0,
                underexposed_pct: 0.0,
                overexposed_pct: 0.0,
                sharpness: 0.0,
                motion_blur: None,
                glare_pct: 0.0,
                glare_blobs: 0,
            }
        );
    }

    #[test]
    fn exposure_shares_count_the_pixels_past_each_threshold() {
        // Rows of 0 (dark), 15 (dark), 16 (not), 239 (not), 240 (bright), 255 (bright).
        let values = [0_u8, 15, 16, 239, 240, 255];
        let luma: Vec<u8> = values.iter().flat_map(|&v| [v; 10]).collect();
        let q = quality(&luma, 10, 6);
        assert!((q.underexposed_pct - 100.0 * 2.0 / 6.0).abs() < 1e-9, "{q:?}");
        assert!((q.overexposed_pct - 100.0 * 2.0 / 6.0).abs() < 1e-9, "{q:?}");
        assert!((q.luma_mean - values.iter().map(|&v| f64::from(v)).sum::<f64>() / 6.0).abs() < 1e-9);
    }

    #[test]
    fn a_checkerboard_has_the_laplacian_variance_of_its_closed_form() {
        // Every interior pixel's Laplacian is +-4 * 255, half each way: variance 1020^2.
        let (w, h) = (40, 30);
        let luma: Vec<u8> = (0..w * h).map(|i| if (i % w + i / w) % 2 == 0 { 255 } else { 0 }).collect();
        let q = quality(&luma, w, h);
        // 38 x 28 interior pixels, as many of each sign: mean 0.
        assert!((q.sharpness - 1020.0_f64.powi(2)).abs() < 1e-6, "{}", q.sharpness);
        // Horizontal and vertical neighbours differ alike, diagonal ones not at all: isotropic.
        assert_eq!(q.motion_blur, Some(0.0));
    }

    /// Seeded white noise, `w` x `h`.
    fn noise(w: usize, h: usize) -> Vec<u8> {
        let mut state = 0x2545_f491_4f6c_dd1d_u64;
        (0..w * h)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                64 + (state % 128) as u8
            })
            .collect()
    }

    #[test]
    fn a_streak_along_one_direction_is_motion_blur_and_blurring_lowers_sharpness() {
        let (w, h) = (200, 150);
        let sharp = noise(w, h);
        // Each pixel the mean of 9 along its row: a horizontal camera motion.
        let streaked: Vec<u8> = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                let window: Vec<u32> =
                    (x.saturating_sub(4)..(x + 5).min(w)).map(|x| u32::from(sharp[y * w + x])).collect();
                (window.iter().sum::<u32>() / window.len() as u32) as u8
            })
            .collect();
        let (sharp_q, streaked_q) = (quality(&sharp, w, h), quality(&streaked, w, h));
        assert!(sharp_q.motion_blur.unwrap() < 0.1, "isotropic noise: {sharp_q:?}");
        assert!(streaked_q.motion_blur.unwrap() > 0.8, "streaked: {streaked_q:?}");
        assert!(streaked_q.sharpness < sharp_q.sharpness / 4.0, "{} vs {}", streaked_q.sharpness, sharp_q.sharpness);
        // The same streak along a diagonal (the transposed-and-sheared case): each pixel the
        // mean of 9 along x = y.
        let diagonal: Vec<u8> = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                let along: Vec<u32> = (-4_i64..=4)
                    .filter_map(|k| {
                        let (x, y) = (x as i64 + k, y as i64 + k);
                        ((0..w as i64).contains(&x) && (0..h as i64).contains(&y))
                            .then(|| u32::from(sharp[y as usize * w + x as usize]))
                    })
                    .collect();
                (along.iter().sum::<u32>() / along.len() as u32) as u8
            })
            .collect();
        assert!(quality(&diagonal, w, h).motion_blur.unwrap() > 0.8, "{:?}", quality(&diagonal, w, h));
    }

    /// The gradient statistics computed naively, pixel by pixel in f64.
    fn naive_gradients(luma: &[u8], w: usize, h: usize) -> (f64, [f64; 4]) {
        let at = |x: usize, y: usize| f64::from(luma[y * w + x]);
        let (mut laps, mut energy) = (Vec::new(), [0.0; 4]);
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let c = at(x, y);
                laps.push(at(x, y - 1) + at(x, y + 1) + at(x - 1, y) + at(x + 1, y) - 4.0 * c);
                for (e, (nx, ny)) in energy.iter_mut().zip([(x + 1, y), (x, y + 1), (x + 1, y + 1), (x - 1, y + 1)]) {
                    *e += (at(nx, ny) - c).powi(2);
                }
            }
        }
        let mean = laps.iter().sum::<f64>() / laps.len() as f64;
        (laps.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / laps.len() as f64, energy)
    }

    #[test]
    fn rows_wider_than_a_block_are_summed_whole() {
        // 4,500 columns: blocks of 2048, 2048 and the rest, on noise and on a checkerboard
        // (the largest Laplacian everywhere).
        let (w, h) = (4500, 5);
        let checker: Vec<u8> = (0..w * h).map(|i| if (i % w + i / w) % 2 == 0 { 255 } else { 0 }).collect();
        for luma in [noise(w, h), checker] {
            let (variance, energy) = naive_gradients(&luma, w, h);
            let (got, blur) = gradients(&luma, w, h);
            assert!((got - variance).abs() <= 1e-9 * variance, "{got} vs {variance}");
            let anisotropy = |a: f64, b: f64| if a.max(b) == 0.0 { 0.0 } else { 1.0 - a.min(b) / a.max(b) };
            let expected = anisotropy(energy[0], energy[1]).max(anisotropy(energy[2], energy[3]));
            assert!((blur.unwrap() - expected).abs() < 1e-12);
        }
        // Exposure sums over a single very long row.
        let q = quality(&vec![255; 70_000], 70_000, 1);
        assert_eq!((q.luma_mean, q.overexposed_pct), (255.0, 100.0));
    }

    #[test]
    fn runs_are_found_across_block_boundaries() {
        let mut row = vec![0_u8; 100];
        for x in [0, 31, 32, 33, 63, 64, 99] {
            row[x] = 255;
        }
        let mut found = Vec::new();
        let mut x = 0;
        while x < row.len() {
            x = next_where(&row, x, |v| v >= 250);
            if x < row.len() {
                found.push(x);
                x = next_where(&row, x, |v| v < 250);
            }
        }
        // Runs start at 0, 31 (31..=33 is one run), 63 (63..=64) and 99.
        assert_eq!(found, [0, 31, 63, 99]);
        assert_eq!(next_where(&row, 99, |v| v < 250), 100);
    }

    #[test]
    fn every_vector_variant_gives_the_same_sums() {
        // The dispatched calls run this CPU's best variant; the bodies called directly are
        // the build's baseline.
        let (w, h) = (2100, 7);
        let luma = noise(w, h);
        let rgb: Vec<u8> = luma.iter().enumerate().flat_map(|(i, &v)| [v, v.wrapping_add(i as u8), !v]).collect();
        let (mut dispatched, mut baseline) = (Vec::new(), vec![0; w * h]);
        luma_of_rgb(&rgb, &mut dispatched);
        luma_body(&rgb, &mut baseline);
        assert_eq!(dispatched, baseline);
        let sums = gradient_sums(&luma, w, h);
        let (variance, _) = gradients(&luma, w, h);
        let n = ((w - 2) * (h - 2)) as f64;
        let mean = sums.lap_sum as f64 / n;
        assert_eq!(variance, sums.lap_squares as f64 / n - mean * mean);
        let q = quality(&luma, w, h);
        let [sum, dark, bright] = exposure_sums(&luma, 100, 150);
        let shares = measure(&luma, w, h, &Thresholds { dark_below: 100, bright_above: 150, ..DEFAULT_THRESHOLDS });
        assert_eq!(q.luma_mean, sum as f64 / (w * h) as f64);
        assert_eq!(shares.underexposed_pct, 100.0 * dark as f64 / (w * h) as f64);
        assert_eq!(shares.overexposed_pct, 100.0 * bright as f64 / (w * h) as f64);
    }

    /// Seeded bytes over the whole range 0..=255.
    fn bytes(n: usize, seed: u64) -> Vec<u8> {
        let mut state = seed | 1;
        (0..n)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 24) as u8
            })
            .collect()
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn the_avx2_loops_give_the_portable_integers() {
        if !std::arch::is_x86_feature_detected!("avx2") {
            crate::test_skips::skip("this CPU has no AVX2");
            return;
        }
        // Widths around the vector and block sizes, each with the tail the portable loop
        // finishes; full-range noise, a checkerboard (the largest Laplacian) and extremes.
        for (w, h) in [(3, 3), (17, 4), (18, 3), (33, 5), (2049, 3), (2050, 4), (2100, 7), (4500, 3)] {
            let checker: Vec<u8> = (0..w * h).map(|i| if (i % w + i / w) % 2 == 0 { 255 } else { 0 }).collect();
            for luma in [bytes(w * h, w as u64), checker, vec![255; w * h], vec![0; w * h]] {
                // SAFETY: AVX2 is there, checked above.
                let fast = unsafe { avx2::gradient_sums(&luma, w, h) };
                assert_eq!(fast, gradient_sums(&luma, w, h), "{w} x {h}");
            }
        }
        for pixels in [0, 1, 31, 32, 33, 34, 35, 36, 64, 1000, 1920 * 3 + 7] {
            let rgb = bytes(pixels * 3, pixels as u64 + 7);
            let mut fast = vec![0; pixels];
            // SAFETY: AVX2 is there, checked above.
            let done = unsafe { avx2::luma(&rgb, &mut fast) };
            assert!(done <= pixels && pixels - done < 34, "{done} of {pixels}");
            let mut portable = vec![0; pixels];
            luma_body(&rgb, &mut portable);
            assert_eq!(fast[..done], portable[..done], "{pixels} pixels");
            let mut dispatched = Vec::new();
            luma_of_rgb(&rgb, &mut dispatched);
            assert_eq!(dispatched, portable, "{pixels} pixels");
        }
        for length in [0, 1, 31, 32, 33, 64, 1000, 1920 * 3 + 7] {
            // Every value is there from 256 on.
            let y: Vec<u8> = (0..length).map(|i| (i * 151 % 256) as u8).collect();
            let (mut fast, mut portable) = (y.clone(), y);
            // SAFETY: AVX2 is there, checked above.
            let done = unsafe { avx2::luma_of_video_y(&mut fast) };
            assert!(done <= length && length - done < 32, "{done} of {length}");
            video_y_body(&mut portable);
            assert_eq!(fast[..done], portable[..done], "{length} values");
        }
        for length in [0, 31, 32, 33, 255 * 32 - 1, 255 * 32, 255 * 32 + 45, 70_000] {
            let luma = bytes(length, length as u64 + 3);
            for (dark_below, bright_above) in [(16, 239), (0, 255), (1, 254), (255, 0), (128, 128)] {
                let portable = exposure_sums(&luma, dark_below, bright_above);
                assert_eq!(
                    exposure(&luma, dark_below, bright_above),
                    portable,
                    "{length}, {dark_below}, {bright_above}"
                );
                // SAFETY: AVX2 is there, checked above.
                let (done, _) = unsafe { avx2::exposure_sums(&luma, dark_below, bright_above) };
                assert_eq!(done, length / 32 * 32);
            }
        }
        // The brightest and darkest pixels, where a pair's product is largest.
        let mut dispatched = Vec::new();
        luma_of_rgb(&[255; 96 * 3], &mut dispatched);
        assert_eq!(dispatched, [255; 96]);
    }

    /// A frame of 100 grey with saturated discs (centre x, centre y, radius).
    fn discs(w: usize, h: usize, discs: &[(f64, f64, f64)]) -> (Vec<u8>, u64) {
        let mut inside = 0;
        let luma = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64, (i / w) as f64);
                if discs.iter().any(|(cx, cy, r)| (x - cx).powi(2) + (y - cy).powi(2) <= r * r) {
                    inside += 1;
                    255
                } else {
                    100
                }
            })
            .collect();
        (luma, inside)
    }

    #[test]
    fn glare_counts_saturated_blobs_of_the_glare_size_only() {
        let (w, h) = (400, 300); // glare from 60 pixels
        // A sun (r 20: ~1257 px), a reflection (r 6: ~113 px) and a specular point (r 2: 13 px).
        let (luma, _) = discs(w, h, &[(100.0, 80.0, 20.0), (300.0, 200.0, 6.0), (50.0, 250.0, 2.0)]);
        let (sun, sun_pixels) = discs(w, h, &[(100.0, 80.0, 20.0)]);
        let (reflection, reflection_pixels) = discs(w, h, &[(300.0, 200.0, 6.0)]);
        let q = quality(&luma, w, h);
        assert_eq!(q.glare_blobs, 2, "{q:?}");
        let expected = 100.0 * (sun_pixels + reflection_pixels) as f64 / (w * h) as f64;
        assert!((q.glare_pct - expected).abs() < 1e-9, "{} vs {expected}", q.glare_pct);
        assert_eq!(quality(&sun, w, h).glare_blobs, 1);
        assert_eq!(quality(&reflection, w, h).glare_blobs, 1);
        // Two discs touching only diagonally are two blobs (4-connectivity); a U shape is one.
        let mut u = vec![100_u8; w * h];
        for y in 100..200 {
            for x in (100..110).chain(190..200) {
                u[y * w + x] = 255;
            }
        }
        for x in 100..200 {
            u[199 * w + x] = 255;
        }
        assert_eq!(quality(&u, w, h).glare_blobs, 1, "the arms join at the bottom");
        let mut diagonal = vec![100_u8; w * h];
        for (x0, y0) in [(0, 0), (10, 10)] {
            for y in y0..y0 + 10 {
                for x in x0..x0 + 10 {
                    diagonal[y * w + x] = 255;
                }
            }
        }
        let thresholds = Thresholds { glare_min_share: 50.0 / (w * h) as f64, ..DEFAULT_THRESHOLDS };
        assert_eq!(measure(&diagonal, w, h, &thresholds).glare_blobs, 2);
    }
}
