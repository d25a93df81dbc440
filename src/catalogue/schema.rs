//! The schema parts made from the stages' declarations ([`crate::stage::TABLES`]): each
//! stage's table on a catalogue that lacks it (and columns its declaration added since),
//! and the `labels` view, replaced when the declarations change. Both are brought up to date
//! when a catalogue is opened for writing, after the migrations, in one transaction.
//!
//! The tables of the first four stages were made by landed migrations, which stay as they
//! are; their declarations describe the same columns (tested on both databases).

use sqlx::{PgConnection, Row, SqliteConnection};

use super::dialect::Dialect;
use super::postgres::dialect::POSTGRES;
use super::rollup;
use super::sqlite::dialect::SQLITE;
use crate::contract::{Column, Label, LabelType, Need, SqlType, StageTable};
use crate::stage::tables;

/// The `labels` columns taken from `frames` (and its trip and sensor), before the stages'.
const FRAME_LABELS: &[(&str, LabelType)] = &[
    ("frame_id", LabelType::Integer),
    ("trip_id", LabelType::Text),
    ("sensor", LabelType::Text),
    ("kind", LabelType::Text),
    ("time_utc", LabelType::Timestamp),
    ("unix_time", LabelType::Real),
    ("lat", LabelType::Real),
    ("lon", LabelType::Real),
    ("alt_m", LabelType::Real),
    ("heading_deg", LabelType::Real),
];

/// `labels` columns taken from `frames` after the view landed, and the generation that added
/// each ([`Column::since`]): they follow the stages' labels of their generation. `path`: the
/// frame's file as the manifest gave it, so that an export opens in FiftyOne or a notebook
/// without a join.
const LATER_FRAME_LABELS: &[(&str, LabelType, u32)] = &[("path", LabelType::Text, 2)];

/// One column of `labels` after the first frame columns.
enum ViewLabel {
    Stage { table: &'static str, column: &'static Column, label: Label },
    Frame { name: &'static str, ty: LabelType },
}

impl ViewLabel {
    fn name(&self) -> &'static str {
        match self {
            ViewLabel::Stage { label, .. } => label.name,
            ViewLabel::Frame { name, .. } => name,
        }
    }
    fn ty(&self) -> LabelType {
        match self {
            ViewLabel::Stage { label, .. } => label.ty,
            ViewLabel::Frame { ty, .. } => *ty,
        }
    }
}

/// Every `labels` column and its export type, in view order.
pub fn labels_columns() -> Vec<(&'static str, LabelType)> {
    let later = view_labels().into_iter().map(|label| (label.name(), label.ty()));
    FRAME_LABELS.iter().copied().chain(later).collect()
}

/// The labels after the first frame columns, in view order: by the generation that added them
/// ([`Column::since`]), a generation's stage labels (by stage and column) before its frame
/// columns, so that the view only ever gains columns at its end.
fn view_labels() -> Vec<ViewLabel> {
    let mut labels: Vec<(u32, ViewLabel)> = tables()
        .flat_map(|table| {
            table.labels().map(|(column, label)| (label.since, ViewLabel::Stage { table: table.name, column, label }))
        })
        .collect();
    labels.extend(LATER_FRAME_LABELS.iter().map(|&(name, ty, since)| (since, ViewLabel::Frame { name, ty })));
    // Stable: within a generation, the stages' labels (pushed first) before the frame columns.
    labels.sort_by_key(|(since, _)| *since);
    labels.into_iter().map(|(_, label)| label).collect()
}

/// The cast of a column's values in PostgreSQL statements.
pub(super) fn pg_cast(ty: SqlType) -> &'static str {
    match ty {
        SqlType::Integer => "::bigint",
        SqlType::Real => "::double precision",
        SqlType::Text | SqlType::Json => "::text",
        SqlType::Blob => "::bytea",
    }
}

/// The declared type of a needed upstream column (`None`: no stage declares it).
pub(super) fn need_type(need: &Need) -> Option<SqlType> {
    let table = tables().find(|table| table.name == need.table)?;
    table.columns.iter().find(|column| column.name == need.column).map(|column| column.ty)
}

/// A column's definition in `CREATE TABLE` or `ALTER TABLE ... ADD COLUMN`. `adding`: to a
/// table that may hold rows already, where a required column cannot be (its old rows have
/// no value): it is added nullable.
fn column_sql(column: &Column, dialect: &dyn Dialect, adding: bool) -> String {
    let mut sql = format!("{} {}", column.name, dialect.type_name(column.ty));
    if column.required && !adding {
        sql.push_str(" NOT NULL");
    }
    if column.ty == SqlType::Json {
        sql.push_str(&dialect.json_check(column.name));
    }
    if let Some(check) = column.check {
        sql.push_str(&format!(" CHECK ({check})"));
    }
    sql
}

