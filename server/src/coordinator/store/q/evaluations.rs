//! Evaluations of a policy or the demonstrator on test cases.

use super::*;

/// Insert an evaluation; returns its id.
#[allow(clippy::too_many_arguments)]
pub async fn insert_evaluation(
    tx: &mut Tx,
    experiment: Option<i64>,
    comparison: Option<i64>,
    task: &str,
    agent: &str,
    purpose: &str,
    cases: &str,
) -> Result<i64> {
    let row = sqlx::query(
        "INSERT INTO evaluations (experiment_id, comparison_id, task, agent, purpose, cases, \
         status, created_at) VALUES ($1, $2, $3, $4, $5, $6, 'pending', $7) RETURNING id",
    )
    .bind(experiment)
    .bind(comparison)
    .bind(task)
    .bind(agent)
    .bind(purpose)
    .bind(cases)
    .bind(now_ms())
    .fetch_one(tx.connection())
    .await?;
    Ok(row.try_get(0)?)
}

/// Attach an evaluation's job.
pub async fn set_evaluation_job(tx: &mut Tx, evaluation: i64, job: i64) -> Result<()> {
    sqlx::query("UPDATE evaluations SET job_id = $1 WHERE id = $2")
        .bind(job)
        .bind(evaluation)
        .execute(tx.connection())
        .await?;
    Ok(())
}

/// Finish a pending evaluation.
pub async fn finish_evaluation(
    tx: &mut Tx,
    evaluation: i64,
    status: &str,
    results: Option<&str>,
) -> Result<()> {
    sqlx::query(
        "UPDATE evaluations SET status = $1, results = $2 WHERE id = $3 AND status = 'pending'",
    )
    .bind(status)
    .bind(results)
    .bind(evaluation)
    .execute(tx.connection())
    .await?;
    Ok(())
}

/// End every pending evaluation of an experiment with `status`.
pub async fn end_evaluations(tx: &mut Tx, experiment: i64, status: &str) -> Result<()> {
    sqlx::query(
        "UPDATE evaluations SET status = $1 WHERE experiment_id = $2 AND status = 'pending'",
    )
    .bind(status)
    .bind(experiment)
    .execute(tx.connection())
    .await?;
    Ok(())
}

/// An evaluation.
pub async fn evaluation(tx: &mut Tx, id: i64) -> Result<Option<EvaluationRow>> {
    let row = sqlx::query(&format!("SELECT {EVALUATION_COLUMNS} FROM evaluations WHERE id = $1"))
        .bind(id)
        .fetch_optional(tx.connection())
        .await?;
    row.as_ref().map(EvaluationRow::from_row).transpose()
}

/// The evaluations of an experiment, or (without one) of a comparison.
pub async fn evaluations_of(
    tx: &mut Tx,
    experiment: Option<i64>,
    comparison: Option<i64>,
) -> Result<Vec<EvaluationRow>> {
    // One indexed column per query (an OR of two would scan the table).
    let (column, id) = match (experiment, comparison) {
        (Some(experiment), _) => ("experiment_id", experiment),
        (None, Some(comparison)) => ("comparison_id", comparison),
        (None, None) => return Ok(Vec::new()),
    };
    let rows = sqlx::query(&format!(
        "SELECT {EVALUATION_COLUMNS} FROM evaluations WHERE {column} = $1 ORDER BY id"
    ))
    .bind(id)
    .fetch_all(tx.connection())
    .await?;
    rows.iter().map(EvaluationRow::from_row).collect()
}
