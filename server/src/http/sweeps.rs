//! Studies over the API: sweeps (a base comparison or experiment, a grid over its settings by
//! dotted path, and seeds; or a random search over that grid), their grouped table and its export, cancel,
//! delete and re-run of a whole sweep, extending and resuming experiments, and the comparison
//! of any two runs. The expansion is checked whole (its size first, then every axis value
//! against the base, then every point) before the engine stores anything.

use abs_core::random::Rng;
use axum::Json;
use axum::body::Body;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use serde_json::{Map, Value, json};

use super::AppState;
use super::api::{
    ComparisonBody, ComparisonPlan, LaunchBody, attachment, charge_more, charge_runs, no_repeats,
    patch_labels, plan_comparison, plan_experiment_runs,
};
use super::problem::{
    ApiQuery, ApiResult, JSON_BODY_LIMIT, Page, Problem, Seed, bounded_name, heavy_turn, id_of,
    json_only, page, parse_json, read_body,
};
use crate::coordinator::{Labelled, Refusal, SweepPoint, check_tag};

/// Most runs (grid points × seeds) one sweep may launch.
pub const MAX_SWEEP_RUNS: usize = 256;
/// Most experiments one sweep may launch (runs × the comparison's roles).
pub const MAX_SWEEP_EXPERIMENTS: usize = 1024;
/// Most axes of a grid.
pub const MAX_AXES: usize = 8;
/// Most values on one axis.
pub const MAX_AXIS_VALUES: usize = 64;
/// Most seeds of a sweep (a comparison's limit).
pub const MAX_SWEEP_SEEDS: usize = 32;

/// What a sweep varies: a comparison (the paper's agents) or one experiment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Base {
    Comparison,
    Experiment,
}

impl Base {
    fn name(self) -> &'static str {
        match self {
            Base::Comparison => "comparison",
            Base::Experiment => "experiment",
        }
    }

    /// The fields a grid may set at the top level; any other path is under `config`.
    fn top_level(self) -> &'static [&'static str] {
        match self {
            Base::Comparison => &["config", "primitive_config", "fusions", "bc", "primitive_irl"],
            Base::Experiment => &["config", "method"],
        }
    }

    /// Fields no grid sets: the sweep gives them, or they fix what the points compare.
    fn not_gridded(self) -> &'static [&'static str] {
        match self {
            Base::Comparison => &["seeds", "demonstrations", "name", "evaluation"],
            Base::Experiment => &["seed", "demonstrations", "name", "evaluation", "task"],
        }
    }
}

/// The axes of a grid, in the order the request gives them.
#[derive(Debug, Clone, Default)]
pub struct Grid(pub Vec<(String, Vec<Value>)>);

impl<'de> Deserialize<'de> for Grid {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Grid, D::Error> {
        struct Visitor;
        impl<'de> serde::de::Visitor<'de> for Visitor {
            type Value = Grid;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("an object from dotted config paths to lists of values")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> Result<Grid, A::Error> {
                let mut axes: Vec<(String, Vec<Value>)> = Vec::new();
                while let Some((path, values)) = map.next_entry::<String, Vec<Value>>()? {
                    if axes.len() == MAX_AXES {
                        return Err(serde::de::Error::custom(format!("at most {MAX_AXES} axes")));
                    }
                    if axes.iter().any(|(p, _)| *p == path) {
                        return Err(serde::de::Error::custom(format!("{path:?} is given twice")));
                    }
                    axes.push((path, values));
                }
                Ok(Grid(axes))
            }
        }
        deserializer.deserialize_map(Visitor)
    }
}

/// Random search: `count` distinct points drawn from the grid with `seed`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RandomSearch {
    /// Points to draw.
    pub count: usize,
    /// The draw's seed (1).
    #[serde(default)]
    pub seed: Option<Seed>,
}

/// `POST /api/v1/sweeps`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepBody {
    name: Option<String>,
    /// The base comparison (as `POST /comparisons` takes it, without seeds).
    #[serde(default)]
    comparison: Option<Value>,
    /// Or the base experiment (as `POST /experiments` takes it, without its seed).
    #[serde(default)]
    experiment: Option<Value>,
    #[serde(default)]
    grid: Grid,
    seeds: Vec<Seed>,
    #[serde(default)]
    random: Option<RandomSearch>,
}

