//! The REST API of DESIGN.md under `/api/v1` (axum): JSON in and out, errors as RFC 9457
//! problem documents, bearer-token auth for mutations, Server-Sent Events for progress, and
//! the health, readiness and Prometheus endpoints.

use std::collections::BTreeMap;
use std::convert::Infallible;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use abs_core::Task;
use abs_core::demonstration::{self, DemonstrationSet, Format, ReadOptions};
use abs_core::evaluation::{CaseResult, TestCase, test_cases};
use abs_core::experiment::{ExperimentConfig, Method};
use abs_core::features::{Block, FeatureMap};
use abs_core::irl::Fusion;
use abs_core::sim::WorldConfig;
use axum::body::{Body, Bytes};
use axum::extract::{DefaultBodyLimit, Path, Query, Request, State};
use axum::http::{HeaderMap, HeaderValue, Method as HttpMethod, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use futures_util::stream::Stream;
use serde::Deserialize;
use serde_json::{Value, json};
use sha2::{Digest, Sha256};

use crate::engine::{Engine, Event, FINAL_CASES, Launch, Refusal};
use crate::reproduce;
use crate::store::{self, DeleteOutcome, NewDemonstration, now_ms, parse_id, q};

/// Shared state of the handlers.
#[derive(Clone)]
pub struct AppState {
    /// The engine.
    pub engine: Arc<Engine>,
    /// The API token; mutations need it when set.
    pub token: Option<String>,
    /// Request counter for /metrics.
    pub requests: Arc<std::sync::atomic::AtomicU64>,
    /// Largest request body.
    pub body_limit: usize,
}

/// Largest request body by default.
pub const DEFAULT_BODY_LIMIT: usize = 64 * 1024 * 1024;

/// Compare secrets without leaking their common prefix through timing.
pub fn constant_time_eq(a: &str, b: &str) -> bool {
    let (a, b) = (a.as_bytes(), b.as_bytes());
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// An RFC 9457 problem document.
#[derive(Debug)]
pub struct Problem {
    status: StatusCode,
    title: &'static str,
    detail: String,
    extra: Option<Value>,
}

impl Problem {
    fn new(status: StatusCode, title: &'static str, detail: impl Into<String>) -> Problem {
        Problem { status, title, detail: detail.into(), extra: None }
    }
    fn bad_request(detail: impl Into<String>) -> Problem {
        Problem::new(StatusCode::BAD_REQUEST, "bad request", detail)
    }
    fn unprocessable(detail: impl Into<String>) -> Problem {
        Problem::new(StatusCode::UNPROCESSABLE_ENTITY, "unprocessable content", detail)
    }
    fn not_found(detail: impl Into<String>) -> Problem {
        Problem::new(StatusCode::NOT_FOUND, "not found", detail)
    }
    /// A 404 for a page's id.
    pub fn not_found_page(id: &str) -> Problem {
        Problem::not_found(format!("nothing called {id:?} here"))
    }
    /// A 500, logged.
    pub fn internal(error: impl std::fmt::Display) -> Problem {
        tracing::error!("request failed: {error}");
        Problem::new(StatusCode::INTERNAL_SERVER_ERROR, "internal error", error.to_string())
    }
    fn with(mut self, extra: Value) -> Problem {
        self.extra = Some(extra);
        self
    }
}

impl IntoResponse for Problem {
    fn into_response(self) -> Response {
        let mut body = json!({
            "type": "about:blank",
            "title": self.title,
            "status": self.status.as_u16(),
            "detail": self.detail,
        });
        if let (Some(Value::Object(extra)), Some(object)) = (self.extra, body.as_object_mut()) {
            object.extend(extra);
        }
        let mut response = (self.status, Json(body)).into_response();
        response
            .headers_mut()
            .insert(header::CONTENT_TYPE, HeaderValue::from_static("application/problem+json"));
        response
    }
}

impl From<Refusal> for Problem {
    fn from(refusal: Refusal) -> Problem {
        match refusal {
            Refusal::NotFound(detail) => Problem::not_found(detail),
            Refusal::Unprocessable(detail) => Problem::unprocessable(detail),
            Refusal::Conflict(detail) => Problem::new(StatusCode::CONFLICT, "conflict", detail),
            Refusal::Internal(error) => Problem::internal(format!("{error:#}")),
        }
    }
}

impl From<anyhow::Error> for Problem {
    fn from(error: anyhow::Error) -> Problem {
        Problem::internal(format!("{error:#}"))
    }
}

type ApiResult<T> = Result<T, Problem>;

/// Read a request body of at most `limit` bytes. A larger body is read to its end (up to
/// four times the limit) and discarded, so the client hears the 413 instead of a reset.
async fn read_body(body: Body, limit: usize) -> ApiResult<Bytes> {
    use futures_util::StreamExt;
    let mut stream = body.into_data_stream();
    let mut kept: Vec<u8> = Vec::new();
    let mut total = 0usize;
    while let Some(chunk) = stream.next().await {
        let chunk = chunk.map_err(|e| Problem::bad_request(format!("reading the body: {e}")))?;
        total += chunk.len();
        if total <= limit {
            kept.extend_from_slice(&chunk);
        } else if total > limit.saturating_mul(4) {
            break;
        }
    }
    if total > limit {
        return Err(Problem::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "payload too large",
            format!("the request body is over the size limit of {limit} bytes"),
        ));
    }
    Ok(Bytes::from(kept))
}

/// Parse a JSON body into `T`, naming the field at fault.
fn parse_json<T: serde::de::DeserializeOwned>(headers: &HeaderMap, bytes: &[u8]) -> ApiResult<T> {
    let content_type = content_type(headers);
    if content_type != "application/json" {
        return Err(Problem::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported media type",
            format!("expected application/json, got {content_type:?}"),
        ));
    }
    let mut deserializer = serde_json::Deserializer::from_slice(bytes);
    serde_path_to_error::deserialize(&mut deserializer).map_err(|error| {
        let path = error.path().to_string();
        let inner = error.into_inner();
        let detail = if path == "." { inner.to_string() } else { format!("{path}: {inner}") };
        if inner.is_syntax() || inner.is_eof() {
            Problem::bad_request(detail)
        } else {
            Problem::unprocessable(detail)
        }
    })
}

