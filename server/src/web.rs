//! Pages served by the coordinator, rendered on the server from the same queries the API
//! answers, with their assets from `web/` compiled in. The overview at `/` lists experiments
//! (newest first) and workers, and its script keeps the rows live from `GET /api/v1/events`.

use axum::extract::{Path, State};
use axum::http::{StatusCode, header};
use axum::response::{Html, IntoResponse, Response};

use crate::api::{AppState, Problem, latest_experiments, workers_json};

/// The assets: name, content type, bytes.
const ASSETS: &[(&str, &str, &str)] = &[
    ("overview.js", "text/javascript; charset=utf-8", include_str!("../../web/overview.js")),
    ("style.css", "text/css; charset=utf-8", include_str!("../../web/style.css")),
];

/// Escape text for HTML.
pub fn escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// `GET /assets/{name}`.
pub async fn asset(Path(name): Path<String>) -> Response {
    match ASSETS.iter().find(|(asset, ..)| *asset == name) {
        Some((_, content_type, body)) => {
            ([(header::CONTENT_TYPE, *content_type), (header::CACHE_CONTROL, "no-cache")], *body)
                .into_response()
        }
        None => (StatusCode::NOT_FOUND, "no such asset").into_response(),
    }
}

/// Rows shown on the overview.
pub const OVERVIEW_ROWS: i64 = 200;

/// `GET /`: experiments with status and progress, and the workers online.
pub async fn overview(State(state): State<AppState>) -> Result<Response, Problem> {
    let experiments = latest_experiments(&state.engine, OVERVIEW_ROWS).await?;
    let workers = workers_json(&state.engine).await?;
    let mut rows = String::new();
    for e in &experiments {
        let text = |key: &str| escape(e[key].as_str().unwrap_or(""));
        let progress = &e["progress"];
        let t = progress["t"].as_f64().map_or("–".to_owned(), |t| format!("{t:.3}"));
        rows.push_str(&format!(
            "<tr id=\"experiment-{id}\"><td data-field=\"id\"><a href=\"/api/v1/experiments/{id}\">{id}</a></td>\
             <td data-field=\"name\">{name}</td><td data-field=\"method\">{method}</td>\
             <td data-field=\"task\">{task}</td><td data-field=\"status\" class=\"{status}\">{status}</td>\
             <td data-field=\"iteration\">{i} / {n}</td><td data-field=\"t\">{t}</td></tr>\n",
            id = text("id"),
            name = text("name"),
            method = text("method"),
            task = text("task"),
            status = text("status"),
            i = progress["iteration"],
            n = progress["iterations"],
        ));
    }
    if rows.is_empty() {
        rows.push_str(
            "<tr class=\"empty\"><td colspan=\"7\">No experiments yet: launch one with POST \
             /api/v1/experiments or /api/v1/comparisons.</td></tr>",
        );
    }
    let mut worker_rows = String::new();
    for w in workers["items"].as_array().into_iter().flatten() {
        worker_rows.push_str(&format!(
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>\n",
            escape(w["id"].as_str().unwrap_or("")),
            escape(w["host"].as_str().unwrap_or("")),
            escape(w["current_job"].as_str().unwrap_or("idle")),
            w["jobs_done"],
        ));
    }
    if worker_rows.is_empty() {
        worker_rows.push_str(
            "<tr><td colspan=\"4\">No workers online: start one with abs worker --coordinator \
             URL.</td></tr>",
        );
    }
    let page = format!(
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\">\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
         <title>ABS experiments</title><link rel=\"stylesheet\" href=\"/assets/style.css\">\
         <script type=\"module\" src=\"/assets/overview.js\"></script></head><body>\
         <h1>ABS experiments <span id=\"live\">connecting…</span></h1>\
         <table id=\"experiments\"><thead><tr><th>id</th><th>name</th><th>method</th><th>task</th>\
         <th>status</th><th>iteration</th><th>t</th></tr></thead><tbody>{rows}</tbody></table>\
         <h2>Workers</h2><table id=\"workers\"><thead><tr><th>id</th><th>host</th><th>job</th>\
         <th>jobs done</th></tr></thead><tbody>{worker_rows}</tbody></table>\
         <p>API: <a href=\"/api/v1/openapi.json\">OpenAPI</a> · \
         <a href=\"/api/v1/demonstrations\">demonstrations</a> · \
         <a href=\"/api/v1/workers\">workers</a> · <a href=\"/metrics\">metrics</a></p></body></html>"
    );
    Ok(Html(page).into_response())
}
