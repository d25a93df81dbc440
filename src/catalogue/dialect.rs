//! What differs between the catalogue's SQL dialects ([`Dialect`]): the placeholders, the
//! column types, the expressions for times, and the DDL of the parts each database keeps its
//! own way (a stage table's keys, the rollup's stale list and triggers). The schema and the
//! rollup are written once over this trait; `sqlite::dialect` and `postgres::dialect`
//! implement it, and a new backend implements it for its own SQL.

use super::schema::ViewReplacement;
use crate::contract::SqlType;

/// A SQL dialect (see the module's doc). SQL written once is written in SQLite's
/// placeholders and turned into the dialect's by [`Dialect::sql`].
pub(crate) trait Dialect: Send + Sync + std::fmt::Debug {
    /// `sql` with SQLite's placeholders (`?` in order, or `?N`) as this dialect's.
    fn sql(&self, sql: &str) -> sqlx::AssertSqlSafe<String>;

    /// The column type of a declared type, as the database reports it back.
    fn type_name(&self, ty: SqlType) -> &'static str;

    /// The CHECK that a JSON column's values parse (`column`: its name).
    fn json_check(&self, column: &str) -> String;

    /// A stage table's first three columns: its frame, configuration and run.
    fn stage_table_keys(&self) -> [&'static str; 3];

    /// An instant in UTC nanoseconds (the SQL expression `ns`, evaluated more than once) as
    /// RFC 3339 text with nanoseconds, the same text in every dialect.
    fn utc_text(&self, ns: &str) -> String;

    /// UTC nanoseconds as Unix seconds (the same IEEE division in every dialect).
    fn unix_seconds(&self, ns: &str) -> String;

    /// What follows the rollup table's column list (a storage option, or nothing).
    fn rollup_table_options(&self) -> &'static str {
        ""
    }

    /// The statements that make the list of stale trips (`table`).
    fn create_stale_list(&self, table: &str) -> Vec<String>;

    /// The triggers that list a trip as stale when its frames (`frames` and each rolled-up
    /// stage table of `stage_tables`) change (see [`super::rollup`]).
    fn rollup_triggers(&self, stage_tables: &[&str]) -> Vec<String>;

    /// What to drop, before the rollup's tables, that its triggers need (their functions).
    fn drop_rollup_functions(&self) -> Vec<String> {
        Vec::new()
    }

    /// Lists every trip as stale, once each where the list is a set.
    fn mark_all_stale(&self, stale: &str) -> String;

    /// How a statement adds trips to the stale list: ignoring those listed where it is a set.
    fn insert_into_stale(&self) -> &'static str;

    /// The condition that `column` is one of the refresh's trips, its parameter 1 (a JSON
    /// array on SQLite, an array on PostgreSQL).
    fn in_trip_list(&self, column: &str) -> String;

    // ---- what the schema reads of a catalogue, and how it replaces the labels view ----------

    /// A table's column names (parameter 1: the table); none where there is no such table.
    fn table_columns_sql(&self) -> &'static str;

    /// A table's columns (parameter 1) in order: name, type in upper case, whether NOT NULL.
    fn column_details_sql(&self) -> &'static str;

    /// Whether an index named by parameter 1 exists.
    fn has_index_sql(&self) -> &'static str;

    /// Whether a table named by parameter 1 exists.
    fn has_table_sql(&self) -> &'static str;

    /// The labels view as it was made: its SQL, or where the database does not keep a view's
    /// text as written, what was recorded beside it (see [`Dialect::replace_labels_view`]).
    fn recorded_labels_view_sql(&self) -> &'static str;

    /// The rollup's triggers by name (parameter 1: a LIKE pattern with `\` as its escape),
    /// where they must be dropped one by one; `None` where dropping their functions does it.
    fn rollup_triggers_sql(&self) -> Option<&'static str> {
        None
    }

    /// How the labels view is replaced by `wanted` (its `CREATE VIEW`).
    fn replace_labels_view(&self, wanted: &str) -> ViewReplacement;
}

/// `sql` with SQLite's placeholders as `$N`, quoted text left alone: the numbered
/// placeholders of PostgreSQL and the dialects that follow it.
pub(crate) fn numbered_placeholders(sql: &str) -> String {
    let mut out = String::with_capacity(sql.len() + 8);
    let (mut next, mut quoted) = (1, false);
    let mut chars = sql.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '\'' => {
                quoted = !quoted;
                out.push(c);
            }
            '?' if !quoted => {
                out.push('$');
                if chars.peek().is_some_and(char::is_ascii_digit) {
                    while let Some(digit) = chars.next_if(char::is_ascii_digit) {
                        out.push(digit);
                    }
                } else {
                    out.push_str(&next.to_string());
                    next += 1;
                }
            }
            _ => out.push(c),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::catalogue::postgres::dialect::POSTGRES;
    use crate::catalogue::sqlite::dialect::SQLITE;

    #[test]
    fn placeholders_in_either_dialect() {
        let sql = "SELECT '?' FROM t WHERE a = ? AND b = ? AND c IN (?)";
        assert_eq!(SQLITE.sql(sql).0, sql);
        assert_eq!(POSTGRES.sql(sql).0, "SELECT '?' FROM t WHERE a = $1 AND b = $2 AND c IN ($3)");
        assert_eq!(POSTGRES.sql("x BETWEEN ?3 - ?4 AND ?3 + ?12").0, "x BETWEEN $3 - $4 AND $3 + $12");
    }
}
