//! The experiment, job, iteration, evaluation, worker and event queries, each inside the
//! caller's transaction. Writes that depend on a state read earlier say so in their `WHERE`
//! and report whether they matched, so a caller can tell a lost race from a transition.

use anyhow::Result;
use sqlx::Row;

#[cfg(test)]
use super::Store;
use super::{
    Backend, EVALUATION_COLUMNS, EXPERIMENT_COLUMNS, EvaluationRow, EventRow, ExperimentRow,
    IterationRow, JOB_COLUMNS, JobRow, NewExperiment, NewJob, Tx, WorkerRow, now_ms, now_sql,
    row_lock,
};

/// Send a notification to every coordinator's listener when the transaction commits
/// (Postgres; nothing on SQLite, where there is one coordinator).
pub async fn notify(tx: &mut Tx, channel: &str, payload: &str) -> Result<()> {
    if tx.backend() == Backend::Postgres {
        sqlx::query("SELECT pg_notify($1, $2)")
            .bind(channel)
            .bind(payload)
            .execute(tx.connection())
            .await?;
    }
    Ok(())
}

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
    for demonstration in new.demonstrations {
        sqlx::query(
            "INSERT INTO experiment_demonstrations (experiment_id, demonstration_id) \
             VALUES ($1, $2) ON CONFLICT DO NOTHING",
        )
        .bind(id)
        .bind(*demonstration)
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
         job_id, created_at, backend, kernel, mu_by_kind) \
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14) \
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
    .execute(tx.connection())
    .await?
    .rows_affected()
        == 1)
}

/// An experiment's iterations, in order.
pub async fn iterations(tx: &mut Tx, experiment: i64) -> Result<Vec<IterationRow>> {
    let rows = sqlx::query(
        "SELECT idx, t, w, mu, mu_std, mu_by_kind, dqn, seconds, backend, kernel FROM iterations \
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

/// The newest `limit` comparisons (id, name, creation time), newest first.
pub async fn latest_comparisons(
    tx: &mut Tx,
    limit: i64,
    tag: Option<&str>,
) -> Result<Vec<(i64, String, i64)>> {
    let tagged = if tag.is_some() {
        " WHERE id IN (SELECT owner_id FROM tags WHERE kind = 'comparison' AND tag = $2)"
    } else {
        ""
    };
    let sql =
        format!("SELECT id, name, created_at FROM comparisons{tagged} ORDER BY id DESC LIMIT $1");
    let mut query = sqlx::query(&sql).bind(limit);
    if let Some(tag) = tag {
        query = query.bind(tag);
    }
    let rows = query.fetch_all(tx.connection()).await?;
    rows.iter().map(|row| Ok((row.try_get(0)?, row.try_get(1)?, row.try_get(2)?))).collect()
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

/// Queue a job; returns its id.
pub async fn insert_job(tx: &mut Tx, new: &NewJob<'_>) -> Result<i64> {
    let now = now_ms();
    let sql = format!(
        "INSERT INTO jobs (experiment_id, comparison_id, kind, iteration, candidate, spec, \
         state, attempts, failures, max_attempts, available_at, preferred_worker, \
         preferred_until, created_at, updated_at) \
         VALUES ($1, $2, $3, $4, $5, $6, 'queued', 0, 0, $7, {now_db}, $8, {now_db} + $9, $10, $10) \
         RETURNING id",
        now_db = now_sql(tx.backend())
    );
    let row = sqlx::query(&sql)
        .bind(new.experiment_id)
        .bind(new.comparison_id)
        .bind(new.kind)
        .bind(new.iteration)
        .bind(new.candidate)
        .bind(new.spec)
        .bind(new.max_attempts)
        .bind(new.preferred.map(|(worker, _)| worker.to_owned()))
        .bind(new.preferred.map_or(0, |(_, ms)| ms))
        .bind(now)
        .fetch_one(tx.connection())
        .await?;
    Ok(row.try_get(0)?)
}

/// A job, unlocked.
pub async fn job(tx: &mut Tx, id: i64) -> Result<Option<JobRow>> {
    let sql = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1");
    let row = sqlx::query(&sql).bind(id).fetch_optional(tx.connection()).await?;
    row.as_ref().map(JobRow::from_row).transpose()
}

/// A job, locked for the rest of the transaction (after its experiment's lock).
pub async fn lock_job(tx: &mut Tx, id: i64) -> Result<Option<JobRow>> {
    let sql = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1{}", row_lock(tx.backend()));
    let row = sqlx::query(&sql).bind(id).fetch_optional(tx.connection()).await?;
    row.as_ref().map(JobRow::from_row).transpose()
}

/// The ids of an experiment's queued and leased jobs.
pub async fn active_jobs(tx: &mut Tx, experiment: i64) -> Result<Vec<i64>> {
    let rows = sqlx::query(
        "SELECT id FROM jobs WHERE experiment_id = $1 AND state IN ('queued', 'leased')",
    )
    .bind(experiment)
    .fetch_all(tx.connection())
    .await?;
    Ok(rows.iter().map(|row| row.get::<i64, _>(0)).collect())
}

/// The training jobs of one iteration of an experiment (its candidates, and their retries).
pub async fn iteration_jobs(tx: &mut Tx, experiment: i64, iteration: i64) -> Result<Vec<JobRow>> {
    let rows = sqlx::query(&format!(
        "SELECT {JOB_COLUMNS} FROM jobs WHERE experiment_id = $1 AND iteration = $2 \
         AND kind = 'train_iteration' ORDER BY id"
    ))
    .bind(experiment)
    .bind(iteration)
    .fetch_all(tx.connection())
    .await?;
    rows.iter().map(JobRow::from_row).collect()
}

/// An experiment's jobs.
pub async fn experiment_jobs(tx: &mut Tx, experiment: i64) -> Result<Vec<JobRow>> {
    let rows = sqlx::query(&format!(
        "SELECT {JOB_COLUMNS} FROM jobs WHERE experiment_id = $1 ORDER BY id"
    ))
    .bind(experiment)
    .fetch_all(tx.connection())
    .await?;
    rows.iter().map(JobRow::from_row).collect()
}

/// What a claiming worker can train on: its native kernel, and the tch backend's kernel and
/// device where it has one (empty where not).
#[derive(Debug, Clone, Copy, Default)]
pub struct Offer<'a> {
    /// The native learner's kernel (empty: none reported).
    pub kernel: &'a str,
    /// The tch backend's kernel (`cpu`, `cuda`; empty: no tch).
    pub tch_kernel: &'a str,
    /// The tch backend's device (`cpu`, `cuda:N`).
    pub tch_device: &'a str,
}

impl Offer<'_> {
    /// The kernel this worker trains `backend`'s experiments on (empty: it cannot).
    pub fn kernel_for(&self, backend: Option<&str>) -> &str {
        match backend {
            Some("tch") => self.tch_kernel,
            _ => self.kernel,
        }
    }
}

/// The query for the next job `$1` (a worker id) may take, given its [`Offer`] (`$2` native
/// kernel, `$3` tch kernel, `$4` tch device), with `kinds` kinds and `excluded` ids bound after
/// them. A training job of an experiment is only for workers with its backend, on a device
/// that fits its request, and on the kernel it is pinned to, if any.
pub(super) fn claimable(backend: Backend, kinds: usize, excluded: usize) -> String {
    let now = now_sql(backend);
    let mut sql = format!(
        "SELECT {JOB_COLUMNS} FROM jobs WHERE state = 'queued' AND available_at <= {now} \
         AND (preferred_worker IS NULL OR preferred_worker = $1 OR preferred_until <= {now}) \
         AND (kind <> 'train_iteration' OR experiment_id IS NULL OR COALESCE((SELECT CASE \
         WHEN e.backend = 'tch' THEN ($3 <> '' AND COALESCE(e.kernel, $3) = $3 \
         AND (e.device IS NULL OR e.device = $4 OR e.device = $3)) \
         ELSE COALESCE(e.kernel, $2) = $2 END \
         FROM experiments e WHERE e.id = jobs.experiment_id), TRUE)) \
         AND NOT EXISTS (SELECT 1 FROM workers q WHERE q.id = $1 AND q.quarantined_until > {now}) \
         AND (jobs.failed_by IS NULL OR jobs.failed_by <> $1 OR jobs.available_at <= {now} - {AWAY_MS} \
         OR NOT EXISTS (SELECT 1 FROM workers o WHERE o.id <> $1 AND o.last_seen >= $5 - {ONLINE_MS} \
         AND COALESCE(o.quarantined_until, 0) <= {now}))"
    );
    let mut next = 6;
    if kinds > 0 {
        let list: Vec<String> = (0..kinds).map(|i| format!("${}", next + i)).collect();
        sql.push_str(&format!(" AND kind IN ({})", list.join(", ")));
        next += kinds;
    }
    if excluded > 0 {
        let list: Vec<String> = (0..excluded).map(|i| format!("${}", next + i)).collect();
        sql.push_str(&format!(" AND id NOT IN ({})", list.join(", ")));
    }
    sql.push_str(
        " ORDER BY CASE WHEN preferred_worker = $1 THEN 0 ELSE 1 END, available_at, id LIMIT 1",
    );
    sql
}

/// How long a worker counts as online after it was last heard from (ms).
pub const ONLINE_MS: i64 = 30_000;
/// How long a job waits for another worker than the one that failed it last before that one
/// may take it again (ms).
pub const AWAY_MS: i64 = 60_000;

/// A claim query of [`claimable`] with its parameters bound, in their placeholders' order:
/// the one place they are bound (the claim and the idle poll's look both use it).
pub(super) fn bind_claim<'q>(
    sql: &'q str,
    worker: &'q str,
    offer: Offer<'q>,
    kinds: &'q [String],
    excluded: &'q [i64],
) -> sqlx::query::Query<'q, sqlx::Any, sqlx::any::AnyArguments<'q>> {
    let mut query = sqlx::query(sql)
        .bind(worker)
        .bind(offer.kernel)
        .bind(offer.tch_kernel)
        .bind(offer.tch_device)
        .bind(now_ms());
    for kind in kinds {
        query = query.bind(kind);
    }
    for id in excluded {
        query = query.bind(*id);
    }
    query
}

