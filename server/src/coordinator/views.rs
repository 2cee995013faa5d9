//! What the HTTP side reads: experiments, their jobs and evaluations, comparisons with their
//! Tables II and III, workers, events, counts and demonstration sets, each read in one
//! transaction. The REST API
//! and the pages both show these views, so neither opens a transaction or writes a query.

use std::collections::BTreeMap;

use abs_core::Task;
use abs_core::evaluation::{AgentSummary, CaseResult, ErrorSteps};
use abs_core::experiment::{self, Checkpoint, IterationRecord, ResolvedConfig};
use abs_core::protocol::{self, Baseline, Row};
use anyhow::anyhow;
use serde::Deserialize;
use serde_json::{Value, json};

use super::store::q::Labelled;
use super::store::{self, DemonstrationRow, Tx, now_ms, q, studies};
use super::{Engine, Event, Refusal, events_of_row};

type ViewResult<T> = Result<T, Refusal>;

fn internal(error: impl std::fmt::Display) -> Refusal {
    Refusal::Internal(anyhow!("{error}"))
}

/// Per task and role, the final evaluations' case results of a comparison (runs of a role
/// pooled over seeds; the demonstrator's under "demonstrator").
pub type ComparisonResults = BTreeMap<(Task, String), Vec<CaseResult>>;

/// A group's status from its members'.
pub(super) fn group_status(statuses: &[&str]) -> &'static str {
    if statuses.contains(&"failed") {
        "failed"
    } else if statuses.iter().all(|s| *s == "succeeded") {
        "succeeded"
    } else if statuses.contains(&"running") {
        "running"
    } else if statuses.iter().all(|s| *s == "cancelled" || *s == "succeeded") {
        "cancelled"
    } else {
        "pending"
    }
}

/// The largest integer every JSON client reads exactly (JavaScript's
/// `Number.MAX_SAFE_INTEGER`, 2⁵³ − 1).
const MAX_SAFE_INTEGER: u64 = (1 << 53) - 1;

/// A seed as responses show it: a number up to 2⁵³ − 1, a decimal string above (test-case
/// seeds, in the upper half of the seed space, are always strings).
pub fn seed_json(seed: u64) -> Value {
    if seed <= MAX_SAFE_INTEGER { json!(seed) } else { json!(seed.to_string()) }
}

/// Every `seed` in `value`, at any depth, above 2⁵³ − 1 made a string.
pub fn strings_for_big_seeds(value: &mut Value) {
    match value {
        Value::Object(map) => {
            for (key, entry) in map.iter_mut() {
                match entry.as_u64() {
                    Some(seed) if key == "seed" => *entry = seed_json(seed),
                    _ => strings_for_big_seeds(entry),
                }
            }
        }
        Value::Array(items) => items.iter_mut().for_each(strings_for_big_seeds),
        _ => {}
    }
}

/// An evaluation's stored results, or what is wrong with them: a row that does not read (one
/// stored by an older version that did not check what workers sent, say) is named and left
/// out, never an error that takes the whole view down.
pub fn case_results(row: &store::EvaluationRow) -> Result<Option<Vec<CaseResult>>, String> {
    if let Some(problem) = &row.problem {
        return Err(format!("evaluation {}: {problem}", row.id));
    }
    let results: Option<Vec<CaseResult>> =
        row.results.as_deref().map(serde_json::from_str).transpose().map_err(|error| {
            format!(
                "evaluation {}: its stored results do not read ({error}); they are left out",
                row.id
            )
        })?;
    // Every figure from the stored flights, by today's definition (errors over the in-view
    // steps), whatever the version that stored them computed.
    Ok(results
        .map(|results| results.into_iter().map(|r| CaseResult::of(r.case, r.trajectory)).collect()))
}

/// An agent's summary as the API shows it: errors over the in-view steps (`null` with none),
/// the lost steps beside them.
pub fn summary_value(summary: &AgentSummary) -> Value {
    json!({
        "distance_error": summary.distance_error, "radius_error": summary.radius_error,
        "in_view_rate": summary.in_view_rate, "lost_steps": summary.lost_steps,
        "steps": summary.steps, "errors": summary.errors,
    })
}

