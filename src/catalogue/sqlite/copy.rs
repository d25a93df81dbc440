//! A copy's reading and writing on a SQLite catalogue (see [`crate::catalogue::copy`]): rows
//! read and inserted by rusqlite in blocking threads, each table in one transaction.

use std::path::PathBuf;

use super::open_connection;
use crate::catalogue::copy::{CHUNK, TableCopy};
use crate::contract::Value as Cell;

/// Streams the rows of `sql` to `sender` in chunks of [`CHUNK`].
pub(super) async fn read_table(
    path: PathBuf,
    sql: String,
    sender: tokio::sync::mpsc::Sender<Vec<Vec<Cell>>>,
) -> anyhow::Result<()> {
    tokio::task::spawn_blocking(move || -> anyhow::Result<()> {
        let connection = open_connection(&path)?;
        let mut statement = connection.prepare(&sql)?;
        let width = statement.column_count();
        let mut rows = statement.query([])?;
        let mut chunk = Vec::with_capacity(CHUNK);
        while let Some(row) = rows.next()? {
            let cells = (0..width)
                .map(|i| {
                    Ok(match row.get_ref(i)? {
                        rusqlite::types::ValueRef::Null => Cell::Null,
                        rusqlite::types::ValueRef::Integer(v) => Cell::Integer(v),
                        rusqlite::types::ValueRef::Real(v) => Cell::Real(v),
                        rusqlite::types::ValueRef::Text(v) => Cell::Text(String::from_utf8_lossy(v).into()),
                        rusqlite::types::ValueRef::Blob(v) => Cell::Blob(v.into()),
                    })
                })
                .collect::<rusqlite::Result<Vec<Cell>>>()?;
            chunk.push(cells);
            if chunk.len() == CHUNK && sender.blocking_send(std::mem::take(&mut chunk)).is_err() {
                return Ok(()); // the writer failed; its error is the one reported
            }
        }
        if !chunk.is_empty() {
            let _ = sender.blocking_send(chunk);
        }
        Ok(())
    })
    .await?
}

/// A table's copy into the SQLite file at `path`, under SQLite's write lock from the start.
pub(super) async fn begin_table_copy(path: PathBuf) -> anyhow::Result<Box<dyn TableCopy>> {
    let connection = tokio::task::spawn_blocking(move || -> rusqlite::Result<_> {
        let connection = open_connection(&path)?;
        connection.execute_batch("BEGIN IMMEDIATE")?;
        Ok(connection)
    })
    .await??;
    Ok(Box::new(SqliteTableCopy(Some(connection))))
}

/// The connection, in a transaction, between the chunks it writes in a blocking thread.
struct SqliteTableCopy(Option<rusqlite::Connection>);

#[async_trait::async_trait]
impl TableCopy for SqliteTableCopy {
    async fn write(&mut self, table: &str, columns: &[&str], rows: &[Vec<Cell>]) -> anyhow::Result<()> {
        let connection = self.0.take().expect("a connection between chunks");
        let sql =
            format!("INSERT INTO {table} ({}) VALUES ({})", columns.join(", "), vec!["?"; columns.len()].join(", "));
        let rows = rows.to_vec();
        let (connection, result) = tokio::task::spawn_blocking(move || {
            let result = (|| -> rusqlite::Result<()> {
                let mut statement = connection.prepare_cached(&sql)?;
                // A cell binds by `ToSql for Value` (writer.rs): each variant as the stage
                // writer's `BoundUpsert` binds it.
                for row in &rows {
                    statement.execute(rusqlite::params_from_iter(row))?;
                }
                Ok(())
            })();
            (connection, result)
        })
        .await?;
        self.0 = Some(connection);
        Ok(result?)
    }

    async fn commit(self: Box<Self>) -> anyhow::Result<()> {
        let connection = self.0.expect("a connection");
        tokio::task::spawn_blocking(move || connection.execute_batch("COMMIT")).await??;
        Ok(())
    }
}
