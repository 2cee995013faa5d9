//! Demonstration sets: the task tables, upload, the list, one set, its episodes in every format, delete.

use super::*;
use crate::formats::datasets;

/// The tasks, their layouts, action tables and feature blocks.
#[utoipa::path(get, tag = "api", path = "/api/v1/tasks", responses((status = 200, description = "The four tasks: state layouts, action tables, feature blocks")))]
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
    pub(super) task: Option<String>,
    pub(super) name: Option<String>,
    pub(super) source: Option<String>,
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

#[utoipa::path(post, tag = "api", path = "/api/v1/demonstrations", request_body(content = Object, description = "A demonstration set: JSON (application/json), CSV (text/csv, with ?task=&name=) or NPZ (application/octet-stream, with ?task=&name=)"), responses((status = 200, description = "Upload a demonstration set (JSON, CSV or NPZ); 201 new, 200 the same content again")))]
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
    store(&state, &set).await
}

/// Store a set made by a request: 201 with its view when new, 200 with the stored one's when
/// the same content is there already, with its `Location`.
async fn store(state: &AppState, set: &DemonstrationSet) -> ApiResult<Response> {
    let (view, id, created) = state.engine.store_demonstration(set).await?;
    let status = if created { StatusCode::CREATED } else { StatusCode::OK };
    let mut response = (status, Json(view)).into_response();
    if let Ok(location) = HeaderValue::from_str(&format!("/api/v1/demonstrations/{id}")) {
        response.headers_mut().insert(header::LOCATION, location);
    }
    Ok(response)
}

/// The most episodes one `POST /demonstrations/generate` flies (about 20 ms of simulation each
/// on one core of a 2-core EPYC: some ten seconds at most).
pub const MAX_GENERATED_EPISODES: usize = 500;

/// Episodes a generation is charged one request of the rate limit for.
const EPISODES_PER_CHARGE: usize = 50;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct GenerateBody {
    task: Task,
    episodes: usize,
    #[serde(default)]
    seed: Option<Seed>,
    #[serde(default)]
    skill: Option<abs_core::demonstrator::Skill>,
    #[serde(default)]
    demonstrator: Option<Value>,
    #[serde(default)]
    name: Option<String>,
}

#[utoipa::path(post, tag = "api", path = "/api/v1/demonstrations/generate", request_body(content = Object, description = "{task, episodes (1-500), seed, skill (expert, human or novice), demonstrator (settings over the level's), name}"), responses((status = 200, description = "Fly a synthetic demonstration set on the server, as abs demo generate does, and store it; 201 new, 200 the same content again")))]
pub(crate) async fn generate(
    State(state): State<AppState>,
    headers: HeaderMap,
    extensions: axum::http::Extensions,
    raw: Body,
) -> ApiResult<Response> {
    let bytes = read_body(raw, JSON_BODY_LIMIT, &state.bodies).await?;
    let request: GenerateBody = parse_json(&headers, &bytes)?;
    drop(bytes);
    if !(1..=MAX_GENERATED_EPISODES).contains(&request.episodes) {
        return Err(Problem::unprocessable(format!(
            "episodes: 1 to {MAX_GENERATED_EPISODES}, got {}",
            request.episodes
        )));
    }
    if let Some(name) = &request.name {
        if name.trim().is_empty() {
            return Err(Problem::unprocessable("name: must not be empty"));
        }
        bounded_name("name", name)?;
    }
    let pilot = abs_core::demonstrator::DemonstratorConfig::of(
        request.skill,
        request.demonstrator.as_ref(),
    )
    .map_err(Problem::unprocessable)?;
    let task = request.task;
    let memory = demonstration::set_bytes(
        task,
        request.episodes.saturating_mul(task.horizon()),
        request.episodes,
    );
    let most = state.engine.settings().request_memory;
    if memory > most {
        return Err(Problem::unprocessable(format!(
            "episodes: {} episodes of {task} take up to {memory} bytes of memory, more than the \
             {most} a request may use (--max-request-memory)",
            request.episodes
        )));
    }
    // The guard charged one request; a large set is charged one per 50 episodes.
    let charges = request.episodes.div_ceil(EPISODES_PER_CHARGE);
    let why = format!(
        "a generation is charged one request per {EPISODES_PER_CHARGE} episodes: {charges} here"
    );
    if let Some(refused) = charge(&state, &extensions, charges - 1, &why) {
        return Ok(refused);
    }
    let _turn = heavy_turn(&state.heavy).await?;
    let seed = request.seed.map_or(1, |s| s.0);
    let (skill, name, episodes) = (request.skill, request.name, request.episodes);
    // Flying the episodes takes a while: off the async runtime, on one thread (the heavy
    // turns bound how many run at once).
    let set = tokio::task::spawn_blocking(move || {
        let mut options = abs_core::demonstrator::GenerateOptions::new(task, episodes, seed);
        options.threads = 1;
        options.demonstrator = pilot;
        let mut set = abs_core::demonstrator::generate(&options);
        set.name =
            name.unwrap_or_else(|| abs_core::demonstrator::synthetic_name(task, skill, seed));
        set
    })
    .await
    .map_err(Problem::internal)?;
    store(&state, &set).await
}