/// The next job ready for `worker`, locked; jobs other claimers hold are skipped (Postgres's
/// `SKIP LOCKED`), as are the `excluded` ids. The worker's own warm starts come first.
pub async fn claim_candidate(
    tx: &mut Tx,
    worker: &str,
    offer: Offer<'_>,
    kinds: &[String],
    excluded: &[i64],
) -> Result<Option<JobRow>> {
    let mut sql = claimable(tx.backend(), kinds.len(), excluded.len());
    if tx.backend() == Backend::Postgres {
        sql.push_str(" FOR NO KEY UPDATE OF jobs SKIP LOCKED");
    }
    let row =
        bind_claim(&sql, worker, offer, kinds, excluded).fetch_optional(tx.connection()).await?;
    row.as_ref().map(JobRow::from_row).transpose()
}

/// What an experiment's training waits for.
#[derive(Debug, Clone, Copy)]
pub struct Wanted<'a> {
    /// Its backend (`native`, `tch`).
    pub backend: &'a str,
    /// The device it asks for, if any.
    pub device: Option<&'a str>,
    /// The kernel it is pinned to, if any.
    pub kernel: Option<&'a str>,
}

impl Wanted<'_> {
    /// Whether a worker's capabilities (as stored by a claim) fit.
    fn fits(&self, capabilities: &serde_json::Value) -> bool {
        if self.backend != "tch" {
            return match self.kernel {
                Some(kernel) => capabilities["kernel"].as_str() == Some(kernel),
                None => true,
            };
        }
        let Some(backends) = capabilities["backends"].as_array() else { return false };
        backends.iter().any(|offered| {
            let kernel = offered["kernel"].as_str().unwrap_or("");
            let device = offered["device"].as_str().unwrap_or("");
            offered["name"].as_str() == Some("tch")
                && self.kernel.is_none_or(|wanted| wanted == kernel)
                && self.device.is_none_or(|wanted| wanted == kernel || wanted == device)
        })
    }
}

/// Whether a training job of `experiment` is queued while no worker heard from since `since`
/// fits what it wants.
pub async fn waits_for_worker(
    tx: &mut Tx,
    experiment: i64,
    wanted: Wanted<'_>,
    since: i64,
) -> Result<bool> {
    let queued = sqlx::query(
        "SELECT id FROM jobs WHERE experiment_id = $1 AND kind = 'train_iteration' \
         AND state = 'queued' LIMIT 1",
    )
    .bind(experiment)
    .fetch_optional(tx.connection())
    .await?;
    if queued.is_none() {
        return Ok(false);
    }
    let workers = sqlx::query("SELECT capabilities FROM workers WHERE last_seen >= $1")
        .bind(since)
        .fetch_all(tx.connection())
        .await?;
    for row in &workers {
        let capabilities: String = row.try_get(0)?;
        let value: serde_json::Value = serde_json::from_str(&capabilities).unwrap_or_default();
        if wanted.fits(&value) {
            return Ok(false);
        }
    }
    Ok(true)
}

/// Pin a locked experiment's training to the kernel `offer` trains its backend on, unless
/// something pinned it already (an empty kernel pins nothing); returns the experiment's
/// backend and the kernel it is pinned to now.
pub async fn pin_kernel(
    tx: &mut Tx,
    experiment: i64,
    offer: Offer<'_>,
) -> Result<(Option<String>, Option<String>)> {
    let row = sqlx::query(
        "UPDATE experiments SET kernel = COALESCE(kernel, \
         NULLIF(CASE WHEN backend = 'tch' THEN $1 ELSE $2 END, '')) \
         WHERE id = $3 RETURNING backend, kernel",
    )
    .bind(offer.tch_kernel)
    .bind(offer.kernel)
    .bind(experiment)
    .fetch_optional(tx.connection())
    .await?;
    Ok(match &row {
        Some(row) => (row.try_get(0)?, row.try_get(1)?),
        None => (None, None),
    })
}

