//! One experiment, end to end and in process: the apprenticeship-learning loop of docs/method.md §7
//! for `irl` (composite demonstrations) and `abs` (fused sub-task demonstrations), or behavioural
//! cloning (`bc`) on the same network. The service will run the same steps as jobs; here they
//! run one after another on the calling thread.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::cancel::{Cancel, Cancelled};
use crate::convergence::{IterationConvergence, Summary};
use crate::demonstration::DemonstrationSet;
use crate::environment::{LearningEnv, LostReward, Normalisation};
use crate::features::FeatureMap;
use crate::irl::{self, FeatureExpectation, Fusion, Norm, Projection, Selection};
use crate::learner::dqn::argmax;
use crate::learner::mlp::{Optimiser, Workspace};
use crate::learner::{Backend, Dqn, Learner, Mlp};
use crate::policy::Policy;
use crate::random::{Rng, derive_seed};
use crate::sim::ScenarioChoice;
use crate::task::Task;
use crate::training::{
    EpisodeSeeds, TrainingCurve, feature_expectations_by_kind, policy_feature_expectation,
    policy_feature_sums, train_dqn,
};

pub use crate::config::{EpisodeBudget, ExperimentConfig, Method, ResolvedConfig, WarmStartFrom};

impl ResolvedConfig {
    /// The learner this process runs the experiment's training on, or why it cannot.
    pub fn learner(&self) -> Result<Learner, Error> {
        Learner::resolve(self.backend, self.device)
            .map_err(|message| Error::Config(format!("backend: {message}")))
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
    /// A setting out of range (the message names the field).
    #[error("{0}")]
    Config(String),
    /// `demonstration_episodes` asks for more episodes than a set has.
    #[error(
        "demonstration_episodes asks for {asked} episodes of set {position} ({task}, \"{name}\"), which has {has}"
    )]
    BudgetOverSet {
        /// The set's place in the experiment's list (0-based).
        position: usize,
        /// Its name.
        name: String,
        /// Its task.
        task: Task,
        /// Episodes asked for.
        asked: usize,
        /// Episodes it has.
        has: usize,
    },
}

/// Which episodes of each set `config.demonstration_episodes` keeps for an experiment of
/// `seed`: for each set named, in order, `None` (all of them) or the indices kept
/// ([`EpisodeBudget`]).
pub fn chosen_episodes(
    sets: &[&DemonstrationSet],
    config: &ResolvedConfig,
    seed: u64,
) -> Result<Vec<Option<Vec<usize>>>, Error> {
    let stream = derive_seed(seed, 0xDE30);
    sets.iter()
        .enumerate()
        .map(|(position, set)| {
            let Some(asked) =
                config.demonstration_episodes.as_ref().and_then(|b| b.for_task(set.task))
            else {
                return Ok(None);
            };
            let has = set.episodes.len();
            crate::demonstration::chosen_episodes(has, asked, derive_seed(stream, position as u64))
                .map(Some)
                .ok_or_else(|| Error::BudgetOverSet {
                    position,
                    name: set.name.clone(),
                    task: set.task,
                    asked,
                    has,
                })
        })
        .collect()
}

/// The sets an experiment of `seed` learns from: each set named, cut to the episodes
/// `config.demonstration_episodes` keeps (borrowed whole when it keeps them all).
pub fn budgeted<'a>(
    sets: &[&'a DemonstrationSet],
    config: &ResolvedConfig,
    seed: u64,
) -> Result<Vec<std::borrow::Cow<'a, DemonstrationSet>>, Error> {
    let chosen = chosen_episodes(sets, config, seed)?;
    Ok(sets
        .iter()
        .zip(chosen)
        .map(|(set, chosen)| match chosen {
            None => std::borrow::Cow::Borrowed(*set),
            Some(indices) => std::borrow::Cow::Owned(set.with_episodes(&indices)),
        })
        .collect())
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
    /// With `selection = "worst-kind"` on the combined task: μ of the policy on each kind of
    /// combined sequence ([`crate::sim::sequence_kinds`]), from rollouts stratified over them
    /// ([`STRATIFIED_ROLLOUTS_PER_KIND`] of each kind); empty otherwise and for π⁽⁰⁾.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub mu_by_kind: Vec<Vec<f64>>,
    /// The DQN's training curve.
    pub dqn: TrainingCurve,
    /// Wall seconds of the iteration.
    pub seconds: f64,
    /// The Monte-Carlo rollouts `mu` averages (0 in a record made before they were kept).
    #[serde(default)]
    pub rollouts: usize,
    /// What computed it.
    #[serde(flatten)]
    pub compute: Compute,
}

/// The learner backend and compute kernel a result came from: the same seed gives the same
/// bytes only on the same backend and kernel.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Compute {
    /// The learner backend (`native`, `tch`).
    #[serde(default)]
    pub backend: String,
    /// The kernel (`avx512`, `portable` for native; the device's kind, `cpu` or `cuda`, for
    /// tch).
    #[serde(default)]
    pub kernel: String,
}

