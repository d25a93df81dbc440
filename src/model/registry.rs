//! The models a catalogue has registered (`drivemeta model add`), as the stages that run them
//! look them up: [`ModelRegistry`] is what a stage is handed, not the catalogue itself.

use std::path::PathBuf;

use super::Card;

/// A model as registered: the file's absolute path, its sha256 and its card as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct RegisteredModel {
    pub name: String,
    pub path: PathBuf,
    pub sha256: String,
    pub card: Card,
    pub added_at: String,
}

/// Where registered models are looked up (the catalogue implements it).
#[async_trait::async_trait]
pub trait ModelRegistry: Send + Sync {
    /// The model registered under `name`.
    async fn model(&self, name: &str) -> anyhow::Result<Option<RegisteredModel>>;
    /// Every registered model, by name.
    async fn models(&self) -> anyhow::Result<Vec<RegisteredModel>>;
    /// Where the models are registered, for messages (a catalogue's location, no password).
    fn location(&self) -> String;
}
