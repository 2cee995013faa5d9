//! The tail study of ABS with block fusion (README "The tail"): where a policy that flies badly
//! on some worlds is born, and which selection rule avoids it — on training-half flights only,
//! never on the test cases.
//!
//! ```text
//! cargo run --release -p abs-core --example tail -- SEED [SEED ...] > tail.jsonl
//! ```
//!
//! For each protocol seed (`abs reproduce --seed`) it
//! - compares ABS's fused μ_E with the μ_E of the composite demonstrations, block by block;
//! - trains `abs-block` as reproduce trains it, and once more with the composite μ_E as its
//!   target and everything else the same (`diagnosis`: data ABS does not get);
//! - for every iteration of both, re-runs the loop's own rollouts one by one (their per-rollout
//!   distances to the target), runs rollouts stratified over the four kinds of combined
//!   sequence (the spread's up-and-down pattern over the four periods), and flies validation
//!   cases stratified the same way, drawn from the training half of the seed space, beside the
//!   demonstrator;
//! - flies ensembles (Q-values averaged) of the closest policies on the same cases.
//!
//! It writes one JSON object per run and seed to stdout; `scripts/tail.py` turns them into the
//! rules' figures.

use std::error::Error;
use std::io::Write;

use abs_core::cancel::Cancel;
use abs_core::demonstration::{self, DemonstrationSet, Format, ReadOptions};
use abs_core::environment::LearningEnv;
use abs_core::evaluation::{self, CaseResult, ErrorSteps, TestCase, training_seed};
use abs_core::experiment::{self, Method};
use abs_core::features::{Block, FeatureMap};
use abs_core::irl::{self, Fusion, Norm};
use abs_core::learner::dqn::argmax;
use abs_core::learner::mlp::{Mlp, Workspace};
use abs_core::policy::Actor;
use abs_core::protocol::{Protocol, plan};
use abs_core::random::{Rng, derive_seed};
use abs_core::sim::{ScenarioChoice, sequence_kinds, sequence_of_kind};
use abs_core::task::Task;
use abs_core::training::{EpisodeSeeds, policy_feature_sums};
use serde_json::json;

const VALIDATION_PER_KIND: u64 = 8;
const STRATIFIED_PER_KIND: usize = 4;
const ENSEMBLES: [usize; 2] = [3, 5];

/// `fields` with the flights' per-case errors and in-view rates (`cases`: distance, radius,
/// in view) and their pooled figures over the in-view steps.
fn flights_json(flights: &[CaseResult], mut fields: serde_json::Value) -> serde_json::Value {
    let pooled = evaluation::summarise(flights, ErrorSteps::InView);
    let cases: Vec<serde_json::Value> = flights
        .iter()
        .map(|case| {
            json!([
                case.distance_error.map(|e| e.mean),
                case.radius_error.map(|e| e.mean),
                case.in_view_rate,
            ])
        })
        .collect();
    fields["cases"] = json!(cases);
    fields["distance"] = json!(pooled.distance_error.map(|e| e.mean));
    fields["radius"] = json!(pooled.radius_error.map(|e| e.mean));
    fields["in_view"] = json!(pooled.in_view_rate);
    fields
}

fn fly(
    task: Task,
    world: abs_core::sim::WorldConfig,
    cases: &[TestCase],
    agent: &mut dyn FnMut(&abs_core::sim::CameraReading) -> usize,
) -> Result<Vec<CaseResult>, Box<dyn Error>> {
    Ok(cases
        .iter()
        .map(|case| evaluation::run_case(task, world, case, agent))
        .collect::<Result<Vec<_>, _>>()?)
}

