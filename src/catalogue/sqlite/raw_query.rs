//! A query stepped through SQLite's C API, its columns read where SQLite holds them: for the
//! claims, which read a dozen columns of every frame a stage claims.
//!
//! Through rusqlite each value read went through `Row::get`: a count of the statement's
//! columns, the column's type, the typed read, the `FromSql` conversion and their `Result`s,
//! 1,570 instructions a frame and 12 % of the sun step's (callgrind; docs/performance.md,
//! *Claims read where SQLite holds them*). Here a read is SQLite's type and its typed value,
//! and a column of another type than the claim expects is refused as rusqlite refused it
//! (`InvalidColumnType`). The statement is prepared once and kept with its connection
//! ([`RawStatement`]'s owner finalizes it before the connection closes).

use std::ffi::{CStr, c_int};
use std::marker::PhantomData;
use std::ptr::NonNull;

use rusqlite::ffi;
use rusqlite::types::Type;

use crate::contract::Value;

/// A prepared statement on a connection that its owner keeps open for as long as this lives
/// (declared before the connection in the owning struct, so that it is dropped first).
pub(super) struct RawStatement {
    statement: NonNull<ffi::sqlite3_stmt>,
    database: *mut ffi::sqlite3,
}

// SAFETY: the statement is used by one thread at a time (its owner's mutex), as its
// connection is; SQLite's handles are not tied to the thread that made them.
unsafe impl Send for RawStatement {}

/// A parameter's value (also bound through rusqlite, by statements that share a query's
/// parameters).
pub(super) enum Parameter<'a> {
    Null,
    Integer(i64),
    Text(&'a str),
}

impl rusqlite::ToSql for Parameter<'_> {
    fn to_sql(&self) -> rusqlite::Result<rusqlite::types::ToSqlOutput<'_>> {
        Ok(match self {
            Parameter::Null => rusqlite::types::Null.into(),
            Parameter::Integer(v) => (*v).into(),
            Parameter::Text(text) => (*text).into(),
        })
    }
}

impl RawStatement {
    /// Prepares `sql` on `connection`.
    ///
    /// # Safety
    /// The connection must stay open for as long as the statement lives.
    pub unsafe fn prepare(connection: &rusqlite::Connection, sql: &str) -> rusqlite::Result<RawStatement> {
        // SAFETY: the caller keeps the connection open beyond the statement.
        let database = unsafe { connection.handle() };
        let mut statement = std::ptr::null_mut();
        let length = c_int::try_from(sql.len()).map_err(|_| rusqlite::Error::InvalidQuery)?;
        // SAFETY: `sql` is valid for `length` bytes; SQLite writes the statement pointer.
        let code = unsafe {
            ffi::sqlite3_prepare_v2(database, sql.as_ptr().cast(), length, &mut statement, std::ptr::null_mut())
        };
        if code != ffi::SQLITE_OK {
            return Err(error(database, code));
        }
        let statement = NonNull::new(statement).ok_or(rusqlite::Error::InvalidQuery)?;
        Ok(RawStatement { statement, database })
    }

    /// SQLite's handle of the statement, for the C API's calls.
    pub fn as_ptr(&self) -> *mut ffi::sqlite3_stmt {
        self.statement.as_ptr()
    }

    /// rusqlite's error for `code`, with the connection's message.
    pub fn error(&self, code: c_int) -> rusqlite::Error {
        error(self.database, code)
    }

    /// Binds `parameters` (?1, ?2, ...) and starts the query; the rows are read through
    /// [`RawRows::next`], and the statement is reset when they are dropped.
    pub fn query(&mut self, parameters: &[Parameter<'_>]) -> rusqlite::Result<RawRows<'_>> {
        let statement = self.statement.as_ptr();
        for (i, parameter) in parameters.iter().enumerate() {
            let index = c_int::try_from(i + 1).map_err(|_| rusqlite::Error::InvalidQuery)?;
            // SAFETY: a prepared statement, reset (no rows are being read); text is copied
            // by SQLite (SQLITE_TRANSIENT), so nothing bound outlives its borrow.
            let code = unsafe {
                match parameter {
                    Parameter::Null => ffi::sqlite3_bind_null(statement, index),
                    Parameter::Integer(v) => ffi::sqlite3_bind_int64(statement, index, *v),
                    Parameter::Text(text) => ffi::sqlite3_bind_text64(
                        statement,
                        index,
                        text.as_ptr().cast(),
                        text.len() as u64,
                        ffi::SQLITE_TRANSIENT(),
                        ffi::SQLITE_UTF8 as u8,
                    ),
                }
            };
            if code != ffi::SQLITE_OK {
                return Err(self.error(code));
            }
        }
        Ok(RawRows { statement: self })
    }
}

impl Drop for RawStatement {
    fn drop(&mut self) {
        // SAFETY: finalized once, here, while the connection is open (see `prepare`).
        unsafe { ffi::sqlite3_finalize(self.statement.as_ptr()) };
    }
}

/// The rows of a started query.
pub(super) struct RawRows<'s> {
    statement: &'s mut RawStatement,
}

impl RawRows<'_> {
    /// The next row, `None` after the last.
    pub fn next(&mut self) -> rusqlite::Result<Option<RawRow<'_>>> {
        let statement = self.statement.as_ptr();
        // SAFETY: a prepared statement with its parameters bound.
        match unsafe { ffi::sqlite3_step(statement) } {
            ffi::SQLITE_ROW => Ok(Some(RawRow { statement, _row: PhantomData })),
            ffi::SQLITE_DONE => Ok(None),
            code => Err(self.statement.error(code)),
        }
    }
}

