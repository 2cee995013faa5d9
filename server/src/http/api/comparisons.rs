//! Comparisons: launch, the list, one comparison with Tables II and III, labels, delete.

use super::*;

#[utoipa::path(post, tag = "api", path = "/api/v1/comparisons", request_body(content = Object, description = "{name, demonstrations: {task: [ids]}, seeds, fusions, bc, primitive_irl, config, primitive_config, evaluation}"), responses((status = 200, description = "Launch ABS vs composite IRL (and baselines) as a group")))]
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

#[derive(Debug, Deserialize)]
pub(crate) struct ComparisonListQuery {
    pub(super) page_size: Option<i64>,
    pub(super) page_token: Option<String>,
    pub(super) tag: Option<String>,
}

#[utoipa::path(get, tag = "api", path = "/api/v1/comparisons", responses((status = 200, description = "Comparisons, paginated")))]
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

#[utoipa::path(patch, tag = "api", path = "/api/v1/comparisons/{id}", params(("id" = String, Path, description = "The id")), request_body(content = Object, description = "{\"tags\": [..], \"note\": \"..\"}: either or both, each replacing what was there"), responses((status = 200, description = "The comparison's tags and note")))]
pub(crate) async fn label_comparison(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    raw: Body,
) -> ApiResult<Json<Value>> {
    patch_labels(&state, crate::coordinator::Labelled::Comparison, &id, &headers, raw).await
}

#[utoipa::path(delete, tag = "api", path = "/api/v1/comparisons/{id}", params(("id" = String, Path, description = "The id")), responses((status = 204, description = "Deleted, with its experiments and everything they own"), (status = 409, description = "An experiment of it is pending or running", content_type = "application/problem+json")))]
pub(crate) async fn delete_comparison(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    let key = id_of(&id, "comparison")?;
    state.engine.delete_comparison(key).await?;
    Ok(StatusCode::NO_CONTENT.into_response())
}

#[utoipa::path(get, tag = "api", path = "/api/v1/comparisons/{id}", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "A comparison with Tables II and III")))]
pub(crate) async fn get_comparison(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<Value>> {
    let key = id_of(&id, "comparison")?;
    Ok(Json(state.engine.comparison_view(key).await?))
}
