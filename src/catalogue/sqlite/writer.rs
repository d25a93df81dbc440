//! SQLite's batch writer: one transaction per batch of outcomes on the writer's own
//! connection, multi-row upserts, the failure rows, the rollup's cells and the run's counts.

use std::sync::Arc;
use std::sync::atomic::Ordering;

use rusqlite::types::ToSqlOutput;
use rusqlite::{Connection, TransactionBehavior, params};

use super::Inner;
use super::bound_upsert::BoundUpsert;
use super::wal_restart::{WalRestart, passive_checkpoint};
use crate::catalogue::now_text;
use crate::catalogue::outcomes::{BatchWrites, UPSERT_FAILURE, WrongWidth};
use crate::catalogue::rollup::{CellDeltas, CellKey, STALE};
use crate::catalogue::stage_store::StageStoreError;
use crate::contract::{Aggregate, Frame, FrameOutcome, StageTable, Value, Written};

/// A row of the wrong width, as rusqlite's error for a value it could not bind.
impl From<WrongWidth> for rusqlite::Error {
    fn from(error: WrongWidth) -> Self {
        rusqlite::Error::ToSqlConversionFailure(Box::new(error))
    }
}

/// Rows per multi-row upsert. SQLite's per-statement work (step, reset, halt) is paid once
/// per this many rows instead of once per row, and so is its statement journal: inside the
/// batch's transaction each multi-row insert opens a statement savepoint (it may abort part
/// way, on a frame id that is not an integer), and copies every page it then changes first
/// (the table's last leaf, 16 KiB) into the journal. At 32 rows a statement that copying was
/// 4 % of the weather stage's instructions; 128 rows cut the sun and weather steps'
/// instructions by 2.5-3 % (docs/performance.md, *Claims read where SQLite holds them*),
/// 512 added 1-2 % (the statement's preparation, then once a batch). The widest table
/// stays below SQLite's limit of bound parameters (a test says so).
pub(super) const ROWS_PER_INSERT: usize = 128;

/// An upsert of `rows` rows into the stage's table.
pub(super) fn upsert_sql(table: &StageTable, rows: usize) -> String {
    let updates: Vec<String> = ["config_id", "run_id"]
        .into_iter()
        .chain(table.column_names())
        .map(|c| format!("{c} = excluded.{c}"))
        .collect();
    let row = format!("({})", vec!["?"; 3 + table.columns.len()].join(", "));
    format!(
        "INSERT INTO {name} (frame_id, config_id, run_id, {columns}) VALUES {values}
         ON CONFLICT (frame_id) DO UPDATE SET {updates}",
        name = table.name,
        columns = table.column_names().collect::<Vec<_>>().join(", "),
        values = vec![row; rows].join(", "),
        updates = updates.join(", "),
    )
}

impl rusqlite::ToSql for Value {
    fn to_sql(&self) -> rusqlite::Result<ToSqlOutput<'_>> {
        Ok(match self {
            Value::Null => ToSqlOutput::from(rusqlite::types::Null),
            Value::Integer(v) => ToSqlOutput::from(*v),
            Value::Real(v) => ToSqlOutput::from(*v),
            Value::Text(v) => ToSqlOutput::from(&**v),
            Value::Blob(v) => ToSqlOutput::from(&**v),
        })
    }
}

/// The writer's connection and its upserts (of many rows and of one), each prepared for its
/// first batch and kept for the stage run: a statement's preparation grows with its rows,
/// and prepared once a batch, 512 rows a statement cost more than they saved. The
/// statements come first, so that they are dropped (finalized) before the connection
/// closes. And where it is in starting the WAL again.
pub(super) struct Writer {
    upserts: Upserts,
    wal_restart: WalRestart,
    pub connection: Connection,
}

#[derive(Default)]
struct Upserts {
    many: Option<BoundUpsert>,
    one: Option<BoundUpsert>,
}

impl Writer {
    pub fn new(connection: Connection) -> Writer {
        Writer { upserts: Upserts::default(), wal_restart: WalRestart::default(), connection }
    }
}

