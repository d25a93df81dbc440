//! `drivemeta run`: annotate pending frames.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use super::exit::Outcome;
use super::{Cli, exit, progress, shutdown_on_signals};

use crate::catalogue::{Catalogue, RunLock, SessionLimits};
use crate::config::Config;
use crate::contract::Selection;
use crate::pipeline::{registry, requested_stage_names};
use crate::progress::counted;
use crate::runner::{RunOptions, run_stages};
use crate::stage::stage_names;
use crate::weather::open_meteo_provider::{Needed, OpenMeteo};

/// A `--stages` value: one stage's name, spaces around it ignored (an empty one is dropped).
/// Its possible values are what shell completions offer after `--stages`.
#[derive(Debug, Clone, Copy)]
struct StageName;

impl clap::builder::TypedValueParser for StageName {
    type Value = String;

    fn parse_ref(
        &self,
        command: &clap::Command,
        _arg: Option<&clap::Arg>,
        value: &std::ffi::OsStr,
    ) -> Result<String, clap::Error> {
        let name = value.to_string_lossy().trim().to_string();
        if name.is_empty() {
            return Ok(name);
        }
        match crate::stage::check_known(std::slice::from_ref(&name)) {
            Ok(()) => Ok(name),
            Err(unknown) => {
                Err(clap::Error::raw(clap::error::ErrorKind::InvalidValue, format!("{unknown}\n")).with_cmd(command))
            }
        }
    }

    fn possible_values(&self) -> Option<Box<dyn Iterator<Item = clap::builder::PossibleValue> + '_>> {
        Some(Box::new(stage_names().into_iter().map(clap::builder::PossibleValue::new)))
    }
}

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// Stages to run, comma-separated, in any order (they run in pipeline order): sun,
    /// weather, image, lidar, quality. Default: the config file's `run.stages`, else every
    /// stage that is configured (sun always, weather once `[weather]` names its providers,
    /// image and lidar once they have a model; quality only when named).
    #[arg(long, value_delimiter = ',', value_parser = StageName, hide_possible_values = true)]
    pub stages: Vec<String>,

    /// Only frames of this trip (repeatable).
    #[arg(long = "trip", value_name = "ID")]
    pub trips: Vec<String>,

    /// Batches processed at once. Default: the config's `run.workers`, else the CPU count.
    #[arg(long)]
    pub workers: Option<usize>,

    /// Configuration file (TOML); every key: docs/configuration.md.
    #[arg(long, env = "DRIVEMETA_CONFIG")]
    pub config: Option<PathBuf>,

    /// Frames per batch (default: the config's `run.batch_size`, 4096).
    #[arg(long)]
    pub batch_size: Option<usize>,

    /// Retry every failed frame, including permanent failures and those out of attempts.
    #[arg(long)]
    pub retry_failed: bool,

    /// If another run holds the catalogue, wait for it instead of refusing.
    #[arg(long)]
    pub wait: bool,

    /// Print the requests the weather stage's Open-Meteo provider would send for the pending
    /// frames, and their call weight, without sending any (nothing is written).
    #[arg(long)]
    pub plan: bool,
}

