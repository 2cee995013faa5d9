//! The tail study of ABS with block fusion (docs/results.md "The tail"): where a policy that flies
//! badly on some worlds is born, and which selection rule avoids it — on training-half flights
//! only, never on the test cases.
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
//!
//! ```text
//! cargo run --release -p abs-core --example tail -- --confirm SEED [SEED ...] > confirm.jsonl
//! ```
//!
//! reports the rules chosen on validation on the test cases, changing nothing: for each
//! protocol seed it trains `abs-block` and `irl-combined` as `abs reproduce` trains them (with
//! the loop's stratified rollouts recorded, which leaves training as it is) and flies the
//! demonstrator, the policy `closest` deploys, the one `worst-kind` deploys and the ensemble of
//! the 3 closest on the run's 32 validation cases, the protocol's 5 table cases and its 50
//! tail cases.

use std::error::Error;
use std::io::Write;

use abs_core::cancel::Cancel;
use abs_core::demonstration::{self, DemonstrationSet, Format, ReadOptions};
use abs_core::environment::LearningEnv;
use abs_core::evaluation::{self, CaseResult, ErrorSteps, TestCase, training_seed};
use abs_core::experiment::{self, Method};
use abs_core::features::{Block, FeatureMap};
use abs_core::irl::{self, Fusion, Norm, Selection};
use abs_core::learner::dqn::argmax;
use abs_core::learner::mlp::{Mlp, Workspace};
use abs_core::policy::{Actor, Policy};
use abs_core::protocol::{self, Protocol, plan};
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

/// Each learned iteration's convergence figures in a run's outcome.
fn convergence_by_iteration(outcome: &experiment::Outcome) -> serde_json::Value {
    let figures: Vec<_> = outcome
        .iterations
        .iter()
        .skip(1)
        .map(|record| {
            experiment::iteration_convergence(
                outcome.task,
                &outcome.config,
                &outcome.expert,
                record,
            )
        })
        .collect();
    json!(figures)
}

/// `config` with the settings `TAIL_CONFIG` (JSON) overrides, e.g. to study a rule.
fn with_overrides(
    config: &experiment::ExperimentConfig,
) -> Result<experiment::ExperimentConfig, Box<dyn Error>> {
    let Ok(overrides) = std::env::var("TAIL_CONFIG") else {
        return Ok(config.clone());
    };
    let mut value = serde_json::to_value(config)?;
    let overrides: serde_json::Value = serde_json::from_str(&overrides)?;
    for (key, field) in overrides.as_object().ok_or("TAIL_CONFIG: not an object")? {
        value[key] = field.clone();
    }
    Ok(serde_json::from_value(value)?)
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
        .filter(|arg| arg != "--confirm")
        .map(|arg| arg.parse().map_err(|_| format!("SEED: {arg:?} is not a number")))
        .collect::<Result<_, _>>()?;
    let confirm = std::env::args().nth(1).is_some_and(|arg| arg == "--confirm");
    if seeds.is_empty() {
        return Err("usage: tail [--confirm] SEED [SEED ...]".into());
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
    if confirm {
        for protocol_seed in seeds {
            confirm_on_test_cases(protocol_seed, &sub_sets, &combined_set, &mut out)?;
        }
        return Ok(());
    }
    for protocol_seed in seeds {
        let spec = plan(&Protocol::full(protocol_seed))
            .into_iter()
            .find(|spec| spec.name == "abs-block")
            .ok_or("no abs-block run in the protocol")?;
        let seed = spec.seed;
        let config = with_overrides(&spec.config)?;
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
        let cases = evaluation::validation_cases(&kinds, seed, VALIDATION_PER_KIND, &mut rng);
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
            let policy_of = |network: &Mlp, index: usize| {
                experiment::policy_of(
                    method,
                    task,
                    &resolved,
                    seed,
                    network.clone(),
                    index,
                    &compute,
                )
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
                let mut actor = Actor::new(policy_of(network, index));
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
                let shortlist: Vec<usize> = experiment::closest_in_view_ranked(
                    task,
                    &resolved,
                    Norm::L1,
                    target,
                    &learned,
                    k,
                )
                .into_iter()
                .map(|i| i + 1)
                .collect();
                let mut ensemble = Actor::new(Policy::ensemble(
                    shortlist.iter().map(|i| policy_of(&outcome.networks[*i], *i)).collect(),
                )?);
                let flights = fly(task, world, &cases, &mut |reading| ensemble.act(reading))?;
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
                    "convergence": outcome.convergence.to_json(),
                    "convergence_by_iteration": convergence_by_iteration(&outcome),
                })
            )?;
        }
    }
    Ok(())
}

