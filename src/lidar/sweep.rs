//! Reading one LiDAR sweep: KITTI velodyne `.bin` (float32 x, y, z, reflectance), PCD v0.7
//! (ascii or binary, `x y z` with an optional intensity field) and Pit30M `.npz.lz4` (an
//! LZ4 frame around an npz holding `points` float32 Nx3 and `intensity`).
//!
//! Every sweep is checked whole before it is used: a file cut short, a point that is NaN or
//! infinite, or a sweep without points is an error naming the file and what is wrong, so
//! that the frame is recorded as failed rather than measured on part of its points.
//!
//! Memory stays bounded whatever a file claims ([`InputLimits`]): the file's size, the
//! point count a header or a size implies and what a compressed sweep expands to are checked
//! before anything is allocated for them, and a header's count never sizes a buffer larger
//! than the bytes that follow it could fill.

use std::path::Path;

use crate::limits::{CappedReadError, InputLimits, read_regular_file, read_to_end_capped};
use crate::npz::NpyArray;
use crate::npz::NpzError;

/// The points of one sweep, in the sensor's frame (metres).
#[derive(Debug, Clone, PartialEq)]
pub struct Sweep {
    pub points: Vec<[f32; 3]>,
    /// Per point, when the file has it (KITTI reflectance 0..1, Pit30M intensity); PCD
    /// files of `x y z` only have none.
    pub intensity: Option<Vec<f32>>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SweepError {
    /// The file is missing or unreadable (retryable: it may appear).
    #[error("{path}: cannot read: {message}")]
    Unreadable { path: String, message: String },
    /// Not a file to read: a directory, a device, or larger than `limits.max_file_bytes`
    /// (permanent).
    #[error("{path}: {message}")]
    Refused { path: String, message: String },
    /// The file is damaged or not a sweep (permanent).
    #[error("{path}: {source}")]
    Invalid { path: String, source: SweepFormatError },
}

/// What is wrong with a sweep's bytes. Each kind carries the detail the message shows.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum SweepFormatError {
    /// A file name whose extension is no LiDAR format drivemeta reads.
    #[error("unknown LiDAR format (expected .bin, .pcd, .npz or .npz.lz4)")]
    UnknownFormat,
    /// A variant of a format drivemeta does not read (PCD `binary_compressed`).
    #[error("{0}")]
    Unsupported(String),
    /// More points or bytes than `limits` allow: refused before allocating for them.
    #[error("{0}")]
    OverLimit(String),
    /// The file ends before what its header or format promises.
    #[error("{0}")]
    CutShort(String),
    /// A header, field or value that is not what the format says.
    #[error("{0}")]
    Malformed(String),
    /// A sweep without points.
    #[error("the sweep has no points")]
    NoPoints,
    /// A NaN or infinite coordinate or intensity.
    #[error("{0}")]
    NotFinite(String),
}

use SweepFormatError::{CutShort, Malformed};

impl SweepError {
    pub fn retryable(&self) -> bool {
        matches!(self, SweepError::Unreadable { .. })
    }
}

/// Reads and checks a sweep within `limits`; the format comes from the file name.
pub fn read_sweep(path: &Path, limits: &InputLimits) -> Result<Sweep, SweepError> {
    let name = path.display().to_string();
    let bytes = read_regular_file(path, limits.max_file_bytes).map_err(|e| {
        // The message names the path already.
        let message = e.message.strip_prefix(&format!("{name}: ")).unwrap_or(&e.message).to_string();
        if e.retryable {
            SweepError::Unreadable { path: name.clone(), message }
        } else {
            SweepError::Refused { path: name.clone(), message }
        }
    })?;
    parse_sweep(&name, &bytes, limits).map_err(|source| SweepError::Invalid { path: name, source })
}