impl Drop for RawRows<'_> {
    fn drop(&mut self) {
        // SAFETY: as above; a reset statement keeps its bindings, all bound anew next query.
        unsafe { ffi::sqlite3_reset(self.statement.as_ptr()) };
    }
}

/// The row a query is at: valid until the next step (it borrows the rows mutably, so no
/// step can come while it lives).
pub(super) struct RawRow<'r> {
    statement: *mut ffi::sqlite3_stmt,
    _row: PhantomData<&'r mut ()>,
}

impl<'r> RawRow<'r> {
    fn column_type(&self, column: c_int) -> c_int {
        // SAFETY: the statement is at a row; SQLite answers SQLITE_NULL past the last column.
        unsafe { ffi::sqlite3_column_type(self.statement, column) }
    }

    /// An `INTEGER` column's value; any other type is refused.
    pub fn integer(&self, column: c_int) -> rusqlite::Result<i64> {
        match self.column_type(column) {
            // SAFETY: at a row, and the column holds an integer.
            ffi::SQLITE_INTEGER => Ok(unsafe { ffi::sqlite3_column_int64(self.statement, column) }),
            other => Err(invalid(column, other)),
        }
    }

    /// The value of the statement's `INTEGER PRIMARY KEY` (a rowid, which SQLite stores as
    /// nothing but an integer), read without asking its type.
    pub fn rowid(&self, column: c_int) -> i64 {
        // SAFETY: at a row.
        unsafe { ffi::sqlite3_column_int64(self.statement, column) }
    }

    /// A `REAL` column's value, `None` for NULL: an integer is taken as its real (as SQLite
    /// stores whole reals, and as rusqlite reads them); text or a blob is refused.
    pub fn real_or_null(&self, column: c_int) -> rusqlite::Result<Option<f64>> {
        match self.column_type(column) {
            ffi::SQLITE_NULL => Ok(None),
            // SAFETY: at a row, and the column holds a number.
            ffi::SQLITE_FLOAT => Ok(Some(unsafe { ffi::sqlite3_column_double(self.statement, column) })),
            ffi::SQLITE_INTEGER => Ok(Some(unsafe { ffi::sqlite3_column_int64(self.statement, column) } as f64)),
            other => Err(invalid(column, other)),
        }
    }

    /// A `TEXT` column's bytes (SQLite's; not checked to be UTF-8), `None` for NULL; any
    /// other type is refused.
    pub fn text_or_null(&self, column: c_int) -> rusqlite::Result<Option<&'r [u8]>> {
        match self.column_type(column) {
            ffi::SQLITE_NULL => Ok(None),
            // SAFETY: at a row, and the column holds text.
            ffi::SQLITE_TEXT => {
                Ok(Some(unsafe { self.bytes(column, ffi::sqlite3_column_text(self.statement, column)) }))
            }
            other => Err(invalid(column, other)),
        }
    }

    /// A column of any type, as a stage value (text not UTF-8 made so, as rusqlite's
    /// lossy read did).
    pub fn value(&self, column: c_int) -> Value {
        // SAFETY: at a row; each read matches the type SQLite reports.
        unsafe {
            match self.column_type(column) {
                ffi::SQLITE_INTEGER => Value::Integer(ffi::sqlite3_column_int64(self.statement, column)),
                ffi::SQLITE_FLOAT => Value::Real(ffi::sqlite3_column_double(self.statement, column)),
                ffi::SQLITE_TEXT => {
                    let text = self.bytes(column, ffi::sqlite3_column_text(self.statement, column));
                    Value::Text(String::from_utf8_lossy(text).into())
                }
                ffi::SQLITE_BLOB => {
                    Value::Blob(self.bytes(column, ffi::sqlite3_column_blob(self.statement, column).cast()).into())
                }
                _ => Value::Null,
            }
        }
    }

    /// The `sqlite3_column_bytes` bytes at `start`, read just before (as SQLite's docs ask:
    /// the pointer first, then the length).
    ///
    /// # Safety
    /// `start` is what `sqlite3_column_text` or `sqlite3_column_blob` just returned for
    /// `column` at this row.
    unsafe fn bytes(&self, column: c_int, start: *const u8) -> &'r [u8] {
        // SAFETY: at a row; SQLite's bytes stay valid until the next step, which the
        // borrow of the rows rules out.
        unsafe {
            let length = ffi::sqlite3_column_bytes(self.statement, column) as usize;
            if start.is_null() || length == 0 { &[] } else { std::slice::from_raw_parts(start, length) }
        }
    }
}

