//! Camera files to 8-bit RGB: JPEG, PNG and WebP, told apart by their bytes (not the file
//! name), strict about truncation, and the frame statistics the stage needs (brightness, for
//! blank frames). For a stage that needs only luma, [`decode_luma_source`] stops a lossy
//! WebP at its Y plane.
//!
//! WebP goes through libwebp (bundled C source, built by `libwebp-sys`): about 4x faster than
//! the pure-Rust decoder on Pit30M's 1920x1200 q85 frames, and WebP decoding is most of the
//! stage's CPU time after inference. JPEG and PNG go through the `image` crate.

use std::fmt;

/// A decoded frame: RGB, 3 bytes per pixel, rows top to bottom, no padding.
#[derive(Clone, PartialEq)]
pub struct RgbFrame {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<u8>,
}

impl fmt::Debug for RgbFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "RgbFrame({}x{})", self.width, self.height)
    }
}

impl RgbFrame {
    pub fn new(width: u32, height: u32, pixels: Vec<u8>) -> RgbFrame {
        assert_eq!(pixels.len(), width as usize * height as usize * 3, "pixel buffer size");
        RgbFrame { width, height, pixels }
    }

    /// A frame of one colour (tests, demo data).
    pub fn filled(width: u32, height: u32, rgb: [u8; 3]) -> RgbFrame {
        let pixels = rgb.iter().copied().cycle().take(width as usize * height as usize * 3).collect();
        RgbFrame { width, height, pixels }
    }

    /// The mean of every channel of every pixel, 0..255. Pit30M's blank frames are white
    /// (mean above 250).
    /// The pixel buffer, for reuse by the next frame.
    pub fn into_pixels(self) -> Vec<u8> {
        self.pixels
    }

    pub fn mean_value(&self) -> f64 {
        if self.pixels.is_empty() {
            return 0.0;
        }
        // Sum in chunks of u32 so the compiler vectorises; 4096 * 255 fits easily.
        let total: u64 =
            self.pixels.chunks(4096).map(|chunk| u64::from(chunk.iter().map(|&b| u32::from(b)).sum::<u32>())).sum();
        total as f64 / self.pixels.len() as f64
    }
}

/// The container formats the stage reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Jpeg,
    Png,
    Webp,
}

impl Format {
    /// Recognises a format by its magic bytes.
    pub fn sniff(bytes: &[u8]) -> Option<Format> {
        if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
            Some(Format::Jpeg)
        } else if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
            Some(Format::Png)
        } else if bytes.len() >= 12 && &bytes[0..4] == b"RIFF" && &bytes[8..12] == b"WEBP" {
            Some(Format::Webp)
        } else {
            None
        }
    }
}

impl fmt::Display for Format {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Format::Jpeg => "JPEG",
            Format::Png => "PNG",
            Format::Webp => "WebP",
        })
    }
}

/// Why a file gives no frame. Every variant is permanent: the same bytes fail the same way.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    #[error("empty file")]
    Empty,
    #[error("not a JPEG, PNG or WebP file (starts with {0})")]
    UnknownFormat(String),
    #[error("truncated {format} file: {detail}")]
    Truncated { format: Format, detail: String },
    #[error("corrupt {format} file: {detail}")]
    Corrupt { format: Format, detail: String },
    /// Its header claims more pixels than `limits.max_pixels` (a decompression bomb, or a
    /// file that is no camera frame): refused before any pixel memory is taken.
    #[error("{format} file of {width}x{height} pixels is over the limit of {limit} pixels (limits.max_pixels)")]
    TooLarge { format: Format, width: u64, height: u64, limit: u64 },
}

/// Decodes a camera file to RGB (alpha dropped, grey and palette images expanded), within
/// the default pixel limit.
pub fn decode(bytes: &[u8]) -> Result<RgbFrame, DecodeError> {
    decode_into(bytes, Vec::new(), crate::limits::InputLimits::default().max_pixels)
}

/// [`decode`], reusing `buffer` for the pixels where the decoder allows it (WebP), refusing
/// an image whose header claims more than `max_pixels`. Workers keep one buffer each: a
/// fresh 7 MB allocation per Pit30M frame means page faults, which serialise on the
/// process's memory map when several workers decode at once.
pub fn decode_into(bytes: &[u8], buffer: Vec<u8>, max_pixels: u64) -> Result<RgbFrame, DecodeError> {
    if bytes.is_empty() {
        return Err(DecodeError::Empty);
    }
    match Format::sniff(bytes) {
        Some(Format::Webp) => decode_webp(bytes, buffer, max_pixels),
        Some(format) => decode_with_image_crate(bytes, format, max_pixels),
        None => {
            let head: String = bytes.iter().take(8).map(|b| format!("{b:02x}")).collect::<Vec<_>>().join(" ");
            Err(DecodeError::UnknownFormat(head))
        }
    }
}

