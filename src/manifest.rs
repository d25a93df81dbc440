//! Manifest reading: CSV with a header, or JSON Lines, streamed row by row and validated into
//! [`IngestRow`]s or rejection reasons with their line numbers. Pure parsing, no database.
//!
//! Columns (DESIGN.md): `trip_id, sensor, time, lat, lon` required; `alt_m, heading_deg, path,
//! kind` optional. Empty values (CSV) and `null` (JSON) mean absent.

use std::borrow::Cow;
use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

use crate::catalogue::IngestRow;
use crate::frame::FrameKind;
use crate::timescale::{TimeBase, UtcNanos};

pub const REQUIRED_COLUMNS: [&str; 5] = ["trip_id", "sensor", "time", "lat", "lon"];
pub const OPTIONAL_COLUMNS: [&str; 4] = ["alt_m", "heading_deg", "path", "kind"];

/// Errors that stop reading a whole file.
#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    #[error("cannot read {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: the header has no '{column}' column (required: {})", REQUIRED_COLUMNS.join(", "))]
    MissingColumn { path: PathBuf, column: &'static str },
    #[error("{path}: cannot read the CSV header: {source}")]
    Header { path: PathBuf, source: csv::Error },
}

/// Manifest formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Csv,
    JsonLines,
}

impl Format {
    /// From the extension (`.csv`; `.jsonl`, `.ndjson`, `.json`), else by the first
    /// non-blank byte (`{` means JSON Lines).
    pub fn detect(path: &Path) -> Result<Format, std::io::Error> {
        let name = path.to_string_lossy().to_ascii_lowercase();
        if name.ends_with(".csv") {
            return Ok(Format::Csv);
        }
        if [".jsonl", ".ndjson", ".json"].iter().any(|ext| name.ends_with(ext)) {
            return Ok(Format::JsonLines);
        }
        let mut reader = BufReader::new(File::open(path)?);
        let first = reader.fill_buf()?.iter().copied().find(|b| !b.is_ascii_whitespace());
        Ok(if first == Some(b'{') { Format::JsonLines } else { Format::Csv })
    }
}

/// One manifest row's fields, as text, before validation.
#[derive(Debug, Default)]
struct RawRow<'a> {
    fields: [Option<Cow<'a, str>>; 9],
}

const COLUMNS: [&str; 9] = ["trip_id", "sensor", "time", "lat", "lon", "alt_m", "heading_deg", "path", "kind"];

fn column_index(name: &str) -> Option<usize> {
    COLUMNS.iter().position(|c| *c == name)
}

/// Validation context for one file.
#[derive(Debug, Clone)]
pub struct RowRules {
    pub time_base: TimeBase,
    /// Relative `path` values are resolved against this folder (the manifest's).
    pub base_dir: PathBuf,
}

impl RawRow<'_> {
    fn get(&self, column: usize) -> Option<&str> {
        self.fields[column].as_deref().map(str::trim).filter(|s| !s.is_empty())
    }

    fn validate(&self, line: u64, rules: &RowRules) -> Result<IngestRow, String> {
        let required = |i: usize| self.get(i).ok_or_else(|| format!("missing required column '{}'", COLUMNS[i]));
        let trip_id = required(0)?.to_string();
        let sensor = required(1)?.to_string();
        let time = UtcNanos::parse(required(2)?, rules.time_base).map_err(|e| e.to_string())?;
        let lat = parse_number(required(3)?, "lat")?;
        let lon = parse_number(required(4)?, "lon")?;
        if !(-90.0..=90.0).contains(&lat) {
            return Err(format!("lat {lat} is out of range [-90, 90]"));
        }
        if !(-180.0..=180.0).contains(&lon) {
            return Err(format!("lon {lon} is out of range [-180, 180]"));
        }
        let alt_m = self.get(5).map(|v| parse_number(v, "alt_m")).transpose()?;
        // Headings are stored in [0, 360): -10 and 350 are the same direction.
        let heading_deg =
            self.get(6).map(|v| parse_number(v, "heading_deg").map(|h| h.rem_euclid(360.0))).transpose()?;
        let path = self.get(7).map(|p| resolve_path(p, &rules.base_dir));
        let kind = match self.get(8) {
            Some(kind) => kind.to_ascii_lowercase().parse::<FrameKind>()?,
            None => path.as_deref().map_or(FrameKind::Other, FrameKind::infer_from_path),
        };
        Ok(IngestRow { line, trip_id, sensor, time, lat, lon, alt_m, heading_deg, path, kind })
    }
}

fn parse_number(text: &str, column: &str) -> Result<f64, String> {
    let value: f64 = text.parse().map_err(|_| format!("{column} '{text}' is not a number"))?;
    if value.is_nan() {
        return Err(format!("{column} is NaN"));
    }
    if !value.is_finite() {
        return Err(format!("{column} is infinite"));
    }
    Ok(value)
}

