//! The rollup behind `label_cells`: per cell (trip, UTC hour, frame kind), the frame count,
//! the first and last frame's time, each stage's row count and the stage's declared
//! [`Measure`]s (counts and sums). Analyses over the whole catalogue (shares per trip, hour
//! or month) read these few thousand cells instead of millions of `labels` rows.
//!
//! **Always exact.** `label_cells` is a view: the stored cells of trips that are up to date,
//! and, for the trips listed in `label_rollup_stale`, cells computed from the frames at
//! query time. So a query never sees a stale number, whatever ran or was killed before it;
//! a stale trip only costs its own frames' time.
//!
//! **Kept by the writers, in their transactions.** On SQLite the stage writer and ingest add
//! what they inserted ([`CellDeltas`]: computed from the values they hold, no query per
//! frame). Everything else that changes a cell (a row overwritten or deleted, a frame
//! deleted or moved, by drivemeta or by hand) fires a trigger that lists the trip as stale;
//! rows inserted by hand are the one change no trigger sees (one on every insert costs about
//! 1 µs a row, 15-30 % of a stage's write path): `catalogue cells --all` recomputes them.
//! On PostgreSQL, where workers write in parallel, statement triggers list every written
//! trip as stale, except for the stage writer's plain inserts of a stage whose measures read
//! no other stage's values ([`deltas_hold_when_shared`]): those add their deltas as on
//! SQLite, and set [`DELTAS_SETTING`] for the insert so that the trigger leaves them out
//! (an insert by hand, or by `catalogue copy`, is still seen). Concurrent deltas add up
//! under the cell's row lock; a writer shares its trips' [`TRIP_LOCK`] and the refresh takes
//! it alone, so a refresh never computes a trip while a delta to it is in flight. A writer
//! adds a row to the cell its frame lies in when it writes, read under the stage writers'
//! lock, which an `UPDATE` of `frames` (by hand) takes alone, as a deletion does: an edit
//! that moves a frame to another trip or hour waits for the writers of that moment, and a
//! writer after it finds the frame moved and lets the trigger list its trips. The
//! weather stage's measures read the sun's altitude as it was at the claim, which another
//! worker may have written since: its trips are listed as stale.
//! The refresh ([`super::backend::Backend::refresh_cells`]) recomputes the stale trips' cells at the end of each writing command: its
//! cost follows the frames that changed, never the catalogue's size.

use std::collections::HashMap;
use std::sync::Arc;

use crate::contract::{Aggregate, Frame, FrameKind, Measure, SqlType, StageTable, Test, Value};
use crate::stage::tables;

use super::dialect::Dialect;

pub(super) const ROLLUP: &str = "label_rollup";
pub(super) const STALE: &str = "label_rollup_stale";
pub(super) const VIEW: &str = "label_cells";
/// One row: the rollup's definition (the text of [`create_sql`]) the catalogue has.
pub(super) const DEFINITION: &str = "label_rollup_definition";
const HOUR_NS: i64 = 3_600_000_000_000;
/// Stale trips recomputed per transaction.
pub(super) const TRIPS_PER_REFRESH: usize = 64;
/// PostgreSQL: the transaction-local setting under which a stage table's insert trigger
/// leaves the trips unlisted, because the writer adds the rows' deltas itself.
pub(super) const DELTAS_SETTING: &str = "drivemeta.rollup_deltas";
/// PostgreSQL: the advisory lock (one per trip) that delta writers share and the refresh
/// takes alone.
pub(super) const TRIP_LOCK: &str = "drivemeta rollup trip";

/// A cell: a trip's frames of one kind within one UTC hour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) struct CellKey {
    pub trip_pk: i64,
    /// The hour's start, Unix seconds.
    pub hour_start: i64,
    pub kind: FrameKind,
}

impl CellKey {
    pub fn of(trip_pk: i64, time_ns: i64, kind: FrameKind) -> CellKey {
        CellKey { trip_pk, hour_start: time_ns.div_euclid(HOUR_NS) * 3600, kind }
    }
}

/// The hour's start of `time_ns` (an SQL expression), Unix seconds: [`CellKey::of`] in SQL.
fn hour_start_sql(time_ns: &str) -> String {
    format!("(({time_ns} - (({time_ns} % {HOUR_NS}) + {HOUR_NS}) % {HOUR_NS}) / 1000000000)")
}

