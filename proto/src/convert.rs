//! Conversions between the protocol's messages and `abs-core`'s types. Nothing else in the
//! workspace builds or takes apart a protocol message field by field.

use abs_core::Task;
use abs_core::evaluation::{CaseResult, ErrorSteps, TestCase, TrajectoryPoint};
use abs_core::experiment::{Compute, IterationJob, ResolvedConfig};
use abs_core::irl::FeatureExpectation;
use abs_core::metrics::MeanStd;
use abs_core::training::TrainingCurve;

use crate::v1;

/// A message that does not make sense.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Invalid(pub String);

impl std::fmt::Display for Invalid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Invalid {}

fn task(name: &str) -> Result<Task, Invalid> {
    name.parse().map_err(|_| Invalid(format!("unknown task {name:?}")))
}

/// The message of an iteration job, with the learner state to warm-start from.
pub fn train_iteration(
    job: &IterationJob,
    warm_start: Vec<u8>,
    warm_start_attempt: String,
) -> v1::TrainIteration {
    v1::TrainIteration {
        task: job.task.name().to_owned(),
        config_json: serde_json::to_string(&job.config).unwrap_or_default(),
        seed: job.seed,
        iteration: job.index as u32,
        candidate: job.candidate as u32,
        weights: job.weights.clone(),
        epsilon: job.epsilon,
        warm_start,
        warm_start_attempt,
        margin: job.margin,
    }
}

/// The iteration job a message describes.
pub fn iteration_job(message: &v1::TrainIteration) -> Result<IterationJob, Invalid> {
    let config: ResolvedConfig = serde_json::from_str(&message.config_json)
        .map_err(|error| Invalid(format!("config_json: {error}")))?;
    let task = task(&message.task)?;
    if message.iteration > 0 && message.weights.len() != expected_dimension(&config) {
        return Err(Invalid(format!(
            "weights has {} entries, the feature map {}",
            message.weights.len(),
            expected_dimension(&config)
        )));
    }
    if !(message.margin.is_finite() && message.margin >= 0.0) {
        return Err(Invalid(format!("margin is {}: t is finite and at least 0", message.margin)));
    }
    Ok(IterationJob {
        task,
        config,
        seed: message.seed,
        index: message.iteration as usize,
        candidate: message.candidate as usize,
        weights: message.weights.clone(),
        epsilon: message.epsilon,
        margin: message.margin,
    })
}

fn expected_dimension(config: &ResolvedConfig) -> usize {
    abs_core::features::FeatureMap::new(config.features, config.world.camera.height).dimension()
}

/// The longest backend or kernel name a worker may report.
pub const MAX_COMPUTE_NAME: usize = 32;

/// Most kinds of combined sequence a result may report μ for: the four periods' up-or-down
/// spread patterns.
pub const MAX_SEQUENCE_KINDS: usize = 16;

/// Whether a backend or kernel name is one a record may hold: 1 to [`MAX_COMPUTE_NAME`] ASCII
/// letters, digits, `-` or `_`.
pub fn is_compute_name(name: &str) -> bool {
    (1..=MAX_COMPUTE_NAME).contains(&name.len())
        && name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
}

/// What a worker sends back for an iteration.
pub struct IterationResult {
    /// μ of the iteration's policy.
    pub mu: FeatureExpectation,
    /// μ of the policy on each kind of combined sequence (with `worst-kind`; else empty).
    pub mu_by_kind: Vec<Vec<f64>>,
    /// The DQN's curve.
    pub curve: TrainingCurve,
    /// ε after the iteration.
    pub epsilon: f64,
    /// The policy (abs-policy safetensors).
    pub policy: Vec<u8>,
    /// The learner state (abs-dqn-state safetensors), or a delta (abs-dqn-delta) onto the
    /// state of the attempt `learner_state_base` names.
    pub learner_state: Vec<u8>,
    /// The attempt whose learner state a delta applies to; empty with a whole state.
    pub learner_state_base: String,
    /// Seconds the worker spent.
    pub seconds: f64,
    /// The backend and kernel that computed it.
    pub compute: Compute,
}

