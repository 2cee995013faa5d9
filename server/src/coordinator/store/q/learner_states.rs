//! Learner states (the DQN an iteration warm-starts from) and the loop's progress that names them.
//!
//! A state is stored whole or as a delta onto another attempt's state, a chain of at most a few
//! deltas from a whole one; whatever keeps a state keeps its chain. Every statement that deletes
//! rows notes their files ([`Tx::removed`]), which go once the transaction commits.

use super::*;

/// One stored link of a learner state's chain.
#[derive(Debug, Clone)]
pub struct StateLink {
    /// The attempt that produced it.
    pub attempt: String,
    /// The attempt whose state it is a delta onto (none: a whole state).
    pub base: Option<String>,
    /// Deltas from the nearest whole state.
    pub depth: i64,
    /// Its bytes' digest when they are a file of the learner-state directory.
    pub digest: Option<String>,
    /// Its bytes when they are in the database (else empty).
    pub data: Vec<u8>,
}

/// Most links a chain is read through: far above the depth at which the coordinator makes a
/// delta whole again, so only a damaged store reaches it.
const MAX_CHAIN: i64 = 64;

/// The links that make `attempt`'s learner state, the whole state first and then each delta
/// onto it in order; empty when the attempt has no stored state.
pub async fn learner_chain(tx: &mut Tx, attempt: &str) -> Result<Vec<StateLink>> {
    let rows = sqlx::query(
        "WITH RECURSIVE chain(attempt_id, base_attempt, depth, digest, data, hops) AS ( \
         SELECT attempt_id, base_attempt, depth, digest, data, 0 FROM learner_states \
         WHERE attempt_id = $1 \
         UNION ALL SELECT s.attempt_id, s.base_attempt, s.depth, s.digest, s.data, c.hops + 1 \
         FROM learner_states s JOIN chain c ON s.attempt_id = c.base_attempt \
         WHERE c.base_attempt IS NOT NULL AND c.hops < $2) \
         SELECT attempt_id, base_attempt, depth, digest, data FROM chain ORDER BY hops DESC",
    )
    .bind(attempt)
    .bind(MAX_CHAIN)
    .fetch_all(tx.connection())
    .await?;
    let links: Vec<StateLink> = rows
        .iter()
        .map(|row| StateLink {
            attempt: row.get(0),
            base: row.get(1),
            depth: row.get(2),
            digest: row.get(3),
            data: row.get(4),
        })
        .collect();
    if let Some(first) = links.first()
        && first.base.is_some()
    {
        anyhow::bail!(
            "the learner state of attempt {attempt} is a delta onto {}, which is not stored",
            first.base.as_deref().unwrap_or_default()
        );
    }
    if links.iter().enumerate().any(|(index, link)| link.depth != index as i64) {
        anyhow::bail!("the learner state of attempt {attempt} has a broken chain of deltas");
    }
    Ok(links)
}

/// The learner state stored in the experiment's own column, before the learner-state table.
pub async fn legacy_learner_state(tx: &mut Tx, experiment: i64) -> Result<Option<Vec<u8>>> {
    let row = sqlx::query("SELECT learner_state FROM experiments WHERE id = $1")
        .bind(experiment)
        .fetch_optional(tx.connection())
        .await?;
    Ok(row.and_then(|row| row.get::<Option<Vec<u8>>, _>(0)))
}

/// The files (attempt, digest) of rows read as `attempt_id, digest`: those with a digest.
pub fn state_files(rows: &[sqlx::any::AnyRow]) -> Vec<(String, String)> {
    rows.iter()
        .filter_map(|row| Some((row.get::<String, _>(0), row.get::<Option<String>, _>(1)?)))
        .collect()
}

/// Note the files of deleted rows for the commit to remove.
fn removed(tx: &mut Tx, rows: &[sqlx::any::AnyRow]) {
    tx.removed(state_files(rows));
}

/// The attempts a kept state's chain runs through, as an SQL set over `kept(a)` whose first
/// members `roots` selects.
fn with_chains(roots: &str) -> String {
    format!(
        "WITH RECURSIVE kept(a) AS (SELECT r.a FROM ({roots}) r WHERE r.a IS NOT NULL \
         UNION SELECT s.base_attempt FROM learner_states s JOIN kept k ON s.attempt_id = k.a \
         WHERE s.base_attempt IS NOT NULL)"
    )
}

