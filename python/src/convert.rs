//! What crosses the boundary: settings, tasks and pattern sequences parsed from what Python
//! hands over, each refusal a `ValueError` naming the field, and numbers handed back as
//! little-endian `bytes` (which numpy reads without a copy).

use abs_core::Task;
use abs_core::evaluation::TestCase;
use abs_core::features::FeatureConfig;
use abs_core::sim::WorldConfig;
use abs_core::sim::scenario::{self, Pattern};
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use crate::value_error;

/// The longest JSON text a setting may be (a world's settings are a few hundred bytes).
pub(crate) const MAX_SETTINGS_BYTES: usize = 64 * 1024;

pub(crate) fn parse_task(name: &str) -> PyResult<Task> {
    name.parse::<Task>().map_err(|error| value_error(format!("task: {error}")))
}

/// Settings of type `T` from their JSON text, each refusal naming the field under `name`.
pub(crate) fn parse_settings<T: serde::de::DeserializeOwned + Default>(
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

pub(crate) fn parse_world(text: Option<&str>) -> PyResult<WorldConfig> {
    let world: WorldConfig = parse_settings("world", text)?;
    abs_core::bounds::check_world(&world).map_err(|error| value_error(error.to_string()))?;
    Ok(world)
}

pub(crate) fn parse_features(text: Option<&str>) -> PyResult<FeatureConfig> {
    let features: FeatureConfig = parse_settings("features", text)?;
    abs_core::bounds::check_features(&features).map_err(|error| value_error(error.to_string()))?;
    Ok(features)
}

/// Four pattern numbers, checked as every front end checks a case's (`TestCase::new`), as
/// patterns.
pub(crate) fn parse_sequence(numbers: Option<Vec<i64>>) -> PyResult<Option<[Pattern; 4]>> {
    numbers
        .map(|numbers| {
            let case = TestCase::new(0, Some(&numbers)).map_err(|e| value_error(e.to_string()))?;
            scenario::parse_sequence(&case.sequence.unwrap_or_default())
                .map_err(|e| value_error(format!("sequence: {e}")))
        })
        .transpose()
}

pub(crate) fn f64_bytes<'py>(py: Python<'py>, values: &[f64]) -> Bound<'py, PyBytes> {
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    PyBytes::new(py, &bytes)
}

/// A new `bytes` object of `len` bytes, filled by `fill` with the interpreter's lock released:
/// the object is made uninitialised under the lock (as CPython allows for an object nobody else
/// holds yet), then written without it, so no Python thread waits while a large result is
/// made or copied.
#[allow(unsafe_code)]
pub(crate) fn bytes_filled_detached<'py>(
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