pub async fn execute(cli: &Cli, args: &RunArgs) -> anyhow::Result<u8> {
    let config = Config::load_or_default(args.config.as_deref())?;
    let stage_names: Vec<String> = if !args.stages.is_empty() {
        args.stages.iter().map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect()
    } else {
        requested_stage_names(&config)
    };
    // Unknown, or named but nothing to run it with: said once, before the catalogue is even
    // opened (exit 64).
    crate::pipeline::check_requested(&stage_names, &config)?;
    let workers = args
        .workers
        .or(config.run.workers)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, usize::from));
    if workers == 0 {
        return Err(super::UsageError("--workers must be at least 1".into()).into());
    }
    let batch_size = args.batch_size.unwrap_or(config.run.batch_size);
    if batch_size == 0 {
        return Err(super::UsageError("--batch-size must be at least 1".into()).into());
    }

    // From the start: a signal while models load (seconds) ends the command cleanly (130),
    // not with the default 143.
    let shutdown = shutdown_on_signals();
    let limits = SessionLimits::for_lease(
        Duration::from_secs_f64(config.run.lease_s),
        Duration::from_secs_f64(config.run.reconnect_s),
    );
    let catalogue = Catalogue::open_existing(&cli.catalogue).await?.with_session_limits(limits);
    catalogue.check_before_writing().await?;
    let stages = registry(&stage_names, &config, &catalogue).await?;
    if args.plan {
        return plan(&catalogue, &config, &stages, &args.trips, batch_size).await;
    }
    // Models are loaded and checked before the lock is taken and any frame is touched.
    for stage in &stages {
        tokio::select! {
            prepared = stage.prepare() => {
                // "Not configured" says which stage itself.
                prepared.map_err(|e| {
                    if e.is::<crate::stage::NotConfigured>() {
                        e
                    } else {
                        e.context(format!("the {} stage cannot start", stage.name()))
                    }
                })?;
            }
            () = shutdown.cancelled() => {
                say!("interrupted while the {} stage was starting; no frame was touched", stage.name());
                return Ok(exit::INTERRUPTED);
            }
        }
    }
    // One run per SQLite catalogue; on PostgreSQL any number share the work by leases.
    let _lock = catalogue.sqlite_file().map(|file| RunLock::acquire(file, args.wait)).transpose()?;
    let trip_keys = catalogue.trip_keys(&args.trips).await?;
    let options = RunOptions {
        stages,
        trip_keys,
        workers,
        batch_size,
        max_attempts: config.run.max_attempts,
        retry_failed: args.retry_failed,
        batch_attempts: config.run.batch_attempts,
        backoff: Duration::from_secs_f64(config.run.retry_backoff_s),
        lease: Duration::from_secs_f64(config.run.lease_s),
    };
    let recorded = serde_json::json!({
        "stages": options.stages.iter().map(|s| s.name()).collect::<Vec<_>>(),
        "trips": args.trips,
        "workers": workers,
        "batch_size": batch_size,
        "retry_failed": args.retry_failed,
        "config": config,
    });
    let run_id = catalogue.begin_run("run", &recorded).await?;
    let abandoned =
        catalogue.mark_abandoned_runs(run_id, options.lease).await? + catalogue.mark_dead_ingests_abandoned().await?;
    if abandoned > 0 {
        tracing::info!(
            "{abandoned} earlier run(s) or ingest(s) had stopped without finishing; their committed work is kept"
        );
    }
    let result = run_stages(&catalogue, run_id, &options, &progress(cli, config.run.log_interval_s), &shutdown).await;
    let summary = match result {
        Ok(summary) => summary,
        Err(error) => return Err(catalogue.fail_run(run_id, error).await),
    };

    // On PostgreSQL other workers share the stage: what is left is counted, not inferred
    // from this worker's share.
    let mut left_now = std::collections::HashMap::new();
    if catalogue.is_shared() {
        for stage in &options.stages {
            let config_id =
                catalogue.find_stage_config(stage.name(), stage.version(), &stage.params().to_string()).await?;
            let selection = stage.selection(config_id, options.trip_keys.clone(), false, options.max_attempts);
            left_now.insert(stage.name(), catalogue.stage_status(&selection).await?.pending);
        }
    }
    let mut left_in_all = 0;
    for stage in &summary.stages {
        // On SQLite this run was alone: what it did not do is left. The catalogue's pending
        // count holds the frames this run failed or left waiting (they are tried again), which
        // the line says apart.
        let left = match left_now.get(stage.stage.as_str()) {
            Some(pending) => pending.saturating_sub(stage.failed + stage.waiting),
            None => stage.pending_at_start.saturating_sub(stage.written + stage.failed + stage.waiting),
        };
        left_in_all += left;
        let note = options
            .stages
            .iter()
            .find(|s| s.name() == stage.stage)
            .and_then(|s| s.summary_note())
            .map(|note| format!(" ({note})"))
            .unwrap_or_default();
        let waiting = if stage.waiting > 0 { format!(", {} waiting for data", stage.waiting) } else { String::new() };
        // As `status` counts them: a retryable failure is pending work for the next run.
        let retryable = match stage.retryable {
            0 => String::new(),
            n if n == stage.failed => " (to retry: the next run tries them again)".to_string(),
            n => format!(" ({n} to retry: the next run tries them again)"),
        };
        say!(
            "{}: {} annotated{note}, {} failed{retryable}{waiting}, {} left pending{}",
            stage.stage,
            counted(stage.written, "frame", "frames"),
            stage.failed,
            left,
            stage.stopped.as_ref().map(|s| format!(" (stopped: {s})")).unwrap_or_default()
        );
    }
    if summary.stages.iter().any(|s| s.waiting > 0) {
        say!(
            "frames waiting for data: their source has not got it yet (Open-Meteo's latest days); \
             each later run tries them again (drivemeta status shows why)"
        );
    }
    if summary.failed() > 0 {
        // `status` counts the retryable ones as pending (until they run out of attempts) and
        // the others as failed: the same words here.
        let for_good = summary.failed() - summary.retryable();
        if for_good > 0 {
            say!(
                "failed frames and reasons: drivemeta status; {for_good} failed for good (status: failed): retry them \
                 with drivemeta run --retry-failed once their cause is fixed"
            );
        } else {
            say!(
                "failed frames and reasons: drivemeta status (it counts them as pending: the next run tries them \
                 again)"
            );
        }
    }
    if summary.interrupted {
        say!("interrupted: committed work is kept; run the same command again to finish");
    } else if left_in_all > 0 && !summary.stopped() {
        // A job that ends 0 must have done its selection: frames still pending now were added
        // meanwhile, or failed in another worker's run this night.
        say!(
            "{left_in_all} frame(s) of this selection are still pending (added during the run, or failed in another \
             worker's run): run the same command again"
        );
    }
    let outcome = if summary.interrupted {
        Outcome::Interrupted
    } else if summary.failed() > 0 || summary.stopped() || left_in_all > 0 {
        Outcome::CompletedWithFailures
    } else {
        Outcome::Completed
    };
    catalogue.refresh_cells_or_warn().await;
    catalogue.finish_run(run_id, outcome.status(), &serde_json::to_value(&summary)?).await?;
    catalogue.close().await;
    Ok(outcome.code())
}

