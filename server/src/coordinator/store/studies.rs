//! The queries of studies: sweeps and their grid points, the figures each finished evaluation
//! leaves for grouping, the grouping itself (in SQL: one row per grid point, task and role,
//! never an evaluation's trajectories or an iteration's vectors read), and the provenance of
//! experiments extended or resumed after they ended.

use anyhow::Result;
use sqlx::{FromRow, Row};

use super::{Tx, now_ms, row_lock};

/// A stored sweep (read by column name).
#[derive(Debug, Clone, FromRow)]
pub struct SweepRow {
    /// Id.
    pub id: i64,
    /// Name.
    pub name: String,
    /// The request as the client sent it (JSON).
    pub request: String,
    /// The axes: a JSON list of `{"path", "values"}`, in the request's order.
    pub axes: String,
    /// Grid points launched.
    pub points: i64,
    /// Creation time.
    pub created_at: i64,
}

const SWEEP_COLUMNS: &str = "id, name, request, axes, points, created_at";

/// Insert a sweep; returns its id.
pub async fn insert_sweep(
    tx: &mut Tx,
    name: &str,
    request: &str,
    axes: &str,
    points: i64,
) -> Result<i64> {
    let row = sqlx::query(
        "INSERT INTO sweeps (name, request, axes, points, created_at) VALUES ($1, $2, $3, $4, $5) \
         RETURNING id",
    )
    .bind(name)
    .bind(request)
    .bind(axes)
    .bind(points)
    .bind(now_ms())
    .fetch_one(tx.connection())
    .await?;
    Ok(row.try_get(0)?)
}

/// A sweep.
pub async fn sweep(tx: &mut Tx, id: i64) -> Result<Option<SweepRow>> {
    Ok(sqlx::query_as(&format!("SELECT {SWEEP_COLUMNS} FROM sweeps WHERE id = $1"))
        .bind(id)
        .fetch_optional(tx.connection())
        .await?)
}

/// A sweep, locked for the rest of the transaction (a cancel, delete or re-run of one sweep
/// applies after another's).
pub async fn lock_sweep(tx: &mut Tx, id: i64) -> Result<Option<SweepRow>> {
    let lock = row_lock(tx.backend());
    Ok(sqlx::query_as(&format!("SELECT {SWEEP_COLUMNS} FROM sweeps WHERE id = $1{lock}"))
        .bind(id)
        .fetch_optional(tx.connection())
        .await?)
}

/// A page of sweeps after id `after`, oldest first; `tag` keeps those tagged so.
pub async fn sweeps(
    tx: &mut Tx,
    after: i64,
    limit: i64,
    tag: Option<&str>,
) -> Result<Vec<SweepRow>> {
    let filter = if tag.is_some() {
        " AND id IN (SELECT owner_id FROM tags WHERE kind = 'sweep' AND tag = $3)"
    } else {
        ""
    };
    let sql =
        format!("SELECT {SWEEP_COLUMNS} FROM sweeps WHERE id > $1{filter} ORDER BY id LIMIT $2");
    let mut query = sqlx::query_as(&sql).bind(after).bind(limit);
    if let Some(tag) = tag {
        query = query.bind(tag);
    }
    Ok(query.fetch_all(tx.connection()).await?)
}

/// The latest `limit` sweeps, newest first (the overview); `tag` keeps those tagged so.
pub async fn latest_sweeps(tx: &mut Tx, limit: i64, tag: Option<&str>) -> Result<Vec<SweepRow>> {
    let filter = if tag.is_some() {
        " WHERE id IN (SELECT owner_id FROM tags WHERE kind = 'sweep' AND tag = $2)"
    } else {
        ""
    };
    let sql = format!("SELECT {SWEEP_COLUMNS} FROM sweeps{filter} ORDER BY id DESC LIMIT $1");
    let mut query = sqlx::query_as(&sql).bind(limit);
    if let Some(tag) = tag {
        query = query.bind(tag);
    }
    Ok(query.fetch_all(tx.connection()).await?)
}

/// Mark a comparison as grid point `point` (with its values, JSON) of `sweep`.
pub async fn set_point(
    tx: &mut Tx,
    comparison: i64,
    sweep: i64,
    point: i64,
    values: &str,
) -> Result<()> {
    sqlx::query(
        "UPDATE comparisons SET sweep_id = $1, point = $2, point_values = $3 WHERE id = $4",
    )
    .bind(sweep)
    .bind(point)
    .bind(values)
    .bind(comparison)
    .execute(tx.connection())
    .await?;
    Ok(())
}

