//! Diagnosis of the inner DQN's collapse (validation worlds only): trains a protocol run and,
//! for every iteration, prints its training curve (mean return, loss, episode length) and how
//! its greedy policy acts: the share of the most common action over its rollouts and the
//! spread of its Q-values over the states visited; with `se`, the Monte-Carlo standard error of
//! its μ (the norm of the per-entry spreads over √rollouts), and at the end the run's
//! convergence summary and wall seconds; and its μ's value under the weights it trained for
//! (w · μ, the lost bits as the learner was paid) beside the best earlier iteration's, so that an
//! RL step that did not find the best policy the loop already knew shows.
//!
//! With `COLLAPSE_RETRY` set it runs the loop itself (one candidate, warm starts from the last
//! learner) and tries a failed RL step again: when an iteration's policy is worse under the
//! weights it trained for than the best earlier policy, by more than twice the Monte-Carlo
//! error of the two values, the iteration trains once more from that earlier policy's learner
//! and keeps whichever policy scores higher (every learner is held in memory, 8 MB each on the
//! combined task). Each retry is printed to standard error.
//!
//! ```text
//! cargo run --release -p abs-core --example collapse -- SEED [ITERATIONS] [RUN]
//! ```

use std::error::Error;
use std::io::Write;

use abs_core::demonstration::{self, DemonstrationSet, Format, ReadOptions};
use abs_core::environment::LearningEnv;
use abs_core::experiment::{self, Apprenticeship, Compute, ExperimentConfig, Method, Outcome};
use abs_core::features::FeatureMap;
use abs_core::learner::dqn::argmax;
use abs_core::learner::mlp::Workspace;
use abs_core::protocol::{Protocol, plan};
use abs_core::sim::ScenarioChoice;
use abs_core::task::Task;
use abs_core::training::EpisodeSeeds;

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let seed: u64 = args.first().ok_or("usage: collapse SEED [ITERATIONS] [RUN]")?.parse()?;
    let iterations: usize = args.get(1).map_or(Ok(50), |a| a.parse())?;
    let run = args.get(2).map_or("abs-block", String::as_str);
    let load = |task: Task| -> Result<DemonstrationSet, Box<dyn Error>> {
        let path = format!("{}/../data/{}.json", env!("CARGO_MANIFEST_DIR"), task.name());
        let bytes = std::fs::read(&path).map_err(|e| format!("{path}: {e}"))?;
        Ok(demonstration::read(Format::Json, &bytes, &ReadOptions::default())?)
    };
    let spec = plan(&Protocol::full(seed))
        .into_iter()
        .find(|spec| spec.name == run)
        .ok_or("no such run")?;
    let sets: Vec<DemonstrationSet> = match spec.method {
        Method::Abs => [Task::FixedAltitude, Task::Climb, Task::Descend]
            .map(load)
            .into_iter()
            .collect::<Result<_, _>>()?,
        _ => vec![load(spec.task)?],
    };
    let refs: Vec<&DemonstrationSet> = sets.iter().collect();
    let mut config = spec.config.clone();
    if let Ok(overrides) = std::env::var("TAIL_CONFIG") {
        let mut value = serde_json::to_value(&config)?;
        for (key, field) in serde_json::from_str::<serde_json::Value>(&overrides)?
            .as_object()
            .ok_or("TAIL_CONFIG: not an object")?
        {
            value[key] = field.clone();
        }
        config = serde_json::from_value(value)?;
    }
    config.irl_iterations = Some(iterations);
    let task = spec.task;
    let outcome = if std::env::var_os("COLLAPSE_RETRY").is_some() {
        retrying(spec.method, task, &refs, &config, spec.seed)?
    } else {
        experiment::run(spec.method, task, &refs, &config, spec.seed, &mut |_| {})?
    };
    let resolved = &outcome.config;
    let map = FeatureMap::new(resolved.features, resolved.world.camera.height);
    let mut env = LearningEnv::new(task, resolved.world, map, resolved.dqn.discount);
    let seeds = EpisodeSeeds::new(spec.seed ^ 0xD1A6);
    let mut out = std::io::stdout().lock();
    for (index, record) in outcome.iterations.iter().enumerate().skip(1) {
        let figures = experiment::iteration_convergence(task, resolved, &outcome.expert, record);
        let curve = &record.dqn;
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        let network = &outcome.networks[index];
        let mut workspace = Workspace::new(network, 1);
        let mut counts = vec![0usize; task.action_count()];
        let (mut steps, mut spread, mut level) = (0usize, 0.0f64, 0.0f64);
        for rollout in 0..5 {
            env.reset(seeds.rollout(index, rollout), ScenarioChoice::Random)?;
            for _ in 0..task.horizon() {
                let q = network.forward(env.state(), 1, &mut workspace).to_vec();
                let action = argmax(&q);
                let (low, high) =
                    q.iter().fold((f32::MAX, f32::MIN), |(l, h), v| (l.min(*v), h.max(*v)));
                spread += f64::from(high - low);
                level += f64::from(high);
                counts[action] += 1;
                steps += 1;
                if env.step(action).terminal {
                    break;
                }
            }
        }
        let top = counts.iter().max().copied().unwrap_or(0);
        // Whether the RL step found the best policy the loop knows for this w: its own μ's
        // value under the weights it trained for, against the best earlier policy's.
        let learner = resolved.lost_reward.learner_weights(&record.w, &map, task);
        let value = |mu: &[f64]| learner.iter().zip(mu).map(|(w, m)| w * m).sum::<f64>();
        let own = value(&record.mu);
        let (earlier, best) = outcome.iterations[1..index]
            .iter()
            .map(|earlier| (earlier.index, value(&earlier.mu)))
            .fold((0, f64::NEG_INFINITY), |a, b| if b.1 > a.1 { b } else { a });
        // The Monte-Carlo standard error of this iteration's μ, as a norm: the noise floor t
        // meets once μ̄ is that close to μ_E.
        // (The rollouts it averages: more than `monte_carlo_episodes` under a precision.)
        let rollouts = record.rollouts.max(1) as f64;
        let noise = record.mu_std.iter().map(|s| s * s / rollouts).sum::<f64>().sqrt();
        writeln!(
            out,
            "it {index:2} in_view {} dist {:6.1} t {:5.2} se {:5.2} | return {:8.2} loss {:7.4} eps {:.3} | \
             steps/rollout {:5.1} top-action share {:.2} distinct {} Q max {:8.2} spread {:6.3} | \
             w·μ own {:7.2} best earlier {:7.2} (it {})",
            figures.in_view,
            figures.distance,
            record.t,
            noise,
            mean(&curve.returns),
            mean(&curve.losses),
            curve.epsilons.last().copied().unwrap_or(0.0),
            steps as f64 / 5.0,
            top as f64 / steps.max(1) as f64,
            counts.iter().filter(|c| **c > 0).count(),
            level / steps.max(1) as f64,
            spread / steps.max(1) as f64,
            own,
            best,
            earlier,
        )?;
    }
    writeln!(out, "summary {}", outcome.convergence.to_json())?;
    writeln!(out, "seconds {:.1}", outcome.seconds)?;
    Ok(())
}

