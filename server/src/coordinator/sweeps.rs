//! Sweeps as a whole — cancel, delete and re-run of every grid point at once — and what the
//! HTTP side reads of them: the list, the grouped table (one row per grid point, task and
//! role, aggregated over seeds by the store, with Welch's test over per-seed values against
//! each role's best point), each run's t per iteration, and the comparison of any two runs.

use std::collections::BTreeMap;

use abs_core::convergence::Summary;
use abs_core::evaluation::{Moments, welch_p_value_of};
use abs_core::experiment::Checkpoint;
use anyhow::anyhow;
use serde_json::{Value, json};

use super::events::Pending;
use super::store::q::Labelled;
use super::store::studies::{self, Aggregate, Group, SweepRow};
use super::store::{Tx, q};
use super::views::{experiment_value, group_status};
use super::{Engine, Refusal};

/// Most experiments a sweep's re-run resumes in one transaction.
pub const RERUN_BATCH: usize = 16;

type ViewResult<T> = Result<T, Refusal>;

/// Every run's t per iteration, by (grid point, role): (experiment, [(iteration, t)]) a run.
pub type Margins = BTreeMap<(i64, String), Vec<(i64, Vec<(i64, f64)>)>>;

/// Below this p-value a grid point's per-seed values are marked as differing from its role's
/// best point.
pub const SIGNIFICANCE: f64 = 0.05;

fn internal(error: impl std::fmt::Display) -> Refusal {
    Refusal::Internal(anyhow!("{error}"))
}

/// Mean, sd (over n − 1), min and max of one figure over a group's seeds, each divided by
/// `scale` (the demonstrator's figure, for a ratio; 1 for the figure itself).
fn over_seeds(aggregate: &Aggregate, scale: f64) -> Value {
    let Some(mean) = aggregate.mean else { return Value::Null };
    let n = aggregate.n as f64;
    let sd = aggregate
        .squares
        .filter(|_| aggregate.n > 1)
        .map(|squares| ((squares - n * mean * mean) / (n - 1.0)).max(0.0).sqrt());
    json!({
        "mean": mean / scale, "sd": sd.map(|sd| sd / scale), "n": aggregate.n,
        "min": aggregate.min.map(|v| v / scale), "max": aggregate.max.map(|v| v / scale),
    })
}

/// The moments of a figure over seeds, scaled, for Welch's test.
fn moments(aggregate: &Aggregate, scale: f64) -> Option<Moments> {
    let mean = aggregate.mean?;
    let n = aggregate.n as f64;
    let variance = match aggregate.squares {
        Some(squares) if aggregate.n > 1 => ((squares - n * mean * mean) / (n - 1.0)).max(0.0),
        _ => 0.0,
    };
    Some(Moments {
        n: aggregate.n as usize,
        mean: mean / scale,
        variance: variance / (scale * scale),
    })
}

/// A group's convergence over its runs: the mean share of iterations in view and the lowest,
/// the collapses in all, and how many runs ever paid the learner for losing the UGVs (null
/// for a group with no run's figures, such as the demonstrator's).
fn over_runs(summaries: &[Summary]) -> Value {
    if summaries.is_empty() {
        return Value::Null;
    }
    let shares: Vec<f64> = summaries.iter().map(Summary::in_view_share).collect();
    json!({
        "runs": summaries.len(),
        "in_view_share": shares.iter().sum::<f64>() / shares.len() as f64,
        "in_view_share_lowest": shares.iter().copied().fold(f64::INFINITY, f64::min),
        "collapses": summaries.iter().map(|s| s.collapses).sum::<usize>(),
        "runs_lost_rewarded": summaries.iter().filter(|s| s.lost_rewarded > 0).count(),
    })
}

fn ratio_scale(value: Option<f64>) -> Option<f64> {
    value.filter(|v| v.is_finite() && *v > 0.0)
}

impl Engine {
    /// Cancel every pending or running experiment of a sweep; the ids cancelled.
    pub async fn cancel_sweep(&self, id: i64) -> Result<Vec<i64>, Refusal> {
        let mut tx = self.store.write().await?;
        studies::lock_sweep(&mut tx, id)
            .await?
            .ok_or_else(|| Refusal::NotFound(format!("no sweep {id}")))?;
        let mut pending = Pending::default();
        let mut cancelled = Vec::new();
        for (_, experiment, _, _, status) in studies::sweep_experiments(&mut tx, id).await? {
            if (status == "pending" || status == "running")
                && self.cancel_in(&mut tx, &mut pending, experiment).await? == "cancelled"
            {
                cancelled.push(experiment);
            }
        }
        self.commit(tx, pending).await?;
        Ok(cancelled)
    }

