//! A stage's output table, declared once in the stage's module: its typed columns, which of
//! them the `labels` view shows (and under what name), and the upstream columns the stage
//! reads. Everything else comes from the declaration ([`crate::catalogue`] builds each of
//! these from [`TABLES`](crate::stage::TABLES)): the table itself on a new catalogue (both
//! SQL dialects), the `labels` view, `catalogue copy`'s column list, the export schema and the
//! claim's joins for [`StageTable::needs`].
//!
//! Every stage table starts with `frame_id` (the frame, primary key), `config_id` (the stage
//! configuration the row was computed with) and `run_id` (the run that wrote it); a declaration
//! lists only the columns after them.

use super::Value;

/// A column's SQL type, written as each dialect spells it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SqlType {
    Integer,
    Real,
    Text,
    /// Text holding a JSON document (checked as such by the database).
    Json,
    Blob,
}

/// A `labels` column's type in exports (Parquet, CSV).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LabelType {
    Integer,
    Real,
    Text,
    /// Text of a fixed set of values (a `CHECK ... IN` list): exported as a Parquet
    /// dictionary column, which DuckDB, Polars and pandas read as categories.
    Category,
    /// A 0/1 integer column exported as a boolean.
    Boolean,
    /// The frame's time (`time_utc`, exported from its nanoseconds).
    Timestamp,
}

/// How a column appears in the `labels` view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Label {
    pub name: &'static str,
    pub ty: LabelType,
    /// How `drivemeta report` shows it.
    pub shown: Shown,
    /// The `labels` view's generation that added it ([`Column::since`]): 0 for the labels the
    /// view had when it landed.
    pub since: u32,
}

/// A label's title and unit in the report, and its axis where the values have a fixed
/// domain (a percentage, the sun's altitude), so that reports of different catalogues
/// compare at a glance. Without a domain the axis follows the values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shown {
    pub title: Option<&'static str>,
    pub unit: Option<&'static str>,
    pub domain: Option<(f64, f64)>,
    /// Angles in degrees, where 359 and 1 are 2 apart: the report gives their circular mean
    /// and spread (an arithmetic mean of a north-facing set would say south).
    pub circular: bool,
}

impl Shown {
    const NONE: Shown = Shown { title: None, unit: None, domain: None, circular: false };
}

/// One column of a stage table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Column {
    pub name: &'static str,
    pub ty: SqlType,
    /// `NOT NULL`.
    pub required: bool,
    /// A condition in SQL both dialects read (`share BETWEEN 0 AND 100`,
    /// `length(code) = 7`), checked by the database: `CHECK (<condition>)`.
    pub check: Option<&'static str>,
    /// Shown in `labels` under this name; `None`: only in the stage table.
    pub label: Option<Label>,
}

