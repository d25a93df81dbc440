//! The schema parts made from the stages' declarations ([`crate::stage::TABLES`]): each
//! stage's table on a catalogue that lacks it (and columns its declaration added since),
//! and the `labels` view, replaced when the declarations change. Both are brought up to date
//! when a catalogue is opened for writing, after the migrations, in one transaction.
//!
//! The tables of the first four stages were made by landed migrations, which stay as they
//! are; their declarations describe the same columns (tested on both databases).

use super::dialect::Dialect;
use super::rollup;
use super::sql::{Fetch, Sql, params};
#[cfg(test)]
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

/// What a catalogue holds of the declared schema, read without writing ([`look`]).
#[derive(Debug, Default)]
struct Found {
    /// Each declared table's columns, in [`tables`]' order (none: no such table).
    columns: Vec<Vec<String>>,
    /// The declared indexes it lacks, by name.
    missing_indexes: Vec<&'static str>,
    /// The labels view as it was made (see [`Dialect::recorded_labels_view_sql`]).
    labels_view: Option<String>,
    /// The rollup's definition as recorded (see [`rollup::definition`]).
    rollup_definition: Option<String>,
    /// The rollup's triggers by name, where the dialect drops them one by one.
    rollup_triggers: Vec<String>,
}

/// Reads what a catalogue holds of the declarations, through its pool or in a transaction.
async fn look(db: &mut dyn Fetch, dialect: &dyn Dialect) -> Result<Found, sqlx::Error> {
    let mut found = Found::default();
    for table in tables() {
        let columns = db.fetch(dialect.table_columns_sql(), &params![table.name]).await?;
        found.columns.push(columns.iter().map(|row| row.text(0)).collect::<Result<_, _>>()?);
        for index in table.indexes {
            let exists = db.fetch(dialect.has_index_sql(), &params![index.name]).await?;
            if !exists.first().map(|row| row.boolean(0)).transpose()?.unwrap_or(false) {
                found.missing_indexes.push(index.name);
            }
        }
    }
    let view = db.fetch(dialect.recorded_labels_view_sql(), &[]).await?;
    found.labels_view = view.first().map(|row| row.optional_text(0)).transpose()?.flatten();
    let has_definition = db.fetch(dialect.has_table_sql(), &params![rollup::DEFINITION]).await?;
    if has_definition.first().map(|row| row.boolean(0)).transpose()?.unwrap_or(false) {
        let definition = db.fetch(&format!("SELECT definition FROM {}", rollup::DEFINITION), &[]).await?;
        found.rollup_definition = definition.first().map(|row| row.text(0)).transpose()?;
    }
    if let Some(sql) = dialect.rollup_triggers_sql() {
        let pattern = format!("{}\\_%", rollup::ROLLUP.replace('_', "\\_"));
        let triggers = db.fetch(sql, &params![&pattern]).await?;
        found.rollup_triggers = triggers.iter().map(|row| row.text(0)).collect::<Result<_, _>>()?;
    }
    Ok(found)
}

/// The statements that would bring a catalogue up to the declarations, by what they are for:
/// a command that reads needs the tables, the view and the rollup, and reads without the
/// declared indexes (a missing one makes a listing slower, not wrong).
#[derive(Debug, Default, PartialEq)]
pub(super) struct Changes {
    /// Tables and columns the declarations add.
    tables: Vec<String>,
    /// The declared indexes it lacks.
    indexes: Vec<String>,
    /// The labels view as the declarations make it, where the catalogue's differs.
    view: Option<String>,
    /// The statements that replace the rollup, where its definition differs.
    rollup: Vec<String>,
}

impl Changes {
    fn is_empty(&self) -> bool {
        *self == Changes::default()
    }

    /// Whether a command that only reads can read the catalogue as it is.
    pub(super) fn readable(&self) -> bool {
        self.tables.is_empty() && self.view.is_none() && self.rollup.is_empty()
    }
}

/// What would bring a catalogue that holds `found` up to the declarations.
fn changes(found: &Found, dialect: &dyn Dialect) -> Changes {
    let mut changes = Changes::default();
    for (table, existing) in tables().zip(&found.columns) {
        if existing.is_empty() {
            changes.tables.push(create_table_sql(table, dialect));
            continue;
        }
        for column in table.columns.iter().filter(|c| !existing.iter().any(|e| e == c.name)) {
            changes.tables.push(format!("ALTER TABLE {} ADD COLUMN {}", table.name, column_sql(column, dialect, true)));
        }
    }
    for table in tables() {
        for index in table.indexes.iter().filter(|index| found.missing_indexes.contains(&index.name)) {
            changes.indexes.push(index.create_sql(table.name));
        }
    }
    let wanted = labels_view_sql(dialect);
    if found.labels_view.as_deref() != Some(wanted.as_str()) {
        changes.view = Some(wanted);
    }
    if found.rollup_definition != Some(rollup::definition(dialect)) {
        changes.rollup = rollup::replace_sql(dialect, &found.rollup_triggers);
    }
    changes
}

/// What would bring the catalogue up to the declarations, looked at without writing: what
/// the commands that only read check before they read.
pub(super) async fn changes_needed(sql: &dyn Sql) -> Result<Changes, sqlx::Error> {
    let mut pool = sql;
    Ok(changes(&look(&mut pool, sql.dialect()).await?, sql.dialect()))
}