/// Check a grid path and say where it lands in a comparison request.
fn path_segments(path: &str, base: Base) -> Result<Vec<String>, String> {
    let segments: Vec<&str> = path.split('.').collect();
    if path.is_empty()
        || segments.len() > 8
        || segments.iter().any(|s| {
            s.is_empty()
                || !s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
                || s.len() > 64
        })
    {
        return Err(format!(
            "grid: {:?} is not a dotted path of field names (letters, digits and _; at most 8)",
            path.chars().take(80).collect::<String>()
        ));
    }
    let first = segments[0];
    if base.not_gridded().contains(&first) {
        return Err(format!(
            "grid.{path}: the sweep gives {first} for every point of its base {}; it is no axis",
            base.name()
        ));
    }
    let mut out: Vec<String> = segments.iter().map(|s| (*s).to_owned()).collect();
    if !base.top_level().contains(&first) {
        out.insert(0, "config".into());
    }
    if base == Base::Comparison && out.len() == 2 && out[0] == "config" && out[1] == "fusion" {
        return Err(format!(
            "grid.{path}: a comparison sets each ABS run's fusion from `fusions`; grid `fusions` \
             instead (e.g. [[\"mean\"], [\"block\"]])"
        ));
    }
    Ok(out)
}

/// `base` with `value` at `segments`, creating objects on the way.
fn set_path(
    base: &mut Value,
    segments: &[String],
    value: Value,
    path: &str,
    kind: Base,
) -> Result<(), String> {
    let mut at = base;
    for (depth, segment) in segments.iter().enumerate() {
        if at.is_null() {
            *at = Value::Object(Map::new());
        }
        let Value::Object(map) = at else {
            return Err(format!(
                "grid.{path}: {} is not an object in the base {}",
                segments[..depth].join("."),
                kind.name()
            ));
        };
        if depth + 1 == segments.len() {
            map.insert(segment.clone(), value);
            return Ok(());
        }
        at = map.entry(segment.clone()).or_insert(Value::Null);
    }
    Ok(())
}

/// The grid points to launch: every combination of the axes' values (the last axis varying
/// fastest), or `random.count` distinct ones drawn from them. Refused when the runs (points ×
/// seeds) would be more than [`MAX_SWEEP_RUNS`], before any point is built.
pub fn expand(
    grid: &Grid,
    seeds: usize,
    random: Option<&RandomSearch>,
) -> Result<Vec<Vec<usize>>, String> {
    for (path, values) in &grid.0 {
        if values.is_empty() || values.len() > MAX_AXIS_VALUES {
            return Err(format!(
                "grid.{path}: give 1 to {MAX_AXIS_VALUES} values, got {}",
                values.len()
            ));
        }
    }
    let sizes: Vec<usize> = grid.0.iter().map(|(_, v)| v.len()).collect();
    let product = sizes.iter().try_fold(1usize, |a, b| a.checked_mul(*b)).unwrap_or(usize::MAX);
    let points = match random {
        Some(random) if random.count == 0 => {
            return Err("random.count: draw at least one point".into());
        }
        Some(random) => random.count.min(product),
        None => product,
    };
    let runs = points.saturating_mul(seeds);
    if runs > MAX_SWEEP_RUNS {
        let axes = if sizes.is_empty() {
            "1 point".to_owned()
        } else {
            sizes.iter().map(usize::to_string).collect::<Vec<_>>().join(" × ")
        };
        let drawn =
            if random.is_some() { format!(" (drawn: {points} points)") } else { String::new() };
        return Err(format!(
            "grid: {axes}{drawn} × {seeds} seeds = {runs} runs, more than the {MAX_SWEEP_RUNS} \
             a sweep may launch"
        ));
    }
    let decode = |mut index: usize| -> Vec<usize> {
        let mut choice = vec![0; sizes.len()];
        for (axis, size) in sizes.iter().enumerate().rev() {
            choice[axis] = index % size;
            index /= size;
        }
        choice
    };
    let indices: Vec<usize> = match random {
        Some(random) if points < product => {
            // A partial Fisher–Yates over the point indices (the product is at most 64^8 in
            // principle, so distinct draws are kept in a set instead of a full permutation).
            let mut rng = Rng::new(random.seed.map_or(1, |s| s.0));
            let mut chosen = std::collections::BTreeSet::new();
            let mut order = Vec::new();
            while order.len() < points {
                let index = (rng.next_u64() % product as u64) as usize;
                if chosen.insert(index) {
                    order.push(index);
                }
            }
            order.sort_unstable();
            order
        }
        _ => (0..points).collect(),
    };
    Ok(indices.into_iter().map(decode).collect())
}

