//! Pages served by the coordinator, rendered on the server from the same queries the API
//! answers, with their assets from `web/` compiled in. The overview at `/` lists experiments
//! (newest first) and workers, and its script keeps the rows live from `GET /api/v1/events`.

use axum::extract::{Path, State};
use axum::http::{StatusCode, header};
use axum::response::{Html, IntoResponse, Response};

use abs_core::Task;
use abs_core::experiment::ExperimentConfig;
use serde_json::Value;

use crate::coordinator::store::{now_ms, parse_id};
use crate::formats::svg;
use crate::http::AppState;
use crate::http::problem::Problem;

pub mod studies;

/// The assets: name, content type, bytes.
const ASSETS: &[(&str, &str, &str)] = &[
    ("overview.js", "text/javascript; charset=utf-8", include_str!("../../../../web/overview.js")),
    ("launch.js", "text/javascript; charset=utf-8", include_str!("../../../../web/launch.js")),
    (
        "comparison.js",
        "text/javascript; charset=utf-8",
        include_str!("../../../../web/comparison.js"),
    ),
    (
        "experiment.js",
        "text/javascript; charset=utf-8",
        include_str!("../../../../web/experiment.js"),
    ),
    (
        "demonstrations.js",
        "text/javascript; charset=utf-8",
        include_str!("../../../../web/demonstrations.js"),
    ),
    ("replay.js", "text/javascript; charset=utf-8", include_str!("../../../../web/replay.js")),
    ("teleop.js", "text/javascript; charset=utf-8", include_str!("../../../../web/teleop.js")),
    ("camera.js", "text/javascript; charset=utf-8", include_str!("../../../../web/camera.js")),
    ("remove.js", "text/javascript; charset=utf-8", include_str!("../../../../web/remove.js")),
    ("sweep.js", "text/javascript; charset=utf-8", include_str!("../../../../web/sweep.js")),
    ("style.css", "text/css; charset=utf-8", include_str!("../../../../web/style.css")),
    ("icon.svg", "image/svg+xml", include_str!("../../../../web/icon.svg")),
];

/// What every page's head links: the style sheet and the icon (compiled in, like the rest).
const LINKS: &str = "<link rel=\"stylesheet\" href=\"/assets/style.css\">\
     <link rel=\"icon\" href=\"/assets/icon.svg\" type=\"image/svg+xml\">";

/// A JSON number or string as plain text (a big seed is a string: no quotes on the page).
fn plain(value: &Value) -> String {
    escape(&value.as_str().map_or_else(|| value.to_string(), str::to_owned))
}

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

/// `GET /favicon.ico`: the icon, for clients that ask for it there whatever the page says.
pub async fn favicon() -> Response {
    asset(Path("icon.svg".to_owned())).await
}

/// The overview's page: experiments older than `before`.
#[derive(Debug, serde::Deserialize)]
pub struct OverviewPage {
    before: Option<i64>,
    tag: Option<String>,
}

/// Rows shown on the overview.
pub const OVERVIEW_ROWS: i64 = 200;