/// A sweep's grid points: (point, comparison, values as JSON), in order.
pub async fn points(tx: &mut Tx, sweep: i64) -> Result<Vec<(i64, i64, String)>> {
    let rows = sqlx::query(
        "SELECT point, id, point_values FROM comparisons WHERE sweep_id = $1 ORDER BY point",
    )
    .bind(sweep)
    .fetch_all(tx.connection())
    .await?;
    rows.iter().map(|row| Ok((row.try_get(0)?, row.try_get(1)?, row.try_get(2)?))).collect()
}

/// The sweep a comparison is a point of, with the point.
pub async fn point_of(tx: &mut Tx, comparison: i64) -> Result<Option<(i64, i64)>> {
    let row = sqlx::query(
        "SELECT sweep_id, point FROM comparisons WHERE id = $1 AND sweep_id IS NOT NULL",
    )
    .bind(comparison)
    .fetch_optional(tx.connection())
    .await?;
    row.map(|row| Ok((row.try_get(0)?, row.try_get(1)?))).transpose()
}

/// A sweep's experiments: (point, id, role, seed, status), by point, role and seed.
pub async fn sweep_experiments(
    tx: &mut Tx,
    sweep: i64,
) -> Result<Vec<(i64, i64, String, i64, String)>> {
    let rows = sqlx::query(
        "SELECT c.point, e.id, COALESCE(e.role, e.method), e.seed, e.status FROM experiments e \
         JOIN comparisons c ON c.id = e.comparison_id WHERE c.sweep_id = $1 \
         ORDER BY c.point, e.role, e.task, e.seed, e.id",
    )
    .bind(sweep)
    .fetch_all(tx.connection())
    .await?;
    Ok(rows.iter().map(FromRow::from_row).collect::<std::result::Result<_, _>>()?)
}

/// Delete a sweep's own rows (its tags and itself); its comparisons go first.
pub async fn delete_sweep(tx: &mut Tx, id: i64) -> Result<()> {
    for sql in [
        "DELETE FROM tags WHERE kind = 'sweep' AND owner_id = $1",
        "DELETE FROM sweeps WHERE id = $1",
    ] {
        sqlx::query(sql).bind(id).execute(tx.connection()).await?;
    }
    Ok(())
}

/// One finished evaluation's figures (a row of `figures`, read by column name).
#[derive(Debug, Clone, PartialEq, FromRow)]
pub struct Figures {
    /// The evaluation.
    #[sqlx(rename = "evaluation_id")]
    pub evaluation: i64,
    /// Its experiment (none for a comparison's demonstrator).
    #[sqlx(rename = "experiment_id")]
    pub experiment: Option<i64>,
    /// Its comparison.
    #[sqlx(rename = "comparison_id")]
    pub comparison: Option<i64>,
    /// Task flown.
    pub task: String,
    /// The experiment's role in its comparison (its method without one), or `demonstrator`.
    pub role: String,
    /// The experiment's seed.
    pub seed: Option<i64>,
    /// Distance error over every case's counted steps, px (none: no step counted).
    pub distance: Option<f64>,
    /// Radius error, px².
    pub radius: Option<f64>,
    /// Fraction of steps with every UGV in view.
    pub in_view: f64,
    /// Fraction of steps with a UGV lost.
    pub lost_share: f64,
    /// 90th percentile of the per-case mean distance errors.
    pub p90: Option<f64>,
    /// The worst case's mean distance error.
    pub worst: Option<f64>,
    /// Cases flown.
    pub cases: i64,
}

/// Store an evaluation's figures (replacing any stored for it).
pub async fn insert_figures(tx: &mut Tx, figures: &Figures) -> Result<()> {
    sqlx::query("DELETE FROM figures WHERE evaluation_id = $1")
        .bind(figures.evaluation)
        .execute(tx.connection())
        .await?;
    sqlx::query(
        "INSERT INTO figures (evaluation_id, experiment_id, comparison_id, task, role, seed, \
         distance, radius, in_view, lost_share, p90, worst, cases, created_at) \
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14)",
    )
    .bind(figures.evaluation)
    .bind(figures.experiment)
    .bind(figures.comparison)
    .bind(&figures.task)
    .bind(&figures.role)
    .bind(figures.seed)
    .bind(figures.distance)
    .bind(figures.radius)
    .bind(figures.in_view)
    .bind(figures.lost_share)
    .bind(figures.p90)
    .bind(figures.worst)
    .bind(figures.cases)
    .bind(now_ms())
    .execute(tx.connection())
    .await?;
    Ok(())
}

