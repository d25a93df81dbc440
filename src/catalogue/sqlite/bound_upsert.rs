//! The stage rows' upsert, bound through SQLite's C API: every value of a batch's rows is
//! bound where it lies, text and blobs without a copy.
//!
//! rusqlite binds text as `SQLITE_TRANSIENT`, so SQLite copies every text into memory of
//! its own first, and its statement cache clears all of a statement's parameters whenever
//! one goes back. For a stage writing tens of values a row, those copies, clears and the
//! conversions around them were most of the 12 % of the weather stage's instructions that
//! binding here saved together with the rollup's change of the same commit
//! (`bench/instructions.sh`; docs/performance.md, *Rows bound where they lie*). Here a
//! statement is prepared once per stage run (its owner keeps it beside the connection),
//! each execution binds every parameter whose value differs from the one bound there
//! already (so none keeps an earlier row's value), and text is bound `SQLITE_STATIC`: the
//! rows outlive their batch ([`BatchUpsert`], whose lifetime says so), and when the batch
//! is dropped every parameter is bound to NULL again.
//!
//! Bindings last across executions, and most of a row's parameters repeat the one bound
//! there by the execution before: the run's configuration and run ids, the NULLs, the
//! texts a batch shares between its rows (one allocation, so the same pointer), and
//! whatever did not change within the hour. Those are not bound again.

use std::ffi::c_int;
use std::marker::PhantomData;

use rusqlite::ffi;

use super::raw_query::RawStatement;

use crate::contract::Value;

/// A prepared multi-row upsert of a stage's rows on one connection, kept for the stage run;
/// see the module's doc. Its rows are bound through [`Self::batch`].
pub(super) struct BoundUpsert {
    /// Finalized when this value is dropped.
    statement: RawStatement,
    parameters: usize,
    /// What each parameter is bound to now, `None` where that is not known (after a failed
    /// bind). A prepared statement's parameters start as NULL, and so they are again after
    /// each batch.
    bound_now: Vec<Option<Bound>>,
}

impl BoundUpsert {
    /// Prepares `sql` (one of [`super::writer::upsert_sql`]'s) on `connection`.
    ///
    /// # Safety
    /// The connection must stay open for as long as the statement lives.
    pub unsafe fn prepare(connection: &rusqlite::Connection, sql: &str) -> rusqlite::Result<BoundUpsert> {
        // SAFETY: the caller keeps the connection open beyond the statement.
        let statement = unsafe { RawStatement::prepare(connection, sql)? };
        // SAFETY: a prepared statement.
        let parameters = unsafe { ffi::sqlite3_bind_parameter_count(statement.as_ptr()) } as usize;
        Ok(BoundUpsert { statement, parameters, bound_now: vec![Some(Bound::Null); parameters] })
    }

    /// The statement for one batch's rows, which live for `'r`: when the batch is dropped,
    /// every parameter is bound to NULL again, so that no pointer into the rows outlives
    /// them in the statement.
    pub fn batch<'r>(&mut self) -> BatchUpsert<'_, 'r> {
        BatchUpsert { upsert: self, rows: PhantomData }
    }
}

/// [`BoundUpsert`] binding one batch's rows, borrowed for `'r`.
pub(super) struct BatchUpsert<'s, 'r> {
    upsert: &'s mut BoundUpsert,
    /// The values bound by pointer outlive the batch (and, implementing `Drop`, the batch
    /// holds the borrow until it is dropped).
    rows: PhantomData<&'r [Value]>,
}

impl Drop for BatchUpsert<'_, '_> {
    fn drop(&mut self) {
        // SAFETY: a prepared statement, reset after each execution.
        unsafe { ffi::sqlite3_clear_bindings(self.upsert.statement.as_ptr()) };
        self.upsert.bound_now.fill(Some(Bound::Null));
    }
}

