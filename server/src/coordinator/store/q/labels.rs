//! Tags and notes on experiments and comparisons.

use super::*;

/// What carries tags and a note.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Labelled {
    /// An experiment.
    Experiment,
    /// A comparison.
    Comparison,
    /// A sweep.
    Sweep,
}

impl Labelled {
    /// The `kind` of its tag rows.
    pub fn kind(self) -> &'static str {
        match self {
            Labelled::Experiment => "experiment",
            Labelled::Comparison => "comparison",
            Labelled::Sweep => "sweep",
        }
    }

    fn table(self) -> &'static str {
        match self {
            Labelled::Experiment => "experiments",
            Labelled::Comparison => "comparisons",
            Labelled::Sweep => "sweeps",
        }
    }
}

/// An owner's tags (in order) and note, or `None` when there is no such owner.
pub async fn labels(
    tx: &mut Tx,
    owner: Labelled,
    id: i64,
) -> Result<Option<(Vec<String>, String)>> {
    let note: Option<String> =
        sqlx::query_scalar(&format!("SELECT note FROM {} WHERE id = $1", owner.table()))
            .bind(id)
            .fetch_optional(tx.connection())
            .await?;
    let Some(note) = note else { return Ok(None) };
    let tags: Vec<String> =
        sqlx::query_scalar("SELECT tag FROM tags WHERE kind = $1 AND owner_id = $2 ORDER BY tag")
            .bind(owner.kind())
            .bind(id)
            .fetch_all(tx.connection())
            .await?;
    Ok(Some((tags, note)))
}

/// Replace an owner's tags and/or note (what is `None` stays); `false` when there is no
/// such owner. The owner's row is locked first, so two edits of one owner apply in turn.
pub async fn set_labels(
    tx: &mut Tx,
    owner: Labelled,
    id: i64,
    tags: Option<&[String]>,
    note: Option<&str>,
) -> Result<bool> {
    let lock = row_lock(tx.backend());
    let found = sqlx::query(&format!("SELECT id FROM {} WHERE id = $1{lock}", owner.table()))
        .bind(id)
        .fetch_optional(tx.connection())
        .await?
        .is_some();
    if !found {
        return Ok(false);
    }
    if let Some(note) = note {
        sqlx::query(&format!("UPDATE {} SET note = $1 WHERE id = $2", owner.table()))
            .bind(note)
            .bind(id)
            .execute(tx.connection())
            .await?;
    }
    if let Some(tags) = tags {
        sqlx::query("DELETE FROM tags WHERE kind = $1 AND owner_id = $2")
            .bind(owner.kind())
            .bind(id)
            .execute(tx.connection())
            .await?;
        for tag in tags {
            sqlx::query("INSERT INTO tags (kind, owner_id, tag) VALUES ($1, $2, $3)")
                .bind(owner.kind())
                .bind(id)
                .bind(tag)
                .execute(tx.connection())
                .await?;
        }
    }
    Ok(true)
}

/// A page of the experiments tagged `tag`, after id `after`; `comparison` limits it to one
/// group.
pub async fn experiments_tagged(
    tx: &mut Tx,
    after: i64,
    limit: i64,
    tag: &str,
    comparison: Option<i64>,
) -> Result<Vec<ExperimentRow>> {
    let group = if comparison.is_some() { " AND comparison_id = $4" } else { "" };
    let sql = format!(
        "SELECT {EXPERIMENT_COLUMNS} FROM experiments WHERE id > $1 AND id IN \
         (SELECT owner_id FROM tags WHERE kind = 'experiment' AND tag = $2){group} \
         ORDER BY id LIMIT $3"
    );
    let mut query = sqlx::query(&sql).bind(after).bind(tag).bind(limit);
    if let Some(group) = comparison {
        query = query.bind(group);
    }
    let rows = query.fetch_all(tx.connection()).await?;
    rows.iter().map(ExperimentRow::from_row).collect()
}

/// A page of the comparisons tagged `tag` after id `after`: id, name, creation time.
pub async fn comparisons_tagged(
    tx: &mut Tx,
    after: i64,
    limit: i64,
    tag: &str,
) -> Result<Vec<(i64, String, i64)>> {
    let rows = sqlx::query(
        "SELECT id, name, created_at FROM comparisons WHERE id > $1 AND id IN \
         (SELECT owner_id FROM tags WHERE kind = 'comparison' AND tag = $2) ORDER BY id LIMIT $3",
    )
    .bind(after)
    .bind(tag)
    .bind(limit)
    .fetch_all(tx.connection())
    .await?;
    rows.iter().map(|row| Ok((row.try_get(0)?, row.try_get(1)?, row.try_get(2)?))).collect()
}
