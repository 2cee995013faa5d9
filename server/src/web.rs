//! Pages served by the coordinator. The overview at `/` is rendered on the server from the same
//! store and JSON the API serves, and refreshes itself every few seconds.

use axum::extract::State;
use axum::response::{Html, IntoResponse, Response};

use crate::api::{AppState, Problem, experiment_list, workers_json};

/// Escape text for HTML.
pub fn escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// `GET /`: experiments with status and progress, and the workers online.
pub async fn overview(State(state): State<AppState>) -> Result<Response, Problem> {
    let experiments = experiment_list(&state.engine, 0, 200).await?;
    let workers = workers_json(&state.engine).await?;
    let mut rows = String::new();
    for e in experiments.iter().rev() {
        let text = |key: &str| escape(e[key].as_str().unwrap_or(""));
        let progress = &e["progress"];
        let t = progress["t"].as_f64().map_or("–".to_owned(), |t| format!("{t:.3}"));
        rows.push_str(&format!(
            "<tr><td><a href=\"/api/v1/experiments/{id}\">{id}</a></td><td>{name}</td><td>{method}</td>\
             <td>{task}</td><td class=\"{status}\">{status}</td><td>{i} / {n}</td><td>{t}</td></tr>\n",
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
        rows.push_str("<tr><td colspan=\"7\">No experiments yet: POST /api/v1/experiments or /api/v1/comparisons.</td></tr>");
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
        worker_rows.push_str("<tr><td colspan=\"4\">No workers online: start one with abs worker --coordinator URL.</td></tr>");
    }
    let page = format!(
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>ABS</title>\
         <meta http-equiv=\"refresh\" content=\"5\"><style>body{{font:15px system-ui,sans-serif;margin:2em;max-width:70em}}\
         table{{border-collapse:collapse;width:100%;margin-bottom:2em}}td,th{{border-bottom:1px solid #ddd;padding:.3em .6em;text-align:left}}\
         .succeeded{{color:#060}}.failed{{color:#a00}}.running{{color:#036}}</style></head><body>\
         <h1>ABS experiments</h1><table><thead><tr><th>id</th><th>name</th><th>method</th><th>task</th>\
         <th>status</th><th>iteration</th><th>t</th></tr></thead><tbody>{rows}</tbody></table>\
         <h2>Workers</h2><table><thead><tr><th>id</th><th>host</th><th>job</th><th>jobs done</th></tr></thead>\
         <tbody>{worker_rows}</tbody></table><p>API: <a href=\"/api/v1/openapi.json\">OpenAPI</a> · \
         <a href=\"/api/v1/demonstrations\">demonstrations</a> · <a href=\"/api/v1/workers\">workers</a> · \
         <a href=\"/metrics\">metrics</a></p></body></html>"
    );
    Ok(Html(page).into_response())
}
