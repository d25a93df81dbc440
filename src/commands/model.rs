//! `drivemeta model add|list|check`: register model files with their cards, list them, and
//! check that a model matches its card (loading it in the ONNX Runtime) before a run.

use std::path::PathBuf;

use anyhow::Context;

use super::{Cli, exit};
use crate::catalogue::{Catalogue, Registration};
use crate::model::{Card, LoadedModel, SessionOptions, runtime};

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
}

pub async fn execute(cli: &Cli, args: &ModelArgs) -> anyhow::Result<u8> {
    match &args.command {
        ModelCommand::Add { file, card, replace } => add(cli, file, card, *replace).await,
        ModelCommand::List { json } => list(cli, *json).await,
        ModelCommand::Check { names, file, card } => match (file, card) {
            (Some(file), Some(card)) => {
                let card = Card::from_file(card)?;
                check_file(file, card, None).await?;
                Ok(exit::OK)
            }
            _ => check_registered(cli, names).await,
        },
    }
}

/// Loads and checks a model on a blocking thread; prints what it found.
async fn check_file(file: &std::path::Path, card: Card, sha256: Option<String>) -> anyhow::Result<LoadedModel> {
    let path = file.to_path_buf();
    let model = tokio::task::spawn_blocking(move || LoadedModel::open(&path, card, sha256.as_deref(), SessionOptions::default(), 1))
        .await??;
    println!(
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
        if model.card.has_construction() { format!("{:?}", model.card.card.groups.construction) } else { "none (construction_pct will be NULL)".into() },
    );
    Ok(model)
}

async fn add(cli: &Cli, file: &std::path::Path, card_path: &std::path::Path, replace: bool) -> anyhow::Result<u8> {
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
    println!("{verb}: model '{}' sha256 {} in {}", model.card.name(), model.sha256, cli.catalogue.display());
    catalogue.close().await;
    Ok(exit::OK)
}

async fn list(cli: &Cli, json: bool) -> anyhow::Result<u8> {
    let catalogue = Catalogue::open(&cli.catalogue).await?;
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
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else if models.is_empty() {
        println!("no models registered (drivemeta model add FILE --card CARD)");
    } else {
        println!("{:<28} {:<7} {:<14} {:<24} path", "name", "output", "sha256", "added");
        for m in &models {
            println!("{:<28} {:<7} {:<14} {:<24} {}", m.name, m.card.card.output.kind(), &m.sha256[..12], m.added_at, m.path.display());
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
    println!("ONNX Runtime: {}", runtime::library_path().map(|p| p.display().to_string()).unwrap_or_else(|e| e.to_string()));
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

