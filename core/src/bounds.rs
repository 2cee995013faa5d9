//! The range of every numeric setting a client can give an experiment, checked before anything
//! is allocated: at launch by the coordinator, and again by a worker before it builds the
//! networks, the replay memory or the world a job describes. Each refusal names the field.
//!
//! The ranges are generous (well beyond the paper's settings) and exist so that no client can
//! make a coordinator or a worker allocate without bound or spin for ever on one step:
//!
//! | field | range |
//! |---|---|
//! | `irl_iterations` | 0–1,000 |
//! | `dqn_episodes`, `first_dqn_episodes` | 0–100,000 |
//! | `epsilon` | 0–1,000 |
//! | `hidden` | 1–8 layers of 1–2,048 units, at most 4,000,000 weights (counted with the widest task's 6 inputs and 24 actions) |
//! | `candidates` | 1–16 |
//! | `monte_carlo_episodes` | 1–10,000 |
//! | `monte_carlo_precision` | 0 < κ ≤ 100 |
//! | `monte_carlo_max_episodes` | `monte_carlo_episodes`–10,000 |
//! | `bc_epochs` | 0–10,000 |
//! | `dqn.replay_capacity` | `dqn.batch_size`–1,000,000 |
//! | `dqn.batch_size` | 1–1,024 |
//! | `dqn.discount` | 0 ≤ γ < 1 |
//! | `dqn.learning_rate` | 0 < α ≤ 1 |
//! | `dqn.epsilon_start`, `dqn.epsilon_floor` | 0–1 |
//! | `dqn.epsilon_decay` | 0 < d ≤ 1 |
//! | `dqn.target_sync` | 1–1,000,000 |
//! | `dqn.warm_up` | 0–`dqn.replay_capacity` |
//! | `dqn.huber_delta` | 0 < δ ≤ 1,000 |
//! | `dqn.updates_per_step` | 1–16 |
//! | `dqn.warm_start_keep` | 0–1 |
//! | `features.distance_bins`, `features.radius_bins` | 1–64 |
//! | `features.distance_range`, `features.radius_range` | 0 < r ≤ 10 |
//! | `world.timing.control_period` | 0.01–10 s |
//! | `world.timing.substeps` | 1–100 |
//! | `world.camera.width`, `world.camera.height` | 16–8,192 px |
//! | `world.camera.vertical_fov_degrees` | 1–179° |
//! | every other number of `world` | finite, magnitude at most 10⁶ |

pub use crate::config::MAX_ROLLOUTS;
use crate::config::ResolvedConfig;
use crate::features::FeatureConfig;
use crate::sim::WorldConfig;

/// Most weights a network may have (counted for the widest task).
pub const MAX_WEIGHTS: usize = 4_000_000;

/// The most episodes `demonstration_episodes` may ask of a set (a set holds fewer: a stored
/// set is at most the bytes of one upload, and a budget over a set's size is refused at launch).
pub const MAX_BUDGET_EPISODES: usize = 1_000_000;
/// The widest task state (combined: cx, cy, ugv_x, ugv_y, ra_i, ra_a).
const WIDEST_INPUT: usize = 6;
/// The largest action table (combined).
const MOST_ACTIONS: usize = 24;

/// A setting out of its range: the field and what is wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("config.{field}: {problem}")]
pub struct OutOfRange {
    /// The field's path, e.g. `features.distance_bins`.
    pub field: String,
    /// What is wrong with it.
    pub problem: String,
}

fn count(field: &str, value: usize, low: usize, high: usize) -> Result<(), OutOfRange> {
    if (low..=high).contains(&value) {
        Ok(())
    } else {
        Err(OutOfRange {
            field: field.to_owned(),
            problem: format!("must be {low} to {high}, got {value}"),
        })
    }
}

/// `low ≤ value ≤ high`, or `low < value` when `open_low`.
fn real(field: &str, value: f64, low: f64, high: f64, open_low: bool) -> Result<(), OutOfRange> {
    let above = if open_low { value > low } else { value >= low };
    if value.is_finite() && above && value <= high {
        Ok(())
    } else {
        let bound = if open_low { format!("above {low}") } else { format!("at least {low}") };
        Err(OutOfRange {
            field: field.to_owned(),
            problem: format!("must be {bound} and at most {high}, got {value}"),
        })
    }
}

