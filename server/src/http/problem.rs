//! Problem documents (RFC 9457) and the request plumbing every handler shares: bounded body
//! reads, JSON parsing that names the field at fault, ids and paging.

use axum::Json;
use axum::body::{Body, Bytes};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use serde_json::{Value, json};

use crate::coordinator::Refusal;

tokio::task_local! {
    /// The id of the request being answered (set by the router's guard; every response
    /// carries it as `x-request-id`, every problem document as `request_id`).
    pub static REQUEST_ID: String;
}

/// How long a request waits for its turn among the uploads, launches and evaluations handled
/// at once before it is told to come back.
const HEAVY_WAIT: std::time::Duration = std::time::Duration::from_secs(30);

/// Wait for a turn among the uploads, launches and evaluations handled at once (they parse,
/// check and compute before they store); 503 after a while.
pub(crate) async fn heavy_turn(
    heavy: &std::sync::Arc<tokio::sync::Semaphore>,
) -> ApiResult<tokio::sync::OwnedSemaphorePermit> {
    match tokio::time::timeout(HEAVY_WAIT, heavy.clone().acquire_owned()).await {
        Ok(Ok(permit)) => Ok(permit),
        _ => Err(Problem::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "busy",
            "the coordinator is handling as many uploads and launches as it has cores; try again",
        )),
    }
}

/// Query parameters, parsed like `axum::extract::Query` but refused with a problem document
/// that names what is wrong (`?page_size=abc` gets a 400 saying so).
pub struct ApiQuery<T>(pub T);

impl<T, S> axum::extract::FromRequestParts<S> for ApiQuery<T>
where
    T: serde::de::DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = Problem;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        _state: &S,
    ) -> Result<Self, Self::Rejection> {
        let query = parts.uri.query().unwrap_or("");
        parse_query(query).map(ApiQuery)
    }
}

fn parse_query<T: serde::de::DeserializeOwned>(query: &str) -> ApiResult<T> {
    axum::extract::Query::<T>::try_from_uri(
        &format!("/?{query}")
            .parse()
            .map_err(|_| Problem::bad_request("the query string does not parse"))?,
    )
    .map(|axum::extract::Query(value)| value)
    .map_err(|rejection| Problem::bad_request(format!("query: {}", rejection.body_text())))
}

/// Longest name (of a set, an experiment, a comparison) or source accepted, in characters.
pub const MAX_NAME_CHARS: usize = 200;

/// A name a client gave, refused with a 422 naming `field` when it is longer than
/// [`MAX_NAME_CHARS`].
pub(crate) fn bounded_name(field: &str, name: &str) -> ApiResult<()> {
    let length = name.chars().count();
    if length > MAX_NAME_CHARS {
        return Err(Problem::unprocessable(format!(
            "{field}: at most {MAX_NAME_CHARS} characters, got {length}"
        )));
    }
    Ok(())
}

/// The id of the request being answered, inside the router.
pub fn request_id() -> Option<String> {
    REQUEST_ID.try_with(Clone::clone).ok()
}
use crate::coordinator::store::parse_id;

/// An RFC 9457 problem document.
#[derive(Debug)]
pub struct Problem {
    status: StatusCode,
    title: &'static str,
    detail: String,
    extra: Option<Value>,
}

