//! Registered models (`drivemeta model add|list|check`): a model file's absolute path, its
//! sha256 and its card, stored as canonical JSON so a later edit of the card file cannot
//! silently change what results mean.

use std::path::PathBuf;

use sqlx::Row;

use super::{Catalogue, now_text};
use crate::model::Card;

/// A model as registered.
#[derive(Debug, Clone, PartialEq)]
pub struct RegisteredModel {
    pub name: String,
    pub path: PathBuf,
    pub sha256: String,
    pub card: Card,
    pub added_at: String,
}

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
        sqlx::query(
            "INSERT INTO models (name, path, sha256, card, added_at) VALUES (?, ?, ?, ?, ?)
             ON CONFLICT (name) DO UPDATE SET path = excluded.path, sha256 = excluded.sha256,
                 card = excluded.card, added_at = excluded.added_at",
        )
        .bind(card.name())
        .bind(&path_text)
        .bind(sha256)
        .bind(&card_json)
        .bind(now_text())
        .execute(self.pool())
        .await
        .map_err(|e| self.sql_error(e))?;
        Ok(registration)
    }

    /// The model registered under `name`.
    pub async fn model(&self, name: &str) -> anyhow::Result<Option<RegisteredModel>> {
        let row = sqlx::query("SELECT name, path, sha256, card, added_at FROM models WHERE name = ?")
            .bind(name)
            .fetch_optional(self.pool())
            .await
            .map_err(|e| self.sql_error(e))?;
        row.map(|row| registered(&row)).transpose()
    }

    /// Every registered model, by name.
    pub async fn models(&self) -> anyhow::Result<Vec<RegisteredModel>> {
        let rows = sqlx::query("SELECT name, path, sha256, card, added_at FROM models ORDER BY name")
            .fetch_all(self.pool())
            .await
            .map_err(|e| self.sql_error(e))?;
        rows.iter().map(registered).collect()
    }
}

fn registered(row: &sqlx::sqlite::SqliteRow) -> anyhow::Result<RegisteredModel> {
    let name: String = row.get(0);
    let card_json: String = row.get(3);
    let card = serde_json::from_str(&card_json)
        .map_err(|e| e.to_string())
        .and_then(Card::validate)
        .map_err(|e| anyhow::anyhow!("the stored card of model '{name}' is unreadable ({e}); register it again"))?;
    Ok(RegisteredModel {
        name,
        path: PathBuf::from(row.get::<String, _>(1)),
        sha256: row.get(2),
        card,
        added_at: row.get(4),
    })
}
