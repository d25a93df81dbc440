//! The command line: argument parsing, logging set-up, and one module per subcommand.
//! `main.rs` only calls [`main`].

/// `println!` that ends quietly on a closed pipe (see [`output`]).
macro_rules! say {
    () => { $crate::commands::output::line(format_args!("")) };
    ($($arg:tt)*) => { $crate::commands::output::line(format_args!($($arg)*)) };
}

mod calibration;
mod catalogue;
mod export;
mod ingest;
mod manual;
mod model;
mod output;
mod report;
mod run;
mod status;

use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, Subcommand};
use tokio_util::sync::CancellationToken;

use crate::catalogue::Location;
use crate::progress::{LogWriter, Progress, ProgressMode};

/// Exit codes (README, docs/cli.md): 0 all done, 1 error, 2 done but some rows or frames rejected or
/// failed, 64 a usage error (the command line; nothing was done), 130 interrupted.
pub mod exit {
    pub const OK: u8 = 0;
    pub const ERROR: u8 = 1;
    pub const PARTIAL: u8 = 2;
    /// sysexits' EX_USAGE: not clap's default 2, which a cron script could not tell from
    /// "done, but some frames failed".
    pub const USAGE: u8 = 64;
    pub const INTERRUPTED: u8 = 130;

    /// How a command that records a run ended: its `runs.status` and its exit code, from
    /// one decision.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum Outcome {
        Completed,
        CompletedWithFailures,
        Failed,
        Interrupted,
    }

    impl Outcome {
        pub fn status(self) -> &'static str {
            match self {
                Outcome::Completed => "completed",
                Outcome::CompletedWithFailures => "completed_with_failures",
                Outcome::Failed => "failed",
                Outcome::Interrupted => "interrupted",
            }
        }

        pub fn code(self) -> u8 {
            match self {
                Outcome::Completed => OK,
                Outcome::CompletedWithFailures => PARTIAL,
                Outcome::Failed => ERROR,
                Outcome::Interrupted => INTERRUPTED,
            }
        }
    }
}

