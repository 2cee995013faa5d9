//! The engine: every experiment a persisted state machine over the loop of SPEC §7, driven by
//! jobs that workers lease. Each transition — launch, claim, heartbeat, completion, failure,
//! lease expiry, cancel — is one store transaction taken under one lock, so a crash at any
//! point leaves the store at a state the engine resumes from, and no iteration is recorded
//! twice.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use abs_core::Task;
use abs_core::demonstration::{self, DemonstrationSet, Format, ReadOptions};
use abs_core::evaluation::{self, CaseResult, TestCase};
use abs_core::experiment::{self, Apprenticeship, ExperimentConfig, IterationRecord, Method};
use abs_core::features::FeatureMap;
use abs_core::sim::WorldConfig;
use abs_proto::convert;
use abs_proto::v1;
use anyhow::{Result, anyhow};
use prost::Message;
use serde::{Deserialize, Serialize};
use serde_json::json;
use tokio::sync::{Mutex, Notify, broadcast};

use crate::store::{self, IterationRow, NewExperiment, NewJob, Store, Tx, now_ms, q};

/// Timing and retry settings.
#[derive(Debug, Clone, Copy)]
pub struct Settings {
    /// How long a lease lasts without a heartbeat.
    pub lease: Duration,
    /// How often the sweeper looks for expired leases.
    pub sweep: Duration,
    /// Attempts per job before the experiment fails.
    pub max_attempts: i64,
    /// First retry delay; doubled per attempt, capped at 16×.
    pub backoff: Duration,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            lease: Duration::from_secs(30),
            sweep: Duration::from_secs(5),
            max_attempts: 5,
            backoff: Duration::from_secs(1),
        }
    }
}

/// A progress event, as stored and as streamed.
#[derive(Debug, Clone, Serialize)]
pub struct Event {
    /// Increasing id (the SSE id).
    pub id: i64,
    /// The experiment it concerns.
    pub experiment_id: Option<i64>,
    /// Kind: created, running, iteration, selected, evaluated, succeeded, failed, cancelled,
    /// retry.
    pub kind: String,
    /// Details.
    pub data: serde_json::Value,
}

/// Counters for /metrics.
#[derive(Debug, Default)]
pub struct Counters {
    /// Jobs leased.
    pub claims: AtomicU64,
    /// Jobs completed.
    pub completions: AtomicU64,
    /// Failures reported.
    pub failures: AtomicU64,
    /// Leases that ran out.
    pub expired: AtomicU64,
    /// Completions or heartbeats refused as stale.
    pub stale: AtomicU64,
    /// Microseconds spent in completion transactions.
    pub completion_micros: AtomicU64,
    /// Microseconds spent in claim transactions that leased a job.
    pub claim_micros: AtomicU64,
}

/// What a job does, as stored.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum JobSpec {
    /// One candidate of one iteration.
    TrainIteration {
        /// The iteration job.
        job: Box<experiment::IterationJob>,
    },
    /// Fly test cases.
    Evaluate {
        /// The evaluation row.
        evaluation: i64,
        /// The task.
        task: Task,
        /// The world.
        world: Box<WorldConfig>,
        /// The cases.
        cases: Vec<TestCase>,
    },
    /// Behavioural cloning.
    CloneBehaviour {
        /// The task.
        task: Task,
        /// The resolved config.
        config: Box<experiment::ResolvedConfig>,
        /// The seed.
        seed: u64,
    },
}

impl JobSpec {
    fn kind(&self) -> &'static str {
        match self {
            JobSpec::TrainIteration { .. } => "train_iteration",
            JobSpec::Evaluate { .. } => "evaluate",
            JobSpec::CloneBehaviour { .. } => "clone_behaviour",
        }
    }
}

/// Errors the API maps to 4xx answers.
#[derive(Debug, thiserror::Error)]
pub enum Refusal {
    /// Something named does not exist.
    #[error("{0}")]
    NotFound(String),
    /// The request is well formed but cannot be carried out.
    #[error("{0}")]
    Unprocessable(String),
    /// The request conflicts with the current state.
    #[error("{0}")]
    Conflict(String),
    /// Anything else.
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
}

/// A request to launch one experiment.
#[derive(Debug, Clone)]
pub struct Launch {
    /// Name.
    pub name: String,
    /// Method.
    pub method: Method,
    /// Task.
    pub task: Task,
    /// Demonstration ids.
    pub demonstrations: Vec<i64>,
    /// Seed.
    pub seed: u64,
    /// Config as given.
    pub config: ExperimentConfig,
    /// Test cases of its final evaluation.
    pub cases: Vec<TestCase>,
}

/// What a worker is told when it asks for work.
pub struct Claimed {
    /// The job message.
    pub job: v1::Job,
}

