//! The world as a learner sees it: normalised task states, rewards `w · φ(s)` only, and the
//! absorbing lost state of docs/method.md §2.
//!
//! Reward of a transition is `w · φ(s′)`. When a UGV leaves the view at step t + 1 the episode
//! enters the lost state for the rest of the horizon: the transition is terminal and its
//! reward is `w · φ_lost · Σ_{k < T − t − 1} γ^k`, the lost reward summed over the remaining
//! horizon, so the learner sees the same semantics as the feature expectations. Reaching the
//! horizon is a time-limit truncation, not a terminal state. The learner never sees the
//! evaluation metrics of docs/method.md §9.

use serde::{Deserialize, Serialize};

use crate::features::{Block, FeatureMap};
use crate::irl::horizon_mass;
use crate::learner::RewardFeatures;
use crate::sim::{CameraReading, ScenarioChoice, World, WorldConfig};
use crate::task::{StateVariable, Task};

/// Per-variable affine normalisation of task states: `(x − offset) / scale`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    /// Subtracted from each variable.
    pub offset: Vec<f32>,
    /// Divides each variable.
    pub scale: Vec<f32>,
}

impl Normalisation {
    /// Positions relative to the image centre in half image sizes; radii relative to the ideal
    /// radius.
    pub fn for_task(task: Task, config: &WorldConfig) -> Normalisation {
        let half_width = (config.camera.width / 2.0) as f32;
        let half_height = (config.camera.height / 2.0) as f32;
        let ideal = (config.view.ideal_radius_fraction * config.camera.height / 2.0) as f32;
        let (offset, scale) = task
            .state_layout()
            .iter()
            .map(|variable| match variable {
                StateVariable::Cx | StateVariable::UgvX => (half_width, half_width),
                StateVariable::Cy | StateVariable::UgvY => (half_height, half_height),
                StateVariable::RadiusIdeal | StateVariable::RadiusActual => (ideal, ideal),
            })
            .unzip();
        Normalisation { offset, scale }
    }

    /// Normalise `state` into `out`.
    pub fn apply(&self, state: &[f64], out: &mut [f32]) {
        for (((o, x), offset), scale) in
            out.iter_mut().zip(state).zip(&self.offset).zip(&self.scale)
        {
            *o = (*x as f32 - offset) / scale;
        }
    }
}

/// What the learner is paid for the absorbing lost state, per step of the horizon left
/// (the paper leaves it open) [choice].
///
/// The loop's w = μ_E − μ̄ weighs every block's entries so that they sum to zero: μ_E and every
/// policy's μ put one horizon's mass on each block. Where neither the demonstrations nor μ̄
/// lose the UGVs, the lost bit's weight is then about zero while the bins a learner over-visits
/// weigh less than zero, so under `Linear` leaving the view for good pays better than flying on
/// through those bins, and the DQN learns to lose the UGVs. `Worst` pays for the lost state no
/// more than for the worst state in view, so no w can make losing pay. Lowering only the lost
/// bits' weights keeps Abbeel & Ng's argument: for w′ ≤ w on the lost bits and demonstrations
/// that keep the UGVs in view, w·μ ≥ w′·μ for every policy and w′·μ_E = w·μ_E, so a policy at
/// least as good as the demonstrations under w′ is at least as good under w.
///
/// `Penalty` goes one step further: each block's lost bit weighs a whole range of the block's
/// bin weights below its lowest, so losing the UGVs always costs more than any state in view,
/// by as much as the best and the worst of them differ. Abbeel & Ng's RL step returns an
/// extreme point of what the learner can reach for w; when w asks for mass on the outer bins
/// (where the demonstrations wander and μ̄ does not), the extreme under `Worst` tracks on the
/// image's edge and crosses it, since crossing costs no more than staying there.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum LostReward {
    /// Each block's lost bit weighs min(its w, the block's lowest bin weight): the lost state
    /// is paid as the worst state in view, or less.
    Worst,
    /// Each block's lost bit weighs min(its w, lowest − (highest − lowest) of the block's bin
    /// weights): the lost state costs a full range more than the worst state in view.
    Penalty,
    /// The lost bits' weights in w, like every other entry (`w · φ`, Abbeel & Ng's reward; the
    /// default).
    #[default]
    Linear,
}

