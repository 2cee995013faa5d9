//! The learning pieces on problems whose answers are known: a chain MDP for the DQN, the
//! apprenticeship loop against a demonstrator whose reward it never sees, and behavioural
//! cloning on its own training data.

#![allow(clippy::unwrap_used)]

use abs_core::Task;
use abs_core::cancel::{Cancel, Cancelled};
use abs_core::demonstration::{self, DemonstrationSet, Format, ReadOptions};
use abs_core::experiment::{self, Compute, ExperimentConfig, Method};
use abs_core::irl::ProjectionStep;
use abs_core::learner::{Dqn, DqnConfig, Experience, Learner, RewardFeatures};
use abs_core::random::Rng;

/// A corridor of `LENGTH` cells: the right end pays 1, the left end 0.8, both end the episode.
/// With a discount of 0.8 the best way out depends on the cell (left from the first two, right
/// from the rest), so no constant policy passes.
const LENGTH: usize = 7;

fn one_hot(position: usize) -> Vec<f32> {
    let mut state = vec![0.0; LENGTH];
    state[position] = 1.0;
    state
}

/// With `clip_targets`, a target outside the value range is clamped to it: trained on a batch
/// whose rewards are 10, the action's value settles at the range's top, 1, where without the
/// clamp it climbs towards 10.
#[test]
fn clipped_targets_hold_a_value_within_its_range() {
    let config =
        DqnConfig { batch_size: 4, learning_rate: 1e-2, target_sync: 10, ..DqnConfig::default() };
    let states: Vec<f32> = (0..4).flat_map(|_| one_hot(2)).collect();
    let value_after = |clip: bool| {
        let mut dqn = Dqn::new(
            DqnConfig { clip_targets: clip, ..config.clone() },
            &[LENGTH, 16, 2],
            &mut Rng::new(3),
        );
        dqn.set_value_range(Some((-1.0, 1.0)));
        for _ in 0..400 {
            dqn.update_on(&states, &[0; 4], &[10.0; 4], &states, &[true; 4]);
        }
        dqn.q_values(&one_hot(2), 1)
    };
    let (clipped, plain) = (value_after(true), value_after(false));
    assert!((clipped[0] - 1.0).abs() < 0.1, "clamped: {clipped:?}");
    assert!(plain[0] > 5.0, "unclamped: {plain:?}");
}

#[test]
fn dqn_finds_the_optimal_policy_of_a_chain() {
    let config = DqnConfig {
        learning_rate: 1e-3,
        warm_up: 64,
        target_sync: 100,
        discount: 0.8,
        epsilon_decay: 0.99,
        replay_capacity: 5_000,
        ..DqnConfig::default()
    };
    let mut rng = Rng::new(5);
    let mut dqn = Dqn::new(config, &[LENGTH, 32, 2], &mut rng);
    let mut epsilon = 1.0f64;
    for _ in 0..400 {
        let mut position = 1 + rng.below(LENGTH - 2);
        for _ in 0..30 {
            let state = one_hot(position);
            let action = dqn.act(&state, epsilon, &mut rng);
            position = if action == 0 { position - 1 } else { position + 1 };
            let (reward, terminal) = match position {
                0 => (0.8, true),
                p if p == LENGTH - 1 => (1.0, true),
                _ => (0.0, false),
            };
            let experience = Experience {
                state: &state,
                action,
                reward,
                features: RewardFeatures::UNKNOWN,
                next_state: &one_hot(position),
                terminal,
            };
            dqn.observe(&experience, &mut rng);
            if terminal {
                break;
            }
        }
        epsilon = (epsilon * 0.99).max(0.05);
    }
    // Q(p, left) = 0.8 · 0.8^(p−1), Q(p, right) = 0.8^(LENGTH−2−p): left from cells 1 and 2
    // (0.8 vs 0.41, 0.64 vs 0.51), right from 3, 4 and 5 (0.51 vs 0.64, 0.41 vs 0.8, 0.33 vs 1).
    let best: Vec<usize> = (1..LENGTH - 1)
        .map(|p| {
            let left = 0.8 * 0.8f64.powi(p as i32 - 1);
            let right = 0.8f64.powi((LENGTH - 2 - p) as i32);
            usize::from(right > left)
        })
        .collect();
    assert_eq!(best, [0, 0, 1, 1, 1], "the corridor's optimal policy is not constant");
    let greedy: Vec<usize> = (1..LENGTH - 1).map(|p| dqn.greedy(&one_hot(p))).collect();
    assert_eq!(greedy, best, "greedy action per inner cell");
}

fn bundled(task: Task) -> DemonstrationSet {
    let path = format!("{}/../data/{task}.json", env!("CARGO_MANIFEST_DIR"));
    demonstration::read(Format::Json, &std::fs::read(path).unwrap(), &ReadOptions::default())
        .unwrap()
}

#[test]
fn the_loop_closes_in_on_a_demonstrator_whose_reward_it_never_sees() {
    // The demonstrator flies by rules the learner never sees; the loop only gets its μ_E.
    let set = bundled(Task::Climb);
    let config = ExperimentConfig {
        irl_iterations: Some(5),
        dqn_episodes: Some(20),
        monte_carlo_episodes: Some(4),
        ..ExperimentConfig::default()
    };
    let outcome =
        experiment::run(Method::Irl, Task::Climb, &[&set], &config, 3, &mut |_| {}).unwrap();
    let t: Vec<f64> = outcome.iterations.iter().map(|record| record.t).collect();
    assert_eq!(t.len(), 6, "π⁽⁰⁾ and five iterations: {t:?}");
    for pair in t.windows(2) {
        assert!(pair[1] <= pair[0] + 1e-9, "t never increases under projection: {t:?}");
    }
    assert!(t[5] < 0.5 * t[0], "t falls well below the random policy's: {t:?}");
    assert!(outcome.selected >= 1, "a learned policy is deployed, not π⁽⁰⁾");
    for record in &outcome.iterations[1..] {
        assert_eq!(record.dqn.returns.len(), 20);
        assert!((abs_core::irl::norm(&record.w) - 1.0).abs() < 1e-9);
    }
}

/// Each kernel repeats itself bit for bit, and all learn: the kernels sum in different orders,
/// so their learners part after the first update, but π⁽⁰⁾ (random, no arithmetic of theirs)
/// is the same, and each loop closes in to within half the random policy's t. Their final t
/// agree, two by two, within a quarter of the random policy's.
#[test]
fn each_kernel_repeats_itself_bit_for_bit_and_both_learn() {
    use abs_core::learner::{Kernel, kernel};
    let set = bundled(Task::Climb);
    let config = ExperimentConfig {
        irl_iterations: Some(4),
        dqn_episodes: Some(15),
        monte_carlo_episodes: Some(4),
        ..ExperimentConfig::default()
    };
    let run = |kernel: Kernel| {
        kernel::with(kernel, || {
            experiment::run(Method::Irl, Task::Climb, &[&set], &config, 3, &mut |_| {}).unwrap()
        })
    };
    let without_seconds = |outcome: &experiment::Outcome| -> Vec<experiment::IterationRecord> {
        let mut records = outcome.iterations.clone();
        records.iter_mut().for_each(|record| record.seconds = 0.0);
        records
    };
    let mut finals = Vec::new();
    for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
        let (first, second) = (run(kernel), run(kernel));
        assert_eq!(without_seconds(&first), without_seconds(&second), "{kernel}: records");
        let bits = |outcome: &experiment::Outcome| -> Vec<u32> {
            outcome.policy.network.parameters().iter().map(|p| p.to_bits()).collect()
        };
        assert!(bits(&first) == bits(&second), "{kernel}: the policy's parameters differ");
        let file = |outcome: &experiment::Outcome| outcome.policy.to_safetensors().unwrap();
        assert!(file(&first) == file(&second), "{kernel}: the policy files' bytes differ");
        assert!(first.iterations.iter().all(|r| r.compute.kernel == kernel.name()));
        assert_eq!(first.policy.provenance["kernel"], kernel.name());
        let t: Vec<f64> = first.iterations.iter().map(|record| record.t).collect();
        assert!(t[4] < 0.5 * t[0], "{kernel} learns: {t:?}");
        finals.push((kernel, t[0], t[4]));
    }
    for (index, (a, start_a, end_a)) in finals.iter().enumerate() {
        for (b, start_b, end_b) in &finals[index + 1..] {
            assert_eq!(start_a.to_bits(), start_b.to_bits(), "π⁽⁰⁾ is the same on {a} and {b}");
            assert!(
                (end_a - end_b).abs() <= 0.25 * start_a,
                "final t {end_a} ({a}) and {end_b} ({b})"
            );
        }
    }
}

