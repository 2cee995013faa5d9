//! The study pages: a sweep's grouped table (sortable, each seed's values a click away), its
//! charts drawn on the server (t per iteration per grid point: mean, ±sd band and each seed's
//! line; small multiples of the axes against a chosen figure), the sweep launch form, and the
//! comparison of two runs (the config diff, curves overlaid, evaluations side by side).

use std::collections::BTreeMap;

use axum::extract::{Path, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use serde_json::Value;

use super::{escape, shell};
use crate::coordinator::store::parse_id;
use crate::formats::svg;
use crate::http::AppState;
use crate::http::problem::{ApiQuery, Problem};

/// The figures a sweep's table and small multiples may show: key, label.
pub const FIGURES: &[(&str, &str)] = &[
    ("distance_ratio", "distance error / demonstrator's"),
    ("radius_ratio", "radius error / demonstrator's"),
    ("distance", "distance error, px"),
    ("radius", "radius error, px²"),
    ("in_view", "in-view rate"),
    ("p90", "p90 of the per-case distance errors, px"),
];

fn number(value: &Value, digits: usize) -> String {
    value.as_f64().map_or_else(|| "–".to_owned(), |v| format!("{v:.digits$}"))
}

/// `mean ± sd [min–max]` of an over-seeds object, with its sort key.
fn spread_cell(value: &Value, digits: usize) -> (String, String) {
    let Some(mean) = value["mean"].as_f64() else {
        return ("–".to_owned(), String::new());
    };
    let sd = value["sd"].as_f64().map_or_else(String::new, |sd| format!(" ± {sd:.digits$}"));
    let range = match (value["min"].as_f64(), value["max"].as_f64()) {
        (Some(low), Some(high)) => format!(" <small>[{low:.digits$}–{high:.digits$}]</small>"),
        _ => String::new(),
    };
    (format!("{mean:.digits$}{sd}{range}"), format!("{mean}"))
}

/// A count, or "–" where there is none.
fn count(value: &Value) -> String {
    value.as_u64().map_or("–".to_owned(), |n| n.to_string())
}

fn plain(value: &Value) -> String {
    escape(&value.as_str().map_or_else(|| value.to_string(), str::to_owned))
}

#[derive(Debug, serde::Deserialize)]
pub(crate) struct SweepQuery {
    figure: Option<String>,
    role: Option<String>,
}

fn figure_of(figure: Option<&str>) -> Result<&'static str, Problem> {
    let figure = figure.unwrap_or("distance_ratio");
    FIGURES.iter().find(|(key, _)| *key == figure).map(|(key, _)| *key).ok_or_else(|| {
        Problem::bad_request(format!(
            "figure: one of {}, got {figure:?}",
            FIGURES.iter().map(|(k, _)| *k).collect::<Vec<_>>().join(", ")
        ))
    })
}

