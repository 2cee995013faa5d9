//! The metrics' gauges and the pruner.

use super::*;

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
    removed += drop_orphan_learner_states(tx, batch).await?;
    Ok(removed)
}