/// Moments of one figure over a group's runs: how many have it, their mean, the sum of
/// squares, the least and the largest.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Aggregate {
    /// Runs with the figure.
    pub n: i64,
    /// Their mean.
    pub mean: Option<f64>,
    /// Their sum of squares.
    pub squares: Option<f64>,
    /// The least.
    pub min: Option<f64>,
    /// The largest.
    pub max: Option<f64>,
}

/// One grid point's runs of one (task, role), grouped over seeds by the store.
#[derive(Debug, Clone, PartialEq)]
pub struct Group {
    /// The grid point.
    pub point: i64,
    /// Task.
    pub task: String,
    /// Role (`demonstrator` for the demonstrator's evaluation of the point's cases).
    pub role: String,
    /// Runs (evaluations) grouped.
    pub runs: i64,
    /// Distance error.
    pub distance: Aggregate,
    /// Radius error.
    pub radius: Aggregate,
    /// In-view rate.
    pub in_view: Aggregate,
    /// Lost share, mean over runs.
    pub lost_share: Option<f64>,
    /// p90 of the per-case distance errors.
    pub p90: Aggregate,
    /// The worst case's distance error.
    pub worst: Aggregate,
}

/// A sweep's figures grouped by grid point, task and role: every aggregate computed by the
/// database over the figure rows of the point's evaluations.
pub async fn grouped(tx: &mut Tx, sweep: i64) -> Result<Vec<Group>> {
    let moments = |column: &str| {
        format!(
            "COUNT(f.{column}), AVG(f.{column}), SUM(f.{column} * f.{column}), MIN(f.{column}), \
             MAX(f.{column})"
        )
    };
    let sql = format!(
        "SELECT c.point, f.task, f.role, COUNT(*), {}, {}, {}, AVG(f.lost_share), {}, {} \
         FROM figures f JOIN comparisons c ON c.id = f.comparison_id WHERE c.sweep_id = $1 \
         GROUP BY c.point, f.task, f.role ORDER BY c.point, f.task, f.role",
        moments("distance"),
        moments("radius"),
        moments("in_view"),
        moments("p90"),
        moments("worst"),
    );
    let rows = sqlx::query(&sql).bind(sweep).fetch_all(tx.connection()).await?;
    rows.iter()
        .map(|row| {
            let aggregate = |at: usize| -> Result<Aggregate> {
                Ok(Aggregate {
                    n: row.try_get(at)?,
                    mean: row.try_get(at + 1)?,
                    squares: row.try_get(at + 2)?,
                    min: row.try_get(at + 3)?,
                    max: row.try_get(at + 4)?,
                })
            };
            Ok(Group {
                point: row.try_get(0)?,
                task: row.try_get(1)?,
                role: row.try_get(2)?,
                runs: row.try_get(3)?,
                distance: aggregate(4)?,
                radius: aggregate(9)?,
                in_view: aggregate(14)?,
                lost_share: row.try_get(19)?,
                p90: aggregate(20)?,
                worst: aggregate(25)?,
            })
        })
        .collect()
}

/// Every experiment of a sweep with its grid point, task and role, and the loop's checkpoint
/// (JSON, where stored): where its convergence figures are kept.
pub async fn sweep_checkpoints(
    tx: &mut Tx,
    sweep: i64,
) -> Result<Vec<(i64, String, String, i64, Option<String>)>> {
    let rows = sqlx::query(
        "SELECT c.point, e.task, COALESCE(e.role, e.method), e.id, e.checkpoint FROM experiments e \
         JOIN comparisons c ON c.id = e.comparison_id WHERE c.sweep_id = $1 \
         ORDER BY c.point, e.task, e.role, e.seed, e.id",
    )
    .bind(sweep)
    .fetch_all(tx.connection())
    .await?;
    Ok(rows.iter().map(FromRow::from_row).collect::<std::result::Result<_, _>>()?)
}

