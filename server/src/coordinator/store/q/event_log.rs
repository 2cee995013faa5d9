//! Events: stored with their transaction, read back in commit order.

use super::*;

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
