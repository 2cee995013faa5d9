//! `abs_uav._native`: the ABS world, evaluation and policies for Python. The Python package
//! `abs_uav` wraps these in Gymnasium's classes (which PyO3 cannot subclass); everything that
//! steps a world, flies a case or runs a network is here, in Rust.
//!
//! Every function checks what Python hands it and raises `ValueError` naming the field; a
//! panic below is caught at the boundary and raised as `RuntimeError`, never unwound into
//! the interpreter.
//!
//! The rooms: `convert` (what crosses the boundary, parsed and checked), `env` (one world as
//! a Gymnasium environment), `vector` (N worlds in one call), `policy` (a policy file),
//! `evaluate` (flying cases), `demonstrations` (files and φ), with `gym` (the world behind
//! both environments) and `render` (the camera image) beneath. `abs_uav/_native.pyi`
//! describes this module to type checkers; a test checks it against the built module.

use std::panic::{AssertUnwindSafe, catch_unwind};

use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

mod convert;
mod demonstrations;
mod env;
mod evaluate;
mod gym;
mod policy;
mod render;
mod vector;

pub(crate) fn value_error(message: impl Into<String>) -> PyErr {
    PyValueError::new_err(message.into())
}

/// Run `work`, turning a panic into `RuntimeError` instead of unwinding into Python.
pub(crate) fn guarded<T>(work: impl FnOnce() -> PyResult<T>) -> PyResult<T> {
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

/// Panic inside the boundary's guard: how the tests check that a panic here reaches Python as
/// `RuntimeError` and leaves the interpreter running.
#[pyfunction]
fn _panic_at_the_boundary(message: &str) -> PyResult<()> {
    guarded(|| panic!("{message}"))
}

/// The native module.
#[pymodule]
fn _native(module: &Bound<'_, PyModule>) -> PyResult<()> {
    module.add_class::<env::Env>()?;
    module.add_class::<vector::VectorEnv>()?;
    module.add_class::<policy::NativePolicy>()?;
    module.add_function(wrap_pyfunction!(env::task_spec, module)?)?;
    module.add_function(wrap_pyfunction!(demonstrations::demo_world_seed, module)?)?;
    module.add_function(wrap_pyfunction!(evaluate::evaluate, module)?)?;
    module.add_function(wrap_pyfunction!(vector::world_steps_per_second, module)?)?;
    module.add_function(wrap_pyfunction!(demonstrations::read_demonstrations, module)?)?;
    module.add_function(wrap_pyfunction!(demonstrations::features_of, module)?)?;
    module.add_function(wrap_pyfunction!(_panic_at_the_boundary, module)?)?;
    Ok(())
}
