//! The worker protocol's gRPC service: Claim, Heartbeat, Complete and Fail over the engine,
//! with the worker token checked on every call.

use std::sync::Arc;
use std::time::Duration;

use abs_proto::v1;
use abs_proto::v1::worker_server::{Worker, WorkerServer};
use tonic::{Request, Response, Status};
use tracing::Instrument;

use crate::coordinator::jobs::{ClaimRequest, Ending};
use crate::coordinator::store::q::Offer;
use crate::coordinator::{Engine, WorkerRefusal};
use crate::metrics::CallTimer;

/// Longest worker id, host, version or learner name accepted.
const MAX_NAME_BYTES: usize = 256;

/// Most learner states a claim may say it holds.
const MAX_HELD_STATES: usize = 64;

/// Longest failure text kept (the rest is cut).
const MAX_ERROR_BYTES: usize = 4096;

/// Longest a Claim waits for a job.
pub const MAX_CLAIM_WAIT: Duration = Duration::from_secs(5);

/// Largest message accepted or sent: the largest result the settings' bounds allow (a learner
/// state of 4 × 4,000,000 weights, 64 MB, plus a full 1,000,000-transition replay memory of
/// the combined task, about 65 MB, plus its policy, 16 MB), with room to spare.
pub const MAX_MESSAGE_BYTES: usize = 192 * 1024 * 1024;

/// The service.
pub struct WorkerService {
    engine: Arc<Engine>,
}

/// The check of the worker token, run on a call's headers before its message is read.
#[derive(Clone)]
pub struct TokenCheck {
    token: Option<Arc<str>>,
}

impl tonic::service::Interceptor for TokenCheck {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(token) = &self.token else { return Ok(request) };
        let given = request.metadata().get("authorization").and_then(|value| value.to_str().ok());
        if crate::auth::bearer_matches(given, token) {
            Ok(request)
        } else {
            Err(Status::unauthenticated("a valid worker token (ABS_WORKER_TOKEN) is required"))
        }
    }
}

/// The tonic server for the service: the worker token (when one is set) is checked on every
/// call's headers before its body is read, so a caller without it never makes the coordinator
/// decode a byte of its message.
pub fn server(
    engine: Arc<Engine>,
    token: Option<String>,
) -> tonic::service::interceptor::InterceptedService<WorkerServer<WorkerService>, TokenCheck> {
    let service = WorkerServer::new(WorkerService { engine })
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    tonic::service::interceptor::InterceptedService::new(
        service,
        TokenCheck { token: token.map(Arc::from) },
    )
}

/// The span a worker call's log lines carry (the job's and the attempt's ids, as sent; both
/// bounded by the message limit, and cut here to ids' length).
/// The most learner backends a claim may list.
const MAX_BACKENDS: usize = 4;

/// A claim's backends, checked: at most [`MAX_BACKENDS`], each named, with a kernel name and a
/// concrete device (`cpu` or `cuda:N`), and no name twice.
fn offered_backends(backends: &[v1::LearnerBackend]) -> Result<Vec<v1::LearnerBackend>, Status> {
    if backends.len() > MAX_BACKENDS {
        return Err(Status::invalid_argument(format!(
            "capabilities.backends: at most {MAX_BACKENDS}, got {}",
            backends.len()
        )));
    }
    let mut checked: Vec<v1::LearnerBackend> = Vec::new();
    for (index, backend) in backends.iter().enumerate() {
        let field = format!("capabilities.backends[{index}]");
        for (part, value) in [("name", &backend.name), ("kernel", &backend.kernel)] {
            if !abs_proto::convert::is_compute_name(value) {
                return Err(Status::invalid_argument(format!(
                    "{field}.{part} {value:?} is not a name of 1 to {} letters, digits, '-' or '_'",
                    abs_proto::convert::MAX_COMPUTE_NAME
                )));
            }
        }
        let device = abs_core::learner::Device::parse(&backend.device)
            .ok()
            .filter(|device| *device != abs_core::learner::Device::Cuda(None))
            .ok_or_else(|| {
                Status::invalid_argument(format!(
                    "{field}.device {:?} is not a device: use cpu or cuda:N",
                    backend.device.chars().take(40).collect::<String>()
                ))
            })?;
        if checked.iter().any(|seen| seen.name == backend.name) {
            return Err(Status::invalid_argument(format!(
                "{field}.name {:?} is listed twice",
                backend.name
            )));
        }
        checked.push(v1::LearnerBackend {
            name: backend.name.clone(),
            kernel: backend.kernel.clone(),
            device: device.name(),
        });
    }
    Ok(checked)
}

