//! Evaluation (docs/method.md §9): test cases, per-case metrics and trajectories for any agent (a
//! learned policy or the demonstrator), and Welch's t-test against the demonstrator.
//!
//! Test-case seeds come from their own seed space (the top bit set), and every training or
//! demonstration seed from the other half (top bit clear), so the two never meet.

use serde::{Deserialize, Serialize};

use crate::demonstrator::{Demonstrator, DemonstratorConfig};
pub use crate::metrics::ErrorSteps;
use crate::metrics::{MeanStd, MetricsAccumulator, StepMetrics};
use crate::random::derive_seed;
use crate::sim::scenario::{self, Pattern, ScenarioChoice};
use crate::sim::{CameraReading, World, WorldConfig};
use crate::task::Task;

pub use crate::random::{evaluation_seed, training_seed};

/// One test case: a world seed and, for combined, the pattern sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TestCase {
    /// The world seed (in the evaluation half of the seed space when made by [`test_cases`]).
    pub seed: u64,
    /// Pattern numbers 1–4, for the combined task.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sequence: Option<[u8; 4]>,
}

/// Why a test case given by a client was refused: the field (`sequence`, `sequence[2]`) and
/// the problem. Every front end (REST, CLI, Python, the worker protocol) refuses a case with
/// this one message, prefixed with where the case came in (`cases[3].`).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {problem}")]
pub struct CaseError {
    /// The field within the case.
    pub field: String,
    /// What is wrong with it.
    pub problem: String,
}

impl CaseError {
    fn sequence(problem: impl Into<String>) -> CaseError {
        CaseError { field: "sequence".into(), problem: problem.into() }
    }
}

/// A test case as a client writes it — a REST body's `cases[i]`, a case list from Python, `abs
/// evaluate --seed S --sequence 1,2,3,4` — before it is checked: `{"seed": S, "sequence": [1,
/// 2, 3, 4]}`, the seed a number or a decimal string, the sequence optional, no other field.
/// [`CaseSpec::test_case`] is the one check every front end makes of it.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaseSpec {
    /// The client's world seed (moved into the evaluation half of the seed space when checked).
    pub seed: crate::random::Seed,
    /// Pattern numbers, for the combined task.
    #[serde(default)]
    pub sequence: Option<Vec<i64>>,
}

impl CaseSpec {
    /// The test case this spec names, its seed moved into the evaluation half of the seed space
    /// ([`evaluation_seed`]) and its sequence's numbers checked ([`TestCase::new`]); what the
    /// task and world allow is [`TestCase::check`]'s (the service makes it where the experiment
    /// is known). A refusal names the field (`sequence[2]: ...`); the caller prefixes where the
    /// case came in (`cases[3].`).
    pub fn case(&self) -> Result<TestCase, CaseError> {
        TestCase::new(evaluation_seed(self.seed.0), self.sequence.as_deref())
    }

    /// [`CaseSpec::case`], checked for `task` in `world` too.
    pub fn test_case(&self, task: Task, world: &WorldConfig) -> Result<TestCase, CaseError> {
        let case = self.case()?;
        case.check(task, world)?;
        Ok(case)
    }
}

impl TestCase {
    /// A case as a client gives it: `seed` as it is, and for the combined task four pattern
    /// numbers, each 1 to 4 (refused naming `sequence[j]`). The seed is not moved into the
    /// evaluation half of the seed space here: callers that take a client's seed do that
    /// ([`evaluation_seed`]).
    pub fn new(seed: u64, sequence: Option<&[i64]>) -> Result<TestCase, CaseError> {
        let sequence = match sequence {
            None => None,
            Some(numbers) => {
                if numbers.len() != 4 {
                    return Err(CaseError::sequence(format!(
                        "give 4 pattern numbers, got {}",
                        numbers.len()
                    )));
                }
                let mut patterns = [0u8; 4];
                for (index, (slot, number)) in patterns.iter_mut().zip(numbers).enumerate() {
                    *slot = u8::try_from(*number)
                        .ok()
                        .filter(|n| Pattern::from_number(*n).is_some())
                        .ok_or_else(|| CaseError {
                            field: format!("sequence[{index}]"),
                            problem: format!(
                                "pattern {number} is not one of 1 (separation-left), 2 \
                                 (cohesion-right), 3 (separation-right), 4 (cohesion-left)"
                            ),
                        })?;
                }
                Some(patterns)
            }
        };
        Ok(TestCase { seed, sequence })
    }

