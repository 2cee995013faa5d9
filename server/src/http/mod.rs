//! The HTTP side of the coordinator: the REST API of docs/service.md under `/api/v1` (`api`), the
//! server-rendered dashboard (`pages`), the teleoperation WebSocket (`teleop`) and the OpenAPI
//! document (`openapi`), all over the engine's transitions and views. This module only builds
//! the router and its guard; handlers parse, call the engine and map the result.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{HeaderValue, Method as HttpMethod, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde_json::json;
use tracing::Instrument;

use crate::coordinator::Engine;
use crate::metrics;

pub mod api;
pub mod download;
pub mod openapi;
pub mod pages;
pub mod problem;
pub mod rate;
pub mod streams;
pub mod sweeps;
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
    /// The host names requests may address (the `Host` header) and pages may come from (the
    /// `Origin` of a mutation or a WebSocket).
    pub hosts: Arc<AllowedHosts>,
    /// Teleoperation sessions still free (`--teleop-sessions`).
    pub teleop_sessions: Arc<tokio::sync::Semaphore>,
    /// Event streams' slots (`--max-event-streams`, `--max-event-streams-per-client`).
    pub event_streams: Arc<streams::StreamSlots>,
    /// Uploads, launches and evaluation requests handled at once (one per core); more wait.
    pub heavy: Arc<tokio::sync::Semaphore>,
    /// The request bodies held in memory at once.
    pub bodies: problem::BodyBudget,
    /// Uploads, launches and evaluation requests each client may make a minute.
    pub client_rate: Arc<rate::ClientRate>,
}

/// The names this coordinator answers to: the loopback names, the address it is bound to
/// (unless that is every address), and the hosts of its public URLs (`--public-url`). A
/// request naming another host is refused (421), which defeats DNS rebinding; a mutation or
/// WebSocket from a page of another origin is refused (403), which defeats cross-site forms.
/// An origin is a scheme, a host and a port: a page is this coordinator's own when its origin
/// is the one the request itself addressed (this coordinator's scheme and the request's
/// `Host`), a public URL's, or one given by `--allow-origin`.
#[derive(Debug, Clone)]
pub struct AllowedHosts {
    names: Vec<String>,
    scheme: &'static str,
    origins: Vec<Origin>,
}

/// A web origin: scheme, host (lower case; an IPv6 address without brackets) and port.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Origin {
    scheme: String,
    host: String,
    port: u16,
}

impl Origin {
    /// Parse `scheme://host[:port]` (a trailing `/` allowed, nothing else after the
    /// authority); the port defaults to the scheme's.
    pub fn parse(text: &str) -> Option<Origin> {
        let (scheme, rest) = text.trim().split_once("://")?;
        let scheme = scheme.to_ascii_lowercase();
        let default = match scheme.as_str() {
            "http" => 80,
            "https" => 443,
            _ => return None,
        };
        let (host, port) = parse_authority(rest.strip_suffix('/').unwrap_or(rest))?;
        Some(Origin { scheme, host, port: port.unwrap_or(default) })
    }

    /// The origin of a URL (`scheme://authority/anything`).
    fn of_url(url: &str) -> Option<Origin> {
        let (scheme, rest) = url.trim().split_once("://")?;
        let authority = rest.split(['/', '?', '#']).next().unwrap_or("");
        Origin::parse(&format!("{scheme}://{authority}"))
    }
}

/// Parse an authority strictly: a DNS name (letters, digits, `-` and `.`), an IPv4 address,
/// or an IPv6 address in brackets, then optionally `:` and a port. Anything else (user
/// information, a path, `[::1]evil.com`, an empty name) is `None`. The host comes back in
/// lower case, an IPv6 address without its brackets.
pub fn parse_authority(authority: &str) -> Option<(String, Option<u16>)> {
    let (host, port) = if let Some(rest) = authority.strip_prefix('[') {
        let (inside, after) = rest.split_once(']')?;
        let address: std::net::Ipv6Addr = inside.parse().ok()?;
        let port = match after {
            "" => None,
            _ => Some(after.strip_prefix(':')?),
        };
        (address.to_string(), port)
    } else {
        let (host, port) = match authority.rsplit_once(':') {
            Some((host, port)) => (host, Some(port)),
            None => (authority, None),
        };
        let valid = !host.is_empty()
            && host.len() <= 253
            && host.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'.');
        if !valid {
            return None;
        }
        (host.to_ascii_lowercase(), port)
    };
    let port = match port {
        None => None,
        Some(digits)
            if !digits.is_empty()
                && digits.len() <= 5
                && digits.bytes().all(|b| b.is_ascii_digit()) =>
        {
            Some(digits.parse().ok()?)
        }
        Some(_) => return None,
    };
    Some((host, port))
}

