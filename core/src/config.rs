//! An experiment's settings: the method, the settings as a client gives them
//! ([`ExperimentConfig`], every field optional) and as they are run ([`ResolvedConfig`], every
//! unset field given the paper's default for the task, docs/method.md §7–8). [`crate::bounds`]
//! checks them; [`crate::experiment`] runs them.

use std::collections::BTreeMap;

use serde::{Deserialize, Deserializer, Serialize};

use crate::environment::LostReward;
use crate::features::FeatureConfig;
use crate::irl::{FeatureExpectation, Fusion, ProjectionStep, Selection};
use crate::learner::{Backend, Device, DqnConfig};
use crate::sim::WorldConfig;
use crate::task::Task;

/// How an experiment learns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Apprenticeship bootstrapping: IRL towards the fused sub-task feature expectations.
    Abs,
    /// Apprenticeship learning on demonstrations of the experiment's own task.
    Irl,
    /// Behavioural cloning on demonstrations of the experiment's own task.
    Bc,
}

impl Method {
    /// The method's name.
    pub fn name(self) -> &'static str {
        match self {
            Method::Abs => "abs",
            Method::Irl => "irl",
            Method::Bc => "bc",
        }
    }
}

/// An experiment's settings as given; unset fields take the paper's defaults for the task
/// ([`ExperimentConfig::resolve`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct ExperimentConfig {
    /// IRL iterations (paper: 16 for the primitive tasks, 50 for combined).
    pub irl_iterations: Option<usize>,
    /// DQN episodes per iteration (paper: 100).
    pub dqn_episodes: Option<usize>,
    /// DQN episodes of an iteration whose learner starts fresh: the first, and every one
    /// without a warm start (unset: `dqn_episodes`) [choice].
    pub first_dqn_episodes: Option<usize>,
    /// Stop once t ≤ ε (0.1).
    pub epsilon: Option<f64>,
    /// ABS fusion (mean, the paper's).
    pub fusion: Option<Fusion>,
    /// Hidden layers (paper: 100, 50; combined 300, 300).
    pub hidden: Option<Vec<usize>>,
    /// DQN trainings per iteration, the one that lowers t most kept (1).
    pub candidates: Option<usize>,
    /// Policy selection (`ensemble` on combined, `closest` on the primitive tasks).
    pub selection: Option<Selection>,
    /// The projection's step (`line`, Abbeel & Ng's; or `segment`).
    pub projection: Option<ProjectionStep>,
    /// What the learner is paid for the lost state (`linear`, w · φ as for every state;
    /// `worst`: no more than for the worst state in view; or `penalty`: a full range of the
    /// bin weights less than that).
    pub lost_reward: Option<LostReward>,
    /// Monte-Carlo rollouts per feature-expectation estimate (10) [choice].
    pub monte_carlo_episodes: Option<usize>,
    /// Roll a policy out again, `monte_carlo_episodes` at a time, until its μ's Monte-Carlo
    /// standard error (a norm) is at most this fraction of the iteration's t, the length of
    /// μ_E − μ̄ (unset: `monte_carlo_episodes` rollouts, whatever t is) [choice].
    pub monte_carlo_precision: Option<f64>,
    /// The most rollouts `monte_carlo_precision` may ask for (20 × `monte_carlo_episodes`, at
    /// most 10,000).
    pub monte_carlo_max_episodes: Option<usize>,
    /// Keep the DQN's weights, replay memory and ε across iterations (on; Algorithm 1
    /// initialises the DQN once).
    pub warm_start: Option<bool>,
    /// Which earlier learner a warm start continues from (`last`, Algorithm 1's; or `in-view`).
    pub warm_start_from: Option<WarmStartFrom>,
    /// Behavioural-cloning epochs (100).
    pub bc_epochs: Option<usize>,
    /// The remaining DQN settings (docs/method.md §8).
    pub dqn: Option<DqnConfig>,
    /// Feature bins.
    pub features: Option<FeatureConfig>,
    /// The world.
    pub world: Option<WorldConfig>,
    /// The learner backend (`native`, the default, or `tch`).
    pub backend: Option<Backend>,
    /// The device the tch backend trains on (`cpu`, `cuda`: any CUDA device, or `cuda:N`);
    /// unset, the worker's own.
    pub device: Option<Device>,
    /// Learn from a seeded subset of each demonstration set: this many of its episodes (a
    /// number: every set; an object from task to number: the sets of those tasks), unset: every
    /// episode ([`EpisodeBudget`]).
    pub demonstration_episodes: Option<EpisodeBudget>,
}