/// Joins a relative path to the manifest's folder; `.` components are dropped.
fn resolve_path(path: &str, base_dir: &Path) -> String {
    let path = Path::new(path);
    let joined = if path.is_absolute() { path.to_path_buf() } else { base_dir.join(path) };
    joined.components().collect::<PathBuf>().to_string_lossy().into_owned()
}

/// A row read from a manifest: valid, or rejected with a reason.
pub type RowResult = Result<IngestRow, (u64, String)>;

/// Streams a manifest's rows. Memory use does not grow with the file.
pub struct ManifestReader {
    inner: Inner,
    rules: RowRules,
    /// Header columns that are not part of the format (ignored, reported once).
    pub unknown_columns: Vec<String>,
}

enum Inner {
    Csv { reader: csv::Reader<BufReader<File>>, columns: Vec<Option<usize>>, width: usize, record: csv::StringRecord },
    Json { reader: BufReader<File>, line: u64, buffer: String, position: u64 },
}

impl ManifestReader {
    pub fn open(path: &Path, time_base: TimeBase) -> Result<ManifestReader, ManifestError> {
        let io = |source| ManifestError::Io { path: path.to_path_buf(), source };
        let format = Format::detect(path).map_err(io)?;
        let absolute = std::path::absolute(path).map_err(io)?;
        let base_dir = absolute.parent().map(Path::to_path_buf).unwrap_or_default();
        let rules = RowRules { time_base, base_dir };
        let file = BufReader::with_capacity(1 << 20, File::open(path).map_err(io)?);
        let mut unknown_columns = Vec::new();
        let inner = match format {
            Format::Csv => {
                let mut reader = csv::ReaderBuilder::new().flexible(true).trim(csv::Trim::All).from_reader(file);
                let header =
                    reader.headers().map_err(|source| ManifestError::Header { path: path.to_path_buf(), source })?;
                let names: Vec<String> =
                    header.iter().map(|h| h.trim().trim_start_matches('\u{feff}').to_ascii_lowercase()).collect();
                for column in REQUIRED_COLUMNS {
                    if !names.iter().any(|n| n == column) {
                        return Err(ManifestError::MissingColumn { path: path.to_path_buf(), column });
                    }
                }
                let columns: Vec<Option<usize>> = names.iter().map(|n| column_index(n)).collect();
                unknown_columns =
                    names.iter().zip(&columns).filter(|(_, c)| c.is_none()).map(|(n, _)| n.clone()).collect();
                Inner::Csv { reader, width: names.len(), columns, record: csv::StringRecord::new() }
            }
            Format::JsonLines => Inner::Json { reader: file, line: 0, buffer: String::new(), position: 0 },
        };
        Ok(ManifestReader { inner, rules, unknown_columns })
    }

    /// Bytes consumed so far (for progress).
    pub fn position(&self) -> u64 {
        match &self.inner {
            Inner::Csv { reader, .. } => reader.position().byte(),
            Inner::Json { position, .. } => *position,
        }
    }

    /// The next row, `None` at the end, `Some(Err)` for an I/O error that ends the file.
    pub fn next_row(&mut self) -> Option<Result<RowResult, std::io::Error>> {
        match &mut self.inner {
            Inner::Csv { reader, columns, width, record } => match reader.read_record(record) {
                Ok(false) => None,
                Ok(true) => {
                    let line = record.position().map_or(0, |p| p.line());
                    if record.len() != *width {
                        return Some(Ok(Err((
                            line,
                            format!("row has {} fields but the header has {}", record.len(), width),
                        ))));
                    }
                    let mut raw = RawRow::default();
                    for (value, column) in record.iter().zip(columns.iter()) {
                        if let Some(column) = column {
                            raw.fields[*column] = Some(Cow::Borrowed(value));
                        }
                    }
                    Some(Ok(raw.validate(line, &self.rules).map_err(|reason| (line, reason))))
                }
                Err(error) => match error.kind() {
                    csv::ErrorKind::Io(_) => Some(Err(std::io::Error::other(error.to_string()))),
                    _ => {
                        let line = error.position().map_or(0, |p| p.line());
                        Some(Ok(Err((line, format!("unreadable CSV row: {error}")))))
                    }
                },
            },
            Inner::Json { reader, line, buffer, position } => loop {
                buffer.clear();
                match reader.read_line(buffer) {
                    Ok(0) => return None,
                    Ok(n) => {
                        *line += 1;
                        *position += n as u64;
                        if buffer.trim().is_empty() {
                            continue;
                        }
                        return Some(Ok(json_row(buffer, *line, &self.rules)));
                    }
                    Err(error) if error.kind() == std::io::ErrorKind::InvalidData => {
                        *line += 1;
                        // Skip the rest of the undecodable line.
                        let mut bytes = Vec::new();
                        if let Err(e) = reader.read_until(b'\n', &mut bytes) {
                            return Some(Err(e));
                        }
                        *position += bytes.len() as u64;
                        return Some(Ok(Err((*line, "line is not valid UTF-8".into()))));
                    }
                    Err(error) => return Some(Err(error)),
                }
            },
        }
    }
}