impl<'r> BatchUpsert<'_, 'r> {
    /// Binds `rows` (each the frame id, then the row's values) with the run's `config_id`
    /// and `run_id`, and runs the statement once. The rows must fill its parameters exactly.
    pub fn execute(&mut self, rows: &[(i64, &'r [Value])], config_id: i64, run_id: i64) -> rusqlite::Result<()> {
        let bound: usize = rows.iter().map(|(_, values)| 3 + values.len()).sum();
        if bound != self.upsert.parameters {
            return Err(rusqlite::Error::InvalidParameterCount(bound, self.upsert.parameters));
        }
        let statement = self.upsert.statement.as_ptr();
        let mut index: c_int = 1;
        for (frame_id, values) in rows {
            for id in [*frame_id, config_id, run_id] {
                // SAFETY: `index` is one of the statement's parameters.
                self.bind_unless_bound(index, Bound::Integer(id), || unsafe {
                    ffi::sqlite3_bind_int64(statement, index, id)
                })?;
                index += 1;
            }
            for value in *values {
                self.bind(index, value)?;
                index += 1;
            }
        }
        // SAFETY: a prepared statement with every parameter bound.
        let stepped = unsafe { ffi::sqlite3_step(statement) };
        // The step's error and message are read before the reset, which repeats the code.
        let result = if stepped == ffi::SQLITE_DONE { Ok(()) } else { Err(self.upsert.statement.error(stepped)) };
        // SAFETY: as above; a reset statement keeps its bindings, all rebound next time.
        unsafe { ffi::sqlite3_reset(statement) };
        result
    }

    /// Binds `value` to parameter `index` unless it is bound there already.
    fn bind(&mut self, index: c_int, value: &'r Value) -> rusqlite::Result<()> {
        let statement = self.upsert.statement.as_ptr();
        // SAFETY: `index` is one of the statement's parameters; text and blobs stay alive
        // and unchanged for 'r, beyond the batch, whose drop unbinds them (see the module's
        // doc).
        self.bind_unless_bound(index, Bound::of(value), || unsafe {
            match value {
                Value::Null => ffi::sqlite3_bind_null(statement, index),
                Value::Integer(v) => ffi::sqlite3_bind_int64(statement, index, *v),
                Value::Real(v) => ffi::sqlite3_bind_double(statement, index, *v),
                Value::Text(text) => ffi::sqlite3_bind_text64(
                    statement,
                    index,
                    text.as_ptr().cast(),
                    text.len() as u64,
                    ffi::SQLITE_STATIC(),
                    ffi::SQLITE_UTF8 as u8,
                ),
                Value::Blob(bytes) => ffi::sqlite3_bind_blob64(
                    statement,
                    index,
                    bytes.as_ptr().cast(),
                    bytes.len() as u64,
                    ffi::SQLITE_STATIC(),
                ),
            }
        })
    }

    /// Runs `bind` (parameter `index`'s binding to `bound`) unless that is bound already.
    fn bind_unless_bound(&mut self, index: c_int, bound: Bound, bind: impl FnOnce() -> c_int) -> rusqlite::Result<()> {
        // Parameter `index` is the vector's `index - 1` (counted by the caller).
        let slot = index as usize - 1;
        let bound_now = &mut self.upsert.bound_now;
        if bound_now[slot] == Some(bound) {
            return Ok(());
        }
        // Whatever it holds after a failed bind is bound anew next time.
        bound_now[slot] = None;
        let code = bind();
        if code != ffi::SQLITE_OK {
            return Err(self.upsert.statement.error(code));
        }
        bound_now[slot] = Some(bound);
        Ok(())
    }
}

/// What a parameter is bound to, compared without reading the text or bytes: the same
/// pointer and length is the same memory, which the batch's borrow keeps alive and
/// unchanged for as long as the batch binds. A real by its bits, so that `0.0` and `-0.0`
/// differ.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Bound {
    Null,
    Integer(i64),
    Real(u64),
    /// The address and the length, compared and never read.
    Text(usize, usize),
    Blob(usize, usize),
}

