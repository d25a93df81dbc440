//! The ONNX Runtime: finding the library, opening sessions, and checking a model file
//! against its card before any frame is touched.
//!
//! `ort` is built with `load-dynamic`: nothing is downloaded at build time; the runtime
//! library (`libonnxruntime.so`, from the PyPI wheel `onnxruntime==1.31.1`) is found at run
//! time: `ORT_DYLIB_PATH`, else the installed Python package, else the usual system paths.
//! `ort`'s errors are not `Send`, so they become strings here, at the module boundary.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::environment::Environment;
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::{TensorElementType, ValueType};

use crate::model::card::{Card, InputDtype, Layout, OutputSpec};

/// What to install when no runtime is found.
pub const INSTALL_HINT: &str = "install it with `pip install onnxruntime==1.31.1` (drivemeta finds the Python package), \
     or set ORT_DYLIB_PATH to a libonnxruntime.so (1.17 or newer)";

/// Why a model cannot be used. Messages say what to change.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    #[error("ONNX Runtime not available: {0}")]
    Runtime(String),
    #[error("{path}: cannot load the model: {reason}")]
    Load { path: String, reason: String },
    #[error("model {model} does not match its card:\n  - {}", problems.join("\n  - "))]
    Mismatch { model: String, problems: Vec<String> },
    #[error("{0}")]
    Other(String),
}

/// Where sessions run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ExecutionProvider {
    #[default]
    Cpu,
    Cuda,
}

/// How sessions are built.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SessionOptions {
    pub provider: ExecutionProvider,
    /// Threads one inference may use. The image stage runs one session per worker, each
    /// single-threaded, so that decoding and inference of different frames overlap.
    pub intra_op_threads: usize,
}

impl Default for SessionOptions {
    fn default() -> Self {
        SessionOptions { provider: ExecutionProvider::Cpu, intra_op_threads: 1 }
    }
}

static ENVIRONMENT: OnceLock<Result<(PathBuf, Environment), String>> = OnceLock::new();

/// The process's ONNX Runtime environment, loading the library on first use.
pub fn environment() -> Result<&'static Environment, ModelError> {
    runtime().map(|(_, environment)| environment)
}

/// The runtime library in use.
pub fn library_path() -> Result<&'static Path, ModelError> {
    runtime().map(|(path, _)| path.as_path())
}

fn runtime() -> Result<(&'static PathBuf, &'static Environment), ModelError> {
    let loaded = ENVIRONMENT.get_or_init(|| {
        let path = locate_library()?;
        let builder = ort::init_from(&path).map_err(|e| format!("{}: {e}; {INSTALL_HINT}", path.display()))?;
        let environment = builder.with_name("drivemeta").build().map_err(|e| format!("{}: {e}", path.display()))?;
        tracing::debug!(library = %path.display(), "ONNX Runtime loaded");
        Ok((path, environment))
    });
    match loaded {
        Ok((path, environment)) => Ok((path, environment)),
        Err(reason) => Err(ModelError::Runtime(reason.clone())),
    }
}

/// Finds `libonnxruntime`: `ORT_DYLIB_PATH`, the Python package, then system paths.
pub(crate) fn locate_library() -> Result<PathBuf, String> {
    if let Some(path) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        let path = PathBuf::from(path);
        return if path.is_file() {
            Ok(path)
        } else {
            Err(format!("ORT_DYLIB_PATH={} is not a file; {INSTALL_HINT}", path.display()))
        };
    }
    let mut searched = Vec::new();
    for python in ["python3", "python"] {
        if let Some(dir) = python_package_dir(python) {
            let capi = dir.join("capi");
            if let Some(found) = library_in(&capi) {
                return Ok(found);
            }
            searched.push(capi);
        }
    }
    for dir in [
        "/usr/local/lib",
        "/usr/lib",
        "/usr/lib/x86_64-linux-gnu",
        "/usr/lib/aarch64-linux-gnu",
        "/opt/onnxruntime/lib",
    ] {
        let dir = PathBuf::from(dir);
        if let Some(found) = library_in(&dir) {
            return Ok(found);
        }
        searched.push(dir);
    }
    let searched: Vec<String> = searched.iter().map(|p| p.display().to_string()).collect();
    Err(format!("no libonnxruntime found (ORT_DYLIB_PATH unset; looked in {}); {INSTALL_HINT}", searched.join(", ")))
}

/// The `onnxruntime` package folder of a Python interpreter, if it has one.
fn python_package_dir(python: &str) -> Option<PathBuf> {
    let output = std::process::Command::new(python)
        .args(["-c", "import importlib.util as u, os; s = u.find_spec('onnxruntime'); print(os.path.dirname(s.origin) if s and s.origin else '')"])
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    let text = String::from_utf8(output.stdout).ok()?;
    let dir = text.trim();
    (output.status.success() && !dir.is_empty()).then(|| PathBuf::from(dir))
}