/// A sweep checked as far as it can be without building its points: its base planned once
/// (every bound a launch has, on the base alone), every axis's path resolved (no two axes on
/// one field) and every axis value planned on the base, and how many points it has. Building
/// the points ([`SweepPlanner::points`]) then costs what the launch is charged for.
pub struct SweepPlanner {
    kind: Base,
    base: Value,
    name: String,
    seeds: Vec<u64>,
    axes: Vec<(String, Vec<String>, Vec<Value>)>,
    chosen: Vec<Vec<usize>>,
    runs_per_point: usize,
}

impl SweepPlanner {
    /// Check `request` (named `name`) against every bound before any point is built.
    pub fn new(request: SweepBody, name: &str) -> ApiResult<SweepPlanner> {
        let SweepBody { comparison, experiment, grid, seeds, random, .. } = request;
        let (kind, base) = match (comparison, experiment) {
            (Some(base @ Value::Object(_)), None) => (Base::Comparison, base),
            (None, Some(base @ Value::Object(_))) => (Base::Experiment, base),
            (Some(_), Some(_)) | (None, None) => {
                return Err(Problem::unprocessable(
                    "give the sweep's base as `comparison` or as `experiment`, one of them",
                ));
            }
            (Some(_), None) => {
                return Err(Problem::unprocessable("comparison: give the base as an object"));
            }
            (None, Some(_)) => {
                return Err(Problem::unprocessable("experiment: give the base as an object"));
            }
        };
        if base.get("seeds").is_some() || base.get("seed").is_some() {
            return Err(Problem::unprocessable(format!(
                "{}.seed{}: a sweep's seeds are given in `seeds`, for every point",
                kind.name(),
                if kind == Base::Comparison { "s" } else { "" }
            )));
        }
        if seeds.is_empty() || seeds.len() > MAX_SWEEP_SEEDS {
            return Err(Problem::unprocessable(format!(
                "seeds: give 1 to {MAX_SWEEP_SEEDS} seeds"
            )));
        }
        let seeds: Vec<u64> = seeds.iter().map(|s| s.0).collect();
        no_repeats("seeds", &seeds)?;
        if let Some(Value::String(base_name)) = base.get("name") {
            bounded_name(&format!("{}.name", kind.name()), base_name)?;
        }
        let chosen = expand(&grid, seeds.len(), random.as_ref()).map_err(Problem::unprocessable)?;
        let mut planner = SweepPlanner {
            kind,
            base,
            name: name.to_owned(),
            seeds,
            axes: Vec::new(),
            chosen,
            runs_per_point: 0,
        };
        // The base alone, with every seed: the bounds of a launch (sets per task, none twice,
        // every setting in range, names) hold before anything is copied per value or point.
        let (_, launches, demonstrator) =
            planner.plan(planner.base.clone(), &planner.seeds, planner.kind.name())?;
        planner.runs_per_point = launches.len() + demonstrator.len();
        for (path, values) in grid.0 {
            let at = path_segments(&path, kind).map_err(Problem::unprocessable)?;
            // Two axes on one field (`dqn_episodes` and `config.dqn_episodes`), or one inside
            // the other's (`config` and `config.dqn_episodes`): the later would silently win,
            // and points would be labelled with values never applied.
            if let Some((other, other_at, _)) = planner.axes.iter().find(|(_, other_at, _)| {
                let common = other_at.len().min(at.len());
                other_at[..common] == at[..common]
            }) {
                let why = if *other_at == at {
                    format!("both set {}", at.join("."))
                } else if other_at.len() < at.len() {
                    format!("{} holds {}", other_at.join("."), at.join("."))
                } else {
                    format!("{} holds {}", at.join("."), other_at.join("."))
                };
                return Err(Problem::unprocessable(format!(
                    "grid.{path}: the same field as grid.{other} ({why}); give each field one axis"
                )));
            }
            planner.axes.push((path, at, values));
        }
        // Each axis value on the base alone (with one seed), so a refusal names the axis and
        // the value.
        let first = [planner.seeds[0]];
        for (path, at, values) in &planner.axes {
            for (index, value) in values.iter().enumerate() {
                let mut single = planner.base.clone();
                set_path(&mut single, at, value.clone(), path, kind)
                    .map_err(Problem::unprocessable)?;
                let shown: String = value.to_string().chars().take(80).collect();
                planner.plan(single, &first, &format!("grid.{path}[{index}] = {shown}"))?;
            }
        }
        Ok(planner)
    }

