//! The experiment state machine: launching experiments and comparisons, moving an experiment
//! on from wherever the store says it stands (`advance`), recording iterations, cancel,
//! requested evaluations and recovery after a restart. Every transition here runs inside a
//! transaction that holds the experiment's row lock, so transitions of one experiment never
//! interleave, whichever replica makes them.

use std::collections::{HashMap, HashSet};
use std::time::Duration;

use abs_core::Task;
use abs_core::demonstration::{self, DemonstrationSet, Format, ReadOptions};
use abs_core::evaluation::TestCase;
use abs_core::experiment::{self, Apprenticeship, Checkpoint, Compute, IterationRecord, Method};
use abs_core::features::FeatureMap;
use abs_proto::convert;
use abs_proto::v1;
use anyhow::{Result, anyhow};
use prost::Message;
use serde_json::json;

use super::events::Pending;
use super::labels::check_labels;
use super::store::{
    self, ExperimentRow, IterationRow, JobRow, NewExperiment, Tx, now_ms, q, studies,
};
use super::{Engine, JobSpec, Launch, Refusal, SweepPoint, json_list};

/// A training result taken by the completion that is advancing the experiment, not stored on
/// its job: the job, the attempt that produced it, and the result.
pub(super) struct Fresh {
    pub job: i64,
    pub result: convert::IterationResult,
}

fn parse_sets(blobs: &[Vec<u8>]) -> Result<Vec<DemonstrationSet>> {
    blobs
        .iter()
        .map(|bytes| {
            demonstration::read(Format::Json, bytes, &ReadOptions::default())
                .map_err(|e| anyhow!("stored demonstration set does not parse: {e}"))
        })
        .collect()
}

fn record_of(row: &IterationRow) -> Result<IterationRecord> {
    Ok(IterationRecord {
        index: row.index as usize,
        t: row.t,
        w: serde_json::from_str(&row.w)?,
        mu: serde_json::from_str(&row.mu)?,
        mu_std: serde_json::from_str(&row.mu_std)?,
        mu_by_kind: serde_json::from_str(&row.mu_by_kind)?,
        dqn: serde_json::from_str(&row.dqn)?,
        seconds: row.seconds,
        rollouts: row.rollouts.max(0) as usize,
        compute: Compute { backend: row.backend.clone(), kernel: row.kernel.clone() },
    })
}

/// Most times an experiment may be resumed or extended (each is an entry of its `history`).
pub const MAX_HISTORY: usize = 64;

/// Most demonstration sets one launch may name.
pub const MAX_LAUNCH_SETS: usize = 32;

/// A launch's list of sets: 1 to [`MAX_LAUNCH_SETS`] ids, none twice.
pub fn check_set_list(ids: &[i64], field: &str) -> Result<(), Refusal> {
    if ids.len() > MAX_LAUNCH_SETS {
        return Err(Refusal::Unprocessable(format!(
            "{field}: at most {MAX_LAUNCH_SETS} sets, got {}",
            ids.len()
        )));
    }
    for (index, id) in ids.iter().enumerate() {
        if let Some(first) = ids[..index].iter().position(|other| other == id) {
            return Err(Refusal::Unprocessable(format!(
                "{field}[{index}]: set {id} is listed twice (also at {first})"
            )));
        }
    }
    Ok(())
}

/// What a launch aims at: μ_E, and its sets (by id) each with the episodes of it the
/// experiment learns from (a JSON list of indices; `None`: all of them).
#[derive(Debug, Clone)]
struct Target {
    expert: Vec<f64>,
    sets: Vec<(i64, Option<String>)>,
}

/// A launch checked and prepared: its resolved settings and its target.
type Prepared = (experiment::ResolvedConfig, Target);

/// A launch's settings resolved for its task and checked on their own (no set read).
fn resolved(launch: &Launch) -> Result<experiment::ResolvedConfig, Refusal> {
    launch.check("demonstrations")?;
    let config = launch.config.resolve(launch.task);
    if config.irl_iterations == 0 && launch.method != Method::Bc {
        return Err(Refusal::Unprocessable("config.irl_iterations must be at least 1".into()));
    }
    if config.dqn_episodes == 0 && launch.method != Method::Bc {
        return Err(Refusal::Unprocessable("config.dqn_episodes must be at least 1".into()));
    }
    if config.first_dqn_episodes == Some(0) && launch.method != Method::Bc {
        return Err(Refusal::Unprocessable("config.first_dqn_episodes must be at least 1".into()));
    }
    Ok(config)
}

impl Engine {
    /// Check that the sets `ids` exist and, read, would take at most the memory a request may
    /// use (from their stored sizes, before any is read).
    pub(super) async fn check_sets(&self, ids: &[i64]) -> Result<(), Refusal> {
        let mut memory = 0usize;
        for id in ids {
            let row = self
                .store
                .demonstration(*id)
                .await?
                .ok_or_else(|| Refusal::NotFound(format!("no demonstration set {id}")))?;
            let task: Task = row.task.parse().map_err(|_| anyhow!("stored task {}", row.task))?;
            let steps = usize::try_from(row.steps).unwrap_or(usize::MAX);
            let episodes = usize::try_from(row.episodes).unwrap_or(usize::MAX);
            memory = memory.saturating_add(demonstration::set_bytes(task, steps, episodes));
        }
        let most = self.settings.request_memory;
        if memory > most {
            return Err(Refusal::Unprocessable(format!(
                "demonstrations: the sets named take about {memory} bytes of memory to read, more \
                 than the {most} a request may use (--max-request-memory)"
            )));
        }
        Ok(())
    }

