//! `abs reproduce`: the paper's whole protocol on the bundled demonstrations — IRL on each
//! primitive task, composite IRL and ABS (both fusions) on combined, behavioural cloning as a
//! baseline — run in parallel on every core, evaluated on test cases no training ever saw,
//! and written up as Tables II and III with plots.

use std::collections::VecDeque;
use std::io::{IsTerminal, Write};
use std::path::Path;
use std::sync::Mutex;
use std::time::Instant;

use abs_core::Task;
use abs_core::demonstration::DemonstrationSet;
use abs_core::evaluation::{self, CaseResult, TestCase};
use abs_core::experiment::{self, Method, Outcome, Progress};
use abs_core::irl::Fusion;
use abs_core::metrics::MeanStd;
use abs_core::policy::Actor;
pub use abs_core::protocol::Protocol;
use abs_core::protocol::{ALPHA, CASES, Row, RunSpec, plan, row};
use abs_core::random::derive_seed;
use abs_core::sim::WorldConfig;
use anyhow::{Context, Result};
use serde_json::json;

use crate::bundled;
use crate::svg;

struct Finished {
    spec: RunSpec,
    outcome: Outcome,
}

struct ProgressBoard {
    interactive: bool,
    lines: Mutex<Vec<String>>,
}

impl ProgressBoard {
    fn report(&self, name: &str, progress: &Progress) {
        let per_iteration =
            if progress.iteration > 0 { progress.elapsed / progress.iteration as f64 } else { 0.0 };
        let remaining = per_iteration * (progress.iterations - progress.iteration) as f64;
        let line = format!(
            "[{name}] iteration {}/{}  t = {:.3}  elapsed {:.0}s  eta {:.0}s",
            progress.iteration, progress.iterations, progress.t, progress.elapsed, remaining
        );
        let mut stderr = std::io::stderr().lock();
        if self.interactive {
            let _ = write!(stderr, "\r\x1b[2K{line}");
        } else {
            let _ = writeln!(stderr, "{line}");
        }
        if let Ok(mut lines) = self.lines.lock() {
            lines.push(line);
        }
    }
}

