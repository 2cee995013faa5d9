//! The command-line commands that work on files and the simulator directly (no service).

use std::io::Write;
use std::path::Path;
use std::time::Instant;

use abs_core::Task;
use abs_core::demonstration::{self, DemonstrationSet, Format, ReadOptions, Statistics};
use abs_core::demonstrator::{DemonstratorConfig, GenerateOptions, Skill, generate};
use abs_core::random::Rng;
use abs_core::sim::{World, WorldConfig};
use anyhow::{Context, Result, anyhow, bail};
use serde_json::json;

/// What `abs demo generate` is asked to make.
pub struct Generate<'a> {
    /// The task.
    pub task: Task,
    /// Episodes.
    pub episodes: usize,
    /// The set's seed.
    pub seed: u64,
    /// The file written.
    pub out: &'a Path,
    /// Threads to fly on.
    pub threads: Option<usize>,
    /// The pilot's skill level.
    pub skill: Option<Skill>,
    /// The pilot's settings as a JSON object, over the level's.
    pub demonstrator: Option<&'a str>,
}

/// `abs demo generate`.
pub fn demo_generate(request: &Generate<'_>) -> Result<()> {
    let Generate { task, episodes, seed, out, threads, skill, demonstrator } = *request;
    if episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let format = Format::from_path(out)?;
    let mut options = GenerateOptions::new(task, episodes, seed);
    if let Some(threads) = threads {
        if threads == 0 {
            bail!("--threads must be at least 1");
        }
        options.threads = threads;
    }
    let overrides = demonstrator
        .map(serde_json::from_str::<serde_json::Value>)
        .transpose()
        .context("--demonstrator: not JSON")?;
    options.demonstrator = DemonstratorConfig::of(skill, overrides.as_ref())
        .map_err(|e| anyhow!("--demonstrator: {e}"))?;
    let mut set = generate(&options);
    set.name = abs_core::demonstrator::synthetic_name(task, skill, seed);
    let bytes = demonstration::write(format, &set)?;
    write_atomically(out, &bytes)?;
    eprintln!(
        "wrote {} episodes ({} steps) of {task} to {}",
        set.episodes.len(),
        set.steps(),
        out.display()
    );
    print_json_line(&statistics_json(&set.statistics()))
}

/// `abs demo stats`.
pub fn demo_stats(file: &Path, task: Option<Task>, as_json: bool) -> Result<()> {
    let set = read_file(file, task)?;
    let statistics = set.statistics();
    if as_json {
        return print_json_line(&statistics_json(&statistics));
    }
    let mut out = std::io::stdout().lock();
    let show = |summary: Option<abs_core::metrics::MeanStd>, unit: &str| match summary {
        Some(s) => format!("{:.2} ± {:.2} {unit}", s.mean, s.std),
        None => "not in this file".to_owned(),
    };
    writeln!(out, "task           {}", statistics.task)?;
    writeln!(out, "episodes       {}", statistics.episodes)?;
    writeln!(out, "steps          {}", statistics.steps)?;
    writeln!(out, "distance error {}", show(statistics.distance_error, "px"))?;
    writeln!(out, "radius error   {}", show(statistics.radius_error, "px²"))?;
    match statistics.in_view_rate {
        Some(rate) => writeln!(out, "all in view    {:.2}% of steps", rate * 100.0)?,
        None => writeln!(out, "all in view    not in this file")?,
    }
    Ok(())
}

/// `abs demo convert`: a file format from `to` or the output's extension, or one of the
/// dataset directories of [`crate::formats::datasets`].
pub fn demo_convert(
    input: &Path,
    output: &Path,
    task: Option<Task>,
    to: Option<&str>,
    dataset_id: Option<&str>,
) -> Result<()> {
    use crate::formats::datasets;
    let target = match to {
        Some("imitation") => None,
        Some("minari") => None,
        Some(name) => Some(
            Format::from_extension(name)
                .map_err(|_| anyhow!("--to: json, csv, npz, imitation or minari, got {name:?}"))?,
        ),
        None => Some(Format::from_path(output).with_context(|| {
            format!(
                "{}: no file format from its extension; name a .json, .csv or .npz file, or \
                 give --to imitation or --to minari for a dataset directory",
                output.display()
            )
        })?),
    };
    if dataset_id.is_some() && to != Some("minari") {
        bail!("--dataset-id is for --to minari");
    }
    let set = read_file(input, task)?;
    let written = match target {
        Some(format) => {
            let bytes = demonstration::write(format, &set)?;
            write_atomically(output, &bytes)?;
            output.display().to_string()
        }
        None => {
            let dataset = if to == Some("imitation") {
                datasets::imitation(&set)?
            } else {
                let id = dataset_id
                    .map_or_else(|| datasets::default_dataset_id(set.task), str::to_owned);
                datasets::minari(&set, &id)?
            };
            dataset.write_into(output)?;
            if dataset.owned.is_empty() {
                output.display().to_string()
            } else {
                format!("{} (dataset {})", output.join(&dataset.owned).display(), dataset.owned)
            }
        }
    };
    eprintln!("wrote {} episodes of {} to {written}", set.episodes.len(), set.task);
    Ok(())
}

