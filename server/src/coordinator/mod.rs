//! The coordinator's control plane: every experiment a persisted state machine over the loop
//! of docs/method.md §7, driven by jobs that workers lease. Correctness lives in the database, not
//! in this process: each transition is one transaction that locks what it reads (the experiment
//! row first, then its jobs), every write is conditional on the state it read, and events and
//! claim wake-ups fan out to every replica through the database. Any number of coordinators
//! can share one Postgres database and any of them can die; SQLite serves exactly one.
//!
//! - `store`: the only module that writes SQL (queries, the SQLite file lock, the Postgres
//!   listener).
//! - `machine`: launches, advancing an experiment, cancel, evaluations, recovery.
//! - `jobs`: claims, heartbeats, completions, failures and releases, the lease sweep.
//! - `events`: the fan-out of events and claim wake-ups.
//! - `demonstrations`: storing and deleting demonstration sets.
//! - `views`: what the HTTP side reads (experiments, comparisons, workers, sets).

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::AtomicU64;
use std::time::{Duration, Instant};

use abs_core::Task;
use abs_core::evaluation::TestCase;
use abs_core::experiment::{self, ExperimentConfig, Method};
use abs_core::sim::WorldConfig;
use abs_proto::v1;
use anyhow::Result;
use serde::{Deserialize, Serialize};

mod demonstrations;
pub mod events;
pub mod jobs;
mod labels;
mod machine;
pub mod store;
mod sweeps;
pub mod views;

pub use events::Event;
use events::{Fanout, Pending};
pub use labels::check_tag;
pub use machine::check_set_list;
pub use store::q::Labelled;
use store::{NewJob, Store, Tx, q};

/// Timing and retry settings.
#[derive(Debug, Clone, Copy)]
pub struct Settings {
    /// How long a lease lasts without a heartbeat.
    pub lease: Duration,
    /// How often the sweeper looks for expired leases.
    pub sweep: Duration,
    /// Failed attempts per job before its experiment fails.
    pub max_attempts: i64,
    /// First retry delay; doubled per failed attempt, capped at 16×.
    pub backoff: Duration,
    /// What an experiment keeps of its iterations' policies once it ends.
    pub retention: Retention,
    /// The most memory one request's demonstration sets may take once read (an upload's set,
    /// a launch's or a comparison's sets together), as `demonstration::parsed_bytes` counts it.
    pub request_memory: usize,
    /// The largest demonstration set stored, as the canonical JSON it is kept as (so every set
    /// stored could have been uploaded as JSON).
    pub stored_set_bytes: usize,
    /// How long offline workers, and the events and attempts of what was deleted, are kept
    /// (`None`: for ever).
    pub prune_after: Option<Duration>,
}

/// How long history nobody needs is kept by default: a week.
pub const DEFAULT_PRUNE_AFTER: Duration = Duration::from_secs(7 * 24 * 3600);

/// The memory one request's demonstration sets may take by default: twice what the largest
/// JSON upload (64 MiB, about 2,400 combined episodes) takes once read.
pub const DEFAULT_REQUEST_MEMORY: usize = 128 * 1024 * 1024;

/// What an experiment keeps of its iterations' policies once it ends (the iteration records —
/// w, t, μ, the training curve — always stay).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Retention {
    /// Every iteration's policy.
    #[default]
    All,
    /// Only the deployed one (kept apart as the experiment's policy): the others are dropped
    /// when the policy is selected, or when the experiment fails or is cancelled.
    Selected,
}

/// How long nobody may reach the database before the sweep takes it for an outage and pushes
/// every lease back: two sweeps and a margin (a missed tick is no outage).
pub fn outage_gap(sweep: Duration) -> Duration {
    sweep * 2 + Duration::from_millis(500)
}

impl Settings {
    /// Refuse lease and sweep settings under which an outage could cost a healthy worker its
    /// lease. A heartbeat renews a lease when less than ⅔ of it is left and comes every
    /// heartbeat period h, so a healthy lease always has ⅔ × lease − h left; an outage shorter
    /// than the sweep's outage gap G pushes no lease back, and after it the next heartbeat
    /// lands within h. The rule: ⅔ × lease − 2h > G (= 2 × sweep + 0.5 s).
    pub fn check(&self) -> Result<(), String> {
        let lease = self.lease.as_secs_f64();
        let gap = outage_gap(self.sweep).as_secs_f64();
        let beat = abs_proto::heartbeat_period(self.lease).as_secs_f64();
        if 2.0 / 3.0 * lease - 2.0 * beat <= gap {
            return Err(format!(
                "--lease-seconds {lease} with --sweep-seconds {sweep} could expire a healthy \
                 lease: a lease must keep ⅔ of itself minus two heartbeats ({beat:.2} s each) \
                 above the outage gap, 2 × sweep + 0.5 s = {gap:.2} s (so, for a lease of 6 s or \
                 more, lease > 3 × sweep + 3.75 s; below, lease > 6 × sweep + 1.5 s)",
                sweep = self.sweep.as_secs_f64(),
            ));
        }
        Ok(())
    }
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            lease: Duration::from_secs(30),
            sweep: Duration::from_secs(5),
            max_attempts: 5,
            backoff: Duration::from_secs(1),
            retention: Retention::All,
            request_memory: DEFAULT_REQUEST_MEMORY,
            stored_set_bytes: 64 * 1024 * 1024,
            prune_after: Some(DEFAULT_PRUNE_AFTER),
        }
    }
}

