//! Demonstration sets: stored idempotently by the hash of their canonical JSON, and deleted
//! unless an unfinished experiment learns from them.

use abs_core::demonstration::{self, DemonstrationSet, Format};
use anyhow::anyhow;
use serde_json::Value;
use sha2::{Digest, Sha256};

use super::store::{self, NewDemonstration};
use super::views::demonstration_json;
use super::{Engine, Refusal};

impl Engine {
    /// Store a validated set (idempotently, by content hash); returns its view and whether it
    /// is new.
    pub async fn store_demonstration(
        &self,
        set: &DemonstrationSet,
    ) -> Result<(Value, String, bool), Refusal> {
        let data = demonstration::write(Format::Json, set)
            .map_err(|e| Refusal::Unprocessable(e.to_string()))?;
        let most = self.settings.stored_set_bytes;
        if data.len() > most {
            return Err(Refusal::Unprocessable(format!(
                "the set is {} bytes as the JSON document it would be stored as, more than the \
                 {most} a set may be (--max-body-bytes, what a JSON upload may send); split it",
                data.len()
            )));
        }
        let sha = Sha256::digest(&data).iter().map(|b| format!("{b:02x}")).collect::<String>();
        let statistics = serde_json::to_value(set.statistics())
            .map_err(|e| Refusal::Internal(anyhow!("{e}")))?;
        let (row, created) = self
            .store
            .insert_demonstration(&NewDemonstration {
                name: &set.name,
                task: set.task.name(),
                source: &set.source,
                sha256: &sha,
                episodes: set.episodes.len() as i64,
                steps: set.steps() as i64,
                statistics: &statistics,
                data: &data,
            })
            .await?;
        Ok((demonstration_json(&row), row.id.clone(), created))
    }

    /// Delete a demonstration set (refused while unfinished experiments use it).
    pub async fn delete_demonstration(&self, id: i64) -> Result<store::DeleteOutcome, Refusal> {
        Ok(self.store.delete_demonstration(id).await?)
    }
}
