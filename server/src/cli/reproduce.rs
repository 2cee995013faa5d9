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
use abs_core::evaluation::{self, CaseResult, ErrorSteps, TestCase};
use abs_core::experiment::{self, Method, Outcome, Progress};
use abs_core::irl::Fusion;
use abs_core::metrics::MeanStd;
use abs_core::policy::Actor;
pub use abs_core::protocol::Protocol;
use abs_core::protocol::{
    ALPHA, AcrossSeeds, Baseline, CASES, LOST_MARK, Row, RunSpec, TAIL_CASES, TailRow,
    across_seeds, plan, row, tail_row,
};
use abs_core::random::derive_seed;
use abs_core::sim::WorldConfig;
use anyhow::{Context, Result};
use serde_json::json;

use crate::bundled;
use crate::formats::svg;

struct Finished {
    /// The protocol seed the run belongs to.
    seed: u64,
    spec: RunSpec,
    outcome: Outcome,
    /// CPU seconds its thread used (its wall time less this is time it waited for a core).
    cpu_seconds: f64,
    /// When it ended, seconds after the protocol started.
    ended: f64,
}

/// CPU seconds this thread has used, from /proc (0 where that cannot be read).
fn thread_cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").unwrap_or_default();
    let fields: Vec<&str> =
        stat.rsplit_once(')').map_or("", |(_, rest)| rest).split_whitespace().collect();
    let ticks = |index: usize| fields.get(index).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    // utime and stime are fields 14 and 15; `fields` starts at field 3. Ticks of 1/100 s.
    (ticks(11) + ticks(12)) / 100.0
}

