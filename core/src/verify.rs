//! Checks of results computed elsewhere (by a worker) against the job that asked for them:
//! every number finite and within the bounds its kind allows, every count within the job's,
//! every policy fitting the job's task, state layout, action count, layer sizes and
//! normalisation, every learner state the job's network and configuration. A coordinator
//! stores nothing that fails them; each error says what is wrong.

use crate::environment::Normalisation;
use crate::evaluation::{CaseResult, TestCase};
use crate::experiment::{IterationJob, ResolvedConfig, network_sizes, stratifies};
use crate::features::{Block, FeatureMap};
use crate::irl::{self, FeatureExpectation};
use crate::learner::Dqn;
use crate::policy::Policy;
use crate::sim::sequence_kinds;
use crate::task::Task;
use crate::training::TrainingCurve;

/// Longest a job may say it took, in seconds (a year).
pub const MAX_SECONDS: f64 = 365.0 * 24.0 * 3600.0;

fn seconds(value: f64) -> Result<(), String> {
    if !(value.is_finite() && (0.0..=MAX_SECONDS).contains(&value)) {
        return Err(format!("seconds is {value}: must be 0 to {MAX_SECONDS}"));
    }
    Ok(())
}

/// An iteration's feature expectation, training curve, ε and time: μ and its spread hold one
/// finite entry per feature, each between 0 and the discounted mass of the horizon, the blocks
/// the task does not own are empty, μ is the mean of the job's number of Monte-Carlo rollouts
/// (with `monte_carlo_precision`, a multiple of `monte_carlo_episodes` up to the most it allows);
/// `mu_by_kind` holds, for each kind of combined sequence, one entry per feature within the
/// same bounds when the job flies stratified rollouts ([`crate::experiment::stratifies`]; not
/// for iteration 0), and nothing otherwise; the curve has one entry per DQN episode at most
/// (none for iteration 0), its returns within what a unit-norm reward can add up to over the
/// horizon, its losses finite and not negative,
/// its ε (and the ε after the iteration) within 0 to 1.
pub fn iteration(
    job: &IterationJob,
    mu: &FeatureExpectation,
    mu_by_kind: &[Vec<f64>],
    curve: &TrainingCurve,
    epsilon: f64,
    took: f64,
) -> Result<(), String> {
    let config = &job.config;
    let map = FeatureMap::new(config.features, config.world.camera.height);
    let dimension = map.dimension();
    if mu.mean.len() != dimension || mu.std.len() != dimension {
        return Err(format!(
            "mu has {} entries and mu_std {}, the feature map {dimension}",
            mu.mean.len(),
            mu.std.len()
        ));
    }
    let mass = irl::horizon_mass(config.dqn.discount, job.task.horizon());
    let most = mass * (1.0 + 1e-9);
    for (name, values) in [("mu", &mu.mean), ("mu_std", &mu.std)] {
        if let Some(index) =
            values.iter().position(|v| !(v.is_finite() && (0.0..=most).contains(v)))
        {
            return Err(format!(
                "{name}[{index}] is {}: every entry is 0 to the horizon's discounted mass {mass}",
                values[index]
            ));
        }
    }
    for block in Block::ALL {
        if !Block::owned_by(job.task).contains(&block)
            && let Some(index) = map.block_range(block).find(|i| mu.mean[*i] != 0.0)
        {
            return Err(format!(
                "mu[{index}] is {}, in the {} block, which the {} task does not own",
                mu.mean[index],
                block.name(),
                job.task
            ));
        }
    }
    let kinds = if job.index > 0 && stratifies(job.task, config) {
        sequence_kinds(&config.world.scenario).len()
    } else {
        0
    };
    if mu_by_kind.len() != kinds {
        return Err(format!(
            "mu_by_kind holds {} kinds of sequence, but iteration {} of this job has {kinds}",
            mu_by_kind.len(),
            job.index
        ));
    }
    for (kind, values) in mu_by_kind.iter().enumerate() {
        if values.len() != dimension {
            return Err(format!(
                "mu_by_kind[{kind}] has {} entries, the feature map {dimension}",
                values.len()
            ));
        }
        if let Some(index) =
            values.iter().position(|v| !(v.is_finite() && (0.0..=most).contains(v)))
        {
            return Err(format!(
                "mu_by_kind[{kind}][{index}] is {}: every entry is 0 to the horizon's \
                 discounted mass {mass}",
                values[index]
            ));
        }
    }
    let fewest = config.monte_carlo_episodes;
    let most = if job.index == 0 { fewest } else { config.most_rollouts() };
    if mu.trajectories < fewest || mu.trajectories > most || !mu.trajectories.is_multiple_of(fewest)
    {
        return Err(if fewest == most {
            format!("{} rollouts, but the job asks for {fewest}", mu.trajectories)
        } else {
            format!(
                "{} rollouts, but the job asks for a multiple of {fewest} up to {most}",
                mu.trajectories
            )
        });
    }
    let episodes = curve.returns.len();
    let allowed = config.dqn_episodes_at(job.index);
    if episodes > allowed {
        return Err(format!(
            "a training curve of {episodes} episodes, but iteration {} trains {allowed}",
            job.index
        ));
    }
    if curve.losses.len() != episodes || curve.epsilons.len() != episodes {
        return Err("the training curve's series differ in length".into());
    }
    // A reward is w · φ with |w| = 1 and at most one entry of φ set per block.
    let largest = 4.0 * job.task.horizon() as f64;
    if let Some(index) = curve.returns.iter().position(|r| !(r.is_finite() && r.abs() <= largest)) {
        return Err(format!(
            "returns[{index}] is {}: a return is finite and at most {largest} in size",
            curve.returns[index]
        ));
    }
    if let Some(index) = curve.losses.iter().position(|l| !(l.is_finite() && *l >= 0.0)) {
        return Err(format!(
            "losses[{index}] is {}: a loss is finite and not negative",
            curve.losses[index]
        ));
    }
    if let Some(index) = curve.epsilons.iter().position(|e| !(0.0..=1.0).contains(e)) {
        return Err(format!("epsilons[{index}] is {}: ε is 0 to 1", curve.epsilons[index]));
    }
    if !(0.0..=1.0).contains(&epsilon) {
        return Err(format!("epsilon is {epsilon}: ε is 0 to 1"));
    }
    seconds(took)
}