impl AllowedHosts {
    /// The names for a coordinator bound to `bound`, serving `scheme` (`http` or `https`),
    /// reached at `public_urls`, and taking mutations from pages of `extra_origins` too.
    pub fn new(
        bound: std::net::IpAddr,
        scheme: &'static str,
        public_urls: &[String],
        extra_origins: &[String],
    ) -> Result<AllowedHosts, String> {
        let mut names: Vec<String> = vec!["localhost".into(), "127.0.0.1".into(), "::1".into()];
        if !bound.is_unspecified() {
            names.push(bound.to_string());
        }
        let mut origins = Vec::new();
        for url in public_urls {
            let origin = Origin::of_url(url).ok_or_else(|| {
                format!("--public-url {url:?}: give a URL such as https://abs.example.org")
            })?;
            names.push(origin.host.clone());
            origins.push(origin);
        }
        for text in extra_origins {
            let origin = Origin::parse(text).ok_or_else(|| {
                format!(
                    "--allow-origin {text:?}: give an origin such as http://localhost:3000 \
                     (scheme, host and port, nothing after)"
                )
            })?;
            origins.push(origin);
        }
        Ok(AllowedHosts { names, scheme, origins })
    }

    /// Whether `authority` (a `Host` header, with or without a port) names one of them; one
    /// that does not parse as an authority names none.
    pub fn allows(&self, authority: &str) -> bool {
        parse_authority(authority.trim())
            .is_some_and(|(host, _)| self.names.iter().any(|name| name.eq_ignore_ascii_case(&host)))
    }

    /// Whether a page of `origin` is this coordinator's own, for a request that addressed
    /// `host` (its `Host`, already allowed).
    pub fn same_origin(&self, origin: &str, host: &str) -> bool {
        let Some(origin) = Origin::parse(origin) else { return false };
        let own = Origin::parse(&format!("{}://{}", self.scheme, host.trim()));
        own.as_ref() == Some(&origin) || self.origins.contains(&origin)
    }

    /// The names, for messages.
    pub fn names(&self) -> &[String] {
        &self.names
    }
}

/// Most of an unauthenticated request's body read before it is answered.
const UNAUTHORIZED_DRAIN: usize = 4 << 20;

/// Open event streams by default.
pub const DEFAULT_EVENT_STREAMS: usize = 256;

/// Teleoperation sessions at once by default.
pub const DEFAULT_TELEOP_SESSIONS: usize = 8;

/// Largest request body by default.
pub const DEFAULT_BODY_LIMIT: usize = 64 * 1024 * 1024;

/// Uploads, launches and evaluation requests a client may make a minute by default.
pub const DEFAULT_CLIENT_RATE: u32 = 600;