/// `abs bench sim`: steps per second of each task's world on this thread, with an arbitrary
/// (seeded) action sequence and a reset at every horizon.
pub fn bench_sim(steps: usize, repeats: usize) -> Result<()> {
    if steps == 0 || repeats == 0 {
        bail!("--steps and --repeats must be at least 1");
    }
    let config = WorldConfig::default();
    for task in Task::ALL {
        let mut world = World::new(task, config);
        let mut rng = Rng::new(1);
        let mut episode_seed = 0u64;
        let mut run = |count: usize| -> f64 {
            let start = Instant::now();
            std::hint::black_box(world.fly_random(&mut rng, &mut episode_seed, count));
            start.elapsed().as_secs_f64()
        };
        run(steps / 10 + 1); // warm up
        let mut rates: Vec<f64> = (0..repeats).map(|_| steps as f64 / run(steps)).collect();
        rates.sort_by(f64::total_cmp);
        let median = rates[rates.len() / 2];
        print_json_line(&json!({
            "name": format!("sim/step/{task}"),
            "per_second": median.round() as u64,
            "min_per_second": rates[0].round() as u64,
            "max_per_second": rates[rates.len() - 1].round() as u64,
            "steps": steps,
            "repeats": repeats,
            "control_period_s": config.timing.control_period,
            "physics_substeps": config.timing.substeps,
            "threads": 1,
        }))?;
    }
    Ok(())
}

fn read_file(path: &Path, task: Option<Task>) -> Result<DemonstrationSet> {
    let format = Format::from_path(path)?;
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let options = ReadOptions { task, ..ReadOptions::default() };
    demonstration::read(format, &bytes, &options)
        .with_context(|| format!("{} is not a valid demonstration file", path.display()))
}

fn statistics_json(statistics: &Statistics) -> serde_json::Value {
    json!({
        "task": statistics.task,
        "episodes": statistics.episodes,
        "steps": statistics.steps,
        "distance_error": statistics.distance_error,
        "radius_error": statistics.radius_error,
        "in_view_rate": statistics.in_view_rate,
    })
}

fn print_json_line(value: &serde_json::Value) -> Result<()> {
    let mut out = std::io::stdout().lock();
    serde_json::to_writer(&mut out, value)?;
    writeln!(out)?;
    Ok(())
}

/// Write through a temporary file and a rename, so a failure never leaves half a file.
fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut temporary = path.as_os_str().to_owned();
    temporary.push(".tmp");
    let temporary = std::path::PathBuf::from(temporary);
    std::fs::write(&temporary, bytes)
        .with_context(|| format!("cannot write {}", temporary.display()))?;
    std::fs::rename(&temporary, path)
        .with_context(|| format!("cannot move {} into place", temporary.display()))
}