fn content_type(headers: &HeaderMap) -> String {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .map(|v| v.split(';').next().unwrap_or("").trim().to_ascii_lowercase())
        .unwrap_or_default()
}

fn id_of(text: &str, what: &str) -> ApiResult<i64> {
    parse_id(text).ok_or_else(|| Problem::not_found(format!("no {what} {text:?}")))
}

/// Paging parameters of every list endpoint.
#[derive(Debug, Deserialize)]
pub struct Page {
    page_size: Option<i64>,
    page_token: Option<String>,
}

impl Page {
    fn resolve(&self) -> ApiResult<(i64, i64)> {
        let size = self.page_size.unwrap_or(50);
        if !(1..=500).contains(&size) {
            return Err(Problem::bad_request(format!(
                "page_size must be between 1 and 500, got {size}"
            )));
        }
        let after = match &self.page_token {
            None => 0,
            Some(token) => token.parse::<i64>().ok().filter(|v| *v >= 0).ok_or_else(|| {
                Problem::bad_request(format!("page_token {token:?} is not valid"))
            })?,
        };
        Ok((after, size))
    }
}

fn page(items: Vec<Value>, last: Option<i64>, size: i64) -> Value {
    let mut out = json!({"items": items});
    if let Some(last) = last
        && out["items"].as_array().is_some_and(|items| items.len() as i64 == size)
    {
        out["next_page_token"] = json!(last.to_string());
    }
    out
}

/// The router.
pub fn router(state: AppState) -> Router {
    let api = Router::new()
        .route("/tasks", get(tasks))
        .route("/demonstrations", post(upload).get(list_demonstrations))
        .route("/demonstrations/{id}", get(get_demonstration).delete(delete_demonstration))
        .route("/demonstrations/{id}/episodes", get(get_episodes))
        .route("/experiments", post(launch).get(list_experiments))
        .route("/experiments/{id}", get(get_experiment))
        .route("/experiments/{id}/events", get(events))
        .route("/experiments/{id}/cancel", post(cancel))
        .route("/experiments/{id}/evaluations", post(evaluate))
        .route("/experiments/{id}/policy", get(policy))
        .route("/experiments/{id}/jobs", get(experiment_jobs))
        .route("/comparisons", post(launch_comparison))
        .route("/comparisons/{id}", get(get_comparison))
        .route("/workers", get(workers))
        .route("/events", get(all_events))
        .route("/teleop", get(crate::teleop::teleop))
        .route("/openapi.json", get(crate::openapi::document))
        .fallback(|| async { Problem::not_found("no such endpoint") });
    Router::new()
        .route("/", get(crate::web::overview))
        .route("/assets/{name}", get(crate::web::asset))
        .route("/launch", get(crate::web::launch))
        .route("/comparisons/{id}", get(crate::web::comparison))
        .route("/comparisons/{id}/charts/{name}", get(crate::web::comparison_chart))
        .route("/experiments/{id}", get(crate::web::experiment))
        .route("/experiments/{id}/charts/{name}", get(crate::web::chart))
        .route("/demonstrations", get(crate::web::demonstrations))
        .route("/demonstrations/{id}/replay", get(crate::web::replay))
        .route("/workers", get(crate::web::workers))
        .route("/teleop", get(crate::web::teleop))
        .nest("/api/v1", api)
        .route("/healthz", get(|| async { Json(json!({"status": "ok"})) }))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .layer(DefaultBodyLimit::disable())
        .layer(middleware::from_fn_with_state(state.clone(), guard))
        .with_state(state)
}

/// Count requests and require the token on mutations.
pub(crate) async fn guard(State(state): State<AppState>, request: Request, next: Next) -> Response {
    state.requests.fetch_add(1, Ordering::Relaxed);
    let mutating =
        !matches!(*request.method(), HttpMethod::GET | HttpMethod::HEAD | HttpMethod::OPTIONS);
    if mutating && let Some(token) = &state.token {
        let given = request
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        if !given.is_some_and(|given| constant_time_eq(given, token)) {
            // Read the body first, so the client is not cut off mid-upload and sees the answer.
            let _ = axum::body::to_bytes(request.into_body(), state.body_limit).await;
            let mut response = Problem::new(
                StatusCode::UNAUTHORIZED,
                "unauthorized",
                "this request needs Authorization: Bearer <ABS_API_TOKEN>",
            )
            .into_response();
            response
                .headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            return response;
        }
    }
    next.run(request).await
}

/// The tasks, their layouts, action tables and feature blocks.
#[utoipa::path(get, path = "/api/v1/tasks", responses((status = 200, description = "The four tasks: state layouts, action tables, feature blocks"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub async fn tasks() -> Json<Value> {
    let map = FeatureMap::new(Default::default(), WorldConfig::default().camera.height);
    let items: Vec<Value> = Task::ALL
        .iter()
        .map(|task| {
            json!({
                "name": task.name(),
                "horizon": task.horizon(),
                "state_layout": task.state_layout().iter().map(|v| json!({"name": v.name(), "unit": v.unit()})).collect::<Vec<_>>(),
                "actions": task.actions().map(|a| json!({"index": a.index, "name": a.name(), "velocity": a.velocity})).collect::<Vec<_>>(),
                "feature_blocks": Block::owned_by(*task).iter().map(|b| b.name()).collect::<Vec<_>>(),
            })
        })
        .collect();
    Json(json!({"items": items, "features": map.describe()}))
}

#[derive(Debug, Deserialize)]
pub(crate) struct UploadQuery {
    task: Option<String>,
    name: Option<String>,
    source: Option<String>,
}

fn demonstration_json(row: &store::DemonstrationRow) -> Value {
    json!({
        "id": row.id, "name": row.name, "task": row.task, "source": row.source,
        "sha256": row.sha256, "episodes": row.episodes, "steps": row.steps,
        "statistics": row.statistics, "created_at": row.created_at,
    })
}