/// Check every numeric setting of a resolved experiment.
pub fn check(config: &ResolvedConfig) -> Result<(), OutOfRange> {
    count("irl_iterations", config.irl_iterations, 0, 1_000)?;
    count("dqn_episodes", config.dqn_episodes, 0, 100_000)?;
    if let Some(first) = config.first_dqn_episodes {
        count("first_dqn_episodes", first, 0, 100_000)?;
    }
    real("epsilon", config.epsilon, 0.0, 1_000.0, false)?;
    count("hidden", config.hidden.len(), 1, 8)?;
    for (index, units) in config.hidden.iter().enumerate() {
        count(&format!("hidden[{index}]"), *units, 1, 2_048)?;
    }
    // A learner state holds four copies of the network (online, target, Adam's moments): this
    // keeps the largest one, with the largest replay memory, well inside a worker message.
    let mut weights = 0;
    let mut inputs = WIDEST_INPUT;
    for units in config.hidden.iter().chain(std::iter::once(&MOST_ACTIONS)) {
        weights += (inputs + 1) * units;
        inputs = *units;
    }
    if weights > MAX_WEIGHTS {
        return Err(OutOfRange {
            field: "hidden".into(),
            problem: format!(
                "{weights} weights with {WIDEST_INPUT} inputs and {MOST_ACTIONS} actions, more than {MAX_WEIGHTS}"
            ),
        });
    }
    count("candidates", config.candidates, 1, 16)?;
    count("monte_carlo_episodes", config.monte_carlo_episodes, 1, MAX_ROLLOUTS)?;
    if let Some(precision) = config.monte_carlo_precision {
        real("monte_carlo_precision", precision, 0.0, 100.0, true)?;
    }
    if let Some(most) = config.monte_carlo_max_episodes {
        count("monte_carlo_max_episodes", most, config.monte_carlo_episodes, MAX_ROLLOUTS)?;
    }
    count("bc_epochs", config.bc_epochs, 0, 10_000)?;
    if let Some(budget) = &config.demonstration_episodes {
        for (field, episodes) in budget.counts() {
            count(&field, episodes, 1, MAX_BUDGET_EPISODES)?;
        }
    }
    let dqn = &config.dqn;
    count("dqn.batch_size", dqn.batch_size, 1, 1_024)?;
    count("dqn.replay_capacity", dqn.replay_capacity, dqn.batch_size, 1_000_000)?;
    if !(dqn.discount.is_finite() && (0.0..1.0).contains(&dqn.discount)) {
        return Err(OutOfRange {
            field: "dqn.discount".into(),
            problem: format!("must be in [0, 1), got {}", dqn.discount),
        });
    }
    real("dqn.learning_rate", dqn.learning_rate, 0.0, 1.0, true)?;
    real("dqn.epsilon_start", dqn.epsilon_start, 0.0, 1.0, false)?;
    real("dqn.epsilon_floor", dqn.epsilon_floor, 0.0, 1.0, false)?;
    real("dqn.epsilon_decay", dqn.epsilon_decay, 0.0, 1.0, true)?;
    count("dqn.target_sync", dqn.target_sync, 1, 1_000_000)?;
    count("dqn.warm_up", dqn.warm_up, 0, dqn.replay_capacity)?;
    real("dqn.huber_delta", dqn.huber_delta, 0.0, 1_000.0, true)?;
    count("dqn.updates_per_step", dqn.updates_per_step, 1, 16)?;
    real("dqn.warm_start_keep", dqn.warm_start_keep, 0.0, 1.0, false)?;
    check_features(&config.features)?;
    if config.backend == crate::learner::Backend::Native
        && let Some(device) = config.device
        && device != crate::learner::Device::Cpu
    {
        return Err(OutOfRange {
            field: "device".into(),
            problem: format!(
                "the native backend runs on the CPU, not {device}: set backend to tch"
            ),
        });
    }
    check_world(&config.world)
}

/// Check the bins of φ.
pub fn check_features(features: &FeatureConfig) -> Result<(), OutOfRange> {
    count("features.distance_bins", features.distance_bins, 1, 64)?;
    count("features.radius_bins", features.radius_bins, 1, 64)?;
    real("features.distance_range", features.distance_range, 0.0, 10.0, true)?;
    real("features.radius_range", features.radius_range, 0.0, 10.0, true)
}