/// `CREATE TABLE` for a stage's table.
pub(super) fn create_table_sql(table: &StageTable, dialect: &dyn Dialect) -> String {
    let keys = dialect.stage_table_keys();
    let columns = keys.map(String::from).into_iter().chain(table.columns.iter().map(|c| column_sql(c, dialect, false)));
    format!("CREATE TABLE {} (\n    {}\n)", table.name, columns.collect::<Vec<_>>().join(",\n    "))
}

/// `CREATE VIEW labels`: one row per frame, its trip and sensor by name, its time as RFC 3339
/// text with nanoseconds and as Unix seconds (the same IEEE division in both dialects), and
/// every stage's labelled columns (NULL where the stage has no row for the frame).
pub(super) fn labels_view_sql(dialect: &dyn Dialect) -> String {
    let time_utc = format!(
        "{} AS time_utc,\n    {} AS unix_time",
        dialect.utc_text("f.time_ns"),
        dialect.unix_seconds("f.time_ns")
    );
    let mut columns = vec![
        "f.frame_id".to_string(),
        "t.trip_id".into(),
        "s.name AS sensor".into(),
        "f.kind".into(),
        time_utc,
        "f.lat".into(),
        "f.lon".into(),
        "f.alt_m".into(),
        "f.heading_deg".into(),
    ];
    let mut joins =
        vec!["JOIN trips t ON t.trip_pk = f.trip_pk".to_string(), "JOIN sensors s ON s.sensor_pk = f.sensor_pk".into()];
    columns.extend(view_labels().iter().map(|label| match label {
        ViewLabel::Stage { table, column, label } => format!("{table}.{} AS {}", column.name, label.name),
        ViewLabel::Frame { name, .. } => format!("f.{name}"),
    }));
    for table in tables() {
        let name = table.name;
        if table.labels().next().is_some() {
            joins.push(format!("LEFT JOIN {name} ON {name}.frame_id = f.frame_id"));
        }
    }
    format!("CREATE VIEW labels AS\nSELECT\n    {}\nFROM frames f\n{}", columns.join(",\n    "), joins.join("\n"))
}

/// Brings a SQLite catalogue's stage tables and `labels` view up to the declarations. Looks
/// first without writing; only a catalogue that needs a change is locked (`BEGIN IMMEDIATE`)
/// and looked at again, so that processes opening it together change it once.
pub(super) async fn ensure_sqlite(connection: &mut SqliteConnection) -> Result<(), sqlx::Error> {
    if sqlite_changes(connection).await?.is_empty() {
        return Ok(());
    }
    sqlx::query("BEGIN IMMEDIATE").execute(&mut *connection).await?;
    let result = async {
        for statement in sqlite_changes(connection).await?.into_statements() {
            sqlx::query(sqlx::AssertSqlSafe(statement)).execute(&mut *connection).await?;
        }
        Ok(())
    }
    .await;
    let end = if result.is_ok() { "COMMIT" } else { "ROLLBACK" };
    sqlx::query(end).execute(&mut *connection).await?;
    result
}

/// The statements that would bring a SQLite catalogue up to the declarations: those a
/// command that reads needs (tables, columns, the view, the rollup), and the declared
/// indexes, which it reads without (a missing one makes a listing slower, not wrong).
#[derive(Debug, Default)]
pub(super) struct SqliteChanges {
    pub(super) needed: Vec<String>,
    pub(super) indexes: Vec<String>,
}

impl SqliteChanges {
    fn is_empty(&self) -> bool {
        self.needed.is_empty() && self.indexes.is_empty()
    }

    /// In the order they run: an index may cover a column added just before.
    fn into_statements(self) -> impl Iterator<Item = String> {
        self.needed.into_iter().chain(self.indexes)
    }
}

