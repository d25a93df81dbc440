//! Ingest: manifests and dataset folders into the catalogue's `frames`. A reader thread
//! parses and validates (CPU), the async side writes batches; a bounded channel between them
//! keeps memory flat however long the manifest is. Dataset adapters produce the same
//! validated rows (one source per sensor index) and go through the same writer.
//!
//! | module | concept |
//! |---|---|
//! | [`manifest`] | reading and validating manifest rows (CSV, JSON Lines) |
//! | [`adapters`] | dataset folders (Pit30M logs, KITTI raw drives) as rows |

pub mod adapters;
pub mod manifest;

use std::path::{Path, PathBuf};

use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use crate::catalogue::{Catalogue, IngestRow, IngestWriter, Rejection};
use crate::progress::{Counter, Progress};
use crate::timescale::TimeBase;
use adapters::{AdapterOptions, Source};
use manifest::{ManifestReader, RowResult};

#[derive(Debug, Clone)]
pub struct IngestOptions {
    pub time_base: TimeBase,
    /// Ingest nothing if any row is rejected.
    pub strict: bool,
    pub batch_size: usize,
    /// What the paths are: manifests, or dataset folders.
    pub source: Source,
    pub adapter: AdapterOptions,
}

impl Default for IngestOptions {
    fn default() -> Self {
        IngestOptions {
            time_base: TimeBase::Unix,
            strict: false,
            batch_size: 10_000,
            source: Source::Manifest,
            adapter: AdapterOptions::default(),
        }
    }
}

/// Validated rows, one at a time: a manifest being read, or an adapter's sensor index.
pub trait RowSource: Send + 'static {
    /// The next row; `None` at the end; `Some(Err)` for an I/O error that ends the source.
    fn next_row(&mut self) -> Option<Result<RowResult, std::io::Error>>;
    /// Progress so far, in the unit of the source's counter (bytes or rows).
    fn position(&self) -> u64;
}

impl RowSource for ManifestReader {
    fn next_row(&mut self) -> Option<Result<RowResult, std::io::Error>> {
        ManifestReader::next_row(self)
    }
    fn position(&self) -> u64 {
        ManifestReader::position(self)
    }
}

/// An adapter's rows, already in memory (one sensor index of one log).
struct AdapterRows {
    rows: std::vec::IntoIter<RowResult>,
    consumed: u64,
}

impl RowSource for AdapterRows {
    fn next_row(&mut self) -> Option<Result<RowResult, std::io::Error>> {
        let row = self.rows.next()?;
        self.consumed += 1;
        Some(Ok(row))
    }
    fn position(&self) -> u64 {
        self.consumed
    }
}

/// What happened to one manifest.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct FileSummary {
    pub file: String,
    pub rows: u64,
    pub inserted: u64,
    pub unchanged: u64,
    pub rejected: u64,
    /// Set when the file could not be read to its end.
    pub error: Option<String>,
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct IngestSummary {
    pub files: Vec<FileSummary>,
    /// False when `--strict` rolled everything back.
    pub kept: bool,
    pub interrupted: bool,
    /// The first rejections, for the report (all are in `rejected_rows`).
    #[serde(skip)]
    pub first_rejections: Vec<Rejection>,
}

impl IngestSummary {
    pub fn rejected(&self) -> u64 {
        self.files.iter().map(|f| f.rejected).sum()
    }
    pub fn inserted(&self) -> u64 {
        self.files.iter().map(|f| f.inserted).sum()
    }
    pub fn file_errors(&self) -> usize {
        self.files.iter().filter(|f| f.error.is_some()).count()
    }
}

const FIRST_REJECTIONS_KEPT: usize = 20;

/// A stretch of a manifest, parsed.
struct Chunk {
    rows: Vec<IngestRow>,
    invalid: Vec<Rejection>,
    position: u64,
}

/// Ingests `paths` in order under run `run_id`.
pub async fn ingest_files(
    catalogue: &Catalogue,
    run_id: i64,
    paths: &[PathBuf],
    options: &IngestOptions,
    progress: &Progress,
    shutdown: &CancellationToken,
) -> anyhow::Result<IngestSummary> {
    let mut writer = IngestWriter::new(catalogue, run_id, options.strict).await?;
    let mut summary = IngestSummary::default();
    for path in paths {
        if shutdown.is_cancelled() {
            summary.interrupted = true;
            break;
        }
        let sources = match options.source {
            Source::Manifest => vec![open_manifest(path, options, progress)],
            dataset => open_dataset(dataset, path, options, progress),
        };
        for (label, source) in sources {
            let file_summary = match source {
                Ok((source, counter)) => {
                    ingest_source(&mut writer, label, source, counter, options, shutdown, &mut summary).await?
                }
                Err(error) => FileSummary { file: label, error: Some(error), ..FileSummary::default() },
            };
            // The summary says it (`FILE: not ingested: why`); a log line too would say it twice.
            if let Some(error) = &file_summary.error {
                tracing::debug!("{error}");
            }
            summary.files.push(file_summary);
        }
    }
    summary.interrupted |= shutdown.is_cancelled();
    // An interrupted strict ingest is not a complete check: keep nothing.
    summary.kept = if options.strict && summary.interrupted {
        writer.abandon().await?;
        false
    } else {
        writer.finish().await?
    };
    Ok(summary)
}

