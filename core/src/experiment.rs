//! One experiment, end to end and in process: the apprenticeship-learning loop of SPEC §7 for
//! `irl` (composite demonstrations) and `abs` (fused sub-task demonstrations), or behavioural
//! cloning (`bc`) on the same network. The service will run the same steps as jobs; here they
//! run one after another on the calling thread.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::demonstration::DemonstrationSet;
use crate::environment::{LearningEnv, Normalisation};
use crate::features::{FeatureConfig, FeatureMap};
use crate::irl::{self, FeatureExpectation, Fusion, Projection, Selection};
use crate::learner::dqn::argmax;
use crate::learner::mlp::{Optimiser, Workspace};
use crate::learner::{Dqn, DqnConfig, Mlp};
use crate::policy::Policy;
use crate::random::{Rng, derive_seed};
use crate::sim::WorldConfig;
use crate::task::Task;
use crate::training::{EpisodeSeeds, TrainingCurve, policy_feature_expectation, train_dqn};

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
    /// Stop once t ≤ ε (0.1).
    pub epsilon: Option<f64>,
    /// ABS fusion (mean, the paper's).
    pub fusion: Option<Fusion>,
    /// Hidden layers (paper: 100, 50; combined 300, 300).
    pub hidden: Option<Vec<usize>>,
    /// DQN trainings per iteration, the one that lowers t most kept (1).
    pub candidates: Option<usize>,
    /// Policy selection (closest).
    pub selection: Option<Selection>,
    /// Monte-Carlo rollouts per feature-expectation estimate (10) [choice].
    pub monte_carlo_episodes: Option<usize>,
    /// Keep the DQN's weights, replay memory and ε across iterations (on; Algorithm 1
    /// initialises the DQN once).
    pub warm_start: Option<bool>,
    /// Behavioural-cloning epochs (100).
    pub bc_epochs: Option<usize>,
    /// The remaining DQN settings (SPEC §8).
    pub dqn: Option<DqnConfig>,
    /// Feature bins.
    pub features: Option<FeatureConfig>,
    /// The world.
    pub world: Option<WorldConfig>,
}

/// Every setting of an experiment, resolved.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResolvedConfig {
    /// IRL iterations.
    pub irl_iterations: usize,
    /// DQN episodes per iteration.
    pub dqn_episodes: usize,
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
    /// Monte-Carlo rollouts.
    pub monte_carlo_episodes: usize,
    /// Warm start across iterations.
    pub warm_start: bool,
    /// Behavioural-cloning epochs.
    pub bc_epochs: usize,
    /// DQN settings (its `hidden` and `episodes` mirror the fields above).
    pub dqn: DqnConfig,
    /// Feature bins.
    pub features: FeatureConfig,
    /// The world.
    pub world: WorldConfig,
}

impl ExperimentConfig {
    /// Fill every unset field with the default for `task` (SPEC §7–8).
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
            epsilon: self.epsilon.unwrap_or(0.1),
            fusion: self.fusion.unwrap_or_default(),
            hidden,
            candidates: self.candidates.unwrap_or(1).max(1),
            selection: self.selection.unwrap_or_default(),
            monte_carlo_episodes: self.monte_carlo_episodes.unwrap_or(10).max(1),
            warm_start: self.warm_start.unwrap_or(true),
            bc_epochs: self.bc_epochs.unwrap_or(100),
            dqn,
            features: self.features.unwrap_or_default(),
            world: self.world.unwrap_or_default(),
        }
    }
}

/// What is wrong with an experiment before it starts.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// No demonstrations given.
    #[error("the experiment needs demonstrations")]
    NoDemonstrations,
    /// `irl` or `bc` given demonstrations of another task.
    #[error("{method} on {task} needs {task} demonstrations, but a {found} set was given")]
    WrongTask {
        /// The method.
        method: &'static str,
        /// The experiment's task.
        task: Task,
        /// The demonstrations' task.
        found: Task,
    },
    /// `abs` asked for a primitive task.
    #[error("abs learns the combined task from sub-task demonstrations; use irl for {0}")]
    AbsNotCombined(Task),
    /// The sub-task demonstrations do not cover the composite task.
    #[error(transparent)]
    Fusion(#[from] irl::FusionError),
    /// A setting out of range.
    #[error("invalid config: {0}")]
    Config(String),
}