/// What would bring a SQLite catalogue up to the declarations.
pub(super) async fn sqlite_changes(connection: &mut SqliteConnection) -> Result<SqliteChanges, sqlx::Error> {
    let mut changes = SqliteChanges::default();
    for table in tables() {
        let existing: Vec<String> = sqlx::query_scalar("SELECT name FROM pragma_table_info(?)")
            .bind(table.name)
            .fetch_all(&mut *connection)
            .await?;
        if existing.is_empty() {
            changes.needed.push(create_table_sql(table, &SQLITE));
        }
        for column in table.columns.iter().filter(|c| !existing.is_empty() && !existing.iter().any(|e| e == c.name)) {
            changes.needed.push(format!("ALTER TABLE {} ADD COLUMN {}", table.name, column_sql(column, &SQLITE, true)));
        }
        for index in table.indexes {
            let exists: bool =
                sqlx::query_scalar("SELECT count(*) > 0 FROM sqlite_master WHERE type = 'index' AND name = ?")
                    .bind(index.name)
                    .fetch_one(&mut *connection)
                    .await?;
            if !exists {
                changes.indexes.push(index.create_sql(table.name));
            }
        }
    }
    let view: Option<String> =
        sqlx::query_scalar("SELECT sql FROM sqlite_master WHERE type = 'view' AND name = 'labels'")
            .fetch_optional(&mut *connection)
            .await?;
    let wanted = labels_view_sql(&SQLITE);
    if view.as_deref() != Some(wanted.as_str()) {
        changes.needed.push("DROP VIEW IF EXISTS labels".into());
        changes.needed.push(wanted);
    }
    let has_definition: bool =
        sqlx::query_scalar("SELECT count(*) > 0 FROM sqlite_master WHERE type = 'table' AND name = ?")
            .bind(rollup::DEFINITION)
            .fetch_one(&mut *connection)
            .await?;
    let definition: Option<String> = if has_definition {
        sqlx::query_scalar(sqlx::AssertSqlSafe(format!("SELECT definition FROM {}", rollup::DEFINITION)))
            .fetch_optional(&mut *connection)
            .await?
    } else {
        None
    };
    if definition != Some(rollup::definition(&SQLITE)) {
        let triggers: Vec<String> =
            sqlx::query_scalar("SELECT name FROM sqlite_master WHERE type = 'trigger' AND name LIKE ? ESCAPE '\\'")
                .bind(format!("{}\\_%", rollup::ROLLUP.replace('_', "\\_")))
                .fetch_all(&mut *connection)
                .await?;
        changes.needed.extend(rollup::replace_sql(&SQLITE, &triggers));
    }
    Ok(changes)
}

/// A PostgreSQL table's columns (none: no such table).
async fn pg_columns(connection: &mut PgConnection, table: &str) -> Result<Vec<String>, sqlx::Error> {
    sqlx::query_scalar(
        "SELECT column_name::text FROM information_schema.columns
         WHERE table_schema = current_schema() AND table_name = $1",
    )
    .bind(table)
    .fetch_all(&mut *connection)
    .await
}

/// Whether the catalogue's schema has an index of this name.
async fn pg_has_index(connection: &mut PgConnection, name: &str) -> Result<bool, sqlx::Error> {
    sqlx::query_scalar("SELECT to_regclass($1) IS NOT NULL").bind(name).fetch_one(&mut *connection).await
}

/// The labels view's comment: the SQL it was made from (see [`ensure_postgres`]).
async fn pg_labels_comment(connection: &mut PgConnection) -> Result<Option<String>, sqlx::Error> {
    Ok(sqlx::query("SELECT obj_description(to_regclass('labels'), 'pg_class')")
        .fetch_one(&mut *connection)
        .await?
        .get(0))
}

/// The rollup's recorded definition, if its table exists and holds one.
async fn pg_rollup_definition(connection: &mut PgConnection) -> Result<Option<String>, sqlx::Error> {
    let has_definition: bool = sqlx::query_scalar("SELECT to_regclass($1) IS NOT NULL")
        .bind(rollup::DEFINITION)
        .fetch_one(&mut *connection)
        .await?;
    if !has_definition {
        return Ok(None);
    }
    sqlx::query_scalar(sqlx::AssertSqlSafe(format!("SELECT definition FROM {}", rollup::DEFINITION)))
        .fetch_optional(&mut *connection)
        .await
}

/// Whether a PostgreSQL catalogue is up to the declarations already (every stage column, the
/// labels view and the rollup as this binary makes them), read without writing: what the
/// commands that only read require, since they do not run [`ensure_postgres`]. A declared
/// index it lacks does not count: it only makes a listing slower, and the next writing
/// command adds it.
pub(super) async fn postgres_up_to_date(connection: &mut PgConnection) -> Result<bool, sqlx::Error> {
    for table in tables() {
        let existing = pg_columns(connection, table.name).await?;
        if existing.is_empty() || table.columns.iter().any(|c| !existing.iter().any(|e| e == c.name)) {
            return Ok(false);
        }
    }
    if pg_labels_comment(connection).await?.as_deref() != Some(labels_view_sql(&POSTGRES).as_str()) {
        return Ok(false);
    }
    Ok(pg_rollup_definition(connection).await? == Some(rollup::definition(&POSTGRES)))
}