/// How many episodes of each demonstration set an experiment learns from: `demonstration_episodes`
/// as a number (`20`: twenty of every set) or per task (`{"climb": 5}`: five of each climb set,
/// the other sets whole).
///
/// Which episodes: the k-th set the experiment names (0-based, in its order; the service
/// orders an experiment's sets by id) gives up the
/// episodes [`chosen_episodes`](crate::demonstration::chosen_episodes) draws from the seed
/// `derive_seed(derive_seed(seed, 0xDE30), k)` of the experiment's seed, kept in the set's
/// order. The same seed, sets and budget choose the same episodes on every machine; a budget
/// larger than a set is refused, never silently cut.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(untagged)]
pub enum EpisodeBudget {
    /// The same number of every set.
    Each(usize),
    /// A number for the sets of each task named; the sets of other tasks whole.
    PerTask(BTreeMap<Task, usize>),
}

impl EpisodeBudget {
    /// How many episodes of a set of `task` to keep; `None`: all of them.
    pub fn for_task(&self, task: Task) -> Option<usize> {
        match self {
            EpisodeBudget::Each(count) => Some(*count),
            EpisodeBudget::PerTask(counts) => counts.get(&task).copied(),
        }
    }

    /// Every number it gives, with the field it comes from (for the bounds' messages).
    pub fn counts(&self) -> Vec<(String, usize)> {
        match self {
            EpisodeBudget::Each(count) => vec![("demonstration_episodes".to_owned(), *count)],
            EpisodeBudget::PerTask(counts) => counts
                .iter()
                .map(|(task, count)| (format!("demonstration_episodes.{task}"), *count))
                .collect(),
        }
    }
}

impl<'de> Deserialize<'de> for EpisodeBudget {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Given {
            Each(usize),
            PerTask(BTreeMap<Task, usize>),
        }
        Given::deserialize(deserializer)
            .map(|given| match given {
                Given::Each(count) => EpisodeBudget::Each(count),
                Given::PerTask(counts) => EpisodeBudget::PerTask(counts),
            })
            .map_err(|_| {
                serde::de::Error::custom(
                    "demonstration_episodes must be a whole number of episodes (every set) or an \
                     object from task (fixed-altitude, climb, descend, combined) to a whole number",
                )
            })
    }
}

/// The most rollouts one feature expectation may average (`monte_carlo_episodes`, and what
/// `monte_carlo_precision` may grow it to); [`crate::bounds`] checks both against it.
pub const MAX_ROLLOUTS: usize = 10_000;

/// Every setting of an experiment, resolved.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResolvedConfig {
    /// IRL iterations.
    pub irl_iterations: usize,
    /// DQN episodes per iteration.
    pub dqn_episodes: usize,
    /// DQN episodes of an iteration whose learner starts fresh, when not `dqn_episodes`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub first_dqn_episodes: Option<usize>,
    /// Stopping threshold on t.
    pub epsilon: f64,
    /// ABS fusion.
    pub fusion: Fusion,
    /// Hidden layers.
    pub hidden: Vec<usize>,
    /// Candidates per iteration.
    pub candidates: usize,
    /// Policy selection.
    pub selection: Selection,
    /// The projection's step (a config stored before it existed ran on the line).
    #[serde(default)]
    pub projection: ProjectionStep,
    /// What the learner is paid for the lost state (a config stored before it existed ran on
    /// `linear`).
    #[serde(default)]
    pub lost_reward: LostReward,
    /// Monte-Carlo rollouts.
    pub monte_carlo_episodes: usize,
    /// The standard error, as a fraction of t, that more rollouts are flown for (unset: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub monte_carlo_precision: Option<f64>,
    /// The most rollouts of one μ under `monte_carlo_precision` (unset: 20 ×
    /// `monte_carlo_episodes`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub monte_carlo_max_episodes: Option<usize>,
    /// Warm start across iterations.
    pub warm_start: bool,
    /// Which learner a warm start continues from (a config stored before the choice existed
    /// continued from the last).
    #[serde(default)]
    pub warm_start_from: WarmStartFrom,
    /// Behavioural-cloning epochs.
    pub bc_epochs: usize,
    /// DQN settings (its `hidden` and `episodes` mirror the fields above).
    pub dqn: DqnConfig,
    /// Feature bins.
    pub features: FeatureConfig,
    /// The world.
    pub world: WorldConfig,
    /// The learner backend.
    #[serde(default)]
    pub backend: Backend,
    /// The device asked of the tch backend, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<Device>,
    /// How many episodes of each set the experiment learns from; unset (and in a config stored
    /// before it existed): all of them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub demonstration_episodes: Option<EpisodeBudget>,
}

