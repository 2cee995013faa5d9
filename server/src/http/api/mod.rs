//! The REST API of docs/service.md under `/api/v1` (axum): JSON in and out, errors as RFC 9457
//! problem documents, bearer-token auth for mutations, Server-Sent Events for progress, and
//! the health, readiness and Prometheus endpoints. One room per resource — `demonstrations`,
//! `experiments`, `comparisons`, `events`, `health` — and `plan`, where every launch (an
//! experiment, a comparison, a sweep's points) is checked and planned before anything is
//! stored; what they share (the download header, rate charging, labels) is here.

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

mod comparisons;
mod demonstrations;
mod events;
mod experiments;
mod health;
mod plan;

pub(crate) use comparisons::*;
pub(crate) use demonstrations::*;
pub(crate) use events::*;
pub(crate) use experiments::*;
pub(crate) use health::*;
pub(crate) use plan::*;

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

/// Take `extra` more of the client's rate limit (the guard took one) for a request that costs
/// more than one; the 429 to answer, saying `why`, when the client has not that many left.
pub(crate) fn charge(
    state: &AppState,
    extensions: &axum::http::Extensions,
    extra: usize,
    why: &str,
) -> Option<Response> {
    if extra == 0 {
        return None;
    }
    let extra = u32::try_from(extra).unwrap_or(u32::MAX);
    let client = extensions
        .get::<axum::extract::ConnectInfo<super::ClientAddr>>()
        .map(|info| info.0.0.ip())?;
    let wait = state.client_rate.take_many(client, extra).err()?;
    Some(super::too_many_requests(wait, why))
}

/// Take `runs` − 1 more of the client's rate limit for a launch that starts that many runs.
pub(crate) fn charge_runs(
    state: &AppState,
    extensions: &axum::http::Extensions,
    runs: usize,
    what: &str,
) -> Option<Response> {
    charge_more(state, extensions, runs.saturating_sub(1), runs, what)
}

/// Take `extra` more of the client's rate limit for a launch found to start `runs` runs, more
/// than it was charged for.
pub(crate) fn charge_more(
    state: &AppState,
    extensions: &axum::http::Extensions,
    extra: usize,
    runs: usize,
    what: &str,
) -> Option<Response> {
    charge(
        state,
        extensions,
        extra,
        &format!("this {what} starts {runs} runs, each counted by the rate limit"),
    )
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