    async fn load_sets(&self, ids: &[i64]) -> Result<Vec<DemonstrationSet>, Refusal> {
        self.check_sets(ids).await?;
        let mut tx = self.store.read().await?;
        let mut blobs = Vec::new();
        for id in ids {
            match q::demonstration_data(&mut tx, *id).await? {
                Some(bytes) => blobs.push(bytes),
                None => return Err(Refusal::NotFound(format!("no demonstration set {id}"))),
            }
        }
        tx.commit().await?;
        Ok(parse_sets(&blobs)?)
    }

    /// Check a launch and compute what it aims at, off the async runtime (μ_E of large sets
    /// takes a while), before any transaction begins.
    async fn prepare(&self, launch: &Launch) -> Result<Prepared, Refusal> {
        let config = resolved(launch)?;
        let target = self.target(launch, &config).await?;
        Ok((config, target))
    }

    /// The μ_E `launch` aims at under `config`, from its sets, and the episodes of each set it
    /// learns from. The sets are taken in the order of their ids (the order every later reader
    /// of the experiment's sets sees), so a `demonstration_episodes` budget chooses the same
    /// episodes at launch and in a worker's behavioural cloning.
    async fn target(
        &self,
        launch: &Launch,
        config: &experiment::ResolvedConfig,
    ) -> Result<Target, Refusal> {
        let mut ids = launch.demonstrations.clone();
        ids.sort_unstable();
        let sets = self.load_sets(&ids).await?;
        let (method, task, config, seed) =
            (launch.method, launch.task, config.clone(), launch.seed);
        tokio::task::spawn_blocking(move || {
            let references: Vec<&DemonstrationSet> = sets.iter().collect();
            let expert = experiment::prepare(method, task, &references, &config, seed)
                .map_err(|e| Refusal::Unprocessable(e.to_string()))?;
            let chosen = experiment::chosen_episodes(&references, &config, seed)
                .map_err(|e| Refusal::Unprocessable(e.to_string()))?;
            let sets = ids
                .into_iter()
                .zip(chosen)
                .map(|(id, chosen)| (id, chosen.map(|indices| json!(indices).to_string())))
                .collect();
            Ok(Target { expert, sets })
        })
        .await
        .map_err(|e| Refusal::Internal(anyhow!("preparing the launch: {e}")))?
    }

    /// Launch one experiment (in its own transaction).
    pub async fn launch(&self, launch: Launch) -> Result<i64, Refusal> {
        let prepared = self.prepare(&launch).await?;
        let mut tx = self.store.write().await?;
        let mut pending = Pending::default();
        let id = self.launch_in(&mut tx, &mut pending, &launch, prepared, None).await?;
        self.commit(tx, pending).await?;
        Ok(id)
    }

    async fn launch_in(
        &self,
        tx: &mut Tx,
        pending: &mut Pending,
        launch: &Launch,
        (config, Target { expert, sets }): Prepared,
        comparison: Option<(i64, &str)>,
    ) -> Result<i64, Refusal> {
        let config_json =
            serde_json::to_string(&config).map_err(|e| Refusal::Internal(e.into()))?;
        let device = config.device.map(|device| device.name());
        let id = q::insert_experiment(
            tx,
            &NewExperiment {
                name: &launch.name,
                method: launch.method.name(),
                task: launch.task.name(),
                seed: launch.seed as i64,
                config: &config_json,
                expert: &json_list(&expert),
                comparison,
                demonstrations: &sets,
                backend: config.backend.name(),
                device: device.as_deref(),
            },
        )
        .await?;
        // The final evaluation's cases are fixed at launch.
        q::insert_evaluation(
            tx,
            Some(id),
            None,
            launch.task.name(),
            "policy",
            "final",
            &serde_json::to_string(&launch.cases).map_err(|e| Refusal::Internal(e.into()))?,
        )
        .await?;
        self.emit(
            tx,
            pending,
            Some(id),
            "created",
            json!({"name": launch.name, "method": launch.method.name(), "task": launch.task.name(),
                   "iterations": config.irl_iterations}),
        )
        .await?;
        let row = q::lock_experiment(tx, id)
            .await?
            .ok_or_else(|| Refusal::Internal(anyhow!("experiment {id} vanished at launch")))?;
        self.advance(tx, pending, &row, None).await?;
        Ok(id)
    }

    /// Launch a comparison: its experiments and the demonstrator's evaluations, in one
    /// transaction.
    pub async fn launch_comparison(
        &self,
        name: &str,
        request: &serde_json::Value,
        launches: &[(String, Launch)],
        demonstrator_cases: &[(Task, Vec<TestCase>)],
    ) -> Result<(i64, Vec<i64>), Refusal> {
        let mut done = HashMap::new();
        let prepared = self.prepare_all(launches.iter().map(|(_, l)| l), &mut done).await?;
        let mut tx = self.store.write().await?;
        let mut pending = Pending::default();
        let (group, ids) = self
            .launch_comparison_in(
                &mut tx,
                &mut pending,
                name,
                request,
                launches,
                prepared,
                demonstrator_cases,
            )
            .await?;
        self.commit(tx, pending).await?;
        Ok((group, ids))
    }