type OpenedSource = Result<(Box<dyn RowSource>, Counter), String>;

fn open_manifest(path: &Path, options: &IngestOptions, progress: &Progress) -> (String, OpenedSource) {
    let file = path.display().to_string();
    let reader = match ManifestReader::open(path, options.time_base) {
        Ok(reader) => reader,
        Err(error) => return (file, Err(error.to_string())),
    };
    if !reader.unknown_columns.is_empty() {
        tracing::warn!(
            "{file}: ignoring column(s) not in the manifest format: {} (known: trip_id, sensor, time, lat, lon, alt_m, heading_deg, path, kind)",
            reader.unknown_columns.join(", ")
        );
    }
    let total_bytes = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    let counter = progress.bytes(&short_name(path), total_bytes);
    (file, Ok((Box::new(reader), counter)))
}

/// One source per sensor index of a dataset folder, and one failed source per problem.
fn open_dataset(
    source: Source,
    folder: &Path,
    options: &IngestOptions,
    progress: &Progress,
) -> Vec<(String, OpenedSource)> {
    let label = folder.display().to_string();
    let found = match adapters::read_folder(source, folder, &options.adapter) {
        Ok(found) => found,
        Err(error) => return vec![(label, Err(error.to_string()))],
    };
    let mut sources: Vec<(String, OpenedSource)> = found.errors.into_iter().map(|e| (label.clone(), Err(e))).collect();
    for sensor in found.sensors {
        let counter = progress.frames(&sensor.sensor, sensor.rows.len() as u64);
        let rows: Box<dyn RowSource> = Box::new(AdapterRows { rows: sensor.rows.into_iter(), consumed: 0 });
        sources.push((sensor.origin, Ok((rows, counter))));
    }
    sources
}

async fn ingest_source(
    writer: &mut IngestWriter,
    file: String,
    mut reader: Box<dyn RowSource>,
    mut counter: Counter,
    options: &IngestOptions,
    shutdown: &CancellationToken,
    summary: &mut IngestSummary,
) -> anyhow::Result<FileSummary> {
    let mut file_summary = FileSummary { file: file.clone(), ..FileSummary::default() };
    let (chunks, mut received) = mpsc::channel::<Result<Chunk, String>>(4);
    let batch_size = options.batch_size.max(1);
    let stop_reading = shutdown.clone();
    let file_for_reader = file.clone();
    let reading = tokio::task::spawn_blocking(move || {
        let mut chunk = Chunk { rows: Vec::with_capacity(batch_size), invalid: Vec::new(), position: 0 };
        while let Some(next) = reader.next_row() {
            match next {
                Ok(Ok(row)) => chunk.rows.push(row),
                Ok(Err((line, reason))) => {
                    chunk.invalid.push(Rejection { file: file_for_reader.clone(), line, reason })
                }
                Err(error) => {
                    let _ = chunks.blocking_send(Err(format!("{file_for_reader}: read error: {error}")));
                    return;
                }
            }
            if chunk.rows.len() + chunk.invalid.len() >= batch_size {
                chunk.position = reader.position();
                let full = std::mem::replace(
                    &mut chunk,
                    Chunk { rows: Vec::with_capacity(batch_size), invalid: Vec::new(), position: 0 },
                );
                if chunks.blocking_send(Ok(full)).is_err() || stop_reading.is_cancelled() {
                    return;
                }
            }
        }
        chunk.position = reader.position();
        let _ = chunks.blocking_send(Ok(chunk));
    });

    while let Some(chunk) = received.recv().await {
        let chunk = match chunk {
            Ok(chunk) => chunk,
            Err(error) => {
                file_summary.error = Some(error);
                break;
            }
        };
        let rows = (chunk.rows.len() + chunk.invalid.len()) as u64;
        let invalid = chunk.invalid;
        file_summary.rejected += invalid.len() as u64;
        remember(summary, &invalid);
        let counts = writer.write_batch(&file, &chunk.rows, invalid).await?;
        file_summary.rows += rows;
        file_summary.inserted += counts.inserted;
        file_summary.unchanged += counts.unchanged;
        file_summary.rejected += counts.conflicts.len() as u64;
        remember(summary, &counts.conflicts);
        counter.advance_to(
            chunk.position,
            counts.inserted + counts.unchanged,
            rows - counts.inserted - counts.unchanged,
        );
        if shutdown.is_cancelled() {
            break;
        }
    }
    drop(received);
    reading.await?;
    // The counter's own line says how many were rejected.
    counter.finish(&format!("{} new, {} already there", file_summary.inserted, file_summary.unchanged));
    Ok(file_summary)
}

fn remember(summary: &mut IngestSummary, rejections: &[Rejection]) {
    let room = FIRST_REJECTIONS_KEPT.saturating_sub(summary.first_rejections.len());
    summary.first_rejections.extend(rejections.iter().take(room).cloned());
}

fn short_name(path: &Path) -> String {
    path.file_name().map_or_else(|| path.display().to_string(), |n| n.to_string_lossy().into_owned())
}