    /// Check the case for `task` in `world`: a sequence only for the combined task, whose
    /// patterns are 1 to 4 and keep the group's spread within the world's bounds.
    pub fn check(&self, task: Task, world: &WorldConfig) -> Result<(), CaseError> {
        let Some(numbers) = self.sequence else { return Ok(()) };
        if task != Task::Combined {
            return Err(CaseError::sequence(format!(
                "a pattern sequence applies to the combined task only, not to {task}"
            )));
        }
        let wide: Vec<i64> = numbers.iter().map(|n| i64::from(*n)).collect();
        TestCase::new(self.seed, Some(&wide))?;
        let patterns =
            scenario::parse_sequence(&numbers).map_err(|e| CaseError::sequence(e.to_string()))?;
        scenario::sequence_start(&patterns, &world.scenario)
            .map_err(|e| CaseError::sequence(e.to_string()))?;
        Ok(())
    }

    /// The scenario choice for this case.
    pub fn choice(&self, task: Task) -> Result<ScenarioChoice, scenario::Error> {
        match (self.sequence, task) {
            (Some(numbers), Task::Combined) => {
                Ok(ScenarioChoice::Sequence(scenario::parse_sequence(&numbers)?))
            }
            (Some(_), other) => Err(scenario::Error::NotCombined(other)),
            (None, _) => Ok(ScenarioChoice::Random),
        }
    }
}

/// `count` test cases for `task` from `seed`: the same for every agent compared; for combined,
/// random valid 4-period sequences.
pub fn test_cases(task: Task, seed: u64, count: usize) -> Vec<TestCase> {
    (0..count)
        .map(|index| {
            let case_seed = evaluation_seed(derive_seed(seed ^ 0x7E57_CA5E, index as u64));
            let sequence = (task == Task::Combined).then(|| {
                // Draw the sequence the way a random scenario would, then pin it.
                let mut world = World::new(task, WorldConfig::default());
                world.reset(case_seed);
                world.scenario().patterns.map(|p| p.map(|pattern: Pattern| pattern as u8))
            });
            TestCase { seed: case_seed, sequence: sequence.flatten() }
        })
        .collect()
}

/// Validation cases for the combined task: `per_kind` of each of `kinds` (see
/// [`sequence_kinds`](crate::sim::sequence_kinds)), each period's turn drawn from `rng`, with
/// world seeds from `seed` in the training half of the seed space (never a test case). The tail
/// study (docs/results.md "The tail") decides on these.
pub fn validation_cases(
    kinds: &[[i8; 4]],
    seed: u64,
    per_kind: u64,
    rng: &mut crate::random::Rng,
) -> Vec<TestCase> {
    let mut cases = Vec::new();
    for (kind, signs) in kinds.iter().enumerate() {
        for index in 0..per_kind {
            let patterns = crate::sim::sequence_of_kind(*signs, rng);
            cases.push(TestCase {
                seed: training_seed(derive_seed(seed ^ 0x7A11_DA7E, (kind as u64) << 8 | index)),
                sequence: Some(patterns.map(|pattern| pattern as u8)),
            });
        }
    }
    cases
}

/// One step of a trajectory, for the paper's Fig. 5 (ideal vs actual circle): the whole group
/// as it truly is, seen or not (what the errors measure).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryPoint {
    /// UAV centre, px.
    pub cx: f64,
    /// UAV centre, px.
    pub cy: f64,
    /// UGV centre of mass, px.
    pub ugv_x: f64,
    /// UGV centre of mass, px.
    pub ugv_y: f64,
    /// Ideal radius, px.
    pub ra_i: f64,
    /// Actual radius, px.
    pub ra_a: f64,
    /// All UGVs in view.
    pub in_view: bool,
}