/// `libonnxruntime.so[.VERSION]` (or `.dylib`) in `dir`, preferring the versioned file.
fn library_in(dir: &Path) -> Option<PathBuf> {
    let mut candidates: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|path| {
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
            (name.starts_with("libonnxruntime.so") || (name.starts_with("libonnxruntime") && name.ends_with(".dylib")))
                && !name.contains("providers")
        })
        .collect();
    candidates.sort_by_key(|p| std::cmp::Reverse(p.as_os_str().len()));
    candidates.into_iter().next()
}

/// Opens a session on a model file.
pub fn open_session(path: &Path, options: SessionOptions) -> Result<Session, ModelError> {
    let environment = environment()?;
    let load = |reason: String| ModelError::Load { path: path.display().to_string(), reason };
    let mut builder = Session::builder(environment).map_err(|e| load(e.to_string()))?;
    builder = builder.with_optimization_level(GraphOptimizationLevel::All).map_err(|e| load(e.to_string()))?;
    builder = builder.with_intra_threads(options.intra_op_threads.max(1)).map_err(|e| load(e.to_string()))?;
    builder = builder.with_inter_threads(1).map_err(|e| load(e.to_string()))?;
    if options.provider == ExecutionProvider::Cuda {
        let cuda = ort::ep::CUDA::default().build().error_on_failure();
        builder = builder.with_execution_providers([cuda]).map_err(|e| {
            load(format!("the CUDA execution provider is not usable ({e}); install onnxruntime-gpu with CUDA, or set image.execution_provider = \"cpu\""))
        })?;
    }
    builder.commit_from_file(path).map_err(|e| load(e.to_string()))
}

/// A tensor's element type and shape (`-1` for dynamic dimensions).
pub(crate) fn tensor_info(value: &ValueType) -> Option<(TensorElementType, Vec<i64>)> {
    match value {
        ValueType::Tensor { ty, shape, .. } => Some((*ty, shape.to_vec())),
        _ => None,
    }
}

pub(crate) fn shape_text(shape: &[i64]) -> String {
    let dims: Vec<String> = shape.iter().map(|d| if *d < 0 { "?".to_string() } else { d.to_string() }).collect();
    format!("[{}]", dims.join(", "))
}

fn is_integer(ty: TensorElementType) -> bool {
    use TensorElementType::*;
    matches!(ty, Int64 | Int32 | Int16 | Int8 | Uint8 | Uint16 | Uint32 | Uint64)
}

/// Checks the session's declared inputs and outputs against the card. Every problem is
/// listed, with what the model actually has.
pub fn check_signature(session: &Session, card: &Card, model: &str) -> Result<(), ModelError> {
    let mut problems = Vec::new();
    let spec = &card.card.input;
    let inputs: Vec<String> =
        session.inputs().iter().map(|i| format!("{} {}", i.name(), describe(i.dtype()))).collect();
    match session.inputs().iter().find(|i| i.name() == spec.name) {
        None => problems.push(format!(
            "the card's input '{}' is not an input of the model (it has: {})",
            spec.name,
            inputs.join(", ")
        )),
        Some(input) => match tensor_info(input.dtype()) {
            None => problems.push(format!("input '{}' is not a tensor", spec.name)),
            Some((ty, shape)) => {
                let want = match spec.dtype {
                    InputDtype::Uint8 => TensorElementType::Uint8,
                    InputDtype::Float32 => TensorElementType::Float32,
                };
                if ty != want {
                    problems.push(format!("input '{}' is {ty:?}, the card says {:?}", spec.name, spec.dtype));
                }
                if shape.len() != 4 {
                    problems.push(format!(
                        "input '{}' has rank {} {}, the card's {:?} layout needs rank 4",
                        spec.name,
                        shape.len(),
                        shape_text(&shape),
                        spec.layout
                    ));
                } else {
                    let expected = match spec.layout {
                        Layout::Nchw => [1, 3, i64::from(spec.height), i64::from(spec.width)],
                        Layout::Nhwc => [1, i64::from(spec.height), i64::from(spec.width), 3],
                    };
                    let fits = shape.iter().zip(expected).all(|(have, want)| *have < 0 || *have == want);
                    if !fits {
                        problems.push(format!(
                            "input '{}' has shape {}, the card implies {} ({:?}, {}x{})",
                            spec.name,
                            shape_text(&shape),
                            shape_text(&expected),
                            spec.layout,
                            spec.width,
                            spec.height
                        ));
                    }
                }
            }
        },
    }
    for extra in session.inputs().iter().filter(|i| i.name() != spec.name) {
        problems.push(format!("the model has an input '{}' the card does not feed", extra.name()));
    }
    let outputs: Vec<String> =
        session.outputs().iter().map(|o| format!("{} {}", o.name(), describe(o.dtype()))).collect();
    for name in card.card.output.tensor_names() {
        let Some(output) = session.outputs().iter().find(|o| o.name() == name) else {
            problems.push(format!(
                "the card's output '{name}' is not an output of the model (it has: {})",
                outputs.join(", ")
            ));
            continue;
        };
        let Some((ty, shape)) = tensor_info(output.dtype()) else {
            problems.push(format!("output '{name}' is not a tensor"));
            continue;
        };
        problems.extend(check_output(&card.card.output, card, name, ty, &shape));
    }
    if problems.is_empty() { Ok(()) } else { Err(ModelError::Mismatch { model: model.to_string(), problems }) }
}