impl LostReward {
    /// The name (`worst`, `linear`).
    pub fn name(self) -> &'static str {
        match self {
            LostReward::Worst => "worst",
            LostReward::Penalty => "penalty",
            LostReward::Linear => "linear",
        }
    }

    /// The weights the learner is rewarded by for the loop's `weights` on `task` (its blocks'
    /// lost bits lowered under `Worst` and `Penalty`; `weights` itself under `Linear`, or when
    /// empty).
    pub fn learner_weights(self, weights: &[f64], map: &FeatureMap, task: Task) -> Vec<f64> {
        let mut learner = weights.to_vec();
        if self == LostReward::Linear || weights.len() != map.dimension() {
            return learner;
        }
        for &block in Block::owned_by(task) {
            let range = map.block_range(block);
            let lost = range.end - 1;
            let bins = &weights[range.start..lost];
            let worst_bin = bins.iter().copied().fold(f64::INFINITY, f64::min);
            let floor = match self {
                LostReward::Penalty => {
                    let best_bin = bins.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    worst_bin - (best_bin - worst_bin)
                }
                _ => worst_bin,
            };
            learner[lost] = learner[lost].min(floor);
        }
        learner
    }

    /// The lost state's reward per step under the learner's `weights` on `task`, and the
    /// lowest reward a state in view can have (each owned block's lowest bin): losing pays
    /// when the first is above the second.
    pub fn lost_and_worst_in_view(weights: &[f64], map: &FeatureMap, task: Task) -> (f64, f64) {
        if weights.len() != map.dimension() {
            return (0.0, 0.0);
        }
        Block::owned_by(task).iter().fold((0.0, 0.0), |(lost, worst), &block| {
            let range = map.block_range(block);
            let end = range.end - 1;
            let bin = weights[range.start..end].iter().copied().fold(f64::INFINITY, f64::min);
            (lost + weights[end], worst + bin)
        })
    }
}

/// What one step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    /// `w · φ(s′)`, or the lost reward over the rest of the horizon.
    pub reward: f64,
    /// How `reward` follows from w, so that a stored transition can be relabelled for other
    /// weights; `reward` is exactly `features.reward(w)` whenever the features are known.
    pub features: RewardFeatures,
    /// The episode entered the absorbing lost state.
    pub terminal: bool,
    /// The horizon was reached (time limit; not terminal).
    pub truncated: bool,
}

/// A task's world with normalised states and `w · φ` rewards.
#[derive(Debug)]
pub struct LearningEnv {
    task: Task,
    world: World,
    map: FeatureMap,
    normalisation: Normalisation,
    discount: f64,
    weights: Vec<f64>,
    raw: Vec<f64>,
    state: Vec<f32>,
    previous: Vec<f32>,
    phi: Vec<f64>,
    lost: bool,
}

impl LearningEnv {
    /// An environment for `task`.
    pub fn new(
        task: Task,
        world_config: WorldConfig,
        map: FeatureMap,
        discount: f64,
    ) -> LearningEnv {
        let width = task.state_width();
        LearningEnv {
            task,
            normalisation: Normalisation::for_task(task, &world_config),
            world: World::new(task, world_config),
            discount,
            weights: vec![0.0; map.dimension()],
            raw: vec![0.0; width],
            state: vec![0.0; width],
            previous: vec![0.0; width],
            phi: vec![0.0; map.dimension()],
            map,
            lost: false,
        }
    }

    /// The task.
    pub fn task(&self) -> Task {
        self.task
    }

    /// The feature map.
    pub fn feature_map(&self) -> &FeatureMap {
        &self.map
    }

    /// The state normalisation.
    pub fn normalisation(&self) -> &Normalisation {
        &self.normalisation
    }

    /// Set the reward weights w.
    pub fn set_weights(&mut self, weights: &[f64]) {
        self.weights.copy_from_slice(weights);
    }

    /// Start an episode; returns the normalised state.
    pub fn reset(
        &mut self,
        seed: u64,
        choice: ScenarioChoice,
    ) -> Result<&[f32], crate::sim::scenario::Error> {
        let reading = self.world.reset_with(seed, choice)?;
        self.lost = false;
        self.absorb(&reading);
        Ok(&self.state)
    }