fn main() -> Result<(), Box<dyn Error>> {
    let seeds: Vec<u64> = std::env::args()
        .skip(1)
        .map(|arg| arg.parse().map_err(|_| format!("SEED: {arg:?} is not a number")))
        .collect::<Result<_, _>>()?;
    if seeds.is_empty() {
        return Err("usage: tail SEED [SEED ...]".into());
    }
    let load = |task: Task| -> Result<DemonstrationSet, Box<dyn Error>> {
        let path = format!("{}/../data/{}.json", env!("CARGO_MANIFEST_DIR"), task.name());
        let bytes = std::fs::read(&path).map_err(|e| format!("{path}: {e}"))?;
        Ok(demonstration::read(Format::Json, &bytes, &ReadOptions::default())?)
    };
    let sub_sets = [Task::FixedAltitude, Task::Climb, Task::Descend]
        .map(load)
        .into_iter()
        .collect::<Result<Vec<_>, _>>()?;
    let combined_set = load(Task::Combined)?;
    let task = Task::Combined;
    let mut out = std::io::stdout().lock();
    for protocol_seed in seeds {
        let spec = plan(&Protocol::full(protocol_seed))
            .into_iter()
            .find(|spec| spec.name == "abs-block")
            .ok_or("no abs-block run in the protocol")?;
        let seed = spec.seed;
        // `TAIL_CONFIG` (JSON) overrides settings of the protocol's run, e.g. to study a rule.
        let config: experiment::ExperimentConfig = match std::env::var("TAIL_CONFIG") {
            Ok(overrides) => {
                let mut value = serde_json::to_value(&spec.config)?;
                let overrides: serde_json::Value = serde_json::from_str(&overrides)?;
                for (key, field) in overrides.as_object().ok_or("TAIL_CONFIG: not an object")? {
                    value[key] = field.clone();
                }
                serde_json::from_value(value)?
            }
            Err(_) => spec.config.clone(),
        };
        let resolved = config.resolve(task);
        let world = resolved.world;
        let discount = resolved.dqn.discount;
        let map = FeatureMap::new(resolved.features, world.camera.height);
        let sub_refs: Vec<&DemonstrationSet> = sub_sets.iter().collect();
        let fused =
            experiment::expert_target(Method::Abs, task, &sub_refs, &map, Fusion::Block, discount)?;
        let composite = experiment::expert_target(
            Method::Irl,
            task,
            &[&combined_set],
            &map,
            Fusion::Block,
            discount,
        )?;
        let blocks: Vec<serde_json::Value> = Block::ALL
            .iter()
            .map(|block| {
                let range = map.block_range(*block);
                json!({
                    "block": block.name(),
                    "l1": Norm::L1.distance(&fused[range.clone()], &composite[range.clone()]),
                    "fused": &fused[range.clone()],
                    "composite": &composite[range],
                })
            })
            .collect();
        writeln!(out, "{}", json!({"seed": protocol_seed, "targets": blocks}))?;

        // Validation cases and stratified rollout worlds, all in the training half.
        let mut rng = Rng::new(derive_seed(seed, 0x7A11_57D7));
        let kinds = sequence_kinds(&world.scenario);
        let mut cases = Vec::new();
        for (kind, signs) in kinds.iter().enumerate() {
            for index in 0..VALIDATION_PER_KIND {
                let patterns = sequence_of_kind(*signs, &mut rng);
                cases.push(TestCase {
                    seed: training_seed(derive_seed(
                        seed ^ 0x7A11_DA7E,
                        (kind as u64) << 8 | index,
                    )),
                    sequence: Some(patterns.map(|pattern| pattern as u8)),
                });
            }
        }
        let mut stratified = Vec::new();
        for (kind, signs) in kinds.iter().enumerate() {
            for index in 0..STRATIFIED_PER_KIND {
                let patterns = sequence_of_kind(*signs, &mut rng);
                let world_seed = training_seed(derive_seed(
                    seed ^ 0x57A7_0110,
                    ((kind as u64) << 8) | index as u64,
                ));
                stratified.push((world_seed, ScenarioChoice::Sequence(patterns)));
            }
        }
        let demonstrator = evaluation::demonstrator_flights(task, world, &cases)?;
        writeln!(
            out,
            "{}",
            json!({"seed": protocol_seed, "demonstrator": flights_json(&demonstrator, json!({}))})
        )?;

        for (name, method, sets, target) in [
            ("abs-block", Method::Abs, sub_refs.clone(), &fused),
            ("diagnosis", Method::Irl, vec![&combined_set], &composite),
        ] {
            // `TAIL_RUNS` (comma-separated) trains only the runs it names.
            if std::env::var("TAIL_RUNS").is_ok_and(|runs| !runs.split(',').any(|run| run == name))
            {
                continue;
            }
            let started = std::time::Instant::now();
            let outcome = experiment::run(method, task, &sets, &config, seed, &mut |progress| {
                eprint!(
                    "\rseed {protocol_seed} {name}: iteration {}/{}  t = {:.3}   ",
                    progress.iteration, progress.iterations, progress.t
                );
            })?;
            eprintln!();
            let train_seconds = started.elapsed().as_secs_f64();
            let mut env = LearningEnv::new(task, world, map, discount);
            let seeds = EpisodeSeeds::new(seed);
            let mut iterations = Vec::new();
            let compute = experiment::Compute::of(abs_core::learner::Learner::Native);
            let actor_of = |network: &Mlp, index: usize| {
                Actor::new(experiment::policy_of(
                    method,
                    task,
                    &resolved,
                    seed,
                    network.clone(),
                    index,
                    &compute,
                ))
            };
            for (index, record) in outcome.iterations.iter().enumerate().skip(1) {
                let network = &outcome.networks[index];
                let mut workspace = Workspace::new(network, 1);
                let mut greedy = |state: &[f32]| argmax(network.forward(state, 1, &mut workspace));
                let own = policy_feature_sums(
                    &mut env,
                    &mut greedy,
                    resolved.monte_carlo_episodes,
                    discount,
                    &|rollout| (seeds.rollout(index, rollout), ScenarioChoice::Random),
                    &Cancel::never(),
                )?;
                let strata = policy_feature_sums(
                    &mut env,
                    &mut greedy,
                    stratified.len(),
                    discount,
                    &|rollout| stratified[rollout],
                    &Cancel::never(),
                )?;
                let mut actor = actor_of(network, index);
                let flights = fly(task, world, &cases, &mut |reading| actor.act(reading))?;
                iterations.push(flights_json(
                    &flights,
                    json!({
                        "index": index,
                        "t": record.t,
                        "w": record.w,
                        "mu": record.mu,
                        "mu_by_kind": record.mu_by_kind,
                        "rollouts": own,
                        "strata": strata,
                    }),
                ));
            }
            // Ensembles of the k closest in-view policies by the loop's own μ.
            let learned: Vec<Vec<f64>> =
                outcome.iterations.iter().skip(1).map(|record| record.mu.clone()).collect();
            let mut ensembles = Vec::new();
            for k in ENSEMBLES {
                let mut shortlist = Vec::new();
                let mut left: Vec<usize> = (0..learned.len()).collect();
                while shortlist.len() < k && !left.is_empty() {
                    let subset: Vec<Vec<f64>> = left.iter().map(|i| learned[*i].clone()).collect();
                    let Some(pick) =
                        experiment::closest_in_view(task, &resolved, Norm::L1, target, &subset)
                    else {
                        break;
                    };
                    shortlist.push(left.remove(pick) + 1);
                }
                let mut actors: Vec<Actor> =
                    shortlist.iter().map(|i| actor_of(&outcome.networks[*i], *i)).collect();
                let mut raw = [0.0; 6];
                let mut total = vec![0.0f32; task.action_count()];
                let flights = fly(task, world, &cases, &mut |reading| {
                    reading.write_task_state(task, &mut raw);
                    total.fill(0.0);
                    for actor in &mut actors {
                        for (sum, q) in total.iter_mut().zip(actor.q_values(&raw)) {
                            *sum += q;
                        }
                    }
                    argmax(&total)
                })?;
                ensembles.push(flights_json(&flights, json!({"k": k, "members": shortlist})));
            }
            writeln!(
                out,
                "{}",
                json!({
                    "seed": protocol_seed,
                    "run": name,
                    "selected": outcome.selected,
                    "train_seconds": train_seconds,
                    "expert": target,
                    "mu0": outcome.iterations[0].mu,
                    "config": serde_json::to_value(&resolved)?,
                    "lost_entries": map.lost_entries(task).collect::<Vec<_>>(),
                    "tolerance": 0.01 * irl::horizon_mass(discount, task.horizon()),
                    "iterations": iterations,
                    "ensembles": ensembles,
                })
            )?;
        }
    }
    Ok(())
}
