//! `abs_uav._native`: the ABS world, evaluation and policies for Python. The Python package
//! `abs_uav` wraps these in Gymnasium's classes (which PyO3 cannot subclass); everything that
//! steps a world, flies a case or runs a network is here, in Rust.
//!
//! Every function checks what Python hands it and raises `ValueError` naming the field; a
//! panic below is caught at the boundary and raised as `RuntimeError`, never unwound into
//! the interpreter.

use std::panic::{AssertUnwindSafe, catch_unwind};

use abs_core::Task;
use abs_core::evaluation::{self, CaseResult, ErrorSteps, TestCase};
use abs_core::features::FeatureConfig;
use abs_core::policy::{Actor, Policy};
use abs_core::sim::scenario::{self, Pattern};
use abs_core::sim::{World, WorldConfig};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyList};
use serde_json::{Value, json};

mod gym;
mod render;

use gym::GymWorld;

/// The most worlds one vector environment steps.
const MAX_ENVS: usize = 4_096;
/// The most threads a vector environment steps its worlds on.
const MAX_THREADS: usize = 256;
/// The fewest worlds a thread of a vector environment is given (fewer: one thread steps all,
/// a thread's start costing about a world step).
const WORLDS_PER_THREAD: usize = 8;
/// The most test cases one evaluation flies (a case keeps its trajectory, up to 293 steps of
/// 56 bytes, for the agent and the demonstrator: about 33 MiB at most).
const MAX_CASES: usize = 1_000;
/// The longest JSON text a setting may be (a world's settings are a few hundred bytes).
const MAX_SETTINGS_BYTES: usize = 64 * 1024;
/// The largest policy file read (the largest network the bounds allow is a few MiB).
const MAX_POLICY_BYTES: usize = 64 * 1024 * 1024;

fn value_error(message: impl Into<String>) -> PyErr {
    PyValueError::new_err(message.into())
}

/// Run `work`, turning a panic into `RuntimeError` instead of unwinding into Python.
fn guarded<T>(work: impl FnOnce() -> PyResult<T>) -> PyResult<T> {
    match catch_unwind(AssertUnwindSafe(work)) {
        Ok(result) => result,
        Err(panic) => {
            let message = panic
                .downcast_ref::<&str>()
                .map(|s| (*s).to_owned())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_owned());
            Err(PyRuntimeError::new_err(format!("abs_uav internal error: {message}")))
        }
    }
}

fn step_error(error: gym::StepError) -> PyErr {
    match error {
        gym::StepError::Order(message) => PyRuntimeError::new_err(message),
        gym::StepError::Action(message) => value_error(message),
    }
}

fn parse_task(name: &str) -> PyResult<Task> {
    name.parse::<Task>().map_err(|error| value_error(format!("task: {error}")))
}

/// Settings of type `T` from their JSON text, each refusal naming the field under `name`.
fn parse_settings<T: serde::de::DeserializeOwned + Default>(
    name: &str,
    text: Option<&str>,
) -> PyResult<T> {
    let Some(text) = text else { return Ok(T::default()) };
    if text.len() > MAX_SETTINGS_BYTES {
        return Err(value_error(format!(
            "{name}: more than {MAX_SETTINGS_BYTES} bytes of settings"
        )));
    }
    let mut deserializer = serde_json::Deserializer::from_str(text);
    serde_path_to_error::deserialize(&mut deserializer)
        .map_err(|error| value_error(format!("{name}.{}: {}", error.path(), error.inner())))
}

fn parse_world(text: Option<&str>) -> PyResult<WorldConfig> {
    let world: WorldConfig = parse_settings("world", text)?;
    abs_core::bounds::check_world(&world).map_err(|error| value_error(error.to_string()))?;
    Ok(world)
}

fn parse_features(text: Option<&str>) -> PyResult<FeatureConfig> {
    let features: FeatureConfig = parse_settings("features", text)?;
    abs_core::bounds::check_features(&features).map_err(|error| value_error(error.to_string()))?;
    Ok(features)
}

/// Four pattern numbers, checked as every front end checks a case's (`TestCase::new`), as
/// patterns.
fn parse_sequence(numbers: Option<Vec<i64>>) -> PyResult<Option<[Pattern; 4]>> {
    numbers
        .map(|numbers| {
            let case = TestCase::new(0, Some(&numbers)).map_err(|e| value_error(e.to_string()))?;
            scenario::parse_sequence(&case.sequence.unwrap_or_default())
                .map_err(|e| value_error(format!("sequence: {e}")))
        })
        .transpose()
}