/// Run the protocol and write the report into `out`.
pub fn reproduce(protocol: Protocol, out: &Path, threads: Option<usize>) -> Result<()> {
    let started = Instant::now();
    std::fs::create_dir_all(out.join("policies"))
        .with_context(|| format!("cannot create {}", out.display()))?;
    std::fs::create_dir_all(out.join("plots"))?;
    let data = bundled::all()?;
    let set_of = |task: Task| -> &DemonstrationSet {
        data.iter().find(|set| set.task == task).expect("every task has a bundled set")
    };
    let runs = plan(&protocol);
    // One thread per run by default: the OS shares the cores among them, so the three long
    // combined runs finish together instead of one waiting for a free core.
    let threads = threads.unwrap_or(runs.len()).clamp(1, runs.len());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let queue = Mutex::new(runs.into_iter().collect::<VecDeque<_>>());
    let finished = Mutex::new(Vec::<Finished>::new());
    let failures = Mutex::new(Vec::<String>::new());
    let board = ProgressBoard {
        interactive: std::io::stderr().is_terminal(),
        lines: Mutex::new(Vec::new()),
    };
    eprintln!(
        "abs reproduce: {} runs, {threads} at a time, on {cores} cores",
        queue.lock().map(|q| q.len()).unwrap_or(0)
    );
    std::thread::scope(|scope| {
        for _ in 0..threads.max(1) {
            scope.spawn(|| {
                loop {
                    let next = queue.lock().ok().and_then(|mut q| q.pop_front());
                    let Some(spec) = next else { break };
                    let sets: Vec<&DemonstrationSet> =
                        spec.sets.iter().map(|t| set_of(*t)).collect();
                    let name = spec.name.clone();
                    let result = experiment::run(
                        spec.method,
                        spec.task,
                        &sets,
                        &spec.config,
                        spec.seed,
                        &mut |p| board.report(&name, p),
                    );
                    match result {
                        Ok(outcome) => {
                            if let Ok(mut done) = finished.lock() {
                                done.push(Finished { spec, outcome });
                            }
                        }
                        Err(error) => {
                            if let Ok(mut failed) = failures.lock() {
                                failed.push(format!("{name}: {error}"));
                            }
                        }
                    }
                }
            });
        }
    });
    if board.interactive {
        eprintln!();
    }
    let failures = failures.into_inner().unwrap_or_default();
    if !failures.is_empty() {
        anyhow::bail!("runs failed: {}", failures.join("; "));
    }
    let mut finished = finished.into_inner().unwrap_or_default();
    finished.sort_by(|a, b| a.spec.name.cmp(&b.spec.name));
    let training_seconds = started.elapsed().as_secs_f64();

    // Evaluation: the same test cases for every agent of a task.
    let world = WorldConfig::default();
    let mut table2 = Vec::new();
    let mut table3 = Vec::new();
    let mut trajectories: Vec<(Task, String, CaseResult)> = Vec::new();
    for task in Task::ALL {
        let cases = evaluation::test_cases(task, derive_seed(protocol.seed, 0xCA5E), CASES);
        let demonstrator: Vec<CaseResult> = cases
            .iter()
            .map(|case| {
                let mut agent = evaluation::demonstrator_agent(task, &world, case);
                evaluation::run_case(task, world, case, &mut agent)
            })
            .collect::<Result<_, _>>()?;
        let demo_distance = evaluation::samples(&demonstrator, false);
        let demo_radius = evaluation::samples(&demonstrator, true);
        let mut rows = vec![row(
            task,
            "demonstrator",
            None,
            None,
            &demonstrator,
            &demo_distance,
            &demo_radius,
        )];
        trajectories.push((task, "demonstrator".into(), demonstrator[0].clone()));
        for run in finished.iter().filter(|run| run.spec.task == task) {
            let results = evaluate(&run.outcome, task, world, &cases)?;
            let agent = run.spec.method.name();
            let fusion =
                run.spec.fusion.filter(|_| run.spec.method == Method::Abs).map(Fusion::name);
            rows.push(row(
                task,
                agent,
                fusion,
                Some(run.spec.name.clone()),
                &results,
                &demo_distance,
                &demo_radius,
            ));
            trajectories.push((task, run.spec.name.clone(), results[0].clone()));
        }
        if task == Task::Combined {
            table3 = rows;
        } else {
            table2.extend(rows);
        }
    }
    for run in &finished {
        let bytes = run.outcome.policy.to_safetensors()?;
        std::fs::write(out.join("policies").join(format!("{}.safetensors", run.spec.name)), bytes)?;
    }
    let wall_seconds = started.elapsed().as_secs_f64();
    write_plots(out, &finished, &table2, &table3, &trajectories, &world)?;
    let runs: Vec<serde_json::Value> = finished
        .iter()
        .map(|run| {
            json!({
                "name": run.spec.name,
                "method": run.spec.method,
                "task": run.spec.task,
                "fusion": run.spec.fusion.filter(|_| run.spec.method == Method::Abs),
                "seed": run.spec.seed,
                "seconds": run.outcome.seconds,
                "selected_iteration": run.outcome.selected,
                "iterations": run.outcome.iterations.iter().map(|i| json!({"index": i.index, "t": i.t, "seconds": i.seconds})).collect::<Vec<_>>(),
            })
        })
        .collect();
    let results = json!({
        "wall_seconds": wall_seconds,
        "training_seconds": training_seconds,
        "threads": threads,
        "cores": cores,
        "protocol": {
            "primitive_iterations": protocol.primitive_iterations,
            "combined_iterations": protocol.combined_iterations,
            "dqn_episodes": protocol.dqn_episodes,
            "monte_carlo_episodes": protocol.monte_carlo_episodes,
            "seed": protocol.seed,
            "test_cases_per_task": CASES,
            "alpha": ALPHA,
            "samples": "per-step errors pooled over the test cases; Welch's t-test against the demonstrator on the same cases",
        },
        "table2": table2,
        "table3": table3,
        "runs": runs,
    });
    std::fs::write(out.join("results.json"), serde_json::to_vec_pretty(&results)?)?;
    let report = markdown(&protocol, wall_seconds, &table2, &table3, &finished);
    std::fs::write(out.join("report.md"), &report)?;
    let mut stdout = std::io::stdout().lock();
    writeln!(stdout, "{}", tables_text(&table2, &table3))?;
    writeln!(
        stdout,
        "wall time {wall_seconds:.0} s; report in {}",
        out.join("report.md").display()
    )?;
    Ok(())
}

