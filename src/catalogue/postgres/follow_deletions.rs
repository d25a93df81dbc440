//! How a PostgreSQL catalogue's stage tables follow deleted frames: by a statement trigger on
//! `frames`, not by foreign keys (see [`forget_deleted_frames_sql`]). Brought up to date when
//! the catalogue is opened for writing, after the declared schema.

use sqlx::{PgConnection, PgPool};

use crate::stage::tables;

/// Drops the stage tables' foreign keys to `frames` and installs the trigger where they
/// differ from this binary's, in one transaction under the schema's advisory lock (workers
/// start together).
pub(super) async fn ensure(pool: &PgPool) -> Result<(), sqlx::Error> {
    let mut transaction = pool.begin().await?;
    super::advisory_xact_lock(&mut transaction, crate::catalogue::schema::SCHEMA_LOCK).await?;
    forget_deleted_frames(&mut transaction).await?;
    transaction.commit().await
}

/// The trigger function that removes deleted frames' rows from every stage table (PostgreSQL).
///
/// On PostgreSQL the stage tables have no foreign key to `frames`: the key's check locks the
/// frame's row for every row written (`FOR KEY SHARE`), which dirtied the frames' pages and
/// cost 12 of the 33 µs of server CPU a sun-stage frame took. Instead, a deletion of frames
/// takes `STAGE_WRITES_LOCK` alone, waiting for the writers that share it, and then deletes
/// the stage rows of the frames it removed (those of writers that had just committed
/// included); writers after it wait for it to end, and then no longer find those frames.
pub(in crate::catalogue) fn forget_deleted_frames_sql() -> String {
    let deletes: String = tables()
        .map(|t| format!("    DELETE FROM {0} WHERE frame_id IN (SELECT frame_id FROM deleted_frames);\n", t.name))
        .collect();
    format!(
        "\nBEGIN\n    PERFORM pg_advisory_xact_lock(hashtext('{lock}'));\n{deletes}    RETURN NULL;\nEND\n",
        lock = super::STAGE_WRITES_LOCK
    )
}

/// Makes the stage tables follow deletions of frames on PostgreSQL: drops their foreign keys
/// to `frames` (those of migrations_pg/0001 and of tables made before this), and (re)creates
/// `forget_deleted_frames_sql`'s function and its statement trigger where they differ.
async fn forget_deleted_frames(connection: &mut PgConnection) -> Result<(), sqlx::Error> {
    for table in tables() {
        let keys: Vec<String> = sqlx::query_scalar(
            "SELECT conname::text FROM pg_constraint
             WHERE contype = 'f' AND conrelid = to_regclass($1) AND confrelid = 'frames'::regclass",
        )
        .bind(table.name)
        .fetch_all(&mut *connection)
        .await?;
        for key in keys {
            let drop = format!("ALTER TABLE {} DROP CONSTRAINT \"{}\"", table.name, key.replace('"', "\"\""));
            sqlx::query(sqlx::AssertSqlSafe(drop)).execute(&mut *connection).await?;
        }
    }
    let body = forget_deleted_frames_sql();
    let installed: Option<String> = sqlx::query_scalar(
        "SELECT p.prosrc FROM pg_proc p JOIN pg_trigger t ON t.tgfoid = p.oid
         WHERE t.tgrelid = 'frames'::regclass AND t.tgname = 'forget_deleted_frames'",
    )
    .fetch_optional(&mut *connection)
    .await?;
    if installed.as_deref() != Some(body.as_str()) {
        let quoted = body.replace('\'', "''");
        for statement in [
            format!(
                "CREATE OR REPLACE FUNCTION drivemeta_forget_deleted_frames() RETURNS trigger LANGUAGE plpgsql AS '{quoted}'"
            ),
            "DROP TRIGGER IF EXISTS forget_deleted_frames ON frames".to_string(),
            "CREATE TRIGGER forget_deleted_frames AFTER DELETE ON frames REFERENCING OLD TABLE AS deleted_frames
             FOR EACH STATEMENT EXECUTE FUNCTION drivemeta_forget_deleted_frames()"
                .to_string(),
        ] {
            sqlx::query(sqlx::AssertSqlSafe(statement)).execute(&mut *connection).await?;
        }
    }
    Ok(())
}