/// Check every numeric setting of a world.
pub fn check_world(world: &WorldConfig) -> Result<(), OutOfRange> {
    real("world.timing.control_period", world.timing.control_period, 0.01, 10.0, false)?;
    count("world.timing.substeps", world.timing.substeps, 1, 100)?;
    real("world.camera.width", world.camera.width, 16.0, 8_192.0, false)?;
    real("world.camera.height", world.camera.height, 16.0, 8_192.0, false)?;
    real(
        "world.camera.vertical_fov_degrees",
        world.camera.vertical_fov_degrees,
        1.0,
        179.0,
        false,
    )?;
    let value = serde_json::to_value(world).map_err(|error| OutOfRange {
        field: "world".into(),
        problem: format!("does not serialise: {error}"),
    })?;
    every_number(&value, "world")
}

fn every_number(value: &serde_json::Value, path: &str) -> Result<(), OutOfRange> {
    match value {
        serde_json::Value::Number(number) => {
            let x = number.as_f64().unwrap_or(f64::INFINITY);
            if x.is_finite() && x.abs() <= 1e6 {
                Ok(())
            } else {
                Err(OutOfRange {
                    field: path.to_owned(),
                    problem: format!("must be finite and at most 10^6 in magnitude, got {number}"),
                })
            }
        }
        // Non-finite floats serialise as null: nothing else in a world is null.
        serde_json::Value::Null => {
            Err(OutOfRange { field: path.to_owned(), problem: "must be a finite number".into() })
        }
        serde_json::Value::Array(items) => items
            .iter()
            .enumerate()
            .try_for_each(|(i, item)| every_number(item, &format!("{path}[{i}]"))),
        serde_json::Value::Object(fields) => {
            fields.iter().try_for_each(|(key, item)| every_number(item, &format!("{path}.{key}")))
        }
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment::ExperimentConfig;
    use crate::task::Task;

    /// A change that makes a config allocate or spin without bound.
    type Bomb = fn(&mut ResolvedConfig);

    #[test]
    fn the_paper_settings_pass_and_each_bomb_is_refused_by_name() {
        for task in Task::ALL {
            check(&ExperimentConfig::default().resolve(task)).unwrap();
        }
        let base = ExperimentConfig::default().resolve(Task::Combined);
        let cases: Vec<(&str, Bomb)> = vec![
            ("features.distance_bins", |c| c.features.distance_bins = 100_000),
            ("features.radius_bins", |c| c.features.radius_bins = 0),
            ("hidden[1]", |c| c.hidden = vec![300, 1 << 20]),
            ("hidden", |c| c.hidden = vec![2_048; 8]),
            ("hidden", |c| c.hidden = vec![4; 100]),
            ("dqn.replay_capacity", |c| c.dqn.replay_capacity = usize::MAX),
            ("dqn.batch_size", |c| c.dqn.batch_size = 1 << 30),
            ("monte_carlo_episodes", |c| c.monte_carlo_episodes = 1 << 40),
            ("first_dqn_episodes", |c| c.first_dqn_episodes = Some(1 << 40)),
            ("monte_carlo_precision", |c| c.monte_carlo_precision = Some(0.0)),
            ("monte_carlo_precision", |c| c.monte_carlo_precision = Some(f64::NAN)),
            ("monte_carlo_max_episodes", |c| c.monte_carlo_max_episodes = Some(1 << 40)),
            ("monte_carlo_max_episodes", |c| c.monte_carlo_max_episodes = Some(5)),
            ("candidates", |c| c.candidates = 1000),
            ("dqn.updates_per_step", |c| c.dqn.updates_per_step = 1 << 20),
            ("dqn.learning_rate", |c| c.dqn.learning_rate = f64::NAN),
            ("world.timing.substeps", |c| c.world.timing.substeps = 1 << 30),
            ("world.camera.width", |c| c.world.camera.width = 1e12),
            ("world.uav.max_altitude", |c| c.world.uav.max_altitude = f64::INFINITY),
            ("world.uav.mass", |c| c.world.uav.mass = 1e300),
        ];
        // Unset, the cap on grown rollouts stays within the bound too.
        let mut most = base.clone();
        most.monte_carlo_episodes = MAX_ROLLOUTS;
        most.monte_carlo_precision = Some(0.5);
        check(&most).unwrap();
        assert_eq!(most.most_rollouts(), MAX_ROLLOUTS);
        most.monte_carlo_episodes = 10;
        assert_eq!(most.most_rollouts(), 200);
        for (field, bomb) in cases {
            let mut config = base.clone();
            bomb(&mut config);
            let error = check(&config).expect_err(field);
            assert_eq!(error.field, field, "{error}");
            assert!(error.to_string().starts_with(&format!("config.{field}: ")), "{error}");
        }
    }
}
