//! The libtorch backend against the native learner (`cargo test -p abs-core --features tch`):
//! the same weights and batches give the same Q-values, losses and parameters within a stated
//! tolerance; learner states and policies pass between the backends; a short experiment on
//! each closes in on the demonstrator alike.

#![cfg(feature = "tch")]
#![allow(clippy::unwrap_used)]

use abs_core::Task;
use abs_core::demonstration::{self, DemonstrationSet, Format, ReadOptions};
use abs_core::experiment::{self, ExperimentConfig, Method};
use abs_core::learner::{Backend, Device, Dqn, DqnConfig, Learner, Mlp, OptimiserKind};
use abs_core::random::Rng;

const TCH_CPU: Learner = Learner::Tch(Device::Cpu);

/// Largest |a − b| / (1 + |b|) over two equally long slices.
fn gap(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| f64::from((x - y).abs()) / (1.0 + f64::from(y.abs())))
        .fold(0.0, f64::max)
}

struct Batch {
    states: Vec<f32>,
    actions: Vec<usize>,
    rewards: Vec<f32>,
    next_states: Vec<f32>,
    terminal: Vec<bool>,
}

fn batch(rng: &mut Rng, rows: usize, width: usize, actions: usize) -> Batch {
    let mut values =
        |n: usize| -> Vec<f32> { (0..n).map(|_| rng.uniform_in(-1.0, 1.0) as f32).collect() };
    let states = values(rows * width);
    let next_states = values(rows * width);
    let rewards = values(rows);
    Batch {
        states,
        next_states,
        rewards,
        actions: (0..rows).map(|_| rng.below(actions)).collect(),
        terminal: (0..rows).map(|_| rng.chance(0.1)).collect(),
    }
}

/// Both backends from the same initial weights through the same batches: every step's loss,
/// the Q-values of a probe batch and every parameter agree within 1e-4 (relative to 1 + |x|)
/// after each of 30 Adam steps, target-network copies included, for the paper's two network
/// shapes, plain and double DQN, Adam and RMSprop. The native kernels and libtorch's sum in
/// different orders, so their float32 results part in the last bits; 1e-4 is a thousand times
/// float32's resolution and a tenth of one step's change at the learning rate used.
#[test]
fn the_same_weights_and_batches_give_the_same_values_and_parameters() {
    for (sizes, double, optimiser) in [
        (vec![4, 100, 50, 8], false, OptimiserKind::Adam),
        (vec![6, 300, 300, 24], false, OptimiserKind::Adam),
        (vec![6, 300, 300, 24], true, OptimiserKind::Adam),
        (vec![4, 100, 50, 8], false, OptimiserKind::Rmsprop),
    ] {
        let config = DqnConfig {
            learning_rate: 1e-3,
            target_sync: 7,
            double,
            optimiser,
            ..DqnConfig::default()
        };
        let mut rng = Rng::new(11);
        let mut native = Dqn::new(config.clone(), &sizes, &mut rng);
        let mut torch = native.clone().on(TCH_CPU);
        assert_eq!(torch.learner_kind(), TCH_CPU);
        let (width, actions) = (sizes[0], sizes[sizes.len() - 1]);
        let probe = batch(&mut rng, 16, width, actions);
        let label = format!("{sizes:?} double {double} {optimiser:?}");
        assert!(
            gap(&torch.q_values(&probe.states, 16), &native.q_values(&probe.states, 16)) < 1e-5
        );
        let start = native.network();
        for step in 0..30 {
            let b = batch(&mut rng, config.batch_size, width, actions);
            let losses = [&mut native, &mut torch].map(|dqn| {
                dqn.update_on(&b.states, &b.actions, &b.rewards, &b.next_states, &b.terminal)
            });
            assert!(
                gap(&[losses[1]], &[losses[0]]) < 1e-4,
                "{label} step {step}: losses {losses:?}"
            );
            let q = gap(&torch.q_values(&probe.states, 16), &native.q_values(&probe.states, 16));
            assert!(q < 1e-4, "{label} step {step}: Q-values part by {q}");
            let p = gap(torch.network().parameters(), native.network().parameters());
            assert!(p < 1e-4, "{label} step {step}: parameters part by {p}");
        }
        // The steps did move the network: agreement is not two networks standing still.
        let moved = gap(native.network().parameters(), start.parameters());
        assert!(moved > 1e-3, "{label}: the parameters moved by only {moved}");
        assert_eq!(torch.updates(), 30);
    }
}

