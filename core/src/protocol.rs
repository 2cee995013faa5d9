//! The paper's protocol as a plan: which runs (primitive IRL on each task, ABS with each
//! fusion, behavioural cloning), with which settings and seeds, and how Tables II and III
//! compare each run with the demonstrator. `abs reproduce` runs the plan; the service's
//! comparisons and the selection example use the same rows and seeds.

use serde::Serialize;

use crate::evaluation::{self, CaseResult, ErrorSteps, TestCase, test_cases};
use crate::experiment::{ExperimentConfig, Method};
use crate::irl::{Fusion, Selection};
use crate::metrics::MeanStd;
use crate::random::derive_seed;
use crate::task::Task;

/// Significance level of the comparisons with the demonstrator.
pub const ALPHA: f64 = 0.05;
/// Test cases per task (the paper's tables).
pub const CASES: usize = 5;
/// Further test cases per task on which every final policy is flown for the tail.
pub const TAIL_CASES: usize = 50;
/// What the tail's test cases derive from, beside the protocol's seed (the tables' use
/// `0xCA5E`): other cases of the test half of the seed space.
pub const TAIL_SALT: u64 = 0x7A11;
/// What the tables' test cases derive from, beside the protocol's seed.
pub const CASES_SALT: u64 = 0xCA5E;

/// The [`CASES`] test cases of `task` on which a protocol run of `seed` flies every agent for
/// the paper's tables (`abs reproduce`, and `abs_uav.evaluate(..., cases="reproduce")`).
pub fn table_cases(task: Task, seed: u64) -> Vec<TestCase> {
    test_cases(task, derive_seed(seed, CASES_SALT), CASES)
}

/// The [`TAIL_CASES`] further test cases of `task` for the tail of a protocol run of `seed`.
pub fn tail_cases(task: Task, seed: u64) -> Vec<TestCase> {
    test_cases(task, derive_seed(seed, TAIL_SALT), TAIL_CASES)
}

/// The protocol's size.
#[derive(Debug, Clone, Copy)]
pub struct Protocol {
    /// IRL iterations on the primitive tasks (paper: 16).
    pub primitive_iterations: usize,
    /// IRL iterations on combined (paper: 50).
    pub combined_iterations: usize,
    /// DQN episodes per iteration (paper: 100).
    pub dqn_episodes: usize,
    /// Monte-Carlo rollouts per μ estimate.
    pub monte_carlo_episodes: usize,
    /// How the apprenticeship runs deploy a policy: `None`, each run's default (`ensemble` on
    /// combined, `closest` on the primitive tasks); or one rule for all (`--selection`).
    pub selection: Option<Selection>,
    /// The protocol's seed: runs and test cases derive theirs from it.
    pub seed: u64,
}

impl Protocol {
    /// The paper's protocol.
    pub fn full(seed: u64) -> Protocol {
        Protocol {
            primitive_iterations: 16,
            combined_iterations: 50,
            dqn_episodes: 100,
            monte_carlo_episodes: 10,
            selection: None,
            seed,
        }
    }

    /// A shortened protocol for a quick look (a few minutes on two cores).
    pub fn quick(seed: u64) -> Protocol {
        Protocol {
            primitive_iterations: 6,
            combined_iterations: 12,
            dqn_episodes: 40,
            monte_carlo_episodes: 5,
            selection: None,
            seed,
        }
    }
}

/// One run of the protocol.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSpec {
    /// The run's name (`irl-<task>`, `abs` for mean fusion, `abs-block`, `bc-<task>`).
    pub name: String,
    /// Its method.
    pub method: Method,
    /// Its task.
    pub task: Task,
    /// Its fusion (ABS runs).
    pub fusion: Option<Fusion>,
    /// The tasks whose demonstrations it learns from.
    pub sets: Vec<Task>,
    /// Its settings.
    pub config: ExperimentConfig,
    /// Its seed, derived from the protocol's and the run's place in the plan.
    pub seed: u64,
    /// Relative cost, for scheduling the longest first.
    pub cost: f64,
}