/// `GET /sweeps/{id}`.
pub async fn sweep(
    State(state): State<AppState>,
    Path(id): Path<String>,
    ApiQuery(query): ApiQuery<SweepQuery>,
) -> Result<Response, Problem> {
    let key = parse_id(&id).ok_or_else(|| Problem::not_found_page(&id))?;
    let figure = figure_of(query.figure.as_deref())?;
    let view = state.engine.sweep_view(key).await?;
    let axes: Vec<String> = view["axes"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|a| a["path"].as_str().map(str::to_owned))
        .collect();
    let rows: Vec<&Value> = view["rows"].as_array().into_iter().flatten().collect();
    let roles: Vec<String> = {
        let mut roles: Vec<String> = rows
            .iter()
            .filter_map(|r| r["role"].as_str())
            .filter(|r| *r != "demonstrator")
            .map(str::to_owned)
            .collect();
        roles.sort();
        roles.dedup();
        roles
    };
    let role = match &query.role {
        Some(role) if roles.contains(role) => role.clone(),
        Some(role) => {
            return Err(Problem::bad_request(format!("role: not in this sweep: {role:?}")));
        }
        None => roles.first().cloned().unwrap_or_default(),
    };
    let mut head = String::from("<th data-sort=\"number\">point</th>");
    for axis in &axes {
        head.push_str(&format!("<th data-sort=\"text\">{}</th>", escape(axis)));
    }
    head.push_str(
        "<th data-sort=\"text\">task</th><th data-sort=\"text\">role</th>\
         <th data-sort=\"number\" title=\"seeds with a figure / runs\">seeds</th>\
         <th data-sort=\"number\">distance ratio</th><th data-sort=\"number\">radius ratio</th>\
         <th data-sort=\"number\">in view</th><th data-sort=\"number\">p90 distance</th>\
         <th data-sort=\"number\">worst distance</th><th data-sort=\"number\">p vs best</th>\
         <th data-sort=\"number\" title=\"mean over the runs of the share of iterations whose policy kept the UGVs in view (the lowest run's)\">iterations in view</th>\
         <th data-sort=\"number\" title=\"iterations that lost the UGVs after one that kept them, over all runs\">collapses</th>\
         <th>each seed</th>",
    );
    let mut body_rows = String::new();
    for row in &rows {
        let mut cells = format!(
            "<td data-value=\"{p}\"><a href=\"/comparisons/{c}\">{p}</a></td>",
            p = row["point"],
            c = plain(&row["comparison"])
        );
        for axis in &axes {
            let value = plain(&row["values"][axis.as_str()]);
            cells.push_str(&format!("<td data-value=\"{value}\">{value}</td>"));
        }
        let (distance, distance_key) = spread_cell(&row["distance_ratio"], 2);
        let (radius, radius_key) = spread_cell(&row["radius_ratio"], 2);
        let (in_view, in_view_key) = spread_cell(&row["in_view"], 3);
        let (p90, p90_key) = spread_cell(&row["p90"], 1);
        let mark = match (row["best"].as_bool(), row["differs_from_best"].as_bool()) {
            (Some(true), _) => " <strong class=\"best\">best</strong>".to_owned(),
            (_, Some(true)) => " <span class=\"differs\">*</span>".to_owned(),
            _ => String::new(),
        };
        let mut seeds = String::new();
        for seed in row["seeds"].as_array().into_iter().flatten() {
            let link = match seed["experiment"].as_str() {
                Some(e) => format!("<a href=\"/experiments/{0}\">{0}</a>", escape(e)),
                None => "demonstrator".to_owned(),
            };
            let convergence = &seed["convergence"];
            let iterations_in_view =
                match (convergence["in_view"].as_u64(), convergence["iterations"].as_u64()) {
                    (Some(kept), Some(all)) if all > 0 => format!("{kept} / {all}"),
                    _ => "–".to_owned(),
                };
            seeds.push_str(&format!(
                "<tr><td>{}</td><td>{link}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td>\
                 <td>{iterations_in_view}</td><td>{}</td></tr>",
                plain(&seed["seed"]),
                number(&seed["distance_ratio"], 3),
                number(&seed["radius_ratio"], 3),
                number(&seed["in_view"], 3),
                number(&seed["p90"], 1),
                number(&seed["worst"], 1),
                count(&convergence["collapses"]),
            ));
        }
        let convergence = &row["convergence"];
        let share = convergence["in_view_share"].as_f64();
        let (share_text, share_key) = match share {
            Some(mean) => (
                format!(
                    "{:.0}% ({:.0}%)",
                    mean * 100.0,
                    convergence["in_view_share_lowest"].as_f64().unwrap_or(mean) * 100.0
                ),
                mean.to_string(),
            ),
            None => ("–".to_owned(), String::new()),
        };
        let collapses = count(&convergence["collapses"]);
        let task = plain(&row["task"]);
        let role_text = plain(&row["role"]);
        body_rows.push_str(&format!(
            "<tr class=\"group\">{cells}<td data-value=\"{task}\">{task}</td><td data-value=\"{role_text}\">{role_text}</td>\
             <td data-value=\"{n}\">{n} / {runs}</td>\
             <td data-value=\"{distance_key}\">{distance}</td><td data-value=\"{radius_key}\">{radius}</td>\
             <td data-value=\"{in_view_key}\">{in_view}</td><td data-value=\"{p90_key}\">{p90}</td>\
             <td data-value=\"{worst}\">{worst}</td><td data-value=\"{p}\">{p_text}{mark}</td>\
             <td data-value=\"{share_key}\">{share_text}</td><td data-value=\"{collapses}\">{collapses}</td>\
             <td><details><summary>{count} seed(s)</summary><table class=\"seeds\"><thead><tr><th>seed</th>\
             <th>run</th><th>distance ratio</th><th>radius ratio</th><th>in view</th><th>p90</th>\
             <th>worst</th><th>iterations in view</th><th>collapses</th></tr></thead><tbody>{seeds}</tbody></table></details></td></tr>",
            n = row["distance"]["n"].as_i64().unwrap_or(0),
            runs = row["runs"],
            worst = number(&row["worst"]["max"], 1),
            p = row["p_vs_best"].as_f64().map_or(String::new(), |p| p.to_string()),
            p_text = number(&row["p_vs_best"], 3),
            count = row["seeds"].as_array().map_or(0, Vec::len),
        ));
    }
    if body_rows.is_empty() {
        body_rows.push_str(
            "<tr class=\"empty\"><td colspan=\"20\">No figures yet: they appear as each run's \
             final evaluation ends.</td></tr>",
        );
    }
    let counts: Vec<String> = view["counts"]
        .as_object()
        .into_iter()
        .flatten()
        .map(|(status, n)| format!("{n} {}", escape(status)))
        .collect();
    let figure_options: String = FIGURES
        .iter()
        .map(|(k, label)| {
            let chosen = if *k == figure { " selected" } else { "" };
            format!("<option value=\"{k}\"{chosen}>{}</option>", escape(label))
        })
        .collect();
    let role_options: String = roles
        .iter()
        .map(|r| {
            let chosen = if *r == role { " selected" } else { "" };
            format!("<option value=\"{0}\"{chosen}>{0}</option>", escape(r))
        })
        .collect();
    let mut runs = String::new();
    for e in view["experiments"].as_array().into_iter().flatten() {
        runs.push_str(&format!(
            "<option value=\"{id}\">{id}: point {p}, {role}, seed {seed} ({status})</option>",
            id = plain(&e["id"]),
            p = e["point"],
            role = plain(&e["role"]),
            seed = plain(&e["seed"]),
            status = plain(&e["status"]),
        ));
    }
    let query = format!("role={}&amp;figure={figure}", escape(&role));
    let tags: Vec<String> = view["tags"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(Value::as_str)
        .map(|t| format!("<a class=\"tag\" href=\"/?tag={0}\">{0}</a>", escape(t)))
        .collect();
    let body = format!(
        "<div id=\"sweep\" data-id=\"{key}\"><h1>{name}</h1>\
         <p>Status: <strong id=\"sweep-status\">{status}</strong> · {counts} · {points} grid point(s) × \
         {seeds} seed(s) · {tags}</p><p class=\"note\">{note}</p>\
         <p><label>API token <input type=\"password\" id=\"token\" autocomplete=\"off\" placeholder=\"if ABS_API_TOKEN is set\"></label> \
         <button id=\"cancel\">Cancel</button> <button id=\"rerun\">Re-run failed and cancelled</button> \
         <button id=\"delete\">Delete</button> <span id=\"reason\"></span></p>\
         <p>Export the grouped table: <a href=\"/api/v1/sweeps/{key}/export?format=csv\">CSV</a> · \
         <a href=\"/api/v1/sweeps/{key}/export?format=arrow\">Arrow</a> · <a href=\"/api/v1/sweeps/{key}\">JSON</a></p>\
         <p>Each figure: mean ± sd [min–max] over the seeds whose run has it; <em>seeds</em> says how \
         many that is. Ratios are to the demonstrator flying the point's cases. <em>p vs best</em>: \
         Welch's t-test over the per-seed distance ratios against the role's best point; \
         <span class=\"differs\">*</span> p &lt; {alpha}. Click a column to sort.</p>\
         <table id=\"grouped\" class=\"sortable\"><thead><tr>{head}</tr></thead><tbody>{body_rows}</tbody></table>\
         <form id=\"view\" method=\"get\"><label>Role <select name=\"role\">{role_options}</select></label> \
         <label>Figure <select name=\"figure\">{figure_options}</select></label> <button type=\"submit\">Show</button></form>\
         <div class=\"charts\"><img class=\"chart\" id=\"chart-t\" alt=\"t per iteration per grid point\" \
         src=\"/sweeps/{key}/charts/t.svg?{query}\">\
         <img class=\"chart\" id=\"chart-axes\" alt=\"the axes against the chosen figure\" \
         src=\"/sweeps/{key}/charts/axes.svg?{query}\">{budget}</div>\
         <h2>Compare two runs</h2><form id=\"compare\" action=\"/compare\" method=\"get\">\
         <label>A <select name=\"a\">{runs}</select></label> <label>B <select name=\"b\">{runs}</select></label> \
         <button type=\"submit\">Compare</button></form></div>",
        name = escape(view["name"].as_str().unwrap_or("")),
        status = escape(view["status"].as_str().unwrap_or("")),
        counts = counts.join(", "),
        points = view["points"],
        seeds = view["seeds"].as_array().map_or(0, Vec::len),
        tags = tags.join(" "),
        note = escape(view["note"].as_str().unwrap_or("")),
        alpha = view["significance"]["alpha"],
        budget = if budget_axis(&view).is_some() {
            format!(
                "<img class=\"chart\" id=\"chart-budget\" alt=\"the chosen figure against the \
                 demonstration budget, per role\" src=\"/sweeps/{key}/charts/budget.svg?figure={figure}\">"
            )
        } else {
            String::new()
        },
    );
    Ok(shell(&format!("Sweep {key}"), "sweep.js", &body))
}

/// `GET /sweeps/{id}/charts/{t.svg|axes.svg|budget.svg}?role=&figure=`.
pub async fn sweep_chart(
    State(state): State<AppState>,
    Path((id, name)): Path<(String, String)>,
    ApiQuery(query): ApiQuery<SweepQuery>,
) -> Result<Response, Problem> {
    let key = parse_id(&id).ok_or_else(|| Problem::not_found_page(&id))?;
    let figure = figure_of(query.figure.as_deref())?;
    let svg = match name.as_str() {
        "t.svg" => {
            let series = state.engine.sweep_margins(key).await?;
            let role = query
                .role
                .clone()
                .or_else(|| series.keys().map(|(_, r)| r.clone()).next())
                .unwrap_or_default();
            let mut bands = Vec::new();
            for ((point, series_role), runs) in &series {
                if *series_role != role {
                    continue;
                }
                // Mean and sd over the runs that reached each iteration (t of π⁽⁰⁾ is
                // infinite: not drawn).
                let mut by_index: BTreeMap<i64, Vec<f64>> = BTreeMap::new();
                for (_, points) in runs {
                    for (index, t) in points {
                        if t.is_finite() {
                            by_index.entry(*index).or_default().push(*t);
                        }
                    }
                }
                let mut mean = Vec::new();
                let mut band = Vec::new();
                for (index, values) in by_index {
                    let n = values.len() as f64;
                    let m = values.iter().sum::<f64>() / n;
                    let sd = if values.len() > 1 {
                        (values.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
                    } else {
                        0.0
                    };
                    mean.push((index as f64, m));
                    band.push((index as f64, m - sd, m + sd));
                }
                let members = runs
                    .iter()
                    .map(|(_, points)| {
                        points
                            .iter()
                            .filter(|(_, t)| t.is_finite())
                            .map(|(i, t)| (*i as f64, *t))
                            .collect()
                    })
                    .collect();
                bands.push(svg::Band {
                    name: format!("point {point} ({} seeds)", runs.len()),
                    mean,
                    band,
                    members,
                });
            }
            svg::band_chart(&format!("t per IRL iteration: {role}"), "iteration", "t", &bands)
        }
        "axes.svg" => {
            let view = state.engine.sweep_view(key).await?;
            let label = FIGURES.iter().find(|(k, _)| *k == figure).map_or("", |(_, l)| *l);
            let rows: Vec<&Value> = view["rows"].as_array().into_iter().flatten().collect();
            let mut panels = Vec::new();
            for axis in view["axes"].as_array().into_iter().flatten() {
                let path = axis["path"].as_str().unwrap_or("");
                let values: Vec<&Value> = axis["values"].as_array().into_iter().flatten().collect();
                let mut series: BTreeMap<String, Vec<(usize, f64, f64)>> = BTreeMap::new();
                for row in &rows {
                    let role = row["role"].as_str().unwrap_or("");
                    if role == "demonstrator" || row["task"] != "combined" && query.role.is_none() {
                        continue;
                    }
                    if let Some(wanted) = &query.role
                        && wanted != role
                    {
                        continue;
                    }
                    let Some(index) = values.iter().position(|v| **v == row["values"][path]) else {
                        continue;
                    };
                    let mean = row[figure]["mean"].as_f64().unwrap_or(f64::NAN);
                    let sd = row[figure]["sd"].as_f64().unwrap_or(0.0);
                    series.entry(role.to_owned()).or_default().push((index, mean, sd));
                }
                panels.push(svg::Panel {
                    axis: path.to_owned(),
                    values: values
                        .iter()
                        .map(|v| v.as_str().map_or_else(|| v.to_string(), str::to_owned))
                        .collect(),
                    series: series.into_iter().collect(),
                });
            }
            svg::small_multiples(&format!("Each axis against the {label}"), label, &panels)
        }
        "budget.svg" => {
            let view = state.engine.sweep_view(key).await?;
            let label = FIGURES.iter().find(|(k, _)| *k == figure).map_or("", |(_, l)| *l);
            let Some(path) = budget_axis(&view) else {
                return Err(Problem::not_found_page(
                    "budget.svg (this sweep has no demonstration_episodes axis)",
                ));
            };
            let pooled = view["axes"].as_array().is_some_and(|axes| axes.len() > 1);
            let bands = budget_bands(&view, &path, figure, query.role.as_deref());
            let title = format!(
                "{label} against the episodes of each set: median, min–max over seeds{}",
                if pooled { " (pooled over the other axes)" } else { "" }
            );
            svg::band_chart(&title, "episodes of each set", label, &bands)
        }
        other => return Err(Problem::not_found_page(other)),
    };
    Ok(([(header::CONTENT_TYPE, "image/svg+xml"), (header::CACHE_CONTROL, "no-cache")], svg)
        .into_response())
}

/// The sweep's `demonstration_episodes` axis, as its path is written, when it has one.
fn budget_axis(view: &Value) -> Option<String> {
    view["axes"].as_array()?.iter().find_map(|axis| {
        let path = axis["path"].as_str()?;
        matches!(path, "demonstration_episodes" | "config.demonstration_episodes")
            .then(|| path.to_owned())
    })
}

/// One band per role (the combined task's, or `role`'s on any task): at each budget, the
/// median of every seed's `figure` at the points with that budget, the band from their
/// smallest to their largest, and each seed's own line. Budgets given per task (an object)
/// are not drawn.
fn budget_bands(view: &Value, path: &str, figure: &str, role: Option<&str>) -> Vec<svg::Band> {
    // role -> budget (in whole episodes) -> seed -> values
    let mut by_role: BTreeMap<String, BTreeMap<u64, BTreeMap<String, Vec<f64>>>> = BTreeMap::new();
    for row in view["rows"].as_array().into_iter().flatten() {
        let row_role = row["role"].as_str().unwrap_or("");
        let wanted = match role {
            Some(wanted) => wanted == row_role,
            None => row_role != "demonstrator" && row["task"] == "combined",
        };
        let Some(budget) = row["values"][path].as_u64() else { continue };
        if !wanted {
            continue;
        }
        for seed in row["seeds"].as_array().into_iter().flatten() {
            if let Some(value) = seed[figure].as_f64().filter(|v| v.is_finite()) {
                by_role
                    .entry(row_role.to_owned())
                    .or_default()
                    .entry(budget)
                    .or_default()
                    .entry(seed["seed"].to_string())
                    .or_default()
                    .push(value);
            }
        }
    }
    by_role
        .into_iter()
        .map(|(role, budgets)| {
            let mut median = Vec::new();
            let mut band = Vec::new();
            let mut members: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
            for (budget, seeds) in budgets {
                let x = budget as f64;
                let mut values: Vec<f64> = seeds.values().flatten().copied().collect();
                values.sort_by(f64::total_cmp);
                let Some((&low, &high)) = values.first().zip(values.last()) else { continue };
                let middle = values.len() / 2;
                let m = if values.len() % 2 == 1 {
                    values[middle]
                } else {
                    (values[middle - 1] + values[middle]) / 2.0
                };
                median.push((x, m));
                band.push((x, low, high));
                for (seed, values) in seeds {
                    let mean = values.iter().sum::<f64>() / values.len() as f64;
                    members.entry(seed).or_default().push((x, mean));
                }
            }
            let seeds = members.len();
            svg::Band {
                name: format!("{role} ({seeds} seeds)"),
                mean: median,
                band,
                members: members.into_values().collect(),
            }
        })
        .collect()
}

#[derive(Debug, serde::Deserialize)]
pub(crate) struct CompareQuery {
    a: String,
    b: String,
}

/// `GET /compare?a=&b=`: two runs side by side.
pub async fn compare(
    State(state): State<AppState>,
    ApiQuery(query): ApiQuery<CompareQuery>,
) -> Result<Response, Problem> {
    let a = parse_id(&query.a).ok_or_else(|| Problem::not_found_page(&query.a))?;
    let b = parse_id(&query.b).ok_or_else(|| Problem::not_found_page(&query.b))?;
    let view = state.engine.compare_view(a, b).await?;
    let mut diff = String::new();
    for entry in view["diff"].as_array().into_iter().flatten() {
        diff.push_str(&format!(
            "<tr><td>{}</td><td>{}</td><td>{}</td></tr>",
            plain(&entry["path"]),
            escape(&entry["a"].to_string()),
            escape(&entry["b"].to_string()),
        ));
    }
    if diff.is_empty() {
        diff.push_str("<tr><td colspan=\"3\">The two resolved configs are the same.</td></tr>");
    }
    let side = |v: &Value| {
        let s = &v["evaluation"];
        let cell = |key: &str, digits: usize| number(&s[key]["mean"], digits);
        format!(
            "<td><a href=\"/experiments/{id}\">{id}</a> {name}</td><td>{status}</td><td>{selected}</td>\
             <td>{distance}</td><td>{radius}</td><td>{in_view}</td><td>{lost}</td>",
            id = plain(&v["id"]),
            name = escape(v["name"].as_str().unwrap_or("")),
            status = plain(&v["status"]),
            selected = plain(&v["selected"]),
            distance = cell("distance_error", 2),
            radius = cell("radius_error", 1),
            in_view = number(&s["in_view_rate"], 3),
            lost = plain(&s["lost_steps"]),
        )
    };
    let body = format!(
        "<div id=\"compare-runs\"><h1>Experiment {a} against {b}</h1>\
         <h2>Config: what differs</h2><table id=\"diff\"><thead><tr><th>path</th><th>A ({a})</th>\
         <th>B ({b})</th></tr></thead><tbody>{diff}</tbody></table>\
         <h2>Final evaluations</h2><table id=\"evaluations\"><thead><tr><th>run</th><th>status</th>\
         <th>selected iteration</th><th>distance error, px</th><th>radius error, px²</th><th>in view</th>\
         <th>lost steps</th></tr></thead><tbody><tr>{side_a}</tr><tr>{side_b}</tr></tbody></table>\
         <div class=\"charts\"><img class=\"chart\" id=\"chart-compare-t\" alt=\"t of both runs\" \
         src=\"/compare/charts/t.svg?a={a}&amp;b={b}\">\
         <img class=\"chart\" id=\"chart-compare-returns\" alt=\"mean DQN return of both runs\" \
         src=\"/compare/charts/returns.svg?a={a}&amp;b={b}\"></div></div>",
        side_a = side(&view["a"]),
        side_b = side(&view["b"]),
    );
    Ok(shell(&format!("Experiment {a} against {b}"), "", &body))
}

/// `GET /compare/charts/{t.svg|returns.svg}?a=&b=`: both runs' curves overlaid.
pub async fn compare_chart(
    State(state): State<AppState>,
    Path(name): Path<String>,
    ApiQuery(query): ApiQuery<CompareQuery>,
) -> Result<Response, Problem> {
    let a = parse_id(&query.a).ok_or_else(|| Problem::not_found_page(&query.a))?;
    let b = parse_id(&query.b).ok_or_else(|| Problem::not_found_page(&query.b))?;
    let view = state.engine.compare_view(a, b).await?;
    let (field, title, label) = match name.as_str() {
        "t.svg" => ("t", "t per IRL iteration", "t"),
        "returns.svg" => ("mean_return", "Mean DQN return per iteration", "return (w · φ)"),
        other => return Err(Problem::not_found_page(other)),
    };
    let series: Vec<(String, Vec<(f64, f64)>)> = [("A", &view["a"]), ("B", &view["b"])]
        .iter()
        .map(|(side, v)| {
            let points = v["iterations"]
                .as_array()
                .into_iter()
                .flatten()
                .filter_map(|it| Some((it["index"].as_f64()?, it[field].as_f64()?)))
                .filter(|(_, y)| y.is_finite())
                .collect();
            (format!("{side}: experiment {}", plain(&v["id"])), points)
        })
        .collect();
    let svg = svg::line_chart(title, "iteration", label, &series);
    Ok(([(header::CONTENT_TYPE, "image/svg+xml"), (header::CACHE_CONTROL, "no-cache")], svg)
        .into_response())
}

/// `GET /sweeps/new`: the sweep launch form, its spec prefilled with the newest set of each
/// task.
pub async fn new_sweep(State(state): State<AppState>) -> Result<Response, Problem> {
    let (sets, _) = state.engine.demonstrations_view(0, 500).await?;
    let newest = |task: &str| -> Vec<Value> {
        sets.iter().rfind(|d| d["task"] == task).map(|d| vec![d["id"].clone()]).unwrap_or_default()
    };
    let example = serde_json::json!({
        "name": "episodes-and-bins",
        "comparison": {
            "demonstrations": {
                "combined": newest("combined"), "fixed-altitude": newest("fixed-altitude"),
                "climb": newest("climb"), "descend": newest("descend"),
            },
            "fusions": ["block"],
            "config": {"irl_iterations": 10},
            "evaluation": {"cases": 5},
        },
        "grid": {"dqn_episodes": [50, 100], "features.distance_bins": [5, 9]},
        "seeds": [1, 2, 3],
    });
    let spec = serde_json::to_string_pretty(&example).map_err(Problem::internal)?;
    let body = format!(
        "<h1>Launch a sweep</h1>\
         <p>A base comparison (as <code>POST /api/v1/comparisons</code> takes it, without seeds), a \
         grid over its settings by dotted path (under <code>config</code> unless the path starts \
         with <code>config</code>, <code>primitive_config</code>, <code>fusions</code>, \
         <code>bc</code> or <code>primitive_irl</code>), and seeds. Every grid point is an ordinary \
         comparison over the seeds. Add <code>\"random\": {{\"count\": N, \"seed\": S}}</code> to \
         draw N points of the grid instead. At most {runs} runs (points × seeds).</p>\
         <div id=\"errors\" role=\"alert\" tabindex=\"-1\" hidden></div>\
         <form id=\"sweep-launch\"><label>Spec<br><textarea name=\"spec\" rows=\"24\" cols=\"80\">{spec}</textarea></label><br>\
         <label>API token <input type=\"password\" name=\"token\" autocomplete=\"off\" placeholder=\"if ABS_API_TOKEN is set\"></label> \
         <button type=\"submit\">Launch</button></form>",
        spec = escape(&spec),
        runs = crate::http::sweeps::MAX_SWEEP_RUNS,
    );
    Ok(shell("Launch a sweep", "sweep.js", &body))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    /// The budget figure's bands: every seed of every point with a budget pooled (over the
    /// other axes), the median and the least and largest, one line per seed, the demonstrator
    /// and budgets per task left out.
    #[test]
    fn budget_bands_pool_the_points_of_a_budget_and_take_the_median() {
        let row = |budget: Value, other: u64, role: &str, seeds: &[(u64, f64)]| {
            json!({"role": role, "task": "combined",
                   "values": {"demonstration_episodes": budget, "dqn_episodes": other},
                   "seeds": seeds.iter().map(|(s, v)| json!({"seed": s, "distance_ratio": v})).collect::<Vec<_>>()})
        };
        let view = json!({"axes": [{"path": "demonstration_episodes"}, {"path": "dqn_episodes"}],
        "rows": [
            row(json!(2), 10, "irl", &[(1, 1.0), (2, 3.0)]),
            row(json!(2), 20, "irl", &[(1, 2.0), (2, 5.0)]),
            row(json!(4), 10, "irl", &[(1, 0.5)]),
            row(json!(2), 10, "demonstrator", &[(1, 1.0)]),
            row(json!({"climb": 2}), 10, "abs-block", &[(1, 9.0)]),
        ]});
        assert_eq!(budget_axis(&view).as_deref(), Some("demonstration_episodes"));
        let bands = budget_bands(&view, "demonstration_episodes", "distance_ratio", None);
        assert_eq!(bands.len(), 1, "the demonstrator and a per-task budget are not drawn");
        let irl = &bands[0];
        assert_eq!(irl.name, "irl (2 seeds)");
        // Budget 2: 1, 2, 3, 5 pooled over dqn_episodes -> median 2.5, band 1-5.
        assert_eq!(irl.mean, vec![(2.0, 2.5), (4.0, 0.5)]);
        assert_eq!(irl.band, vec![(2.0, 1.0, 5.0), (4.0, 0.5, 0.5)]);
        assert_eq!(irl.members, vec![vec![(2.0, 1.5), (4.0, 0.5)], vec![(2.0, 4.0)]]);
        let demonstrator =
            budget_bands(&view, "demonstration_episodes", "distance_ratio", Some("demonstrator"));
        assert_eq!(demonstrator[0].mean, vec![(2.0, 1.0)]);
        assert_eq!(budget_axis(&json!({"axes": [{"path": "dqn_episodes"}]})), None);
    }
}