/// `--confirm`: the rules' picks and the ensemble of the 3 closest, on the validation, table and
/// tail cases, for the protocol's `abs-block` and `irl-combined` runs of `protocol_seed`.
fn confirm_on_test_cases(
    protocol_seed: u64,
    sub_sets: &[DemonstrationSet],
    combined_set: &DemonstrationSet,
    out: &mut impl Write,
) -> Result<(), Box<dyn Error>> {
    let task = Task::Combined;
    let table_cases = protocol::table_cases(task, protocol_seed);
    let tail_cases = protocol::tail_cases(task, protocol_seed);
    let specs = plan(&Protocol::full(protocol_seed));
    for name in ["abs-block", "irl-combined"] {
        let spec = specs.iter().find(|spec| spec.name == name).ok_or("no such run")?;
        let sets: Vec<&DemonstrationSet> = match spec.method {
            Method::Abs => sub_sets.iter().collect(),
            _ => vec![combined_set],
        };
        // `worst-kind` records each iteration's stratified μs and trains as `closest` does.
        let config = experiment::ExperimentConfig {
            selection: Some(Selection::WorstKind),
            ..with_overrides(&spec.config)?
        };
        let resolved = config.resolve(task);
        let world = resolved.world;
        let started = std::time::Instant::now();
        let outcome = experiment::run(spec.method, task, &sets, &config, spec.seed, &mut |p| {
            eprint!(
                "\rseed {protocol_seed} {name}: iteration {}/{}  t = {:.3}   ",
                p.iteration, p.iterations, p.t
            );
        })?;
        eprintln!();
        let train_seconds = started.elapsed().as_secs_f64();
        let target = &outcome.expert;
        let learned: Vec<Vec<f64>> =
            outcome.iterations.iter().skip(1).map(|record| record.mu.clone()).collect();
        let ranked: Vec<usize> =
            experiment::closest_in_view_ranked(task, &resolved, Norm::L1, target, &learned, 3)
                .into_iter()
                .map(|i| i + 1)
                .collect();
        let compute = experiment::Compute::of(abs_core::learner::Learner::Native);
        let policy_of = |index: usize| {
            experiment::policy_of(
                spec.method,
                task,
                &resolved,
                spec.seed,
                outcome.networks[index].clone(),
                index,
                &compute,
            )
        };
        let closest = ranked.first().copied().unwrap_or(0);
        let mut rng = Rng::new(derive_seed(spec.seed, 0x7A11_57D7));
        let kinds = sequence_kinds(&world.scenario);
        let validation =
            evaluation::validation_cases(&kinds, spec.seed, VALIDATION_PER_KIND, &mut rng);
        let mut agents = serde_json::Map::new();
        for agent in ["demonstrator", "closest", "worst-kind", "ensemble-3"] {
            let mut figures = serde_json::Map::new();
            for (cases_name, cases) in
                [("validation", &validation), ("table", &table_cases), ("tail", &tail_cases)]
            {
                let flights = match agent {
                    "demonstrator" => evaluation::demonstrator_flights(task, world, cases)?,
                    "closest" | "worst-kind" => {
                        let index = if agent == "closest" { closest } else { outcome.selected };
                        let mut actor = Actor::new(policy_of(index));
                        fly(task, world, cases, &mut |reading| actor.act(reading))?
                    }
                    _ => {
                        let mut ensemble = Actor::new(Policy::ensemble(
                            ranked.iter().map(|i| policy_of(*i)).collect(),
                        )?);
                        fly(task, world, cases, &mut |reading| ensemble.act(reading))?
                    }
                };
                let tail = protocol::tail_row(task, "agent", None, None, &flights);
                figures.insert(
                    cases_name.into(),
                    flights_json(
                        &flights,
                        json!({
                            "distance_p90": tail.distance_error.p90,
                            "distance_worst": tail.distance_error.worst,
                            "radius_p90": tail.radius_error.p90,
                            "radius_worst": tail.radius_error.worst,
                            "lost_cases": tail.lost_cases,
                        }),
                    ),
                );
            }
            agents.insert(agent.into(), figures.into());
        }
        writeln!(
            out,
            "{}",
            json!({
                "confirm": true,
                "seed": protocol_seed,
                "run": name,
                "train_seconds": train_seconds,
                "closest": closest,
                "worst_kind": outcome.selected,
                "ensemble": ranked,
                "kernel": abs_core::learner::kernel::current().name(),
                "agents": agents,
                "convergence": outcome.convergence.to_json(),
                    "convergence_by_iteration": convergence_by_iteration(&outcome),
            })
        )?;
    }
    Ok(())
}