impl Bound {
    fn of(value: &Value) -> Bound {
        match value {
            Value::Null => Bound::Null,
            Value::Integer(v) => Bound::Integer(*v),
            Value::Real(v) => Bound::Real(v.to_bits()),
            Value::Text(text) => Bound::Text(text.as_ptr() as usize, text.len()),
            Value::Blob(bytes) => Bound::Blob(bytes.as_ptr() as usize, bytes.len()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table() -> rusqlite::Connection {
        let connection = rusqlite::Connection::open_in_memory().unwrap();
        connection
            .execute_batch(
                "CREATE TABLE t (frame_id INTEGER PRIMARY KEY, config_id INTEGER NOT NULL, run_id INTEGER NOT NULL,
                                 r REAL, i INTEGER, s TEXT CHECK (s <> 'refused'), b BLOB)",
            )
            .unwrap();
        connection
    }

    const UPSERT: &str = "INSERT INTO t (frame_id, config_id, run_id, r, i, s, b) VALUES (?, ?, ?, ?, ?, ?, ?), (?, ?, ?, ?, ?, ?, ?)
                          ON CONFLICT (frame_id) DO UPDATE SET run_id = excluded.run_id, r = excluded.r, i = excluded.i, s = excluded.s, b = excluded.b";

    type Row = (i64, i64, i64, Option<f64>, Option<i64>, Option<String>, Option<Vec<u8>>);

    fn rows(connection: &rusqlite::Connection) -> Vec<Row> {
        let mut statement = connection.prepare("SELECT * FROM t ORDER BY frame_id").unwrap();
        statement
            .query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?, r.get(5)?, r.get(6)?)))
            .unwrap()
            .collect::<rusqlite::Result<_>>()
            .unwrap()
    }

    #[test]
    fn every_value_is_stored_as_bound_and_a_null_replaces_the_last_execution_s_value() {
        let connection = table();
        let full = [
            Value::Real(1.5),
            Value::Integer(-7),
            Value::Text("Überführung ☂".into()),
            Value::Blob(vec![0u8, 255, 1].into()),
        ];
        let nulls = [Value::Null, Value::Null, Value::Null, Value::Null];
        // SAFETY: the connection is declared first, so it is dropped last.
        let mut statement = unsafe { BoundUpsert::prepare(&connection, UPSERT) }.unwrap();
        let mut upsert = statement.batch();
        upsert.execute(&[(1, &full), (2, &full)], 3, 4).unwrap();
        // The same statement again, the second row all NULL where the last execution bound
        // values: each parameter is bound anew, none keeps its last value.
        upsert.execute(&[(3, &full), (2, &nulls)], 3, 5).unwrap();
        drop(upsert);
        let stored = (Some(1.5), Some(-7), Some("Überführung ☂".to_string()), Some(vec![0u8, 255, 1]));
        let with = |id, run| (id, 3, run, stored.0, stored.1, stored.2.clone(), stored.3.clone());
        assert_eq!(rows(&connection), vec![with(1, 4), (2, 3, 5, None, None, None, None), with(3, 5)]);
    }

    #[test]
    fn a_statement_kept_across_batches_binds_each_batch_s_rows_and_nothing_of_the_last() {
        let connection = table();
        // SAFETY: the connection is declared first, so it is dropped last.
        let mut statement = unsafe { BoundUpsert::prepare(&connection, UPSERT) }.unwrap();
        let full = [Value::Real(1.5), Value::Integer(-7), Value::Text("wet".into()), Value::Blob(vec![1u8].into())];
        statement.batch().execute(&[(1, &full), (2, &full)], 3, 4).unwrap();
        // The same values at the same addresses: bound again, the last batch's end having
        // unbound them.
        statement.batch().execute(&[(3, &full), (4, &full)], 3, 4).unwrap();
        {
            let gone = [Value::Real(2.5), Value::Integer(9), Value::Text("gone".into()), Value::Blob(vec![7u8].into())];
            statement.batch().execute(&[(5, &gone), (6, &gone)], 3, 4).unwrap();
        }
        // After a batch whose values are freed, rows of NULLs: NULL is stored, nothing is
        // read from where the freed values were.
        let nulls = [Value::Null, Value::Null, Value::Null, Value::Null];
        statement.batch().execute(&[(7, &nulls), (8, &nulls)], 3, 4).unwrap();
        drop(statement);
        let full_stored = (Some(1.5), Some(-7), Some("wet".to_string()), Some(vec![1u8]));
        let gone_stored = (Some(2.5), Some(9), Some("gone".to_string()), Some(vec![7u8]));
        let row =
            |id, (r, i, s, b): (Option<f64>, Option<i64>, Option<String>, Option<Vec<u8>>)| (id, 3, 4, r, i, s, b);
        let mut expected: Vec<Row> = (1..=4).map(|id| row(id, full_stored.clone())).collect();
        expected.extend((5..=6).map(|id| row(id, gone_stored.clone())));
        expected.extend((7..=8).map(|id| row(id, (None, None, None, None))));
        assert_eq!(rows(&connection), expected);
    }

    #[test]
    fn a_value_like_the_one_bound_before_but_elsewhere_in_memory_or_of_other_bits_is_bound_anew() {
        let connection = table();
        let one = [Value::Real(0.0), Value::Integer(1), Value::Text("wet".into()), Value::Blob(vec![1u8].into())];
        // Texts and bytes of the same lengths in other allocations, other numbers.
        let other = [Value::Real(-0.5), Value::Integer(2), Value::Text("dry".into()), Value::Blob(vec![2u8].into())];
        // SAFETY: the connection is declared first, so it is dropped last.
        let mut statement = unsafe { BoundUpsert::prepare(&connection, UPSERT) }.unwrap();
        let mut upsert = statement.batch();
        upsert.execute(&[(1, &one), (2, &one)], 3, 4).unwrap();
        // Row 3 repeats every value row 1 bound at its parameters (not bound again), row 4
        // changes each of row 2's, config and run ids stay.
        upsert.execute(&[(3, &one), (4, &other)], 3, 4).unwrap();
        drop(upsert);
        let stored = rows(&connection);
        let one_stored = (Some(0.0), Some(1), Some("wet".to_string()), Some(vec![1u8]));
        let other_stored = (Some(-0.5), Some(2), Some("dry".to_string()), Some(vec![2u8]));
        let row =
            |id, (r, i, s, b): (Option<f64>, Option<i64>, Option<String>, Option<Vec<u8>>)| (id, 3, 4, r, i, s, b);
        assert_eq!(
            stored,
            vec![row(1, one_stored.clone()), row(2, one_stored.clone()), row(3, one_stored), row(4, other_stored)]
        );
    }

    #[test]
    fn after_a_failed_bind_the_value_bound_before_it_is_bound_again() {
        let connection = table();
        // Texts over 30 bytes (SQLite's least limit) are refused at their binding
        // (SQLITE_TOOBIG).
        // SAFETY: the open connection's handle, used while it is open.
        unsafe { ffi::sqlite3_limit(connection.handle(), ffi::SQLITE_LIMIT_LENGTH, 30) };
        let short = [Value::Null, Value::Null, Value::Text("wet".into()), Value::Null];
        let long = [Value::Null, Value::Null, Value::Text("wet at first, then snow from noon on".into()), Value::Null];
        // SAFETY: the connection is declared first, so it is dropped last.
        let mut statement = unsafe { BoundUpsert::prepare(&connection, UPSERT) }.unwrap();
        let mut upsert = statement.batch();
        upsert.execute(&[(1, &short), (2, &short)], 1, 1).unwrap();
        assert!(upsert.execute(&[(3, &long), (4, &short)], 1, 1).is_err());
        // The failed binding left the parameter unbound: `short` is bound there anew.
        upsert.execute(&[(5, &short), (6, &short)], 1, 1).unwrap();
        drop(upsert);
        let texts: Vec<(i64, Option<String>)> = rows(&connection).into_iter().map(|r| (r.0, r.5)).collect();
        let wet = Some("wet".to_string());
        assert_eq!(texts, vec![(1, wet.clone()), (2, wet.clone()), (5, wet.clone()), (6, wet)]);
    }

    #[test]
    fn a_refused_row_and_a_wrong_count_of_values_are_errors_and_the_statement_goes_on() {
        let connection = table();
        // The values bound by pointer outlive the statement (the compiler holds it to that).
        let refused = [Value::Null, Value::Null, Value::Text("refused".into()), Value::Null];
        let fine = [Value::Null, Value::Integer(1), Value::Null, Value::Null];
        // SAFETY: the connection is declared first, so it is dropped last.
        let mut statement = unsafe { BoundUpsert::prepare(&connection, UPSERT) }.unwrap();
        let mut upsert = statement.batch();
        match upsert.execute(&[(1, &fine), (2, &refused)], 1, 1) {
            Err(rusqlite::Error::SqliteFailure(error, Some(message))) => {
                assert_eq!(error.code, rusqlite::ErrorCode::ConstraintViolation);
                assert!(message.contains("CHECK constraint failed"), "{message}");
            }
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            upsert.execute(&[(1, &fine), (2, &fine[..3])], 1, 1),
            Err(rusqlite::Error::InvalidParameterCount(13, 14))
        ));
        // Reset after the failure: the statement runs again.
        upsert.execute(&[(1, &fine), (2, &fine)], 1, 1).unwrap();
        drop(upsert);
        assert_eq!(rows(&connection).len(), 2);
    }
}
