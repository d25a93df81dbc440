//! Export: `labels` rows to Parquet or CSV, streamed (bounded memory however many rows),
//! typed (timestamps as timestamps, booleans as booleans, NULLs as nulls), and atomic: the
//! file is written under a temporary name and renamed only when complete, so an interrupted
//! or failed export never leaves a half-written file under the final name.
//!
//! The catalogue (SQLite or PostgreSQL) is read through a read-only connection: a `--where`
//! expression, in the catalogue's SQL dialect, cannot change it, and one that is not valid
//! SQL is refused before anything is written.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use arrow_array::builder::{
    BooleanBuilder, Float64Builder, Int64Builder, StringBuilder, StringDictionaryBuilder, TimestampNanosecondBuilder,
};
use arrow_array::types::Int32Type;
use arrow_array::{ArrayRef, RecordBatch};
use arrow_schema::{DataType, Field, Schema, TimeUnit};

mod column_order;
mod partition;

pub use partition::{PartitionBy, export_partitioned};

use crate::catalogue::{CatalogueReader, ReadError, labels_columns};
use crate::timescale::UtcNanos;

/// Output formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    Parquet,
    Csv,
}

/// A `labels` column's type in exports: declared by its stage (frames' columns by the
/// catalogue).
use crate::contract::{LabelType as ColumnType, ValueRef};

/// Rows per Arrow batch and per Parquet row group: what bounds memory.
const BATCH_ROWS: usize = 65_536;

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("unknown column(s) {unknown}; labels has: {known}")]
    UnknownColumns { unknown: String, known: String },
    /// A Parquet file with two columns of one name cannot be read by pyarrow or pandas.
    #[error("--columns names {0} twice; name each column once")]
    DuplicateColumn(String),
    #[error("invalid --where expression: {0}")]
    InvalidWhere(String),
    #[error("{0} exists; pass --force to replace it")]
    Exists(PathBuf),
    #[error("export interrupted; nothing was written under the final name")]
    Interrupted,
    #[error(transparent)]
    Read(#[from] ReadError),
    #[error("writing {path}: {message}")]
    Write { path: PathBuf, message: String },
    #[error("{0}")]
    Partitioned(&'static str),
    #[error(
        "trip id {key} is {bytes} bytes, and a trip's folder name holds at most {max} (percent-encoded); nothing was written. Export it with --partition-by month (the trip id stays a column) or without --partition-by"
    )]
    PartitionKeyTooLong { key: String, bytes: usize, max: usize },
    /// Standard output's reader went away before the last row (`--out - | head`).
    #[error("standard output was closed by its reader")]
    ReaderGone,
}

#[derive(Debug, Clone)]
pub struct ExportRequest {
    pub catalogue: crate::catalogue::Location,
    pub out: PathBuf,
    pub format: Format,
    /// Empty: every column.
    pub columns: Vec<String>,
    pub filter: Option<String>,
    pub force: bool,
}