/// Lease a queued job to a worker under a new attempt (numbered after the job's last), not yet
/// acknowledged, bound to the hash of its lease key; returns the lease's end (the database's
/// clock), or `None` if the job was not queued.
pub async fn lease(
    tx: &mut Tx,
    job: i64,
    attempt: &str,
    worker: &str,
    lease_ms: i64,
    key_hash: &str,
) -> Result<Option<i64>> {
    let now = now_ms();
    let sql = format!(
        "UPDATE jobs SET state = 'leased', attempts = attempts + 1, current_attempt = $1, \
         worker_id = $2, lease_expires_at = {now_db} + $3, preferred_worker = NULL, \
         updated_at = $4, acknowledged = 0, lease_key = $6, lease_renewed_at = {now_db} \
         WHERE id = $5 AND state = 'queued' RETURNING attempts, lease_expires_at",
        now_db = now_sql(tx.backend())
    );
    let Some(row) = sqlx::query(&sql)
        .bind(attempt)
        .bind(worker)
        .bind(lease_ms)
        .bind(now)
        .bind(job)
        .bind(key_hash)
        .fetch_optional(tx.connection())
        .await?
    else {
        return Ok(None);
    };
    let number: i64 = row.try_get(0)?;
    let until: i64 = row.try_get(1)?;
    sqlx::query(
        "INSERT INTO attempts (id, job_id, worker_id, started_at, number) \
         VALUES ($1, $2, $3, $4, $5)",
    )
    .bind(attempt)
    .bind(job)
    .bind(worker)
    .bind(now)
    .bind(number)
    .execute(tx.connection())
    .await?;
    Ok(Some(until))
}

/// What a heartbeat found: the lease's end, whether the job was cancelled, and its worker.
#[derive(Debug, Clone)]
pub struct Heartbeat {
    /// The lease's end (the database's clock).
    pub lease_until: i64,
    /// The job or its experiment was cancelled.
    pub cancelled: bool,
    /// The worker holding it.
    pub worker: Option<String>,
    /// Whether the key shown is the attempt's (nothing changed when it is not).
    pub owned: bool,
}

/// The condition that a job's lease key is `key` (leases granted before keys existed have
/// none and take any).
pub const KEY_MATCHES: &str = "(lease_key IS NULL OR lease_key = $KEY)";

/// Extend the lease of `attempt` on `job`, shown with the hash of its key, to `lease_ms` from
/// now when less than `renew_below` of it is left (so frequent heartbeats mostly read), or when
/// this is the heartbeat that acknowledges it; `None` when the attempt is not the job's current
/// one. One statement, no lock held before it.
pub async fn heartbeat(
    tx: &mut Tx,
    job: i64,
    attempt: &str,
    key_hash: &str,
    lease_ms: i64,
    renew_below: i64,
) -> Result<Option<Heartbeat>> {
    let now = now_sql(tx.backend());
    let sql = format!(
        "UPDATE jobs SET lease_expires_at = {now} + $1, lease_renewed_at = {now}, \
         acknowledged = 1 WHERE id = $2 AND current_attempt = $3 AND state = 'leased' \
         AND {} AND (lease_expires_at < {now} + $4 OR acknowledged = 0)",
        KEY_MATCHES.replace("$KEY", "$5")
    );
    sqlx::query(&sql)
        .bind(lease_ms)
        .bind(job)
        .bind(attempt)
        .bind(renew_below)
        .bind(key_hash)
        .execute(tx.connection())
        .await?;
    let sql = format!(
        "SELECT j.state, j.lease_expires_at, COALESCE(e.cancel_requested, 0), j.worker_id, \
         CASE WHEN {} THEN 1 ELSE 0 END FROM jobs j \
         LEFT JOIN experiments e ON e.id = j.experiment_id \
         WHERE j.id = $1 AND j.current_attempt = $2",
        KEY_MATCHES.replace("lease_key", "j.lease_key").replace("$KEY", "$3")
    );
    let row = sqlx::query(&sql)
        .bind(job)
        .bind(attempt)
        .bind(key_hash)
        .fetch_optional(tx.connection())
        .await?;
    let Some(row) = row else { return Ok(None) };
    let state: String = row.try_get(0)?;
    let cancel_requested: i64 = row.try_get(2)?;
    let worker: Option<String> = row.try_get(3)?;
    let owned = row.try_get::<i64, _>(4)? == 1;
    match state.as_str() {
        "leased" => Ok(Some(Heartbeat {
            lease_until: row.try_get::<Option<i64>, _>(1)?.unwrap_or(0),
            cancelled: cancel_requested != 0,
            worker,
            owned,
        })),
        "cancelled" => Ok(Some(Heartbeat { lease_until: 0, cancelled: true, worker, owned })),
        _ => Ok(None),
    }
}

/// End an attempt; returns how long it ran (ms), or nothing when it had already ended.
pub async fn end_attempt(tx: &mut Tx, attempt: &str, outcome: &str) -> Result<Option<i64>> {
    let now = now_ms();
    let started: Option<i64> = sqlx::query_scalar(
        "UPDATE attempts SET ended_at = $1, outcome = $2 WHERE id = $3 AND ended_at IS NULL \
         RETURNING started_at",
    )
    .bind(now)
    .bind(outcome)
    .bind(attempt)
    .fetch_optional(tx.connection())
    .await?;
    Ok(started.map(|started| now - started))
}

/// Finish a job held by `attempt`: succeeded (with its result kept for the engine), failed or
/// cancelled; `false` if the job was no longer leased to that attempt.
pub async fn finish_job(
    tx: &mut Tx,
    job: i64,
    attempt: &str,
    state: &str,
    result: Option<&[u8]>,
    error: Option<&str>,
) -> Result<bool> {
    Ok(sqlx::query(
        "UPDATE jobs SET state = $1, result = $2, error = $3, lease_expires_at = NULL, \
         updated_at = $4 WHERE id = $5 AND current_attempt = $6 AND state = 'leased'",
    )
    .bind(state)
    .bind(result.map(<[u8]>::to_vec))
    .bind(error)
    .bind(now_ms())
    .bind(job)
    .bind(attempt)
    .execute(tx.connection())
    .await?
    .rows_affected()
        == 1)
}