impl From<&CameraReading> for TrajectoryPoint {
    fn from(reading: &CameraReading) -> Self {
        TrajectoryPoint {
            cx: reading.cx,
            cy: reading.cy,
            ugv_x: reading.truth.ugv_x,
            ugv_y: reading.truth.ugv_y,
            ra_i: reading.ra_i,
            ra_a: reading.truth.ra_a,
            in_view: reading.all_in_view,
        }
    }
}

/// The metrics of one agent on one case.
///
/// The errors are summarised over the steps `errors` names: by default the steps with every
/// UGV inside the image, the steps with a UGV outside it counted apart in `lost_steps` (see
/// [`ErrorSteps`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaseResult {
    /// The case.
    pub case: TestCase,
    /// Distance error over the counted steps, px; `None` when no step counts (every step lost).
    pub distance_error: Option<MeanStd>,
    /// Radius error over the counted steps, px²; `None` when no step counts.
    pub radius_error: Option<MeanStd>,
    /// Fraction of steps with all UGVs in view.
    pub in_view_rate: f64,
    /// Steps with a UGV outside the image (or behind the image plane).
    #[serde(default)]
    pub lost_steps: usize,
    /// Steps flown.
    pub steps: usize,
    /// Which steps the errors are over.
    #[serde(default)]
    pub errors: ErrorSteps,
    /// Every frame after each action.
    pub trajectory: Vec<TrajectoryPoint>,
}

/// Fly one case with `agent` (which sees camera readings only) for the full horizon. A lost
/// UGV does not end an evaluation: the agent flies on and the in-view rate counts the loss.
pub fn run_case(
    task: Task,
    world_config: WorldConfig,
    case: &TestCase,
    agent: &mut dyn FnMut(&CameraReading) -> usize,
) -> Result<CaseResult, scenario::Error> {
    let mut world = World::new(task, world_config);
    let mut reading = world.reset_with(case.seed, case.choice(task)?)?;
    let mut trajectory = Vec::with_capacity(task.horizon());
    while !world.finished() {
        let action = agent(&reading).min(task.action_count() - 1);
        reading = world.step(action);
        trajectory.push(TrajectoryPoint::from(&reading));
    }
    Ok(CaseResult::of(*case, trajectory))
}

impl StepMetrics {
    /// The metrics of one trajectory point (the same as of the reading it was taken from).
    pub fn of_point(point: &TrajectoryPoint) -> StepMetrics {
        StepMetrics {
            distance_error: crate::metrics::distance_error(
                point.cx,
                point.cy,
                point.ugv_x,
                point.ugv_y,
            ),
            radius_error: crate::metrics::radius_error(point.ra_i, point.ra_a),
            all_in_view: point.in_view,
        }
    }
}

impl CaseResult {
    /// The case's figures without its trajectory (what `abs evaluate --json` prints), in
    /// the shape [`summarise`] gives over many cases.
    pub fn figures(&self) -> AgentSummary {
        AgentSummary {
            distance_error: self.distance_error,
            radius_error: self.radius_error,
            in_view_rate: self.in_view_rate,
            lost_steps: self.lost_steps,
            steps: self.steps,
            errors: self.errors,
        }
    }

    /// A case's result from its flight, errors over its in-view steps: every figure computed
    /// from the trajectory.
    pub fn of(case: TestCase, trajectory: Vec<TrajectoryPoint>) -> CaseResult {
        CaseResult::over(case, trajectory, ErrorSteps::InView)
    }

    /// A case's result from its flight, errors over the steps `errors` names.
    pub fn over(
        case: TestCase,
        trajectory: Vec<TrajectoryPoint>,
        errors: ErrorSteps,
    ) -> CaseResult {
        let mut accumulator = MetricsAccumulator::default();
        for point in &trajectory {
            accumulator.push(&StepMetrics::of_point(point), errors);
        }
        let (lost, _) = accumulator.lost_of();
        CaseResult {
            case,
            distance_error: accumulator.distance.summary(),
            radius_error: accumulator.radius.summary(),
            in_view_rate: accumulator.in_view_rate().unwrap_or(0.0),
            lost_steps: lost as usize,
            steps: trajectory.len(),
            errors,
            trajectory,
        }
    }

    /// The same flight with its errors over the steps `errors` names.
    pub fn measured_over(self, errors: ErrorSteps) -> CaseResult {
        CaseResult::over(self.case, self.trajectory, errors)
    }