/// A policy's value w · μ under the learner weights `w`, and its Monte-Carlo standard error.
fn value(w: &[f64], mu: &[f64], std: &[f64], rollouts: usize) -> (f64, f64) {
    let v = w.iter().zip(mu).map(|(a, m)| a * m).sum::<f64>();
    let spread = w.iter().zip(std).map(|(a, s)| a * a * s * s).sum::<f64>();
    (v, (spread / rollouts.max(1) as f64).sqrt())
}

/// The loop of [`experiment::run`] for one candidate and a warm start from the last learner,
/// with a failed RL step tried again from the best earlier policy's learner (module docs).
fn retrying(
    method: Method,
    task: Task,
    sets: &[&DemonstrationSet],
    config: &ExperimentConfig,
    seed: u64,
) -> Result<Outcome, Box<dyn Error>> {
    use abs_core::cancel::Cancel;
    let resolved = config.resolve(task);
    let on = resolved.learner()?;
    let map = FeatureMap::new(resolved.features, resolved.world.camera.height);
    let started = std::time::Instant::now();
    let mut state = Apprenticeship::new(method, task, sets, &resolved, seed)?;
    let (mut learners, mut networks) = (Vec::new(), Vec::new());
    let mut learner = None;
    while let Some(index) = state.next_index() {
        let begun = std::time::Instant::now();
        let job = state.job(0).ok_or("no job")?;
        let mut output = experiment::run_iteration(&job, learner.take(), on, &Cancel::never())?;
        if index > 1 {
            let w = resolved.lost_reward.learner_weights(&job.weights, &map, task);
            let mu = &output.mu;
            let (own, own_error) = value(&w, &mu.mean, &mu.std, mu.trajectories);
            let (best, earlier, best_error) = state.iterations()[1..]
                .iter()
                .map(|r| {
                    let (v, error) = value(&w, &r.mu, &r.mu_std, r.rollouts);
                    (v, r.index, error)
                })
                .fold((f64::NEG_INFINITY, 0, 0.0), |a, b| if b.0 > a.0 { b } else { a });
            if best - own > 2.0 * own_error.hypot(best_error) {
                let from: &abs_core::learner::Dqn = &learners[earlier];
                let retry =
                    experiment::run_iteration(&job, Some(from.clone()), on, &Cancel::never())?;
                let again = value(&w, &retry.mu.mean, &retry.mu.std, retry.mu.trajectories).0;
                eprintln!(
                    "retry at {index} from {earlier}: own {own:.2} best {best:.2} retry {again:.2}"
                );
                if again > own {
                    output = retry;
                }
            }
        }
        let seconds = begun.elapsed().as_secs_f64();
        state.record(&job, &output.mu, output.mu_by_kind, output.curve, seconds, Compute::of(on));
        networks.push(output.dqn.network());
        learners.push(output.dqn.clone());
        learner = Some(output.dqn);
    }
    let (selected, mixture) = state.select();
    let policy = state.policy(networks[selected].clone(), selected, &Compute::of(on));
    Ok(Outcome {
        method,
        task,
        expert: state.expert().to_vec(),
        iterations: state.iterations().to_vec(),
        selected,
        mixture,
        members: vec![selected],
        policy,
        networks,
        seconds: started.elapsed().as_secs_f64(),
        training_seconds: 0.0,
        rollout_seconds: 0.0,
        convergence: state.convergence().unwrap_or_default(),
        config: resolved,
    })
}
