//! Manifest reading: CSV with a header, or JSON Lines, streamed row by row and validated into
//! [`IngestRow`]s or rejection reasons with their line numbers. Pure parsing, no database.
//!
//! Columns (docs/cli.md, "ingest"): `trip_id, sensor, time, lat, lon` required; `alt_m, heading_deg, path,
//! kind` optional. Empty values (CSV) and `null` (JSON) mean absent.

use std::borrow::Cow;
use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

use serde_json::value::RawValue;

use crate::catalogue::IngestRow;
use crate::contract::FrameKind;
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
    #[error("{path}: the header names column '{column}' twice; which one holds the values? Remove one")]
    DuplicateColumn { path: PathBuf, column: String },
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
        // A NUL or other control character in a name breaks every tool downstream (C
        // strings, logs, CSV exports) and is never meant.
        let name = |i: usize| -> Result<String, String> {
            let value = required(i)?;
            match value.chars().find(|c| c.is_control()) {
                Some(c) => Err(format!("{} contains the control character U+{:04X}", COLUMNS[i], u32::from(c))),
                None => Ok(value.to_string()),
            }
        };
        let trip_id = name(0)?;
        let sensor = name(1)?;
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
        // Headings are stored in [0, 360): -10 and 350 are the same direction. Beyond one turn
        // either way (400, -720) is a wrong value (radians times something, a unit slip), not a
        // direction: refused, as a latitude of 91 is.
        let heading_deg = match self.get(6) {
            Some(v) => {
                let heading = parse_number(v, "heading_deg")?;
                if !(-360.0..=360.0).contains(&heading) {
                    return Err(format!(
                        "heading_deg {heading} is out of range [-360, 360] (degrees, clockwise from north)"
                    ));
                }
                Some(heading.rem_euclid(360.0))
            }
            None => None,
        };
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
    /// JSON Lines: keys outside the format met so far (each reported once, as it is met).
    unknown_keys: std::collections::BTreeSet<String>,
    path: PathBuf,
}