/// rusqlite's refusal of a column of another type.
fn invalid(column: c_int, found: c_int) -> rusqlite::Error {
    let found = match found {
        ffi::SQLITE_INTEGER => Type::Integer,
        ffi::SQLITE_FLOAT => Type::Real,
        ffi::SQLITE_TEXT => Type::Text,
        ffi::SQLITE_BLOB => Type::Blob,
        _ => Type::Null,
    };
    rusqlite::Error::InvalidColumnType(column as usize, format!("column {column}"), found)
}

/// rusqlite's error for `code`, with the connection's message.
pub(super) fn error(database: *mut ffi::sqlite3, code: c_int) -> rusqlite::Error {
    // SAFETY: the connection is open; SQLite's message is a NUL-terminated string that
    // stays valid until the next call on it, and is copied at once.
    let message = unsafe {
        let text = ffi::sqlite3_errmsg(database);
        (!text.is_null()).then(|| CStr::from_ptr(text).to_string_lossy().into_owned())
    };
    rusqlite::Error::SqliteFailure(ffi::Error::new(code), message)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn connection() -> rusqlite::Connection {
        let connection = rusqlite::Connection::open_in_memory().unwrap();
        connection
            .execute_batch(
                "CREATE TABLE t (id INTEGER PRIMARY KEY, i, r REAL, s, b);
                 INSERT INTO t VALUES (1, 7, 2.5, 'dawn', x'0001ff'), (2, NULL, NULL, NULL, NULL),
                                      (3, '8x', 3, CAST(x'ff61' AS TEXT), x''), (4, 1.5, 'wet', 42, 'text');",
            )
            .unwrap();
        connection
    }

    /// Every row of `id >= ?1` read by `read`, the statement reused for each query.
    fn read_all<T>(
        statement: &mut RawStatement,
        from: i64,
        read: impl Fn(&RawRow<'_>) -> rusqlite::Result<T>,
    ) -> Vec<rusqlite::Result<T>> {
        let mut rows = statement.query(&[Parameter::Integer(from)]).unwrap();
        let mut read_rows = Vec::new();
        while let Some(row) = rows.next().unwrap() {
            read_rows.push(read(&row));
        }
        read_rows
    }

    #[test]
    fn each_column_is_read_as_its_type_and_another_type_is_refused() {
        let connection = connection();
        let mut statement =
            unsafe { RawStatement::prepare(&connection, "SELECT id, i, r, s, b FROM t WHERE id >= ?1 ORDER BY id") }
                .unwrap();
        let ids: Vec<i64> =
            read_all(&mut statement, 1, |row| Ok(row.rowid(0))).into_iter().map(Result::unwrap).collect();
        assert_eq!(ids, [1, 2, 3, 4]);
        let integers = read_all(&mut statement, 1, |row| row.integer(1));
        assert_eq!(integers[0].as_ref().unwrap(), &7);
        // NULL, the text '8x' and the real 1.5 are not integers: refused as rusqlite did.
        for (refused, found) in integers[1..].iter().zip([Type::Null, Type::Text, Type::Real]) {
            match refused {
                Err(rusqlite::Error::InvalidColumnType(1, _, ty)) => assert_eq!(*ty, found),
                other => panic!("expected a refusal of {found}, got {other:?}"),
            }
        }
        let reals = read_all(&mut statement, 1, |row| row.real_or_null(2));
        assert_eq!(reals[0].as_ref().unwrap(), &Some(2.5));
        assert_eq!(reals[1].as_ref().unwrap(), &None);
        // REAL affinity keeps a whole 3 as 3.0; an integer read as a real is taken as one.
        assert_eq!(reals[2].as_ref().unwrap(), &Some(3.0));
        assert!(matches!(reals[3], Err(rusqlite::Error::InvalidColumnType(2, _, Type::Text))));
        // An integer where no affinity made it a real (a column without a type), as a real.
        let integer_as_real = read_all(&mut statement, 1, |row| row.real_or_null(1));
        assert_eq!(integer_as_real[0].as_ref().unwrap(), &Some(7.0));
        let texts = read_all(&mut statement, 1, |row| row.text_or_null(3).map(|t| t.map(<[u8]>::to_vec)));
        assert_eq!(texts[0].as_ref().unwrap().as_deref(), Some(&b"dawn"[..]));
        assert_eq!(texts[1].as_ref().unwrap(), &None);
        // SQLite's bytes, whatever they are.
        assert_eq!(texts[2].as_ref().unwrap().as_deref(), Some(&[0xff, b'a'][..]));
        assert!(matches!(texts[3], Err(rusqlite::Error::InvalidColumnType(3, _, Type::Integer))));
    }

    #[test]
    fn any_column_is_read_as_the_stage_value_it_holds() {
        let connection = connection();
        let mut statement =
            unsafe { RawStatement::prepare(&connection, "SELECT i, r, s, b FROM t WHERE id >= ?1 ORDER BY id") }
                .unwrap();
        let values = read_all(&mut statement, 1, |row| Ok((0..4).map(|c| row.value(c)).collect::<Vec<_>>()));
        let values: Vec<Vec<Value>> = values.into_iter().map(Result::unwrap).collect();
        assert_eq!(
            values[0],
            [
                Value::Integer(7),
                Value::Real(2.5),
                Value::Text("dawn".into()),
                Value::Blob([0, 1, 255].as_slice().into())
            ]
        );
        assert_eq!(values[1], [Value::Null, Value::Null, Value::Null, Value::Null]);
        // Text that is not UTF-8 made so, an empty blob as one.
        assert_eq!(
            values[2],
            [
                Value::Text("8x".into()),
                Value::Real(3.0),
                Value::Text("\u{fffd}a".into()),
                Value::Blob([].as_slice().into())
            ]
        );
        assert_eq!(
            values[3],
            [Value::Real(1.5), Value::Text("wet".into()), Value::Integer(42), Value::Text("text".into())]
        );
    }

    #[test]
    fn a_statement_is_reset_and_bound_anew_for_each_query() {
        let connection = connection();
        let mut statement = unsafe {
            RawStatement::prepare(&connection, "SELECT id FROM t WHERE id >= ?1 AND (?2 IS NULL OR s = ?2) ORDER BY id")
        }
        .unwrap();
        let ids = |statement: &mut RawStatement, parameters: &[Parameter<'_>]| {
            let mut rows = statement.query(parameters).unwrap();
            let mut ids = Vec::new();
            while let Some(row) = rows.next().unwrap() {
                ids.push(row.rowid(0));
            }
            ids
        };
        assert_eq!(ids(&mut statement, &[Parameter::Integer(1), Parameter::Null]), [1, 2, 3, 4]);
        assert_eq!(ids(&mut statement, &[Parameter::Integer(1), Parameter::Text("dawn")]), [1]);
        // Rows left unread: the next query starts from its own first row, not where the
        // last one stopped.
        {
            let mut rows = statement.query(&[Parameter::Integer(2), Parameter::Null]).unwrap();
            assert_eq!(rows.next().unwrap().map(|row| row.rowid(0)), Some(2));
        }
        assert_eq!(ids(&mut statement, &[Parameter::Integer(3), Parameter::Null]), [3, 4]);
        // A parameter the statement does not have is SQLite's error, with its message.
        match statement.query(&[Parameter::Integer(1), Parameter::Null, Parameter::Integer(0)]) {
            Err(rusqlite::Error::SqliteFailure(error, _)) => {
                assert_eq!(error.code, rusqlite::ErrorCode::ParameterOutOfRange)
            }
            Err(other) => panic!("expected SQLITE_RANGE, got {other:?}"),
            Ok(_) => panic!("a third parameter was bound"),
        }
    }

    #[test]
    fn a_statement_that_does_not_prepare_says_why() {
        let connection = connection();
        match unsafe { RawStatement::prepare(&connection, "SELECT nothing FROM t") } {
            Err(rusqlite::Error::SqliteFailure(_, Some(message))) => assert!(message.contains("nothing"), "{message}"),
            Err(other) => panic!("expected SQLite's message, got {other:?}"),
            Ok(_) => panic!("prepared"),
        }
    }
}
