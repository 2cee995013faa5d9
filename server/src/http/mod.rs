//! The HTTP side of the coordinator: the REST API of DESIGN.md under `/api/v1` (`api`), the
//! server-rendered dashboard (`pages`), the teleoperation WebSocket (`teleop`) and the OpenAPI
//! document (`openapi`), all over the engine's transitions and views. This module only builds
//! the router and its guard; handlers parse, call the engine and map the result.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use axum::extract::{DefaultBodyLimit, Request, State};
use axum::http::{HeaderValue, Method as HttpMethod, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde_json::json;

use crate::coordinator::Engine;

pub mod api;
pub mod openapi;
pub mod pages;
pub mod problem;
pub mod teleop;

use problem::Problem;

/// Shared state of the handlers.
#[derive(Clone)]
pub struct AppState {
    /// The engine.
    pub engine: Arc<Engine>,
    /// The API token; mutations need it when set.
    pub token: Option<String>,
    /// Request counter for /metrics.
    pub requests: Arc<AtomicU64>,
    /// Largest request body.
    pub body_limit: usize,
}

/// Largest request body by default.
pub const DEFAULT_BODY_LIMIT: usize = 64 * 1024 * 1024;

/// The router.
pub fn router(state: AppState) -> Router {
    let api = Router::new()
        .route("/tasks", get(api::tasks))
        .route("/demonstrations", post(api::upload).get(api::list_demonstrations))
        .route(
            "/demonstrations/{id}",
            get(api::get_demonstration).delete(api::delete_demonstration),
        )
        .route("/demonstrations/{id}/episodes", get(api::get_episodes))
        .route("/experiments", post(api::launch).get(api::list_experiments))
        .route("/experiments/{id}", get(api::get_experiment))
        .route("/experiments/{id}/events", get(api::events))
        .route("/experiments/{id}/cancel", post(api::cancel))
        .route("/experiments/{id}/evaluations", post(api::evaluate))
        .route("/experiments/{id}/policy", get(api::policy))
        .route("/experiments/{id}/jobs", get(api::experiment_jobs))
        .route("/comparisons", post(api::launch_comparison))
        .route("/comparisons/{id}", get(api::get_comparison))
        .route("/workers", get(api::workers))
        .route("/events", get(api::all_events))
        .route("/teleop", get(teleop::teleop))
        .route("/openapi.json", get(openapi::document))
        .fallback(|| async { Problem::not_found("no such endpoint") });
    Router::new()
        .route("/", get(pages::overview))
        .route("/assets/{name}", get(pages::asset))
        .route("/favicon.ico", get(pages::favicon))
        .route("/launch", get(pages::launch))
        .route("/comparisons/{id}", get(pages::comparison))
        .route("/comparisons/{id}/charts/{name}", get(pages::comparison_chart))
        .route("/experiments/{id}", get(pages::experiment))
        .route("/experiments/{id}/charts/{name}", get(pages::chart))
        .route("/demonstrations", get(pages::demonstrations))
        .route("/demonstrations/{id}/replay", get(pages::replay))
        .route("/workers", get(pages::workers))
        .route("/teleop", get(pages::teleop))
        .nest("/api/v1", api)
        .route("/healthz", get(|| async { Json(json!({"status": "ok"})) }))
        .route("/readyz", get(api::readyz))
        .route("/metrics", get(api::metrics))
        .layer(DefaultBodyLimit::disable())
        .layer(middleware::from_fn_with_state(state.clone(), guard))
        .with_state(state)
}

/// Count requests and require the token on mutations.
async fn guard(State(state): State<AppState>, request: Request, next: Next) -> Response {
    state.requests.fetch_add(1, Ordering::Relaxed);
    let mutating =
        !matches!(*request.method(), HttpMethod::GET | HttpMethod::HEAD | HttpMethod::OPTIONS);
    if mutating && let Some(token) = &state.token {
        let given = request.headers().get(header::AUTHORIZATION).and_then(|v| v.to_str().ok());
        if !crate::auth::bearer_matches(given, token) {
            // Answered at once, before any of the body is read: an unauthenticated client gets
            // nothing out of the coordinator but this (the connection closes after it).
            let mut response = Problem::new(
                StatusCode::UNAUTHORIZED,
                "unauthorized",
                "this request needs Authorization: Bearer <ABS_API_TOKEN>",
            )
            .into_response();
            let headers = response.headers_mut();
            headers.insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            headers.insert(header::CONNECTION, HeaderValue::from_static("close"));
            return response;
        }
    }
    next.run(request).await
}
