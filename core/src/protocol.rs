//! The paper's protocol as a plan: which runs (primitive IRL on each task, ABS with each
//! fusion, behavioural cloning), with which settings and seeds, and how Tables II and III
//! compare each run with the demonstrator. `abs reproduce` runs the plan; the service's
//! comparisons and the selection example use the same rows and seeds.

use serde::Serialize;

use crate::evaluation::{self, CaseResult};
use crate::experiment::{ExperimentConfig, Method};
use crate::irl::Fusion;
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
    /// Distance error over the cases' steps.
    pub distance_error: MeanStd,
    /// Radius error over the cases' steps.
    pub radius_error: MeanStd,
    /// Share of steps with every UGV in view.
    pub in_view_rate: f64,
    /// Whether the distance error differs from the demonstrator's at [`ALPHA`].
    pub significant_distance: bool,
    /// Whether the radius error differs from the demonstrator's at [`ALPHA`].
    pub significant_radius: bool,
    /// Welch's p-value of the distance error against the demonstrator's.
    pub p_distance: f64,
    /// Welch's p-value of the radius error against the demonstrator's.
    pub p_radius: f64,
}

/// A table row for `results` flown by `agent`, with its significance against the
/// demonstrator's samples.
pub fn row(
    task: Task,
    agent: &'static str,
    fusion: Option<&'static str>,
    run: Option<String>,
    results: &[CaseResult],
    demo_distance: &[f64],
    demo_radius: &[f64],
) -> Row {
    let summary = evaluation::summarise(results);
    let is_demonstrator = run.is_none();
    let p_distance = if is_demonstrator {
        1.0
    } else {
        evaluation::welch_p_value(&evaluation::samples(results, false), demo_distance)
    };
    let p_radius = if is_demonstrator {
        1.0
    } else {
        evaluation::welch_p_value(&evaluation::samples(results, true), demo_radius)
    };
    Row {
        task,
        agent,
        fusion,
        run,
        distance_error: summary.distance_error,
        radius_error: summary.radius_error,
        in_view_rate: summary.in_view_rate,
        significant_distance: p_distance < ALPHA,
        significant_radius: p_radius < ALPHA,
        p_distance,
        p_radius,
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
    /// Distance error, px.
    pub distance_error: Spread,
    /// Radius error, px².
    pub radius_error: Spread,
    /// Share of all steps with every UGV in view.
    pub in_view_rate: f64,
    /// The worst case's in-view rate.
    pub worst_in_view_rate: f64,
}

/// The tail row of `results`.
pub fn tail_row(
    task: Task,
    agent: &'static str,
    fusion: Option<&'static str>,
    run: Option<String>,
    results: &[CaseResult],
) -> TailRow {
    let distance: Vec<f64> = results.iter().map(|r| r.distance_error.mean).collect();
    let radius: Vec<f64> = results.iter().map(|r| r.radius_error.mean).collect();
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
        in_view_rate: if steps == 0 { f64::NAN } else { in_view / steps as f64 },
        worst_in_view_rate: results.iter().map(|r| r.in_view_rate).fold(f64::NAN, f64::min),
    }
}

/// One seed's figures for an agent, against the demonstrator on the same cases.
#[derive(Debug, Clone, Serialize)]
pub struct SeedFigures {
    /// The protocol's seed.
    pub seed: u64,
    /// Mean distance error over the cases' steps, px.
    pub distance_error: f64,
    /// Mean radius error, px².
    pub radius_error: f64,
    /// The distance error over the demonstrator's on the same cases.
    pub distance_ratio: f64,
    /// The radius error over the demonstrator's.
    pub radius_ratio: f64,
    /// Share of steps with every UGV in view.
    pub in_view_rate: f64,
}

/// An agent's results over seeds: mean ± sd of its per-seed means, and each seed's figures.
#[derive(Debug, Clone, Serialize)]
pub struct AcrossSeeds {
    /// The task.
    pub task: Task,
    /// demonstrator, irl, abs or bc.
    pub agent: &'static str,
    /// The fusion (ABS rows).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fusion: Option<&'static str>,
    /// Mean ± sd over seeds of the per-seed mean distance error (sd 0 for one seed).
    pub distance_error: MeanStd,
    /// Likewise for the radius error.
    pub radius_error: MeanStd,
    /// Likewise for the in-view rate.
    pub in_view_rate: MeanStd,
    /// Mean over seeds of the distance ratio to the demonstrator.
    pub distance_ratio: MeanStd,
    /// Likewise for the radius ratio.
    pub radius_ratio: MeanStd,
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
                    Some(SeedFigures {
                        seed: *seed,
                        distance_error: row.distance_error.mean,
                        radius_error: row.radius_error.mean,
                        distance_ratio: row.distance_error.mean / demo.distance_error.mean,
                        radius_ratio: row.radius_error.mean / demo.radius_error.mean,
                        in_view_rate: row.in_view_rate,
                    })
                })
                .collect();
            let of = |pick: fn(&SeedFigures) -> f64| {
                mean_sd(&per_seed.iter().map(pick).collect::<Vec<_>>())
            };
            AcrossSeeds {
                task: template.task,
                agent: template.agent,
                fusion: template.fusion,
                distance_error: of(|s| s.distance_error),
                radius_error: of(|s| s.radius_error),
                in_view_rate: of(|s| s.in_view_rate),
                distance_ratio: of(|s| s.distance_ratio),
                radius_ratio: of(|s| s.radius_ratio),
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
            distance_error: MeanStd { mean: distance, std: 1.0 },
            radius_error: MeanStd { mean: radius, std: 1.0 },
            in_view_rate: view,
            significant_distance: false,
            significant_radius: false,
            p_distance: 1.0,
            p_radius: 1.0,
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
        assert_eq!(irl.distance_error, MeanStd { mean: 17.5, std: 12.5f64.hypot(12.5) });
        assert_eq!(irl.per_seed[0].distance_ratio, 0.5);
        assert_eq!(irl.per_seed[1].distance_ratio, 1.5);
        assert_eq!(irl.distance_ratio.mean, 1.0);
        assert_eq!(irl.per_seed[1].radius_ratio, 0.75);
        assert_eq!(irl.in_view_rate.mean, 0.5);
        assert_eq!(across[0].distance_ratio, MeanStd { mean: 1.0, std: 0.0 });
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
    }
}
