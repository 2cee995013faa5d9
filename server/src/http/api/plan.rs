//! Planning a launch: the runs an experiment, a comparison or a sweep point starts, checked before anything is stored; every launch path plans through here.

use super::*;

/// Which test cases a launch evaluates on.
#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct EvaluationSpec {
    /// Number of cases (5).
    pub(super) cases: Option<usize>,
    /// Seed the cases derive from (1).
    pub(super) seed: Option<Seed>,
}

impl EvaluationSpec {
    pub(super) fn cases(&self, task: Task) -> ApiResult<Vec<TestCase>> {
        let count = self.cases.unwrap_or(FINAL_CASES);
        if !(1..=100).contains(&count) {
            return Err(Problem::unprocessable(format!(
                "evaluation.cases must be 1 to 100, got {count}"
            )));
        }
        Ok(test_cases(task, self.seed.map_or(1, |s| s.0), count))
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct LaunchBody {
    pub(super) name: Option<String>,
    pub(super) method: Method,
    pub(super) task: Task,
    pub(super) demonstrations: Vec<String>,
    #[serde(default)]
    pub(super) seed: Option<Seed>,
    #[serde(default)]
    pub(super) config: ExperimentConfig,
    #[serde(default)]
    pub(super) evaluation: EvaluationSpec,
}

/// A list a client sent, refused with a 422 naming the entry when one repeats an earlier one.
pub(crate) fn no_repeats<T: PartialEq + std::fmt::Debug>(
    field: &str,
    items: &[T],
) -> ApiResult<()> {
    for (index, item) in items.iter().enumerate() {
        if let Some(first) = items[..index].iter().position(|other| other == item) {
            return Err(Problem::unprocessable(format!(
                "{field}[{index}]: {item:?} is given twice (also at {first})"
            )));
        }
    }
    Ok(())
}

pub(super) fn demonstration_ids(ids: &[String], field: &str) -> ApiResult<Vec<i64>> {
    ids.iter()
        .enumerate()
        .map(|(index, id)| {
            parse_id(id).ok_or_else(|| {
                Problem::unprocessable(format!(
                    "{field}[{index}]: {id:?} is not a demonstration id"
                ))
            })
        })
        .collect()
}

/// The run `request` launches with `seed`, named `name` or after its method, task and seed,
/// checked on its own (its list of sets, every setting) before anything reads a set.
pub(super) fn launch_of(
    request: &LaunchBody,
    seed: u64,
    name: Option<String>,
) -> ApiResult<Launch> {
    let launch = Launch {
        name: name.unwrap_or_else(|| {
            format!("{}-{}-seed{seed}", request.method.name(), request.task.name())
        }),
        method: request.method,
        task: request.task,
        demonstrations: demonstration_ids(&request.demonstrations, "demonstrations")?,
        seed,
        config: request.config.clone(),
        cases: request.evaluation.cases(request.task)?,
    };
    launch.check("demonstrations")?;
    Ok(launch)
}

/// A sweep point of one experiment (`request`, without its seed) over `seeds`, as a
/// comparison's plan: each seed's run under the role `irl`, `bc` or `abs-<fusion>`, and the
/// demonstrator's cases of its task. The runs are named after the request's name.
pub(crate) fn plan_experiment_runs(
    request: &LaunchBody,
    seeds: &[u64],
) -> ApiResult<ComparisonPlan> {
    if request.seed.is_some() {
        return Err(Problem::unprocessable(
            "experiment.seed: a sweep's seeds are given in `seeds`, for every point",
        ));
    }
    let name = request.name.clone().unwrap_or_else(|| "experiment".into());
    let role = match request.method {
        Method::Abs => format!("abs-{}", request.config.fusion.unwrap_or_default().name()),
        other => other.name().to_owned(),
    };
    let launches = seeds
        .iter()
        .map(|seed| {
            let launch = launch_of(request, *seed, Some(format!("{name}/{role}-seed{seed}")))?;
            Ok((role.clone(), launch))
        })
        .collect::<ApiResult<Vec<_>>>()?;
    let demonstrator = vec![(request.task, request.evaluation.cases(request.task)?)];
    Ok((name, launches, demonstrator))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct ComparisonBody {
    pub(super) name: Option<String>,
    /// Demonstration ids per task.
    pub(super) demonstrations: BTreeMap<String, Vec<String>>,
    #[serde(default)]
    pub(super) seeds: Option<Vec<Seed>>,
    #[serde(default)]
    pub(super) fusions: Option<Vec<Fusion>>,
    #[serde(default)]
    pub(super) bc: bool,
    #[serde(default)]
    pub(super) primitive_irl: bool,
    #[serde(default)]
    pub(super) config: ExperimentConfig,
    #[serde(default)]
    pub(super) primitive_config: Option<ExperimentConfig>,
    #[serde(default)]
    pub(super) evaluation: EvaluationSpec,
}

/// A comparison request's runs (by role) and the demonstrator's cases (by task), checked.
pub(crate) fn plan_comparison(request: &ComparisonBody) -> ApiResult<ComparisonPlan> {
    let mut by_task: BTreeMap<Task, Vec<i64>> = BTreeMap::new();
    for (task, ids) in &request.demonstrations {
        let parsed: Task = task
            .parse()
            .map_err(|e| Problem::unprocessable(format!("demonstrations.{task}: {e}")))?;
        let field = format!("demonstrations.{task}");
        let ids = demonstration_ids(ids, &field)?;
        crate::coordinator::check_set_list(&ids, &field)?;
        by_task.insert(parsed, ids);
    }
    let combined = by_task.get(&Task::Combined).cloned().unwrap_or_default();
    if combined.is_empty() {
        return Err(Problem::unprocessable(
            "demonstrations.combined: composite IRL needs combined demonstrations",
        ));
    }
    let subtasks: Vec<i64> = [Task::FixedAltitude, Task::Climb, Task::Descend]
        .iter()
        .flat_map(|t| by_task.get(t).cloned().unwrap_or_default())
        .collect();
    if subtasks.is_empty() {
        return Err(Problem::unprocessable(
            "demonstrations: ABS needs fixed-altitude, climb and descend demonstrations",
        ));
    }
    let seeds: Vec<u64> =
        request.seeds.as_ref().map_or_else(|| vec![1], |s| s.iter().map(|s| s.0).collect());
    if seeds.is_empty() || seeds.len() > 32 {
        return Err(Problem::unprocessable("seeds: give 1 to 32 seeds"));
    }
    no_repeats("seeds", &seeds)?;
    let fusions = request.fusions.clone().unwrap_or_else(|| vec![Fusion::Mean, Fusion::Block]);
    if fusions.is_empty() {
        return Err(Problem::unprocessable("fusions: give at least one fusion"));
    }
    no_repeats("fusions", &fusions)?;
    let name = request.name.clone().unwrap_or_else(|| "comparison".into());
    let combined_cases = request.evaluation.cases(Task::Combined)?;
    let mut launches = Vec::new();
    let mut demonstrator = vec![(Task::Combined, combined_cases.clone())];
    for seed in &seeds {
        let experiment = |method: Method,
                          task: Task,
                          ids: Vec<i64>,
                          config: ExperimentConfig,
                          label: String,
                          cases: Vec<TestCase>| Launch {
            name: format!("{name}/{label}-seed{seed}"),
            method,
            task,
            demonstrations: ids,
            seed: *seed,
            config,
            cases,
        };
        launches.push((
            "irl".to_owned(),
            experiment(
                Method::Irl,
                Task::Combined,
                combined.clone(),
                request.config.clone(),
                "irl-combined".into(),
                combined_cases.clone(),
            ),
        ));
        for fusion in &fusions {
            let config = ExperimentConfig { fusion: Some(*fusion), ..request.config.clone() };
            launches.push((
                format!("abs-{}", fusion.name()),
                experiment(
                    Method::Abs,
                    Task::Combined,
                    subtasks.clone(),
                    config,
                    format!("abs-{}", fusion.name()),
                    combined_cases.clone(),
                ),
            ));
        }
        if request.bc {
            launches.push((
                "bc".to_owned(),
                experiment(
                    Method::Bc,
                    Task::Combined,
                    combined.clone(),
                    request.config.clone(),
                    "bc".into(),
                    combined_cases.clone(),
                ),
            ));
        }
        if request.primitive_irl {
            for task in [Task::FixedAltitude, Task::Climb, Task::Descend] {
                let Some(ids) = by_task.get(&task).filter(|ids| !ids.is_empty()) else { continue };
                let config = request
                    .primitive_config
                    .clone()
                    .unwrap_or_else(|| ExperimentConfig { hidden: None, ..request.config.clone() });
                let cases = request.evaluation.cases(task)?;
                launches.push((
                    "irl".to_owned(),
                    experiment(
                        Method::Irl,
                        task,
                        ids.clone(),
                        config,
                        format!("irl-{}", task.name()),
                        cases.clone(),
                    ),
                ));
                if *seed == seeds[0] {
                    demonstrator.push((task, cases));
                }
            }
        }
    }
    for (_, launch) in &launches {
        let field = match launch.method {
            Method::Abs => "demonstrations (fixed-altitude, climb and descend together)".to_owned(),
            _ => format!("demonstrations.{}", launch.task.name()),
        };
        launch.check(&field)?;
    }
    Ok((name, launches, demonstrator))
}

/// A comparison's name, runs by role, and the demonstrator's cases by task.
pub(crate) type ComparisonPlan = (String, Vec<(String, Launch)>, Vec<(Task, Vec<TestCase>)>);