/// An evaluation as the API shows it; `trajectories` adds every case's flight. Results that do
/// not read are left out and named under `problem`.
pub fn evaluation_value(row: &store::EvaluationRow, trajectories: bool) -> ViewResult<Value> {
    let mut value = json!({
        "id": row.id.to_string(), "status": row.status, "agent": row.agent, "task": row.task,
        "experiment": row.experiment_id.map(|e| e.to_string()),
        "comparison": row.comparison_id.map(|c| c.to_string()), "purpose": row.purpose,
        "cases": serde_json::from_str::<Value>(&row.cases).unwrap_or(Value::Null),
    });
    let results = match case_results(row) {
        Ok(results) => results,
        Err(problem) => {
            value["problem"] = json!(problem);
            None
        }
    };
    if let Some(results) = results {
        let summary = abs_core::evaluation::summarise(&results, ErrorSteps::InView);
        value["summary"] = summary_value(&summary);
        value["results"] = results
            .iter()
            .map(|r| {
                let mut case = json!({
                    "case": r.case, "distance_error": r.distance_error, "radius_error": r.radius_error,
                    "in_view_rate": r.in_view_rate, "lost_steps": r.lost_steps, "steps": r.steps,
                });
                if trajectories {
                    case["trajectory"] = json!(r.trajectory);
                }
                case
            })
            .collect::<Vec<_>>()
            .into();
    }
    strings_for_big_seeds(&mut value);
    Ok(value)
}

/// Workers heard from within this long are listed as online.
const WORKERS_SEEN_MS: i64 = 120_000;

/// A worker claims or heartbeats at least every 5 s while it runs (its presence is written at
/// most that often): one not heard from within three of those is taken to be gone.
const WORKER_ALIVE_MS: i64 = 15_000;

