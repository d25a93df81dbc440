//! SQL that reads the same on every backend, written once: a statement in SQLite's
//! placeholders (`?` in order, or `?N`), its parameters as [`Param`]s, and rows back as
//! drivemeta's own [`Value`]s ([`Row`]). Each backend implements [`Sql`] (and its
//! transactions, [`Transaction`]) over its pool; the bookkeeping that is the same everywhere
//! (stage configurations, trips, status counts, models, calibrations, the weather cache) is
//! written over these traits and knows no database.
//!
//! Not for the hot paths: a stage run's claims and writer, ingest and copy have their own SQL
//! per backend (`sqlite`, `postgres`), where every microsecond of a frame counts.

use crate::contract::Value;

use super::dialect::Dialect;

/// One parameter of a statement, typed even when it is NULL: PostgreSQL plans a parameter by
/// the type it is sent with, so a NULL must say what it stands for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Param<'a> {
    Integer(Option<i64>),
    Real(Option<f64>),
    Text(Option<&'a str>),
}

impl From<i64> for Param<'_> {
    fn from(value: i64) -> Self {
        Param::Integer(Some(value))
    }
}

impl From<Option<i64>> for Param<'_> {
    fn from(value: Option<i64>) -> Self {
        Param::Integer(value)
    }
}

impl From<u32> for Param<'_> {
    fn from(value: u32) -> Self {
        Param::Integer(Some(value.into()))
    }
}

impl From<f64> for Param<'_> {
    fn from(value: f64) -> Self {
        Param::Real(Some(value))
    }
}

impl From<Option<f64>> for Param<'_> {
    fn from(value: Option<f64>) -> Self {
        Param::Real(value)
    }
}

impl<'a> From<&'a str> for Param<'a> {
    fn from(value: &'a str) -> Self {
        Param::Text(Some(value))
    }
}

impl<'a> From<&'a String> for Param<'a> {
    fn from(value: &'a String) -> Self {
        Param::Text(Some(value))
    }
}

impl<'a> From<Option<&'a str>> for Param<'a> {
    fn from(value: Option<&'a str>) -> Self {
        Param::Text(value)
    }
}

/// `[Param; N]` from values of the types [`Param`] converts from.
macro_rules! params {
    ($($value:expr),* $(,)?) => {
        [$($crate::catalogue::sql::Param::from($value)),*]
    };
}
pub(crate) use params;

/// Binds `params` to `query`, in order, on any sqlx database.
pub(super) fn bind_params<'q, DB: sqlx::Database>(
    mut query: sqlx::query::Query<'q, DB, DB::Arguments>,
    params: &[Param<'q>],
) -> sqlx::query::Query<'q, DB, DB::Arguments>
where
    Option<i64>: sqlx::Encode<'q, DB> + sqlx::Type<DB>,
    Option<f64>: sqlx::Encode<'q, DB> + sqlx::Type<DB>,
    Option<&'q str>: sqlx::Encode<'q, DB> + sqlx::Type<DB>,
{
    for param in params {
        query = match *param {
            Param::Integer(value) => query.bind(value),
            Param::Real(value) => query.bind(value),
            Param::Text(value) => query.bind(value),
        };
    }
    query
}

/// A row read back: its cells as drivemeta's values (PostgreSQL's booleans as 0 and 1, as
/// SQLite stores them).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Row(pub(super) Vec<Value>);

/// The error of a cell that is not what the code reading it expects.
fn wrong_cell(index: usize, expected: &str, found: &Value) -> sqlx::Error {
    sqlx::Error::ColumnDecode {
        index: index.to_string(),
        source: format!("expected {expected}, found {found:?}").into(),
    }
}

impl Row {
    fn cell(&self, index: usize) -> Result<&Value, sqlx::Error> {
        self.0.get(index).ok_or_else(|| sqlx::Error::ColumnIndexOutOfBounds { index, len: self.0.len() })
    }

