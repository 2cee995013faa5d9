//! How the deployed policy would be chosen, and how each candidate flies, for one run of the
//! `abs reproduce` protocol — on training-half flights only, never on the test cases.
//!
//! ```text
//! cargo run --release -p abs-core --example selection -- SEED RUN [ITERATIONS]
//! ```
//!
//! `SEED` is the protocol's seed (`abs reproduce --seed`), `RUN` one of `abs`, `abs-block` and
//! `irl-<task>`, with the seed reproduce derives for it. The run is trained as reproduce trains
//! it (100 DQN episodes per iteration, 10 rollouts per μ); then every iteration's policy gets
//! 50 further Monte-Carlo rollouts and flies 16 validation cases drawn from the training half of
//! the seed space beside the demonstrator. It prints, per iteration, the L1 and L2 distances of
//! both μ estimates to μ_E with their lost mass, and the validation errors as ratios to the
//! demonstrator's; then which iteration each selection rule deploys.

use std::error::Error;
use std::io::Write;

use abs_core::cancel::Cancel;
use abs_core::demonstration::{self, DemonstrationSet, Format, ReadOptions};
use abs_core::environment::LearningEnv;
use abs_core::evaluation::{self, ErrorSteps, TestCase, training_seed};
use abs_core::experiment::{self, Method};
use abs_core::features::FeatureMap;
use abs_core::irl::Norm;
use abs_core::learner::dqn::argmax;
use abs_core::learner::mlp::Workspace;
use abs_core::metrics::MeanStd;
use abs_core::policy::Actor;
use abs_core::protocol::{Protocol, plan};
use abs_core::random::derive_seed;
use abs_core::task::Task;
use abs_core::training::{EpisodeSeeds, policy_feature_expectation};

const VALIDATION_CASES: u64 = 16;
const EXTRA_ROLLOUTS: usize = 50;

/// One error over another (NaN where either has no counted step).
fn ratio(of: Option<MeanStd>, to: Option<MeanStd>) -> f64 {
    match (of, to) {
        (Some(of), Some(to)) => of.mean / to.mean,
        _ => f64::NAN,
    }
}