fn evaluate(
    outcome: &Outcome,
    task: Task,
    world: WorldConfig,
    cases: &[TestCase],
) -> Result<Vec<CaseResult>> {
    let mut results = Vec::with_capacity(cases.len());
    for (index, case) in cases.iter().enumerate() {
        // A mixture draws one of its policies per case; otherwise the selected policy flies.
        let policy = match &outcome.mixture {
            Some(weights) => {
                let mut rng = abs_core::random::Rng::new(derive_seed(case.seed, index as u64));
                let mut draw = rng.uniform();
                let mut chosen = outcome.selected;
                for (i, w) in weights.iter().enumerate() {
                    if draw < *w {
                        chosen = i;
                        break;
                    }
                    draw -= w;
                }
                abs_core::policy::Policy {
                    network: outcome.networks[chosen].clone(),
                    ..outcome.policy.clone()
                }
            }
            None => outcome.policy.clone(),
        };
        let mut actor = Actor::new(policy);
        results.push(evaluation::run_case(task, world, case, &mut |reading| actor.act(reading))?);
    }
    Ok(results)
}

fn agent_label(row: &Row) -> String {
    match (row.agent, row.fusion) {
        ("abs", Some(fusion)) => format!("ABS ({fusion} fusion)"),
        ("irl", _) if row.task == Task::Combined => "composite IRL".into(),
        ("irl", _) => "IRL".into(),
        ("bc", _) => "BC".into(),
        (other, _) => other.into(),
    }
}

fn cell(value: MeanStd, significant: bool) -> String {
    let text = format!("{:.1} ± {:.1}", value.mean, value.std);
    if significant { format!("**{text}**") } else { text }
}

/// A row's cells as both outputs print them: agent, distance, radius, in-view rate.
fn row_cells(row: &Row) -> [String; 4] {
    [
        agent_label(row),
        cell(row.distance_error, row.significant_distance),
        cell(row.radius_error, row.significant_radius),
        format!("{:.1}%", row.in_view_rate * 100.0),
    ]
}

fn tables_text(table2: &[Row], table3: &[Row]) -> String {
    let mut text = String::from(
        "Table II: primitive tasks (** = differs from the demonstrator, Welch p < 0.05)\n",
    );
    text.push_str(&format!(
        "{:<16} {:<16} {:>22} {:>22} {:>9}\n",
        "task", "agent", "distance (px)", "radius (px²)", "in view"
    ));
    for row in table2 {
        let [agent, distance, radius, in_view] = row_cells(row);
        let task = row.task.name();
        text.push_str(&format!(
            "{task:<16} {agent:<16} {distance:>22} {radius:>22} {in_view:>9}\n"
        ));
    }
    text.push_str("\nTable III: combined task\n");
    text.push_str(&format!(
        "{:<22} {:>22} {:>22} {:>9}\n",
        "agent", "distance (px)", "radius (px²)", "in view"
    ));
    for row in table3 {
        let [agent, distance, radius, in_view] = row_cells(row);
        text.push_str(&format!("{agent:<22} {distance:>22} {radius:>22} {in_view:>9}\n"));
    }
    text
}