enum Inner {
    Csv {
        reader: csv::Reader<BufReader<File>>,
        columns: Vec<Option<usize>>,
        width: usize,
        record: csv::StringRecord,
        /// Lines before the reader's first (it restarts after an unterminated quote).
        line_offset: u64,
        /// Bytes before the reader's first.
        byte_offset: u64,
    },
    Json {
        reader: BufReader<File>,
        line: u64,
        buffer: Vec<u8>,
        position: u64,
    },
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
                if let Some((_, name)) = names.iter().enumerate().find(|(i, n)| names[..*i].contains(n)) {
                    return Err(ManifestError::DuplicateColumn { path: path.to_path_buf(), column: name.clone() });
                }
                for column in REQUIRED_COLUMNS {
                    if !names.iter().any(|n| n == column) {
                        return Err(ManifestError::MissingColumn { path: path.to_path_buf(), column });
                    }
                }
                let columns: Vec<Option<usize>> = names.iter().map(|n| column_index(n)).collect();
                unknown_columns =
                    names.iter().zip(&columns).filter(|(_, c)| c.is_none()).map(|(n, _)| n.clone()).collect();
                Inner::Csv {
                    reader,
                    width: names.len(),
                    columns,
                    record: csv::StringRecord::new(),
                    line_offset: 0,
                    byte_offset: 0,
                }
            }
            Format::JsonLines => Inner::Json { reader: file, line: 0, buffer: Vec::new(), position: 0 },
        };
        Ok(ManifestReader { inner, rules, unknown_columns, unknown_keys: Default::default(), path: path.to_path_buf() })
    }

    /// Bytes consumed so far (for progress).
    pub fn position(&self) -> u64 {
        match &self.inner {
            Inner::Csv { reader, byte_offset, .. } => byte_offset + reader.position().byte(),
            Inner::Json { position, .. } => *position,
        }
    }

    /// The next row, `None` at the end, `Some(Err)` for an I/O error that ends the file.
    pub fn next_row(&mut self) -> Option<Result<RowResult, std::io::Error>> {
        match &mut self.inner {
            Inner::Csv { reader, columns, width, record, line_offset, byte_offset } => match reader.read_record(record)
            {
                Ok(false) => None,
                Ok(true) => {
                    let line = *line_offset + record.position().map_or(0, |p| p.line());
                    let spans_lines = reader.position().line() > record.position().map_or(0, |p| p.line()) + 1;
                    if spans_lines && record.iter().any(|f| f.contains('\n')) {
                        // A quote opened on this line and never closed where it should: the
                        // reader took the lines after it into one field (no manifest value
                        // holds a line break). Reject this line and read on from the next,
                        // as if the quote had closed at its end.
                        let start = *byte_offset + record.position().map_or(0, |p| p.byte());
                        let last = *line_offset + reader.position().line() - 1;
                        let reason = format!(
                            "a quote opened on line {line} is not closed on it (the reader ran on to line {last}); \
                             the line is rejected and reading goes on at line {}",
                            line + 1
                        );
                        match restart_after_line(&self.path, start) {
                            Ok(Some((restarted, next_byte))) => {
                                *reader = restarted;
                                *line_offset = line;
                                *byte_offset = next_byte;
                            }
                            Ok(None) => {}
                            Err(error) => return Some(Err(error)),
                        }
                        return Some(Ok(Err((line, reason))));
                    }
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
                        let line = *line_offset + error.position().map_or(0, |p| p.line());
                        Some(Ok(Err((line, format!("unreadable CSV row: {error}")))))
                    }
                },
            },
            Inner::Json { reader, line, buffer, position } => loop {
                // One physical line at a time, as bytes: a line that is not UTF-8 is rejected
                // alone, and the line numbers stay those of the file.
                buffer.clear();
                match reader.read_until(b'\n', buffer) {
                    Ok(0) => return None,
                    Ok(n) => {
                        *line += 1;
                        *position += n as u64;
                        let Ok(mut text) = std::str::from_utf8(buffer) else {
                            return Some(Ok(Err((*line, "line is not valid UTF-8".into()))));
                        };
                        if *line == 1 {
                            // A UTF-8 byte-order mark, as some editors write (CSV strips it too).
                            text = text.strip_prefix('\u{feff}').unwrap_or(text);
                        }
                        if text.trim().is_empty() {
                            continue;
                        }
                        let row = json_row(text, *line, &self.rules, &mut |key| {
                            if self.unknown_keys.len() < 100 && self.unknown_keys.insert(key.to_string()) {
                                tracing::warn!(
                                    "{}: line {line}: ignoring key '{key}', not in the manifest format (known: {})",
                                    self.path.display(),
                                    COLUMNS.join(", ")
                                );
                            }
                        });
                        return Some(Ok(row));
                    }
                    Err(error) => return Some(Err(error)),
                }
            },
        }
    }

    /// JSON Lines keys outside the format met so far.
    pub fn unknown_keys(&self) -> impl Iterator<Item = &str> {
        self.unknown_keys.iter().map(String::as_str)
    }
}

/// A CSV reader (no header) over `path` from the line after the one starting at byte
/// `start`, and that line's end offset; `None` at the end of the file.
fn restart_after_line(path: &Path, start: u64) -> std::io::Result<Option<(csv::Reader<BufReader<File>>, u64)>> {
    use std::io::{Seek, SeekFrom};
    let mut file = BufReader::with_capacity(1 << 20, File::open(path)?);
    file.seek(SeekFrom::Start(start))?;
    let mut line = Vec::new();
    let read = file.read_until(b'\n', &mut line)?;
    if read == 0 || !line.ends_with(b"\n") {
        return Ok(None);
    }
    let next = start + read as u64;
    let reader = csv::ReaderBuilder::new().flexible(true).trim(csv::Trim::All).has_headers(false).from_reader(file);
    Ok(Some((reader, next)))
}

/// A JSON object's members in order, duplicates kept (serde_json's map keeps the last), each
/// value as its JSON text: a number's text is exactly as written (read as an `f64`, a Unix time
/// with nanoseconds would lose its last digits).
struct Members<'a>(Vec<(String, &'a RawValue)>);

impl<'de> serde::Deserialize<'de> for Members<'de> {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct Visitor;
        impl<'de> serde::de::Visitor<'de> for Visitor {
            type Value = Members<'de>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> Result<Members<'de>, A::Error> {
                let mut members = Vec::new();
                while let Some(member) = map.next_entry::<String, &'de RawValue>()? {
                    members.push(member);
                }
                Ok(Members(members))
            }
        }
        deserializer.deserialize_map(Visitor)
    }
}