impl Problem {
    pub(crate) fn new(
        status: StatusCode,
        title: &'static str,
        detail: impl Into<String>,
    ) -> Problem {
        Problem { status, title, detail: detail.into(), extra: None }
    }
    pub(crate) fn bad_request(detail: impl Into<String>) -> Problem {
        Problem::new(StatusCode::BAD_REQUEST, "bad request", detail)
    }
    pub(crate) fn unprocessable(detail: impl Into<String>) -> Problem {
        Problem::new(StatusCode::UNPROCESSABLE_ENTITY, "unprocessable content", detail)
    }
    pub(crate) fn not_found(detail: impl Into<String>) -> Problem {
        Problem::new(StatusCode::NOT_FOUND, "not found", detail)
    }
    /// A 404 for a page's id.
    pub fn not_found_page(id: &str) -> Problem {
        Problem::not_found(format!("nothing called {id:?} here"))
    }
    /// A 500: the error goes to the log with the request's id, the client gets the id only.
    pub fn internal(error: impl std::fmt::Display) -> Problem {
        let id = request_id().unwrap_or_default();
        tracing::error!(request_id = %id, "request failed: {error}");
        Problem::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal error",
            format!("the coordinator failed to answer (request {id}); its log says why"),
        )
    }
    /// The same problem with `prefix` before its detail (where in a larger request it arose).
    pub(crate) fn prefixed(mut self, prefix: &str) -> Problem {
        self.detail = format!("{prefix}{}", self.detail);
        self
    }

    pub(crate) fn with(mut self, extra: Value) -> Problem {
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
        if let Some(id) = request_id() {
            body["request_id"] = json!(id);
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

pub(crate) type ApiResult<T> = Result<T, Problem>;

/// The largest body of a JSON request other than an upload (a launch, a comparison, an
/// evaluation request): far above what any of them needs.
pub const JSON_BODY_LIMIT: usize = 1024 * 1024;

/// How long a request body may take to arrive.
pub const BODY_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(60);

/// Bodies held in memory at once, counted in KiB. A body is charged before it is read: its
/// declared length (or, for one sent in chunks without a length, the most it may be) at once,
/// so two bodies can never each hold part of the budget and wait for the rest. One that finds
/// too little room waits (a while, then 503): the coordinator never holds more body bytes
/// than this, however many clients send at once.
#[derive(Debug, Clone)]
pub struct BodyBudget {
    kib: std::sync::Arc<tokio::sync::Semaphore>,
}

impl BodyBudget {
    /// A budget of `bytes`.
    pub fn new(bytes: usize) -> BodyBudget {
        let kib = (bytes / 1024).clamp(1, tokio::sync::Semaphore::MAX_PERMITS);
        BodyBudget { kib: std::sync::Arc::new(tokio::sync::Semaphore::new(kib)) }
    }
}

/// A body read into memory, its share of the [`BodyBudget`] held until it is dropped.
pub(crate) struct HeldBody {
    pub bytes: Bytes,
    _charge: Option<tokio::sync::OwnedSemaphorePermit>,
}

impl std::ops::Deref for HeldBody {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        &self.bytes
    }
}

/// Read a request body of at most `limit` bytes, within [`BODY_TIMEOUT`], once `budget` has
/// room for it. A larger body is read to its end (up to four times the limit) and discarded,
/// so the client hears the 413 instead of a reset.
pub(crate) async fn read_body(
    body: Body,
    limit: usize,
    budget: &BodyBudget,
) -> ApiResult<HeldBody> {
    use axum::body::HttpBody;
    let declared = body.size_hint().exact().and_then(|n| usize::try_from(n).ok());
    if declared.is_some_and(|length| length > limit) {
        // Read (up to four times the limit) and dropped as it comes, holding nothing, so the
        // client hears the 413 rather than a reset.
        let _ = tokio::time::timeout(BODY_TIMEOUT, read_all(body, 0, 0)).await;
        return Err(too_large(limit));
    }
    let room = declared.unwrap_or(limit).div_ceil(1024);
    let charge = if room == 0 {
        None
    } else {
        let kib = u32::try_from(room).unwrap_or(u32::MAX);
        let waited = tokio::time::timeout(HEAVY_WAIT, budget.kib.clone().acquire_many_owned(kib));
        Some(waited.await.ok().and_then(Result::ok).ok_or_else(|| {
            Problem::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "busy",
                "the coordinator holds as many request bodies as it may; try again",
            )
        })?)
    };
    // A declared length (already charged to the budget) is taken at once: the body is read
    // into its final buffer, with no doubling and no copy at the end.
    let capacity = declared.unwrap_or(0);
    match tokio::time::timeout(BODY_TIMEOUT, read_all(body, limit, capacity)).await {
        Ok(read) => read.map(|bytes| HeldBody { bytes, _charge: charge }),
        Err(_) => Err(Problem::new(
            StatusCode::REQUEST_TIMEOUT,
            "request timeout",
            format!("the request body did not arrive within {} s", BODY_TIMEOUT.as_secs()),
        )),
    }
}

