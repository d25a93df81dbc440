//! Reading numpy `.npy` arrays and `.npz` archives (as written by `np.save`/`np.savez`,
//! compressed or not): plain numeric arrays and structured (record) arrays, little or big
//! endian, C order. Enough for dataset indexes; pure parsing, no Python needed.

use std::collections::BTreeMap;
use std::path::Path;

/// An array read whole whose layout is not the one asked for (a field, a dtype, a shape).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ArrayError {
    #[error("expected a structured array with field '{0}', found a plain array")]
    NotStructured(String),
    #[error("no field '{name}' (fields: {})", fields.join(", "))]
    NoField { name: String, fields: Vec<String> },
    #[error("field '{name}' has dtype {descr}, expected {expected}")]
    WrongDtype { name: String, descr: String, expected: &'static str },
    #[error("expected a plain numeric array")]
    NotNumeric,
    #[error("expected a {expected} array, shape is {shape:?}")]
    WrongShape { shape: Vec<usize>, expected: &'static str },
}

#[derive(Debug, thiserror::Error)]
pub enum NpzError {
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
    /// The archive has no array of that name (an optional array, such as a sweep's
    /// intensity, may be missing).
    #[error("{path}: no array '{key}' in the archive (it has: {})", present.join(", "))]
    Missing { path: String, key: String, present: Vec<String> },
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    /// An array that expands past the limit given (`limits.max_decompressed_bytes` for a
    /// sweep), refused while it is read.
    #[error("{path}: cannot read {source}")]
    OverLimit { path: String, source: crate::limits::CappedReadError },
}

/// One scalar type of numpy's `descr`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scalar {
    Float {
        bytes: usize,
        little: bool,
    },
    Int {
        bytes: usize,
        little: bool,
        signed: bool,
    },
    Bool,
    /// `U<n>`: n UTF-32 code units.
    Unicode {
        chars: usize,
        little: bool,
    },
    /// `S<n>`: n bytes.
    Bytes {
        len: usize,
    },
}

impl Scalar {
    fn parse(text: &str) -> Option<Scalar> {
        if matches!(text, "?" | "|b1" | "b1") {
            return Some(Scalar::Bool);
        }
        let (little, rest) = match text.as_bytes().first()? {
            b'<' | b'=' => (true, &text[1..]),
            b'|' => (true, &text[1..]),
            b'>' => (false, &text[1..]),
            _ => (true, text),
        };
        let kind = rest.chars().next()?;
        let size: usize = rest[kind.len_utf8()..].parse().ok()?;
        Some(match kind {
            'f' if matches!(size, 4 | 8) => Scalar::Float { bytes: size, little },
            'i' if matches!(size, 1 | 2 | 4 | 8) => Scalar::Int { bytes: size, little, signed: true },
            'u' if matches!(size, 1 | 2 | 4 | 8) => Scalar::Int { bytes: size, little, signed: false },
            'U' => Scalar::Unicode { chars: size, little },
            'S' | 'a' => Scalar::Bytes { len: size },
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::Float { bytes, .. } | Scalar::Int { bytes, .. } => bytes,
            Scalar::Bool => 1,
            Scalar::Unicode { chars, .. } => chars * 4,
            Scalar::Bytes { len } => len,
        }
    }

    fn is_numeric(self) -> bool {
        matches!(self, Scalar::Float { .. } | Scalar::Int { .. } | Scalar::Bool)
    }

    fn read_f64(self, bytes: &[u8]) -> f64 {
        fn array<const N: usize>(bytes: &[u8]) -> [u8; N] {
            bytes[..N].try_into().expect("sized by the dtype")
        }
        match self {
            Scalar::Float { bytes: 8, little: true } => f64::from_le_bytes(array(bytes)),
            Scalar::Float { bytes: 8, little: false } => f64::from_be_bytes(array(bytes)),
            Scalar::Float { little: true, .. } => f64::from(f32::from_le_bytes(array(bytes))),
            Scalar::Float { little: false, .. } => f64::from(f32::from_be_bytes(array(bytes))),
            Scalar::Int { bytes: size, little, signed } => {
                let mut raw = [0_u8; 8];
                if little {
                    raw[..size].copy_from_slice(&bytes[..size]);
                } else {
                    for i in 0..size {
                        raw[i] = bytes[size - 1 - i];
                    }
                }
                if signed && raw[size - 1] & 0x80 != 0 {
                    raw[size..].fill(0xff);
                }
                if signed { i64::from_le_bytes(raw) as f64 } else { u64::from_le_bytes(raw) as f64 }
            }
            Scalar::Bool => f64::from(u8::from(bytes[0] != 0)),
            Scalar::Unicode { .. } | Scalar::Bytes { .. } => f64::NAN,
        }
    }
}

/// A field of a structured dtype.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Field {
    pub name: String,
    pub scalar: Scalar,
    /// Elements per record (a sub-array like `('cp', '<f8', (3,))` has 3).
    pub count: usize,
    pub offset: usize,
    /// numpy's text for the type, for messages (`<f8`, `<U22`).
    pub descr: String,
}

