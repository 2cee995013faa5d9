//! The experiments table: launch, reads, locks, status and selection, deletion.

use super::*;

/// Insert an experiment with its demonstration links; returns its id.
pub async fn insert_experiment(tx: &mut Tx, new: &NewExperiment<'_>) -> Result<i64> {
    let now = now_ms();
    let row = sqlx::query(
        "INSERT INTO experiments (name, method, task, seed, config, status, comparison_id, \
         role, expert, cancel_requested, created_at, updated_at, backend, device) \
         VALUES ($1, $2, $3, $4, $5, 'pending', $6, $7, $8, 0, $9, $9, $10, $11) RETURNING id",
    )
    .bind(new.name)
    .bind(new.method)
    .bind(new.task)
    .bind(new.seed)
    .bind(new.config)
    .bind(new.comparison.map(|c| c.0))
    .bind(new.comparison.map(|c| c.1.to_owned()))
    .bind(new.expert)
    .bind(now)
    .bind(new.backend)
    .bind(new.device)
    .fetch_one(tx.connection())
    .await?;
    let id: i64 = row.try_get(0)?;
    for (demonstration, episodes) in new.demonstrations {
        sqlx::query(
            "INSERT INTO experiment_demonstrations (experiment_id, demonstration_id, episodes) \
             VALUES ($1, $2, $3) ON CONFLICT DO NOTHING",
        )
        .bind(id)
        .bind(*demonstration)
        .bind(episodes.as_deref())
        .execute(tx.connection())
        .await?;
    }
    Ok(id)
}

/// An experiment, unlocked.
pub async fn experiment(tx: &mut Tx, id: i64) -> Result<Option<ExperimentRow>> {
    let sql = format!("SELECT {EXPERIMENT_COLUMNS} FROM experiments WHERE id = $1");
    let row = sqlx::query(&sql).bind(id).fetch_optional(tx.connection()).await?;
    row.as_ref().map(ExperimentRow::from_row).transpose()
}

/// An experiment, locked for the rest of the transaction: every transition of an experiment
/// and of its jobs takes this lock first, so transitions of one experiment never interleave.
pub async fn lock_experiment(tx: &mut Tx, id: i64) -> Result<Option<ExperimentRow>> {
    let sql = format!(
        "SELECT {EXPERIMENT_COLUMNS} FROM experiments WHERE id = $1{}",
        row_lock(tx.backend())
    );
    let row = sqlx::query(&sql).bind(id).fetch_optional(tx.connection()).await?;
    row.as_ref().map(ExperimentRow::from_row).transpose()
}

/// Lock an experiment unless another transaction holds it (`false` then). A claim takes its
/// job's lock before the experiment's, so it must never wait for the experiment: that is the
/// other order, and two transactions taking the two locks in opposite orders could deadlock.
pub async fn try_lock_experiment(tx: &mut Tx, id: i64) -> Result<bool> {
    let sql = match tx.backend() {
        Backend::Postgres => {
            "SELECT id FROM experiments WHERE id = $1 FOR NO KEY UPDATE SKIP LOCKED"
        }
        Backend::Sqlite => "SELECT id FROM experiments WHERE id = $1",
    };
    Ok(sqlx::query(sql).bind(id).fetch_optional(tx.connection()).await?.is_some())
}

/// A page of experiments after id `after`; `comparison` limits it to one group.
pub async fn experiments(
    tx: &mut Tx,
    after: i64,
    limit: i64,
    comparison: Option<i64>,
) -> Result<Vec<ExperimentRow>> {
    let rows =
        match comparison {
            Some(group) => {
                sqlx::query(&format!(
                    "SELECT {EXPERIMENT_COLUMNS} FROM experiments WHERE comparison_id = $1 \
                 AND id > $2 ORDER BY id LIMIT $3"
                ))
                .bind(group)
                .bind(after)
                .bind(limit)
                .fetch_all(tx.connection())
                .await?
            }
            None => sqlx::query(&format!(
                "SELECT {EXPERIMENT_COLUMNS} FROM experiments WHERE id > $1 ORDER BY id LIMIT $2"
            ))
            .bind(after)
            .bind(limit)
            .fetch_all(tx.connection())
            .await?,
        };
    rows.iter().map(ExperimentRow::from_row).collect()
}

/// The newest `limit` experiments older than id `before`, newest first; with `tag`, only those
/// tagged so.
pub async fn latest_experiments(
    tx: &mut Tx,
    before: i64,
    limit: i64,
    tag: Option<&str>,
) -> Result<Vec<ExperimentRow>> {
    let tagged = if tag.is_some() {
        " AND id IN (SELECT owner_id FROM tags WHERE kind = 'experiment' AND tag = $3)"
    } else {
        ""
    };
    let sql = format!(
        "SELECT {EXPERIMENT_COLUMNS} FROM experiments WHERE id < $1{tagged} ORDER BY id DESC LIMIT $2"
    );
    let mut query = sqlx::query(&sql).bind(before).bind(limit);
    if let Some(tag) = tag {
        query = query.bind(tag);
    }
    let rows = query.fetch_all(tx.connection()).await?;
    rows.iter().map(ExperimentRow::from_row).collect()
}