/// Why a worker's call was refused.
#[derive(Debug, thiserror::Error)]
pub enum WorkerRefusal {
    /// No such job.
    #[error("no job {0}")]
    NoJob(String),
    /// The attempt is not the job's current one.
    #[error("attempt {attempt} is not the current attempt of job {job}")]
    Stale {
        /// Job.
        job: String,
        /// Attempt.
        attempt: String,
    },
    /// The result does not fit the job.
    #[error("invalid result: {0}")]
    Invalid(String),
    /// Store trouble.
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
}

/// The engine, shared by the REST API, the gRPC service and the sweeper.
pub struct Engine {
    store: Store,
    settings: Settings,
    lock: Mutex<()>,
    job_ready: Notify,
    events: broadcast::Sender<Event>,
    closing: tokio::sync::watch::Sender<bool>,
    /// Counters for /metrics.
    pub counters: Counters,
}

/// Default test cases of an experiment's final evaluation.
pub const FINAL_CASES: usize = 5;

fn json_list(values: &[f64]) -> String {
    serde_json::to_string(values).unwrap_or_else(|_| "[]".into())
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
        dqn: serde_json::from_str(&row.dqn)?,
        seconds: row.seconds,
    })
}

impl Engine {
    /// An engine over `store`.
    pub fn new(store: Store, settings: Settings) -> Arc<Engine> {
        let (events, _) = broadcast::channel(1024);
        Arc::new(Engine {
            store,
            settings,
            lock: Mutex::new(()),
            job_ready: Notify::new(),
            events,
            closing: tokio::sync::watch::Sender::new(false),
            counters: Counters::default(),
        })
    }

    /// The store.
    pub fn store(&self) -> &Store {
        &self.store
    }

    /// Live events.
    pub fn subscribe(&self) -> broadcast::Receiver<Event> {
        self.events.subscribe()
    }

    /// Tell long-lived streams that the coordinator is shutting down.
    pub fn close(&self) {
        self.closing.send_replace(true);
    }

    /// Resolves once [`Engine::close`] has been called.
    pub fn closed(&self) -> impl Future<Output = ()> + Send + use<> {
        let mut closing = self.closing.subscribe();
        async move {
            let _ = closing.wait_for(|closed| *closed).await;
        }
    }

    async fn emit(
        &self,
        tx: &mut Tx,
        pending: &mut Vec<Event>,
        experiment: Option<i64>,
        kind: &str,
        data: serde_json::Value,
    ) -> Result<()> {
        let id = q::insert_event(tx, experiment, kind, &data.to_string()).await?;
        pending.push(Event { id, experiment_id: experiment, kind: kind.to_owned(), data });
        Ok(())
    }

    fn publish(&self, events: Vec<Event>) {
        for event in events {
            let _ = self.events.send(event);
        }
    }

    /// Commit a transition, then tell the world: its events go out and waiting claims wake.
    async fn commit(&self, tx: Tx, pending: Vec<Event>) -> Result<()> {
        tx.commit().await?;
        self.publish(pending);
        self.job_ready.notify_waiters();
        Ok(())
    }

    /// After a restart: give leased jobs a fresh lease so live workers can reconnect, and
    /// advance any unfinished experiment that has nothing queued.
    pub async fn recover(&self) -> Result<()> {
        let _guard = self.lock.lock().await;
        let mut tx = self.store.begin().await?;
        q::renew_all_leases(&mut tx, now_ms() + self.settings.lease.as_millis() as i64).await?;
        let mut pending = Vec::new();
        for id in q::unfinished_experiments(&mut tx).await? {
            self.advance(&mut tx, &mut pending, id).await?;
        }
        self.commit(tx, pending).await?;
        Ok(())
    }

    async fn load_sets(&self, tx: &mut Tx, ids: &[i64]) -> Result<Vec<DemonstrationSet>, Refusal> {
        let mut blobs = Vec::new();
        for id in ids {
            match q::demonstration_data(tx, *id).await? {
                Some(bytes) => blobs.push(bytes),
                None => return Err(Refusal::NotFound(format!("no demonstration set {id}"))),
            }
        }
        Ok(parse_sets(&blobs)?)
    }

    /// Launch one experiment (in its own transaction).
    pub async fn launch(&self, launch: Launch) -> Result<i64, Refusal> {
        let _guard = self.lock.lock().await;
        let mut tx = self.store.begin().await.map_err(Refusal::Internal)?;
        let mut pending = Vec::new();
        let id = self.launch_in(&mut tx, &mut pending, &launch, None).await?;
        self.commit(tx, pending).await?;
        Ok(id)
    }

    fn prepare(
        launch: &Launch,
        sets: &[DemonstrationSet],
    ) -> Result<(experiment::ResolvedConfig, Vec<f64>), Refusal> {
        let config = launch.config.resolve(launch.task);
        if launch.demonstrations.is_empty() {
            return Err(Refusal::Unprocessable("demonstrations: give at least one set".into()));
        }
        if config.irl_iterations == 0 && launch.method != Method::Bc {
            return Err(Refusal::Unprocessable("config.irl_iterations must be at least 1".into()));
        }
        if config.dqn_episodes == 0 && launch.method != Method::Bc {
            return Err(Refusal::Unprocessable("config.dqn_episodes must be at least 1".into()));
        }
        let references: Vec<&DemonstrationSet> = sets.iter().collect();
        let expert = experiment::prepare(launch.method, launch.task, &references, &config)
            .map_err(|e| Refusal::Unprocessable(e.to_string()))?;
        Ok((config, expert))
    }

