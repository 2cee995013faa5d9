//! Iterations and the policies they keep, and an experiment's deployed policy.

use super::*;

/// Insert an iteration; `Ok(false)` if it was already recorded. Its policy, trained by
/// `attempt`, goes in the row or, with a learner-state directory and at least the inline size,
/// as a file of its policy folder that the row names.
pub async fn insert_iteration(
    tx: &mut Tx,
    experiment: i64,
    row: &IterationRow,
    policy: Option<&[u8]>,
    attempt: Option<&str>,
    job: i64,
) -> Result<bool> {
    let digest = match policy {
        Some(bytes) => policy_file(tx.policy_folder(bytes.len()), attempt, bytes).await?,
        None => None,
    };
    let (inline, file_attempt) = match &digest {
        Some(_) => (None, attempt),
        None => (policy.map(<[u8]>::to_vec), None),
    };
    Ok(sqlx::query(
        "INSERT INTO iterations (experiment_id, idx, t, w, mu, mu_std, dqn, seconds, policy, \
         job_id, created_at, backend, kernel, mu_by_kind, rollouts, policy_attempt, \
         policy_digest) \
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16, $17) \
         ON CONFLICT (experiment_id, idx) DO NOTHING",
    )
    .bind(experiment)
    .bind(row.index)
    .bind(row.t)
    .bind(&row.w)
    .bind(&row.mu)
    .bind(&row.mu_std)
    .bind(&row.dqn)
    .bind(row.seconds)
    .bind(inline)
    .bind(job)
    .bind(now_ms())
    .bind(&row.backend)
    .bind(&row.kernel)
    .bind(&row.mu_by_kind)
    .bind(row.rollouts)
    .bind(file_attempt)
    .bind(digest.as_deref())
    .execute(tx.connection())
    .await?
    .rows_affected()
        == 1)
}

/// An experiment's iterations, in order.
pub async fn iterations(tx: &mut Tx, experiment: i64) -> Result<Vec<IterationRow>> {
    let rows = sqlx::query(
        "SELECT idx, t, w, mu, mu_std, mu_by_kind, dqn, seconds, backend, kernel, rollouts \
         FROM iterations \
         WHERE experiment_id = $1 ORDER BY idx",
    )
    .bind(experiment)
    .fetch_all(tx.connection())
    .await?;
    rows.iter()
        .map(|row| {
            Ok(IterationRow {
                index: row.try_get("idx")?,
                t: row.try_get("t")?,
                w: row.try_get("w")?,
                mu: row.try_get("mu")?,
                mu_std: row.try_get("mu_std")?,
                mu_by_kind: row.try_get("mu_by_kind")?,
                dqn: row.try_get("dqn")?,
                seconds: row.try_get("seconds")?,
                backend: row.try_get::<Option<String>, _>("backend")?.unwrap_or_default(),
                kernel: row.try_get::<Option<String>, _>("kernel")?.unwrap_or_default(),
                rollouts: row.try_get::<Option<i64>, _>("rollouts")?.unwrap_or_default(),
            })
        })
        .collect()
}

/// An experiment's iterations so far, the latest t, and the seconds the trained ones (all but
/// π⁽⁰⁾) took in all.
pub async fn iteration_count(tx: &mut Tx, experiment: i64) -> Result<(i64, Option<f64>, f64)> {
    let row = sqlx::query(
        "SELECT COUNT(*), (SELECT t FROM iterations WHERE experiment_id = $1 \
         ORDER BY idx DESC LIMIT 1), SUM(CASE WHEN idx > 0 THEN seconds ELSE 0.0 END) \
         FROM iterations WHERE experiment_id = $1",
    )
    .bind(experiment)
    .fetch_one(tx.connection())
    .await?;
    Ok((row.try_get(0)?, row.try_get(1)?, row.try_get::<Option<f64>, _>(2)?.unwrap_or(0.0)))
}

/// An iteration's policy: from its row, or from the file the row names (checked against its
/// digest).
pub async fn iteration_policy(tx: &mut Tx, experiment: i64, index: i64) -> Result<Option<Vec<u8>>> {
    let row = sqlx::query(
        "SELECT policy, policy_attempt, policy_digest FROM iterations \
         WHERE experiment_id = $1 AND idx = $2",
    )
    .bind(experiment)
    .bind(index)
    .fetch_optional(tx.connection())
    .await?;
    let Some(row) = row else { return Ok(None) };
    match (row.get::<Option<String>, _>(1), row.get::<Option<String>, _>(2)) {
        (Some(attempt), Some(digest)) => {
            let folder = tx.policies();
            Ok(Some(read_policy(folder, attempt, digest).await?))
        }
        _ => Ok(row.get::<Option<Vec<u8>>, _>(0)),
    }
}

/// The policy files (attempt, digest) of an experiment's iterations.
pub async fn iteration_policy_files(tx: &mut Tx, experiment: i64) -> Result<Vec<(String, String)>> {
    let rows = sqlx::query(
        "SELECT policy_attempt, policy_digest FROM iterations \
         WHERE experiment_id = $1 AND policy_digest IS NOT NULL",
    )
    .bind(experiment)
    .fetch_all(tx.connection())
    .await?;
    Ok(state_files(&rows))
}

/// Drop the policies an experiment's iterations keep, in their rows or as files (the deployed
/// one is kept apart).
pub async fn drop_iteration_policies(tx: &mut Tx, id: i64) -> Result<()> {
    let files = iteration_policy_files(tx, id).await?;
    sqlx::query(
        "UPDATE iterations SET policy = NULL, policy_attempt = NULL, policy_digest = NULL \
         WHERE experiment_id = $1 AND (policy IS NOT NULL OR policy_digest IS NOT NULL)",
    )
    .bind(id)
    .execute(tx.connection())
    .await?;
    tx.removed_policies(files);
    Ok(())
}

/// Which of `files` (attempt, digest) no iteration names: the sweep's leftover policies.
pub async fn unnamed_policy_files(
    tx: &mut Tx,
    files: &[(String, String)],
) -> Result<Vec<(String, String)>> {
    let select = "SELECT policy_attempt, policy_digest FROM iterations WHERE policy_attempt";
    unnamed_files(tx, files, select).await
}

/// Store an experiment's deployed policy.
pub async fn insert_policy(
    tx: &mut Tx,
    experiment: i64,
    iteration: i64,
    data: &[u8],
) -> Result<()> {
    sqlx::query(
        "INSERT INTO policies (experiment_id, iteration, data, created_at) \
         VALUES ($1, $2, $3, $4) ON CONFLICT (experiment_id) DO NOTHING",
    )
    .bind(experiment)
    .bind(iteration)
    .bind(data.to_vec())
    .bind(now_ms())
    .execute(tx.connection())
    .await?;
    Ok(())
}

/// An experiment's deployed policy and its iteration.
pub async fn policy(tx: &mut Tx, experiment: i64) -> Result<Option<(i64, Vec<u8>)>> {
    let row = sqlx::query("SELECT iteration, data FROM policies WHERE experiment_id = $1")
        .bind(experiment)
        .fetch_optional(tx.connection())
        .await?;
    row.map(|row| Ok((row.try_get(0)?, row.try_get(1)?))).transpose()
}

/// Whether an experiment has a deployed policy.
pub async fn has_policy(tx: &mut Tx, experiment: i64) -> Result<bool> {
    Ok(sqlx::query("SELECT 1 FROM policies WHERE experiment_id = $1")
        .bind(experiment)
        .fetch_optional(tx.connection())
        .await?
        .is_some())
}
