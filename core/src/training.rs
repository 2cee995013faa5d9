//! One IRL iteration's work: train the DQN for the reward `w · φ`, and estimate a policy's
//! feature expectation by Monte Carlo. These are the units the service will dispatch as jobs.

use serde::{Deserialize, Serialize};

use crate::cancel::{Cancel, Cancelled};
use crate::environment::LearningEnv;
use crate::evaluation::training_stream;
use crate::irl::{FeatureExpectation, TrajectoryFeatures};
use crate::learner::{Dqn, Experience};
use crate::random::{Rng, derive_seed};
use crate::sim::{ScenarioChoice, ScenarioConfig, sequence_kinds, sequence_of_kind};

/// The DQN's training curve over one iteration's episodes.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TrainingCurve {
    /// Undiscounted return (sum of `w · φ` rewards) of each episode.
    pub returns: Vec<f64>,
    /// Mean Huber loss of each episode's gradient steps (0 before learning starts).
    pub losses: Vec<f64>,
    /// ε used in each episode.
    pub epsilons: Vec<f64>,
}

/// Seeds of one run's episodes: distinct per purpose and index, all in the training half of the
/// seed space (never a test case's seed).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeSeeds {
    base: u64,
}

impl EpisodeSeeds {
    /// Seeds derived from a run's seed.
    pub fn new(seed: u64) -> EpisodeSeeds {
        EpisodeSeeds { base: seed }
    }

    /// The world seed of DQN episode `episode` of iteration `iteration`.
    pub fn training(&self, iteration: usize, episode: usize) -> u64 {
        training_stream(self.base ^ 0x7121_4A11, ((iteration as u64) << 32) | episode as u64)
    }

    /// The world seed of Monte-Carlo rollout `rollout` of iteration `iteration`.
    pub fn rollout(&self, iteration: usize, rollout: usize) -> u64 {
        training_stream(self.base ^ 0x0004_0110_u64, ((iteration as u64) << 32) | rollout as u64)
    }

    /// The world of stratified rollout `rollout` of the combined-sequence kind `kind` (the same
    /// worlds for every iteration, so the iterations' policies are compared on one set): its
    /// seed and a sequence of that kind, the turns drawn from the seed.
    pub fn stratified(&self, kind: [i8; 4], index: usize, rollout: usize) -> (u64, ScenarioChoice) {
        let seed =
            training_stream(self.base ^ 0x57A7_0110, ((index as u64) << 32) | rollout as u64);
        let mut rng = Rng::new(derive_seed(seed, 0x5E0));
        (seed, ScenarioChoice::Sequence(sequence_of_kind(kind, &mut rng)))
    }
}

/// Train `dqn` for `episodes` episodes on `env` (whose reward weights are already set).
/// `epsilon` carries the exploration rate across iterations (decayed per episode, floored).
/// A warm-started learner's replay memory is relabelled for `env`'s weights first, so every
/// transition it learns from carries the current reward. `cancel` is checked before every
/// episode.
pub fn train_dqn(
    dqn: &mut Dqn,
    env: &mut LearningEnv,
    episodes: usize,
    epsilon: &mut f64,
    seed_of_episode: &dyn Fn(usize) -> u64,
    rng: &mut Rng,
    cancel: &Cancel,
) -> Result<TrainingCurve, Cancelled> {
    let config = dqn.config().clone();
    dqn.relabel(env.weights());
    let (low, high) = env.value_range();
    dqn.set_value_range(Some((low as f32, high as f32)));
    let mut curve = TrainingCurve::default();
    for episode in 0..episodes {
        cancel.check()?;
        if env.reset(seed_of_episode(episode), ScenarioChoice::Random).is_err() {
            continue;
        }
        let mut total = 0.0;
        let mut loss_sum = 0.0;
        let mut loss_count = 0usize;
        loop {
            let action = dqn.act(env.state(), *epsilon, rng);
            let transition = env.step(action);
            total += transition.reward;
            let experience = Experience {
                state: env.previous_state(),
                action,
                reward: transition.reward as f32,
                features: transition.features,
                next_state: env.state(),
                terminal: transition.terminal,
            };
            if let Some(loss) = dqn.observe(&experience, rng) {
                loss_sum += f64::from(loss);
                loss_count += 1;
            }
            if transition.terminal || transition.truncated {
                break;
            }
        }
        curve.returns.push(total);
        curve.losses.push(if loss_count > 0 { loss_sum / loss_count as f64 } else { 0.0 });
        curve.epsilons.push(*epsilon);
        *epsilon = (*epsilon * config.epsilon_decay).max(config.epsilon_floor);
    }
    Ok(curve)
}

/// μ of a policy by Monte Carlo (eq. 5): `rollouts` episodes over the full horizon with the
/// absorbing lost state, each trajectory's discounted φ sum averaged. `cancel` is checked
/// before every rollout.
pub fn policy_feature_expectation(
    env: &mut LearningEnv,
    policy: &mut dyn FnMut(&[f32]) -> usize,
    rollouts: usize,
    discount: f64,
    seed_of_rollout: &dyn Fn(usize) -> u64,
    cancel: &Cancel,
) -> Result<FeatureExpectation, Cancelled> {
    let world_of_rollout = |rollout| (seed_of_rollout(rollout), ScenarioChoice::Random);
    let sums = policy_feature_sums(env, policy, rollouts, discount, &world_of_rollout, cancel)?;
    Ok(FeatureExpectation::from_sums(&sums, env.feature_map().dimension()))
}