    pub(crate) fn optional_integer(&self, index: usize) -> Result<Option<i64>, sqlx::Error> {
        match self.cell(index)? {
            Value::Null => Ok(None),
            Value::Integer(value) => Ok(Some(*value)),
            other => Err(wrong_cell(index, "an integer", other)),
        }
    }

    pub(crate) fn integer(&self, index: usize) -> Result<i64, sqlx::Error> {
        self.optional_integer(index)?.ok_or_else(|| wrong_cell(index, "an integer", &Value::Null))
    }

    /// A count or another integer that cannot be negative.
    pub(crate) fn count(&self, index: usize) -> Result<u64, sqlx::Error> {
        let value = self.integer(index)?;
        u64::try_from(value).map_err(|_| wrong_cell(index, "a count", &Value::Integer(value)))
    }

    pub(crate) fn boolean(&self, index: usize) -> Result<bool, sqlx::Error> {
        Ok(self.integer(index)? != 0)
    }

    /// A real; an integer is read as one (SQLite stores a whole REAL as it likes).
    pub(crate) fn optional_real(&self, index: usize) -> Result<Option<f64>, sqlx::Error> {
        match self.cell(index)? {
            Value::Null => Ok(None),
            Value::Real(value) => Ok(Some(*value)),
            Value::Integer(value) => Ok(Some(*value as f64)),
            other => Err(wrong_cell(index, "a real", other)),
        }
    }

    pub(crate) fn real(&self, index: usize) -> Result<f64, sqlx::Error> {
        self.optional_real(index)?.ok_or_else(|| wrong_cell(index, "a real", &Value::Null))
    }

    pub(crate) fn optional_text(&self, index: usize) -> Result<Option<String>, sqlx::Error> {
        match self.cell(index)? {
            Value::Null => Ok(None),
            Value::Text(value) => Ok(Some(value.to_string())),
            other => Err(wrong_cell(index, "text", other)),
        }
    }

    pub(crate) fn text(&self, index: usize) -> Result<String, sqlx::Error> {
        self.optional_text(index)?.ok_or_else(|| wrong_cell(index, "text", &Value::Null))
    }

    pub(crate) fn optional_blob(&self, index: usize) -> Result<Option<Vec<u8>>, sqlx::Error> {
        match self.cell(index)? {
            Value::Null => Ok(None),
            Value::Blob(value) => Ok(Some(value.to_vec())),
            other => Err(wrong_cell(index, "a blob", other)),
        }
    }
}

/// SQL written once, run on a backend's pool (see the module's doc).
#[async_trait::async_trait]
pub(crate) trait Sql: Send + Sync {
    /// The dialect, for the few fragments written per dialect ([`Dialect`]'s functions).
    fn dialect(&self) -> &'static dyn Dialect;