fn f64_bytes<'py>(py: Python<'py>, values: &[f64]) -> Bound<'py, PyBytes> {
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    PyBytes::new(py, &bytes)
}

/// A task's description: its state layout, action table and horizon.
#[pyfunction]
fn task_spec(task: &str) -> PyResult<String> {
    guarded(|| {
        let task = parse_task(task)?;
        let map = abs_core::features::FeatureMap::new(FeatureConfig::default(), 360.0);
        Ok(json!({
            "name": task.name(),
            "state": task.state_layout().iter().map(|v| v.name()).collect::<Vec<_>>(),
            "actions": task.actions().map(|a| a.name()).collect::<Vec<_>>(),
            "horizon": task.horizon(),
            "reward_terms": gym::terms(task),
            "default_feature_dimension": map.dimension(),
        })
        .to_string())
    })
}

/// The world seed of episode `index` of a set `abs demo generate --seed SEED` writes.
#[pyfunction]
fn demo_world_seed(seed: u64, index: u64) -> PyResult<u64> {
    use abs_core::random::derive_seed;
    guarded(|| Ok(evaluation::training_seed(derive_seed(derive_seed(seed, index), 0))))
}

/// What `info` carries: `(distance_error, radius_error, in_view, lost, step, active φ entries)`.
type StepInfo = (f64, f64, bool, bool, usize, Vec<i64>);

/// One world as a Gymnasium environment steps it.
#[pyclass(module = "abs_uav._native")]
struct Env {
    world: GymWorld,
    active: Vec<i64>,
}

#[pymethods]
impl Env {
    #[new]
    #[pyo3(signature = (task, world=None, features=None, sequence=None))]
    fn new(
        task: &str,
        world: Option<&str>,
        features: Option<&str>,
        sequence: Option<Vec<i64>>,
    ) -> PyResult<Env> {
        guarded(|| {
            let task = parse_task(task)?;
            let world = GymWorld::new(
                task,
                parse_world(world)?,
                parse_features(features)?,
                parse_sequence(sequence)?,
            )
            .map_err(value_error)?;
            Ok(Env { world, active: Vec::new() })
        })
    }

    /// The observation bounds `(low, high)`, px.
    fn bounds(&self) -> PyResult<(Vec<f64>, Vec<f64>)> {
        guarded(|| {
            Ok(abs_core::environment::observation_bounds(self.world.task(), self.world.config()))
        })
    }

    /// The length of φ.
    fn feature_dimension(&self) -> PyResult<usize> {
        guarded(|| Ok(self.world.features().len()))
    }

    /// Start an episode; returns the observation.
    #[pyo3(signature = (seed, sequence=None))]
    fn reset(&mut self, seed: u64, sequence: Option<Vec<i64>>) -> PyResult<Vec<f64>> {
        guarded(|| {
            let sequence = parse_sequence(sequence)?;
            self.world.reset(seed, sequence).map_err(value_error)?;
            Ok(self.world.observation().to_vec())
        })
    }

    /// Take an action; returns `(observation, reward, terminated, truncated, info)`, `info` as
    /// `info()` gives it.
    fn step(&mut self, action: i64) -> PyResult<(Vec<f64>, f64, bool, bool, StepInfo)> {
        guarded(|| {
            self.world.step(action).map_err(step_error)?;
            Ok((
                self.world.observation().to_vec(),
                self.world.reward(),
                self.world.terminated(),
                self.world.truncated(),
                self.step_info(),
            ))
        })
    }

    /// `(distance_error, radius_error, in_view, lost, step, active φ entries)`.
    fn info(&mut self) -> PyResult<StepInfo> {
        guarded(|| Ok(self.step_info()))
    }

    /// φ of the current state.
    fn features(&self) -> PyResult<Vec<f64>> {
        guarded(|| Ok(self.world.features().to_vec()))
    }

