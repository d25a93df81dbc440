//! `drivemeta report`: one self-contained HTML file of charts, tables and thumbnails of the
//! labels.

use std::path::PathBuf;

use super::status::stage_statuses;
use super::{Cli, exit};
use crate::catalogue::Catalogue;
use crate::config::Config;
use crate::report::{ReportRequest, build, check_out};
use crate::stage::stage_names;

#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// The HTML file to write: one file, charts and thumbnails inside, loads nothing (refused
    /// if it exists, unless --force).
    #[arg(long, default_value = "report.html")]
    pub out: PathBuf,

    /// Replace the output file if it exists.
    #[arg(long)]
    pub force: bool,

    /// Only these trips (repeatable; default all).
    #[arg(long = "trip", value_name = "ID")]
    pub trips: Vec<String>,

    /// The configuration runs use (decides which rows count as done); see `status --config`.
    #[arg(long, env = "DRIVEMETA_CONFIG")]
    pub config: Option<PathBuf>,
}

pub async fn execute(cli: &Cli, args: &ReportArgs) -> anyhow::Result<u8> {
    check_out(&args.out, args.force)?;
    let config = Config::load_or_default(args.config.as_deref())?;
    let catalogue = Catalogue::open_for_reading(&cli.catalogue).await?;
    catalogue.trip_keys(&args.trips).await?;
    let frames_by_kind = catalogue.frames_by_kind().await?;
    let stages = stage_statuses(&catalogue, &config, args.config.is_some(), &frames_by_kind).await?;
    catalogue.close().await;
    let request = ReportRequest {
        catalogue: cli.catalogue.clone(),
        out: args.out.clone(),
        force: args.force,
        trips: args.trips.clone(),
        stages,
        known_stages: stage_names().iter().map(|s| s.to_string()).collect(),
        limits: config.limits,
    };
    let summary = tokio::task::spawn_blocking(move || build(&request)).await??;
    say!(
        "wrote {} ({} charts and {} thumbnails over {} frames)",
        summary.out.display(),
        summary.charts,
        summary.thumbnails,
        summary.frames
    );
    Ok(exit::OK)
}