pub(super) async fn experiment_value(
    tx: &mut Tx,
    row: &store::ExperimentRow,
    full: bool,
) -> ViewResult<Value> {
    let config: Value = serde_json::from_str(&row.config).map_err(internal)?;
    let (tags, note) = q::labels(tx, Labelled::Experiment, row.id).await?.unwrap_or_default();
    let planned = config["irl_iterations"].as_u64().unwrap_or(0);
    let (done, t, spent) = q::iteration_count(tx, row.id).await?;
    // ETA: the iterations still planned at the mean pace so far (the loop may stop earlier,
    // once t ≤ ε).
    let remaining = (planned as i64 + 1 - done).max(0);
    let trained = done - 1;
    let eta = (trained > 0 && matches!(row.status.as_str(), "pending" | "running"))
        .then(|| spent / trained as f64 * remaining as f64);
    let linked = q::experiment_demonstration_episodes(tx, row.id).await?;
    let demonstrations: Vec<i64> = linked.iter().map(|(id, _)| *id).collect();
    // With a `demonstration_episodes` budget: the episodes of each set the experiment learns
    // from, as recorded at launch.
    let mut subsets = serde_json::Map::new();
    for (id, episodes) in &linked {
        if let Some(episodes) = episodes {
            subsets.insert(id.to_string(), serde_json::from_str(episodes).map_err(internal)?);
        }
    }
    let mut value = json!({
        "id": row.id.to_string(), "name": row.name, "method": row.method, "task": row.task,
        // Stored as the signed 64 bits of the seed.
        "seed": seed_json(row.seed as u64), "status": row.status, "reason": row.reason,
        "comparison": row.comparison_id.map(|c| c.to_string()), "role": row.role,
        "demonstrations": demonstrations.iter().map(i64::to_string).collect::<Vec<_>>(),
        "demonstration_episodes": if subsets.is_empty() { Value::Null } else { Value::Object(subsets) },
        "progress": {"iteration": (done - 1).max(0), "iterations": if row.method == "bc" { 0 } else { planned }, "t": t, "eta_seconds": eta},
        "created_at": row.created_at, "updated_at": row.updated_at,
        "kernel": row.kernel, "tags": tags, "note": note,
        "convergence": convergence_json(row),
    });
    let backend = row.backend.as_deref().unwrap_or("native");
    value["backend"] = json!(backend);
    value["device"] = json!(row.device);
    let wanted =
        q::Wanted { backend, device: row.device.as_deref(), kernel: row.kernel.as_deref() };
    let asks = wanted.kernel.is_some() || backend != "native";
    if asks
        && matches!(row.status.as_str(), "pending" | "running")
        && q::waits_for_worker(tx, row.id, wanted, now_ms() - WORKER_ALIVE_MS).await?
    {
        let mut needs = Vec::new();
        if backend != "native" {
            needs.push(format!("the {backend} backend"));
        }
        if let Some(device) = &row.device {
            needs.push(format!("device {device}"));
        }
        if let Some(kernel) = &row.kernel {
            needs.push(format!("the {kernel} kernel"));
        }
        value["waiting"] = json!(format!(
            "a training job waits for a worker with {}: this experiment trains only there (its \
             iterations all run on the kernel its first one ran on), and no such worker has \
             been heard from in the last {} s",
            needs.join(", "),
            WORKER_ALIVE_MS / 1000
        ));
    }
    let policy = q::policy(tx, row.id).await?;
    value["policy"] = match &policy {
        Some((iteration, bytes)) => {
            // An ensemble (`selection = "ensemble"`) names the iterations it sums.
            let members = abs_core::policy::provenance_of(bytes)
                .map_or(Value::Null, |provenance| provenance["members"].clone());
            json!({"iteration": iteration, "members": members,
                   "url": format!("/api/v1/experiments/{}/policy", row.id)})
        }
        None => Value::Null,
    };
    let evaluations = q::evaluations_of(tx, Some(row.id), None).await?;
    let final_evaluation = evaluations.iter().find(|e| e.purpose == "final");
    value["evaluation"] = match final_evaluation {
        Some(e) => evaluation_value(e, full)?,
        None => Value::Null,
    };
    if full {
        value["config"] = config;
        value["history"] =
            serde_json::from_str(&studies::history(tx, row.id).await?).map_err(internal)?;
        value["expert"] = serde_json::from_str(&row.expert).map_err(internal)?;
        value["selected"] = json!(row.selected);
        value["mixture"] = row
            .mixture
            .as_deref()
            .map_or(Ok(Value::Null), serde_json::from_str)
            .map_err(internal)?;
        let iterations = q::iterations(tx, row.id).await?;
        // Each learned iteration's convergence figures, where the stored config reads.
        let task: Option<Task> = row.task.parse().ok();
        let resolved: Option<ResolvedConfig> = serde_json::from_value(value["config"].clone()).ok();
        let expert: Vec<f64> = serde_json::from_value(value["expert"].clone()).unwrap_or_default();
        value["iterations"] = iterations
            .iter()
            .map(|it| -> ViewResult<Value> {
                // w and μ read once, for the view and for the figures.
                let w: Value = serde_json::from_str(&it.w).map_err(internal)?;
                let mu: Value = serde_json::from_str(&it.mu).map_err(internal)?;
                let figures = match (task, &resolved) {
                    (Some(task), Some(config)) if it.index > 0 => {
                        let record = IterationRecord {
                            index: it.index as usize,
                            t: it.t,
                            w: Vec::deserialize(&w).map_err(internal)?,
                            mu: Vec::deserialize(&mu).map_err(internal)?,
                            mu_std: Vec::new(),
                            mu_by_kind: Vec::new(),
                            dqn: Default::default(),
                            seconds: it.seconds,
                            rollouts: it.rollouts as usize,
                            compute: Default::default(),
                        };
                        Some(experiment::iteration_convergence(task, config, &expert, &record))
                    }
                    _ => None,
                };
                Ok(json!({
                    "in_view": figures.map(|f| f.in_view),
                    "distance": figures.map(|f| f.distance),
                    "lost_reward": figures.map(|f| f.lost_reward),
                    "index": it.index, "t": it.t,
                    "w": w,
                    "mu": mu,
                    "mu_std": serde_json::from_str::<Value>(&it.mu_std).map_err(internal)?,
                    "mu_by_kind": serde_json::from_str::<Value>(&it.mu_by_kind).map_err(internal)?,
                    "dqn": serde_json::from_str::<Value>(&it.dqn).map_err(internal)?,
                    "seconds": it.seconds,
                    "rollouts": (it.rollouts > 0).then_some(it.rollouts),
                    "backend": (!it.backend.is_empty()).then_some(&it.backend),
                    "kernel": (!it.kernel.is_empty()).then_some(&it.kernel),
                }))
            })
            .collect::<ViewResult<Vec<Value>>>()?
            .into();
        value["evaluations"] = evaluations
            .iter()
            .filter(|e| e.purpose == "request")
            .map(|e| evaluation_value(e, false))
            .collect::<ViewResult<Vec<Value>>>()?
            .into();
    }
    Ok(value)
}

