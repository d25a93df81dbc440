//! Reading one LiDAR sweep: KITTI velodyne `.bin` (float32 x, y, z, reflectance), PCD v0.7
//! (ascii or binary, `x y z` with an optional intensity field) and Pit30M `.npz.lz4` (an
//! LZ4 frame around an npz holding `points` float32 Nx3 and `intensity`).
//!
//! Every sweep is checked whole before it is used: a file cut short, a point that is NaN or
//! infinite, or a sweep without points is an error naming the file and what is wrong, so
//! that the frame is recorded as failed rather than measured on part of its points.

use std::io::Read;
use std::path::Path;

use crate::npz::NpyArray;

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
    /// The file is damaged or not a sweep (permanent).
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
}

impl SweepError {
    pub fn retryable(&self) -> bool {
        matches!(self, SweepError::Unreadable { .. })
    }
}

/// Reads and checks a sweep; the format comes from the file name.
pub fn read_sweep(path: &Path) -> Result<Sweep, SweepError> {
    let name = path.display().to_string();
    let bytes =
        std::fs::read(path).map_err(|e| SweepError::Unreadable { path: name.clone(), message: e.to_string() })?;
    let lower = name.to_ascii_lowercase();
    let parsed = if lower.ends_with(".bin") {
        parse_kitti_bin(&bytes)
    } else if lower.ends_with(".pcd") {
        parse_pcd(&bytes)
    } else if lower.ends_with(".npz.lz4") {
        decompress_lz4(&bytes).and_then(|npz| parse_pit30m_npz(&npz))
    } else if lower.ends_with(".npz") {
        parse_pit30m_npz(&bytes)
    } else {
        Err("unknown LiDAR format (expected .bin, .pcd, .npz or .npz.lz4)".to_string())
    };
    parsed.and_then(check).map_err(|message| SweepError::Invalid { path: name, message })
}

