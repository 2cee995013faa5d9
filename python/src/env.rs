//! One world as a Gymnasium environment steps it, and a task's description.

use abs_core::features::FeatureConfig;
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use serde_json::json;

use crate::convert::{parse_features, parse_sequence, parse_task, parse_world};
use crate::gym::{self, GymWorld};
use crate::{guarded, render, value_error};

/// A task's description: its state layout, action table and horizon.
#[pyfunction]
pub(crate) fn task_spec(task: &str) -> PyResult<String> {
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

pub(crate) fn step_error(error: gym::StepError) -> PyErr {
    match error {
        gym::StepError::Order(message) => PyRuntimeError::new_err(message),
        gym::StepError::Action(message) => value_error(message),
    }
}

/// What `info` carries: `(distance_error, radius_error, in_view, lost, step, active φ entries)`.
type StepInfo = (f64, f64, bool, bool, usize, Vec<i64>);

/// One world as a Gymnasium environment steps it.
#[pyclass(module = "abs_uav._native")]
pub(crate) struct Env {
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
