//! Registered models (`drivemeta model add|list|check`): a model file's absolute path, its
//! sha256 and its card, stored as canonical JSON so a later edit of the card file cannot
//! silently change what results mean.

use std::path::PathBuf;

use super::sql::params;
use super::{Catalogue, now_text};
use crate::model::{Card, ModelRegistry, RegisteredModel};

/// What registering did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Registration {
    Added,
    /// Already registered with the same file, checksum and card.
    Unchanged,
    Replaced,
}

impl Catalogue {
    /// Registers a model under its card's name. A different model under the same name is
    /// refused unless `replace`.
    pub async fn register_model(
        &self,
        path: &std::path::Path,
        sha256: &str,
        card: &Card,
        replace: bool,
    ) -> anyhow::Result<Registration> {
        let card_json = card.to_json().to_string();
        let path_text = path.display().to_string();
        let existing = self.model(card.name()).await?;
        let registration = match &existing {
            Some(old) if old.sha256 == sha256 && old.path == path && old.card == *card => {
                return Ok(Registration::Unchanged);
            }
            Some(old) if !replace => anyhow::bail!(
                "a model named '{}' is already registered ({}, sha256 {}); pass --replace to register this one instead, \
                 or give the card another name",
                card.name(),
                old.path.display(),
                &old.sha256[..12]
            ),
            Some(_) => Registration::Replaced,
            None => Registration::Added,
        };
        const UPSERT: &str = "ON CONFLICT (name) DO UPDATE SET path = excluded.path, sha256 = excluded.sha256,
                 card = excluded.card, added_at = excluded.added_at";
        let insert = format!("INSERT INTO models (name, path, sha256, card, added_at) VALUES (?, ?, ?, ?, ?) {UPSERT}");
        self.sql()
            .execute(&insert, &params![card.name(), &path_text, sha256, &card_json, &now_text()])
            .await
            .map_err(|e| self.sql_error(e))?;
        Ok(registration)
    }

    /// The model registered under `name`.
    pub async fn model(&self, name: &str) -> anyhow::Result<Option<RegisteredModel>> {
        Ok(self.models().await?.into_iter().find(|m| m.name == name))
    }

    /// Every registered model, by name.
    pub async fn models(&self) -> anyhow::Result<Vec<RegisteredModel>> {
        const SELECT: &str = "SELECT name, path, sha256, card, added_at FROM models ORDER BY name";
        let rows = self.sql().fetch_all(SELECT, &[]).await.map_err(|e| self.sql_error(e))?;
        let rows = rows
            .iter()
            .map(|row| Ok([row.text(0)?, row.text(1)?, row.text(2)?, row.text(3)?, row.text(4)?]))
            .collect::<Result<Vec<[String; 5]>, sqlx::Error>>()
            .map_err(|e| self.sql_error(e))?;
        rows.into_iter().map(registered).collect()
    }
}

fn registered(row: [String; 5]) -> anyhow::Result<RegisteredModel> {
    let [name, path, sha256, card_json, added_at] = row;
    let card = serde_json::from_str(&card_json)
        .map_err(|e| e.to_string())
        .and_then(Card::validate)
        .map_err(|e| anyhow::anyhow!("the stored card of model '{name}' is unreadable ({e}); register it again"))?;
    Ok(RegisteredModel { name, path: PathBuf::from(path), sha256, card, added_at })
}

/// The image and LiDAR stages look their models up through this.
#[async_trait::async_trait]
impl ModelRegistry for Catalogue {
    async fn model(&self, name: &str) -> anyhow::Result<Option<RegisteredModel>> {
        Catalogue::model(self, name).await
    }

    async fn models(&self) -> anyhow::Result<Vec<RegisteredModel>> {
        Catalogue::models(self).await
    }

    fn location(&self) -> String {
        Catalogue::location(self).to_string()
    }
}