/// The convergence figures an experiment's checkpoint keeps (null before its first iteration,
/// for bc, and for a checkpoint stored before the figures existed).
pub(super) fn convergence_json(row: &store::ExperimentRow) -> Value {
    row.checkpoint
        .as_deref()
        .and_then(|checkpoint| serde_json::from_str::<Checkpoint>(checkpoint).ok())
        .and_then(|checkpoint| checkpoint.convergence)
        .map_or(Value::Null, |summary| summary.to_json())
}

/// Every seed's results of a role in one list, and the demonstrator's under "demonstrator".
fn pooled(
    by_seed: BTreeMap<u64, ComparisonResults>,
    demonstrator: BTreeMap<Task, Vec<CaseResult>>,
) -> ComparisonResults {
    let mut results: ComparisonResults = BTreeMap::new();
    for (key, cases) in by_seed.into_values().flatten() {
        results.entry(key).or_default().extend(cases);
    }
    for (task, cases) in demonstrator {
        results.insert((task, "demonstrator".into()), cases);
    }
    results
}

/// Tables II and III from a comparison's results.
fn tables(results: &ComparisonResults) -> (Vec<Row>, Vec<Row>) {
    let mut table2 = Vec::new();
    let mut table3 = Vec::new();
    for task in Task::ALL {
        let Some(demo) = results.get(&(task, "demonstrator".to_owned())) else { continue };
        let baseline = Baseline::of(demo, ErrorSteps::InView);
        let table = if task == Task::Combined { &mut table3 } else { &mut table2 };
        table.push(protocol::row(task, "demonstrator", None, None, demo, &baseline));
        for ((row_task, role), cases) in results {
            if *row_task != task || role == "demonstrator" {
                continue;
            }
            let (agent, fusion) = match role.as_str() {
                "abs-mean" => ("abs", Some("mean")),
                "abs-block" => ("abs", Some("block")),
                "bc" => ("bc", None),
                _ => ("irl", None),
            };
            table.push(protocol::row(task, agent, fusion, Some(role.clone()), cases, &baseline));
        }
    }
    (table2, table3)
}

/// Comparisons (id, name, creation time) with their status and experiments' ids.
async fn comparison_summaries(
    tx: &mut Tx,
    groups: &[(i64, String, i64)],
) -> ViewResult<Vec<Value>> {
    let mut items = Vec::new();
    for (id, name, created_at) in groups {
        let members = q::experiments(tx, 0, 10_000, Some(*id)).await?;
        let statuses: Vec<&str> = members.iter().map(|m| m.status.as_str()).collect();
        let (tags, note) = q::labels(tx, Labelled::Comparison, *id).await?.unwrap_or_default();
        items.push(json!({"id": id.to_string(), "name": name, "created_at": created_at,
                          "status": group_status(&statuses), "tags": tags, "note": note,
                          "experiments": members.iter().map(|m| m.id.to_string()).collect::<Vec<_>>()}));
    }
    Ok(items)
}

