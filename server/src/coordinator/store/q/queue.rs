//! Jobs and their attempts: queueing, the claim, leases and heartbeats, finishing, requeueing and the control plane's clock.

use super::*;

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
pub(crate) fn claimable(backend: Backend, kinds: usize, excluded: usize) -> String {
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
pub(crate) fn bind_claim<'q>(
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

/// What [`pin_kernel`] returns of the experiment it pinned.
#[derive(Debug, Clone, Default)]
pub struct Pinned {
    /// The experiment's backend.
    pub backend: Option<String>,
    /// The kernel its training is pinned to now.
    pub kernel: Option<String>,
    /// The attempt whose learner state its next iteration warm-starts from.
    pub learner_attempt: Option<String>,
    /// Its status.
    pub status: Option<String>,
}

/// Pin a locked experiment's training to the kernel `offer` trains its backend on, unless
/// something pinned it already (an empty kernel pins nothing); returns the experiment's
/// backend, the kernel it is pinned to now, its learner's attempt and its status (so the claim
/// reads the row no more).
pub async fn pin_kernel(tx: &mut Tx, experiment: i64, offer: Offer<'_>) -> Result<Pinned> {
    let row = sqlx::query(
        "UPDATE experiments SET kernel = COALESCE(kernel, \
         NULLIF(CASE WHEN backend = 'tch' THEN $1 ELSE $2 END, '')) \
         WHERE id = $3 RETURNING backend, kernel, learner_attempt, status",
    )
    .bind(offer.tch_kernel)
    .bind(offer.kernel)
    .bind(experiment)
    .fetch_optional(tx.connection())
    .await?;
    Ok(match &row {
        Some(row) => Pinned {
            backend: row.try_get(0)?,
            kernel: row.try_get(1)?,
            learner_attempt: row.try_get(2)?,
            status: row.try_get(3)?,
        },
        None => Pinned::default(),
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
