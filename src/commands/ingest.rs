//! `drivemeta ingest`: manifests into the catalogue.

use std::path::PathBuf;

use super::exit::Outcome;
use super::{Cli, progress, shutdown_on_signals};
use crate::catalogue::Catalogue;
use crate::ingest::adapters::{AdapterOptions, Source};
use crate::ingest::{IngestOptions, ingest_files};
use crate::timescale::TimeBase;

#[derive(Debug, clap::Args)]
pub struct IngestArgs {
    /// Manifest files: CSV with a header or JSON Lines (columns: trip_id, sensor, time, lat,
    /// lon; optional alt_m, heading_deg, path, kind). With --from pit30m or kitti-raw: log or
    /// drive folders.
    #[arg(required = true, value_name = "PATH")]
    pub files: Vec<PathBuf>,

    /// What the paths are.
    #[arg(long = "from", value_enum, default_value = "manifest")]
    pub source: Source,

    /// KITTI raw timestamps are local times without a zone: their UTC offset (Karlsruhe
    /// summer time by default).
    #[arg(long, default_value = "+02:00", value_parser = parse_offset)]
    pub utc_offset: chrono::FixedOffset,

    /// How numeric times are read: Unix seconds, or GPS seconds (leap seconds counted).
    #[arg(long, value_enum, default_value = "unix")]
    pub time_base: TimeBase,

    /// Ingest nothing if any row is rejected.
    #[arg(long)]
    pub strict: bool,

    /// Rows per transaction.
    #[arg(long, default_value_t = 10_000)]
    pub batch_size: usize,
}

pub async fn execute(cli: &Cli, args: &IngestArgs) -> anyhow::Result<u8> {
    // From the start: a signal while the catalogue opens ends the command cleanly (130), not
    // with the default 143 and a run row left `running`.
    let shutdown = shutdown_on_signals();
    // Nothing to read at all (a mistyped name): said before the catalogue is opened, so that a
    // first command in an empty folder leaves no empty catalogue behind.
    let missing: Vec<String> = args.files.iter().filter(|f| !f.exists()).map(|f| f.display().to_string()).collect();
    if missing.len() == args.files.len() {
        anyhow::bail!(
            "no such file or folder: {}; nothing was ingested, and no catalogue was created or changed",
            missing.join(", ")
        );
    }
    let catalogue = Catalogue::open(&cli.catalogue).await?;
    catalogue.check_before_writing().await?;
    let gone = catalogue.mark_dead_ingests_abandoned().await?;
    if gone > 0 {
        tracing::info!(
            "{gone} earlier ingest(s) had died without finishing; marked abandoned (their committed rows are kept)"
        );
    }
    let options = IngestOptions {
        time_base: args.time_base,
        strict: args.strict,
        batch_size: args.batch_size,
        source: args.source,
        adapter: AdapterOptions { kitti_utc_offset: args.utc_offset },
    };
    let config = serde_json::json!({
        "files": args.files, "from": args.source, "time_base": args.time_base, "strict": args.strict,
        "batch_size": args.batch_size, "utc_offset": args.utc_offset.to_string(),
    });
    if shutdown.is_cancelled() {
        say!("interrupted before any row was read; nothing was written");
        return Ok(super::exit::INTERRUPTED);
    }
    let run_id = catalogue.begin_run("ingest", &config).await?;
    let result = ingest_files(&catalogue, run_id, &args.files, &options, &progress(cli, 10.0), &shutdown).await;
    let summary = match result {
        Ok(summary) => summary,
        Err(error) => return Err(catalogue.fail_run(run_id, error).await),
    };

    for file in &summary.files {
        match &file.error {
            Some(error) => say!("{}: not ingested: {error}", file.file),
            None => say!(
                "{}: {}: {}, {} already in the catalogue, {} rejected",
                file.file,
                counted(file.rows, "row", "rows"),
                counted(file.inserted, "new frame", "new frames"),
                file.unchanged,
                file.rejected
            ),
        }
    }
    let rejected = summary.rejected();
    if rejected > 0 {
        say!("rejected rows (first {} of {rejected}):", summary.first_rejections.len());
        for rejection in &summary.first_rejections {
            say!("  {}:{}: {}", rejection.file, rejection.line, rejection.reason);
        }
        say!(
            "all of them: SELECT file, line, reason FROM rejected_rows WHERE run_id = {run_id}; fix the rows and ingest the file again (rows already ingested are left as they are)"
        );
    }
    if args.strict && !summary.kept {
        say!("--strict: nothing was ingested because rows were rejected or the ingest was interrupted");
    }

    let outcome = if summary.interrupted {
        Outcome::Interrupted
    } else if summary.file_errors() > 0 {
        Outcome::Failed
    } else if rejected > 0 {
        Outcome::CompletedWithFailures
    } else {
        Outcome::Completed
    };
    catalogue.refresh_cells_or_warn().await;
    catalogue.finish_run(run_id, outcome.status(), &serde_json::to_value(&summary)?).await?;
    catalogue.close().await;
    Ok(outcome.code())
}

fn parse_offset(text: &str) -> Result<chrono::FixedOffset, String> {
    text.parse().map_err(|_| format!("'{text}' is not a UTC offset like +02:00"))
}

/// `1 row`, `2 rows`.
fn counted(n: u64, one: &str, many: &str) -> String {
    format!("{n} {}", if n == 1 { one } else { many })
}