/// A learner state written on one backend resumes on the other with the same networks, moments
/// and memory, and a policy trained on tch is an ordinary native policy.
#[test]
fn learner_states_and_policies_pass_between_backends() {
    let config = DqnConfig { target_sync: 3, ..DqnConfig::default() };
    let sizes = [4, 100, 50, 8];
    let mut rng = Rng::new(5);
    let mut torch = Dqn::new(config.clone(), &sizes, &mut rng).on(TCH_CPU);
    for _ in 0..5 {
        let b = batch(&mut rng, config.batch_size, 4, 8);
        torch.update_on(&b.states, &b.actions, &b.rewards, &b.next_states, &b.terminal);
    }
    let bytes = torch.to_bytes();
    let native = Dqn::from_bytes(config.clone(), &bytes).unwrap();
    assert_eq!(native.learner_kind(), Learner::Native);
    assert_eq!(native.to_bytes(), bytes, "the state is the same bytes on either backend");
    let back = native.clone().on(TCH_CPU);
    assert_eq!(back.to_bytes(), bytes, "and survives the way back");
    let network: Mlp = torch.network();
    let probe = batch(&mut rng, 8, 4, 8);
    let mut native = native;
    assert!(gap(&native.q_values(&probe.states, 8), &torch.q_values(&probe.states, 8)) < 1e-5);
    assert_eq!(native.network(), network);
    // The other way round: a policy file trained natively loads onto tch and gives its values.
    let policy = abs_core::policy::Policy {
        task: Task::FixedAltitude,
        network: native.network(),
        members: Vec::new(),
        normalisation: abs_core::environment::Normalisation::for_task(
            Task::FixedAltitude,
            &abs_core::sim::WorldConfig::default(),
        ),
        provenance: serde_json::json!({"backend": "native"}),
    };
    let file = policy.to_safetensors().unwrap();
    let loaded = abs_core::policy::Policy::from_safetensors(&file).unwrap();
    let mut on_tch = Dqn::from_network(config, loaded.network).on(TCH_CPU);
    assert!(gap(&on_tch.q_values(&probe.states, 8), &native.q_values(&probe.states, 8)) < 1e-5);
}

fn bundled(task: Task) -> DemonstrationSet {
    let path = format!("{}/../data/{task}.json", env!("CARGO_MANIFEST_DIR"));
    demonstration::read(Format::Json, &std::fs::read(path).unwrap(), &ReadOptions::default())
        .unwrap()
}

/// The same short experiment on each backend: π⁽⁰⁾ (random, no learner arithmetic) is the
/// same, each closes in to below half of its t, and the final t agree within a quarter of it —
/// the tolerance the two native kernels are held to. Records and the policy name the backend.
#[test]
fn a_short_experiment_on_each_backend_reaches_comparable_t() {
    let set = bundled(Task::Climb);
    let mut finals = Vec::new();
    for backend in [Backend::Native, Backend::Tch] {
        let config = ExperimentConfig {
            irl_iterations: Some(4),
            dqn_episodes: Some(15),
            monte_carlo_episodes: Some(4),
            backend: Some(backend),
            device: (backend == Backend::Tch).then_some(Device::Cpu),
            ..ExperimentConfig::default()
        };
        let outcome =
            experiment::run(Method::Irl, Task::Climb, &[&set], &config, 3, &mut |_| {}).unwrap();
        let t: Vec<f64> = outcome.iterations.iter().map(|record| record.t).collect();
        assert!(t[4] < 0.5 * t[0], "{backend} learns: {t:?}");
        assert!(outcome.iterations.iter().all(|r| r.compute.backend == backend.name()));
        assert_eq!(outcome.policy.provenance["backend"], backend.name());
        if backend == Backend::Tch {
            assert!(outcome.iterations.iter().all(|r| r.compute.kernel == "cpu"));
        }
        finals.push((t[0], t[4]));
    }
    let [(start_a, end_a), (start_b, end_b)] = finals[..] else { unreachable!() };
    assert_eq!(start_a.to_bits(), start_b.to_bits(), "π⁽⁰⁾ is the same on both");
    assert!((end_a - end_b).abs() <= 0.25 * start_a, "final t {end_a} and {end_b}");
}

/// CUDA requests resolve, and where no GPU is present say so instead of falling back to the CPU;
/// behavioural cloning refuses a tch config.
#[test]
fn cuda_requests_are_checked_where_they_are_made() {
    let count = abs_core::learner::backend::cuda_devices();
    let missing = Learner::resolve(Backend::Tch, Some(Device::Cuda(Some(count)))).unwrap_err();
    assert!(missing.contains("not available"), "{missing}");
    if count == 0 {
        let config = ExperimentConfig {
            backend: Some(Backend::Tch),
            device: Some(Device::Cuda(None)),
            irl_iterations: Some(1),
            ..ExperimentConfig::default()
        };
        let set = bundled(Task::Climb);
        let error = experiment::run(Method::Irl, Task::Climb, &[&set], &config, 1, &mut |_| {})
            .unwrap_err()
            .to_string();
        assert!(error.contains("backend: cuda:0 is not available here"), "{error}");
    } else {
        // A GPU is here: the same short comparison of values on it.
        let config = DqnConfig::default();
        let mut rng = Rng::new(2);
        let mut native = Dqn::new(config, &[6, 300, 300, 24], &mut rng);
        let mut cuda = native.clone().on(Learner::Tch(Device::Cuda(Some(0))));
        let probe = batch(&mut rng, 16, 6, 24);
        assert!(gap(&cuda.q_values(&probe.states, 16), &native.q_values(&probe.states, 16)) < 1e-4);
    }
    let config = ExperimentConfig { backend: Some(Backend::Tch), ..ExperimentConfig::default() };
    let set = bundled(Task::Climb);
    let error = experiment::run(Method::Bc, Task::Climb, &[&set], &config, 1, &mut |_| {})
        .unwrap_err()
        .to_string();
    assert!(error.contains("behavioural cloning runs on the native backend"), "{error}");
}