/// `run --plan`: what the Open-Meteo provider would request for the pending weather frames.
async fn plan(
    catalogue: &Catalogue,
    config: &Config,
    stages: &[std::sync::Arc<dyn crate::stage::Stage>],
    trips: &[String],
    batch_size: usize,
) -> anyhow::Result<u8> {
    let Some(stage) = stages.iter().find(|s| s.name() == "weather") else {
        say!("nothing to plan: only the weather stage sends requests (add it with --stages)");
        return Ok(exit::OK);
    };
    // (A weather stage without providers never gets here: `check_requested` refuses it, exit 64.)
    if !config.weather.uses("open-meteo") {
        say!("nothing to plan: the weather providers ({}) send no requests", config.weather.providers.join(", "));
        return Ok(exit::OK);
    }
    let open_meteo =
        OpenMeteo::new(&config.weather.open_meteo.clone().unwrap_or_default(), Arc::new(catalogue.weather_cache()))
            .map_err(|e| anyhow::anyhow!(e))?;
    let config_id = catalogue.find_stage_config(stage.name(), stage.version(), &stage.params().to_string()).await?;
    // The plan reads only positions: no paths, no sun.
    let selection = Selection {
        with_path: false,
        with_upstream: false,
        ..stage.selection(config_id, catalogue.trip_keys(trips).await?, false, config.run.max_attempts)
    };
    let scan = catalogue.pending_scan(selection)?;
    let (mut needed, mut cursor, mut frames) = (Needed::new(), 0_i64, 0_u64);
    loop {
        let batch = scan.positions(cursor, batch_size).await?;
        let Some(last) = batch.last() else { break };
        cursor = last.frame_id;
        frames += batch.len() as u64;
        let points: Vec<(f64, f64, f64)> =
            batch.iter().filter_map(|p| Some((p.lat?, p.lon?, p.unix_seconds))).collect();
        open_meteo.add_needed(&mut needed, &points);
    }
    let requests = open_meteo.requests_for(&needed).await.map_err(|e| anyhow::anyhow!("{e:?}"))?;
    // Summed from +0.0 (an empty f64 sum is -0.0, printed "-0.0").
    let weight: f64 = requests.iter().fold(0.0, |sum, r| sum + r.weight);
    let days: usize = needed.values().map(|(_, _, d)| d.len()).sum();
    say!(
        "{} over {} and {} need {}, call weight {weight:.1} (nothing sent)",
        counted(frames, "pending weather frame", "pending weather frames"),
        counted(needed.len() as u64, "grid point", "grid points"),
        counted(days as u64, "grid-point day", "grid-point days"),
        counted(requests.len() as u64, "Open-Meteo request", "Open-Meteo requests"),
    );
    let outdated = open_meteo.outdated_days(&needed).await.map_err(|e| anyhow::anyhow!("{e:?}"))?;
    if outdated > 0 {
        say!(
            "  {outdated} of the grid-point days are cached from before drivemeta asked for weather_code, snowfall and \
             snow_depth: these requests fetch them again, once"
        );
    }
    for request in requests.iter().take(20) {
        say!("  {}", request.describe());
    }
    if requests.len() > 20 {
        say!("  ... and {} more", requests.len() - 20);
    }
    Ok(exit::OK)
}
