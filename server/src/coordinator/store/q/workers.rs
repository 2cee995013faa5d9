//! Workers: presence, capabilities, strikes and quarantine.

use super::*;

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