impl Compute {
    /// What `learner` computes on, on this thread.
    pub fn of(learner: Learner) -> Compute {
        Compute { backend: learner.backend().name().to_owned(), kernel: learner.kernel() }
    }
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
    /// With `Selection::Ensemble`, the iterations whose networks the deployed policy sums,
    /// `selected` first; else empty.
    pub members: Vec<usize>,
    /// The deployed policy.
    pub policy: Policy,
    /// Every iteration's policy network (for mixtures and inspection).
    pub networks: Vec<Mlp>,
    /// Wall seconds.
    pub seconds: f64,
    /// Of them, training (the DQN's episodes, or behavioural cloning's epochs).
    pub training_seconds: f64,
    /// Of them, the Monte-Carlo rollouts of μ.
    pub rollout_seconds: f64,
    /// How the loop converged (nothing learned for bc).
    pub convergence: Summary,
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

/// A task's network: its state width, the hidden layers, its action count.
pub fn network_sizes(task: Task, hidden: &[usize]) -> Vec<usize> {
    let mut sizes = vec![task.state_width()];
    sizes.extend_from_slice(hidden);
    sizes.push(task.action_count());
    sizes
}

fn validate(config: &ResolvedConfig) -> Result<(), Error> {
    crate::bounds::check(config).map_err(|error| Error::Config(error.to_string()))
}

/// Behavioural cloning trains on the native learner only.
fn check_method_backend(method: Method, config: &ResolvedConfig) -> Result<(), Error> {
    if method == Method::Bc && config.backend != Backend::Native {
        return Err(Error::Config(format!(
            "backend: behavioural cloning runs on the native backend, not {}",
            config.backend
        )));
    }
    Ok(())
}

/// Check an experiment's settings alone, before any demonstration is read: every number in
/// range, and a backend the method trains on.
pub fn check_config(method: Method, config: &ResolvedConfig) -> Result<(), Error> {
    validate(config)?;
    check_method_backend(method, config)
}

/// What the μ_E of [`prepare`] depends on besides the sets themselves, as a key: two
/// experiments with equal keys over the same sets aim at the same μ_E, whatever else their
/// settings say (a sweep over `dqn_episodes` prepares its target once). With a
/// `demonstration_episodes` budget the seed chooses the episodes, so it is part of the key.
pub fn target_key(method: Method, task: Task, config: &ResolvedConfig, seed: u64) -> String {
    let fusion = if method == Method::Abs { Some(config.fusion) } else { None };
    let budget = config.demonstration_episodes.as_ref().map(|budget| (budget, seed));
    serde_json::json!([
        method,
        task,
        config.features,
        config.world.camera.height,
        fusion,
        config.dqn.discount,
        budget,
    ])
    .to_string()
}

/// Check an experiment of `seed` before it starts — settings in range, demonstrations that fit
/// the method, task and budget — and compute the μ_E it aims at (for bc, that of its
/// demonstrations), over the episodes its `demonstration_episodes` keeps.
pub fn prepare(
    method: Method,
    task: Task,
    sets: &[&DemonstrationSet],
    config: &ResolvedConfig,
    seed: u64,
) -> Result<Vec<f64>, Error> {
    check_config(method, config)?;
    check_task(method, task, sets)?;
    let kept = budgeted(sets, config, seed)?;
    let kept: Vec<&DemonstrationSet> = kept.iter().map(|set| set.as_ref()).collect();
    let map = FeatureMap::new(config.features, config.world.camera.height);
    expert_target(method, task, &kept, &map, config.fusion, config.dqn.discount)
}

/// One iteration's work order: everything it takes to run it anywhere, besides the learner
/// state it warm-starts from. Iteration 0 estimates μ of the uniformly random policy π⁽⁰⁾ and
/// trains nothing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IterationJob {
    /// The task.
    pub task: Task,
    /// The experiment's resolved settings.
    pub config: ResolvedConfig,
    /// The experiment's seed.
    pub seed: u64,
    /// The iteration (0 for π⁽⁰⁾).
    pub index: usize,
    /// Which of the iteration's candidates (0-based).
    pub candidate: usize,
    /// Reward weights w⁽ⁱ⁾ (unit norm; empty for iteration 0).
    pub weights: Vec<f64>,
    /// ε at the start of the iteration.
    pub epsilon: f64,
    /// t before the iteration, the length of μ_E − μ̄ that `weights` points along (0 for
    /// iteration 0, and in a job made before it was sent): `monte_carlo_precision` rolls out
    /// until μ's standard error is that fraction of it.
    #[serde(default)]
    pub margin: f64,
}

/// What one iteration produced.
#[derive(Debug, Clone)]
pub struct IterationOutput {
    /// μ of the trained policy, by Monte Carlo.
    pub mu: FeatureExpectation,
    /// μ of the trained policy on each kind of combined sequence, when the job's selection
    /// asks for it ([`IterationRecord::mu_by_kind`]).
    pub mu_by_kind: Vec<Vec<f64>>,
    /// The DQN's training curve.
    pub curve: TrainingCurve,
    /// ε after the iteration.
    pub epsilon: f64,
    /// The learner after training; its online network is the iteration's policy.
    pub dqn: Dqn,
    /// Wall seconds spent training the DQN.
    pub training_seconds: f64,
    /// Wall seconds spent on the Monte-Carlo rollouts of μ.
    pub rollout_seconds: f64,
}