    /// Delete a sweep with its grid points' comparisons and everything they own, once none of
    /// it runs (cancel it first).
    pub async fn delete_sweep(&self, id: i64) -> Result<(), Refusal> {
        let mut tx = self.store.write().await?;
        studies::lock_sweep(&mut tx, id)
            .await?
            .ok_or_else(|| Refusal::NotFound(format!("no sweep {id}")))?;
        let running: Vec<String> = studies::sweep_experiments(&mut tx, id)
            .await?
            .into_iter()
            .filter(|(_, _, _, _, status)| status == "pending" || status == "running")
            .map(|(_, experiment, _, _, _)| experiment.to_string())
            .collect();
        if !running.is_empty() {
            return Err(Refusal::Conflict(format!(
                "sweep {id} still runs {} experiment(s) ({}): cancel it before deleting it",
                running.len(),
                running.iter().take(10).cloned().collect::<Vec<_>>().join(", ")
            )));
        }
        for (_, comparison, _) in studies::points(&mut tx, id).await? {
            self.delete_comparison_in(&mut tx, comparison).await?;
        }
        studies::delete_sweep(&mut tx, id).await?;
        tx.commit().await?;
        Ok(())
    }

    /// Run a sweep again: every failed or cancelled experiment resumes from its last recorded
    /// iteration; those that succeeded, and those still going, are left as they are, and one
    /// that cannot be reopened (resumed meanwhile by another request, or reopened as often as
    /// an experiment may be) is named under `not_resumed` with the reason.
    /// Resumes them [`RERUN_BATCH`] at a time, each batch in a transaction of its own, so a
    /// sweep of a thousand experiments never holds the database's write lock for all of them.
    pub async fn rerun_sweep(&self, id: i64) -> Result<Value, Refusal> {
        let experiments = self.sweep_statuses(id).await?;
        let (mut ended, mut succeeded, mut going) = (Vec::new(), 0, 0);
        for (experiment, status) in experiments {
            match status.as_str() {
                "failed" | "cancelled" => ended.push(experiment),
                "succeeded" => succeeded += 1,
                _ => going += 1,
            }
        }
        let (mut resumed, mut not_resumed) = (Vec::new(), Vec::new());
        for batch in ended.chunks(RERUN_BATCH) {
            let mut tx = self.store.write().await?;
            studies::lock_sweep(&mut tx, id)
                .await?
                .ok_or_else(|| Refusal::NotFound(format!("no sweep {id}")))?;
            let mut pending = Pending::default();
            for experiment in batch {
                match self.extend_in(&mut tx, &mut pending, *experiment, None).await {
                    Ok(_) => resumed.push(experiment.to_string()),
                    Err(Refusal::Conflict(reason)) => {
                        not_resumed.push(json!({"id": experiment.to_string(), "reason": reason}))
                    }
                    Err(other) => return Err(other),
                }
            }
            self.commit(tx, pending).await?;
        }
        Ok(json!({"id": id.to_string(), "resumed": resumed, "skipped_succeeded": succeeded,
                  "still_going": going, "not_resumed": not_resumed}))
    }

    /// How many of a sweep's experiments a re-run would resume (those failed or cancelled).
    pub async fn sweep_rerunnable(&self, id: i64) -> Result<usize, Refusal> {
        let experiments = self.sweep_statuses(id).await?;
        Ok(experiments
            .iter()
            .filter(|(_, status)| status == "failed" || status == "cancelled")
            .count())
    }

    /// Every experiment of sweep `id` with its status (NotFound when there is no such sweep).
    async fn sweep_statuses(&self, id: i64) -> Result<Vec<(i64, String)>, Refusal> {
        let mut tx = self.store.read().await?;
        studies::sweep(&mut tx, id)
            .await?
            .ok_or_else(|| Refusal::NotFound(format!("no sweep {id}")))?;
        let experiments = studies::sweep_experiments(&mut tx, id).await?;
        tx.commit().await?;
        Ok(experiments
            .into_iter()
            .map(|(_, experiment, _, _, status)| (experiment, status))
            .collect())
    }