/// A policy file fits `task` and `config`: it reads, flies `task`, has the network `config`
/// asks for (the task's state width, the hidden layers, its action count) with finite weights,
/// and the task's normalisation in `config`'s world. An iteration's policy is one network: an
/// ensemble is built by the coordinator from checked ones, never taken from a worker.
pub fn policy(bytes: &[u8], task: Task, config: &ResolvedConfig) -> Result<Policy, String> {
    let policy = Policy::from_safetensors(bytes).map_err(|e| format!("policy: {e}"))?;
    if policy.task != task {
        return Err(format!("policy: it flies {}, the job {task}", policy.task));
    }
    if !policy.members.is_empty() {
        return Err(format!(
            "policy: an ensemble of {} networks, where an iteration's policy is one",
            policy.members.len() + 1
        ));
    }
    let sizes = network_sizes(task, &config.hidden);
    if policy.network.sizes() != sizes {
        return Err(format!(
            "policy: layer sizes {:?}, but the job's network is {sizes:?}",
            policy.network.sizes()
        ));
    }
    if policy.network.parameters().iter().any(|w| !w.is_finite()) {
        return Err("policy: a weight is not finite".into());
    }
    if policy.normalisation != Normalisation::for_task(task, &config.world) {
        return Err(format!("policy: its normalisation is not the {task} task's"));
    }
    Ok(policy)
}

/// A learner state fits the job's DQN configuration and network, every number in it finite.
pub fn learner_state(bytes: &[u8], task: Task, config: &ResolvedConfig) -> Result<(), String> {
    Dqn::check_state(&config.dqn, &network_sizes(task, &config.hidden), bytes)
        .map_err(|e| e.to_string())
}

/// A learner-state delta fits the job's DQN configuration and network, appends no more
/// transitions than the memory holds, every number in it finite, and relabels the memory for
/// the job's weights or not at all.
pub fn learner_delta(
    bytes: &[u8],
    task: Task,
    config: &ResolvedConfig,
    weights: &[f64],
) -> Result<crate::learner::dqn::DeltaSummary, String> {
    Dqn::check_delta(&config.dqn, &network_sizes(task, &config.hidden), weights, bytes)
        .map_err(|e| e.to_string())
}

