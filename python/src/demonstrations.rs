//! Demonstration files read, φ computed over their states, and the seeds of generated sets.

use abs_core::evaluation;
use abs_core::sim::WorldConfig;
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use crate::convert::{bytes_filled_detached, f64_bytes, parse_features, parse_task};
use crate::{guarded, value_error};

/// The world seed of episode `index` of a set `abs demo generate --seed SEED` writes.
#[pyfunction]
pub(crate) fn demo_world_seed(seed: u64, index: u64) -> PyResult<u64> {
    use abs_core::random::derive_seed;
    guarded(|| Ok(evaluation::training_seed(derive_seed(derive_seed(seed, index), 0))))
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
pub(crate) fn read_demonstrations<'py>(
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
pub(crate) fn features_of<'py>(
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