/// `abs bench learner`: DQN updates per second (batch 32, Adam, Huber, target network) for
/// the networks of docs/method.md §8, with a replay memory of random transitions, on `backend` (the
/// native learner on this thread, or tch on `device`).
pub fn bench_learner(
    updates: usize,
    repeats: usize,
    backend: abs_core::learner::Backend,
    device: Option<&str>,
) -> Result<()> {
    use abs_core::learner::{Device, Dqn, DqnConfig, Experience, Learner, RewardFeatures};
    if updates == 0 || repeats == 0 {
        bail!("--updates and --repeats must be at least 1");
    }
    let device = device.map(Device::parse).transpose().map_err(|e| anyhow!("--device: {e}"))?;
    let learner = Learner::resolve(backend, device).map_err(|e| anyhow!("--backend: {e}"))?;
    let threads = match learner {
        Learner::Native => 1,
        Learner::Tch(_) => abs_core::learner::backend::tch_threads(),
    };
    // The native kernel's ceiling on this core, measured now: every figure below is a
    // fraction of it.
    let peak = match learner {
        Learner::Native => Some(abs_core::learner::gemm::peak_flops(
            abs_core::learner::kernel::current(),
            (updates as f64 / 3000.0).clamp(0.05, 0.5),
        )),
        Learner::Tch(_) => None,
    };
    for sizes in [[4usize, 100, 50, 8], [2, 100, 50, 3], [6, 300, 300, 24]] {
        let mut rng = Rng::new(7);
        let config = DqnConfig { warm_up: 0, ..DqnConfig::default() };
        let mut dqn = Dqn::new(config, &sizes, &mut rng).on(learner);
        let mut state = vec![0.0f32; sizes[0]];
        let mut next = vec![0.0f32; sizes[0]];
        for _ in 0..10_000 {
            state.iter_mut().for_each(|v| *v = rng.gaussian(0.0, 1.0) as f32);
            next.iter_mut().for_each(|v| *v = rng.gaussian(0.0, 1.0) as f32);
            let action = rng.below(sizes[3]);
            dqn.observe_only(&Experience {
                state: &state,
                action,
                reward: rng.gaussian(0.0, 1.0) as f32,
                features: RewardFeatures::UNKNOWN,
                next_state: &next,
                terminal: rng.chance(0.05),
            });
        }
        let mut run = |count: usize| -> f64 {
            let start = Instant::now();
            let mut loss = 0.0;
            for _ in 0..count {
                loss += dqn.update(&mut rng);
            }
            std::hint::black_box(loss);
            start.elapsed().as_secs_f64()
        };
        run(updates / 10 + 1);
        let mut rates: Vec<f64> = (0..repeats).map(|_| updates as f64 / run(updates)).collect();
        rates.sort_by(f64::total_cmp);
        let state = vec![0.5f32; sizes[0]];
        let acting = Instant::now();
        for _ in 0..updates {
            std::hint::black_box(dqn.greedy(&state));
        }
        let act_microseconds = acting.elapsed().as_secs_f64() * 1e6 / updates as f64;
        let name = sizes.map(|s| s.to_string()).join("-");
        // One update's products, each multiply-add two operations: the online network forward
        // on the batch, the target network forward on the next states, ∂W of every layer, and
        // δ through every layer but the first (Adam and the element-wise work not counted).
        let products: Vec<usize> = sizes.windows(2).map(|pair| pair[0] * pair[1]).collect();
        let batch = 32;
        let flops =
            2 * batch * (3 * products.iter().sum::<usize>() + products[1..].iter().sum::<usize>());
        let per_second = rates[rates.len() / 2];
        let achieved = flops as f64 * per_second;
        print_json_line(&json!({
            "name": format!("learner/update/{name}"),
            "per_second": per_second.round() as u64,
            "flops_per_update": flops,
            "gflops": (achieved / 1e7).round() / 100.0,
            "peak_gflops": peak.map(|p| (p / 1e7).round() / 100.0),
            "peak_fraction": peak.map(|p| (achieved / p * 1000.0).round() / 1000.0),
            "min_per_second": rates[0].round() as u64,
            "max_per_second": rates[rates.len() - 1].round() as u64,
            "act_us": (act_microseconds * 100.0).round() / 100.0,
            "batch": 32,
            "threads": threads,
            "backend": learner.backend().name(),
            "kernel": learner.kernel(),
            "device": learner.device().name(),
        }))?;
    }
    // A deployed policy's greedy step on the combined task's network, alone and as the
    // three-network ensemble `selection = "ensemble"` deploys (Q-values summed).
    let task = Task::Combined;
    let mut rng = Rng::new(11);
    let policy = |rng: &mut Rng| abs_core::policy::Policy {
        task,
        network: abs_core::learner::Mlp::new(&[6, 300, 300, 24], rng),
        members: Vec::new(),
        normalisation: abs_core::environment::Normalisation::for_task(task, &Default::default()),
        provenance: serde_json::Value::Null,
    };
    let single = policy(&mut rng);
    let ensemble = abs_core::policy::Policy::ensemble(vec![
        single.clone(),
        policy(&mut rng),
        policy(&mut rng),
    ])?;
    let state = [320.0, 180.0, 300.0, 170.0, 90.0, 80.0];
    let time = |policy: abs_core::policy::Policy| -> f64 {
        let mut actor = abs_core::policy::Actor::new(policy);
        let mut best = f64::INFINITY;
        for _ in 0..repeats {
            let start = Instant::now();
            for _ in 0..updates {
                std::hint::black_box(actor.q_values(std::hint::black_box(&state)));
            }
            best = best.min(start.elapsed().as_secs_f64() * 1e6 / updates as f64);
        }
        (best * 100.0).round() / 100.0
    };
    print_json_line(&json!({
        "name": "policy/act/6-300-300-24",
        "one_network_us": time(single),
        "ensemble_of_3_us": time(ensemble),
        "kernel": abs_core::learner::kernel::current().name(),
    }))?;
    Ok(())
}