impl Column {
    const fn new(name: &'static str, ty: SqlType) -> Column {
        Column { name, ty, required: false, check: None, label: None }
    }
    pub const fn integer(name: &'static str) -> Column {
        Column::new(name, SqlType::Integer)
    }
    pub const fn real(name: &'static str) -> Column {
        Column::new(name, SqlType::Real)
    }
    pub const fn text(name: &'static str) -> Column {
        Column::new(name, SqlType::Text)
    }
    pub const fn json(name: &'static str) -> Column {
        Column::new(name, SqlType::Json)
    }
    pub const fn blob(name: &'static str) -> Column {
        Column::new(name, SqlType::Blob)
    }
    /// `NOT NULL`.
    pub const fn required(self) -> Column {
        Column { required: true, ..self }
    }
    /// `CHECK (<condition>)`. A set of three or more values is written `x = 'a' OR x = 'b'
    /// OR ...`, not `x IN ('a', 'b', ...)`: SQLite checks such an `IN` list through a
    /// temporary index it builds for every row inserted (measured: 1.5 µs a row for each
    /// such column, against 0.1 µs for the comparisons; a list of two is compared directly).
    pub const fn check(self, condition: &'static str) -> Column {
        Column { check: Some(condition), ..self }
    }
    /// Shown in `labels` as `name`, exported with the column's own type.
    pub const fn label(self, name: &'static str) -> Column {
        let ty = match self.ty {
            SqlType::Integer => LabelType::Integer,
            SqlType::Real => LabelType::Real,
            SqlType::Text | SqlType::Json | SqlType::Blob => LabelType::Text,
        };
        Column { label: Some(Label { name, ty, shown: Shown::NONE, since: 0 }), ..self }
    }
    /// Shown in `labels` as `name`, a 0/1 column exported as a boolean.
    pub const fn flag_label(self, name: &'static str) -> Column {
        Column { label: Some(Label { name, ty: LabelType::Boolean, shown: Shown::NONE, since: 0 }), ..self }
    }
    /// The label is a category (after [`Column::label`] on a text column with a `CHECK ...
    /// IN` list): [`LabelType::Category`].
    pub const fn category(self) -> Column {
        match self.label {
            Some(label) if matches!(self.ty, SqlType::Text) => {
                Column { label: Some(Label { ty: LabelType::Category, ..label }), ..self }
            }
            _ => panic!("category() describes a text label: call label() on a text column first"),
        }
    }
    /// The label's title and unit in the report (after [`Column::label`]).
    pub const fn titled(self, title: &'static str, unit: &'static str) -> Column {
        match self.label {
            Some(label) => {
                let shown = Shown { title: Some(title), unit: Some(unit), ..label.shown };
                Column { label: Some(Label { shown, ..label }), ..self }
            }
            None => panic!("titled() describes a label: call label() first"),
        }
    }
    /// A label added to `labels` after the view landed (after [`Column::label`]): the view
    /// lists labels by generation, then by stage, so that a new label comes after every
    /// existing column. PostgreSQL's `CREATE OR REPLACE VIEW` can only append columns, and it
    /// is what keeps the views analysts built on `labels`; a label put among the old ones
    /// would make the catalogue drop `labels`, which the server refuses while such a view
    /// depends on it. Generation 1: the conditions (sun and weather stage version 2).
    pub const fn since(self, generation: u32) -> Column {
        match self.label {
            Some(label) => Column { label: Some(Label { since: generation, ..label }), ..self },
            None => panic!("since() describes a label: call label() first"),
        }
    }
    /// The values are angles in degrees (after [`Column::label`]): [`Shown::circular`].
    pub const fn circular(self) -> Column {
        match self.label {
            Some(label) => {
                let shown = Shown { circular: true, ..label.shown };
                Column { label: Some(Label { shown, ..label }), ..self }
            }
            None => panic!("circular() describes a label: call label() first"),
        }
    }
    /// The values' fixed domain, the report's axis (after [`Column::label`]).
    pub const fn domain(self, low: f64, high: f64) -> Column {
        match self.label {
            Some(label) => {
                let shown = Shown { domain: Some((low, high)), ..label.shown };
                Column { label: Some(Label { shown, ..label }), ..self }
            }
            None => panic!("domain() describes a label: call label() first"),
        }
    }
}

/// A column of an earlier stage's table that a stage reads for each frame (the weather
/// stage's computed UV index needs the sun's altitude): the claim joins it, and the frame
/// carries its value in [`Frame::upstream`](super::Frame::upstream), in the order
/// of [`StageTable::needs`]. NULL where the earlier stage has no row for the frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Need {
    pub table: &'static str,
    pub column: &'static str,
}

/// A condition on a value, for [`Measure`]s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Test {
    /// The value is not NULL (every measure's value must be; this adds nothing else).
    NotNull,
    /// `value < x`.
    Below(f64),
    /// `value > x`.
    Above(f64),
    /// `value = 'text'`: one class of a category column (`time_of_day = 'dusk'`). The text
    /// is written into SQL as a literal: letters, digits and `_` only (checked by the
    /// rollup's tests over every declared measure).
    Is(&'static str),
}

impl Test {
    /// Whether `value` passes (NULL never does; a number never is a text, nor a text a number).
    /// Inlined: the writer tests every measure of every row it writes.
    #[inline]
    pub fn passes(self, value: Option<&Value>) -> bool {
        let number = match value {
            Some(Value::Real(x)) => Some(*x),
            Some(Value::Integer(i)) => Some(*i as f64),
            _ => None,
        };
        match (self, value) {
            (_, None | Some(Value::Null)) => false,
            (Test::NotNull, Some(_)) => true,
            (Test::Below(x), _) => number.is_some_and(|v| v < x),
            (Test::Above(x), _) => number.is_some_and(|v| v > x),
            (Test::Is(text), Some(Value::Text(value))) => value.as_ref() == text,
            (Test::Is(_), Some(_)) => false,
        }
    }
}