/// One iteration of the loop, as recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IterationRecord {
    /// 0 for the random policy π⁽⁰⁾, then 1, 2, ...
    pub index: usize,
    /// t after this iteration: ‖μ_E − μ̄⁽ⁱ⁾‖₂ (non-increasing).
    pub t: f64,
    /// The reward weights w⁽ⁱ⁾ this iteration trained for (unit norm; empty for π⁽⁰⁾).
    pub w: Vec<f64>,
    /// μ⁽ⁱ⁾ of the iteration's policy.
    pub mu: Vec<f64>,
    /// Per-entry spread of the μ estimate.
    pub mu_std: Vec<f64>,
    /// The DQN's training curve.
    pub dqn: TrainingCurve,
    /// Wall seconds of the iteration.
    pub seconds: f64,
}

/// A progress report, sent after every iteration.
#[derive(Debug, Clone, PartialEq)]
pub struct Progress {
    /// Iterations done (0 after π⁽⁰⁾).
    pub iteration: usize,
    /// Iterations planned.
    pub iterations: usize,
    /// Current t.
    pub t: f64,
    /// Seconds since the start.
    pub elapsed: f64,
}

/// Everything an experiment produces.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// The method.
    pub method: Method,
    /// The task.
    pub task: Task,
    /// The resolved settings.
    pub config: ResolvedConfig,
    /// μ_E (or μ_E^Primitive); empty for bc.
    pub expert: Vec<f64>,
    /// The loop's iterations, π⁽⁰⁾ first; empty for bc.
    pub iterations: Vec<IterationRecord>,
    /// Index into `iterations` of the deployed policy (closest μ, or the mixture's largest
    /// weight).
    pub selected: usize,
    /// The mixture's weights over `iterations`, with `Selection::Mixture`.
    pub mixture: Option<Vec<f64>>,
    /// The deployed policy.
    pub policy: Policy,
    /// Every iteration's policy network (for mixtures and inspection).
    pub networks: Vec<Mlp>,
    /// Wall seconds.
    pub seconds: f64,
}

fn check_task(method: Method, task: Task, sets: &[&DemonstrationSet]) -> Result<(), Error> {
    if sets.is_empty() {
        return Err(Error::NoDemonstrations);
    }
    match method {
        Method::Abs => {
            if task != Task::Combined {
                return Err(Error::AbsNotCombined(task));
            }
        }
        Method::Irl | Method::Bc => {
            if let Some(set) = sets.iter().find(|set| set.task != task) {
                return Err(Error::WrongTask { method: method.name(), task, found: set.task });
            }
        }
    }
    Ok(())
}

/// The expert feature expectation an experiment aims at.
pub fn expert_target(
    method: Method,
    task: Task,
    sets: &[&DemonstrationSet],
    map: &FeatureMap,
    fusion: Fusion,
    discount: f64,
) -> Result<Vec<f64>, Error> {
    check_task(method, task, sets)?;
    match method {
        Method::Abs => {
            let parts: Vec<(Task, FeatureExpectation)> = sets
                .iter()
                .map(|set| (set.task, irl::expert_feature_expectation(set, map, discount)))
                .collect();
            Ok(irl::fuse(&parts, map, fusion, discount)?)
        }
        Method::Irl | Method::Bc => {
            // Several sets of the same task count as one: their episodes pooled.
            let mut pooled = sets[0].clone();
            for set in &sets[1..] {
                pooled.episodes.extend(set.episodes.iter().cloned());
            }
            Ok(irl::expert_feature_expectation(&pooled, map, discount).mean)
        }
    }
}

fn network_sizes(task: Task, hidden: &[usize]) -> Vec<usize> {
    let mut sizes = vec![task.state_width()];
    sizes.extend_from_slice(hidden);
    sizes.push(task.action_count());
    sizes
}

fn validate(config: &ResolvedConfig) -> Result<(), Error> {
    if config.hidden.is_empty() || config.hidden.contains(&0) {
        return Err(Error::Config(format!(
            "hidden layers must be positive, got {:?}",
            config.hidden
        )));
    }
    if config.dqn.batch_size == 0 || config.dqn.replay_capacity < config.dqn.batch_size {
        return Err(Error::Config("the replay memory must hold at least one batch".into()));
    }
    if !(0.0..1.0).contains(&config.dqn.discount) {
        return Err(Error::Config(format!(
            "discount must be in [0, 1), got {}",
            config.dqn.discount
        )));
    }
    Ok(())
}

