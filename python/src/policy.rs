//! A policy file, ready to act on raw task states.

use abs_core::Task;
use abs_core::policy::{Actor, Policy};
use pyo3::prelude::*;

use crate::{guarded, value_error};

/// The largest policy file read (the largest network the bounds allow is a few MiB).
const MAX_POLICY_BYTES: usize = 64 * 1024 * 1024;

/// A policy file, ready to act on raw task states.
#[pyclass(module = "abs_uav._native")]
pub(crate) struct NativePolicy {
    pub(crate) actor: Actor,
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