/// The protocol's runs, longest first: IRL on each task, ABS with each fusion, behavioural
/// cloning on each task.
pub fn plan(protocol: &Protocol) -> Vec<RunSpec> {
    let mut runs = Vec::new();
    let mut add =
        |name: String, method: Method, task: Task, fusion: Option<Fusion>, sets: Vec<Task>| {
            let iterations = if task == Task::Combined {
                protocol.combined_iterations
            } else {
                protocol.primitive_iterations
            };
            let config = ExperimentConfig {
                irl_iterations: Some(iterations),
                dqn_episodes: Some(protocol.dqn_episodes),
                monte_carlo_episodes: Some(protocol.monte_carlo_episodes),
                selection: protocol.selection,
                fusion,
                ..ExperimentConfig::default()
            };
            // Relative cost for scheduling: updates times network size.
            let network = if task == Task::Combined { 10.0 } else { 1.0 };
            let cost = match method {
                Method::Bc => 0.1,
                _ => (iterations * protocol.dqn_episodes * task.horizon()) as f64 * network,
            };
            let seed = derive_seed(protocol.seed, runs.len() as u64 + 1);
            runs.push(RunSpec { name, method, task, fusion, sets, config, seed, cost });
        };
    for task in Task::ALL {
        add(format!("irl-{task}"), Method::Irl, task, None, vec![task]);
    }
    let sub_tasks = vec![Task::FixedAltitude, Task::Climb, Task::Descend];
    add("abs".into(), Method::Abs, Task::Combined, Some(Fusion::Mean), sub_tasks.clone());
    add("abs-block".into(), Method::Abs, Task::Combined, Some(Fusion::Block), sub_tasks);
    for task in Task::ALL {
        add(format!("bc-{task}"), Method::Bc, task, None, vec![task]);
    }
    runs.sort_by(|a, b| b.cost.total_cmp(&a.cost));
    runs
}

/// One row of Table II or III.
///
/// The errors are over the steps `errors` names (by default those with every UGV in view,
/// docs/method.md §9); the lost steps, with a UGV out of view, are their own outcome, with
/// their own test against the demonstrator.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// The task.
    pub task: Task,
    /// demonstrator, irl, abs or bc.
    pub agent: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    /// The fusion (ABS rows).
    pub fusion: Option<&'static str>,
    /// The run behind the row (none for the demonstrator).
    pub run: Option<String>,
    /// Distance error over the cases' counted steps (`None`: every step lost).
    pub distance_error: Option<MeanStd>,
    /// Radius error over the cases' counted steps.
    pub radius_error: Option<MeanStd>,
    /// Share of steps with every UGV in view.
    pub in_view_rate: f64,
    /// Steps with a UGV out of view.
    pub lost_steps: usize,
    /// Steps flown.
    pub steps: usize,
    /// Which steps the errors are over.
    pub errors: ErrorSteps,
    /// Whether the distance error differs from the demonstrator's at [`ALPHA`].
    pub significant_distance: bool,
    /// Whether the radius error differs from the demonstrator's at [`ALPHA`].
    pub significant_radius: bool,
    /// Whether the share of lost steps differs from the demonstrator's at [`ALPHA`].
    pub significant_lost: bool,
    /// Welch's p-value of the distance error against the demonstrator's (per-step errors of
    /// the counted steps).
    pub p_distance: f64,
    /// Welch's p-value of the radius error against the demonstrator's.
    pub p_radius: f64,
    /// The two-proportion z-test's p-value of the lost-step share against the demonstrator's.
    pub p_lost: f64,
}

impl Row {
    /// The share of steps with a UGV out of view.
    pub fn lost_rate(&self) -> f64 {
        if self.steps == 0 { 0.0 } else { self.lost_steps as f64 / self.steps as f64 }
    }
}

/// The demonstrator's flights on a task's cases, as the rows compare with them.
#[derive(Debug, Clone)]
pub struct Baseline {
    /// Its per-step distance errors (of the steps `errors` counts).
    pub distance: Vec<f64>,
    /// Its per-step radius errors.
    pub radius: Vec<f64>,
    /// Its steps with a UGV out of view.
    pub lost_steps: u64,
    /// Its steps.
    pub steps: u64,
    /// Which steps the errors are over.
    pub errors: ErrorSteps,
}