/// Refuses `width` x `height` past `max_pixels`.
fn within_pixels(format: Format, width: u64, height: u64, max_pixels: u64) -> Result<(), DecodeError> {
    if width.saturating_mul(height) > max_pixels {
        return Err(DecodeError::TooLarge { format, width, height, limit: max_pixels });
    }
    Ok(())
}

fn decode_with_image_crate(bytes: &[u8], format: Format, max_pixels: u64) -> Result<RgbFrame, DecodeError> {
    if format == Format::Jpeg {
        // Decoders fill a truncated JPEG's missing rows with grey instead of failing; a
        // frame that lost its bottom must not be measured. Entropy-coded data stuffs every
        // 0xFF, so FF D9 near the end can only be the end-of-image marker.
        let tail = &bytes[bytes.len().saturating_sub(64)..];
        if !tail.windows(2).any(|w| w == [0xFF, 0xD9]) {
            return Err(DecodeError::Truncated { format, detail: "no end-of-image marker".into() });
        }
    }
    let image_format = match format {
        Format::Jpeg => image::ImageFormat::Jpeg,
        Format::Png => image::ImageFormat::Png,
        Format::Webp => image::ImageFormat::WebP,
    };
    // A failed decode is a truncation when the file lacks its end (a PNG's IEND chunk), or
    // an `UnexpectedEof` is somewhere in the error's chain: by structure and kind, not by the
    // message's wording, which differs between decoders.
    let lacks_its_end =
        format == Format::Png && !bytes[bytes.len().saturating_sub(1024)..].windows(4).any(|w| w == b"IEND");
    let classify = |error: image::ImageError| {
        let mut chain = std::iter::successors(Some(&error as &(dyn std::error::Error + 'static)), |e| e.source());
        let truncated = lacks_its_end
            || chain.any(|e| {
                e.downcast_ref::<std::io::Error>().is_some_and(|e| e.kind() == std::io::ErrorKind::UnexpectedEof)
            });
        let detail = error.to_string();
        if truncated { DecodeError::Truncated { format, detail } } else { DecodeError::Corrupt { format, detail } }
    };
    // The header's dimensions first: nothing is decoded past the limit.
    let (width, height) = image::ImageReader::with_format(std::io::Cursor::new(bytes), image_format)
        .into_dimensions()
        .map_err(classify)?;
    within_pixels(format, u64::from(width), u64::from(height), max_pixels)?;
    let mut reader = image::ImageReader::with_format(std::io::Cursor::new(bytes), image_format);
    // 16-bit RGBA is the widest a decoder holds: 8 bytes a pixel.
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(max_pixels.saturating_mul(8));
    reader.limits(limits);
    let image = reader.decode().map_err(classify)?;
    let rgb = image.into_rgb8();
    let (width, height) = rgb.dimensions();
    Ok(RgbFrame { width, height, pixels: rgb.into_raw() })
}

/// What a WebP file's headers say: its size, and whether it is lossy (VP8: YUV 4:2:0 inside)
/// rather than lossless (VP8L: RGB inside). Refuses a file shorter than its RIFF header
/// says (it lost its end) and one over `max_pixels`, before any pixel is decoded.
fn webp_header(bytes: &[u8], max_pixels: u64) -> Result<(usize, usize, bool), DecodeError> {
    let format = Format::Webp;
    let riff_len = u32::from_le_bytes(bytes[4..8].try_into().expect("4 bytes")) as usize + 8;
    if bytes.len() < riff_len {
        return Err(DecodeError::Truncated { format, detail: format!("{} of {riff_len} bytes", bytes.len()) });
    }
    // SAFETY: all-zero is a valid value of this plain C struct of integers.
    let mut features: libwebp_sys::WebPBitstreamFeatures = unsafe { std::mem::zeroed() };
    // SAFETY: libwebp reads at most `bytes.len()` bytes from the pointer and fills the struct
    // it is given, of the ABI version it is told.
    let status = unsafe {
        libwebp_sys::WebPGetFeaturesInternal(
            bytes.as_ptr(),
            bytes.len(),
            &mut features,
            libwebp_sys::WEBP_DECODER_ABI_VERSION as i32,
        )
    };
    let (width, height) = (features.width, features.height);
    if status != libwebp_sys::VP8StatusCode::VP8_STATUS_OK || width <= 0 || height <= 0 {
        return Err(DecodeError::Corrupt { format, detail: "unreadable header".into() });
    }
    within_pixels(format, width as u64, height as u64, max_pixels)?;
    // 1: lossy; 2: lossless; 0: mixed (an animation), decoded as RGB, which refuses it.
    Ok((width as usize, height as usize, features.format == 1))
}

fn decode_webp(bytes: &[u8], pixels: Vec<u8>, max_pixels: u64) -> Result<RgbFrame, DecodeError> {
    let (w, h, _) = webp_header(bytes, max_pixels)?;
    decode_webp_rgb(bytes, (w, h), pixels)
}

/// A WebP of `w` x `h` (from [`webp_header`]) to RGB in `pixels`.
fn decode_webp_rgb(bytes: &[u8], (w, h): (usize, usize), mut pixels: Vec<u8>) -> Result<RgbFrame, DecodeError> {
    // Same-sized frames reuse the buffer as it is: libwebp overwrites every byte.
    pixels.resize(w * h * 3, 0);
    // SAFETY: the output buffer holds `h` rows of `3 * w` bytes, as the stride and size
    // passed say; libwebp writes within them and returns NULL on any error.
    let written = unsafe {
        libwebp_sys::WebPDecodeRGBInto(bytes.as_ptr(), bytes.len(), pixels.as_mut_ptr(), pixels.len(), (w * 3) as i32)
    };
    if written.is_null() {
        return Err(undecodable_webp());
    }
    Ok(RgbFrame { width: w as u32, height: h as u32, pixels })
}

/// libwebp's NULL: its headers were read, its bitstream is not VP8 or VP8L it can decode.
fn undecodable_webp() -> DecodeError {
    DecodeError::Corrupt { format: Format::Webp, detail: "libwebp could not decode the bitstream".into() }
}

/// A lossy WebP of `w` x `h` (from [`webp_header`]) to its planes in `buffers`; returns the
/// Y plane.
fn decode_webp_planes<'a>(
    bytes: &[u8],
    (w, h): (usize, usize),
    buffers: &'a mut LumaBuffers,
) -> Result<&'a mut [u8], DecodeError> {
    let (chroma_w, chroma_h) = (w.div_ceil(2), h.div_ceil(2));
    // libwebp overwrites every byte of the planes it is given.
    buffers.y.resize(w * h, 0);
    buffers.u.resize(chroma_w * chroma_h, 0);
    buffers.v.resize(chroma_w * chroma_h, 0);
    let LumaBuffers { y, u, v, .. } = buffers;
    // SAFETY: each plane holds its rows of its stride (Y: `h` of `w`; U and V: `h / 2` of
    // `w / 2`, rounded up), as the sizes and strides passed say; libwebp writes within them
    // and returns NULL on any error.
    let written = unsafe {
        libwebp_sys::WebPDecodeYUVInto(
            bytes.as_ptr(),
            bytes.len(),
            y.as_mut_ptr(),
            y.len(),
            w as i32,
            u.as_mut_ptr(),
            u.len(),
            chroma_w as i32,
            v.as_mut_ptr(),
            v.len(),
            chroma_w as i32,
        )
    };
    if written.is_null() {
        return Err(undecodable_webp());
    }
    Ok(y)
}

/// A worker's buffers for [`decode_luma_source`], kept between frames (see [`decode_into`]
/// for why).
#[derive(Default)]
pub struct LumaBuffers {
    rgb: Vec<u8>,
    y: Vec<u8>,
    u: Vec<u8>,
    v: Vec<u8>,
}

impl LumaBuffers {
    pub const fn new() -> LumaBuffers {
        LumaBuffers { rgb: Vec::new(), y: Vec::new(), u: Vec::new(), v: Vec::new() }
    }
}

/// What a frame's luma is computed from, borrowed from the [`LumaBuffers`].
#[derive(Debug)]
pub enum LumaSource<'a> {
    /// A lossy WebP's own Y plane: BT.601 luma as the codec stores it, in video range
    /// (16 black, 235 white), `width` bytes a row. Decoding stops there: libwebp's
    /// conversion to RGB, and back to luma, would only add rounding (and clipping where a
    /// saturated colour leaves the RGB cube) to the number the file already holds.
    VideoY { width: u32, height: u32, y: &'a mut [u8] },
    /// RGB, 3 bytes a pixel: JPEG, PNG and lossless WebP (which codes RGB).
    Rgb { width: u32, height: u32, pixels: &'a [u8] },
}

/// Decodes a camera file as far as its luma needs: a lossy WebP to its planes, anything
/// else to RGB ([`decode_into`]'s checks and limits in both cases).
pub fn decode_luma_source<'a>(
    bytes: &[u8],
    buffers: &'a mut LumaBuffers,
    max_pixels: u64,
) -> Result<LumaSource<'a>, DecodeError> {
    // A WebP's headers are read once, whichever way it goes.
    let webp = if Format::sniff(bytes) == Some(Format::Webp) { Some(webp_header(bytes, max_pixels)?) } else { None };
    if let Some((w, h, true)) = webp {
        let y = decode_webp_planes(bytes, (w, h), buffers)?;
        return Ok(LumaSource::VideoY { width: w as u32, height: h as u32, y });
    }
    let spare = std::mem::take(&mut buffers.rgb);
    let frame = match webp {
        Some((w, h, _)) => decode_webp_rgb(bytes, (w, h), spare)?,
        None => decode_into(bytes, spare, max_pixels)?,
    };
    let (width, height) = (frame.width, frame.height);
    buffers.rgb = frame.into_pixels();
    Ok(LumaSource::Rgb { width, height, pixels: &buffers.rgb })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn encode(frame: &RgbFrame, format: image::ImageFormat) -> Vec<u8> {
        let buffer = image::RgbImage::from_raw(frame.width, frame.height, frame.pixels.clone()).unwrap();
        let mut out = std::io::Cursor::new(Vec::new());
        buffer.write_to(&mut out, format).unwrap();
        out.into_inner()
    }

    fn gradient(width: u32, height: u32) -> RgbFrame {
        let mut pixels = Vec::new();
        for y in 0..height {
            for x in 0..width {
                pixels.extend_from_slice(&[(x * 7) as u8, (y * 5) as u8, 200]);
            }
        }
        RgbFrame::new(width, height, pixels)
    }

    #[test]
    fn images_over_the_pixel_limit_are_refused_from_their_header() {
        let frame = gradient(300, 200);
        for (format, name) in [
            (image::ImageFormat::Png, Format::Png),
            (image::ImageFormat::WebP, Format::Webp),
            (image::ImageFormat::Jpeg, Format::Jpeg),
        ] {
            let bytes = encode(&frame, format);
            assert_eq!(decode_into(&bytes, Vec::new(), 60_000).map(|f| f.width), Ok(300), "{name}");
            assert_eq!(
                decode_into(&bytes, Vec::new(), 59_999).unwrap_err(),
                DecodeError::TooLarge { format: name, width: 300, height: 200, limit: 59_999 },
                "{name}"
            );
        }
    }

    #[test]
    fn a_38_byte_webp_claiming_16383_squared_is_refused() {
        // RIFF, WEBP, a VP8L chunk: signature 0x2f, then 14 bits width - 1, 14 bits height - 1.
        let size: u32 = 16_382 | (16_382 << 14);
        let mut bytes = b"RIFF".to_vec();
        bytes.extend_from_slice(&30_u32.to_le_bytes());
        bytes.extend_from_slice(b"WEBPVP8L");
        bytes.extend_from_slice(&18_u32.to_le_bytes());
        bytes.push(0x2f);
        bytes.extend_from_slice(&size.to_le_bytes());
        bytes.resize(38, 0);
        assert_eq!(
            decode(&bytes).unwrap_err(),
            DecodeError::TooLarge { format: Format::Webp, width: 16_383, height: 16_383, limit: 100_000_000 }
        );
    }

    #[test]
    fn lossless_formats_round_trip_exactly() {
        let frame = gradient(37, 21);
        for format in [image::ImageFormat::Png, image::ImageFormat::WebP] {
            let bytes = encode(&frame, format);
            assert_eq!(decode(&bytes).unwrap(), frame, "{format:?}");
        }
    }

    #[test]
    fn jpeg_decodes_close_to_the_original() {
        let frame = RgbFrame::filled(32, 16, [200, 40, 40]);
        let decoded = decode(&encode(&frame, image::ImageFormat::Jpeg)).unwrap();
        assert_eq!((decoded.width, decoded.height), (32, 16));
        assert!((decoded.mean_value() - frame.mean_value()).abs() < 2.0);
    }

    #[test]
    fn truncation_and_garbage_are_errors() {
        let frame = gradient(64, 48);
        for format in [image::ImageFormat::Png, image::ImageFormat::WebP, image::ImageFormat::Jpeg] {
            let bytes = encode(&frame, format);
            let cut = &bytes[..bytes.len() * 2 / 3];
            let error = decode(cut).unwrap_err();
            // Told apart from corruption by the error's kind, whatever the decoder's wording.
            assert!(matches!(error, DecodeError::Truncated { .. }), "{format:?}: {error:?}");
        }
        assert_eq!(decode(b""), Err(DecodeError::Empty));
        assert!(matches!(decode(b"hello world"), Err(DecodeError::UnknownFormat(_))));
        let mut webp = encode(&frame, image::ImageFormat::WebP);
        let len = webp.len();
        webp[len / 2..].fill(0x55);
        assert!(decode(&webp).is_err());
    }

    /// A lossy WebP of `frame` from libwebp's own encoder (the `image` crate writes only
    /// lossless WebP).
    fn encode_lossy_webp(frame: &RgbFrame, quality: f32) -> Vec<u8> {
        let mut out = std::ptr::null_mut();
        // SAFETY: the pixels are `height` rows of `3 * width` bytes, as passed; libwebp
        // allocates the output, which is copied and then freed with its own allocator.
        unsafe {
            let (w, h) = (frame.width as i32, frame.height as i32);
            let size = libwebp_sys::WebPEncodeRGB(frame.pixels.as_ptr(), w, h, w * 3, quality, &mut out);
            assert!(size > 0 && !out.is_null(), "libwebp could not encode");
            let bytes = std::slice::from_raw_parts(out, size).to_vec();
            libwebp_sys::WebPFree(out.cast());
            bytes
        }
    }

    #[test]
    fn a_lossy_webp_gives_its_y_plane_and_every_other_file_rgb() {
        // An odd size: the chroma planes round up.
        let frame = gradient(37, 21);
        let lossy = encode_lossy_webp(&frame, 90.0);
        let mut buffers = LumaBuffers::new();
        let LumaSource::VideoY { width, height, y } = decode_luma_source(&lossy, &mut buffers, u64::MAX).unwrap()
        else {
            panic!("a lossy WebP decodes to its planes");
        };
        assert_eq!((width, height, y.len()), (37, 21, 37 * 21));
        // The Y plane is the luma of what libwebp's RGB holds, in video range: 16 + 219 /
        // 255 of BT.601's weights (to the codec's rounding and the gradient's chroma).
        let rgb = decode(&lossy).unwrap();
        for (&y, p) in y.iter().zip(rgb.pixels.chunks_exact(3)) {
            let luma = 0.299 * f64::from(p[0]) + 0.587 * f64::from(p[1]) + 0.114 * f64::from(p[2]);
            assert!((f64::from(y) - (16.0 + luma * 219.0 / 255.0)).abs() < 3.0, "Y {y}, RGB {p:?}");
        }
        // Lossless WebP (RGB inside), PNG and JPEG: the RGB that `decode` gives.
        for format in [image::ImageFormat::WebP, image::ImageFormat::Png, image::ImageFormat::Jpeg] {
            let bytes = encode(&frame, format);
            let LumaSource::Rgb { width, height, pixels } = decode_luma_source(&bytes, &mut buffers, u64::MAX).unwrap()
            else {
                panic!("{format:?} decodes to RGB");
            };
            let decoded = decode(&bytes).unwrap();
            assert_eq!(
                (width, height, pixels),
                (decoded.width, decoded.height, decoded.pixels.as_slice()),
                "{format:?}"
            );
        }
    }

    #[test]
    fn a_lossy_webp_is_held_to_the_same_checks_on_its_way_to_planes() {
        let lossy = encode_lossy_webp(&gradient(300, 200), 80.0);
        let mut buffers = LumaBuffers::new();
        assert_eq!(
            decode_luma_source(&lossy, &mut buffers, 59_999).unwrap_err(),
            DecodeError::TooLarge { format: Format::Webp, width: 300, height: 200, limit: 59_999 }
        );
        let cut = &lossy[..lossy.len() * 2 / 3];
        let error = decode_luma_source(cut, &mut buffers, u64::MAX).unwrap_err();
        assert!(matches!(error, DecodeError::Truncated { format: Format::Webp, .. }), "{error:?}");
        // The bitstream overwritten past its headers.
        let mut garbled = lossy.clone();
        let len = garbled.len();
        garbled[40..len].fill(0xff);
        assert!(decode_luma_source(&garbled, &mut buffers, u64::MAX).is_err());
    }

    #[test]
    fn mean_value_sees_white_frames() {
        assert_eq!(RgbFrame::filled(4, 4, [255, 255, 255]).mean_value(), 255.0);
        assert_eq!(RgbFrame::filled(2, 2, [0, 30, 60]).mean_value(), 30.0);
    }
}
