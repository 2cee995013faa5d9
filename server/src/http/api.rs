//! The REST API of docs/service.md under `/api/v1` (axum): JSON in and out, errors as RFC 9457
//! problem documents, bearer-token auth for mutations, Server-Sent Events for progress, and
//! the health, readiness and Prometheus endpoints.

use std::collections::BTreeMap;
use std::convert::Infallible;
use std::sync::atomic::Ordering;
use std::time::Duration;

use abs_core::Task;
use abs_core::demonstration::{self, DemonstrationSet, Format, ReadOptions};
use abs_core::evaluation::{TestCase, test_cases};
use abs_core::experiment::{ExperimentConfig, Method};
use abs_core::features::{Block, FeatureMap};
use abs_core::irl::Fusion;
use abs_core::sim::WorldConfig;
use axum::Json;
use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use futures_util::stream::Stream;
use serde::Deserialize;
use serde_json::{Value, json};

use super::AppState;
use super::problem::{
    ApiQuery, ApiResult, JSON_BODY_LIMIT, Page, Problem, Seed, bounded_name, content_type,
    heavy_turn, id_of, json_only, page, parse_json, read_body,
};
use crate::coordinator::store::{DeleteOutcome, parse_id};
use crate::coordinator::views::evaluation_value;
use crate::coordinator::{Event, FINAL_CASES, Launch, Refusal};

/// The tasks, their layouts, action tables and feature blocks.
#[utoipa::path(get, path = "/api/v1/tasks", responses((status = 200, description = "The four tasks: state layouts, action tables, feature blocks")))]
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

/// Read, validate and canonicalise an uploaded set.
pub fn parse_upload(
    content_type: &str,
    bytes: &[u8],
    task: Option<&str>,
    name: Option<&str>,
    source: Option<&str>,
    memory: usize,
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
        max_parsed_bytes: Some(memory),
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
    bounded_name("name", &set.name)?;
    bounded_name("source", &set.source)?;
    Ok(set)
}

#[utoipa::path(post, path = "/api/v1/demonstrations", request_body(content = Object, description = "A demonstration set: JSON (application/json), CSV (text/csv, with ?task=&name=) or NPZ (application/octet-stream, with ?task=&name=)"), responses((status = 200, description = "Upload a demonstration set (JSON, CSV or NPZ); 201 new, 200 the same content again")))]
pub(crate) async fn upload(
    State(state): State<AppState>,
    ApiQuery(query): ApiQuery<UploadQuery>,
    headers: HeaderMap,
    raw: Body,
) -> ApiResult<Response> {
    // The body waits for room among the bodies held at once before it is buffered, then for
    // a turn among the uploads parsed at once.
    let bytes = read_body(raw, state.body_limit, &state.bodies).await?;
    let _turn = heavy_turn(&state.heavy).await?;
    // Reading and checking a large set takes a while: off the async runtime, within the
    // memory a request may use.
    let content = content_type(&headers);
    let memory = state.engine.settings().request_memory;
    let set = tokio::task::spawn_blocking(move || {
        parse_upload(
            &content,
            &bytes,
            query.task.as_deref(),
            query.name.as_deref(),
            query.source.as_deref(),
            memory,
        )
    })
    .await
    .map_err(Problem::internal)??;
    let (view, id, created) = state.engine.store_demonstration(&set).await?;
    let status = if created { StatusCode::CREATED } else { StatusCode::OK };
    let mut response = (status, Json(view)).into_response();
    if let Ok(location) = HeaderValue::from_str(&format!("/api/v1/demonstrations/{id}")) {
        response.headers_mut().insert(header::LOCATION, location);
    }
    Ok(response)
}

#[utoipa::path(get, path = "/api/v1/demonstrations", responses((status = 200, description = "Demonstration sets, paginated")))]
pub(crate) async fn list_demonstrations(
    State(state): State<AppState>,
    ApiQuery(paging): ApiQuery<Page>,
) -> ApiResult<Json<Value>> {
    let (after, size) = paging.resolve()?;
    let (items, last) = state.engine.demonstrations_view(after, size).await?;
    Ok(Json(page(items, last, size)))
}