#[test]
fn behavioural_cloning_fits_its_own_training_demonstrations() {
    // Labels that are a function of the state (a dead-band rule on the radius) can be fitted
    // exactly; the demonstrator's own labels depend on frames BC never sees (reaction delay,
    // image motion, held keys), so there it must only beat always pressing its favourite key.
    let mut set = bundled(Task::Climb);
    let demonstrator = set.clone();
    for episode in &mut set.episodes {
        for (state, action) in episode.states.iter().zip(episode.actions.iter_mut()) {
            let relative = (state[1] - state[0]) / state[0];
            *action = if relative > 0.05 {
                0
            } else if relative < -0.05 {
                1
            } else {
                2
            };
        }
    }
    let config = ExperimentConfig { bc_epochs: Some(60), ..ExperimentConfig::default() };
    let outcome =
        experiment::run(Method::Bc, Task::Climb, &[&set], &config, 1, &mut |_| {}).unwrap();
    let accuracy = experiment::accuracy(&outcome.policy, &set);
    assert!(accuracy >= 0.97, "accuracy {accuracy} on state-determined labels");

    let outcome =
        experiment::run(Method::Bc, Task::Climb, &[&demonstrator], &config, 1, &mut |_| {})
            .unwrap();
    let accuracy = experiment::accuracy(&outcome.policy, &demonstrator);
    let mut counts = [0usize; 3];
    demonstrator.episodes.iter().flat_map(|e| &e.actions).for_each(|a| counts[*a as usize] += 1);
    let majority = *counts.iter().max().unwrap() as f64 / counts.iter().sum::<usize>() as f64;
    assert!(accuracy > majority + 0.05, "accuracy {accuracy}, majority class {majority}");
}

/// `demonstration_episodes`: μ_E is that of the episodes the budget keeps, per task where it
/// is given per task, the same for the same seed; a budget over a set's size, or out of
/// range, is refused naming it; a config without one reads and writes as before.
#[test]
fn a_demonstration_budget_aims_at_the_episodes_it_keeps() {
    let sets = [bundled(Task::FixedAltitude), bundled(Task::Climb), bundled(Task::Descend)];
    let references: Vec<&DemonstrationSet> = sets.iter().collect();
    let given = |budget: serde_json::Value| -> experiment::ResolvedConfig {
        serde_json::from_value::<ExperimentConfig>(
            serde_json::json!({"demonstration_episodes": budget}),
        )
        .unwrap()
        .resolve(Task::Combined)
    };
    let plain = ExperimentConfig::default().resolve(Task::Combined);
    let aim = |sets: &[&DemonstrationSet], config: &experiment::ResolvedConfig, seed: u64| {
        experiment::prepare(Method::Abs, Task::Combined, sets, config, seed)
    };
    let whole = aim(&references, &plain, 5).unwrap();
    let five = given(serde_json::json!(5));
    let chosen = experiment::chosen_episodes(&references, &five, 5).unwrap();
    assert!(chosen.iter().all(|c| c.as_ref().is_some_and(|c| c.len() == 5)), "{chosen:?}");
    let kept: Vec<DemonstrationSet> =
        sets.iter().zip(&chosen).map(|(set, c)| set.with_episodes(c.as_ref().unwrap())).collect();
    let kept_references: Vec<&DemonstrationSet> = kept.iter().collect();
    let expected = aim(&kept_references, &plain, 5).unwrap();
    let budgeted = aim(&references, &five, 5).unwrap();
    assert_eq!(budgeted, expected);
    assert_ne!(budgeted, whole);
    assert_eq!(aim(&references, &five, 5).unwrap(), budgeted);
    assert_ne!(aim(&references, &five, 6).unwrap(), budgeted);
    // Per task: only the climb set is cut.
    let climb_only = given(serde_json::json!({"climb": 3}));
    let chosen = experiment::chosen_episodes(&references, &climb_only, 5).unwrap();
    assert_eq!(
        (chosen[0].as_ref(), chosen[1].as_ref().map(Vec::len), chosen[2].as_ref()),
        (None, Some(3), None)
    );
    // Over a set's size: refused, naming the set.
    let over = given(serde_json::json!(sets[1].episodes.len() + 1));
    let error = aim(&references, &over, 5).unwrap_err();
    assert_eq!(
        error.to_string(),
        format!(
            "demonstration_episodes asks for {} episodes of set 1 (climb, \"{}\"), which has {}",
            sets[1].episodes.len() + 1,
            sets[1].name,
            sets[1].episodes.len()
        )
    );
    // Out of range, or not a budget.
    let error = aim(&references, &given(serde_json::json!({"climb": 0})), 5).unwrap_err();
    assert_eq!(
        error.to_string(),
        "config.demonstration_episodes.climb: must be 1 to 1000000, got 0"
    );
    for bad in [
        serde_json::json!("five"),
        serde_json::json!(-1),
        serde_json::json!({"hover": 2}),
        serde_json::json!(2.5),
    ] {
        let error = serde_json::from_value::<ExperimentConfig>(
            serde_json::json!({"demonstration_episodes": bad}),
        )
        .unwrap_err();
        assert!(
            error.to_string().contains("demonstration_episodes must be a whole number"),
            "{bad}: {error}"
        );
    }
    // A config without a budget is written as before, and one stored before it existed reads.
    let text = serde_json::to_string(&plain).unwrap();
    assert!(!text.contains("demonstration_episodes"));
    assert_eq!(serde_json::from_str::<experiment::ResolvedConfig>(&text).unwrap(), plain);
    assert_ne!(
        experiment::target_key(Method::Abs, Task::Combined, &five, 1),
        experiment::target_key(Method::Abs, Task::Combined, &five, 2)
    );
    assert_eq!(
        experiment::target_key(Method::Abs, Task::Combined, &plain, 1),
        experiment::target_key(Method::Abs, Task::Combined, &plain, 2)
    );
}