/// The message of an iteration's result.
pub fn train_iteration_result(result: IterationResult) -> v1::TrainIterationResult {
    v1::TrainIterationResult {
        rollouts: result.mu.trajectories as u32,
        mu: result.mu.mean,
        mu_std: result.mu.std,
        mu_by_kind: result.mu_by_kind.concat(),
        returns: result.curve.returns,
        losses: result.curve.losses,
        epsilons: result.curve.epsilons,
        epsilon: result.epsilon,
        policy: result.policy,
        learner_state: result.learner_state,
        learner_state_base: result.learner_state_base,
        seconds: result.seconds,
        backend: result.compute.backend,
        kernel: result.compute.kernel,
    }
}

/// An iteration's result from its message, checked against the feature dimension.
pub fn iteration_result(
    message: v1::TrainIterationResult,
    dimension: usize,
) -> Result<IterationResult, Invalid> {
    if message.mu.len() != dimension || message.mu_std.len() != dimension {
        return Err(Invalid(format!(
            "mu has {} entries and mu_std {}, the feature map {dimension}",
            message.mu.len(),
            message.mu_std.len()
        )));
    }
    for (name, values) in [("mu", &message.mu), ("mu_std", &message.mu_std)] {
        if let Some(index) = values.iter().position(|v| !v.is_finite()) {
            return Err(Invalid(format!("{name}[{index}] is {}: not finite", values[index])));
        }
    }
    if dimension == 0
        || !message.mu_by_kind.len().is_multiple_of(dimension)
        || message.mu_by_kind.len() > MAX_SEQUENCE_KINDS * dimension
    {
        return Err(Invalid(format!(
            "mu_by_kind has {} entries: a whole number of kinds of {dimension}, at most \
             {MAX_SEQUENCE_KINDS}",
            message.mu_by_kind.len()
        )));
    }
    if let Some(index) = message.mu_by_kind.iter().position(|v| !v.is_finite()) {
        return Err(Invalid(format!(
            "mu_by_kind[{}][{}] is {}: not finite",
            index / dimension,
            index % dimension,
            message.mu_by_kind[index]
        )));
    }
    for (field, value) in [("backend", &message.backend), ("kernel", &message.kernel)] {
        if !is_compute_name(value) {
            return Err(Invalid(format!(
                "{field} {value:?} is not a name of 1 to {MAX_COMPUTE_NAME} letters, digits, \
                 '-' or '_'"
            )));
        }
    }
    let episodes = message.returns.len();
    if message.losses.len() != episodes || message.epsilons.len() != episodes {
        return Err(Invalid("the training curve's series differ in length".into()));
    }
    Ok(IterationResult {
        mu: FeatureExpectation {
            mean: message.mu,
            std: message.mu_std,
            trajectories: message.rollouts as usize,
        },
        mu_by_kind: message.mu_by_kind.chunks(dimension).map(<[f64]>::to_vec).collect(),
        curve: TrainingCurve {
            returns: message.returns,
            losses: message.losses,
            epsilons: message.epsilons,
        },
        epsilon: message.epsilon,
        policy: message.policy,
        learner_state: message.learner_state,
        learner_state_base: message.learner_state_base,
        seconds: message.seconds,
        compute: Compute { backend: message.backend, kernel: message.kernel },
    })
}

/// A test case's message.
pub fn test_case(case: &TestCase) -> v1::TestCase {
    v1::TestCase {
        seed: case.seed,
        sequence: case
            .sequence
            .map(|s| s.iter().map(|p| u32::from(*p)).collect())
            .unwrap_or_default(),
    }
}

