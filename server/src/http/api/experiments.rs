//! Experiments: launch, the list, one experiment, cancel, requested evaluations, the deployed policy, exports, jobs, labels, delete.

use super::*;

#[utoipa::path(post, tag = "api", path = "/api/v1/experiments", request_body(content = Object, description = "{name, method, task, demonstrations, seed, config, evaluation}"), responses((status = 200, description = "Launch one experiment")))]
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

#[derive(Debug, Deserialize)]
pub(crate) struct ListQuery {
    pub(super) page_size: Option<i64>,
    pub(super) page_token: Option<String>,
    pub(super) comparison: Option<String>,
    pub(super) tag: Option<String>,
}

#[utoipa::path(get, tag = "api", path = "/api/v1/experiments", responses((status = 200, description = "Experiments, paginated")))]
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

#[utoipa::path(get, tag = "api", path = "/api/v1/experiments/{id}", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "An experiment with its iterations, policy and evaluation")))]
pub(crate) async fn get_experiment(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<Value>> {
    let key = id_of(&id, "experiment")?;
    Ok(Json(state.engine.experiment_view(key, true).await?))
}

#[utoipa::path(post, tag = "api", path = "/api/v1/experiments/{id}/cancel", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "Cancel an experiment")))]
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
pub(super) struct EvaluateBody {
    /// `policy` (the experiment's selected policy, the default) or `demonstrator` (the
    /// synthetic demonstrator on the experiment's task and world).
    #[serde(default)]
    pub(super) agent: Option<String>,
    pub(super) cases: Vec<abs_core::evaluation::CaseSpec>,
    #[serde(default)]
    pub(super) wait_seconds: Option<u64>,
}

#[utoipa::path(post, tag = "api", path = "/api/v1/experiments/{id}/evaluations", request_body(content = Object, description = "{cases: [{seed, sequence}], wait_seconds}"), params(("id" = String, Path, description = "The id")), responses((status = 200, description = "Evaluate the selected policy on given cases")))]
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
    // Each case's numbers here; what the experiment's task and world allow where it is read.
    let cases = request
        .cases
        .iter()
        .enumerate()
        .map(|(index, case)| {
            case.case().map_err(|e| Problem::unprocessable(format!("cases[{index}].{e}")))
        })
        .collect::<ApiResult<Vec<TestCase>>>()?;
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
    pub(super) table: Option<String>,
    pub(super) format: Option<String>,
}

#[utoipa::path(get, tag = "api", path = "/api/v1/experiments/{id}/export", params(("id" = String, Path, description = "The id"), ("table" = Option<String>, Query, description = "iterations (the default: one row per IRL iteration, with w, mu and mu_std as columns), dqn (one row per DQN training episode) or steps (one row per step of the final evaluation's cases)"), ("format" = Option<String>, Query, description = "csv (the default) or arrow (an Arrow IPC file, Feather v2)")), responses((status = 200, description = "The table")))]
pub(crate) async fn export_experiment(
    State(state): State<AppState>,
    Path(id): Path<String>,
    ApiQuery(query): ApiQuery<ExportQuery>,
) -> ApiResult<Response> {
    let key = id_of(&id, "experiment")?;
    let table = query.table.unwrap_or_else(|| "iterations".to_owned());
    if !crate::formats::export::TABLES.contains(&table.as_str()) {
        return Err(Problem::bad_request(format!(
            "table: {}, got {table:?}",
            crate::formats::export::TABLES.join(", ")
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
        let table = crate::formats::export::table(&view, &name)?;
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
        crate::http::download::held(bytes, turn),
    )
        .into_response())
}

#[utoipa::path(get, tag = "api", path = "/api/v1/experiments/{id}/policy", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "The selected policy as safetensors")))]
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

#[utoipa::path(get, tag = "api", path = "/api/v1/experiments/{id}/jobs", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "An experiment's jobs and their attempts")))]
pub(crate) async fn experiment_jobs(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<Value>> {
    let key = id_of(&id, "experiment")?;
    Ok(Json(state.engine.jobs_view(key).await?))
}

#[utoipa::path(delete, tag = "api", path = "/api/v1/experiments/{id}", params(("id" = String, Path, description = "The id")), responses((status = 204, description = "Deleted, with its jobs, attempts, iterations, policies, evaluations and events"), (status = 409, description = "Pending or running (cancel it first), or part of a comparison", content_type = "application/problem+json")))]
pub(crate) async fn delete_experiment(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    let key = id_of(&id, "experiment")?;
    state.engine.delete_experiment(key).await?;
    Ok(StatusCode::NO_CONTENT.into_response())
}

#[utoipa::path(patch, tag = "api", path = "/api/v1/experiments/{id}", params(("id" = String, Path, description = "The id")), request_body(content = Object, description = "{\"tags\": [..], \"note\": \"..\"}: either or both, each replacing what was there (at most 16 tags of 1-64 ASCII letters, digits and -_.:/+; a note of at most 4,000 characters without control characters but line breaks and tabs; a refusal is a 422 naming the field)"), responses((status = 200, description = "The experiment's tags and note")))]
pub(crate) async fn label_experiment(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    raw: Body,
) -> ApiResult<Json<Value>> {
    patch_labels(&state, crate::coordinator::Labelled::Experiment, &id, &headers, raw).await
}
