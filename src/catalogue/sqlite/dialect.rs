//! SQLite's [`Dialect`]: the one SQL written once is written in, with foreign keys that follow
//! deleted frames, a rollup table without rowids, and row triggers that list stale trips.

use crate::catalogue::dialect::Dialect;
use crate::catalogue::rollup::{ROLLUP, STALE};
use crate::catalogue::schema::ViewReplacement;
use crate::contract::SqlType;

#[derive(Debug)]
pub(in crate::catalogue) struct SqliteDialect;

pub(in crate::catalogue) static SQLITE: SqliteDialect = SqliteDialect;

impl Dialect for SqliteDialect {
    fn sql(&self, sql: &str) -> sqlx::AssertSqlSafe<String> {
        sqlx::AssertSqlSafe(sql.to_string())
    }

    fn type_name(&self, ty: SqlType) -> &'static str {
        match ty {
            SqlType::Integer => "INTEGER",
            SqlType::Real => "REAL",
            SqlType::Text | SqlType::Json => "TEXT",
            SqlType::Blob => "BLOB",
        }
    }

    fn json_check(&self, column: &str) -> String {
        format!(" CHECK ({column} IS NULL OR json_valid({column}))")
    }

    fn stage_table_keys(&self) -> [&'static str; 3] {
        [
            "frame_id INTEGER PRIMARY KEY REFERENCES frames (frame_id) ON DELETE CASCADE",
            "config_id INTEGER NOT NULL REFERENCES stage_configs (config_id)",
            "run_id INTEGER NOT NULL REFERENCES runs (run_id)",
        ]
    }

    fn utc_text(&self, ns: &str) -> String {
        format!(
            "strftime('%Y-%m-%dT%H:%M:%S', {ns} / 1000000000 - ({ns} % 1000000000 < 0), 'unixepoch')
        || printf('.%09dZ', ({ns} % 1000000000 + 1000000000) % 1000000000)"
        )
    }

    fn unix_seconds(&self, ns: &str) -> String {
        format!("{ns} / 1e9")
    }

    fn rollup_table_options(&self) -> &'static str {
        " WITHOUT ROWID"
    }

    /// A set of trips.
    fn create_stale_list(&self, table: &str) -> Vec<String> {
        vec![format!("CREATE TABLE {table} (trip_pk INTEGER PRIMARY KEY)")]
    }

    fn rollup_triggers(&self, stage_tables: &[&str]) -> Vec<String> {
        // Upsert clauses, not OR IGNORE: an outer statement's conflict policy overrides a
        // trigger's OR clause (the stage writer's upsert would make it ABORT).
        let mark = |trip: &str| format!("INSERT INTO {STALE} (trip_pk) VALUES ({trip}) ON CONFLICT DO NOTHING;");
        let mark_frame = |frame: &str| {
            format!(
                "INSERT INTO {STALE} (trip_pk) SELECT trip_pk FROM frames WHERE frame_id = {frame} ON CONFLICT DO NOTHING;"
            )
        };
        let mut statements = vec![
            format!("CREATE TRIGGER {ROLLUP}_frames_delete AFTER DELETE ON frames BEGIN {} END", mark("OLD.trip_pk")),
            format!(
                "CREATE TRIGGER {ROLLUP}_frames_update AFTER UPDATE OF trip_pk, time_ns, kind ON frames BEGIN {} {} END",
                mark("OLD.trip_pk"),
                mark("NEW.trip_pk")
            ),
        ];
        for name in stage_tables {
            statements.push(format!(
                "CREATE TRIGGER {ROLLUP}_{name}_delete AFTER DELETE ON {name} BEGIN {} END",
                mark_frame("OLD.frame_id")
            ));
            statements.push(format!(
                "CREATE TRIGGER {ROLLUP}_{name}_update AFTER UPDATE ON {name} BEGIN {} {} END",
                mark_frame("OLD.frame_id"),
                mark_frame("NEW.frame_id")
            ));
        }
        statements
    }

    fn mark_all_stale(&self, stale: &str) -> String {
        format!("INSERT OR IGNORE INTO {stale} (trip_pk) SELECT trip_pk FROM trips")
    }

    fn insert_into_stale(&self) -> &'static str {
        "INSERT OR IGNORE INTO"
    }

    fn in_trip_list(&self, column: &str) -> String {
        format!("{column} IN (SELECT value FROM json_each(?1))")
    }

    fn table_columns_sql(&self) -> &'static str {
        "SELECT name FROM pragma_table_info(?)"
    }

    fn column_details_sql(&self) -> &'static str {
        "SELECT name, upper(type), \"notnull\" FROM pragma_table_info(?) ORDER BY cid"
    }

    fn has_index_sql(&self) -> &'static str {
        "SELECT count(*) > 0 FROM sqlite_master WHERE type = 'index' AND name = ?"
    }

    fn has_table_sql(&self) -> &'static str {
        "SELECT count(*) > 0 FROM sqlite_master WHERE type = 'table' AND name = ?"
    }

    /// SQLite keeps a view's SQL as written.
    fn recorded_labels_view_sql(&self) -> &'static str {
        "SELECT sql FROM sqlite_master WHERE type = 'view' AND name = 'labels'"
    }

    fn rollup_triggers_sql(&self) -> Option<&'static str> {
        Some("SELECT name FROM sqlite_master WHERE type = 'trigger' AND name LIKE ? ESCAPE '\\'")
    }

    /// SQLite has no `CREATE OR REPLACE VIEW`; nothing else depends on a view there.
    fn replace_labels_view(&self, wanted: &str) -> ViewReplacement {
        ViewReplacement {
            first_try: None,
            otherwise: vec!["DROP VIEW IF EXISTS labels".into(), wanted.to_string()],
            record: Vec::new(),
        }
    }
}
