//! The world as a Gymnasium environment sees it: the raw Table I state of the task, the true
//! reward of the task's tracking errors, termination exactly as the learner's environment
//! (`abs_core::environment::LearningEnv`) has it, and what `info` carries.

use abs_core::Task;
use abs_core::environment::LearningEnv;
use abs_core::features::{Block, FeatureConfig, FeatureMap};
use abs_core::metrics::StepMetrics;
use abs_core::sim::scenario::{Pattern, ScenarioChoice};
use abs_core::sim::{CameraReading, WorldConfig};

/// The discount the learner's environment is built with; it only scales the learner's lost
/// reward, which this environment replaces by its own.
const DISCOUNT: f64 = 0.99;

/// Why a step was refused.
#[derive(Debug, Clone, PartialEq)]
pub enum StepError {
    /// Out of order: before a reset, or after the episode ended.
    Order(&'static str),
    /// An action outside the task's table.
    Action(String),
}

impl std::fmt::Display for StepError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StepError::Order(message) => f.write_str(message),
            StepError::Action(message) => f.write_str(message),
        }
    }
}

/// One world, stepped the way Gymnasium expects.
#[derive(Debug)]
pub struct GymWorld {
    env: LearningEnv,
    sequence: Option<[Pattern; 4]>,
    started: bool,
    reward: f64,
    terminated: bool,
    truncated: bool,
}

/// What `info` carries after a reset or a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Info {
    /// The evaluation's distance error of this step, px (the whole group's true centre).
    pub distance_error: f64,
    /// The evaluation's radius error of this step, px².
    pub radius_error: f64,
    /// All three UGVs inside the image.
    pub in_view: bool,
    /// The episode is in the absorbing lost state.
    pub lost: bool,
    /// Steps taken in this episode.
    pub step: usize,
}

impl GymWorld {
    /// A world for `task`; `sequence`, for combined, fixes the four patterns of every episode
    /// that does not name its own. The settings are taken as checked (`abs_core::bounds`, as
    /// the module's parsers do).
    pub fn new(
        task: Task,
        config: WorldConfig,
        features: FeatureConfig,
        sequence: Option<[Pattern; 4]>,
    ) -> Result<GymWorld, String> {
        if sequence.is_some() && task != Task::Combined {
            return Err(format!("sequence: only the combined task takes one, not {task}"));
        }
        let map = FeatureMap::new(features, config.camera.height);
        Ok(GymWorld {
            env: LearningEnv::new(task, config, map, DISCOUNT),
            sequence,
            started: false,
            reward: 0.0,
            terminated: false,
            truncated: false,
        })
    }

    /// The task.
    pub fn task(&self) -> Task {
        self.env.task()
    }

    /// The world's settings.
    pub fn config(&self) -> &WorldConfig {
        self.env.world().config()
    }

    /// Start an episode on world seed `seed` (its top bit cleared: the training half of the
    /// seed space, so no reset ever lands on a test case), with `sequence` or the default one.
    pub fn reset(&mut self, seed: u64, sequence: Option<[Pattern; 4]>) -> Result<(), String> {
        if sequence.is_some() && self.task() != Task::Combined {
            return Err(format!("sequence: only the combined task takes one, not {}", self.task()));
        }
        let choice = match sequence.or(self.sequence) {
            Some(patterns) => ScenarioChoice::Sequence(patterns),
            None => ScenarioChoice::Random,
        };
        let seed = abs_core::evaluation::training_seed(seed);
        self.env.reset(seed, choice).map_err(|error| format!("sequence: {error}"))?;
        self.started = true;
        self.reward = 0.0;
        self.terminated = false;
        self.truncated = false;
        Ok(())
    }

    /// Take action `action` of the task's table.
    pub fn step(&mut self, action: i64) -> Result<(), StepError> {
        if !self.started {
            return Err(StepError::Order("step before reset: call reset() first"));
        }
        if self.done() {
            return Err(StepError::Order("step after the episode ended: call reset() first"));
        }
        let count = self.task().action_count();
        let index =
            usize::try_from(action).ok().filter(|index| *index < count).ok_or_else(|| {
                StepError::Action(format!(
                    "action: {action} is outside the {} table 0..{count}",
                    self.task()
                ))
            })?;
        let transition = self.env.step(index);
        self.terminated = transition.terminal;
        self.truncated = transition.truncated;
        self.reward = if self.terminated {
            // The lost state absorbs the rest of the horizon, as the learner's does: the worst
            // in-view step's reward for every step left (this one included).
            let left = self.task().horizon().saturating_sub(self.env.world().step_index()) + 1;
            -(terms(self.task()) as f64) * left as f64
        } else {
            true_reward(self.task(), self.env.reading(), self.config().camera.height / 2.0)
        };
        Ok(())
    }

    /// The current state in the task's layout, px.
    pub fn observation(&self) -> &[f64] {
        self.env.raw_state()
    }

    /// The last step's reward (0 after a reset).
    pub fn reward(&self) -> f64 {
        self.reward
    }

    /// The last step entered the lost state.
    pub fn terminated(&self) -> bool {
        self.terminated
    }

    /// The last step reached the horizon.
    pub fn truncated(&self) -> bool {
        self.truncated
    }

    /// The episode has ended (terminated or truncated).
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }

    /// The camera reading behind the state.
    pub fn reading(&self) -> &CameraReading {
        self.env.reading()
    }

    /// φ of the current state.
    pub fn features(&self) -> &[f64] {
        self.env.features()
    }

    /// The active entries of φ: one a block the task owns, in increasing order.
    pub fn active_features(&self, out: &mut Vec<i64>) {
        out.clear();
        out.extend(
            self.env
                .features()
                .iter()
                .enumerate()
                .filter(|(_, value)| **value != 0.0)
                .map(|(index, _)| index as i64),
        );
    }

    /// The step's errors and flags.
    pub fn info(&self) -> Info {
        let metrics = StepMetrics::of(self.env.reading());
        Info {
            distance_error: metrics.distance_error,
            radius_error: metrics.radius_error,
            in_view: metrics.all_in_view,
            lost: self.env.lost(),
            step: self.env.world().step_index(),
        }
    }
}

/// How many error terms the task's reward sums (the blocks it owns).
pub fn terms(task: Task) -> usize {
    Block::owned_by(task).len()
}

/// The true reward of an in-view step: minus the task's normalised tracking errors, each
/// clipped to 1 — the distance error in half image heights (`half_height`, px), the radius
/// error as `|ra_a − ra_i| / ra_i` — from the whole group's true position, as the evaluation
/// measures it.
pub fn true_reward(task: Task, reading: &CameraReading, half_height: f64) -> f64 {
    let mut cost = 0.0;
    for block in Block::owned_by(task) {
        cost += match block {
            Block::Distance => {
                let metrics = StepMetrics::of(reading);
                (metrics.distance_error / half_height.max(f64::MIN_POSITIVE)).min(1.0)
            }
            Block::Radius => {
                let ideal = reading.ra_i.max(f64::MIN_POSITIVE);
                ((reading.truth.ra_a - reading.ra_i).abs() / ideal).min(1.0)
            }
        };
    }
    -cost
}
