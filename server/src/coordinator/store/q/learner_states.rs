//! Learner states (the DQN an iteration warm-starts from) and the loop's progress that names them.

use super::*;

/// The learner state an attempt produced; before the learner-state table, the experiment's own
/// column (`attempt` absent).
pub async fn learner_state(
    tx: &mut Tx,
    experiment: i64,
    attempt: Option<&str>,
) -> Result<Option<Vec<u8>>> {
    let row = match attempt {
        Some(attempt) => {
            sqlx::query("SELECT data FROM learner_states WHERE attempt_id = $1")
                .bind(attempt)
                .fetch_optional(tx.connection())
                .await?
        }
        None => {
            sqlx::query("SELECT learner_state FROM experiments WHERE id = $1")
                .bind(experiment)
                .fetch_optional(tx.connection())
                .await?
        }
    };
    Ok(row.and_then(|row| row.get::<Option<Vec<u8>>, _>(0)))
}

/// After an iteration is recorded: the loop's checkpoint, and the attempt whose learner state
/// the next iteration warm-starts from (the other candidates' states and older ones go).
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
    sqlx::query("DELETE FROM learner_states WHERE experiment_id = $1 AND attempt_id <> $2")
        .bind(id)
        .bind(learner_attempt.unwrap_or(""))
        .execute(tx.connection())
        .await?;
    Ok(())
}

/// Drop the policies an experiment's iterations keep (the deployed one is kept apart).
pub async fn drop_iteration_policies(tx: &mut Tx, id: i64) -> Result<()> {
    sqlx::query(
        "UPDATE iterations SET policy = NULL WHERE experiment_id = $1 AND policy IS NOT NULL",
    )
    .bind(id)
    .execute(tx.connection())
    .await?;
    Ok(())
}

/// Drop every learner state of an experiment (it has ended, or selected its policy).
pub async fn drop_learner_states(tx: &mut Tx, id: i64) -> Result<()> {
    sqlx::query("DELETE FROM learner_states WHERE experiment_id = $1")
        .bind(id)
        .execute(tx.connection())
        .await?;
    sqlx::query(
        "UPDATE experiments SET learner_state = NULL, learner_attempt = NULL WHERE id = $1",
    )
    .bind(id)
    .execute(tx.connection())
    .await?;
    Ok(())
}

/// Keep only the learner state an ended experiment's checkpoint warm-starts from (the one an
/// extension or a resume goes on from); drop its others.
pub async fn keep_checkpoint_learner(tx: &mut Tx, id: i64) -> Result<()> {
    sqlx::query(
        "DELETE FROM learner_states WHERE experiment_id = $1 AND attempt_id <> \
         COALESCE((SELECT learner_attempt FROM experiments WHERE id = $1), '')",
    )
    .bind(id)
    .execute(tx.connection())
    .await?;
    Ok(())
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