pub(super) fn demonstration_json(row: &DemonstrationRow) -> Value {
    json!({
        "id": row.id, "name": row.name, "task": row.task, "source": row.source,
        "sha256": row.sha256, "episodes": row.episodes, "steps": row.steps,
        "statistics": row.statistics, "created_at": row.created_at,
    })
}

impl Engine {
    /// Write transactions this coordinator has begun.
    pub fn write_transactions(&self) -> u64 {
        self.store.write_transactions()
    }

    /// Whether the database answers.
    pub async fn ping(&self) -> bool {
        self.store.ping().await
    }

    /// An experiment as the API shows it; `full` adds iterations and evaluations.
    pub async fn experiment_view(&self, id: i64, full: bool) -> ViewResult<Value> {
        let mut tx = self.store.read().await?;
        let row = q::experiment(&mut tx, id)
            .await?
            .ok_or_else(|| Refusal::NotFound(format!("no experiment {id}")))?;
        let value = experiment_value(&mut tx, &row, full).await?;
        tx.commit().await?;
        Ok(value)
    }

    /// A page of experiment summaries after id `after` (of one comparison, or all), and the
    /// last id on it.
    pub async fn experiments_view(
        &self,
        after: i64,
        size: i64,
        comparison: Option<i64>,
        tag: Option<&str>,
    ) -> ViewResult<(Vec<Value>, Option<i64>)> {
        let mut tx = self.store.read().await?;
        let rows = match tag {
            Some(tag) => q::experiments_tagged(&mut tx, after, size, tag, comparison).await?,
            None => q::experiments(&mut tx, after, size, comparison).await?,
        };
        let mut items = Vec::with_capacity(rows.len());
        for row in &rows {
            items.push(experiment_value(&mut tx, row, false).await?);
        }
        tx.commit().await?;
        Ok((items, rows.last().map(|r| r.id)))
    }

    /// The newest `limit` experiment summaries older than id `before`, newest first.
    pub async fn latest_experiments(
        &self,
        before: i64,
        limit: i64,
        tag: Option<&str>,
    ) -> ViewResult<Vec<Value>> {
        let mut tx = self.store.read().await?;
        let rows = q::latest_experiments(&mut tx, before, limit, tag).await?;
        let mut items = Vec::with_capacity(rows.len());
        for row in &rows {
            items.push(experiment_value(&mut tx, row, false).await?);
        }
        tx.commit().await?;
        Ok(items)
    }

    /// The newest comparisons with their status, newest first.
    pub async fn latest_comparisons(
        &self,
        limit: i64,
        tag: Option<&str>,
    ) -> ViewResult<Vec<Value>> {
        let mut tx = self.store.read().await?;
        let groups = q::latest_comparisons(&mut tx, limit, tag).await?;
        let items = comparison_summaries(&mut tx, &groups).await?;
        tx.commit().await?;
        Ok(items)
    }

    /// A page of comparison summaries after id `after` (oldest first), and the last id on it.
    pub async fn comparisons_view(
        &self,
        after: i64,
        size: i64,
        tag: Option<&str>,
    ) -> ViewResult<(Vec<Value>, Option<i64>)> {
        let mut tx = self.store.read().await?;
        let groups = match tag {
            Some(tag) => q::comparisons_tagged(&mut tx, after, size, tag).await?,
            None => q::comparisons(&mut tx, after, size).await?,
        };
        let items = comparison_summaries(&mut tx, &groups).await?;
        tx.commit().await?;
        Ok((items, groups.last().map(|g| g.0)))
    }