    /// The camera image: `(height, width, RGB bytes)`, drawn with the interpreter's lock
    /// released (the camera's size is bounded by the world's settings).
    fn render<'py>(&self, py: Python<'py>) -> PyResult<(usize, usize, Bound<'py, PyBytes>)> {
        guarded(|| {
            let camera = self.world.config().camera;
            let (reading, lost) = (*self.world.reading(), self.world.info().lost);
            let image = py
                .detach(|| render::draw(&reading, camera.width, camera.height, lost))
                .map_err(value_error)?;
            let (width, height, pixels) = image.into_parts();
            Ok((height, width, PyBytes::new(py, &pixels)))
        })
    }
}

impl Env {
    fn step_info(&mut self) -> StepInfo {
        let info = self.world.info();
        self.world.active_features(&mut self.active);
        (
            info.distance_error,
            info.radius_error,
            info.in_view,
            info.lost,
            info.step,
            self.active.clone(),
        )
    }
}

/// N worlds stepped in one call, the interpreter's lock released, with Gymnasium 1.x's
/// next-step autoreset: a world whose episode ended is reset by the following `step`, which
/// ignores its action and reports reward 0, not terminated, not truncated.
#[pyclass(module = "abs_uav._native")]
struct VectorEnv {
    worlds: Vec<GymWorld>,
    threads: usize,
    width: usize,
    terms: usize,
    obs: Vec<f64>,
    rewards: Vec<f64>,
    terminated: Vec<u8>,
    truncated: Vec<u8>,
    distance: Vec<f64>,
    radius: Vec<f64>,
    in_view: Vec<u8>,
    active: Vec<i64>,
    scratch: Vec<i64>,
}

type Step<'py> = (
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
    Bound<'py, PyBytes>,
);

impl VectorEnv {
    fn gather(&mut self) {
        for (index, world) in self.worlds.iter().enumerate() {
            let observation = world.observation();
            self.obs[index * self.width..(index + 1) * self.width].copy_from_slice(observation);
            self.rewards[index] = world.reward();
            self.terminated[index] = u8::from(world.terminated());
            self.truncated[index] = u8::from(world.truncated());
            let info = world.info();
            self.distance[index] = info.distance_error;
            self.radius[index] = info.radius_error;
            self.in_view[index] = u8::from(info.in_view);
            world.active_features(&mut self.scratch);
            let slots = &mut self.active[index * self.terms..(index + 1) * self.terms];
            for (slot, entry) in
                slots.iter_mut().zip(self.scratch.iter().chain(std::iter::repeat(&-1)))
            {
                *slot = *entry;
            }
        }
    }

    fn output<'py>(&self, py: Python<'py>) -> Step<'py> {
        let active: Vec<u8> = self.active.iter().flat_map(|v| v.to_le_bytes()).collect();
        (
            f64_bytes(py, &self.obs),
            f64_bytes(py, &self.rewards),
            PyBytes::new(py, &self.terminated),
            PyBytes::new(py, &self.truncated),
            f64_bytes(py, &self.distance),
            f64_bytes(py, &self.radius),
            PyBytes::new(py, &self.in_view),
            PyBytes::new(py, &active),
        )
    }
}

/// Run `work` on every world, split over `threads` threads in contiguous chunks (each world's
/// episode is its own: the split changes no result); the first error, by world.
fn each_world(
    worlds: &mut [GymWorld],
    threads: usize,
    work: &(dyn Fn(usize, &mut GymWorld) -> PyResult<()> + Sync),
) -> PyResult<()> {
    if threads <= 1 {
        return worlds.iter_mut().enumerate().try_for_each(|(index, world)| work(index, world));
    }
    let chunk = worlds.len().div_ceil(threads);
    std::thread::scope(|scope| {
        let handles: Vec<_> = worlds
            .chunks_mut(chunk)
            .enumerate()
            .map(|(part, slice)| {
                scope.spawn(move || {
                    slice
                        .iter_mut()
                        .enumerate()
                        .try_for_each(|(offset, world)| work(part * chunk + offset, world))
                })
            })
            .collect();
        let mut first = Ok(());
        for handle in handles {
            let outcome = handle.join().unwrap_or_else(|_| {
                Err(PyRuntimeError::new_err("abs_uav internal error: a world panicked"))
            });
            if first.is_ok() {
                first = outcome;
            }
        }
        first
    })
}

