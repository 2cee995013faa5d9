//! Comparisons (groups of experiments) and their lists.

use super::*;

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