    /// Check a result someone else computed (a worker) for `expected` on `task`: the case is
    /// the one asked for, the flight is 1 to the horizon's steps of finite numbers, and every
    /// figure is the one its trajectory gives (within 1e-9, relative). The error says what is
    /// wrong.
    pub fn check(&self, task: Task, expected: &TestCase) -> Result<(), String> {
        if self.case != *expected {
            return Err(format!("the result is for case {:?}, not {expected:?}", self.case));
        }
        let horizon = task.horizon();
        if self.steps != self.trajectory.len() || !(1..=horizon).contains(&self.steps) {
            return Err(format!(
                "{} steps and a trajectory of {} points: both must be 1 to {task}'s horizon of \
                 {horizon}",
                self.steps,
                self.trajectory.len()
            ));
        }
        if let Some(index) = self.trajectory.iter().position(|p| {
            ![p.cx, p.cy, p.ugv_x, p.ugv_y, p.ra_i, p.ra_a].iter().all(|v| v.is_finite())
        }) {
            return Err(format!("trajectory point {index} holds a number that is not finite"));
        }
        let recomputed = CaseResult::over(self.case, self.trajectory.clone(), self.errors);
        if self.lost_steps != recomputed.lost_steps {
            return Err(format!(
                "lost_steps is {}, but its trajectory has {} steps with a UGV out of view",
                self.lost_steps, recomputed.lost_steps
            ));
        }
        let close = |given: f64, wanted: f64| {
            given.is_finite() && (given - wanted).abs() <= 1e-9 * (1.0 + wanted.abs())
        };
        let summaries = [
            ("distance_error", self.distance_error, recomputed.distance_error),
            ("radius_error", self.radius_error, recomputed.radius_error),
        ];
        for (name, given, wanted) in summaries {
            match (given, wanted) {
                (Some(given), Some(wanted)) => {
                    for (part, given, wanted) in
                        [("mean", given.mean, wanted.mean), ("std", given.std, wanted.std)]
                    {
                        if !close(given, wanted) {
                            return Err(format!(
                                "{name}.{part} is {given}, but its trajectory gives {wanted}"
                            ));
                        }
                    }
                }
                (None, None) => {}
                (Some(_), None) => {
                    return Err(format!(
                        "{name} is given, but the trajectory has no step its errors count"
                    ));
                }
                (None, Some(_)) => {
                    return Err(format!("{name} is missing, but the trajectory gives one"));
                }
            }
        }
        if !close(self.in_view_rate, recomputed.in_view_rate) {
            return Err(format!(
                "in_view_rate is {}, but its trajectory gives {}",
                self.in_view_rate, recomputed.in_view_rate
            ));
        }
        Ok(())
    }
}

/// The demonstrator as an agent, seeded per case from the case seed.
pub fn demonstrator_agent(
    task: Task,
    world_config: &WorldConfig,
    case: &TestCase,
) -> impl FnMut(&CameraReading) -> usize {
    let mut pilot = Demonstrator::new(
        task,
        DemonstratorConfig::default(),
        world_config.timing.control_period,
        derive_seed(case.seed, 1),
    );
    move |reading| pilot.act(reading)
}

/// The demonstrator flown on every one of `cases`, each with its own seeded pilot.
pub fn demonstrator_flights(
    task: Task,
    world_config: WorldConfig,
    cases: &[TestCase],
) -> Result<Vec<CaseResult>, scenario::Error> {
    cases
        .iter()
        .map(|case| {
            let mut agent = demonstrator_agent(task, &world_config, case);
            run_case(task, world_config, case, &mut agent)
        })
        .collect()
}

/// Summary of an agent over all its cases, with the per-step samples pooled.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentSummary {
    /// Distance error over the counted steps of all cases, px (`None`: no step counts).
    pub distance_error: Option<MeanStd>,
    /// Radius error over the counted steps of all cases, px².
    pub radius_error: Option<MeanStd>,
    /// Fraction of steps with all UGVs in view.
    pub in_view_rate: f64,
    /// Steps with a UGV out of view, over all cases.
    pub lost_steps: usize,
    /// Steps flown over all cases.
    pub steps: usize,
    /// Which steps the errors are over.
    pub errors: ErrorSteps,
}