/// Whether the model takes several inputs stacked on the batch axis of one call: its input's
/// first dimension must be dynamic, and its outputs must have a batch axis (instance masks
/// have none: their first axis counts instances).
pub(crate) fn check_batching(session: &Session, card: &Card) -> Result<(), String> {
    if let OutputSpec::Masks { masks, .. } = &card.card.output {
        return Err(format!(
            "the instance-mask output '{masks}' has no batch axis, so the model reads one input per call"
        ));
    }
    let spec = &card.card.input;
    let declared = session.inputs().iter().find(|i| i.name() == spec.name).and_then(|i| tensor_info(i.dtype()));
    if let Some((_, shape)) = declared
        && let Some(&batch) = shape.first()
        && batch >= 0
    {
        return Err(format!(
            "input '{}' has a fixed batch of {batch} {}; stacking inputs needs a model exported with a dynamic batch axis",
            spec.name,
            shape_text(&shape)
        ));
    }
    Ok(())
}

fn describe(value: &ValueType) -> String {
    match tensor_info(value) {
        Some((ty, shape)) => format!("{ty:?}{}", shape_text(&shape)),
        None => "(not a tensor)".into(),
    }
}

/// What one output must look like for the card's output kind.
fn check_output(spec: &OutputSpec, card: &Card, name: &str, ty: TensorElementType, shape: &[i64]) -> Vec<String> {
    let mut problems = Vec::new();
    let mut want = |ok: bool, what: String| {
        if !ok {
            problems.push(format!("output '{name}' is {ty:?}{}: {what}", shape_text(shape)));
        }
    };
    let float = ty == TensorElementType::Float32;
    match spec {
        OutputSpec::Logits { .. } => {
            want(float, "logits must be float32".into());
            want(shape.len() == 4, "logits must be [N, C, h, w]".into());
            if shape.len() == 4 && shape[1] >= 0 {
                want(
                    shape[1] as usize == card.class_count(),
                    format!("{} logit channels, but the card lists {} classes", shape[1], card.class_count()),
                );
            }
        }
        OutputSpec::Labels { .. } => {
            want(is_integer(ty), "a label map must hold integer class ids".into());
            want(shape.len() == 3 || (shape.len() == 4 && shape[1] <= 1), "a label map must be [N, h, w]".into());
        }
        OutputSpec::Boxes { boxes, scores, classes, count, .. } => {
            if name == boxes {
                want(float, "boxes must be float32".into());
                want(shape.len() == 3 && (shape[2] == 4 || shape[2] < 0), "boxes must be [N, K, 4]".into());
            } else if name == scores {
                want(float, "scores must be float32".into());
                want(shape.len() == 2, "scores must be [N, K]".into());
            } else if name == classes {
                want(float || is_integer(ty), "classes must be numbers".into());
                want(shape.len() == 2, "classes must be [N, K]".into());
            } else if Some(name) == count.as_deref() {
                want(float || is_integer(ty), "the detection count must be a number".into());
                want(shape.len() == 1, "the detection count must be [N]".into());
            }
        }
        OutputSpec::Masks { masks, scores, classes, .. } => {
            if name == masks {
                want(float, "masks must be float32".into());
                want(shape.len() == 4 || shape.len() == 3, "masks must be [K, 1, h, w] or [K, h, w]".into());
            } else if name == scores {
                want(float, "mask scores must be float32".into());
                want(shape.len() == 1 || shape.len() == 2, "mask scores must be [K]".into());
            } else if name == classes {
                want(float || is_integer(ty), "mask classes must be numbers".into());
                want(shape.len() == 1 || shape.len() == 2, "mask classes must be [K]".into());
            }
        }
    }
    problems
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn library_search_prefers_versioned_files() {
        let dir = tempfile::tempdir().unwrap();
        for name in ["libonnxruntime.so", "libonnxruntime.so.1.31.1", "libonnxruntime_providers_shared.so"] {
            std::fs::write(dir.path().join(name), b"").unwrap();
        }
        let found = library_in(dir.path()).unwrap();
        assert_eq!(found.file_name().unwrap(), "libonnxruntime.so.1.31.1");
        assert_eq!(library_in(&dir.path().join("missing")), None);
    }
}
