//! `drivemeta status`: what the catalogue holds and how far each stage has got.

use std::path::PathBuf;

use super::{Cli, exit};
use crate::catalogue::{Catalogue, Readiness, RunLock, StageStatus};
use crate::config::Config;
use crate::pipeline::{registry, requested_stage_names};
use crate::stage::stage_names;
use crate::weather::providers::FIELDS;

#[derive(Debug, clap::Args)]
pub struct StatusArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,

    /// The configuration a run would use: it decides which rows are up to date. Without it,
    /// rows are judged against the configuration of the latest run at this drivemeta version.
    #[arg(long, env = "DRIVEMETA_CONFIG")]
    pub config: Option<PathBuf>,
}

pub async fn execute(cli: &Cli, args: &StatusArgs) -> anyhow::Result<u8> {
    let config = Config::load_or_default(args.config.as_deref())?;
    let catalogue = Catalogue::open_for_reading(&cli.catalogue).await?;
    let mut status = catalogue.overview().await?;
    // An ingest killed with -9 is recorded running until the next ingest or run marks it;
    // status only reads, and shows it as what it is.
    let dead = catalogue.dead_ingests().await?;
    for run in status.recent_runs.iter_mut().filter(|run| dead.contains(&run.run_id)) {
        run.status = "abandoned".to_string();
    }
    status.stages = stage_statuses(&catalogue, &config, args.config.is_some(), &status.frames_by_kind).await?;
    let active_run = catalogue.sqlite_file().and_then(RunLock::holder);

    if args.json {
        let mut value = serde_json::to_value(&status)?;
        value["active_run"] = serde_json::json!(active_run);
        say!("{}", serde_json::to_string_pretty(&value)?);
        return Ok(exit::OK);
    }
    say!("catalogue {} (schema {})", status.catalogue, status.schema_version);
    let kinds: Vec<String> = status.frames_by_kind.iter().map(|(k, n)| format!("{n} {k}")).collect();
    say!(
        "{} frames in {} trips{}",
        status.frames,
        status.trips,
        if kinds.is_empty() { String::new() } else { format!(" ({})", kinds.join(", ")) }
    );
    if catalogue.is_shared() {
        let alive = status.workers.iter().filter(|w| w.alive).count();
        if status.workers.is_empty() {
            say!("no worker is running now");
        } else {
            say!(
                "{alive} worker(s) running{}:",
                match status.workers.len() - alive {
                    0 => String::new(),
                    gone => format!(", {gone} gone (no heartbeat within its lease)"),
                }
            );
            for w in &status.workers {
                let state = if w.alive {
                    String::new()
                } else {
                    format!(
                        "  GONE: no heartbeat for longer than its lease ({}); the others take its batches as its leases run out",
                        w.lease_s.map_or("the default".to_string(), |l| format!("{l} s"))
                    )
                };
                say!(
                    "  run #{:<5} {}:{} stage {}  processed {}, failed {}, holding {} batches, heartbeat {}{state}",
                    w.run_id,
                    w.host.as_deref().unwrap_or("?"),
                    w.pid,
                    w.stage.as_deref().unwrap_or("-"),
                    w.processed,
                    w.failed,
                    w.leased,
                    w.heartbeat_age_s.map_or("never".to_string(), |s| format!("{s:.1}s ago"))
                );
            }
        }
    } else {
        match &active_run {
            Some(holder) => say!("a run is working now: {holder}"),
            None => say!("no run is working now"),
        }
    }
    say!();
    say!("{}", stage_table(&status.stages));
    for stage in &status.stages {
        if let Some(coverage) = &stage.coverage {
            say!("\n{}", coverage_text(&stage.stage, coverage));
        }
    }
    for stage in &status.stages {
        if stage.top_failures.is_empty() {
            continue;
        }
        say!("\ncommonest {} failures:", stage.stage);
        for failure in &stage.top_failures {
            say!("  {:>10} x {}", failure.frames, failure.reason);
        }
    }
    if !status.recent_runs.is_empty() {
        say!("\nrecent runs:");
        for run in &status.recent_runs {
            say!(
                "  #{:<5} {:<7} {:<24} started {} {} processed {}, failed {}",
                run.run_id,
                run.command,
                run.status,
                run.started_at,
                run.finished_at.as_deref().map(|t| format!("finished {t}")).unwrap_or_default(),
                run.processed,
                run.failed
            );
        }
    }
    Ok(exit::OK)
}