/// The stage tables the rollup keeps (those with measures).
fn rolled_up() -> impl Iterator<Item = &'static StageTable> {
    tables().filter(|table| !table.measures.is_empty())
}

/// A stage's rollup columns: its row count, then its measures.
fn stage_columns(table: &StageTable) -> Vec<(String, Aggregate)> {
    std::iter::once((format!("{}_rows", table.name), Aggregate::Count))
        .chain(table.measures.iter().map(|m| (m.name.to_string(), m.aggregate)))
        .collect()
}

/// Every stored column after the key, in table order.
fn value_columns() -> Vec<(String, Aggregate)> {
    rolled_up().flat_map(stage_columns).collect()
}

fn number(x: f64) -> String {
    // Rust's shortest round-trip form, which both dialects read back to the same double.
    let text = format!("{x:?}");
    if text.contains(['.', 'e']) { text } else { format!("{text}.0") }
}

fn test_sql(value: &str, test: Test) -> String {
    match test {
        Test::NotNull => format!("{value} IS NOT NULL"),
        Test::Below(x) => format!("{value} < {}", number(x)),
        Test::Above(x) => format!("{value} > {}", number(x)),
        Test::Is(class) => format!("{value} = '{class}'"),
    }
}

/// A measure as an aggregate over `frames f` joined with the stage tables (by name).
fn measure_sql(table: &StageTable, measure: &Measure) -> String {
    let value = format!("{}.{}", table.name, measure.column);
    let mut condition = test_sql(&value, Test::NotNull);
    if measure.test != Test::NotNull {
        condition = format!("{condition} AND {}", test_sql(&value, measure.test));
    }
    if let Some((need, test)) = measure.upstream {
        let need = &table.needs[need];
        condition = format!("{condition} AND {}", test_sql(&format!("{}.{}", need.table, need.column), test));
    }
    match measure.aggregate {
        Aggregate::Count => format!("count(CASE WHEN {condition} THEN 1 END)"),
        Aggregate::Sum => format!("coalesce(sum(CASE WHEN {condition} THEN {value} END), 0)"),
    }
}

/// The cells of the frames of the trips that `trips` (a condition on `f.trip_pk`) admits,
/// computed from the frames: `trip_pk, hour_start, kind, frames, first_ns, last_ns`, then
/// [`value_columns`].
fn computed_cells_sql(trips: &str) -> String {
    let mut columns = vec![
        "f.trip_pk".to_string(),
        format!("{} AS hour_start", hour_start_sql("f.time_ns")),
        "f.kind".into(),
        "count(*) AS frames".into(),
        "min(f.time_ns) AS first_ns".into(),
        "max(f.time_ns) AS last_ns".into(),
    ];
    let mut joins = Vec::new();
    let mut joined: Vec<&str> = Vec::new();
    for table in rolled_up() {
        columns.push(format!("count({}.frame_id) AS {}_rows", table.name, table.name));
        columns.extend(table.measures.iter().map(|m| format!("{} AS {}", measure_sql(table, m), m.name)));
        let needed = table.measures.iter().filter_map(|m| m.upstream.map(|(need, _)| table.needs[need].table));
        for name in std::iter::once(table.name).chain(needed) {
            if !joined.contains(&name) {
                joined.push(name);
                joins.push(format!("LEFT JOIN {name} ON {name}.frame_id = f.frame_id"));
            }
        }
    }
    format!(
        "SELECT {}\nFROM frames f\n{}\nWHERE {trips}\nGROUP BY f.trip_pk, hour_start, f.kind",
        columns.join(",\n    "),
        joins.join("\n")
    )
}

/// `CREATE TABLE label_rollup`.
fn create_rollup_sql(dialect: &dyn Dialect) -> String {
    let (integer, real) = (dialect.type_name(SqlType::Integer), dialect.type_name(SqlType::Real));
    let tail = dialect.rollup_table_options();
    let mut columns = vec![
        format!("trip_pk {integer} NOT NULL"),
        format!("hour_start {integer} NOT NULL"),
        "kind TEXT NOT NULL".to_string(),
        format!("frames {integer} NOT NULL DEFAULT 0"),
        format!("first_ns {integer}"),
        format!("last_ns {integer}"),
    ];
    columns.extend(value_columns().into_iter().map(|(name, aggregate)| {
        let ty = if aggregate == Aggregate::Count { integer } else { real };
        format!("{name} {ty} NOT NULL DEFAULT 0")
    }));
    columns.push("PRIMARY KEY (trip_pk, hour_start, kind)".into());
    format!("CREATE TABLE {ROLLUP} (\n    {}\n){tail}", columns.join(",\n    "))
}