/// Count or sum.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Aggregate {
    /// Rows whose value is not NULL and pass the tests.
    Count,
    /// The values of those rows (0 when none).
    Sum,
}

/// A number the catalogue keeps per cell of `label_cells` (trip, UTC hour, kind), so that
/// analyses over the whole fleet read thousands of cells instead of millions of frames
/// ([`crate::catalogue`]'s rollup). Over a column of the stage's table, optionally only the
/// rows whose value passes a test, and whose needed upstream value (an index into
/// [`StageTable::needs`]) passes another: `rainy_night_frames` is the weather rows above
/// 0.1 mm/h whose frame's sun is below -6 degrees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measure {
    pub name: &'static str,
    pub aggregate: Aggregate,
    pub column: &'static str,
    pub test: Test,
    pub upstream: Option<(usize, Test)>,
}

impl Measure {
    /// The rows with a value in `column`.
    pub const fn count(name: &'static str, column: &'static str) -> Measure {
        Measure { name, aggregate: Aggregate::Count, column, test: Test::NotNull, upstream: None }
    }
    /// The sum of `column`'s values.
    pub const fn sum(name: &'static str, column: &'static str) -> Measure {
        Measure { name, aggregate: Aggregate::Sum, column, test: Test::NotNull, upstream: None }
    }
    /// Only values below `x`.
    pub const fn below(self, x: f64) -> Measure {
        Measure { test: Test::Below(x), ..self }
    }
    /// Only values above `x`.
    pub const fn above(self, x: f64) -> Measure {
        Measure { test: Test::Above(x), ..self }
    }
    /// Only the rows of one class of a category column.
    pub const fn is(self, class: &'static str) -> Measure {
        Measure { test: Test::Is(class), ..self }
    }
    /// Only rows whose needed upstream value `need` passes `test`.
    pub const fn with_upstream(self, need: usize, test: Test) -> Measure {
        Measure { upstream: Some((need, test)), ..self }
    }
}

/// A stage's output table: `frame_id, config_id, run_id`, then `columns`.
#[derive(Debug, PartialEq)]
pub struct StageTable {
    pub name: &'static str,
    pub columns: &'static [Column],
    pub needs: &'static [Need],
    /// What the rollup keeps per cell for this stage, besides its row count.
    pub measures: &'static [Measure],
    /// Indexes the recipes walk (made with the table, or added to a catalogue that lacks them).
    pub indexes: &'static [Index],
}

/// An index of a stage table, declared with it: usually a partial index over the rows a
/// listing recipe pages through, in frame order (the snowy frames), so that a page costs the
/// rows it returns, not a scan of the table; only the rows it covers cost the writers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Index {
    pub name: &'static str,
    /// The indexed columns, as SQL (`frame_id`).
    pub columns: &'static str,
    /// The rows it covers, in SQL both dialects read (`condition = 'snow'`); `None`: all.
    pub rows: Option<&'static str>,
}

impl Index {
    /// An index of `columns` over the rows where `rows` holds.
    pub const fn partial(name: &'static str, columns: &'static str, rows: &'static str) -> Index {
        Index { name, columns, rows: Some(rows) }
    }

    /// Its `CREATE INDEX` on `table` (both dialects).
    pub fn create_sql(&self, table: &str) -> String {
        let rows = self.rows.map(|rows| format!(" WHERE {rows}")).unwrap_or_default();
        format!("CREATE INDEX IF NOT EXISTS {} ON {table} ({}){rows}", self.name, self.columns)
    }
}

impl StageTable {
    /// The columns' names, in order (the order of a stage row's values).
    pub fn column_names(&self) -> impl Iterator<Item = &'static str> + '_ {
        self.columns.iter().map(|c| c.name)
    }

    /// The position of a column among [`StageTable::columns`].
    pub fn column_index(&self, name: &str) -> Option<usize> {
        self.columns.iter().position(|c| c.name == name)
    }