/// One seed's evaluated results.
struct SeedReport {
    seed: u64,
    /// Which steps its errors are over.
    errors: ErrorSteps,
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
/// the across-seed report beside them. The errors are over the steps `errors` names.
pub fn reproduce(
    protocol: Protocol,
    seeds: &[u64],
    out: &Path,
    threads: Option<usize>,
    errors: ErrorSteps,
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
                    let cpu = thread_cpu_seconds();
                    let result = experiment::run(
                        spec.method,
                        spec.task,
                        &sets,
                        &spec.config,
                        spec.seed,
                        &mut |p| board.report(&name, p),
                    );
                    let cpu_seconds = thread_cpu_seconds() - cpu;
                    let ended = started.elapsed().as_secs_f64();
                    match result {
                        Ok(outcome) => {
                            if let Ok(mut done) = finished.lock() {
                                done.push(Finished { seed, spec, outcome, cpu_seconds, ended });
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
                scope.spawn(move || evaluate_seed(*seed, &runs, world, errors))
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
    let timing = Timing { training: training_seconds, evaluation: wall_seconds - training_seconds };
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
            "selection": selection_name(protocol.selection),
            "seed": seed,
            "test_cases_per_task": CASES,
            "tail_cases_per_task": TAIL_CASES,
            "alpha": ALPHA,
            "errors": errors,
            "samples": match errors {
                ErrorSteps::InView => "per-step errors of the steps with every UGV in view, pooled over the test cases; Welch's t-test against the demonstrator on the same cases; the share of lost steps by a two-proportion z-test",
                ErrorSteps::AllSteps => "per-step errors of every step, pooled over the test cases; Welch's t-test against the demonstrator on the same cases; the share of lost steps by a two-proportion z-test",
            },
            "tail": "each error's per-case means over the tail cases (cases with no counted step apart): median, 90th percentile (nearest rank) and worst",
            "lost_mark": LOST_MARK,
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
        "evaluation_seconds": timing.evaluation,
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
    let report =
        markdown(&protocol, seeds, wall_seconds, &reports, &finished, &across, timing, errors);
    std::fs::write(out.join("report.md"), &report)?;
    let mut stdout = std::io::stdout().lock();
    for report in &reports {
        if seeds.len() > 1 {
            writeln!(stdout, "Seed {}", report.seed)?;
        }
        writeln!(stdout, "{}", tables_text(&report.table2, &report.table3, errors))?;
    }
    if seeds.len() > 1 {
        writeln!(stdout, "Across seeds\n\n{}", across_markdown(&across, errors))?;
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
                "cpu_seconds": run.cpu_seconds,
                "training_seconds": run.outcome.training_seconds,
                "rollout_seconds": run.outcome.rollout_seconds,
                "ended_at_seconds": run.ended,
                "selected_iteration": run.outcome.selected,
                "iterations": run.outcome.iterations.iter().map(|i| {
                    let figures = (i.index > 0).then(|| experiment::iteration_convergence(run.outcome.task, &run.outcome.config, &run.outcome.expert, i));
                    json!({"index": i.index, "t": i.t, "seconds": i.seconds, "backend": i.compute.backend, "kernel": i.compute.kernel,
                           "in_view": figures.map(|f| f.in_view), "distance": figures.map(|f| f.distance)})
                }).collect::<Vec<_>>(),
                "convergence": (run.spec.method != Method::Bc).then(|| run.outcome.convergence.to_json()),
            })
        })
        .collect()
}

/// Fly one seed's agents: the demonstrator and every final policy, on the tables' cases and on
/// the tail's.
fn evaluate_seed(
    seed: u64,
    runs: &[&Finished],
    world: WorldConfig,
    errors: ErrorSteps,
) -> Result<SeedReport> {
    let mut report = SeedReport {
        seed,
        errors,
        table2: Vec::new(),
        table3: Vec::new(),
        tail: Vec::new(),
        trajectories: Vec::new(),
    };
    for task in Task::ALL {
        let cases = abs_core::protocol::table_cases(task, seed);
        let tail_cases = abs_core::protocol::tail_cases(task, seed);
        let fly_demonstrator = |cases: &[TestCase]| -> Result<Vec<CaseResult>> {
            fly_cases(cases, &|_, case| {
                let mut agent = evaluation::demonstrator_agent(task, &world, case);
                Ok(evaluation::run_case(task, world, case, &mut agent)?.measured_over(errors))
            })
        };
        let demonstrator = fly_demonstrator(&cases)?;
        let baseline = Baseline::of(&demonstrator, errors);
        let mut rows = vec![row(task, "demonstrator", None, None, &demonstrator, &baseline)];
        report.tail.push(tail_row(
            task,
            "demonstrator",
            None,
            None,
            &fly_demonstrator(&tail_cases)?,
        ));
        report.trajectories.push((task, "demonstrator".into(), demonstrator[0].clone()));
        for run in runs.iter().filter(|run| run.spec.task == task) {
            let results = evaluate(&run.outcome, task, world, &cases, errors)?;
            let agent = run.spec.method.name();
            let fusion =
                run.spec.fusion.filter(|_| run.spec.method == Method::Abs).map(Fusion::name);
            let name = Some(run.spec.name.clone());
            rows.push(row(task, agent, fusion, name.clone(), &results, &baseline));
            let tail = evaluate(&run.outcome, task, world, &tail_cases, errors)?;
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

/// Fly `cases` with `fly` on every core, each case on its own (cases are independent worlds,
/// so the results are the same, in order, however many cores share them).
fn fly_cases(
    cases: &[TestCase],
    fly: &(dyn Fn(usize, &TestCase) -> Result<CaseResult> + Sync),
) -> Result<Vec<CaseResult>> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()).min(cases.len().max(1));
    let next = std::sync::atomic::AtomicUsize::new(0);
    let slots: Vec<Mutex<Option<Result<CaseResult>>>> =
        cases.iter().map(|_| Mutex::new(None)).collect();
    std::thread::scope(|scope| {
        for _ in 0..cores {
            scope.spawn(|| {
                loop {
                    let index = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(case) = cases.get(index) else { break };
                    let result = fly(index, case);
                    if let Ok(mut slot) = slots[index].lock() {
                        *slot = Some(result);
                    }
                }
            });
        }
    });
    slots
        .into_iter()
        .map(|slot| {
            slot.into_inner()
                .ok()
                .flatten()
                .unwrap_or_else(|| Err(anyhow::anyhow!("a case was not flown")))
        })
        .collect()
}

fn evaluate(
    outcome: &Outcome,
    task: Task,
    world: WorldConfig,
    cases: &[TestCase],
    errors: ErrorSteps,
) -> Result<Vec<CaseResult>> {
    fly_cases(cases, &|index, case| {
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
        Ok(evaluation::run_case(task, world, case, &mut |reading| actor.act(reading))?
            .measured_over(errors))
    })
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

/// A mean ± sd cell, bold where it differs from the demonstrator; "—" where no step counted.
fn cell(value: Option<MeanStd>, significant: bool) -> String {
    let Some(value) = value else { return "—".into() };
    let text = format!("{:.1} ± {:.1}", value.mean, value.std);
    if significant { format!("**{text}**") } else { text }
}

/// The lost steps' cell: their share and count, bold where the share differs from the
/// demonstrator's.
fn lost_cell(row: &Row) -> String {
    let text = format!("{:.2}% ({})", row.lost_rate() * 100.0, row.lost_steps);
    if row.significant_lost { format!("**{text}**") } else { text }
}

/// A row's cells as both outputs print them: agent, distance, radius, lost steps.
fn row_cells(row: &Row) -> [String; 4] {
    [
        agent_label(row),
        cell(row.distance_error, row.significant_distance),
        cell(row.radius_error, row.significant_radius),
        lost_cell(row),
    ]
}

/// What the errors are over, in a sentence.
fn errors_line(errors: ErrorSteps) -> &'static str {
    match errors {
        ErrorSteps::InView => {
            "errors over the steps with every UGV in view; lost: the steps with a UGV out of view (share and count)"
        }
        ErrorSteps::AllSteps => {
            "errors over every step, lost ones included (--errors all-steps); lost: the steps with a UGV out of view (share and count)"
        }
    }
}

fn tables_text(table2: &[Row], table3: &[Row], errors: ErrorSteps) -> String {
    let mut text = format!(
        "{}\nTable II: primitive tasks (** = differs from the demonstrator, p < 0.05)\n",
        errors_line(errors)
    );
    text.push_str(&format!(
        "{:<16} {:<16} {:>22} {:>22} {:>14}\n",
        "task", "agent", "distance (px)", "radius (px²)", "lost"
    ));
    for row in table2 {
        let [agent, distance, radius, lost] = row_cells(row);
        let task = row.task.name();
        text.push_str(&format!("{task:<16} {agent:<16} {distance:>22} {radius:>22} {lost:>14}\n"));
    }
    text.push_str("\nTable III: combined task\n");
    text.push_str(&format!(
        "{:<22} {:>22} {:>22} {:>14}\n",
        "agent", "distance (px)", "radius (px²)", "lost"
    ));
    for row in table3 {
        let [agent, distance, radius, lost] = row_cells(row);
        text.push_str(&format!("{agent:<22} {distance:>22} {radius:>22} {lost:>14}\n"));
    }
    text
}

/// The protocol's selection as the report names it: one rule, or each run's default.
fn selection_name(selection: Option<abs_core::irl::Selection>) -> String {
    match selection {
        Some(rule) => serde_json::to_value(rule)
            .ok()
            .and_then(|v| v.as_str().map(str::to_owned))
            .unwrap_or_default(),
        None => "default (ensemble on combined, closest on the primitive tasks)".to_owned(),
    }
}

fn protocol_line(protocol: &Protocol, seeds: &[u64]) -> String {
    let seeds = seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(", ");
    format!(
        "Protocol: {} IRL iterations on each primitive task, {} on combined, {} DQN episodes per iteration, {} Monte-Carlo rollouts per μ, selection {}; seed{} {seeds}; {} test cases per task for the tables and {} more for the tail (seeds no training used).",
        protocol.primitive_iterations,
        protocol.combined_iterations,
        protocol.dqn_episodes,
        protocol.monte_carlo_episodes,
        selection_name(protocol.selection),
        if seeds.contains(',') { "s" } else { "" },
        CASES,
        TAIL_CASES
    )
}

/// The protocol's two phases, in wall seconds.
#[derive(Debug, Clone, Copy)]
struct Timing {
    /// Every run, all at once (until the last one ends).
    training: f64,
    /// The evaluation of every final policy and of the demonstrator.
    evaluation: f64,
}

/// Where each run's wall time went: training and rollouts (its own clock), and the time its
/// thread waited for a core (wall less CPU, the runs sharing the cores), with when it ended.
fn time_markdown(finished: &[Finished], timing: Timing, cores: usize) -> String {
    let mut text = format!(
        "Where the time went ({cores} cores): every run at once for {:.0} s, then the evaluation \
         of every policy and the demonstrator for {:.0} s. Per run: its wall time, of it the DQN's \
         training (behavioural cloning's epochs) and the Monte-Carlo rollouts of μ (both by the \
         run's own clock, so they include time waiting for a core), its thread's CPU time, and \
         the time it waited for a core (wall − CPU).\n\n\
         | run | ended at (s) | wall (s) | training (s) | rollouts (s) | CPU (s) | waiting (s) |\n\
         |---|---|---|---|---|---|---|\n",
        timing.training, timing.evaluation
    );
    let mut runs: Vec<&Finished> = finished.iter().collect();
    runs.sort_by(|a, b| a.ended.total_cmp(&b.ended));
    for run in runs {
        let outcome = &run.outcome;
        text.push_str(&format!(
            "| {}{} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} | {:.0} |\n",
            if finished.iter().any(|other| other.seed != run.seed) {
                format!("seed {} ", run.seed)
            } else {
                String::new()
            },
            run.spec.name,
            run.ended,
            outcome.seconds,
            outcome.training_seconds,
            outcome.rollout_seconds,
            run.cpu_seconds,
            (outcome.seconds - run.cpu_seconds).max(0.0),
        ));
    }
    text
}

#[allow(clippy::too_many_arguments)]
fn markdown(
    protocol: &Protocol,
    seeds: &[u64],
    wall_seconds: f64,
    reports: &[SeedReport],
    finished: &[Finished],
    across: &[AcrossSeeds],
    timing: Timing,
    errors: ErrorSteps,
) -> String {
    let mut text = String::from("# ABS reproduction report\n\n");
    text.push_str(&format!(
        "{} Wall time {:.0} s.\n\n",
        protocol_line(protocol, seeds),
        wall_seconds
    ));
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let timing_text = time_markdown(finished, timing, cores);
    if let [report] = reports {
        let runs: Vec<&Finished> = finished.iter().collect();
        text.push_str(&seed_tables(report, &runs, "##", ""));
        text.push_str(&format!("\n## Time\n\n{timing_text}"));
        return text;
    }
    text.push_str("## Across seeds\n\n");
    text.push_str(&across_markdown(across, errors));
    text.push_str(&convergence_markdown(finished));
    for report in reports {
        let runs: Vec<&Finished> = finished.iter().filter(|r| r.seed == report.seed).collect();
        text.push_str(&format!("\n## Seed {}\n\n", report.seed));
        text.push_str(&seed_tables(report, &runs, "###", &format!("seed-{}/", report.seed)));
    }
    text.push_str(&format!("\n## Time\n\n{timing_text}"));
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

/// `value / of` as "1.23×"; "—" where either is missing or the ratio is not finite.
fn ratio(value: Option<f64>, of: Option<f64>) -> String {
    match (value, of) {
        (Some(value), Some(of)) if (value / of).is_finite() => format!("{:.2}×", value / of),
        _ => "—".into(),
    }
}

/// Tables II and III, the tail and the runs of one seed; plots linked under `prefix`.
fn seed_tables(report: &SeedReport, runs: &[&Finished], level: &str, prefix: &str) -> String {
    let over = match report.errors {
        ErrorSteps::InView => "over the steps of the test cases with every UGV in view",
        ErrorSteps::AllSteps => "over every step of the test cases, lost ones included",
    };
    let mut text = format!(
        "μ ± σ {over}; lost: the share (and count) of steps with a UGV out of view. **Bold**: differs from the demonstrator on the same cases at α = 0.05 (errors: Welch's t-test on per-step errors; lost: two-proportion z-test). —: no step to measure.\n\n",
    );
    text.push_str(&format!("{level} Table II: primitive tasks\n\n| task | agent | distance error (px) | radius error (px²) | lost steps |\n|---|---|---|---|---|\n"));
    for row in &report.table2 {
        let [agent, distance, radius, lost] = row_cells(row);
        text.push_str(&format!(
            "| {} | {agent} | {distance} | {radius} | {lost} |\n",
            row.task.name()
        ));
    }
    text.push_str(&format!("\n{level} Table III: combined task\n\n| agent | distance error (px) | radius error (px²) | lost steps | distance / demonstrator | radius / demonstrator |\n|---|---|---|---|---|---|\n"));
    let demo = report.table3.iter().find(|row| row.agent == "demonstrator");
    for row in &report.table3 {
        let (distance_ratio, radius_ratio) = match demo {
            Some(demo) => (
                ratio(row.distance_error.map(|e| e.mean), demo.distance_error.map(|e| e.mean)),
                ratio(row.radius_error.map(|e| e.mean), demo.radius_error.map(|e| e.mean)),
            ),
            None => ("—".into(), "—".into()),
        };
        let [agent, distance, radius, lost] = row_cells(row);
        text.push_str(&format!(
            "| {agent} | {distance} | {radius} | {lost} | {distance_ratio} | {radius_ratio} |\n"
        ));
    }
    text.push_str(&format!("\n{level} The tail: {TAIL_CASES} further test cases per task\n\nEach case's mean error, then the median, 90th percentile and worst over the cases (a case with no step to measure is left out and counted under lost cases); all in view over every step (worst case's in brackets); lost steps over all cases.\n\n| task | agent | distance error (px): median / p90 / worst | radius error (px²): median / p90 / worst | all in view | lost steps | lost cases |\n|---|---|---|---|---|---|---|\n"));
    for row in &report.tail {
        let label = agent_label_of(row.task, row.agent, row.fusion);
        let spread = |s: abs_core::protocol::Spread| {
            if s.median.is_nan() {
                "—".to_string()
            } else {
                format!("{:.1} / {:.1} / {:.1}", s.median, s.p90, s.worst)
            }
        };
        text.push_str(&format!(
            "| {} | {label} | {} | {} | {:.1}% ({:.1}%) | {} | {} |\n",
            row.task.name(),
            spread(row.distance_error),
            spread(row.radius_error),
            row.in_view_rate * 100.0,
            row.worst_in_view_rate * 100.0,
            row.lost_steps,
            row.lost_cases
        ));
    }
    text.push_str(&format!("\n{level} Runs\n\nConvergence: the iterations whose policy kept the UGVs in view (selection's test), the collapses (an iteration that lost them after one that kept them), the iterations whose learner was paid a positive reward for the lost state, t's best and final values, and each policy's own distance to μ_E, best and final (the final over the best in brackets).\n\n| run | iterations | in view | collapses | lost rewarded | t best / final | distance to μ_E best / final | selected iteration | seconds |\n|---|---|---|---|---|---|---|---|---|\n"));
    for run in runs {
        let c = &run.outcome.convergence;
        let figure = |value: Option<f64>| value.map_or("—".into(), |v| format!("{v:.3}"));
        let learned = run.spec.method != Method::Bc;
        text.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {:.0} |\n",
            run.spec.name,
            run.outcome.iterations.len().saturating_sub(1),
            if learned {
                format!("{} ({:.0}%)", c.in_view, c.in_view_share() * 100.0)
            } else {
                "—".into()
            },
            if learned { c.collapses.to_string() } else { "—".into() },
            if learned { c.lost_rewarded.to_string() } else { "—".into() },
            if learned {
                format!("{} / {}", figure(c.t_best), figure(c.t_final))
            } else {
                "—".into()
            },
            if learned {
                format!(
                    "{} / {} ({})",
                    figure(c.distance_best),
                    figure(c.distance_final),
                    c.distance_ratio().map_or("—".into(), |r| format!("{r:.2}×"))
                )
            } else {
                "—".into()
            },
            run.outcome.selected,
            run.outcome.seconds
        ));
    }
    text.push_str(&format!("\n{level} Plots\n\n- [t per iteration]({prefix}plots/t-per-iteration.svg)\n- [Fig. 5: ideal and actual circles, combined task]({prefix}plots/fig5-combined.svg)\n- [distance errors]({prefix}plots/distance-errors.svg), [radius errors]({prefix}plots/radius-errors.svg)\n"));
    text
}

/// The across-seed table: mean ± sd and median over seeds of each agent's per-seed means, and
/// per seed its ratios to the demonstrator (distance / radius) and its lost-step share, a seed
/// that lost the UGVs on more than [`LOST_MARK`] of its steps marked †.
fn across_markdown(across: &[AcrossSeeds], errors: ErrorSteps) -> String {
    let seeds: Vec<u64> =
        across.first().map_or(Vec::new(), |a| a.per_seed.iter().map(|s| s.seed).collect());
    let over = match errors {
        ErrorSteps::InView => "its steps with every UGV in view",
        ErrorSteps::AllSteps => "every step",
    };
    let mut text = format!(
        "Mean ± sd (median in brackets) over the seeds of each seed's mean error (over {over}, on its {CASES} test cases per task); per seed, the ratios to the demonstrator's errors on the same cases (distance / radius) and the share of steps with a UGV out of view; † marks a seed that lost the UGVs on more than {}% of its steps. —: no step to measure.\n\n| task | agent | distance error (px) | radius error (px²) | all in view | lost on > {}% |",
        LOST_MARK * 100.0,
        LOST_MARK * 100.0
    );
    for seed in &seeds {
        text.push_str(&format!(" seed {seed} |"));
    }
    text.push_str("\n|---|---|---|---|---|---|");
    text.push_str(&"---|".repeat(seeds.len()));
    text.push('\n');
    let over_seeds = |figure: Option<abs_core::protocol::OverSeeds>| match figure {
        Some(f) => format!("{:.1} ± {:.1} ({:.1})", f.mean, f.std, f.median),
        None => "—".into(),
    };
    for row in across {
        text.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} of {} |",
            row.task.name(),
            agent_label_of(row.task, row.agent, row.fusion),
            over_seeds(row.distance_error),
            over_seeds(row.radius_error),
            row.in_view_rate.map_or("—".into(), |f| format!("{:.1}%", f.mean * 100.0)),
            row.marked_seeds.len(),
            row.per_seed.len()
        ));
        for figures in &row.per_seed {
            text.push_str(&format!(
                " {} / {}, {:.2}%{} |",
                ratio(figures.distance_ratio, Some(1.0)),
                ratio(figures.radius_ratio, Some(1.0)),
                figures.lost_rate * 100.0,
                if figures.marked { " †" } else { "" }
            ));
        }
        text.push('\n');
    }
    text
}