/// `CREATE TABLE label_rollup_stale` (on SQLite a set of trips; on PostgreSQL a log that
/// writers only append to, read and emptied by the refresh).
fn create_stale_sql(dialect: &dyn Dialect) -> Vec<String> {
    dialect.create_stale_list(STALE)
}

/// `CREATE VIEW label_cells`: the stored cells of up-to-date trips and the computed cells of
/// stale ones, with the trip by name, the first and last frame's time as `labels` writes
/// them, and every stored column.
fn create_view_sql(dialect: &dyn Dialect) -> String {
    let stored: Vec<String> = ["trip_pk", "hour_start", "kind", "frames", "first_ns", "last_ns"]
        .into_iter()
        .map(String::from)
        .chain(value_columns().into_iter().map(|(name, _)| name))
        .collect();
    let outer: Vec<String> = [
        "t.trip_id".to_string(),
        "c.kind".into(),
        "c.hour_start".into(),
        "c.frames".into(),
        format!("{} AS first_time_utc", dialect.utc_text("c.first_ns")),
        format!("{} AS last_time_utc", dialect.utc_text("c.last_ns")),
        format!("{} AS first_unix_time", dialect.unix_seconds("c.first_ns")),
        format!("{} AS last_unix_time", dialect.unix_seconds("c.last_ns")),
    ]
    .into_iter()
    .chain(value_columns().into_iter().map(|(name, _)| format!("c.{name}")))
    .collect();
    format!(
        "CREATE VIEW {VIEW} AS\nSELECT\n    {outer}\nFROM (\n    SELECT {stored} FROM {ROLLUP}\n    WHERE trip_pk NOT IN (SELECT trip_pk FROM {STALE})\n    UNION ALL\n    {computed}\n) c\nJOIN trips t ON t.trip_pk = c.trip_pk",
        outer = outer.join(",\n    "),
        stored = stored.join(", "),
        computed = computed_cells_sql(&format!("f.trip_pk IN (SELECT trip_pk FROM {STALE})")),
    )
}

/// The triggers that list trips as stale (see the module doc).
fn create_triggers_sql(dialect: &dyn Dialect) -> Vec<String> {
    let stage_tables: Vec<&str> = rolled_up().map(|table| table.name).collect();
    dialect.rollup_triggers(&stage_tables)
}

/// Everything the rollup consists of, in creation order: what a catalogue has when its
/// rollup is the declarations' (compared as text on opening, see
/// [`super::schema`]). Creating it lists every trip as stale, so that the first
/// refresh ([`super::backend::Backend::refresh_cells`]) computes all cells.
pub(super) fn create_sql(dialect: &dyn Dialect) -> Vec<String> {
    let mut statements = vec![create_rollup_sql(dialect)];
    statements.extend(create_stale_sql(dialect));
    statements.push(create_view_sql(dialect));
    statements.extend(create_triggers_sql(dialect));
    statements
}

/// The statements that replace a catalogue's rollup by the declarations' (`triggers`: the
/// names of the SQLite triggers it has now): what [`create_sql`] makes, every trip listed as
/// stale, the definition recorded. Dropping loses nothing: the rollup is derived data.
pub(super) fn replace_sql(dialect: &dyn Dialect, triggers: &[String]) -> Vec<String> {
    let mut statements = vec![format!("DROP VIEW IF EXISTS {VIEW}")];
    statements.extend(triggers.iter().map(|name| format!("DROP TRIGGER IF EXISTS {name}")));
    statements.extend(dialect.drop_rollup_functions());
    for table in [DEFINITION, STALE, ROLLUP] {
        statements.push(format!("DROP TABLE IF EXISTS {table}"));
    }
    statements.extend(create_sql(dialect));
    statements.push(mark_all_stale_sql(dialect));
    statements.push(format!("CREATE TABLE {DEFINITION} (definition TEXT NOT NULL)"));
    let quoted = definition(dialect).replace('\'', "''");
    statements.push(format!("INSERT INTO {DEFINITION} (definition) VALUES ('{quoted}')"));
    statements
}

/// The rollup's definition as recorded in [`DEFINITION`].
pub(super) fn definition(dialect: &dyn Dialect) -> String {
    create_sql(dialect).join(";\n")
}