    /// The labelled columns, in order.
    pub fn labels(&self) -> impl Iterator<Item = (&'static Column, Label)> + '_ {
        self.columns.iter().filter_map(|c| c.label.map(|label| (c, label)))
    }

    /// The column named `name`, found when drivemeta is compiled: write it in a `const`
    /// (`const ALTITUDE: ColumnRef = SUN_TABLE.column("altitude_deg");`), and a name the
    /// declaration lacks does not compile.
    pub const fn column(&'static self, name: &str) -> ColumnRef {
        let mut index = 0;
        while index < self.columns.len() {
            if same_text(self.columns[index].name, name) {
                return ColumnRef { table: self, index };
            }
            index += 1;
        }
        panic!("the stage's table declares no column of that name");
    }

    /// An empty row of this table, to fill by column ([`RowBuilder::set`]).
    pub fn row(&'static self) -> RowBuilder {
        debug_assert!(self.columns.len() <= 128, "{}: a row builder tracks at most 128 columns", self.name);
        RowBuilder { table: self, values: vec![Value::Null; self.columns.len()], set: 0 }
    }
}

/// `a == b`, in a `const fn`.
const fn same_text(a: &str, b: &str) -> bool {
    let (a, b) = (a.as_bytes(), b.as_bytes());
    if a.len() != b.len() {
        return false;
    }
    let mut i = 0;
    while i < a.len() {
        if a[i] != b[i] {
            return false;
        }
        i += 1;
    }
    true
}

/// A column of a declared table, by name ([`StageTable::column`]): what a stage sets a value
/// of its row through, so that a value cannot land in a neighbour's column by its position.
#[derive(Debug, Clone, Copy)]
pub struct ColumnRef {
    table: &'static StageTable,
    index: usize,
}

impl ColumnRef {
    /// The column's declaration.
    pub fn column(&self) -> &'static Column {
        &self.table.columns[self.index]
    }
}

/// A stage row being filled column by column. In debug builds (the tests) it checks that
/// each value suits its column's type (a text in a `REAL` column, a NULL in a `NOT NULL`
/// one), that no column is set twice and that every column is set before [`Self::finish`]:
/// a row built wrong fails its stage's tests instead of reaching the catalogue.
#[derive(Debug, Clone)]
pub struct RowBuilder {
    table: &'static StageTable,
    values: Vec<Value>,
    /// Which columns are set, one bit each.
    set: u128,
}

impl RowBuilder {
    /// Sets `column` to `value`.
    pub fn set(&mut self, column: ColumnRef, value: impl Into<Value>) -> &mut RowBuilder {
        let value = value.into();
        debug_assert!(std::ptr::eq(column.table, self.table), "{}: a column of {}", self.table.name, column.table.name);
        debug_assert!(
            suits(column.column(), &value),
            "{}.{}: {value:?} does not suit it",
            self.table.name,
            column.column().name
        );
        debug_assert!(self.set & (1 << column.index) == 0, "{}.{} set twice", self.table.name, column.column().name);
        self.set |= 1 << column.index;
        self.values[column.index] = value;
        self
    }

    /// The row's values, in the declaration's order (what [`super::FrameOutcome::Done`]
    /// carries).
    pub fn finish(self) -> Vec<Value> {
        debug_assert!(
            self.set.count_ones() as usize == self.values.len(),
            "{}: columns never set: {}",
            self.table.name,
            (self.table.columns.iter().enumerate())
                .filter(|(i, _)| self.set & (1 << i) == 0)
                .map(|(_, c)| c.name)
                .collect::<Vec<_>>()
                .join(", ")
        );
        self.values
    }
}