    /// Runs a statement; returns the rows it changed.
    async fn execute(&self, sql: &str, params: &[Param<'_>]) -> Result<u64, sqlx::Error>;

    /// Every row of a query.
    async fn fetch_all(&self, sql: &str, params: &[Param<'_>]) -> Result<Vec<Row>, sqlx::Error>;

    /// A transaction that writes. `lock`: the name of what it serialises with others (the
    /// weather calls of a provider, say): on a database that many processes write at once,
    /// held until the transaction ends; SQLite takes its one write lock at the start instead.
    async fn begin(&self, lock: &str) -> Result<Box<dyn Transaction>, sqlx::Error>;

    /// [`Sql::begin`] for changing the schema: the same lock, but no limit on how long a
    /// statement may take or wait (an index made over a large table, an `ALTER TABLE` that
    /// waits for the workers' statements to end).
    async fn begin_unbounded(&self, lock: &str) -> Result<Box<dyn Transaction>, sqlx::Error>;

    /// The first row of a query, if any.
    async fn fetch_optional(&self, sql: &str, params: &[Param<'_>]) -> Result<Option<Row>, sqlx::Error> {
        Ok(self.fetch_all(sql, params).await?.into_iter().next())
    }

    /// The first row of a query that always returns one (a count).
    async fn fetch_one(&self, sql: &str, params: &[Param<'_>]) -> Result<Row, sqlx::Error> {
        self.fetch_optional(sql, params).await?.ok_or(sqlx::Error::RowNotFound)
    }
}

/// A pool or a transaction, for reads that run in either (the schema's look at a catalogue).
#[async_trait::async_trait]
pub(crate) trait Fetch: Send {
    async fn fetch(&mut self, sql: &str, params: &[Param<'_>]) -> Result<Vec<Row>, sqlx::Error>;
}

#[async_trait::async_trait]
impl Fetch for &dyn Sql {
    async fn fetch(&mut self, sql: &str, params: &[Param<'_>]) -> Result<Vec<Row>, sqlx::Error> {
        self.fetch_all(sql, params).await
    }
}

#[async_trait::async_trait]
impl Fetch for Box<dyn Transaction> {
    async fn fetch(&mut self, sql: &str, params: &[Param<'_>]) -> Result<Vec<Row>, sqlx::Error> {
        self.fetch_all(sql, params).await
    }
}

/// A transaction of [`Sql::begin`]; dropped without [`Transaction::commit`], it rolls back.
#[async_trait::async_trait]
pub(crate) trait Transaction: Send {
    async fn execute(&mut self, sql: &str, params: &[Param<'_>]) -> Result<u64, sqlx::Error>;

    async fn fetch_all(&mut self, sql: &str, params: &[Param<'_>]) -> Result<Vec<Row>, sqlx::Error>;

    /// Now, in Unix seconds, by the clock every writer of the catalogue shares: the server's
    /// for PostgreSQL (workers on many hosts), this machine's for a SQLite file.
    async fn clock_s(&mut self) -> Result<f64, sqlx::Error>;

    async fn commit(self: Box<Self>) -> Result<(), sqlx::Error>;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_row_reads_its_cells_as_the_types_asked_for_and_says_when_it_cannot() {
        let row = Row(vec![Value::Integer(3), Value::Null, Value::Real(0.5), Value::Text("wet".into())]);
        assert_eq!(row.integer(0).unwrap(), 3);
        assert_eq!(row.count(0).unwrap(), 3);
        assert!(row.boolean(0).unwrap());
        assert_eq!(row.optional_integer(1).unwrap(), None);
        assert_eq!(row.optional_text(1).unwrap(), None);
        assert_eq!(row.real(2).unwrap(), 0.5);
        assert_eq!(row.real(0).unwrap(), 3.0, "an integer is read as a real");
        assert_eq!(row.text(3).unwrap(), "wet");
        assert!(row.integer(1).is_err(), "a NULL is no integer");
        assert!(row.integer(2).is_err(), "a real is no integer");
        assert!(row.text(0).is_err());
        assert!(matches!(row.integer(4), Err(sqlx::Error::ColumnIndexOutOfBounds { index: 4, len: 4 })));
        assert!(Row(vec![Value::Integer(-1)]).count(0).is_err(), "a count is never negative");
        let blob = Row(vec![Value::Blob(vec![1_u8, 2].into()), Value::Null]);
        assert_eq!(blob.optional_blob(0).unwrap(), Some(vec![1, 2]));
        assert_eq!(blob.optional_blob(1).unwrap(), None);
        assert!(blob.text(0).is_err());
    }

    #[test]
    fn params_keep_their_type_when_null() {
        let [a, b, c, d] = params![7_i64, None::<f64>, "x", None::<&str>];
        assert_eq!(a, Param::Integer(Some(7)));
        assert_eq!(b, Param::Real(None));
        assert_eq!(c, Param::Text(Some("x")));
        assert_eq!(d, Param::Text(None));
    }
}
