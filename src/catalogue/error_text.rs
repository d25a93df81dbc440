//! Errors as an operator reads them: SQL errors in the server's words, and an error's chain
//! of causes on one line without saying anything twice.

/// An error and its causes on one line, each cause only where the text so far does not say
/// it already (many errors quote their source in their own message); SQL errors in the words
/// of [`sql_text`].
pub fn error_chain_text(error: &anyhow::Error) -> String {
    let mut text = String::new();
    for cause in error.chain() {
        let part = cause.downcast_ref::<sqlx::Error>().map_or_else(|| cause.to_string(), sql_text);
        if !text.contains(&part) {
            if !text.is_empty() {
                text.push_str(": ");
            }
            text.push_str(&part);
        }
    }
    text
}

/// An SQL error as an operator reads it: the server's message, with PostgreSQL's detail,
/// hint and SQLSTATE code. sqlx's own text adds "error returned from database:" and the line
/// of PostgreSQL's C source that raised the error ("at line 3655"), which tells them nothing.
pub fn sql_text(error: &sqlx::Error) -> String {
    let sqlx::Error::Database(database) = error else { return error.to_string() };
    let mut text = database.message().to_string();
    if let Some(pg) = database.try_downcast_ref::<sqlx::postgres::PgDatabaseError>() {
        if let Some(detail) = pg.detail() {
            text.push_str(&format!(" ({detail})"));
        }
        if let Some(hint) = pg.hint() {
            text.push_str(&format!("; hint: {hint}"));
        }
        text.push_str(&format!(" [SQLSTATE {}]", pg.code()));
    }
    text
}
