//! One SQL value of a stage row, as the stages produce it and both catalogue backends bind it;
//! and a value of a row read back ([`ValueRef`]), as export and the report read it.

use std::sync::Arc;

/// One SQL value of a stage row.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Null,
    Integer(i64),
    Real(f64),
    /// Shared: many rows of a batch often carry the same text (a source summary).
    Text(Arc<str>),
    Blob(Arc<[u8]>),
}

impl From<Option<f64>> for Value {
    fn from(value: Option<f64>) -> Self {
        value.map_or(Value::Null, Value::Real)
    }
}

impl From<Option<bool>> for Value {
    fn from(value: Option<bool>) -> Self {
        value.map_or(Value::Null, |b| Value::Integer(i64::from(b)))
    }
}

/// A value of a row read back from the catalogue, borrowed from the row: what export and the
/// report read, whichever database it came from (text as the database's bytes: SQLite's may
/// not be UTF-8, and the reader says so where it matters).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ValueRef<'a> {
    Null,
    Integer(i64),
    Real(f64),
    Text(&'a [u8]),
    Blob(&'a [u8]),
}

impl ValueRef<'_> {
    /// What it holds, for messages ("expected an integer, found Text").
    pub fn kind(&self) -> &'static str {
        match self {
            ValueRef::Null => "Null",
            ValueRef::Integer(_) => "Integer",
            ValueRef::Real(_) => "Real",
            ValueRef::Text(_) => "Text",
            ValueRef::Blob(_) => "Blob",
        }
    }
}

impl<'a> From<&'a Value> for ValueRef<'a> {
    fn from(value: &'a Value) -> ValueRef<'a> {
        match value {
            Value::Null => ValueRef::Null,
            Value::Integer(v) => ValueRef::Integer(*v),
            Value::Real(v) => ValueRef::Real(*v),
            Value::Text(text) => ValueRef::Text(text.as_bytes()),
            Value::Blob(bytes) => ValueRef::Blob(bytes),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_value_read_back_borrows_what_it_holds() {
        let (text, blob) = (Value::Text("wet".into()), Value::Blob(vec![1_u8, 2].into()));
        assert_eq!(ValueRef::from(&text), ValueRef::Text(b"wet"));
        assert_eq!(ValueRef::from(&blob), ValueRef::Blob(&[1, 2]));
        assert_eq!(ValueRef::from(&Value::Real(0.5)), ValueRef::Real(0.5));
        assert_eq!(ValueRef::from(&Value::Integer(3)), ValueRef::Integer(3));
        let kinds: Vec<&str> = [Value::Null, Value::Integer(1), Value::Real(1.0), text, blob]
            .iter()
            .map(|v| ValueRef::from(v).kind())
            .collect();
        assert_eq!(kinds, ["Null", "Integer", "Real", "Text", "Blob"]);
    }
}
