//! The worker library and its run loop (`abs worker --coordinator URL[,URL...]`): claims
//! DQN-training, evaluation and cloning jobs over gRPC and runs them with `abs-core` on blocking
//! threads, heartbeating while they run.
//!
//! A worker holds nothing the coordinator needs: if it dies, the coordinator leases its job
//! again once the lease runs out. Given several coordinators (replicas on one database), it
//! fails over to the next when one cannot be reached and carries on the attempt in hand, since
//! any replica answers any call. Cancel and fencing stop the computation within one DQN episode
//! or rollout; on shutdown ([`Options::shutdown`]) it stops claiming, stops the jobs in hand and
//! gives them back unfinished (a job that has already finished is reported), and exits.
//!
//! Learner states it produced or received are kept for a while: the coordinator offers the
//! next iteration of the same experiment to this worker first and then sends only the state's
//! name instead of its megabytes.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use abs_core::cancel::Cancel;
use abs_proto::v1;
use abs_proto::v1::worker_client::WorkerClient;
use anyhow::{Context, Result};
use tokio_util::sync::CancellationToken;
use tonic::transport::{Channel, Endpoint};
use tonic::{Code, Request, Status};
use tracing::Instrument;

pub mod jobs;

/// Largest message sent or accepted (the coordinator's limit: the largest result the
/// settings' bounds allow, with room to spare).
const MAX_MESSAGE_BYTES: usize = 192 * 1024 * 1024;

/// How long a claim asks the coordinator to wait for a job.
const CLAIM_WAIT: Duration = Duration::from_secs(2);

/// How long a stopping worker keeps trying to report a result it already has.
const REPORT_GRACE: Duration = Duration::from_secs(3);

/// How a worker runs.
#[derive(Debug, Clone)]
pub struct Options {
    /// The coordinators' gRPC addresses, e.g. `http://127.0.0.1:50051`: replicas on one
    /// database, tried in order, the next when one cannot be reached.
    pub coordinators: Vec<String>,
    /// The worker token, if the coordinators require one.
    pub token: Option<String>,
    /// The CA certificate(s), PEM, that `https://` coordinators' certificates are checked
    /// against.
    pub tls_ca: Option<Vec<u8>>,
    /// Jobs at once (one blocking thread each).
    pub jobs: usize,
    /// The worker's id (default: host name and a random suffix).
    pub id: Option<String>,
    /// Cancelled to stop: the jobs in hand are stopped and given back, and [`run`] returns.
    pub shutdown: CancellationToken,
}

fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|name| name.trim().to_owned())
        .ok()
        .filter(|name| !name.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "localhost".to_owned())
}

/// Whether a call failed for a reason that may go away (coordinator restarting, network,
/// database trouble on that replica).
fn transient(status: &Status) -> bool {
    matches!(
        status.code(),
        Code::Unavailable
            | Code::Unknown
            | Code::Internal
            | Code::DeadlineExceeded
            | Code::Cancelled
            | Code::ResourceExhausted
            | Code::Aborted
    )
}

/// How a worker reaches the coordinator at `address` (`http://` or `https://`; the latter
/// checked against `tls_ca`).
pub fn endpoint(address: &str, tls_ca: Option<&[u8]>) -> Result<Endpoint> {
    let mut endpoint = Endpoint::from_shared(address.to_owned())
        .with_context(|| format!("bad coordinator address {address:?}"))?
        .connect_timeout(Duration::from_secs(3))
        .tcp_nodelay(true)
        .http2_keep_alive_interval(Duration::from_secs(10))
        .keep_alive_timeout(Duration::from_secs(5));
    match (endpoint.uri().scheme_str(), tls_ca) {
        (Some("https"), Some(ca)) => {
            endpoint = endpoint
                .tls_config(
                    tonic::transport::ClientTlsConfig::new()
                        .ca_certificate(tonic::transport::Certificate::from_pem(ca)),
                )
                .with_context(|| format!("TLS settings for {address}"))?;
        }
        (Some("https"), None) => anyhow::bail!(
            "{address}: an https coordinator needs --tls-ca FILE (the CA certificate its \
             certificate is checked against)"
        ),
        (Some("http"), _) => {}
        _ => anyhow::bail!(
            "bad coordinator address {address:?}: give http://HOST:PORT or https://HOST:PORT"
        ),
    }
    Ok(endpoint)
}