/// An array read from a `.npy` file.
#[derive(Debug, Clone)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    /// `None` for a plain array, the fields for a structured one.
    pub fields: Option<Vec<Field>>,
    /// For plain arrays, the element type.
    pub scalar: Option<Scalar>,
    record_size: usize,
    data: Vec<u8>,
}

impl NpyArray {
    /// Parses the bytes of a `.npy` file; `name` is used in messages.
    pub fn parse(bytes: &[u8], name: &str) -> Result<NpyArray, NpzError> {
        let invalid = |message: String| NpzError::Invalid { path: name.to_string(), message };
        if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
            return Err(invalid("not a .npy array (no \\x93NUMPY magic)".into()));
        }
        let (header_len, header_start) = match bytes[6] {
            1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10),
            2 | 3 if bytes.len() >= 12 => (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12),
            version => return Err(invalid(format!("unsupported .npy version {version}"))),
        };
        let header = bytes
            .get(header_start..header_start + header_len)
            .ok_or_else(|| invalid("truncated .npy header".into()))?;
        let header = std::str::from_utf8(header).map_err(|_| invalid("the .npy header is not text".into()))?;
        let literal = Literal::parse(header).ok_or_else(|| invalid(format!("unreadable .npy header {header:?}")))?;
        let entry = |key: &str| literal.get(key).ok_or_else(|| invalid(format!("the .npy header lacks '{key}'")));
        if entry("fortran_order")? != &Literal::Bool(false) {
            return Err(invalid("Fortran-ordered arrays are not supported".into()));
        }
        let shape: Vec<usize> = match entry("shape")? {
            Literal::Seq(items) => items.iter().map(Literal::as_usize).collect::<Option<_>>(),
            _ => None,
        }
        .ok_or_else(|| invalid("bad 'shape' in the .npy header".into()))?;
        let (fields, scalar, record_size) = match entry("descr")? {
            Literal::Str(text) => {
                let scalar = Scalar::parse(text).ok_or_else(|| invalid(format!("unsupported dtype '{text}'")))?;
                (None, Some(scalar), scalar.size())
            }
            Literal::Seq(items) => {
                let mut fields = Vec::new();
                let mut offset = 0;
                for item in items {
                    let Literal::Seq(parts) = item else { return Err(invalid("bad structured dtype".into())) };
                    let (Some(Literal::Str(name)), Some(Literal::Str(descr))) = (parts.first(), parts.get(1)) else {
                        return Err(invalid("bad structured dtype".into()));
                    };
                    let scalar = Scalar::parse(descr)
                        .ok_or_else(|| invalid(format!("field '{name}' has an unsupported dtype '{descr}'")))?;
                    let count = match parts.get(2) {
                        Some(Literal::Seq(dims)) => dims
                            .iter()
                            .try_fold(1_usize, |n, d| n.checked_mul(d.as_usize()?))
                            .ok_or_else(|| invalid(format!("field '{name}' has an impossible shape")))?,
                        _ => 1,
                    };
                    fields.push(Field { name: name.clone(), scalar, count, offset, descr: descr.clone() });
                    offset = scalar
                        .size()
                        .checked_mul(count)
                        .and_then(|bytes| offset.checked_add(bytes))
                        .ok_or_else(|| invalid("the record size overflows".into()))?;
                }
                (Some(fields), None, offset)
            }
            _ => return Err(invalid("bad 'descr' in the .npy header".into())),
        };
        // A header's shape is not trusted: a product past the address space is refused, not
        // wrapped (in a release build it would wrap to a small, wrong size).
        let elements = shape
            .iter()
            .try_fold(1_usize, |n, &d| n.checked_mul(d))
            .ok_or_else(|| invalid(format!("the shape {shape:?} holds more elements than can exist")))?;
        let data_start = header_start.saturating_add(header_len);
        let expected = elements
            .checked_mul(record_size)
            .ok_or_else(|| invalid(format!("the shape {shape:?} of {record_size}-byte records overflows")))?;
        let data = &bytes[data_start.min(bytes.len())..];
        if data.len() < expected {
            return Err(invalid(format!(
                "truncated: the header promises {elements} elements of {record_size} bytes ({expected} bytes), the file has {}",
                data.len()
            )));
        }
        Ok(NpyArray { shape, fields, scalar, record_size, data: data[..expected].to_vec() })
    }

    /// Number of records (first dimension).
    pub fn len(&self) -> usize {
        self.shape.first().copied().unwrap_or(1)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn field(&self, name: &str) -> Option<&Field> {
        self.fields.as_ref()?.iter().find(|f| f.name == name)
    }

    fn require(&self, name: &str) -> Result<&Field, ArrayError> {
        match &self.fields {
            None => Err(ArrayError::NotStructured(name.to_string())),
            Some(fields) => fields.iter().find(|f| f.name == name).ok_or_else(|| ArrayError::NoField {
                name: name.to_string(),
                fields: fields.iter().map(|f| f.name.clone()).collect(),
            }),
        }
    }

    fn wrong_dtype(field: &Field, name: &str, expected: &'static str) -> ArrayError {
        ArrayError::WrongDtype { name: name.to_string(), descr: field.descr.clone(), expected }
    }

    /// A numeric field (its first element for sub-arrays) as f64 per record.
    pub fn numbers(&self, name: &str) -> Result<Vec<f64>, ArrayError> {
        let field = self.require(name)?;
        if !field.scalar.is_numeric() {
            return Err(Self::wrong_dtype(field, name, "a number"));
        }
        Ok(self.records().map(|record| field.scalar.read_f64(&record[field.offset..])).collect())
    }

    /// A text field (`U` or `S`) per record, trailing spaces and NULs removed.
    pub fn strings(&self, name: &str) -> Result<Vec<String>, ArrayError> {
        let field = self.require(name)?;
        let read = |bytes: &[u8]| -> String {
            match field.scalar {
                Scalar::Unicode { chars, little } => (0..chars)
                    .map(|i| {
                        let unit: [u8; 4] = bytes[i * 4..i * 4 + 4].try_into().expect("4 bytes");
                        if little { u32::from_le_bytes(unit) } else { u32::from_be_bytes(unit) }
                    })
                    .take_while(|&c| c != 0)
                    .map(|c| char::from_u32(c).unwrap_or(char::REPLACEMENT_CHARACTER))
                    .collect(),
                Scalar::Bytes { len } => {
                    let raw = &bytes[..len];
                    let end = raw.iter().position(|&b| b == 0).unwrap_or(len);
                    String::from_utf8_lossy(&raw[..end]).into_owned()
                }
                _ => String::new(),
            }
        };
        match field.scalar {
            Scalar::Unicode { .. } | Scalar::Bytes { .. } => {
                Ok(self.records().map(|record| read(&record[field.offset..]).trim_end().to_string()).collect())
            }
            _ => Err(Self::wrong_dtype(field, name, "text")),
        }
    }

    /// A plain 2-D numeric array as rows of f64.
    pub fn rows(&self) -> Result<Vec<Vec<f64>>, ArrayError> {
        let scalar = self.scalar.filter(|s| s.is_numeric()).ok_or(ArrayError::NotNumeric)?;
        let columns = match self.shape.as_slice() {
            [_, columns] => *columns,
            [_] => 1,
            shape => return Err(ArrayError::WrongShape { shape: shape.to_vec(), expected: "2-D" }),
        };
        let size = scalar.size();
        Ok(self
            .data
            .chunks_exact(size * columns)
            .map(|row| row.chunks_exact(size).map(|v| scalar.read_f64(v)).collect())
            .collect())
    }

    /// A plain numeric array (1-D or 2-D) as one flat `f32` vector and its column count.
    pub fn flat_f32(&self) -> Result<(Vec<f32>, usize), ArrayError> {
        let scalar = self.scalar.filter(|s| s.is_numeric()).ok_or(ArrayError::NotNumeric)?;
        let columns = match self.shape.as_slice() {
            [_, columns] => *columns,
            [_] => 1,
            shape => return Err(ArrayError::WrongShape { shape: shape.to_vec(), expected: "1-D or 2-D" }),
        };
        let size = scalar.size();
        Ok((self.data.chunks_exact(size).map(|v| scalar.read_f64(v) as f32).collect(), columns))
    }

    fn records(&self) -> impl Iterator<Item = &[u8]> {
        self.data.chunks_exact(self.record_size.max(1))
    }
}

