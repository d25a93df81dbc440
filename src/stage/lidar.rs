//! The LiDAR stage: the share of a sweep's points on dynamic objects, from a LiDAR
//! segmentation model on the sweep's range image (RangeNet++/SalsaNext contract; see
//! `lidar::range_image`). Every point takes its pixel's class; the share is over the points
//! that project (all but points at the origin).
//!
//! Like the image stage, each batch is one blocking task on a session of the model's pool;
//! unreadable, truncated or non-finite sweeps and non-finite model outputs become failures
//! with the reason.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use anyhow::Context;
use serde::{Deserialize, Serialize};

use crate::frame::{Frame, FrameKind};
use crate::lidar::card::CheckedLidarCard;
use crate::lidar::model::LidarModel;
use crate::lidar::read_sweep;
use crate::model::{ExecutionProvider, SessionOptions, default_sessions, file_sha256};
use crate::stage::{BatchError, FrameOutcome, Stage, StageTable, Value};

/// Version 1: range image (nearest point wins), model, every point its pixel's class.
pub const LIDAR_STAGE_VERSION: u32 = 1;

pub(crate) static LIDAR_TABLE: StageTable = StageTable {
    name: "lidar",
    columns: &[
        "method",
        "occlusion_pct",
        "points",
        "dynamic_points",
        "sweep_points",
        "class_counts",
        "intensity",
        "model",
        "model_sha256",
        "note",
    ],
};

/// `[lidar]` in the configuration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LidarConfig {
    /// The ONNX model and its LiDAR card (paths relative to the configuration file).
    pub file: Option<PathBuf>,
    pub card: Option<PathBuf>,
    pub execution_provider: ExecutionProvider,
    pub intra_op_threads: usize,
    /// Sessions in the pool (default: the CPU count).
    pub sessions: Option<usize>,
    /// Sweeps per batch.
    pub batch_size: usize,
}

impl Default for LidarConfig {
    fn default() -> Self {
        LidarConfig {
            file: None,
            card: None,
            execution_provider: ExecutionProvider::Cpu,
            intra_op_threads: 1,
            sessions: None,
            batch_size: 4,
        }
    }
}

impl LidarConfig {
    pub fn is_configured(&self) -> bool {
        self.file.is_some()
    }

    pub fn resolve_paths(&mut self, base: &Path) {
        crate::config::resolve_relative(base, [&mut self.file, &mut self.card]);
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.file.is_some() == self.card.is_some(),
            "lidar.file and lidar.card go together (a model file and its LiDAR card)"
        );
        anyhow::ensure!(self.intra_op_threads > 0, "lidar.intra_op_threads must be at least 1");
        anyhow::ensure!(self.batch_size > 0, "lidar.batch_size must be at least 1");
        anyhow::ensure!(self.sessions != Some(0), "lidar.sessions must be at least 1");
        Ok(())
    }
}

/// The model as configured: file, checked card, and the file's hash (part of the stage's
/// configuration, so a new model file re-annotates every sweep).
struct ConfiguredModel {
    file: PathBuf,
    card: CheckedLidarCard,
    sha256: String,
}

pub struct LidarStage {
    config: LidarConfig,
    configured: Option<ConfiguredModel>,
    loaded: OnceLock<Arc<LidarModel>>,
}

impl LidarStage {
    pub fn new(config: &LidarConfig) -> anyhow::Result<LidarStage> {
        config.validate()?;
        let configured = match (&config.file, &config.card) {
            (Some(file), Some(card)) => Some(ConfiguredModel {
                file: file.clone(),
                card: CheckedLidarCard::from_file(card).map_err(|e| anyhow::anyhow!("lidar.card {e}"))?,
                sha256: file_sha256(file).with_context(|| format!("lidar.file {}", file.display()))?,
            }),
            _ => None,
        };
        Ok(LidarStage { config: config.clone(), configured, loaded: OnceLock::new() })
    }

    fn model(&self) -> Result<&Arc<LidarModel>, BatchError> {
        self.loaded
            .get()
            .ok_or_else(|| BatchError::Stop("the LiDAR stage's model was not loaded (prepare not called)".into()))
    }
}