/// A sweep from its bytes, checked whole; the format comes from `name`'s extension.
pub fn parse_sweep(name: &str, bytes: &[u8], limits: &InputLimits) -> Result<Sweep, SweepFormatError> {
    let lower = name.to_ascii_lowercase();
    let parsed = if lower.ends_with(".bin") {
        parse_kitti_bin(bytes, limits)
    } else if lower.ends_with(".pcd") {
        parse_pcd(bytes, limits)
    } else if lower.ends_with(".npz.lz4") {
        decompress_lz4(bytes, limits).and_then(|npz| parse_pit30m_npz(&npz, limits))
    } else if lower.ends_with(".npz") {
        parse_pit30m_npz(bytes, limits)
    } else {
        Err(SweepFormatError::UnknownFormat)
    };
    parsed.and_then(check)
}

/// The refusal of a sweep of `points` points past `limits.max_points`.
fn within_points(points: u64, limits: &InputLimits) -> Result<(), SweepFormatError> {
    if points > limits.max_points {
        return Err(SweepFormatError::OverLimit(format!(
            "{points} points is over the limit of {} (limits.max_points)",
            limits.max_points
        )));
    }
    Ok(())
}

/// KITTI velodyne: little-endian float32 quadruples, nothing else.
pub fn parse_kitti_bin(bytes: &[u8], limits: &InputLimits) -> Result<Sweep, SweepFormatError> {
    within_points(bytes.len() as u64 / 16, limits)?;
    if !bytes.len().is_multiple_of(16) {
        return Err(CutShort(format!(
            "{} bytes is not a whole number of points (16 bytes each: x, y, z, reflectance); the file is cut short",
            bytes.len()
        )));
    }
    let (points, intensity) = bytes
        .chunks_exact(16)
        .map(|p| {
            let f = |i: usize| f32::from_le_bytes(p[i * 4..i * 4 + 4].try_into().expect("4 bytes"));
            ([f(0), f(1), f(2)], f(3))
        })
        .unzip();
    Ok(Sweep { points, intensity: Some(intensity) })
}

/// PCD v0.7: a text header (`FIELDS`, `SIZE`, `TYPE`, `COUNT`, `POINTS`, `DATA`), then the
/// points in ascii or binary. `binary_compressed` is refused with a clear message.
pub fn parse_pcd(bytes: &[u8], limits: &InputLimits) -> Result<Sweep, SweepFormatError> {
    let mut header = PcdHeader::default();
    let mut at = 0;
    loop {
        let end = bytes[at..]
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| CutShort("PCD header ends before its DATA line".into()))?;
        let line =
            std::str::from_utf8(&bytes[at..at + end]).map_err(|_| Malformed("PCD header is not text".into()))?.trim();
        at += end + 1;
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut words = line.split_whitespace();
        let key = words.next().unwrap_or_default().to_ascii_uppercase();
        let values: Vec<&str> = words.collect();
        match key.as_str() {
            "VERSION" | "VIEWPOINT" => {}
            "FIELDS" => header.fields = values.iter().map(|s| s.to_string()).collect(),
            "SIZE" => header.sizes = parse_all(&values, "SIZE")?,
            "TYPE" => header.types = values.iter().map(|s| s.chars().next().unwrap_or('?')).collect(),
            "COUNT" => header.counts = parse_all(&values, "COUNT")?,
            "WIDTH" => header.width = parse_one(&values, "WIDTH")?,
            "HEIGHT" => header.height = parse_one(&values, "HEIGHT")?,
            "POINTS" => header.points = Some(parse_one(&values, "POINTS")?),
            "DATA" => {
                header.data = values.first().map(|s| s.to_ascii_lowercase()).unwrap_or_default();
                break;
            }
            other => return Err(Malformed(format!("unknown PCD header line '{other}'"))),
        }
    }
    let layout = header.layout()?;
    within_points(layout.points as u64, limits)?;
    let body = &bytes[at..];
    match header.data.as_str() {
        "ascii" => layout.read_ascii(body),
        "binary" => layout.read_binary(body),
        "binary_compressed" => Err(SweepFormatError::Unsupported(
            "PCD DATA binary_compressed is not supported; convert with pcl_convert_pcd_ascii_binary (mode 1, binary)"
                .into(),
        )),
        other => Err(Malformed(format!("unknown PCD DATA '{other}'"))),
    }
}