#[test]
fn experiments_refuse_demonstrations_that_do_not_fit() {
    let climb = bundled(Task::Climb);
    let combined = bundled(Task::Combined);
    let config = ExperimentConfig::default();
    let error =
        experiment::run(Method::Abs, Task::Climb, &[&climb], &config, 1, &mut |_| {}).unwrap_err();
    assert_eq!(
        error.to_string(),
        "abs learns the combined task from sub-task demonstrations; use irl for climb"
    );
    let error = experiment::run(Method::Irl, Task::Combined, &[&climb], &config, 1, &mut |_| {})
        .unwrap_err();
    assert_eq!(
        error.to_string(),
        "irl on combined needs combined demonstrations, but a climb set was given"
    );
    let error = experiment::run(Method::Abs, Task::Combined, &[&climb], &config, 1, &mut |_| {})
        .unwrap_err();
    assert_eq!(
        error.to_string(),
        "no sub-task demonstration owns the distance block: ABS needs fixed-altitude and climb or descend demonstrations"
    );
    let error = experiment::run(Method::Abs, Task::Combined, &[&combined], &config, 1, &mut |_| {})
        .unwrap_err();
    assert_eq!(
        error.to_string(),
        "ABS fuses sub-task demonstrations (fixed-altitude, climb, descend), not combined"
    );
    let error =
        experiment::run(Method::Irl, Task::Climb, &[], &config, 1, &mut |_| {}).unwrap_err();
    assert_eq!(error.to_string(), "the experiment needs demonstrations");
    let bad = ExperimentConfig { hidden: Some(vec![0]), ..ExperimentConfig::default() };
    let error =
        experiment::run(Method::Irl, Task::Climb, &[&climb], &bad, 1, &mut |_| {}).unwrap_err();
    assert_eq!(error.to_string(), "config.hidden[0]: must be 1 to 2048, got 0");
}