impl Baseline {
    /// The baseline of the demonstrator's `results`.
    pub fn of(results: &[CaseResult], errors: ErrorSteps) -> Baseline {
        let summary = evaluation::summarise(results, errors);
        Baseline {
            distance: evaluation::samples(results, false, errors),
            radius: evaluation::samples(results, true, errors),
            lost_steps: summary.lost_steps as u64,
            steps: summary.steps as u64,
            errors,
        }
    }
}

/// A table row for `results` flown by `agent`, with its significance against the
/// demonstrator's flights on the same cases (no test for the demonstrator's own row).
pub fn row(
    task: Task,
    agent: &'static str,
    fusion: Option<&'static str>,
    run: Option<String>,
    results: &[CaseResult],
    baseline: &Baseline,
) -> Row {
    let errors = baseline.errors;
    let summary = evaluation::summarise(results, errors);
    let (p_distance, p_radius, p_lost) = if run.is_none() {
        (1.0, 1.0, 1.0)
    } else {
        (
            evaluation::welch_p_value(
                &evaluation::samples(results, false, errors),
                &baseline.distance,
            ),
            evaluation::welch_p_value(
                &evaluation::samples(results, true, errors),
                &baseline.radius,
            ),
            evaluation::two_proportion_p_value(
                summary.lost_steps as u64,
                summary.steps as u64,
                baseline.lost_steps,
                baseline.steps,
            ),
        )
    };
    Row {
        task,
        agent,
        fusion,
        run,
        distance_error: summary.distance_error,
        radius_error: summary.radius_error,
        in_view_rate: summary.in_view_rate,
        lost_steps: summary.lost_steps,
        steps: summary.steps,
        errors,
        significant_distance: p_distance < ALPHA,
        significant_radius: p_radius < ALPHA,
        significant_lost: p_lost < ALPHA,
        p_distance,
        p_radius,
        p_lost,
    }
}

/// The spread of one error over many cases: each case's mean, then their median, 90th
/// percentile (nearest rank) and worst.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Spread {
    /// Median of the per-case means.
    pub median: f64,
    /// 90th percentile of the per-case means (nearest rank).
    pub p90: f64,
    /// The largest per-case mean.
    pub worst: f64,
}