/// The test case a message describes.
/// The test case a message describes (an empty sequence is none), checked as every front end
/// checks a case (`TestCase::new`).
pub fn case(message: &v1::TestCase) -> Result<TestCase, Invalid> {
    let numbers: Vec<i64> = message.sequence.iter().map(|p| i64::from(*p)).collect();
    let sequence = (!numbers.is_empty()).then_some(numbers.as_slice());
    TestCase::new(message.seed, sequence).map_err(|e| Invalid(e.to_string()))
}

/// A case result's message.
pub fn case_result(result: &CaseResult) -> v1::CaseResult {
    v1::CaseResult {
        case: Some(test_case(&result.case)),
        distance_mean: result.distance_error.map_or(0.0, |e| e.mean),
        distance_std: result.distance_error.map_or(0.0, |e| e.std),
        radius_mean: result.radius_error.map_or(0.0, |e| e.mean),
        radius_std: result.radius_error.map_or(0.0, |e| e.std),
        in_view_rate: result.in_view_rate,
        steps: result.steps as u32,
        lost_steps: result.lost_steps as u32,
        trajectory: result
            .trajectory
            .iter()
            .map(|p| v1::TrajectoryPoint {
                cx: p.cx,
                cy: p.cy,
                ugv_x: p.ugv_x,
                ugv_y: p.ugv_y,
                ra_i: p.ra_i,
                ra_a: p.ra_a,
                in_view: p.in_view,
            })
            .collect(),
    }
}

/// The case result a message carries.
pub fn result_of_case(message: &v1::CaseResult) -> Result<CaseResult, Invalid> {
    let case =
        case(message.case.as_ref().ok_or_else(|| Invalid("a case result has no case".into()))?)?;
    Ok(CaseResult {
        case,
        // The errors are over the in-view steps: none when every step was lost.
        distance_error: (message.lost_steps < message.steps)
            .then_some(MeanStd { mean: message.distance_mean, std: message.distance_std }),
        radius_error: (message.lost_steps < message.steps)
            .then_some(MeanStd { mean: message.radius_mean, std: message.radius_std }),
        in_view_rate: message.in_view_rate,
        lost_steps: message.lost_steps as usize,
        steps: message.steps as usize,
        errors: ErrorSteps::InView,
        trajectory: message
            .trajectory
            .iter()
            .map(|p| TrajectoryPoint {
                cx: p.cx,
                cy: p.cy,
                ugv_x: p.ugv_x,
                ugv_y: p.ugv_y,
                ra_i: p.ra_i,
                ra_a: p.ra_a,
                in_view: p.in_view,
            })
            .collect(),
    })
}

/// The task a message names.
pub fn task_named(name: &str) -> Result<Task, Invalid> {
    task(name)
}

#[cfg(test)]
mod tests {
    use super::*;
    use abs_core::experiment::ExperimentConfig;

    #[test]
    fn iteration_jobs_and_cases_survive_the_round_trip() {
        let job = IterationJob {
            task: Task::Climb,
            config: ExperimentConfig::default().resolve(Task::Climb),
            seed: 9,
            index: 3,
            candidate: 1,
            weights: vec![
                0.1;
                expected_dimension(&ExperimentConfig::default().resolve(Task::Climb))
            ],
            epsilon: 0.5,
            margin: 2.5,
        };
        let message = train_iteration(&job, vec![1, 2], "a".into());
        assert_eq!(iteration_job(&message), Ok(job));
        let mut short = message.clone();
        short.weights.pop();
        assert!(iteration_job(&short).unwrap_err().0.contains("weights has"));
        for margin in [f64::NAN, -1.0, f64::INFINITY] {
            let bad = v1::TrainIteration { margin, ..message.clone() };
            assert!(iteration_job(&bad).unwrap_err().0.contains("margin is"), "{margin}");
        }
        let case_ = TestCase { seed: 5, sequence: Some([1, 2, 3, 4]) };
        assert_eq!(case(&test_case(&case_)), Ok(case_));
        let bad = v1::TestCase { seed: 1, sequence: vec![1, 5, 2, 3] };
        assert!(case(&bad).is_err());
    }
}