/// `abs train`: one experiment from demonstration files; writes the policy, the iteration
/// records and a plot of t into `out`.
pub fn train(
    method: abs_core::experiment::Method,
    task: Task,
    demos: &[std::path::PathBuf],
    config: Option<&Path>,
    seed: u64,
    out: &Path,
) -> Result<()> {
    use std::io::IsTerminal;
    // A demonstration argument is PATH or TASK:PATH; CSV and NPZ files need their task from
    // the prefix, or (irl, bc) from the experiment's own task.
    let default_task = (method != abs_core::experiment::Method::Abs).then_some(task);
    let sets: Vec<DemonstrationSet> = demos
        .iter()
        .map(|argument| {
            let text = argument.to_string_lossy();
            match text.split_once(':').map(|(prefix, rest)| (prefix.parse::<Task>(), rest)) {
                Some((Ok(prefix), rest)) => read_file(Path::new(rest), Some(prefix)),
                _ => {
                    let format = Format::from_path(argument)?;
                    read_file(argument, if format.carries_task() { None } else { default_task })
                }
            }
        })
        .collect::<Result<_>>()?;
    let config = match config {
        Some(path) => load_config(path)?,
        None => abs_core::experiment::ExperimentConfig::default(),
    };
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let references: Vec<&DemonstrationSet> = sets.iter().collect();
    let interactive = std::io::stderr().is_terminal();
    let outcome =
        abs_core::experiment::run(method, task, &references, &config, seed, &mut |progress| {
            let per_iteration = if progress.iteration > 0 {
                progress.elapsed / progress.iteration as f64
            } else {
                0.0
            };
            let eta = per_iteration * (progress.iterations - progress.iteration) as f64;
            let filled = progress.iteration * 30 / progress.iterations.max(1);
            let bar = format!("[{}{}]", "#".repeat(filled), " ".repeat(30 - filled));
            let line = format!(
                "{bar} iteration {}/{}  t = {:.3}  eta {:.0}s",
                progress.iteration, progress.iterations, progress.t, eta
            );
            if interactive { eprint!("\r\x1b[2K{line}") } else { eprintln!("{line}") }
        })?;
    if interactive {
        eprintln!();
    }
    std::fs::write(out.join("policy.safetensors"), outcome.policy.to_safetensors()?)?;
    let record = json!({
        "method": outcome.method,
        "task": outcome.task,
        "seed": seed,
        "config": outcome.config,
        "expert_mu": outcome.expert,
        "selected_iteration": outcome.selected,
        "mixture": outcome.mixture,
        "members": outcome.members,
        "seconds": outcome.seconds,
        "iterations": outcome.iterations,
        "convergence": (outcome.method != abs_core::experiment::Method::Bc)
            .then(|| outcome.convergence.to_json()),
    });
    std::fs::write(out.join("experiment.json"), serde_json::to_vec_pretty(&record)?)?;
    let series = vec![(
        format!("{} {}", outcome.method.name(), outcome.task),
        outcome.iterations.iter().map(|i| (i.index as f64, i.t)).collect(),
    )];
    std::fs::write(
        out.join("t-per-iteration.svg"),
        crate::formats::svg::line_chart("t per IRL iteration", "iteration", "t", &series),
    )?;
    eprintln!(
        "trained {} on {} in {:.0} s; policy from iteration {} in {}",
        outcome.method.name(),
        outcome.task,
        outcome.seconds,
        outcome.selected,
        out.display()
    );
    if outcome.method != abs_core::experiment::Method::Bc {
        let c = &outcome.convergence;
        let figure = |value: Option<f64>| value.map_or("–".to_owned(), |v| format!("{v:.3}"));
        eprintln!(
            "convergence: {} of {} iterations kept the UGVs in view, {} collapse(s), the lost \
             state rewarded on {}; t best {} final {}; distance to μ_E best {} final {}",
            c.in_view,
            c.iterations,
            c.collapses,
            c.lost_rewarded,
            figure(c.t_best),
            figure(c.t_final),
            figure(c.distance_best),
            figure(c.distance_final),
        );
    }
    Ok(())
}