/// The learner an experiment starts from at iteration `index` without a warm start.
pub fn fresh_learner(task: Task, config: &ResolvedConfig, seed: u64, index: usize) -> Dqn {
    Dqn::from_network(config.dqn.clone(), fresh_network(task, config, seed, index))
}

/// The network of [`fresh_learner`]; also what a warm start mixes in below
/// `dqn.warm_start_keep` 1.
fn fresh_network(task: Task, config: &ResolvedConfig, seed: u64, index: usize) -> Mlp {
    let base = derive_seed(seed, 0x1EA2);
    let mut rng = Rng::new(if index <= 1 { base } else { derive_seed(base, index as u64) });
    Mlp::new(&network_sizes(task, &config.hidden), &mut rng)
}

/// Run one iteration: train the DQN (warm-started from `warm`, or fresh) for the reward
/// `w · φ`, then estimate its policy's μ. The same job and learner state give the same output,
/// bit for bit, wherever it runs. `cancel` is checked before every DQN episode and rollout.
pub fn run_iteration(
    job: &IterationJob,
    warm: Option<Dqn>,
    learner: Learner,
    cancel: &Cancel,
) -> Result<IterationOutput, Cancelled> {
    let config = &job.config;
    let discount = config.dqn.discount;
    let map = FeatureMap::new(config.features, config.world.camera.height);
    let mut env = LearningEnv::new(job.task, config.world, map, discount);
    let seeds = EpisodeSeeds::new(job.seed);
    let index = job.index;
    let keep = config.dqn.warm_start_keep;
    let mut dqn = match warm {
        Some(warm) if index > 0 && keep < 1.0 => {
            warm.shrunk_towards(&fresh_network(job.task, config, job.seed, index), keep)
        }
        Some(warm) => warm,
        None => fresh_learner(job.task, config, job.seed, index),
    }
    .on(learner);
    if index == 0 {
        let actions = job.task.action_count();
        let mut random_rng = Rng::new(derive_seed(job.seed, 0x2A4D));
        let rollouts = Instant::now();
        let mu = policy_feature_expectation(
            &mut env,
            &mut |_| random_rng.below(actions),
            config.monte_carlo_episodes,
            discount,
            &|rollout| seeds.rollout(0, rollout),
            cancel,
        )?;
        return Ok(IterationOutput {
            mu,
            mu_by_kind: Vec::new(),
            curve: TrainingCurve::default(),
            epsilon: job.epsilon,
            dqn,
            training_seconds: 0.0,
            rollout_seconds: rollouts.elapsed().as_secs_f64(),
        });
    }
    let weights = config.lost_reward.learner_weights(&job.weights, env.feature_map(), job.task);
    env.set_weights(&weights);
    let candidate = job.candidate;
    let mut epsilon = job.epsilon;
    let mut rng = Rng::new(derive_seed(job.seed, ((index as u64) << 16) | candidate as u64));
    let training = Instant::now();
    let curve = train_dqn(
        &mut dqn,
        &mut env,
        config.dqn_episodes_at(index),
        &mut epsilon,
        &|episode| seeds.training(index, episode + candidate * 1_000_000),
        &mut rng,
        cancel,
    )?;
    let training_seconds = training.elapsed().as_secs_f64();
    let rollouts = Instant::now();
    let mu = precise_feature_expectation(&mut env, &mut |state| dqn.greedy(state), job, cancel)?;
    let mu_by_kind = if stratifies(job.task, config) {
        feature_expectations_by_kind(
            &mut env,
            &mut |state| dqn.greedy(state),
            &config.world.scenario,
            STRATIFIED_ROLLOUTS_PER_KIND,
            discount,
            &seeds,
            cancel,
        )?
    } else {
        Vec::new()
    };
    let rollout_seconds = rollouts.elapsed().as_secs_f64();
    Ok(IterationOutput { mu, mu_by_kind, curve, epsilon, dqn, training_seconds, rollout_seconds })
}

/// μ of an iteration's policy: `monte_carlo_episodes` rollouts, then as many again while
/// [`ResolvedConfig::wants_more_rollouts`] asks for them (each rollout's world from the
/// iteration's rollout seeds, so the first rollouts are the same with or without more).
fn precise_feature_expectation(
    env: &mut LearningEnv,
    policy: &mut dyn FnMut(&[f32]) -> usize,
    job: &IterationJob,
    cancel: &Cancel,
) -> Result<FeatureExpectation, Cancelled> {
    let config = &job.config;
    let seeds = EpisodeSeeds::new(job.seed);
    let discount = config.dqn.discount;
    let dimension = env.feature_map().dimension();
    let mut sums = Vec::new();
    let mut flown = 0;
    loop {
        let first = flown;
        let world = |rollout| (seeds.rollout(job.index, first + rollout), ScenarioChoice::Random);
        sums.extend(policy_feature_sums(
            env,
            policy,
            config.monte_carlo_episodes,
            discount,
            &world,
            cancel,
        )?);
        flown += config.monte_carlo_episodes;
        let mu = FeatureExpectation::from_sums(&sums, dimension);
        if !config.wants_more_rollouts(&mu, flown, job.margin) {
            return Ok(mu);
        }
    }
}