    /// The selected policy's name and bytes.
    pub async fn policy_view(&self, id: i64) -> ViewResult<(String, Vec<u8>)> {
        let mut tx = self.store.read().await?;
        let row = q::experiment(&mut tx, id)
            .await?
            .ok_or_else(|| Refusal::NotFound(format!("no experiment {id}")))?;
        let (_, data) = q::policy(&mut tx, id).await?.ok_or_else(|| {
            Refusal::Conflict(format!("experiment {id} has no policy yet (status {})", row.status))
        })?;
        tx.commit().await?;
        Ok((row.name, data))
    }

    /// An experiment's jobs with their attempts.
    pub async fn jobs_view(&self, id: i64) -> ViewResult<Value> {
        let mut tx = self.store.read().await?;
        q::experiment(&mut tx, id)
            .await?
            .ok_or_else(|| Refusal::NotFound(format!("no experiment {id}")))?;
        let jobs = q::experiment_jobs(&mut tx, id).await?;
        let mut items = Vec::new();
        for job in &jobs {
            let attempts = q::job_attempts(&mut tx, job.id).await?;
            items.push(json!({
                "id": job.id.to_string(), "kind": job.kind, "iteration": job.iteration,
                "candidate": job.candidate, "state": job.state, "attempts": attempts,
                "failures": job.failures, "worker": job.worker_id, "error": job.error,
                "lease_expires_at": job.lease_expires_at,
            }));
        }
        tx.commit().await?;
        Ok(json!({"items": items}))
    }

    /// A comparison's results pooled over its seeds, for its tables and charts.
    pub async fn comparison_results(&self, id: i64) -> ViewResult<ComparisonResults> {
        let (by_seed, demonstrator, _) = self.comparison_results_by_seed(id).await?;
        Ok(pooled(by_seed, demonstrator))
    }

    /// A comparison's results: each seed's runs by (task, role), and the demonstrator's on the
    /// cases every seed shares, by task.
    async fn comparison_results_by_seed(
        &self,
        id: i64,
    ) -> ViewResult<(BTreeMap<u64, ComparisonResults>, BTreeMap<Task, Vec<CaseResult>>, Vec<String>)>
    {
        let mut problems = Vec::new();
        let mut tx = self.store.read().await?;
        q::comparison(&mut tx, id)
            .await?
            .ok_or_else(|| Refusal::NotFound(format!("no comparison {id}")))?;
        let rows = q::experiments(&mut tx, 0, 10_000, Some(id)).await?;
        let mut by_seed: BTreeMap<u64, ComparisonResults> = BTreeMap::new();
        for row in &rows {
            let task: Task = row.task.parse().map_err(|_| internal("stored task"))?;
            let seeds = by_seed.entry(row.seed as u64).or_default();
            for evaluation in q::evaluations_of(&mut tx, Some(row.id), None).await? {
                if evaluation.purpose != "final" {
                    continue;
                }
                match case_results(&evaluation) {
                    Ok(Some(cases)) => {
                        let key = (task, row.role.clone().unwrap_or_else(|| row.method.clone()));
                        seeds.entry(key).or_default().extend(cases);
                    }
                    Ok(None) => {}
                    Err(problem) => problems.push(problem),
                }
            }
        }
        let mut demonstrator: BTreeMap<Task, Vec<CaseResult>> = BTreeMap::new();
        for evaluation in q::evaluations_of(&mut tx, None, Some(id)).await? {
            if evaluation.agent != "demonstrator" {
                continue;
            }
            match case_results(&evaluation) {
                Ok(Some(cases)) => {
                    let task: Task =
                        evaluation.task.parse().map_err(|_| internal("stored task"))?;
                    demonstrator.entry(task).or_default().extend(cases);
                }
                Ok(None) => {}
                Err(problem) => problems.push(problem),
            }
        }
        tx.commit().await?;
        Ok((by_seed, demonstrator, problems))
    }