/// A sweep's figure rows with their grid point (each seed's values, a click from the grouped
/// table), by point, task, role and seed.
pub async fn sweep_figures(tx: &mut Tx, sweep: i64) -> Result<Vec<(i64, Figures)>> {
    let rows = sqlx::query(
        "SELECT c.point, f.evaluation_id, f.experiment_id, f.comparison_id, f.task, f.role, \
         f.seed, f.distance, f.radius, f.in_view, f.lost_share, f.p90, f.worst, f.cases \
         FROM figures f JOIN comparisons c ON c.id = f.comparison_id WHERE c.sweep_id = $1 \
         ORDER BY c.point, f.task, f.role, f.seed, f.evaluation_id",
    )
    .bind(sweep)
    .fetch_all(tx.connection())
    .await?;
    rows.iter().map(|row| Ok((row.try_get("point")?, Figures::from_row(row)?))).collect()
}

/// Every recorded t of a sweep's experiments: (point, role, experiment, iteration, t), only
/// those two numbers of each iteration read.
pub async fn sweep_margins(tx: &mut Tx, sweep: i64) -> Result<Vec<(i64, String, i64, i64, f64)>> {
    let rows = sqlx::query(
        "SELECT c.point, COALESCE(e.role, e.method), e.id, i.idx, i.t FROM iterations i \
         JOIN experiments e ON e.id = i.experiment_id JOIN comparisons c ON c.id = e.comparison_id \
         WHERE c.sweep_id = $1 ORDER BY c.point, e.role, e.id, i.idx",
    )
    .bind(sweep)
    .fetch_all(tx.connection())
    .await?;
    Ok(rows.iter().map(FromRow::from_row).collect::<std::result::Result<_, _>>()?)
}

/// An experiment's provenance after it ended (a JSON list).
pub async fn history(tx: &mut Tx, experiment: i64) -> Result<String> {
    let history: Option<String> =
        sqlx::query_scalar("SELECT history FROM experiments WHERE id = $1")
            .bind(experiment)
            .fetch_optional(tx.connection())
            .await?;
    Ok(history.unwrap_or_else(|| "[]".into()))
}

/// Open an ended experiment again to go on from its checkpoint: its config replaced, its
/// status `running`, its policy, selection, reason and cancel request gone, its final
/// evaluation pending again (its old figures dropped), and `history` its new provenance. The
/// training jobs of iterations it never recorded stay as they ended, fenced off by state.
pub async fn reopen(tx: &mut Tx, id: i64, config: &str, history: &str) -> Result<bool> {
    let done = sqlx::query(
        "UPDATE experiments SET config = $1, history = $2, status = 'running', reason = NULL, \
         cancel_requested = 0, selected = NULL, mixture = NULL, updated_at = $3 \
         WHERE id = $4 AND status IN ('succeeded', 'failed', 'cancelled')",
    )
    .bind(config)
    .bind(history)
    .bind(now_ms())
    .bind(id)
    .execute(tx.connection())
    .await?
    .rows_affected()
        == 1;
    if !done {
        return Ok(false);
    }
    for sql in [
        // The deployed policy goes back to its iteration (the retention may have dropped it
        // there), so the new selection can choose it again.
        "UPDATE iterations SET policy = (SELECT data FROM policies p WHERE p.experiment_id = $1) \
         WHERE experiment_id = $1 AND policy IS NULL AND policy_digest IS NULL \
         AND idx = (SELECT iteration FROM policies p WHERE p.experiment_id = $1)",
        "DELETE FROM policies WHERE experiment_id = $1",
        "DELETE FROM figures WHERE experiment_id = $1",
        "UPDATE evaluations SET status = 'pending', results = NULL, job_id = NULL, problem = NULL \
         WHERE experiment_id = $1 AND purpose = 'final'",
        // Results of candidates that finished but were never recorded are not taken up again:
        // their learner states are gone.
        "UPDATE jobs SET state = 'cancelled', result = NULL WHERE experiment_id = $1 \
         AND state = 'succeeded' AND kind = 'train_iteration' \
         AND iteration >= (SELECT COUNT(*) FROM iterations i WHERE i.experiment_id = $1)",
    ] {
        sqlx::query(sql).bind(id).execute(tx.connection()).await?;
    }
    Ok(true)
}