/// Rollouts of each kind of combined sequence an iteration's policy flies for
/// `selection = "worst-kind"` (four kinds under the default bounds: 16 rollouts).
pub const STRATIFIED_ROLLOUTS_PER_KIND: usize = 4;

/// Whether an iteration (after π⁽⁰⁾) of `task` under `config` flies the stratified rollouts:
/// on the combined task with `selection = "worst-kind"`.
pub fn stratifies(task: Task, config: &ResolvedConfig) -> bool {
    task == Task::Combined && config.selection == Selection::WorstKind
}

/// The apprenticeship-learning loop of docs/method.md §7 as a state machine: it hands out
/// iteration jobs and takes their results, so the same loop runs in process ([`run`]) or as jobs
/// on workers, and can be rebuilt from its stored records after a restart ([`Apprenticeship::resume`]).
#[derive(Debug, Clone)]
pub struct Apprenticeship {
    method: Method,
    task: Task,
    config: ResolvedConfig,
    seed: u64,
    expert: Vec<f64>,
    projection: Option<Projection>,
    iterations: Vec<IterationRecord>,
    /// Iterations recorded, including any before a [`Apprenticeship::restore`] (whose records
    /// the restored loop does not hold).
    recorded: usize,
    epsilon: f64,
    /// The iteration whose learner the next one warm-starts from, and whether its policy
    /// passed the in-view test.
    learner: Option<(usize, bool)>,
    /// The convergence figures so far (none when restored from a checkpoint stored before
    /// they existed).
    convergence: Option<Summary>,
}

/// What the loop needs to hand out its next job without its records: the projection's state, ε
/// and how many iterations are recorded. Stored once per iteration, so a coordinator moves an
/// experiment on without reading back every iteration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    /// The projection after the last recorded iteration (none before π⁽⁰⁾).
    pub projection: Option<Projection>,
    /// ε for the next iteration.
    pub epsilon: f64,
    /// Iterations recorded.
    pub recorded: usize,
    /// The iteration whose learner the next one warm-starts from, and whether its policy passed
    /// the in-view test (none, in a checkpoint stored before the choice existed: the last
    /// recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learner: Option<(usize, bool)>,
    /// The convergence figures of the iterations recorded (none in a checkpoint stored before
    /// they existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub convergence: Option<Summary>,
}

impl Apprenticeship {
    /// A loop for `method` (abs or irl) on `task`, aiming at the demonstrations' μ_E.
    pub fn new(
        method: Method,
        task: Task,
        sets: &[&DemonstrationSet],
        config: &ResolvedConfig,
        seed: u64,
    ) -> Result<Apprenticeship, Error> {
        if method == Method::Bc {
            return Err(Error::Config("behavioural cloning has no apprenticeship loop".into()));
        }
        let expert = prepare(method, task, sets, config, seed)?;
        Ok(Apprenticeship::resume(method, task, config.clone(), seed, expert, Vec::new()))
    }

    /// The loop rebuilt from μ_E and the iterations recorded so far (in order, π⁽⁰⁾ first).
    pub fn resume(
        method: Method,
        task: Task,
        config: ResolvedConfig,
        seed: u64,
        expert: Vec<f64>,
        iterations: Vec<IterationRecord>,
    ) -> Apprenticeship {
        let mut projection: Option<Projection> = None;
        let mut epsilon = config.dqn.epsilon_start;
        let mut learner = None;
        let mut convergence = Summary::default();
        for record in &iterations {
            if record.index > 0 {
                convergence.push(&iteration_convergence(task, &config, &expert, record));
            }
            match projection.as_mut() {
                None => projection = Some(Projection::start(expert.clone(), &record.mu)),
                Some(projection) => projection.update(&record.mu, config.projection),
            }
            epsilon = next_epsilon(&config, &record.dqn, epsilon);
            learner = next_learner(task, &config, &expert, learner, record.index, &record.mu);
        }
        let checkpoint = Checkpoint {
            projection,
            epsilon,
            recorded: iterations.len(),
            learner,
            convergence: Some(convergence),
        };
        let mut restored = Apprenticeship::restore(method, task, config, seed, expert, checkpoint);
        restored.iterations = iterations;
        restored
    }

    /// The loop's state after its last recorded iteration.
    pub fn checkpoint(&self) -> Checkpoint {
        Checkpoint {
            projection: self.projection.clone(),
            epsilon: self.epsilon,
            recorded: self.recorded,
            learner: self.learner,
            convergence: self.convergence,
        }
    }