/// Pool per-step samples over cases, the errors over the steps `errors` names.
pub fn summarise(cases: &[CaseResult], errors: ErrorSteps) -> AgentSummary {
    let mut accumulator = MetricsAccumulator::default();
    for case in cases {
        for point in &case.trajectory {
            accumulator.push(&StepMetrics::of_point(point), errors);
        }
    }
    let (lost, steps) = accumulator.lost_of();
    AgentSummary {
        distance_error: accumulator.distance.summary(),
        radius_error: accumulator.radius.summary(),
        in_view_rate: accumulator.in_view_rate().unwrap_or(0.0),
        lost_steps: lost as usize,
        steps: steps as usize,
        errors,
    }
}

/// Per-step samples of one metric over cases, from the steps `errors` names.
pub fn samples(cases: &[CaseResult], radius: bool, errors: ErrorSteps) -> Vec<f64> {
    cases
        .iter()
        .flat_map(|case| case.trajectory.iter())
        .filter(|p| errors.counts(p.in_view))
        .map(|p| {
            if radius {
                crate::metrics::radius_error(p.ra_i, p.ra_a)
            } else {
                crate::metrics::distance_error(p.cx, p.cy, p.ugv_x, p.ugv_y)
            }
        })
        .collect()
}

/// The two-sided p-value of the pooled two-proportion z-test that `a` of `n` and `b` of `m`
/// share one rate (1 where either has no trials, or where the pooled rate is 0 or 1).
pub fn two_proportion_p_value(a: u64, n: u64, b: u64, m: u64) -> f64 {
    if n == 0 || m == 0 {
        return 1.0;
    }
    let (n, m) = (n as f64, m as f64);
    let pooled = (a + b) as f64 / (n + m);
    let variance = pooled * (1.0 - pooled) * (1.0 / n + 1.0 / m);
    if variance <= 0.0 {
        return 1.0;
    }
    let z = (a as f64 / n - b as f64 / m) / variance.sqrt();
    erfc(z.abs() / std::f64::consts::SQRT_2).min(1.0)
}

/// The complementary error function (the Chebyshev fit of Numerical Recipes, §6.2: relative
/// error under 1.2e-7 everywhere).
pub fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let polynomial = -1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let tail = t * crate::math::exp(-z * z + polynomial);
    if x >= 0.0 { tail } else { 2.0 - tail }
}

/// Welch's unequal-variance t-test: the two-sided p-value for equal means.
pub fn welch_p_value(a: &[f64], b: &[f64]) -> f64 {
    let moments = |x: &[f64]| {
        let n = x.len() as f64;
        let mean = x.iter().sum::<f64>() / n;
        let variance = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
        Moments { n: x.len(), mean, variance }
    };
    if a.len() < 2 || b.len() < 2 {
        return 1.0;
    }
    welch_p_value_of(moments(a), moments(b))
}

/// A sample's size, mean and unbiased variance: what [`welch_p_value_of`] needs of it (a store
/// can compute them in SQL without handing over the values).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Moments {
    /// Values.
    pub n: usize,
    /// Their mean.
    pub mean: f64,
    /// Their variance, over n - 1.
    pub variance: f64,
}

/// Welch's t-test from each sample's moments: the two-sided p-value for equal means (1 when
/// either sample has fewer than two values).
pub fn welch_p_value_of(a: Moments, b: Moments) -> f64 {
    if a.n < 2 || b.n < 2 {
        return 1.0;
    }
    let (na, nb) = (a.n as f64, b.n as f64);
    let (sa, sb) = (a.variance.max(0.0) / na, b.variance.max(0.0) / nb);
    let standard_error = (sa + sb).sqrt();
    if standard_error == 0.0 {
        return if a.mean == b.mean { 1.0 } else { 0.0 };
    }
    let t = (a.mean - b.mean) / standard_error;
    let freedom = (sa + sb).powi(2) / (sa * sa / (na - 1.0) + sb * sb / (nb - 1.0));
    // Two-sided tail of Student's t: I_{ν/(ν+t²)}(ν/2, 1/2).
    regularized_incomplete_beta(freedom / 2.0, 0.5, freedom / (freedom + t * t))
}