/// Run `work` in a task of its own and wait for it: a caller whose deadline passes (tonic then
/// drops the handler) leaves the work to finish, so no transaction is ever dropped half begun
/// or half done (a SQLite connection dropped inside `BEGIN` is left unusable), and a claim that
/// committed its lease ends like one whose reply was lost.
async fn detached<T: Send + 'static>(
    work: impl Future<Output = Result<T, Status>> + Send + 'static,
) -> Result<T, Status> {
    tokio::spawn(work).await.unwrap_or_else(|error| {
        tracing::error!("a worker call's task failed: {error}");
        Err(Status::internal("the coordinator failed; its log says why"))
    })
}

fn call_span(method: &'static str, job: &str, attempt: &str) -> tracing::Span {
    let cut = |id: &str| id.chars().take(64).collect::<String>();
    tracing::info_span!("grpc", method, job = %cut(job), attempt = %cut(attempt))
}

fn status(refusal: WorkerRefusal) -> Status {
    match refusal {
        WorkerRefusal::NoJob(_) => Status::not_found(refusal.to_string()),
        WorkerRefusal::Stale { .. } => Status::failed_precondition(refusal.to_string()),
        WorkerRefusal::NotYours { .. } => Status::permission_denied(refusal.to_string()),
        WorkerRefusal::Invalid(_) => Status::invalid_argument(refusal.to_string()),
        WorkerRefusal::Internal(error) => {
            // The details go to the log only; the worker retries (or fails over) either way.
            let id = uuid::Uuid::new_v4().simple().to_string();
            tracing::error!(error_id = %id, "worker call failed: {error:#}");
            Status::internal(format!("the coordinator failed (error {id}); its log says why"))
        }
    }
}

#[tonic::async_trait]
impl Worker for WorkerService {
    async fn claim(
        &self,
        request: Request<v1::ClaimRequest>,
    ) -> Result<Response<v1::ClaimResponse>, Status> {
        let _timer = CallTimer::start(&self.engine.latencies.grpc, "Claim");
        let request = request.into_inner();
        let worker = request
            .worker
            .filter(|w| !w.worker_id.is_empty())
            .ok_or_else(|| Status::invalid_argument("worker.worker_id is required"))?;
        for (field, value) in [
            ("worker.worker_id", &worker.worker_id),
            ("worker.host", &worker.host),
            ("worker.version", &worker.version),
        ] {
            if value.len() > MAX_NAME_BYTES {
                return Err(Status::invalid_argument(format!(
                    "{field} is over {MAX_NAME_BYTES} bytes"
                )));
            }
        }
        let capabilities = request.capabilities.unwrap_or_default();
        // Kinds the coordinator knows, once each (the claim's query names every one); a kind it
        // does not know is one it never queues.
        let mut kinds: Vec<String> = Vec::new();
        for kind in &capabilities.job_kinds {
            if crate::coordinator::events::kind_index(kind).is_some() && !kinds.contains(kind) {
                kinds.push(kind.clone());
            }
        }
        let wait = Duration::from_millis(u64::from(request.wait_ms)).min(MAX_CLAIM_WAIT);
        if kinds.is_empty() && !capabilities.job_kinds.is_empty() {
            tokio::time::sleep(wait).await;
            return Ok(Response::new(v1::ClaimResponse { job: None }));
        }
        if request.held_learner_states.len() > MAX_HELD_STATES {
            return Err(Status::invalid_argument(format!(
                "held_learner_states: at most {MAX_HELD_STATES}, got {}",
                request.held_learner_states.len()
            )));
        }
        if capabilities.learner.len() > MAX_NAME_BYTES {
            return Err(Status::invalid_argument(format!(
                "capabilities.learner is over {MAX_NAME_BYTES} bytes"
            )));
        }
        if !capabilities.kernel.is_empty()
            && !abs_proto::convert::is_compute_name(&capabilities.kernel)
        {
            return Err(Status::invalid_argument(format!(
                "capabilities.kernel {:?} is not a name of 1 to {} letters, digits, '-' or '_'",
                capabilities.kernel,
                abs_proto::convert::MAX_COMPUTE_NAME
            )));
        }
        let backends = offered_backends(&capabilities.backends)?;
        let tch = backends.iter().find(|backend| backend.name == "tch");
        let offer = Offer {
            kernel: &capabilities.kernel,
            tch_kernel: tch.map_or("", |backend| &backend.kernel),
            tch_device: tch.map_or("", |backend| &backend.device),
        };
        let described = serde_json::json!({
            "job_kinds": kinds, "learner": capabilities.learner, "kernel": capabilities.kernel,
            "backends": backends.iter().map(|backend| serde_json::json!({
                "name": backend.name, "kernel": backend.kernel, "device": backend.device,
            })).collect::<Vec<_>>(),
        });
        let engine = self.engine.clone();
        let (kernel, tch_kernel, tch_device) =
            (offer.kernel.to_owned(), offer.tch_kernel.to_owned(), offer.tch_device.to_owned());
        let held = request.held_learner_states;
        let span = tracing::info_span!("grpc", method = "Claim", worker = %worker.worker_id);
        let claimed = detached(
            async move {
                let claim = ClaimRequest {
                    worker: &worker,
                    kinds: &kinds,
                    offer: Offer {
                        kernel: &kernel,
                        tch_kernel: &tch_kernel,
                        tch_device: &tch_device,
                    },
                    held_states: &held,
                    capabilities: &described,
                };
                engine
                    .claim(&claim, wait)
                    .await
                    .map_err(|error| status(WorkerRefusal::Internal(error)))
            }
            .instrument(span),
        )
        .await?;
        Ok(Response::new(v1::ClaimResponse { job: claimed.map(|c| c.job) }))
    }