/// Recorded iterations (after π⁽⁰⁾) of an experiment that kept no policy of their own.
pub async fn iterations_without_policy(tx: &mut Tx, experiment: i64) -> Result<i64> {
    Ok(sqlx::query_scalar(
        "SELECT COUNT(*) FROM iterations i WHERE i.experiment_id = $1 AND i.idx > 0 \
         AND i.policy IS NULL AND i.policy_digest IS NULL AND NOT EXISTS (SELECT 1 FROM policies p \
         WHERE p.experiment_id = i.experiment_id AND p.iteration = i.idx)",
    )
    .bind(experiment)
    .fetch_one(tx.connection())
    .await?)
}

/// For `abs bench sweep` only: give every experiment of a sweep `iterations` synthetic
/// iteration records (t falling, w and μ of width `width`) and every final or demonstrator
/// evaluation of it a figures row, as a finished sweep of that size would have stored. Never
/// called by the service.
pub async fn bench_fill(tx: &mut Tx, sweep: i64, iterations: i64, width: usize) -> Result<()> {
    let vector = serde_json::to_string(&vec![0.125f64; width]).unwrap_or_else(|_| "[]".to_owned());
    let experiments: Vec<(i64, String, i64)> = sqlx::query(
        "SELECT e.id, COALESCE(e.role, e.method), e.seed FROM experiments e \
         JOIN comparisons c ON c.id = e.comparison_id WHERE c.sweep_id = $1",
    )
    .bind(sweep)
    .fetch_all(tx.connection())
    .await?
    .iter()
    .map(|row| Ok((row.try_get(0)?, row.try_get(1)?, row.try_get(2)?)))
    .collect::<Result<_>>()?;
    let now = now_ms();
    for (experiment, role, seed) in &experiments {
        for index in 0..iterations {
            let t = 10.0 / (1.0 + index as f64) + (*seed as f64 % 7.0) * 0.01;
            sqlx::query(
                "INSERT INTO iterations (experiment_id, idx, t, w, mu, mu_std, dqn, seconds, \
                 job_id, created_at) VALUES ($1, $2, $3, $4, $5, $5, '{}', 1.0, 0, $6)",
            )
            .bind(experiment)
            .bind(index)
            .bind(t)
            .bind(&vector)
            .bind(&vector)
            .bind(now)
            .execute(tx.connection())
            .await?;
        }
        let evaluation: Option<i64> = sqlx::query_scalar(
            "SELECT id FROM evaluations WHERE experiment_id = $1 AND purpose = 'final'",
        )
        .bind(experiment)
        .fetch_optional(tx.connection())
        .await?;
        let comparison: Option<i64> =
            sqlx::query_scalar("SELECT comparison_id FROM experiments WHERE id = $1")
                .bind(experiment)
                .fetch_one(tx.connection())
                .await?;
        if let Some(evaluation) = evaluation {
            let x = 2.0 + (*seed as f64 % 5.0) * 0.3 + (*experiment as f64 % 3.0) * 0.2;
            let figures = Figures {
                evaluation,
                experiment: Some(*experiment),
                comparison,
                task: "combined".into(),
                role: role.clone(),
                seed: Some(*seed),
                distance: Some(x),
                radius: Some(x * 40.0),
                in_view: 0.97,
                lost_share: 0.03,
                p90: Some(x * 1.5),
                worst: Some(x * 2.0),
                cases: 5,
            };
            insert_figures(tx, &figures).await?;
        }
    }
    let demonstrators: Vec<(i64, i64)> = sqlx::query(
        "SELECT v.id, v.comparison_id FROM evaluations v JOIN comparisons c \
         ON c.id = v.comparison_id WHERE c.sweep_id = $1 AND v.purpose = 'demonstrator'",
    )
    .bind(sweep)
    .fetch_all(tx.connection())
    .await?
    .iter()
    .map(|row| Ok((row.try_get(0)?, row.try_get(1)?)))
    .collect::<Result<_>>()?;
    for (evaluation, comparison) in demonstrators {
        let figures = Figures {
            evaluation,
            experiment: None,
            comparison: Some(comparison),
            task: "combined".into(),
            role: "demonstrator".into(),
            seed: None,
            distance: Some(1.5),
            radius: Some(60.0),
            in_view: 1.0,
            lost_share: 0.0,
            p90: Some(2.0),
            worst: Some(3.0),
            cases: 5,
        };
        insert_figures(tx, &figures).await?;
    }
    Ok(())
}
