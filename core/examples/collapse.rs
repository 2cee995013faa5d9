//! Diagnosis of the inner DQN's collapse (validation worlds only): trains a protocol run and,
//! for every iteration, prints its training curve (mean return, loss, episode length) and how
//! its greedy policy acts: the share of the most common action over its rollouts and the
//! spread of its Q-values over the states visited; with `se`, the Monte-Carlo standard error of
//! its μ (the norm of the per-entry spreads over √rollouts), and at the end the run's
//! convergence summary and wall seconds.
//!
//! ```text
//! cargo run --release -p abs-core --example collapse -- SEED [ITERATIONS] [RUN]
//! ```

use std::error::Error;
use std::io::Write;

use abs_core::demonstration::{self, DemonstrationSet, Format, ReadOptions};
use abs_core::environment::LearningEnv;
use abs_core::experiment::{self, Method};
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
    let outcome = experiment::run(spec.method, task, &refs, &config, spec.seed, &mut |_| {})?;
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
        // The Monte-Carlo standard error of this iteration's μ, as a norm: the noise floor t
        // meets once μ̄ is that close to μ_E.
        let rollouts = resolved.monte_carlo_episodes as f64;
        let noise = record.mu_std.iter().map(|s| s * s / rollouts).sum::<f64>().sqrt();
        writeln!(
            out,
            "it {index:2} in_view {} dist {:6.1} t {:5.2} se {:5.2} | return {:8.2} loss {:7.4} eps {:.3} | \
             steps/rollout {:5.1} top-action share {:.2} distinct {} Q max {:8.2} spread {:6.3}",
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
        )?;
    }
    writeln!(out, "summary {}", outcome.convergence.to_json())?;
    writeln!(out, "seconds {:.1}", outcome.seconds)?;
    Ok(())
}