/// The stages' counts, one line each, and what would set up the stages that are not ready.
/// A stage that is not ready shows its idle frames where the pending ones go, marked.
fn stage_table(stages: &[StageStatus]) -> String {
    let mut lines = vec![format!(
        "{:<10} {:>12} {:>12} {:>16} {:>12} {:>12} {:>12}",
        "stage", "frames", "done", "pending", "(outdated)", "failed", "other kinds"
    )];
    let mut setups = Vec::new();
    for stage in stages {
        let pending = match (stage.readiness, &stage.setup) {
            (Readiness::Ready, _) | (_, None) => stage.pending.to_string(),
            (readiness, Some(setup)) => {
                setups.push(format!("{}: {} ({} frames idle): {setup}", stage.stage, readiness.as_text(), stage.idle));
                readiness.as_text().to_string()
            }
        };
        lines.push(format!(
            "{:<10} {:>12} {:>12} {:>16} {:>12} {:>12} {:>12}",
            stage.stage, stage.applicable, stage.done, pending, stage.outdated, stage.failed, stage.other_kinds
        ));
    }
    if !setups.is_empty() {
        lines.push(String::new());
        lines.extend(setups);
    }
    lines.join("\n")
}

/// How many weather rows have no provider's value, and the NULLs per field.
pub(super) fn coverage_text(stage: &str, coverage: &crate::catalogue::WeatherCoverage) -> String {
    let nulls: Vec<String> =
        coverage.null_per_field.iter().filter(|(_, n)| *n > 0).map(|(f, n)| format!("{f} {n}")).collect();
    format!(
        "{stage} coverage: {} of {} done frames have no provider's value (NULL, the note says why); NULL per field: {}",
        coverage.without_provider_value,
        coverage.rows,
        if nulls.is_empty() { "none".to_string() } else { nulls.join(", ") }
    )
}

/// Every stage's counts. With `explicit_config`, rows are judged against `config`; without,
/// against the configuration of the latest run at this version. A stage that `config` cannot
/// set up (and, without `explicit_config`, that no run has set up at this version) is not
/// configured; one that needs nothing but that a plain `run` leaves out and no run has asked
/// for is not requested: their frames are idle, not pending. `frames_by_kind`: the
/// catalogue's ([`Catalogue::frames_by_kind`]), for the frames each stage does not apply to.
pub(super) async fn stage_statuses(
    catalogue: &Catalogue,
    config: &Config,
    explicit_config: bool,
    frames_by_kind: &[(String, u64)],
) -> anyhow::Result<Vec<StageStatus>> {
    let names: Vec<String> = stage_names().iter().map(|s| s.to_string()).collect();
    let requested = requested_stage_names(config);
    let mut statuses = Vec::new();
    for stage in registry(&names, config, catalogue).await? {
        let config_id = if explicit_config {
            catalogue.find_stage_config(stage.name(), stage.version(), &stage.params().to_string()).await?
        } else {
            catalogue.latest_stage_config(stage.name(), stage.version()).await?
        };
        let selection = stage.selection(config_id, Vec::new(), false, config.run.max_attempts);
        let mut status = catalogue.stage_status(&selection).await?;
        status.other_kinds = frames_by_kind
            .iter()
            .filter(|(kind, _)| !stage.kinds().iter().any(|k| k.as_str() == kind))
            .map(|(_, frames)| frames)
            .sum();
        let has_run = config_id.is_some() && !explicit_config;
        if let Some(setup) = stage.not_configured().filter(|_| !has_run) {
            status.not_ready(Readiness::NotConfigured, setup);
        } else if config_id.is_none() && !requested.iter().any(|name| name == stage.name()) {
            status.not_ready(
                Readiness::NotRequested,
                format!(
                    "a plain `run` leaves it out: ask for it with `drivemeta run --stages {}` (or [run] stages in \
                     the configuration file)",
                    requested.iter().map(String::as_str).chain([stage.name()]).collect::<Vec<_>>().join(",")
                ),
            );
        }
        if stage.name() == "weather" && status.done > 0 {
            status.coverage = Some(catalogue.weather_coverage(config_id, &FIELDS).await?);
        }
        statuses.push(status);
    }
    Ok(statuses)
}