#[derive(Default)]
struct PcdHeader {
    fields: Vec<String>,
    sizes: Vec<usize>,
    types: Vec<char>,
    counts: Vec<usize>,
    width: usize,
    height: usize,
    points: Option<usize>,
    data: String,
}

/// Where x, y, z and intensity sit in a PCD point.
struct PcdLayout {
    points: usize,
    /// (byte offset in a binary point, column in an ascii line, type, size) per wanted field.
    xyz: [FieldAt; 3],
    intensity: Option<FieldAt>,
    point_size: usize,
    columns: usize,
}

#[derive(Clone, Copy)]
struct FieldAt {
    offset: usize,
    column: usize,
    kind: char,
    size: usize,
}

impl PcdHeader {
    fn layout(&self) -> Result<PcdLayout, SweepFormatError> {
        let n = self.fields.len();
        if n == 0 || self.sizes.len() != n || self.types.len() != n {
            return Err(Malformed("PCD header needs FIELDS, SIZE and TYPE with one entry per field".into()));
        }
        let counts = if self.counts.is_empty() { vec![1; n] } else { self.counts.clone() };
        if counts.len() != n {
            return Err(Malformed("PCD COUNT has a different number of entries than FIELDS".into()));
        }
        if let Some(i) = (0..n).find(|&i| counts[i] == 0 || self.sizes[i] == 0 || self.sizes[i] > 8) {
            return Err(Malformed(format!(
                "PCD field '{}' has COUNT {} and SIZE {}: a field holds at least one value of 1 to 8 bytes",
                self.fields[i], counts[i], self.sizes[i]
            )));
        }
        let overflows = |what: &str| Malformed(format!("PCD {what} overflows"));
        let points = match self.points {
            Some(points) => points,
            None => self.width.checked_mul(self.height.max(1)).ok_or_else(|| overflows("WIDTH x HEIGHT"))?,
        };
        let (mut offset, mut column) = (0, 0);
        let mut found: Vec<(String, FieldAt)> = Vec::new();
        for (((field, &kind), &size), &count) in self.fields.iter().zip(&self.types).zip(&self.sizes).zip(&counts) {
            found.push((field.to_ascii_lowercase(), FieldAt { offset, column, kind, size }));
            offset = size
                .checked_mul(count)
                .and_then(|bytes| offset.checked_add(bytes))
                .ok_or_else(|| overflows("point size"))?;
            column = column.checked_add(count).ok_or_else(|| overflows("COUNT"))?;
        }
        let get = |name: &str| found.iter().find(|(n, _)| n == name).map(|(_, f)| *f);
        let axis = |name: &str| {
            get(name).ok_or_else(|| Malformed(format!("PCD has no '{name}' field (fields: {})", self.fields.join(" "))))
        };
        let xyz = [axis("x")?, axis("y")?, axis("z")?];
        for field in &xyz {
            if !matches!((field.kind, field.size), ('F', 4) | ('F', 8)) {
                return Err(Malformed("PCD x, y and z must be float32 or float64 (TYPE F, SIZE 4 or 8)".into()));
            }
        }
        let intensity = get("intensity").or_else(|| get("reflectance")).or_else(|| get("remission"));
        Ok(PcdLayout { points, xyz, intensity, point_size: offset, columns: column })
    }
}