    /// A comparison with its Tables II and III.
    pub async fn comparison_view(&self, id: i64) -> ViewResult<Value> {
        let mut tx = self.store.read().await?;
        let (name, _, created_at) = q::comparison(&mut tx, id)
            .await?
            .ok_or_else(|| Refusal::NotFound(format!("no comparison {id}")))?;
        let rows = q::experiments(&mut tx, 0, 10_000, Some(id)).await?;
        let mut experiments = Vec::new();
        for row in &rows {
            experiments.push(experiment_value(&mut tx, row, false).await?);
        }
        let (tags, note) = q::labels(&mut tx, Labelled::Comparison, id).await?.unwrap_or_default();
        tx.commit().await?;
        let (mut by_seed, demonstrator, problems) = self.comparison_results_by_seed(id).await?;
        // Each seed's rows (against the demonstrator on the same cases), then the table across
        // them (mean ± sd of the per-seed means, and per seed the ratios to the demonstrator
        // and the in-view rate), as `abs reproduce --seeds` reports it.
        let per_seed: Vec<(u64, Vec<Row>)> = by_seed
            .iter_mut()
            .map(|(seed, results)| {
                for (task, cases) in &demonstrator {
                    results.insert((*task, "demonstrator".into()), cases.clone());
                }
                let (table2, table3) = tables(results);
                results.retain(|(_, role), _| role != "demonstrator");
                (*seed, table2.into_iter().chain(table3).collect())
            })
            .collect();
        let (table2, table3) = tables(&pooled(by_seed, demonstrator));
        let mut across = json!(protocol::across_seeds(&per_seed));
        strings_for_big_seeds(&mut across);
        let statuses: Vec<&str> = rows.iter().map(|r| r.status.as_str()).collect();
        let status = group_status(&statuses);
        Ok(json!({
            "id": id.to_string(), "name": name, "status": status, "created_at": created_at,
            "tags": tags, "note": note, "experiments": experiments, "table2": table2, "table3": table3, "alpha": protocol::ALPHA,
            "across_seeds": across, "problems": problems,
        }))
    }

    /// Workers heard from in the last two minutes.
    pub async fn workers_view(&self) -> ViewResult<Value> {
        let mut tx = self.store.read().await?;
        let rows = q::workers(&mut tx, now_ms() - WORKERS_SEEN_MS).await?;
        tx.commit().await?;
        Ok(json!({"items": rows}))
    }

    /// Stored events after id `after`, of one experiment (which must exist) or of all (at most
    /// `limit`).
    pub async fn stored_events(
        &self,
        experiment: Option<i64>,
        after: i64,
        limit: i64,
    ) -> ViewResult<Vec<Event>> {
        let mut tx = self.store.read().await?;
        if let Some(id) = experiment {
            q::experiment(&mut tx, id)
                .await?
                .ok_or_else(|| Refusal::NotFound(format!("no experiment {id}")))?;
        }
        let rows = q::events(&mut tx, experiment, after, limit).await?;
        tx.commit().await?;
        Ok(rows.into_iter().map(events_of_row).collect())
    }

    /// Stored events of every transaction from `floor` on, at most `limit` (Postgres: what a
    /// client of the global stream whose cursor says `floor` may have missed).
    pub async fn stored_events_from(&self, floor: i64, limit: i64) -> ViewResult<Vec<Event>> {
        let mut tx = self.store.read().await?;
        let rows = q::events_from_transaction(&mut tx, floor, limit).await?;
        tx.commit().await?;
        Ok(rows.into_iter().map(events_of_row).collect())
    }

    /// The transaction below which every event is settled and published here (Postgres, once
    /// the listener has caught up; a global stream's cursor carries it).
    pub fn settled_floor(&self) -> Option<i64> {
        self.fanout.settled().map(|(transaction, _)| transaction)
    }

    /// Experiments by status and the jobs queued and leased, and workers heard from in the
    /// last 30 s (from indexes: the cost does not grow with the history).
    pub async fn counts_view(&self) -> ViewResult<(Vec<(String, String, i64)>, usize)> {
        let mut tx = self.store.read().await?;
        let (counts, online) = q::counts(&mut tx, now_ms() - 30_000).await?;
        tx.commit().await?;
        Ok((counts, usize::try_from(online).unwrap_or(0)))
    }