#[pymethods]
impl VectorEnv {
    #[new]
    #[pyo3(signature = (task, count, world=None, features=None, sequence=None, threads=None))]
    fn new(
        py: Python<'_>,
        task: &str,
        count: usize,
        world: Option<&str>,
        features: Option<&str>,
        sequence: Option<Vec<i64>>,
        threads: Option<usize>,
    ) -> PyResult<VectorEnv> {
        guarded(|| {
            if !(1..=MAX_ENVS).contains(&count) {
                return Err(value_error(format!("num_envs: must be 1 to {MAX_ENVS}, got {count}")));
            }
            let cores = std::thread::available_parallelism().map_or(1, usize::from);
            let threads = threads.unwrap_or(cores);
            if !(1..=MAX_THREADS).contains(&threads) {
                return Err(value_error(format!(
                    "threads: must be 1 to {MAX_THREADS}, got {threads}"
                )));
            }
            let task = parse_task(task)?;
            let (world, features) = (parse_world(world)?, parse_features(features)?);
            let sequence = parse_sequence(sequence)?;
            // Building thousands of worlds takes a while: without the interpreter's lock.
            let worlds = py
                .detach(|| {
                    (0..count)
                        .map(|_| GymWorld::new(task, world, features, sequence))
                        .collect::<Result<Vec<_>, _>>()
                })
                .map_err(value_error)?;
            let (width, terms) = (task.state_width(), gym::terms(task));
            // A thread gets at least WORLDS_PER_THREAD worlds: a smaller N steps on fewer.
            let threads = threads.min(count / WORLDS_PER_THREAD).max(1);
            Ok(VectorEnv {
                worlds,
                threads,
                width,
                terms,
                obs: vec![0.0; count * width],
                rewards: vec![0.0; count],
                terminated: vec![0; count],
                truncated: vec![0; count],
                distance: vec![0.0; count],
                radius: vec![0.0; count],
                in_view: vec![0; count],
                active: vec![0; count * terms],
                scratch: Vec::with_capacity(terms),
            })
        })
    }

    /// The threads the worlds are stepped on.
    #[getter]
    fn threads(&self) -> PyResult<usize> {
        guarded(|| Ok(self.threads))
    }

    /// The observation bounds `(low, high)` of one world, px.
    fn bounds(&self) -> PyResult<(Vec<f64>, Vec<f64>)> {
        guarded(|| {
            let world = &self.worlds[0];
            Ok(abs_core::environment::observation_bounds(world.task(), world.config()))
        })
    }

    /// Reset every world, world `i` on `seeds[i]`.
    fn reset<'py>(&mut self, py: Python<'py>, seeds: Vec<u64>) -> PyResult<Step<'py>> {
        guarded(|| {
            if seeds.len() != self.worlds.len() {
                return Err(value_error(format!(
                    "seeds: one per environment ({}), got {}",
                    self.worlds.len(),
                    seeds.len()
                )));
            }
            let (worlds, threads) = (&mut self.worlds, self.threads);
            py.detach(|| {
                each_world(worlds, threads, &|index, world| {
                    world.reset(seeds[index], None).map_err(value_error)
                })
            })?;
            self.gather();
            Ok(self.output(py))
        })
    }

    /// Step every world: `actions` the little-endian int64 action of each, `seeds` the seed a
    /// world that ended at the last step is reset on instead.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: &[u8],
        seeds: Vec<u64>,
    ) -> PyResult<Step<'py>> {
        guarded(|| {
            let count = self.worlds.len();
            if actions.len() != count * 8 {
                return Err(value_error(format!(
                    "actions: one int64 per environment ({count}), got {} bytes",
                    actions.len()
                )));
            }
            if seeds.len() != count {
                return Err(value_error(format!(
                    "seeds: one per environment ({count}), got {}",
                    seeds.len()
                )));
            }
            let actions: Vec<i64> = actions
                .chunks_exact(8)
                .map(|chunk| i64::from_le_bytes(chunk.try_into().unwrap_or([0; 8])))
                .collect();
            let task = self.worlds[0].task();
            if let Some((index, action)) = actions.iter().enumerate().find(|(index, action)| {
                !self.worlds[*index].done() && !(0..task.action_count() as i64).contains(*action)
            }) {
                return Err(value_error(format!(
                    "actions[{index}]: {action} is outside the {task} table 0..{}",
                    task.action_count()
                )));
            }
            let (worlds, threads) = (&mut self.worlds, self.threads);
            py.detach(|| {
                each_world(worlds, threads, &|index, world| {
                    if world.done() {
                        world.reset(seeds[index], None).map_err(value_error)
                    } else {
                        world.step(actions[index]).map_err(step_error)
                    }
                })
            })?;
            self.gather();
            Ok(self.output(py))
        })
    }
}