impl Inner {
    pub(super) fn write_outcomes(
        &self,
        run_id: i64,
        outcomes: &[FrameOutcome],
        frames: &[Arc<[Frame]>],
        clear_failures: bool,
    ) -> Result<Written, StageStoreError> {
        let mut writer = self.writer.lock().expect("not poisoned");
        let Writer { upserts, wal_restart, connection } = &mut *writer;
        let transaction =
            connection.transaction_with_behavior(TransactionBehavior::Immediate).map_err(|e| self.error(e))?;
        let counts = self
            .write_in(&transaction, upserts, run_id, outcomes, frames, clear_failures)
            .map_err(|e| self.error(e))?;
        transaction.commit().map_err(|e| self.error(e))?;
        self.committed_rows.fetch_add(outcomes.len() as u64, Ordering::Relaxed);
        let claimer_checkpointed = self.claimer_checkpointed.swap(false, Ordering::Relaxed);
        let checkpoint = || passive_checkpoint(connection);
        // The batch is committed whatever becomes of the checkpoint: its failure is the WAL's
        // growing, and a disk that fails it fails the next batch's transaction too.
        if let Err(e) = wal_restart.after_commit(claimer_checkpointed, checkpoint) {
            tracing::warn!(stage = self.selection.stage, "the writer's WAL checkpoint failed: {e}");
        }
        Ok(counts)
    }

    fn write_in(
        &self,
        transaction: &rusqlite::Transaction<'_>,
        upserts: &mut Upserts,
        run_id: i64,
        outcomes: &[FrameOutcome],
        frames: &[Arc<[Frame]>],
        clear_failures: bool,
    ) -> rusqlite::Result<Written> {
        let selection = &self.selection;
        let config_id = selection.config_id.expect("a run has a stage configuration");
        let gone = if self.others_wrote(transaction)? { deleted_frames(transaction, outcomes)? } else { Vec::new() };
        if !gone.is_empty() {
            tracing::warn!(
                stage = selection.stage,
                frames = gone.len(),
                "frames deleted during the run; their results are dropped"
            );
        }
        let writes = BatchWrites::of(selection.table, outcomes.iter().filter(|o| !gone.contains(&o.frame_id())))?;
        // Whole groups of ROWS_PER_INSERT rows by the many-row statement, the rest one by one.
        let whole = writes.rows.len() / ROWS_PER_INSERT * ROWS_PER_INSERT;
        let Upserts { many, one } = upserts;
        for (rows, (upsert, sql), per_statement) in [
            (&writes.rows[..whole], (many, &self.upsert_many_sql), ROWS_PER_INSERT),
            (&writes.rows[whole..], (one, &self.upsert_one_sql), 1),
        ] {
            if rows.is_empty() {
                continue;
            }
            let upsert = match upsert {
                Some(upsert) => upsert,
                // SAFETY: kept in `Writer` beside its connection, declared before it, so it
                // is finalized first.
                None => upsert.insert(unsafe { BoundUpsert::prepare(transaction, sql)? }),
            };
            let mut batch = upsert.batch();
            for group in rows.chunks(per_statement) {
                batch.execute(group, config_id, run_id)?;
            }
        }
        if clear_failures {
            let mut clear = transaction.prepare_cached("DELETE FROM failures WHERE frame_id = ? AND stage = ?")?;
            for frame_id in writes.done_ids() {
                clear.execute(params![frame_id, selection.stage])?;
            }
        }
        if !writes.failures.is_empty() {
            let mut delete_row =
                transaction.prepare_cached(&format!("DELETE FROM {} WHERE frame_id = ?", selection.table.name))?;
            let mut upsert_failure = transaction.prepare_cached(UPSERT_FAILURE)?;
            let now = now_text();
            for failure in &writes.failures {
                delete_row.execute([failure.frame_id])?;
                upsert_failure.execute(params![
                    failure.frame_id,
                    selection.stage,
                    config_id,
                    failure.retryable,
                    failure.reason,
                    now,
                    run_id,
                    failure.attempts
                ])?;
            }
        }
        self.add_cells(transaction, outcomes, frames, &gone)?;
        let Written { done, failed, .. } = writes.written;
        transaction
            .prepare_cached("UPDATE runs SET processed = processed + ?, failed = failed + ? WHERE run_id = ?")?
            .execute(params![done as i64, failed as i64, run_id])?;
        Ok(writes.written)
    }