    async fn launch_in(
        &self,
        tx: &mut Tx,
        pending: &mut Vec<Event>,
        launch: &Launch,
        comparison: Option<(i64, &str)>,
    ) -> Result<i64, Refusal> {
        let sets = self.load_sets(tx, &launch.demonstrations).await?;
        let (config, expert) = Self::prepare(launch, &sets)?;
        let config_json =
            serde_json::to_string(&config).map_err(|e| Refusal::Internal(e.into()))?;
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
                demonstrations: &launch.demonstrations,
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
        self.advance(tx, pending, id).await?;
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
        let _guard = self.lock.lock().await;
        let mut tx = self.store.begin().await.map_err(Refusal::Internal)?;
        let mut pending = Vec::new();
        let group = q::insert_comparison(&mut tx, name, &request.to_string()).await?;
        let mut ids = Vec::new();
        for (role, launch) in launches {
            ids.push(self.launch_in(&mut tx, &mut pending, launch, Some((group, role))).await?);
        }
        for (task, cases) in demonstrator_cases {
            let cases_json =
                serde_json::to_string(cases).map_err(|e| Refusal::Internal(e.into()))?;
            let evaluation = q::insert_evaluation(
                &mut tx,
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
            };
            let job = self.queue(&mut tx, None, Some(group), &spec).await?;
            q::set_evaluation_job(&mut tx, evaluation, job).await?;
        }
        self.commit(tx, pending).await?;
        Ok((group, ids))
    }

    async fn queue(
        &self,
        tx: &mut Tx,
        experiment: Option<i64>,
        comparison: Option<i64>,
        spec: &JobSpec,
    ) -> Result<i64> {
        let (iteration, candidate) = match spec {
            JobSpec::TrainIteration { job } => (Some(job.index as i64), Some(job.candidate as i64)),
            _ => (None, None),
        };
        q::insert_job(
            tx,
            &NewJob {
                experiment_id: experiment,
                comparison_id: comparison,
                kind: spec.kind(),
                iteration,
                candidate,
                spec: &serde_json::to_string(spec)?,
                max_attempts: self.settings.max_attempts,
            },
        )
        .await
    }

    /// Rebuild an experiment's loop from the store.
    async fn apprenticeship(
        &self,
        tx: &mut Tx,
        row: &store::ExperimentRow,
    ) -> Result<Apprenticeship> {
        let method: Method = serde_json::from_value(json!(row.method))?;
        let task: Task = row.task.parse().map_err(|_| anyhow!("stored task {}", row.task))?;
        let config: experiment::ResolvedConfig = serde_json::from_str(&row.config)?;
        let expert: Vec<f64> = serde_json::from_str(&row.expert)?;
        let records =
            q::iterations(tx, row.id).await?.iter().map(record_of).collect::<Result<Vec<_>>>()?;
        Ok(Apprenticeship::resume(method, task, config, row.seed as u64, expert, records))
    }

    /// Move an experiment on from wherever it stands: queue its next jobs, record a finished
    /// iteration, select and evaluate its policy, or finish it.
    async fn advance(&self, tx: &mut Tx, pending: &mut Vec<Event>, id: i64) -> Result<()> {
        self.advance_with(tx, pending, id, None).await
    }

