//! `drivemeta export`: `labels` rows to Parquet or CSV.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use super::{Cli, exit, progress, shutdown_on_signals};
use crate::catalogue::Catalogue;
use crate::export::{ExportError, ExportRequest, Format, PartitionBy, export, export_partitioned};

#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// Output format (default: from --out's extension, .parquet or .csv).
    #[arg(long, value_enum)]
    pub format: Option<Format>,

    /// The file to write (with --partition-by, the folder); refused if it exists, unless
    /// --force; `-` writes to standard output.
    #[arg(long)]
    pub out: PathBuf,

    /// Only rows matching this SQL expression over labels columns, e.g.
    /// "sun_altitude_deg < 10 AND kind = 'image'".
    #[arg(long = "where", value_name = "SQL")]
    pub filter: Option<String>,

    /// Columns to write, comma-separated (default: all labels columns).
    #[arg(long, value_delimiter = ',')]
    pub columns: Vec<String>,

    /// Replace the output file if it exists.
    #[arg(long)]
    pub force: bool,

    /// Write a hive-partitioned folder of Parquet files instead of one file: `trip`
    /// (trip_id=<id>/) or `month` (year=<yyyy>/month=<m>/), read as one dataset by DuckDB,
    /// Polars, pyarrow and pandas, which then open only the partitions a filter names.
    // The text is `--help`'s, where `<id>` is a placeholder, not HTML.
    #[allow(rustdoc::invalid_html_tags)]
    #[arg(long, value_enum, value_name = "KEY")]
    pub partition_by: Option<PartitionBy>,
}

pub async fn execute(cli: &Cli, args: &ExportArgs) -> anyhow::Result<u8> {
    // A usage error, like clap's own: exit 64 before the catalogue is touched.
    let format = match format_of(args) {
        Ok(format) => format,
        Err(problem) => {
            eprintln!("error: {problem}");
            return Ok(exit::USAGE);
        }
    };
    // Checks (and if older and writable, migrates) the catalogue before reading it.
    Catalogue::open_for_reading(&cli.catalogue).await?.close().await;
    let request = ExportRequest {
        catalogue: cli.catalogue.clone(),
        out: args.out.clone(),
        format,
        columns: args.columns.iter().map(|c| c.trim().to_string()).filter(|c| !c.is_empty()).collect(),
        filter: args.filter.clone(),
        force: args.force,
    };
    let cancel = Arc::new(AtomicBool::new(false));
    let shutdown = shutdown_on_signals();
    {
        let cancel = Arc::clone(&cancel);
        tokio::spawn(async move {
            shutdown.cancelled().await;
            cancel.store(true, Ordering::Relaxed);
        });
    }
    let mut counter = progress(cli, 10.0).frames("export", 0);
    let partition_by = args.partition_by;
    let result = tokio::task::spawn_blocking(move || {
        let mut last = None;
        let progress = |done: u64, total: u64| {
            if last.is_none() {
                counter.set_total(total);
            }
            counter.advance_to(done, done - last.unwrap_or(0), 0);
            last = Some(done);
        };
        let outcome = match partition_by {
            Some(by) => export_partitioned(&request, by, &cancel, progress),
            None => export(&request, &cancel, progress).map(|rows| (rows, 1)),
        };
        // An export refused before its first row (a bad column, an output that exists) has no
        // progress to close: the error says it all.
        if last.is_some() {
            counter.finish(if outcome.is_ok() { "done" } else { "stopped" });
        } else {
            counter.clear();
        }
        outcome
    })
    .await?;
    match result {
        // With `--out -` the rows are standard output: the summary goes to standard error.
        Ok((rows, _)) if crate::export::is_stdout(&args.out) => {
            eprintln!("wrote {rows} rows to standard output");
            Ok(exit::OK)
        }
        Ok((rows, files)) if args.partition_by.is_some() => {
            say!("wrote {rows} rows in {files} files under {}", args.out.display());
            Ok(exit::OK)
        }
        Ok((rows, _)) => {
            say!("wrote {rows} rows to {}", args.out.display());
            Ok(exit::OK)
        }
        // The reader took what it wanted and closed the pipe, as `head` does: quietly done.
        Err(ExportError::ReaderGone) => Ok(exit::OK),
        Err(ExportError::Interrupted) => {
            eprintln!("drivemeta: {}", ExportError::Interrupted);
            Ok(exit::INTERRUPTED)
        }
        Err(error) => Err(error.into()),
    }
}

/// `--format`, or the one `--out`'s extension names.
fn format_of(args: &ExportArgs) -> Result<Format, String> {
    if let Some(format) = args.format {
        return Ok(format);
    }
    if args.partition_by.is_some() {
        // A folder of Parquet files; --format csv is refused by the export itself.
        return Ok(Format::Parquet);
    }
    let extension = args.out.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    match extension.as_deref() {
        Some("parquet" | "pq") => Ok(Format::Parquet),
        Some("csv") => Ok(Format::Csv),
        _ => Err(format!(
            "say which format to write: --format parquet or --format csv (--out {} has no .parquet or .csv extension)",
            args.out.display()
        )),
    }
}