/// The coordinators, with the one that answered last tried first.
struct Coordinators {
    clients: Vec<(String, WorkerClient<Channel>)>,
    current: AtomicUsize,
    token: Option<String>,
}

impl Coordinators {
    fn connect(
        addresses: &[String],
        token: Option<String>,
        tls_ca: Option<&[u8]>,
    ) -> Result<Coordinators> {
        if addresses.is_empty() {
            anyhow::bail!("--coordinator: give at least one address");
        }
        let mut clients = Vec::new();
        for address in addresses {
            let endpoint = endpoint(address, tls_ca)?;
            // Connects lazily and reconnects by itself, so a coordinator that is down or
            // restarting only delays (or redirects) the next call.
            let client = WorkerClient::new(endpoint.connect_lazy())
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES);
            clients.push((address.clone(), client));
        }
        Ok(Coordinators { clients, current: AtomicUsize::new(0), token })
    }

    fn request<T>(&self, message: T, timeout: Duration) -> Request<T> {
        let mut request = Request::new(message);
        request.set_timeout(timeout);
        if let Some(token) = &self.token
            && let Ok(value) = format!("Bearer {token}").parse()
        {
            request.metadata_mut().insert("authorization", value);
        }
        request
    }

    /// Make a call on the current coordinator, then on each other one while the failure is
    /// transient; returns the last failure when none answered.
    async fn call<M, R, F, Fut>(&self, message: &M, timeout: Duration, call: F) -> Result<R, Status>
    where
        M: Clone,
        F: Fn(WorkerClient<Channel>, Request<M>) -> Fut,
        Fut: Future<Output = Result<tonic::Response<R>, Status>>,
    {
        let count = self.clients.len();
        let start = self.current.load(Ordering::Relaxed) % count;
        let mut last = Status::unavailable("no coordinator");
        for step in 0..count {
            let index = (start + step) % count;
            let (address, client) = &self.clients[index];
            let request = self.request(message.clone(), timeout);
            // Bounded here too: a coordinator that hangs must not hold the worker.
            let answer = tokio::time::timeout(
                timeout + Duration::from_secs(1),
                call(client.clone(), request),
            )
            .await
            .unwrap_or_else(|_| {
                Err(Status::deadline_exceeded(format!("{address} did not answer")))
            });
            match answer {
                Ok(response) => {
                    if index != start {
                        tracing::info!(coordinator = %address, "failed over");
                        self.current.store(index, Ordering::Relaxed);
                    }
                    return Ok(response.into_inner());
                }
                Err(status) if transient(&status) => {
                    tracing::debug!(coordinator = %address, %status, "call failed");
                    last = status;
                }
                Err(status) => return Err(status),
            }
        }
        Err(last)
    }
}

/// Learner states this worker produced or received, by the attempt that produced them; the
/// newest few are kept.
struct StateCache {
    entries: Mutex<VecDeque<(String, Arc<Vec<u8>>)>>,
    capacity: usize,
}