#[utoipa::path(get, path = "/api/v1/demonstrations/{id}", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "A demonstration set's metadata and statistics")))]
pub(crate) async fn get_demonstration(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<Value>> {
    let key = id_of(&id, "demonstration set")?;
    Ok(Json(state.engine.demonstration_view(key).await?))
}

#[derive(Debug, Deserialize)]
pub(crate) struct EpisodesQuery {
    format: Option<String>,
    dataset_id: Option<String>,
}

#[utoipa::path(get, path = "/api/v1/demonstrations/{id}/episodes", params(("id" = String, Path, description = "The id"), ("format" = Option<String>, Query, description = "json (the default: the JSON document), csv, npz, imitation (imitation's Hugging Face datasets directory, as a tar archive) or minari (a Minari 0.5 dataset laid out as MINARI_DATASETS_PATH holds it, as a tar archive)"), ("dataset_id" = Option<String>, Query, description = "The Minari dataset id (format=minari; default abs/<task>-v0)")), responses((status = 200, description = "A demonstration set's episodes in the format asked for")))]
pub(crate) async fn get_episodes(
    State(state): State<AppState>,
    Path(id): Path<String>,
    ApiQuery(query): ApiQuery<EpisodesQuery>,
) -> ApiResult<Response> {
    let key = id_of(&id, "demonstration set")?;
    let format = query.format.as_deref().unwrap_or("json");
    if !matches!(format, "json" | "csv" | "npz" | "imitation" | "minari") {
        return Err(Problem::bad_request(format!(
            "format: json, csv, npz, imitation or minari, got {format:?}"
        )));
    }
    if query.dataset_id.is_some() && format != "minari" {
        return Err(Problem::bad_request("dataset_id: only with format=minari"));
    }
    if let Some(dataset_id) = &query.dataset_id {
        crate::datasets::check_dataset_id(dataset_id)
            .map_err(|e| Problem::bad_request(e.to_string()))?;
    }
    // Every format is made in a heavy turn (the stored set read, parsed and converted), held
    // until its response is sent in full.
    let turn = heavy_turn(&state.heavy).await?;
    let data = state.engine.demonstration_data(key).await?;
    let disposition = |extension: &str| attachment(&format!("demonstrations-{key}.{extension}"));
    if format == "json" {
        return Ok((
            [(header::CONTENT_TYPE, "application/json".to_owned())],
            super::download::held(data, turn),
        )
            .into_response());
    }
    let memory = state.engine.settings().request_memory;
    let format = format.to_owned();
    if format == "csv" || format == "npz" {
        let (content_type, extension, bytes) =
            tokio::task::spawn_blocking(move || convert_stored(&data, &format, memory))
                .await
                .map_err(Problem::internal)??;
        return Ok((
            [
                (header::CONTENT_TYPE, content_type.to_owned()),
                (header::CONTENT_DISPOSITION, disposition(extension)),
            ],
            super::download::held(bytes, turn),
        )
            .into_response());
    }
    // The archives are written as the client reads them: once the set is read and checked
    // (a refusal is still a problem document), entry by entry into a bounded channel.
    let (writer, body) = super::download::channel(turn);
    let (ready, checked) = tokio::sync::oneshot::channel::<ApiResult<()>>();
    tokio::task::spawn_blocking(move || {
        stream_archive(&data, &format, query.dataset_id.as_deref(), key, memory, ready, writer)
    });
    match checked.await {
        Ok(Ok(())) => {}
        Ok(Err(problem)) => return Err(problem),
        Err(_) => return Err(Problem::internal(anyhow::anyhow!("the export stopped"))),
    }
    Ok((
        [
            (header::CONTENT_TYPE, "application/x-tar".to_owned()),
            (header::CONTENT_DISPOSITION, disposition("tar")),
        ],
        body,
    )
        .into_response())
}

/// Read a stored set (its JSON document) within `memory`.
fn read_stored(data: &[u8], memory: usize) -> ApiResult<DemonstrationSet> {
    let options = ReadOptions { max_parsed_bytes: Some(memory), ..ReadOptions::default() };
    demonstration::read(Format::Json, data, &options).map_err(Problem::internal)
}

/// A stored set in CSV or NPZ: `(content type, extension, bytes)`.
fn convert_stored(
    data: &[u8],
    format: &str,
    memory: usize,
) -> ApiResult<(&'static str, &'static str, Vec<u8>)> {
    let set = read_stored(data, memory)?;
    Ok(if format == "csv" {
        ("text/csv", "csv", demonstration::write(Format::Csv, &set).map_err(Problem::internal)?)
    } else {
        (
            "application/octet-stream",
            "npz",
            demonstration::write(Format::Npz, &set).map_err(Problem::internal)?,
        )
    })
}

/// A stored set as imitation's dataset or a Minari dataset, written as a tar archive into
/// `writer` as the client reads it; `ready` hears first whether the set can be written at all.
fn stream_archive(
    data: &[u8],
    format: &str,
    dataset_id: Option<&str>,
    key: i64,
    memory: usize,
    ready: tokio::sync::oneshot::Sender<ApiResult<()>>,
    writer: super::download::ChannelWriter,
) {
    let refuse = |e: anyhow::Error| Problem::unprocessable(format!("{e:#}"));
    let set = match read_stored(data, memory) {
        Ok(set) => set,
        Err(problem) => {
            let _ = ready.send(Err(problem));
            return;
        }
    };
    let id =
        dataset_id.map_or_else(|| crate::datasets::default_dataset_id(set.task), str::to_owned);
    // imitation's dataset is one Arrow stream of the whole set (its size that of the set);
    // Minari's is a pair of files per episode, made one episode at a time.
    let imitation = if format == "imitation" {
        match crate::datasets::imitation(&set) {
            Ok(dataset) => Some(dataset),
            Err(error) => {
                let _ = ready.send(Err(refuse(error)));
                return;
            }
        }
    } else {
        if let Err(error) = crate::datasets::check_minari(&set, &id) {
            let _ = ready.send(Err(refuse(error)));
            return;
        }
        None
    };
    if ready.send(Ok(())).is_err() {
        return;
    }
    let top = if imitation.is_some() { format!("demonstrations-{key}") } else { String::new() };
    let mut archive = crate::datasets::TarFiles::new(writer, &top);
    let written = match &imitation {
        Some(dataset) => dataset.write_to(&mut archive),
        None => crate::datasets::minari_into(&set, &id, &mut archive),
    };
    // A failure (the client gone or stalled) leaves the body unfinished: a cut connection.
    let finished = written
        .and_then(|()| archive.finish())
        .and_then(|writer| writer.finish().map_err(anyhow::Error::from));
    if let Err(error) = finished {
        tracing::debug!(error = format!("{error:#}"), "a download stopped");
    }
}

#[utoipa::path(delete, path = "/api/v1/demonstrations/{id}", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "Delete a demonstration set (409 while an unfinished experiment uses it)")))]
pub(crate) async fn delete_demonstration(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    let key = id_of(&id, "demonstration set")?;
    match state.engine.delete_demonstration(key).await? {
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
    seed: Option<Seed>,
}

impl EvaluationSpec {
    fn cases(&self, task: Task) -> ApiResult<Vec<TestCase>> {
        let count = self.cases.unwrap_or(FINAL_CASES);
        if !(1..=100).contains(&count) {
            return Err(Problem::unprocessable(format!(
                "evaluation.cases must be 1 to 100, got {count}"
            )));
        }
        Ok(test_cases(task, self.seed.map_or(1, |s| s.0), count))
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct LaunchBody {
    name: Option<String>,
    method: Method,
    task: Task,
    demonstrations: Vec<String>,
    #[serde(default)]
    seed: Option<Seed>,
    #[serde(default)]
    config: ExperimentConfig,
    #[serde(default)]
    evaluation: EvaluationSpec,
}

/// A list a client sent, refused with a 422 naming the entry when one repeats an earlier one.
pub(crate) fn no_repeats<T: PartialEq + std::fmt::Debug>(
    field: &str,
    items: &[T],
) -> ApiResult<()> {
    for (index, item) in items.iter().enumerate() {
        if let Some(first) = items[..index].iter().position(|other| other == item) {
            return Err(Problem::unprocessable(format!(
                "{field}[{index}]: {item:?} is given twice (also at {first})"
            )));
        }
    }
    Ok(())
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

#[utoipa::path(post, path = "/api/v1/experiments", request_body(content = Object, description = "{name, method, task, demonstrations, seed, config, evaluation}"), responses((status = 200, description = "Launch one experiment")))]
pub(crate) async fn launch(
    State(state): State<AppState>,
    headers: HeaderMap,
    raw: Body,
) -> ApiResult<Response> {
    let bytes = read_body(raw, JSON_BODY_LIMIT, &state.bodies).await?;
    let request: LaunchBody = parse_json(&headers, &bytes)?;
    if let Some(name) = &request.name {
        bounded_name("name", name)?;
    }
    let _turn = heavy_turn(&state.heavy).await?;
    let seed = request.seed.map_or(1, |s| s.0);
    let launch = launch_of(&request, seed, request.name.clone())?;
    let id = state.engine.launch(launch).await.map_err(|refusal| match refusal {
        Refusal::NotFound(detail) => Problem::unprocessable(format!("demonstrations: {detail}")),
        other => other.into(),
    })?;
    let body = state.engine.experiment_view(id, true).await?;
    Ok((StatusCode::CREATED, [(header::LOCATION, format!("/api/v1/experiments/{id}"))], Json(body))
        .into_response())
}

/// The run `request` launches with `seed`, named `name` or after its method, task and seed,
/// checked on its own (its list of sets, every setting) before anything reads a set.
fn launch_of(request: &LaunchBody, seed: u64, name: Option<String>) -> ApiResult<Launch> {
    let launch = Launch {
        name: name.unwrap_or_else(|| {
            format!("{}-{}-seed{seed}", request.method.name(), request.task.name())
        }),
        method: request.method,
        task: request.task,
        demonstrations: demonstration_ids(&request.demonstrations, "demonstrations")?,
        seed,
        config: request.config.clone(),
        cases: request.evaluation.cases(request.task)?,
    };
    launch.check("demonstrations")?;
    Ok(launch)
}

/// A sweep point of one experiment (`request`, without its seed) over `seeds`, as a
/// comparison's plan: each seed's run under the role `irl`, `bc` or `abs-<fusion>`, and the
/// demonstrator's cases of its task. The runs are named after the request's name.
pub(crate) fn plan_experiment_runs(
    request: &LaunchBody,
    seeds: &[u64],
) -> ApiResult<ComparisonPlan> {
    if request.seed.is_some() {
        return Err(Problem::unprocessable(
            "experiment.seed: a sweep's seeds are given in `seeds`, for every point",
        ));
    }
    let name = request.name.clone().unwrap_or_else(|| "experiment".into());
    let role = match request.method {
        Method::Abs => format!("abs-{}", request.config.fusion.unwrap_or_default().name()),
        other => other.name().to_owned(),
    };
    let launches = seeds
        .iter()
        .map(|seed| {
            let launch = launch_of(request, *seed, Some(format!("{name}/{role}-seed{seed}")))?;
            Ok((role.clone(), launch))
        })
        .collect::<ApiResult<Vec<_>>>()?;
    let demonstrator = vec![(request.task, request.evaluation.cases(request.task)?)];
    Ok((name, launches, demonstrator))
}

#[derive(Debug, Deserialize)]
pub(crate) struct ListQuery {
    page_size: Option<i64>,
    page_token: Option<String>,
    comparison: Option<String>,
    tag: Option<String>,
}

#[utoipa::path(get, path = "/api/v1/experiments", responses((status = 200, description = "Experiments, paginated")))]
pub(crate) async fn list_experiments(
    State(state): State<AppState>,
    ApiQuery(query): ApiQuery<ListQuery>,
) -> ApiResult<Json<Value>> {
    let (after, size) =
        Page { page_size: query.page_size, page_token: query.page_token }.resolve()?;
    let comparison = query.comparison.as_deref().map(|c| id_of(c, "comparison")).transpose()?;
    let tag = query.tag.as_deref().map(tag_of).transpose()?;
    let (items, last) = state.engine.experiments_view(after, size, comparison, tag).await?;
    Ok(Json(page(items, last, size)))
}

#[utoipa::path(get, path = "/api/v1/experiments/{id}", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "An experiment with its iterations, policy and evaluation")))]
pub(crate) async fn get_experiment(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<Value>> {
    let key = id_of(&id, "experiment")?;
    Ok(Json(state.engine.experiment_view(key, true).await?))
}

#[utoipa::path(post, path = "/api/v1/experiments/{id}/cancel", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "Cancel an experiment")))]
pub(crate) async fn cancel(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> ApiResult<Json<Value>> {
    json_only(&headers)?;
    let key = id_of(&id, "experiment")?;
    let status = state.engine.cancel(key).await?;
    Ok(Json(json!({"id": id, "status": status})))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct EvaluateBody {
    /// `policy` (the experiment's selected policy, the default) or `demonstrator` (the
    /// synthetic demonstrator on the experiment's task and world).
    #[serde(default)]
    agent: Option<String>,
    cases: Vec<CaseBody>,
    #[serde(default)]
    wait_seconds: Option<u64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CaseBody {
    seed: Seed,
    #[serde(default)]
    sequence: Option<Vec<i64>>,
}

#[utoipa::path(post, path = "/api/v1/experiments/{id}/evaluations", request_body(content = Object, description = "{cases: [{seed, sequence}], wait_seconds}"), params(("id" = String, Path, description = "The id")), responses((status = 200, description = "Evaluate the selected policy on given cases")))]
pub(crate) async fn evaluate(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    raw: Body,
) -> ApiResult<Response> {
    let key = id_of(&id, "experiment")?;
    let bytes = read_body(raw, JSON_BODY_LIMIT, &state.bodies).await?;
    let request: EvaluateBody = parse_json(&headers, &bytes)?;
    if request.cases.is_empty() || request.cases.len() > 100 {
        return Err(Problem::unprocessable("cases: give 1 to 100 cases"));
    }
    let mut cases = Vec::new();
    for (index, case) in request.cases.iter().enumerate() {
        // Test cases live in the evaluation half of the seed space.
        let seed = abs_core::evaluation::evaluation_seed(case.seed.0);
        cases.push(
            TestCase::new(seed, case.sequence.as_deref())
                .map_err(|e| Problem::unprocessable(format!("cases[{index}].{e}")))?,
        );
    }
    let demonstrator = match request.agent.as_deref() {
        None | Some("policy") => false,
        Some("demonstrator") => true,
        Some(other) => {
            return Err(Problem::unprocessable(format!(
                "agent: policy or demonstrator, got {:?}",
                other.chars().take(64).collect::<String>()
            )));
        }
    };
    let wait = Duration::from_secs(request.wait_seconds.unwrap_or(120).min(600));
    // Queued in a turn among the uploads and launches handled at once; the wait for the
    // result holds none.
    let evaluation = {
        let _turn = heavy_turn(&state.heavy).await?;
        state.engine.queue_evaluation(key, cases, demonstrator).await?
    };
    let row = state.engine.wait_evaluation(evaluation, wait).await?;
    match row {
        // Ended (succeeded, failed or cancelled: its status and error say which).
        Some(row) => Ok((StatusCode::OK, Json(evaluation_value(&row, true)?)).into_response()),
        None => Ok((
            StatusCode::ACCEPTED,
            Json(json!({"id": evaluation.to_string(), "status": "pending",
                        "url": format!("/api/v1/experiments/{id}")})),
        )
            .into_response()),
    }
}

#[derive(Debug, Deserialize)]
pub(crate) struct ExportQuery {
    table: Option<String>,
    format: Option<String>,
}

#[utoipa::path(get, path = "/api/v1/experiments/{id}/export", params(("id" = String, Path, description = "The id"), ("table" = Option<String>, Query, description = "iterations (the default: one row per IRL iteration, with w, mu and mu_std as columns), dqn (one row per DQN training episode) or steps (one row per step of the final evaluation's cases)"), ("format" = Option<String>, Query, description = "csv (the default) or arrow (an Arrow IPC file, Feather v2)")), responses((status = 200, description = "The table")))]
pub(crate) async fn export_experiment(
    State(state): State<AppState>,
    Path(id): Path<String>,
    ApiQuery(query): ApiQuery<ExportQuery>,
) -> ApiResult<Response> {
    let key = id_of(&id, "experiment")?;
    let table = query.table.unwrap_or_else(|| "iterations".to_owned());
    if !crate::export::TABLES.contains(&table.as_str()) {
        return Err(Problem::bad_request(format!(
            "table: {}, got {table:?}",
            crate::export::TABLES.join(", ")
        )));
    }
    let format = query.format.unwrap_or_else(|| "csv".to_owned());
    let (content_type, extension) = match format.as_str() {
        "csv" => ("text/csv", "csv"),
        "arrow" => ("application/vnd.apache.arrow.file", "arrow"),
        other => return Err(Problem::bad_request(format!("format: csv or arrow, got {other:?}"))),
    };
    let turn = heavy_turn(&state.heavy).await?;
    let view = state.engine.experiment_view(key, true).await?;
    let name = table.clone();
    let bytes = tokio::task::spawn_blocking(move || -> anyhow::Result<Vec<u8>> {
        let table = crate::export::table(&view, &name)?;
        if extension == "csv" { Ok(table.csv()) } else { table.arrow() }
    })
    .await
    .map_err(Problem::internal)?
    .map_err(Problem::internal)?;
    Ok((
        [
            (header::CONTENT_TYPE, content_type.to_owned()),
            (
                header::CONTENT_DISPOSITION,
                attachment(&format!("experiment-{key}-{table}.{extension}")),
            ),
        ],
        super::download::held(bytes, turn),
    )
        .into_response())
}

#[utoipa::path(get, path = "/api/v1/experiments/{id}/policy", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "The selected policy as safetensors")))]
pub(crate) async fn policy(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    let key = id_of(&id, "experiment")?;
    let (name, data) = state.engine.policy_view(key).await?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_owned()),
            (header::CONTENT_DISPOSITION, attachment(&format!("{name}.safetensors"))),
        ],
        data,
    )
        .into_response())
}

/// A `Content-Disposition` naming a download (RFC 6266): an ASCII `filename` with every other
/// character as `_`, and the name itself, percent-encoded, as `filename*` — so no name (quotes,
/// CR or LF, `;`) can break the header or add parameters to it.
pub fn attachment(name: &str) -> String {
    let plain: String = name
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || "._-+".contains(c) { c } else { '_' })
        .collect();
    let mut encoded = String::new();
    for byte in name.bytes() {
        if byte.is_ascii_alphanumeric() || b"._-+".contains(&byte) {
            encoded.push(char::from(byte));
        } else {
            encoded.push_str(&format!("%{byte:02X}"));
        }
    }
    format!("attachment; filename=\"{plain}\"; filename*=UTF-8''{encoded}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_download_name_never_breaks_its_header() {
        let header = attachment("run \"x\"; evil=1\r\nSet-Cookie: a=b é.safetensors");
        assert!(HeaderValue::from_str(&header).is_ok(), "{header}");
        assert_eq!(
            header,
            "attachment; filename=\"run__x___evil_1__Set-Cookie__a_b__.safetensors\"; \
             filename*=UTF-8''run%20%22x%22%3B%20evil%3D1%0D%0ASet-Cookie%3A%20a%3Db%20%C3%A9.safetensors"
        );
    }
}

#[utoipa::path(get, path = "/api/v1/experiments/{id}/jobs", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "An experiment's jobs and their attempts")))]
pub(crate) async fn experiment_jobs(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<Value>> {
    let key = id_of(&id, "experiment")?;
    Ok(Json(state.engine.jobs_view(key).await?))
}

/// An event as sent; `floor`, on the global stream on Postgres, goes into its id as a cursor
/// (`<id>.<floor>`): every event of a transaction below the floor had been sent before it, so a
/// client that reconnects with it misses none (and may see one again).
fn sse_event(event: &Event, floor: Option<i64>) -> SseEvent {
    let mut data = event.data.clone();
    crate::coordinator::views::strings_for_big_seeds(&mut data);
    let id = match floor {
        Some(floor) => format!("{}.{floor}", event.id),
        None => event.id.to_string(),
    };
    SseEvent::default()
        .id(id)
        .event(event.kind.clone())
        .data(json!({"experiment": event.experiment_id.map(|e| e.to_string()), "kind": event.kind, "data": data}).to_string())
}

#[utoipa::path(get, path = "/api/v1/experiments/{id}/events", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "Server-Sent Events: the experiment's progress, replayed from the start (or after Last-Event-ID), then live")))]
pub(crate) async fn events(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    extensions: axum::http::Extensions,
) -> ApiResult<Sse<impl Stream<Item = Result<SseEvent, Infallible>>>> {
    let key = id_of(&id, "experiment")?;
    let slot = stream_slot(&state, &headers, &extensions)?;
    // An experiment's events follow commit order: its stream replays after a plain id.
    let after = match last_event_id(&headers) {
        Some(Replay::After(id) | Replay::Cursor { id, .. }) => id,
        None => 0,
    };
    event_stream(&state, slot, Some(key), Replay::After(after)).await
}

/// A slot for an event stream: anonymous ones are capped in all and per client address;
/// a client showing the API token (when one is set) takes one of its own.
fn stream_slot(
    state: &AppState,
    headers: &HeaderMap,
    extensions: &axum::http::Extensions,
) -> ApiResult<super::streams::Slot> {
    let client =
        extensions.get::<axum::extract::ConnectInfo<super::ClientAddr>>().map(|info| info.0.0.ip());
    let authenticated = state.token.as_ref().is_some_and(|token| {
        let given = headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok());
        crate::auth::bearer_matches(given, token)
    });
    state.event_streams.take(client, authenticated).map_err(|full| {
        let detail = match full {
            super::streams::Full::Client => {
                "this client has as many event streams open as one client may \
                 (--max-event-streams-per-client); close one, or show the API token"
            }
            super::streams::Full::All => {
                "every event stream is in use (--max-event-streams); try again later"
            }
        };
        Problem::new(StatusCode::SERVICE_UNAVAILABLE, "too many streams", detail)
    })
}

#[utoipa::path(get, path = "/api/v1/events", responses((status = 200, description = "Server-Sent Events of every experiment: live, or replayed after Last-Event-ID")))]
pub(crate) async fn all_events(
    State(state): State<AppState>,
    headers: HeaderMap,
    extensions: axum::http::Extensions,
) -> ApiResult<Sse<impl Stream<Item = Result<SseEvent, Infallible>>>> {
    // Without Last-Event-ID the stream starts now; with it, it replays what was missed.
    let replay = last_event_id(&headers).unwrap_or(Replay::After(i64::MAX));
    let slot = stream_slot(&state, &headers, &extensions)?;
    event_stream(&state, slot, None, replay).await
}

/// Where a stream's replay starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Replay {
    /// After this event id (`i64::MAX`: nothing, live events only).
    After(i64),
    /// A global stream's cursor (`<id>.<floor>`): every event of a transaction from the floor
    /// on.
    Cursor { id: i64, floor: i64 },
}

fn last_event_id(headers: &HeaderMap) -> Option<Replay> {
    let text = headers.get("last-event-id").and_then(|v| v.to_str().ok())?;
    match text.split_once('.') {
        Some((id, floor)) => {
            Some(Replay::Cursor { id: id.parse().ok()?, floor: floor.parse().ok()? })
        }
        None => text.parse().ok().map(Replay::After),
    }
}

/// Most events replayed to one client of the global stream.
const REPLAY_LIMIT: i64 = 10_000;

/// Stored events after `after` (of one experiment, or all), then live ones: this replica's and
/// every other's, as the engine's fan-out hears them.
async fn event_stream(
    state: &AppState,
    permit: super::streams::Slot,
    experiment: Option<i64>,
    replay: Replay,
) -> ApiResult<Sse<impl Stream<Item = Result<SseEvent, Infallible>> + use<>>> {
    // Subscribe first, then read the stored events, so nothing falls between the two; a live
    // event that the backlog already held is dropped by its id. Ids are not in commit order
    // across experiments, so the live side is filtered by what the backlog held, not by id.
    let live = state.engine.subscribe();
    let backlog: Vec<Event> = match replay {
        Replay::After(i64::MAX) => Vec::new(),
        Replay::After(after) => state.engine.stored_events(experiment, after, REPLAY_LIMIT).await?,
        Replay::Cursor { floor, .. } => {
            state.engine.stored_events_from(floor, REPLAY_LIMIT).await?
        }
    };
    // The global stream's ids carry the settled floor where there is one (Postgres).
    let engine = state.engine.clone();
    let replayed: std::collections::HashSet<i64> = backlog.iter().map(|e| e.id).collect();
    // The stream ends when the coordinator shuts down, so a graceful shutdown does not wait
    // on open event streams.
    let closed = Box::pin(state.engine.closed());
    let stream = futures_util::stream::unfold(
        // The stream's slot (`permit`) is held for as long as the stream lives.
        (std::collections::VecDeque::from(backlog), live, replayed, closed, permit),
        move |(mut backlog, mut live, replayed, mut closed, permit)| {
            let engine = engine.clone();
            let floor = move || if experiment.is_none() { engine.settled_floor() } else { None };
            async move {
                if let Some(event) = backlog.pop_front() {
                    let sent = sse_event(&event, floor());
                    return Some((Ok(sent), (backlog, live, replayed, closed, permit)));
                }
                loop {
                    let received = tokio::select! {
                        received = live.recv() => received,
                        () = &mut closed => return None,
                    };
                    match received {
                        Ok(event)
                            if experiment.is_none_or(|e| event.experiment_id == Some(e))
                                && !replayed.contains(&event.id) =>
                        {
                            return Some((
                                Ok(sse_event(&event, floor())),
                                (backlog, live, replayed, closed, permit),
                            ));
                        }
                        Ok(_) => {}
                        Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {
                            // Fell behind: the client reconnects from its last id and replays.
                            return Some((
                                Ok(SseEvent::default().event("lagged").data("{}")),
                                (backlog, live, replayed, closed, permit),
                            ));
                        }
                        Err(tokio::sync::broadcast::error::RecvError::Closed) => return None,
                    }
                }
            }
        },
    );
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(10))))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct ComparisonBody {
    name: Option<String>,
    /// Demonstration ids per task.
    demonstrations: BTreeMap<String, Vec<String>>,
    #[serde(default)]
    seeds: Option<Vec<Seed>>,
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

/// A comparison request's runs (by role) and the demonstrator's cases (by task), checked.
pub(crate) fn plan_comparison(request: &ComparisonBody) -> ApiResult<ComparisonPlan> {
    let mut by_task: BTreeMap<Task, Vec<i64>> = BTreeMap::new();
    for (task, ids) in &request.demonstrations {
        let parsed: Task = task
            .parse()
            .map_err(|e| Problem::unprocessable(format!("demonstrations.{task}: {e}")))?;
        let field = format!("demonstrations.{task}");
        let ids = demonstration_ids(ids, &field)?;
        crate::coordinator::check_set_list(&ids, &field)?;
        by_task.insert(parsed, ids);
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
    let seeds: Vec<u64> =
        request.seeds.as_ref().map_or_else(|| vec![1], |s| s.iter().map(|s| s.0).collect());
    if seeds.is_empty() || seeds.len() > 32 {
        return Err(Problem::unprocessable("seeds: give 1 to 32 seeds"));
    }
    no_repeats("seeds", &seeds)?;
    let fusions = request.fusions.clone().unwrap_or_else(|| vec![Fusion::Mean, Fusion::Block]);
    if fusions.is_empty() {
        return Err(Problem::unprocessable("fusions: give at least one fusion"));
    }
    no_repeats("fusions", &fusions)?;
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
    for (_, launch) in &launches {
        let field = match launch.method {
            Method::Abs => "demonstrations (fixed-altitude, climb and descend together)".to_owned(),
            _ => format!("demonstrations.{}", launch.task.name()),
        };
        launch.check(&field)?;
    }
    Ok((name, launches, demonstrator))
}

/// Take `runs` − 1 more of the client's rate limit (the guard took one) for a launch that
/// starts that many runs; the 429 to answer when the client has not that many left.
pub(crate) fn charge_runs(
    state: &AppState,
    extensions: &axum::http::Extensions,
    runs: usize,
    what: &str,
) -> Option<Response> {
    let runs = u32::try_from(runs).unwrap_or(u32::MAX);
    let client = extensions
        .get::<axum::extract::ConnectInfo<super::ClientAddr>>()
        .map(|info| info.0.0.ip())?;
    let wait = state.client_rate.take_many(client, runs.saturating_sub(1)).err()?;
    Some(super::too_many_requests(
        wait,
        &format!("this {what} starts {runs} runs, each counted by the rate limit"),
    ))
}

/// Take `extra` more of the client's rate limit for a launch found to start `runs` runs, more
/// than it was charged for; the 429 to answer when the client has not that many left.
pub(crate) fn charge_more(
    state: &AppState,
    extensions: &axum::http::Extensions,
    extra: usize,
    runs: usize,
    what: &str,
) -> Option<Response> {
    let extra = u32::try_from(extra).unwrap_or(u32::MAX);
    let client = extensions
        .get::<axum::extract::ConnectInfo<super::ClientAddr>>()
        .map(|info| info.0.0.ip())?;
    let wait = state.client_rate.take_many(client, extra).err()?;
    Some(super::too_many_requests(
        wait,
        &format!("this {what} starts {runs} runs, each counted by the rate limit"),
    ))
}

/// A comparison's name, runs by role, and the demonstrator's cases by task.
pub(crate) type ComparisonPlan = (String, Vec<(String, Launch)>, Vec<(Task, Vec<TestCase>)>);

#[utoipa::path(post, path = "/api/v1/comparisons", request_body(content = Object, description = "{name, demonstrations: {task: [ids]}, seeds, fusions, bc, primitive_irl, config, primitive_config, evaluation}"), responses((status = 200, description = "Launch ABS vs composite IRL (and baselines) as a group")))]
pub(crate) async fn launch_comparison(
    State(state): State<AppState>,
    headers: HeaderMap,
    extensions: axum::http::Extensions,
    raw: Body,
) -> ApiResult<Response> {
    let bytes = read_body(raw, JSON_BODY_LIMIT, &state.bodies).await?;
    let request: ComparisonBody = parse_json(&headers, &bytes)?;
    if let Some(name) = &request.name {
        bounded_name("name", name)?;
    }
    let _turn = heavy_turn(&state.heavy).await?;
    let raw: Value =
        serde_json::from_slice(&bytes).map_err(|e| Problem::bad_request(e.to_string()))?;
    let (name, launches, demonstrator) = plan_comparison(&request)?;
    // The rate limit counts a comparison once per run it starts (the guard took one).
    let runs = launches.len() + demonstrator.len();
    if let Some(refused) = charge_runs(&state, &extensions, runs, "comparison") {
        return Ok(refused);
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

#[utoipa::path(delete, path = "/api/v1/experiments/{id}", params(("id" = String, Path, description = "The id")), responses((status = 204, description = "Deleted, with its jobs, attempts, iterations, policies, evaluations and events"), (status = 409, description = "Pending or running (cancel it first), or part of a comparison", content_type = "application/problem+json")))]
pub(crate) async fn delete_experiment(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    let key = id_of(&id, "experiment")?;
    state.engine.delete_experiment(key).await?;
    Ok(StatusCode::NO_CONTENT.into_response())
}

#[derive(Debug, Deserialize)]
pub(crate) struct ComparisonListQuery {
    page_size: Option<i64>,
    page_token: Option<String>,
    tag: Option<String>,
}

#[utoipa::path(get, path = "/api/v1/comparisons", responses((status = 200, description = "Comparisons, paginated")))]
pub(crate) async fn list_comparisons(
    State(state): State<AppState>,
    ApiQuery(query): ApiQuery<ComparisonListQuery>,
) -> ApiResult<Json<Value>> {
    let (after, size) =
        Page { page_size: query.page_size, page_token: query.page_token }.resolve()?;
    let tag = query.tag.as_deref().map(tag_of).transpose()?;
    let (items, last) = state.engine.comparisons_view(after, size, tag).await?;
    Ok(Json(page(items, last, size)))
}

/// A `?tag=` filter, checked as a tag is.
fn tag_of(tag: &str) -> ApiResult<&str> {
    crate::coordinator::check_tag(tag).map_err(Problem::bad_request)?;
    Ok(tag)
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct LabelsBody {
    tags: Option<Vec<String>>,
    note: Option<String>,
}

/// `PATCH` of an experiment's, a comparison's or a sweep's tags and note.
pub(crate) async fn patch_labels(
    state: &AppState,
    owner: crate::coordinator::Labelled,
    id: &str,
    headers: &HeaderMap,
    raw: Body,
) -> ApiResult<Json<Value>> {
    let key = id_of(id, owner.kind())?;
    let bytes = read_body(raw, JSON_BODY_LIMIT, &state.bodies).await?;
    let body: LabelsBody = parse_json(headers, &bytes)?;
    if body.tags.is_none() && body.note.is_none() {
        return Err(Problem::unprocessable("give tags, a note or both"));
    }
    Ok(Json(state.engine.label(owner, key, body.tags, body.note).await?))
}

#[utoipa::path(patch, path = "/api/v1/experiments/{id}", params(("id" = String, Path, description = "The id")), request_body(content = Object, description = "{\"tags\": [..], \"note\": \"..\"}: either or both, each replacing what was there (at most 16 tags of 1-64 ASCII letters, digits and -_.:/+; a note of at most 4,000 characters without control characters but line breaks and tabs; a refusal is a 422 naming the field)"), responses((status = 200, description = "The experiment's tags and note")))]
pub(crate) async fn label_experiment(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    raw: Body,
) -> ApiResult<Json<Value>> {
    patch_labels(&state, crate::coordinator::Labelled::Experiment, &id, &headers, raw).await
}

#[utoipa::path(patch, path = "/api/v1/comparisons/{id}", params(("id" = String, Path, description = "The id")), request_body(content = Object, description = "{\"tags\": [..], \"note\": \"..\"}: either or both, each replacing what was there"), responses((status = 200, description = "The comparison's tags and note")))]
pub(crate) async fn label_comparison(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    raw: Body,
) -> ApiResult<Json<Value>> {
    patch_labels(&state, crate::coordinator::Labelled::Comparison, &id, &headers, raw).await
}

#[utoipa::path(delete, path = "/api/v1/comparisons/{id}", params(("id" = String, Path, description = "The id")), responses((status = 204, description = "Deleted, with its experiments and everything they own"), (status = 409, description = "An experiment of it is pending or running", content_type = "application/problem+json")))]
pub(crate) async fn delete_comparison(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    let key = id_of(&id, "comparison")?;
    state.engine.delete_comparison(key).await?;
    Ok(StatusCode::NO_CONTENT.into_response())
}

#[utoipa::path(get, path = "/api/v1/comparisons/{id}", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "A comparison with Tables II and III")))]
pub(crate) async fn get_comparison(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<Value>> {
    let key = id_of(&id, "comparison")?;
    Ok(Json(state.engine.comparison_view(key).await?))
}

#[utoipa::path(get, path = "/api/v1/workers", responses((status = 200, description = "Connected workers")))]
pub(crate) async fn workers(State(state): State<AppState>) -> ApiResult<Json<Value>> {
    Ok(Json(state.engine.workers_view().await?))
}

#[utoipa::path(get, path = "/readyz", responses((status = 200, description = "Readiness: the database answers")))]
pub(crate) async fn readyz(State(state): State<AppState>) -> Response {
    if state.engine.ping().await {
        Json(json!({"status": "ready"})).into_response()
    } else {
        Problem::new(StatusCode::SERVICE_UNAVAILABLE, "not ready", "the database does not answer")
            .into_response()
    }
}

#[utoipa::path(get, path = "/metrics", responses((status = 200, description = "Prometheus metrics")))]
pub(crate) async fn metrics(State(state): State<AppState>) -> ApiResult<Response> {
    let counters = &state.engine.counters;
    let mut text = String::new();
    let load = |counter: &std::sync::atomic::AtomicU64| counter.load(Ordering::Relaxed);
    let counted = [
        ("abs_http_requests_total", "HTTP requests served.", load(&state.requests)),
        ("abs_jobs_claimed_total", "Jobs leased to workers.", load(&counters.claims)),
        (
            "abs_claim_polls_total",
            "Looks at the queue by waiting claims.",
            load(&counters.claim_polls),
        ),
        (
            "abs_store_write_transactions_total",
            "Write transactions begun on the database.",
            state.engine.write_transactions(),
        ),
        ("abs_jobs_completed_total", "Job results accepted.", load(&counters.completions)),
        ("abs_jobs_failed_total", "Failures reported by workers.", load(&counters.failures)),
        ("abs_leases_expired_total", "Leases that ran out.", load(&counters.expired)),
        (
            "abs_attempts_retried_total",
            "Jobs queued again after a failed or expired attempt.",
            load(&counters.retries),
        ),
        (
            "abs_attempts_released_total",
            "Attempts given back unfinished by workers shutting down.",
            load(&counters.releases),
        ),
        (
            "abs_learner_states_sent_total",
            "Learner states sent to workers in full.",
            load(&counters.states_sent),
        ),
        (
            "abs_learner_states_reused_total",
            "Warm starts from a learner state the worker already held.",
            load(&counters.states_reused),
        ),
        ("abs_stale_attempts_total", "Calls refused for a stale attempt.", load(&counters.stale)),
        (
            "abs_worker_quarantines_total",
            "Workers quarantined after attempts failed or refused in a row.",
            load(&counters.quarantines),
        ),
        (
            "abs_completion_seconds_total",
            "Seconds spent storing job results.",
            load(&counters.completion_micros) / 1_000_000,
        ),
    ];
    for (name, help, value) in counted {
        text.push_str(&format!("# HELP {name} {help}\n# TYPE {name} counter\n{name} {value}\n"));
    }
    let (counts, online) = state.engine.counts_view().await?;
    text.push_str("# HELP abs_experiments Experiments by status.\n# TYPE abs_experiments gauge\n");
    for (_, key, value) in counts.iter().filter(|c| c.0 == "experiments") {
        text.push_str(&format!("abs_experiments{{status=\"{key}\"}} {value}\n"));
    }
    text.push_str("# HELP abs_jobs Jobs queued and leased (the work in hand; finished jobs are history).\n# TYPE abs_jobs gauge\n");
    for (_, key, value) in counts.iter().filter(|c| c.0 == "jobs") {
        text.push_str(&format!("abs_jobs{{state=\"{key}\"}} {value}\n"));
    }
    text.push_str(&format!("# HELP abs_workers_online Workers heard from in the last 30 s.\n# TYPE abs_workers_online gauge\nabs_workers_online {online}\n"));
    let quarantined =
        counts.iter().find(|c| c.0 == "workers" && c.1 == "quarantined").map_or(0, |c| c.2);
    text.push_str(&format!("# HELP abs_workers_quarantined Workers given no job for now: their attempts failed or their results were refused too often in a row.\n# TYPE abs_workers_quarantined gauge\nabs_workers_quarantined {quarantined}\n"));
    state.engine.latencies.render(&mut text);
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], Body::from(text)).into_response())
}
