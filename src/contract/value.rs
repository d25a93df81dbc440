//! One SQL value of a stage row, as the stages produce it and both catalogue backends bind it.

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