/// Put a job held by `attempt` back in the queue, available again `delay_ms` from now; a
/// failed attempt counts against the job's allowance, a released one does not. `false` if the
/// attempt no longer held it.
pub async fn requeue(
    tx: &mut Tx,
    job: i64,
    attempt: &str,
    delay_ms: i64,
    error: Option<&str>,
    counts_as_failure: bool,
) -> Result<bool> {
    let sql = format!(
        "UPDATE jobs SET state = 'queued', current_attempt = NULL, worker_id = NULL, \
         lease_expires_at = NULL, lease_key = NULL, available_at = {} + $1, \
         error = COALESCE($2, error), \
         failures = failures + $3, updated_at = $4 \
         WHERE id = $5 AND current_attempt = $6 AND state = 'leased'",
        now_sql(tx.backend())
    );
    Ok(sqlx::query(&sql)
        .bind(delay_ms)
        .bind(error)
        .bind(i64::from(counts_as_failure))
        .bind(now_ms())
        .bind(job)
        .bind(attempt)
        .execute(tx.connection())
        .await?
        .rows_affected()
        == 1)
}

/// A finished job's result.
pub async fn job_result(tx: &mut Tx, job: i64) -> Result<Option<Vec<u8>>> {
    let row = sqlx::query("SELECT result FROM jobs WHERE id = $1")
        .bind(job)
        .fetch_optional(tx.connection())
        .await?;
    Ok(row.and_then(|row| row.get::<Option<Vec<u8>>, _>(0)))
}

/// Drop the results of an experiment's train jobs (their iteration is recorded).
pub async fn clear_results(tx: &mut Tx, experiment: i64, iteration: i64) -> Result<()> {
    sqlx::query(
        "UPDATE jobs SET result = NULL WHERE experiment_id = $1 AND iteration = $2 \
         AND kind = 'train_iteration' AND result IS NOT NULL",
    )
    .bind(experiment)
    .bind(iteration)
    .execute(tx.connection())
    .await?;
    Ok(())
}

/// Cancel an experiment's queued and leased jobs (leased ones hear of it on their next
/// heartbeat); returns how many.
pub async fn cancel_jobs(tx: &mut Tx, experiment: i64) -> Result<u64> {
    Ok(sqlx::query(
        "UPDATE jobs SET state = 'cancelled', updated_at = $1 WHERE experiment_id = $2 \
         AND state IN ('queued', 'leased')",
    )
    .bind(now_ms())
    .bind(experiment)
    .execute(tx.connection())
    .await?
    .rows_affected())
}

/// Leased jobs whose lease ran out (read without locks; the sweep locks and checks each).
pub async fn expired_leases(tx: &mut Tx) -> Result<Vec<(i64, Option<i64>)>> {
    let sql = format!(
        "SELECT id, experiment_id FROM jobs WHERE state = 'leased' AND lease_expires_at < {} \
         ORDER BY id",
        now_sql(tx.backend())
    );
    let rows = sqlx::query(&sql).fetch_all(tx.connection()).await?;
    rows.iter().map(|row| Ok((row.try_get(0)?, row.try_get(1)?))).collect()
}

/// Whether a locked job's lease has run out (by the database's clock).
pub async fn lease_expired(tx: &mut Tx, job: i64) -> Result<bool> {
    let sql = format!(
        "SELECT 1 FROM jobs WHERE id = $1 AND state = 'leased' AND lease_expires_at < {}",
        now_sql(tx.backend())
    );
    Ok(sqlx::query(&sql).bind(job).fetch_optional(tx.connection()).await?.is_some())
}

/// Jobs leased to any of `workers` (ids and experiments).
pub async fn jobs_leased_to(tx: &mut Tx, workers: &[String]) -> Result<Vec<(i64, Option<i64>)>> {
    if workers.is_empty() {
        return Ok(Vec::new());
    }
    let list: Vec<String> = (1..=workers.len()).map(|i| format!("${i}")).collect();
    let sql = format!(
        "SELECT id, experiment_id FROM jobs WHERE state = 'leased' AND worker_id IN ({}) \
         ORDER BY id",
        list.join(", ")
    );
    let mut query = sqlx::query(&sql);
    for worker in workers {
        query = query.bind(worker);
    }
    let rows = query.fetch_all(tx.connection()).await?;
    rows.iter().map(|row| Ok((row.try_get(0)?, row.try_get(1)?))).collect()
}

/// Advance the control plane's clock to now. When nobody reached the database for longer than
/// `gap_ms` (an outage, or every coordinator down), every lease is pushed back by the time
/// nobody could have heard a heartbeat; returns that time (0 when there was no gap).
pub async fn tick(tx: &mut Tx, gap_ms: i64) -> Result<i64> {
    let now = now_sql(tx.backend());
    let sql = format!(
        "SELECT last_tick, {now} FROM control_clock WHERE id = 1{}",
        row_lock(tx.backend())
    );
    let row = sqlx::query(&sql).fetch_one(tx.connection()).await?;
    let last: i64 = row.try_get(0)?;
    let current: i64 = row.try_get(1)?;
    let silent = current - last;
    let pushed = if last > 0 && silent > gap_ms { silent } else { 0 };
    if pushed > 0 {
        // Each lease by the part of the silence after it was granted or last extended: all of
        // it for one from before, and only the moments since for one a replica granted or
        // extended after the outage, before this first tick (whose worker could be heard).
        sqlx::query(
            "UPDATE jobs SET lease_expires_at = lease_expires_at + CASE \
             WHEN lease_renewed_at IS NULL OR lease_renewed_at <= $1 THEN $2 \
             WHEN lease_renewed_at >= $3 THEN 0 ELSE $3 - lease_renewed_at END \
             WHERE state = 'leased'",
        )
        .bind(last)
        .bind(pushed)
        .bind(current)
        .execute(tx.connection())
        .await?;
    }
    sqlx::query("UPDATE control_clock SET last_tick = $1 WHERE id = 1 AND last_tick < $1")
        .bind(current)
        .execute(tx.connection())
        .await?;
    Ok(pushed)
}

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

/// Insert a comparison; returns its id.
pub async fn insert_comparison(tx: &mut Tx, name: &str, request: &str) -> Result<i64> {
    let row = sqlx::query(
        "INSERT INTO comparisons (name, request, created_at) VALUES ($1, $2, $3) RETURNING id",
    )
    .bind(name)
    .bind(request)
    .bind(now_ms())
    .fetch_one(tx.connection())
    .await?;
    Ok(row.try_get(0)?)
}

/// A comparison's name, request and creation time.
pub async fn comparison(tx: &mut Tx, id: i64) -> Result<Option<(String, String, i64)>> {
    let row = sqlx::query("SELECT name, request, created_at FROM comparisons WHERE id = $1")
        .bind(id)
        .fetch_optional(tx.connection())
        .await?;
    row.map(|row| Ok((row.try_get(0)?, row.try_get(1)?, row.try_get(2)?))).transpose()
}