impl PcdLayout {
    fn read_binary(&self, body: &[u8]) -> Result<Sweep, SweepFormatError> {
        let needed = self.points.saturating_mul(self.point_size);
        if body.len() < needed {
            return Err(CutShort(format!(
                "PCD says {} points of {} bytes ({needed} bytes) but {} bytes follow the header; the file is cut short",
                self.points,
                self.point_size,
                body.len()
            )));
        }
        let read = |point: &[u8], field: FieldAt| -> f32 {
            read_number(&point[field.offset..field.offset + field.size], field.kind)
        };
        let mut points = Vec::with_capacity(self.points);
        let mut intensity = self.intensity.map(|_| Vec::with_capacity(self.points));
        for point in body[..needed].chunks_exact(self.point_size) {
            points.push([read(point, self.xyz[0]), read(point, self.xyz[1]), read(point, self.xyz[2])]);
            if let (Some(values), Some(field)) = (intensity.as_mut(), self.intensity) {
                values.push(read(point, field));
            }
        }
        Ok(Sweep { points, intensity })
    }

    fn read_ascii(&self, body: &[u8]) -> Result<Sweep, SweepFormatError> {
        let text = std::str::from_utf8(body).map_err(|_| Malformed("PCD ascii data is not text".into()))?;
        // A point takes at least two bytes a value ("0 "): the header's count never sizes the
        // buffers past what the data could hold.
        let capacity = self.points.min(body.len() / (2 * self.columns.max(1)) + 1);
        let mut points = Vec::with_capacity(capacity);
        let mut intensity = self.intensity.map(|_| Vec::with_capacity(capacity));
        let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
        for (line_number, line) in lines.iter().enumerate() {
            let values: Vec<&str> = line.split_whitespace().collect();
            if values.len() != self.columns {
                let message = |cut| {
                    format!("PCD point {} has {} values, expected {}{cut}", line_number + 1, values.len(), self.columns)
                };
                return Err(if line_number + 1 == lines.len() && values.len() < self.columns {
                    CutShort(message(" (the last line: the file is cut short)"))
                } else {
                    Malformed(message(""))
                });
            }
            let number = |field: FieldAt| -> Result<f32, SweepFormatError> {
                values[field.column].parse::<f32>().map_err(|_| {
                    Malformed(format!("PCD point {}: '{}' is not a number", line_number + 1, values[field.column]))
                })
            };
            points.push([number(self.xyz[0])?, number(self.xyz[1])?, number(self.xyz[2])?]);
            if let (Some(values), Some(field)) = (intensity.as_mut(), self.intensity) {
                values.push(number(field)?);
            }
        }
        if points.len() != self.points {
            return Err(CutShort(format!(
                "PCD says {} points but holds {}; the file is cut short",
                self.points,
                points.len()
            )));
        }
        Ok(Sweep { points, intensity })
    }
}

fn read_number(bytes: &[u8], kind: char) -> f32 {
    match (kind, bytes.len()) {
        ('F', 4) => f32::from_le_bytes(bytes.try_into().expect("4 bytes")),
        ('F', 8) => f64::from_le_bytes(bytes.try_into().expect("8 bytes")) as f32,
        ('U', 1) => f32::from(bytes[0]),
        ('U', 2) => f32::from(u16::from_le_bytes(bytes.try_into().expect("2 bytes"))),
        ('U', 4) => u32::from_le_bytes(bytes.try_into().expect("4 bytes")) as f32,
        ('I', 1) => f32::from(bytes[0] as i8),
        ('I', 2) => f32::from(i16::from_le_bytes(bytes.try_into().expect("2 bytes"))),
        ('I', 4) => i32::from_le_bytes(bytes.try_into().expect("4 bytes")) as f32,
        _ => f32::NAN,
    }
}

fn parse_all(values: &[&str], key: &str) -> Result<Vec<usize>, SweepFormatError> {
    values.iter().map(|v| v.parse().map_err(|_| Malformed(format!("PCD {key} '{v}' is not a whole number")))).collect()
}

fn parse_one(values: &[&str], key: &str) -> Result<usize, SweepFormatError> {
    let all = parse_all(values, key)?;
    all.first().copied().ok_or_else(|| Malformed(format!("PCD {key} has no value")))
}