/// What was selected, checked before any file is created.
struct Plan {
    columns: Vec<(&'static str, ColumnType)>,
    /// The select list of `columns`, and the `--where` expression: a partitioned export
    /// queries one trip at a time with them.
    select: Vec<String>,
    filter: Option<String>,
    sql: String,
    count_sql: String,
}

fn plan(request: &ExportRequest, reader: &mut CatalogueReader) -> Result<Plan, ExportError> {
    let labels = labels_columns();
    let columns: Vec<(&'static str, ColumnType)> = if request.columns.is_empty() {
        labels
    } else {
        let mut chosen = Vec::new();
        let mut unknown = Vec::new();
        for (i, name) in request.columns.iter().enumerate() {
            if request.columns[..i].contains(name) {
                return Err(ExportError::DuplicateColumn(name.clone()));
            }
            match labels.iter().find(|(known, _)| known == name) {
                Some(column) => chosen.push(*column),
                None => unknown.push(name.as_str()),
            }
        }
        if !unknown.is_empty() {
            let known: Vec<&str> = labels.iter().map(|(n, _)| *n).collect();
            return Err(ExportError::UnknownColumns { unknown: unknown.join(", "), known: known.join(", ") });
        }
        chosen
    };
    let select: Vec<String> = columns
        .iter()
        .map(|(name, kind)| match kind {
            // The exact nanoseconds, not the text.
            ColumnType::Timestamp => "(SELECT time_ns FROM frames WHERE frames.frame_id = labels.frame_id)".to_string(),
            _ => format!("labels.{name}"),
        })
        .collect();
    let filter = request.filter.as_deref().map(|f| format!("WHERE ({f})")).unwrap_or_default();
    let sql = format!("SELECT {} FROM labels {filter} ORDER BY labels.frame_id", select.join(", "));
    let count_sql = format!("SELECT count(*) FROM labels {filter}");
    // Compiling is enough to reject what is not one valid expression.
    if let Err(error) = reader.check(&sql) {
        return Err(match &request.filter {
            Some(_) => ExportError::InvalidWhere(error.database_message()),
            None => ExportError::Read(error),
        });
    }
    Ok(Plan { columns, select, filter: request.filter.clone(), sql, count_sql })
}

/// The file written while exporting (or reporting), renamed over the final name at the end.
pub(crate) fn temporary_path(out: &Path) -> PathBuf {
    let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    out.with_file_name(format!(".{name}.partial-{}", std::process::id()))
}

/// Exports; `progress(rows_done, rows_total)` is called per batch; `cancel` stops early.
/// Blocking (see [`CatalogueReader`]).
pub fn export(
    request: &ExportRequest,
    cancel: &AtomicBool,
    mut progress: impl FnMut(u64, u64),
) -> Result<u64, ExportError> {
    let mut reader = CatalogueReader::open(&request.catalogue)?;
    let plan = plan(request, &mut reader)?;
    if is_stdout(&request.out) {
        let total = reader.integer(&plan.count_sql)?;
        let closed = Arc::new(AtomicBool::new(false));
        let stdout = Output::Stdout(std::io::stdout(), Arc::clone(&closed));
        let written = write_rows(request.format, &mut reader, &plan, stdout, &request.out, cancel, |done| {
            progress(done, total as u64)
        });
        // `export --out - | head`: the reader has what it wanted; not a failed export.
        return match written {
            Err(ExportError::Write { .. }) if closed.load(Ordering::Relaxed) => Err(ExportError::ReaderGone),
            other => other,
        };
    }
    if request.out.exists() && !request.force {
        return Err(ExportError::Exists(request.out.clone()));
    }
    let total = reader.integer(&plan.count_sql)?;
    let temporary = temporary_path(&request.out);
    let file =
        File::create(&temporary).map_err(|e| ExportError::Write { path: temporary.clone(), message: e.to_string() })?;
    let written = write_rows(request.format, &mut reader, &plan, Output::File(file), &temporary, cancel, |done| {
        progress(done, total as u64)
    });
    match written {
        Ok(rows) => {
            std::fs::rename(&temporary, &request.out)
                .map_err(|e| ExportError::Write { path: request.out.clone(), message: e.to_string() })?;
            Ok(rows)
        }
        Err(error) => {
            let _ = std::fs::remove_file(&temporary);
            Err(error)
        }
    }
}

/// Writes the plan's rows to `file` (`path` names it in messages).
fn write_rows(
    format: Format,
    reader: &mut CatalogueReader,
    plan: &Plan,
    file: Output,
    path: &Path,
    cancel: &AtomicBool,
    mut progress: impl FnMut(u64),
) -> Result<u64, ExportError> {
    let write_error = |message: String| ExportError::Write { path: path.to_path_buf(), message };
    let mut sink: Box<dyn Sink> = match format {
        Format::Parquet => Box::new(ParquetSink::new(file, &plan.columns).map_err(write_error)?),
        Format::Csv => Box::new(CsvSink::new(file, &plan.columns).map_err(write_error)?),
    };
    let mut done = 0_u64;
    reader.for_each_row(&plan.sql, |row| {
        sink.push(row).map_err(write_error)?;
        done += 1;
        if done.is_multiple_of(BATCH_ROWS as u64) {
            sink.flush_batch().map_err(write_error)?;
            progress(done);
            if cancel.load(Ordering::Relaxed) {
                return Err(ExportError::Interrupted);
            }
        }
        Ok(())
    })?;
    sink.finish().map_err(write_error)?;
    progress(done);
    Ok(done)
}

/// Where the rows go: a file (renamed into place at the end), or standard output (`--out -`).
enum Output {
    File(File),
    /// Standard output, and whether its reader has gone (a broken pipe: `| head`).
    Stdout(std::io::Stdout, Arc<AtomicBool>),
}

impl Write for Output {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        match self {
            Output::File(file) => file.write(bytes),
            Output::Stdout(stdout, closed) => stdout.write(bytes).inspect_err(|e| {
                if e.kind() == std::io::ErrorKind::BrokenPipe {
                    closed.store(true, Ordering::Relaxed);
                }
            }),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        match self {
            Output::File(file) => file.flush(),
            Output::Stdout(stdout, closed) => stdout.flush().inspect_err(|e| {
                if e.kind() == std::io::ErrorKind::BrokenPipe {
                    closed.store(true, Ordering::Relaxed);
                }
            }),
        }
    }
}

impl Output {
    /// Everything written is durable (a file) or handed on (standard output).
    fn sync(&mut self) -> std::io::Result<()> {
        match self {
            Output::File(file) => file.sync_all(),
            Output::Stdout(stdout, _) => stdout.flush(),
        }
    }
}

/// Whether `--out` names standard output.
pub fn is_stdout(out: &Path) -> bool {
    out.as_os_str() == "-"
}

trait Sink {
    fn push(&mut self, row: &[ValueRef<'_>]) -> Result<(), String>;
    fn flush_batch(&mut self) -> Result<(), String>;
    fn finish(self: Box<Self>) -> Result<(), String>;
}

enum Builder {
    Integer(Int64Builder),
    Real(Float64Builder),
    Text(StringBuilder),
    Category(StringDictionaryBuilder<Int32Type>),
    Boolean(BooleanBuilder),
    Timestamp(TimestampNanosecondBuilder),
}

struct ParquetSink {
    writer: parquet::arrow::ArrowWriter<FooterHold<BufWriter<Output>>>,
    schema: Arc<Schema>,
    builders: Vec<Builder>,
    kinds: Vec<ColumnType>,
}

fn arrow_type(kind: ColumnType) -> DataType {
    match kind {
        ColumnType::Integer => DataType::Int64,
        ColumnType::Real => DataType::Float64,
        ColumnType::Text => DataType::Utf8,
        ColumnType::Category => DataType::Dictionary(Box::new(DataType::Int32), Box::new(DataType::Utf8)),
        ColumnType::Boolean => DataType::Boolean,
        ColumnType::Timestamp => DataType::Timestamp(TimeUnit::Nanosecond, Some("UTC".into())),
    }
}

fn new_builder(kind: ColumnType) -> Builder {
    match kind {
        ColumnType::Integer => Builder::Integer(Int64Builder::with_capacity(BATCH_ROWS)),
        ColumnType::Real => Builder::Real(Float64Builder::with_capacity(BATCH_ROWS)),
        ColumnType::Text => Builder::Text(StringBuilder::with_capacity(BATCH_ROWS, BATCH_ROWS * 16)),
        ColumnType::Category => Builder::Category(StringDictionaryBuilder::new()),
        ColumnType::Boolean => Builder::Boolean(BooleanBuilder::with_capacity(BATCH_ROWS)),
        ColumnType::Timestamp => {
            Builder::Timestamp(TimestampNanosecondBuilder::with_capacity(BATCH_ROWS).with_timezone("UTC"))
        }
    }
}

/// An integer, real or NULL cell; anything else is a catalogue inconsistency.
fn integer(value: ValueRef<'_>) -> Result<Option<i64>, String> {
    match value {
        ValueRef::Null => Ok(None),
        ValueRef::Integer(v) => Ok(Some(v)),
        other => Err(format!("expected an integer, found {}", other.kind())),
    }
}

fn real(value: ValueRef<'_>) -> Result<Option<f64>, String> {
    match value {
        ValueRef::Null => Ok(None),
        ValueRef::Real(v) => Ok(Some(v)),
        ValueRef::Integer(v) => Ok(Some(v as f64)),
        other => Err(format!("expected a number, found {}", other.kind())),
    }
}

fn text(value: ValueRef<'_>) -> Result<Option<&str>, String> {
    match value {
        ValueRef::Null => Ok(None),
        ValueRef::Text(bytes) => std::str::from_utf8(bytes).map(Some).map_err(|e| e.to_string()),
        other => Err(format!("expected text, found {}", other.kind())),
    }
}

impl ParquetSink {
    fn new(file: Output, columns: &[(&'static str, ColumnType)]) -> Result<ParquetSink, String> {
        let fields: Vec<Field> =
            columns.iter().map(|(name, kind)| Field::new(*name, arrow_type(*kind), true)).collect();
        let schema = Arc::new(Schema::new(fields));
        let properties = parquet::file::properties::WriterProperties::builder()
            .set_compression(parquet::basic::Compression::SNAPPY)
            .set_max_row_group_row_count(Some(BATCH_ROWS * 2))
            .build();
        let output = FooterHold { inner: BufWriter::new(file), held: None };
        let writer = parquet::arrow::ArrowWriter::try_new(output, Arc::clone(&schema), Some(properties))
            .map_err(|e| e.to_string())?;
        Ok(ParquetSink {
            writer,
            schema,
            builders: columns.iter().map(|(_, kind)| new_builder(*kind)).collect(),
            kinds: columns.iter().map(|(_, kind)| *kind).collect(),
        })
    }
}

impl Sink for ParquetSink {
    fn push(&mut self, row: &[ValueRef<'_>]) -> Result<(), String> {
        for (&value, builder) in row.iter().zip(self.builders.iter_mut()) {
            match builder {
                Builder::Integer(b) => b.append_option(integer(value)?),
                Builder::Real(b) => b.append_option(real(value)?),
                Builder::Text(b) => b.append_option(text(value)?),
                Builder::Category(b) => b.append_option(text(value)?),
                Builder::Boolean(b) => b.append_option(integer(value)?.map(|v| v != 0)),
                Builder::Timestamp(b) => b.append_option(integer(value)?),
            }
        }
        Ok(())
    }

    fn flush_batch(&mut self) -> Result<(), String> {
        let arrays: Vec<ArrayRef> = self
            .builders
            .iter_mut()
            .map(|builder| -> ArrayRef {
                match builder {
                    Builder::Integer(b) => Arc::new(b.finish()),
                    Builder::Real(b) => Arc::new(b.finish()),
                    Builder::Text(b) => Arc::new(b.finish()),
                    Builder::Category(b) => Arc::new(b.finish()),
                    Builder::Boolean(b) => Arc::new(b.finish()),
                    Builder::Timestamp(b) => Arc::new(b.finish()),
                }
            })
            .collect();
        if arrays.first().is_none_or(|a| a.is_empty()) {
            return Ok(());
        }
        let batch = RecordBatch::try_new(Arc::clone(&self.schema), arrays).map_err(|e| e.to_string())?;
        self.writer.write(&batch).map_err(|e| e.to_string())
    }

    fn finish(mut self: Box<Self>) -> Result<(), String> {
        self.flush_batch()?;
        debug_assert_eq!(self.kinds.len(), self.builders.len());
        // Everything from here on (the rest of the last row group, the page indexes and the
        // footer) is held, so that the footer can be amended before it is written.
        self.writer.flush().map_err(|e| e.to_string())?;
        self.writer.inner_mut().held = Some(Vec::new());
        let held = self.writer.into_inner().map_err(|e| e.to_string())?;
        let mut output = held.finish()?.into_inner().map_err(|e| e.to_string())?;
        output.sync().map_err(|e| e.to_string())
    }
}

/// A writer that passes bytes on until asked to hold them, for a Parquet file's end: the
/// footer is known only once the writer has written it, and standard output cannot seek back.
struct FooterHold<W: Write> {
    inner: W,
    held: Option<Vec<u8>>,
}

impl<W: Write> Write for FooterHold<W> {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        match &mut self.held {
            Some(held) => {
                held.extend_from_slice(bytes);
                Ok(bytes.len())
            }
            None => self.inner.write(bytes),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        match self.held {
            Some(_) => Ok(()),
            None => self.inner.flush(),
        }
    }
}

impl<W: Write> FooterHold<W> {
    /// Writes what was held, its footer's float column orders amended
    /// (`column_order::relabel_float_columns`), and returns the writer.
    fn finish(mut self) -> Result<W, String> {
        let mut held = self.held.take().unwrap_or_default();
        let footer = column_order::footer_range(&held).ok_or("the Parquet writer left no whole footer")?;
        column_order::relabel_float_columns(&mut held[footer])?;
        self.inner.write_all(&held).map_err(|e| e.to_string())?;
        self.inner.flush().map_err(|e| e.to_string())?;
        Ok(self.inner)
    }
}

struct CsvSink {
    writer: csv::Writer<BufWriter<Output>>,
    kinds: Vec<ColumnType>,
    record: Vec<String>,
}

impl CsvSink {
    fn new(file: Output, columns: &[(&'static str, ColumnType)]) -> Result<CsvSink, String> {
        let mut writer = csv::Writer::from_writer(BufWriter::new(file));
        writer.write_record(columns.iter().map(|(name, _)| *name)).map_err(|e| e.to_string())?;
        Ok(CsvSink {
            writer,
            kinds: columns.iter().map(|(_, k)| *k).collect(),
            record: vec![String::new(); columns.len()],
        })
    }
}

impl Sink for CsvSink {
    fn push(&mut self, row: &[ValueRef<'_>]) -> Result<(), String> {
        for (i, kind) in self.kinds.iter().enumerate() {
            let value = row[i];
            let cell = &mut self.record[i];
            cell.clear();
            // NULL is an empty field; reals keep full precision (shortest round-trip form).
            match kind {
                ColumnType::Integer => {
                    if let Some(v) = integer(value)? {
                        *cell = v.to_string();
                    }
                }
                ColumnType::Real => {
                    if let Some(v) = real(value)? {
                        *cell = v.to_string();
                    }
                }
                ColumnType::Text | ColumnType::Category => cell.push_str(text(value)?.unwrap_or("")),
                ColumnType::Boolean => {
                    if let Some(v) = integer(value)? {
                        cell.push_str(if v != 0 { "true" } else { "false" });
                    }
                }
                ColumnType::Timestamp => {
                    if let Some(v) = integer(value)? {
                        *cell = UtcNanos(v).to_string();
                    }
                }
            }
        }
        self.writer.write_record(&self.record).map_err(|e| e.to_string())
    }

    fn flush_batch(&mut self) -> Result<(), String> {
        Ok(())
    }

    fn finish(self: Box<Self>) -> Result<(), String> {
        let buffered = self.writer.into_inner().map_err(|e| e.to_string())?;
        let mut output = buffered.into_inner().map_err(|e| e.to_string())?;
        output.sync().map_err(|e| e.to_string())
    }
}