/// Record that a worker was heard from, with what it can run.
pub async fn touch_worker(
    tx: &mut Tx,
    id: &str,
    host: &str,
    version: &str,
    slots: i64,
    capabilities: &str,
) -> Result<()> {
    sqlx::query(
        "INSERT INTO workers (id, host, version, slots, last_seen, capabilities) \
         VALUES ($1, $2, $3, $4, $5, $6) ON CONFLICT (id) DO UPDATE SET host = $2, \
         version = $3, slots = $4, last_seen = $5, capabilities = $6",
    )
    .bind(id)
    .bind(host)
    .bind(version)
    .bind(slots)
    .bind(now_ms())
    .bind(capabilities)
    .execute(tx.connection())
    .await?;
    Ok(())
}

/// Record that a worker was heard from (a heartbeat).
pub async fn seen_worker(tx: &mut Tx, id: &str) -> Result<()> {
    sqlx::query("UPDATE workers SET last_seen = $1 WHERE id = $2")
        .bind(now_ms())
        .bind(id)
        .execute(tx.connection())
        .await?;
    Ok(())
}

/// Workers heard from since `since`, with the jobs they hold and what they finished (from the
/// jobs and attempts tables, so nothing but a heartbeat writes a worker's row).
pub async fn workers(tx: &mut Tx, since: i64) -> Result<Vec<WorkerRow>> {
    let now = now_sql(tx.backend());
    let rows = sqlx::query(&format!(
        "SELECT w.id, w.host, w.version, w.slots, w.capabilities, w.last_seen, \
         (SELECT COUNT(*) FROM attempts a WHERE a.worker_id = w.id AND a.outcome = 'succeeded'), \
         (SELECT CAST(SUM(a.ended_at - a.started_at) AS BIGINT) FROM attempts a \
          WHERE a.worker_id = w.id AND a.outcome = 'succeeded'), \
         w.strikes, w.quarantines, \
         CASE WHEN w.quarantined_until > {now} THEN w.quarantined_until END \
         FROM workers w WHERE w.last_seen >= $1 ORDER BY w.id",
    ))
    .bind(since)
    .fetch_all(tx.connection())
    .await?;
    let mut workers = Vec::new();
    for row in &rows {
        let id: String = row.try_get(0)?;
        let held = sqlx::query(
            "SELECT id FROM jobs WHERE worker_id = $1 AND state = 'leased' ORDER BY id",
        )
        .bind(&id)
        .fetch_all(tx.connection())
        .await?;
        let current_jobs: Vec<String> =
            held.iter().map(|r| r.get::<i64, _>(0).to_string()).collect();
        let capabilities: String = row.try_get(4)?;
        workers.push(WorkerRow {
            host: row.try_get(1)?,
            version: row.try_get(2)?,
            slots: row.try_get(3)?,
            capabilities: serde_json::from_str(&capabilities).unwrap_or_default(),
            current_job: current_jobs.first().cloned(),
            current_jobs,
            last_heartbeat: row.try_get(5)?,
            jobs_done: row.try_get(6)?,
            busy_seconds: row.try_get::<Option<i64>, _>(7)?.unwrap_or(0) as f64 / 1000.0,
            strikes: row.try_get(8)?,
            quarantines: row.try_get(9)?,
            quarantined_until: row.try_get(10)?,
            id,
        });
    }
    Ok(workers)
}

/// Attempts in a row, failed or refused, after which a worker is quarantined.
pub const QUARANTINE_STRIKES: i64 = 3;

/// Count a failed or refused attempt against `worker` (a strike). At
/// [`QUARANTINE_STRIKES`] in a row, when another worker is online to take its jobs, it is
/// quarantined for `base_ms` × 2^(its quarantines since its last success), at most `most_ms`,
/// and its strikes start again: returns the quarantine's length then. A worker alone is never
/// quarantined (nobody else would run its jobs; they fail at their allowance instead).
pub async fn strike_worker(
    tx: &mut Tx,
    worker: &str,
    base_ms: i64,
    most_ms: i64,
) -> Result<Option<i64>> {
    let Some(row) = sqlx::query("SELECT strikes, quarantines FROM workers WHERE id = $1")
        .bind(worker)
        .fetch_optional(tx.connection())
        .await?
    else {
        return Ok(None);
    };
    let (strikes, quarantines): (i64, i64) = (row.try_get(0)?, row.try_get(1)?);
    if strikes + 1 < QUARANTINE_STRIKES || !another_worker_online(tx, worker).await? {
        sqlx::query("UPDATE workers SET strikes = strikes + 1 WHERE id = $1")
            .bind(worker)
            .execute(tx.connection())
            .await?;
        return Ok(None);
    }
    let length = base_ms.saturating_mul(1i64 << quarantines.clamp(0, 20)).min(most_ms);
    sqlx::query(&format!(
        "UPDATE workers SET strikes = 0, quarantines = quarantines + 1, \
         quarantined_until = {} + $1 WHERE id = $2",
        now_sql(tx.backend())
    ))
    .bind(length)
    .bind(worker)
    .execute(tx.connection())
    .await?;
    Ok(Some(length))
}

/// A success: `worker`'s strikes and quarantines start again (a write only when it had any).
pub async fn clear_strikes(tx: &mut Tx, worker: &str) -> Result<()> {
    sqlx::query(
        "UPDATE workers SET strikes = 0, quarantines = 0 \
         WHERE id = $1 AND (strikes > 0 OR quarantines > 0)",
    )
    .bind(worker)
    .execute(tx.connection())
    .await?;
    Ok(())
}

/// Remember that `worker` failed `job` last, so it goes to another worker first.
pub async fn set_failed_by(tx: &mut Tx, job: i64, worker: &str) -> Result<()> {
    sqlx::query("UPDATE jobs SET failed_by = $1 WHERE id = $2")
        .bind(worker)
        .bind(job)
        .execute(tx.connection())
        .await?;
    Ok(())
}

/// How many workers' attempts at `job` failed.
pub async fn failing_workers(tx: &mut Tx, job: i64) -> Result<i64> {
    let row = sqlx::query(
        "SELECT COUNT(DISTINCT worker_id) FROM attempts WHERE job_id = $1 AND outcome = 'failed'",
    )
    .bind(job)
    .fetch_one(tx.connection())
    .await?;
    Ok(row.try_get(0)?)
}

/// Whether a worker other than `worker` is online (heard from within [`ONLINE_MS`]) and not
/// quarantined.
pub async fn another_worker_online(tx: &mut Tx, worker: &str) -> Result<bool> {
    let row = sqlx::query(&format!(
        "SELECT 1 FROM workers WHERE id <> $1 AND last_seen >= $2 \
         AND COALESCE(quarantined_until, 0) <= {} LIMIT 1",
        now_sql(tx.backend())
    ))
    .bind(worker)
    .bind(now_ms() - ONLINE_MS)
    .fetch_optional(tx.connection())
    .await?;
    Ok(row.is_some())
}