fn decompress_lz4(bytes: &[u8], limits: &InputLimits) -> Result<Vec<u8>, SweepFormatError> {
    let decoder = lz4_flex::frame::FrameDecoder::new(bytes);
    read_to_end_capped(decoder, limits.max_decompressed_bytes, "the LZ4 frame").map_err(|e| match e {
        CappedReadError::OverLimit { .. } => SweepFormatError::OverLimit(e.to_string()),
        CappedReadError::Read { .. } => CutShort(format!("not a complete LZ4 frame: {e}")),
    })
}

/// A Pit30M sweep's npz: `points` (N x 3 float) and, when present, `intensity` (N).
pub fn parse_pit30m_npz(bytes: &[u8], limits: &InputLimits) -> Result<Sweep, SweepFormatError> {
    let array = |key: &str| -> Result<Option<NpyArray>, SweepFormatError> {
        crate::npz::read_npz_array_from(std::io::Cursor::new(bytes), "sweep", key, limits.max_decompressed_bytes)
            .map(Some)
            .or_else(|e| match e {
                // Sweeps without intensity are valid: the card says what to fill in.
                NpzError::Missing { .. } if key == "intensity" => Ok(None),
                NpzError::OverLimit { .. } => Err(SweepFormatError::OverLimit(e.to_string())),
                e => Err(Malformed(e.to_string())),
            })
    };
    let points = array("points")?.expect("required");
    within_points(points.shape.first().copied().unwrap_or(0) as u64, limits)?;
    let (flat, columns) = points.flat_f32().map_err(|e| Malformed(format!("'points': {e}")))?;
    if columns != 3 {
        return Err(Malformed(format!("'points' has shape {:?}, expected N x 3", points.shape)));
    }
    let points: Vec<[f32; 3]> = flat.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
    let intensity = match array("intensity")? {
        Some(array) => {
            let (values, _) = array.flat_f32().map_err(|e| Malformed(format!("'intensity': {e}")))?;
            if values.len() != points.len() {
                return Err(Malformed(format!("'intensity' has {} values for {} points", values.len(), points.len())));
            }
            Some(values)
        }
        None => None,
    };
    Ok(Sweep { points, intensity })
}