/// The router.
pub fn router(state: AppState) -> Router {
    let api = Router::new()
        .route("/tasks", get(api::tasks))
        .route("/demonstrations", post(api::upload).get(api::list_demonstrations))
        .route("/demonstrations/generate", post(api::generate))
        .route(
            "/demonstrations/{id}",
            get(api::get_demonstration).delete(api::delete_demonstration),
        )
        .route("/demonstrations/{id}/episodes", get(api::get_episodes))
        .route("/experiments", post(api::launch).get(api::list_experiments))
        .route(
            "/experiments/{id}",
            get(api::get_experiment).delete(api::delete_experiment).patch(api::label_experiment),
        )
        .route("/experiments/{id}/events", get(api::events))
        .route("/experiments/{id}/cancel", post(api::cancel))
        .route("/experiments/{id}/evaluations", post(api::evaluate))
        .route("/experiments/{id}/policy", get(api::policy))
        .route("/experiments/{id}/export", get(api::export_experiment))
        .route("/experiments/{id}/jobs", get(api::experiment_jobs))
        .route("/comparisons", post(api::launch_comparison).get(api::list_comparisons))
        .route(
            "/comparisons/{id}",
            get(api::get_comparison).delete(api::delete_comparison).patch(api::label_comparison),
        )
        .route("/sweeps", post(sweeps::launch_sweep).get(sweeps::list_sweeps))
        .route(
            "/sweeps/{id}",
            get(sweeps::get_sweep).patch(sweeps::label_sweep).delete(sweeps::delete_sweep),
        )
        .route("/sweeps/{id}/cancel", post(sweeps::cancel_sweep))
        .route("/sweeps/{id}/rerun", post(sweeps::rerun_sweep))
        .route("/sweeps/{id}/export", get(sweeps::export_sweep))
        .route("/experiments/{id}/extend", post(sweeps::extend))
        .route("/experiments/{id}/resume", post(sweeps::resume))
        .route("/compare", get(sweeps::compare))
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
        .route("/sweeps/new", get(pages::studies::new_sweep))
        .route("/sweeps/{id}", get(pages::studies::sweep))
        .route("/sweeps/{id}/charts/{name}", get(pages::studies::sweep_chart))
        .route("/compare", get(pages::studies::compare))
        .route("/compare/charts/{name}", get(pages::studies::compare_chart))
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
        .method_not_allowed_fallback(|method: HttpMethod| async move {
            Problem::new(
                StatusCode::METHOD_NOT_ALLOWED,
                "method not allowed",
                format!("{method} is not one of this path's methods"),
            )
        })
        .layer(DefaultBodyLimit::disable())
        .layer(middleware::from_fn_with_state(state.clone(), guard))
        .with_state(state)
}

/// Give every request an id (`x-request-id` on the response, `request_id` in problem
/// documents and the log), then [`check`] it.
async fn guard(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let started = std::time::Instant::now();
    let number = state.requests.fetch_add(1, Ordering::Relaxed);
    let id = format!("{}-{number}", state.engine.replica());
    let method = request.method().clone();
    // The route's template (`/api/v1/experiments/{id}`), never the path itself, so the
    // histogram's labels stay few.
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or("unmatched", |path| path.as_str())
        .to_owned();
    let client = client_of(&request);
    let request_path = request.uri().path().to_owned();
    let span = tracing::info_span!("request", request = %id, %method, %route);
    // The request is answered in a task of its own: a client that goes away (hyper then drops
    // this future) leaves its request to finish, so no transaction is ever dropped half begun
    // or half done (a SQLite connection dropped inside `BEGIN` is left unusable for everyone).
    let answer = tokio::spawn(
        problem::REQUEST_ID
            .scope(id.clone(), check(state.clone(), request, next).instrument(span.clone())),
    );
    let mut response = match answer.await {
        Ok(response) => response,
        Err(error) => {
            problem::REQUEST_ID
                .scope(id.clone(), async move { Problem::internal(error).into_response() })
                .await
        }
    };
    // Every error is a problem document, whatever answered it (the router's own 404, an
    // extractor's rejection): its text becomes the detail.
    if (response.status().is_client_error() || response.status().is_server_error())
        && response
            .headers()
            .get(header::CONTENT_TYPE)
            .is_none_or(|t| t != "application/problem+json")
    {
        let status = response.status();
        let text = axum::body::to_bytes(std::mem::take(response.body_mut()), 16 * 1024)
            .await
            .map(|bytes| String::from_utf8_lossy(&bytes).trim().to_owned())
            .unwrap_or_default();
        let detail = if !text.is_empty() {
            text
        } else if status == StatusCode::NOT_FOUND {
            format!("nothing is served at {}", request_path.chars().take(200).collect::<String>())
        } else {
            status.canonical_reason().unwrap_or("error").to_owned()
        };
        let title = match status {
            StatusCode::NOT_FOUND => "not found",
            StatusCode::BAD_REQUEST => "bad request",
            other => other.canonical_reason().unwrap_or("error"),
        };
        response = problem::REQUEST_ID
            .scope(id.clone(), async move { Problem::new(status, title, detail).into_response() })
            .await;
    }
    if let Ok(value) = HeaderValue::from_str(&id) {
        response.headers_mut().insert("x-request-id", value);
    }
    let elapsed = started.elapsed();
    let status = response.status().as_u16();
    state.engine.latencies.http.observe(
        format!(
            "method=\"{}\",route=\"{}\",status=\"{}xx\"",
            metrics::label(method.as_str()),
            metrics::label(&route),
            status / 100
        ),
        elapsed,
    );
    span.in_scope(|| {
        tracing::info!(
            target: "abs::http::requests",
            status,
            ms = elapsed.as_secs_f64() * 1e3,
            client = client.map(|ip| ip.to_string()),
            "request"
        );
    });
    response
}