fn main() -> Result<(), Box<dyn Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: selection SEED RUN [ITERATIONS] (RUN: abs, abs-block, irl-<task>)";
    let (Some(seed), Some(run)) = (args.first(), args.get(1)) else {
        return Err(usage.into());
    };
    let protocol_seed: u64 = seed.parse().map_err(|_| format!("SEED: {seed:?} {usage}"))?;
    // The run as reproduce's plan has it: its method, task, fusion, settings and seed.
    let mut protocol = Protocol::full(protocol_seed);
    if let Some(value) = args.get(2) {
        let iterations: usize = value.parse().map_err(|_| format!("ITERATIONS: {value:?}"))?;
        protocol.primitive_iterations = iterations;
        protocol.combined_iterations = iterations;
    }
    let spec = plan(&protocol)
        .into_iter()
        .find(|spec| spec.name == *run && spec.method != Method::Bc)
        .ok_or_else(|| format!("RUN: no run {run:?} in the protocol; {usage}"))?;
    let (method, task, seed, config) = (spec.method, spec.task, spec.seed, spec.config);
    let iterations = config.irl_iterations.unwrap_or(0);
    let load = |task: Task| -> Result<DemonstrationSet, Box<dyn Error>> {
        let path = format!("{}/../data/{}.json", env!("CARGO_MANIFEST_DIR"), task.name());
        let bytes = std::fs::read(&path).map_err(|e| format!("{path}: {e}"))?;
        Ok(demonstration::read(Format::Json, &bytes, &ReadOptions::default())?)
    };
    let sets = spec.sets.iter().map(|task| load(*task)).collect::<Result<Vec<_>, _>>()?;
    let sets: Vec<&DemonstrationSet> = sets.iter().collect();
    let outcome = experiment::run(method, task, &sets, &config, seed, &mut |progress| {
        eprint!("\riteration {}/{}  t = {:.3}", progress.iteration, iterations, progress.t);
    })?;
    eprintln!();

    let resolved = &outcome.config;
    let discount = resolved.dqn.discount;
    let world = resolved.world;
    let map = FeatureMap::new(resolved.features, world.camera.height);
    let lost: Vec<usize> = map.lost_entries(task).collect();
    let lost_mass = |mu: &[f64]| lost.iter().map(|entry| mu[*entry]).sum::<f64>();
    let expert = &outcome.expert;
    let cases: Vec<TestCase> = (0..VALIDATION_CASES)
        .map(|index| TestCase {
            seed: training_seed(derive_seed(seed ^ 0x7A11_DA7E, index)),
            sequence: None,
        })
        .collect();
    let demonstrator = evaluation::demonstrator_flights(task, world, &cases)?;
    let demonstrator = evaluation::summarise(&demonstrator, ErrorSteps::InView);
    let mut env = LearningEnv::new(task, world, map, discount);
    let extra_seeds = EpisodeSeeds::new(seed ^ 0x5E1E_C700);

    let mut out = std::io::stdout().lock();
    writeln!(out, "{run}, protocol seed {protocol_seed}: deployed iteration {}", outcome.selected)?;
    writeln!(
        out,
        "iteration  t  | 10 rollouts: L1 L2 lost | {EXTRA_ROLLOUTS} more: L1 L2 lost | \
         validation: distance radius in-view"
    )?;
    let mut extra = Vec::new();
    let mut flown = Vec::new();
    for (index, record) in outcome.iterations.iter().enumerate().skip(1) {
        let network = &outcome.networks[index];
        let mut workspace = Workspace::new(network, 1);
        let mu = policy_feature_expectation(
            &mut env,
            &mut |state| argmax(network.forward(state, 1, &mut workspace)),
            EXTRA_ROLLOUTS,
            discount,
            &|rollout| extra_seeds.rollout(index, rollout),
            &Cancel::never(),
        )?
        .mean;
        let compute = experiment::Compute::of(abs_core::learner::Learner::Native);
        let mut actor = Actor::new(experiment::policy_of(
            method,
            task,
            resolved,
            seed,
            network.clone(),
            index,
            &compute,
        ));
        let flights = cases
            .iter()
            .map(|case| evaluation::run_case(task, world, case, &mut |r| actor.act(r)))
            .collect::<Result<Vec<_>, _>>()?;
        let summary = evaluation::summarise(&flights, ErrorSteps::InView);
        let ratios = (
            ratio(summary.distance_error, demonstrator.distance_error),
            ratio(summary.radius_error, demonstrator.radius_error),
            100.0 * summary.in_view_rate,
        );
        writeln!(
            out,
            "{index:3} {:7.3} | {:7.2} {:6.2} {:6.2} | {:7.2} {:6.2} {:6.2} | {:5.2}× {:6.2}× {:6.1}%",
            record.t,
            Norm::L1.distance(expert, &record.mu),
            Norm::L2.distance(expert, &record.mu),
            lost_mass(&record.mu),
            Norm::L1.distance(expert, &mu),
            Norm::L2.distance(expert, &mu),
            lost_mass(&mu),
            ratios.0,
            ratios.1,
            ratios.2,
        )?;
        extra.push(mu);
        flown.push(ratios);
    }
    let recorded: Vec<Vec<f64>> =
        outcome.iterations.iter().skip(1).map(|record| record.mu.clone()).collect();
    let rollouts = resolved.monte_carlo_episodes as f64;
    let pooled: Vec<Vec<f64>> = recorded
        .iter()
        .zip(&extra)
        .map(|(few, more)| {
            let total = rollouts + EXTRA_ROLLOUTS as f64;
            few.iter()
                .zip(more)
                .map(|(a, b)| (a * rollouts + b * EXTRA_ROLLOUTS as f64) / total)
                .collect()
        })
        .collect();
    let closest = |candidates: &[Vec<f64>]| {
        experiment::closest_in_view(task, resolved, Norm::L1, expert, candidates)
    };
    let mut rules: Vec<(String, Option<usize>)> =
        vec![("closest".into(), closest(&recorded)), ("closest-60".into(), closest(&pooled))];
    for k in [3usize, 5, 10] {
        // The k closest in-view candidates by the loop's estimates, ranked again on pooled ones.
        let mut shortlist = Vec::new();
        let mut left: Vec<usize> = (0..recorded.len()).collect();
        while shortlist.len() < k && !left.is_empty() {
            let subset: Vec<Vec<f64>> = left.iter().map(|i| recorded[*i].clone()).collect();
            let Some(pick) = closest(&subset) else { break };
            shortlist.push(left.remove(pick));
        }
        let subset: Vec<Vec<f64>> = shortlist.iter().map(|i| pooled[*i].clone()).collect();
        rules.push((format!("refine-{k}"), closest(&subset).map(|pick| shortlist[pick])));
    }
    let lambda = abs_core::irl::mixture(expert, &recorded);
    let largest = lambda.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map(|(i, _)| i);
    rules.push(("mixture".into(), largest));
    let best = flown.iter().enumerate().min_by(|a, b| a.1.0.total_cmp(&b.1.0)).map(|(i, _)| i);
    rules.push(("best-on-validation".into(), best));
    for (name, chosen) in rules {
        let Some(chosen) = chosen else { continue };
        let (distance, radius, in_view) = flown[chosen];
        writeln!(
            out,
            "rule {name:18} iteration {:3}  distance {distance:5.2}×  radius {radius:6.2}×  \
             in view {in_view:5.1}%",
            chosen + 1
        )?;
    }
    Ok(())
}