/// Read, validate and canonicalise an uploaded set.
pub fn parse_upload(
    content_type: &str,
    bytes: &[u8],
    task: Option<&str>,
    name: Option<&str>,
    source: Option<&str>,
) -> ApiResult<DemonstrationSet> {
    let format = match content_type {
        "application/json" => Format::Json,
        "text/csv" => Format::Csv,
        "application/octet-stream" | "application/zip" | "application/x-npz" => Format::Npz,
        other => {
            return Err(Problem::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported media type",
                format!(
                    "content type {other:?}: send application/json, text/csv or \
                     application/octet-stream (NPZ)"
                ),
            ));
        }
    };
    let task = match task {
        Some(name) => {
            Some(name.parse::<Task>().map_err(|e| Problem::unprocessable(format!("task: {e}")))?)
        }
        None => None,
    };
    if format != Format::Json && task.is_none() {
        return Err(Problem::unprocessable("task: CSV and NPZ uploads need ?task="));
    }
    if bytes.is_empty() {
        return Err(Problem::unprocessable("the body is empty"));
    }
    let options = ReadOptions {
        task,
        name: Some(name.unwrap_or("upload").to_owned()),
        source: Some(source.unwrap_or("upload").to_owned()),
    };
    let mut set = demonstration::read(format, bytes, &options)
        .map_err(|e| Problem::unprocessable(e.to_string()))?;
    if format == Format::Json {
        if let Some(name) = name {
            name.clone_into(&mut set.name);
        }
        if let Some(source) = source {
            source.clone_into(&mut set.source);
        }
    }
    if set.episodes.is_empty() {
        return Err(Problem::unprocessable("episodes: the set has no episodes"));
    }
    if set.name.trim().is_empty() {
        return Err(Problem::unprocessable("name: must not be empty"));
    }
    Ok(set)
}

/// Store a validated set (idempotently, by content hash).
pub async fn store_set(
    engine: &Engine,
    set: &DemonstrationSet,
) -> ApiResult<(store::DemonstrationRow, bool)> {
    let data = demonstration::write(Format::Json, set)
        .map_err(|e| Problem::unprocessable(e.to_string()))?;
    let sha = Sha256::digest(&data).iter().map(|b| format!("{b:02x}")).collect::<String>();
    let statistics = serde_json::to_value(set.statistics()).map_err(Problem::internal)?;
    Ok(engine
        .store()
        .insert_demonstration(&NewDemonstration {
            name: &set.name,
            task: set.task.name(),
            source: &set.source,
            sha256: &sha,
            episodes: set.episodes.len() as i64,
            steps: set.steps() as i64,
            statistics: &statistics,
            data: &data,
        })
        .await?)
}

#[utoipa::path(post, path = "/api/v1/demonstrations", request_body(content = Object, description = "A demonstration set: JSON (application/json), CSV (text/csv, with ?task=&name=) or NPZ (application/octet-stream, with ?task=&name=)"), responses((status = 200, description = "Upload a demonstration set (JSON, CSV or NPZ); 201 new, 200 the same content again"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub(crate) async fn upload(
    State(state): State<AppState>,
    Query(query): Query<UploadQuery>,
    headers: HeaderMap,
    raw: Body,
) -> ApiResult<Response> {
    let bytes = read_body(raw, state.body_limit).await?;
    let set = parse_upload(
        &content_type(&headers),
        &bytes,
        query.task.as_deref(),
        query.name.as_deref(),
        query.source.as_deref(),
    )?;
    let (row, created) = store_set(&state.engine, &set).await?;
    let status = if created { StatusCode::CREATED } else { StatusCode::OK };
    let mut response = (status, Json(demonstration_json(&row))).into_response();
    if let Ok(location) = HeaderValue::from_str(&format!("/api/v1/demonstrations/{}", row.id)) {
        response.headers_mut().insert(header::LOCATION, location);
    }
    Ok(response)
}

#[utoipa::path(get, path = "/api/v1/demonstrations", responses((status = 200, description = "Demonstration sets, paginated"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub(crate) async fn list_demonstrations(
    State(state): State<AppState>,
    Query(paging): Query<Page>,
) -> ApiResult<Json<Value>> {
    let (after, size) = paging.resolve()?;
    let rows = state.engine.store().list_demonstrations(after, size).await?;
    let last = rows.last().and_then(|r| r.id.parse().ok());
    Ok(Json(page(rows.iter().map(demonstration_json).collect(), last, size)))
}

#[utoipa::path(get, path = "/api/v1/demonstrations/{id}", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "A demonstration set's metadata and statistics"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub(crate) async fn get_demonstration(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<Value>> {
    let key = id_of(&id, "demonstration set")?;
    let row = state
        .engine
        .store()
        .demonstration(key)
        .await?
        .ok_or_else(|| Problem::not_found(format!("no demonstration set {id}")))?;
    Ok(Json(demonstration_json(&row)))
}

#[utoipa::path(get, path = "/api/v1/demonstrations/{id}/episodes", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "A demonstration set's episodes (JSON document)"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub(crate) async fn get_episodes(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    let key = id_of(&id, "demonstration set")?;
    let data = state
        .engine
        .store()
        .demonstration_data(key)
        .await?
        .ok_or_else(|| Problem::not_found(format!("no demonstration set {id}")))?;
    Ok(([(header::CONTENT_TYPE, "application/json")], data).into_response())
}

#[utoipa::path(delete, path = "/api/v1/demonstrations/{id}", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "Delete a demonstration set (409 while an unfinished experiment uses it)"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub(crate) async fn delete_demonstration(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    let key = id_of(&id, "demonstration set")?;
    match state.engine.store().delete_demonstration(key).await? {
        DeleteOutcome::Deleted => Ok(StatusCode::NO_CONTENT.into_response()),
        DeleteOutcome::NotFound => Err(Problem::not_found(format!("no demonstration set {id}"))),
        DeleteOutcome::InUse(users) => Err(Problem::new(
            StatusCode::CONFLICT,
            "conflict",
            format!(
                "demonstration set {id} is in use by unfinished experiment(s) {}",
                users.iter().map(i64::to_string).collect::<Vec<_>>().join(", ")
            ),
        )
        .with(json!({"experiments": users.iter().map(i64::to_string).collect::<Vec<_>>()}))),
    }
}

/// Which test cases a launch evaluates on.
#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct EvaluationSpec {
    /// Number of cases (5).
    cases: Option<usize>,
    /// Seed the cases derive from (1).
    seed: Option<u64>,
}