/// A policy file, ready to act on raw task states.
#[pyclass(module = "abs_uav._native")]
struct NativePolicy {
    actor: Actor,
}

#[pymethods]
impl NativePolicy {
    #[new]
    fn new(bytes: &[u8]) -> PyResult<NativePolicy> {
        guarded(|| {
            if bytes.len() > MAX_POLICY_BYTES {
                return Err(value_error(format!(
                    "policy: {} bytes, more than the {MAX_POLICY_BYTES} a policy file may be",
                    bytes.len()
                )));
            }
            let policy = Policy::from_safetensors(bytes)
                .map_err(|error| value_error(format!("policy: {error}")))?;
            Ok(NativePolicy { actor: Actor::new(policy) })
        })
    }

    /// The task the policy flies.
    #[getter]
    fn task(&self) -> PyResult<&'static str> {
        guarded(|| Ok(self.actor.policy().task.name()))
    }

    /// The provenance the file carries, as JSON.
    #[getter]
    fn provenance(&self) -> PyResult<String> {
        guarded(|| Ok(self.actor.policy().provenance.to_string()))
    }

    /// Q-values of a raw state in the task's layout.
    fn q_values(&mut self, state: Vec<f64>) -> PyResult<Vec<f32>> {
        guarded(|| {
            let task = self.actor.policy().task;
            check_state(task, &state)?;
            Ok(self.actor.q_values(&state).to_vec())
        })
    }

    /// The greedy action for a raw state (the first of equal Q-values, as the learner's).
    fn act(&mut self, state: Vec<f64>) -> PyResult<usize> {
        guarded(|| {
            let task = self.actor.policy().task;
            check_state(task, &state)?;
            Ok(abs_core::learner::dqn::argmax(self.actor.q_values(&state)))
        })
    }
}