/// Brings a catalogue's stage tables, declared indexes, `labels` view and rollup up to the
/// declarations, after the migrations. Looks first without writing; only a catalogue that
/// needs a change is locked (SQLite's write lock, PostgreSQL's advisory lock: workers start
/// together) and looked at again, so that processes opening it together change it once, in
/// one transaction.
pub(super) async fn ensure(sql: &dyn Sql) -> Result<(), sqlx::Error> {
    let dialect = sql.dialect();
    if changes_needed(sql).await?.is_empty() {
        return Ok(());
    }
    let mut transaction = sql.begin_unbounded(SCHEMA_LOCK).await?;
    let Changes { tables, indexes, view, rollup } = changes(&look(&mut transaction, dialect).await?, dialect);
    // In this order: an index may cover a column added just before.
    for statement in tables.iter().chain(&indexes) {
        transaction.execute(statement, &[]).await?;
    }
    if let Some(wanted) = view {
        let replacement = dialect.replace_labels_view(&wanted);
        let replaced = match &replacement.first_try {
            Some(attempt) => {
                transaction.execute("SAVEPOINT labels_view", &[]).await?;
                let replaced = transaction.execute(attempt, &[]).await.is_ok();
                if !replaced {
                    transaction.execute("ROLLBACK TO SAVEPOINT labels_view", &[]).await?;
                }
                replaced
            }
            None => false,
        };
        let otherwise = if replaced { &[][..] } else { &replacement.otherwise[..] };
        for statement in otherwise.iter().chain(&replacement.record) {
            transaction.execute(statement, &[]).await?;
        }
    }
    for statement in &rollup {
        transaction.execute(statement, &[]).await?;
    }
    transaction.commit().await
}

/// What the processes that change a catalogue's schema take turns by.
pub(super) const SCHEMA_LOCK: &str = "drivemeta schema";

/// How the labels view is replaced by the declarations' in a dialect.
pub(super) struct ViewReplacement {
    /// Tried first, keeping what depends on the view (analysts' views on `labels`); where it
    /// fails (a label changed otherwise than by appending), [`Self::otherwise`] runs.
    pub(super) first_try: Option<String>,
    pub(super) otherwise: Vec<String>,
    /// Then, to record what the view was made from where the database does not keep it.
    pub(super) record: Vec<String>,
}

/// How each stage table differs from its declaration (columns missing, extra, of another
/// type or nullability), empty when it matches: what tests check on both databases.
pub(super) async fn differences(sql: &dyn Sql) -> Result<Vec<String>, sqlx::Error> {
    let mut differences = Vec::new();
    for table in tables() {
        let found = sql
            .fetch_all(sql.dialect().column_details_sql(), &params![table.name])
            .await?
            .iter()
            .map(|row| Ok((row.text(0)?, row.text(1)?, row.boolean(2)?)))
            .collect::<Result<Vec<_>, sqlx::Error>>()?;
        differences.extend(compare(table, &found, sql.dialect()));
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
    use crate::catalogue::postgres::dialect::POSTGRES;

    /// What a catalogue up to the declarations holds, in `dialect`.
    fn up_to_date(dialect: &dyn Dialect) -> Found {
        let keys = ["frame_id", "config_id", "run_id"];
        Found {
            columns: tables().map(|t| keys.into_iter().chain(t.column_names()).map(String::from).collect()).collect(),
            missing_indexes: Vec::new(),
            labels_view: Some(labels_view_sql(dialect)),
            rollup_definition: Some(rollup::definition(dialect)),
            rollup_triggers: vec!["label_rollup_frames_delete".into()],
        }
    }

    #[test]
    fn a_catalogue_up_to_the_declarations_needs_no_change_in_either_dialect() {
        for dialect in [&SQLITE as &dyn Dialect, &POSTGRES] {
            let changes = changes(&up_to_date(dialect), dialect);
            assert!(changes.is_empty() && changes.readable(), "{dialect:?}: {changes:?}");
        }
    }

    #[test]
    fn each_thing_a_catalogue_lacks_is_made_and_told_apart_by_whether_reading_needs_it() {
        for dialect in [&SQLITE as &dyn Dialect, &POSTGRES] {
            let first = tables().next().unwrap();
            // A table lacking its last column gets it, nullable; a missing table is made whole.
            let mut found = up_to_date(dialect);
            let dropped = found.columns[0].pop().unwrap();
            found.columns[2].clear();
            let column = first.columns.iter().find(|c| c.name == dropped).unwrap();
            let made = changes(&found, dialect);
            assert_eq!(
                made.tables,
                [
                    format!("ALTER TABLE {} ADD COLUMN {}", first.name, column_sql(column, dialect, true)),
                    create_table_sql(tables().nth(2).unwrap(), dialect)
                ],
                "{dialect:?}"
            );
            assert!(!made.readable() && made.view.is_none() && made.rollup.is_empty() && made.indexes.is_empty());
            // A declared index it lacks is made, and reading does without it.
            let (table, index) =
                tables().find_map(|t| t.indexes.first().map(|index| (t, index))).expect("a stage declares an index");
            let mut found = up_to_date(dialect);
            found.missing_indexes.push(index.name);
            let made = changes(&found, dialect);
            assert_eq!(made.indexes, [index.create_sql(table.name)]);
            assert!(made.readable() && !made.is_empty());
            // Another view: the declarations' replaces it, and reading needs it.
            let mut found = up_to_date(dialect);
            found.labels_view = Some("CREATE VIEW labels AS SELECT 1".into());
            let made = changes(&found, dialect);
            assert_eq!(made.view, Some(labels_view_sql(dialect)));
            assert!(made.rollup.is_empty() && !made.readable());
            // Another rollup: it is rebuilt, its triggers dropped by the names found.
            let mut found = up_to_date(dialect);
            found.rollup_definition = None;
            let made = changes(&found, dialect);
            assert_eq!(made.rollup, rollup::replace_sql(dialect, &found.rollup_triggers));
            assert!(made.rollup.iter().any(|s| s == "DROP TRIGGER IF EXISTS label_rollup_frames_delete"));
            assert!(made.view.is_none() && !made.readable());
        }
    }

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