/// [`ensure_sqlite`] on PostgreSQL: in one transaction under an advisory lock (workers start
/// together). The view's SQL is kept as its comment, to see whether it is the declarations'.
/// `CREATE OR REPLACE VIEW` keeps views that analysts built on `labels` (it can only append
/// columns); where a stage's labels changed otherwise, the view is dropped and made again.
pub(super) async fn ensure_postgres(connection: &mut PgConnection) -> Result<(), sqlx::Error> {
    let mut transaction = sqlx::Connection::begin(&mut *connection).await?;
    super::postgres::advisory_xact_lock(&mut transaction, "drivemeta schema").await?;
    for table in tables() {
        let existing = pg_columns(&mut transaction, table.name).await?;
        let mut statements = Vec::new();
        if existing.is_empty() {
            statements.push(create_table_sql(table, &POSTGRES));
        }
        for column in table.columns.iter().filter(|c| !existing.is_empty() && !existing.iter().any(|e| e == c.name)) {
            statements.push(format!("ALTER TABLE {} ADD COLUMN {}", table.name, column_sql(column, &POSTGRES, true)));
        }
        for index in table.indexes {
            if !pg_has_index(&mut transaction, index.name).await? {
                statements.push(index.create_sql(table.name));
            }
        }
        for statement in statements {
            sqlx::query(sqlx::AssertSqlSafe(statement)).execute(&mut *transaction).await?;
        }
    }
    forget_deleted_frames(&mut transaction).await?;
    let wanted = labels_view_sql(&POSTGRES);
    if pg_labels_comment(&mut transaction).await?.as_deref() != Some(wanted.as_str()) {
        sqlx::query("SAVEPOINT labels_view").execute(&mut *transaction).await?;
        let replace = wanted.replacen("CREATE VIEW", "CREATE OR REPLACE VIEW", 1);
        if sqlx::query(sqlx::AssertSqlSafe(replace)).execute(&mut *transaction).await.is_err() {
            sqlx::query("ROLLBACK TO SAVEPOINT labels_view").execute(&mut *transaction).await?;
            sqlx::query("DROP VIEW IF EXISTS labels").execute(&mut *transaction).await?;
            sqlx::query(sqlx::AssertSqlSafe(wanted.clone())).execute(&mut *transaction).await?;
        }
        let quoted = wanted.replace('\'', "''");
        sqlx::query(sqlx::AssertSqlSafe(format!("COMMENT ON VIEW labels IS '{quoted}'")))
            .execute(&mut *transaction)
            .await?;
    }
    if pg_rollup_definition(&mut transaction).await? != Some(rollup::definition(&POSTGRES)) {
        for statement in rollup::replace_sql(&POSTGRES, &[]) {
            sqlx::query(sqlx::AssertSqlSafe(statement)).execute(&mut *transaction).await?;
        }
    }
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
pub(super) fn forget_deleted_frames_sql() -> String {
    let deletes: String = tables()
        .map(|t| format!("    DELETE FROM {0} WHERE frame_id IN (SELECT frame_id FROM deleted_frames);\n", t.name))
        .collect();
    format!(
        "\nBEGIN\n    PERFORM pg_advisory_xact_lock(hashtext('{lock}'));\n{deletes}    RETURN NULL;\nEND\n",
        lock = super::postgres::STAGE_WRITES_LOCK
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

/// How each stage table differs from its declaration (columns missing, extra, of another
/// type or nullability), empty when it matches: what tests check on both databases.
pub(super) async fn sqlite_differences(connection: &mut SqliteConnection) -> Result<Vec<String>, sqlx::Error> {
    let mut differences = Vec::new();
    for table in tables() {
        let found: Vec<(String, String, bool)> =
            sqlx::query_as("SELECT name, upper(type), \"notnull\" FROM pragma_table_info(?) ORDER BY cid")
                .bind(table.name)
                .fetch_all(&mut *connection)
                .await?;
        differences.extend(compare(table, &found, &SQLITE));
    }
    Ok(differences)
}

/// [`sqlite_differences`] on PostgreSQL.
pub(super) async fn postgres_differences(connection: &mut PgConnection) -> Result<Vec<String>, sqlx::Error> {
    let mut differences = Vec::new();
    for table in tables() {
        let found: Vec<(String, String, bool)> = sqlx::query_as(
            "SELECT column_name::text, upper(data_type::text), is_nullable = 'NO' FROM information_schema.columns
             WHERE table_schema = current_schema() AND table_name = $1 ORDER BY ordinal_position",
        )
        .bind(table.name)
        .fetch_all(&mut *connection)
        .await?;
        differences.extend(compare(table, &found, &POSTGRES));
    }
    Ok(differences)
}

fn compare(table: &StageTable, found: &[(String, String, bool)], dialect: &dyn Dialect) -> Vec<String> {
    let keys = [
        ("frame_id", SqlType::Integer, false),
        ("config_id", SqlType::Integer, true),
        ("run_id", SqlType::Integer, true),
    ];
    let declared: Vec<(&str, SqlType, bool)> =
        keys.into_iter().chain(table.columns.iter().map(|c| (c.name, c.ty, c.required))).collect();
    let mut differences = Vec::new();
    for (name, ty, required) in &declared {
        match found.iter().find(|(found, ..)| found == name) {
            None => differences.push(format!("{}.{name}: declared, not in the table", table.name)),
            Some((_, found_type, found_required)) => {
                if found_type != dialect.type_name(*ty) {
                    differences.push(format!("{}.{name}: declared {ty:?}, the table has {found_type}", table.name));
                }
                // The primary key's nullability is the database's business.
                if *name != "frame_id" && found_required != required {
                    differences.push(format!(
                        "{}.{name}: declared required={required}, the table has {found_required}",
                        table.name
                    ));
                }
            }
        }
    }
    for (name, ..) in found {
        if !declared.iter().any(|(declared, ..)| declared == name) {
            differences.push(format!("{}.{name}: in the table, not declared", table.name));
        }
    }
    differences
}

#[cfg(test)]
mod tests {
    use super::*;

    /// SQLite checks an `IN` list of three or more values through a temporary index built for
    /// every row (see `Column::check`): no declared check may use one.
    #[test]
    fn no_declared_check_lists_three_values_with_in() {
        for table in tables() {
            for column in table.columns {
                let Some(check) = column.check else { continue };
                let upper = check.to_ascii_uppercase();
                if let Some(at) = upper.find(" IN (") {
                    let list = &check[at + 5..check[at..].find(')').map_or(check.len(), |end| at + end)];
                    assert!(
                        list.matches(',').count() < 2,
                        "{}.{}: CHECK ({check}) lists three or more values with IN: write them as x = 'a' OR x = 'b' OR ...",
                        table.name,
                        column.name
                    );
                }
            }
        }
    }

    /// Each category column's CHECK admits exactly the values its label says, NULL too, in a
    /// real SQLite table made from the declaration.
    #[test]
    fn category_checks_admit_their_values_and_nothing_else() {
        let connection = rusqlite::Connection::open_in_memory().unwrap();
        let categories: [(&str, &str, &[&str]); 5] = [
            ("sun", "time_of_day", &["day", "dawn", "dusk", "night"]),
            ("sun", "twilight", &["civil", "nautical", "astronomical"]),
            ("weather", "precip_type", &["none", "drizzle", "rain", "freezing_rain", "sleet", "snow", "hail"]),
            (
                "weather",
                "condition",
                &[
                    "clear",
                    "partly_cloudy",
                    "overcast",
                    "fog",
                    "drizzle",
                    "rain",
                    "freezing_rain",
                    "sleet",
                    "snow",
                    "thunderstorm",
                ],
            ),
            ("weather", "road_surface", &["dry", "wet", "snow", "ice"]),
        ];
        for (i, (table, name, values)) in categories.iter().enumerate() {
            let column = tables()
                .find(|t| t.name == *table)
                .and_then(|t| t.columns.iter().find(|c| c.name == *name))
                .unwrap_or_else(|| panic!("{table}.{name}"));
            assert_eq!(column.label.map(|l| l.ty), Some(LabelType::Category), "{name}");
            let sql = format!("CREATE TABLE t{i} ({})", column_sql(column, &SQLITE, false));
            connection.execute(&sql, []).unwrap();
            let insert = |value: Option<&str>| connection.execute(&format!("INSERT INTO t{i} VALUES (?1)"), [value]);
            for value in *values {
                insert(Some(value)).unwrap_or_else(|e| panic!("{name} = {value}: {e}"));
            }
            insert(None).unwrap();
            for wrong in ["", "Day", "unknown", "snow "] {
                assert!(insert(Some(wrong)).is_err(), "{name} admitted '{wrong}'");
            }
        }
    }
}
