//! Whether a stage run's writer may leave SQLite's `CHECK` constraints off: only where every
//! `CHECK` of the catalogue's table (as its `CREATE TABLE` in `sqlite_master` says, whether a
//! landed migration or a declaration made it) is a condition the runner evaluates on each row
//! before the writer sees it ([`RowChecks`]: the column, the value and the condition in the
//! frame's failure, on the batch's thread, instead of SQLite's per-row check on the one
//! writer thread that bounds the cheap stages). Any clause this cannot read with certainty,
//! or that the declarations do not evaluate, keeps SQLite checking every row as before.

use crate::contract::RowChecks;

/// The conditions of every `CHECK (...)` in `create` (a `CREATE TABLE` statement), in order,
/// outside comments, quoted names and string literals. `None` where the statement cannot be
/// read with certainty (a parenthesis or a quote left open, a `CHECK` without its
/// parenthesis).
pub(super) fn check_clauses(create: &str) -> Option<Vec<&str>> {
    let bytes = create.as_bytes();
    let mut clauses = Vec::new();
    let mut depth = 0_usize;
    let mut i = 0;
    while i < bytes.len() {
        match bytes[i] {
            b'(' => (depth += 1, i += 1).1,
            b')' => (depth = depth.checked_sub(1)?, i += 1).1,
            b'-' if bytes.get(i + 1) == Some(&b'-') => {
                i = create[i..].find('\n').map_or(bytes.len(), |end| i + end);
            }
            b'/' if bytes.get(i + 1) == Some(&b'*') => {
                i += 2 + create[i + 2..].find("*/")? + 2;
            }
            quote @ (b'\'' | b'"' | b'`') => i = after_quoted(bytes, i, quote)?,
            b'[' => i += create[i..].find(']')? + 1,
            b if b.is_ascii_alphabetic() || b == b'_' => {
                let start = i;
                while i < bytes.len() && (bytes[i].is_ascii_alphanumeric() || bytes[i] == b'_') {
                    i += 1;
                }
                if create[start..i].eq_ignore_ascii_case("CHECK") {
                    while i < bytes.len() && bytes[i].is_ascii_whitespace() {
                        i += 1;
                    }
                    if bytes.get(i) != Some(&b'(') {
                        return None;
                    }
                    let end = closing_parenthesis(bytes, i)?;
                    clauses.push(create[i + 1..end].trim());
                    i = end + 1;
                }
            }
            _ => i += 1,
        }
    }
    (depth == 0).then_some(clauses)
}

/// The index just past the quoted text that opens at `start` (a doubled quote is one quote).
fn after_quoted(bytes: &[u8], start: usize, quote: u8) -> Option<usize> {
    let mut i = start + 1;
    loop {
        match *bytes.get(i)? {
            b if b == quote && bytes.get(i + 1) == Some(&quote) => i += 2,
            b if b == quote => return Some(i + 1),
            _ => i += 1,
        }
    }
}

/// The index of the `)` that closes the `(` at `open`, past quoted text and nested pairs.
fn closing_parenthesis(bytes: &[u8], open: usize) -> Option<usize> {
    let mut depth = 0_usize;
    let mut i = open;
    while i < bytes.len() {
        match bytes[i] {
            b'(' => depth += 1,
            b')' => {
                depth -= 1;
                if depth == 0 {
                    return Some(i);
                }
            }
            quote @ (b'\'' | b'"') => {
                i = after_quoted(bytes, i, quote)?;
                continue;
            }
            _ => {}
        }
        i += 1;
    }
    None
}