impl Spread {
    /// The spread of `values` (NaN throughout for none).
    pub fn of(values: &[f64]) -> Spread {
        let mut sorted: Vec<f64> = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        let rank = |fraction: f64| -> f64 {
            if sorted.is_empty() {
                return f64::NAN;
            }
            let index = ((fraction * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
            sorted[index - 1]
        };
        Spread { median: median(&sorted), p90: rank(0.9), worst: rank(1.0) }
    }
}

fn median(sorted: &[f64]) -> f64 {
    match sorted.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => sorted[n / 2],
        n => (sorted[n / 2 - 1] + sorted[n / 2]) / 2.0,
    }
}

/// One agent's tail on a task: how its per-case errors spread over [`TAIL_CASES`] cases.
#[derive(Debug, Clone, Serialize)]
pub struct TailRow {
    /// The task.
    pub task: Task,
    /// demonstrator, irl, abs or bc.
    pub agent: &'static str,
    /// The fusion (ABS rows).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fusion: Option<&'static str>,
    /// The run behind the row (none for the demonstrator).
    pub run: Option<String>,
    /// Cases flown.
    pub cases: usize,
    /// Distance error, px: the spread of the per-case means over the cases with a counted step.
    pub distance_error: Spread,
    /// Radius error, px².
    pub radius_error: Spread,
    /// Cases with no counted step (every step lost), left out of the spreads.
    pub lost_cases: usize,
    /// Share of all steps with every UGV in view.
    pub in_view_rate: f64,
    /// The worst case's in-view rate.
    pub worst_in_view_rate: f64,
    /// Steps with a UGV out of view, over all cases.
    pub lost_steps: usize,
    /// Which steps the errors are over.
    pub errors: ErrorSteps,
}

/// The tail row of `results` (each measured over the steps its `errors` names).
pub fn tail_row(
    task: Task,
    agent: &'static str,
    fusion: Option<&'static str>,
    run: Option<String>,
    results: &[CaseResult],
) -> TailRow {
    let distance: Vec<f64> = results.iter().filter_map(|r| Some(r.distance_error?.mean)).collect();
    let radius: Vec<f64> = results.iter().filter_map(|r| Some(r.radius_error?.mean)).collect();
    let steps: usize = results.iter().map(|r| r.steps).sum();
    let in_view: f64 = results.iter().map(|r| r.in_view_rate * r.steps as f64).sum();
    TailRow {
        task,
        agent,
        fusion,
        run,
        cases: results.len(),
        distance_error: Spread::of(&distance),
        radius_error: Spread::of(&radius),
        lost_cases: results.iter().filter(|r| r.distance_error.is_none()).count(),
        in_view_rate: if steps == 0 { f64::NAN } else { in_view / steps as f64 },
        worst_in_view_rate: results.iter().map(|r| r.in_view_rate).fold(f64::NAN, f64::min),
        lost_steps: results.iter().map(|r| r.lost_steps).sum(),
        errors: results.first().map_or(ErrorSteps::default(), |r| r.errors),
    }
}

/// A seed's agent is marked in the across-seed table where it lost the UGVs on more than this
/// share of its steps.
pub const LOST_MARK: f64 = 0.01;

/// One seed's figures for an agent, against the demonstrator on the same cases.
#[derive(Debug, Clone, Serialize)]
pub struct SeedFigures {
    /// The protocol's seed.
    pub seed: u64,
    /// Mean distance error over the cases' counted steps, px (`None`: every step lost).
    pub distance_error: Option<f64>,
    /// Mean radius error, px².
    pub radius_error: Option<f64>,
    /// The distance error over the demonstrator's on the same cases.
    pub distance_ratio: Option<f64>,
    /// The radius error over the demonstrator's.
    pub radius_ratio: Option<f64>,
    /// Share of steps with every UGV in view.
    pub in_view_rate: f64,
    /// Share of steps with a UGV out of view.
    pub lost_rate: f64,
    /// Whether `lost_rate` is over [`LOST_MARK`].
    pub marked: bool,
}

/// One figure over seeds: mean ± sd and median of the seeds that have it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct OverSeeds {
    /// Mean over the seeds that have the figure.
    pub mean: f64,
    /// Their sample standard deviation (0 for one seed).
    pub std: f64,
    /// Their median.
    pub median: f64,
    /// How many seeds have it.
    pub seeds: usize,
}

impl OverSeeds {
    /// The figure over `values` (`None` for none).
    pub fn of(values: &[f64]) -> Option<OverSeeds> {
        if values.is_empty() {
            return None;
        }
        let MeanStd { mean, std } = mean_sd(values);
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        Some(OverSeeds { mean, std, median: median(&sorted), seeds: values.len() })
    }
}

/// An agent's results over seeds: mean ± sd and median of its per-seed figures, and each
/// seed's figures, the seeds that lost the UGVs on more than [`LOST_MARK`] of their steps named.
#[derive(Debug, Clone, Serialize)]
pub struct AcrossSeeds {
    /// The task.
    pub task: Task,
    /// demonstrator, irl, abs or bc.
    pub agent: &'static str,
    /// The fusion (ABS rows).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fusion: Option<&'static str>,
    /// The per-seed mean distance error over seeds (`None`: no seed has one).
    pub distance_error: Option<OverSeeds>,
    /// Likewise for the radius error.
    pub radius_error: Option<OverSeeds>,
    /// Likewise for the in-view rate.
    pub in_view_rate: Option<OverSeeds>,
    /// Likewise for the distance ratio to the demonstrator.
    pub distance_ratio: Option<OverSeeds>,
    /// Likewise for the radius ratio.
    pub radius_ratio: Option<OverSeeds>,
    /// The seeds on which the agent lost the UGVs on more than [`LOST_MARK`] of its steps.
    pub marked_seeds: Vec<u64>,
    /// Each seed's figures, in the order of the seeds.
    pub per_seed: Vec<SeedFigures>,
}