    /// For `abs bench sweep` only: fill a sweep with synthetic iterations and figures.
    pub async fn bench_fill_sweep(
        &self,
        id: i64,
        iterations: i64,
        width: usize,
    ) -> Result<(), Refusal> {
        let mut tx = self.store.write().await?;
        studies::bench_fill(&mut tx, id, iterations, width).await?;
        tx.commit().await?;
        Ok(())
    }

    /// A page of sweeps after id `after`, with their status and counts.
    pub async fn sweeps_view(
        &self,
        after: i64,
        size: i64,
        tag: Option<&str>,
    ) -> ViewResult<(Vec<Value>, Option<i64>)> {
        let mut tx = self.store.read().await?;
        let rows = studies::sweeps(&mut tx, after, size + 1, tag).await?;
        let more = rows.len() as i64 > size;
        let mut items = Vec::new();
        for row in rows.iter().take(size as usize) {
            items.push(sweep_summary(&mut tx, row).await?);
        }
        tx.commit().await?;
        let last = more.then(|| rows[size as usize - 1].id);
        Ok((items, last))
    }

    /// The latest sweeps, newest first (the overview).
    pub async fn latest_sweeps_view(
        &self,
        limit: i64,
        tag: Option<&str>,
    ) -> ViewResult<Vec<Value>> {
        let mut tx = self.store.read().await?;
        let rows = studies::latest_sweeps(&mut tx, limit, tag).await?;
        let mut items = Vec::new();
        for row in &rows {
            items.push(sweep_summary(&mut tx, row).await?);
        }
        tx.commit().await?;
        Ok(items)
    }

