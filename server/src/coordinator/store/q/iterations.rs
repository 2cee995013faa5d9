//! Iterations and the policies they keep, and an experiment's deployed policy.

use super::*;

/// Insert an iteration; `Ok(false)` if it was already recorded.
pub async fn insert_iteration(
    tx: &mut Tx,
    experiment: i64,
    row: &IterationRow,
    policy: Option<&[u8]>,
    job: i64,
) -> Result<bool> {
    Ok(sqlx::query(
        "INSERT INTO iterations (experiment_id, idx, t, w, mu, mu_std, dqn, seconds, policy, \
         job_id, created_at, backend, kernel, mu_by_kind, rollouts) \
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15) \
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
    .bind(policy.map(<[u8]>::to_vec))
    .bind(job)
    .bind(now_ms())
    .bind(&row.backend)
    .bind(&row.kernel)
    .bind(&row.mu_by_kind)
    .bind(row.rollouts)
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

/// An iteration's policy.
pub async fn iteration_policy(tx: &mut Tx, experiment: i64, index: i64) -> Result<Option<Vec<u8>>> {
    let row = sqlx::query("SELECT policy FROM iterations WHERE experiment_id = $1 AND idx = $2")
        .bind(experiment)
        .bind(index)
        .fetch_optional(tx.connection())
        .await?;
    Ok(row.and_then(|row| row.get::<Option<Vec<u8>>, _>(0)))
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