impl EvaluationSpec {
    fn cases(&self, task: Task) -> ApiResult<Vec<TestCase>> {
        let count = self.cases.unwrap_or(FINAL_CASES);
        if !(1..=100).contains(&count) {
            return Err(Problem::unprocessable(format!(
                "evaluation.cases must be 1 to 100, got {count}"
            )));
        }
        Ok(test_cases(task, self.seed.unwrap_or(1), count))
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct LaunchBody {
    name: Option<String>,
    method: Method,
    task: Task,
    demonstrations: Vec<String>,
    #[serde(default)]
    seed: Option<u64>,
    #[serde(default)]
    config: ExperimentConfig,
    #[serde(default)]
    evaluation: EvaluationSpec,
}

fn demonstration_ids(ids: &[String], field: &str) -> ApiResult<Vec<i64>> {
    ids.iter()
        .enumerate()
        .map(|(index, id)| {
            parse_id(id).ok_or_else(|| {
                Problem::unprocessable(format!(
                    "{field}[{index}]: {id:?} is not a demonstration id"
                ))
            })
        })
        .collect()
}

#[utoipa::path(post, path = "/api/v1/experiments", request_body(content = Object, description = "{name, method, task, demonstrations, seed, config, evaluation}"), responses((status = 200, description = "Launch one experiment"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub(crate) async fn launch(
    State(state): State<AppState>,
    headers: HeaderMap,
    raw: Body,
) -> ApiResult<Response> {
    let bytes = read_body(raw, state.body_limit).await?;
    let request: LaunchBody = parse_json(&headers, &bytes)?;
    let seed = request.seed.unwrap_or(1);
    let launch = Launch {
        name: request.name.unwrap_or_else(|| {
            format!("{}-{}-seed{seed}", request.method.name(), request.task.name())
        }),
        method: request.method,
        task: request.task,
        demonstrations: demonstration_ids(&request.demonstrations, "demonstrations")?,
        seed,
        config: request.config,
        cases: request.evaluation.cases(request.task)?,
    };
    let id = state.engine.launch(launch).await.map_err(|refusal| match refusal {
        Refusal::NotFound(detail) => Problem::unprocessable(format!("demonstrations: {detail}")),
        other => other.into(),
    })?;
    let body = experiment_json(&state.engine, id, true).await?;
    Ok((StatusCode::CREATED, [(header::LOCATION, format!("/api/v1/experiments/{id}"))], Json(body))
        .into_response())
}

/// An experiment as the API shows it; `full` adds iterations and evaluations.
pub async fn experiment_json(engine: &Engine, id: i64, full: bool) -> ApiResult<Value> {
    let mut tx = engine.store().begin().await?;
    let row = q::experiment(&mut tx, id)
        .await?
        .ok_or_else(|| Problem::not_found(format!("no experiment {id}")))?;
    let value = experiment_value(&mut tx, &row, full).await?;
    tx.commit().await.map_err(Problem::internal)?;
    Ok(value)
}

pub(crate) async fn experiment_value(
    tx: &mut store::Tx,
    row: &store::ExperimentRow,
    full: bool,
) -> ApiResult<Value> {
    let config: Value = serde_json::from_str(&row.config).map_err(Problem::internal)?;
    let planned = config["irl_iterations"].as_u64().unwrap_or(0);
    let (done, t, spent) = q::iteration_count(tx, row.id).await?;
    // ETA: the iterations still planned at the mean pace so far (the loop may stop earlier,
    // once t ≤ ε).
    let remaining = (planned as i64 + 1 - done).max(0);
    let trained = done - 1;
    let eta = (trained > 0 && matches!(row.status.as_str(), "pending" | "running"))
        .then(|| spent / trained as f64 * remaining as f64);
    let demonstrations = q::experiment_demonstrations(tx, row.id).await?;
    let mut value = json!({
        "id": row.id.to_string(), "name": row.name, "method": row.method, "task": row.task,
        "seed": row.seed, "status": row.status, "reason": row.reason,
        "comparison": row.comparison_id.map(|c| c.to_string()), "role": row.role,
        "demonstrations": demonstrations.iter().map(i64::to_string).collect::<Vec<_>>(),
        "progress": {"iteration": (done - 1).max(0), "iterations": if row.method == "bc" { 0 } else { planned }, "t": t, "eta_seconds": eta},
        "created_at": row.created_at, "updated_at": row.updated_at,
    });
    let policy = q::policy(tx, row.id).await?;
    value["policy"] = match &policy {
        Some((iteration, _)) => {
            json!({"iteration": iteration, "url": format!("/api/v1/experiments/{}/policy", row.id)})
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
        value["expert"] = serde_json::from_str(&row.expert).map_err(Problem::internal)?;
        value["selected"] = json!(row.selected);
        value["mixture"] = row
            .mixture
            .as_deref()
            .map_or(Ok(Value::Null), serde_json::from_str)
            .map_err(Problem::internal)?;
        let iterations = q::iterations(tx, row.id).await?;
        value["iterations"] = iterations
            .iter()
            .map(|it| -> ApiResult<Value> {
                Ok(json!({
                    "index": it.index, "t": it.t,
                    "w": serde_json::from_str::<Value>(&it.w).map_err(Problem::internal)?,
                    "mu": serde_json::from_str::<Value>(&it.mu).map_err(Problem::internal)?,
                    "mu_std": serde_json::from_str::<Value>(&it.mu_std).map_err(Problem::internal)?,
                    "dqn": serde_json::from_str::<Value>(&it.dqn).map_err(Problem::internal)?,
                    "seconds": it.seconds,
                }))
            })
            .collect::<ApiResult<Vec<Value>>>()?
            .into();
        value["evaluations"] = evaluations
            .iter()
            .filter(|e| e.purpose == "request")
            .map(|e| evaluation_value(e, false))
            .collect::<ApiResult<Vec<Value>>>()?
            .into();
    }
    Ok(value)
}

fn case_results(row: &store::EvaluationRow) -> ApiResult<Option<Vec<CaseResult>>> {
    row.results.as_deref().map(serde_json::from_str).transpose().map_err(Problem::internal)
}

fn evaluation_value(row: &store::EvaluationRow, trajectories: bool) -> ApiResult<Value> {
    let results = case_results(row)?;
    let mut value = json!({
        "id": row.id.to_string(), "status": row.status, "agent": row.agent, "task": row.task,
        "experiment": row.experiment_id.map(|e| e.to_string()),
        "comparison": row.comparison_id.map(|c| c.to_string()), "purpose": row.purpose,
        "cases": serde_json::from_str::<Value>(&row.cases).map_err(Problem::internal)?,
    });
    if let Some(results) = results {
        let summary = abs_core::evaluation::summarise(&results);
        value["summary"] = json!({
            "distance_error": summary.distance_error, "radius_error": summary.radius_error,
            "in_view_rate": summary.in_view_rate,
        });
        value["results"] = results
            .iter()
            .map(|r| {
                let mut case = json!({
                    "case": r.case, "distance_error": r.distance_error, "radius_error": r.radius_error,
                    "in_view_rate": r.in_view_rate, "steps": r.steps,
                });
                if trajectories {
                    case["trajectory"] = json!(r.trajectory);
                }
                case
            })
            .collect::<Vec<_>>()
            .into();
    }
    Ok(value)
}

#[derive(Debug, Deserialize)]
pub(crate) struct ListQuery {
    page_size: Option<i64>,
    page_token: Option<String>,
    comparison: Option<String>,
}

#[utoipa::path(get, path = "/api/v1/experiments", responses((status = 200, description = "Experiments, paginated"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub(crate) async fn list_experiments(
    State(state): State<AppState>,
    Query(query): Query<ListQuery>,
) -> ApiResult<Json<Value>> {
    let (after, size) =
        Page { page_size: query.page_size, page_token: query.page_token }.resolve()?;
    let comparison = query.comparison.as_deref().map(|c| id_of(c, "comparison")).transpose()?;
    let mut tx = state.engine.store().begin().await?;
    let rows = q::experiments(&mut tx, after, size, comparison).await?;
    let mut items = Vec::with_capacity(rows.len());
    for row in &rows {
        items.push(experiment_value(&mut tx, row, false).await?);
    }
    tx.commit().await.map_err(Problem::internal)?;
    Ok(Json(page(items, rows.last().map(|r| r.id), size)))
}

/// The newest `limit` experiment summaries older than id `before`, newest first.
pub async fn latest_experiments(engine: &Engine, before: i64, limit: i64) -> ApiResult<Vec<Value>> {
    let mut tx = engine.store().begin().await?;
    let rows = q::latest_experiments(&mut tx, before, limit).await?;
    let mut items = Vec::with_capacity(rows.len());
    for row in &rows {
        items.push(experiment_value(&mut tx, row, false).await?);
    }
    tx.commit().await.map_err(Problem::internal)?;
    Ok(items)
}

/// The newest comparisons with their status: id, name, status, experiments.
pub async fn latest_comparisons(engine: &Engine, limit: i64) -> ApiResult<Vec<Value>> {
    let mut tx = engine.store().begin().await?;
    let groups = q::latest_comparisons(&mut tx, limit).await?;
    let mut items = Vec::new();
    for (id, name, created_at) in groups {
        let members = q::experiments(&mut tx, 0, 10_000, Some(id)).await?;
        let statuses: Vec<&str> = members.iter().map(|m| m.status.as_str()).collect();
        items.push(json!({"id": id.to_string(), "name": name, "created_at": created_at,
                          "status": group_status(&statuses), "experiments": members.len()}));
    }
    tx.commit().await.map_err(Problem::internal)?;
    Ok(items)
}

/// A group's status from its members'.
fn group_status(statuses: &[&str]) -> &'static str {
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

#[utoipa::path(get, path = "/api/v1/experiments/{id}", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "An experiment with its iterations, policy and evaluation"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub(crate) async fn get_experiment(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<Value>> {
    let key = id_of(&id, "experiment")?;
    Ok(Json(experiment_json(&state.engine, key, true).await?))
}

