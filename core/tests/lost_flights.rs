//! A policy that flies away from the UGVs: every figure the evaluation reports of it stays
//! finite and within the image's bounds, its lost steps are counted, and the definition over
//! every step (kept for comparison) is the one that runs off.

#![allow(clippy::unwrap_used)]

use abs_core::evaluation::{self, CaseResult, ErrorSteps};
use abs_core::protocol::{self, Baseline};
use abs_core::sim::WorldConfig;
use abs_core::task::{LateralMove, Task, VerticalMove};
use serde_json::Value;

/// Every number in a JSON value, with its path; `null` (a non-finite number) is refused.
fn numbers(value: &Value, path: &str, out: &mut Vec<(String, f64)>) {
    match value {
        Value::Number(number) => out.push((path.to_owned(), number.as_f64().unwrap())),
        Value::Null => panic!("{path} is null"),
        Value::Array(items) => {
            for (index, item) in items.iter().enumerate() {
                numbers(item, &format!("{path}[{index}]"), out);
            }
        }
        Value::Object(fields) => {
            for (name, field) in fields {
                numbers(field, &format!("{path}.{name}"), out);
            }
        }
        _ => {}
    }
}

#[test]
fn a_policy_that_leaves_the_image_reports_finite_bounded_figures_and_counts_its_lost_steps() {
    let task = Task::Combined;
    let world = WorldConfig::default();
    let cases = evaluation::test_cases(task, 7, 3);
    // Sideways at full speed while descending: the group leaves the image within seconds, and
    // near the ground its true image runs towards the horizon.
    let away = Task::combined_action_index(LateralMove::LeftFast, VerticalMove::Descend);
    let fly = |case| evaluation::run_case(task, world, case, &mut |_| away).unwrap();
    let lost: Vec<CaseResult> = cases.iter().map(fly).collect();
    let demonstrator = evaluation::demonstrator_flights(task, world, &cases).unwrap();

    let diagonal = world.camera.width.hypot(world.camera.height);
    for result in &lost {
        let counted = result.trajectory.iter().filter(|p| !p.in_view).count();
        assert_eq!(result.lost_steps, counted);
        assert!(result.lost_steps > result.steps / 2, "{} of {}", result.lost_steps, result.steps);
        assert_eq!(result.errors, ErrorSteps::InView);
        result.check(task, &result.case).unwrap();
        // On an in-view step the UAV's centre (tilt at most 12°, inside the 30° half field of
        // view) and the group's centre (inside the hull of three in-image points) are in the
        // image, and so is every UGV: the errors cannot exceed what the image can show.
        for point in result.trajectory.iter().filter(|p| p.in_view) {
            let step = abs_core::metrics::StepMetrics::of_point(point);
            let worst = point.ra_i.max(diagonal - point.ra_i).powi(2);
            assert!(step.distance_error <= diagonal, "{point:?}");
            assert!(step.radius_error <= worst, "{point:?}");
        }
        let distance = result.distance_error.unwrap();
        let radius = result.radius_error.unwrap();
        let ra_i = result.trajectory[0].ra_i;
        let worst_radius = ra_i.max(diagonal - ra_i).powi(2);
        assert!(distance.mean.is_finite() && distance.mean <= diagonal, "{distance:?}");
        assert!(radius.mean.is_finite() && radius.mean <= worst_radius, "{radius:?}");
        // Over every step the same flight's errors leave the image far behind.
        let every = result.clone().measured_over(ErrorSteps::AllSteps);
        assert_eq!(every.lost_steps, result.lost_steps);
        assert!(every.radius_error.unwrap().mean > worst_radius, "{:?}", every.radius_error);
        every.check(task, &every.case).unwrap();
    }

    let baseline = Baseline::of(&demonstrator, ErrorSteps::InView);
    let demo_row = protocol::row(task, "demonstrator", None, None, &demonstrator, &baseline);
    let row = protocol::row(task, "irl", None, Some("away".into()), &lost, &baseline);
    let lost_steps: usize = lost.iter().map(|r| r.lost_steps).sum();
    assert_eq!(row.lost_steps, lost_steps);
    assert_eq!(row.steps, lost.iter().map(|r| r.steps).sum::<usize>());
    assert!((row.lost_rate() - (1.0 - row.in_view_rate)).abs() < 1e-12);
    assert!(row.significant_lost && row.p_lost < 1e-6, "{}", row.p_lost);
    assert!(row.distance_error.unwrap().mean <= diagonal);
    let tail = protocol::tail_row(task, "irl", None, Some("away".into()), &lost);
    assert_eq!(tail.lost_steps, lost_steps);
    assert_eq!(tail.lost_cases, 0);
    assert!(tail.distance_error.worst <= diagonal);
    let across = protocol::across_seeds(&[(1, vec![demo_row.clone(), row.clone()])]);
    assert_eq!(across[1].marked_seeds, [1]);
    assert!(across[0].marked_seeds.is_empty());
    let summary = evaluation::summarise(&lost, ErrorSteps::InView);
    assert_eq!(summary.lost_steps, lost_steps);

    // Every figure of every report is a finite number within the image's bounds.
    let mut all = Vec::new();
    numbers(&serde_json::to_value(&row).unwrap(), "row", &mut all);
    numbers(&serde_json::to_value(&tail).unwrap(), "tail", &mut all);
    numbers(&serde_json::to_value(&across).unwrap(), "across", &mut all);
    numbers(&serde_json::to_value(&summary).unwrap(), "summary", &mut all);
    for (path, value) in &all {
        assert!(value.is_finite(), "{path} = {value}");
        if path.contains("radius_error") && !path.ends_with(".seeds") {
            assert!(*value <= diagonal * diagonal, "{path} = {value}");
        } else if path.contains("distance_error") && !path.ends_with(".seeds") {
            assert!(*value <= diagonal, "{path} = {value}");
        }
    }

    // A flight lost from its first step has no error to report, and says so.
    let case = lost[0].case;
    let gone: Vec<_> = lost[0].trajectory.iter().copied().filter(|p| !p.in_view).collect();
    let result = CaseResult::of(case, gone);
    assert_eq!((result.distance_error, result.radius_error), (None, None));
    assert_eq!(result.lost_steps, result.steps);
    assert_eq!(result.in_view_rate, 0.0);
    result.check(task, &case).unwrap();
    let tail = protocol::tail_row(task, "irl", None, Some("gone".into()), &[result]);
    assert_eq!(tail.lost_cases, 1);
}

#[test]
fn the_two_proportion_test_matches_reference_values() {
    // 10 of 100 against 20 of 100: z = −1.980, two-sided p = 0.0477 (the normal table).
    let p = evaluation::two_proportion_p_value(10, 100, 20, 100);
    assert!((p - 0.047_7).abs() < 2e-4, "{p}");
    assert_eq!(evaluation::two_proportion_p_value(0, 500, 0, 700), 1.0);
    assert_eq!(evaluation::two_proportion_p_value(3, 0, 1, 10), 1.0);
    assert!(evaluation::two_proportion_p_value(50, 100, 50, 100) > 0.999);
    // erfc against tabulated values.
    for (x, want) in [(0.0, 1.0), (0.5, 0.479_500_122), (1.0, 0.157_299_207), (2.0, 0.004_677_735)]
    {
        assert!((evaluation::erfc(x) - want).abs() < 1e-7 * want.max(1e-3), "erfc({x})");
        assert!((evaluation::erfc(-x) - (2.0 - want)).abs() < 1e-7, "erfc(−{x})");
    }
}