/// The loop's convergence across seeds: for each apprenticeship run, per seed the iterations
/// whose policy kept the UGVs in view and the collapses, and over the seeds the lowest share in
/// view, the collapses in all and the seeds whose learner was ever paid for losing the UGVs.
fn convergence_markdown(finished: &[Finished]) -> String {
    let mut seeds: Vec<u64> = finished.iter().map(|run| run.seed).collect();
    seeds.sort_unstable();
    seeds.dedup();
    let mut names: Vec<&str> = Vec::new();
    for run in finished.iter().filter(|run| run.spec.method != Method::Bc) {
        if !names.contains(&run.spec.name.as_str()) {
            names.push(&run.spec.name);
        }
    }
    let mut text = String::from(
        "\nConvergence across seeds: per seed, the iterations whose policy kept the UGVs in view and (after the slash) the collapses; over the seeds, the lowest share in view, the collapses in all, and the seeds on which the learner was ever paid a positive reward for the lost state.\n\n| run | lowest share in view | collapses | seeds paid for losing |",
    );
    for seed in &seeds {
        text.push_str(&format!(" seed {seed} |"));
    }
    text.push_str("\n|---|---|---|---|");
    text.push_str(&"---|".repeat(seeds.len()));
    text.push('\n');
    for name in names {
        let runs: Vec<&Finished> = finished.iter().filter(|run| run.spec.name == name).collect();
        let lowest = runs
            .iter()
            .map(|run| run.outcome.convergence.in_view_share())
            .fold(f64::INFINITY, f64::min);
        let collapses: usize = runs.iter().map(|run| run.outcome.convergence.collapses).sum();
        let paid = runs.iter().filter(|run| run.outcome.convergence.lost_rewarded > 0).count();
        text.push_str(&format!(
            "| {name} | {:.0}% | {collapses} | {paid} of {} |",
            lowest * 100.0,
            runs.len()
        ));
        for seed in &seeds {
            match runs.iter().find(|run| run.seed == *seed) {
                Some(run) => {
                    let c = &run.outcome.convergence;
                    text.push_str(&format!(
                        " {} of {} / {} |",
                        c.in_view, c.iterations, c.collapses
                    ));
                }
                None => text.push_str(" — |"),
            }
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
                            .and_then(
                                |row| {
                                    if radius { row.radius_error } else { row.distance_error }
                                },
                            )
                            .map(|value| (value.mean, value.std))
                            .unwrap_or((f64::NAN, 0.0))
                    })
                    .collect();
                (label.clone(), values)
            })
            .collect();
        std::fs::write(
            out.join("plots").join(file),
            svg::error_bars(
                &format!(
                    "{title}, μ ± σ over the test cases{}",
                    match report.errors {
                        ErrorSteps::InView => "' in-view steps",
                        ErrorSteps::AllSteps => "' steps",
                    }
                ),
                unit,
                &categories,
                &series,
            ),
        )?;
    }
    Ok(())
}