    /// The loop rebuilt from a [`Checkpoint`]: it hands out the same jobs, ranks candidates and
    /// records the same way as the loop that made the checkpoint, but holds no earlier records,
    /// so [`Apprenticeship::select`] needs a loop rebuilt with [`Apprenticeship::resume`].
    pub fn restore(
        method: Method,
        task: Task,
        config: ResolvedConfig,
        seed: u64,
        expert: Vec<f64>,
        checkpoint: Checkpoint,
    ) -> Apprenticeship {
        Apprenticeship {
            method,
            task,
            config,
            seed,
            expert,
            projection: checkpoint.projection,
            iterations: Vec::new(),
            recorded: checkpoint.recorded,
            epsilon: checkpoint.epsilon,
            learner: checkpoint.learner,
            convergence: checkpoint.convergence,
        }
    }

    /// μ_E.
    pub fn expert(&self) -> &[f64] {
        &self.expert
    }

    /// The iterations recorded so far (since the restore, for a restored loop).
    pub fn iterations(&self) -> &[IterationRecord] {
        &self.iterations
    }

    /// The resolved settings.
    pub fn config(&self) -> &ResolvedConfig {
        &self.config
    }

    /// How the loop has converged so far (none for a loop restored from a checkpoint stored
    /// before the figures existed).
    pub fn convergence(&self) -> Option<Summary> {
        self.convergence
    }

    /// The convergence figures of a learned iteration's `record` of this loop.
    pub fn figures_of(&self, record: &IterationRecord) -> IterationConvergence {
        iteration_convergence(self.task, &self.config, &self.expert, record)
    }

    /// Each learned iteration's convergence figures, from the records this loop holds.
    pub fn convergence_by_iteration(&self) -> Vec<IterationConvergence> {
        self.iterations
            .iter()
            .filter(|record| record.index > 0)
            .map(|record| iteration_convergence(self.task, &self.config, &self.expert, record))
            .collect()
    }

    /// Current t (infinite before π⁽⁰⁾).
    pub fn margin(&self) -> f64 {
        self.projection.as_ref().map_or(f64::INFINITY, |p| p.margin)
    }

    /// The next iteration's index, or `None` once t ≤ ε or the iteration cap is reached. The
    /// loop learns at least π⁽¹⁾ whatever t after π⁽⁰⁾ (the random policy has no network to
    /// deploy), so a large ε stops it after one learned policy, never before.
    pub fn next_index(&self) -> Option<usize> {
        let index = self.recorded;
        let converged = index >= 2 && self.margin() <= self.config.epsilon;
        if index > self.config.irl_iterations || converged {
            return None;
        }
        Some(index)
    }

    /// Candidates the iteration `index` trains (1 for π⁽⁰⁾).
    pub fn candidates(&self, index: usize) -> usize {
        if index == 0 { 1 } else { self.config.candidates }
    }

    /// The job for candidate `candidate` of the next iteration, if there is one.
    pub fn job(&self, candidate: usize) -> Option<IterationJob> {
        let index = self.next_index()?;
        let weights = match &self.projection {
            Some(projection) if index > 0 => projection.unit_weights(),
            _ => Vec::new(),
        };
        let epsilon = if self.config.warm_start || index == 0 {
            self.epsilon
        } else {
            self.config.dqn.epsilon_start
        };
        Some(IterationJob {
            task: self.task,
            config: self.config.clone(),
            seed: self.seed,
            index,
            candidate,
            weights,
            epsilon,
            margin: if index > 0 { self.margin() } else { 0.0 },
        })
    }

    /// Whether the next iteration warm-starts from an earlier iteration's learner.
    pub fn warm_starts(&self) -> bool {
        self.config.warm_start
    }

    /// The iteration whose learner the next one warm-starts from (with a warm start): the last
    /// recorded, or with [`WarmStartFrom::InView`] the latest whose policy passed the in-view
    /// test once one has. `None` before any iteration.
    pub fn learner_iteration(&self) -> Option<usize> {
        self.learner.map(|(index, _)| index)
    }

    /// t if an iteration with policy μ `mu` were recorded now (candidates are ranked by it).
    pub fn margin_with(&self, mu: &[f64]) -> f64 {
        match &self.projection {
            None => Projection::start(self.expert.clone(), mu).margin,
            Some(projection) => {
                let mut trial = projection.clone();
                trial.update(mu, self.config.projection);
                trial.margin
            }
        }
    }

    /// Among candidate μs of one iteration, the one that lowers t most (the first on ties).
    pub fn best_candidate(&self, mus: &[&[f64]]) -> Option<usize> {
        let mut best: Option<(usize, f64)> = None;
        for (index, mu) in mus.iter().enumerate() {
            let margin = self.margin_with(mu);
            if best.is_none_or(|(_, best_margin)| margin < best_margin) {
                best = Some((index, margin));
            }
        }
        best.map(|(index, _)| index)
    }