    /// The runs the sweep starts if every point starts as many as the base (an axis over
    /// `fusions`, `bc` or `primitive_irl` changes that; [`SweepPlanner::points`] counts them).
    pub fn estimated_runs(&self) -> usize {
        self.chosen.len().saturating_mul(self.runs_per_point)
    }

    /// The request as stored with the sweep: what was checked, normalised (its base with the
    /// typed fields only, the axes in order, the seeds).
    pub fn request(&self, random: Option<&RandomSearch>) -> Value {
        let mut grid = Map::new();
        for (path, _, values) in &self.axes {
            grid.insert(path.clone(), Value::Array(values.clone()));
        }
        let mut stored = json!({
            "name": self.name,
            "grid": grid,
            "seeds": self.seeds.iter().map(|s| crate::coordinator::views::seed_json(*s)).collect::<Vec<_>>(),
        });
        stored[self.kind.name()] = self.base.clone();
        if let Some(random) = random {
            stored["random"] = json!({"count": random.count, "seed": random.seed.map(|s| s.0)});
        }
        stored
    }

    /// The axes as stored with the sweep: `[{path, values}]` in the request's order.
    pub fn axes(&self) -> Value {
        self.axes
            .iter()
            .map(|(path, _, values)| json!({"path": path, "values": values}))
            .collect::<Vec<_>>()
            .into()
    }

    /// A body's plan with `seeds`: a comparison's runs, or one experiment per seed.
    fn plan(&self, mut body: Value, seeds: &[u64], what: &str) -> ApiResult<ComparisonPlan> {
        let invalid = |e: serde_json::Error| Problem::unprocessable(format!("{what}: {e}"));
        let prefixed = |problem: Problem| problem.prefixed(&format!("{what}: "));
        match self.kind {
            Base::Comparison => {
                body["seeds"] =
                    seeds.iter().map(|s| crate::coordinator::views::seed_json(*s)).collect();
                let parsed: ComparisonBody = serde_json::from_value(body).map_err(invalid)?;
                plan_comparison(&parsed).map_err(prefixed)
            }
            Base::Experiment => {
                let parsed: LaunchBody = serde_json::from_value(body).map_err(invalid)?;
                plan_experiment_runs(&parsed, seeds).map_err(prefixed)
            }
        }
    }