/// One sweep's row, or why it has none.
fn annotate(frame: &Frame, model: &LidarModel) -> FrameOutcome {
    let frame_id = frame.frame_id;
    let failed = |error: String, retryable: bool| FrameOutcome::Failed { frame_id, error, retryable };
    let Some(path) = frame.path.as_deref() else {
        return failed("the frame has no file (manifest `path` is empty)".into(), false);
    };
    let sweep = match read_sweep(Path::new(path)) {
        Ok(sweep) => sweep,
        Err(e) => return failed(e.to_string(), e.retryable()),
    };
    let input = &model.card.card.input;
    let image = input.grid.project(&sweep.points, sweep.intensity.as_deref(), input.missing_intensity);
    let pixel_labels = match model.segment(&image) {
        Ok(labels) => labels,
        Err(e) => return failed(format!("{path}: {e}"), false),
    };
    let classes = &model.card.card.classes;
    let per_class = image.class_counts(&pixel_labels, classes.len());
    let points: u64 = per_class.iter().sum();
    let dynamic: u64 = per_class.iter().zip(&model.card.dynamic).filter(|(_, d)| **d).map(|(n, _)| n).sum();
    let counts: BTreeMap<&str, u64> =
        classes.iter().zip(&per_class).filter(|(_, n)| **n > 0).map(|(c, n)| (c.as_str(), *n)).collect();
    let (occlusion, note) = if points == 0 {
        (Value::Null, Value::Text("no point of the sweep projects (all at the origin)".into()))
    } else {
        (Value::Real(100.0 * dynamic as f64 / points as f64), Value::Null)
    };
    let intensity =
        if sweep.intensity.is_some() { "file".to_string() } else { format!("filled:{}", input.missing_intensity) };
    FrameOutcome::Done {
        frame_id,
        values: vec![
            Value::Text("range-model".into()),
            occlusion,
            Value::Integer(points as i64),
            Value::Integer(dynamic as i64),
            Value::Integer(sweep.points.len() as i64),
            Value::Text(serde_json::to_string(&counts).expect("counts serialise").into()),
            Value::Text(intensity.into()),
            Value::Text(model.card.name().into()),
            Value::Text(model.sha256.as_str().into()),
            note,
        ],
    }
}

#[async_trait::async_trait]
impl Stage for LidarStage {
    fn name(&self) -> &'static str {
        "lidar"
    }

    fn table(&self) -> &'static StageTable {
        &LIDAR_TABLE
    }

    fn version(&self) -> u32 {
        LIDAR_STAGE_VERSION
    }

    fn kinds(&self) -> &'static [FrameKind] {
        &[FrameKind::Lidar]
    }

    fn reads_files(&self) -> bool {
        true
    }

    fn batch_size(&self) -> Option<usize> {
        Some(self.config.batch_size)
    }

    fn params(&self) -> serde_json::Value {
        let model = self.configured.as_ref().map(|m| {
            serde_json::json!({ "method": "range-model", "sha256": m.sha256, "card": serde_json::to_value(&m.card.card).expect("card serialises") })
        });
        serde_json::json!({ "model": model })
    }

    async fn prepare(&self) -> anyhow::Result<()> {
        let Some(configured) = &self.configured else {
            anyhow::bail!(
                "the LiDAR stage has no model: set [lidar] file = \"MODEL.onnx\" and card = \"CARD.toml\" in the \
                 configuration file (cards/semantickitti_rangenet.toml describes a RangeNet++/SalsaNext export)"
            );
        };
        let (file, card, expected) = (configured.file.clone(), configured.card.clone(), configured.sha256.clone());
        let options =
            SessionOptions { provider: self.config.execution_provider, intra_op_threads: self.config.intra_op_threads };
        let sessions = default_sessions(self.config.sessions);
        let loaded =
            tokio::task::spawn_blocking(move || LidarModel::open(&file, card, Some(&expected), options, sessions))
                .await??;
        tracing::info!(model = loaded.card.name(), path = %loaded.path.display(), "LiDAR model ready");
        let _ = self.loaded.set(Arc::new(loaded));
        Ok(())
    }

    async fn process(&self, frames: Arc<[Frame]>) -> Result<Vec<FrameOutcome>, BatchError> {
        let model = Arc::clone(self.model()?);
        tokio::task::spawn_blocking(move || frames.iter().map(|frame| annotate(frame, &model)).collect())
            .await
            .map_err(|e| BatchError::Fail(format!("the LiDAR worker failed: {e}")))
    }
}