    /// A sweep with its grouped table: per grid point, task and role, each figure's mean, sd,
    /// min and max over the seeds that have it (and how many do), the ratios of distance and
    /// radius to the demonstrator's on the point's cases, the in-view rate, the tail (mean p90,
    /// worst case), each seed's values, and Welch's test of the per-seed distance ratios
    /// against the role's best point.
    pub async fn sweep_view(&self, id: i64) -> ViewResult<Value> {
        let mut tx = self.store.read().await?;
        let row = studies::sweep(&mut tx, id)
            .await?
            .ok_or_else(|| Refusal::NotFound(format!("no sweep {id}")))?;
        let mut value = sweep_summary(&mut tx, &row).await?;
        let points = studies::points(&mut tx, id).await?;
        let groups = studies::grouped(&mut tx, id).await?;
        let figures = studies::sweep_figures(&mut tx, id).await?;
        let experiments = studies::sweep_experiments(&mut tx, id).await?;
        let checkpoints = studies::sweep_checkpoints(&mut tx, id).await?;
        tx.commit().await?;
        // Each run's convergence figures (from its checkpoint), by experiment and by group.
        let mut convergence: BTreeMap<i64, Summary> = BTreeMap::new();
        let mut group_convergence: BTreeMap<(i64, String, String), Vec<Summary>> = BTreeMap::new();
        for (point, task, role, experiment, checkpoint) in &checkpoints {
            let Some(summary) = checkpoint
                .as_deref()
                .and_then(|c| serde_json::from_str::<Checkpoint>(c).ok())
                .and_then(|c| c.convergence)
            else {
                continue;
            };
            convergence.insert(*experiment, summary);
            group_convergence
                .entry((*point, task.clone(), role.clone()))
                .or_default()
                .push(summary);
        }
        let values: BTreeMap<i64, (i64, Value)> = points
            .iter()
            .map(|(point, comparison, values)| {
                (*point, (*comparison, serde_json::from_str(values).unwrap_or(Value::Null)))
            })
            .collect();
        // The demonstrator's figures of each point and task: the ratios' denominators.
        let demonstrator: BTreeMap<(i64, &str), &Group> = groups
            .iter()
            .filter(|g| g.role == "demonstrator")
            .map(|g| ((g.point, g.task.as_str()), g))
            .collect();
        let scales = |group: &Group| {
            let demo = demonstrator.get(&(group.point, group.task.as_str()));
            (
                demo.and_then(|d| ratio_scale(d.distance.mean)),
                demo.and_then(|d| ratio_scale(d.radius.mean)),
            )
        };
        // Each (task, role)'s best point: the lowest mean distance ratio.
        let mut best: BTreeMap<(&str, &str), (i64, Moments)> = BTreeMap::new();
        for group in groups.iter().filter(|g| g.role != "demonstrator") {
            let (Some(scale), _) = scales(group) else { continue };
            let Some(m) = moments(&group.distance, scale) else { continue };
            let key = (group.task.as_str(), group.role.as_str());
            if best.get(&key).is_none_or(|(_, b)| m.mean < b.mean) {
                best.insert(key, (group.point, m));
            }
        }
        // The figures by group, so each group finds its own in one look-up (a scan of every
        // figure per group would be groups × figures).
        let mut by_group: BTreeMap<(i64, &str, &str), Vec<&studies::Figures>> = BTreeMap::new();
        for (point, f) in &figures {
            by_group.entry((*point, f.task.as_str(), f.role.as_str())).or_default().push(f);
        }
        let mut rows = Vec::new();
        for group in &groups {
            let (distance_scale, radius_scale) = scales(group);
            let (comparison, point_values) =
                values.get(&group.point).cloned().unwrap_or((0, Value::Null));
            let seeds: Vec<Value> = by_group
                .get(&(group.point, group.task.as_str(), group.role.as_str()))
                .map_or(&[][..], Vec::as_slice)
                .iter()
                .map(|f| {
                    json!({
                        "seed": f.seed, "experiment": f.experiment.map(|e| e.to_string()),
                        "distance": f.distance, "radius": f.radius,
                        "distance_ratio": f.distance.zip(distance_scale).map(|(v, s)| v / s),
                        "radius_ratio": f.radius.zip(radius_scale).map(|(v, s)| v / s),
                        "in_view": f.in_view, "lost_share": f.lost_share, "p90": f.p90,
                        "worst": f.worst, "cases": f.cases,
                        "convergence": f.experiment.and_then(|e| convergence.get(&e))
                            .map_or(Value::Null, Summary::to_json),
                    })
                })
                .collect();
            let mut entry = json!({
                "point": group.point, "comparison": comparison.to_string(), "values": point_values,
                "task": group.task, "role": group.role, "runs": group.runs,
                "distance": over_seeds(&group.distance, 1.0),
                "radius": over_seeds(&group.radius, 1.0),
                "distance_ratio": distance_scale.map_or(Value::Null, |s| over_seeds(&group.distance, s)),
                "radius_ratio": radius_scale.map_or(Value::Null, |s| over_seeds(&group.radius, s)),
                "in_view": over_seeds(&group.in_view, 1.0),
                "lost_share": group.lost_share,
                "p90": over_seeds(&group.p90, 1.0),
                "worst": over_seeds(&group.worst, 1.0),
                "seeds": seeds,
                "convergence": over_runs(
                    group_convergence
                        .get(&(group.point, group.task.clone(), group.role.clone()))
                        .map_or(&[][..], Vec::as_slice),
                ),
            });
            if group.role != "demonstrator"
                && let Some(scale) = distance_scale
                && let Some(m) = moments(&group.distance, scale)
                && let Some((best_point, best_moments)) =
                    best.get(&(group.task.as_str(), group.role.as_str()))
            {
                let is_best = *best_point == group.point;
                let p = if is_best { 1.0 } else { welch_p_value_of(m, *best_moments) };
                entry["best"] = json!(is_best);
                entry["p_vs_best"] = json!(p);
                entry["differs_from_best"] = json!(!is_best && p < SIGNIFICANCE);
            }
            rows.push(entry);
        }
        value["rows"] = rows.into();
        value["significance"] = json!({
            "test": "Welch's t-test over the per-seed distance ratios of a point against its \
                     role's best point (two-sided)",
            "alpha": SIGNIFICANCE,
        });
        value["experiments"] = experiments
            .iter()
            .map(|(point, experiment, role, seed, status)| {
                json!({"point": point, "id": experiment.to_string(), "role": role,
                       "seed": super::views::seed_json(*seed as u64), "status": status})
            })
            .collect::<Vec<_>>()
            .into();
        Ok(value)
    }

    /// Every run's t per iteration of a sweep, by grid point and role: (experiment, [(index,
    /// t)]) for each run.
    pub async fn sweep_margins(&self, id: i64) -> ViewResult<Margins> {
        let mut tx = self.store.read().await?;
        if studies::sweep(&mut tx, id).await?.is_none() {
            return Err(Refusal::NotFound(format!("no sweep {id}")));
        }
        let rows = studies::sweep_margins(&mut tx, id).await?;
        tx.commit().await?;
        let mut series: Margins = BTreeMap::new();
        for (point, role, experiment, index, t) in rows {
            let runs = series.entry((point, role)).or_default();
            match runs.last_mut() {
                Some((last, points)) if *last == experiment => points.push((index, t)),
                _ => runs.push((experiment, vec![(index, t)])),
            }
        }
        Ok(series)
    }