    /// Adds the batch's rows to the rollup's cells (their overwrites and deletions list the
    /// trip as stale by trigger), and lists as stale the trips where another stage's
    /// measures read the values just written. A row's cell is its claimed frame's; a row
    /// written without its frame has its trip listed as stale instead.
    fn add_cells(
        &self,
        transaction: &rusqlite::Transaction<'_>,
        outcomes: &[FrameOutcome],
        frames: &[Arc<[Frame]>],
        gone: &[i64],
    ) -> rusqlite::Result<()> {
        if !self.measures.any() {
            return Ok(());
        }
        let mut cells = CellDeltas::default();
        // The claimed frames, in the outcomes' order (one outcome per frame, see the runner).
        let mut claimed = frames.iter().flat_map(|batch| batch.iter()).peekable();
        for outcome in outcomes {
            let frame = claimed.next_if(|frame| frame.frame_id == outcome.frame_id());
            let FrameOutcome::Done { frame_id, values } = outcome else { continue };
            if gone.contains(frame_id) {
                continue;
            }
            match frame {
                // The upstream values are those the frame was claimed with: the run lock
                // keeps other runs from changing them before this write.
                Some(frame) => {
                    let key = CellKey::of(frame.trip_pk, frame.time.0, frame.kind);
                    cells.add_row(&self.measures, key, values, &frame.upstream);
                }
                None => {
                    transaction
                        .prepare_cached(&format!(
                            "INSERT OR IGNORE INTO {STALE} (trip_pk) SELECT trip_pk FROM frames WHERE frame_id = ?"
                        ))?
                        .execute([frame_id])?;
                }
            }
        }
        if cells.is_empty() {
            return Ok(());
        }
        let mut add = transaction.prepare_cached(&self.add_cells_sql)?;
        for (key, values) in cells.cells() {
            let mut params: Vec<rusqlite::types::Value> =
                vec![key.trip_pk.into(), key.hour_start.into(), key.kind.as_str().to_string().into()];
            let measures = self.selection.table.measures;
            params.push((values[0] as i64).into());
            for (measure, value) in measures.iter().zip(&values[1..]) {
                params.push(match measure.aggregate {
                    Aggregate::Count => (*value as i64).into(),
                    Aggregate::Sum => (*value).into(),
                });
            }
            add.execute(rusqlite::params_from_iter(params))?;
            if let Some(sql) = &self.mark_dependents_sql {
                transaction.prepare_cached(sql)?.execute(params![key.trip_pk, key.hour_start, key.kind.as_str()])?;
            }
        }
        Ok(())
    }

    /// Whether another connection has committed since the stage began (then a frame may have
    /// been deleted after its claim; see [`deleted_frames`]). Once true, it stays true.
    fn others_wrote(&self, transaction: &rusqlite::Transaction<'_>) -> rusqlite::Result<bool> {
        // Only the writer (one thread, under its connection's lock) reads and sets it.
        if !self.others_wrote.load(Ordering::Relaxed) {
            let version: i64 = transaction.query_row("PRAGMA data_version", [], |row| row.get(0))?;
            self.others_wrote.store(version != self.writer_data_version, Ordering::Relaxed);
        }
        Ok(self.others_wrote.load(Ordering::Relaxed))
    }
}

/// The frames of a batch that no longer exist (deleted by someone else's SQL after they were
/// claimed; drivemeta itself never deletes frames). Usually none.
///
/// The write connection runs with foreign-key enforcement off, because SQLite's per-row
/// checks of three parent keys were a third of the writer's time. The same guarantee for
/// `frame_id` costs nothing while no other connection commits (`PRAGMA data_version` is
/// unchanged since the stage began: no frame can have gone) and this one query per batch
/// once one has. `config_id` and `run_id` are this run's own rows, which nothing deletes.
/// Deletes elsewhere still cascade: enforcement is a property of the deleting connection.
fn deleted_frames(transaction: &rusqlite::Transaction<'_>, outcomes: &[FrameOutcome]) -> rusqlite::Result<Vec<i64>> {
    let mut ids = String::with_capacity(outcomes.len() * 8 + 2);
    ids.push('[');
    for (i, outcome) in outcomes.iter().enumerate() {
        if i > 0 {
            ids.push(',');
        }
        ids.push_str(&outcome.frame_id().to_string());
    }
    ids.push(']');
    let mut statement = transaction.prepare_cached(
        "SELECT j.value FROM json_each(?1) j WHERE NOT EXISTS (SELECT 1 FROM frames f WHERE f.frame_id = j.value)",
    )?;
    statement.query_map([ids], |row| row.get(0))?.collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn the_many_row_upsert_of_every_stage_table_prepares_within_sqlite_s_limit_of_parameters() {
        let (_dir, catalogue, _, _) = super::super::tests::catalogue(0).await;
        let connection = Connection::open(catalogue.sqlite_file().unwrap()).unwrap();
        for table in crate::stage::tables() {
            let sql = upsert_sql(table, ROWS_PER_INSERT);
            // SQLite refuses a statement of more parameters than its limit ("too many SQL
            // variables").
            connection.prepare(&sql).unwrap_or_else(|e| panic!("{}: {e}", table.name));
        }
    }
}
