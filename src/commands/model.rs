//! `drivemeta model add|list|check`: register model files with their cards, list them, and
//! check that a model matches its card (loading it in the ONNX Runtime) before a run.

use std::path::PathBuf;

use anyhow::Context;

use super::{Cli, exit};
use crate::catalogue::{Catalogue, Registration};
use crate::model::{Card, ExecutionProvider, LoadedModel, SessionOptions, runtime};

#[derive(Debug, clap::Args)]
pub struct ModelArgs {
    #[command(subcommand)]
    pub command: ModelCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum ModelCommand {
    /// Register an ONNX model with its card (checked first: the model is loaded and run once).
    Add {
        /// The .onnx file (its absolute path and sha256 are recorded).
        file: PathBuf,
        /// The model card (TOML or JSON): input, output kind, classes, class groups.
        #[arg(long)]
        card: PathBuf,
        /// Replace a different model registered under the card's name.
        #[arg(long)]
        replace: bool,
    },
    /// List the registered models.
    List {
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
    },
    /// Load models and check them against their cards: the registered ones (all, or those
    /// named), or a file and card not yet registered.
    Check {
        /// Registered model names (default: all).
        names: Vec<String>,
        /// Check this file instead (with --card).
        #[arg(long, requires = "card", conflicts_with = "names")]
        file: Option<PathBuf>,
        #[arg(long, requires = "file")]
        card: Option<PathBuf>,
    },
    /// Time the parts of the image stage on this machine, single-threaded: reading and
    /// decoding, resizing, inference; and a bare session on all cores. Prints the stage's
    /// bound, cores / (decode + resize + inference) frames/s.
    Bench {
        /// A registered model's name.
        #[arg(long, conflicts_with = "file")]
        model: Option<String>,
        /// Or a model file and card.
        #[arg(long, requires = "card")]
        file: Option<PathBuf>,
        #[arg(long, requires = "file")]
        card: Option<PathBuf>,
        /// Camera frames to time (JPEG, PNG, WebP).
        #[arg(required = true)]
        frames: Vec<PathBuf>,
        /// Inference passes over the frames.
        #[arg(long, default_value_t = 2)]
        repeat: usize,
        /// Print the figures as JSON.
        #[arg(long)]
        json: bool,
        /// Skip the bare all-cores session (when several benches run at once).
        #[arg(long)]
        no_bare: bool,
        /// Where the sessions run (cuda needs an onnxruntime build with it, e.g. the
        /// onnxruntime-gpu wheel's library through ORT_DYLIB_PATH).
        #[arg(long, value_enum, default_value_t = ExecutionProvider::Cpu)]
        execution_provider: ExecutionProvider,
    },
}

pub async fn execute(cli: &Cli, args: &ModelArgs) -> anyhow::Result<u8> {
    match &args.command {
        ModelCommand::Add { file, card, replace } => add(cli, file, card, *replace).await,
        ModelCommand::List { json } => list(cli, *json).await,
        ModelCommand::Check { names, file, card } => match (file, card) {
            (Some(file), Some(card)) if crate::lidar::card::is_lidar_card(card) => {
                check_lidar_file(file, card).await?;
                Ok(exit::OK)
            }
            (Some(file), Some(card)) => {
                let card = Card::from_file(card)?;
                check_file(file, card, None).await?;
                Ok(exit::OK)
            }
            _ => check_registered(cli, names).await,
        },
        ModelCommand::Bench { model, file, card, frames, repeat, json, no_bare, execution_provider } => {
            let (file, card) = match (model, file, card) {
                (_, Some(file), Some(card)) => (file.clone(), Card::from_file(card)?),
                (Some(name), ..) => {
                    let catalogue = Catalogue::open_for_reading(&cli.catalogue).await?;
                    let registered =
                        catalogue.model(name).await?.with_context(|| format!("model '{name}' is not registered"))?;
                    catalogue.close().await;
                    (registered.path, registered.card)
                }
                _ => anyhow::bail!("name a model: --model NAME, or --file FILE --card CARD"),
            };
            let (frames, repeat, bare, provider) = (frames.clone(), (*repeat).max(1), !*no_bare, *execution_provider);
            let figures =
                tokio::task::spawn_blocking(move || bench::run(&file, card, &frames, repeat, bare, provider)).await??;
            if *json {
                say!("{}", serde_json::to_string_pretty(&figures)?);
            } else {
                say!("{}", figures.summary());
            }
            Ok(exit::OK)
        }
    }
}

/// `model bench`: each part of the stage timed alone.
mod bench {
    use std::path::{Path, PathBuf};
    use std::time::Instant;