/// Workers quarantined now.
pub async fn quarantined_workers(tx: &mut Tx) -> Result<i64> {
    let row = sqlx::query(&format!(
        "SELECT COUNT(*) FROM workers WHERE quarantined_until > {}",
        now_sql(tx.backend())
    ))
    .fetch_one(tx.connection())
    .await?;
    Ok(row.try_get(0)?)
}

/// Append an event; returns its id.
pub async fn insert_event(
    tx: &mut Tx,
    experiment: Option<i64>,
    kind: &str,
    data: &str,
) -> Result<i64> {
    let row = sqlx::query(
        "INSERT INTO events (experiment_id, kind, data, created_at) VALUES ($1, $2, $3, $4) \
         RETURNING id",
    )
    .bind(experiment)
    .bind(kind)
    .bind(data)
    .bind(now_ms())
    .fetch_one(tx.connection())
    .await?;
    Ok(row.try_get(0)?)
}

fn event_rows(rows: &[sqlx::any::AnyRow]) -> Result<Vec<EventRow>> {
    rows.iter()
        .map(|row| {
            Ok(EventRow {
                id: row.try_get(0)?,
                experiment_id: row.try_get(1)?,
                kind: row.try_get(2)?,
                data: row.try_get(3)?,
            })
        })
        .collect()
}

/// An experiment's events (or everyone's, at most `limit`) after id `after`.
pub async fn events(
    tx: &mut Tx,
    experiment: Option<i64>,
    after: i64,
    limit: i64,
) -> Result<Vec<EventRow>> {
    let rows = match experiment {
        Some(experiment) => {
            sqlx::query(
                "SELECT id, experiment_id, kind, data FROM events WHERE experiment_id = $1 \
                 AND id > $2 ORDER BY id LIMIT $3",
            )
            .bind(experiment)
            .bind(after)
            .bind(limit)
            .fetch_all(tx.connection())
            .await?
        }
        None => {
            sqlx::query(
                "SELECT id, experiment_id, kind, data FROM events WHERE id > $1 ORDER BY id \
                 LIMIT $2",
            )
            .bind(after)
            .bind(limit)
            .fetch_all(tx.connection())
            .await?
        }
    };
    event_rows(&rows)
}

/// Events by id (a notification too large to carry its events names them).
pub async fn events_by_id(tx: &mut Tx, ids: &[i64]) -> Result<Vec<EventRow>> {
    let mut out = Vec::new();
    for chunk in ids.chunks(100) {
        let list: Vec<String> = (1..=chunk.len()).map(|i| format!("${i}")).collect();
        let sql = format!(
            "SELECT id, experiment_id, kind, data FROM events WHERE id IN ({}) ORDER BY id",
            list.join(", ")
        );
        let mut query = sqlx::query(&sql);
        for id in chunk {
            query = query.bind(*id);
        }
        out.extend(event_rows(&query.fetch_all(tx.connection()).await?)?);
    }
    Ok(out)
}

/// The oldest transaction still running (Postgres's `pg_snapshot_xmin`): every event of an
/// older transaction is committed or never will be.
pub async fn running_horizon(tx: &mut Tx) -> Result<i64> {
    let row = sqlx::query("SELECT pg_snapshot_xmin(pg_current_snapshot())::text::bigint")
        .fetch_one(tx.connection())
        .await?;
    Ok(row.try_get(0)?)
}

/// Events after the position `(transaction, id)` whose transactions are older than `horizon`
/// (so no event can still appear before any of them), in (transaction, id) order (Postgres).
pub async fn events_settled(
    tx: &mut Tx,
    after: (i64, i64),
    horizon: i64,
    limit: i64,
) -> Result<Vec<(i64, EventRow)>> {
    let rows = sqlx::query(
        "SELECT id, experiment_id, kind, data, tx FROM events \
         WHERE (tx, id) > ($1, $2) AND tx < $3 ORDER BY tx, id LIMIT $4",
    )
    .bind(after.0)
    .bind(after.1)
    .bind(horizon)
    .bind(limit)
    .fetch_all(tx.connection())
    .await?;
    let events = event_rows(&rows)?;
    rows.iter().zip(events).map(|(row, event)| Ok((row.try_get(4)?, event))).collect()
}

/// Events of transactions from `from` on, in (transaction, id) order: what a client of the
/// global stream may have missed since its cursor (Postgres).
pub async fn events_from_transaction(tx: &mut Tx, from: i64, limit: i64) -> Result<Vec<EventRow>> {
    let rows = sqlx::query(
        "SELECT id, experiment_id, kind, data FROM events WHERE tx >= $1 ORDER BY tx, id LIMIT $2",
    )
    .bind(from)
    .bind(limit)
    .fetch_all(tx.connection())
    .await?;
    event_rows(&rows)
}

/// The queries behind /metrics' gauges, each answered from an index, never by reading the
/// attempts or the finished jobs (whose tables grow with the history): experiments by status,
/// the jobs queued and leased, and the workers heard from since `$1`.
pub const METRICS_QUERIES: [&str; 3] = [
    "SELECT status, COUNT(*) FROM experiments GROUP BY status",
    "SELECT 'queued', COUNT(*) FROM jobs WHERE state = 'queued' \
     UNION ALL SELECT 'leased', COUNT(*) FROM jobs WHERE state = 'leased'",
    "SELECT COUNT(*) FROM workers WHERE last_seen >= $1",
];

/// Counts of experiments by status and of jobs queued and leased, and the workers heard from
/// since `since`, for /metrics.
pub async fn counts(tx: &mut Tx, since: i64) -> Result<(Vec<(String, String, i64)>, i64)> {
    let mut out = Vec::new();
    for (table, sql) in [("experiments", METRICS_QUERIES[0]), ("jobs", METRICS_QUERIES[1])] {
        for row in sqlx::query(sql).fetch_all(tx.connection()).await? {
            out.push((table.to_owned(), row.try_get(0)?, row.try_get(1)?));
        }
    }
    let online =
        sqlx::query(METRICS_QUERIES[2]).bind(since).fetch_one(tx.connection()).await?.try_get(0)?;
    // The workers table holds one row per worker (the offline are pruned): read whole.
    out.push(("workers".to_owned(), "quarantined".to_owned(), quarantined_workers(tx).await?));
    Ok((out, online))
}

