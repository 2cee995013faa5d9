//! The worker library and its run loop (`abs worker --coordinator URL`): claims DQN-training,
//! evaluation and cloning jobs from the coordinator over gRPC and runs them with `abs-core` on
//! blocking threads, heartbeating while they run.
//!
//! A worker is stateless: if it dies, the coordinator leases its job again once the lease runs
//! out. It reconnects by itself when the coordinator restarts, and on SIGTERM (or when
//! [`Options::shutdown`] fires) it stops claiming, finishes the jobs in hand and exits.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use abs_proto::v1;
use abs_proto::v1::worker_client::WorkerClient;
use anyhow::{Context, Result};
use tonic::transport::{Channel, Endpoint};
use tonic::{Code, Request};

pub mod jobs;

/// Largest message sent or accepted.
const MAX_MESSAGE_BYTES: usize = 256 * 1024 * 1024;

/// How a worker runs.
#[derive(Debug, Clone)]
pub struct Options {
    /// The coordinator's gRPC address, e.g. `http://127.0.0.1:50051`.
    pub coordinator: String,
    /// The worker token, if the coordinator requires one.
    pub token: Option<String>,
    /// Jobs at once (one blocking thread each).
    pub jobs: usize,
    /// The worker's id (default: host name and a random suffix).
    pub id: Option<String>,
    /// Set to stop claiming and exit once the jobs in hand are done.
    pub shutdown: Arc<AtomicBool>,
}

fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|name| name.trim().to_owned())
        .ok()
        .filter(|name| !name.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "localhost".to_owned())
}

#[derive(Clone)]
struct Client {
    inner: WorkerClient<Channel>,
    token: Option<String>,
}

impl Client {
    fn request<T>(&self, message: T) -> Request<T> {
        let mut request = Request::new(message);
        if let Some(token) = &self.token
            && let Ok(value) = format!("Bearer {token}").parse()
        {
            request.metadata_mut().insert("authorization", value);
        }
        request
    }
}

/// Whether a call failed for a reason that may go away (coordinator restarting, network).
fn transient(status: &tonic::Status) -> bool {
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

/// Run the worker until shutdown.
pub async fn run(options: Options) -> Result<()> {
    let endpoint = Endpoint::from_shared(options.coordinator.clone())
        .with_context(|| format!("bad coordinator address {:?}", options.coordinator))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true);
    // Connects lazily and reconnects by itself, so a coordinator that is down or restarting
    // only delays the next call.
    let channel = endpoint.connect_lazy();
    let client = Client {
        inner: WorkerClient::new(channel)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES),
        token: options.token.clone(),
    };
    let id = options.id.clone().unwrap_or_else(|| {
        format!("{}-{}", host_name(), &uuid::Uuid::new_v4().simple().to_string()[..8])
    });
    let info = v1::WorkerInfo {
        worker_id: id.clone(),
        host: host_name(),
        version: env!("CARGO_PKG_VERSION").to_owned(),
        slots: options.jobs.max(1) as u32,
    };
    tracing::info!("worker {id} pulling from {} with {} slot(s)", options.coordinator, info.slots);
    let mut slots = Vec::new();
    for _ in 0..options.jobs.max(1) {
        let client = client.clone();
        let info = info.clone();
        let shutdown = options.shutdown.clone();
        slots.push(tokio::spawn(async move { slot(client, info, shutdown).await }));
    }
    for slot in slots {
        slot.await.context("a worker slot panicked")??;
    }
    tracing::info!("worker {id} stopped");
    Ok(())
}

