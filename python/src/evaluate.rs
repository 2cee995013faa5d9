//! Flying an agent (a policy file or a Python callable) and the demonstrator on test cases.

use abs_core::Task;
use abs_core::evaluation::{self, CaseResult, CaseSpec, ErrorSteps, TestCase};
use abs_core::sim::WorldConfig;
use pyo3::prelude::*;
use pyo3::types::PyList;
use serde_json::{Value, json};

use crate::convert::{MAX_SETTINGS_BYTES, parse_task, parse_world};
use crate::policy::NativePolicy;
use crate::{guarded, value_error};

/// The most test cases one evaluation flies (a case keeps its trajectory, up to 293 steps of
/// 56 bytes, for the agent and the demonstrator: about 33 MiB at most).
const MAX_CASES: usize = 1_000;

/// The cases `spec` names: `{"kind": "reproduce" | "tail", "seed": S}` (the protocol's cases
/// for seed S), `{"kind": "count", "seed": S, "count": N}` (N cases drawn from S, as
/// `evaluation::test_cases`) or `{"kind": "list", "cases": [{"seed": S, "sequence": [...]}]}`
/// (each as `abs evaluate --seed S --sequence ...` flies it).
fn parse_cases(task: Task, world: &WorldConfig, spec: &Value) -> PyResult<Vec<TestCase>> {
    let seed = || {
        spec["seed"].as_u64().ok_or_else(|| value_error("seed: a non-negative integer below 2^64"))
    };
    let cases = match spec["kind"].as_str() {
        Some("reproduce") => abs_core::protocol::table_cases(task, seed()?),
        Some("tail") => abs_core::protocol::tail_cases(task, seed()?),
        Some("count") => {
            let count = spec["count"].as_u64().unwrap_or(0) as usize;
            if !(1..=MAX_CASES).contains(&count) {
                return Err(value_error(format!("cases: a count of 1 to {MAX_CASES}")));
            }
            evaluation::test_cases(task, seed()?, count)
        }
        Some("list") => {
            let list = &spec["cases"];
            let count = list.as_array().map_or(0, Vec::len);
            if !(1..=MAX_CASES).contains(&count) {
                return Err(value_error(format!("cases: 1 to {MAX_CASES} cases")));
            }
            // Each case read and checked as every front end reads and checks one: core's.
            let specs: Vec<CaseSpec> = serde_path_to_error::deserialize(list).map_err(|error| {
                value_error(format!("cases{}: {}", error.path(), error.inner()))
            })?;
            specs
                .iter()
                .enumerate()
                .map(|(index, case)| {
                    case.test_case(task, world)
                        .map_err(|error| value_error(format!("cases[{index}].{error}")))
                })
                .collect::<PyResult<Vec<_>>>()?
        }
        _ => return Err(value_error("cases: an unknown kind of case list")),
    };
    Ok(cases)
}

fn case_json(result: &CaseResult) -> Value {
    let mut value = serde_json::to_value(result.figures()).unwrap_or_default();
    value["seed"] = json!(result.case.seed);
    value["sequence"] = json!(result.case.sequence);
    value
}

fn flights_json(results: &[CaseResult], errors: ErrorSteps) -> Value {
    json!({
        "cases": results.iter().map(case_json).collect::<Vec<_>>(),
        "pooled": evaluation::summarise(results, errors),
    })
}

/// Fly `agent` (a `NativePolicy`, or a Python callable from raw state to action) on the cases
/// `cases` (JSON, see `parse_cases`) and the demonstrator on the same; JSON of both.
#[pyfunction]
#[pyo3(signature = (agent, task, cases, errors="in-view", world=None, demonstrator=true))]
pub(crate) fn evaluate(
    py: Python<'_>,
    agent: &Bound<'_, PyAny>,
    task: &str,
    cases: &str,
    errors: &str,
    world: Option<&str>,
    demonstrator: bool,
) -> PyResult<String> {
    guarded(|| {
        let task = parse_task(task)?;
        let errors = ErrorSteps::parse(errors).map_err(|e| value_error(format!("errors: {e}")))?;
        let world = parse_world(world)?;
        if cases.len() > 16 * MAX_SETTINGS_BYTES {
            return Err(value_error("cases: too long a list"));
        }
        let spec: Value =
            serde_json::from_str(cases).map_err(|e| value_error(format!("cases: {e}")))?;
        let cases = parse_cases(task, &world, &spec)?;
        let mut results = Vec::with_capacity(cases.len());
        if let Ok(policy) = agent.cast::<NativePolicy>() {
            let mut policy = policy.borrow_mut();
            if policy.actor.policy().task != task {
                return Err(value_error(format!(
                    "agent: the policy flies {}, not {task}",
                    policy.actor.policy().task
                )));
            }
            let actor = &mut policy.actor;
            for case in &cases {
                let result = py
                    .detach(|| evaluation::run_case(task, world, case, &mut |r| actor.act(r)))
                    .map_err(|e| value_error(format!("cases: {e}")))?;
                results.push(result.measured_over(errors));
            }
        } else {
            let mut state = vec![0.0; task.state_width()];
            for case in &cases {
                let mut failure: Option<PyErr> = None;
                let mut fly = |reading: &abs_core::sim::CameraReading| -> usize {
                    if failure.is_some() {
                        return 0;
                    }
                    reading.write_task_state(task, &mut state);
                    let outcome = PyList::new(py, &state)
                        .and_then(|list| agent.call1((list,)))
                        .and_then(|action| action.extract::<i64>());
                    match outcome {
                        Ok(action) if (0..task.action_count() as i64).contains(&action) => {
                            action as usize
                        }
                        Ok(action) => {
                            failure = Some(value_error(format!(
                                "agent: action {action} is outside the {task} table 0..{}",
                                task.action_count()
                            )));
                            0
                        }
                        Err(error) => {
                            failure = Some(error);
                            0
                        }
                    }
                };
                let result = evaluation::run_case(task, world, case, &mut fly)
                    .map_err(|e| value_error(format!("cases: {e}")))?;
                if let Some(error) = failure {
                    return Err(error);
                }
                results.push(result.measured_over(errors));
            }
        }
        let mut out = json!({
            "task": task.name(),
            "errors": errors,
            "agent": flights_json(&results, errors),
        });
        if demonstrator {
            let flights = py
                .detach(|| evaluation::demonstrator_flights(task, world, &cases))
                .map_err(|e| value_error(format!("cases: {e}")))?;
            let flights: Vec<CaseResult> =
                flights.into_iter().map(|f| f.measured_over(errors)).collect();
            out["demonstrator"] = flights_json(&flights, errors);
        }
        Ok(out.to_string())
    })
}