#[utoipa::path(post, path = "/api/v1/experiments/{id}/cancel", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "Cancel an experiment"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub(crate) async fn cancel(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<Value>> {
    let key = id_of(&id, "experiment")?;
    let status = state.engine.cancel(key).await?;
    Ok(Json(json!({"id": id, "status": status})))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct EvaluateBody {
    cases: Vec<CaseBody>,
    #[serde(default)]
    wait_seconds: Option<u64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CaseBody {
    seed: u64,
    #[serde(default)]
    sequence: Option<Vec<u8>>,
}

#[utoipa::path(post, path = "/api/v1/experiments/{id}/evaluations", request_body(content = Object, description = "{cases: [{seed, sequence}], wait_seconds}"), params(("id" = String, Path, description = "The id")), responses((status = 200, description = "Evaluate the selected policy on given cases"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub(crate) async fn evaluate(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    raw: Body,
) -> ApiResult<Response> {
    let key = id_of(&id, "experiment")?;
    let bytes = read_body(raw, state.body_limit).await?;
    let request: EvaluateBody = parse_json(&headers, &bytes)?;
    if request.cases.is_empty() || request.cases.len() > 100 {
        return Err(Problem::unprocessable("cases: give 1 to 100 cases"));
    }
    let mut cases = Vec::new();
    for (index, case) in request.cases.iter().enumerate() {
        let sequence = match &case.sequence {
            None => None,
            Some(s) => Some(<[u8; 4]>::try_from(s.as_slice()).map_err(|_| {
                Problem::unprocessable(format!(
                    "cases[{index}].sequence: give 4 patterns, got {}",
                    s.len()
                ))
            })?),
        };
        // Test cases live in the evaluation half of the seed space.
        cases.push(TestCase { seed: abs_core::evaluation::evaluation_seed(case.seed), sequence });
    }
    let wait = Duration::from_secs(request.wait_seconds.unwrap_or(120).min(600));
    let (evaluation, row) = state.engine.evaluate(key, cases, wait).await?;
    match row {
        Some(row) if row.status == "succeeded" => {
            Ok((StatusCode::OK, Json(evaluation_value(&row, true)?)).into_response())
        }
        Some(row) => Err(Problem::internal(format!("evaluation {} {}", row.id, row.status))),
        None => Ok((
            StatusCode::ACCEPTED,
            Json(json!({"id": evaluation.to_string(), "status": "pending",
                        "url": format!("/api/v1/experiments/{id}")})),
        )
            .into_response()),
    }
}