/// Remove what the history no longer needs: workers not heard from since `before` (holding no
/// job), events of experiments that are gone or of none (a comparison's) older than `before`,
/// and learner states nothing can use any more (their experiment is gone or ended, or they are
/// neither its warm start nor their job's current attempt). Attempts go with their jobs (a
/// foreign key holds them to it), and jobs with their experiment or comparison.
/// At most `batch` rows of each a call; returns how many went.
pub async fn prune(tx: &mut Tx, before: i64, batch: i64) -> Result<u64> {
    let mut removed = 0;
    for sql in [
        "DELETE FROM workers WHERE id IN (SELECT id FROM workers w WHERE w.last_seen < $1 \
         AND NOT EXISTS (SELECT 1 FROM jobs j WHERE j.worker_id = w.id AND j.state = 'leased') \
         LIMIT $2)",
        "DELETE FROM events WHERE id IN (SELECT id FROM events v WHERE v.created_at < $1 \
         AND (v.experiment_id IS NULL OR NOT EXISTS \
         (SELECT 1 FROM experiments e WHERE e.id = v.experiment_id)) LIMIT $2)",
    ] {
        removed += sqlx::query(sql)
            .bind(before)
            .bind(batch)
            .execute(tx.connection())
            .await?
            .rows_affected();
    }
    for sql in
        ["DELETE FROM learner_states WHERE attempt_id IN (SELECT attempt_id FROM learner_states s \
         WHERE NOT EXISTS (SELECT 1 FROM experiments e WHERE e.id = s.experiment_id \
         AND (e.learner_attempt = s.attempt_id OR (e.status IN ('pending', 'running') \
         AND EXISTS (SELECT 1 FROM jobs j WHERE j.id = s.job_id \
         AND j.current_attempt = s.attempt_id)))) LIMIT $1)"]
    {
        removed += sqlx::query(sql).bind(batch).execute(tx.connection()).await?.rows_affected();
    }
    Ok(removed)
}

/// A job's attempts: number, worker, outcome, start and end. Never the attempt's id, which
/// fences the worker's calls (its logs have it).
pub async fn job_attempts(tx: &mut Tx, job: i64) -> Result<Vec<serde_json::Value>> {
    let rows = sqlx::query(
        "SELECT number, worker_id, outcome, started_at, ended_at FROM attempts \
         WHERE job_id = $1 ORDER BY number, started_at, id",
    )
    .bind(job)
    .fetch_all(tx.connection())
    .await?;
    rows.iter()
        .map(|row| {
            Ok(serde_json::json!({
                "number": row.try_get::<i64, _>(0)?,
                "worker": row.try_get::<String, _>(1)?,
                "outcome": row.try_get::<Option<String>, _>(2)?,
                "started_at": row.try_get::<i64, _>(3)?,
                "ended_at": row.try_get::<Option<i64>, _>(4)?,
            }))
        })
        .collect()
}

/// Delete an experiment with everything it owns: its jobs and their attempts, iterations,
/// policy, evaluations, learner states, events and demonstration links.
pub async fn delete_experiment(tx: &mut Tx, id: i64) -> Result<()> {
    for sql in [
        "DELETE FROM tags WHERE kind = 'experiment' AND owner_id = $1",
        "DELETE FROM attempts WHERE job_id IN (SELECT id FROM jobs WHERE experiment_id = $1)",
        "DELETE FROM jobs WHERE experiment_id = $1",
        "DELETE FROM iterations WHERE experiment_id = $1",
        "DELETE FROM policies WHERE experiment_id = $1",
        "DELETE FROM figures WHERE experiment_id = $1",
        "DELETE FROM evaluations WHERE experiment_id = $1",
        "DELETE FROM learner_states WHERE experiment_id = $1",
        "DELETE FROM events WHERE experiment_id = $1",
        "DELETE FROM experiment_demonstrations WHERE experiment_id = $1",
        "DELETE FROM experiments WHERE id = $1",
    ] {
        sqlx::query(sql).bind(id).execute(tx.connection()).await?;
    }
    Ok(())
}

/// Delete a comparison's own rows (its demonstrator evaluations and their jobs) and the
/// comparison; its experiments go first, with [`delete_experiment`].
pub async fn delete_comparison(tx: &mut Tx, id: i64) -> Result<()> {
    for sql in [
        "DELETE FROM tags WHERE kind = 'comparison' AND owner_id = $1",
        "DELETE FROM attempts WHERE job_id IN (SELECT id FROM jobs WHERE comparison_id = $1)",
        "DELETE FROM jobs WHERE comparison_id = $1",
        "DELETE FROM figures WHERE comparison_id = $1 AND experiment_id IS NULL",
        "DELETE FROM evaluations WHERE comparison_id = $1",
        "DELETE FROM comparisons WHERE id = $1",
    ] {
        sqlx::query(sql).bind(id).execute(tx.connection()).await?;
    }
    Ok(())
}

/// A page of comparisons after id `after`, oldest first: id, name, creation time.
pub async fn comparisons(tx: &mut Tx, after: i64, limit: i64) -> Result<Vec<(i64, String, i64)>> {
    let rows = sqlx::query(
        "SELECT id, name, created_at FROM comparisons WHERE id > $1 ORDER BY id LIMIT $2",
    )
    .bind(after)
    .bind(limit)
    .fetch_all(tx.connection())
    .await?;
    rows.iter().map(|row| Ok((row.try_get(0)?, row.try_get(1)?, row.try_get(2)?))).collect()
}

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

#[cfg(test)]
mod tests {
    use super::*;

    async fn scratch() -> (Store, std::path::PathBuf) {
        let directory = std::env::temp_dir().join(format!(
            "abs-store-{}-{}",
            std::process::id(),
            uuid::Uuid::new_v4().simple()
        ));
        std::fs::create_dir_all(&directory).unwrap();
        let store = Store::connect(&format!("sqlite://{}", directory.join("abs.db").display()))
            .await
            .unwrap();
        store.migrate().await.unwrap();
        (store, directory)
    }

    async fn leased_job(tx: &mut Tx, attempt: &str) -> i64 {
        let id = insert_job(
            tx,
            &NewJob {
                experiment_id: None,
                comparison_id: None,
                kind: "evaluate",
                iteration: None,
                candidate: None,
                spec: "{}",
                max_attempts: 5,
                preferred: None,
            },
        )
        .await
        .unwrap();
        lease(tx, id, attempt, "w", 60_000, "key").await.unwrap().unwrap();
        id
    }

    async fn expiry(tx: &mut Tx, job: i64) -> i64 {
        sqlx::query("SELECT lease_expires_at FROM jobs WHERE id = $1")
            .bind(job)
            .fetch_one(tx.connection())
            .await
            .unwrap()
            .get::<i64, _>(0)
    }

    async fn execute(tx: &mut Tx, sql: &str) {
        sqlx::query(sql).execute(tx.connection()).await.unwrap_or_else(|e| panic!("{sql}: {e}"));
    }

    async fn count(tx: &mut Tx, sql: &str) -> i64 {
        sqlx::query(sql).fetch_one(tx.connection()).await.unwrap().get::<i64, _>(0)
    }