fn too_large(limit: usize) -> Problem {
    Problem::new(
        StatusCode::PAYLOAD_TOO_LARGE,
        "payload too large",
        format!("the request body is over the size limit of {limit} bytes"),
    )
}

/// The body's bytes, at most `limit` of them kept, into a buffer of `capacity` bytes to start
/// with (at most `limit`).
async fn read_all(body: Body, limit: usize, capacity: usize) -> ApiResult<Bytes> {
    use futures_util::StreamExt;
    let mut stream = body.into_data_stream();
    let mut kept: Vec<u8> = Vec::with_capacity(capacity.min(limit));
    let mut total = 0usize;
    // Past the limit nothing more is kept, and reading stops at four times it (at 64 MiB for a
    // body refused from its declared length).
    let drain = limit.saturating_mul(4).max(64 << 20);
    while let Some(chunk) = stream.next().await {
        let chunk = chunk.map_err(|e| Problem::bad_request(format!("reading the body: {e}")))?;
        total += chunk.len();
        if total <= limit {
            kept.extend_from_slice(&chunk);
        } else if total > drain {
            break;
        }
    }
    if total > limit {
        return Err(too_large(limit));
    }
    Ok(Bytes::from(kept))
}

/// Parse a JSON body into `T`, naming the field at fault.
pub(crate) fn parse_json<T: serde::de::DeserializeOwned>(
    headers: &HeaderMap,
    bytes: &[u8],
) -> ApiResult<T> {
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

pub(crate) fn content_type(headers: &HeaderMap) -> String {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .map(|v| v.split(';').next().unwrap_or("").trim().to_ascii_lowercase())
        .unwrap_or_default()
}

/// An action endpoint that takes no body but must be sent as JSON (its body, if any, is
/// ignored): a cross-site form cannot send this type.
pub(crate) fn json_only(headers: &HeaderMap) -> ApiResult<()> {
    let given = content_type(headers);
    if given != "application/json" {
        return Err(Problem::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported media type",
            format!("expected application/json, got {given:?}"),
        ));
    }
    Ok(())
}

pub(crate) fn id_of(text: &str, what: &str) -> ApiResult<i64> {
    parse_id(text).ok_or_else(|| Problem::not_found(format!("no {what} {text:?}")))
}

/// Paging parameters of every list endpoint.
#[derive(Debug, Deserialize)]
pub struct Page {
    /// Items per page (1–500, default 50).
    pub page_size: Option<i64>,
    /// The `next_page_token` of the page before.
    pub page_token: Option<String>,
}

impl Page {
    pub(crate) fn resolve(&self) -> ApiResult<(i64, i64)> {
        let size = self.page_size.unwrap_or(50);
        if !(1..=500).contains(&size) {
            return Err(Problem::bad_request(format!(
                "page_size must be between 1 and 500, got {size}"
            )));
        }
        let after = match &self.page_token {
            None => 0,
            // A token is what `next_page_token` gave: 1 to 19 decimal digits.
            Some(token) => (1..=19)
                .contains(&token.len())
                .then_some(token)
                .filter(|t| t.bytes().all(|b| b.is_ascii_digit()))
                .and_then(|t| t.parse::<i64>().ok())
                .ok_or_else(|| {
                    Problem::bad_request(format!("page_token {token:?} is not valid"))
                })?,
        };
        Ok((after, size))
    }
}

pub(crate) fn page(items: Vec<Value>, last: Option<i64>, size: i64) -> Value {
    let mut out = json!({"items": items});
    if let Some(last) = last
        && out["items"].as_array().is_some_and(|items| items.len() as i64 == size)
    {
        out["next_page_token"] = json!(last.to_string());
    }
    out
}

/// A seed as a request gives it (a JSON number or a decimal string): core's, which test cases
/// read too.
pub use abs_core::random::Seed;