    /// Every grid point as a comparison (of one experiment per seed, for a base experiment).
    pub fn points(&self) -> ApiResult<Vec<SweepPoint>> {
        let mut points = Vec::with_capacity(self.chosen.len());
        let mut experiments = 0usize;
        for choice in &self.chosen {
            let mut body = self.base.clone();
            let mut values = Map::new();
            let mut label = Vec::new();
            for (axis, index) in choice.iter().enumerate() {
                let (path, at, axis_values) = &self.axes[axis];
                let value = axis_values[*index].clone();
                set_path(&mut body, at, value.clone(), path, self.kind)
                    .map_err(Problem::unprocessable)?;
                label.push(format!("{path}={value}"));
                values.insert(path.clone(), value);
            }
            let point_name = if label.is_empty() {
                self.name.clone()
            } else {
                format!("{}/{}", self.name, label.join(","))
            };
            body["name"] = json!(point_name.chars().take(200).collect::<String>());
            let what = format!("grid point {}", Value::Object(values.clone()));
            let (comparison_name, launches, demonstrator) =
                self.plan(body.clone(), &self.seeds, &what)?;
            experiments += launches.len();
            if experiments > MAX_SWEEP_EXPERIMENTS {
                return Err(Problem::unprocessable(format!(
                    "the sweep would launch more than the {MAX_SWEEP_EXPERIMENTS} experiments a \
                     sweep may (each run of the base comparison starts {} of them)",
                    launches.len() / self.seeds.len().max(1)
                )));
            }
            if self.kind == Base::Comparison {
                body["seeds"] =
                    self.seeds.iter().map(|s| crate::coordinator::views::seed_json(*s)).collect();
            }
            points.push(SweepPoint {
                values: Value::Object(values),
                name: comparison_name,
                request: body,
                launches,
                demonstrator,
            });
        }
        Ok(points)
    }
}

#[utoipa::path(post, path = "/api/v1/sweeps", request_body(content = Object, description = "{name, comparison: {the base comparison, as POST /comparisons takes it, without seeds} or experiment: {the base experiment, as POST /experiments takes it, without its seed}, grid: {dotted config path: [values]} (paths are under config unless they start with config, primitive_config, fusions, bc or primitive_irl for a comparison, config or method for an experiment), seeds: [..], random: {count, seed} (optional: draw count distinct points of the grid)}. At most 256 runs (points × seeds) and 1024 experiments; a larger sweep is a 422 naming the product and the limit, with nothing stored"), responses((status = 201, description = "The sweep launched: one comparison per grid point (of one experiment per seed, for a base experiment)")))]
pub(crate) async fn launch_sweep(
    State(state): State<AppState>,
    headers: HeaderMap,
    extensions: axum::http::Extensions,
    raw: Body,
) -> ApiResult<Response> {
    let bytes = read_body(raw, JSON_BODY_LIMIT, &state.bodies).await?;
    let request: SweepBody = parse_json(&headers, &bytes)?;
    drop(bytes);
    if let Some(name) = &request.name {
        bounded_name("name", name)?;
    }
    let name = request.name.clone().unwrap_or_else(|| "sweep".into());
    let random = request.random.clone();
    let experiment_base = request.experiment.is_some();
    // Planning runs on the blocking pool inside a heavy turn: first the checks on the base
    // alone (cheap), then the charge for the runs it starts, then the points.
    let _turn = heavy_turn(&state.heavy).await?;
    let planner = {
        let name = name.clone();
        tokio::task::spawn_blocking(move || SweepPlanner::new(request, &name))
            .await
            .map_err(Problem::internal)??
    };
    let estimate = planner.estimated_runs();
    if let Some(refused) = charge_runs(&state, &extensions, estimate, "sweep") {
        return Ok(refused);
    }
    let (planner, points) = tokio::task::spawn_blocking(move || {
        let points = planner.points();
        (planner, points)
    })
    .await
    .map_err(Problem::internal)?;
    let points = points?;
    let runs: usize = points.iter().map(|p| p.launches.len() + p.demonstrator.len()).sum();
    if runs > estimate
        && let Some(refused) = charge_more(&state, &extensions, runs - estimate, runs, "sweep")
    {
        return Ok(refused);
    }
    let raw = planner.request(random.as_ref());
    let axes = planner.axes();
    let (sweep, groups) =
        state.engine.launch_sweep(&name, &raw, &axes, &points).await.map_err(|refusal| {
            match refusal {
                Refusal::NotFound(detail) => Problem::unprocessable(format!(
                    "{}.demonstrations: {detail}",
                    if experiment_base { "experiment" } else { "comparison" }
                )),
                other => other.into(),
            }
        })?;
    let experiments: usize = points.iter().map(|p| p.launches.len()).sum();
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, format!("/api/v1/sweeps/{sweep}"))],
        Json(json!({"id": sweep.to_string(), "name": name, "points": points.len(),
                    "experiments": experiments,
                    "comparisons": groups.iter().map(i64::to_string).collect::<Vec<_>>()})),
    )
        .into_response())
}