    fn absorb(&mut self, reading: &CameraReading) {
        reading.write_task_state(self.task, &mut self.raw);
        self.normalisation.apply(&self.raw, &mut self.state);
        self.lost |= !reading.all_in_view;
        self.map.write(self.task, &self.raw, self.lost, &mut self.phi);
    }

    /// The reward weights w.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// The values a return from any state can take under the current weights: each step's
    /// reward lies between the sums over the task's blocks of their lowest and highest weights
    /// (a bin, or the lost bit), so a return over what is left of the horizon lies between
    /// those times the horizon's discounted mass, and 0.
    pub fn value_range(&self) -> (f64, f64) {
        let (mut low, mut high) = (0.0, 0.0);
        if self.weights.len() == self.map.dimension() {
            for &block in Block::owned_by(self.task) {
                let entries = &self.weights[self.map.block_range(block)];
                low += entries.iter().copied().fold(f64::INFINITY, f64::min);
                high += entries.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            }
        }
        let mass = horizon_mass(self.discount, self.task.horizon());
        (low.min(0.0) * mass, high.max(0.0) * mass)
    }

    /// Take `action`.
    pub fn step(&mut self, action: usize) -> Transition {
        self.previous.copy_from_slice(&self.state);
        let reading = self.world.step(action);
        self.absorb(&reading);
        let remaining = self.task.horizon().saturating_sub(self.world.step_index());
        // This state and, when lost, every later one of the horizon (at least one step, so a
        // loss at the very end still costs).
        let scale = if self.lost { horizon_mass(self.discount, remaining.max(1)) } else { 1.0 };
        let (reward, features) = match RewardFeatures::new(&self.phi, scale) {
            Some(features) => (features.reward(&self.weights).unwrap_or(0.0), features),
            None => {
                let per_step: f64 = self.weights.iter().zip(&self.phi).map(|(w, p)| w * p).sum();
                (per_step * scale, RewardFeatures::UNKNOWN)
            }
        };
        if self.lost {
            return Transition { reward, features, terminal: true, truncated: false };
        }
        Transition { reward, features, terminal: false, truncated: self.world.finished() }
    }

    /// The current state in the task's layout, px, before normalisation (what the camera
    /// reads: the state a demonstration row records).
    pub fn raw_state(&self) -> &[f64] {
        &self.raw
    }

    /// The camera reading behind the current state, ground truth included (for the
    /// evaluation's errors and for drawing the image; a learner never reads it).
    pub fn reading(&self) -> &CameraReading {
        self.world.reading()
    }

    /// The world.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The current normalised state.
    pub fn state(&self) -> &[f32] {
        &self.state
    }

    /// The state before the last step.
    pub fn previous_state(&self) -> &[f32] {
        &self.previous
    }

    /// φ of the current state.
    pub fn features(&self) -> &[f64] {
        &self.phi
    }

    /// Whether the episode is in the lost state.
    pub fn lost(&self) -> bool {
        self.lost
    }
}