/// The whole-sweep checks: points present, every coordinate finite.
fn check(sweep: Sweep) -> Result<Sweep, SweepFormatError> {
    if sweep.points.is_empty() {
        return Err(SweepFormatError::NoPoints);
    }
    if let Some(index) = sweep.points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        let bad = sweep.points.iter().filter(|p| p.iter().any(|c| !c.is_finite())).count();
        return Err(SweepFormatError::NotFinite(format!(
            "{bad} points have a NaN or infinite coordinate (the first is point {index}: {:?})",
            sweep.points[index]
        )));
    }
    if let Some(intensity) = &sweep.intensity
        && let Some(index) = intensity.iter().position(|v| !v.is_finite())
    {
        return Err(SweepFormatError::NotFinite(format!("point {index} has a NaN or infinite intensity")));
    }
    Ok(sweep)
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMITS: InputLimits = InputLimits {
        max_file_bytes: 512 << 20,
        max_decompressed_bytes: 256 << 20,
        max_points: 10_000_000,
        max_pixels: 100_000_000,
    };

    /// A PCD file with `header` lines before `DATA kind` and `body` after.
    fn pcd(header: &str, kind: &str, body: &[u8]) -> Vec<u8> {
        let mut bytes = format!("VERSION 0.7\n{header}\nDATA {kind}\n").into_bytes();
        bytes.extend_from_slice(body);
        bytes
    }

    #[test]
    fn headers_that_claim_too_much_are_refused_before_allocating() {
        let xyz = "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1";
        // 10^14 points of ascii: refused by the limit, not an allocation abort.
        let huge = pcd(&format!("{xyz}\nPOINTS 100000000000000"), "ascii", b"1 2 3\n");
        let refused = parse_pcd(&huge, &LIMITS).unwrap_err();
        assert_eq!(
            refused,
            SweepFormatError::OverLimit(
                "100000000000000 points is over the limit of 10000000 (limits.max_points)".into()
            )
        );
        // Within the limit but far more than the data holds: the buffers follow the data.
        let claims = pcd(&format!("{xyz}\nPOINTS 9000000"), "ascii", b"1 2 3\n");
        let refused = parse_pcd(&claims, &LIMITS).unwrap_err();
        assert!(matches!(&refused, CutShort(m) if m.contains("says 9000000 points but holds 1")), "{refused:?}");
        // Binary 2^60 points: no overflow, no panic.
        let binary = pcd(&format!("{xyz}\nPOINTS 1152921504606846976"), "binary", &[0; 12]);
        assert!(matches!(parse_pcd(&binary, &LIMITS), Err(SweepFormatError::OverLimit(_))));
        let wide =
            pcd("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1152921504606846976\nPOINTS 1", "binary", &[0; 12]);
        // 2^60 values of 4 bytes a point: a size that fits, and far more than the data.
        assert!(matches!(parse_pcd(&wide, &LIMITS), Err(CutShort(m)) if m.contains("4611686018427387912 bytes")));
        // COUNT 0 (a chunk size of zero) and SIZE 0: refused with the field named.
        let zero = pcd("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 0 0 0\nPOINTS 1", "binary", &[0; 12]);
        let refused = parse_pcd(&zero, &LIMITS).unwrap_err();
        assert!(matches!(&refused, Malformed(m) if m.contains("field 'x' has COUNT 0")), "{refused:?}");
        let zero = pcd("FIELDS x y z\nSIZE 0 4 4\nTYPE F F F\nPOINTS 1", "binary", &[0; 12]);
        assert!(matches!(parse_pcd(&zero, &LIMITS), Err(Malformed(m)) if m.contains("SIZE 0")));
        // KITTI: the file's size says the point count.
        let small = InputLimits { max_points: 1, ..LIMITS };
        let refused = parse_kitti_bin(&[0; 32], &small).unwrap_err();
        assert!(
            matches!(&refused, SweepFormatError::OverLimit(m) if m.contains("2 points is over the limit of 1")),
            "{refused:?}"
        );
    }

    #[test]
    fn compressed_sweeps_stop_at_the_decompression_limit() {
        // 64 MiB of zeros compress to a few hundred KB.
        let mut encoder = lz4_flex::frame::FrameEncoder::new(Vec::new());
        std::io::Write::write_all(&mut encoder, &vec![0_u8; 64 << 20]).unwrap();
        let bomb = encoder.finish().unwrap();
        assert!(bomb.len() < 1 << 20);
        let small = InputLimits { max_decompressed_bytes: 1 << 20, ..LIMITS };
        let refused = decompress_lz4(&bomb, &small).unwrap_err();
        assert!(
            matches!(&refused, SweepFormatError::OverLimit(m) if m.contains("expands past the limit of 1048576 bytes")),
            "{refused:?}"
        );
        // Cut short, it is a damaged frame, not a limit.
        assert!(matches!(decompress_lz4(&bomb[..bomb.len() / 2], &LIMITS), Err(CutShort(_))));
        assert_eq!(decompress_lz4(&bomb, &LIMITS).unwrap().len(), 64 << 20);
    }

    #[test]
    fn paths_that_are_no_regular_file() {
        let dir = tempfile::tempdir().unwrap();
        let refused = read_sweep(dir.path(), &LIMITS).unwrap_err();
        assert!(matches!(&refused, SweepError::Refused { message, .. } if message.contains("is a directory")));
        assert!(!refused.retryable(), "{refused}");
        let zero = read_sweep(Path::new("/dev/zero"), &LIMITS).unwrap_err();
        assert!(matches!(&zero, SweepError::Refused { message, .. } if message.contains("not a regular file")));
        assert!(!zero.retryable(), "{zero}");
        let missing = read_sweep(&dir.path().join("gone.bin"), &LIMITS).unwrap_err();
        assert!(missing.retryable(), "{missing}");
    }

    fn kitti_bytes(points: &[[f32; 4]]) -> Vec<u8> {
        points.iter().flatten().flat_map(|v| v.to_le_bytes()).collect()
    }

    #[test]
    fn kitti_bin_points_and_reflectance() {
        let sweep = parse_kitti_bin(&kitti_bytes(&[[1.0, 2.0, 3.0, 0.5], [-4.0, 5.5, -0.25, 0.0]]), &LIMITS).unwrap();
        assert_eq!(sweep.points, vec![[1.0, 2.0, 3.0], [-4.0, 5.5, -0.25]]);
        assert_eq!(sweep.intensity, Some(vec![0.5, 0.0]));
    }

    #[test]
    fn kitti_bin_cut_short_is_an_error() {
        let mut bytes = kitti_bytes(&[[1.0, 2.0, 3.0, 0.5]; 3]);
        bytes.truncate(40);
        assert!(matches!(parse_kitti_bin(&bytes, &LIMITS), Err(CutShort(m)) if m.contains("cut short")));
    }

    const ASCII: &str = "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n1 2 3 10\n-1.5 0 2.25 20\n";

    #[test]
    fn pcd_ascii_with_intensity() {
        let sweep = parse_pcd(ASCII.as_bytes(), &LIMITS).unwrap();
        assert_eq!(sweep.points, vec![[1.0, 2.0, 3.0], [-1.5, 0.0, 2.25]]);
        assert_eq!(sweep.intensity, Some(vec![10.0, 20.0]));
    }

    #[test]
    fn pcd_ascii_cut_short_is_an_error() {
        let cut = &ASCII[..ASCII.len() - 15];
        let refused = parse_pcd(cut.as_bytes(), &LIMITS).unwrap_err();
        assert!(matches!(&refused, CutShort(m) if m.contains("cut short")), "{refused:?}");
        // A short line that is not the last: a malformed file, not a cut one.
        let short = ASCII.replace("1 2 3 10", "1 2 3");
        assert!(matches!(parse_pcd(short.as_bytes(), &LIMITS), Err(Malformed(_))));
    }

    fn binary_pcd(points: &[[f32; 3]], declared: usize) -> Vec<u8> {
        let mut bytes = format!(
            "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {declared}\nHEIGHT 1\nPOINTS {declared}\nDATA binary\n"
        )
        .into_bytes();
        bytes.extend(points.iter().flatten().flat_map(|v| v.to_le_bytes()));
        bytes
    }

    #[test]
    fn pcd_binary_xyz_only_has_no_intensity() {
        let sweep = parse_pcd(&binary_pcd(&[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], 2), &LIMITS).unwrap();
        assert_eq!(sweep.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!(sweep.intensity, None);
        assert!(matches!(parse_pcd(&binary_pcd(&[[1.0, 2.0, 3.0]], 2), &LIMITS), Err(CutShort(_))));
    }

    #[test]
    fn non_finite_and_empty_sweeps_are_refused() {
        let nan = Sweep { points: vec![[0.0, 0.0, 0.0], [f32::NAN, 1.0, 1.0]], intensity: None };
        let refused = check(nan).unwrap_err();
        assert!(
            matches!(&refused, SweepFormatError::NotFinite(m) if m.contains("1 points have a NaN or infinite coordinate (the first is point 1")),
            "{refused:?}"
        );
        let inf = Sweep { points: vec![[f32::INFINITY, 0.0, 0.0]], intensity: None };
        assert!(matches!(check(inf), Err(SweepFormatError::NotFinite(_))));
        let empty = check(Sweep { points: vec![], intensity: None }).unwrap_err();
        assert_eq!((empty.to_string(), empty), ("the sweep has no points".to_string(), SweepFormatError::NoPoints));
        assert_eq!(parse_sweep("x.las", b"", &LIMITS), Err(SweepFormatError::UnknownFormat));
    }
}
