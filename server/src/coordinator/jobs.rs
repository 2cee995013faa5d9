//! Jobs and leases: claims (`SKIP LOCKED` on Postgres), heartbeats, completions, failures and
//! releases, fenced by attempt, and the lease sweep. Every write is conditional on the job's
//! state and attempt, so any replica can answer any call of any attempt and any number of
//! sweepers can run at once.
//!
//! Lock order: the experiment row, then its jobs. A claim is the one transaction that finds
//! its job first; it takes the experiment's lock only if nobody holds it (`SKIP LOCKED`) and
//! otherwise tries another job, so it never waits in the wrong order.

use std::pin::Pin;
use std::sync::atomic::Ordering;
use std::time::Duration;

use abs_core::evaluation::{self, CaseResult};
use abs_core::features::FeatureMap;
use abs_core::verify;
use abs_proto::convert;
use abs_proto::v1;
use anyhow::{Result, anyhow};
use prost::Message;
use serde_json::json;

use super::events::{JOB_KINDS, Pending, kind_index};
use super::machine::Fresh;
use super::store::{self, JobRow, Tx, q, studies};
use super::{Claimed, Engine, JobSpec, WorkerRefusal};

/// How often a waiting claim looks at the queue even when nothing woke it (jobs whose retry
/// delay ran out, and notifications that were lost).
const CLAIM_POLL: Duration = Duration::from_secs(1);

/// Claims that find their experiment locked try this many other jobs before waiting.
const CLAIM_TRIES: usize = 4;

/// Deltas a stored learner state may be from a whole one: the one that would be this deep is
/// composed and stored whole instead. The combined task's state at the paper's settings is
/// 8.1 MB and each delta about 2.4 MB; making a state whole costs the coordinator some 30 ms,
/// so at this depth about 4 ms a completion, and a chain holds at most about three whole
/// states' worth (`abs bench control-plane`; BENCHMARKS.md, "Learner states as deltas in a
/// directory").
pub const MAX_DELTA_DEPTH: i64 = 8;

/// The SHA-256 of a lease key, as stored: the key itself is known only to the worker that
/// claimed the attempt.
fn key_hash(key: &str) -> String {
    use sha2::{Digest, Sha256};
    Sha256::digest(key.as_bytes()).iter().map(|b| format!("{b:02x}")).collect()
}

/// What a worker says when it asks for work.
pub struct ClaimRequest<'a> {
    /// Who it is.
    pub worker: &'a v1::WorkerInfo,
    /// The job kinds it runs (empty: all).
    pub kinds: &'a [String],
    /// What it can train on: its native kernel, and tch's kernel and device if it has tch.
    pub offer: q::Offer<'a>,
    /// Attempts whose learner states it holds.
    pub held_states: &'a [String],
    /// Its capabilities as reported, for the workers page.
    pub capabilities: &'a serde_json::Value,
}

/// Lock a job for a transition in the one order every transition takes: its experiment's row
/// (`experiment`, read beforehand: a job's experiment never changes), then the job's row.
async fn lock_job(
    tx: &mut Tx,
    job: i64,
    experiment: Option<i64>,
) -> Result<(Option<store::ExperimentRow>, Option<JobRow>)> {
    let experiment = match experiment {
        Some(experiment) => q::lock_experiment(tx, experiment).await?,
        None => None,
    };
    Ok((experiment, q::lock_job(tx, job).await?))
}

fn evaluation_of(row: &JobRow) -> Option<i64> {
    match serde_json::from_str::<JobSpec>(&row.spec) {
        Ok(JobSpec::Evaluate { evaluation, .. }) => Some(evaluation),
        _ => None,
    }
}

/// How an attempt ended without a result.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ending {
    /// Given back unfinished by a worker shutting down: queued again, no failure.
    Released,
    /// The worker reported a failure (`retryable`: worth trying again).
    Failed {
        /// Whether another attempt may succeed.
        retryable: bool,
    },
    /// The coordinator refused the worker's result.
    Refused,
    /// The coordinator could not build the job's message (no fault of the worker).
    Unbuilt,
}

impl Ending {
    /// Whether the ending counts against the worker that held the attempt.
    fn blames_worker(self) -> bool {
        matches!(self, Ending::Failed { .. } | Ending::Refused)
    }

    fn retryable(self) -> bool {
        match self {
            Ending::Failed { retryable } => retryable,
            Ending::Released | Ending::Refused | Ending::Unbuilt => true,
        }
    }
}

/// A quarantine's first length and its longest (each doubles the one before).
pub const QUARANTINE: (Duration, Duration) = (Duration::from_secs(30), Duration::from_secs(1800));