    use fast_image_resize as fir;

    use crate::model::{Card, ExecutionProvider, LoadedModel, SessionOptions, run_raw, runtime};
    use crate::vision::decode;

    /// CPU time of the calling thread, in seconds (the "single-thread CPU seconds":
    /// wall-clock time would also count waiting for the machine's other work).
    fn thread_cpu_s() -> f64 {
        let mut now = libc::timespec { tv_sec: 0, tv_nsec: 0 };
        // SAFETY: clock_gettime writes the timespec it is given.
        unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut now) };
        now.tv_sec as f64 + now.tv_nsec as f64 * 1e-9
    }

    #[derive(Debug, serde::Serialize)]
    pub struct Figures {
        pub model: String,
        pub execution_provider: ExecutionProvider,
        pub frames: usize,
        pub cores: usize,
        pub frame_size: [u32; 2],
        /// Single-thread CPU seconds per frame: read + decode, resize + tensor, inference (all
        /// tiles, with the counting); and inference's wall seconds, for comparison.
        pub decode_s: f64,
        pub resize_s: f64,
        pub inference_s: f64,
        pub inference_wall_s: f64,
        /// cores / (decode + resize + inference): what the overlapped stage can reach.
        pub bound_frames_per_s: f64,
        /// cores / (decode + resize): the frames the CPU can prepare, and 1 / inference wall
        /// seconds: what one session infers. On a GPU the stage gets the lower of the two
        /// (times the sessions, while the GPU has room).
        pub decode_frames_per_s: f64,
        pub session_frames_per_s: f64,
        /// One session with `cores` intra-op threads on already-built tensors (NaN: skipped).
        pub bare_session_frames_per_s: f64,
    }

    impl Figures {
        pub fn summary(&self) -> String {
            format!(
                "{} on {} frames of {}x{}, {} cores, {:?}\n  single-thread CPU time per frame: decode {:.2} ms, resize {:.2} ms, inference {:.2} ms\n  \
                 stage bound cores/(decode+resize+inference): {:.1} frames/s\n  \
                 CPU decode + resize on all cores: {:.1} frames/s; one session infers {:.1} frames/s\n  \
                 bare session, all cores, decoded tensors: {:.1} frames/s",
                self.model,
                self.frames,
                self.frame_size[0],
                self.frame_size[1],
                self.cores,
                self.execution_provider,
                self.decode_s * 1e3,
                self.resize_s * 1e3,
                self.inference_s * 1e3,
                self.bound_frames_per_s,
                self.decode_frames_per_s,
                self.session_frames_per_s,
                self.bare_session_frames_per_s
            )
        }
    }

    pub fn run(
        file: &Path,
        card: Card,
        frames: &[PathBuf],
        repeat: usize,
        bare: bool,
        provider: ExecutionProvider,
    ) -> anyhow::Result<Figures> {
        let cores = std::thread::available_parallelism().map_or(2, usize::from);
        let single = SessionOptions { provider, intra_op_threads: 1 };
        let model = LoadedModel::open(file, card.clone(), None, single, 1, 1)?;
        let mut resizer = fir::Resizer::new();
        let (mut decoding, mut resizing) = (0.0, 0.0);
        let mut inputs = Vec::with_capacity(frames.len());
        let mut frame_size = [0, 0];
        let mut buffer = Vec::new();
        for path in frames {
            let started = thread_cpu_s();
            let bytes = std::fs::read(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            // As the stage does: one pixel buffer reused from frame to frame.
            let image = decode::decode_into(
                &bytes,
                std::mem::take(&mut buffer),
                crate::limits::InputLimits::default().max_pixels,
            )
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            let _ = image.mean_value();
            decoding += thread_cpu_s() - started;
            frame_size = [image.width, image.height];
            let started = thread_cpu_s();
            inputs.push(((image.width, image.height), model.inputs(&image, &mut resizer)));
            resizing += thread_cpu_s() - started;
            buffer = image.into_pixels();
        }
        let n = frames.len() as f64;
        // Warm up, then time single-threaded inference with the result counting included.
        model.infer(inputs[0].0.0, inputs[0].0.1, &inputs[0].1)?;
        let (started, started_cpu) = (Instant::now(), thread_cpu_s());
        for _ in 0..repeat {
            for ((width, height), tiles) in &inputs {
                model.infer(*width, *height, tiles)?;
            }
        }
        let inference_s = (thread_cpu_s() - started_cpu) / (n * repeat as f64);
        let inference_wall_s = started.elapsed().as_secs_f64() / (n * repeat as f64);
        drop(model);
        // A bare session on all cores: inference only.
        let bare = if bare {
            let options = SessionOptions { provider, intra_op_threads: cores };
            let mut session = runtime::open_session(file, options)?;
            run_raw(&card, &mut session, &inputs[0].1[0].1)?;
            let started = Instant::now();
            for _ in 0..repeat {
                for (_, tiles) in &inputs {
                    for (_, tensor) in tiles {
                        run_raw(&card, &mut session, tensor)?;
                    }
                }
            }
            n * repeat as f64 / started.elapsed().as_secs_f64()
        } else {
            f64::NAN
        };
        let (decode_s, resize_s) = (decoding / n, resizing / n);
        Ok(Figures {
            model: card.name().to_string(),
            execution_provider: provider,
            frames: frames.len(),
            cores,
            frame_size,
            decode_s,
            resize_s,
            inference_s,
            inference_wall_s,
            bound_frames_per_s: cores as f64 / (decode_s + resize_s + inference_s),
            decode_frames_per_s: cores as f64 / (decode_s + resize_s),
            session_frames_per_s: 1.0 / inference_wall_s,
            bare_session_frames_per_s: bare,
        })
    }
}