fn mean_sd(values: &[f64]) -> MeanStd {
    let n = values.len();
    let mean = values.iter().sum::<f64>() / n.max(1) as f64;
    let std = if n < 2 {
        0.0
    } else {
        (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
    };
    MeanStd { mean, std }
}

/// The across-seed table from each seed's rows (Tables II and III together), in the order of
/// the first seed's rows; an agent missing from a seed is left out of that seed.
pub fn across_seeds(seeds: &[(u64, Vec<Row>)]) -> Vec<AcrossSeeds> {
    let Some((_, first)) = seeds.first() else { return Vec::new() };
    first
        .iter()
        .map(|template| {
            let key = |row: &Row| (row.task, row.agent, row.fusion);
            let per_seed: Vec<SeedFigures> = seeds
                .iter()
                .filter_map(|(seed, rows)| {
                    let row = rows.iter().find(|row| key(row) == key(template))?;
                    let demo = rows
                        .iter()
                        .find(|r| r.task == template.task && r.agent == "demonstrator")?;
                    let ratio = |of: Option<MeanStd>, to: Option<MeanStd>| {
                        Some(of?.mean / to?.mean).filter(|r| r.is_finite())
                    };
                    Some(SeedFigures {
                        seed: *seed,
                        distance_error: row.distance_error.map(|e| e.mean),
                        radius_error: row.radius_error.map(|e| e.mean),
                        distance_ratio: ratio(row.distance_error, demo.distance_error),
                        radius_ratio: ratio(row.radius_error, demo.radius_error),
                        in_view_rate: row.in_view_rate,
                        lost_rate: row.lost_rate(),
                        marked: row.lost_rate() > LOST_MARK,
                    })
                })
                .collect();
            let of = |pick: fn(&SeedFigures) -> Option<f64>| {
                OverSeeds::of(&per_seed.iter().filter_map(pick).collect::<Vec<_>>())
            };
            AcrossSeeds {
                task: template.task,
                agent: template.agent,
                fusion: template.fusion,
                distance_error: of(|s| s.distance_error),
                radius_error: of(|s| s.radius_error),
                in_view_rate: of(|s| Some(s.in_view_rate)),
                distance_ratio: of(|s| s.distance_ratio),
                radius_ratio: of(|s| s.radius_ratio),
                marked_seeds: per_seed.iter().filter(|s| s.marked).map(|s| s.seed).collect(),
                per_seed,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spreads_take_the_median_the_nearest_rank_90th_percentile_and_the_worst() {
        let values: Vec<f64> = (1..=10).rev().map(f64::from).collect();
        assert_eq!(Spread::of(&values), Spread { median: 5.5, p90: 9.0, worst: 10.0 });
        assert_eq!(Spread::of(&[3.0]), Spread { median: 3.0, p90: 3.0, worst: 3.0 });
        let fifty: Vec<f64> = (1..=50).map(f64::from).collect();
        assert_eq!(Spread::of(&fifty), Spread { median: 25.5, p90: 45.0, worst: 50.0 });
        assert!(Spread::of(&[]).median.is_nan());
    }

    fn table_row(task: Task, agent: &'static str, distance: f64, radius: f64, view: f64) -> Row {
        Row {
            task,
            agent,
            fusion: None,
            run: (agent != "demonstrator").then(|| agent.to_owned()),
            distance_error: Some(MeanStd { mean: distance, std: 1.0 }),
            radius_error: Some(MeanStd { mean: radius, std: 1.0 }),
            in_view_rate: view,
            lost_steps: ((1.0 - view) * 1000.0).round() as usize,
            steps: 1000,
            errors: ErrorSteps::InView,
            significant_distance: false,
            significant_radius: false,
            significant_lost: false,
            p_distance: 1.0,
            p_radius: 1.0,
            p_lost: 1.0,
        }
    }

    #[test]
    fn across_seeds_averages_per_seed_means_and_ratios_to_that_seeds_demonstrator() {
        let seed = |demo: f64, irl: f64| {
            vec![
                table_row(Task::Climb, "demonstrator", demo, 2.0 * demo, 1.0),
                table_row(Task::Climb, "irl", irl, irl, 0.5),
            ]
        };
        let across = across_seeds(&[(1, seed(10.0, 5.0)), (2, seed(20.0, 30.0))]);
        assert_eq!(across.len(), 2);
        let irl = &across[1];
        assert_eq!(irl.agent, "irl");
        let distance = irl.distance_error.unwrap();
        assert_eq!((distance.mean, distance.std), (17.5, 12.5f64.hypot(12.5)));
        assert_eq!((distance.median, distance.seeds), (17.5, 2));
        assert_eq!(irl.per_seed[0].distance_ratio, Some(0.5));
        assert_eq!(irl.per_seed[1].distance_ratio, Some(1.5));
        assert_eq!(irl.distance_ratio.unwrap().mean, 1.0);
        assert_eq!(irl.per_seed[1].radius_ratio, Some(0.75));
        assert_eq!(irl.in_view_rate.unwrap().mean, 0.5);
        // Half its steps lost on both seeds: both marked; the demonstrator on neither.
        assert_eq!(irl.marked_seeds, [1, 2]);
        assert!(across[0].marked_seeds.is_empty());
        let demo_ratio = across[0].distance_ratio.unwrap();
        assert_eq!((demo_ratio.mean, demo_ratio.std, demo_ratio.median), (1.0, 0.0, 1.0));
    }

    #[test]
    fn across_seeds_marks_a_seed_over_one_percent_lost_and_takes_medians() {
        let seed = |irl: f64, view: f64| {
            vec![
                table_row(Task::Combined, "demonstrator", 10.0, 10.0, 1.0),
                table_row(Task::Combined, "irl", irl, irl, view),
            ]
        };
        let across =
            across_seeds(&[(1, seed(10.0, 1.0)), (2, seed(12.0, 0.995)), (3, seed(500.0, 0.98))]);
        let irl = &across[1];
        assert_eq!(irl.marked_seeds, [3]);
        assert!(irl.per_seed[2].marked && !irl.per_seed[1].marked);
        assert_eq!(irl.distance_error.unwrap().median, 12.0);
        assert_eq!(irl.distance_ratio.unwrap().median, 1.2);
        // A seed that lost every step has no error, and the others still give figures.
        let mut lost = seed(0.0, 0.0);
        lost[1].distance_error = None;
        lost[1].radius_error = None;
        let across = across_seeds(&[(1, seed(10.0, 1.0)), (2, lost)]);
        let irl = &across[1];
        assert_eq!(irl.per_seed[1].distance_ratio, None);
        assert_eq!(irl.distance_error.unwrap().seeds, 1);
        assert_eq!(irl.marked_seeds, [2]);
    }

    #[test]
    fn every_run_has_its_own_seed_and_the_longest_come_first() {
        let runs = plan(&Protocol::full(1));
        assert_eq!(runs.len(), 10);
        let mut seeds: Vec<u64> = runs.iter().map(|r| r.seed).collect();
        seeds.sort_unstable();
        seeds.dedup();
        assert_eq!(seeds.len(), runs.len());
        assert!(runs.windows(2).all(|w| w[0].cost >= w[1].cost));
        let block = runs.iter().find(|r| r.name == "abs-block").unwrap();
        assert_eq!(block.fusion, Some(Fusion::Block));
        assert_eq!(block.seed, derive_seed(1, 6));
        assert_eq!(block.config.selection, None);
        assert_eq!(block.config.resolve(Task::Combined).selection, Selection::Ensemble);
        let worst_kind = Protocol { selection: Some(Selection::WorstKind), ..Protocol::full(1) };
        assert!(plan(&worst_kind).iter().all(|r| r.config.selection == Some(Selection::WorstKind)));
    }
}