/// The bounds of every observation of `task` in world `config`, px: where the camera can put
/// each Table I variable. The UAV's centre moves off the image centre only by the tilt (each
/// axis at most `max_tilt_degrees`); the UGVs' centre and radius are of UGVs inside the image.
pub fn observation_bounds(task: Task, config: &WorldConfig) -> (Vec<f64>, Vec<f64>) {
    let camera = crate::sim::Camera::new(config.camera);
    let (width, height) = (config.camera.width, config.camera.height);
    let tilt = (2.0 * config.uav.max_tilt_degrees.abs()).min(89.0).to_radians();
    let margin = camera.focal_pixels() * tilt.tan();
    let ideal = config.view.ideal_radius_fraction * height / 2.0;
    task.state_layout()
        .iter()
        .map(|variable| match variable {
            StateVariable::Cx => (width / 2.0 - margin, width / 2.0 + margin),
            StateVariable::Cy => (height / 2.0 - margin, height / 2.0 + margin),
            StateVariable::UgvX => (0.0, width),
            StateVariable::UgvY => (0.0, height),
            StateVariable::RadiusIdeal => (0.0, ideal.max(height)),
            StateVariable::RadiusActual => (0.0, width.hypot(height)),
        })
        .unzip()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::FeatureConfig;

    /// Fly constant actions on a few worlds and check every transition's flags and reward
    /// against its definition: in view, `w · φ(s′)` and truncated exactly at the horizon; lost,
    /// terminal (never truncated) with the lost bits' weight times the rest of the horizon's
    /// mass, `(1 − γʳ)/(1 − γ)` for the r steps left (at least one).
    #[test]
    fn transitions_are_terminal_when_lost_truncated_at_the_horizon_and_rewarded_by_definition() {
        let gamma = 0.99;
        let (mut terminal, mut truncated) = (0, 0);
        for task in [Task::FixedAltitude, Task::Combined] {
            let map = FeatureMap::new(FeatureConfig::default(), 360.0);
            let mut env = LearningEnv::new(task, WorldConfig::default(), map, gamma);
            let weights: Vec<f64> =
                (0..map.dimension()).map(|i| crate::math::sin(i as f64 * 0.37)).collect();
            env.set_weights(&weights);
            let lost_weight: f64 = map.lost_entries(task).map(|entry| weights[entry]).sum();
            let horizon = task.horizon();
            for action in 0..task.action_count() {
                for seed in 0..2 {
                    env.reset(seed, ScenarioChoice::Random).unwrap();
                    for step in 1..=horizon {
                        let transition = env.step(action);
                        if env.lost() {
                            let left = (horizon - step).max(1) as f64;
                            let mass = (1.0 - gamma.powf(left)) / (1.0 - gamma);
                            assert!(transition.terminal && !transition.truncated, "{task} {step}");
                            // The stored scale is single precision (a replay memory's size).
                            assert!(
                                (transition.reward - lost_weight * mass).abs()
                                    <= 1e-6 * (lost_weight * mass).abs(),
                                "{task} lost at {step}: {} vs {}",
                                transition.reward,
                                lost_weight * mass
                            );
                            terminal += 1;
                            break;
                        }
                        let expected: f64 =
                            weights.iter().zip(env.features()).map(|(w, p)| w * p).sum();
                        assert!((transition.reward - expected).abs() < 1e-9, "{task} {step}");
                        assert!(!transition.terminal);
                        assert_eq!(transition.truncated, step == horizon, "{task} {step}");
                        truncated += usize::from(transition.truncated);
                    }
                }
            }
        }
        // Both endings were seen, so both branches were checked.
        assert!(terminal > 0 && truncated > 0, "terminal {terminal}, truncated {truncated}");
    }

    /// Under `worst` each owned block's lost weight is lowered to its lowest bin's (never
    /// raised), nothing else changes, and so no w pays more for the lost state than for the
    /// worst state in view, nor a positive reward; for every occupancy μ the learner's w′ · μ
    /// is at most w · μ, equal where μ has no lost mass (Abbeel & Ng's step still holds).
    /// `linear` leaves w as it is, and a w whose lost weights are high pays for losing there.
    #[test]
    fn the_worst_lost_reward_never_pays_for_losing_and_only_lowers_the_lost_bits() {
        let map = FeatureMap::new(FeatureConfig::default(), 360.0);
        let mut rng = crate::random::Rng::new(7);
        let mut paid_under_linear = 0;
        for task in [Task::FixedAltitude, Task::Climb, Task::Combined] {
            let lost: Vec<usize> = map.lost_entries(task).collect();
            for trial in 0..50 {
                let mut w: Vec<f64> =
                    (0..map.dimension()).map(|_| rng.uniform() * 2.0 - 1.0).collect();
                if trial % 2 == 0 {
                    for entry in &lost {
                        w[*entry] = 1.5; // above every bin: losing pays under `linear`
                    }
                }
                assert_eq!(LostReward::Linear.learner_weights(&w, &map, task), w);
                let (lost_linear, worst_linear) =
                    LostReward::lost_and_worst_in_view(&w, &map, task);
                paid_under_linear += usize::from(lost_linear > worst_linear);
                let lowered = LostReward::Worst.learner_weights(&w, &map, task);
                for (entry, (old, new)) in w.iter().zip(&lowered).enumerate() {
                    if lost.contains(&entry) {
                        assert!(new <= old, "{task} entry {entry}: {new} > {old}");
                    } else {
                        assert_eq!(new, old, "{task} entry {entry}");
                    }
                }
                for &block in Block::owned_by(task) {
                    let range = map.block_range(block);
                    let end = range.end - 1;
                    let lowest = w[range.start..end].iter().copied().fold(f64::INFINITY, f64::min);
                    assert_eq!(lowered[end], w[end].min(lowest), "{task} {block:?}");
                }
                let (lost_reward, worst) = LostReward::lost_and_worst_in_view(&lowered, &map, task);
                assert!(lost_reward <= worst, "{task}: lost {lost_reward} > worst {worst}");
                // `penalty` lowers the same bits further: a full bin range below the worst.
                let penalised = LostReward::Penalty.learner_weights(&w, &map, task);
                for &block in Block::owned_by(task) {
                    let range = map.block_range(block);
                    let end = range.end - 1;
                    let bins = &w[range.start..end];
                    let lowest = bins.iter().copied().fold(f64::INFINITY, f64::min);
                    let highest = bins.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    assert_eq!(penalised[end], w[end].min(2.0 * lowest - highest), "{task}");
                    assert!(penalised[end] <= lowered[end], "{task} {block:?}");
                    assert!(highest > lowest && penalised[end] < lowest, "{task} {block:?}");
                }
                for (entry, (old, new)) in w.iter().zip(&penalised).enumerate() {
                    if !lost.contains(&entry) {
                        assert_eq!(new, old, "{task} entry {entry}");
                    }
                }
                // An occupancy measure: non-negative, with or without lost mass.
                let mu: Vec<f64> = (0..map.dimension()).map(|_| rng.uniform()).collect();
                let mut in_view = mu.clone();
                for entry in &lost {
                    in_view[*entry] = 0.0;
                }
                let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
                assert!(dot(&lowered, &mu) <= dot(&w, &mu) + 1e-12, "{task}");
                assert!((dot(&lowered, &in_view) - dot(&w, &in_view)).abs() < 1e-12, "{task}");
            }
        }
        assert!(
            paid_under_linear >= 75,
            "the high lost weights paid under linear: {paid_under_linear}"
        );
        // Weights of another length (none yet, for π⁽⁰⁾) pass through.
        assert!(LostReward::Worst.learner_weights(&[], &map, Task::Combined).is_empty());
    }

    /// Every discounted return from any step of an episode to its end (the lost state's reward
    /// over the horizon left included) lies within `value_range`, whatever the weights: the
    /// range targets may be clamped to holds every true value.
    #[test]
    fn every_return_lies_within_the_value_range() {
        let gamma = 0.99;
        let map = FeatureMap::new(FeatureConfig::default(), 360.0);
        let mut rng = crate::random::Rng::new(11);
        let mut lost_episodes = 0;
        for task in [Task::FixedAltitude, Task::Combined] {
            let mut env = LearningEnv::new(task, WorldConfig::default(), map, gamma);
            for trial in 0..6 {
                let weights: Vec<f64> =
                    (0..map.dimension()).map(|_| rng.uniform() * 2.0 - 1.0).collect();
                env.set_weights(&weights);
                let (low, high) = env.value_range();
                assert!(low <= 0.0 && high >= 0.0, "{task}: {low} {high}");
                env.reset(trial, ScenarioChoice::Random).unwrap();
                let action = rng.below(task.action_count());
                let mut rewards = Vec::new();
                loop {
                    let transition = env.step(action);
                    rewards.push(transition.reward);
                    if transition.terminal || transition.truncated {
                        lost_episodes += usize::from(transition.terminal);
                        break;
                    }
                }
                let mut value = 0.0;
                for reward in rewards.iter().rev() {
                    value = reward + gamma * value;
                    assert!(
                        (low - 1e-9..=high + 1e-9).contains(&value),
                        "{task}: a return of {value} outside [{low}, {high}]"
                    );
                }
            }
        }
        assert!(lost_episodes > 0, "some constant action lost the UGVs");
    }
}