/// Loads and checks a model on a blocking thread; prints what it found.
async fn check_file(file: &std::path::Path, card: Card, sha256: Option<String>) -> anyhow::Result<LoadedModel> {
    let path = file.to_path_buf();
    let model = tokio::task::spawn_blocking(move || {
        LoadedModel::open(&path, card, sha256.as_deref(), SessionOptions::default(), 1, 1)
    })
    .await??;
    say!(
        "ok: {} ({}) matches its card: {} input '{}' {}x{} {:?}/{:?}, {} classes, dynamic {:?}, construction {}",
        model.card.name(),
        model.path.display(),
        model.card.card.output.kind(),
        model.card.card.input.name,
        model.card.card.input.width,
        model.card.card.input.height,
        model.card.card.input.layout,
        model.card.card.input.dtype,
        model.card.names.iter().flatten().count(),
        model.card.card.groups.dynamic,
        if model.card.has_construction() {
            format!("{:?}", model.card.card.groups.construction)
        } else {
            "none (construction_pct will be NULL)".into()
        },
    );
    Ok(model)
}

/// Loads and checks a LiDAR model against its LiDAR card; prints what it found.
async fn check_lidar_file(file: &std::path::Path, card: &std::path::Path) -> anyhow::Result<()> {
    let card = crate::lidar::card::CheckedLidarCard::from_file(card)?;
    let path = file.to_path_buf();
    let model = tokio::task::spawn_blocking(move || {
        crate::lidar::model::LidarModel::open(&path, card, None, SessionOptions::default(), 1)
    })
    .await??;
    let card = &model.card.card;
    let dynamic: Vec<&String> =
        card.classes.iter().zip(&model.card.dynamic).filter(|(_, d)| **d).map(|(c, _)| c).collect();
    say!(
        "ok: {} ({}) matches its LiDAR card: input '{}' [1, 5, {}, {}] (field of view {} to {} degrees), {} classes, dynamic {:?}",
        model.card.name(),
        model.path.display(),
        card.input.name,
        card.input.grid.height,
        card.input.grid.width,
        card.input.grid.fov_up_deg,
        card.input.grid.fov_down_deg,
        card.classes.len(),
        dynamic,
    );
    Ok(())
}