/// Run one experiment to the end. `progress` hears about every iteration.
pub fn run(
    method: Method,
    task: Task,
    sets: &[&DemonstrationSet],
    config: &ExperimentConfig,
    seed: u64,
    progress: &mut dyn FnMut(&Progress),
) -> Result<Outcome, Error> {
    let config = config.resolve(task);
    validate(&config)?;
    let started = Instant::now();
    let map = FeatureMap::new(config.features, config.world.camera.height);
    let discount = config.dqn.discount;
    if method == Method::Bc {
        check_task(method, task, sets)?;
        let policy = behavioural_cloning(task, sets, &config, seed);
        return Ok(Outcome {
            method,
            task,
            networks: vec![policy.network.clone()],
            policy,
            expert: Vec::new(),
            iterations: Vec::new(),
            selected: 0,
            mixture: None,
            seconds: started.elapsed().as_secs_f64(),
            config,
        });
    }
    let expert = expert_target(method, task, sets, &map, config.fusion, discount)?;
    let seeds = EpisodeSeeds::new(seed);
    let mut rng = Rng::new(derive_seed(seed, 0x1EA2));
    let mut env = LearningEnv::new(task, config.world, map, discount);
    let sizes = network_sizes(task, &config.hidden);
    let mut dqn = Dqn::new(config.dqn.clone(), &sizes, &mut rng);
    let mut epsilon = config.dqn.epsilon_start;

    // π⁽⁰⁾: uniformly random actions.
    let iteration_start = Instant::now();
    let actions = task.action_count();
    let mut random_rng = Rng::new(derive_seed(seed, 0x2A4D));
    let initial = policy_feature_expectation(
        &mut env,
        &mut |_| random_rng.below(actions),
        config.monte_carlo_episodes,
        discount,
        &|rollout| seeds.rollout(0, rollout),
    );
    let mut projection = Projection::start(expert.clone(), &initial.mean);
    let mut iterations = vec![IterationRecord {
        index: 0,
        t: projection.margin,
        w: Vec::new(),
        mu: initial.mean,
        mu_std: initial.std,
        dqn: TrainingCurve::default(),
        seconds: iteration_start.elapsed().as_secs_f64(),
    }];
    let mut networks = vec![dqn.network().clone()];
    progress(&Progress {
        iteration: 0,
        iterations: config.irl_iterations,
        t: projection.margin,
        elapsed: started.elapsed().as_secs_f64(),
    });

    for index in 1..=config.irl_iterations {
        if projection.margin <= config.epsilon {
            break;
        }
        let iteration_start = Instant::now();
        let weights = projection.unit_weights();
        env.set_weights(&weights);
        if !config.warm_start {
            dqn = Dqn::new(config.dqn.clone(), &sizes, &mut rng);
            epsilon = config.dqn.epsilon_start;
        }
        // K candidates from the same start; keep the one whose μ lowers t most. One candidate
        // trains in place; more train on copies.
        let mut train_candidate = |trial: &mut Dqn, candidate: usize| {
            let mut trial_epsilon = epsilon;
            let mut trial_rng =
                Rng::new(derive_seed(seed, ((index as u64) << 16) | candidate as u64));
            let curve = train_dqn(
                trial,
                &mut env,
                config.dqn_episodes,
                &mut trial_epsilon,
                &|episode| seeds.training(index, episode + candidate * 1_000_000),
                &mut trial_rng,
            );
            let mu = policy_feature_expectation(
                &mut env,
                &mut |state| trial.greedy(state),
                config.monte_carlo_episodes,
                discount,
                &|rollout| seeds.rollout(index, rollout),
            );
            let mut trial_projection = projection.clone();
            trial_projection.update(&mu.mean);
            (trial_projection.margin, trial_epsilon, curve, mu)
        };
        let (curve, mu) = if config.candidates == 1 {
            let (_, trial_epsilon, curve, mu) = train_candidate(&mut dqn, 0);
            epsilon = trial_epsilon;
            (curve, mu)
        } else {
            let mut best: Option<(f64, Dqn, f64, TrainingCurve, FeatureExpectation)> = None;
            for candidate in 0..config.candidates {
                let mut trial = dqn.clone();
                let (margin, trial_epsilon, curve, mu) = train_candidate(&mut trial, candidate);
                if best.as_ref().is_none_or(|(best_margin, ..)| margin < *best_margin) {
                    best = Some((margin, trial, trial_epsilon, curve, mu));
                }
            }
            let Some((_, chosen, chosen_epsilon, curve, mu)) = best else { break };
            dqn = chosen;
            epsilon = chosen_epsilon;
            (curve, mu)
        };
        projection.update(&mu.mean);
        networks.push(dqn.network().clone());
        iterations.push(IterationRecord {
            index,
            t: projection.margin,
            w: weights,
            mu: mu.mean,
            mu_std: mu.std,
            dqn: curve,
            seconds: iteration_start.elapsed().as_secs_f64(),
        });
        progress(&Progress {
            iteration: index,
            iterations: config.irl_iterations,
            t: projection.margin,
            elapsed: started.elapsed().as_secs_f64(),
        });
    }

    // Select among the learned policies (π⁽⁰⁾ is random and never deployed).
    let learned: Vec<Vec<f64>> =
        iterations.iter().skip(1).map(|record| record.mu.clone()).collect();
    let (selected, mixture) = match config.selection {
        Selection::Closest => (irl::closest(&expert, &learned).map_or(0, |i| i + 1), None),
        Selection::Mixture => {
            let lambda = irl::mixture(&expert, &learned);
            let largest = lambda
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .map_or(0, |(i, _)| i + 1);
            let mut full = vec![0.0];
            full.extend(lambda);
            (largest, Some(full))
        }
    };
    let policy = Policy {
        task,
        network: networks[selected].clone(),
        normalisation: env.normalisation().clone(),
        provenance: serde_json::json!({
            "method": method.name(), "task": task.name(), "seed": seed, "iteration": selected,
            "fusion": (method == Method::Abs).then(|| config.fusion.name()),
        }),
    };
    Ok(Outcome {
        method,
        task,
        expert,
        iterations,
        selected,
        mixture,
        policy,
        networks,
        seconds: started.elapsed().as_secs_f64(),
        config,
    })
}