#[utoipa::path(get, tag = "api", path = "/api/v1/demonstrations", responses((status = 200, description = "Demonstration sets, paginated")))]
pub(crate) async fn list_demonstrations(
    State(state): State<AppState>,
    ApiQuery(paging): ApiQuery<Page>,
) -> ApiResult<Json<Value>> {
    let (after, size) = paging.resolve()?;
    let (items, last) = state.engine.demonstrations_view(after, size).await?;
    Ok(Json(page(items, last, size)))
}

#[utoipa::path(get, tag = "api", path = "/api/v1/demonstrations/{id}", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "A demonstration set's metadata and statistics")))]
pub(crate) async fn get_demonstration(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<Value>> {
    let key = id_of(&id, "demonstration set")?;
    Ok(Json(state.engine.demonstration_view(key).await?))
}

#[derive(Debug, Deserialize)]
pub(crate) struct EpisodesQuery {
    pub(super) format: Option<String>,
    pub(super) dataset_id: Option<String>,
}

#[utoipa::path(get, tag = "api", path = "/api/v1/demonstrations/{id}/episodes", params(("id" = String, Path, description = "The id"), ("format" = Option<String>, Query, description = "json (the default: the JSON document), csv, npz, imitation (imitation's Hugging Face datasets directory, as a tar archive) or minari (a Minari 0.5 dataset laid out as MINARI_DATASETS_PATH holds it, as a tar archive)"), ("dataset_id" = Option<String>, Query, description = "The Minari dataset id (format=minari; default abs/<task>-v0)")), responses((status = 200, description = "A demonstration set's episodes in the format asked for")))]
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
        datasets::check_dataset_id(dataset_id).map_err(|e| Problem::bad_request(e.to_string()))?;
    }
    // Every format is made in a heavy turn (the stored set read, parsed and converted), held
    // until its response is sent in full.
    let turn = heavy_turn(&state.heavy).await?;
    let data = state.engine.demonstration_data(key).await?;
    let disposition = |extension: &str| attachment(&format!("demonstrations-{key}.{extension}"));
    if format == "json" {
        return Ok((
            [(header::CONTENT_TYPE, "application/json".to_owned())],
            crate::http::download::held(data, turn),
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
            crate::http::download::held(bytes, turn),
        )
            .into_response());
    }
    // The archives are written as the client reads them: once the set is read and checked
    // (a refusal is still a problem document), entry by entry into a bounded channel.
    let (writer, body) = crate::http::download::channel(turn);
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
pub(super) fn read_stored(data: &[u8], memory: usize) -> ApiResult<DemonstrationSet> {
    let options = ReadOptions { max_parsed_bytes: Some(memory), ..ReadOptions::default() };
    demonstration::read(Format::Json, data, &options).map_err(Problem::internal)
}

/// A stored set in CSV or NPZ: `(content type, extension, bytes)`.
pub(super) fn convert_stored(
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
pub(super) fn stream_archive(
    data: &[u8],
    format: &str,
    dataset_id: Option<&str>,
    key: i64,
    memory: usize,
    ready: tokio::sync::oneshot::Sender<ApiResult<()>>,
    writer: crate::http::download::ChannelWriter,
) {
    let refuse = |e: anyhow::Error| Problem::unprocessable(format!("{e:#}"));
    let set = match read_stored(data, memory) {
        Ok(set) => set,
        Err(problem) => {
            let _ = ready.send(Err(problem));
            return;
        }
    };
    let id = dataset_id.map_or_else(|| datasets::default_dataset_id(set.task), str::to_owned);
    // imitation's dataset is one Arrow stream of the whole set (its size that of the set);
    // Minari's is a pair of files per episode, made one episode at a time.
    let imitation = if format == "imitation" {
        match datasets::imitation(&set) {
            Ok(dataset) => Some(dataset),
            Err(error) => {
                let _ = ready.send(Err(refuse(error)));
                return;
            }
        }
    } else {
        if let Err(error) = datasets::check_minari(&set, &id) {
            let _ = ready.send(Err(refuse(error)));
            return;
        }
        None
    };
    if ready.send(Ok(())).is_err() {
        return;
    }
    let top = if imitation.is_some() { format!("demonstrations-{key}") } else { String::new() };
    let mut archive = datasets::TarFiles::new(writer, &top);
    let written = match &imitation {
        Some(dataset) => dataset.write_to(&mut archive),
        None => datasets::minari_into(&set, &id, &mut archive),
    };
    // A failure (the client gone or stalled) leaves the body unfinished: a cut connection.
    let finished = written
        .and_then(|()| archive.finish())
        .and_then(|writer| writer.finish().map_err(anyhow::Error::from));
    if let Err(error) = finished {
        tracing::debug!(error = format!("{error:#}"), "a download stopped");
    }
}

#[utoipa::path(delete, tag = "api", path = "/api/v1/demonstrations/{id}", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "Delete a demonstration set (409 while an unfinished experiment uses it)")))]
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
