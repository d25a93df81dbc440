//! A configuration value its check refuses: which key, and the rule it breaks. The checks
//! live with what they configure (a stage's section in its module, the LiDAR depth gate in
//! `lidar::depth_gate`); this is the error they share, so that a caller can tell which key
//! is wrong without reading the message; and how a section's paths are read
//! (`resolve_relative`).

use std::path::{Path, PathBuf};

/// `key` breaks `rule`; shown as "`key` `rule`" (`lidar.depth_gate.min_gap_m must be a
/// positive number`).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{key} {rule}")]
pub struct InvalidSetting {
    /// The key, dotted from the configuration file's top (`lidar.depth_gate.min_gap_m`).
    pub key: String,
    /// What the value must be, and where it helps, what it was.
    pub rule: String,
}

impl InvalidSetting {
    pub fn new(key: impl Into<String>, rule: impl Into<String>) -> InvalidSetting {
        InvalidSetting { key: key.into(), rule: rule.into() }
    }
}

/// Makes relative paths relative to `base` (the configuration file's folder).
pub(crate) fn resolve_relative<const N: usize>(base: &Path, paths: [&mut Option<PathBuf>; N]) {
    for path in paths.into_iter().flatten() {
        if path.is_relative() {
            *path = base.join(&*path);
        }
    }
}