fn load_config(path: &Path) -> Result<abs_core::experiment::ExperimentConfig> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let extension = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    match extension {
        "json" => serde_json::from_str(&text)
            .with_context(|| format!("{} is not a valid experiment config", path.display())),
        "toml" => toml::from_str(&text)
            .with_context(|| format!("{} is not a valid experiment config", path.display())),
        other => bail!("unsupported config format {other:?}: expected .toml or .json"),
    }
}

/// Who flies an evaluation case.
pub enum Agent<'a> {
    /// A learned policy, from its file.
    Policy(&'a Path),
    /// The synthetic demonstrator, seeded from the case (as in every evaluation).
    Demonstrator,
}

/// `abs evaluate`: one test case flown by a policy or by the demonstrator; the same metrics
/// either way, the errors over the steps `errors` names.
pub fn evaluate(
    agent: Agent<'_>,
    task: Task,
    sequence: Option<&str>,
    seed: u64,
    errors: abs_core::metrics::ErrorSteps,
    as_json: bool,
) -> Result<()> {
    use abs_core::evaluation::{CaseSpec, demonstrator_agent, run_case};
    let policy = match agent {
        Agent::Policy(path) => {
            let bytes =
                std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
            let policy = abs_core::policy::Policy::from_safetensors(&bytes)
                .with_context(|| format!("{} is not a valid policy file", path.display()))?;
            if policy.task != task {
                bail!("the policy flies {}, but --task is {task}", policy.task);
            }
            Some(policy)
        }
        Agent::Demonstrator => None,
    };
    let numbers = match sequence {
        Some(text) => Some(
            text.split(',')
                .map(|part| {
                    part.trim().parse::<i64>().map_err(|_| {
                        anyhow::anyhow!("--sequence {text:?}: pattern numbers 1-4, comma-separated")
                    })
                })
                .collect::<Result<Vec<i64>>>()?,
        ),
        None => None,
    };
    let world = WorldConfig::default();
    let spec = CaseSpec { seed: abs_core::random::Seed(seed), sequence: numbers };
    let case = spec.test_case(task, &world).map_err(|e| anyhow::anyhow!("--{e}"))?;
    let result = match policy {
        Some(policy) => {
            let mut actor = abs_core::policy::Actor::new(policy);
            run_case(task, world, &case, &mut |reading| actor.act(reading))?
        }
        None => {
            let mut pilot = demonstrator_agent(task, &world, &case);
            run_case(task, world, &case, &mut pilot)?
        }
    };
    let result = result.measured_over(errors);
    let value = serde_json::to_value(result.figures())?;
    if as_json {
        return print_json_line(&value);
    }
    let mut out = std::io::stdout().lock();
    let over = match errors {
        abs_core::metrics::ErrorSteps::InView => "over the in-view steps",
        abs_core::metrics::ErrorSteps::AllSteps => "over every step",
    };
    let show = |summary: Option<abs_core::metrics::MeanStd>, unit: &str| match summary {
        Some(s) => format!("{:.2} ± {:.2} {unit} ({over})", s.mean, s.std),
        None => "none: no step with every UGV in view".to_owned(),
    };
    writeln!(out, "distance error {}", show(result.distance_error, "px"))?;
    writeln!(out, "radius error   {}", show(result.radius_error, "px²"))?;
    writeln!(out, "all in view    {:.2}% of {} steps", result.in_view_rate * 100.0, result.steps)?;
    writeln!(out, "lost           {} steps with a UGV out of view", result.lost_steps)?;
    Ok(())
}
