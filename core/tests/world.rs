//! Properties of the simulated world and the demonstrator: determinism, manoeuvre phases, the
//! demonstrator's quality, and that a step allocates nothing.

#![allow(unsafe_code)] // the counting allocator below
#![allow(clippy::unwrap_used)]

use std::alloc::{GlobalAlloc, Layout, System};

use abs_core::Task;
use abs_core::demonstrator::{DemonstratorConfig, GenerateOptions, Skill, fly_episode, generate};
use abs_core::metrics::{ErrorSteps, MetricsAccumulator, StepMetrics};
use abs_core::sim::scenario::parse_sequence;
use abs_core::sim::{ScenarioChoice, World, WorldConfig};

/// Counts allocations made by the current thread while its `COUNTING` flag is set, into its
/// own counter, so tests running in parallel do not count each other's.
struct CountingAllocator;

thread_local! {
    static COUNTING: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
    static ALLOCATIONS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.with(|counting| counting.get()) {
            ALLOCATIONS.with(|count| count.set(count.get() + 1));
        }
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, pointer: *mut u8, layout: Layout) {
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.dealloc(pointer, layout) }
    }
}

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

/// FNV-1a over the bits of every value of a trajectory.
fn trajectory_hash(task: Task, seed: u64, actions: impl Fn(usize) -> usize) -> u64 {
    let mut world = World::new(task, WorldConfig::default());
    let mut hash = 0xcbf2_9ce4_8422_2325u64;
    let mut feed = |value: f64| {
        for byte in value.to_bits().to_le_bytes() {
            hash = (hash ^ u64::from(byte)).wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    let first = world.reset(seed);
    first.state().iter().for_each(|v| feed(*v));
    let mut step = 0;
    while !world.finished() {
        let reading = world.step(actions(step));
        reading.state().iter().for_each(|v| feed(*v));
        feed(f64::from(u8::from(reading.all_in_view)));
        step += 1;
    }
    hash
}

#[test]
fn same_seed_gives_a_bit_identical_trajectory_and_different_seeds_differ() {
    for task in Task::ALL {
        let actions = |step: usize| (step * 7 + step / 5) % task.action_count();
        let first = trajectory_hash(task, 42, actions);
        let second = trajectory_hash(task, 42, actions);
        let other = trajectory_hash(task, 43, actions);
        assert_eq!(first, second, "{task}: same seed, different trajectory");
        assert_ne!(first, other, "{task}: different seeds, same trajectory");
    }
}

#[test]
fn a_reset_world_replays_exactly_like_a_new_one() {
    let mut world = World::new(Task::Combined, WorldConfig::default());
    world.reset(5);
    for step in 0..40 {
        world.step(step % 24);
    }
    let mut replay = Vec::new();
    replay.push(world.reset(9).state());
    while !world.finished() {
        replay.push(world.step(3).state());
    }
    let mut fresh = World::new(Task::Combined, WorldConfig::default());
    let mut expected = vec![fresh.reset(9).state()];
    while !fresh.finished() {
        expected.push(fresh.step(3).state());
    }
    let bits =
        |rows: &[[f64; 6]]| -> Vec<u64> { rows.iter().flatten().map(|v| v.to_bits()).collect() };
    assert_eq!(bits(&replay), bits(&expected));
}

#[test]
fn generated_sets_do_not_depend_on_the_thread_count() {
    for task in [Task::Climb, Task::Combined] {
        let mut options = GenerateOptions::new(task, 5, 3);
        options.threads = 1;
        let one = generate(&options);
        options.threads = 2;
        let two = generate(&options);
        assert_eq!(one, two, "{task}");
        options.seed = 4;
        assert_ne!(one, generate(&options), "{task}: different seeds");
    }
}

/// rapier 0.36's pipeline makes three small allocations per physics sub-step of its own (the
/// modified-body list it takes and drops, its solver-graph and island-solver scratch); the
/// world's own code makes none. The bound is exact, so one allocation per step of ours fails it.
const RAPIER_ALLOCATIONS_PER_SUBSTEP: usize = 3;

#[test]
fn a_step_allocates_nothing_beyond_rapiers_own_bookkeeping() {
    for task in Task::ALL {
        let mut world = World::new(task, WorldConfig::default());
        world.reset(1);
        world.step(0); // let lazily sized buffers settle
        ALLOCATIONS.with(|count| count.set(0));
        COUNTING.with(|counting| counting.set(true));
        let mut step = 1;
        while !world.finished() {
            world.step(step % task.action_count());
            step += 1;
        }
        COUNTING.with(|counting| counting.set(false));
        let substeps = (step - 1) * world.config().timing.substeps;
        let allocations = ALLOCATIONS.with(|count| count.get());
        assert!(
            allocations <= RAPIER_ALLOCATIONS_PER_SUBSTEP * substeps,
            "{task}: {allocations} allocations in {substeps} physics sub-steps"
        );
    }
}

/// The group's image radius at the start and end of each scenario segment, with the UAV
/// flying forward with the group at a constant altitude, so the image shows the UGVs' motion
/// alone (the whole group's radius, seen or not).
fn radius_by_segment(task: Task, seed: u64, choice: ScenarioChoice) -> Vec<(f64, f64)> {
    // Action 2 is hold-forward for climb and descend; action 0 is forward for fixed-altitude.
    let hold = if task == Task::FixedAltitude { 0 } else { 2 };
    let mut world = World::new(task, WorldConfig::default());
    world.reset_with(seed, choice).unwrap();
    let segments: Vec<usize> = world.scenario().segments().iter().map(|s| s.steps).collect();
    let mut result = Vec::new();
    for steps in segments {
        let start = world.reading().truth.ra_a;
        for _ in 0..steps {
            world.step(hold);
        }
        result.push((start, world.reading().truth.ra_a));
    }
    result
}

#[test]
fn climb_separates_descend_converges_fixed_altitude_keeps_its_radius() {
    for seed in 0..5 {
        // Phase 2 changes the radius by half or more; phases 1 and 3 change it by a small
        // fraction of that (the UGVs settle onto their new slots with a short lag).
        let change = |segment: (f64, f64)| segment.1 - segment.0;
        let climb = radius_by_segment(Task::Climb, seed, ScenarioChoice::Random);
        assert!(change(climb[1]) > 0.5 * climb[1].0, "climb phase 2 grows the radius: {climb:?}");
        assert!(change(climb[0]).abs() < 0.25 * change(climb[1]), "climb phase 1: {climb:?}");
        assert!(change(climb[2]).abs() < 0.25 * change(climb[1]), "climb phase 3: {climb:?}");

        let descend = radius_by_segment(Task::Descend, seed, ScenarioChoice::Random);
        assert!(
            -change(descend[1]) > 0.3 * descend[1].0,
            "descend phase 2 shrinks it: {descend:?}"
        );
        assert!(change(descend[0]).abs() < -0.25 * change(descend[1]), "descend 1: {descend:?}");
        assert!(change(descend[2]).abs() < -0.25 * change(descend[1]), "descend 3: {descend:?}");

        // The formation is rigid, though its turns stretch it a little while the UGVs catch up.
        let fixed = radius_by_segment(Task::FixedAltitude, seed, ScenarioChoice::Random);
        let first = fixed[0].0;
        for (start, end) in &fixed {
            assert!(
                (start / first - 1.0).abs() < 0.15 && (end / first - 1.0).abs() < 0.15,
                "{fixed:?}"
            );
        }
    }
}

#[test]
fn fixed_altitude_turns_left_then_right_and_holds_altitude() {
    let mut world = World::new(Task::FixedAltitude, WorldConfig::default());
    world.reset(8);
    let altitude = world.ground_truth().uav_position[2];
    let segments: Vec<usize> = world.scenario().segments().iter().map(|s| s.steps).collect();
    let mut headings = vec![world.ground_truth().reference.heading];
    for steps in segments {
        for _ in 0..steps {
            world.step(0);
            let height = world.ground_truth().uav_position[2];
            assert!((height - altitude).abs() < 0.3, "altitude {height} drifted from {altitude}");
        }
        headings.push(world.ground_truth().reference.heading);
    }
    assert!(headings[1].abs() < 1e-9, "forward phase keeps heading: {headings:?}");
    assert!(headings[2] > headings[1] + 0.5, "then turns left: {headings:?}");
    assert!(headings[3] < headings[2] - 0.5, "then right: {headings:?}");
    // The UGVs really follow: their headings track the formation's.
    let truth = world.ground_truth();
    for heading in truth.ugv_headings {
        assert!((heading - truth.reference.heading).abs() < 0.3, "{truth:?}");
    }
}

#[test]
fn combined_patterns_separate_and_converge_as_numbered() {
    // 1 separation-left, 2 cohesion-right, 3 separation-right, 4 cohesion-left.
    let sequence = parse_sequence(&[1, 2, 3, 4]).unwrap();
    let mut world = World::new(Task::Combined, WorldConfig::default());
    world.reset_with(2, ScenarioChoice::Sequence(sequence)).unwrap();
    let segments: Vec<usize> = world.scenario().segments().iter().map(|s| s.steps).collect();
    let mut spreads = vec![world.ground_truth().reference.spread];
    let mut headings = vec![world.ground_truth().reference.heading];
    for steps in segments {
        for _ in 0..steps {
            world.step(Task::combined_action_index(
                abs_core::task::LateralMove::Forward,
                abs_core::task::VerticalMove::Hold,
            ));
        }
        spreads.push(world.ground_truth().reference.spread);
        headings.push(world.ground_truth().reference.heading);
    }
    let spread_signs: Vec<f64> = spreads.windows(2).map(|w| (w[1] - w[0]).signum()).collect();
    let turn_signs: Vec<f64> = headings.windows(2).map(|w| (w[1] - w[0]).signum()).collect();
    assert_eq!(spread_signs, [1.0, -1.0, 1.0, -1.0]);
    assert_eq!(turn_signs, [1.0, -1.0, -1.0, 1.0]);
}

#[test]
fn the_uav_tilts_to_accelerate_and_the_camera_shows_it() {
    let mut world = World::new(Task::FixedAltitude, WorldConfig::default());
    world.reset(3);
    // Fly backwards-fast from a forward cruise: the UAV must pitch nose-up (negative pitch).
    world.step(5);
    let truth = world.ground_truth();
    assert!(truth.uav_attitude.pitch < -0.05, "{truth:?}");
    // The nadir point moves in the image with the tilt (body-fixed camera).
    let reading = world.reading();
    assert!(reading.cy > 185.0, "nose-up tilt moves the nadir down the image: {reading:?}");
    for _ in 0..6 {
        world.step(5);
    }
    let velocity = world.ground_truth().uav_velocity;
    assert!((velocity[0] + 0.8).abs() < 0.15, "reaches the commanded velocity: {velocity:?}");
}

#[test]
fn the_demonstrator_keeps_every_ugv_in_view_with_plausible_errors() {
    for task in Task::ALL {
        let mut total = MetricsAccumulator::default();
        for seed in 0..20 {
            let episode = fly_episode(
                task,
                WorldConfig::default(),
                DemonstratorConfig::default(),
                10_000 + seed,
                ScenarioChoice::Random,
            )
            .unwrap();
            for frame in &episode.frames[1..] {
                total.push(&StepMetrics::of(frame), ErrorSteps::InView);
            }
            assert!(episode.actions.iter().all(|a| *a < task.action_count()));
        }
        let in_view = total.in_view_rate().unwrap();
        let distance = total.distance.summary().unwrap();
        let radius = total.radius.summary().unwrap();
        assert!(in_view >= 0.99, "{task}: in view {in_view}");
        assert!((5.0..60.0).contains(&distance.mean), "{task}: distance {distance:?}");
        assert!(radius.mean < 400.0, "{task}: radius error {radius:?} (20 px off on average)");
    }
}

fn set_of(
    task: Task,
    pilot: DemonstratorConfig,
    episodes: usize,
    seed: u64,
) -> abs_core::demonstration::DemonstrationSet {
    let mut options = GenerateOptions::new(task, episodes, seed);
    options.demonstrator = pilot;
    options.threads = 2;
    generate(&options)
}

/// Divided attention changes only the task with both controls: the human level flies exactly
/// the default pilot's sub-task sets, and a combined set with larger errors; the levels order
/// by skill on the combined task, and the expert never slips.
#[test]
fn skill_levels_order_on_the_combined_task_and_divided_attention_leaves_the_sub_tasks_alone() {
    for task in [Task::FixedAltitude, Task::Climb, Task::Descend] {
        assert_eq!(
            set_of(task, Skill::Human.config(), 3, 40),
            set_of(task, DemonstratorConfig::default(), 3, 40),
            "{task}"
        );
    }
    let distance = |pilot: DemonstratorConfig| {
        set_of(Task::Combined, pilot, 24, 4_000).statistics().distance_error.unwrap().mean
    };
    let [expert, human, novice] = Skill::ALL.map(|skill| distance(skill.config()));
    let default = distance(DemonstratorConfig::default());
    assert!(
        expert < default && default < human && human < novice,
        "{expert} {default} {human} {novice}"
    );
    let expert_pilot = Skill::Expert.config();
    assert_eq!(
        (expert_pilot.late_press_probability, expert_pilot.wrong_press_probability),
        (0.0, 0.0)
    );
    assert_eq!("novice".parse::<Skill>(), Ok(Skill::Novice));
    assert!("ace".parse::<Skill>().unwrap_err().contains("expert, human or novice"));
}

/// A pilot's settings over a level's: merged field by field, checked, unknown fields refused.
#[test]
fn demonstrator_settings_merge_over_a_level_and_are_checked() {
    let merged = DemonstratorConfig::of(
        Some(Skill::Expert),
        Some(&serde_json::json!({"divided_attention": 0.3})),
    )
    .unwrap();
    assert_eq!(merged, DemonstratorConfig { divided_attention: 0.3, ..Skill::Expert.config() });
    assert_eq!(DemonstratorConfig::of(None, None).unwrap(), DemonstratorConfig::default());
    for (overrides, says) in [
        (
            serde_json::json!({"divided_attention": 1.5}),
            "demonstrator.divided_attention must be 0 to 1",
        ),
        (serde_json::json!({"reaction_delay": 9}), "demonstrator.reaction_delay must be 0 to 2"),
        (serde_json::json!({"tracking_time_constant": 0.0}), "tracking_time_constant"),
        (serde_json::json!({"reaction": 1}), "unknown field `reaction`"),
        (serde_json::json!([1]), "an object of settings"),
    ] {
        let error = DemonstratorConfig::of(None, Some(&overrides)).unwrap_err();
        assert!(error.contains(says), "{overrides}: {error}");
    }
}

/// The learner's own buffers are sized once: on either kernel an update and acting allocate
/// nothing at all.
#[test]
fn a_dqn_update_allocates_nothing() {
    for kernel in abs_core::learner::Kernel::ALL.into_iter().filter(|k| k.available()) {
        abs_core::learner::kernel::with(kernel, dqn_update_allocates_nothing);
    }
}

fn dqn_update_allocates_nothing() {
    use abs_core::learner::{Dqn, DqnConfig, Experience, RewardFeatures};
    let mut rng = abs_core::random::Rng::new(1);
    let config = DqnConfig { warm_up: 0, replay_capacity: 1000, ..DqnConfig::default() };
    let sizes = [6, 300, 300, 24];
    let mut dqn = Dqn::new(config, &sizes, &mut rng);
    for _ in 0..100 {
        dqn.observe_only(&Experience {
            state: &[0.1; 6],
            action: 3,
            reward: 0.5,
            features: RewardFeatures::UNKNOWN,
            next_state: &[0.2; 6],
            terminal: false,
        });
    }
    dqn.update(&mut rng);
    let count = |work: &mut dyn FnMut()| {
        ALLOCATIONS.with(|count| count.set(0));
        COUNTING.with(|counting| counting.set(true));
        work();
        COUNTING.with(|counting| counting.set(false));
        ALLOCATIONS.with(|count| count.get())
    };
    let updates = count(&mut || {
        for _ in 0..10 {
            dqn.update(&mut rng);
        }
    });
    assert_eq!(updates, 0, "allocations in 10 updates");
    let acting = count(&mut || {
        for _ in 0..10 {
            dqn.greedy(&[0.3; 6]);
        }
    });
    assert_eq!(acting, 0, "allocations while acting");
}