/// Whether `value` may be stored in `column`: its SQL type, or NULL where it may be.
fn suits(column: &Column, value: &Value) -> bool {
    match (column.ty, value) {
        (_, Value::Null) => !column.required,
        (SqlType::Integer, Value::Integer(_)) | (SqlType::Real, Value::Real(_)) | (SqlType::Blob, Value::Blob(_)) => {
            true
        }
        (SqlType::Text | SqlType::Json, Value::Text(_)) => true,
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tests_pass_what_they_say() {
        let text = Value::Text("dusk".into());
        assert!(Test::Is("dusk").passes(Some(&text)));
        assert!(!Test::Is("dawn").passes(Some(&text)));
        assert!(!Test::Is("1").passes(Some(&Value::Integer(1))));
        assert!(!Test::Below(1.0).passes(Some(&text)));
        assert!(Test::Below(1.0).passes(Some(&Value::Integer(0))) && !Test::Below(1.0).passes(Some(&Value::Real(1.0))));
        assert!(Test::Above(1.0).passes(Some(&Value::Real(1.5))) && !Test::Above(1.0).passes(Some(&Value::Real(1.0))));
        assert!(Test::NotNull.passes(Some(&text)) && !Test::NotNull.passes(Some(&Value::Null)));
        assert!(!Test::NotNull.passes(None));
    }

    static TABLE: StageTable = StageTable {
        name: "t",
        columns: &[Column::real("share").required(), Column::text("note"), Column::integer("count")],
        needs: &[],
        measures: &[],
        indexes: &[],
    };
    const SHARE: ColumnRef = TABLE.column("share");
    const NOTE: ColumnRef = TABLE.column("note");
    const COUNT: ColumnRef = TABLE.column("count");

    #[test]
    fn a_row_is_built_by_column_name_in_the_declarations_order() {
        let mut row = TABLE.row();
        row.set(COUNT, Value::Integer(3)).set(NOTE, Value::Null).set(SHARE, Value::Real(0.5));
        assert_eq!(row.finish(), vec![Value::Real(0.5), Value::Null, Value::Integer(3)]);
        assert_eq!((SHARE.column().name, COUNT.column().name), ("share", "count"));
    }

    #[test]
    #[should_panic(expected = "t.share: Text(\"0.5\") does not suit it")]
    fn a_value_of_the_wrong_type_is_refused() {
        TABLE.row().set(SHARE, Value::Text("0.5".into()));
    }

    #[test]
    #[should_panic(expected = "t.share: Null does not suit it")]
    fn a_null_in_a_required_column_is_refused() {
        TABLE.row().set(SHARE, Value::Null);
    }

    #[test]
    #[should_panic(expected = "t: columns never set: note, count")]
    fn a_row_with_a_column_never_set_is_refused() {
        let mut row = TABLE.row();
        row.set(SHARE, Value::Real(1.0));
        row.finish();
    }

    #[test]
    #[should_panic(expected = "t.count set twice")]
    fn a_column_set_twice_is_refused() {
        TABLE.row().set(COUNT, Value::Integer(1)).set(COUNT, Value::Integer(2));
    }

    #[test]
    fn an_index_is_created_once_over_the_rows_it_names() {
        assert_eq!(
            Index::partial("weather_snowy", "frame_id", "condition = 'snow'").create_sql("weather"),
            "CREATE INDEX IF NOT EXISTS weather_snowy ON weather (frame_id) WHERE condition = 'snow'"
        );
        let all = Index { name: "i", columns: "a, b", rows: None };
        assert_eq!(all.create_sql("t"), "CREATE INDEX IF NOT EXISTS i ON t (a, b)");
    }

    #[test]
    fn builders_set_what_they_say() {
        const C: Column = Column::real("share")
            .required()
            .check("share BETWEEN 0 AND 1")
            .label("x_share")
            .titled("Share", "0 to 1")
            .domain(0.0, 1.0);
        assert_eq!(
            C,
            Column {
                name: "share",
                ty: SqlType::Real,
                required: true,
                check: Some("share BETWEEN 0 AND 1"),
                label: Some(Label {
                    name: "x_share",
                    ty: LabelType::Real,
                    shown: Shown {
                        title: Some("Share"),
                        unit: Some("0 to 1"),
                        domain: Some((0.0, 1.0)),
                        circular: false,
                    },
                    since: 0,
                }),
            }
        );
        assert_eq!(Column::text("t").label("t").since(1).label.unwrap().since, 1);
        assert_eq!(Column::real("r").label("r").label.unwrap().shown, Shown::NONE);
        assert_eq!(Column::integer("f").flag_label("g").label.unwrap().ty, LabelType::Boolean);
        assert_eq!(Column::json("j").label("j").label.unwrap().ty, LabelType::Text);
        assert_eq!(Column::text("c").label("c").category().label.unwrap().ty, LabelType::Category);
        assert!(!Column::text("t").required && Column::text("t").label.is_none());
    }
}
