//! PostgreSQL's [`Dialect`]: numbered placeholders, stage tables without foreign keys (a
//! statement trigger follows deleted frames, see `schema::forget_deleted_frames_sql`), an
//! append-only log of stale trips, and statement triggers over transition tables.

use crate::catalogue::dialect::{Dialect, numbered_placeholders};
use crate::catalogue::rollup::{DELTAS_SETTING, ROLLUP, STALE};
use crate::catalogue::schema::ViewReplacement;
use crate::contract::SqlType;

#[derive(Debug)]
pub(in crate::catalogue) struct PostgresDialect;

pub(in crate::catalogue) static POSTGRES: PostgresDialect = PostgresDialect;

impl Dialect for PostgresDialect {
    fn sql(&self, sql: &str) -> sqlx::AssertSqlSafe<String> {
        sqlx::AssertSqlSafe(numbered_placeholders(sql))
    }

    fn type_name(&self, ty: SqlType) -> &'static str {
        match ty {
            SqlType::Integer => "BIGINT",
            SqlType::Real => "DOUBLE PRECISION",
            SqlType::Text | SqlType::Json => "TEXT",
            SqlType::Blob => "BYTEA",
        }
    }

    fn json_check(&self, column: &str) -> String {
        format!(" CHECK ({column} IS NULL OR {column}::jsonb IS NOT NULL)")
    }

    /// No foreign keys: a row follows its frame by the trigger of `forget_deleted_frames_sql`.
    fn stage_table_keys(&self) -> [&'static str; 3] {
        ["frame_id BIGINT PRIMARY KEY", "config_id BIGINT NOT NULL", "run_id BIGINT NOT NULL"]
    }

    fn utc_text(&self, ns: &str) -> String {
        format!(
            "to_char(to_timestamp((({ns} - (({ns} % 1000000000 + 1000000000) % 1000000000)) / 1000000000)::double precision)
                AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS')
        || '.' || lpad((({ns} % 1000000000 + 1000000000) % 1000000000)::text, 9, '0') || 'Z'"
        )
    }

    fn unix_seconds(&self, ns: &str) -> String {
        format!("{ns}::double precision / 1e9::double precision")
    }

    /// A log that writers only append to (no row to lock), read and emptied by the refresh.
    fn create_stale_list(&self, table: &str) -> Vec<String> {
        vec![
            format!("CREATE TABLE {table} (entry BIGSERIAL PRIMARY KEY, trip_pk BIGINT NOT NULL)"),
            format!("CREATE INDEX {table}_by_trip ON {table} (trip_pk)"),
        ]
    }

    fn rollup_triggers(&self, stage_tables: &[&str]) -> Vec<String> {
        let function = |name: &str, declare: &str, body: &str| {
            format!(
                "CREATE OR REPLACE FUNCTION drivemeta_{ROLLUP}_{name}() RETURNS trigger LANGUAGE plpgsql AS $$\n{declare}BEGIN\n    {body}\n    RETURN NULL;\nEND\n$$"
            )
        };
        // An update waits for the stage writers adding deltas (they share this lock) and
        // those after wait for it: a writer adds a row to the cell its frame lies in then.
        let mut statements = vec![function(
            "frames",
            "",
            &format!(
                "IF TG_OP = 'UPDATE' THEN
        PERFORM pg_advisory_xact_lock(hashtext('{}'));
    END IF;
    INSERT INTO {STALE} (trip_pk) SELECT DISTINCT trip_pk FROM changed;",
                super::STAGE_WRITES_LOCK
            ),
        )];
        // A stage's batch is mostly one run of frame ids (a worker's lease): reading that
        // range of `frames` in index order costs less than a probe per written row. A
        // scattered batch (retried failures) probes; the range would read too much. An
        // insert whose writer adds its deltas itself (`DELTAS_SETTING`) is left out.
        statements.push(function(
            "rows",
            "DECLARE low BIGINT; high BIGINT; written BIGINT;\n",
            &format!(
                "IF TG_OP = 'INSERT' AND current_setting('{DELTAS_SETTING}', true) = 'on' THEN
        RETURN NULL;
    END IF;
    SELECT min(frame_id), max(frame_id), count(*) INTO low, high, written FROM changed;
    IF written = 0 THEN
        RETURN NULL;
    ELSIF high - low < 2 * written THEN
        INSERT INTO {STALE} (trip_pk) SELECT DISTINCT trip_pk FROM frames WHERE frame_id BETWEEN low AND high;
    ELSE
        INSERT INTO {STALE} (trip_pk) SELECT DISTINCT f.trip_pk FROM changed c JOIN frames f ON f.frame_id = c.frame_id;
    END IF;"
            ),
        ));
        for &name in std::iter::once(&"frames").chain(stage_tables) {
            let function = if name == "frames" { "frames" } else { "rows" };
            for (event, transition) in [("INSERT", "NEW"), ("UPDATE", "NEW"), ("UPDATE", "OLD"), ("DELETE", "OLD")] {
                let trigger = format!("{ROLLUP}_{name}_{}_{}", event.to_lowercase(), transition.to_lowercase());
                statements.push(format!(
                    "CREATE TRIGGER {trigger} AFTER {event} ON {name} REFERENCING {transition} TABLE AS changed
                         FOR EACH STATEMENT EXECUTE FUNCTION drivemeta_{ROLLUP}_{function}()"
                ));
            }
        }
        statements
    }

    fn drop_rollup_functions(&self) -> Vec<String> {
        vec![
            format!("DROP FUNCTION IF EXISTS drivemeta_{ROLLUP}_frames() CASCADE"),
            format!("DROP FUNCTION IF EXISTS drivemeta_{ROLLUP}_rows() CASCADE"),
        ]
    }

    /// The log may list a trip more than once.
    fn mark_all_stale(&self, stale: &str) -> String {
        format!("INSERT INTO {stale} (trip_pk) SELECT trip_pk FROM trips")
    }

    /// The log may list a trip more than once.
    fn insert_into_stale(&self) -> &'static str {
        "INSERT INTO"
    }

    fn in_trip_list(&self, column: &str) -> String {
        format!("{column} = ANY($1)")
    }

    fn table_columns_sql(&self) -> &'static str {
        "SELECT column_name::text FROM information_schema.columns
         WHERE table_schema = current_schema() AND table_name = ?"
    }

    fn column_details_sql(&self) -> &'static str {
        "SELECT column_name::text, upper(data_type::text), is_nullable = 'NO' FROM information_schema.columns
         WHERE table_schema = current_schema() AND table_name = ? ORDER BY ordinal_position"
    }

    fn has_index_sql(&self) -> &'static str {
        "SELECT to_regclass(?) IS NOT NULL"
    }

    fn has_table_sql(&self) -> &'static str {
        "SELECT to_regclass(?) IS NOT NULL"
    }

    /// PostgreSQL keeps a view's query as it parsed it, not as written: the SQL it was made
    /// from is its comment.
    fn recorded_labels_view_sql(&self) -> &'static str {
        "SELECT obj_description(to_regclass('labels'), 'pg_class')"
    }

    /// `CREATE OR REPLACE VIEW` keeps the views that analysts built on `labels` (it can only
    /// append columns); where a stage's labels changed otherwise, the view is dropped and made
    /// again. Its SQL is recorded as its comment.
    fn replace_labels_view(&self, wanted: &str) -> ViewReplacement {
        let quoted = wanted.replace('\'', "''");
        ViewReplacement {
            first_try: Some(wanted.replacen("CREATE VIEW", "CREATE OR REPLACE VIEW", 1)),
            otherwise: vec!["DROP VIEW IF EXISTS labels".into(), wanted.to_string()],
            record: vec![format!("COMMENT ON VIEW labels IS '{quoted}'")],
        }
    }
}