/// Ids of experiments not yet finished.
pub async fn unfinished_experiments(tx: &mut Tx) -> Result<Vec<i64>> {
    let rows = sqlx::query(
        "SELECT id FROM experiments WHERE status IN ('pending', 'running') ORDER BY id",
    )
    .fetch_all(tx.connection())
    .await?;
    Ok(rows.iter().map(|row| row.get::<i64, _>(0)).collect())
}

/// The demonstration ids an experiment learns from.
pub async fn experiment_demonstrations(tx: &mut Tx, id: i64) -> Result<Vec<i64>> {
    let rows = sqlx::query(
        "SELECT demonstration_id FROM experiment_demonstrations WHERE experiment_id = $1 \
         ORDER BY demonstration_id",
    )
    .bind(id)
    .fetch_all(tx.connection())
    .await?;
    Ok(rows.iter().map(|row| row.get::<i64, _>(0)).collect())
}

/// An experiment's demonstration sets, by id, each with the episodes of it the experiment
/// learns from as recorded at launch (a JSON list of indices; `None`: all of them).
pub async fn experiment_demonstration_episodes(
    tx: &mut Tx,
    id: i64,
) -> Result<Vec<(i64, Option<String>)>> {
    let rows = sqlx::query(
        "SELECT demonstration_id, episodes FROM experiment_demonstrations \
         WHERE experiment_id = $1 ORDER BY demonstration_id",
    )
    .bind(id)
    .fetch_all(tx.connection())
    .await?;
    rows.iter()
        .map(|row| Ok((row.try_get::<i64, _>(0)?, row.try_get::<Option<String>, _>(1)?)))
        .collect()
}

/// A demonstration set's data.
pub async fn demonstration_data(tx: &mut Tx, id: i64) -> Result<Option<Vec<u8>>> {
    let row = sqlx::query("SELECT data FROM demonstrations WHERE id = $1")
        .bind(id)
        .fetch_optional(tx.connection())
        .await?;
    Ok(row.map(|row| row.get::<Vec<u8>, _>(0)))
}

/// Move an unfinished experiment to `status` (and reason); `false` if it had already ended.
pub async fn set_status(tx: &mut Tx, id: i64, status: &str, reason: Option<&str>) -> Result<bool> {
    Ok(sqlx::query(
        "UPDATE experiments SET status = $1, reason = $2, updated_at = $3 WHERE id = $4 \
         AND status IN ('pending', 'running')",
    )
    .bind(status)
    .bind(reason)
    .bind(now_ms())
    .bind(id)
    .execute(tx.connection())
    .await?
    .rows_affected()
        == 1)
}

/// Mark an experiment running if it is pending.
pub async fn mark_running(tx: &mut Tx, id: i64) -> Result<bool> {
    Ok(sqlx::query(
        "UPDATE experiments SET status = 'running', updated_at = $1 WHERE id = $2 \
         AND status = 'pending'",
    )
    .bind(now_ms())
    .bind(id)
    .execute(tx.connection())
    .await?
    .rows_affected()
        == 1)
}

/// Ask for an experiment to be cancelled.
pub async fn request_cancel(tx: &mut Tx, id: i64) -> Result<()> {
    sqlx::query("UPDATE experiments SET cancel_requested = 1, updated_at = $1 WHERE id = $2")
        .bind(now_ms())
        .bind(id)
        .execute(tx.connection())
        .await?;
    Ok(())
}

/// Record the selection.
pub async fn set_selection(
    tx: &mut Tx,
    id: i64,
    selected: i64,
    mixture: Option<&str>,
) -> Result<()> {
    sqlx::query(
        "UPDATE experiments SET selected = $1, mixture = $2, updated_at = $3 WHERE id = $4",
    )
    .bind(selected)
    .bind(mixture)
    .bind(now_ms())
    .bind(id)
    .execute(tx.connection())
    .await?;
    keep_checkpoint_learner(tx, id).await
}

/// Delete an experiment with everything it owns: its jobs and their attempts, iterations,
/// policy, evaluations, learner states, events and demonstration links.
pub async fn delete_experiment(tx: &mut Tx, id: i64) -> Result<()> {
    drop_learner_states(tx, id).await?;
    drop_iteration_policies(tx, id).await?;
    for sql in [
        "DELETE FROM tags WHERE kind = 'experiment' AND owner_id = $1",
        "DELETE FROM attempts WHERE job_id IN (SELECT id FROM jobs WHERE experiment_id = $1)",
        "DELETE FROM jobs WHERE experiment_id = $1",
        "DELETE FROM iterations WHERE experiment_id = $1",
        "DELETE FROM policies WHERE experiment_id = $1",
        "DELETE FROM figures WHERE experiment_id = $1",
        "DELETE FROM evaluations WHERE experiment_id = $1",
        "DELETE FROM events WHERE experiment_id = $1",
        "DELETE FROM experiment_demonstrations WHERE experiment_id = $1",
        "DELETE FROM experiments WHERE id = $1",
    ] {
        sqlx::query(sql).bind(id).execute(tx.connection()).await?;
    }
    Ok(())
}