#[utoipa::path(get, path = "/api/v1/experiments/{id}/policy", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "The selected policy as safetensors"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub(crate) async fn policy(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    let key = id_of(&id, "experiment")?;
    let mut tx = state.engine.store().begin().await?;
    let row = q::experiment(&mut tx, key)
        .await?
        .ok_or_else(|| Problem::not_found(format!("no experiment {id}")))?;
    let (_, data) = q::policy(&mut tx, key).await?.ok_or_else(|| {
        Problem::new(
            StatusCode::CONFLICT,
            "conflict",
            format!("experiment {id} has no policy yet (status {})", row.status),
        )
    })?;
    tx.commit().await.map_err(Problem::internal)?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_owned()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{}.safetensors\"", row.name),
            ),
        ],
        data,
    )
        .into_response())
}

#[utoipa::path(get, path = "/api/v1/experiments/{id}/jobs", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "An experiment's jobs and their attempts"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub(crate) async fn experiment_jobs(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<Value>> {
    let key = id_of(&id, "experiment")?;
    let mut tx = state.engine.store().begin().await?;
    q::experiment(&mut tx, key)
        .await?
        .ok_or_else(|| Problem::not_found(format!("no experiment {id}")))?;
    let jobs = q::experiment_jobs(&mut tx, key).await?;
    let mut items = Vec::new();
    for job in &jobs {
        let attempts = q::job_attempts(&mut tx, job.id).await?;
        items.push(json!({
            "id": job.id.to_string(), "kind": job.kind, "iteration": job.iteration,
            "candidate": job.candidate, "state": job.state, "attempts": attempts,
            "worker": job.worker_id, "error": job.error, "lease_expires_at": job.lease_expires_at,
        }));
    }
    tx.commit().await.map_err(Problem::internal)?;
    Ok(Json(json!({"items": items})))
}

fn sse_event(event: &Event) -> SseEvent {
    SseEvent::default()
        .id(event.id.to_string())
        .event(event.kind.clone())
        .data(json!({"experiment": event.experiment_id.map(|e| e.to_string()), "kind": event.kind, "data": event.data}).to_string())
}

#[utoipa::path(get, path = "/api/v1/experiments/{id}/events", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "Server-Sent Events: the experiment's progress, replayed from the start (or after Last-Event-ID), then live"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub(crate) async fn events(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> ApiResult<Sse<impl Stream<Item = Result<SseEvent, Infallible>>>> {
    let key = id_of(&id, "experiment")?;
    let mut tx = state.engine.store().begin().await?;
    q::experiment(&mut tx, key)
        .await?
        .ok_or_else(|| Problem::not_found(format!("no experiment {id}")))?;
    tx.commit().await.map_err(Problem::internal)?;
    event_stream(&state, Some(key), last_event_id(&headers).unwrap_or(0)).await
}

#[utoipa::path(get, path = "/api/v1/events", responses((status = 200, description = "Server-Sent Events of every experiment: live, or replayed after Last-Event-ID")))]
pub(crate) async fn all_events(
    State(state): State<AppState>,
    headers: HeaderMap,
) -> ApiResult<Sse<impl Stream<Item = Result<SseEvent, Infallible>>>> {
    // Without Last-Event-ID the stream starts now; with it, it replays what was missed.
    let after = last_event_id(&headers).unwrap_or(i64::MAX);
    event_stream(&state, None, after).await
}

fn last_event_id(headers: &HeaderMap) -> Option<i64> {
    headers.get("last-event-id").and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<i64>().ok())
}

/// Stored events after `after` (of one experiment, or all), then live ones.
async fn event_stream(
    state: &AppState,
    experiment: Option<i64>,
    after: i64,
) -> ApiResult<Sse<impl Stream<Item = Result<SseEvent, Infallible>> + use<>>> {
    // Subscribe first, then read the stored events, so nothing falls between the two.
    let live = state.engine.subscribe();
    let backlog: Vec<Event> = if after == i64::MAX {
        Vec::new()
    } else {
        let mut tx = state.engine.store().begin().await?;
        let stored = q::events(&mut tx, experiment, after).await?;
        tx.commit().await.map_err(Problem::internal)?;
        stored
            .into_iter()
            .map(|e| Event {
                id: e.id,
                experiment_id: e.experiment_id,
                kind: e.kind,
                data: serde_json::from_str(&e.data).unwrap_or(Value::Null),
            })
            .collect()
    };
    let last = backlog.last().map_or(if after == i64::MAX { 0 } else { after }, |e| e.id);
    // The stream ends when the coordinator shuts down, so a graceful shutdown does not wait
    // on open event streams.
    let closed = Box::pin(state.engine.closed());
    let stream = futures_util::stream::unfold(
        (std::collections::VecDeque::from(backlog), live, last, closed),
        move |(mut backlog, mut live, mut last, mut closed)| async move {
            if let Some(event) = backlog.pop_front() {
                return Some((Ok(sse_event(&event)), (backlog, live, last, closed)));
            }
            loop {
                let received = tokio::select! {
                    received = live.recv() => received,
                    () = &mut closed => return None,
                };
                match received {
                    Ok(event)
                        if experiment.is_none_or(|e| event.experiment_id == Some(e))
                            && event.id > last =>
                    {
                        last = event.id;
                        return Some((Ok(sse_event(&event)), (backlog, live, last, closed)));
                    }
                    Ok(_) => {}
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {
                        // Fell behind: the client reconnects from its last id and replays.
                        return Some((
                            Ok(SseEvent::default().event("lagged").data("{}")),
                            (backlog, live, last, closed),
                        ));
                    }
                    Err(tokio::sync::broadcast::error::RecvError::Closed) => return None,
                }
            }
        },
    );
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(10))))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ComparisonBody {
    name: Option<String>,
    /// Demonstration ids per task.
    demonstrations: BTreeMap<String, Vec<String>>,
    #[serde(default)]
    seeds: Option<Vec<u64>>,
    #[serde(default)]
    fusions: Option<Vec<Fusion>>,
    #[serde(default)]
    bc: bool,
    #[serde(default)]
    primitive_irl: bool,
    #[serde(default)]
    config: ExperimentConfig,
    #[serde(default)]
    primitive_config: Option<ExperimentConfig>,
    #[serde(default)]
    evaluation: EvaluationSpec,
}