/// Lists every trip as stale: after a change no trigger sees (a copy into the catalogue).
pub(super) fn mark_all_stale_sql(dialect: &dyn Dialect) -> String {
    dialect.mark_all_stale(STALE)
}

/// A stage's measures with their columns found once (the writer applies them to every row).
#[derive(Debug)]
pub(crate) struct StageMeasures {
    measures: Vec<(Option<usize>, Measure)>,
}

impl StageMeasures {
    pub fn new(table: &StageTable) -> StageMeasures {
        StageMeasures { measures: table.measures.iter().map(|m| (table.column_index(m.column), *m)).collect() }
    }

    /// Whether the stage has any (else its rows are not rolled up).
    pub fn any(&self) -> bool {
        !self.measures.is_empty()
    }
}

/// What a batch of inserted stage rows adds to the cells, summed in memory and written as
/// one upsert per cell (SQLite): the row count, then each measure.
#[derive(Debug, Default)]
pub(crate) struct CellDeltas {
    /// The cells in the order rows first reached them, and where each is.
    cells: Vec<(CellKey, Vec<f64>)>,
    index: HashMap<CellKey, usize>,
    /// The cell of the last row: a batch's rows come in frame order, so nearly every row is
    /// in the cell of the row before (a lookup saved per row).
    last: Option<usize>,
}

impl CellDeltas {
    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    pub fn cells(&self) -> impl Iterator<Item = (&CellKey, &[f64])> {
        self.cells.iter().map(|(key, values)| (key, values.as_slice()))
    }

    /// The measures' slots of `key`'s cell (zeros when new: the row count, then each measure).
    fn cell(&mut self, key: CellKey, width: usize) -> &mut [f64] {
        let at = match self.last {
            Some(last) if self.cells[last].0 == key => last,
            _ => *self.index.entry(key).or_insert_with(|| {
                self.cells.push((key, vec![0.0; width]));
                self.cells.len() - 1
            }),
        };
        self.last = Some(at);
        &mut self.cells[at].1
    }

    /// The cells in key order: the order concurrent writers lock them in (PostgreSQL), so
    /// that two never wait for each other's.
    pub fn cells_in_order(&self) -> Vec<(&CellKey, &[f64])> {
        let mut cells: Vec<_> = self.cells().collect();
        cells.sort_by_key(|(key, _)| (key.trip_pk, key.hour_start, key.kind.as_str()));
        cells
    }

    /// The trips of the cells, in order.
    pub fn trips(&self) -> Vec<i64> {
        let trips: std::collections::BTreeSet<i64> = self.cells.iter().map(|(key, _)| key.trip_pk).collect();
        trips.into_iter().collect()
    }

    /// The deltas of inserted `rows` (frame id, values in column order), each in the cell of
    /// its frame among the claimed `frames` and with that frame's upstream values; `None`
    /// when a row's frame is not among them, or its cell is not `still_there` (frame id,
    /// cell) where the frame lies now.
    pub fn of_rows<'a>(
        measures: &StageMeasures,
        rows: impl IntoIterator<Item = (i64, &'a [Value])>,
        frames: &[Arc<[Frame]>],
        still_there: impl Fn(i64, &CellKey) -> bool,
    ) -> Option<CellDeltas> {
        let claimed: HashMap<i64, &Frame> =
            frames.iter().flat_map(|batch| batch.iter()).map(|frame| (frame.frame_id, frame)).collect();
        let mut deltas = CellDeltas::default();
        for (frame_id, values) in rows {
            let frame = claimed.get(&frame_id)?;
            let key = CellKey::of(frame.trip_pk, frame.time.0, frame.kind);
            if !still_there(frame_id, &key) {
                return None;
            }
            deltas.add_row(measures, key, values, &frame.upstream);
        }
        Some(deltas)
    }

    /// One inserted row: its values in column order, and the frame's needed upstream values
    /// in the order of [`StageTable::needs`].
    pub fn add_row(&mut self, measures: &StageMeasures, key: CellKey, values: &[Value], upstream: &[Value]) {
        let cell = self.cell(key, 1 + measures.measures.len());
        cell[0] += 1.0;
        for (slot, (column, measure)) in cell[1..].iter_mut().zip(&measures.measures) {
            let value = column.and_then(|i| values.get(i));
            // The upstream test only where the row's own passes: most rows fail one of them,
            // and this runs for every measure of every row written.
            if measure.test.passes(value) && measure.upstream.is_none_or(|(need, test)| test.passes(upstream.get(need)))
            {
                *slot += match (measure.aggregate, value) {
                    (Aggregate::Count, _) => 1.0,
                    (Aggregate::Sum, Some(Value::Real(x))) => *x,
                    (Aggregate::Sum, Some(Value::Integer(i))) => *i as f64,
                    (Aggregate::Sum, _) => 0.0,
                };
            }
        }
    }
}