/// Read and drop the body of a request refused before its handler, when it is small: an
/// ordinary client, still sending, then hears the answer rather than a reset. One announcing
/// more than [`UNAUTHORIZED_DRAIN`], or taking its time, is answered at once, and the
/// connection closes after the answer.
async fn drain(request: Request) {
    let declared = request
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<usize>().ok());
    if declared.is_some_and(|length| length <= UNAUTHORIZED_DRAIN) {
        let body = axum::body::to_bytes(request.into_body(), UNAUTHORIZED_DRAIN);
        let _ = tokio::time::timeout(std::time::Duration::from_secs(2), body).await;
    }
}

/// The client's address, as the connection gives it (over TCP or TLS).
#[derive(Debug, Clone, Copy)]
pub struct ClientAddr(pub std::net::SocketAddr);

impl
    axum::extract::connect_info::Connected<axum::serve::IncomingStream<'_, tokio::net::TcpListener>>
    for ClientAddr
{
    fn connect_info(
        stream: axum::serve::IncomingStream<'_, tokio::net::TcpListener>,
    ) -> ClientAddr {
        ClientAddr(*stream.remote_addr())
    }
}

fn client_of(request: &Request) -> Option<std::net::IpAddr> {
    request.extensions().get::<axum::extract::ConnectInfo<ClientAddr>>().map(|info| info.0.0.ip())
}

/// Whether a request is one of the expensive ones each client's rate limit counts: an upload,
/// a generated set, a launch, a comparison, a sweep, an evaluation request, and what starts runs again (extend,
/// resume, a sweep's re-run). Those that start more than one run are charged the rest in their
/// handlers.
fn rate_limited(method: &HttpMethod, path: &str) -> bool {
    method == HttpMethod::POST
        && path.strip_prefix("/api/v1/").is_some_and(|rest| {
            rest == "demonstrations"
                || rest == "demonstrations/generate"
                || rest == "experiments"
                || rest == "comparisons"
                || rest == "sweeps"
                || (rest.starts_with("experiments/")
                    && (rest.ends_with("/evaluations")
                        || rest.ends_with("/extend")
                        || rest.ends_with("/resume")))
                || (rest.starts_with("sweeps/") && rest.ends_with("/rerun"))
        })
}