/// Rollouts of a combined-task policy stratified over the kinds of sequence
/// ([`sequence_kinds`]): `per_kind` rollouts of each kind, in the worlds of
/// [`EpisodeSeeds::stratified`], and each kind's μ (the mean of its rollouts' discounted φ
/// sums), in the kinds' order. `cancel` is checked before every rollout.
pub fn feature_expectations_by_kind(
    env: &mut LearningEnv,
    policy: &mut dyn FnMut(&[f32]) -> usize,
    scenarios: &ScenarioConfig,
    per_kind: usize,
    discount: f64,
    seeds: &EpisodeSeeds,
    cancel: &Cancel,
) -> Result<Vec<Vec<f64>>, Cancelled> {
    let dimension = env.feature_map().dimension();
    sequence_kinds(scenarios)
        .into_iter()
        .enumerate()
        .map(|(index, kind)| {
            let world = |rollout| seeds.stratified(kind, index, rollout);
            let sums = policy_feature_sums(env, policy, per_kind, discount, &world, cancel)?;
            Ok(FeatureExpectation::from_sums(&sums, dimension).mean)
        })
        .collect()
}

/// Each rollout's discounted φ sum, as [`policy_feature_expectation`] averages them, with the
/// world of each rollout (its seed and scenario) from `world_of_rollout`; a scenario that cannot
/// be built is passed over. `cancel` is checked before every rollout.
pub fn policy_feature_sums(
    env: &mut LearningEnv,
    policy: &mut dyn FnMut(&[f32]) -> usize,
    rollouts: usize,
    discount: f64,
    world_of_rollout: &dyn Fn(usize) -> (u64, ScenarioChoice),
    cancel: &Cancel,
) -> Result<Vec<Vec<f64>>, Cancelled> {
    let task = env.task();
    let map = *env.feature_map();
    let horizon = task.horizon();
    let mut accumulator = TrajectoryFeatures::new(map.dimension(), discount);
    let mut sums = Vec::with_capacity(rollouts);
    for rollout in 0..rollouts {
        cancel.check()?;
        accumulator.clear();
        let (seed, choice) = world_of_rollout(rollout);
        if env.reset(seed, choice).is_err() {
            continue;
        }
        accumulator.push_features(env.features());
        for step in 1..horizon {
            let action = policy(env.state());
            env.step(action);
            if env.lost() {
                accumulator.push_lost(&map, task, horizon - step);
                break;
            }
            accumulator.push_features(env.features());
        }
        sums.push(accumulator.sum().to_vec());
    }
    Ok(sums)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Task;
    use crate::features::{Block, FeatureConfig, FeatureMap};
    use crate::sim::WorldConfig;

    /// One rollout per constant action: each block's entries of μ add up to the horizon's mass
    /// `(1 − γᴴ)/(1 − γ)` (every step sets one entry a block: a bin, or the lost bit), and a
    /// rollout lost at step k puts `γᵏ(1 − γ^(H−k))/(1 − γ)` on each lost bit, nothing before.
    #[test]
    fn a_rollouts_mass_is_the_horizons_and_a_loss_at_k_puts_the_rest_on_the_lost_bits() {
        let (task, gamma) = (Task::FixedAltitude, 0.95f64);
        let map = FeatureMap::new(FeatureConfig::default(), 360.0);
        let mut env = LearningEnv::new(task, WorldConfig::default(), map, gamma);
        let horizon = task.horizon();
        let mass = |from: usize, to: usize| {
            (gamma.powi(from as i32) - gamma.powi(to as i32)) / (1.0 - gamma)
        };
        let mut losses = 0;
        for action in 0..task.action_count() {
            let seed = |_: usize| 17;
            let mut policy = |_: &[f32]| action;
            let mu = policy_feature_expectation(
                &mut env,
                &mut policy,
                1,
                gamma,
                &seed,
                &Cancel::never(),
            )
            .unwrap();
            for &block in Block::owned_by(task) {
                let total: f64 = mu.mean[map.block_range(block)].iter().sum();
                assert!((total - mass(0, horizon)).abs() < 1e-9, "{block:?}: {total}");
            }
            // When does this action lose the UGVs? The same world, flown again.
            env.reset(17, ScenarioChoice::Random).unwrap();
            let lost_at = (1..horizon).find(|_| {
                env.step(action);
                env.lost()
            });
            let lost_bits: Vec<f64> = map.lost_entries(task).map(|entry| mu.mean[entry]).collect();
            for bit in lost_bits {
                let want = lost_at.map_or(0.0, |k| mass(k, horizon));
                assert!((bit - want).abs() < 1e-9, "action {action}: {bit} vs {want}");
            }
            losses += usize::from(lost_at.is_some());
        }
        assert!(losses > 0, "some constant action loses the UGVs, so the loss branch is checked");
    }
}