/// I_x(a, b), by Lentz's continued fraction (Numerical Recipes §6.4).
pub fn regularized_incomplete_beta(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let ln_front = ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b)
        + a * crate::math::ln(x)
        + b * crate::math::ln(1.0 - x);
    let front = crate::math::exp(ln_front);
    if x < (a + 1.0) / (a + b + 2.0) {
        front * beta_continued_fraction(a, b, x) / a
    } else {
        1.0 - front * beta_continued_fraction(b, a, 1.0 - x) / b
    }
}

fn beta_continued_fraction(a: f64, b: f64, x: f64) -> f64 {
    const TINY: f64 = 1e-300;
    let mut c = 1.0;
    let mut d = 1.0 - (a + b) * x / (a + 1.0);
    if d.abs() < TINY {
        d = TINY;
    }
    d = 1.0 / d;
    let mut h = d;
    for m in 1..500 {
        let m = m as f64;
        let numerator = m * (b - m) * x / ((a + 2.0 * m - 1.0) * (a + 2.0 * m));
        d = 1.0 + numerator * d;
        d = if d.abs() < TINY { TINY } else { d };
        c = 1.0 + numerator / c;
        c = if c.abs() < TINY { TINY } else { c };
        d = 1.0 / d;
        h *= d * c;
        let numerator = -(a + m) * (a + b + m) * x / ((a + 2.0 * m) * (a + 2.0 * m + 1.0));
        d = 1.0 + numerator * d;
        d = if d.abs() < TINY { TINY } else { d };
        c = 1.0 + numerator / c;
        c = if c.abs() < TINY { TINY } else { c };
        d = 1.0 / d;
        let delta = d * c;
        h *= delta;
        if (delta - 1.0).abs() < 1e-14 {
            break;
        }
    }
    h
}

/// ln Γ(x) for x > 0 (Lanczos, g = 7, n = 9).
pub fn ln_gamma(x: f64) -> f64 {
    const COEFFICIENTS: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        let pi = std::f64::consts::PI;
        return crate::math::ln(pi / crate::math::sin(pi * x)) - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut sum = COEFFICIENTS[0];
    for (index, coefficient) in COEFFICIENTS.iter().enumerate().skip(1) {
        sum += coefficient / (x + index as f64);
    }
    let t = x + 7.5;
    0.5 * crate::math::ln(2.0 * std::f64::consts::PI) + (x + 0.5) * crate::math::ln(t) - t
        + crate::math::ln(sum)
}