/// Refuse hosts this coordinator does not answer to, mutations and WebSockets from other
/// origins, and mutations without the token when one is set.
async fn check(state: AppState, request: Request, next: Next) -> Response {
    let host = match request.headers().get(header::HOST) {
        Some(value) => value.to_str().ok().map(str::to_owned),
        None => request.uri().authority().map(|a| a.to_string()),
    };
    let Some(host) = host else {
        return Problem::bad_request(
            "the request names no host (a Host header, or an absolute URI): every request must",
        )
        .into_response();
    };
    if !state.hosts.allows(&host) {
        return Problem::new(
            StatusCode::MISDIRECTED_REQUEST,
            "misdirected request",
            format!(
                "this coordinator does not answer to the host {host:?} (it answers to {}; add \
                 its public URL with --public-url)",
                state.hosts.names().join(", ")
            ),
        )
        .into_response();
    }
    let mutating =
        !matches!(*request.method(), HttpMethod::GET | HttpMethod::HEAD | HttpMethod::OPTIONS);
    let websocket = request
        .headers()
        .get(header::UPGRADE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.eq_ignore_ascii_case("websocket"));
    if (mutating || websocket)
        && let Some(origin) = request.headers().get(header::ORIGIN)
    {
        let origin = origin.to_str().unwrap_or("").to_owned();
        if !state.hosts.same_origin(&origin, &host) {
            drain(request).await;
            let mut response = Problem::new(
                StatusCode::FORBIDDEN,
                "forbidden",
                format!("requests that change state must come from this coordinator's own pages, not from {origin:?}"),
            )
            .into_response();
            response.headers_mut().insert(header::CONNECTION, HeaderValue::from_static("close"));
            return response;
        }
    }
    if mutating && let Some(token) = &state.token {
        let given = request.headers().get(header::AUTHORIZATION).and_then(|v| v.to_str().ok());
        if !crate::auth::bearer_matches(given, token) {
            drain(request).await;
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
    if rate_limited(request.method(), request.uri().path())
        && let Some(client) = client_of(&request)
        && let Err(wait) = state.client_rate.take(client)
    {
        return too_many_requests(Some(wait), "").into_response();
    }
    next.run(request).await
}

/// The 429 of a client over its rate: `Retry-After` when waiting helps (`None`: the request
/// asks for more than a minute's allowance), and `why` when the request was counted more than
/// once.
pub(crate) fn too_many_requests(wait: Option<std::time::Duration>, why: &str) -> Response {
    let why = if why.is_empty() { String::new() } else { format!(" ({why})") };
    let Some(wait) = wait else {
        return Problem::new(
            StatusCode::TOO_MANY_REQUESTS,
            "too many requests",
            format!("this request asks for more than a minute's allowance of this client{why}"),
        )
        .into_response();
    };
    let seconds = wait.as_secs().max(1);
    let mut response = Problem::new(
        StatusCode::TOO_MANY_REQUESTS,
        "too many requests",
        format!(
            "this client has made its uploads, launches and evaluation requests for the minute{why}; \
             try again in {seconds} s"
        ),
    )
    .into_response();
    if let Ok(value) = HeaderValue::from_str(&seconds.to_string()) {
        response.headers_mut().insert(header::RETRY_AFTER, value);
    }
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_request_that_starts_runs_is_rate_limited_and_reads_are_not() {
        for path in [
            "/api/v1/demonstrations",
            "/api/v1/experiments",
            "/api/v1/comparisons",
            "/api/v1/sweeps",
            "/api/v1/experiments/7/evaluations",
            "/api/v1/experiments/7/extend",
            "/api/v1/experiments/7/resume",
            "/api/v1/sweeps/3/rerun",
        ] {
            assert!(rate_limited(&HttpMethod::POST, path), "{path}");
            assert!(!rate_limited(&HttpMethod::GET, path), "GET {path}");
        }
        for path in ["/api/v1/experiments/7/cancel", "/api/v1/sweeps/3/cancel", "/api/v1/tasks"] {
            assert!(!rate_limited(&HttpMethod::POST, path), "{path}");
        }
    }

    #[test]
    fn authorities_are_parsed_strictly() {
        assert_eq!(parse_authority("LocalHost:8080"), Some(("localhost".into(), Some(8080))));
        assert_eq!(parse_authority("[::1]:9"), Some(("::1".into(), Some(9))));
        assert_eq!(parse_authority("10.0.0.1"), Some(("10.0.0.1".into(), None)));
        for bad in [
            "[::1]evil.com",
            "[::1]:80x",
            "user@host",
            "host:",
            "host:99999",
            "",
            ":80",
            "a b",
            "host/path",
            "[evil.com]",
        ] {
            assert_eq!(parse_authority(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn an_origin_is_its_scheme_host_and_port() {
        let hosts = AllowedHosts::new(
            [127, 0, 0, 1].into(),
            "http",
            &["https://abs.example.org/dashboard".into()],
            &["http://localhost:3000".into()],
        )
        .unwrap();
        assert!(hosts.same_origin("http://127.0.0.1:8080", "127.0.0.1:8080"));
        assert!(hosts.same_origin("http://LOCALHOST", "localhost:80"));
        assert!(!hosts.same_origin("http://localhost:3001", "127.0.0.1:8080"), "another port");
        assert!(!hosts.same_origin("https://127.0.0.1:8080", "127.0.0.1:8080"), "another scheme");
        assert!(hosts.same_origin("https://abs.example.org", "abs.example.org"), "a public URL");
        assert!(hosts.same_origin("http://localhost:3000", "127.0.0.1:8080"), "--allow-origin");
        assert!(!hosts.same_origin("null", "127.0.0.1:8080"));
        assert!(!hosts.same_origin("http://[::1]evil.com", "[::1]:8080"));
        assert!(!hosts.allows("[::1]evil.com"));
        assert!(
            AllowedHosts::new([127, 0, 0, 1].into(), "http", &[], &["localhost:3000".into()])
                .is_err()
        );
    }
}