    /// Check and prepare every launch of a group: every set named, read one launch at a time,
    /// together within the memory a request may use; runs whose μ_E depends on the same
    /// inputs (sets, method, task, features, discount, fusion: `experiment::target_key`)
    /// aim at the same μ_E, computed once (`done` keeps the targets across calls), whatever
    /// else their settings say.
    async fn prepare_all<'a>(
        &self,
        launches: impl Iterator<Item = &'a Launch> + Clone,
        done: &mut HashMap<String, Target>,
    ) -> Result<Vec<Prepared>, Refusal> {
        let mut named: Vec<i64> = launches.clone().flat_map(|l| l.demonstrations.clone()).collect();
        named.sort_unstable();
        named.dedup();
        self.check_sets(&named).await?;
        let mut prepared = Vec::new();
        for launch in launches {
            let config = resolved(launch)?;
            let key = serde_json::to_string(&(
                &launch.demonstrations,
                experiment::target_key(launch.method, launch.task, &config, launch.seed),
            ))
            .map_err(|e| Refusal::Internal(e.into()))?;
            let target = match done.get(&key) {
                Some(target) => target.clone(),
                None => {
                    let target = self.target(launch, &config).await?;
                    done.insert(key, target.clone());
                    target
                }
            };
            prepared.push((config, target));
        }
        Ok(prepared)
    }

    /// Store a comparison, its prepared experiments and the demonstrator's evaluations inside
    /// the caller's transaction.
    #[allow(clippy::too_many_arguments)]
    async fn launch_comparison_in(
        &self,
        tx: &mut Tx,
        pending: &mut Pending,
        name: &str,
        request: &serde_json::Value,
        launches: &[(String, Launch)],
        prepared: Vec<Prepared>,
        demonstrator_cases: &[(Task, Vec<TestCase>)],
    ) -> Result<(i64, Vec<i64>), Refusal> {
        let group = q::insert_comparison(tx, name, &request.to_string()).await?;
        let mut ids = Vec::new();
        for ((role, launch), prepared) in launches.iter().zip(prepared) {
            ids.push(self.launch_in(tx, pending, launch, prepared, Some((group, role))).await?);
        }
        for (task, cases) in demonstrator_cases {
            let cases_json =
                serde_json::to_string(cases).map_err(|e| Refusal::Internal(e.into()))?;
            let evaluation = q::insert_evaluation(
                tx,
                None,
                Some(group),
                task.name(),
                "demonstrator",
                "demonstrator",
                &cases_json,
            )
            .await?;
            let spec = JobSpec::Evaluate {
                evaluation,
                task: *task,
                world: Box::default(),
                cases: cases.clone(),
                demonstrator: true,
            };
            let job = self.queue(tx, pending, None, Some(group), &spec, None).await?;
            q::set_evaluation_job(tx, evaluation, job).await?;
        }
        Ok((group, ids))
    }

    /// Launch a sweep: every grid point a comparison (its name, request, runs and the
    /// demonstrator's cases, each with the point's values), all prepared before the one
    /// transaction that stores the sweep and all of them.
    pub async fn launch_sweep(
        &self,
        name: &str,
        request: &serde_json::Value,
        axes: &serde_json::Value,
        points: &[SweepPoint],
    ) -> Result<(i64, Vec<i64>), Refusal> {
        let mut done = HashMap::new();
        let mut prepared = Vec::new();
        for point in points {
            prepared
                .push(self.prepare_all(point.launches.iter().map(|(_, l)| l), &mut done).await?);
        }
        let mut tx = self.store.write().await?;
        let mut pending = Pending::default();
        let sweep = studies::insert_sweep(
            &mut tx,
            name,
            &request.to_string(),
            &axes.to_string(),
            points.len() as i64,
        )
        .await?;
        let mut groups = Vec::new();
        for (index, (point, prepared)) in points.iter().zip(prepared).enumerate() {
            let (group, _) = self
                .launch_comparison_in(
                    &mut tx,
                    &mut pending,
                    &point.name,
                    &point.request,
                    &point.launches,
                    prepared,
                    &point.demonstrator,
                )
                .await?;
            studies::set_point(&mut tx, group, sweep, index as i64, &point.values.to_string())
                .await?;
            groups.push(group);
        }
        self.commit(tx, pending).await?;
        Ok((sweep, groups))
    }

    /// The loop of an experiment as far as it is recorded: from its checkpoint when it has one
    /// (no iteration rows read), else rebuilt from every iteration.
    async fn apprenticeship(
        &self,
        tx: &mut Tx,
        row: &ExperimentRow,
        full: bool,
    ) -> Result<Apprenticeship> {
        let method: Method = serde_json::from_value(json!(row.method))?;
        let task: Task = row.task.parse().map_err(|_| anyhow!("stored task {}", row.task))?;
        let config: experiment::ResolvedConfig = serde_json::from_str(&row.config)?;
        let expert: Vec<f64> = serde_json::from_str(&row.expert)?;
        if !full && let Some(checkpoint) = &row.checkpoint {
            let checkpoint: Checkpoint = serde_json::from_str(checkpoint)?;
            return Ok(Apprenticeship::restore(
                method,
                task,
                config,
                row.seed as u64,
                expert,
                checkpoint,
            ));
        }
        let records =
            q::iterations(tx, row.id).await?.iter().map(record_of).collect::<Result<Vec<_>>>()?;
        Ok(Apprenticeship::resume(method, task, config, row.seed as u64, expert, records))
    }

    /// Move a locked experiment on from wherever it stands: queue its next jobs, record a
    /// finished iteration, select and evaluate its policy, or finish it. Doing nothing when a
    /// job of its own is queued or leased makes it safe to call any number of times.
    pub(super) async fn advance(
        &self,
        tx: &mut Tx,
        pending: &mut Pending,
        row: &ExperimentRow,
        mut fresh: Option<Fresh>,
    ) -> Result<()> {
        let id = row.id;
        if row.status != "pending" && row.status != "running" {
            return Ok(());
        }
        let evaluations = q::evaluations_of(tx, Some(id), None).await?;
        // Requested evaluations run beside the experiment and never hold it back.
        let requested: HashSet<i64> = evaluations
            .iter()
            .filter(|e| e.purpose == "request")
            .filter_map(|e| e.job_id)
            .collect();
        if q::active_jobs(tx, id).await?.iter().any(|job| !requested.contains(job)) {
            return Ok(());
        }
        let final_evaluation = evaluations.iter().find(|e| e.purpose == "final");
        // The final evaluation finished: the experiment is done.
        if let Some(evaluation) = final_evaluation
            && evaluation.status == "succeeded"
        {
            q::set_status(tx, id, "succeeded", None).await?;
            self.settle_learner(tx, id).await?;
            self.emit(tx, pending, Some(id), "succeeded", json!({})).await?;
            return Ok(());
        }
        let task: Task = row.task.parse().map_err(|_| anyhow!("stored task"))?;
        let config: experiment::ResolvedConfig = serde_json::from_str(&row.config)?;
        // A policy is deployed: evaluate it.
        if q::has_policy(tx, id).await? {
            let Some(evaluation) = final_evaluation else {
                return Err(anyhow!("experiment {id} has no final evaluation"));
            };
            let cases: Vec<TestCase> = serde_json::from_str(&evaluation.cases)?;
            let spec = JobSpec::Evaluate {
                evaluation: evaluation.id,
                task,
                world: Box::new(config.world),
                cases,
                demonstrator: false,
            };
            let job = self.queue(tx, pending, Some(id), None, &spec, None).await?;
            q::set_evaluation_job(tx, evaluation.id, job).await?;
            return Ok(());
        }
        if row.method == "bc" {
            let spec =
                JobSpec::CloneBehaviour { task, config: Box::new(config), seed: row.seed as u64 };
            self.queue(tx, pending, Some(id), None, &spec, None).await?;
            return Ok(());
        }
        let mut state = self.apprenticeship(tx, row, false).await?;
        let mut preferred = None;
        // Candidates of the next iteration that finished but were not yet recorded.
        if let Some(index) = state.next_index() {
            let candidates = q::iteration_jobs(tx, id, index as i64).await?;
            let done: Vec<&JobRow> = candidates.iter().filter(|j| j.state == "succeeded").collect();
            if done.len() >= state.candidates(index) {
                preferred = self
                    .record_iteration(tx, pending, row, &mut state, &done, fresh.take())
                    .await?;
            }
        }
        match state.next_index() {
            Some(index) => {
                for candidate in 0..state.candidates(index) {
                    let Some(job) = state.job(candidate) else { break };
                    // The worker holding the learner state is offered the first candidate.
                    let offer = (candidate == 0 && job.config.warm_start && index > 0)
                        .then_some(preferred.as_deref())
                        .flatten();
                    let spec = JobSpec::TrainIteration { job: Box::new(job) };
                    self.queue(tx, pending, Some(id), None, &spec, offer).await?;
                }
            }
            None => {
                // Selection needs every iteration's μ: the one time the rows are read back.
                let full = self.apprenticeship(tx, row, true).await?;
                let (selected, mixture) = full.select();
                let members = full.members();
                let mut policies = Vec::new();
                for index in if members.len() > 1 { members.clone() } else { vec![selected] } {
                    policies.push(q::iteration_policy(tx, id, index as i64).await?.ok_or_else(
                        || anyhow!("iteration {index} of experiment {id} has no policy"),
                    )?);
                }
                // One iteration's policy is deployed as stored; an ensemble's are summed into
                // one file (each was checked against the job when its worker sent it).
                let policy = if policies.len() == 1 {
                    policies.remove(0)
                } else {
                    let read = policies
                        .iter()
                        .map(|bytes| abs_core::policy::Policy::from_safetensors(bytes))
                        .collect::<Result<Vec<_>, _>>()?;
                    experiment::ensemble_of(read)?.to_safetensors()?
                };
                q::insert_policy(tx, id, selected as i64, &policy).await?;
                let mixture = mixture.map(|m| json_list(&m));
                q::set_selection(tx, id, selected as i64, mixture.as_deref()).await?;
                self.retain(tx, id).await?;
                self.emit(
                    tx,
                    pending,
                    Some(id),
                    "selected",
                    json!({"iteration": selected, "members": members, "t": full.margin()}),
                )
                .await?;
                Box::pin(self.advance(tx, pending, row, None)).await?;
            }
        }
        Ok(())
    }

    /// Record the next iteration from its finished candidates (the one that lowers t most);
    /// returns the worker that trained it, which holds its learner state, when the next
    /// iteration warm-starts from that learner.
    async fn record_iteration(
        &self,
        tx: &mut Tx,
        pending: &mut Pending,
        row: &ExperimentRow,
        state: &mut Apprenticeship,
        done: &[&JobRow],
        mut fresh: Option<Fresh>,
    ) -> Result<Option<String>> {
        let map = FeatureMap::new(state.config().features, state.config().world.camera.height);
        let mut results = Vec::new();
        for job in done {
            let result = match fresh.take_if(|fresh| fresh.job == job.id) {
                Some(fresh) => fresh.result,
                None => {
                    let bytes = q::job_result(tx, job.id)
                        .await?
                        .ok_or_else(|| anyhow!("job {} succeeded without a result", job.id))?;
                    let message = v1::TrainIterationResult::decode(bytes.as_slice())?;
                    convert::iteration_result(message, map.dimension())
                        .map_err(|e| anyhow!("stored result of job {}: {e}", job.id))?
                }
            };
            let spec: JobSpec = serde_json::from_str(&job.spec)?;
            let JobSpec::TrainIteration { job: iteration_job } = spec else {
                return Err(anyhow!("job {} is not a training job", job.id));
            };
            results.push((*job, iteration_job, result));
        }
        let mus: Vec<&[f64]> = results.iter().map(|(_, _, r)| &r.mu.mean[..]).collect();
        let best = state.best_candidate(&mus).ok_or_else(|| anyhow!("no candidates"))?;
        let (job_row, job, result) = results.swap_remove(best);
        let record = state
            .record(
                &job,
                &result.mu,
                result.mu_by_kind,
                result.curve,
                result.seconds,
                result.compute,
            )
            .clone();
        let iteration = IterationRow {
            index: record.index as i64,
            t: record.t,
            w: json_list(&record.w),
            mu: json_list(&record.mu),
            mu_std: json_list(&record.mu_std),
            mu_by_kind: serde_json::to_string(&record.mu_by_kind)?,
            dqn: serde_json::to_string(&record.dqn)?,
            seconds: record.seconds,
            backend: record.compute.backend.clone(),
            kernel: record.compute.kernel.clone(),
            rollouts: record.rollouts as i64,
        };
        let policy = (job.index > 0).then_some(result.policy.as_slice());
        let trained_by = job_row.current_attempt.as_deref();
        if !q::insert_iteration(tx, row.id, &iteration, policy, trained_by, job_row.id).await? {
            return Err(anyhow!("iteration {} of experiment {} recorded twice", job.index, row.id));
        }
        let checkpoint = serde_json::to_string(&state.checkpoint())?;
        // The next iteration warm-starts from this one's learner, or from the one it already
        // would have when the loop keeps an earlier learner (`warm_start_from = "in-view"`).
        let adopted = state.learner_iteration() == Some(job.index);
        let learner = if adopted { &job_row.current_attempt } else { &row.learner_attempt };
        q::set_progress(tx, row.id, &checkpoint, learner.as_deref()).await?;
        // Results wait on their jobs only where an iteration has several candidates.
        if job.config.candidates > 1 {
            q::clear_results(tx, row.id, job.index as i64).await?;
        }
        let returns = &record.dqn.returns;
        let figures = (record.index > 0).then(|| state.figures_of(&record));
        self.emit(
            tx,
            pending,
            Some(row.id),
            "iteration",
            json!({
                "index": record.index, "t": record.t, "seconds": record.seconds,
                "iterations": state.config().irl_iterations, "recorded_at": now_ms(),
                "in_view": figures.map(|f| f.in_view), "distance": figures.map(|f| f.distance),
                "convergence": state.convergence().map(|summary| summary.to_json()),
                "mean_return": if returns.is_empty() { 0.0 } else { returns.iter().sum::<f64>() / returns.len() as f64 },
            }),
        )
        .await?;
        Ok(if adopted { job_row.worker_id.clone() } else { None })
    }

    /// Drop what the retention setting does not keep of an experiment whose policy is chosen
    /// (or that ended without one).
    async fn retain(&self, tx: &mut Tx, id: i64) -> Result<()> {
        if self.settings.retention == super::Retention::Selected {
            q::drop_iteration_policies(tx, id).await?;
        }
        Ok(())
    }

    /// What an ended experiment keeps of its learner states: the one its checkpoint
    /// warm-starts from (so it can be extended or resumed), or none under `--retention
    /// selected`.
    async fn settle_learner(&self, tx: &mut Tx, id: i64) -> Result<()> {
        if self.settings.retention == super::Retention::Selected {
            q::drop_learner_states(tx, id).await
        } else {
            q::keep_checkpoint_learner(tx, id).await
        }
    }

    /// End a locked experiment as failed: its jobs cancelled (running ones hear it on their
    /// next heartbeat), its pending evaluations failed, its learner states dropped.
    pub(super) async fn fail_experiment(
        &self,
        tx: &mut Tx,
        pending: &mut Pending,
        experiment: i64,
        reason: &str,
    ) -> Result<()> {
        q::cancel_jobs(tx, experiment).await?;
        q::end_evaluations(tx, experiment, "failed").await?;
        if q::set_status(tx, experiment, "failed", Some(reason)).await? {
            self.settle_learner(tx, experiment).await?;
            self.retain(tx, experiment).await?;
            self.emit(tx, pending, Some(experiment), "failed", json!({"reason": reason})).await?;
        }
        Ok(())
    }

    /// Cancel an experiment: its jobs and pending evaluations end with it. Returns its status
    /// after the call.
    pub async fn cancel(&self, id: i64) -> Result<String, Refusal> {
        let mut tx = self.store.write().await?;
        let mut pending = Pending::default();
        let status = self.cancel_in(&mut tx, &mut pending, id).await?;
        self.commit(tx, pending).await?;
        Ok(status)
    }

    /// Cancel an experiment inside the caller's transaction; its status after.
    pub(super) async fn cancel_in(
        &self,
        tx: &mut Tx,
        pending: &mut Pending,
        id: i64,
    ) -> Result<String, Refusal> {
        let row = q::lock_experiment(tx, id)
            .await?
            .ok_or_else(|| Refusal::NotFound(format!("no experiment {id}")))?;
        if row.status != "pending" && row.status != "running" {
            return Ok(row.status);
        }
        q::request_cancel(tx, id).await?;
        q::cancel_jobs(tx, id).await?;
        q::end_evaluations(tx, id, "cancelled").await?;
        q::set_status(tx, id, "cancelled", Some("cancelled on request")).await?;
        self.settle_learner(tx, id).await?;
        self.retain(tx, id).await?;
        self.emit(tx, pending, Some(id), "cancelled", json!({})).await?;
        Ok("cancelled".into())
    }

    /// Extend an ended experiment to `irl_iterations` (the new total, more than it had), or
    /// (`None`) resume a failed or cancelled one from its last recorded iteration: it goes on
    /// from its checkpoint (projection, ε, the learner it warm-starts from) and selects over
    /// all its iterations again. Returns the experiment's new provenance entry.
    pub async fn extend(
        &self,
        id: i64,
        irl_iterations: Option<usize>,
    ) -> Result<serde_json::Value, Refusal> {
        let mut tx = self.store.write().await?;
        let mut pending = Pending::default();
        let entry = self.extend_in(&mut tx, &mut pending, id, irl_iterations).await?;
        self.commit(tx, pending).await?;
        Ok(entry)
    }

    pub(super) async fn extend_in(
        &self,
        tx: &mut Tx,
        pending: &mut Pending,
        id: i64,
        irl_iterations: Option<usize>,
    ) -> Result<serde_json::Value, Refusal> {
        let row = q::lock_experiment(tx, id)
            .await?
            .ok_or_else(|| Refusal::NotFound(format!("no experiment {id}")))?;
        let action = if irl_iterations.is_some() { "extend" } else { "resume" };
        match (row.status.as_str(), action) {
            ("pending" | "running", _) => {
                return Err(Refusal::Conflict(format!(
                    "experiment {id} is {}: it is still going",
                    row.status
                )));
            }
            ("succeeded", "resume") => {
                return Err(Refusal::Conflict(format!(
                    "experiment {id} succeeded: there is nothing to resume (extend it with more \
                     irl_iterations)"
                )));
            }
            _ => {}
        }
        if !q::active_jobs(tx, id).await?.is_empty() {
            return Err(Refusal::Conflict(format!(
                "experiment {id} is still evaluating its policy: wait for the evaluation"
            )));
        }
        let mut config: experiment::ResolvedConfig =
            serde_json::from_str(&row.config).map_err(anyhow::Error::from)?;
        let from = config.irl_iterations;
        let (recorded, _, _) = q::iteration_count(tx, id).await?;
        if let Some(total) = irl_iterations {
            if row.method == "bc" {
                return Err(Refusal::Unprocessable(
                    "irl_iterations: behavioural cloning has no iterations to extend".into(),
                ));
            }
            if total <= from {
                return Err(Refusal::Unprocessable(format!(
                    "irl_iterations: the new total must be more than the {from} the experiment \
                     ran, got {total}"
                )));
            }
            config.irl_iterations = total;
            abs_core::bounds::check(&config)
                .map_err(|e| Refusal::Unprocessable(format!("irl_iterations: {e}")))?;
            let state = self.apprenticeship(tx, &row, false).await?;
            if state.margin() <= config.epsilon {
                return Err(Refusal::Conflict(format!(
                    "experiment {id} converged (t = {} <= epsilon = {}): more iterations would \
                     stop at once",
                    state.margin(),
                    config.epsilon
                )));
            }
        }
        if row.method != "bc" && recorded > 0 {
            if studies::iterations_without_policy(tx, id).await? > 0 {
                return Err(Refusal::Conflict(format!(
                    "experiment {id} kept only its deployed policy (--retention selected): the \
                     selection over all its iterations cannot be made again"
                )));
            }
            if config.warm_start && !q::has_checkpoint_learner(tx, id).await? {
                return Err(Refusal::Conflict(format!(
                    "experiment {id} did not keep the learner state its next iteration \
                     warm-starts from (it ended under --retention selected, or before learner \
                     states were kept)"
                )));
            }
        }
        let entry = json!({
            "action": action, "at": now_ms(), "status_before": row.status,
            "reason_before": row.reason, "selected_before": row.selected,
            "recorded_iterations": recorded, "from_iterations": from,
            "to_iterations": config.irl_iterations, "kernel": row.kernel,
        });
        let mut history: Vec<serde_json::Value> =
            serde_json::from_str(&studies::history(tx, id).await?).map_err(anyhow::Error::from)?;
        // A client could cancel and resume without end, each time adding jobs, attempts and
        // events: an experiment is reopened at most MAX_HISTORY times, so its history (and
        // all it owns) is bounded by that many runs of its size.
        if history.len() >= MAX_HISTORY {
            return Err(Refusal::Conflict(format!(
                "experiment {id} was resumed or extended {} times, the most one may be; \
                 launch a new experiment instead",
                history.len()
            )));
        }
        history.push(entry.clone());
        let config_json = serde_json::to_string(&config).map_err(anyhow::Error::from)?;
        let history_json = serde_json::to_string(&history).map_err(anyhow::Error::from)?;
        if !studies::reopen(tx, id, &config_json, &history_json).await? {
            return Err(Refusal::Conflict(format!("experiment {id} changed state meanwhile")));
        }
        self.emit(
            tx,
            pending,
            Some(id),
            if action == "extend" { "extended" } else { "resumed" },
            entry.clone(),
        )
        .await?;
        let row = q::lock_experiment(tx, id)
            .await?
            .ok_or_else(|| Refusal::Internal(anyhow!("experiment {id} vanished")))?;
        self.advance(tx, pending, &row, None).await?;
        Ok(entry)
    }

    /// Replace the tags and/or the note of an experiment or a comparison (what is `None`
    /// stays), checked by [`check_labels`]; the owner's tags and note after the change.
    pub async fn label(
        &self,
        owner: q::Labelled,
        id: i64,
        tags: Option<Vec<String>>,
        note: Option<String>,
    ) -> Result<serde_json::Value, Refusal> {
        let replaces_tags = tags.is_some();
        let checked = check_labels(tags.unwrap_or_default(), note.as_deref())?;
        let tags = replaces_tags.then_some(checked);
        let mut tx = self.store.write().await?;
        if !q::set_labels(&mut tx, owner, id, tags.as_deref(), note.as_deref()).await? {
            return Err(Refusal::NotFound(format!("no {} {id}", owner.kind())));
        }
        let (tags, note) = q::labels(&mut tx, owner, id).await?.unwrap_or_default();
        tx.commit().await?;
        Ok(json!({"id": id.to_string(), "tags": tags, "note": note}))
    }

    /// Delete a finished experiment with everything it owns. One that is pending or running
    /// must be cancelled first, and one that belongs to a comparison goes with its comparison.
    pub async fn delete_experiment(&self, id: i64) -> Result<(), Refusal> {
        let mut tx = self.store.write().await?;
        let row = q::lock_experiment(&mut tx, id)
            .await?
            .ok_or_else(|| Refusal::NotFound(format!("no experiment {id}")))?;
        if row.status == "pending" || row.status == "running" {
            return Err(Refusal::Conflict(format!(
                "experiment {id} is {}: cancel it before deleting it",
                row.status
            )));
        }
        if let Some(comparison) = row.comparison_id {
            return Err(Refusal::Conflict(format!(
                "experiment {id} belongs to comparison {comparison}: delete the comparison"
            )));
        }
        if !q::active_jobs(&mut tx, id).await?.is_empty() {
            return Err(Refusal::Conflict(format!(
                "experiment {id} is still evaluating its policy: wait for the evaluation"
            )));
        }
        q::delete_experiment(&mut tx, id).await?;
        tx.commit().await?;
        Ok(())
    }

    /// Delete a comparison with its experiments and everything they own, once none of them is
    /// pending or running (nor any of its demonstrator evaluations).
    pub async fn delete_comparison(&self, id: i64) -> Result<(), Refusal> {
        let mut tx = self.store.write().await?;
        if q::comparison(&mut tx, id).await?.is_none() {
            return Err(Refusal::NotFound(format!("no comparison {id}")));
        }
        if let Some((sweep, point)) = studies::point_of(&mut tx, id).await? {
            return Err(Refusal::Conflict(format!(
                "comparison {id} is point {point} of sweep {sweep}: delete the sweep"
            )));
        }
        self.delete_comparison_in(&mut tx, id).await?;
        tx.commit().await?;
        Ok(())
    }

    /// Delete a comparison inside the caller's transaction, refused while any of it runs.
    pub(super) async fn delete_comparison_in(&self, tx: &mut Tx, id: i64) -> Result<(), Refusal> {
        let members = q::experiments(tx, 0, 100_000, Some(id)).await?;
        let mut running = Vec::new();
        for member in &members {
            let locked = q::lock_experiment(tx, member.id).await?;
            let unfinished =
                locked.is_some_and(|row| row.status == "pending" || row.status == "running");
            if unfinished || !q::active_jobs(tx, member.id).await?.is_empty() {
                running.push(member.id.to_string());
            }
        }
        if !running.is_empty() {
            return Err(Refusal::Conflict(format!(
                "comparison {id} still runs experiment(s) {}: cancel them before deleting it",
                running.join(", ")
            )));
        }
        if q::evaluations_of(tx, None, Some(id)).await?.iter().any(|e| e.status == "pending") {
            return Err(Refusal::Conflict(format!(
                "comparison {id} is still evaluating the demonstrator"
            )));
        }
        for member in &members {
            q::delete_experiment(tx, member.id).await?;
        }
        q::delete_comparison(tx, id).await?;
        Ok(())
    }

    /// Queue an evaluation of an experiment's policy (or of the demonstrator) on `cases`;
    /// returns its id. A cancelled experiment's jobs are stopped, so its evaluations are
    /// refused.
    pub async fn queue_evaluation(
        &self,
        experiment: i64,
        cases: Vec<TestCase>,
        demonstrator: bool,
    ) -> Result<i64, Refusal> {
        let evaluation = {
            let mut tx = self.store.write().await?;
            let row = q::lock_experiment(&mut tx, experiment)
                .await?
                .ok_or_else(|| Refusal::NotFound(format!("no experiment {experiment}")))?;
            // The cases first, against the experiment's task and world: a case no worker could
            // fly is refused for what it is, whatever state the experiment is in.
            let task: Task = row.task.parse().map_err(|_| anyhow!("stored task"))?;
            let config: experiment::ResolvedConfig =
                serde_json::from_str(&row.config).map_err(|e| Refusal::Internal(e.into()))?;
            for (index, case) in cases.iter().enumerate() {
                case.check(task, &config.world)
                    .map_err(|e| Refusal::Unprocessable(format!("cases[{index}].{e}")))?;
            }
            if row.status == "cancelled" {
                return Err(Refusal::Conflict(format!(
                    "experiment {experiment} is cancelled: its jobs are stopped, and an \
                     evaluation would be too"
                )));
            }
            if !demonstrator && !q::has_policy(&mut tx, experiment).await? {
                return Err(Refusal::Conflict(format!(
                    "experiment {experiment} has no policy yet (status {})",
                    row.status
                )));
            }
            let cases_json =
                serde_json::to_string(&cases).map_err(|e| Refusal::Internal(e.into()))?;
            let evaluation = q::insert_evaluation(
                &mut tx,
                Some(experiment),
                None,
                task.name(),
                if demonstrator { "demonstrator" } else { "policy" },
                "request",
                &cases_json,
            )
            .await?;
            let spec = JobSpec::Evaluate {
                evaluation,
                task,
                world: Box::new(config.world),
                cases,
                demonstrator,
            };
            let mut pending = Pending::default();
            let job =
                self.queue(&mut tx, &mut pending, Some(experiment), None, &spec, None).await?;
            q::set_evaluation_job(&mut tx, evaluation, job).await?;
            self.commit(tx, pending).await?;
            evaluation
        };
        Ok(evaluation)
    }

    /// Wait up to `wait` for an evaluation to end; its row once it has.
    pub async fn wait_evaluation(
        &self,
        evaluation: i64,
        wait: Duration,
    ) -> Result<Option<store::EvaluationRow>, Refusal> {
        let mut events = self.subscribe();
        let deadline = tokio::time::Instant::now() + wait;
        let closed = self.closed();
        tokio::pin!(closed);
        loop {
            let row = self.evaluation(evaluation).await?;
            if row.as_ref().is_some_and(|r| r.status != "pending") {
                return Ok(row);
            }
            let now = tokio::time::Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            // Woken by any event (this evaluation's, most likely), or looking again soon; a
            // coordinator shutting down answers at once (the evaluation goes on).
            tokio::select! {
                _ = tokio::time::timeout((deadline - now).min(Duration::from_millis(500)), events.recv()) => {}
                () = &mut closed => return Ok(None),
            }
        }
    }

    /// One evaluation.
    pub async fn evaluation(&self, id: i64) -> Result<Option<store::EvaluationRow>> {
        let mut tx = self.store.read().await?;
        let row = q::evaluation(&mut tx, id).await?;
        tx.commit().await?;
        Ok(row)
    }

    /// After a start: advance every unfinished experiment, each in a transaction of its own.
    /// One that cannot be moved on for good (its stored state does not read, say) is failed
    /// with the reason, and the rest still start; one that meets a passing database error (a
    /// lost connection, a lock or statement timeout, a serialisation failure) is left as it is
    /// (other replicas may be running it) and returned, to be tried again. Returns how many
    /// were failed and the ones to try again.
    pub async fn recover(&self) -> Result<(usize, Vec<i64>)> {
        let mut tx = self.store.read().await?;
        let unfinished = q::unfinished_experiments(&mut tx).await?;
        tx.commit().await?;
        self.recover_these(&unfinished).await
    }

    /// [`Engine::recover`] for the experiments `ids`.
    pub async fn recover_these(&self, ids: &[i64]) -> Result<(usize, Vec<i64>)> {
        let mut failed = 0;
        let mut again = Vec::new();
        for &id in ids {
            let Err(error) = self.advance_one(id).await else { continue };
            if store::passing(&error) {
                tracing::warn!(experiment = id, error = %format!("{error:#}"), "recovery met a passing database error; trying again later");
                again.push(id);
                continue;
            }
            let reason = format!("could not be recovered after a restart: {error:#}");
            tracing::error!(experiment = id, %reason, "recovery failed");
            let mut tx = self.store.write().await?;
            let mut pending = Pending::default();
            if q::lock_experiment(&mut tx, id).await?.is_some() {
                self.fail_experiment(&mut tx, &mut pending, id, &reason).await?;
            }
            self.commit(tx, pending).await?;
            failed += 1;
        }
        Ok((failed, again))
    }

    /// Try the experiments a recovery left again, every couple of seconds, until each is moved
    /// on (or failed for good) or the coordinator closes.
    pub async fn recover_later(self: std::sync::Arc<Self>, mut ids: Vec<i64>) {
        let closed = self.closed();
        tokio::pin!(closed);
        while !ids.is_empty() {
            tokio::select! {
                () = tokio::time::sleep(Duration::from_secs(2)) => {}
                () = &mut closed => return,
            }
            match self.recover_these(&ids).await {
                Ok((_, again)) => ids = again,
                Err(error) => {
                    tracing::warn!(error = %format!("{error:#}"), "recovery failed; trying again");
                }
            }
        }
    }

    /// Advance one experiment in its own transaction.
    pub(super) async fn advance_one(&self, id: i64) -> Result<()> {
        let mut tx = self.store.write().await?;
        let mut pending = Pending::default();
        if let Some(row) = q::lock_experiment(&mut tx, id).await? {
            self.advance(&mut tx, &mut pending, &row, None).await?;
        }
        self.commit(tx, pending).await
    }
}
