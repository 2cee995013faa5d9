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
/// Test cases per task.
pub const CASES: usize = 5;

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

#[cfg(test)]
mod tests {
    use super::*;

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