/// Whether the writer of rows into the table made by `create` may leave SQLite's checks off,
/// the runner evaluating `checks` on each row first: every clause read, and each evaluated.
pub(super) fn all_evaluated(create: &str, checks: &RowChecks) -> bool {
    check_clauses(create).is_some_and(|clauses| clauses.iter().all(|clause| checks.evaluates(clause)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::contract::{SqlType, StageTable, Value};
    use crate::stage::tables;

    #[test]
    fn clauses_are_read_past_comments_quotes_and_nested_parentheses() {
        let create = "CREATE TABLE t (
            a REAL CHECK (a BETWEEN 0 AND 100), -- a note: CHECK (not this)
            b TEXT CHECK(b IN ('x)', 'it''s')), /* CHECK (nor this) */
            \"CHECK\" INTEGER,
            c TEXT check ((c = 'y' OR c = 'z'))
        )";
        assert_eq!(
            check_clauses(create),
            Some(vec!["a BETWEEN 0 AND 100", "b IN ('x)', 'it''s')", "(c = 'y' OR c = 'z')"])
        );
        assert_eq!(check_clauses("CREATE TABLE t (a REAL CHECK (a > 0)"), None);
        assert_eq!(check_clauses("CREATE TABLE t (a TEXT CHECK (a = 'open))"), None);
        assert_eq!(check_clauses("CREATE TABLE t (a REAL CHECK a > 0)"), None);
        assert_eq!(check_clauses("CREATE TABLE t (a REAL /* open"), None);
    }

    static TABLE: StageTable = StageTable {
        name: "t",
        columns: &[
            crate::contract::Column::real("share").check("share BETWEEN 0 AND 1"),
            crate::contract::Column::text("doc").check("doc IS NULL OR json_valid(doc)"),
        ],
        needs: &[],
        measures: &[],
        indexes: &[],
    };

    #[test]
    fn only_a_table_whose_every_check_is_evaluated_is_written_unchecked() {
        let checks = RowChecks::of(&TABLE);
        assert!(all_evaluated("CREATE TABLE t (share REAL CHECK (share  BETWEEN 0 AND 1))", &checks));
        assert!(all_evaluated("CREATE TABLE t (share REAL)", &checks));
        // A check the declarations lack (a hand-made one), one of a form not evaluated, one
        // not read with certainty.
        assert!(!all_evaluated(
            "CREATE TABLE t (share REAL CHECK (share BETWEEN 0 AND 1), CHECK (share < 0.5))",
            &checks
        ));
        assert!(!all_evaluated("CREATE TABLE t (doc TEXT CHECK (doc IS NULL OR json_valid(doc)))", &checks));
        assert!(!all_evaluated("CREATE TABLE t (share REAL CHECK (share BETWEEN 0 AND 1)", &checks));
    }

    /// Values of a column's type around each literal of its condition: the boundaries, just
    /// inside and outside them, and the texts of other lengths and spellings.
    fn candidates(ty: SqlType, check: &str) -> Vec<Value> {
        let mut numbers = vec![0.0, -0.0, 1.0, -1.0, 1e300, -1e300, f64::INFINITY, f64::NEG_INFINITY, f64::NAN];
        let mut texts = vec![String::new(), "é".repeat(7), "a\0bcdefg".into(), " ".into()];
        for word in check.split(|c: char| c.is_whitespace() || c == '(' || c == ')' || c == ',') {
            if let Ok(x) = word.parse::<f64>() {
                numbers.extend([x, x - 1.0, x + 1.0, x - 1e-9, x + 1e-9, x - 0.5, x + 0.5]);
                let n = x as usize;
                texts.extend((n.saturating_sub(1)..=n + 1).map(|len| "d".repeat(len)));
                texts.push(format!("{}é", "d".repeat(n.saturating_sub(1))));
            }
            if let Some(text) = word.strip_prefix('\'').and_then(|w| w.strip_suffix('\'')) {
                texts.extend([text.to_string(), text.to_uppercase(), format!("{text} "), format!("{text}x")]);
                texts.push(text[..text.len() - 1].to_string());
            }
        }
        match ty {
            SqlType::Integer => numbers
                .iter()
                .filter(|x| x.is_finite() && x.fract() == 0.0)
                .map(|&x| Value::Integer(x as i64))
                .collect(),
            SqlType::Real => numbers.into_iter().map(Value::Real).collect(),
            SqlType::Text | SqlType::Json => texts.into_iter().map(|t| Value::Text(t.into())).collect(),
            SqlType::Blob => Vec::new(),
        }
    }

    /// Every declared condition is read here, and admits exactly what SQLite's CHECK admits:
    /// each stage's column in a real SQLite table with its condition, and every candidate
    /// value inserted there and judged by [`RowChecks`].
    #[test]
    fn every_declared_condition_is_evaluated_as_sqlite_evaluates_it() {
        let connection = rusqlite::Connection::open_in_memory().unwrap();
        let mut compared = 0;
        for table in tables() {
            let checks = RowChecks::of(table);
            let unread: Vec<&String> = checks.unread().iter().collect();
            assert!(unread.is_empty(), "{}: conditions not evaluated in Rust: {unread:?}", table.name);
            for (index, column) in table.columns.iter().enumerate() {
                let Some(check) = column.check else { continue };
                let ty = match column.ty {
                    SqlType::Integer => "INTEGER",
                    SqlType::Real => "REAL",
                    SqlType::Text | SqlType::Json => "TEXT",
                    SqlType::Blob => "BLOB",
                };
                connection.execute_batch("DROP TABLE IF EXISTS c").unwrap();
                connection.execute_batch(&format!("CREATE TABLE c ({} {ty} CHECK ({check}))", column.name)).unwrap();
                for value in candidates(column.ty, check) {
                    let sqlite_admits = connection.execute("INSERT INTO c VALUES (?)", [&value]).is_ok();
                    let mut row = vec![Value::Null; table.columns.len()];
                    row[index] = value.clone();
                    let rust_admits = checks.violation(&row).is_none();
                    assert_eq!(
                        rust_admits, sqlite_admits,
                        "{}.{} = {value:?} under CHECK ({check})",
                        table.name, column.name
                    );
                    compared += 1;
                }
            }
        }
        assert!(compared > 300, "only {compared} values compared");
    }

    /// On a catalogue made by this build, the cheap stages' tables (made by landed
    /// migrations and by declarations) hold only conditions the runner evaluates.
    #[tokio::test]
    async fn the_sun_and_weather_tables_of_a_new_catalogue_are_written_unchecked() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.sqlite");
        drop(crate::catalogue::Catalogue::open(&path).await.unwrap());
        let connection = rusqlite::Connection::open(&path).unwrap();
        for table in tables() {
            let create: String = connection
                .query_row("SELECT sql FROM sqlite_master WHERE type = 'table' AND name = ?", [table.name], |row| {
                    row.get(0)
                })
                .unwrap();
            let unchecked = all_evaluated(&create, &RowChecks::of(table));
            // The image and LiDAR tables check their JSON columns with json_valid.
            let expected = !matches!(table.name, "image" | "lidar");
            assert_eq!(unchecked, expected, "{}: {create}", table.name);
        }
    }
}