    /// Record the chosen result of iteration `job.index`; returns the record.
    pub fn record(
        &mut self,
        job: &IterationJob,
        mu: &FeatureExpectation,
        mu_by_kind: Vec<Vec<f64>>,
        curve: TrainingCurve,
        seconds: f64,
        compute: Compute,
    ) -> &IterationRecord {
        match self.projection.as_mut() {
            None => self.projection = Some(Projection::start(self.expert.clone(), &mu.mean)),
            Some(projection) => projection.update(&mu.mean, self.config.projection),
        }
        self.epsilon = next_epsilon(&self.config, &curve, job.epsilon);
        self.learner =
            next_learner(self.task, &self.config, &self.expert, self.learner, job.index, &mu.mean);
        let record = IterationRecord {
            index: job.index,
            t: self.margin(),
            w: job.weights.clone(),
            mu: mu.mean.clone(),
            mu_std: mu.std.clone(),
            mu_by_kind,
            dqn: curve,
            seconds,
            rollouts: mu.trajectories,
            compute,
        };
        if job.index > 0
            && let Some(summary) = self.convergence.as_mut()
        {
            summary.push(&iteration_convergence(self.task, &self.config, &self.expert, &record));
        }
        self.iterations.push(record);
        self.recorded += 1;
        &self.iterations[self.iterations.len() - 1]
    }

    /// The deployed iteration (closest μ, or the mixture's largest weight) and, with
    /// `Selection::Mixture`, the mixture's weights over all iterations. π⁽⁰⁾ is random and never
    /// deployed. An ensemble's iteration is its closest member (see [`Apprenticeship::members`]).
    pub fn select(&self) -> (usize, Option<Vec<f64>>) {
        debug_assert_eq!(
            self.iterations.len(),
            self.recorded,
            "selection needs every record: rebuild the loop with Apprenticeship::resume"
        );
        let learned: Vec<Vec<f64>> =
            self.iterations.iter().skip(1).map(|record| record.mu.clone()).collect();
        match self.config.selection {
            Selection::Closest | Selection::Euclidean | Selection::Ensemble => {
                let norm =
                    if self.config.selection == Selection::Euclidean { Norm::L2 } else { Norm::L1 };
                let chosen = closest_in_view(self.task, &self.config, norm, &self.expert, &learned);
                (chosen.map_or(0, |i| i + 1), None)
            }
            Selection::WorstKind => {
                let by_kind: Vec<&[Vec<f64>]> =
                    self.iterations.iter().skip(1).map(|record| &record.mu_by_kind[..]).collect();
                let (lost, tolerance) = in_view_test(self.task, &self.config);
                // Without kinds (a primitive task): the closest, as `closest` picks.
                let chosen = irl::worst_kind_in_view(&self.expert, &by_kind, &lost, tolerance)
                    .or_else(|| {
                        closest_in_view(self.task, &self.config, Norm::L1, &self.expert, &learned)
                    });
                (chosen.map_or(0, |i| i + 1), None)
            }
            Selection::Mixture => {
                let lambda = irl::mixture(&self.expert, &learned);
                let largest = lambda
                    .iter()
                    .enumerate()
                    .max_by(|a, b| a.1.total_cmp(b.1))
                    .map_or(0, |(i, _)| i + 1);
                let mut full = vec![0.0];
                full.extend(lambda);
                (largest, Some(full))
            }
        }
    }

    /// With `Selection::Ensemble`, the iterations whose networks the deployed policy sums:
    /// the [`irl::ENSEMBLE_MEMBERS`] that [`closest_in_view_ranked`] ranks first, the selected
    /// one first (π⁽⁰⁾ alone when no iteration after it was recorded). Empty under the other
    /// rules.
    pub fn members(&self) -> Vec<usize> {
        if self.config.selection != Selection::Ensemble {
            return Vec::new();
        }
        let learned: Vec<Vec<f64>> =
            self.iterations.iter().skip(1).map(|record| record.mu.clone()).collect();
        let ranked = closest_in_view_ranked(
            self.task,
            &self.config,
            Norm::L1,
            &self.expert,
            &learned,
            irl::ENSEMBLE_MEMBERS,
        );
        if ranked.is_empty() { vec![0] } else { ranked.into_iter().map(|i| i + 1).collect() }
    }

    /// The policy of a learned network, with its provenance.
    pub fn policy(&self, network: Mlp, iteration: usize, compute: &Compute) -> Policy {
        policy_of(self.method, self.task, &self.config, self.seed, network, iteration, compute)
    }
}

/// Index of the candidate μ that selection in `norm` deploys for `task` under `config`: the
/// closest to `expert` among those that lost UGVs no more than the expert did. A loss of 1% of
/// one block's horizon mass is within what a single late loss in one of the rollouts adds.
pub fn closest_in_view(
    task: Task,
    config: &ResolvedConfig,
    norm: Norm,
    expert: &[f64],
    candidates: &[Vec<f64>],
) -> Option<usize> {
    let (lost, tolerance) = in_view_test(task, config);
    irl::closest_in_view(norm, expert, candidates, &lost, tolerance)
}