#[utoipa::path(post, path = "/api/v1/comparisons", request_body(content = Object, description = "{name, demonstrations: {task: [ids]}, seeds, fusions, bc, primitive_irl, config, primitive_config, evaluation}"), responses((status = 200, description = "Launch ABS vs composite IRL (and baselines) as a group"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub(crate) async fn launch_comparison(
    State(state): State<AppState>,
    headers: HeaderMap,
    raw: Body,
) -> ApiResult<Response> {
    let bytes = read_body(raw, state.body_limit).await?;
    let request: ComparisonBody = parse_json(&headers, &bytes)?;
    let raw: Value =
        serde_json::from_slice(&bytes).map_err(|e| Problem::bad_request(e.to_string()))?;
    let mut by_task: BTreeMap<Task, Vec<i64>> = BTreeMap::new();
    for (task, ids) in &request.demonstrations {
        let parsed: Task = task
            .parse()
            .map_err(|e| Problem::unprocessable(format!("demonstrations.{task}: {e}")))?;
        by_task.insert(parsed, demonstration_ids(ids, &format!("demonstrations.{task}"))?);
    }
    let combined = by_task.get(&Task::Combined).cloned().unwrap_or_default();
    if combined.is_empty() {
        return Err(Problem::unprocessable(
            "demonstrations.combined: composite IRL needs combined demonstrations",
        ));
    }
    let subtasks: Vec<i64> = [Task::FixedAltitude, Task::Climb, Task::Descend]
        .iter()
        .flat_map(|t| by_task.get(t).cloned().unwrap_or_default())
        .collect();
    if subtasks.is_empty() {
        return Err(Problem::unprocessable(
            "demonstrations: ABS needs fixed-altitude, climb and descend demonstrations",
        ));
    }
    let seeds = request.seeds.clone().unwrap_or_else(|| vec![1]);
    if seeds.is_empty() || seeds.len() > 32 {
        return Err(Problem::unprocessable("seeds: give 1 to 32 seeds"));
    }
    let fusions = request.fusions.clone().unwrap_or_else(|| vec![Fusion::Mean, Fusion::Block]);
    if fusions.is_empty() {
        return Err(Problem::unprocessable("fusions: give at least one fusion"));
    }
    let name = request.name.clone().unwrap_or_else(|| "comparison".into());
    let combined_cases = request.evaluation.cases(Task::Combined)?;
    let mut launches = Vec::new();
    let mut demonstrator = vec![(Task::Combined, combined_cases.clone())];
    for seed in &seeds {
        let experiment = |method: Method,
                          task: Task,
                          ids: Vec<i64>,
                          config: ExperimentConfig,
                          label: String,
                          cases: Vec<TestCase>| Launch {
            name: format!("{name}/{label}-seed{seed}"),
            method,
            task,
            demonstrations: ids,
            seed: *seed,
            config,
            cases,
        };
        launches.push((
            "irl".to_owned(),
            experiment(
                Method::Irl,
                Task::Combined,
                combined.clone(),
                request.config.clone(),
                "irl-combined".into(),
                combined_cases.clone(),
            ),
        ));
        for fusion in &fusions {
            let config = ExperimentConfig { fusion: Some(*fusion), ..request.config.clone() };
            launches.push((
                format!("abs-{}", fusion.name()),
                experiment(
                    Method::Abs,
                    Task::Combined,
                    subtasks.clone(),
                    config,
                    format!("abs-{}", fusion.name()),
                    combined_cases.clone(),
                ),
            ));
        }
        if request.bc {
            launches.push((
                "bc".to_owned(),
                experiment(
                    Method::Bc,
                    Task::Combined,
                    combined.clone(),
                    request.config.clone(),
                    "bc".into(),
                    combined_cases.clone(),
                ),
            ));
        }
        if request.primitive_irl {
            for task in [Task::FixedAltitude, Task::Climb, Task::Descend] {
                let Some(ids) = by_task.get(&task).filter(|ids| !ids.is_empty()) else { continue };
                let config = request
                    .primitive_config
                    .clone()
                    .unwrap_or_else(|| ExperimentConfig { hidden: None, ..request.config.clone() });
                let cases = request.evaluation.cases(task)?;
                launches.push((
                    "irl".to_owned(),
                    experiment(
                        Method::Irl,
                        task,
                        ids.clone(),
                        config,
                        format!("irl-{}", task.name()),
                        cases.clone(),
                    ),
                ));
                if *seed == seeds[0] {
                    demonstrator.push((task, cases));
                }
            }
        }
    }
    let (group, ids) =
        state.engine.launch_comparison(&name, &raw, &launches, &demonstrator).await.map_err(
            |refusal| match refusal {
                Refusal::NotFound(detail) => {
                    Problem::unprocessable(format!("demonstrations: {detail}"))
                }
                other => other.into(),
            },
        )?;
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, format!("/api/v1/comparisons/{group}"))],
        Json(json!({"id": group.to_string(), "name": name, "experiments": ids.iter().map(i64::to_string).collect::<Vec<_>>()})),
    )
        .into_response())
}

/// Per task and role, the final evaluations' case results of a comparison (runs of a role
/// pooled over seeds; the demonstrator's under "demonstrator").
pub type ComparisonResults = BTreeMap<(Task, String), Vec<CaseResult>>;

/// Tables II and III from a comparison's results.
fn tables(results: &ComparisonResults) -> (Vec<reproduce::Row>, Vec<reproduce::Row>) {
    let mut table2 = Vec::new();
    let mut table3 = Vec::new();
    for task in Task::ALL {
        let Some(demo) = results.get(&(task, "demonstrator".to_owned())) else { continue };
        let demo_distance = abs_core::evaluation::samples(demo, false);
        let demo_radius = abs_core::evaluation::samples(demo, true);
        let table = if task == Task::Combined { &mut table3 } else { &mut table2 };
        table.push(reproduce::row(
            task,
            "demonstrator",
            None,
            None,
            demo,
            &demo_distance,
            &demo_radius,
        ));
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
            table.push(reproduce::row(
                task,
                agent,
                fusion,
                Some(role.clone()),
                cases,
                &demo_distance,
                &demo_radius,
            ));
        }
    }
    (table2, table3)
}