impl Engine {
    /// Lease the next job to a worker, waiting up to `wait` for one. Waiting costs no write:
    /// the claim sleeps until a job of one of its kinds is queued on any replica (or a poll
    /// interval passes).
    pub async fn claim(
        &self,
        request: &ClaimRequest<'_>,
        wait: Duration,
    ) -> Result<Option<Claimed>> {
        self.touch_worker(request).await;
        let deadline = tokio::time::Instant::now() + wait;
        let kinds: Vec<usize> = if request.kinds.is_empty() {
            (0..JOB_KINDS.len()).collect()
        } else {
            request.kinds.iter().filter_map(|kind| kind_index(kind)).collect()
        };
        let closed = self.closed();
        tokio::pin!(closed);
        loop {
            let mut wakes: Vec<Pin<Box<tokio::sync::futures::Notified<'_>>>> =
                kinds.iter().map(|index| Box::pin(self.fanout.ready(*index).notified())).collect();
            for wake in &mut wakes {
                wake.as_mut().enable();
            }
            if let Some(claimed) = self.try_claim(request).await? {
                return Ok(Some(claimed));
            }
            let now = tokio::time::Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            let nap = tokio::time::sleep((deadline - now).min(CLAIM_POLL));
            if wakes.is_empty() {
                tokio::select! {
                    () = nap => {}
                    () = &mut closed => return Ok(None),
                }
            } else {
                tokio::select! {
                    _ = futures_util::future::select_all(wakes) => {}
                    () = nap => {}
                    () = &mut closed => return Ok(None),
                }
            }
        }
    }

    async fn touch_worker(&self, request: &ClaimRequest<'_>) {
        if !self.presence_due(&request.worker.worker_id) {
            return;
        }
        let worker = request.worker;
        let write = async {
            let mut tx = self.store.write().await?;
            q::touch_worker(
                &mut tx,
                &worker.worker_id,
                &worker.host,
                &worker.version,
                i64::from(worker.slots),
                &request.capabilities.to_string(),
            )
            .await?;
            tx.commit().await
        };
        if let Err(error) = write.await {
            tracing::debug!(error = %format!("{error:#}"), "cannot record a worker's presence");
        }
    }

    async fn try_claim(&self, request: &ClaimRequest<'_>) -> Result<Option<Claimed>> {
        let worker = &request.worker.worker_id;
        // A plain read first: an idle worker's poll writes nothing.
        self.counters.claim_polls.fetch_add(1, Ordering::Relaxed);
        if !self.store.any_claimable(worker, request.offer, request.kinds).await? {
            return Ok(None);
        }
        let mut skipped = Vec::new();
        for _ in 0..CLAIM_TRIES {
            let started = std::time::Instant::now();
            let mut tx = self.store.write().await?;
            let Some(job) =
                q::claim_candidate(&mut tx, worker, request.offer, request.kinds, &skipped).await?
            else {
                tx.commit().await?;
                return Ok(None);
            };
            if let Some(experiment) = job.experiment_id
                && !q::try_lock_experiment(&mut tx, experiment).await?
            {
                // A transition of its experiment is under way; leave the job to it.
                skipped.push(job.id);
                continue;
            }
            // Pinned under the experiment's lock: the candidate was read before it, and another
            // claim may have pinned the experiment to another kernel in between.
            let mut learner = None;
            // Whether the experiment may still be pending (a training claim read its status).
            let mut maybe_pending = true;
            if let Some(experiment) = job.experiment_id
                && job.kind == "train_iteration"
            {
                let pinned = q::pin_kernel(&mut tx, experiment, request.offer).await?;
                let mine = request.offer.kernel_for(pinned.backend.as_deref());
                if pinned.kernel.as_deref().is_some_and(|kernel| kernel != mine) {
                    skipped.push(job.id);
                    continue;
                }
                learner = Some(pinned.learner_attempt);
                maybe_pending = pinned.status.as_deref() == Some("pending");
            }
            let attempt = uuid::Uuid::new_v4().to_string();
            // The attempt's secret: only this claim's reply carries it.
            let key = format!("{}{}", uuid::Uuid::new_v4().simple(), uuid::Uuid::new_v4().simple());
            let lease_ms = self.settings.lease.as_millis() as i64;
            let Some(lease_until) =
                q::lease(&mut tx, job.id, &attempt, worker, lease_ms, &key_hash(&key)).await?
            else {
                skipped.push(job.id);
                continue;
            };
            let mut pending = Pending::default();
            if let Some(experiment) = job.experiment_id
                && maybe_pending
                && q::mark_running(&mut tx, experiment).await?
            {
                self.emit(&mut tx, &mut pending, Some(experiment), "running", json!({})).await?;
            }
            // The payload (megabytes of learner state, a policy, demonstrations) is read before
            // the commit, so the reply is ready the moment the lease exists: a claim whose
            // handler is dropped (the worker's deadline) before its commit leases nothing. One
            // dropped after it, or a reply lost on the way, leaves a lease no worker
            // acknowledges, which runs out without counting as a failure.
            let payload = self.payload(&mut tx, &job, request.held_states, learner).await;
            self.commit(tx, pending).await?;
            self.counters.claims.fetch_add(1, Ordering::Relaxed);
            tracing::info!(
                experiment = job.experiment_id,
                job = job.id,
                %attempt,
                worker = %worker,
                kind = %job.kind,
                number = job.attempts + 1,
                "leased"
            );
            self.counters
                .claim_micros
                .fetch_add(started.elapsed().as_micros() as u64, Ordering::Relaxed);
            return match payload {
                Ok(payload) => Ok(Some(Claimed {
                    job: v1::Job {
                        job_id: job.id.to_string(),
                        attempt_id: attempt,
                        lease_deadline_ms: lease_until,
                        lease_ms: lease_ms as u32,
                        lease_key: key,
                        payload: Some(payload),
                    },
                })),
                Err(error) => {
                    let message = format!("the coordinator could not build the job: {error:#}");
                    tracing::error!(job = job.id, %message);
                    let _ = self
                        .fail(&job.id.to_string(), &attempt, None, &message, Ending::Unbuilt)
                        .await;
                    Ok(None)
                }
            };
        }
        Ok(None)
    }