    /// Two runs side by side: their resolved configs as a diff (only the paths that differ),
    /// their iterations (t, mean return), and their final evaluations.
    pub async fn compare_view(&self, a: i64, b: i64) -> ViewResult<Value> {
        let mut tx = self.store.read().await?;
        let mut sides = Vec::new();
        for id in [a, b] {
            let row = q::experiment(&mut tx, id)
                .await?
                .ok_or_else(|| Refusal::NotFound(format!("no experiment {id}")))?;
            sides.push(experiment_value(&mut tx, &row, true).await?);
        }
        tx.commit().await?;
        let mut flat_a = BTreeMap::new();
        let mut flat_b = BTreeMap::new();
        flatten("", &sides[0]["config"], &mut flat_a);
        flatten("", &sides[1]["config"], &mut flat_b);
        for (key, field) in [("method", "method"), ("task", "task"), ("seed", "seed")] {
            flat_a.insert(key.to_owned(), sides[0][field].clone());
            flat_b.insert(key.to_owned(), sides[1][field].clone());
        }
        let mut paths: Vec<&String> = flat_a.keys().chain(flat_b.keys()).collect();
        paths.sort();
        paths.dedup();
        let diff: Vec<Value> = paths
            .into_iter()
            .filter(|path| flat_a.get(*path) != flat_b.get(*path))
            .map(|path| {
                json!({"path": path, "a": flat_a.get(path).cloned().unwrap_or(Value::Null),
                       "b": flat_b.get(path).cloned().unwrap_or(Value::Null)})
            })
            .collect();
        let side = |value: &Value| {
            let iterations: Vec<Value> = value["iterations"]
                .as_array()
                .map(|items| {
                    items
                        .iter()
                        .map(|it| {
                            let returns = it["dqn"]["returns"].as_array();
                            let mean_return = returns.filter(|r| !r.is_empty()).map(|r| {
                                r.iter().filter_map(Value::as_f64).sum::<f64>() / r.len() as f64
                            });
                            json!({"index": it["index"], "t": it["t"], "mean_return": mean_return,
                                   "seconds": it["seconds"], "kernel": it["kernel"]})
                        })
                        .collect()
                })
                .unwrap_or_default();
            json!({
                "id": value["id"], "name": value["name"], "status": value["status"],
                "method": value["method"], "task": value["task"], "seed": value["seed"],
                "selected": value["selected"], "history": value["history"],
                "evaluation": value["evaluation"]["summary"], "iterations": iterations,
            })
        };
        Ok(json!({"a": side(&sides[0]), "b": side(&sides[1]), "diff": diff}))
    }
}

/// `value`'s leaves by dotted path (lists are leaves).
fn flatten(prefix: &str, value: &Value, out: &mut BTreeMap<String, Value>) {
    match value {
        Value::Object(map) if !map.is_empty() => {
            for (key, entry) in map {
                let path = if prefix.is_empty() { key.clone() } else { format!("{prefix}.{key}") };
                flatten(&path, entry, out);
            }
        }
        other => {
            out.insert(prefix.to_owned(), other.clone());
        }
    }
}

/// A sweep's summary: its name, axes, seeds, status, counts of its experiments' statuses,
/// tags and note.
async fn sweep_summary(tx: &mut Tx, row: &SweepRow) -> ViewResult<Value> {
    let experiments = studies::sweep_experiments(tx, row.id).await?;
    let statuses: Vec<&str> = experiments.iter().map(|(_, _, _, _, s)| s.as_str()).collect();
    let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
    for status in &statuses {
        *counts.entry(status).or_default() += 1;
    }
    let (tags, note) = q::labels(tx, Labelled::Sweep, row.id).await?.unwrap_or_default();
    let request: Value = serde_json::from_str(&row.request).map_err(internal)?;
    let axes: Value = serde_json::from_str(&row.axes).map_err(internal)?;
    Ok(json!({
        "id": row.id.to_string(), "name": row.name, "created_at": row.created_at,
        "status": if statuses.is_empty() { "succeeded" } else { group_status(&statuses) },
        "axes": axes, "seeds": request["seeds"], "points": row.points,
        "experiments_total": experiments.len(), "counts": counts, "tags": tags, "note": note,
        "request": request,
    }))
}