/// Indices of the `k` candidates that [`closest_in_view`] ranks first, best first: the closest
/// in-view μ, then the closest in-view μ of the rest, and so on; where fewer than `k` pass the
/// in-view test, the closest of the others follow (as [`closest_in_view`] falls back to them).
/// The members of a `selection = "ensemble"` policy.
pub fn closest_in_view_ranked(
    task: Task,
    config: &ResolvedConfig,
    norm: Norm,
    expert: &[f64],
    candidates: &[Vec<f64>],
    k: usize,
) -> Vec<usize> {
    let mut ranked = Vec::new();
    let mut left: Vec<usize> = (0..candidates.len()).collect();
    while ranked.len() < k && !left.is_empty() {
        let subset: Vec<Vec<f64>> = left.iter().map(|i| candidates[*i].clone()).collect();
        let Some(pick) = closest_in_view(task, config, norm, expert, &subset) else {
            break;
        };
        ranked.push(left.remove(pick));
    }
    ranked
}

/// The in-view test of selection and of the loop's convergence figures: whether a policy with
/// feature expectation `mu` lost UGVs no more than the demonstrations (`expert`) did, within
/// [`closest_in_view`]'s tolerance.
pub fn keeps_in_view(task: Task, config: &ResolvedConfig, expert: &[f64], mu: &[f64]) -> bool {
    let (lost, tolerance) = in_view_test(task, config);
    irl::lost_mass(mu, &lost) <= irl::lost_mass(expert, &lost) + tolerance
}

/// The convergence figures of a learned iteration's `record` in a run on `task` under `config`
/// aiming at `expert`: selection's in-view test, t, the policy's L2 distance to μ_E, and the
/// lost state's reward under the weights the learner trained for.
pub fn iteration_convergence(
    task: Task,
    config: &ResolvedConfig,
    expert: &[f64],
    record: &IterationRecord,
) -> IterationConvergence {
    let map = FeatureMap::new(config.features, config.world.camera.height);
    let weights = config.lost_reward.learner_weights(&record.w, &map, task);
    let (lost_reward, worst_in_view_reward) =
        LostReward::lost_and_worst_in_view(&weights, &map, task);
    IterationConvergence {
        index: record.index,
        in_view: keeps_in_view(task, config, expert, &record.mu),
        t: record.t,
        distance: if record.mu.len() == expert.len() {
            Norm::L2.distance(expert, &record.mu)
        } else {
            f64::NAN
        },
        lost_reward,
        worst_in_view_reward,
    }
}

/// The in-view test's lost entries of φ and its tolerance, for `task` under `config`.
fn in_view_test(task: Task, config: &ResolvedConfig) -> (Vec<usize>, f64) {
    let map = FeatureMap::new(config.features, config.world.camera.height);
    (map.lost_entries(task).collect(), lost_tolerance(task, config))
}

/// How much more mass than μ_E's a policy's lost entries may carry and still count as keeping
/// the UGVs in view: 1% of one block's horizon mass.
fn lost_tolerance(task: Task, config: &ResolvedConfig) -> f64 {
    0.01 * irl::horizon_mass(config.dqn.discount, task.horizon())
}

/// The ensemble of iteration `policies` (the closest first), its provenance the first's with
/// every member's iteration under `members`.
pub fn ensemble_of(policies: impl IntoIterator<Item = Policy>) -> Result<Policy, Error> {
    let policies: Vec<Policy> = policies.into_iter().collect();
    let iterations: Vec<serde_json::Value> =
        policies.iter().map(|p| p.provenance["iteration"].clone()).collect();
    let mut ensemble =
        Policy::ensemble(policies).map_err(|e| Error::Config(format!("ensemble: {e}")))?;
    ensemble.provenance["members"] = serde_json::json!(iterations);
    ensemble.provenance["selection"] = serde_json::json!("ensemble");
    Ok(ensemble)
}

/// The policy of an apprenticeship run's network, with its provenance.
pub fn policy_of(
    method: Method,
    task: Task,
    config: &ResolvedConfig,
    seed: u64,
    network: Mlp,
    iteration: usize,
    compute: &Compute,
) -> Policy {
    Policy {
        task,
        network,
        members: Vec::new(),
        normalisation: Normalisation::for_task(task, &config.world),
        provenance: serde_json::json!({
            "method": method.name(), "task": task.name(), "seed": seed, "iteration": iteration,
            "fusion": (method == Method::Abs).then(|| config.fusion.name()),
            "backend": compute.backend, "kernel": compute.kernel,
        }),
    }
}

/// The learner after recording iteration `index` with policy μ `mu`: that iteration's, unless
/// [`WarmStartFrom::InView`] keeps an earlier one whose policy passed the in-view test and this
/// one's did not.
fn next_learner(
    task: Task,
    config: &ResolvedConfig,
    expert: &[f64],
    current: Option<(usize, bool)>,
    index: usize,
    mu: &[f64],
) -> Option<(usize, bool)> {
    let passes = index > 0 && keeps_in_view(task, config, expert, mu);
    match (config.warm_start_from, current) {
        (WarmStartFrom::InView, Some((kept, true))) if !passes => Some((kept, true)),
        _ => Some((index, passes)),
    }
}

/// ε after an iteration that started at `start` and trained `curve`: the last episode's ε
/// decayed once more, floored (unchanged when nothing trained).
fn next_epsilon(config: &ResolvedConfig, curve: &TrainingCurve, start: f64) -> f64 {
    match curve.epsilons.last() {
        Some(last) => (last * config.dqn.epsilon_decay).max(config.dqn.epsilon_floor),
        None => start,
    }
}