/// After an iteration is recorded: the loop's checkpoint, and the attempt whose learner state
/// the next iteration warm-starts from (the other candidates' states and older ones go, but
/// for the chain it is composed from).
pub async fn set_progress(
    tx: &mut Tx,
    id: i64,
    checkpoint: &str,
    learner_attempt: Option<&str>,
) -> Result<()> {
    sqlx::query(
        "UPDATE experiments SET checkpoint = $1, learner_attempt = $2, learner_state = NULL, \
         updated_at = $3 WHERE id = $4",
    )
    .bind(checkpoint)
    .bind(learner_attempt)
    .bind(now_ms())
    .bind(id)
    .execute(tx.connection())
    .await?;
    let sql = format!(
        "{} DELETE FROM learner_states WHERE experiment_id = $1 AND attempt_id NOT IN \
         (SELECT a FROM kept) RETURNING attempt_id, digest",
        with_chains("SELECT CAST($2 AS TEXT) AS a")
    );
    let rows = sqlx::query(&sql)
        .bind(id)
        .bind(learner_attempt.unwrap_or(""))
        .fetch_all(tx.connection())
        .await?;
    removed(tx, &rows);
    Ok(())
}

/// Drop every learner state of an experiment (it has ended, selected its policy, or goes).
pub async fn drop_learner_states(tx: &mut Tx, id: i64) -> Result<()> {
    let rows = sqlx::query(
        "DELETE FROM learner_states WHERE experiment_id = $1 RETURNING attempt_id, digest",
    )
    .bind(id)
    .fetch_all(tx.connection())
    .await?;
    removed(tx, &rows);
    sqlx::query(
        "UPDATE experiments SET learner_state = NULL, learner_attempt = NULL WHERE id = $1",
    )
    .bind(id)
    .execute(tx.connection())
    .await?;
    Ok(())
}

/// Keep only the learner state an ended experiment's checkpoint warm-starts from (the one an
/// extension or a resume goes on from), with its chain; drop its others.
pub async fn keep_checkpoint_learner(tx: &mut Tx, id: i64) -> Result<()> {
    let sql = format!(
        "{} DELETE FROM learner_states WHERE experiment_id = $1 AND attempt_id NOT IN \
         (SELECT a FROM kept) RETURNING attempt_id, digest",
        with_chains("SELECT learner_attempt AS a FROM experiments WHERE id = $1")
    );
    let rows = sqlx::query(&sql).bind(id).fetch_all(tx.connection()).await?;
    removed(tx, &rows);
    Ok(())
}

/// Drop the learner states no experiment keeps — neither the one its checkpoint warm-starts
/// from nor a running job's current attempt's, nor a link of their chains — `batch` at most;
/// returns how many went.
pub async fn drop_orphan_learner_states(tx: &mut Tx, batch: i64) -> Result<u64> {
    let sql = format!(
        "{} DELETE FROM learner_states WHERE attempt_id IN (SELECT s.attempt_id FROM \
         learner_states s WHERE s.attempt_id NOT IN (SELECT a FROM kept) LIMIT $1) \
         RETURNING attempt_id, digest",
        with_chains(
            "SELECT learner_attempt AS a FROM experiments UNION SELECT j.current_attempt AS a \
             FROM jobs j JOIN experiments e ON e.id = j.experiment_id \
             WHERE e.status IN ('pending', 'running')"
        )
    );
    let rows = sqlx::query(&sql).bind(batch).fetch_all(tx.connection()).await?;
    removed(tx, &rows);
    Ok(rows.len() as u64)
}

/// Whether an experiment still has the learner state its checkpoint warm-starts from.
pub async fn has_checkpoint_learner(tx: &mut Tx, id: i64) -> Result<bool> {
    let found: Option<i64> = sqlx::query_scalar(
        "SELECT 1 FROM experiments e WHERE e.id = $1 AND (e.learner_state IS NOT NULL OR \
         EXISTS (SELECT 1 FROM learner_states s WHERE s.experiment_id = e.id \
         AND s.attempt_id = e.learner_attempt))",
    )
    .bind(id)
    .fetch_optional(tx.connection())
    .await?;
    Ok(found.is_some())
}

/// Which of `files` (attempt, digest) no stored row names: the sweep's leftovers.
pub async fn unnamed_state_files(
    tx: &mut Tx,
    files: &[(String, String)],
) -> Result<Vec<(String, String)>> {
    unnamed_files(tx, files, "SELECT attempt_id, digest FROM learner_states WHERE attempt_id").await
}

/// Which of `files` (attempt, digest) the rows of `select` (a query of attempt and digest up to
/// the attempt's column, the `IN` list added here) do not name.
pub(super) async fn unnamed_files(
    tx: &mut Tx,
    files: &[(String, String)],
    select: &str,
) -> Result<Vec<(String, String)>> {
    let mut unnamed = Vec::new();
    for chunk in files.chunks(500) {
        let marks: Vec<String> = (1..=chunk.len()).map(|i| format!("${i}")).collect();
        let sql = format!("{select} IN ({})", marks.join(", "));
        let mut query = sqlx::query(&sql);
        for (attempt, _) in chunk {
            query = query.bind(attempt);
        }
        let named: std::collections::HashSet<(String, String)> =
            state_files(&query.fetch_all(tx.connection()).await?).into_iter().collect();
        unnamed.extend(chunk.iter().filter(|file| !named.contains(*file)).cloned());
    }
    Ok(unnamed)
}