impl ExperimentConfig {
    /// Fill every unset field with the default for `task` (docs/method.md §7–8).
    pub fn resolve(&self, task: Task) -> ResolvedConfig {
        let primitive = task != Task::Combined;
        let hidden = self
            .hidden
            .clone()
            .unwrap_or_else(|| if primitive { vec![100, 50] } else { vec![300, 300] });
        let dqn_episodes = self.dqn_episodes.unwrap_or(100);
        let mut dqn = self.dqn.clone().unwrap_or_default();
        dqn.hidden.clone_from(&hidden);
        dqn.episodes = dqn_episodes;
        ResolvedConfig {
            irl_iterations: self.irl_iterations.unwrap_or(if primitive { 16 } else { 50 }),
            dqn_episodes,
            first_dqn_episodes: self.first_dqn_episodes,
            epsilon: self.epsilon.unwrap_or(0.1),
            fusion: self.fusion.unwrap_or_default(),
            hidden,
            candidates: self.candidates.unwrap_or(1).max(1),
            selection: self.selection.unwrap_or(Selection::default_for(task)),
            projection: self.projection.unwrap_or_default(),
            lost_reward: self.lost_reward.unwrap_or_default(),
            monte_carlo_episodes: self.monte_carlo_episodes.unwrap_or(10).max(1),
            monte_carlo_precision: self.monte_carlo_precision,
            monte_carlo_max_episodes: self.monte_carlo_max_episodes,
            warm_start: self.warm_start.unwrap_or(true),
            warm_start_from: self.warm_start_from.unwrap_or_default(),
            bc_epochs: self.bc_epochs.unwrap_or(100),
            dqn,
            features: self.features.unwrap_or_default(),
            world: self.world.unwrap_or_default(),
            backend: self.backend.unwrap_or_default(),
            device: self.device,
            demonstration_episodes: self.demonstration_episodes.clone(),
        }
    }
}

impl ResolvedConfig {
    /// DQN episodes iteration `index` trains: none for π⁽⁰⁾, `first_dqn_episodes` when its
    /// learner starts fresh (iteration 1, or every iteration without a warm start), else
    /// `dqn_episodes`.
    pub fn dqn_episodes_at(&self, index: usize) -> usize {
        match index {
            0 => 0,
            1 => self.first_dqn_episodes.unwrap_or(self.dqn_episodes),
            _ if !self.warm_start => self.first_dqn_episodes.unwrap_or(self.dqn_episodes),
            _ => self.dqn_episodes,
        }
    }

    /// The most rollouts one μ may take: `monte_carlo_episodes` without a precision, else
    /// `monte_carlo_max_episodes` (unset: 20 × `monte_carlo_episodes`, at most
    /// [`MAX_ROLLOUTS`]), never fewer than `monte_carlo_episodes`.
    pub fn most_rollouts(&self) -> usize {
        match self.monte_carlo_precision {
            None => self.monte_carlo_episodes,
            Some(_) => self
                .monte_carlo_max_episodes
                .unwrap_or(self.monte_carlo_episodes.saturating_mul(20).min(MAX_ROLLOUTS))
                .max(self.monte_carlo_episodes),
        }
    }

    /// Whether to fly `monte_carlo_episodes` more rollouts of a policy whose μ after `flown`
    /// rollouts is `mu`, at an iteration whose t is `margin`: while μ's standard error is above
    /// `monte_carlo_precision` × t and more stay within [`ResolvedConfig::most_rollouts`]; never
    /// without a precision or a positive, finite margin.
    pub fn wants_more_rollouts(&self, mu: &FeatureExpectation, flown: usize, margin: f64) -> bool {
        let Some(precision) = self.monte_carlo_precision else { return false };
        if flown + self.monte_carlo_episodes > self.most_rollouts()
            || !(margin.is_finite() && margin > 0.0)
        {
            return false;
        }
        mu.standard_error() > precision * margin
    }
}

/// Which earlier iteration's learner the next iteration warm-starts from.
///
/// A DQN step can collapse: from a learner whose policy tracked well, 100 episodes under the
/// next w give a policy that loses the UGVs in most rollouts, and every later iteration that
/// continues from it loses them too (docs/results.md "The tail"). Continuing from the last learner
/// whose policy kept the UGVs in view lets the loop try again from a learner that could. On the
/// validation flights of docs/results.md "The tail", with the segment step, the retries under the
/// same w collapsed again and seed 3 fell outside the bounds, so the last learner stays the
/// default.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum WarmStartFrom {
    /// The last iteration's learner, whatever its policy did (Algorithm 1; the default).
    #[default]
    Last,
    /// The latest learner whose policy's rollouts lost UGVs no more than the demonstrations
    /// did (the in-view test of [`closest_in_view`](crate::experiment::closest_in_view)); the latest learner until one has.
    InView,
}