/// What a batch of inserted frames adds to the cells: count, first and last time.
#[derive(Debug, Default)]
pub(crate) struct FrameDeltas {
    pub cells: HashMap<CellKey, (i64, i64, i64)>,
}

impl FrameDeltas {
    pub fn add_frame(&mut self, key: CellKey, time_ns: i64) {
        let cell = self.cells.entry(key).or_insert((0, i64::MAX, i64::MIN));
        cell.0 += 1;
        cell.1 = cell.1.min(time_ns);
        cell.2 = cell.2.max(time_ns);
    }
}

/// Whether a stage's rows can be rolled up by deltas while other workers write (PostgreSQL):
/// it has measures, and none reads another stage's value, which another worker may write
/// between this one's claim and its write.
pub(super) fn deltas_hold_when_shared(table: &StageTable) -> bool {
    !table.measures.is_empty() && table.measures.iter().all(|m| m.upstream.is_none())
}

/// The upsert that adds a stage's [`CellDeltas`] to a cell (in SQLite's placeholders;
/// parameters: the key, then the row count and the measures).
pub(super) fn add_stage_sql(table: &StageTable) -> String {
    let columns = stage_columns(table);
    let names: Vec<&str> = columns.iter().map(|(name, _)| name.as_str()).collect();
    let sets: Vec<String> = names.iter().map(|n| format!("{n} = {ROLLUP}.{n} + excluded.{n}")).collect();
    format!(
        "INSERT INTO {ROLLUP} (trip_pk, hour_start, kind, {}) VALUES (?, ?, ?, {})
         ON CONFLICT (trip_pk, hour_start, kind) DO UPDATE SET {}",
        names.join(", "),
        vec!["?"; names.len()].join(", "),
        sets.join(", ")
    )
}

/// Whether a cell of another stage's rows that read `table`'s values (through `needs`)
/// exists: then rows of `table` inserted there change that stage's measures, which its
/// deltas could not know, and the trip is listed as stale. `None` when no stage reads it.
pub(super) fn mark_dependents_sql(dialect: &dyn Dialect, table: &StageTable) -> Option<String> {
    let dependents: Vec<String> = rolled_up()
        .filter(|other| {
            other.measures.iter().any(|m| m.upstream.is_some_and(|(need, _)| other.needs[need].table == table.name))
        })
        .map(|other| format!("{}_rows > 0", other.name))
        .collect();
    (!dependents.is_empty()).then(|| {
        format!(
            "{} {STALE} (trip_pk) SELECT trip_pk FROM {ROLLUP}
             WHERE trip_pk = ? AND hour_start = ? AND kind = ? AND ({})",
            dialect.insert_into_stale(),
            dependents.join(" OR ")
        )
    })
}

/// The upsert that adds ingest's [`FrameDeltas`] (SQLite).
pub(super) fn add_frames_sql() -> String {
    format!(
        "INSERT INTO {ROLLUP} (trip_pk, hour_start, kind, frames, first_ns, last_ns) VALUES (?, ?, ?, ?, ?, ?)
         ON CONFLICT (trip_pk, hour_start, kind) DO UPDATE SET
             frames = {ROLLUP}.frames + excluded.frames,
             first_ns = min(coalesce({ROLLUP}.first_ns, excluded.first_ns), excluded.first_ns),
             last_ns = max(coalesce({ROLLUP}.last_ns, excluded.last_ns), excluded.last_ns)"
    )
}