fn json_row(text: &str, line: u64, rules: &RowRules) -> RowResult {
    let object: serde_json::Map<String, serde_json::Value> =
        serde_json::from_str(text).map_err(|e| (line, format!("not a JSON object: {e}")))?;
    let mut raw = RawRow::default();
    for (key, value) in &object {
        let Some(column) = column_index(key) else { continue };
        raw.fields[column] = match value {
            serde_json::Value::Null => None,
            serde_json::Value::String(s) => Some(Cow::Borrowed(s.as_str())),
            // With serde_json's arbitrary_precision this is the number's exact text.
            serde_json::Value::Number(n) => Some(Cow::Owned(n.to_string())),
            _ => return Err((line, format!("'{key}' must be a string or a number"))),
        };
    }
    raw.validate(line, rules).map_err(|reason| (line, reason))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rules() -> RowRules {
        RowRules { time_base: TimeBase::Unix, base_dir: PathBuf::from("/data/manifests") }
    }

    fn row(values: [&str; 9]) -> Result<IngestRow, String> {
        let mut raw = RawRow::default();
        for (i, v) in values.iter().enumerate() {
            raw.fields[i] = Some(Cow::Borrowed(v));
        }
        raw.validate(7, &rules())
    }

    const GOOD: [&str; 9] = ["t1", "cam", "2017-03-04T12:00:00Z", "40.44", "-79.99", "250.5", "-10", "img/1.jpg", ""];

    #[test]
    fn a_good_row() {
        let row = row(GOOD).unwrap();
        assert_eq!(row.line, 7);
        assert_eq!(row.heading_deg, Some(350.0));
        assert_eq!(row.path.as_deref(), Some("/data/manifests/img/1.jpg"));
        assert_eq!(row.kind, FrameKind::Image);
        assert_eq!(row.alt_m, Some(250.5));
    }

    #[test]
    fn each_rejection_reason() {
        let with = |i: usize, v: &'static str| {
            let mut values = GOOD;
            values[i] = v;
            row(values).unwrap_err()
        };
        assert_eq!(with(0, ""), "missing required column 'trip_id'");
        assert_eq!(with(3, " "), "missing required column 'lat'");
        assert!(with(2, "noon").starts_with("unparsable time 'noon'"));
        assert!(with(2, "2017-03-04T12:00:00").contains("has no UTC offset"));
        assert_eq!(with(3, "NaN"), "lat is NaN");
        assert_eq!(with(4, "inf"), "lon is infinite");
        assert_eq!(with(3, "91"), "lat 91 is out of range [-90, 90]");
        assert_eq!(with(4, "-180.5"), "lon -180.5 is out of range [-180, 180]");
        assert_eq!(with(3, "north"), "lat 'north' is not a number");
        assert_eq!(with(8, "radar"), "unknown kind 'radar' (expected image, lidar or other)");
    }

    #[test]
    fn optional_columns_and_paths() {
        let mut values = GOOD;
        values[5] = "";
        values[6] = "";
        values[7] = "/abs/./x.pcd";
        values[8] = "LiDAR";
        let row = row(values).unwrap();
        assert_eq!((row.alt_m, row.heading_deg), (None, None));
        assert_eq!(row.path.as_deref(), Some("/abs/x.pcd"));
        assert_eq!(row.kind, FrameKind::Lidar);
    }

    #[test]
    fn json_rows_keep_exact_numbers() {
        let text = r#"{"trip_id":"t","sensor":"s","time":1487000000.123456789,"lat":40.1,"lon":-79.9,"extra":[1]}"#;
        let row = json_row(text, 3, &rules()).unwrap();
        assert_eq!(row.time, UtcNanos(1_487_000_000_123_456_789));
        assert_eq!(row.kind, FrameKind::Other);
        let bad = json_row(r#"{"trip_id":"t","sensor":"s","time":true,"lat":1,"lon":1}"#, 4, &rules());
        assert_eq!(bad.unwrap_err(), (4, "'time' must be a string or a number".to_string()));
        assert!(json_row("[1,2]", 5, &rules()).unwrap_err().1.starts_with("not a JSON object"));
    }
}