#[derive(Debug, Parser)]
#[command(name = "drivemeta", version, about = "Annotate driving-dataset frames with the conditions they were captured in: sun, weather, occlusion, construction.", long_about = None)]
pub struct Cli {
    /// The catalogue: a SQLite file, or a postgres://USER@HOST/DB URL that many workers share.
    /// `ingest` creates a missing one; the commands that read refuse it.
    #[arg(
        long,
        global = true,
        env = "DRIVEMETA_CATALOGUE",
        // The URL may hold a password (from a Kubernetes secret): help never shows it.
        hide_env_values = true,
        default_value = "drivemeta.sqlite",
        value_parser = location_parser()
    )]
    pub catalogue: Location,

    /// How to show progress: bars on a terminal, periodic log lines otherwise (auto).
    #[arg(long, global = true, value_enum, default_value = "auto")]
    pub progress: ProgressMode,

    /// More log output (-v: debug, -vv: trace). RUST_LOG overrides.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,

    /// Only warnings and errors.
    #[arg(short, long, global = true, conflicts_with = "verbose")]
    pub quiet: bool,

    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Add the frames of manifests (CSV with a header, or JSON Lines) to the catalogue.
    #[command(after_help = "Examples:
  drivemeta ingest frames.csv                      add (or re-add: idempotent) a manifest's frames
  drivemeta ingest --strict nightly/*.jsonl        all or nothing: any rejected row keeps none
  drivemeta ingest --from pit30m /data/pit30m/LOG_UUID   register a Pit30M log directly
  drivemeta ingest --from kitti-raw 2011_09_26/2011_09_26_drive_0001_sync")]
    Ingest(ingest::IngestArgs),
    /// Annotate pending frames with the chosen stages (sun, weather, image, lidar, quality).
    #[command(after_help = "Examples:
  drivemeta run --config drivemeta.toml            every configured stage, pending frames only
  drivemeta run --stages sun,weather --trip T1     two stages, one trip
  drivemeta run --plan                             the weather requests a run would send, none sent
  drivemeta run --retry-failed                     retry frames that failed before
Exit codes: 0 done, 1 error, 2 done but frames failed, 64 usage error, 130 interrupted.")]
    Run(run::RunArgs),
    /// Show what the catalogue holds and how far each stage has got.
    #[command(after_help = "Examples:
  drivemeta status                                 frames, stages, failures, weather coverage
  drivemeta status --json | jq .stages             the same as JSON
  drivemeta --catalogue postgres://etl@db/fleet status   the workers of a shared catalogue")]
    Status(status::StatusArgs),
    /// Write labels rows to a Parquet or CSV file.
    #[command(after_help = "Examples:
  drivemeta export --out labels.parquet            the format from the extension (.parquet, .csv)
  drivemeta export --format csv --out - --where \"sun_altitude_deg < 0\" | head
  drivemeta export --out night.parquet --columns frame_id,trip_id,time_utc,lidar_occlusion_pct")]
    Export(export::ExportArgs),
    /// Write one self-contained HTML file: label summary, distributions, coverage, map, trips,
    /// thumbnails of the frames at the extremes.
    #[command(
        after_help = "Examples:\n  drivemeta report --force && xdg-open report.html   (--force: replace last night's)\n  drivemeta report --out nightly/report.html --force\n  drivemeta report --out trip.html --trip 2017-12-05-noon-7c21"
    )]
    Report(report::ReportArgs),
    /// Register, list and check the ONNX models of the image stage.
    #[command(after_help = "Examples:
  drivemeta model check --file model.onnx --card cards/cityscapes_segformer.toml
  drivemeta model add model.onnx --card cards/cityscapes_segformer.toml
  drivemeta model list")]
    Model(model::ModelArgs),
    /// Store and list the LiDAR-to-camera calibrations of the LiDAR stage's camera method.
    #[command(after_help = "Examples:
  drivemeta calibration add --kitti calib/000001.txt --lidar velodyne --camera image_2
  drivemeta calibration add --toml calibrations.toml
  drivemeta calibration list")]
    Calibration(calibration::CalibrationArgs),
    /// Move a catalogue between SQLite and PostgreSQL; check a SQLite catalogue's pages;
    /// recompute the label_cells rollup.
    #[command(after_help = "Examples:
  drivemeta catalogue copy drivemeta.sqlite postgres://etl@db/fleet
  drivemeta catalogue check                        exit 1 when SQLite finds damage
  drivemeta catalogue cells --all                  after inserting rows by hand")]
    Catalogue(catalogue::CatalogueArgs),
    /// Print a shell completion script (bash, zsh, fish, elvish, powershell) to standard output.
    #[command(
        after_help = "Example:\n  drivemeta completions bash > ~/.local/share/bash-completion/completions/drivemeta"
    )]
    Completions { shell: clap_complete::Shell },
    /// Print a manual page (roff) to standard output, or write one per command into a folder.
    #[command(after_help = "Examples:
  drivemeta man --out-dir ~/.local/share/man/man1 && man drivemeta-run
  drivemeta man > drivemeta.1                      drivemeta(1) only
  drivemeta man model add | man -l -               one command's page")]
    Man(manual::ManArgs),
}

/// Parses the command line, runs the command, returns the process exit code.
pub fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(error) => {
            // --help and --version print to stdout and succeed; a usage error is 64.
            let code = if error.use_stderr() { exit::USAGE } else { exit::OK };
            let _ = error.print();
            return ExitCode::from(code);
        }
    };
    // These two need no catalogue and no runtime.
    let page = match &cli.command {
        Command::Completions { shell } => {
            let mut script = Vec::new();
            clap_complete::generate(*shell, &mut <Cli as clap::CommandFactory>::command(), "drivemeta", &mut script);
            Some(Ok(script))
        }
        Command::Man(args) => match manual::execute(args) {
            Ok(Some(page)) => Some(Ok(page)),
            Ok(None) => return ExitCode::from(exit::OK),
            Err(error) => {
                eprintln!("drivemeta: error: {}", error_text(&error));
                return ExitCode::from(exit_code_of(&error));
            }
        },
        _ => None,
    };
    if let Some(page) = page {
        use std::io::Write;
        let written = page.and_then(|bytes| std::io::stdout().lock().write_all(&bytes));
        return match written {
            // `drivemeta man | head` closes the pipe early: not an error.
            Ok(()) => ExitCode::from(exit::OK),
            Err(error) if error.kind() == std::io::ErrorKind::BrokenPipe => ExitCode::from(exit::OK),
            Err(error) => {
                eprintln!("drivemeta: error: writing to standard output: {error}");
                ExitCode::from(exit::ERROR)
            }
        };
    }
    init_logging(&cli);
    let runtime = match tokio::runtime::Builder::new_multi_thread().enable_all().build() {
        Ok(runtime) => runtime,
        Err(error) => {
            eprintln!("drivemeta: cannot start the async runtime: {error}");
            return ExitCode::from(exit::ERROR);
        }
    };
    let code = runtime.block_on(async {
        let result = match &cli.command {
            Command::Ingest(args) => ingest::execute(&cli, args).await,
            Command::Run(args) => run::execute(&cli, args).await,
            Command::Status(args) => status::execute(&cli, args).await,
            Command::Export(args) => export::execute(&cli, args).await,
            Command::Report(args) => report::execute(&cli, args).await,
            Command::Model(args) => model::execute(&cli, args).await,
            Command::Calibration(args) => calibration::execute(&cli, args).await,
            Command::Catalogue(args) => catalogue::execute(&cli, args).await,
            Command::Completions { .. } | Command::Man(_) => Ok(exit::OK),
        };
        result.unwrap_or_else(|error| {
            eprintln!("drivemeta: error: {}", error_text(&error));
            exit_code_of(&error)
        })
    });
    // Output that could not be written is an error (a closed pipe is not: see `output`).
    if let Some(why) = output::failure() {
        eprintln!("drivemeta: error: writing to standard output: {why}");
        return ExitCode::from(exit::ERROR);
    }
    ExitCode::from(code)
}

/// A value on the command line that clap's parser lets through but the command refuses.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(pub String);

/// A command's error is a usage error (64: the command line asked for what cannot be, and
/// nothing was done) where any cause is one of these; else an error (1).
fn exit_code_of(error: &anyhow::Error) -> u8 {
    use crate::catalogue::CatalogueError;
    use crate::export::ExportError;
    let usage = error.chain().any(|cause| {
        cause.is::<UsageError>()
            || cause.is::<crate::stage::UnknownStage>()
            || cause.is::<crate::stage::NotConfigured>()
            || matches!(cause.downcast_ref::<CatalogueError>(), Some(CatalogueError::UnknownTrips(_)))
            || matches!(
                cause.downcast_ref::<ExportError>(),
                Some(
                    ExportError::UnknownColumns { .. } | ExportError::DuplicateColumn(_) | ExportError::InvalidWhere(_)
                )
            )
    });
    if usage { exit::USAGE } else { exit::ERROR }
}

/// The error and its causes (see [`crate::catalogue::error_chain_text`]).
fn error_text(error: &anyhow::Error) -> String {
    crate::catalogue::error_chain_text(error)
}

fn init_logging(cli: &Cli) {
    // sqlx warns of every statement slower than 1 s with its whole SQL (a status on a large
    // catalogue prints pages of it): shown from -v on, as the internals they are.
    let default = match (cli.quiet, cli.verbose) {
        (true, _) => "sqlx::query=error,warn",
        (false, 0) => "drivemeta=info,sqlx::query=error,warn",
        (false, 1) => "drivemeta=debug,info",
        (false, _) => "trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(LogWriter)
        .with_target(false)
        .with_ansi(false)
        .try_init();
}

/// Parses `--catalogue` and `catalogue copy`'s arguments: a path (any bytes, as a file name
/// may be) or a `postgres://` URL.
fn location_parser() -> impl clap::builder::TypedValueParser<Value = Location> {
    use clap::builder::TypedValueParser;
    clap::builder::PathBufValueParser::new().map(Location::from)
}

fn progress(cli: &Cli, log_interval_s: f64) -> Progress {
    Progress::new(cli.progress, Duration::from_secs_f64(log_interval_s))
}

/// A token cancelled by the first Ctrl-C or SIGTERM; a second one exits at once with 130
/// (every committed batch stays committed, so that is safe too).
fn shutdown_on_signals() -> CancellationToken {
    let token = CancellationToken::new();
    let cancel = token.clone();
    tokio::spawn(async move {
        wait_for_signal().await;
        tracing::warn!(
            "interrupted: finishing and committing the batches in flight (press Ctrl-C again to stop at once)"
        );
        cancel.cancel();
        wait_for_signal().await;
        eprintln!("drivemeta: stopped at once; committed work is kept, run again to finish");
        std::process::exit(i32::from(exit::INTERRUPTED));
    });
    token
}

async fn wait_for_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match signal(SignalKind::terminate()) {
            Ok(mut terminate) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = terminate.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}