/// The training world seed of stream `index` of `seed`.
pub fn training_stream(seed: u64, index: u64) -> u64 {
    training_seed(derive_seed(seed, index))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn welch_matches_reference_values() {
        // scipy.stats.ttest_ind(a, b, equal_var=False).pvalue for these samples.
        let p = welch_p_value(&[1.0, 2.0, 3.0, 4.0, 5.0], &[2.0, 4.0, 6.0, 8.0, 10.0, 12.0]);
        assert!((p - 0.049_284_338_206_730_53).abs() < 1e-9, "{p}");
        let p = welch_p_value(&[0.5, 1.5, 1.1, 0.9, 1.2, 0.8, 1.0], &[1.4, 1.9, 1.6, 2.2, 1.7]);
        assert!((p - 0.002_352_529_857_455_937_8).abs() < 1e-9, "{p}");
        let same = welch_p_value(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0]);
        assert!((same - 1.0).abs() < 1e-9);
        assert!((ln_gamma(5.0) - 24f64.ln()).abs() < 1e-10);
        assert!((regularized_incomplete_beta(2.0, 3.0, 0.4) - 0.5248).abs() < 1e-4);
    }

    #[test]
    fn evaluation_seeds_never_meet_training_seeds() {
        for seed in [0u64, 1, 2018, u64::MAX] {
            assert_ne!(training_seed(seed), evaluation_seed(seed));
            assert_eq!(training_seed(seed) >> 63, 0);
            assert_eq!(evaluation_seed(seed) >> 63, 1);
        }
        let cases = test_cases(Task::Combined, 1, 5);
        assert_eq!(cases.len(), 5);
        assert!(cases.iter().all(|c| c.seed >> 63 == 1 && c.sequence.is_some()));
        assert_eq!(cases, test_cases(Task::Combined, 1, 5));
        assert!(test_cases(Task::Climb, 1, 5).iter().all(|c| c.sequence.is_none()));
    }

    #[test]
    fn a_case_is_refused_naming_the_part_that_is_wrong() {
        let world = WorldConfig::default();
        let refused = |sequence: &[i64]| TestCase::new(1, Some(sequence)).unwrap_err();
        assert_eq!(refused(&[1, 2, 9, 4]).field, "sequence[2]");
        assert_eq!(refused(&[1, 2, -1, 300]).field, "sequence[2]");
        assert_eq!(refused(&[1, 2, 3]).field, "sequence");
        assert!(refused(&[1, 2, 3]).problem.contains("got 3"));
        // Every generated case passes; a sequence whose spread leaves the bounds does not.
        for case in test_cases(Task::Combined, 7, 20) {
            case.check(Task::Combined, &world).unwrap();
        }
        let widening = TestCase::new(1, Some(&[1, 3, 1, 3])).unwrap();
        assert_eq!(widening.check(Task::Combined, &world).unwrap_err().field, "sequence");
        let given = TestCase::new(1, Some(&[1, 2, 3, 4])).unwrap();
        assert!(given.check(Task::Climb, &world).unwrap_err().problem.contains("combined"));
        assert!(TestCase::new(1, None).unwrap().check(Task::Climb, &world).is_ok());
    }

    #[test]
    fn a_case_spec_reads_as_clients_write_it_and_is_checked_once() {
        let world = WorldConfig::default();
        let spec = |text: &str| serde_json::from_str::<CaseSpec>(text);
        // A seed as a number or a decimal string; the sequence optional.
        let numbered = spec(r#"{"seed": 7, "sequence": [1, 2, 3, 4]}"#).unwrap();
        let texted = spec(r#"{"seed": "7", "sequence": [1, 2, 3, 4]}"#).unwrap();
        assert_eq!(numbered, texted);
        let case = numbered.test_case(Task::Combined, &world).unwrap();
        assert_eq!(case, TestCase { seed: evaluation_seed(7), sequence: Some([1, 2, 3, 4]) });
        let big = spec(r#"{"seed": "18446744073709551615"}"#).unwrap();
        assert_eq!(big.case().unwrap().seed, u64::MAX);
        // What is not a case is refused by serde, naming the field.
        for (text, says) in [
            (r#"{"seed": 7, "sequnce": [1, 2, 3, 4]}"#, "unknown field `sequnce`"),
            (r#"{"sequence": [1, 2, 3, 4]}"#, "missing field `seed`"),
            (r#"{"seed": -1}"#, "not negative"),
            (r#"{"seed": "x"}"#, "whole number"),
            (r#"{"seed": 1, "sequence": [1.5]}"#, "i64"),
        ] {
            let error = spec(text).unwrap_err().to_string();
            assert!(error.contains(says), "{text}: {error}");
        }
        // What the patterns, the task and the world allow, by TestCase's checks.
        let nine = spec(r#"{"seed": 1, "sequence": [1, 2, 9, 4]}"#).unwrap();
        assert_eq!(nine.case().unwrap_err().field, "sequence[2]");
        assert!(numbered.test_case(Task::Climb, &world).unwrap_err().problem.contains("combined"));
        let widening = spec(r#"{"seed": 1, "sequence": [1, 3, 1, 3]}"#).unwrap();
        assert!(widening.case().is_ok());
        assert_eq!(widening.test_case(Task::Combined, &world).unwrap_err().field, "sequence");
    }

    #[test]
    fn the_demonstrator_flies_every_case_in_view() {
        let config = WorldConfig::default();
        for task in Task::ALL {
            for case in test_cases(task, 3, 2) {
                let mut agent = demonstrator_agent(task, &config, &case);
                let result = run_case(task, config, &case, &mut agent).unwrap();
                assert_eq!(result.steps, task.horizon());
                assert!(result.in_view_rate >= 0.99, "{task}: {}", result.in_view_rate);
            }
        }
    }
}