    async fn heartbeat(
        &self,
        request: Request<v1::HeartbeatRequest>,
    ) -> Result<Response<v1::HeartbeatResponse>, Status> {
        let _timer = CallTimer::start(&self.engine.latencies.grpc, "Heartbeat");
        let request = request.into_inner();
        let engine = self.engine.clone();
        let span = call_span("Heartbeat", &request.job_id, &request.attempt_id);
        let (until, cancel) = detached(
            async move {
                engine
                    .heartbeat(&request.job_id, &request.attempt_id, &request.lease_key)
                    .await
                    .map_err(status)
            }
            .instrument(span),
        )
        .await?;
        Ok(Response::new(v1::HeartbeatResponse {
            lease_deadline_ms: until,
            cancel_requested: cancel,
        }))
    }

    async fn complete(
        &self,
        request: Request<v1::CompleteRequest>,
    ) -> Result<Response<v1::CompleteResponse>, Status> {
        let _timer = CallTimer::start(&self.engine.latencies.grpc, "Complete");
        let request = request.into_inner();
        let result =
            request.result.ok_or_else(|| Status::invalid_argument("result is required"))?;
        let engine = self.engine.clone();
        let span = call_span("Complete", &request.job_id, &request.attempt_id);
        let duplicate = detached(
            async move {
                engine
                    .complete(&request.job_id, &request.attempt_id, &request.lease_key, result)
                    .await
                    .map_err(status)
            }
            .instrument(span),
        )
        .await?;
        Ok(Response::new(v1::CompleteResponse { duplicate }))
    }

    async fn fail(
        &self,
        request: Request<v1::FailRequest>,
    ) -> Result<Response<v1::FailResponse>, Status> {
        let _timer = CallTimer::start(&self.engine.latencies.grpc, "Fail");
        let request = request.into_inner();
        let mut error = request.error;
        if error.len() > MAX_ERROR_BYTES {
            let mut end = MAX_ERROR_BYTES;
            while !error.is_char_boundary(end) {
                end -= 1;
            }
            error.truncate(end);
        }
        let engine = self.engine.clone();
        let span = call_span("Fail", &request.job_id, &request.attempt_id);
        detached(
            async move {
                engine
                    .fail(
                        &request.job_id,
                        &request.attempt_id,
                        Some(&request.lease_key),
                        &error,
                        if request.released {
                            Ending::Released
                        } else {
                            Ending::Failed { retryable: request.retryable }
                        },
                    )
                    .await
                    .map_err(status)
            }
            .instrument(span),
        )
        .await?;
        Ok(Response::new(v1::FailResponse {}))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The message limit holds the largest learner state the settings' bounds allow: the
    /// combined task's network at (nearly) the most weights, with a full replay memory of the
    /// most transitions.
    #[test]
    fn the_largest_learner_state_the_bounds_allow_fits_a_message() {
        use abs_core::Task;
        use abs_core::experiment::ExperimentConfig;
        use abs_core::learner::{Experience, RewardFeatures};
        let mut config =
            ExperimentConfig { hidden: Some(vec![2_048, 1_900]), ..ExperimentConfig::default() }
                .resolve(Task::Combined);
        config.dqn.replay_capacity = 1_000_000;
        abs_core::bounds::check(&config).unwrap();
        let mut dqn = abs_core::experiment::fresh_learner(Task::Combined, &config, 1, 1);
        let state = [0.5f32; 6];
        for index in 0..config.dqn.replay_capacity {
            dqn.observe_only(&Experience {
                state: &state,
                action: index % 24,
                reward: 1.0,
                features: RewardFeatures::UNKNOWN,
                next_state: &state,
                terminal: false,
            });
        }
        let bytes = dqn.to_bytes().len();
        // The policy (one copy of the network) travels with it.
        let policy = bytes / 4;
        assert!(bytes + policy < MAX_MESSAGE_BYTES * 9 / 10, "{bytes} bytes of learner state");
    }
}