/// KITTI velodyne: little-endian float32 quadruples, nothing else.
pub fn parse_kitti_bin(bytes: &[u8]) -> Result<Sweep, String> {
    if !bytes.len().is_multiple_of(16) {
        return Err(format!(
            "{} bytes is not a whole number of points (16 bytes each: x, y, z, reflectance); the file is cut short",
            bytes.len()
        ));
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
pub fn parse_pcd(bytes: &[u8]) -> Result<Sweep, String> {
    let mut header = PcdHeader::default();
    let mut at = 0;
    loop {
        let end = bytes[at..].iter().position(|&b| b == b'\n').ok_or("PCD header ends before its DATA line")?;
        let line = std::str::from_utf8(&bytes[at..at + end]).map_err(|_| "PCD header is not text")?.trim();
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
            other => return Err(format!("unknown PCD header line '{other}'")),
        }
    }
    let layout = header.layout()?;
    let body = &bytes[at..];
    match header.data.as_str() {
        "ascii" => layout.read_ascii(body),
        "binary" => layout.read_binary(body),
        "binary_compressed" => Err(
            "PCD DATA binary_compressed is not supported; convert with pcl_convert_pcd_ascii_binary (mode 1, binary)"
                .into(),
        ),
        other => Err(format!("unknown PCD DATA '{other}'")),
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
    fn layout(&self) -> Result<PcdLayout, String> {
        let n = self.fields.len();
        if n == 0 || self.sizes.len() != n || self.types.len() != n {
            return Err("PCD header needs FIELDS, SIZE and TYPE with one entry per field".into());
        }
        let counts = if self.counts.is_empty() { vec![1; n] } else { self.counts.clone() };
        if counts.len() != n {
            return Err("PCD COUNT has a different number of entries than FIELDS".into());
        }
        let points = self.points.unwrap_or(self.width * self.height.max(1));
        let (mut offset, mut column) = (0, 0);
        let mut found: Vec<(String, FieldAt)> = Vec::new();
        for (((field, &kind), &size), &count) in self.fields.iter().zip(&self.types).zip(&self.sizes).zip(&counts) {
            found.push((field.to_ascii_lowercase(), FieldAt { offset, column, kind, size }));
            offset += size * count;
            column += count;
        }
        let get = |name: &str| found.iter().find(|(n, _)| n == name).map(|(_, f)| *f);
        let axis = |name: &str| {
            get(name).ok_or_else(|| format!("PCD has no '{name}' field (fields: {})", self.fields.join(" ")))
        };
        let xyz = [axis("x")?, axis("y")?, axis("z")?];
        for field in &xyz {
            if !matches!((field.kind, field.size), ('F', 4) | ('F', 8)) {
                return Err("PCD x, y and z must be float32 or float64 (TYPE F, SIZE 4 or 8)".into());
            }
        }
        let intensity = get("intensity").or_else(|| get("reflectance")).or_else(|| get("remission"));
        Ok(PcdLayout { points, xyz, intensity, point_size: offset, columns: column })
    }
}

impl PcdLayout {
    fn read_binary(&self, body: &[u8]) -> Result<Sweep, String> {
        let needed = self.points * self.point_size;
        if body.len() < needed {
            return Err(format!(
                "PCD says {} points of {} bytes ({needed} bytes) but {} bytes follow the header; the file is cut short",
                self.points,
                self.point_size,
                body.len()
            ));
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

    fn read_ascii(&self, body: &[u8]) -> Result<Sweep, String> {
        let text = std::str::from_utf8(body).map_err(|_| "PCD ascii data is not text")?;
        let mut points = Vec::with_capacity(self.points);
        let mut intensity = self.intensity.map(|_| Vec::with_capacity(self.points));
        let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
        for (line_number, line) in lines.iter().enumerate() {
            let values: Vec<&str> = line.split_whitespace().collect();
            if values.len() != self.columns {
                let cut = if line_number + 1 == lines.len() && values.len() < self.columns {
                    " (the last line: the file is cut short)"
                } else {
                    ""
                };
                return Err(format!(
                    "PCD point {} has {} values, expected {}{cut}",
                    line_number + 1,
                    values.len(),
                    self.columns
                ));
            }
            let number = |field: FieldAt| -> Result<f32, String> {
                values[field.column]
                    .parse::<f32>()
                    .map_err(|_| format!("PCD point {}: '{}' is not a number", line_number + 1, values[field.column]))
            };
            points.push([number(self.xyz[0])?, number(self.xyz[1])?, number(self.xyz[2])?]);
            if let (Some(values), Some(field)) = (intensity.as_mut(), self.intensity) {
                values.push(number(field)?);
            }
        }
        if points.len() != self.points {
            return Err(format!("PCD says {} points but holds {}; the file is cut short", self.points, points.len()));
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

fn parse_all(values: &[&str], key: &str) -> Result<Vec<usize>, String> {
    values.iter().map(|v| v.parse().map_err(|_| format!("PCD {key} '{v}' is not a whole number"))).collect()
}

fn parse_one(values: &[&str], key: &str) -> Result<usize, String> {
    let all = parse_all(values, key)?;
    all.first().copied().ok_or_else(|| format!("PCD {key} has no value"))
}

fn decompress_lz4(bytes: &[u8]) -> Result<Vec<u8>, String> {
    let mut decoder = lz4_flex::frame::FrameDecoder::new(bytes);
    let mut out = Vec::with_capacity(bytes.len() * 3);
    decoder.read_to_end(&mut out).map_err(|e| format!("not a complete LZ4 frame: {e}"))?;
    Ok(out)
}

/// A Pit30M sweep's npz: `points` (N x 3 float) and, when present, `intensity` (N).
pub fn parse_pit30m_npz(bytes: &[u8]) -> Result<Sweep, String> {
    let array = |key: &str| -> Result<Option<NpyArray>, String> {
        crate::npz::read_npz_array_from(std::io::Cursor::new(bytes), "sweep", key).map(Some).or_else(|e| {
            if key == "intensity" && e.to_string().contains("no array") { Ok(None) } else { Err(e.to_string()) }
        })
    };
    let points = array("points")?.expect("required");
    let (flat, columns) = points.flat_f32()?;
    if columns != 3 {
        return Err(format!("'points' has shape {:?}, expected N x 3", points.shape));
    }
    let points: Vec<[f32; 3]> = flat.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
    let intensity = match array("intensity")? {
        Some(array) => {
            let (values, _) = array.flat_f32()?;
            if values.len() != points.len() {
                return Err(format!("'intensity' has {} values for {} points", values.len(), points.len()));
            }
            Some(values)
        }
        None => None,
    };
    Ok(Sweep { points, intensity })
}

/// The whole-sweep checks: points present, every coordinate finite.
fn check(sweep: Sweep) -> Result<Sweep, String> {
    if sweep.points.is_empty() {
        return Err("the sweep has no points".into());
    }
    if let Some(index) = sweep.points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        let bad = sweep.points.iter().filter(|p| p.iter().any(|c| !c.is_finite())).count();
        return Err(format!(
            "{bad} points have a NaN or infinite coordinate (the first is point {index}: {:?})",
            sweep.points[index]
        ));
    }
    if let Some(intensity) = &sweep.intensity
        && let Some(index) = intensity.iter().position(|v| !v.is_finite())
    {
        return Err(format!("point {index} has a NaN or infinite intensity"));
    }
    Ok(sweep)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kitti_bytes(points: &[[f32; 4]]) -> Vec<u8> {
        points.iter().flatten().flat_map(|v| v.to_le_bytes()).collect()
    }

    #[test]
    fn kitti_bin_points_and_reflectance() {
        let sweep = parse_kitti_bin(&kitti_bytes(&[[1.0, 2.0, 3.0, 0.5], [-4.0, 5.5, -0.25, 0.0]])).unwrap();
        assert_eq!(sweep.points, vec![[1.0, 2.0, 3.0], [-4.0, 5.5, -0.25]]);
        assert_eq!(sweep.intensity, Some(vec![0.5, 0.0]));
    }

    #[test]
    fn kitti_bin_cut_short_is_an_error() {
        let mut bytes = kitti_bytes(&[[1.0, 2.0, 3.0, 0.5]; 3]);
        bytes.truncate(40);
        assert!(parse_kitti_bin(&bytes).unwrap_err().contains("cut short"));
    }

    const ASCII: &str = "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n1 2 3 10\n-1.5 0 2.25 20\n";

    #[test]
    fn pcd_ascii_with_intensity() {
        let sweep = parse_pcd(ASCII.as_bytes()).unwrap();
        assert_eq!(sweep.points, vec![[1.0, 2.0, 3.0], [-1.5, 0.0, 2.25]]);
        assert_eq!(sweep.intensity, Some(vec![10.0, 20.0]));
    }

    #[test]
    fn pcd_ascii_cut_short_is_an_error() {
        let cut = &ASCII[..ASCII.len() - 15];
        assert!(parse_pcd(cut.as_bytes()).unwrap_err().contains("cut short"), "{:?}", parse_pcd(cut.as_bytes()));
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
        let sweep = parse_pcd(&binary_pcd(&[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], 2)).unwrap();
        assert_eq!(sweep.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!(sweep.intensity, None);
        assert!(parse_pcd(&binary_pcd(&[[1.0, 2.0, 3.0]], 2)).unwrap_err().contains("cut short"));
    }

    #[test]
    fn non_finite_and_empty_sweeps_are_refused() {
        let nan = Sweep { points: vec![[0.0, 0.0, 0.0], [f32::NAN, 1.0, 1.0]], intensity: None };
        assert!(check(nan).unwrap_err().contains("1 points have a NaN or infinite coordinate (the first is point 1"));
        let inf = Sweep { points: vec![[f32::INFINITY, 0.0, 0.0]], intensity: None };
        assert!(check(inf).is_err());
        assert_eq!(check(Sweep { points: vec![], intensity: None }).unwrap_err(), "the sweep has no points");
    }
}