#[derive(Debug, Deserialize)]
pub(crate) struct SweepListQuery {
    page_size: Option<i64>,
    page_token: Option<String>,
    tag: Option<String>,
}

#[utoipa::path(get, path = "/api/v1/sweeps", params(("page_size" = Option<i64>, Query, description = "1-500 (50)"), ("page_token" = Option<String>, Query, description = "The previous page's next_page_token"), ("tag" = Option<String>, Query, description = "Only sweeps with this tag")), responses((status = 200, description = "Sweeps, paginated")))]
pub(crate) async fn list_sweeps(
    State(state): State<AppState>,
    ApiQuery(query): ApiQuery<SweepListQuery>,
) -> ApiResult<Json<Value>> {
    let (after, size) =
        Page { page_size: query.page_size, page_token: query.page_token }.resolve()?;
    if let Some(tag) = &query.tag {
        check_tag(tag).map_err(Problem::bad_request)?;
    }
    let (items, last) = state.engine.sweeps_view(after, size, query.tag.as_deref()).await?;
    Ok(Json(page(items, last, size)))
}

#[utoipa::path(get, path = "/api/v1/sweeps/{id}", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "A sweep with its grouped table: per grid point, task and role, each figure's mean, sd, min and max over seeds (with n), the ratios to the demonstrator, in-view, the tail (p90, worst), each seed's values and Welch's test against the role's best point")))]
pub(crate) async fn get_sweep(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Json<Value>> {
    let key = id_of(&id, "sweep")?;
    Ok(Json(state.engine.sweep_view(key).await?))
}

#[utoipa::path(post, path = "/api/v1/sweeps/{id}/cancel", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "Every pending or running experiment of the sweep cancelled")))]
pub(crate) async fn cancel_sweep(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> ApiResult<Json<Value>> {
    json_only(&headers)?;
    let key = id_of(&id, "sweep")?;
    let cancelled = state.engine.cancel_sweep(key).await?;
    Ok(Json(
        json!({"id": id, "cancelled": cancelled.iter().map(i64::to_string).collect::<Vec<_>>()}),
    ))
}

#[utoipa::path(post, path = "/api/v1/sweeps/{id}/rerun", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "Every failed or cancelled experiment resumed from its last recorded iteration; those that succeeded are skipped")))]
pub(crate) async fn rerun_sweep(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    extensions: axum::http::Extensions,
) -> ApiResult<Response> {
    json_only(&headers)?;
    let key = id_of(&id, "sweep")?;
    let _turn = heavy_turn(&state.heavy).await?;
    // Every experiment it resumes is a run started again, counted as a launch is.
    let runs = state.engine.sweep_rerunnable(key).await?;
    if let Some(refused) = charge_runs(&state, &extensions, runs, "re-run") {
        return Ok(refused);
    }
    Ok(Json(state.engine.rerun_sweep(key).await?).into_response())
}

#[utoipa::path(delete, path = "/api/v1/sweeps/{id}", params(("id" = String, Path, description = "The id")), responses((status = 204, description = "Deleted, with its comparisons and everything they own"), (status = 409, description = "An experiment of it is pending or running (cancel the sweep first)", content_type = "application/problem+json")))]
pub(crate) async fn delete_sweep(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    let key = id_of(&id, "sweep")?;
    state.engine.delete_sweep(key).await?;
    Ok(StatusCode::NO_CONTENT.into_response())
}

#[utoipa::path(patch, path = "/api/v1/sweeps/{id}", params(("id" = String, Path, description = "The id")), request_body(content = Object, description = "{\"tags\": [..], \"note\": \"..\"}: either or both, each replacing what was there"), responses((status = 200, description = "The sweep's tags and note")))]
pub(crate) async fn label_sweep(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    raw: Body,
) -> ApiResult<Json<Value>> {
    patch_labels(&state, Labelled::Sweep, &id, &headers, raw).await
}

#[derive(Debug, Deserialize)]
pub(crate) struct FormatQuery {
    format: Option<String>,
}

#[utoipa::path(get, path = "/api/v1/sweeps/{id}/export", params(("id" = String, Path, description = "The id"), ("format" = Option<String>, Query, description = "csv (the default) or arrow (an Arrow IPC file, Feather v2)")), responses((status = 200, description = "The grouped table: one row per grid point, task and role, with each axis as a column")))]
pub(crate) async fn export_sweep(
    State(state): State<AppState>,
    Path(id): Path<String>,
    ApiQuery(query): ApiQuery<FormatQuery>,
) -> ApiResult<Response> {
    let key = id_of(&id, "sweep")?;
    let format = query.format.unwrap_or_else(|| "csv".to_owned());
    let (content_type, extension) = match format.as_str() {
        "csv" => ("text/csv", "csv"),
        "arrow" => ("application/vnd.apache.arrow.file", "arrow"),
        other => return Err(Problem::bad_request(format!("format: csv or arrow, got {other:?}"))),
    };
    let turn = heavy_turn(&state.heavy).await?;
    let view = state.engine.sweep_view(key).await?;
    let bytes = tokio::task::spawn_blocking(move || -> anyhow::Result<Vec<u8>> {
        let table = crate::formats::export::sweep_table(&view)?;
        if extension == "csv" { Ok(table.csv()) } else { table.arrow() }
    })
    .await
    .map_err(Problem::internal)?
    .map_err(Problem::internal)?;
    Ok((
        [
            (header::CONTENT_TYPE, content_type.to_owned()),
            (header::CONTENT_DISPOSITION, attachment(&format!("sweep-{key}.{extension}"))),
        ],
        super::download::held(bytes, turn),
    )
        .into_response())
}

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct ExtendBody {
    irl_iterations: usize,
}

#[utoipa::path(post, path = "/api/v1/experiments/{id}/extend", params(("id" = String, Path, description = "The id")), request_body(content = Object, description = "{\"irl_iterations\": N}: the new total of IRL iterations, more than the experiment ran. It goes on from its checkpoint (projection, ε and the learner state it warm-starts from), numbering iterations on, and selects over all of them again"), responses((status = 200, description = "The provenance entry of the extension"), (status = 409, description = "Still going, converged, or its learner state or iteration policies were not kept", content_type = "application/problem+json")))]
pub(crate) async fn extend(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    raw: Body,
) -> ApiResult<Json<Value>> {
    let key = id_of(&id, "experiment")?;
    let bytes = read_body(raw, JSON_BODY_LIMIT, &state.bodies).await?;
    let body: ExtendBody = parse_json(&headers, &bytes)?;
    let _turn = heavy_turn(&state.heavy).await?;
    Ok(Json(state.engine.extend(key, Some(body.irl_iterations)).await?))
}

#[utoipa::path(post, path = "/api/v1/experiments/{id}/resume", params(("id" = String, Path, description = "The id")), responses((status = 200, description = "A failed or cancelled experiment resumed from its last recorded iteration; its provenance entry"), (status = 409, description = "Still going or succeeded, or its learner state was not kept", content_type = "application/problem+json")))]
pub(crate) async fn resume(
    State(state): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> ApiResult<Json<Value>> {
    json_only(&headers)?;
    let key = id_of(&id, "experiment")?;
    let _turn = heavy_turn(&state.heavy).await?;
    Ok(Json(state.engine.extend(key, None).await?))
}

#[derive(Debug, Deserialize)]
pub(crate) struct CompareQuery {
    a: String,
    b: String,
}

#[utoipa::path(get, path = "/api/v1/compare", params(("a" = String, Query, description = "An experiment id"), ("b" = String, Query, description = "Another experiment id")), responses((status = 200, description = "Two runs side by side: the config paths that differ, each run's iterations (t, mean return) and final evaluation")))]
pub(crate) async fn compare(
    State(state): State<AppState>,
    ApiQuery(query): ApiQuery<CompareQuery>,
) -> ApiResult<Json<Value>> {
    let a = id_of(&query.a, "experiment")?;
    let b = id_of(&query.b, "experiment")?;
    Ok(Json(state.engine.compare_view(a, b).await?))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(axes: &[(&str, usize)]) -> Grid {
        Grid(
            axes.iter()
                .map(|(p, n)| ((*p).to_owned(), (0..*n).map(|i| json!(i)).collect()))
                .collect(),
        )
    }

    #[test]
    fn a_grid_expands_to_every_combination_the_last_axis_fastest() {
        let points = expand(&grid(&[("a", 2), ("b", 3)]), 2, None).unwrap();
        assert_eq!(points.len(), 6);
        assert_eq!(points[0], vec![0, 0]);
        assert_eq!(points[1], vec![0, 1]);
        assert_eq!(points[5], vec![1, 2]);
    }

    #[test]
    fn a_sweep_bomb_is_refused_naming_the_product_and_the_limit() {
        let error = expand(&grid(&[("a", 64), ("b", 64), ("c", 64)]), 32, None).unwrap_err();
        assert!(error.contains("64 × 64 × 64 × 32 seeds = 8388608 runs"), "{error}");
        assert!(error.contains(&MAX_SWEEP_RUNS.to_string()), "{error}");
        let huge = grid(&[("a", 64); 8].map(|(p, n)| (p, n)));
        assert!(expand(&huge, 1, None).is_err());
        assert!(expand(&grid(&[("a", 0)]), 1, None).unwrap_err().contains("grid.a"));
    }

    #[test]
    fn a_random_search_draws_distinct_points_reproducibly() {
        let random = RandomSearch { count: 5, seed: Some(Seed(7)) };
        let a = expand(&grid(&[("a", 4), ("b", 4)]), 3, Some(&random)).unwrap();
        let b = expand(&grid(&[("a", 4), ("b", 4)]), 3, Some(&random)).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.len(), 5);
        let mut unique = a.clone();
        unique.dedup();
        assert_eq!(unique.len(), 5);
        // More than the grid holds: the whole grid.
        let all = RandomSearch { count: 100, seed: None };
        assert_eq!(expand(&grid(&[("a", 2)]), 1, Some(&all)).unwrap().len(), 2);
    }

    #[test]
    fn paths_land_under_config_unless_they_name_a_comparison_field() {
        let path_segments = |path| path_segments(path, Base::Comparison);
        let at = |path| path_segments(path).unwrap();
        assert_eq!(path_segments("dqn_episodes").unwrap(), ["config", "dqn_episodes"]);
        assert_eq!(
            path_segments("features.distance_bins").unwrap(),
            ["config", "features", "distance_bins"]
        );
        assert_eq!(path_segments("fusions").unwrap(), ["fusions"]);
        assert!(path_segments("seeds").unwrap_err().contains("no axis"));
        assert!(path_segments("fusion").unwrap_err().contains("fusions"));
        assert!(path_segments("a..b").is_err());
        assert!(path_segments("a b").is_err());
        // A base experiment sets its one fusion in its config, and may vary its method.
        let experiment = |path| super::path_segments(path, Base::Experiment);
        assert_eq!(experiment("fusion").unwrap(), ["config", "fusion"]);
        assert_eq!(experiment("method").unwrap(), ["method"]);
        assert!(experiment("task").unwrap_err().contains("base experiment"));
        assert!(experiment("seed").unwrap_err().contains("no axis"));
        let mut base = json!({"config": {"dqn_episodes": 3}});
        set_path(&mut base, &at("features.distance_bins"), json!(5), "f", Base::Comparison)
            .unwrap();
        assert_eq!(base, json!({"config": {"dqn_episodes": 3, "features": {"distance_bins": 5}}}));
        let mut base = json!({"config": {"features": 3}});
        let error =
            set_path(&mut base, &at("features.distance_bins"), json!(5), "f", Base::Comparison)
                .unwrap_err();
        assert!(error.contains("config.features is not an object"), "{error}");
    }
}