/// `GET /`: experiments with status and progress, and the workers online.
pub async fn overview(
    State(state): State<AppState>,
    crate::http::problem::ApiQuery(page): crate::http::problem::ApiQuery<OverviewPage>,
) -> Result<Response, Problem> {
    let before = page.before.unwrap_or(i64::MAX);
    let tag = page.tag.as_deref();
    if let Some(tag) = tag {
        crate::coordinator::check_tag(tag).map_err(Problem::bad_request)?;
    }
    let experiments = state.engine.latest_experiments(before, OVERVIEW_ROWS, tag).await?;
    let comparisons = state.engine.latest_comparisons(20, tag).await?;
    let sweeps = state.engine.latest_sweeps_view(20, tag).await?;
    let tag_links = |item: &Value| -> String {
        item["tags"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(Value::as_str)
            .map(|t| format!("<a class=\"tag\" href=\"/?tag={0}\">{0}</a>", escape(t)))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let workers = state.engine.workers_view().await?;
    let mut rows = String::new();
    for e in &experiments {
        let text = |key: &str| escape(e[key].as_str().unwrap_or(""));
        let progress = &e["progress"];
        let t = progress["t"].as_f64().map_or("–".to_owned(), |t| format!("{t:.3}"));
        let eta =
            progress["eta_seconds"].as_f64().map_or("–".to_owned(), |s| format!("{s:.0} s"));
        rows.push_str(&format!(
            "<tr id=\"experiment-{id}\"><td data-field=\"id\"><a href=\"/experiments/{id}\">{id}</a></td>\
             <td data-field=\"name\">{name}</td><td data-field=\"method\">{method}</td>\
             <td data-field=\"task\">{task}</td><td data-field=\"status\" class=\"{status}\">{status}</td>\
             <td data-field=\"iteration\">{i} / {n}</td><td data-field=\"t\">{t}</td><td data-field=\"eta\">{eta}</td>\
             <td data-field=\"tags\">{tags}</td></tr>\n",
            tags = tag_links(e),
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
            "<tr class=\"empty\"><td colspan=\"9\">No experiments yet: launch one with POST \
             /api/v1/experiments or /api/v1/comparisons.</td></tr>",
        );
    }
    // Older experiments, a page at a time.
    let older = match experiments.last().and_then(|e| e["id"].as_str()) {
        Some(last) if experiments.len() as i64 == OVERVIEW_ROWS => {
            let also = tag.map(|t| format!("&amp;tag={}", escape(t))).unwrap_or_default();
            format!("<p><a href=\"/?before={}{also}\">Older experiments</a></p>", escape(last))
        }
        _ => String::new(),
    };
    let mut comparison_rows = String::new();
    for c in &comparisons {
        comparison_rows.push_str(&format!(
            "<tr><td><a href=\"/comparisons/{id}\">{id}</a></td><td>{name}</td><td class=\"{status}\">{status}</td><td>{n}</td><td>{tags}</td></tr>",
            tags = tag_links(c),
            id = escape(c["id"].as_str().unwrap_or("")),
            name = escape(c["name"].as_str().unwrap_or("")),
            status = escape(c["status"].as_str().unwrap_or("")),
            n = c["experiments"].as_array().map_or(0, Vec::len),
        ));
    }
    if comparison_rows.is_empty() {
        comparison_rows.push_str("<tr><td colspan=\"5\">No comparisons yet: <a href=\"/launch\">launch one</a>.</td></tr>");
    }
    let mut sweep_rows = String::new();
    for w in &sweeps {
        sweep_rows.push_str(&format!(
            "<tr><td><a href=\"/sweeps/{id}\">{id}</a></td><td>{name}</td><td class=\"{status}\">{status}</td><td>{points}</td><td>{n}</td><td>{tags}</td></tr>",
            tags = tag_links(w),
            id = escape(w["id"].as_str().unwrap_or("")),
            name = escape(w["name"].as_str().unwrap_or("")),
            status = escape(w["status"].as_str().unwrap_or("")),
            points = w["points"],
            n = w["experiments_total"],
        ));
    }
    if sweep_rows.is_empty() {
        sweep_rows.push_str("<tr><td colspan=\"6\">No sweeps yet: <a href=\"/sweeps/new\">launch one</a>.</td></tr>");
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
    let (filter, filtered) = match tag {
        Some(t) => (
            format!(
                "<p id=\"filter\">Tagged <strong>{0}</strong> · <a href=\"/\">show all</a></p>",
                escape(t)
            ),
            format!(" data-tag=\"{}\"", escape(t)),
        ),
        None => (String::new(), String::new()),
    };
    let page = format!(
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\">\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
         <title>ABS experiments</title>{LINKS}\
         <script type=\"module\" src=\"/assets/overview.js\"></script></head><body>{NAV}\
         <h1>ABS experiments <span id=\"live\">connecting…</span></h1>\
         {filter}<table id=\"experiments\"{filtered}><thead><tr><th>id</th><th>name</th><th>method</th><th>task</th>\
         <th>status</th><th>iteration</th><th>t</th><th>ETA</th><th>tags</th></tr></thead><tbody>{rows}</tbody></table>{older}\
         <h2>Comparisons</h2><table id=\"comparisons\"><thead><tr><th>id</th><th>name</th><th>status</th>\
         <th>experiments</th><th>tags</th></tr></thead><tbody>{comparison_rows}</tbody></table>\
         <h2>Sweeps</h2><table id=\"sweeps\"><thead><tr><th>id</th><th>name</th><th>status</th>\
         <th>grid points</th><th>experiments</th><th>tags</th></tr></thead><tbody>{sweep_rows}</tbody></table>\
         <h2>Workers</h2><table id=\"workers\"><thead><tr><th>id</th><th>host</th><th>job</th>\
         <th>jobs done</th></tr></thead><tbody>{worker_rows}</tbody></table>\
         <p>API: <a href=\"/api/v1/openapi.json\">OpenAPI</a> · \
         <a href=\"/api/v1/demonstrations\">demonstrations</a> · \
         <a href=\"/api/v1/workers\">workers</a> · <a href=\"/metrics\">metrics</a></p></body></html>"
    );
    Ok(Html(page).into_response())
}

/// The links at the top of every page.
const NAV: &str = "<nav><a href=\"/\">Overview</a><a href=\"/launch\">Launch a comparison</a>\
    <a href=\"/sweeps/new\">Launch a sweep</a><a href=\"/demonstrations\">Demonstrations</a><a href=\"/workers\">Workers</a><a href=\"/teleop\">Fly</a></nav>";

pub(super) fn shell(title: &str, script: &str, body: &str) -> Response {
    let script = if script.is_empty() {
        String::new()
    } else {
        format!("<script type=\"module\" src=\"/assets/{script}\"></script>")
    };
    Html(format!(
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\">\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
         <title>{title}</title>{LINKS}\
         {script}</head><body>{NAV}{body}</body></html>",
        title = escape(title),
    ))
    .into_response()
}

/// `GET /launch`: the comparison form, with the demonstrations per role and the paper's
/// defaults it resolves to.
pub async fn launch(State(state): State<AppState>) -> Result<Response, Problem> {
    let (sets, _) = state.engine.demonstrations_view(0, 500).await?;
    let mut roles = String::new();
    for task in [Task::Combined, Task::FixedAltitude, Task::Climb, Task::Descend] {
        let of_task: Vec<_> = sets.iter().filter(|d| d["task"] == task.name()).collect();
        let mut options = String::new();
        for (index, set) in of_task.iter().enumerate() {
            // The newest set of each task is chosen to begin with.
            let chosen = if index + 1 == of_task.len() { " selected" } else { "" };
            options.push_str(&format!(
                "<option value=\"{id}\"{chosen}>{id}: {name} ({episodes} episodes)</option>",
                id = escape(set["id"].as_str().unwrap_or("")),
                name = escape(set["name"].as_str().unwrap_or("")),
                episodes = set["episodes"],
            ));
        }
        let role = if task == Task::Combined { "composite IRL and BC" } else { "ABS sub-task" };
        roles.push_str(&format!(
            "<label>{task} — {role}<br><select multiple name=\"{task}\" id=\"demos-{task}\">{options}</select></label>",
            task = task.name(),
        ));
    }
    let combined =
        serde_json::to_string_pretty(&ExperimentConfig::default().resolve(Task::Combined))
            .map_err(Problem::internal)?;
    let primitive = serde_json::to_string_pretty(&ExperimentConfig::default().resolve(Task::Climb))
        .map_err(Problem::internal)?;
    let body = format!(
        "<h1>Launch a comparison</h1>\
         <p>ABS (sub-task demonstrations, fused) against composite IRL (combined demonstrations), \
         as in the paper; optionally BC and IRL on each primitive task. Empty fields take the \
         defaults below.</p>\
         <div id=\"errors\" role=\"alert\" tabindex=\"-1\" hidden></div>\
         <form id=\"launch\" class=\"launch\">\
         <fieldset><legend>Demonstrations</legend>{roles}</fieldset>\
         <fieldset><legend>Runs</legend>\
         <label>Name <input name=\"name\" value=\"comparison\"></label>\
         <label>Seeds <input name=\"seeds\" value=\"1\" size=\"10\"></label>\
         <label><input type=\"checkbox\" name=\"fusion\" value=\"mean\" checked> mean fusion</label>\
         <label><input type=\"checkbox\" name=\"fusion\" value=\"block\" checked> block fusion</label>\
         <label><input type=\"checkbox\" name=\"bc\"> BC baseline</label>\
         <label><input type=\"checkbox\" name=\"primitive_irl\"> IRL on each primitive task</label></fieldset>\
         <fieldset><legend>Settings</legend>\
         <label>IRL iterations <input name=\"irl_iterations\" placeholder=\"50\" size=\"5\"></label>\
         <label>DQN episodes <input name=\"dqn_episodes\" placeholder=\"100\" size=\"5\"></label>\
         <label>Hidden layers <input name=\"hidden\" placeholder=\"300, 300\" size=\"8\"></label>\
         <label>Candidates <input name=\"candidates\" placeholder=\"1\" size=\"3\"></label>\
         <label>Rollouts per μ <input name=\"monte_carlo_episodes\" placeholder=\"10\" size=\"3\"></label>\
         <label>Test cases <input name=\"cases\" value=\"5\" size=\"3\"></label>\
         <label>API token <input type=\"password\" name=\"token\" autocomplete=\"off\" placeholder=\"if ABS_API_TOKEN is set\"></label>\
         </fieldset><button type=\"submit\">Launch</button></form>\
         <h2>Defaults (docs/method.md §7–8)</h2><p>Combined task:</p><pre class=\"defaults\">{combined}</pre>\
         <p>Primitive tasks (climb shown):</p><pre class=\"defaults\">{primitive}</pre>",
        combined = escape(&combined),
        primitive = escape(&primitive),
    );
    Ok(shell("Launch a comparison", "launch.js", &body))
}

/// `GET /comparisons/{id}`: its experiments' progress and Tables II and III, kept live.
pub async fn comparison(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, Problem> {
    let key = parse_id(&id).ok_or_else(|| Problem::not_found_page(&id))?;
    let comparison = state.engine.comparison_view(key).await?;
    let mut rows = String::new();
    let mut ids = Vec::new();
    for e in comparison["experiments"].as_array().into_iter().flatten() {
        let text = |key: &str| escape(e[key].as_str().unwrap_or(""));
        let progress = &e["progress"];
        let t = progress["t"].as_f64().map_or("–".to_owned(), |t| format!("{t:.3}"));
        ids.push(text("id"));
        rows.push_str(&format!(
            "<tr id=\"experiment-{id}\"><td><a href=\"/experiments/{id}\">{id}</a></td>\
             <td>{role}</td><td>{task}</td><td>{seed}</td><td data-field=\"status\" class=\"{status}\">{status}</td>\
             <td data-field=\"iteration\">{i} / {n}</td><td data-field=\"t\">{t}</td>\
             <td data-field=\"in-view\">{in_view}</td><td data-field=\"collapses\">{collapses}</td></tr>",
            in_view = in_view_count(&e["convergence"]),
            collapses = e["convergence"]["collapses"].as_u64().map_or("–".to_owned(), |c| c.to_string()),
            id = text("id"),
            role = text("role"),
            task = text("task"),
            seed = plain(&e["seed"]),
            status = text("status"),
            i = progress["iteration"],
            n = progress["iterations"],
        ));
    }
    let body = format!(
        "<div id=\"comparison\" data-id=\"{key}\" data-experiments=\"{ids}\">\
         <h1>{name} <span id=\"live\">connecting…</span></h1>\
         <p>Status: <strong id=\"comparison-status\">{status}</strong> <span id=\"reason\"></span></p>\
         <p><label>API token <input type=\"password\" id=\"token\" autocomplete=\"off\" placeholder=\"if ABS_API_TOKEN is set\"></label> \
         <button id=\"delete\">Delete</button></p>\
         <table id=\"members\"><thead><tr><th>experiment</th><th>role</th><th>task</th><th>seed</th>\
         <th>status</th><th>iteration</th><th>t</th><th>iterations in view</th><th>collapses</th></tr></thead><tbody>{rows}</tbody></table>\
         <h2>Table II: primitive tasks</h2><div id=\"table2\"></div>\
         <h2>Table III: the combined task</h2><div id=\"table3\"></div>\
         <h2>Across seeds</h2><div id=\"across\"></div>\
         <p>* differs from the demonstrator (Welch's t-test, p &lt; {alpha}).</p>\
         <div class=\"charts\"><img class=\"chart\" id=\"chart-distance\" alt=\"distance error bars\" \
         src=\"/comparisons/{key}/charts/distance.svg\" data-src=\"/comparisons/{key}/charts/distance.svg\">\
         <img class=\"chart\" id=\"chart-radius\" alt=\"radius error bars\" \
         src=\"/comparisons/{key}/charts/radius.svg\" data-src=\"/comparisons/{key}/charts/radius.svg\">\
         <img class=\"chart\" id=\"chart-trajectories\" alt=\"trajectories side by side\" \
         src=\"/comparisons/{key}/charts/trajectories.svg\" data-src=\"/comparisons/{key}/charts/trajectories.svg\"></div></div>",
        ids = ids.join(","),
        name = escape(comparison["name"].as_str().unwrap_or("")),
        status = escape(comparison["status"].as_str().unwrap_or("")),
        alpha = comparison["alpha"],
    );
    Ok(shell(&format!("Comparison {key}"), "comparison.js", &body))
}

/// `GET /experiments/{id}`: live iterations, charts, status, cancel, the policy and its
/// evaluation.
pub async fn experiment(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, Problem> {
    let key = parse_id(&id).ok_or_else(|| Problem::not_found_page(&id))?;
    let e = state.engine.experiment_view(key, true).await?;
    let text = |key: &str| escape(e[key].as_str().unwrap_or(""));
    let mut rows = String::new();
    for it in e["iterations"].as_array().into_iter().flatten() {
        let returns: Vec<f64> = it["dqn"]["returns"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(Value::as_f64)
            .collect();
        let mean = if returns.is_empty() {
            0.0
        } else {
            returns.iter().sum::<f64>() / returns.len() as f64
        };
        rows.push_str(&format!(
            "<tr id=\"iteration-{i}\"><td>{i}</td><td>{t:.4}</td><td>{distance}</td><td>{in_view}</td>\
             <td>{s:.2}</td><td>{mean:.3}</td></tr>",
            i = it["index"],
            t = it["t"].as_f64().unwrap_or(f64::NAN),
            distance = it["distance"].as_f64().map_or("–".to_owned(), |d| format!("{d:.4}")),
            in_view = in_view_cell(&it["in_view"]),
            s = it["seconds"].as_f64().unwrap_or(0.0),
        ));
    }
    if rows.is_empty() {
        rows.push_str("<tr class=\"empty\"><td colspan=\"6\">No iteration recorded yet.</td></tr>");
    }
    let policy = match e["policy"]["url"].as_str() {
        Some(url) => format!(
            "<a id=\"policy\" href=\"{}\">policy of iteration {} (safetensors)</a>",
            escape(url),
            e["policy"]["iteration"]
        ),
        None => "<a id=\"policy\" hidden>policy</a>".to_owned(),
    };
    let evaluation = match e["evaluation"]["summary"].as_object() {
        Some(summary) => format!(
            "distance error {}, radius error {} (over the steps with every UGV in view); all UGVs \
             in view {:.1}% of steps, {} of {} steps lost",
            summary_cell(&summary["distance_error"], "px"),
            summary_cell(&summary["radius_error"], "px²"),
            summary["in_view_rate"].as_f64().unwrap_or(0.0) * 100.0,
            summary["lost_steps"],
            summary["steps"],
        ),
        None => match e["evaluation"]["problem"].as_str() {
            // A stored row that does not read is named, never a failed page.
            Some(problem) => format!("<span class=\"problem\">{}</span>", escape(problem)),
            None => "not evaluated yet".to_owned(),
        },
    };
    let charts = ["t", "returns", "seconds", "trajectory"]
        .iter()
        .map(|chart| {
            format!(
                "<img class=\"chart\" id=\"chart-{chart}\" alt=\"{chart} chart\" \
                 src=\"/experiments/{key}/charts/{chart}.svg\" data-src=\"/experiments/{key}/charts/{chart}.svg\">"
            )
        })
        .collect::<String>();
    let body = format!(
        "<div id=\"experiment\" data-id=\"{key}\" data-comparison=\"{comparison}\"><h1>{name} <span id=\"live\">connecting…</span></h1>\
         <p>{method} on {task}, seed {seed}. Status: <strong id=\"status\" class=\"{status}\">{status}</strong> \
         <span id=\"reason\">{reason}</span></p>\
         <p>Backend: <span id=\"backend\">{backend}</span>. Kernel: <span id=\"kernel\">{kernel}</span> <strong id=\"waiting\" role=\"status\">{waiting}</strong></p>\
         <p><label>API token <input type=\"password\" id=\"token\" autocomplete=\"off\" placeholder=\"if ABS_API_TOKEN is set\"></label> \
         <button id=\"cancel\"{disabled}>Cancel</button> \
         <button id=\"delete\"{deletable}>Delete</button></p>\
         <p>{policy}</p><p>Evaluation: <span id=\"evaluation\">{evaluation}</span></p>\
         <div class=\"charts\">{charts}</div>\
         <h2>Convergence</h2><p id=\"convergence\">{convergence}</p>\
         <h2>Iterations</h2><table id=\"iterations\"><thead><tr><th>iteration</th><th>t</th>\
         <th>distance to μ_E</th><th>UGVs in view</th><th>seconds</th>\
         <th>mean DQN return</th></tr></thead><tbody>{rows}</tbody></table></div>",
        convergence = convergence_text(&e["convergence"]),
        name = text("name"),
        comparison = escape(e["comparison"].as_str().unwrap_or("")),
        method = text("method"),
        task = text("task"),
        seed = plain(&e["seed"]),
        status = text("status"),
        reason = text("reason"),
        kernel = match e["kernel"].as_str() {
            Some(kernel) => escape(kernel),
            None => "not chosen yet (the first training job's worker picks it)".to_owned(),
        },
        backend = match (e["backend"].as_str().unwrap_or("native"), e["device"].as_str()) {
            (backend, Some(device)) => format!("{} on {}", escape(backend), escape(device)),
            ("native", None) => "native".to_owned(),
            (backend, None) => format!("{} on the worker's device", escape(backend)),
        },
        waiting = text("waiting"),
        disabled = if matches!(e["status"].as_str(), Some("pending" | "running")) {
            ""
        } else {
            " disabled"
        },
        // Deleting is for an ended experiment outside a comparison (the API refuses the rest).
        deletable = if matches!(e["status"].as_str(), Some("pending" | "running"))
            || !e["comparison"].is_null()
        {
            " disabled"
        } else {
            ""
        },
    );
    Ok(shell(&format!("Experiment {key}"), "experiment.js", &body))
}

/// "in view of learned" for an experiment's convergence figures ("–" before any).
fn in_view_count(convergence: &Value) -> String {
    match (convergence["in_view"].as_u64(), convergence["iterations"].as_u64()) {
        (Some(in_view), Some(iterations)) if iterations > 0 => format!("{in_view} / {iterations}"),
        _ => "–".to_owned(),
    }
}

/// An iteration's in-view cell: whether its policy kept the UGVs in view (selection's test).
fn in_view_cell(in_view: &Value) -> &'static str {
    match in_view.as_bool() {
        Some(true) => "yes",
        Some(false) => "lost",
        None => "–",
    }
}

/// An experiment's convergence figures in words (the page's JavaScript writes the same).
pub fn convergence_text(convergence: &Value) -> String {
    let Some(iterations) = convergence["iterations"].as_u64().filter(|n| *n > 0) else {
        return "no iteration learned yet".to_owned();
    };
    let number =
        |key: &str| convergence[key].as_f64().map_or("–".to_owned(), |v| format!("{v:.3}"));
    format!(
        "{in_view} of {iterations} iterations kept the UGVs in view ({share:.0}%); {collapses} \
         collapse(s) (an iteration that lost them after one that kept them); the learner was paid \
         a positive reward for the lost state on {rewarded} and more than for the worst state in \
         view on {paid}; t best {t_best}, final {t_final}; distance to μ_E best {d_best}, final \
         {d_final} ({ratio}× the best)",
        in_view = convergence["in_view"],
        share = (convergence["in_view_share"].as_f64().unwrap_or(0.0) * 100.0).round(),
        collapses = convergence["collapses"],
        rewarded = convergence["lost_rewarded"],
        paid = convergence["losing_paid"],
        t_best = number("t_best"),
        t_final = number("t_final"),
        d_best = number("distance_best"),
        d_final = number("distance_final"),
        ratio =
            convergence["distance_ratio"].as_f64().map_or("–".to_owned(), |r| format!("{r:.2}")),
    )
}

/// `GET /experiments/{id}/charts/{name}.svg`: t per iteration, DQN return per episode,
/// iteration durations, and the paper's Fig. 5 circles of the first evaluation case.
pub async fn chart(
    State(state): State<AppState>,
    Path((id, name)): Path<(String, String)>,
) -> Result<Response, Problem> {
    let key = parse_id(&id).ok_or_else(|| Problem::not_found_page(&id))?;
    let e = state.engine.experiment_view(key, true).await?;
    let iterations: Vec<&Value> = e["iterations"].as_array().into_iter().flatten().collect();
    let number = |v: &Value| v.as_f64().unwrap_or(0.0);
    let svg = match name.as_str() {
        "t.svg" => {
            let points =
                iterations.iter().map(|it| (number(&it["index"]), number(&it["t"]))).collect();
            svg::line_chart("t per IRL iteration", "iteration", "t", &[("t".to_owned(), points)])
        }
        "returns.svg" => {
            let mut points = Vec::new();
            for it in &iterations {
                for value in it["dqn"]["returns"].as_array().into_iter().flatten() {
                    points.push((points.len() as f64, number(value)));
                }
            }
            svg::line_chart(
                "DQN return per episode",
                "episode",
                "return (w · φ)",
                &[("return".to_owned(), points)],
            )
        }
        "seconds.svg" => {
            let points = iterations
                .iter()
                .map(|it| (number(&it["index"]), number(&it["seconds"])))
                .collect();
            svg::line_chart(
                "Iteration durations",
                "iteration",
                "seconds",
                &[("seconds".to_owned(), points)],
            )
        }
        "trajectory.svg" => {
            let trajectory = &e["evaluation"]["results"][0]["trajectory"];
            let circles: Vec<(f64, f64, f64, f64)> = trajectory
                .as_array()
                .into_iter()
                .flatten()
                .map(|p| {
                    (
                        number(&p["ugv_x"]),
                        number(&p["ugv_y"]),
                        number(&p["ra_a"]),
                        number(&p["ra_i"]),
                    )
                })
                .collect();
            let world = abs_core::sim::WorldConfig::default();
            let panel =
                svg::CirclePanel { name: e["name"].as_str().unwrap_or("").to_owned(), circles };
            svg::circles(
                "Ideal vs actual circle over time (first test case)",
                (world.camera.width, world.camera.height),
                &[panel],
                10,
            )
        }
        other => return Err(Problem::not_found_page(other)),
    };
    Ok(([(header::CONTENT_TYPE, "image/svg+xml"), (header::CACHE_CONTROL, "no-cache")], svg)
        .into_response())
}

fn summary_cell(value: &Value, unit: &str) -> String {
    match (value["mean"].as_f64(), value["std"].as_f64()) {
        (Some(mean), Some(std)) => format!("{mean:.1} ± {std:.1} {unit}"),
        _ => "–".to_owned(),
    }
}

/// `GET /demonstrations`: every set with its statistics, and the upload form.
pub async fn demonstrations(State(state): State<AppState>) -> Result<Response, Problem> {
    let (sets, _) = state.engine.demonstrations_view(0, 500).await?;
    let mut rows = String::new();
    for set in &sets {
        let statistics = &set["statistics"];
        let in_view = statistics["in_view_rate"]
            .as_f64()
            .map_or("–".to_owned(), |r| format!("{:.1}%", r * 100.0));
        rows.push_str(&format!(
            "<tr id=\"demonstration-{id}\"><td>{id}</td><td>{name}</td><td>{task}</td><td>{source}</td>\
             <td>{episodes}</td><td>{steps}</td><td>{distance}</td><td>{radius}</td><td>{in_view}</td>\
             <td><a href=\"/demonstrations/{id}/replay\">replay</a></td>\
             <td class=\"downloads\">{downloads}</td></tr>",
            downloads = ["json", "csv", "npz", "imitation", "minari"]
                .iter()
                .map(|format| {
                    format!(
                        "<a href=\"/api/v1/demonstrations/{id}/episodes?format={format}\" \
                         download>{format}</a>",
                        id = escape(set["id"].as_str().unwrap_or(""))
                    )
                })
                .collect::<Vec<_>>()
                .join(" · "),
            id = escape(set["id"].as_str().unwrap_or("")),
            name = escape(set["name"].as_str().unwrap_or("")),
            task = escape(set["task"].as_str().unwrap_or("")),
            source = escape(set["source"].as_str().unwrap_or("")),
            episodes = set["episodes"],
            steps = set["steps"],
            distance = summary_cell(&statistics["distance_error"], "px"),
            radius = summary_cell(&statistics["radius_error"], "px²"),
        ));
    }
    if rows.is_empty() {
        rows.push_str("<tr class=\"empty\"><td colspan=\"11\">No demonstration sets yet: upload one below.</td></tr>");
    }
    let tasks: String =
        Task::ALL.iter().map(|t| format!("<option value=\"{0}\">{0}</option>", t.name())).collect();
    let body = format!(
        "<h1>Demonstrations</h1>\
         <table id=\"demonstrations\"><thead><tr><th>id</th><th>name</th><th>task</th><th>source</th>\
         <th>episodes</th><th>steps</th><th>distance error</th><th>radius error</th><th>all in view</th><th></th><th>download</th></tr>\
         </thead><tbody>{rows}</tbody></table>\
         <h2>Upload</h2><p>JSON files carry their task; CSV and NPZ need it chosen here. Validation \
         errors name the episode and step at fault; nothing is stored then.</p>\
         <div id=\"upload-errors\" role=\"alert\" tabindex=\"-1\" hidden></div><p id=\"upload-done\" role=\"status\"></p>\
         <form id=\"upload\" class=\"launch\"><fieldset>\
         <label>File <input type=\"file\" name=\"file\" accept=\".json,.csv,.npz\"></label>\
         <label>Task <select name=\"task\"><option value=\"\">from the file (JSON)</option>{tasks}</select></label>\
         <label>Name <input name=\"name\" placeholder=\"the file's name\"></label>\
         <label>API token <input type=\"password\" name=\"token\" autocomplete=\"off\" placeholder=\"if ABS_API_TOKEN is set\"></label>\
         <button type=\"submit\">Upload</button></fieldset>\
         <div id=\"drop\">…or drop a .json, .csv or .npz file here</div></form>"
    );
    Ok(shell("Demonstrations", "demonstrations.js", &body))
}

/// `GET /demonstrations/{id}/replay`: an episode in the camera view.
pub async fn replay(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, Problem> {
    let key = parse_id(&id).ok_or_else(|| Problem::not_found_page(&id))?;
    let set =
        state.engine.demonstration_view(key).await.map_err(|_| Problem::not_found_page(&id))?;
    let name = set["name"].as_str().unwrap_or("");
    let body = format!(
        "<div id=\"replay\" data-id=\"{key}\"><h1>{name}</h1><p>{task}, {episodes} episodes. The \
         green circle is where the UGVs should be (image centre, ra_i); the orange one is where they \
         are (their centre, ra_a).</p><p><label>Episode <select id=\"episode\"></select></label> \
         <span id=\"frame\" role=\"status\"></span></p>\
         <canvas id=\"camera\" width=\"640\" height=\"360\"></canvas></div>",
        name = escape(name),
        task = escape(set["task"].as_str().unwrap_or("")),
        episodes = set["episodes"],
    );
    Ok(shell(&format!("Replay of {name}"), "replay.js", &body))
}

/// `GET /workers`: connected workers, their current job, last heartbeat and throughput.
pub async fn workers(State(state): State<AppState>) -> Result<Response, Problem> {
    let workers = state.engine.workers_view().await?;
    let now = now_ms();
    let mut rows = String::new();
    for w in workers["items"].as_array().into_iter().flatten() {
        let done = w["jobs_done"].as_i64().unwrap_or(0);
        let busy = w["busy_seconds"].as_f64().unwrap_or(0.0);
        let per_job =
            if done > 0 { format!("{:.2} s", busy / done as f64) } else { "–".to_owned() };
        // A quarantined worker gets no job until its quarantine ends (its attempts failed or
        // its results were refused too often in a row).
        let standing = match w["quarantined_until"].as_i64() {
            Some(until) => format!(
                "<span class=\"status failed\">quarantined</span> for {:.0} s more",
                ((until - now) as f64 / 1000.0).max(0.0)
            ),
            None => match w["strikes"].as_i64().unwrap_or(0) {
                0 => "ok".to_owned(),
                strikes => format!("{strikes} failed in a row"),
            },
        };
        rows.push_str(&format!(
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.1} s ago</td><td>{done}</td><td>{per_job}</td><td>{standing}</td></tr>",
            escape(w["id"].as_str().unwrap_or("")),
            escape(w["host"].as_str().unwrap_or("")),
            escape(w["version"].as_str().unwrap_or("")),
            escape(w["current_job"].as_str().unwrap_or("idle")),
            (now - w["last_heartbeat"].as_i64().unwrap_or(now)) as f64 / 1000.0,
        ));
    }
    if rows.is_empty() {
        rows.push_str(
            "<tr><td colspan=\"8\">No workers heard from in the last two minutes.</td></tr>",
        );
    }
    let body = format!(
        "<h1>Workers</h1><table id=\"worker-list\"><thead><tr><th>id</th><th>host</th><th>version</th>\
         <th>current job</th><th>last heard</th><th>jobs done</th><th>time per job</th>\
         <th>standing</th></tr></thead><tbody>{rows}</tbody></table>"
    );
    Ok(shell("Workers", "", &body))
}

/// `GET /teleop`: fly the UAV from the camera view and record demonstrations.
pub async fn teleop() -> Response {
    let tasks: String =
        Task::ALL.iter().map(|t| format!("<option value=\"{0}\">{0}</option>", t.name())).collect();
    let body = format!(
        "<h1>Fly the UAV</h1>\
         <p>You see only what the UAV's down-facing camera sees: keep the UGVs' circle (orange) on \
         the ideal one (green) — centred, and the same size.</p>\
         <p><label>Task <select id=\"task\">{tasks}</select></label> \
         <button id=\"start\">Start an episode</button> \
         <button id=\"record\" disabled>Record</button> \
         <label>Set name <input id=\"name\" value=\"teleop\"></label> <button id=\"save\" disabled>Save the recorded episodes</button> \
         <label>API token <input type=\"password\" id=\"token\" autocomplete=\"off\" placeholder=\"if ABS_API_TOKEN is set\"></label></p>\
         <p id=\"status\" role=\"status\">Choose a task and start.</p>\
         <canvas id=\"camera\" width=\"640\" height=\"360\" tabindex=\"0\" aria-label=\"camera view; use the keys below\"></canvas>\
         <p id=\"readout\"></p>\
         <h2>Keys</h2><table><tbody>\
         <tr><td>↑ ↓ ← →</td><td>forward, backward, left, right (fixed-altitude, combined); otherwise forward</td></tr>\
         <tr><td>Shift</td><td>the fast version of the lateral move</td></tr>\
         <tr><td>W / S</td><td>climb / descend while held (climb, descend, combined); altitude holds otherwise</td></tr>\
         <tr><td>R</td><td>start or stop recording</td></tr></tbody></table>\
         <p>The simulator steps every 0.5 s, as in the paper; the key held at each step is the \
         recorded action. Episodes end at the task's horizon.</p>"
    );
    shell("Fly the UAV", "teleop.js", &body)
}

fn role_label(role: &str) -> String {
    match role {
        "abs-mean" => "ABS (mean)".into(),
        "abs-block" => "ABS (block)".into(),
        "irl" => "IRL".into(),
        "bc" => "BC".into(),
        other => other.into(),
    }
}

/// `GET /comparisons/{id}/charts/{name}.svg`: error bars of both errors per task and agent, and
/// the combined task's first test case flown by every agent, side by side (the paper's Fig. 5).
pub async fn comparison_chart(
    State(state): State<AppState>,
    Path((id, name)): Path<(String, String)>,
) -> Result<Response, Problem> {
    let key = parse_id(&id).ok_or_else(|| Problem::not_found_page(&id))?;
    let results = state.engine.comparison_results(key).await?;
    let svg = match name.as_str() {
        "distance.svg" | "radius.svg" => {
            let radius = name == "radius.svg";
            let tasks: Vec<Task> = Task::ALL
                .into_iter()
                .filter(|t| results.keys().any(|(task, _)| task == t))
                .collect();
            let mut roles: Vec<String> = Vec::new();
            for (_, role) in results.keys() {
                if !roles.contains(role) {
                    roles.push(role.clone());
                }
            }
            let series: Vec<(String, Vec<(f64, f64)>)> = roles
                .iter()
                .map(|role| {
                    let values = tasks
                        .iter()
                        .map(|task| match results.get(&(*task, role.clone())) {
                            Some(cases) => {
                                let summary = abs_core::evaluation::summarise(
                                    cases,
                                    abs_core::evaluation::ErrorSteps::InView,
                                );
                                let value = if radius {
                                    summary.radius_error
                                } else {
                                    summary.distance_error
                                };
                                value.map_or((f64::NAN, 0.0), |v| (v.mean, v.std))
                            }
                            None => (f64::NAN, 0.0),
                        })
                        .collect();
                    (role_label(role), values)
                })
                .collect();
            let categories: Vec<String> = tasks.iter().map(|t| t.name().to_owned()).collect();
            let (title, unit) =
                if radius { ("Radius error", "px²") } else { ("Distance error", "px") };
            svg::error_bars(
                &format!("{title}, μ ± σ over the test cases' in-view steps"),
                unit,
                &categories,
                &series,
            )
        }
        "trajectories.svg" => {
            let panels: Vec<svg::CirclePanel> = results
                .iter()
                .filter(|((task, _), _)| *task == Task::Combined)
                .filter_map(|((_, role), cases)| {
                    cases.first().map(|case| svg::CirclePanel {
                        name: role_label(role),
                        circles: case
                            .trajectory
                            .iter()
                            .map(|p| (p.ugv_x, p.ugv_y, p.ra_a, p.ra_i))
                            .collect(),
                    })
                })
                .collect();
            let world = abs_core::sim::WorldConfig::default();
            svg::circles(
                "Combined task, first test case",
                (world.camera.width, world.camera.height),
                &panels,
                10,
            )
        }
        other => return Err(Problem::not_found_page(other)),
    };
    Ok(([(header::CONTENT_TYPE, "image/svg+xml"), (header::CACHE_CONTROL, "no-cache")], svg)
        .into_response())
}