fn check_state(task: Task, state: &[f64]) -> PyResult<()> {
    if state.len() != task.state_width() {
        return Err(value_error(format!(
            "observation: {} values in the {task} layout, got {}",
            task.state_width(),
            state.len()
        )));
    }
    if let Some(index) = state.iter().position(|x| !x.is_finite()) {
        return Err(value_error(format!("observation[{index}]: {} is not finite", state[index])));
    }
    Ok(())
}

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
            let list = spec["cases"].as_array().map(Vec::as_slice).unwrap_or_default();
            if !(1..=MAX_CASES).contains(&list.len()) {
                return Err(value_error(format!("cases: 1 to {MAX_CASES} cases")));
            }
            list.iter()
                .enumerate()
                .map(|(index, case)| {
                    let seed = case["seed"].as_u64().ok_or_else(|| {
                        value_error(format!("cases[{index}].seed: a non-negative integer"))
                    })?;
                    let numbers = match &case["sequence"] {
                        Value::Null => None,
                        Value::Array(numbers) => Some(
                            numbers
                                .iter()
                                .enumerate()
                                .map(|(j, n)| {
                                    n.as_i64().ok_or_else(|| {
                                        value_error(format!(
                                            "cases[{index}].sequence[{j}]: {n} is no pattern \
                                             number (1-4)"
                                        ))
                                    })
                                })
                                .collect::<PyResult<Vec<i64>>>()?,
                        ),
                        _ => {
                            return Err(value_error(format!(
                                "cases[{index}].sequence: four pattern numbers"
                            )));
                        }
                    };
                    // One check of a case for every front end: core's.
                    TestCase::new(evaluation::evaluation_seed(seed), numbers.as_deref())
                        .and_then(|case| case.check(task, world).map(|()| case))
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
fn evaluate(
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

/// The Rust world's own steps per second on `task` (random actions, one thread, as `abs
/// bench sim`), for the vector environment's benchmark to compare against in one run.
#[pyfunction]
fn world_steps_per_second(py: Python<'_>, task: &str, steps: usize) -> PyResult<f64> {
    guarded(|| {
        let task = parse_task(task)?;
        if !(1..=10_000_000).contains(&steps) {
            return Err(value_error("steps: 1 to 10^7"));
        }
        Ok(py.detach(|| {
            let mut world = World::new(task, WorldConfig::default());
            let mut rng = abs_core::random::Rng::new(1);
            let mut episode = 0;
            world.reset(episode);
            let start = std::time::Instant::now();
            std::hint::black_box(world.fly_random(&mut rng, &mut episode, steps));
            steps as f64 / start.elapsed().as_secs_f64()
        }))
    })
}

/// The most memory a demonstration set read here may take once parsed (the service's upload
/// bound is of the same order).
const MAX_DEMONSTRATION_BYTES: usize = 1 << 30;
/// The most bytes of φ one `features_of` call gives (about 8 M rows of the default map).
const MAX_FEATURES_BYTES: usize = 256 << 20;

/// Read a demonstration file's bytes in `format` (`json`, `csv`, `npz`; CSV and NPZ need
/// `task`) into `(task, name, source, episodes)`, each episode `(states as little-endian
/// float64 rows, width, actions as int64, in_view as bytes or None)`.
#[pyfunction]
#[pyo3(signature = (bytes, format, task=None))]
fn read_demonstrations<'py>(
    py: Python<'py>,
    bytes: &[u8],
    format: &str,
    task: Option<&str>,
) -> PyResult<Demonstrations<'py>> {
    use abs_core::demonstration::{Format, ReadOptions, read};
    guarded(|| {
        let format = Format::from_extension(format)
            .map_err(|error| value_error(format!("format: {error}")))?;
        let task = task.map(parse_task).transpose()?;
        let options = ReadOptions {
            task,
            max_parsed_bytes: Some(MAX_DEMONSTRATION_BYTES),
            ..ReadOptions::default()
        };
        let set = py
            .detach(|| read(format, bytes, &options))
            .map_err(|error| value_error(format!("demonstrations: {error}")))?;
        let width = set.task.state_width();
        let episodes = set
            .episodes
            .iter()
            .map(|episode| {
                let states: Vec<f64> = episode.states.iter().flatten().copied().collect();
                let actions: Vec<u8> =
                    episode.actions.iter().flat_map(|a| a.to_le_bytes()).collect();
                let in_view = episode.in_view.as_ref().map(|flags| {
                    let flags: Vec<u8> = flags.iter().map(|f| u8::from(*f)).collect();
                    PyBytes::new(py, &flags)
                });
                (f64_bytes(py, &states), width, PyBytes::new(py, &actions), in_view)
            })
            .collect();
        Ok((set.task.name(), set.name, set.source, episodes))
    })
}

type Demonstrations<'py> = (
    &'static str,
    String,
    String,
    Vec<(Bound<'py, PyBytes>, usize, Bound<'py, PyBytes>, Option<Bound<'py, PyBytes>>)>,
);

/// φ of every row of `states` (little-endian float64 rows of `task`'s layout; `lost[i]` puts
/// row i in the absorbing lost state), as little-endian float64 rows of φ's dimension.
#[pyfunction]
#[pyo3(signature = (task, states, lost, features=None))]
fn features_of<'py>(
    py: Python<'py>,
    task: &str,
    states: &[u8],
    lost: &[u8],
    features: Option<&str>,
) -> PyResult<Bound<'py, PyBytes>> {
    guarded(|| {
        let task = parse_task(task)?;
        let map = abs_core::features::FeatureMap::new(
            parse_features(features)?,
            WorldConfig::default().camera.height,
        );
        let width = task.state_width();
        if !states.len().is_multiple_of(8 * width) || states.len() / (8 * width) != lost.len() {
            return Err(value_error(format!(
                "states: {} bytes for {} rows of {width} float64 values",
                states.len(),
                lost.len()
            )));
        }
        let rows = lost.len();
        let out_bytes = rows.saturating_mul(map.dimension()).saturating_mul(8);
        if out_bytes > MAX_FEATURES_BYTES {
            return Err(value_error(format!(
                "states: φ of {rows} rows would be {out_bytes} bytes, more than the \
                 {MAX_FEATURES_BYTES} one call gives; ask for fewer rows at a time"
            )));
        }
        // φ row by row, with the interpreter's lock released, each row read straight from the
        // bytes given and written straight into the `bytes` object returned (no copy of either).
        let dimension = map.dimension();
        bytes_filled_detached(py, rows * dimension * 8, |out| {
            let mut row = vec![0.0; width];
            let mut phi = vec![0.0; dimension];
            for (index, ((bytes, flag), slot)) in states
                .chunks_exact(8 * width)
                .zip(lost)
                .zip(out.chunks_exact_mut(8 * dimension))
                .enumerate()
            {
                for (j, (value, chunk)) in row.iter_mut().zip(bytes.chunks_exact(8)).enumerate() {
                    *value = f64::from_le_bytes(chunk.try_into().unwrap_or([0; 8]));
                    if !value.is_finite() {
                        return Err(value_error(format!(
                            "states[{index}][{j}]: not a finite number"
                        )));
                    }
                }
                map.write(task, &row, *flag != 0, &mut phi);
                for (cell, value) in slot.chunks_exact_mut(8).zip(&phi) {
                    cell.copy_from_slice(&value.to_le_bytes());
                }
            }
            Ok(())
        })
    })
}