/// A member's value as a field's text: a string's contents, a number's text as written, or
/// `None` for null.
fn field_text(value: &RawValue) -> Result<Option<Cow<'_, str>>, &'static str> {
    let text = value.get();
    Ok(match text.as_bytes().first() {
        Some(b'n') => None,
        // Borrowed where the string has no escapes.
        Some(b'"') => Some(match serde_json::from_str::<&str>(text) {
            Ok(unescaped) => Cow::Borrowed(unescaped),
            Err(_) => Cow::Owned(serde_json::from_str::<String>(text).map_err(|_| "is not a valid string")?),
        }),
        Some(b'-' | b'0'..=b'9') => Some(Cow::Borrowed(text)),
        _ => return Err("must be a string or a number"),
    })
}

/// One JSON Lines row; `unknown` hears each key outside the format.
fn json_row(text: &str, line: u64, rules: &RowRules, unknown: &mut dyn FnMut(&str)) -> RowResult {
    let Members(object) = serde_json::from_str(text).map_err(|e| (line, format!("not a JSON object: {e}")))?;
    let mut raw = RawRow::default();
    for (i, (key, value)) in object.iter().enumerate() {
        if object[..i].iter().any(|(k, _)| k == key) {
            return Err((line, format!("key '{key}' appears twice; which value is meant?")));
        }
        let Some(column) = column_index(key) else {
            unknown(key);
            continue;
        };
        raw.fields[column] = field_text(value).map_err(|reason| (line, format!("'{key}' {reason}")))?;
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
        assert_eq!(with(6, "400"), "heading_deg 400 is out of range [-360, 360] (degrees, clockwise from north)");
        assert_eq!(with(6, "-360.5"), "heading_deg -360.5 is out of range [-360, 360] (degrees, clockwise from north)");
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
        let row = json_row(text, 3, &rules(), &mut |_| {}).unwrap();
        assert_eq!(row.time, UtcNanos(1_487_000_000_123_456_789));
        assert_eq!(row.kind, FrameKind::Other);
        let bad = json_row(r#"{"trip_id":"t","sensor":"s","time":true,"lat":1,"lon":1}"#, 4, &rules(), &mut |_| {});
        assert_eq!(bad.unwrap_err(), (4, "'time' must be a string or a number".to_string()));
        assert!(json_row("[1,2]", 5, &rules(), &mut |_| {}).unwrap_err().1.starts_with("not a JSON object"));
        // Escapes are read; null is absent; a nested value is refused with its key.
        let text =
            r#"{"trip_id":"t\u00e9\"1","sensor":"s","time":"2017-03-04T12:00:00Z","lat":40.1,"lon":-79.9,"kind":null}"#;
        let row = json_row(text, 6, &rules(), &mut |_| {}).unwrap();
        assert_eq!((row.trip_id.as_str(), row.kind), ("t\u{e9}\"1", FrameKind::Other));
        let nested = json_row(r#"{"trip_id":"t","sensor":{"a":1},"time":1,"lat":1,"lon":1}"#, 7, &rules(), &mut |_| {});
        assert_eq!(nested.unwrap_err(), (7, "'sensor' must be a string or a number".to_string()));
    }

    /// Each row's line and trip (or rejection), and the unknown JSON keys.
    type ReadRows = (Vec<(u64, Result<String, String>)>, Vec<String>);

    /// Every row of a manifest file with these bytes: (line, Ok(trip) or Err(reason)).
    fn read_all(name: &str, bytes: &[u8]) -> Result<ReadRows, String> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).unwrap();
        let mut reader = ManifestReader::open(&path, TimeBase::Unix).map_err(|e| e.to_string())?;
        let mut rows = Vec::new();
        while let Some(row) = reader.next_row() {
            rows.push(match row.unwrap() {
                Ok(row) => (row.line, Ok(row.trip_id)),
                Err((line, reason)) => (line, Err(reason)),
            });
        }
        Ok((rows, reader.unknown_keys().map(str::to_string).collect()))
    }

    const JSON_ROW: &str = r#"{"trip_id":"TRIP","sensor":"s","time":1487000000,"lat":40.1,"lon":-79.9}"#;

    #[test]
    fn a_json_line_that_is_not_utf8_is_rejected_alone() {
        let mut bytes = format!("{}\n", JSON_ROW.replace("TRIP", "a")).into_bytes();
        bytes.extend_from_slice(b"{\"trip_id\":\"\xff\xfe\"}\n");
        bytes.extend_from_slice(
            format!("{}\n\n{}\n", JSON_ROW.replace("TRIP", "c"), JSON_ROW.replace("TRIP", "e")).as_bytes(),
        );
        let (rows, _) = read_all("m.jsonl", &bytes).unwrap();
        assert_eq!(
            rows,
            vec![
                (1, Ok("a".to_string())),
                (2, Err("line is not valid UTF-8".to_string())),
                (3, Ok("c".to_string())),
                (5, Ok("e".to_string())),
            ]
        );
    }

    #[test]
    fn a_byte_order_mark_on_json_lines_is_skipped() {
        let bytes = format!("\u{feff}{}\n{}\n", JSON_ROW.replace("TRIP", "a"), JSON_ROW.replace("TRIP", "b"));
        let (rows, _) = read_all("m.jsonl", bytes.as_bytes()).unwrap();
        assert_eq!(rows, vec![(1, Ok("a".to_string())), (2, Ok("b".to_string()))]);
    }

    #[test]
    fn duplicate_and_unknown_json_keys() {
        let twice = JSON_ROW.replace(r#""lat":40.1"#, r#""lat":40.1,"lat":41.0"#);
        let misspelt = JSON_ROW.replace(r#""lat":40.1"#, r#""lat":40.1,"heading":90"#);
        let (rows, unknown) = read_all("m.jsonl", format!("{twice}\n{misspelt}\n").as_bytes()).unwrap();
        assert_eq!(rows[0], (1, Err("key 'lat' appears twice; which value is meant?".to_string())));
        assert_eq!(rows[1], (2, Ok("TRIP".to_string())));
        assert_eq!(unknown, vec!["heading".to_string()]);
    }

    #[test]
    fn a_duplicate_csv_column_refuses_the_file() {
        let refused = read_all("m.csv", b"trip_id,sensor,time,lat,lon,lat\nt,s,1,1,1,2\n").unwrap_err();
        assert!(refused.contains("the header names column 'lat' twice"), "{refused}");
    }

    #[test]
    fn an_unterminated_quote_rejects_its_line_and_keeps_the_rest() {
        let text = "trip_id,sensor,time,lat,lon\na,s,1,1,1\nb,\"s,2,1,1\nc,s,3,1,1\nd,s,4,1,1\n";
        let (rows, _) = read_all("m.csv", text.as_bytes()).unwrap();
        assert_eq!(rows.len(), 4, "{rows:?}");
        assert_eq!(rows[0], (2, Ok("a".to_string())));
        let (line, reason) = (rows[1].0, rows[1].1.clone().unwrap_err());
        assert_eq!(line, 3);
        assert!(
            reason.contains("a quote opened on line 3 is not closed on it (the reader ran on to line 5)"),
            "{reason}"
        );
        assert_eq!(rows[2], (4, Ok("c".to_string())));
        assert_eq!(rows[3], (5, Ok("d".to_string())));
        // Twice in one file, and one on the last line.
        let text = "trip_id,sensor,time,lat,lon\n\"a,s,1,1,1\nb,s,2,1,1\nc,\"s,3,1,1\nd,s,4,1,1\ne,\"s,5,1,1\n";
        let (rows, _) = read_all("m.csv", text.as_bytes()).unwrap();
        let kept: Vec<(u64, bool)> = rows.iter().map(|(line, row)| (*line, row.is_ok())).collect();
        assert_eq!(kept, vec![(2, false), (3, true), (4, false), (5, true), (6, false)], "{rows:?}");
    }

    #[test]
    fn control_characters_in_names_are_rejected() {
        let (rows, _) =
            read_all("m.csv", b"trip_id,sensor,time,lat,lon\nt\0x,s,1,1,1\nt,s\x07,1,1,1\nt,s,1,1,1\n").unwrap();
        assert_eq!(rows[0], (2, Err("trip_id contains the control character U+0000".to_string())));
        assert_eq!(rows[1], (3, Err("sensor contains the control character U+0007".to_string())));
        assert_eq!(rows[2], (4, Ok("t".to_string())));
        let json = JSON_ROW.replace("TRIP", "a\\u0000b");
        let (rows, _) = read_all("m.jsonl", json.as_bytes()).unwrap();
        assert_eq!(rows[0], (1, Err("trip_id contains the control character U+0000".to_string())));
    }
}
