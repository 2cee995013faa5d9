//! The worker protocol's gRPC service: Claim, Heartbeat, Complete and Fail over the engine,
//! with the worker token checked on every call.

use std::sync::Arc;
use std::time::Duration;

use abs_proto::v1;
use abs_proto::v1::worker_server::{Worker, WorkerServer};
use tonic::{Request, Response, Status};

use crate::coordinator::jobs::ClaimRequest;
use crate::coordinator::{Engine, WorkerRefusal};

/// Longest a Claim waits for a job.
pub const MAX_CLAIM_WAIT: Duration = Duration::from_secs(5);

/// Largest message accepted or sent (learner states of the big network are a few MB).
pub const MAX_MESSAGE_BYTES: usize = 256 * 1024 * 1024;

/// The service.
pub struct WorkerService {
    engine: Arc<Engine>,
    token: Option<String>,
}

/// The tonic server for the service.
pub fn server(engine: Arc<Engine>, token: Option<String>) -> WorkerServer<WorkerService> {
    WorkerServer::new(WorkerService { engine, token })
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

impl WorkerService {
    fn authorise<T>(&self, request: &Request<T>) -> Result<(), Status> {
        let Some(token) = &self.token else { return Ok(()) };
        let given = request.metadata().get("authorization").and_then(|value| value.to_str().ok());
        if crate::auth::bearer_matches(given, token) {
            Ok(())
        } else {
            Err(Status::unauthenticated("a valid worker token (ABS_WORKER_TOKEN) is required"))
        }
    }
}

fn status(refusal: WorkerRefusal) -> Status {
    match refusal {
        WorkerRefusal::NoJob(_) => Status::not_found(refusal.to_string()),
        WorkerRefusal::Stale { .. } => Status::failed_precondition(refusal.to_string()),
        WorkerRefusal::Invalid(_) => Status::invalid_argument(refusal.to_string()),
        WorkerRefusal::Internal(error) => {
            tracing::error!("worker call failed: {error:#}");
            Status::internal(format!("{error:#}"))
        }
    }
}

#[tonic::async_trait]
impl Worker for WorkerService {
    async fn claim(
        &self,
        request: Request<v1::ClaimRequest>,
    ) -> Result<Response<v1::ClaimResponse>, Status> {
        self.authorise(&request)?;
        let request = request.into_inner();
        let worker = request
            .worker
            .filter(|w| !w.worker_id.is_empty())
            .ok_or_else(|| Status::invalid_argument("worker.worker_id is required"))?;
        let capabilities = request.capabilities.unwrap_or_default();
        let described = serde_json::json!({
            "job_kinds": capabilities.job_kinds, "learner": capabilities.learner,
        });
        let wait = Duration::from_millis(u64::from(request.wait_ms)).min(MAX_CLAIM_WAIT);
        let claim = ClaimRequest {
            worker: &worker,
            kinds: &capabilities.job_kinds,
            held_states: &request.held_learner_states,
            capabilities: &described,
        };
        let claimed = self
            .engine
            .claim(&claim, wait)
            .await
            .map_err(|error| status(WorkerRefusal::Internal(error)))?;
        Ok(Response::new(v1::ClaimResponse { job: claimed.map(|c| c.job) }))
    }

    async fn heartbeat(
        &self,
        request: Request<v1::HeartbeatRequest>,
    ) -> Result<Response<v1::HeartbeatResponse>, Status> {
        self.authorise(&request)?;
        let request = request.into_inner();
        let (until, cancel) =
            self.engine.heartbeat(&request.job_id, &request.attempt_id).await.map_err(status)?;
        Ok(Response::new(v1::HeartbeatResponse {
            lease_deadline_ms: until,
            cancel_requested: cancel,
        }))
    }

    async fn complete(
        &self,
        request: Request<v1::CompleteRequest>,
    ) -> Result<Response<v1::CompleteResponse>, Status> {
        self.authorise(&request)?;
        let request = request.into_inner();
        let result =
            request.result.ok_or_else(|| Status::invalid_argument("result is required"))?;
        let duplicate = self
            .engine
            .complete(&request.job_id, &request.attempt_id, result)
            .await
            .map_err(status)?;
        Ok(Response::new(v1::CompleteResponse { duplicate }))
    }

    async fn fail(
        &self,
        request: Request<v1::FailRequest>,
    ) -> Result<Response<v1::FailResponse>, Status> {
        self.authorise(&request)?;
        let request = request.into_inner();
        self.engine
            .fail(
                &request.job_id,
                &request.attempt_id,
                &request.error,
                request.retryable,
                request.released,
            )
            .await
            .map_err(status)?;
        Ok(Response::new(v1::FailResponse {}))
    }
}