async fn slot(mut client: Client, info: v1::WorkerInfo, shutdown: Arc<AtomicBool>) -> Result<()> {
    let mut delay = Duration::from_millis(200);
    while !shutdown.load(Ordering::SeqCst) {
        let request = client.request(v1::ClaimRequest {
            worker: Some(info.clone()),
            capabilities: Some(v1::Capabilities {
                job_kinds: vec![
                    "train_iteration".into(),
                    "evaluate".into(),
                    "clone_behaviour".into(),
                ],
                learner: "native".into(),
            }),
            wait_ms: 2_000,
        });
        let job = match client.inner.claim(request).await {
            Ok(response) => {
                delay = Duration::from_millis(200);
                response.into_inner().job
            }
            Err(status) if status.code() == Code::Unauthenticated => {
                anyhow::bail!("the coordinator refused the worker token: {}", status.message());
            }
            Err(status) => {
                tracing::debug!("claim failed ({status}); retrying in {delay:?}");
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
                continue;
            }
        };
        if let Some(job) = job {
            run_job(&mut client, job).await;
        }
    }
    Ok(())
}

/// Run one job: the work on a blocking thread, heartbeats alongside, then the report.
async fn run_job(client: &mut Client, job: v1::Job) {
    let job_id = job.job_id.clone();
    let attempt = job.attempt_id.clone();
    let period = Duration::from_millis(u64::from(job.lease_ms.max(300)) / 3);
    let started = Instant::now();
    tracing::debug!("job {job_id} attempt {attempt}: started");
    let Some(payload) = job.payload else {
        report_failure(client, &job_id, &attempt, "the job has no payload", false).await;
        return;
    };
    let mut work = tokio::task::spawn_blocking(move || jobs::run(payload));
    let mut ticker = tokio::time::interval(period);
    ticker.tick().await;
    let outcome = loop {
        tokio::select! {
            done = &mut work => break done,
            _ = ticker.tick() => {
                let request = client.request(v1::HeartbeatRequest {
                    job_id: job_id.clone(),
                    attempt_id: attempt.clone(),
                    progress: None,
                });
                match client.inner.heartbeat(request).await {
                    Ok(response) if response.get_ref().cancel_requested => {
                        tracing::info!("job {job_id}: cancelled by the coordinator");
                        report_failure(client, &job_id, &attempt, "cancelled", false).await;
                        return;
                    }
                    Ok(_) => {}
                    Err(status) if status.code() == Code::FailedPrecondition || status.code() == Code::NotFound => {
                        tracing::warn!("job {job_id}: attempt {attempt} is no longer current ({}); dropping it", status.message());
                        return;
                    }
                    Err(status) => tracing::debug!("job {job_id}: heartbeat failed ({status}); will retry"),
                }
            }
        }
    };
    let result = match outcome {
        Ok(Ok(result)) => result,
        Ok(Err(error)) => {
            report_failure(client, &job_id, &attempt, &format!("{error:#}"), false).await;
            return;
        }
        Err(panic) => {
            report_failure(client, &job_id, &attempt, &format!("the job panicked: {panic}"), true)
                .await;
            return;
        }
    };
    let mut delay = Duration::from_millis(200);
    loop {
        let request = client.request(v1::CompleteRequest {
            job_id: job_id.clone(),
            attempt_id: attempt.clone(),
            result: Some(result.clone()),
        });
        match client.inner.complete(request).await {
            Ok(_) => {
                tracing::debug!("job {job_id}: done in {:.1} s", started.elapsed().as_secs_f64());
                return;
            }
            Err(status) if transient(&status) => {
                tracing::debug!("job {job_id}: complete failed ({status}); retrying in {delay:?}");
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(5));
            }
            Err(status) => {
                tracing::warn!(
                    "job {job_id}: the coordinator refused the result: {}",
                    status.message()
                );
                return;
            }
        }
    }
}

async fn report_failure(
    client: &mut Client,
    job: &str,
    attempt: &str,
    error: &str,
    retryable: bool,
) {
    for _ in 0..20 {
        let request = client.request(v1::FailRequest {
            job_id: job.to_owned(),
            attempt_id: attempt.to_owned(),
            error: error.to_owned(),
            retryable,
        });
        match client.inner.fail(request).await {
            Err(status) if transient(&status) => {
                tokio::time::sleep(Duration::from_millis(500)).await
            }
            _ => return,
        }
    }
}