/// The value of a computation run with [`Cancel::never`], which cannot be cancelled.
fn uncancelled<T>(result: Result<T, Cancelled>) -> T {
    match result {
        Ok(value) => value,
        Err(Cancelled) => unreachable!("Cancel::never() is never set"),
    }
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
    check_method_backend(method, &config)?;
    let started = Instant::now();
    if method == Method::Bc {
        check_task(method, task, sets)?;
        let kept = budgeted(sets, &config, seed)?;
        let kept: Vec<&DemonstrationSet> = kept.iter().map(|set| set.as_ref()).collect();
        let policy = uncancelled(behavioural_cloning(task, &kept, &config, seed, &Cancel::never()));
        let seconds = started.elapsed().as_secs_f64();
        return Ok(Outcome {
            training_seconds: seconds,
            rollout_seconds: 0.0,
            method,
            task,
            networks: vec![policy.network.clone()],
            policy,
            expert: Vec::new(),
            iterations: Vec::new(),
            selected: 0,
            mixture: None,
            members: Vec::new(),
            seconds,
            config,
            convergence: Summary::default(),
        });
    }
    let on = config.learner()?;
    let (mut training_seconds, mut rollout_seconds) = (0.0, 0.0);
    let mut state = Apprenticeship::new(method, task, sets, &config, seed)?;
    let mut learner: Option<Dqn> = None;
    let mut networks = Vec::new();
    while let Some(index) = state.next_index() {
        let iteration_start = Instant::now();
        let mut outputs = Vec::new();
        for candidate in 0..state.candidates(index) {
            let Some(job) = state.job(candidate) else { break };
            // Candidates start from the same learner; the last one may take it over unless the
            // loop may come back to it.
            let warm = if !state.warm_starts() {
                None
            } else if candidate + 1 == state.candidates(index)
                && config.warm_start_from == WarmStartFrom::Last
            {
                learner.take()
            } else {
                learner.clone()
            };
            let output = uncancelled(run_iteration(&job, warm, on, &Cancel::never()));
            training_seconds += output.training_seconds;
            rollout_seconds += output.rollout_seconds;
            outputs.push((job.clone(), output));
        }
        let mus: Vec<&[f64]> = outputs.iter().map(|(_, output)| &output.mu.mean[..]).collect();
        let Some(best) = state.best_candidate(&mus) else { break };
        let (job, output) = outputs.swap_remove(best);
        let seconds = iteration_start.elapsed().as_secs_f64();
        state.record(&job, &output.mu, output.mu_by_kind, output.curve, seconds, Compute::of(on));
        networks.push(output.dqn.network());
        if state.learner_iteration() == Some(index) {
            learner = Some(output.dqn);
        }
        progress(&Progress {
            iteration: index,
            iterations: config.irl_iterations,
            t: state.margin(),
            elapsed: started.elapsed().as_secs_f64(),
        });
    }
    let (selected, mixture) = state.select();
    let members = state.members();
    let compute = Compute::of(on);
    let policy = if members.len() > 1 {
        ensemble_of(members.iter().map(|i| state.policy(networks[*i].clone(), *i, &compute)))?
    } else {
        state.policy(networks[selected].clone(), selected, &compute)
    };
    Ok(Outcome {
        method,
        task,
        expert: state.expert.clone(),
        iterations: state.iterations.clone(),
        selected,
        mixture,
        members,
        policy,
        networks,
        seconds: started.elapsed().as_secs_f64(),
        training_seconds,
        rollout_seconds,
        convergence: state.convergence().unwrap_or_default(),
        config,
    })
}

/// Behavioural cloning: the same network, trained with softmax cross-entropy to predict the
/// demonstrated actions from the normalised states of `sets` (every episode of them: a caller
/// with a `demonstration_episodes` budget passes [`budgeted`] sets). `cancel` is checked before
/// every epoch.
pub fn behavioural_cloning(
    task: Task,
    sets: &[&DemonstrationSet],
    config: &ResolvedConfig,
    seed: u64,
    cancel: &Cancel,
) -> Result<Policy, Cancelled> {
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
        return Ok(Policy {
            task,
            network,
            members: Vec::new(),
            normalisation,
            provenance: serde_json::json!({"method": "bc"}),
        });
    }
    let mut order: Vec<usize> = (0..samples).collect();
    for _ in 0..config.bc_epochs {
        cancel.check()?;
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
                let total: f32 = values.iter().map(|v| crate::math::exp_f32(v - top)).sum();
                for action in 0..actions {
                    let probability = crate::math::exp_f32(values[action] - top) / total;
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
    Ok(Policy {
        task,
        network,
        members: Vec::new(),
        normalisation,
        provenance: serde_json::json!({
            "method": "bc", "task": task.name(), "seed": seed, "epochs": config.bc_epochs,
            "backend": crate::learner::kernel::BACKEND,
            "kernel": crate::learner::kernel::current().name(),
        }),
    })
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