    /// A leased job's message, read in the claim's transaction; `learner` is the experiment's
    /// learner attempt where the claim read it already.
    async fn payload(
        &self,
        tx: &mut Tx,
        job: &JobRow,
        held: &[String],
        learner: Option<Option<String>>,
    ) -> Result<v1::job::Payload> {
        let spec: JobSpec = serde_json::from_str(&job.spec)?;
        let payload = match spec {
            JobSpec::TrainIteration { job: iteration } => {
                let experiment =
                    job.experiment_id.ok_or_else(|| anyhow!("training job without experiment"))?;
                let (warm, reference) = if iteration.index > 0 && iteration.config.warm_start {
                    let learner_attempt = match learner {
                        Some(attempt) => attempt,
                        None => {
                            q::experiment(tx, experiment)
                                .await?
                                .ok_or_else(|| anyhow!("experiment {experiment} is gone"))?
                                .learner_attempt
                        }
                    };
                    match learner_attempt {
                        Some(attempt) if held.contains(&attempt) => {
                            self.counters.states_reused.fetch_add(1, Ordering::Relaxed);
                            (Vec::new(), attempt)
                        }
                        attempt => {
                            let bytes = match attempt.as_deref() {
                                Some(attempt) => {
                                    let links = q::learner_chain(tx, attempt).await?;
                                    self.compose(links, &iteration.config.dqn).await?
                                }
                                None => q::legacy_learner_state(tx, experiment).await?,
                            }
                            .ok_or_else(|| {
                                anyhow!("experiment {experiment} lost its learner state")
                            })?;
                            self.counters.states_sent.fetch_add(1, Ordering::Relaxed);
                            (bytes, attempt.unwrap_or_default())
                        }
                    }
                } else {
                    (Vec::new(), String::new())
                };
                v1::job::Payload::TrainIteration(convert::train_iteration(
                    &iteration, warm, reference,
                ))
            }
            JobSpec::Evaluate { task, world, cases, demonstrator, .. } => {
                // An empty policy: the worker flies the demonstrator.
                let policy = match job.experiment_id {
                    Some(_) if demonstrator => Vec::new(),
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
        };
        Ok(payload)
    }

    fn parse_job_id(job: &str) -> Result<i64, WorkerRefusal> {
        store::parse_id(job).ok_or_else(|| WorkerRefusal::NoJob(job.to_owned()))
    }

    fn not_yours(&self, job: &str, attempt: &str) -> WorkerRefusal {
        self.counters.stale.fetch_add(1, Ordering::Relaxed);
        tracing::warn!(job, attempt, "a call for an attempt without its lease key was refused");
        WorkerRefusal::NotYours { job: job.to_owned(), attempt: attempt.to_owned() }
    }

    fn stale(&self, job: &str, attempt: &str) -> WorkerRefusal {
        self.counters.stale.fetch_add(1, Ordering::Relaxed);
        WorkerRefusal::Stale { job: job.to_owned(), attempt: attempt.to_owned() }
    }

    /// A heartbeat: extends the lease (when a third of it has passed, so frequent heartbeats
    /// mostly read) and says whether the job was cancelled. Returns the lease's end.
    pub async fn heartbeat(
        &self,
        job: &str,
        attempt: &str,
        key: &str,
    ) -> Result<(i64, bool), WorkerRefusal> {
        let id = Self::parse_job_id(job)?;
        let lease = self.settings.lease.as_millis() as i64;
        let mut tx = self.store.write().await?;
        let found =
            q::heartbeat(&mut tx, id, attempt, &key_hash(key), lease, lease * 2 / 3).await?;
        if found.as_ref().is_some_and(|beat| !beat.owned) {
            tx.commit().await?;
            return Err(self.not_yours(job, attempt));
        }
        let Some(beat) = found else {
            let exists = q::job(&mut tx, id).await?.is_some();
            tx.commit().await?;
            return Err(if exists {
                self.stale(job, attempt)
            } else {
                WorkerRefusal::NoJob(job.to_owned())
            });
        };
        if let Some(worker) = beat.worker.as_deref().filter(|w| self.presence_due(w)) {
            q::seen_worker(&mut tx, worker).await?;
        }
        tx.commit().await?;
        Ok((beat.lease_until, beat.cancelled))
    }

    /// Take a job's result; `Ok(true)` when this attempt's result was already stored.
    pub async fn complete(
        &self,
        job: &str,
        attempt: &str,
        key: &str,
        result: v1::complete_request::Result,
    ) -> Result<bool, WorkerRefusal> {
        let key = key_hash(key);
        let id = Self::parse_job_id(job)?;
        let started = std::time::Instant::now();
        // An unlocked look first, so a stale or repeated completion is answered without
        // checking or storing its result.
        let seen = self.store.job(id).await?.ok_or_else(|| WorkerRefusal::NoJob(job.to_owned()))?;
        if seen.current_attempt.as_deref() != Some(attempt) {
            return Err(self.stale(job, attempt));
        }
        if !seen.key_matches(&key) {
            return Err(self.not_yours(job, attempt));
        }
        match seen.state.as_str() {
            "succeeded" => return Ok(true),
            "leased" | "cancelled" => {}
            _ => return Err(self.stale(job, attempt)),
        }
        // Check the result and store the learner state with no lock held (a cancelled job's
        // result is not wanted).
        let checked = if seen.state == "leased" {
            match self.check_result(&seen, attempt, result).await {
                Ok(checked) => Some(checked),
                Err(WorkerRefusal::Invalid(reason)) => {
                    // A result that does not fit its job is this attempt's failure, with the
                    // reason (retried like any failure, up to the job's allowance); nothing of
                    // it is stored.
                    let error = format!("the coordinator refused the result: {reason}");
                    tracing::warn!(job = id, %attempt, %error, "result refused");
                    match self.fail(job, attempt, None, &error, Ending::Refused).await {
                        Ok(()) | Err(WorkerRefusal::Stale { .. } | WorkerRefusal::NoJob(_)) => {}
                        Err(other) => return Err(other),
                    }
                    return Err(WorkerRefusal::Invalid(reason));
                }
                Err(other) => return Err(other),
            }
        } else {
            None
        };
        let mut tx = self.store.write().await?;
        let (experiment, row) = lock_job(&mut tx, id, seen.experiment_id).await?;
        let Some(row) = row else {
            drop(tx);
            self.forget_state(attempt).await;
            return Err(WorkerRefusal::NoJob(job.to_owned()));
        };
        if row.current_attempt.as_deref() != Some(attempt) || !row.key_matches(&key) {
            drop(tx);
            self.forget_state(attempt).await;
            return Err(self.stale(job, attempt));
        }
        match row.state.as_str() {
            "succeeded" => return Ok(true),
            "cancelled" => {
                q::end_attempt(&mut tx, attempt, "cancelled").await?;
                tx.commit().await?;
                self.forget_state(attempt).await;
                return Ok(false);
            }
            "leased" if checked.is_some() => {}
            _ => {
                drop(tx);
                self.forget_state(attempt).await;
                return Err(self.stale(job, attempt));
            }
        }
        let Some(checked) = checked else { return Err(self.stale(job, attempt)) };
        let mut pending = Pending::default();
        let accepted = async {
            let fresh = self.apply_result(&mut tx, &mut pending, &row, attempt, checked).await?;
            let took = q::end_attempt(&mut tx, attempt, "succeeded").await?;
            if let Some(worker) = &row.worker_id {
                q::clear_strikes(&mut tx, worker).await?;
            }
            if let Some(experiment) = &experiment {
                self.advance(&mut tx, &mut pending, experiment, fresh).await?;
            }
            Ok::<_, WorkerRefusal>(took)
        }
        .await;
        let took = match accepted {
            Ok(took) => took,
            Err(error) => {
                // Nothing of the result was kept: neither is its learner state.
                drop(tx);
                self.forget_state(attempt).await;
                return Err(error);
            }
        };
        // Counted before the events go out, so a listener that sees them sees the count too.
        self.counters.completions.fetch_add(1, Ordering::Relaxed);
        if let Err(error) = self.commit(tx, pending).await {
            self.forget_state(attempt).await;
            return Err(error.into());
        }
        if let Some(took) = took {
            self.latencies.jobs.observe(
                format!("kind=\"{}\"", crate::metrics::label(&row.kind)),
                Duration::from_millis(took.max(0) as u64),
            );
        }
        self.counters
            .completion_micros
            .fetch_add(started.elapsed().as_micros() as u64, Ordering::Relaxed);
        Ok(false)
    }

    /// The whole learner state a chain of stored links makes (none for an empty chain): the
    /// first link's bytes, with every delta after it composed on, off the async runtime.
    async fn compose(
        &self,
        links: Vec<q::StateLink>,
        config: &abs_core::learner::DqnConfig,
    ) -> Result<Option<Vec<u8>>> {
        if links.is_empty() {
            return Ok(None);
        }
        let mut parts = self.store.chain_bytes(links).await?;
        if parts.len() == 1 {
            return Ok(parts.pop());
        }
        let config = config.clone();
        let whole = tokio::task::spawn_blocking(move || {
            let deltas: Vec<&[u8]> = parts[1..].iter().map(Vec::as_slice).collect();
            abs_core::learner::Dqn::compose(&config, &parts[0], &deltas)
        })
        .await
        .map_err(|e| anyhow!("composing a learner state: {e}"))??;
        Ok(Some(whole))
    }

    /// Store an attempt's learner state (whole, or a delta onto `base`'s); a delta that makes
    /// its chain [`MAX_DELTA_DEPTH`] long is composed and stored whole in its place, so no chain
    /// grows longer and the ones it ends can go.
    async fn store_state(
        &self,
        attempt: &str,
        job: i64,
        experiment: i64,
        state: Vec<u8>,
        base: Option<&str>,
        config: &abs_core::learner::DqnConfig,
    ) -> Result<(), WorkerRefusal> {
        let Some(depth) =
            self.store.insert_learner_state(attempt, job, experiment, state, base).await?
        else {
            return Err(WorkerRefusal::Invalid(format!(
                "learner_state_base: the learner state is a delta onto attempt {:?}, which \
                 is not the state this experiment's iteration warm-started from",
                base.unwrap_or_default()
            )));
        };
        if depth >= MAX_DELTA_DEPTH {
            let links = {
                let mut tx = self.store.read().await?;
                let links = q::learner_chain(&mut tx, attempt).await?;
                tx.commit().await?;
                links
            };
            if let Some(whole) = self.compose(links, config).await? {
                self.store.make_whole(attempt, whole).await?;
                self.counters.states_made_whole.fetch_add(1, Ordering::Relaxed);
            }
        }
        Ok(())
    }

    async fn forget_state(&self, attempt: &str) {
        if let Err(error) = self.store.delete_learner_state(attempt).await {
            tracing::debug!(error = %format!("{error:#}"), "cannot drop a refused learner state");
        }
    }

    /// Check a result against its job (shapes, the policy's bytes) and store its learner state,
    /// outside any transaction.
    async fn check_result(
        &self,
        row: &JobRow,
        attempt: &str,
        result: v1::complete_request::Result,
    ) -> Result<Checked, WorkerRefusal> {
        use v1::complete_request::Result as R;
        let spec: JobSpec = serde_json::from_str(&row.spec).map_err(anyhow::Error::from)?;
        match (spec, result) {
            (JobSpec::TrainIteration { job }, R::TrainIteration(mut message)) => {
                let state = std::mem::take(&mut message.learner_state);
                let base = std::mem::take(&mut message.learner_state_base);
                // With several candidates the result waits on its job for the others (without
                // its learner state, which has its own table).
                let stored = (job.config.candidates > 1).then(|| message.encode_to_vec());
                let map = FeatureMap::new(job.config.features, job.config.world.camera.height);
                let dimension = map.dimension();
                // Every number is checked before anything is stored: off the async runtime
                // (a learner state is megabytes).
                let weights = job.weights.clone();
                let dqn = job.config.dqn.clone();
                let trained = job.index > 0;
                let (checked, state) = tokio::task::spawn_blocking(move || {
                    let invalid = WorkerRefusal::Invalid;
                    let checked =
                        convert::iteration_result(message, dimension).map_err(|e| invalid(e.0))?;
                    verify::iteration(
                        &job,
                        &checked.mu,
                        &checked.mu_by_kind,
                        &checked.curve,
                        checked.epsilon,
                        checked.seconds,
                    )
                    .map_err(invalid)?;
                    if job.index > 0 {
                        verify::policy(&checked.policy, job.task, &job.config).map_err(invalid)?;
                    }
                    let delta = abs_core::learner::Dqn::format_of(&state)
                        == Some(abs_core::learner::StateFormat::Delta);
                    match (state.is_empty(), delta, base.is_empty()) {
                        (true, _, true) => {}
                        (true, _, false) => {
                            return Err(invalid(
                                "learner_state_base names a state, but no \
                                learner state came"
                                    .into(),
                            ));
                        }
                        (false, true, false) => {
                            verify::learner_delta(&state, job.task, &job.config, &weights)
                                .map_err(invalid)?;
                        }
                        (false, true, true) => {
                            return Err(invalid(
                                "the learner state is a delta, and \
                                learner_state_base names no state it applies to"
                                    .into(),
                            ));
                        }
                        (false, false, true) => {
                            verify::learner_state(&state, job.task, &job.config)
                                .map_err(invalid)?;
                        }
                        (false, false, false) => {
                            return Err(invalid(
                                "learner_state_base names a state, but the \
                                learner state is whole"
                                    .into(),
                            ));
                        }
                    }
                    Ok::<_, WorkerRefusal>((checked, (state, base)))
                })
                .await
                .map_err(|e| anyhow!("checking a result: {e}"))??;
                let (state, base) = state;
                let mut checked = checked;
                // A policy recorded from the result in hand goes to its file now, with no lock
                // held (with several candidates it is written when its iteration is recorded).
                if stored.is_none() && trained {
                    let policy = std::mem::take(&mut checked.policy);
                    checked.policy = self.store.put_policy(attempt, policy).await?;
                }
                if let Some(experiment) = row.experiment_id
                    && !state.is_empty()
                {
                    let base = (!base.is_empty()).then_some(base.as_str());
                    if base.is_some() {
                        self.counters.state_deltas.fetch_add(1, Ordering::Relaxed);
                    }
                    self.store_state(attempt, row.id, experiment, state, base, &dqn).await?;
                }
                Ok(Checked::Train { result: Box::new(checked), stored })
            }
            (JobSpec::Evaluate { evaluation, task, cases, .. }, R::Evaluate(message)) => {
                let results = tokio::task::spawn_blocking(move || {
                    let results = message
                        .cases
                        .iter()
                        .map(convert::result_of_case)
                        .collect::<Result<Vec<CaseResult>, _>>()
                        .map_err(|e| WorkerRefusal::Invalid(e.0))?;
                    verify::evaluation(task, &cases, &results).map_err(WorkerRefusal::Invalid)?;
                    Ok::<_, WorkerRefusal>(results)
                })
                .await
                .map_err(|e| anyhow!("checking a result: {e}"))??;
                Ok(Checked::Evaluate { evaluation, task, results })
            }
            (JobSpec::CloneBehaviour { task, config, .. }, R::CloneBehaviour(message)) => {
                let message = tokio::task::spawn_blocking(move || {
                    verify::policy(&message.policy, task, &config)
                        .and_then(|_| verify::cloning(message.accuracy, message.seconds))
                        .map_err(WorkerRefusal::Invalid)?;
                    Ok::<_, WorkerRefusal>(message)
                })
                .await
                .map_err(|e| anyhow!("checking a result: {e}"))??;
                Ok(Checked::Clone { policy: message.policy, accuracy: message.accuracy })
            }
            (spec, _) => Err(WorkerRefusal::Invalid(format!(
                "a {} job needs a {} result",
                spec.kind(),
                spec.kind()
            ))),
        }
    }

    async fn apply_result(
        &self,
        tx: &mut Tx,
        pending: &mut Pending,
        row: &JobRow,
        attempt: &str,
        checked: Checked,
    ) -> Result<Option<Fresh>, WorkerRefusal> {
        match checked {
            Checked::Train { result, stored } => {
                if !q::finish_job(tx, row.id, attempt, "succeeded", stored.as_deref(), None).await?
                {
                    return Err(self.stale(&row.id.to_string(), attempt));
                }
                // With one candidate the iteration is recorded in this transaction from the
                // result in hand.
                Ok(stored.is_none().then_some(Fresh { job: row.id, result: *result }))
            }
            Checked::Evaluate { evaluation, task, results } => {
                let summary = evaluation::summarise(&results, evaluation::ErrorSteps::InView);
                if !q::finish_job(tx, row.id, attempt, "succeeded", None, None).await? {
                    return Err(self.stale(&row.id.to_string(), attempt));
                }
                q::finish_evaluation(
                    tx,
                    evaluation,
                    "succeeded",
                    Some(&serde_json::to_string(&results).map_err(anyhow::Error::from)?),
                )
                .await?;
                self.record_figures(tx, evaluation, &summary, &results).await?;
                self.emit(
                    tx,
                    pending,
                    row.experiment_id,
                    "evaluated",
                    json!({"evaluation": evaluation, "task": task.name(), "comparison": row.comparison_id,
                           "distance_error": summary.distance_error, "radius_error": summary.radius_error,
                           "in_view_rate": summary.in_view_rate, "lost_steps": summary.lost_steps,
                           "steps": summary.steps}),
                )
                .await?;
                Ok(None)
            }
            Checked::Clone { policy, accuracy } => {
                let experiment =
                    row.experiment_id.ok_or_else(|| anyhow!("cloning job without experiment"))?;
                if !q::finish_job(tx, row.id, attempt, "succeeded", None, None).await? {
                    return Err(self.stale(&row.id.to_string(), attempt));
                }
                q::insert_policy(tx, experiment, 0, &policy).await?;
                q::set_selection(tx, experiment, 0, None).await?;
                self.emit(
                    tx,
                    pending,
                    Some(experiment),
                    "selected",
                    json!({"iteration": 0, "accuracy": accuracy}),
                )
                .await?;
                Ok(None)
            }
        }
    }

    /// Store the figures a sweep groups of a finished final or demonstrator evaluation.
    async fn record_figures(
        &self,
        tx: &mut Tx,
        evaluation: i64,
        summary: &evaluation::AgentSummary,
        results: &[CaseResult],
    ) -> Result<()> {
        let Some(row) = q::evaluation(tx, evaluation).await? else { return Ok(()) };
        let (role, seed, comparison) = match (row.purpose.as_str(), row.experiment_id) {
            ("final", Some(experiment)) => {
                let Some(experiment) = q::experiment(tx, experiment).await? else { return Ok(()) };
                let role = experiment.role.unwrap_or(experiment.method);
                (role, Some(experiment.seed), experiment.comparison_id)
            }
            ("demonstrator", _) => ("demonstrator".to_owned(), None, row.comparison_id),
            _ => return Ok(()),
        };
        let per_case: Vec<f64> =
            results.iter().filter_map(|r| r.distance_error.map(|d| d.mean)).collect();
        let spread = abs_core::protocol::Spread::of(&per_case);
        let finite = |value: f64| value.is_finite().then_some(value);
        let steps = summary.steps.max(1) as f64;
        studies::insert_figures(
            tx,
            &studies::Figures {
                evaluation,
                experiment: row.experiment_id,
                comparison,
                task: row.task,
                role,
                seed,
                distance: summary.distance_error.map(|d| d.mean).and_then(finite),
                radius: summary.radius_error.map(|d| d.mean).and_then(finite),
                in_view: summary.in_view_rate,
                lost_share: summary.lost_steps as f64 / steps,
                p90: finite(spread.p90),
                worst: finite(spread.worst),
                cases: results.len() as i64,
            },
        )
        .await
    }

    /// A worker gave up on an attempt, or (`released`) gives it back unfinished because it is
    /// shutting down: the job is queued again at once and the attempt counts as no failure.
    /// `key` is the lease key the worker showed; `None` for the coordinator's own calls (an
    /// attempt it refused, or gives back for workers it knows are gone).
    pub async fn fail(
        &self,
        job: &str,
        attempt: &str,
        key: Option<&str>,
        error: &str,
        ending: Ending,
    ) -> Result<(), WorkerRefusal> {
        let id = Self::parse_job_id(job)?;
        let seen = self.store.job(id).await?.ok_or_else(|| WorkerRefusal::NoJob(job.to_owned()))?;
        let mut tx = self.store.write().await?;
        let (experiment, row) = lock_job(&mut tx, id, seen.experiment_id).await?;
        let row = row.ok_or_else(|| WorkerRefusal::NoJob(job.to_owned()))?;
        if row.current_attempt.as_deref() != Some(attempt) {
            return Err(self.stale(job, attempt));
        }
        if let Some(key) = key
            && !row.key_matches(&key_hash(key))
        {
            return Err(self.not_yours(job, attempt));
        }
        match row.state.as_str() {
            "cancelled" => {
                q::end_attempt(&mut tx, attempt, "cancelled").await?;
                tx.commit().await?;
                return Ok(());
            }
            "leased" => {}
            _ => return Err(self.stale(job, attempt)),
        }
        let mut pending = Pending::default();
        if ending == Ending::Released {
            q::requeue(&mut tx, id, attempt, 0, None, false).await?;
            q::end_attempt(&mut tx, attempt, "released").await?;
            pending.job_ready(&row.kind);
            self.counters.releases.fetch_add(1, Ordering::Relaxed);
        } else {
            q::end_attempt(&mut tx, attempt, "failed").await?;
            // A failure or a refused result counts against the worker as well as the job: the
            // job goes to another worker first, and a worker that keeps failing is quarantined.
            if ending.blames_worker()
                && let Some(worker) = &row.worker_id
            {
                q::set_failed_by(&mut tx, id, worker).await?;
                let (base, most) = QUARANTINE;
                if let Some(length) = q::strike_worker(
                    &mut tx,
                    worker,
                    base.as_millis() as i64,
                    most.as_millis() as i64,
                )
                .await?
                {
                    self.counters.quarantines.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(
                        worker = %worker,
                        seconds = length / 1000,
                        "worker quarantined: {} attempts in a row failed or were refused",
                        q::QUARANTINE_STRIKES
                    );
                }
            }
            self.retry_or_fail(
                &mut tx,
                &mut pending,
                &row,
                experiment.as_ref(),
                attempt,
                error,
                ending.retryable(),
            )
            .await?;
            self.counters.failures.fetch_add(1, Ordering::Relaxed);
        }
        self.commit(tx, pending).await?;
        Ok(())
    }

    /// After a failed attempt (the job and its experiment locked): queue the job again with
    /// backoff, or end it and whatever it fails.
    #[allow(clippy::too_many_arguments)]
    async fn retry_or_fail(
        &self,
        tx: &mut Tx,
        pending: &mut Pending,
        row: &JobRow,
        experiment: Option<&store::ExperimentRow>,
        attempt: &str,
        error: &str,
        retryable: bool,
    ) -> Result<()> {
        let failures = row.failures + 1;
        // A job fails only on failures from more than one worker, or when no other worker is
        // there to try it: one broken worker cannot fail it alone, up to twice its allowance.
        let one_worker_only = failures < 2 * row.max_attempts
            && q::failing_workers(tx, row.id).await? <= 1
            && match &row.worker_id {
                Some(worker) => q::another_worker_online(tx, worker).await?,
                None => false,
            };
        if (retryable && failures < row.max_attempts) || one_worker_only {
            let factor = 1i64 << (failures - 1).clamp(0, 4);
            let delay = self.settings.backoff.as_millis() as i64 * factor;
            q::requeue(tx, row.id, attempt, delay, Some(error), true).await?;
            self.counters.retries.fetch_add(1, Ordering::Relaxed);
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
        q::finish_job(tx, row.id, attempt, "failed", None, Some(error)).await?;
        let mut fails_experiment = true;
        if let Some(evaluation) = evaluation_of(row) {
            q::finish_evaluation(tx, evaluation, "failed", None).await?;
            // An evaluation asked for after the fact fails alone.
            fails_experiment =
                q::evaluation(tx, evaluation).await?.is_none_or(|e| e.purpose != "request");
        }
        if let Some(experiment) = experiment {
            if fails_experiment {
                self.fail_experiment(tx, pending, experiment.id, &reason).await?;
            } else {
                self.advance(tx, pending, experiment, None).await?;
            }
        }
        Ok(())
    }

    /// Give back every job leased to `workers` (workers known to be gone, such as `abs up`'s
    /// own after it was killed): queued again at once, counted as no failure.
    pub async fn release_jobs_of(&self, workers: &[String]) -> Result<usize> {
        let mut tx = self.store.read().await?;
        let held = q::jobs_leased_to(&mut tx, workers).await?;
        tx.commit().await?;
        let mut released = 0;
        for (job, _) in held {
            let Some(row) = self.store.job(job).await? else { continue };
            if let Some(attempt) = &row.current_attempt
                && self
                    .fail(&job.to_string(), attempt, None, "released", Ending::Released)
                    .await
                    .is_ok()
            {
                released += 1;
            }
        }
        Ok(released)
    }

    /// One sweep: move the control plane's clock on (pushing every lease back by any time
    /// nobody could reach the database), then re-queue or fail every job whose lease ran out,
    /// each in its own transaction with its experiment locked and its state checked again.
    /// Returns how many leases ran out.
    pub async fn sweep(&self) -> Result<usize> {
        let gap = super::outage_gap(self.settings.sweep).as_millis() as i64;
        let mut tx = self.store.write().await?;
        let pushed = q::tick(&mut tx, gap).await?;
        tx.commit().await?;
        if pushed > 0 {
            tracing::warn!(
                seconds = pushed as f64 / 1000.0,
                "no coordinator reached the database for a while; leases pushed back by that time"
            );
        }
        let mut tx = self.store.read().await?;
        let expired = q::expired_leases(&mut tx).await?;
        tx.commit().await?;
        let mut count = 0;
        // One job that cannot be expired (its row or spec unreadable, say) is logged and
        // passed over: the others' leases still run out.
        for (job, experiment) in expired {
            match self.expire(job, experiment).await {
                Ok(true) => count += 1,
                Ok(false) => {}
                Err(error) => {
                    tracing::error!(job, error = %format!("{error:#}"), "cannot expire a lease");
                }
            }
        }
        if count > 0 {
            self.counters.expired.fetch_add(count as u64, Ordering::Relaxed);
        }
        Ok(count)
    }

    /// End a job's lease that ran out, in its own transaction; `false` when it no longer had.
    async fn expire(&self, job: i64, experiment: Option<i64>) -> Result<bool> {
        let mut tx = self.store.write().await?;
        let (locked, row) = lock_job(&mut tx, job, experiment).await?;
        let Some(row) = row else { return Ok(false) };
        if !q::lease_expired(&mut tx, job).await? {
            return Ok(false);
        }
        let Some(attempt) = row.current_attempt.clone() else { return Ok(false) };
        let mut pending = Pending::default();
        if !row.acknowledged {
            // No worker ever heard of this lease (the claim's reply was lost): the job goes back
            // to the queue at once, and the attempt counts as no failure.
            q::requeue(&mut tx, job, &attempt, 0, None, false).await?;
            q::end_attempt(&mut tx, &attempt, "unacknowledged").await?;
            pending.job_ready(&row.kind);
            self.commit(tx, pending).await?;
            return Ok(true);
        }
        q::end_attempt(&mut tx, &attempt, "expired").await?;
        let error =
            format!("the lease of worker {} ran out", row.worker_id.as_deref().unwrap_or("?"));
        self.retry_or_fail(&mut tx, &mut pending, &row, locked.as_ref(), &attempt, &error, true)
            .await?;
        self.commit(tx, pending).await?;
        Ok(true)
    }

    /// Prune the history nobody needs (see [`q::prune`]), a batch a transaction, until none is
    /// left; returns how many rows went.
    pub async fn prune(&self) -> Result<u64> {
        let Some(after) = self.settings.prune_after else { return Ok(0) };
        let before = store::now_ms() - after.as_millis() as i64;
        let mut removed = 0;
        loop {
            let mut tx = self.store.write().await?;
            let batch = q::prune(&mut tx, before, 1_000).await?;
            tx.commit().await?;
            removed += batch;
            if batch == 0 {
                return Ok(removed);
            }
        }
    }

    /// Prune a minute after the start and every ten minutes, until the coordinator closes;
    /// each time, the learner-state files no row names go too.
    pub async fn run_pruner(self: std::sync::Arc<Engine>) {
        let closed = self.closed();
        tokio::pin!(closed);
        let mut wait = Duration::from_secs(60);
        loop {
            tokio::select! {
                () = tokio::time::sleep(wait) => {}
                () = &mut closed => return,
            }
            wait = Duration::from_secs(600);
            match self.prune().await {
                Ok(0) => {}
                Ok(removed) => tracing::info!(removed, "pruned the history nobody needs"),
                Err(error) => tracing::warn!(error = %format!("{error:#}"), "pruning failed"),
            }
            match self.store.sweep_state_files(store::states::SWEEP_GRACE).await {
                Ok(0) => {}
                Ok(removed) => tracing::info!(removed, "removed learner-state files of no row"),
                Err(error) => {
                    tracing::warn!(error = %format!("{error:#}"), "sweeping learner states failed");
                }
            }
        }
    }

    /// Sweep every sweep interval until the coordinator closes. Every replica runs one: each
    /// sweep's writes are conditional, so two sweepers never both act on a lease.
    pub async fn run_sweeper(self: std::sync::Arc<Engine>) {
        let mut interval = tokio::time::interval(self.settings.sweep);
        interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let closed = self.closed();
        tokio::pin!(closed);
        loop {
            tokio::select! {
                _ = interval.tick() => {}
                () = &mut closed => return,
            }
            if let Err(error) = self.sweep().await {
                tracing::warn!(error = %format!("{error:#}"), "lease sweep failed");
            }
        }
    }
}

/// A result checked against its job, ready to apply.
enum Checked {
    Train { result: Box<convert::IterationResult>, stored: Option<Vec<u8>> },
    Evaluate { evaluation: i64, task: abs_core::Task, results: Vec<CaseResult> },
    Clone { policy: Vec<u8>, accuracy: f64 },
}