/// The most an index array of a dataset folder may expand to (a Pit30M log's camera index
/// is tens of MB).
pub const MAX_INDEX_BYTES: u64 = 4 << 30;

/// Reads one array (`key`, without `.npy`) from an `.npz` archive.
pub fn read_npz_array(path: &Path, key: &str) -> Result<NpyArray, NpzError> {
    let name = path.display().to_string();
    let file = std::fs::File::open(path).map_err(|source| NpzError::Io { path: name.clone(), source })?;
    read_npz_array_from(file, &name, key, MAX_INDEX_BYTES)
}

/// Reads one array from an `.npz` archive held by `reader` (a file, or bytes in memory),
/// refusing one that expands past `max_bytes` (the zip's own sizes are not trusted);
/// `name` is used in messages.
pub fn read_npz_array_from(
    reader: impl std::io::Read + std::io::Seek,
    name: &str,
    key: &str,
    max_bytes: u64,
) -> Result<NpyArray, NpzError> {
    let name = name.to_string();
    let invalid = |message: String| NpzError::Invalid { path: name.clone(), message };
    let mut archive =
        zip::ZipArchive::new(reader).map_err(|e| invalid(format!("not a readable .npz (zip) archive: {e}")))?;
    let entry_name = format!("{key}.npy");
    let keys: Vec<String> =
        archive.file_names().filter_map(Result::ok).map(|n| n.trim_end_matches(".npy").to_string()).collect();
    if !keys.iter().any(|k| k == key) {
        return Err(NpzError::Missing { path: name, key: key.to_string(), present: keys });
    }
    let mut entry = archive.by_name(&entry_name).map_err(|e| invalid(format!("cannot open '{entry_name}': {e}")))?;
    let bytes =
        crate::limits::read_to_end_capped(&mut entry, max_bytes, &format!("'{entry_name}'")).map_err(|e| match e {
            crate::limits::CappedReadError::OverLimit { .. } => NpzError::OverLimit { path: name.clone(), source: e },
            e => invalid(format!("cannot read {e}")),
        })?;
    NpyArray::parse(&bytes, &format!("{name}:{key}"))
}