async fn add(cli: &Cli, file: &std::path::Path, card_path: &std::path::Path, replace: bool) -> anyhow::Result<u8> {
    anyhow::ensure!(
        !crate::lidar::card::is_lidar_card(card_path),
        "{} is a LiDAR card: LiDAR models are set in the configuration file ([lidar] file and card), not registered; `drivemeta model check --file MODEL --card CARD` checks one",
        card_path.display()
    );
    let file = std::path::absolute(file).with_context(|| format!("{}: cannot resolve the path", file.display()))?;
    anyhow::ensure!(file.is_file(), "{}: no such model file", file.display());
    let card = Card::from_file(card_path)?;
    let model = check_file(&file, card, None).await?;
    let catalogue = Catalogue::open(&cli.catalogue).await?;
    let registration = catalogue.register_model(&file, &model.sha256, &model.card, replace).await?;
    let verb = match registration {
        Registration::Added => "registered",
        Registration::Unchanged => "already registered, unchanged",
        Registration::Replaced => "registered (replacing the previous one)",
    };
    say!("{verb}: model '{}' sha256 {} in {}", model.card.name(), model.sha256, cli.catalogue);
    catalogue.close().await;
    Ok(exit::OK)
}

async fn list(cli: &Cli, json: bool) -> anyhow::Result<u8> {
    let catalogue = Catalogue::open_for_reading(&cli.catalogue).await?;
    let models = catalogue.models().await?;
    if json {
        let rows: Vec<serde_json::Value> = models
            .iter()
            .map(|m| {
                serde_json::json!({
                    "name": m.name, "path": m.path, "sha256": m.sha256, "added_at": m.added_at,
                    "output": m.card.card.output.kind(), "card": m.card.to_json(),
                })
            })
            .collect();
        say!("{}", serde_json::to_string_pretty(&rows)?);
    } else if models.is_empty() {
        say!("no models registered (drivemeta model add FILE --card CARD)");
    } else {
        say!("{:<28} {:<7} {:<14} {:<24} path", "name", "output", "sha256", "added");
        for m in &models {
            say!(
                "{:<28} {:<7} {:<14} {:<24} {}",
                m.name,
                m.card.card.output.kind(),
                &m.sha256[..12],
                m.added_at,
                m.path.display()
            );
        }
    }
    catalogue.close().await;
    Ok(exit::OK)
}

async fn check_registered(cli: &Cli, names: &[String]) -> anyhow::Result<u8> {
    let catalogue = Catalogue::open(&cli.catalogue).await?;
    let mut models = catalogue.models().await?;
    catalogue.close().await;
    if !names.is_empty() {
        let unknown: Vec<&String> = names.iter().filter(|n| !models.iter().any(|m| &m.name == *n)).collect();
        anyhow::ensure!(unknown.is_empty(), "not registered: {unknown:?} (`drivemeta model list` shows what is)");
        models.retain(|m| names.contains(&m.name));
    }
    anyhow::ensure!(!models.is_empty(), "no models registered (drivemeta model add FILE --card CARD)");
    say!(
        "ONNX Runtime: {}",
        runtime::library_path().map(|p| p.display().to_string()).unwrap_or_else(|e| e.to_string())
    );
    let mut failed = 0;
    for model in models {
        let name = model.name.clone();
        if let Err(error) = check_file(&model.path, model.card, Some(model.sha256)).await {
            failed += 1;
            eprintln!("failed: {name}: {}", super::error_text(&error));
        }
    }
    Ok(if failed == 0 { exit::OK } else { exit::ERROR })
}