fn markdown(
    protocol: &Protocol,
    wall_seconds: f64,
    table2: &[Row],
    table3: &[Row],
    finished: &[Finished],
) -> String {
    let mut text = String::from("# ABS reproduction report\n\n");
    text.push_str(&format!(
        "Protocol: {} IRL iterations on each primitive task, {} on combined, {} DQN episodes per iteration, {} Monte-Carlo rollouts per μ, seed {}; {} test cases per task (seeds no training used). Wall time {:.0} s.\n\n",
        protocol.primitive_iterations, protocol.combined_iterations, protocol.dqn_episodes, protocol.monte_carlo_episodes, protocol.seed, CASES, wall_seconds
    ));
    text.push_str("μ ± σ over every step of the test cases; **bold**: differs from the demonstrator on the same cases (Welch's t-test on per-step errors, α = 0.05).\n\n");
    text.push_str("## Table II: primitive tasks\n\n| task | agent | distance error (px) | radius error (px²) | all in view |\n|---|---|---|---|---|\n");
    for row in table2 {
        let [agent, distance, radius, in_view] = row_cells(row);
        text.push_str(&format!(
            "| {} | {agent} | {distance} | {radius} | {in_view} |\n",
            row.task.name()
        ));
    }
    text.push_str("\n## Table III: combined task\n\n| agent | distance error (px) | radius error (px²) | all in view | distance / demonstrator | radius / demonstrator |\n|---|---|---|---|---|---|\n");
    let demo = table3.iter().find(|row| row.agent == "demonstrator");
    for row in table3 {
        let (distance_ratio, radius_ratio) = match demo {
            Some(demo) => (
                row.distance_error.mean / demo.distance_error.mean,
                row.radius_error.mean / demo.radius_error.mean,
            ),
            None => (f64::NAN, f64::NAN),
        };
        let [agent, distance, radius, in_view] = row_cells(row);
        text.push_str(&format!(
            "| {agent} | {distance} | {radius} | {in_view} | {distance_ratio:.2}× | {radius_ratio:.2}× |\n"
        ));
    }
    text.push_str("\n## Runs\n\n| run | iterations | final t | selected iteration | seconds |\n|---|---|---|---|---|\n");
    for run in finished {
        let last = run.outcome.iterations.last();
        text.push_str(&format!(
            "| {} | {} | {} | {} | {:.0} |\n",
            run.spec.name,
            run.outcome.iterations.len().saturating_sub(1),
            last.map_or("—".into(), |i| format!("{:.3}", i.t)),
            run.outcome.selected,
            run.outcome.seconds
        ));
    }
    text.push_str("\n## Plots\n\n- [t per iteration](plots/t-per-iteration.svg)\n- [Fig. 5: ideal and actual circles, combined task](plots/fig5-combined.svg)\n- [distance errors](plots/distance-errors.svg), [radius errors](plots/radius-errors.svg)\n");
    text
}

fn write_plots(
    out: &Path,
    finished: &[Finished],
    table2: &[Row],
    table3: &[Row],
    trajectories: &[(Task, String, CaseResult)],
    world: &WorldConfig,
) -> Result<()> {
    let series: Vec<(String, Vec<(f64, f64)>)> = finished
        .iter()
        .filter(|run| run.spec.method != Method::Bc)
        .map(|run| {
            (
                run.spec.name.clone(),
                run.outcome.iterations.iter().map(|i| (i.index as f64, i.t)).collect(),
            )
        })
        .collect();
    std::fs::write(
        out.join("plots/t-per-iteration.svg"),
        svg::line_chart("t = ‖μ_E − μ̄‖ per IRL iteration", "iteration", "t", &series),
    )?;
    let panels: Vec<svg::CirclePanel> = trajectories
        .iter()
        .filter(|(task, name, _)| {
            *task == Task::Combined
                && (name == "demonstrator" || name == "irl-combined" || name.starts_with("abs"))
        })
        .map(|(_, name, result)| svg::CirclePanel {
            name: name.clone(),
            circles: result.trajectory.iter().map(|p| (p.ugv_x, p.ugv_y, p.ra_a, p.ra_i)).collect(),
        })
        .collect();
    let image = (world.camera.width, world.camera.height);
    std::fs::write(
        out.join("plots/fig5-combined.svg"),
        svg::circles("Combined task, first test case", image, &panels, 10),
    )?;
    let rows: Vec<&Row> = table2.iter().chain(table3).collect();
    let categories: Vec<String> = Task::ALL.iter().map(|t| t.name().to_owned()).collect();
    let mut labels: Vec<String> = Vec::new();
    for row in &rows {
        let label = agent_label(row).replace("composite IRL", "IRL");
        if !labels.contains(&label) {
            labels.push(label);
        }
    }
    for (file, radius, title, unit) in [
        ("distance-errors.svg", false, "Distance error", "px"),
        ("radius-errors.svg", true, "Radius error", "px²"),
    ] {
        let series: Vec<(String, Vec<(f64, f64)>)> = labels
            .iter()
            .map(|label| {
                let values = Task::ALL
                    .iter()
                    .map(|task| {
                        rows.iter()
                            .find(|row| {
                                row.task == *task
                                    && agent_label(row).replace("composite IRL", "IRL") == *label
                            })
                            .map(|row| {
                                let value =
                                    if radius { row.radius_error } else { row.distance_error };
                                (value.mean, value.std)
                            })
                            .unwrap_or((f64::NAN, 0.0))
                    })
                    .collect();
                (label.clone(), values)
            })
            .collect();
        std::fs::write(
            out.join("plots").join(file),
            svg::error_bars(
                &format!("{title}, μ ± σ over the test cases"),
                unit,
                &categories,
                &series,
            ),
        )?;
    }
    Ok(())
}
