//! Camera files to 8-bit RGB: JPEG, PNG and WebP, told apart by their bytes (not the file
//! name), strict about truncation, and the frame statistics the stage needs (brightness, for
//! blank frames).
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

fn decode_webp(bytes: &[u8], mut pixels: Vec<u8>, max_pixels: u64) -> Result<RgbFrame, DecodeError> {
    let format = Format::Webp;
    // The RIFF header says how long the file is: a shorter file lost its end.
    let riff_len = u32::from_le_bytes(bytes[4..8].try_into().expect("4 bytes")) as usize + 8;
    if bytes.len() < riff_len {
        return Err(DecodeError::Truncated { format, detail: format!("{} of {riff_len} bytes", bytes.len()) });
    }
    let (mut width, mut height) = (0, 0);
    // SAFETY: libwebp reads at most `bytes.len()` bytes from the pointer and writes the two
    // integers.
    let ok = unsafe { libwebp_sys::WebPGetInfo(bytes.as_ptr(), bytes.len(), &mut width, &mut height) };
    if ok == 0 || width <= 0 || height <= 0 {
        return Err(DecodeError::Corrupt { format, detail: "unreadable header".into() });
    }
    within_pixels(format, width as u64, height as u64, max_pixels)?;
    let (w, h) = (width as usize, height as usize);
    // Same-sized frames reuse the buffer as it is: libwebp overwrites every byte.
    pixels.resize(w * h * 3, 0);
    // SAFETY: the output buffer holds `height` rows of `3 * width` bytes, as the stride and
    // size passed say; libwebp writes within them and returns NULL on any error.
    let written = unsafe {
        libwebp_sys::WebPDecodeRGBInto(bytes.as_ptr(), bytes.len(), pixels.as_mut_ptr(), pixels.len(), (w * 3) as i32)
    };
    if written.is_null() {
        return Err(DecodeError::Corrupt { format, detail: "libwebp could not decode the bitstream".into() });
    }
    Ok(RgbFrame { width: width as u32, height: height as u32, pixels })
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

    #[test]
    fn mean_value_sees_white_frames() {
        assert_eq!(RgbFrame::filled(4, 4, [255, 255, 255]).mean_value(), 255.0);
        assert_eq!(RgbFrame::filled(2, 2, [0, 30, 60]).mean_value(), 30.0);
    }
}