    /// A page of demonstration sets after id `after`, and the last id on it.
    pub async fn demonstrations_view(
        &self,
        after: i64,
        size: i64,
    ) -> ViewResult<(Vec<Value>, Option<i64>)> {
        let rows = self.store.list_demonstrations(after, size).await?;
        let last = rows.last().and_then(|r| r.id.parse().ok());
        Ok((rows.iter().map(demonstration_json).collect(), last))
    }

    /// One demonstration set's metadata.
    pub async fn demonstration_view(&self, id: i64) -> ViewResult<Value> {
        let row = self
            .store
            .demonstration(id)
            .await?
            .ok_or_else(|| Refusal::NotFound(format!("no demonstration set {id}")))?;
        Ok(demonstration_json(&row))
    }

    /// One demonstration set's data (the canonical JSON document).
    pub async fn demonstration_data(&self, id: i64) -> ViewResult<Vec<u8>> {
        self.store
            .demonstration_data(id)
            .await?
            .ok_or_else(|| Refusal::NotFound(format!("no demonstration set {id}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_beyond_what_a_javascript_number_holds_become_strings_at_any_depth() {
        let limit = (1u64 << 53) - 1;
        let mut value = json!({
            "seed": limit, "cases": [{"seed": limit + 1}, {"seed": 3}],
            "nested": {"results": [{"case": {"seed": u64::MAX}}]}, "other": u64::MAX,
        });
        strings_for_big_seeds(&mut value);
        assert_eq!(value["seed"], json!(limit));
        assert_eq!(value["cases"][0]["seed"], json!((limit + 1).to_string()));
        assert_eq!(value["cases"][1]["seed"], json!(3));
        assert_eq!(value["nested"]["results"][0]["case"]["seed"], json!(u64::MAX.to_string()));
        assert_eq!(value["other"], json!(u64::MAX), "only seeds");
    }

    /// Results stored by a version that measured every step (no `lost_steps`, errors blown up
    /// by a lost step) read with today's figures: errors over the in-view steps, the lost step
    /// counted.
    #[test]
    fn stored_results_of_an_older_definition_are_shown_by_todays() {
        use abs_core::evaluation::{TestCase, TrajectoryPoint};
        let point = |ugv_x: f64, in_view: bool| TrajectoryPoint {
            cx: 320.0,
            cy: 240.0,
            ugv_x,
            ugv_y: 240.0,
            ra_i: 80.0,
            ra_a: 80.0,
            in_view,
        };
        let trajectory = vec![point(330.0, true), point(350.0, true), point(3.0e9, false)];
        let case = TestCase { seed: 7, sequence: None };
        let old = json!([{
            "case": case,
            "distance_error": {"mean": 1.0e9, "std": 1.7e9},
            "radius_error": {"mean": 0.0, "std": 0.0},
            "in_view_rate": 2.0 / 3.0,
            "steps": 3,
            "trajectory": trajectory,
        }]);
        let row = store::EvaluationRow {
            id: 1,
            experiment_id: Some(1),
            comparison_id: None,
            task: "fixed-altitude".into(),
            agent: "policy".into(),
            purpose: "final".into(),
            cases: json!([case]).to_string(),
            status: "succeeded".into(),
            results: Some(old.to_string()),
            job_id: None,
            problem: None,
        };
        let results = case_results(&row).unwrap().unwrap();
        assert_eq!(results[0].lost_steps, 1);
        assert_eq!(results[0].errors, ErrorSteps::InView);
        let distance = results[0].distance_error.unwrap();
        assert!((distance.mean - 20.0).abs() < 1e-9, "{distance:?}");
        let shown = evaluation_value(&row, false).unwrap();
        assert_eq!(shown["summary"]["lost_steps"], 1);
        assert_eq!(shown["summary"]["steps"], 3);
        assert_eq!(shown["summary"]["distance_error"]["mean"], 20.0);
        assert_eq!(shown["results"][0]["lost_steps"], 1);
    }
}
