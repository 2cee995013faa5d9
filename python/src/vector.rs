//! N worlds stepped in one call, on threads of their own, without the interpreter's lock.

use abs_core::sim::{World, WorldConfig};
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use crate::convert::{f64_bytes, parse_features, parse_sequence, parse_task, parse_world};
use crate::env::step_error;
use crate::gym::{self, GymWorld};
use crate::{guarded, value_error};

/// The most worlds one vector environment steps.
const MAX_ENVS: usize = 4_096;
/// The most threads a vector environment steps its worlds on.
const MAX_THREADS: usize = 256;
/// The fewest worlds a thread of a vector environment is given (fewer: one thread steps all,
/// a thread's start costing about a world step).
const WORLDS_PER_THREAD: usize = 8;

/// N worlds stepped in one call, the interpreter's lock released, with Gymnasium 1.x's
/// next-step autoreset: a world whose episode ended is reset by the following `step`, which
/// ignores its action and reports reward 0, not terminated, not truncated.
#[pyclass(module = "abs_uav._native")]
pub(crate) struct VectorEnv {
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

/// The Rust world's own steps per second on `task` (random actions, one thread, as `abs
/// bench sim`), for the vector environment's benchmark to compare against in one run.
#[pyfunction]
pub(crate) fn world_steps_per_second(py: Python<'_>, task: &str, steps: usize) -> PyResult<f64> {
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