/// Behavioural cloning's accuracy (a fraction) and time.
pub fn cloning(accuracy: f64, took: f64) -> Result<(), String> {
    if !(0.0..=1.0).contains(&accuracy) {
        return Err(format!("accuracy is {accuracy}: a fraction, 0 to 1"));
    }
    seconds(took)
}

/// An evaluation's results: one per case asked for, in order, each checked against its
/// trajectory ([`CaseResult::check`]).
pub fn evaluation(task: Task, cases: &[TestCase], results: &[CaseResult]) -> Result<(), String> {
    if results.len() != cases.len() {
        return Err(format!("{} case results for {} cases", results.len(), cases.len()));
    }
    for (index, (result, case)) in results.iter().zip(cases).enumerate() {
        result.check(task, case).map_err(|e| format!("cases[{index}]: {e}"))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cancel::Cancel;
    use crate::evaluation::{TrajectoryPoint, run_case, test_cases};
    use crate::experiment::{ExperimentConfig, fresh_learner, run_iteration};
    use crate::learner::Learner;
    use crate::sim::WorldConfig;

    fn climb_job(index: usize) -> IterationJob {
        let mut config = ExperimentConfig::default().resolve(Task::Climb);
        config.dqn_episodes = 2;
        config.monte_carlo_episodes = 2;
        config.dqn.warm_up = 10;
        let dimension = FeatureMap::new(config.features, config.world.camera.height).dimension();
        let mut weights = vec![0.0; dimension];
        weights[dimension - 2] = 1.0;
        IterationJob {
            task: Task::Climb,
            config,
            seed: 3,
            index,
            candidate: 0,
            weights: if index == 0 { Vec::new() } else { weights },
            epsilon: 1.0,
            margin: if index == 0 { 0.0 } else { 1.0 },
        }
    }

    /// What a real iteration produces passes; each kind of bad number is refused by name.
    #[test]
    fn an_iteration_passes_and_every_bad_number_is_refused() {
        let job = climb_job(1);
        let output = run_iteration(&job, None, Learner::Native, &Cancel::never()).unwrap();
        let good = || (output.mu.clone(), output.curve.clone());
        iteration(&job, &output.mu, &[], &output.curve, output.epsilon, 1.5).unwrap();
        let zero = run_iteration(&climb_job(0), None, Learner::Native, &Cancel::never()).unwrap();
        iteration(&climb_job(0), &zero.mu, &[], &zero.curve, zero.epsilon, 0.1).unwrap();
        let refused = |mu: FeatureExpectation, curve: TrainingCurve, epsilon: f64, took: f64| {
            iteration(&job, &mu, &[], &curve, epsilon, took).unwrap_err()
        };
        let (mut mu, curve) = good();
        mu.mean[3] = f64::NAN;
        assert!(refused(mu, curve, 0.5, 1.0).contains("mu[3]"));
        let (mut mu, curve) = good();
        mu.mean[1] = 1e9;
        assert!(refused(mu, curve, 0.5, 1.0).contains("mu[1]"));
        let (mut mu, curve) = good();
        mu.std[0] = -1.0;
        assert!(refused(mu, curve, 0.5, 1.0).contains("mu_std[0]"));
        let (mut mu, curve) = good();
        mu.trajectories = 4_000_000;
        assert!(refused(mu, curve, 0.5, 1.0).contains("rollouts"));
        let (mu, mut curve) = good();
        curve.returns[0] = f64::INFINITY;
        assert!(refused(mu, curve, 0.5, 1.0).contains("returns[0]"));
        let (mu, mut curve) = good();
        curve.losses[1] = f64::NAN;
        assert!(refused(mu, curve, 0.5, 1.0).contains("losses[1]"));
        let (mu, mut curve) = good();
        curve.epsilons[0] = 2.0;
        assert!(refused(mu, curve, 0.5, 1.0).contains("epsilons[0]"));
        let (mu, curve) = good();
        assert!(refused(mu, curve, f64::NAN, 1.0).contains("epsilon"));
        let (mu, curve) = good();
        assert!(refused(mu, curve, 0.5, f64::INFINITY).contains("seconds"));
        let (mu, mut curve) = good();
        curve.returns.extend([0.0; 3]);
        curve.losses.extend([0.0; 3]);
        curve.epsilons.extend([0.5; 3]);
        assert!(refused(mu, curve, 0.5, 1.0).contains("training curve"));
        // Mass in a block the climb task does not own.
        let (mut mu, curve) = good();
        mu.mean[0] = 1.0;
        assert!(refused(mu, curve, 0.5, 1.0).contains("distance block"));
    }

    /// With `worst-kind` a combined iteration after π⁽⁰⁾ reports μ on each kind of sequence, and
    /// nothing else does; a kind missing, one too many, or a bad entry is refused by name.
    #[test]
    fn the_stratified_feature_expectations_are_the_jobs_kinds_each_in_bounds() {
        let mut job = climb_job(1);
        job.task = Task::Combined;
        job.config = ExperimentConfig::default().resolve(Task::Combined);
        job.config.selection = irl::Selection::WorstKind;
        job.config.dqn_episodes = 1;
        job.config.monte_carlo_episodes = 1;
        job.config.dqn.warm_up = 10;
        job.config.hidden = vec![8];
        job.config.dqn.hidden = vec![8];
        let dimension =
            FeatureMap::new(job.config.features, job.config.world.camera.height).dimension();
        job.weights = vec![0.0; dimension];
        job.weights[0] = 1.0;
        let output = run_iteration(&job, None, Learner::Native, &Cancel::never()).unwrap();
        assert_eq!(output.mu_by_kind.len(), 4);
        let check = |mu_by_kind: &[Vec<f64>]| {
            iteration(&job, &output.mu, mu_by_kind, &output.curve, output.epsilon, 1.0)
        };
        check(&output.mu_by_kind).unwrap();
        assert!(check(&output.mu_by_kind[..3]).unwrap_err().contains("holds 3 kinds"));
        let mut more = output.mu_by_kind.clone();
        more.push(output.mu.mean.clone());
        assert!(check(&more).unwrap_err().contains("holds 5 kinds"));
        let mut bad = output.mu_by_kind.clone();
        bad[2][7] = f64::NAN;
        assert!(check(&bad).unwrap_err().contains("mu_by_kind[2][7]"));
        bad[2][7] = -1.0;
        assert!(check(&bad).unwrap_err().contains("mu_by_kind[2][7]"));
        let mut short = output.mu_by_kind.clone();
        short[1].pop();
        assert!(check(&short).unwrap_err().contains("mu_by_kind[1] has"));
        // π⁽⁰⁾ and `closest`'s iterations report none.
        let mut closest = job.clone();
        closest.config.selection = irl::Selection::Closest;
        let plain = run_iteration(&closest, None, Learner::Native, &Cancel::never()).unwrap();
        assert!(plain.mu_by_kind.is_empty());
        let with_kinds = iteration(&closest, &plain.mu, &output.mu_by_kind, &plain.curve, 0.5, 1.0);
        assert!(with_kinds.unwrap_err().contains("has 0"));
    }

    #[test]
    fn a_policy_must_fit_the_job_and_a_learner_state_its_network() {
        let job = climb_job(1);
        let output = run_iteration(&job, None, Learner::Native, &Cancel::never()).unwrap();
        let policy_of = |task: Task, config: &ResolvedConfig, dqn: &Dqn| {
            crate::experiment::policy_of(
                crate::experiment::Method::Irl,
                task,
                config,
                1,
                dqn.network(),
                1,
                &crate::experiment::Compute::of(Learner::Native),
            )
        };
        let bytes = policy_of(Task::Climb, &job.config, &output.dqn).to_safetensors().unwrap();
        policy(&bytes, Task::Climb, &job.config).unwrap();
        let one = policy_of(Task::Climb, &job.config, &output.dqn);
        let pair = Policy::ensemble(vec![one.clone(), one]).unwrap().to_safetensors().unwrap();
        let error = policy(&pair, Task::Climb, &job.config).unwrap_err();
        assert!(error.contains("an ensemble of 2 networks"), "{error}");
        // Another task's policy, other layer sizes, NaN weights.
        let combined = ExperimentConfig::default().resolve(Task::Combined);
        let other =
            policy_of(Task::Combined, &combined, &fresh_learner(Task::Combined, &combined, 1, 1))
                .to_safetensors()
                .unwrap();
        assert!(policy(&other, Task::Climb, &job.config).unwrap_err().contains("flies combined"));
        let mut small = job.config.clone();
        small.hidden = vec![2, 3];
        small.dqn.hidden = vec![2, 3];
        let shaped = policy_of(Task::Climb, &small, &fresh_learner(Task::Climb, &small, 1, 1));
        let shaped_bytes = shaped.to_safetensors().unwrap();
        assert!(
            policy(&shaped_bytes, Task::Climb, &job.config).unwrap_err().contains("layer sizes")
        );
        let mut poisoned = Policy::from_safetensors(&bytes).unwrap();
        poisoned.network.parameters_mut()[7] = f32::NAN;
        let poisoned = poisoned.to_safetensors().unwrap();
        assert!(policy(&poisoned, Task::Climb, &job.config).unwrap_err().contains("not finite"));
        // The learner state: its own passes; another network's is refused.
        learner_state(&output.dqn.to_bytes(), Task::Climb, &job.config).unwrap();
        let other_state = fresh_learner(Task::Climb, &small, 1, 1).to_bytes();
        assert!(learner_state(&other_state, Task::Climb, &job.config).is_err());
        assert!(learner_state(b"not a state", Task::Climb, &job.config).is_err());
        // A replay memory holding a state that is not finite.
        let mut poisoned = output.dqn.clone();
        poisoned.observe_only(&crate::learner::Experience {
            state: &[f32::NAN, 1.0],
            action: 0,
            reward: 0.0,
            features: crate::learner::RewardFeatures::UNKNOWN,
            next_state: &[1.0, 1.0],
            terminal: false,
        });
        let refused = learner_state(&poisoned.to_bytes(), Task::Climb, &job.config).unwrap_err();
        assert!(refused.contains("replay.states") && refused.contains("not finite"), "{refused}");
        // What the check passes, the learner reads.
        Dqn::from_bytes(job.config.dqn.clone(), &output.dqn.to_bytes()).unwrap();
    }

    #[test]
    fn a_case_result_must_be_the_one_its_trajectory_gives() {
        let case = test_cases(Task::Climb, 4, 1)[0];
        let mut agent = |_: &crate::sim::CameraReading| 2usize;
        let result = run_case(Task::Climb, WorldConfig::default(), &case, &mut agent).unwrap();
        evaluation(Task::Climb, &[case], std::slice::from_ref(&result)).unwrap();
        let refused = |edit: &dyn Fn(&mut CaseResult)| {
            let mut bad = result.clone();
            edit(&mut bad);
            evaluation(Task::Climb, &[case], &[bad]).unwrap_err()
        };
        let distance = |r: &mut CaseResult| r.distance_error.as_mut().unwrap().mean = f64::NAN;
        assert!(refused(&distance).contains("distance_error.mean"));
        let radius = |r: &mut CaseResult| r.radius_error.as_mut().unwrap().mean = f64::INFINITY;
        assert!(refused(&radius).contains("radius_error.mean"));
        assert!(
            refused(&|r| r.radius_error.as_mut().unwrap().std += 1.0).contains("radius_error.std")
        );
        assert!(refused(&|r| r.lost_steps += 1).contains("lost_steps"));
        assert!(refused(&|r| r.distance_error = None).contains("distance_error is missing"));
        assert!(refused(&|r| r.in_view_rate = 1.5).contains("in_view_rate"));
        assert!(refused(&|r| r.steps = 4_000_000_000).contains("steps"));
        assert!(refused(&|r| r.case.seed ^= 1).contains("not"));
        assert!(refused(&|r| r.trajectory[3].ra_a = f64::NAN).contains("point 3"));
        assert!(
            refused(&|r| {
                r.trajectory.push(TrajectoryPoint { in_view: true, ..r.trajectory[0] });
                r.steps += 1;
            })
            .contains("horizon")
        );
        assert!(evaluation(Task::Climb, &[case, case], &[result]).unwrap_err().contains("2 cases"));
        assert!(cloning(f64::NAN, 1.0).is_err() && cloning(0.5, -1.0).is_err());
        cloning(0.5, 1.0).unwrap();
    }
}