    /// [`Engine::advance`], with a training result just taken (and not stored on its job).
    async fn advance_with(
        &self,
        tx: &mut Tx,
        pending: &mut Vec<Event>,
        id: i64,
        fresh: Option<(i64, convert::IterationResult)>,
    ) -> Result<()> {
        let Some(row) = q::experiment(tx, id).await? else { return Ok(()) };
        if row.status != "pending" && row.status != "running" {
            return Ok(());
        }
        let jobs = q::experiment_jobs(tx, id).await?;
        if jobs.iter().any(|j| j.state == "queued" || j.state == "leased") {
            return Ok(());
        }
        // The final evaluation finished: the experiment is done.
        let evaluations = q::evaluations_of(tx, Some(id), None).await?;
        let final_evaluation = evaluations.iter().find(|e| e.purpose == "final");
        if let Some(evaluation) = final_evaluation
            && evaluation.status == "succeeded"
        {
            q::set_status(tx, id, "succeeded", None).await?;
            self.emit(tx, pending, Some(id), "succeeded", json!({})).await?;
            return Ok(());
        }
        // A policy is deployed: evaluate it.
        if q::policy(tx, id).await?.is_some() {
            let Some(evaluation) = final_evaluation else {
                return Err(anyhow!("experiment {id} has no final evaluation"));
            };
            let cases: Vec<TestCase> = serde_json::from_str(&evaluation.cases)?;
            let task: Task = row.task.parse().map_err(|_| anyhow!("stored task"))?;
            let config: experiment::ResolvedConfig = serde_json::from_str(&row.config)?;
            let spec = JobSpec::Evaluate {
                evaluation: evaluation.id,
                task,
                world: Box::new(config.world),
                cases,
            };
            let job = self.queue(tx, Some(id), None, &spec).await?;
            q::set_evaluation_job(tx, evaluation.id, job).await?;
            return Ok(());
        }
        if row.method == "bc" {
            let task: Task = row.task.parse().map_err(|_| anyhow!("stored task"))?;
            let config: experiment::ResolvedConfig = serde_json::from_str(&row.config)?;
            let spec =
                JobSpec::CloneBehaviour { task, config: Box::new(config), seed: row.seed as u64 };
            self.queue(tx, Some(id), None, &spec).await?;
            return Ok(());
        }
        let mut state = self.apprenticeship(tx, &row).await?;
        // Candidates of the next iteration that finished but were not yet recorded.
        if let Some(index) = state.next_index() {
            let done: Vec<&store::JobRow> = jobs
                .iter()
                .filter(|j| {
                    j.kind == "train_iteration"
                        && j.iteration == Some(index as i64)
                        && j.state == "succeeded"
                })
                .collect();
            if done.len() >= state.candidates(index) {
                self.record_iteration(tx, pending, &row, &mut state, &done, fresh).await?;
            }
        }
        match state.next_index() {
            Some(index) => {
                for candidate in 0..state.candidates(index) {
                    let Some(job) = state.job(candidate) else { break };
                    let spec = JobSpec::TrainIteration { job: Box::new(job) };
                    self.queue(tx, Some(id), None, &spec).await?;
                }
            }
            None => {
                let (selected, mixture) = state.select();
                let policy =
                    q::iteration_policy(tx, id, selected as i64).await?.ok_or_else(|| {
                        anyhow!("iteration {selected} of experiment {id} has no policy")
                    })?;
                q::insert_policy(tx, id, selected as i64, &policy).await?;
                let mixture = mixture.map(|m| json_list(&m));
                q::set_selection(tx, id, selected as i64, mixture.as_deref()).await?;
                self.emit(
                    tx,
                    pending,
                    Some(id),
                    "selected",
                    json!({"iteration": selected, "t": state.margin()}),
                )
                .await?;
                Box::pin(self.advance_with(tx, pending, id, None)).await?;
            }
        }
        Ok(())
    }