/// The Python literals that appear in .npy headers.
#[derive(Debug, Clone, PartialEq)]
enum Literal {
    Str(String),
    Int(i64),
    Bool(bool),
    Seq(Vec<Literal>),
    Dict(BTreeMap<String, Literal>),
}

impl Literal {
    fn parse(text: &str) -> Option<Literal> {
        let mut parser = LiteralParser { bytes: text.as_bytes(), at: 0 };
        let value = parser.value()?;
        parser.skip_space();
        (parser.at == parser.bytes.len()).then_some(value)
    }

    fn get(&self, key: &str) -> Option<&Literal> {
        match self {
            Literal::Dict(map) => map.get(key),
            _ => None,
        }
    }

    fn as_usize(&self) -> Option<usize> {
        match self {
            Literal::Int(v) => usize::try_from(*v).ok(),
            _ => None,
        }
    }
}

struct LiteralParser<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl LiteralParser<'_> {
    fn skip_space(&mut self) {
        while self.at < self.bytes.len() && self.bytes[self.at].is_ascii_whitespace() {
            self.at += 1;
        }
    }

    fn peek(&mut self) -> Option<u8> {
        self.skip_space();
        self.bytes.get(self.at).copied()
    }

    fn value(&mut self) -> Option<Literal> {
        match self.peek()? {
            b'{' => {
                self.at += 1;
                let mut map = BTreeMap::new();
                loop {
                    if self.peek()? == b'}' {
                        self.at += 1;
                        return Some(Literal::Dict(map));
                    }
                    let Literal::Str(key) = self.value()? else { return None };
                    if self.peek()? != b':' {
                        return None;
                    }
                    self.at += 1;
                    map.insert(key, self.value()?);
                    if self.peek()? == b',' {
                        self.at += 1;
                    }
                }
            }
            open @ (b'[' | b'(') => {
                let close = if open == b'[' { b']' } else { b')' };
                self.at += 1;
                let mut items = Vec::new();
                loop {
                    if self.peek()? == close {
                        self.at += 1;
                        return Some(Literal::Seq(items));
                    }
                    items.push(self.value()?);
                    if self.peek()? == b',' {
                        self.at += 1;
                    }
                }
            }
            quote @ (b'\'' | b'"') => {
                self.at += 1;
                let start = self.at;
                while *self.bytes.get(self.at)? != quote {
                    self.at += 1;
                }
                let text = std::str::from_utf8(&self.bytes[start..self.at]).ok()?.to_string();
                self.at += 1;
                Some(Literal::Str(text))
            }
            _ => {
                let start = self.at;
                while self.at < self.bytes.len()
                    && (self.bytes[self.at].is_ascii_alphanumeric() || self.bytes[self.at] == b'-')
                {
                    self.at += 1;
                }
                match std::str::from_utf8(&self.bytes[start..self.at]).ok()? {
                    "True" => Some(Literal::Bool(true)),
                    "False" => Some(Literal::Bool(false)),
                    number => number.parse().ok().map(Literal::Int),
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn npy(header: &str, data: &[u8]) -> Vec<u8> {
        let mut header = header.to_string();
        while !(10 + header.len() + 1).is_multiple_of(64) {
            header.push(' ');
        }
        header.push('\n');
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
        bytes.extend_from_slice(header.as_bytes());
        bytes.extend_from_slice(data);
        bytes
    }

    #[test]
    fn structured_records() {
        let header = "{'descr': [('rel_path', '<U3'), ('t', '<f8'), ('ok', '?'), ('xyz', '<f4', (3,))], 'fortran_order': False, 'shape': (2,), }";
        let mut data = Vec::new();
        for (path, t, ok) in [("ab ", 1.5_f64, true), ("xyz", -2.0, false)] {
            for c in path.chars() {
                data.extend_from_slice(&(c as u32).to_le_bytes());
            }
            data.extend_from_slice(&t.to_le_bytes());
            data.push(u8::from(ok));
            for v in [1.0_f32, 2.0, 3.0] {
                data.extend_from_slice(&v.to_le_bytes());
            }
        }
        let array = NpyArray::parse(&npy(header, &data), "test").unwrap();
        assert_eq!(array.len(), 2);
        assert_eq!(array.strings("rel_path").unwrap(), ["ab", "xyz"]);
        assert_eq!(array.numbers("t").unwrap(), [1.5, -2.0]);
        assert_eq!(array.numbers("ok").unwrap(), [1.0, 0.0]);
        assert_eq!(array.numbers("xyz").unwrap(), [1.0, 1.0]);
        let text = array.numbers("rel_path").unwrap_err();
        assert!(matches!(&text, ArrayError::WrongDtype { expected: "a number", .. }), "{text:?}");
        assert!(text.to_string().ends_with("expected a number"), "{text}");
        assert!(matches!(array.strings("t"), Err(ArrayError::WrongDtype { expected: "text", .. })));
        let missing = array.numbers("nope").unwrap_err();
        assert_eq!(missing.to_string(), "no field 'nope' (fields: rel_path, t, ok, xyz)");
        assert!(matches!(array.rows(), Err(ArrayError::NotNumeric)));
    }

    #[test]
    fn plain_2d_and_integers() {
        let data: Vec<u8> = [1_i32, -2, 3, -4].iter().flat_map(|v| v.to_be_bytes()).collect();
        let array =
            NpyArray::parse(&npy("{'descr': '>i4', 'fortran_order': False, 'shape': (2, 2), }", &data), "t").unwrap();
        assert_eq!(array.rows().unwrap(), vec![vec![1.0, -2.0], vec![3.0, -4.0]]);
    }

    #[test]
    fn clear_errors() {
        let header = "{'descr': '<f8', 'fortran_order': False, 'shape': (4,), }";
        let error = NpyArray::parse(&npy(header, &[0; 20]), "t").unwrap_err().to_string();
        assert!(
            error.contains("truncated: the header promises 4 elements of 8 bytes (32 bytes), the file has 20"),
            "{error}"
        );
        assert!(NpyArray::parse(b"PK\x03\x04 not npy", "t").unwrap_err().to_string().contains("magic"));
        let fortran = "{'descr': '<f8', 'fortran_order': True, 'shape': (1,), }";
        assert!(NpyArray::parse(&npy(fortran, &[0; 8]), "t").unwrap_err().to_string().contains("Fortran"));
        let object = "{'descr': '|O', 'fortran_order': False, 'shape': (1,), }";
        assert!(NpyArray::parse(&npy(object, &[0; 8]), "t").unwrap_err().to_string().contains("unsupported dtype"));
    }
}