/// Behavioural cloning: the same network, trained with softmax cross-entropy to predict the
/// demonstrated actions from the normalised states.
pub fn behavioural_cloning(
    task: Task,
    sets: &[&DemonstrationSet],
    config: &ResolvedConfig,
    seed: u64,
) -> Policy {
    let normalisation = Normalisation::for_task(task, &config.world);
    let width = task.state_width();
    let actions = task.action_count();
    let mut inputs: Vec<f32> = Vec::new();
    let mut labels: Vec<usize> = Vec::new();
    let mut row = vec![0.0f32; width];
    for set in sets {
        for episode in &set.episodes {
            for (state, action) in episode.states.iter().zip(&episode.actions) {
                normalisation.apply(state, &mut row);
                inputs.extend_from_slice(&row);
                labels.push(*action as usize);
            }
        }
    }
    let mut rng = Rng::new(derive_seed(seed, 0xBC));
    let mut network = Mlp::new(&network_sizes(task, &config.hidden), &mut rng);
    // Behavioural cloning learns faster than the DQN's 0.00025 allows; 1e-3 is Adam's default.
    let mut optimiser = Optimiser::new(config.dqn.optimiser, 1e-3, &network);
    let batch = config.dqn.batch_size.max(1);
    let mut workspace = Workspace::new(&network, batch);
    let mut batch_inputs = vec![0.0f32; batch * width];
    let mut gradient = vec![0.0f32; batch * actions];
    let samples = labels.len();
    if samples == 0 {
        return Policy {
            task,
            network,
            normalisation,
            provenance: serde_json::json!({"method": "bc"}),
        };
    }
    let mut order: Vec<usize> = (0..samples).collect();
    for _ in 0..config.bc_epochs {
        for i in (1..samples).rev() {
            order.swap(i, rng.below(i + 1));
        }
        for chunk in order.chunks(batch) {
            let rows = chunk.len();
            for (slot, &sample) in chunk.iter().enumerate() {
                batch_inputs[slot * width..(slot + 1) * width]
                    .copy_from_slice(&inputs[sample * width..(sample + 1) * width]);
            }
            let logits = network.forward(&batch_inputs[..rows * width], rows, &mut workspace);
            for (slot, &sample) in chunk.iter().enumerate() {
                let values = &logits[slot * actions..(slot + 1) * actions];
                let top = values.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let total: f32 = values.iter().map(|v| (v - top).exp()).sum();
                for action in 0..actions {
                    let probability = (values[action] - top).exp() / total;
                    let target = if action == labels[sample] { 1.0 } else { 0.0 };
                    gradient[slot * actions + action] = (probability - target) / rows as f32;
                }
            }
            network.backward(
                &batch_inputs[..rows * width],
                rows,
                &gradient[..rows * actions],
                &mut workspace,
            );
            optimiser.step(&mut network, &workspace.gradient);
        }
    }
    Policy {
        task,
        network,
        normalisation,
        provenance: serde_json::json!({"method": "bc", "task": task.name(), "seed": seed, "epochs": config.bc_epochs}),
    }
}

/// Fraction of a set's steps where `policy` picks the demonstrated action.
pub fn accuracy(policy: &Policy, set: &DemonstrationSet) -> f64 {
    let mut workspace = Workspace::new(&policy.network, 1);
    let mut input = vec![0.0f32; set.task.state_width()];
    let (mut right, mut total) = (0usize, 0usize);
    for episode in &set.episodes {
        for (state, action) in episode.states.iter().zip(&episode.actions) {
            policy.normalisation.apply(state, &mut input);
            let chosen = argmax(policy.network.forward(&input, 1, &mut workspace));
            right += usize::from(chosen as i64 == *action);
            total += 1;
        }
    }
    right as f64 / total.max(1) as f64
}