impl StateCache {
    fn new(capacity: usize) -> StateCache {
        StateCache { entries: Mutex::new(VecDeque::new()), capacity }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, VecDeque<(String, Arc<Vec<u8>>)>> {
        self.entries.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    fn held(&self) -> Vec<String> {
        self.lock().iter().map(|(attempt, _)| attempt.clone()).collect()
    }

    fn get(&self, attempt: &str) -> Option<Arc<Vec<u8>>> {
        self.lock().iter().find(|(held, _)| held == attempt).map(|(_, state)| state.clone())
    }

    fn insert(&self, attempt: String, state: Arc<Vec<u8>>) {
        if state.is_empty() || attempt.is_empty() {
            return;
        }
        let mut entries = self.lock();
        entries.retain(|(held, _)| *held != attempt);
        entries.push_back((attempt, state));
        while entries.len() > self.capacity {
            entries.pop_front();
        }
    }
}

/// Run the worker until shutdown.
pub async fn run(options: Options) -> Result<()> {
    let backends = learner_backends()?;
    let coordinators = Arc::new(Coordinators::connect(
        &options.coordinators,
        options.token.clone(),
        options.tls_ca.as_deref(),
    )?);
    let id = options.id.clone().unwrap_or_else(|| {
        format!("{}-{}", host_name(), &uuid::Uuid::new_v4().simple().to_string()[..8])
    });
    let slots = options.jobs.max(1);
    let info = v1::WorkerInfo {
        worker_id: id.clone(),
        host: host_name(),
        version: env!("CARGO_PKG_VERSION").to_owned(),
        slots: slots as u32,
    };
    tracing::info!(
        worker = %id,
        coordinators = ?options.coordinators,
        slots,
        backends = ?backends.iter().map(|b| format!("{} on {}", b.name, b.device)).collect::<Vec<_>>(),
        "worker pulling"
    );
    // Two states a slot, and no more than a claim may name (the coordinator takes 64).
    let cache = Arc::new(StateCache::new((slots * 2).min(64)));
    let mut handles = Vec::new();
    for _ in 0..slots {
        let slot = Slot {
            coordinators: coordinators.clone(),
            info: info.clone(),
            backends: backends.clone(),
            shutdown: options.shutdown.clone(),
            cache: cache.clone(),
        };
        handles.push(tokio::spawn(slot.run()));
    }
    for handle in handles {
        handle.await.context("a worker slot panicked")??;
    }
    tracing::info!(worker = %id, "worker stopped");
    Ok(())
}

/// The attempt in hand: its job, its id and the key that shows it is this worker's.
struct Lease {
    job: String,
    attempt: String,
    key: String,
}

/// Whether a heartbeat's answer says the attempt is no longer this worker's to run.
fn fenced(status: &Status) -> bool {
    matches!(status.code(), Code::FailedPrecondition | Code::NotFound | Code::PermissionDenied)
}

/// Why a job in hand is being stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stop {
    /// Its experiment was cancelled.
    Cancelled,
    /// Its attempt is no longer the job's current one.
    Fenced,
    /// The worker is shutting down.
    Shutdown,
}

/// The learner backends besides the native one this build has, on this process's device
/// (`ABS_TCH_DEVICE`); a device that variable names but the machine lacks stops the worker.
fn learner_backends() -> Result<Vec<v1::LearnerBackend>> {
    if !abs_core::learner::Backend::Tch.compiled() {
        return Ok(Vec::new());
    }
    let device = abs_core::learner::backend::tch_device().map_err(|e| anyhow::anyhow!(e))?;
    Ok(vec![v1::LearnerBackend {
        name: abs_core::learner::Backend::Tch.name().into(),
        kernel: device.kind().into(),
        device: device.name(),
    }])
}

struct Slot {
    coordinators: Arc<Coordinators>,
    info: v1::WorkerInfo,
    backends: Vec<v1::LearnerBackend>,
    shutdown: CancellationToken,
    cache: Arc<StateCache>,
}

impl Slot {
    async fn run(self) -> Result<()> {
        let mut delay = Duration::from_millis(200);
        while !self.shutdown.is_cancelled() {
            let message = v1::ClaimRequest {
                worker: Some(self.info.clone()),
                capabilities: Some(v1::Capabilities {
                    job_kinds: vec![
                        "train_iteration".into(),
                        "evaluate".into(),
                        "clone_behaviour".into(),
                    ],
                    learner: abs_core::learner::kernel::BACKEND.into(),
                    kernel: abs_core::learner::kernel::current().name().into(),
                    backends: self.backends.clone(),
                }),
                wait_ms: CLAIM_WAIT.as_millis() as u32,
                held_learner_states: self.cache.held(),
            };
            let claim = self.coordinators.call(
                &message,
                CLAIM_WAIT * 3,
                |mut client, request| async move { client.claim(request).await },
            );
            tokio::pin!(claim);
            let answer = tokio::select! {
                answer = &mut claim => answer,
                () = self.shutdown.cancelled() => {
                    // A claim under way may already hold a lease: take its answer (it comes
                    // within the claim's wait) and give the job back.
                    if let Ok(Ok(response)) = tokio::time::timeout(CLAIM_WAIT * 2, &mut claim).await
                        && let Some(job) = response.job
                    {
                        let lease = Lease { job: job.job_id, attempt: job.attempt_id, key: job.lease_key };
                        self.report_failure(&lease, "the worker is stopping", false, true).await;
                    }
                    break;
                }
            };
            let job = match answer {
                Ok(response) => {
                    delay = Duration::from_millis(200);
                    response.job
                }
                Err(status) if status.code() == Code::Unauthenticated => {
                    anyhow::bail!("the coordinator refused the worker token: {}", status.message());
                }
                Err(status) => {
                    tracing::debug!(%status, ?delay, "claim failed; retrying");
                    tokio::select! {
                        () = tokio::time::sleep(delay) => {}
                        () = self.shutdown.cancelled() => break,
                    }
                    delay = (delay * 2).min(Duration::from_secs(5));
                    continue;
                }
            };
            if let Some(job) = job {
                // Every line the job logs names it, its attempt and this worker.
                let span = tracing::info_span!(
                    "job",
                    job = %job.job_id,
                    attempt = %job.attempt_id,
                    worker = %self.info.worker_id
                );
                self.run_job(job).instrument(span).await;
            }
        }
        Ok(())
    }