/// A new `bytes` object of `len` bytes, filled by `fill` with the interpreter's lock released:
/// the object is made uninitialised under the lock (as CPython allows for an object nobody else
/// holds yet), then written without it, so no Python thread waits while a large result is
/// made or copied.
#[allow(unsafe_code)]
fn bytes_filled_detached<'py>(
    py: Python<'py>,
    len: usize,
    fill: impl FnOnce(&mut [u8]) -> PyResult<()> + Send,
) -> PyResult<Bound<'py, PyBytes>> {
    /// The object's buffer, handed to the detached closure whole.
    struct Buffer(*mut u8, usize);
    // SAFETY: the buffer belongs to a `bytes` object no other thread can reach (it is not
    // returned until the closure ends), and lives as long as the object held below.
    unsafe impl Send for Buffer {}
    impl Buffer {
        fn into_slice<'a>(self) -> &'a mut [u8] {
            // SAFETY: `self.0` points at `self.1` writable bytes (see `Send` above).
            unsafe { std::slice::from_raw_parts_mut(self.0, self.1) }
        }
    }
    let size = pyo3::ffi::Py_ssize_t::try_from(len)
        .map_err(|_| value_error(format!("{len} bytes: too large for one object")))?;
    // SAFETY: a NULL source makes an uninitialised object of `size` bytes, returned as a new
    // reference (or NULL with the error set), which `from_owned_ptr_or_err` takes over.
    let object = unsafe {
        Bound::from_owned_ptr_or_err(
            py,
            pyo3::ffi::PyBytes_FromStringAndSize(std::ptr::null(), size),
        )?
    };
    let bytes = object.cast_into::<PyBytes>().map_err(PyErr::from)?;
    // SAFETY: the object is a `bytes` of `size` bytes; its buffer does not move while it lives.
    let start = unsafe { pyo3::ffi::PyBytes_AsString(bytes.as_ptr()) }.cast::<u8>();
    if start.is_null() {
        return Err(PyErr::fetch(py));
    }
    let buffer = Buffer(start, len);
    py.detach(move || fill(buffer.into_slice()))?;
    Ok(bytes)
}

/// Panic inside the boundary's guard: how the tests check that a panic here reaches Python as
/// `RuntimeError` and leaves the interpreter running.
#[pyfunction]
fn _panic_at_the_boundary(message: &str) -> PyResult<()> {
    guarded(|| panic!("{message}"))
}

/// The native module.
#[pymodule]
fn _native(module: &Bound<'_, PyModule>) -> PyResult<()> {
    module.add_class::<Env>()?;
    module.add_class::<VectorEnv>()?;
    module.add_class::<NativePolicy>()?;
    module.add_function(wrap_pyfunction!(task_spec, module)?)?;
    module.add_function(wrap_pyfunction!(demo_world_seed, module)?)?;
    module.add_function(wrap_pyfunction!(evaluate, module)?)?;
    module.add_function(wrap_pyfunction!(world_steps_per_second, module)?)?;
    module.add_function(wrap_pyfunction!(read_demonstrations, module)?)?;
    module.add_function(wrap_pyfunction!(features_of, module)?)?;
    module.add_function(wrap_pyfunction!(_panic_at_the_boundary, module)?)?;
    Ok(())
}