/// A comparison's results, for its tables and charts.
pub async fn comparison_results(engine: &Engine, id: i64) -> ApiResult<ComparisonResults> {
    let mut tx = engine.store().begin().await?;
    q::comparison(&mut tx, id)
        .await?
        .ok_or_else(|| Problem::not_found(format!("no comparison {id}")))?;
    let rows = q::experiments(&mut tx, 0, 10_000, Some(id)).await?;
    let mut results: ComparisonResults = BTreeMap::new();
    for row in &rows {
        let task: Task = row.task.parse().map_err(|_| Problem::internal("stored task"))?;
        for evaluation in q::evaluations_of(&mut tx, Some(row.id), None).await? {
            if evaluation.purpose == "final"
                && let Some(cases) = case_results(&evaluation)?
            {
                results
                    .entry((task, row.role.clone().unwrap_or_else(|| row.method.clone())))
                    .or_default()
                    .extend(cases);
            }
        }
    }
    for evaluation in q::evaluations_of(&mut tx, None, Some(id)).await? {
        if evaluation.agent == "demonstrator"
            && let Some(cases) = case_results(&evaluation)?
        {
            let task: Task =
                evaluation.task.parse().map_err(|_| Problem::internal("stored task"))?;
            results.entry((task, "demonstrator".into())).or_default().extend(cases);
        }
    }
    tx.commit().await.map_err(Problem::internal)?;
    Ok(results)
}

/// A comparison with its Tables II and III.
pub async fn comparison_json(engine: &Engine, id: i64) -> ApiResult<Value> {
    let mut tx = engine.store().begin().await?;
    let (name, _, created_at) = q::comparison(&mut tx, id)
        .await?
        .ok_or_else(|| Problem::not_found(format!("no comparison {id}")))?;
    let rows = q::experiments(&mut tx, 0, 10_000, Some(id)).await?;
    let mut experiments = Vec::new();
    for row in &rows {
        experiments.push(experiment_value(&mut tx, row, false).await?);
    }
    tx.commit().await.map_err(Problem::internal)?;
    let results = comparison_results(engine, id).await?;
    let (table2, table3) = tables(&results);
    let statuses: Vec<&str> = rows.iter().map(|r| r.status.as_str()).collect();
    let status = group_status(&statuses);
    Ok(json!({
        "id": id.to_string(), "name": name, "status": status, "created_at": created_at,
        "experiments": experiments, "table2": table2, "table3": table3, "alpha": reproduce::ALPHA,
    }))
}

#[utoipa::path(get, path = "/api/v1/comparisons/{id}", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "A comparison with Tables II and III"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub(crate) async fn get_comparison(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<Value>> {
    let key = id_of(&id, "comparison")?;
    Ok(Json(comparison_json(&state.engine, key).await?))
}

/// Workers heard from in the last two minutes.
pub async fn workers_json(engine: &Engine) -> ApiResult<Value> {
    let mut tx = engine.store().begin().await?;
    let rows = q::workers(&mut tx, now_ms() - 120_000).await?;
    tx.commit().await.map_err(Problem::internal)?;
    Ok(json!({"items": rows}))
}

#[utoipa::path(get, path = "/api/v1/workers", responses((status = 200, description = "Connected workers"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub(crate) async fn workers(State(state): State<AppState>) -> ApiResult<Json<Value>> {
    Ok(Json(workers_json(&state.engine).await?))
}

#[utoipa::path(get, path = "/readyz", responses((status = 200, description = "Readiness: the database answers"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub(crate) async fn readyz(State(state): State<AppState>) -> Response {
    if state.engine.store().ping().await {
        Json(json!({"status": "ready"})).into_response()
    } else {
        Problem::new(StatusCode::SERVICE_UNAVAILABLE, "not ready", "the database does not answer")
            .into_response()
    }
}

#[utoipa::path(get, path = "/metrics", responses((status = 200, description = "Prometheus metrics"), (status = "4XX", description = "A problem document (RFC 9457)", content_type = "application/problem+json")))]
pub(crate) async fn metrics(State(state): State<AppState>) -> ApiResult<Response> {
    let counters = &state.engine.counters;
    let mut text = String::new();
    let mut counter = |name: &str, help: &str, value: u64| {
        text.push_str(&format!("# HELP {name} {help}\n# TYPE {name} counter\n{name} {value}\n"));
    };
    counter(
        "abs_http_requests_total",
        "HTTP requests served.",
        state.requests.load(Ordering::Relaxed),
    );
    counter(
        "abs_jobs_claimed_total",
        "Jobs leased to workers.",
        counters.claims.load(Ordering::Relaxed),
    );
    counter(
        "abs_jobs_completed_total",
        "Job results accepted.",
        counters.completions.load(Ordering::Relaxed),
    );
    counter(
        "abs_jobs_failed_total",
        "Failures reported by workers.",
        counters.failures.load(Ordering::Relaxed),
    );
    counter(
        "abs_leases_expired_total",
        "Leases that ran out.",
        counters.expired.load(Ordering::Relaxed),
    );
    counter(
        "abs_stale_attempts_total",
        "Calls refused for a stale attempt.",
        counters.stale.load(Ordering::Relaxed),
    );
    counter(
        "abs_completion_seconds_total",
        "Seconds spent storing job results.",
        counters.completion_micros.load(Ordering::Relaxed) / 1_000_000,
    );
    let mut tx = state.engine.store().begin().await?;
    let counts = q::counts(&mut tx).await?;
    let online = q::workers(&mut tx, now_ms() - 30_000).await?.len();
    tx.commit().await.map_err(Problem::internal)?;
    text.push_str("# HELP abs_experiments Experiments by status.\n# TYPE abs_experiments gauge\n");
    for (table, key, value) in counts.iter().filter(|c| c.0 == "experiments") {
        let _ = table;
        text.push_str(&format!("abs_experiments{{status=\"{key}\"}} {value}\n"));
    }
    text.push_str("# HELP abs_jobs Jobs by state.\n# TYPE abs_jobs gauge\n");
    for (_, key, value) in counts.iter().filter(|c| c.0 == "jobs") {
        text.push_str(&format!("abs_jobs{{state=\"{key}\"}} {value}\n"));
    }
    text.push_str(&format!("# HELP abs_workers_online Workers heard from in the last 30 s.\n# TYPE abs_workers_online gauge\nabs_workers_online {online}\n"));
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], Body::from(text)).into_response())
}