    /// /metrics reads its gauges from indexes: with 100,000 attempts and as many finished jobs
    /// stored, none of its queries reads the attempts, or the jobs beyond those in hand.
    #[tokio::test]
    async fn metrics_read_indexes_not_the_history() {
        let (store, directory) = scratch().await;
        let mut tx = store.write().await.unwrap();
        execute(
            &mut tx,
            "WITH RECURSIVE n(i) AS (SELECT 1 UNION ALL SELECT i + 1 FROM n WHERE i < 100000) \
             INSERT INTO jobs (kind, spec, state, max_attempts, available_at, created_at, \
             updated_at) SELECT 'evaluate', '{}', 'succeeded', 5, 0, 0, 0 FROM n",
        )
        .await;
        execute(
            &mut tx,
            "INSERT INTO attempts (id, job_id, worker_id, started_at, ended_at, outcome, number) \
             SELECT 'a' || id, id, 'w' || (id % 100), 0, 1, 'succeeded', 1 FROM jobs",
        )
        .await;
        assert_eq!(count(&mut tx, "SELECT COUNT(*) FROM attempts").await, 100_000);
        for sql in METRICS_QUERIES {
            let plan: Vec<String> = sqlx::query(&format!("EXPLAIN QUERY PLAN {sql}"))
                .bind(0i64)
                .fetch_all(tx.connection())
                .await
                .unwrap()
                .iter()
                .map(|row| row.get::<String, _>("detail"))
                .collect();
            let plan = plan.join("; ");
            assert!(!plan.contains("attempts"), "{sql}: {plan}");
            if sql.contains("FROM jobs") || sql.contains("FROM workers") {
                assert!(plan.contains("USING") && !plan.starts_with("SCAN jobs"), "{sql}: {plan}");
                assert!(plan.contains("SEARCH"), "{sql} reads only what it counts: {plan}");
            }
        }
        let (_, online) = counts(&mut tx, 0).await.unwrap();
        assert_eq!(online, 0);
        tx.commit().await.unwrap();
        let _ = std::fs::remove_dir_all(directory);
    }

    /// Pruning removes offline workers holding no job, old events of deleted experiments or of
    /// none, and learner states nothing can use, and nothing else.
    #[tokio::test]
    async fn pruning_removes_only_what_nothing_needs() {
        let (store, directory) = scratch().await;
        let mut tx = store.write().await.unwrap();
        for sql in [
            "INSERT INTO experiments (id, name, method, task, seed, config, status, expert, \
             cancel_requested, created_at, updated_at, learner_attempt) VALUES \
             (1, 'live', 'irl', 'climb', 1, '{}', 'running', '[]', 0, 0, 0, 'warm'), \
             (2, 'done', 'irl', 'climb', 1, '{}', 'succeeded', '[]', 0, 0, 0, NULL)",
            "INSERT INTO jobs (id, experiment_id, kind, spec, state, max_attempts, available_at, \
             created_at, updated_at, worker_id, current_attempt) VALUES \
             (10, 1, 'train_iteration', '{}', 'leased', 5, 0, 0, 0, 'old-busy', 'busy')",
            "INSERT INTO workers (id, host, version, slots, last_seen) VALUES \
             ('old-idle', 'h', '0', 1, 10), ('old-busy', 'h', '0', 1, 10), ('recent', 'h', '0', 1, 5000)",
            "INSERT INTO events (experiment_id, kind, data, created_at) VALUES \
             (99, 'created', '{}', 10), (NULL, 'evaluated', '{}', 10), (NULL, 'evaluated', '{}', 5000), \
             (1, 'created', '{}', 10)",
            "INSERT INTO attempts (id, job_id, worker_id, started_at, number) VALUES \
             ('busy', 10, 'old-busy', 0, 1)",
            "INSERT INTO learner_states (attempt_id, job_id, experiment_id, bytes, data, created_at) \
             VALUES ('warm', 9, 1, 1, x'00', 0), ('busy', 10, 1, 1, x'00', 0), \
             ('stale', 8, 1, 1, x'00', 0), ('ended', 7, 2, 1, x'00', 0), ('lost', 6, 42, 1, x'00', 0)",
        ] {
            execute(&mut tx, sql).await;
        }
        let removed = prune(&mut tx, 1000, 1000).await.unwrap();
        assert_eq!(removed, 1 + 2 + 3);
        assert_eq!(prune(&mut tx, 1000, 1000).await.unwrap(), 0, "nothing left to prune");
        let names = |rows: Vec<sqlx::any::AnyRow>| -> Vec<String> {
            rows.iter().map(|row| row.get::<String, _>(0)).collect()
        };
        let workers = names(
            sqlx::query("SELECT id FROM workers ORDER BY id")
                .fetch_all(tx.connection())
                .await
                .unwrap(),
        );
        assert_eq!(workers, ["old-busy", "recent"]);
        let states = names(
            sqlx::query("SELECT attempt_id FROM learner_states ORDER BY attempt_id")
                .fetch_all(tx.connection())
                .await
                .unwrap(),
        );
        assert_eq!(states, ["busy", "warm"]);
        assert_eq!(count(&mut tx, "SELECT COUNT(*) FROM events").await, 2);
        assert_eq!(count(&mut tx, "SELECT COUNT(*) FROM attempts").await, 1);
        tx.commit().await.unwrap();
        let _ = std::fs::remove_dir_all(directory);
    }

    /// After a silence, a lease from before it is pushed back by all of it, and one granted
    /// after the outage (before the first tick) only by the moments since it was granted.
    #[tokio::test]
    async fn after_an_outage_a_lease_is_pushed_only_by_the_silence_it_lived_through() {
        let (store, directory) = scratch().await;
        let mut tx = store.write().await.unwrap();
        let before = leased_job(&mut tx, "before").await;
        let after = leased_job(&mut tx, "after").await;
        let now: i64 = sqlx::query(&format!("SELECT {}", now_sql(tx.backend())))
            .fetch_one(tx.connection())
            .await
            .unwrap()
            .get(0);
        for (job, renewed) in [(before, now - 20_000), (after, now - 500)] {
            sqlx::query("UPDATE jobs SET lease_renewed_at = $1 WHERE id = $2")
                .bind(renewed)
                .bind(job)
                .execute(tx.connection())
                .await
                .unwrap();
        }
        sqlx::query("UPDATE control_clock SET last_tick = $1")
            .bind(now - 10_000)
            .execute(tx.connection())
            .await
            .unwrap();
        let (old_before, old_after) = (expiry(&mut tx, before).await, expiry(&mut tx, after).await);
        let pushed = tick(&mut tx, 1_000).await.unwrap();
        assert!((10_000..11_000).contains(&pushed), "a silence of about 10 s, got {pushed} ms");
        let moved_before = expiry(&mut tx, before).await - old_before;
        let moved_after = expiry(&mut tx, after).await - old_after;
        assert_eq!(moved_before, pushed, "a lease from before the outage lived through it all");
        assert!((400..1_500).contains(&moved_after), "pushed by {moved_after} ms, not the outage");
        tx.commit().await.unwrap();
        let _ = std::fs::remove_dir_all(directory);
    }
}