#[test]
fn resolved_configs_take_the_papers_defaults_per_task() {
    let primitive = ExperimentConfig::default().resolve(Task::Climb);
    assert_eq!((primitive.irl_iterations, primitive.hidden.clone()), (16, vec![100, 50]));
    let combined = ExperimentConfig::default().resolve(Task::Combined);
    assert_eq!((combined.irl_iterations, combined.hidden.clone()), (50, vec![300, 300]));
    assert_eq!(combined.dqn_episodes, 100);
    assert_eq!(combined.dqn.replay_capacity, 100_000);
    assert_eq!(combined.dqn.batch_size, 32);
    assert!((combined.dqn.discount - 0.99).abs() < 1e-12);
    assert!((combined.dqn.learning_rate - 0.00025).abs() < 1e-12);
    assert!((combined.dqn.epsilon_decay - 0.995).abs() < 1e-12);
    assert!((combined.dqn.epsilon_floor - 0.05).abs() < 1e-12);
    let parsed: ExperimentConfig =
        serde_json::from_str(r#"{"irl_iterations": 3, "fusion": "block"}"#).unwrap();
    assert_eq!(parsed.resolve(Task::Combined).irl_iterations, 3);
    assert!(serde_json::from_str::<ExperimentConfig>(r#"{"iterations": 3}"#).is_err());
}

/// The deployed policy is the closest in L1 among those that stay in view (`closest`), or in
/// L2 with `euclidean`; π⁽⁰⁾ is never deployed. μ_E spreads over four of the distance bins; one
/// policy misplaces mass in one lump, one scatters it over bins μ_E never visits (nearer in L2),
/// and one is nearest of all but loses the UGVs.
#[test]
fn selection_takes_the_closest_policy_in_view_in_l1_or_as_asked_in_l2() {
    use abs_core::experiment::{Apprenticeship, IterationRecord};
    use abs_core::features::FeatureMap;
    use abs_core::irl::Selection;
    let task = Task::Combined;
    let config = ExperimentConfig::default().resolve(task);
    let map = FeatureMap::new(config.features, config.world.camera.height);
    let lost: Vec<usize> = map.lost_entries(task).collect();
    let mu = |bins: &[f64], lost_mass: f64| {
        let mut mu = vec![0.0; map.dimension()];
        mu[..bins.len()].copy_from_slice(bins);
        for entry in &lost {
            mu[*entry] = lost_mass;
        }
        mu
    };
    let expert = mu(&[4.0, 4.0, 1.0, 1.0, 1.0, 1.0], 0.0);
    let records: Vec<IterationRecord> = [
        mu(&[0.0; 10], 0.0), // π⁽⁰⁾, never deployed
        mu(&[4.0, 4.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0], 0.0), // scattered
        mu(&[1.0, 7.0, 1.0, 1.0, 1.0, 1.0], 0.0), // one lump
        mu(&[4.0, 4.0, 1.0, 1.0, 1.0, 1.0], 5.0), // loses
    ]
    .into_iter()
    .enumerate()
    .map(|(index, mu)| IterationRecord {
        index,
        t: 0.0,
        w: Vec::new(),
        mu_std: vec![0.0; mu.len()],
        mu,
        mu_by_kind: Vec::new(),
        dqn: Default::default(),
        seconds: 0.0,
        rollouts: 10,
        compute: Default::default(),
    })
    .collect();
    let state_of = |selection: Selection| {
        let config = experiment::ResolvedConfig { selection, ..config.clone() };
        Apprenticeship::resume(Method::Abs, task, config, 1, expert.clone(), records.clone())
    };
    let selected = |selection: Selection| state_of(selection).select();
    assert_eq!(selected(Selection::Closest), (2, None));
    assert!(state_of(Selection::Closest).members().is_empty());
    // The ensemble: the closest in view first, then the next closest in view, and (fewer than
    // three being in view) the policy that loses the UGVs last.
    assert_eq!(selected(Selection::Ensemble), (2, None));
    assert_eq!(state_of(Selection::Ensemble).members(), [2, 1, 3]);
    assert_eq!(selected(Selection::Euclidean), (1, None));
    // Records without μ by kind of sequence (as stored before `worst-kind`): the closest.
    assert_eq!(selected(Selection::WorstKind), (2, None));
    let (largest, mixture) = selected(Selection::Mixture);
    let mixture = mixture.unwrap();
    assert_eq!((mixture.len(), mixture[0]), (4, 0.0), "π⁽⁰⁾ has no weight: {mixture:?}");
    assert!(largest >= 1 && (mixture.iter().sum::<f64>() - 1.0).abs() < 1e-9);
    let parsed: ExperimentConfig = serde_json::from_str(r#"{"selection": "euclidean"}"#).unwrap();
    assert_eq!(parsed.resolve(task).selection, Selection::Euclidean);
}

/// `worst-kind` (an option): every iteration's policy also flies
/// rollouts stratified over the kinds of combined sequence, and the deployed one is the policy
/// whose worst kind is closest to μ_E among those in view. The stratified rollouts change nothing
/// the loop computes: the run trains exactly as under `closest` (the same t, w, μ and training
/// curves); only the pick may differ. A primitive task has no kinds and flies none.
#[test]
fn worst_kind_picks_by_the_stratified_rollouts_and_trains_exactly_as_closest_does() {
    use abs_core::features::FeatureMap;
    use abs_core::irl::Selection;
    let task = Task::Combined;
    let sets = [bundled(Task::FixedAltitude), bundled(Task::Climb), bundled(Task::Descend)];
    let refs: Vec<&DemonstrationSet> = sets.iter().collect();
    let config = |selection: Option<Selection>| ExperimentConfig {
        irl_iterations: Some(3),
        dqn_episodes: Some(3),
        monte_carlo_episodes: Some(2),
        hidden: Some(vec![16]),
        selection,
        ..ExperimentConfig::default()
    };
    let run = |selection| {
        experiment::run(Method::Abs, task, &refs, &config(selection), 5, &mut |_| {}).unwrap()
    };
    let worst_kind = run(Some(Selection::WorstKind));
    let closest = run(Some(Selection::Closest));
    let kinds = abs_core::sim::sequence_kinds(&Default::default()).len();
    assert_eq!(kinds, 4);
    for (stratified, plain) in worst_kind.iterations.iter().zip(&closest.iterations) {
        assert_eq!((stratified.t, &stratified.w, &stratified.mu), (plain.t, &plain.w, &plain.mu));
        assert_eq!(stratified.dqn, plain.dqn);
        assert!(plain.mu_by_kind.is_empty());
        if stratified.index == 0 {
            assert!(stratified.mu_by_kind.is_empty(), "π⁽⁰⁾ is never deployed");
            continue;
        }
        assert_eq!(stratified.mu_by_kind.len(), kinds);
        let mass = abs_core::irl::horizon_mass(0.99, task.horizon());
        for mu in &stratified.mu_by_kind {
            // Each kind's μ is a mean of whole rollouts: every block it owns holds the
            // horizon's mass.
            let resolved = config(Some(Selection::WorstKind)).resolve(task);
            let map = FeatureMap::new(resolved.features, resolved.world.camera.height);
            for block in abs_core::features::Block::owned_by(task) {
                let total: f64 = mu[map.block_range(*block)].iter().sum();
                assert!((total - mass).abs() < 1e-6 * mass, "{block:?}: {total} of {mass}");
            }
        }
    }
    // The pick is the rule's over the records.
    let resolved = config(Some(Selection::WorstKind)).resolve(task);
    let map = FeatureMap::new(resolved.features, resolved.world.camera.height);
    let lost: Vec<usize> = map.lost_entries(task).collect();
    let by_kind: Vec<&[Vec<f64>]> =
        worst_kind.iterations[1..].iter().map(|record| &record.mu_by_kind[..]).collect();
    let tolerance = 0.01 * abs_core::irl::horizon_mass(0.99, task.horizon());
    let pick = abs_core::irl::worst_kind_in_view(&worst_kind.expert, &by_kind, &lost, tolerance);
    assert_eq!(Some(worst_kind.selected), pick.map(|index| index + 1));
    // A primitive task flies no stratified rollouts, and picks as `closest` does.
    let climb = [bundled(Task::Climb)];
    let primitive = |selection| {
        experiment::run(Method::Irl, Task::Climb, &[&climb[0]], &config(selection), 5, &mut |_| {})
            .unwrap()
    };
    let (stratified, plain) =
        (primitive(Some(Selection::WorstKind)), primitive(Some(Selection::Closest)));
    assert!(stratified.iterations.iter().all(|record| record.mu_by_kind.is_empty()));
    assert_eq!(stratified.selected, plain.selected);
    let parsed: ExperimentConfig = serde_json::from_str(r#"{"selection": "worst-kind"}"#).unwrap();
    assert_eq!(parsed.selection, Some(Selection::WorstKind));
}

/// `ensemble`, the combined task's default (`closest` stays the primitive tasks'): the run
/// trains exactly as under `closest`, reports the closest member as its selected iteration,
/// and deploys one policy that sums the Q-values of the three iterations `closest` ranks first;
/// saved and read back it acts the same.
#[test]
fn the_ensemble_default_sums_the_three_closest_and_trains_exactly_as_closest_does() {
    use abs_core::irl::{Norm, Selection};
    use abs_core::policy::{Actor, Policy};
    let task = Task::Combined;
    let sets = [bundled(Task::FixedAltitude), bundled(Task::Climb), bundled(Task::Descend)];
    let refs: Vec<&DemonstrationSet> = sets.iter().collect();
    let config = |selection: Option<Selection>| ExperimentConfig {
        irl_iterations: Some(5),
        dqn_episodes: Some(4),
        monte_carlo_episodes: Some(2),
        hidden: Some(vec![16]),
        selection,
        ..ExperimentConfig::default()
    };
    assert_eq!(config(None).resolve(task).selection, Selection::Ensemble);
    assert_eq!(config(None).resolve(Task::Climb).selection, Selection::Closest);
    let run = |selection| {
        experiment::run(Method::Abs, task, &refs, &config(selection), 5, &mut |_| {}).unwrap()
    };
    let (ensemble, closest) = (run(None), run(Some(Selection::Closest)));
    for (a, b) in ensemble.iterations.iter().zip(&closest.iterations) {
        assert_eq!((a.t, &a.w, &a.mu, &a.dqn), (b.t, &b.w, &b.mu, &b.dqn));
    }
    assert_eq!(ensemble.selected, closest.selected);
    assert!(closest.members.is_empty() && closest.policy.members.is_empty());
    let resolved = config(None).resolve(task);
    let learned: Vec<Vec<f64>> = ensemble.iterations[1..].iter().map(|r| r.mu.clone()).collect();
    let ranked: Vec<usize> = experiment::closest_in_view_ranked(
        task,
        &resolved,
        Norm::L1,
        &ensemble.expert,
        &learned,
        3,
    )
    .into_iter()
    .map(|i| i + 1)
    .collect();
    assert!(ranked.len() > 1, "too few in-view iterations to test an ensemble: {ranked:?}");
    assert_eq!(ensemble.members, ranked);
    assert_eq!(ensemble.members[0], ensemble.selected);
    assert_eq!(ensemble.policy.members.len(), ranked.len() - 1);
    assert_eq!(ensemble.policy.provenance["members"], serde_json::json!(ranked));
    let bytes = ensemble.policy.to_safetensors().unwrap();
    let mut deployed = Actor::new(Policy::from_safetensors(&bytes).unwrap());
    let mut members: Vec<Actor> = ranked
        .iter()
        .map(|i| {
            Actor::new(experiment::policy_of(
                Method::Abs,
                task,
                &resolved,
                5,
                ensemble.networks[*i].clone(),
                *i,
                &Compute::of(Learner::Native),
            ))
        })
        .collect();
    for state in
        [[320.0, 180.0, 320.0, 180.0, 90.0, 90.0], [100.0, 300.0, 320.0, 180.0, 90.0, 40.0]]
    {
        let mut sum = vec![0.0f32; task.action_count()];
        for member in &mut members {
            for (total, q) in sum.iter_mut().zip(member.q_values(&state)) {
                *total += q;
            }
        }
        assert_eq!(deployed.q_values(&state), &sum[..]);
    }
}

/// With `warm_start_from = "in-view"` an iteration whose policy lost the UGVs
/// where the demonstrations did not, after one that kept them in view, is recorded but its
/// learner is not continued from: the next iteration warm-starts from the latest learner whose
/// policy kept them in view; until one has, from the latest. With `last`, always from the last.
/// A loop restored from its checkpoint, or rebuilt from its records, continues the same way.
#[test]
fn a_learner_whose_policy_lost_the_ugvs_is_not_continued_from_after_one_that_kept_them() {
    use abs_core::experiment::{Apprenticeship, IterationJob, WarmStartFrom};
    use abs_core::features::FeatureMap;
    use abs_core::irl::FeatureExpectation;
    let task = Task::Combined;
    let base = ExperimentConfig::default().resolve(task);
    let map = FeatureMap::new(base.features, base.world.camera.height);
    let mu = |lost_mass: f64| {
        let mut mu = vec![0.0; map.dimension()];
        mu[3] = 10.0 - lost_mass;
        for entry in map.lost_entries(task) {
            mu[entry] = lost_mass;
        }
        mu
    };
    let expert = mu(0.0);
    // π⁽⁰⁾ and iteration 1 lose, 2 keeps the UGVs in view, 3 and 4 lose, 5 keeps them, 6 loses.
    let lost = [5.0, 5.0, 0.0, 5.0, 5.0, 0.0, 5.0];
    let expected_in_view = [0, 1, 2, 2, 2, 5, 5];
    for (from, expected) in
        [(WarmStartFrom::InView, expected_in_view), (WarmStartFrom::Last, [0, 1, 2, 3, 4, 5, 6])]
    {
        let config = experiment::ResolvedConfig { warm_start_from: from, ..base.clone() };
        let mut state = Apprenticeship::resume(
            Method::Irl,
            task,
            config.clone(),
            1,
            expert.clone(),
            Vec::new(),
        );
        assert_eq!(state.learner_iteration(), None);
        let mut records = Vec::new();
        for (index, (lost_mass, learner)) in lost.iter().zip(expected).enumerate() {
            let job = IterationJob {
                task,
                config: config.clone(),
                seed: 1,
                index,
                candidate: 0,
                weights: Vec::new(),
                epsilon: config.dqn.epsilon_start,
                margin: 0.0,
            };
            let mean = mu(*lost_mass);
            let estimate =
                FeatureExpectation { std: vec![0.0; mean.len()], mean, trajectories: 10 };
            records.push(
                state
                    .record(
                        &job,
                        &estimate,
                        Vec::new(),
                        Default::default(),
                        0.0,
                        Compute::default(),
                    )
                    .clone(),
            );
            assert_eq!(state.learner_iteration(), Some(learner), "{from:?} after {index}");
            // Restored from its checkpoint, or rebuilt from its records, the loop agrees.
            let checkpoint = state.checkpoint();
            let restored = Apprenticeship::restore(
                Method::Irl,
                task,
                config.clone(),
                1,
                expert.clone(),
                serde_json::from_value(serde_json::to_value(&checkpoint).unwrap()).unwrap(),
            );
            assert_eq!(restored.learner_iteration(), Some(learner));
            let rebuilt = Apprenticeship::resume(
                Method::Irl,
                task,
                config.clone(),
                1,
                expert.clone(),
                records.clone(),
            );
            assert_eq!(rebuilt.checkpoint().learner, checkpoint.learner);
            state = restored;
        }
    }
}

/// The loop's options: the line and the last learner unless a config says otherwise, and a
/// resolved config stored before the options existed reads back as what it ran with.
#[test]
fn the_loop_options_default_to_abbeel_and_ngs_and_old_configs_read_back_as_they_ran() {
    use abs_core::environment::LostReward;
    use abs_core::experiment::WarmStartFrom;
    let task = Task::Combined;
    let resolved = ExperimentConfig::default().resolve(task);
    assert_eq!(resolved.projection, ProjectionStep::Line);
    assert_eq!(resolved.warm_start_from, WarmStartFrom::Last);
    assert_eq!(resolved.lost_reward, LostReward::Linear);
    let parsed: ExperimentConfig = serde_json::from_str(
        r#"{"projection": "segment", "warm_start_from": "in-view", "lost_reward": "worst"}"#,
    )
    .unwrap();
    assert_eq!(parsed.resolve(task).projection, ProjectionStep::Segment);
    assert_eq!(parsed.resolve(task).warm_start_from, WarmStartFrom::InView);
    assert_eq!(parsed.resolve(task).lost_reward, LostReward::Worst);
    let penalty: ExperimentConfig = serde_json::from_str(r#"{"lost_reward": "penalty"}"#).unwrap();
    assert_eq!(penalty.resolve(task).lost_reward, LostReward::Penalty);
    assert_eq!(LostReward::Penalty.name(), "penalty");
    let mut stored = serde_json::to_value(ExperimentConfig::default().resolve(task)).unwrap();
    assert_eq!(stored["lost_reward"], "linear");
    for option in ["projection", "warm_start_from", "lost_reward"] {
        stored.as_object_mut().unwrap().remove(option);
    }
    let old: experiment::ResolvedConfig = serde_json::from_value(stored).unwrap();
    assert_eq!(old.projection, ProjectionStep::Line);
    assert_eq!(old.warm_start_from, WarmStartFrom::Last);
    // Stored before the choice existed, a run was paid w · φ for the lost state.
    assert_eq!(old.lost_reward, LostReward::Linear);
    let error = serde_json::from_str::<ExperimentConfig>(r#"{"projection": "plane"}"#).unwrap_err();
    assert!(error.to_string().contains("unknown variant `plane`"), "{error}");
}

/// A learner saved to bytes and restored trains on exactly as the original does, and a loop
/// rebuilt from its records hands out the same next job: what lets iterations run as jobs on
/// any worker and an experiment resume after a restart.
#[test]
fn iterations_resume_from_saved_learner_state_and_records_bit_for_bit() {
    use abs_core::experiment::{Apprenticeship, run_iteration};
    let config = ExperimentConfig {
        irl_iterations: Some(3),
        dqn_episodes: Some(3),
        monte_carlo_episodes: Some(2),
        hidden: Some(vec![16, 16]),
        ..ExperimentConfig::default()
    }
    .resolve(Task::Climb);
    let set = bundled(Task::Climb);
    let mut state = Apprenticeship::new(Method::Irl, Task::Climb, &[&set], &config, 4).unwrap();
    let mut learner = None;
    for _ in 0..2 {
        let job = state.job(0).unwrap();
        let output =
            run_iteration(&job, learner.take(), Learner::Native, &Cancel::never()).unwrap();
        state.record(
            &job,
            &output.mu,
            output.mu_by_kind,
            output.curve,
            0.0,
            Compute::of(Learner::Native),
        );
        learner = Some(output.dqn);
    }
    let learner = learner.unwrap();
    let bytes = learner.to_bytes();
    let restored = Dqn::from_bytes(config.dqn.clone(), &bytes).unwrap();
    assert!(restored.to_bytes() == bytes, "a restored learner saves the same bytes");
    assert!(Dqn::from_bytes(DqnConfig { batch_size: 7, ..config.dqn.clone() }, &bytes).is_err());
    assert!(Dqn::from_bytes(config.dqn.clone(), &bytes[..bytes.len() / 2]).is_err());

    let rebuilt = Apprenticeship::resume(
        Method::Irl,
        Task::Climb,
        config.clone(),
        4,
        state.expert().to_vec(),
        state.iterations().to_vec(),
    );
    let job = state.job(0).unwrap();
    assert_eq!(rebuilt.job(0).unwrap(), job);
    assert_eq!(job.index, 2);
    // A loop restored from its checkpoint (through JSON, as the coordinator stores it) hands out
    // the same job and ranks candidates the same.
    let checkpoint: experiment::Checkpoint =
        serde_json::from_str(&serde_json::to_string(&state.checkpoint()).unwrap()).unwrap();
    let restored_loop = Apprenticeship::restore(
        Method::Irl,
        Task::Climb,
        config.clone(),
        4,
        state.expert().to_vec(),
        checkpoint,
    );
    assert_eq!(restored_loop.job(0).unwrap(), job);
    assert_eq!(restored_loop.margin(), state.margin());
    let trial = &state.iterations()[1].mu;
    assert_eq!(restored_loop.margin_with(trial), state.margin_with(trial));
    let original = run_iteration(&job, Some(learner), Learner::Native, &Cancel::never()).unwrap();
    let resumed = run_iteration(&job, Some(restored), Learner::Native, &Cancel::never()).unwrap();
    assert_eq!(original.mu.mean, resumed.mu.mean);
    assert_eq!(original.curve, resumed.curve);
    assert!(original.dqn.to_bytes() == resumed.dqn.to_bytes(), "the learners end the same");
}

/// What an iteration changed (its delta) composes onto the state it started from to give the
/// state it ended with, byte for byte — through a replay memory that wraps around, and along a
/// chain of deltas; the check of a delta refuses other weights and numbers that are not
/// finite; and a delta is a small part of the state it changes.
#[test]
fn an_iterations_delta_composes_onto_its_starting_state_exactly() {
    use abs_core::experiment::{Apprenticeship, run_iteration};
    use abs_core::learner::StateFormat;
    let capacity = 500;
    let config = ExperimentConfig {
        irl_iterations: Some(6),
        dqn_episodes: Some(2),
        monte_carlo_episodes: Some(1),
        hidden: Some(vec![16, 16]),
        dqn: Some(DqnConfig { replay_capacity: capacity, warm_up: 50, ..DqnConfig::default() }),
        ..ExperimentConfig::default()
    }
    .resolve(Task::Climb);
    let sizes = experiment::network_sizes(Task::Climb, &config.hidden);
    let set = bundled(Task::Climb);
    let mut state = Apprenticeship::new(Method::Irl, Task::Climb, &[&set], &config, 4).unwrap();
    let mut states: Vec<Vec<u8>> = Vec::new();
    let mut deltas: Vec<Vec<u8>> = Vec::new();
    let mut wrapped = false;
    let mut job_weights = Vec::new();
    for _ in 0..5 {
        let job = state.job(0).unwrap();
        let warm = states.last().map(|bytes| Dqn::from_bytes(config.dqn.clone(), bytes).unwrap());
        let output = run_iteration(&job, warm, Learner::Native, &Cancel::never()).unwrap();
        let after = output.dqn.to_bytes();
        assert_eq!(Dqn::format_of(&after), Some(StateFormat::State));
        if let Some(before) = states.last() {
            let delta = output.dqn.to_delta().unwrap();
            assert_eq!(Dqn::format_of(&delta), Some(StateFormat::Delta));
            let summary = Dqn::check_delta(&config.dqn, &sizes, &job.weights, &delta).unwrap();
            assert!(summary.appended > 0 && summary.appended <= 2 * Task::Climb.horizon());
            assert_eq!(summary.relabelled.as_deref(), Some(&job.weights[..]));
            assert!(
                Dqn::compose(&config.dqn, before, &[&delta]).unwrap() == after,
                "iteration {}: the delta composes onto its start to give its end",
                job.index
            );
            let mut other = job.weights.clone();
            other[0] += 1e-12;
            let refused = Dqn::check_delta(&config.dqn, &sizes, &other, &delta).unwrap_err();
            assert!(refused.to_string().contains("other weights"), "{refused}");
            assert!(Dqn::check_state(&config.dqn, &sizes, &delta).is_err(), "a delta is no state");
            assert!(Dqn::check_delta(&config.dqn, &sizes, &job.weights, &after).is_err());
            deltas.push(delta);
            job_weights.clone_from(&job.weights);
        }
        wrapped |= output.dqn.memory().len() == capacity;
        state.record(
            &job,
            &output.mu,
            output.mu_by_kind,
            output.curve,
            0.0,
            Compute::of(Learner::Native),
        );
        states.push(after);
    }
    assert!(wrapped, "the memory filled and wrapped around");
    let chain: Vec<&[u8]> = deltas.iter().map(Vec::as_slice).collect();
    assert!(
        Dqn::compose(&config.dqn, &states[0], &chain).unwrap() == *states.last().unwrap(),
        "the whole chain composes onto the first state to give the last"
    );
    // A delta with a number that is not finite in its networks is refused, and applying it
    // changes nothing.
    let delta = deltas.last().unwrap();
    let poisoned = poison(delta, "online");
    let refused = Dqn::check_delta(&config.dqn, &sizes, &job_weights, &poisoned).unwrap_err();
    assert!(refused.to_string().contains("not finite"), "{refused}");
    let mut learner = Dqn::from_bytes(config.dqn.clone(), &states[3]).unwrap();
    assert!(learner.apply_delta(&delta[..delta.len() / 2]).is_err());
    assert!(learner.to_bytes() == states[3], "a delta that does not read changes nothing");
    // A full memory of the combined task's default size, and an iteration of the paper's 100
    // episodes of 131 steps: the delta (13,100 transitions, the networks and the optimiser's
    // moments) is under a third of the state.
    let combined = ExperimentConfig::default().resolve(Task::Combined);
    let mut dqn = experiment::fresh_learner(Task::Combined, &combined, 1, 1);
    let width = experiment::network_sizes(Task::Combined, &combined.hidden)[0];
    let row = vec![0.5f32; width];
    let step = Experience {
        state: &row,
        action: 1,
        reward: 0.5,
        features: RewardFeatures::UNKNOWN,
        next_state: &row,
        terminal: false,
    };
    for _ in 0..combined.dqn.replay_capacity {
        dqn.observe_only(&step);
    }
    let full = dqn.to_bytes();
    let mut next = Dqn::from_bytes(combined.dqn.clone(), &full).unwrap();
    for _ in 0..100 * Task::Combined.horizon() {
        next.observe_only(&step);
    }
    let delta = next.to_delta().unwrap();
    assert!(delta.len() * 3 < full.len(), "{} of {} bytes", delta.len(), full.len());
    assert!(Dqn::compose(&combined.dqn, &full, &[&delta]).unwrap() == next.to_bytes());
}

/// `bytes` (a saved learner) with the first number of tensor `name` made NaN.
fn poison(bytes: &[u8], name: &str) -> Vec<u8> {
    use safetensors::SafeTensors;
    let tensors = SafeTensors::deserialize(bytes).unwrap();
    let (_, header) = SafeTensors::read_metadata(bytes).unwrap();
    let data: Vec<(String, Vec<u8>, safetensors::Dtype, Vec<usize>)> = tensors
        .tensors()
        .into_iter()
        .map(|(tensor, view)| {
            let mut data = view.data().to_vec();
            if tensor == name {
                data[..4].copy_from_slice(&f32::NAN.to_le_bytes());
            }
            (tensor, data, view.dtype(), view.shape().to_vec())
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = data
        .iter()
        .map(|(tensor, data, dtype, shape)| {
            (
                tensor.clone(),
                safetensors::tensor::TensorView::new(*dtype, shape.clone(), data).unwrap(),
            )
        })
        .collect();
    safetensors::serialize(views, header.metadata().clone()).unwrap()
}

/// Every reward the environment pays can be recomputed from the transition's features; when
/// the weights change, a learner's memory is relabelled to exactly what the environment now
/// pays for the same flights, losses included, while transitions of unknown features keep
/// their rewards; and a learner state saved before features were stored (version 1) loads.
#[test]
fn replayed_rewards_follow_the_current_weights() {
    use abs_core::environment::LearningEnv;
    use abs_core::evaluation::training_seed;
    use abs_core::features::FeatureMap;
    use abs_core::sim::ScenarioChoice;
    let config = ExperimentConfig { hidden: Some(vec![8]), ..ExperimentConfig::default() }
        .resolve(Task::Combined);
    let map = FeatureMap::new(config.features, config.world.camera.height);
    let mut rng = Rng::new(11);
    let mut weights = || -> Vec<f64> { (0..map.dimension()).map(|_| rng.normal()).collect() };
    let (first, second) = (weights(), weights());
    let mut env = LearningEnv::new(Task::Combined, config.world, map, 0.99);
    // Random flights, which lose UGVs now and then; the same seeds and actions replay them.
    let mut rng = Rng::new(12);
    let actions: Vec<Vec<usize>> =
        (0..8).map(|_| (0..Task::Combined.horizon()).map(|_| rng.below(24)).collect()).collect();
    let fly = |env: &mut LearningEnv, weights: &[f64], dqn: Option<&mut Dqn>| {
        env.set_weights(weights);
        let mut rewards = Vec::new();
        let mut losses = 0;
        let mut dqn = dqn;
        for (episode, plan) in actions.iter().enumerate() {
            env.reset(training_seed(900 + episode as u64), ScenarioChoice::Random).unwrap();
            for action in plan {
                let transition = env.step(*action);
                assert_eq!(transition.features.reward(weights), Some(transition.reward));
                rewards.push(transition.reward as f32);
                if let Some(dqn) = dqn.as_deref_mut() {
                    dqn.observe_only(&Experience {
                        state: env.previous_state(),
                        action: *action,
                        reward: transition.reward as f32,
                        features: transition.features,
                        next_state: env.state(),
                        terminal: transition.terminal,
                    });
                }
                losses += usize::from(transition.terminal);
                if transition.terminal || transition.truncated {
                    break;
                }
            }
        }
        (rewards, losses)
    };
    let mut dqn = Dqn::new(config.dqn.clone(), &[6, 8, 24], &mut Rng::new(13));
    let (paid_first, losses) = fly(&mut env, &first, Some(&mut dqn));
    assert!(losses > 0, "random flights lose UGVs, so the lost reward is covered");
    let (paid_second, _) = fly(&mut env, &second, None);
    assert_ne!(paid_first, paid_second);
    assert_eq!(dqn.memory().rewards(), &paid_first[..]);
    let unknown = Experience {
        state: &[0.0; 6],
        action: 0,
        reward: 0.25,
        features: RewardFeatures::UNKNOWN,
        next_state: &[0.0; 6],
        terminal: false,
    };
    dqn.observe_only(&unknown);
    assert_eq!(dqn.relabel(&second), paid_first.len());
    assert_eq!(&dqn.memory().rewards()[..paid_first.len()], &paid_second[..]);
    assert_eq!(dqn.memory().rewards()[paid_first.len()], 0.25);

    // The features travel with the learner's state; a version-1 state, without them, loads
    // with every transition's reward as stored.
    let bytes = dqn.to_bytes();
    let mut restored = Dqn::from_bytes(config.dqn.clone(), &bytes).unwrap();
    assert_eq!(restored.relabel(&first), paid_first.len());
    assert_eq!(&restored.memory().rewards()[..paid_first.len()], &paid_first[..]);
    let old = version_one(&bytes);
    let mut restored = Dqn::from_bytes(config.dqn.clone(), &old).unwrap();
    assert_eq!(restored.relabel(&first), 0);
    assert_eq!(&restored.memory().rewards()[..paid_first.len()], &paid_second[..]);
}

/// A learner state as version 1 wrote it: without the replay's reward features.
fn version_one(bytes: &[u8]) -> Vec<u8> {
    use safetensors::SafeTensors;
    let tensors = SafeTensors::deserialize(bytes).unwrap();
    let (_, header) = SafeTensors::read_metadata(bytes).unwrap();
    let mut state: serde_json::Value =
        serde_json::from_str(&header.metadata().clone().unwrap()["state"]).unwrap();
    state["format_version"] = 1.into();
    let kept: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
        .tensors()
        .into_iter()
        .filter(|(name, _)| !name.starts_with("replay.reward_"))
        .collect();
    let metadata = std::collections::HashMap::from([("state".to_owned(), state.to_string())]);
    safetensors::serialize(kept, Some(metadata)).unwrap()
}

/// A cancelled flag stops an iteration at its next episode or rollout: set before the start it
/// runs nothing, and set from another thread it ends a run that would otherwise take hours.
#[test]
fn a_cancelled_iteration_stops_at_its_next_episode() {
    use abs_core::experiment::{Apprenticeship, run_iteration};
    let config = ExperimentConfig {
        irl_iterations: Some(2),
        dqn_episodes: Some(100_000),
        monte_carlo_episodes: Some(2),
        hidden: Some(vec![16, 16]),
        ..ExperimentConfig::default()
    }
    .resolve(Task::Climb);
    let set = bundled(Task::Climb);
    let mut state = Apprenticeship::new(Method::Irl, Task::Climb, &[&set], &config, 4).unwrap();
    let first = state.job(0).unwrap();
    let output = run_iteration(&first, None, Learner::Native, &Cancel::never()).unwrap();
    state.record(
        &first,
        &output.mu,
        output.mu_by_kind,
        output.curve,
        0.0,
        Compute::of(Learner::Native),
    );
    let job = state.job(0).unwrap();
    assert_eq!(job.index, 1);

    let cancel = Cancel::new();
    cancel.cancel();
    assert_eq!(run_iteration(&job, None, Learner::Native, &cancel).err(), Some(Cancelled));

    let cancel = Cancel::new();
    let stopper = {
        let cancel = cancel.clone();
        std::thread::spawn(move || {
            std::thread::sleep(std::time::Duration::from_millis(200));
            cancel.cancel();
        })
    };
    assert_eq!(run_iteration(&job, None, Learner::Native, &cancel).err(), Some(Cancelled));
    stopper.join().unwrap();
}

/// An ε above t after π⁽⁰⁾ still learns π⁽¹⁾ (the random policy has no network to deploy) and
/// then stops; the in-process run deploys that iteration.
#[test]
fn a_large_epsilon_stops_the_loop_after_one_learned_policy_never_before() {
    use abs_core::experiment::{Apprenticeship, run_iteration};
    let config = ExperimentConfig {
        irl_iterations: Some(5),
        dqn_episodes: Some(2),
        monte_carlo_episodes: Some(2),
        hidden: Some(vec![16, 16]),
        epsilon: Some(1000.0),
        ..ExperimentConfig::default()
    }
    .resolve(Task::Climb);
    let set = bundled(Task::Climb);
    let mut state = Apprenticeship::new(Method::Irl, Task::Climb, &[&set], &config, 4).unwrap();
    let mut learner = None;
    let mut recorded = 0;
    while let Some(index) = state.next_index() {
        assert_eq!(index, recorded);
        let job = state.job(0).unwrap();
        let output =
            run_iteration(&job, learner.take(), Learner::Native, &Cancel::never()).unwrap();
        state.record(
            &job,
            &output.mu,
            output.mu_by_kind,
            output.curve,
            0.0,
            Compute::of(Learner::Native),
        );
        learner = Some(output.dqn);
        recorded += 1;
    }
    assert!(state.margin() <= 1000.0);
    assert_eq!(recorded, 2, "π⁽⁰⁾ and π⁽¹⁾, then t ≤ ε stops the loop");
    assert_eq!(state.select().0, 1);
}

/// A delta travels in place of its state only at half the state's size or less.
#[test]
fn a_delta_pays_at_half_its_state_or_less() {
    use abs_core::learner::dqn::delta_pays;
    assert!(delta_pays(50, 100));
    assert!(!delta_pays(51, 100));
    // The bench's climb learner (1,000 transitions, one episode appended) does not pay; the
    // combined learner at the paper's settings does.
    assert!(!delta_pays(93_408, 122_440));
    assert!(delta_pays(2_446_948, 8_095_432));
}

/// `first_dqn_episodes` trains a learner that starts fresh for longer (iteration 1, and every
/// iteration without a warm start); `monte_carlo_precision` rolls a policy out again,
/// `monte_carlo_episodes` at a time, while its μ's standard error is above that fraction of the
/// iteration's t, never past `monte_carlo_max_episodes`, and keeps the first rollouts' worlds;
/// π⁽⁰⁾, a zero margin or no precision fly exactly `monte_carlo_episodes`. A worker's result is
/// checked against the same rules.
#[test]
fn a_fresh_learner_trains_longer_and_rollouts_grow_until_mu_is_precise_enough() {
    use abs_core::experiment::{Apprenticeship, run_iteration};
    use abs_core::training::EpisodeSeeds;
    let base = ExperimentConfig {
        irl_iterations: Some(3),
        dqn_episodes: Some(2),
        first_dqn_episodes: Some(5),
        monte_carlo_episodes: Some(2),
        hidden: Some(vec![16]),
        ..ExperimentConfig::default()
    };
    let set = bundled(Task::FixedAltitude);
    let run = |config: &ExperimentConfig| {
        experiment::run(Method::Irl, Task::FixedAltitude, &[&set], config, 3, &mut |_| {}).unwrap()
    };
    let episodes = |outcome: &experiment::Outcome| -> Vec<usize> {
        outcome.iterations.iter().map(|record| record.dqn.returns.len()).collect()
    };
    let plain = run(&base);
    assert_eq!(episodes(&plain), [0, 5, 2, 2]);
    assert!(plain.iterations.iter().all(|record| record.rollouts == 2));
    let cold = ExperimentConfig { warm_start: Some(false), ..base.clone() };
    assert_eq!(episodes(&run(&cold)), [0, 5, 5, 5]);

    let precise = ExperimentConfig {
        monte_carlo_precision: Some(1e-9),
        monte_carlo_max_episodes: Some(7),
        ..base.clone()
    }
    .resolve(Task::FixedAltitude);
    assert_eq!(precise.most_rollouts(), 7);
    assert_eq!(base.resolve(Task::FixedAltitude).most_rollouts(), 2);
    let mut state =
        Apprenticeship::new(Method::Irl, Task::FixedAltitude, &[&set], &precise, 4).unwrap();
    let first = state.job(0).unwrap();
    let output = run_iteration(&first, None, Learner::Native, &Cancel::never()).unwrap();
    assert_eq!(output.mu.trajectories, 2, "π⁽⁰⁾ flies the fixed count");
    state.record(&first, &output.mu, Vec::new(), output.curve, 0.0, Compute::of(Learner::Native));
    let job = state.job(0).unwrap();
    assert_eq!(job.index, 1);
    assert!(job.margin > 0.0 && job.margin == state.margin(), "{}", job.margin);
    let flown = |job: &experiment::IterationJob| {
        run_iteration(job, None, Learner::Native, &Cancel::never()).unwrap()
    };
    let grown = flown(&job);
    // Multiples of monte_carlo_episodes up to the cap: 2, 4, 6 (8 would pass 7).
    assert_eq!(grown.mu.trajectories, 6);
    assert_eq!(grown.curve.returns.len(), 5);
    abs_core::verify::iteration(&job, &grown.mu, &[], &grown.curve, grown.epsilon, 1.0).unwrap();
    let fixed = flown(&experiment::IterationJob { margin: 0.0, ..job.clone() });
    assert_eq!(fixed.mu.trajectories, 2);
    let loose = flown(&experiment::IterationJob {
        config: ExperimentConfig { monte_carlo_precision: Some(100.0), ..base.clone() }
            .resolve(Task::FixedAltitude),
        ..job.clone()
    });
    assert_eq!(loose.mu.trajectories, 2, "a standard error far below 100 t needs no more");
    // The first two rollouts are the same worlds with or without more: the six rollouts' mean
    // is the first two's and the next four's, weighted.
    let seeds = EpisodeSeeds::new(job.seed);
    let map = abs_core::features::FeatureMap::new(precise.features, precise.world.camera.height);
    let mut env = abs_core::environment::LearningEnv::new(
        Task::FixedAltitude,
        precise.world,
        map,
        precise.dqn.discount,
    );
    let mut dqn = grown.dqn.clone();
    let sums = abs_core::training::policy_feature_sums(
        &mut env,
        &mut |state| dqn.greedy(state),
        6,
        precise.dqn.discount,
        &|rollout| (seeds.rollout(1, rollout), abs_core::sim::ScenarioChoice::Random),
        &Cancel::never(),
    )
    .unwrap();
    let mean = abs_core::irl::FeatureExpectation::from_sums(&sums, map.dimension()).mean;
    for (a, b) in mean.iter().zip(&grown.mu.mean) {
        assert!((a - b).abs() <= 1e-9 * a.abs().max(1.0), "{a} {b}");
    }
    assert_eq!(
        fixed.mu.mean,
        abs_core::irl::FeatureExpectation::from_sums(&sums[..2], map.dimension()).mean
    );
    // A worker that flew more than the rules allow is refused.
    let mut wrong = grown.mu.clone();
    wrong.trajectories = 8;
    let error = abs_core::verify::iteration(&job, &wrong, &[], &grown.curve, grown.epsilon, 1.0)
        .unwrap_err();
    assert!(error.contains("8 rollouts"), "{error}");
}

/// `dqn.warm_start_keep` below 1 mixes a warm-started network with a fresh one and keeps what
/// the learner has seen: at 0.5 every parameter lies halfway, the target network is the mix, the
/// replay memory and update count stay; 1 keeps the network as it was.
#[test]
fn a_shrunk_warm_start_mixes_in_a_fresh_network_and_keeps_the_replay_memory() {
    let config = DqnConfig { batch_size: 4, warm_up: 4, ..DqnConfig::default() };
    let mut rng = Rng::new(5);
    let mut learner = Dqn::new(config.clone(), &[LENGTH, 16, 2], &mut rng);
    for step in 0..20 {
        let next = one_hot((step + 1) % LENGTH);
        let experience = Experience {
            state: &one_hot(step % LENGTH),
            action: step % 2,
            reward: 0.1,
            features: RewardFeatures::UNKNOWN,
            next_state: &next,
            terminal: false,
        };
        learner.observe(&experience, &mut rng);
    }
    assert!(learner.updates() > 0);
    let fresh = Dqn::new(config.clone(), &[LENGTH, 16, 2], &mut Rng::new(9)).network();
    let before = learner.network();
    let mixed = learner.clone().shrunk_towards(&fresh, 0.5);
    for ((m, b), f) in
        mixed.network().parameters().iter().zip(before.parameters()).zip(fresh.parameters())
    {
        assert_eq!(*m, 0.5 * b + 0.5 * f);
    }
    assert_eq!(mixed.memory().len(), learner.memory().len());
    assert_eq!(mixed.updates(), learner.updates());
    let kept = learner.clone().shrunk_towards(&fresh, 1.0);
    assert_eq!(kept.network().parameters(), learner.network().parameters());

    // Through the loop: a warm start below 1 trains from the mix, so its network differs from
    // the plain warm start's, and repeats itself bit for bit.
    let set = bundled(Task::FixedAltitude);
    let run = |keep: f64| {
        let config = ExperimentConfig {
            irl_iterations: Some(2),
            dqn_episodes: Some(3),
            monte_carlo_episodes: Some(2),
            hidden: Some(vec![16]),
            dqn: Some(DqnConfig { warm_start_keep: keep, ..DqnConfig::default() }),
            ..ExperimentConfig::default()
        };
        experiment::run(Method::Irl, Task::FixedAltitude, &[&set], &config, 3, &mut |_| {}).unwrap()
    };
    let (plain, shrunk) = (run(1.0), run(0.25));
    let network =
        |outcome: &experiment::Outcome, index: usize| outcome.networks[index].parameters().to_vec();
    assert_eq!(network(&plain, 1), network(&shrunk, 1), "iteration 1 starts fresh");
    assert_ne!(network(&plain, 2), network(&shrunk, 2));
    assert_eq!(network(&run(0.25), 2), network(&shrunk, 2));
    let refused = ExperimentConfig {
        dqn: Some(DqnConfig { warm_start_keep: 1.5, ..DqnConfig::default() }),
        ..ExperimentConfig::default()
    };
    let error =
        experiment::run(Method::Irl, Task::FixedAltitude, &[&set], &refused, 3, &mut |_| {})
            .unwrap_err()
            .to_string();
    assert!(error.contains("dqn.warm_start_keep"), "{error}");
}