    async fn record_iteration(
        &self,
        tx: &mut Tx,
        pending: &mut Vec<Event>,
        row: &store::ExperimentRow,
        state: &mut Apprenticeship,
        done: &[&store::JobRow],
        mut fresh: Option<(i64, convert::IterationResult)>,
    ) -> Result<()> {
        let map = FeatureMap::new(state.config().features, state.config().world.camera.height);
        let mut results = Vec::new();
        for job in done {
            let result = match fresh.take_if(|(fresh_job, _)| *fresh_job == job.id) {
                Some((_, result)) => result,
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
            results.push((job.id, iteration_job, result));
        }
        let mus: Vec<&[f64]> = results.iter().map(|(_, _, r)| &r.mu.mean[..]).collect();
        let best = state.best_candidate(&mus).ok_or_else(|| anyhow!("no candidates"))?;
        let (job_id, job, result) = results.swap_remove(best);
        let record = state.record(&job, &result.mu, result.curve, result.seconds).clone();
        let iteration = IterationRow {
            index: record.index as i64,
            t: record.t,
            w: json_list(&record.w),
            mu: json_list(&record.mu),
            mu_std: json_list(&record.mu_std),
            dqn: serde_json::to_string(&record.dqn)?,
            seconds: record.seconds,
        };
        let policy = (job.index > 0).then_some(result.policy.as_slice());
        if !q::insert_iteration(tx, row.id, &iteration, policy, job_id).await? {
            return Err(anyhow!("iteration {} of experiment {} recorded twice", job.index, row.id));
        }
        q::set_learner_state(tx, row.id, &result.learner_state).await?;
        q::clear_results(tx, row.id, job.index as i64).await?;
        let returns = &record.dqn.returns;
        self.emit(
            tx,
            pending,
            Some(row.id),
            "iteration",
            json!({
                "index": record.index, "t": record.t, "seconds": record.seconds,
                "iterations": state.config().irl_iterations, "recorded_at": now_ms(),
                "mean_return": if returns.is_empty() { 0.0 } else { returns.iter().sum::<f64>() / returns.len() as f64 },
            }),
        )
        .await?;
        Ok(())
    }

    /// Lease the next job to a worker, waiting up to `wait` for one.
    pub async fn claim(
        &self,
        worker: &v1::WorkerInfo,
        kinds: &[String],
        wait: Duration,
    ) -> Result<Option<Claimed>> {
        let deadline = tokio::time::Instant::now() + wait;
        loop {
            let notified = self.job_ready.notified();
            if let Some(claimed) = self.try_claim(worker, kinds).await? {
                return Ok(Some(claimed));
            }
            let now = tokio::time::Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            // Wake on a new job, or poll again soon for jobs whose backoff ran out.
            let _ =
                tokio::time::timeout((deadline - now).min(Duration::from_millis(500)), notified)
                    .await;
        }
    }

    async fn try_claim(
        &self,
        worker: &v1::WorkerInfo,
        kinds: &[String],
    ) -> Result<Option<Claimed>> {
        let started = std::time::Instant::now();
        let _guard = self.lock.lock().await;
        let mut tx = self.store.begin().await?;
        q::touch_worker(
            &mut tx,
            &worker.worker_id,
            &worker.host,
            &worker.version,
            i64::from(worker.slots),
        )
        .await?;
        let Some(job) = q::next_queued(&mut tx, kinds).await? else {
            tx.commit().await?;
            return Ok(None);
        };
        let attempt = uuid::Uuid::new_v4().to_string();
        let lease_until = now_ms() + self.settings.lease.as_millis() as i64;
        if !q::lease(&mut tx, job.id, &attempt, &worker.worker_id, lease_until).await? {
            tx.commit().await?;
            return Ok(None);
        }
        q::set_worker_job(&mut tx, &worker.worker_id, Some(job.id)).await?;
        let mut pending = Vec::new();
        if let Some(experiment) = job.experiment_id
            && q::mark_running(&mut tx, experiment).await?
        {
            self.emit(&mut tx, &mut pending, Some(experiment), "running", json!({})).await?;
        }
        let payload = self.payload(&mut tx, &job).await?;
        tx.commit().await?;
        self.publish(pending);
        self.counters.claims.fetch_add(1, Ordering::Relaxed);
        self.counters
            .claim_micros
            .fetch_add(started.elapsed().as_micros() as u64, Ordering::Relaxed);
        Ok(Some(Claimed {
            job: v1::Job {
                job_id: job.id.to_string(),
                attempt_id: attempt,
                lease_deadline_ms: lease_until,
                lease_ms: self.settings.lease.as_millis() as u32,
                payload: Some(payload),
            },
        }))
    }

    async fn payload(&self, tx: &mut Tx, job: &store::JobRow) -> Result<v1::job::Payload> {
        let spec: JobSpec = serde_json::from_str(&job.spec)?;
        Ok(match spec {
            JobSpec::TrainIteration { job: iteration } => {
                let experiment =
                    job.experiment_id.ok_or_else(|| anyhow!("training job without experiment"))?;
                let warm = if iteration.index > 0 && iteration.config.warm_start {
                    q::learner_state(tx, experiment)
                        .await?
                        .ok_or_else(|| anyhow!("experiment {experiment} lost its learner state"))?
                } else {
                    Vec::new()
                };
                v1::job::Payload::TrainIteration(convert::train_iteration(&iteration, warm))
            }
            JobSpec::Evaluate { task, world, cases, .. } => {
                let policy = match job.experiment_id {
                    Some(experiment) => q::policy(tx, experiment)
                        .await?
                        .map(|(_, data)| data)
                        .ok_or_else(|| anyhow!("experiment {experiment} has no policy"))?,
                    None => Vec::new(),
                };
                v1::job::Payload::Evaluate(v1::Evaluate {
                    task: task.name().to_owned(),
                    policy,
                    world_json: serde_json::to_string(&world)?,
                    cases: cases.iter().map(convert::test_case).collect(),
                })
            }
            JobSpec::CloneBehaviour { task, config, seed } => {
                let experiment =
                    job.experiment_id.ok_or_else(|| anyhow!("cloning job without experiment"))?;
                let mut demonstrations = Vec::new();
                for id in q::experiment_demonstrations(tx, experiment).await? {
                    demonstrations.push(
                        q::demonstration_data(tx, id)
                            .await?
                            .ok_or_else(|| anyhow!("demonstration set {id} is gone"))?,
                    );
                }
                v1::job::Payload::CloneBehaviour(v1::CloneBehaviour {
                    task: task.name().to_owned(),
                    config_json: serde_json::to_string(&config)?,
                    seed,
                    demonstrations,
                })
            }
        })
    }

    fn parse_job_id(job: &str) -> Result<i64, WorkerRefusal> {
        store::parse_id(job).ok_or_else(|| WorkerRefusal::NoJob(job.to_owned()))
    }

    /// Extend a lease; returns the new deadline and whether the job was cancelled.
    pub async fn heartbeat(&self, job: &str, attempt: &str) -> Result<(i64, bool), WorkerRefusal> {
        let id = Self::parse_job_id(job)?;
        let _guard = self.lock.lock().await;
        let mut tx = self.store.begin().await?;
        let row = q::job(&mut tx, id).await?.ok_or_else(|| WorkerRefusal::NoJob(job.to_owned()))?;
        if row.current_attempt.as_deref() != Some(attempt) {
            self.counters.stale.fetch_add(1, Ordering::Relaxed);
            return Err(WorkerRefusal::Stale { job: job.to_owned(), attempt: attempt.to_owned() });
        }
        if row.state == "cancelled" {
            return Ok((now_ms(), true));
        }
        let until = now_ms() + self.settings.lease.as_millis() as i64;
        if !q::extend_lease(&mut tx, id, attempt, until).await? {
            self.counters.stale.fetch_add(1, Ordering::Relaxed);
            return Err(WorkerRefusal::Stale { job: job.to_owned(), attempt: attempt.to_owned() });
        }
        let cancelled = match row.experiment_id {
            Some(experiment) => {
                q::experiment(&mut tx, experiment).await?.is_some_and(|e| e.cancel_requested)
            }
            None => false,
        };
        if let Some(worker) = &row.worker_id {
            q::set_worker_job(&mut tx, worker, Some(id)).await?;
        }
        tx.commit().await.map_err(anyhow::Error::from)?;
        Ok((until, cancelled))
    }

    /// Take a job's result; `Ok(true)` when this attempt's result was already stored.
    pub async fn complete(
        &self,
        job: &str,
        attempt: &str,
        result: v1::complete_request::Result,
    ) -> Result<bool, WorkerRefusal> {
        let id = Self::parse_job_id(job)?;
        let started = std::time::Instant::now();
        let _guard = self.lock.lock().await;
        let mut tx = self.store.begin().await?;
        let row = q::job(&mut tx, id).await?.ok_or_else(|| WorkerRefusal::NoJob(job.to_owned()))?;
        if row.current_attempt.as_deref() != Some(attempt) {
            self.counters.stale.fetch_add(1, Ordering::Relaxed);
            return Err(WorkerRefusal::Stale { job: job.to_owned(), attempt: attempt.to_owned() });
        }
        match row.state.as_str() {
            "succeeded" => return Ok(true),
            "cancelled" => {
                q::end_attempt(&mut tx, attempt, "cancelled").await?;
                tx.commit().await.map_err(anyhow::Error::from)?;
                return Ok(false);
            }
            "leased" => {}
            _ => {
                return Err(WorkerRefusal::Stale {
                    job: job.to_owned(),
                    attempt: attempt.to_owned(),
                });
            }
        }
        let mut pending = Vec::new();
        let (seconds, fresh) = self.apply_result(&mut tx, &mut pending, &row, result).await?;
        q::end_attempt(&mut tx, attempt, "succeeded").await?;
        if let Some(worker) = &row.worker_id {
            q::worker_done(&mut tx, worker, seconds).await?;
        }
        if let Some(experiment) = row.experiment_id {
            self.advance_with(&mut tx, &mut pending, experiment, fresh).await?;
        }
        // Counted before the events go out, so a listener that sees them sees the count too.
        self.counters.completions.fetch_add(1, Ordering::Relaxed);
        self.commit(tx, pending).await?;
        self.counters
            .completion_micros
            .fetch_add(started.elapsed().as_micros() as u64, Ordering::Relaxed);
        Ok(false)
    }

    async fn apply_result(
        &self,
        tx: &mut Tx,
        pending: &mut Vec<Event>,
        row: &store::JobRow,
        result: v1::complete_request::Result,
    ) -> Result<(f64, Option<(i64, convert::IterationResult)>), WorkerRefusal> {
        let spec: JobSpec = serde_json::from_str(&row.spec).map_err(anyhow::Error::from)?;
        use v1::complete_request::Result as R;
        match (spec, result) {
            (JobSpec::TrainIteration { job }, R::TrainIteration(message)) => {
                // With one candidate the iteration is recorded in this same transaction, so the
                // result need not be stored on the job; with several it waits for the others,
                // stored as it came (encoded before the conversion takes the message apart).
                let stored = (job.config.candidates > 1).then(|| message.encode_to_vec());
                let map = FeatureMap::new(job.config.features, job.config.world.camera.height);
                let checked = convert::iteration_result(message, map.dimension())
                    .map_err(|e| WorkerRefusal::Invalid(e.0))?;
                if job.index > 0 {
                    abs_core::policy::Policy::from_safetensors(&checked.policy)
                        .map_err(|e| WorkerRefusal::Invalid(format!("policy: {e}")))?;
                }
                q::finish_job(tx, row.id, "succeeded", stored.as_deref(), None).await?;
                let seconds = checked.seconds;
                Ok((seconds, stored.is_none().then_some((row.id, checked))))
            }
            (JobSpec::Evaluate { evaluation, task, cases, .. }, R::Evaluate(message)) => {
                let results = message
                    .cases
                    .iter()
                    .map(convert::result_of_case)
                    .collect::<Result<Vec<CaseResult>, _>>()
                    .map_err(|e| WorkerRefusal::Invalid(e.0))?;
                if results.len() != cases.len() {
                    return Err(WorkerRefusal::Invalid(format!(
                        "{} case results for {} cases",
                        results.len(),
                        cases.len()
                    )));
                }
                let summary = evaluation::summarise(&results);
                q::finish_job(tx, row.id, "succeeded", None, None).await?;
                q::finish_evaluation(
                    tx,
                    evaluation,
                    "succeeded",
                    Some(&serde_json::to_string(&results).map_err(anyhow::Error::from)?),
                )
                .await?;
                self.emit(
                    tx,
                    pending,
                    row.experiment_id,
                    "evaluated",
                    json!({"evaluation": evaluation, "task": task.name(), "comparison": row.comparison_id,
                           "distance_error": summary.distance_error, "radius_error": summary.radius_error,
                           "in_view_rate": summary.in_view_rate}),
                )
                .await?;
                Ok((message.seconds, None))
            }
            (JobSpec::CloneBehaviour { .. }, R::CloneBehaviour(message)) => {
                abs_core::policy::Policy::from_safetensors(&message.policy)
                    .map_err(|e| WorkerRefusal::Invalid(format!("policy: {e}")))?;
                let experiment =
                    row.experiment_id.ok_or_else(|| anyhow!("cloning job without experiment"))?;
                q::finish_job(tx, row.id, "succeeded", None, None).await?;
                q::insert_policy(tx, experiment, 0, &message.policy).await?;
                q::set_selection(tx, experiment, 0, None).await?;
                self.emit(
                    tx,
                    pending,
                    Some(experiment),
                    "selected",
                    json!({"iteration": 0, "accuracy": message.accuracy}),
                )
                .await?;
                Ok((message.seconds, None))
            }
            (spec, _) => Err(WorkerRefusal::Invalid(format!(
                "a {} job needs a {} result",
                spec.kind(),
                spec.kind()
            ))),
        }
    }

    /// A worker gave up on an attempt.
    pub async fn fail(
        &self,
        job: &str,
        attempt: &str,
        error: &str,
        retryable: bool,
    ) -> Result<(), WorkerRefusal> {
        let id = Self::parse_job_id(job)?;
        let _guard = self.lock.lock().await;
        let mut tx = self.store.begin().await?;
        let row = q::job(&mut tx, id).await?.ok_or_else(|| WorkerRefusal::NoJob(job.to_owned()))?;
        if row.current_attempt.as_deref() != Some(attempt) || row.state != "leased" {
            if row.state == "cancelled" && row.current_attempt.as_deref() == Some(attempt) {
                q::end_attempt(&mut tx, attempt, "cancelled").await?;
                tx.commit().await.map_err(anyhow::Error::from)?;
                return Ok(());
            }
            self.counters.stale.fetch_add(1, Ordering::Relaxed);
            return Err(WorkerRefusal::Stale { job: job.to_owned(), attempt: attempt.to_owned() });
        }
        q::end_attempt(&mut tx, attempt, "failed").await?;
        if let Some(worker) = &row.worker_id {
            q::set_worker_job(&mut tx, worker, None).await?;
        }
        let mut pending = Vec::new();
        self.retry_or_fail(&mut tx, &mut pending, &row, error, retryable).await?;
        self.commit(tx, pending).await?;
        self.counters.failures.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }

    async fn retry_or_fail(
        &self,
        tx: &mut Tx,
        pending: &mut Vec<Event>,
        row: &store::JobRow,
        error: &str,
        retryable: bool,
    ) -> Result<()> {
        if retryable && row.attempts < row.max_attempts {
            let factor = 1i64 << (row.attempts - 1).clamp(0, 4);
            let delay = self.settings.backoff.as_millis() as i64 * factor;
            q::requeue(tx, row.id, now_ms() + delay, error).await?;
            self.emit(
                tx,
                pending,
                row.experiment_id,
                "retry",
                json!({"job": row.id.to_string(), "attempt": row.attempts, "error": error, "delay_ms": delay}),
            )
            .await?;
            return Ok(());
        }
        let reason = format!(
            "job {} ({}) failed after {} attempt(s): {error}",
            row.id, row.kind, row.attempts
        );
        q::finish_job(tx, row.id, "failed", None, Some(error)).await?;
        let mut fails_experiment = true;
        if let Some(evaluation) = Self::evaluation_of(row) {
            q::finish_evaluation(tx, evaluation, "failed", None).await?;
            // An evaluation asked for after the fact fails alone.
            fails_experiment =
                q::evaluation(tx, evaluation).await?.is_none_or(|e| e.purpose != "request");
        }
        if let Some(experiment) = row.experiment_id
            && fails_experiment
        {
            q::cancel_jobs(tx, experiment).await?;
            q::set_status(tx, experiment, "failed", Some(&reason)).await?;
            self.emit(tx, pending, Some(experiment), "failed", json!({"reason": reason})).await?;
        }
        Ok(())
    }

    fn evaluation_of(row: &store::JobRow) -> Option<i64> {
        match serde_json::from_str::<JobSpec>(&row.spec) {
            Ok(JobSpec::Evaluate { evaluation, .. }) => Some(evaluation),
            _ => None,
        }
    }

    /// Re-queue (or fail) every job whose lease ran out; returns how many.
    pub async fn sweep(&self) -> Result<usize> {
        let _guard = self.lock.lock().await;
        let mut tx = self.store.begin().await?;
        let expired = q::expired_leases(&mut tx, now_ms()).await?;
        let mut pending = Vec::new();
        for row in &expired {
            if let Some(attempt) = &row.current_attempt {
                q::end_attempt(&mut tx, attempt, "expired").await?;
            }
            if let Some(worker) = &row.worker_id {
                q::set_worker_job(&mut tx, worker, None).await?;
            }
            let error =
                format!("the lease of worker {} ran out", row.worker_id.as_deref().unwrap_or("?"));
            self.retry_or_fail(&mut tx, &mut pending, row, &error, true).await?;
        }
        tx.commit().await?;
        self.publish(pending);
        if !expired.is_empty() {
            self.counters.expired.fetch_add(expired.len() as u64, Ordering::Relaxed);
            self.job_ready.notify_waiters();
        }
        Ok(expired.len())
    }

    /// Run the sweeper until the process ends.
    pub async fn run_sweeper(self: Arc<Engine>) {
        let mut interval = tokio::time::interval(self.settings.sweep);
        loop {
            interval.tick().await;
            if let Err(error) = self.sweep().await {
                tracing::warn!("lease sweep failed: {error:#}");
            }
        }
    }

    /// Cancel an experiment. Returns its status after the call.
    pub async fn cancel(&self, id: i64) -> Result<String, Refusal> {
        let _guard = self.lock.lock().await;
        let mut tx = self.store.begin().await.map_err(Refusal::Internal)?;
        let row = q::experiment(&mut tx, id)
            .await?
            .ok_or_else(|| Refusal::NotFound(format!("no experiment {id}")))?;
        if row.status != "pending" && row.status != "running" {
            return Ok(row.status);
        }
        let mut pending = Vec::new();
        q::request_cancel(&mut tx, id).await?;
        q::cancel_jobs(&mut tx, id).await?;
        q::set_status(&mut tx, id, "cancelled", Some("cancelled on request")).await?;
        self.emit(&mut tx, &mut pending, Some(id), "cancelled", json!({})).await?;
        tx.commit().await.map_err(|e| Refusal::Internal(e.into()))?;
        self.publish(pending);
        Ok("cancelled".into())
    }

    /// Evaluate an experiment's policy on `cases`; waits up to `wait` for the result and
    /// returns the evaluation id (and its row once finished).
    pub async fn evaluate(
        &self,
        experiment: i64,
        cases: Vec<TestCase>,
        wait: Duration,
    ) -> Result<(i64, Option<store::EvaluationRow>), Refusal> {
        let mut events = self.subscribe();
        let evaluation = {
            let _guard = self.lock.lock().await;
            let mut tx = self.store.begin().await.map_err(Refusal::Internal)?;
            let row = q::experiment(&mut tx, experiment)
                .await?
                .ok_or_else(|| Refusal::NotFound(format!("no experiment {experiment}")))?;
            if q::policy(&mut tx, experiment).await?.is_none() {
                return Err(Refusal::Conflict(format!(
                    "experiment {experiment} has no policy yet (status {})",
                    row.status
                )));
            }
            let task: Task = row.task.parse().map_err(|_| anyhow!("stored task"))?;
            for (index, case) in cases.iter().enumerate() {
                case.choice(task)
                    .map_err(|e| Refusal::Unprocessable(format!("cases[{index}]: {e}")))?;
            }
            let config: experiment::ResolvedConfig =
                serde_json::from_str(&row.config).map_err(|e| Refusal::Internal(e.into()))?;
            let cases_json =
                serde_json::to_string(&cases).map_err(|e| Refusal::Internal(e.into()))?;
            let evaluation = q::insert_evaluation(
                &mut tx,
                Some(experiment),
                None,
                task.name(),
                "policy",
                "request",
                &cases_json,
            )
            .await?;
            let spec = JobSpec::Evaluate { evaluation, task, world: Box::new(config.world), cases };
            let job = self.queue(&mut tx, Some(experiment), None, &spec).await?;
            q::set_evaluation_job(&mut tx, evaluation, job).await?;
            tx.commit().await.map_err(|e| Refusal::Internal(e.into()))?;
            evaluation
        };
        self.job_ready.notify_waiters();
        let deadline = tokio::time::Instant::now() + wait;
        loop {
            let row = self.evaluation(evaluation).await?;
            if row.as_ref().is_some_and(|r| r.status != "pending") {
                return Ok((evaluation, row));
            }
            let now = tokio::time::Instant::now();
            if now >= deadline {
                return Ok((evaluation, None));
            }
            let _ = tokio::time::timeout(
                (deadline - now).min(Duration::from_millis(500)),
                events.recv(),
            )
            .await;
        }
    }

    /// One evaluation.
    pub async fn evaluation(&self, id: i64) -> Result<Option<store::EvaluationRow>> {
        let mut tx = self.store.begin().await?;
        let row = q::evaluation(&mut tx, id).await?;
        tx.commit().await?;
        Ok(row)
    }
}