/// The refresh's statements for one group of stale trips (parameter 1: the trips, a JSON
/// array on SQLite, an array on PostgreSQL): the stored cells of those trips replaced by
/// computed ones.
pub(super) fn refresh_sql(dialect: &dyn Dialect) -> [String; 2] {
    let trips = dialect.in_trip_list("f.trip_pk");
    let delete = format!("DELETE FROM {ROLLUP} WHERE {}", dialect.in_trip_list("trip_pk"));
    let columns: Vec<String> = ["trip_pk", "hour_start", "kind", "frames", "first_ns", "last_ns"]
        .into_iter()
        .map(String::from)
        .chain(value_columns().into_iter().map(|(name, _)| name))
        .collect();
    let insert = format!("INSERT INTO {ROLLUP} ({})\n{}", columns.join(", "), computed_cells_sql(&trips));
    [delete, insert]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_start_on_the_utc_hour_before_and_after_1970() {
        let key = CellKey::of(1, 3_599_999_999_999, FrameKind::Image);
        assert_eq!(key.hour_start, 0);
        assert_eq!(CellKey::of(1, 3_600_000_000_000, FrameKind::Image).hour_start, 3600);
        assert_eq!(CellKey::of(1, -1, FrameKind::Image).hour_start, -3600);
        assert_eq!(CellKey::of(1, -HOUR_NS, FrameKind::Image).hour_start, -3600);
    }

    #[test]
    fn the_sql_hour_is_the_rust_hour() {
        let db = rusqlite::Connection::open_in_memory().unwrap();
        for ns in [0, 1, -1, HOUR_NS - 1, HOUR_NS, -HOUR_NS, -HOUR_NS - 1, 1_483_228_799_999_999_999] {
            let sql: i64 =
                db.query_row(&format!("SELECT {}", hour_start_sql(&format!("({ns})"))), [], |row| row.get(0)).unwrap();
            assert_eq!(sql, CellKey::of(1, ns, FrameKind::Image).hour_start, "{ns}");
        }
    }

    #[test]
    fn numbers_are_written_as_sql_reals() {
        assert_eq!(number(-6.0), "-6.0");
        assert_eq!(number(0.1), "0.1");
        assert_eq!(number(10.0), "10.0");
        assert_eq!(number(1e300), "1e300");
    }

    #[test]
    fn measure_names_are_unique_and_name_their_columns() {
        let mut names: Vec<String> = ["trip_pk", "hour_start", "kind", "frames", "first_ns", "last_ns"]
            .into_iter()
            .map(String::from)
            .chain(value_columns().into_iter().map(|(name, _)| name))
            .collect();
        let count = names.len();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), count, "a rollup column is declared twice");
        for table in rolled_up() {
            for measure in table.measures {
                assert!(table.column_index(measure.column).is_some(), "{}: no column {}", measure.name, measure.column);
                if let Some((need, _)) = measure.upstream {
                    assert!(need < table.needs.len(), "{}: no need {need}", measure.name);
                }
                let column = &table.columns[table.column_index(measure.column).unwrap()];
                for test in [Some(measure.test), measure.upstream.map(|(_, test)| test)].into_iter().flatten() {
                    if let Test::Is(class) = test {
                        // Written into SQL as a literal.
                        assert!(
                            !class.is_empty() && class.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_'),
                            "{}: class {class:?}",
                            measure.name
                        );
                    }
                }
                if let Test::Is(class) = measure.test {
                    assert_eq!(column.ty, crate::contract::SqlType::Text, "{}: a class of a text column", measure.name);
                    let check = column.check.unwrap_or_default();
                    assert!(check.contains(&format!("'{class}'")), "{}: {class} is not one of {check}", measure.name);
                    assert_eq!(measure.aggregate, Aggregate::Count, "{}: a text has no sum", measure.name);
                }
            }
        }
    }

    #[test]
    fn a_class_measure_counts_its_class_in_rust_and_in_sql() {
        let table = crate::stage::tables().find(|t| t.name == "sun").unwrap();
        let measures = StageMeasures::new(table);
        let key = CellKey::of(7, 0, FrameKind::Image);
        let time_of_day = table.column_index("time_of_day").unwrap();
        let altitude = table.column_index("altitude_deg").unwrap();
        let mut deltas = CellDeltas::default();
        let db = rusqlite::Connection::open_in_memory().unwrap();
        db.execute_batch("CREATE TABLE sun (altitude_deg REAL, time_of_day TEXT)").unwrap();
        for (alt, class) in [(-3.0, "dusk"), (-2.0, "dusk"), (-1.0, "dawn"), (20.0, "day"), (-30.0, "night")] {
            let mut values = vec![Value::Null; table.columns.len()];
            values[altitude] = Value::Real(alt);
            values[time_of_day] = Value::Text(class.into());
            deltas.add_row(&measures, key, &values, &[]);
            db.execute("INSERT INTO sun VALUES (?1, ?2)", rusqlite::params![alt, class]).unwrap();
        }
        let cell: Vec<f64> = deltas.cells().next().unwrap().1.to_vec();
        for (i, measure) in table.measures.iter().enumerate() {
            let sql: f64 = db
                .query_row(&format!("SELECT 1.0 * {} FROM sun", measure_sql(table, measure)), [], |row| row.get(0))
                .unwrap();
            assert_eq!(cell[1 + i], sql, "{}", measure.name);
        }
        let column = |name: &str| cell[1 + table.measures.iter().position(|m| m.name == name).unwrap()];
        assert_eq!((column("sun_dusk_frames"), column("sun_dawn_frames"), column("sun_day_frames")), (2.0, 1.0, 1.0));
    }

    #[test]
    fn deltas_count_and_sum_what_passes() {
        let table = crate::stage::tables().find(|t| t.name == "weather").unwrap();
        let mut deltas = CellDeltas::default();
        let measures = StageMeasures::new(table);
        let key = CellKey::of(7, 0, FrameKind::Image);
        let mut values = vec![Value::Null; table.columns.len()];
        let precipitation = table.column_index("precipitation_mm_h").unwrap();
        let temperature = table.column_index("temperature_c").unwrap();
        values[precipitation] = Value::Real(0.5);
        values[temperature] = Value::Real(-2.5);
        deltas.add_row(&measures, key, &values, &[Value::Real(-10.0)]);
        values[precipitation] = Value::Real(0.1);
        values[temperature] = Value::Null;
        deltas.add_row(&measures, key, &values, &[Value::Null]);
        let cell: Vec<f64> = deltas.cells().next().unwrap().1.to_vec();
        let column = |name: &str| cell[1 + table.measures.iter().position(|m| m.name == name).unwrap()];
        assert_eq!(cell[0], 2.0, "rows");
        assert_eq!(column("precipitation_frames"), 2.0);
        assert_eq!(column("rain_frames"), 1.0, "0.1 is not above 0.1");
        assert_eq!(column("temperature_frames"), 1.0);
        assert_eq!(column("temperature_sum"), -2.5);
        assert_eq!(column("precipitation_sun_frames"), 1.0, "the second frame has no sun");
        assert_eq!(column("rainy_night_frames"), 1.0);
    }

    #[test]
    fn rows_go_to_their_claimed_frames_cells_only_where_the_frames_still_lie() {
        let table = crate::stage::tables().find(|t| t.name == "sun").unwrap();
        let measures = StageMeasures::new(table);
        let frame = |frame_id: i64, trip_pk: i64, time_ns: i64| Frame {
            frame_id,
            trip_pk,
            trip_id: "t".into(),
            sensor: "s".into(),
            kind: FrameKind::Image,
            time: crate::timescale::UtcNanos(time_ns),
            lat: None,
            lon: None,
            alt_m: None,
            heading_deg: None,
            path: None,
            upstream: Vec::new(),
        };
        let frames: Vec<Arc<[Frame]>> =
            vec![vec![frame(1, 7, 0), frame(2, 7, HOUR_NS)].into(), vec![frame(3, 8, 0)].into()];
        let values = vec![Value::Null; table.columns.len()];
        let rows = |ids: &[i64]| ids.iter().map(|&id| (id, values.as_slice())).collect::<Vec<_>>();
        let deltas = CellDeltas::of_rows(&measures, rows(&[1, 2, 3]), &frames, |_, _| true).unwrap();
        let cells: Vec<(i64, i64, f64)> =
            deltas.cells_in_order().into_iter().map(|(key, values)| (key.trip_pk, key.hour_start, values[0])).collect();
        assert_eq!(cells, [(7, 0, 1.0), (7, 3600, 1.0), (8, 0, 1.0)]);
        assert_eq!(deltas.trips(), [7, 8]);
        assert!(CellDeltas::of_rows(&measures, rows(&[1, 4]), &frames, |_, _| true).is_none(), "frame 4 unclaimed");
        let moved = |frame_id: i64, key: &CellKey| frame_id != 2 || key.trip_pk == 9;
        assert!(CellDeltas::of_rows(&measures, rows(&[1, 2]), &frames, moved).is_none(), "frame 2 lies elsewhere now");
        assert!(CellDeltas::of_rows(&measures, rows(&[1, 3]), &frames, moved).is_some());
    }
}