/// How long a job that warm-starts from a learner state is offered only to the worker holding
/// that state (it claims again the moment it reports, so this is rarely waited out).
const AFFINITY: Duration = Duration::from_secs(2);

/// Counters for /metrics (this replica's).
#[derive(Debug, Default)]
pub struct Counters {
    /// Jobs leased.
    pub claims: AtomicU64,
    /// Looks at the queue by waiting claims (each a plain read).
    pub claim_polls: AtomicU64,
    /// Jobs completed.
    pub completions: AtomicU64,
    /// Failures reported.
    pub failures: AtomicU64,
    /// Attempts given back unfinished.
    pub releases: AtomicU64,
    /// Leases that ran out.
    pub expired: AtomicU64,
    /// Jobs queued again after a failed or expired attempt.
    pub retries: AtomicU64,
    /// Completions or heartbeats refused as stale.
    pub stale: AtomicU64,
    /// Microseconds spent in completion transactions.
    pub completion_micros: AtomicU64,
    /// Microseconds spent in claim transactions that leased a job.
    pub claim_micros: AtomicU64,
    /// Learner states sent to workers in full.
    pub states_sent: AtomicU64,
    /// Learner states a worker already held (only their attempt was sent).
    pub states_reused: AtomicU64,
    /// Learner states that came as deltas (what an iteration changed).
    pub state_deltas: AtomicU64,
    /// Deltas composed and stored whole, ending their chains.
    pub states_made_whole: AtomicU64,
    /// Workers quarantined.
    pub quarantines: AtomicU64,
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
        /// Flown by the demonstrator rather than the experiment's policy (always so for a
        /// comparison's evaluations, which have no experiment).
        #[serde(default)]
        demonstrator: bool,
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

impl Launch {
    /// Check what a launch says on its own, before any set is read or anything planned from
    /// it: its list of sets (1 to [`machine::MAX_LAUNCH_SETS`], none twice; `field` names it
    /// in a refusal), every setting in range and a backend its method trains on.
    pub fn check(&self, field: &str) -> Result<(), Refusal> {
        if self.demonstrations.is_empty() {
            return Err(Refusal::Unprocessable(format!("{field}: give at least one set")));
        }
        check_set_list(&self.demonstrations, field)?;
        let config = self.config.resolve(self.task);
        experiment::check_config(self.method, &config)
            .map_err(|e| Refusal::Unprocessable(e.to_string()))
    }
}

/// One grid point of a sweep, expanded: an ordinary comparison with the point's settings.
#[derive(Debug, Clone)]
pub struct SweepPoint {
    /// The point's value on each axis (a JSON object from path to value).
    pub values: serde_json::Value,
    /// The comparison's name.
    pub name: String,
    /// The comparison's request, as a client would have sent it.
    pub request: serde_json::Value,
    /// Its runs, by role.
    pub launches: Vec<(String, Launch)>,
    /// The demonstrator's cases, by task.
    pub demonstrator: Vec<(Task, Vec<TestCase>)>,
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
    /// The attempt is the job's current one, but the call did not show its lease key: another
    /// worker claimed it.
    #[error(
        "attempt {attempt} of job {job} belongs to the worker that claimed it (its lease key does not match)"
    )]
    NotYours {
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

/// The engine, shared by the REST API, the gRPC service, the sweeper and the listener.
pub struct Engine {
    store: Store,
    settings: Settings,
    fanout: Fanout,
    /// When each worker's row was last written, so a claim or heartbeat writes it at most
    /// every few seconds (presence only: nothing depends on it for correctness).
    presence: std::sync::Mutex<HashMap<String, Instant>>,
    /// Counters for /metrics.
    pub counters: Counters,
    /// Latency histograms for /metrics.
    pub latencies: crate::metrics::Latencies,
}

/// Default test cases of an experiment's final evaluation.
pub const FINAL_CASES: usize = 5;

/// How often a worker's presence is written at most.
const PRESENCE_EVERY: Duration = Duration::from_secs(5);

fn json_list(values: &[f64]) -> String {
    serde_json::to_string(values).unwrap_or_else(|_| "[]".into())
}

impl Engine {
    /// An engine over `store`.
    pub fn new(store: Store, settings: Settings) -> Arc<Engine> {
        Arc::new(Engine {
            store,
            settings,
            fanout: Fanout::new(),
            presence: std::sync::Mutex::new(HashMap::new()),
            counters: Counters::default(),
            latencies: crate::metrics::Latencies::default(),
        })
    }

    /// The store.
    pub fn store(&self) -> &Store {
        &self.store
    }

    /// The settings.
    pub fn settings(&self) -> &Settings {
        &self.settings
    }

    /// This replica's id (in notifications and request ids).
    pub fn replica(&self) -> &str {
        &self.fanout.origin[..8]
    }

    /// Live events (this replica's and, on Postgres, every other's).
    pub fn subscribe(&self) -> tokio::sync::broadcast::Receiver<Event> {
        self.fanout.subscribe()
    }

    /// Tell long-lived streams and waiting claims that the coordinator is shutting down.
    pub fn close(&self) {
        self.fanout.close();
    }

    /// Resolves once [`Engine::close`] has been called.
    pub fn closed(&self) -> impl Future<Output = ()> + Send + use<> {
        self.fanout.closed()
    }

    async fn emit(
        &self,
        tx: &mut Tx,
        pending: &mut Pending,
        experiment: Option<i64>,
        kind: &str,
        data: serde_json::Value,
    ) -> Result<()> {
        let id = q::insert_event(tx, experiment, kind, &data.to_string()).await?;
        pending.events.push(Event { id, experiment_id: experiment, kind: kind.to_owned(), data });
        Ok(())
    }

    /// Commit a transition, then tell the world: its events go to this replica's subscribers,
    /// the claimers of the jobs it made ready wake, and (Postgres) the notification sent inside
    /// the transaction reaches every other replica at the commit.
    async fn commit(&self, mut tx: Tx, pending: Pending) -> Result<()> {
        for notice in self.fanout.notices(&pending) {
            q::notify(&mut tx, store::postgres::CHANNEL, &notice).await?;
        }
        tx.commit().await?;
        for event in &pending.events {
            // Strings as their text (not JSON-quoted), numbers as written.
            let field = |name: &str| {
                event
                    .data
                    .get(name)
                    .map(|v| v.as_str().map_or_else(|| v.to_string(), str::to_owned))
            };
            tracing::info!(
                experiment = event.experiment_id,
                event = %event.kind,
                job = field("job"),
                attempt = field("attempt"),
                iteration = field("iteration"),
                error = field("error"),
                "event"
            );
        }
        self.fanout.publish(pending.events);
        self.fanout.wake(&pending.ready);
        Ok(())
    }

    async fn queue(
        &self,
        tx: &mut Tx,
        pending: &mut Pending,
        experiment: Option<i64>,
        comparison: Option<i64>,
        spec: &JobSpec,
        preferred: Option<&str>,
    ) -> Result<i64> {
        let (iteration, candidate) = match spec {
            JobSpec::TrainIteration { job } => (Some(job.index as i64), Some(job.candidate as i64)),
            _ => (None, None),
        };
        let id = q::insert_job(
            tx,
            &NewJob {
                experiment_id: experiment,
                comparison_id: comparison,
                kind: spec.kind(),
                iteration,
                candidate,
                spec: &serde_json::to_string(spec)?,
                max_attempts: self.settings.max_attempts,
                preferred: preferred.map(|worker| (worker, AFFINITY.as_millis() as i64)),
            },
        )
        .await?;
        pending.job_ready(spec.kind());
        Ok(id)
    }

    /// Whether a worker's presence is due to be written (at most every few seconds).
    fn presence_due(&self, worker: &str) -> bool {
        let mut presence = self.presence.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        let now = Instant::now();
        match presence.get(worker) {
            Some(last) if now.duration_since(*last) < PRESENCE_EVERY => false,
            _ => {
                if presence.len() > 100_000 {
                    presence.clear();
                }
                presence.insert(worker.to_owned(), now);
                true
            }
        }
    }

    /// Hear the other replicas until the coordinator closes: publish their events, wake
    /// claimers for the jobs they queued, and catch up from the events table after a lost
    /// connection and every few seconds (a notification can be lost; the tables cannot).
    pub async fn run_listener(self: Arc<Engine>) {
        use store::postgres::Heard;
        let closed = self.closed();
        tokio::pin!(closed);
        let mut catch_up = tokio::time::interval(Duration::from_secs(2));
        let mut listener = None;
        loop {
            if listener.is_none() {
                match self.store.listener().await {
                    Ok(Some(connected)) => {
                        listener = Some(connected);
                        self.catch_up().await;
                        self.fanout.wake_all();
                    }
                    Ok(None) => return,
                    Err(error) => {
                        tracing::warn!(error = %format!("{error:#}"), "cannot listen for other coordinators; retrying");
                        tokio::select! {
                            () = &mut closed => return,
                            () = tokio::time::sleep(Duration::from_secs(1)) => continue,
                        }
                    }
                }
            }
            let Some(connected) = listener.as_mut() else { continue };
            tokio::select! {
                () = &mut closed => return,
                _ = catch_up.tick() => self.catch_up().await,
                heard = connected.next() => match heard {
                    Ok(Heard::Notification { payload, .. }) => self.heard(&payload).await,
                    Ok(Heard::Lost) => {
                        tracing::info!("lost the notification connection; catching up");
                        self.catch_up().await;
                        self.fanout.wake_all();
                    }
                    Err(error) => {
                        tracing::warn!(error = %format!("{error:#}"), "notification connection failed");
                        listener = None;
                        tokio::time::sleep(Duration::from_millis(500)).await;
                    }
                },
            }
        }
    }

    async fn heard(&self, payload: &str) {
        let notice: events::Notice = match serde_json::from_str(payload) {
            Ok(notice) => notice,
            Err(error) => {
                tracing::warn!(%error, "a notification that does not parse");
                return;
            }
        };
        if notice.origin == self.fanout.origin {
            return;
        }
        self.fanout.publish(notice.events);
        if !notice.ids.is_empty() {
            match self.events_by_id(&notice.ids).await {
                Ok(events) => self.fanout.publish(events),
                Err(error) => {
                    tracing::warn!(error = %format!("{error:#}"), "cannot read notified events")
                }
            }
        }
        self.fanout.wake(&notice.ready);
    }

    async fn events_by_id(&self, ids: &[i64]) -> Result<Vec<Event>> {
        let mut tx = self.store.read().await?;
        let rows = q::events_by_id(&mut tx, ids).await?;
        tx.commit().await?;
        Ok(rows.into_iter().map(events_of_row).collect())
    }

    /// Publish every event stored since the last catch-up that this replica has not (Postgres;
    /// duplicates of what notifications brought are dropped by id). Event ids are not in
    /// commit order across transactions, so the catch-up walks (transaction, id) order instead,
    /// and only up to the oldest transaction still running: below it no event can still
    /// appear, so an event another replica committed late is never skipped.
    async fn catch_up(&self) {
        const BATCH: i64 = 1000;
        let read = async {
            let mut tx = self.store.read().await?;
            let horizon = q::running_horizon(&mut tx).await?;
            let Some(mut position) = self.fanout.settled() else {
                // The first catch-up starts from now, not from the beginning of time.
                tx.commit().await?;
                self.fanout.settle((horizon, 0));
                return anyhow::Ok(());
            };
            loop {
                let rows = q::events_settled(&mut tx, position, horizon, BATCH).await?;
                let full = rows.len() as i64 == BATCH;
                if let Some((transaction, last)) = rows.last() {
                    position = (*transaction, last.id);
                }
                self.fanout.publish(rows.into_iter().map(|(_, row)| events_of_row(row)));
                if !full {
                    break;
                }
            }
            tx.commit().await?;
            // Everything below the horizon has been read.
            self.fanout.settle(position.max((horizon, 0)));
            anyhow::Ok(())
        };
        if let Err(error) = read.await {
            tracing::debug!(error = %format!("{error:#}"), "event catch-up failed");
        }
    }
}

/// A stored event as published.
pub fn events_of_row(row: store::EventRow) -> Event {
    Event {
        id: row.id,
        experiment_id: row.experiment_id,
        kind: row.kind,
        data: serde_json::from_str(&row.data).unwrap_or(serde_json::Value::Null),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings(lease: f64, sweep: f64) -> Settings {
        Settings {
            lease: Duration::from_secs_f64(lease),
            sweep: Duration::from_secs_f64(sweep),
            ..Settings::default()
        }
    }

    /// The lease and sweep settings that could expire a healthy lease in an outage the sweep
    /// does not notice are refused, the rule named; the defaults pass.
    #[test]
    fn lease_settings_that_an_outage_could_break_are_refused_with_the_rule() {
        Settings::default().check().unwrap();
        settings(3.0, 0.2).check().unwrap();
        settings(6.0, 0.5).check().unwrap();
        for (lease, sweep) in [(4.0, 1.0), (10.0, 5.0), (1.0, 0.1), (30.0, 9.0)] {
            let refused = settings(lease, sweep).check().unwrap_err();
            assert!(refused.contains("outage gap"), "{lease} s / {sweep} s: {refused}");
        }
    }
}