    /// One heartbeat of the attempt in hand.
    async fn beat(&self, lease: &Lease) -> Result<v1::HeartbeatResponse, Status> {
        let message = v1::HeartbeatRequest {
            job_id: lease.job.clone(),
            attempt_id: lease.attempt.clone(),
            progress: None,
            lease_key: lease.key.clone(),
        };
        self.coordinators
            .call(&message, Duration::from_secs(5), |mut client, request| async move {
                client.heartbeat(request).await
            })
            .await
    }

    /// Run one job: acknowledge the lease, the work on a blocking thread with heartbeats
    /// alongside, then the report (still heartbeating until it is accepted).
    async fn run_job(&self, job: v1::Job) {
        let lease = Lease {
            job: job.job_id.clone(),
            attempt: job.attempt_id.clone(),
            key: job.lease_key.clone(),
        };
        let job_id = job.job_id.clone();
        let attempt = job.attempt_id.clone();
        let period =
            abs_proto::heartbeat_period(Duration::from_millis(u64::from(job.lease_ms.max(300))));
        let started = Instant::now();
        tracing::debug!(job = %job_id, %attempt, "started");
        // The first heartbeat acknowledges the lease before any work: a lease nobody
        // acknowledges (its reply was lost) goes back to the queue without counting as a
        // failure, and one a job crashes the worker on counts.
        match self.beat(&lease).await {
            Err(status) if fenced(&status) => {
                tracing::warn!(job = %job_id, %attempt, reason = %status.message(), "attempt no longer current; dropping it");
                return;
            }
            Ok(response) if response.cancel_requested => {
                self.report_failure(&lease, "cancelled", false, false).await;
                return;
            }
            _ => {}
        }
        let Some(payload) = job.payload else {
            self.report_failure(&lease, "the job has no payload", false, false).await;
            return;
        };
        // A warm start the coordinator did not send comes from this worker's own states.
        let warm = match &payload {
            v1::job::Payload::TrainIteration(message)
                if message.warm_start.is_empty() && !message.warm_start_attempt.is_empty() =>
            {
                match self.cache.get(&message.warm_start_attempt) {
                    Some(state) => Some(state),
                    None => {
                        // Dropped from the cache since the claim: give the job back, and the
                        // next claim says this worker no longer holds the state.
                        self.report_failure(
                            &lease,
                            "the learner state is no longer held here",
                            false,
                            true,
                        )
                        .await;
                        return;
                    }
                }
            }
            v1::job::Payload::TrainIteration(message) if !message.warm_start.is_empty() => {
                let state = Arc::new(message.warm_start.clone());
                self.cache.insert(message.warm_start_attempt.clone(), state.clone());
                Some(state)
            }
            _ => None,
        };
        let cancel = Cancel::new();
        let work = {
            let cancel = cancel.clone();
            tokio::task::spawn_blocking(move || {
                jobs::run(payload, warm.as_deref().map(|s| s.as_slice()), &cancel)
            })
        };
        tokio::pin!(work);
        let mut ticker = tokio::time::interval(period);
        ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        ticker.tick().await;
        let mut stop: Option<Stop> = None;
        let outcome = loop {
            tokio::select! {
                done = &mut work => break done,
                () = self.shutdown.cancelled(), if stop.is_none() => {
                    tracing::info!(job = %job_id, "stopping the job: the worker is shutting down");
                    stop = Some(Stop::Shutdown);
                    cancel.cancel();
                }
                _ = ticker.tick(), if stop.is_none() => {
                    match self.beat(&lease).await {
                        Ok(response) if response.cancel_requested => {
                            tracing::info!(job = %job_id, "cancelled by the coordinator; stopping");
                            stop = Some(Stop::Cancelled);
                            cancel.cancel();
                        }
                        Ok(_) => {}
                        Err(status) if fenced(&status) => {
                            tracing::warn!(job = %job_id, %attempt, reason = %status.message(), "attempt no longer current; stopping it");
                            stop = Some(Stop::Fenced);
                            cancel.cancel();
                        }
                        Err(status) => tracing::debug!(job = %job_id, %status, "heartbeat failed; will retry"),
                    }
                }
            }
        };
        let result = match (outcome, stop) {
            (_, Some(Stop::Fenced)) => return,
            (_, Some(Stop::Cancelled)) => {
                self.report_failure(&lease, "cancelled", false, false).await;
                return;
            }
            (Ok(Ok(outcome)), _) => outcome,
            (Ok(Err(_)), Some(Stop::Shutdown)) | (Err(_), Some(Stop::Shutdown)) => {
                self.report_failure(&lease, "the worker is stopping", false, true).await;
                return;
            }
            (Ok(Err(error)), None) => {
                self.report_failure(&lease, &format!("{error:#}"), false, false).await;
                return;
            }
            (Err(panic), None) => {
                self.report_failure(&lease, &format!("the job panicked: {panic}"), true, false)
                    .await;
                return;
            }
        };
        let jobs::Outcome { result, learner_state } = result;
        if let Some(state) = learner_state {
            self.cache.insert(attempt.clone(), Arc::new(state));
        }
        // Heartbeats go on while the result travels and is checked (a slow upload or a
        // coordinator that takes its time must not cost the finished job its lease); their
        // answers no longer matter, the report's does.
        let report = self.report_result(&lease, result, started);
        tokio::pin!(report);
        loop {
            tokio::select! {
                () = &mut report => break,
                _ = ticker.tick() => {
                    if let Err(status) = self.beat(&lease).await {
                        tracing::debug!(job = %job_id, %status, "heartbeat while reporting failed");
                    }
                }
            }
        }
    }

