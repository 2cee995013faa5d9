//! `abs reproduce`: the paper's whole protocol on the bundled demonstrations — IRL on each
//! primitive task, composite IRL and ABS (both fusions) on combined, behavioural cloning as a
//! baseline — for one seed or several, run in parallel on every core, evaluated on test cases
//! no training ever saw (the paper's five per task, and fifty more for the tail), and written
//! up as Tables II and III with plots, per seed and across seeds.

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
use abs_core::protocol::{
    ALPHA, AcrossSeeds, CASES, Row, RunSpec, TAIL_CASES, TAIL_SALT, TailRow, across_seeds, plan,
    row, tail_row,
};
use abs_core::random::derive_seed;
use abs_core::sim::WorldConfig;
use anyhow::{Context, Result};
use serde_json::json;

use crate::bundled;
use crate::svg;

struct Finished {
    /// The protocol seed the run belongs to.
    seed: u64,
    spec: RunSpec,
    outcome: Outcome,
}

/// One seed's evaluated results.
struct SeedReport {
    seed: u64,
    table2: Vec<Row>,
    table3: Vec<Row>,
    tail: Vec<TailRow>,
    trajectories: Vec<(Task, String, CaseResult)>,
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

/// Run the protocol for each of `seeds` (`protocol.seed` is ignored) and write the reports into
/// `out`: with one seed, the seed's report there; with several, each seed's in `seed-<S>/` and
/// the across-seed report beside them.
pub fn reproduce(
    protocol: Protocol,
    seeds: &[u64],
    out: &Path,
    threads: Option<usize>,
) -> Result<()> {
    let started = Instant::now();
    anyhow::ensure!(!seeds.is_empty(), "no seeds to run");
    let mut distinct = seeds.to_vec();
    distinct.sort_unstable();
    distinct.dedup();
    anyhow::ensure!(distinct.len() == seeds.len(), "a seed is listed twice in {seeds:?}");
    let directory_of = |seed: u64| {
        if seeds.len() == 1 { out.to_path_buf() } else { out.join(format!("seed-{seed}")) }
    };
    for seed in seeds {
        let directory = directory_of(*seed);
        std::fs::create_dir_all(directory.join("policies"))
            .with_context(|| format!("cannot create {}", directory.display()))?;
        std::fs::create_dir_all(directory.join("plots"))?;
    }
    let data = bundled::all()?;
    let set_of = |task: Task| -> &DemonstrationSet {
        data.iter().find(|set| set.task == task).expect("every task has a bundled set")
    };
    let mut runs: Vec<(u64, RunSpec)> = seeds
        .iter()
        .flat_map(|seed| {
            plan(&Protocol { seed: *seed, ..protocol }).into_iter().map(|r| (*seed, r))
        })
        .collect();
    // Longest first over every seed.
    runs.sort_by(|a, b| b.1.cost.total_cmp(&a.1.cost));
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
                    let Some((seed, spec)) = next else { break };
                    let sets: Vec<&DemonstrationSet> =
                        spec.sets.iter().map(|t| set_of(*t)).collect();
                    let name = if seeds.len() == 1 {
                        spec.name.clone()
                    } else {
                        format!("seed {seed} {}", spec.name)
                    };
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
                                done.push(Finished { seed, spec, outcome });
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
    finished.sort_by(|a, b| (a.seed, &a.spec.name).cmp(&(b.seed, &b.spec.name)));
    let training_seconds = started.elapsed().as_secs_f64();

    // Evaluation, each seed on a thread of its own.
    let world = WorldConfig::default();
    let reports: Vec<Result<SeedReport>> = std::thread::scope(|scope| {
        let handles: Vec<_> = seeds
            .iter()
            .map(|seed| {
                let runs: Vec<&Finished> = finished.iter().filter(|r| r.seed == *seed).collect();
                scope.spawn(move || evaluate_seed(*seed, &runs, world))
            })
            .collect();
        handles
            .into_iter()
            .map(|handle| {
                handle.join().unwrap_or_else(|_| Err(anyhow::anyhow!("an evaluation panicked")))
            })
            .collect()
    });
    let reports = reports.into_iter().collect::<Result<Vec<_>>>()?;
    let wall_seconds = started.elapsed().as_secs_f64();
    let across = across_seeds(
        &reports
            .iter()
            .map(|r| (r.seed, r.table2.iter().chain(&r.table3).cloned().collect()))
            .collect::<Vec<_>>(),
    );
    let protocol_json = |seed: Option<u64>| {
        json!({
            "primitive_iterations": protocol.primitive_iterations,
            "combined_iterations": protocol.combined_iterations,
            "dqn_episodes": protocol.dqn_episodes,
            "monte_carlo_episodes": protocol.monte_carlo_episodes,
            "seed": seed,
            "test_cases_per_task": CASES,
            "tail_cases_per_task": TAIL_CASES,
            "alpha": ALPHA,
            "samples": "per-step errors pooled over the test cases; Welch's t-test against the demonstrator on the same cases",
            "tail": "each error's per-case means over the tail cases: median, 90th percentile (nearest rank) and worst",
        })
    };
    let mut by_seed = serde_json::Map::new();
    for report in &reports {
        let runs: Vec<&Finished> = finished.iter().filter(|r| r.seed == report.seed).collect();
        let directory = directory_of(report.seed);
        for run in &runs {
            let bytes = run.outcome.policy.to_safetensors()?;
            let file = directory.join("policies").join(format!("{}.safetensors", run.spec.name));
            std::fs::write(file, bytes)?;
        }
        write_plots(&directory, &runs, report, &world)?;
        let seed_json = json!({
            "seed": report.seed,
            "table2": report.table2,
            "table3": report.table3,
            "tail": report.tail,
            "runs": runs_json(&runs),
        });
        if seeds.len() > 1 {
            let mut results = seed_json.clone();
            results["protocol"] = protocol_json(Some(report.seed));
            std::fs::write(directory.join("results.json"), serde_json::to_vec_pretty(&results)?)?;
            let mut text = String::from("# ABS reproduction report\n\n");
            text.push_str(&seed_markdown(&protocol, report, &runs, "##"));
            std::fs::write(directory.join("report.md"), text)?;
        }
        by_seed.insert(report.seed.to_string(), seed_json);
    }
    let mut results = json!({
        "wall_seconds": wall_seconds,
        "training_seconds": training_seconds,
        "threads": threads,
        "cores": cores,
        "seeds": seeds,
        "protocol": protocol_json((seeds.len() == 1).then(|| seeds[0])),
        "by_seed": by_seed,
        "across_seeds": across,
    });
    if let [report] = &reports[..] {
        // One seed: its tables at the top as well, where they have always been.
        for key in ["table2", "table3", "tail", "runs"] {
            results[key] = results["by_seed"][report.seed.to_string()][key].clone();
        }
    }
    std::fs::write(out.join("results.json"), serde_json::to_vec_pretty(&results)?)?;
    let report = markdown(&protocol, seeds, wall_seconds, &reports, &finished, &across);
    std::fs::write(out.join("report.md"), &report)?;
    let mut stdout = std::io::stdout().lock();
    for report in &reports {
        if seeds.len() > 1 {
            writeln!(stdout, "Seed {}", report.seed)?;
        }
        writeln!(stdout, "{}", tables_text(&report.table2, &report.table3))?;
    }
    if seeds.len() > 1 {
        writeln!(stdout, "Across seeds\n\n{}", across_markdown(&across))?;
    }
    writeln!(
        stdout,
        "wall time {wall_seconds:.0} s; report in {}",
        out.join("report.md").display()
    )?;
    Ok(())
}

fn runs_json(runs: &[&Finished]) -> Vec<serde_json::Value> {
    runs.iter()
        .map(|run| {
            json!({
                "name": run.spec.name,
                "method": run.spec.method,
                "task": run.spec.task,
                "fusion": run.spec.fusion.filter(|_| run.spec.method == Method::Abs),
                "seed": run.spec.seed,
                "seconds": run.outcome.seconds,
                "selected_iteration": run.outcome.selected,
                "iterations": run.outcome.iterations.iter().map(|i| json!({"index": i.index, "t": i.t, "seconds": i.seconds, "backend": i.compute.backend, "kernel": i.compute.kernel})).collect::<Vec<_>>(),
            })
        })
        .collect()
}

/// Fly one seed's agents: the demonstrator and every final policy, on the tables' cases and on
/// the tail's.
fn evaluate_seed(seed: u64, runs: &[&Finished], world: WorldConfig) -> Result<SeedReport> {
    let mut report = SeedReport {
        seed,
        table2: Vec::new(),
        table3: Vec::new(),
        tail: Vec::new(),
        trajectories: Vec::new(),
    };
    for task in Task::ALL {
        let cases = evaluation::test_cases(task, derive_seed(seed, 0xCA5E), CASES);
        let tail_cases = evaluation::test_cases(task, derive_seed(seed, TAIL_SALT), TAIL_CASES);
        let fly_demonstrator = |cases: &[TestCase]| -> Result<Vec<CaseResult>> {
            cases
                .iter()
                .map(|case| {
                    let mut agent = evaluation::demonstrator_agent(task, &world, case);
                    Ok(evaluation::run_case(task, world, case, &mut agent)?)
                })
                .collect()
        };
        let demonstrator = fly_demonstrator(&cases)?;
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
        report.tail.push(tail_row(
            task,
            "demonstrator",
            None,
            None,
            &fly_demonstrator(&tail_cases)?,
        ));
        report.trajectories.push((task, "demonstrator".into(), demonstrator[0].clone()));
        for run in runs.iter().filter(|run| run.spec.task == task) {
            let results = evaluate(&run.outcome, task, world, &cases)?;
            let agent = run.spec.method.name();
            let fusion =
                run.spec.fusion.filter(|_| run.spec.method == Method::Abs).map(Fusion::name);
            let name = Some(run.spec.name.clone());
            rows.push(row(
                task,
                agent,
                fusion,
                name.clone(),
                &results,
                &demo_distance,
                &demo_radius,
            ));
            let tail = evaluate(&run.outcome, task, world, &tail_cases)?;
            report.tail.push(tail_row(task, agent, fusion, name, &tail));
            report.trajectories.push((task, run.spec.name.clone(), results[0].clone()));
        }
        if task == Task::Combined {
            report.table3 = rows;
        } else {
            report.table2.extend(rows);
        }
    }
    Ok(report)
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
    agent_label_of(row.task, row.agent, row.fusion)
}

fn agent_label_of(task: Task, agent: &str, fusion: Option<&str>) -> String {
    match (agent, fusion) {
        ("abs", Some(fusion)) => format!("ABS ({fusion} fusion)"),
        ("irl", _) if task == Task::Combined => "composite IRL".into(),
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

fn protocol_line(protocol: &Protocol, seeds: &[u64]) -> String {
    let seeds = seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(", ");
    format!(
        "Protocol: {} IRL iterations on each primitive task, {} on combined, {} DQN episodes per iteration, {} Monte-Carlo rollouts per μ; seed{} {seeds}; {} test cases per task for the tables and {} more for the tail (seeds no training used).",
        protocol.primitive_iterations,
        protocol.combined_iterations,
        protocol.dqn_episodes,
        protocol.monte_carlo_episodes,
        if seeds.contains(',') { "s" } else { "" },
        CASES,
        TAIL_CASES
    )
}

fn markdown(
    protocol: &Protocol,
    seeds: &[u64],
    wall_seconds: f64,
    reports: &[SeedReport],
    finished: &[Finished],
    across: &[AcrossSeeds],
) -> String {
    let mut text = String::from("# ABS reproduction report\n\n");
    text.push_str(&format!(
        "{} Wall time {:.0} s.\n\n",
        protocol_line(protocol, seeds),
        wall_seconds
    ));
    if let [report] = reports {
        let runs: Vec<&Finished> = finished.iter().collect();
        text.push_str(&seed_tables(report, &runs, "##", ""));
        return text;
    }
    text.push_str("## Across seeds\n\n");
    text.push_str(&across_markdown(across));
    for report in reports {
        let runs: Vec<&Finished> = finished.iter().filter(|r| r.seed == report.seed).collect();
        text.push_str(&format!("\n## Seed {}\n\n", report.seed));
        text.push_str(&seed_tables(report, &runs, "###", &format!("seed-{}/", report.seed)));
    }
    text
}

/// A seed's own report (in its directory).
fn seed_markdown(
    protocol: &Protocol,
    report: &SeedReport,
    runs: &[&Finished],
    level: &str,
) -> String {
    format!(
        "{}\n\n{}",
        protocol_line(protocol, &[report.seed]),
        seed_tables(report, runs, level, "")
    )
}

fn ratio(value: f64, of: f64) -> String {
    format!("{:.2}×", value / of)
}

/// Tables II and III, the tail and the runs of one seed; plots linked under `prefix`.
fn seed_tables(report: &SeedReport, runs: &[&Finished], level: &str, prefix: &str) -> String {
    let mut text = String::from(
        "μ ± σ over every step of the test cases; **bold**: differs from the demonstrator on the same cases (Welch's t-test on per-step errors, α = 0.05).\n\n",
    );
    text.push_str(&format!("{level} Table II: primitive tasks\n\n| task | agent | distance error (px) | radius error (px²) | all in view |\n|---|---|---|---|---|\n"));
    for row in &report.table2 {
        let [agent, distance, radius, in_view] = row_cells(row);
        text.push_str(&format!(
            "| {} | {agent} | {distance} | {radius} | {in_view} |\n",
            row.task.name()
        ));
    }
    text.push_str(&format!("\n{level} Table III: combined task\n\n| agent | distance error (px) | radius error (px²) | all in view | distance / demonstrator | radius / demonstrator |\n|---|---|---|---|---|---|\n"));
    let demo = report.table3.iter().find(|row| row.agent == "demonstrator");
    for row in &report.table3 {
        let (distance_ratio, radius_ratio) = match demo {
            Some(demo) => (
                ratio(row.distance_error.mean, demo.distance_error.mean),
                ratio(row.radius_error.mean, demo.radius_error.mean),
            ),
            None => ("—".into(), "—".into()),
        };
        let [agent, distance, radius, in_view] = row_cells(row);
        text.push_str(&format!(
            "| {agent} | {distance} | {radius} | {in_view} | {distance_ratio} | {radius_ratio} |\n"
        ));
    }
    text.push_str(&format!("\n{level} The tail: {TAIL_CASES} further test cases per task\n\nEach case's mean error, then the median, 90th percentile and worst over the cases; all in view over every step (worst case's in brackets).\n\n| task | agent | distance error (px): median / p90 / worst | radius error (px²): median / p90 / worst | all in view |\n|---|---|---|---|---|\n"));
    for row in &report.tail {
        let label = agent_label_of(row.task, row.agent, row.fusion);
        let spread = |s: abs_core::protocol::Spread| {
            format!("{:.1} / {:.1} / {:.1}", s.median, s.p90, s.worst)
        };
        text.push_str(&format!(
            "| {} | {label} | {} | {} | {:.1}% ({:.1}%) |\n",
            row.task.name(),
            spread(row.distance_error),
            spread(row.radius_error),
            row.in_view_rate * 100.0,
            row.worst_in_view_rate * 100.0
        ));
    }
    text.push_str(&format!("\n{level} Runs\n\n| run | iterations | final t | selected iteration | seconds |\n|---|---|---|---|---|\n"));
    for run in runs {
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
    text.push_str(&format!("\n{level} Plots\n\n- [t per iteration]({prefix}plots/t-per-iteration.svg)\n- [Fig. 5: ideal and actual circles, combined task]({prefix}plots/fig5-combined.svg)\n- [distance errors]({prefix}plots/distance-errors.svg), [radius errors]({prefix}plots/radius-errors.svg)\n"));
    text
}

/// The across-seed table: mean ± sd over seeds of each agent's per-seed means, and per seed
/// its ratios to the demonstrator (distance / radius) and its in-view rate.
fn across_markdown(across: &[AcrossSeeds]) -> String {
    let seeds: Vec<u64> =
        across.first().map_or(Vec::new(), |a| a.per_seed.iter().map(|s| s.seed).collect());
    let mut text = String::from(
        "Mean ± sd over the seeds of each seed's mean error (over every step of its 5 test cases per task); per seed, the ratios to the demonstrator's errors on the same cases (distance / radius) and the share of steps with every UGV in view.\n\n| task | agent | distance error (px) | radius error (px²) | all in view |",
    );
    for seed in &seeds {
        text.push_str(&format!(" seed {seed} |"));
    }
    text.push_str("\n|---|---|---|---|---|");
    text.push_str(&"---|".repeat(seeds.len()));
    text.push('\n');
    for row in across {
        text.push_str(&format!(
            "| {} | {} | {:.1} ± {:.1} | {:.1} ± {:.1} | {:.1}% |",
            row.task.name(),
            agent_label_of(row.task, row.agent, row.fusion),
            row.distance_error.mean,
            row.distance_error.std,
            row.radius_error.mean,
            row.radius_error.std,
            row.in_view_rate.mean * 100.0
        ));
        for figures in &row.per_seed {
            text.push_str(&format!(
                " {:.2}× / {:.2}×, {:.1}% |",
                figures.distance_ratio,
                figures.radius_ratio,
                figures.in_view_rate * 100.0
            ));
        }
        text.push('\n');
    }
    text
}

fn write_plots(
    out: &Path,
    finished: &[&Finished],
    report: &SeedReport,
    world: &WorldConfig,
) -> Result<()> {
    let (table2, table3, trajectories) = (&report.table2, &report.table3, &report.trajectories);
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