    /// Report a result: retried while the coordinators cannot be reached, for a short grace
    /// only once the worker is stopping (the lease then runs out and the job runs again).
    async fn report_result(
        &self,
        lease: &Lease,
        result: v1::complete_request::Result,
        started: Instant,
    ) {
        let job_id = &lease.job;
        let message = v1::CompleteRequest {
            job_id: lease.job.clone(),
            attempt_id: lease.attempt.clone(),
            lease_key: lease.key.clone(),
            result: Some(result),
        };
        let stopped = async {
            self.shutdown.cancelled().await;
            tokio::time::sleep(REPORT_GRACE).await;
        };
        tokio::pin!(stopped);
        let mut delay = Duration::from_millis(200);
        loop {
            let call = self.coordinators.call(
                &message,
                Duration::from_secs(60),
                |mut client, request| async move { client.complete(request).await },
            );
            let answer = tokio::select! {
                answer = call => answer,
                () = &mut stopped => {
                    tracing::warn!(job = %job_id, "stopping without reporting the result: no coordinator answered");
                    return;
                }
            };
            match answer {
                Ok(_) => {
                    tracing::debug!(job = %job_id, seconds = started.elapsed().as_secs_f64(), "done");
                    return;
                }
                Err(status) if transient(&status) => {
                    tracing::debug!(job = %job_id, %status, ?delay, "complete failed; retrying");
                    tokio::select! {
                        () = tokio::time::sleep(delay) => {}
                        () = &mut stopped => {
                            tracing::warn!(job = %job_id, "stopping without reporting the result: no coordinator answered");
                            return;
                        }
                    }
                    delay = (delay * 2).min(Duration::from_secs(5));
                }
                Err(status) => {
                    tracing::warn!(job = %job_id, reason = %status.message(), "the coordinator refused the result");
                    return;
                }
            }
        }
    }

    async fn report_failure(&self, lease: &Lease, error: &str, retryable: bool, released: bool) {
        let message = v1::FailRequest {
            job_id: lease.job.clone(),
            attempt_id: lease.attempt.clone(),
            lease_key: lease.key.clone(),
            error: error.to_owned(),
            retryable,
            released,
        };
        let started = Instant::now();
        loop {
            let answer = self
                .coordinators
                .call(&message, Duration::from_secs(5), |mut client, request| async move {
                    client.fail(request).await
                })
                .await;
            let limit =
                if self.shutdown.is_cancelled() { REPORT_GRACE } else { Duration::from_secs(30) };
            match answer {
                Err(status) if transient(&status) && started.elapsed() < limit => {
                    tokio::time::sleep(Duration::from_millis(300)).await;
                }
                _ => return,
            }
        }
    }
}
