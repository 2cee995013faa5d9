//! The `abs` binary run as a process: demo generate / stats / convert, bad input, the bundled
//! data and the simulator benchmark.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use abs_core::Task;
use serde_json::Value;

fn abs(arguments: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_abs")).args(arguments).output().expect("the abs binary runs")
}

fn stdout_of(output: &Output) -> String {
    assert!(
        output.status.success(),
        "abs failed: {}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8(output.stdout.clone()).expect("utf-8 output")
}

fn stderr_of_failure(output: &Output) -> String {
    assert!(!output.status.success(), "abs should have failed");
    String::from_utf8(output.stderr.clone()).expect("utf-8 output")
}

/// A fresh directory under the system's temporary directory.
fn scratch(name: &str) -> PathBuf {
    let directory = std::env::temp_dir().join(format!("abs-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&directory);
    std::fs::create_dir_all(&directory).expect("scratch directory");
    directory
}

fn path(directory: &Path, file: &str) -> String {
    directory.join(file).to_string_lossy().into_owned()
}

/// `--skill` flies a level's pilot and names the set after it; `--demonstrator` sets fields
/// over the level's, and a bad one is refused naming it, with no file written.
#[test]
fn generate_takes_a_skill_level_and_checked_settings() {
    let directory = scratch("skill");
    let file = path(&directory, "combined.json");
    let generate = |extra: &[&str]| {
        let mut arguments = vec![
            "demo",
            "generate",
            "--task",
            "combined",
            "--episodes",
            "2",
            "--seed",
            "4",
            "--out",
            &file,
        ];
        arguments.extend_from_slice(extra);
        abs(&arguments)
    };
    stdout_of(&generate(&["--skill", "human"]));
    let written: Value = serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
    assert_eq!(written["name"], "combined-synthetic-human-seed4");
    let human = std::fs::read(&file).unwrap();
    stdout_of(&generate(&[
        "--skill",
        "expert",
        "--demonstrator",
        r#"{"divided_attention": 0.6, "extra_delay_probability": 0.2, "late_press_probability": 0.04, "wrong_press_probability": 0.015}"#,
    ]));
    let rebuilt: Value = serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
    let human: Value = serde_json::from_slice(&human).unwrap();
    assert_eq!(
        rebuilt["episodes"], human["episodes"],
        "the expert with the human's slips flies the human"
    );
    std::fs::remove_file(&file).unwrap();
    for (extra, says) in [
        (vec!["--skill", "ace"], "expert, human or novice"),
        (
            vec!["--demonstrator", r#"{"divided_attention": 3}"#],
            "demonstrator.divided_attention must be 0 to 1",
        ),
        (vec!["--demonstrator", "{nope"], "--demonstrator: not JSON"),
    ] {
        let error = stderr_of_failure(&generate(&extra));
        assert!(error.contains(says), "{extra:?}: {error}");
        assert!(!Path::new(&file).exists(), "{extra:?} wrote a file");
    }
}

#[test]
fn generate_then_stats_agree_in_every_format() {
    let directory = scratch("formats");
    let mut reference: Option<Value> = None;
    for extension in ["json", "csv", "npz"] {
        let file = path(&directory, &format!("descend.{extension}"));
        let generated: Value = serde_json::from_str(&stdout_of(&abs(&[
            "demo",
            "generate",
            "--task",
            "descend",
            "--episodes",
            "3",
            "--seed",
            "5",
            "--out",
            &file,
        ])))
        .unwrap();
        let mut arguments = vec!["demo", "stats", file.as_str(), "--json"];
        if extension != "json" {
            arguments.extend(["--task", "descend"]);
        }
        let stats: Value = serde_json::from_str(&stdout_of(&abs(&arguments))).unwrap();
        assert_eq!(stats, generated, "{extension}");
        assert_eq!(stats["task"], "descend");
        assert_eq!(stats["episodes"], 3);
        assert_eq!(stats["steps"], 3 * 132);
        for key in ["distance_error", "radius_error"] {
            assert!(stats[key]["mean"].as_f64().unwrap() > 0.0, "{key}: {stats}");
            assert!(stats[key]["std"].as_f64().unwrap() > 0.0, "{key}: {stats}");
        }
        assert!(stats["in_view_rate"].as_f64().unwrap() >= 0.99);
        match &reference {
            None => reference = Some(stats),
            Some(first) => assert_eq!(&stats, first, "same seed, same set, whatever the format"),
        }
    }
}

#[test]
fn the_task_comes_from_the_file_or_the_flag_and_must_agree() {
    let directory = scratch("task");
    let json = path(&directory, "climb.json");
    let csv = path(&directory, "climb.csv");
    stdout_of(&abs(&[
        "demo",
        "generate",
        "--task",
        "climb",
        "--episodes",
        "1",
        "--seed",
        "1",
        "--out",
        &json,
    ]));
    stdout_of(&abs(&["demo", "convert", &json, &csv]));
    let error = stderr_of_failure(&abs(&["demo", "stats", &json, "--task", "descend", "--json"]));
    assert!(
        error.contains("the file is a climb demonstration, but descend was given as its task"),
        "{error}"
    );
    let error = stderr_of_failure(&abs(&["demo", "stats", &csv, "--json"]));
    assert!(error.contains("this format does not record the task"), "{error}");
    let stats: Value = serde_json::from_str(&stdout_of(&abs(&[
        "demo", "stats", &csv, "--task", "climb", "--json",
    ])))
    .unwrap();
    assert_eq!(stats["task"], "climb");
    let error = stderr_of_failure(&abs(&["demo", "stats", &csv, "--task", "hover"]));
    assert!(error.contains("unknown task \"hover\""), "{error}");
}

#[test]
fn bad_files_are_reported_with_their_episode_and_step() {
    let directory = scratch("bad");
    let file = path(&directory, "bad.json");
    std::fs::write(
        &file,
        r#"{"task": "climb", "episodes": [{"states": [[90, 91], [90, 92]], "actions": [0, 7]}]}"#,
    )
    .unwrap();
    let error = stderr_of_failure(&abs(&["demo", "stats", &file]));
    assert!(
        error.contains("episode 0, step 1: action 7 is outside climb's action table (0 to 2)"),
        "{error}"
    );
    let error = stderr_of_failure(&abs(&["demo", "stats", &path(&directory, "missing.json")]));
    assert!(error.contains("cannot read"), "{error}");
    let error = stderr_of_failure(&abs(&[
        "demo",
        "generate",
        "--task",
        "climb",
        "--episodes",
        "1",
        "--seed",
        "1",
        "--out",
        &path(&directory, "x.parquet"),
    ]));
    assert!(error.contains("unsupported format \"parquet\""), "{error}");
}

#[test]
fn generation_does_not_depend_on_the_thread_count() {
    let directory = scratch("threads");
    let one = path(&directory, "one.npz");
    let two = path(&directory, "two.npz");
    for (file, threads) in [(&one, "1"), (&two, "2")] {
        stdout_of(&abs(&[
            "demo",
            "generate",
            "--task",
            "combined",
            "--episodes",
            "4",
            "--seed",
            "9",
            "--out",
            file,
            "--threads",
            threads,
        ]));
    }
    assert_eq!(std::fs::read(&one).unwrap(), std::fs::read(&two).unwrap());
}

/// The bundled sets are exactly what docs/data.md's commands make, with the paper's sizes.
#[test]
fn bundled_data_is_reproducible_and_has_the_papers_sizes() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../data");
    let directory = scratch("bundled");
    let paper = [
        ("fixed-altitude", 23, 6742),
        ("climb", 21, 2520),
        ("descend", 24, 3164),
        ("combined", 20, 2613),
    ];
    for (task, episodes, paper_steps) in paper {
        let bundled = data.join(format!("{task}.json"));
        let regenerated = path(&directory, &format!("{task}.json"));
        let stats: Value = serde_json::from_str(&stdout_of(&abs(&[
            "demo",
            "generate",
            "--task",
            task,
            "--episodes",
            &episodes.to_string(),
            "--seed",
            "2018",
            "--out",
            &regenerated,
        ])))
        .unwrap();
        assert!(
            std::fs::read(&bundled).unwrap() == std::fs::read(&regenerated).unwrap(),
            "data/{task}.json differs from what the simulator makes now: regenerate it as docs/data.md says"
        );
        assert_eq!(stats["episodes"], episodes);
        let steps = stats["steps"].as_f64().unwrap();
        assert!((steps / paper_steps as f64 - 1.0).abs() <= 0.2, "{task}: {steps} steps");
        assert!(stats["in_view_rate"].as_f64().unwrap() >= 0.99, "{task}: {stats}");
    }
}

#[test]
fn bench_sim_prints_one_json_line_per_task() {
    let output = stdout_of(&abs(&["bench", "sim", "--steps", "300", "--repeats", "1"]));
    let names: Vec<String> = output
        .lines()
        .map(|line| {
            let value: Value = serde_json::from_str(line).unwrap();
            assert!(value["per_second"].as_f64().unwrap() > 0.0, "{value}");
            value["name"].as_str().unwrap().to_owned()
        })
        .collect();
    assert_eq!(
        names,
        ["sim/step/fixed-altitude", "sim/step/climb", "sim/step/descend", "sim/step/combined"]
    );
}

#[test]
fn train_then_evaluate_a_policy() {
    let directory = scratch("train");
    let config = directory.join("config.toml");
    std::fs::write(
        &config,
        "irl_iterations = 2\ndqn_episodes = 3\nmonte_carlo_episodes = 2\nhidden = [16, 8]\n",
    )
    .unwrap();
    let out = path(&directory, "run");
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/climb.json");
    let data = data.to_string_lossy();
    stdout_of(&abs(&[
        "train",
        "--method",
        "irl",
        "--task",
        "climb",
        "--demos",
        &data,
        "--config",
        &config.to_string_lossy(),
        "--out",
        &out,
    ]));
    let record: Value =
        serde_json::from_slice(&std::fs::read(directory.join("run/experiment.json")).unwrap())
            .unwrap();
    assert_eq!(record["iterations"].as_array().unwrap().len(), 3);
    assert_eq!(record["config"]["hidden"], serde_json::json!([16, 8]));
    // How the loop converged, from the iterations it records.
    let convergence = &record["convergence"];
    assert_eq!(convergence["iterations"], 2, "{convergence}");
    assert_eq!(convergence["t_final"], record["iterations"][2]["t"], "{convergence}");
    assert!(convergence["in_view"].as_u64().unwrap() <= 2, "{convergence}");
    assert_eq!(record["config"]["lost_reward"], "linear");
    let policy = path(&directory, "run/policy.safetensors");
    let metrics: Value = serde_json::from_str(&stdout_of(&abs(&[
        "evaluate", "--policy", &policy, "--task", "climb", "--seed", "4", "--json",
    ])))
    .unwrap();
    assert_eq!(metrics["steps"], 120);
    for key in ["distance_error", "radius_error"] {
        assert!(metrics[key]["mean"].as_f64().unwrap() >= 0.0, "{metrics}");
    }
    assert!(metrics["in_view_rate"].as_f64().is_some());
    // Sub-task demonstrations in CSV and NPZ, tasks given by prefix, for abs.
    let data_directory = Path::new(env!("CARGO_MANIFEST_DIR")).join("../data");
    let fixed_csv = path(&directory, "fixed.csv");
    let climb_npz = path(&directory, "climb.npz");
    stdout_of(&abs(&[
        "demo",
        "convert",
        &data_directory.join("fixed-altitude.json").to_string_lossy(),
        &fixed_csv,
    ]));
    stdout_of(&abs(&["demo", "convert", &data, &climb_npz]));
    stdout_of(&abs(&[
        "train",
        "--method",
        "abs",
        "--task",
        "combined",
        "--demos",
        &format!("fixed-altitude:{fixed_csv}"),
        &format!("climb:{climb_npz}"),
        "--config",
        &config.to_string_lossy(),
        "--out",
        &path(&directory, "abs"),
    ]));
    assert!(directory.join("abs/policy.safetensors").is_file());
    let error = stderr_of_failure(&abs(&["evaluate", "--policy", &policy, "--task", "descend"]));
    assert!(error.contains("the policy flies climb, but --task is descend"), "{error}");
    std::fs::write(&config, "irl_iterations = 2\niterations = 9\n").unwrap();
    let error = stderr_of_failure(&abs(&[
        "train",
        "--method",
        "irl",
        "--task",
        "climb",
        "--demos",
        &data,
        "--config",
        &config.to_string_lossy(),
        "--out",
        &out,
    ]));
    assert!(error.contains("unknown field `iterations`"), "{error}");
}

/// The protocol at its smallest: one iteration of two DQN episodes, one rollout.
const TINY_PROTOCOL: [&str; 8] = [
    "--primitive-iterations",
    "1",
    "--combined-iterations",
    "1",
    "--dqn-episodes",
    "2",
    "--monte-carlo-episodes",
    "1",
];

#[test]
fn a_tiny_reproduction_writes_tables_policies_and_plots() {
    let directory = scratch("reproduce");
    let out = path(&directory, "out");
    let stdout = stdout_of(&abs(&[&["reproduce", "--out", &out], &TINY_PROTOCOL[..]].concat()));
    assert!(stdout.contains("Table II") && stdout.contains("Table III"), "{stdout}");
    let results: Value =
        serde_json::from_slice(&std::fs::read(directory.join("out/results.json")).unwrap())
            .unwrap();
    assert!(results["wall_seconds"].as_f64().unwrap() > 0.0);
    let table2 = results["table2"].as_array().unwrap();
    let table3 = results["table3"].as_array().unwrap();
    for task in ["fixed-altitude", "climb", "descend"] {
        let agents: Vec<&str> = table2
            .iter()
            .filter(|row| row["task"] == task)
            .map(|row| row["agent"].as_str().unwrap())
            .collect();
        assert_eq!(agents.len(), 3, "{task}: {agents:?}");
        for agent in ["demonstrator", "irl", "bc"] {
            assert!(agents.contains(&agent), "{task}: {agents:?}");
        }
    }
    let fusions: Vec<&str> = table3.iter().filter_map(|row| row["fusion"].as_str()).collect();
    assert_eq!(fusions.len(), 2);
    assert!(fusions.contains(&"mean") && fusions.contains(&"block"));
    for row in table2.iter().chain(table3) {
        // Errors over the in-view steps (by default), none only where every step was lost.
        assert_eq!(row["errors"], "in-view", "{row}");
        let (lost, steps) = (row["lost_steps"].as_u64().unwrap(), row["steps"].as_u64().unwrap());
        assert!(steps > 0 && lost <= steps, "{row}");
        for key in ["distance_error", "radius_error"] {
            if row[key].is_null() {
                assert_eq!(lost, steps, "{row}");
            } else {
                assert!(row[key]["mean"].is_number() && row[key]["std"].is_number(), "{row}");
            }
        }
        let p_lost = row["p_lost"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&p_lost), "{row}");
        assert_eq!(row["significant_lost"], p_lost < 0.05, "{row}");
        assert!(
            row["in_view_rate"].is_number() && row["significant_distance"].is_boolean(),
            "{row}"
        );
    }
    assert_eq!(results["protocol"]["errors"], "in-view");
    for file in [
        "report.md",
        "policies/abs.safetensors",
        "policies/abs-block.safetensors",
        "policies/irl-combined.safetensors",
        "policies/irl-climb.safetensors",
        "plots/t-per-iteration.svg",
        "plots/fig5-combined.svg",
        "plots/distance-errors.svg",
    ] {
        assert!(directory.join("out").join(file).is_file(), "{file} missing");
    }
    let svg = std::fs::read_to_string(directory.join("out/plots/fig5-combined.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("<circle"), "{svg}");
    // The tail: every agent of every task on 50 further cases.
    let tail = results["tail"].as_array().unwrap();
    assert_eq!(tail.len(), table2.len() + table3.len());
    for row in tail {
        assert_eq!(row["cases"], 50, "{row}");
        for key in ["distance_error", "radius_error"] {
            let (median, p90, worst) = (
                row[key]["median"].as_f64().unwrap(),
                row[key]["p90"].as_f64().unwrap(),
                row[key]["worst"].as_f64().unwrap(),
            );
            assert!(0.0 <= median && median <= p90 && p90 <= worst, "{row}");
        }
        let rate = row["in_view_rate"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&rate) && row["worst_in_view_rate"].as_f64().unwrap() <= rate);
    }
    assert_eq!(results["seeds"], serde_json::json!([1]));
    // Every iteration names what computed it, and each run how its loop converged: the counts
    // agree with its iterations' own figures.
    for run in results["runs"].as_array().unwrap().iter().filter(|r| r["method"] != "bc") {
        let iterations = run["iterations"].as_array().unwrap();
        for iteration in iterations {
            assert_eq!(iteration["backend"], "native", "{run}");
            assert!(
                ["avx512", "avx2", "portable"].contains(&iteration["kernel"].as_str().unwrap())
            );
        }
        let convergence = &run["convergence"];
        assert_eq!(convergence["iterations"], iterations.len() as u64 - 1, "{run}");
        let kept = iterations.iter().filter(|i| i["in_view"] == true).count();
        assert_eq!(convergence["in_view"], kept as u64, "{run}");
        let last = iterations.last().unwrap();
        assert_eq!(convergence["t_final"], last["t"], "{run}");
        assert_eq!(convergence["distance_final"], last["distance"], "{run}");
        assert!(iterations[0]["in_view"].is_null(), "π⁽⁰⁾ is not learned: {run}");
    }
    assert_eq!(results["across_seeds"].as_array().unwrap().len(), tail.len());
    let report = std::fs::read_to_string(directory.join("out/report.md")).unwrap();
    assert!(report.contains("The tail: 50 further test cases per task"), "{report}");
    assert!(report.contains("| lost steps |") && report.contains("with every UGV in view"));
    assert!(
        report.contains("| run | iterations | in view | collapses | lost rewarded |"),
        "{report}"
    );
}

#[test]
fn a_reproduction_over_seeds_reports_each_seed_and_the_table_across_them() {
    let directory = scratch("reproduce-seeds");
    let out = path(&directory, "out");
    // The old definition on request: errors over every step.
    let mut arguments = vec!["reproduce", "--out", &out, "--seeds", "3,7", "--errors", "all-steps"];
    arguments.extend(TINY_PROTOCOL);
    // The apprenticeship runs with another selection rule.
    arguments.extend(["--selection", "worst-kind"]);
    let stdout = stdout_of(&abs(&arguments));
    assert!(
        stdout.contains("Seed 3") && stdout.contains("Seed 7") && stdout.contains("Across seeds")
    );
    let results: Value =
        serde_json::from_slice(&std::fs::read(directory.join("out/results.json")).unwrap())
            .unwrap();
    assert_eq!(results["seeds"], serde_json::json!([3, 7]));
    assert_eq!(results["protocol"]["errors"], "all-steps");
    assert_eq!(results["protocol"]["selection"], "worst-kind");
    let across = results["across_seeds"].as_array().unwrap();
    for seed in ["3", "7"] {
        let by_seed = &results["by_seed"][seed];
        assert_eq!(by_seed["table3"].as_array().unwrap().len(), 5, "{seed}");
        for row in by_seed["table3"].as_array().unwrap() {
            // Every step counts, so every row has its errors.
            assert_eq!(row["errors"], "all-steps", "{row}");
            assert!(row["distance_error"]["mean"].is_number(), "{row}");
        }
        assert_eq!(by_seed["tail"].as_array().unwrap().len(), across.len());
        for file in [
            "report.md",
            "results.json",
            "policies/abs-block.safetensors",
            "plots/fig5-combined.svg",
        ] {
            assert!(
                directory.join("out").join(format!("seed-{seed}")).join(file).is_file(),
                "{seed}: {file}"
            );
        }
    }
    // Each across-seed row: the mean and sd of the per-seed means, and per seed the ratio to
    // that seed's demonstrator.
    for row in across {
        let per_seed = row["per_seed"].as_array().unwrap();
        assert_eq!(per_seed.len(), 2, "{row}");
        let values: Vec<f64> =
            per_seed.iter().map(|s| s["distance_error"].as_f64().unwrap()).collect();
        let mean = (values[0] + values[1]) / 2.0;
        assert!((row["distance_error"]["mean"].as_f64().unwrap() - mean).abs() < 1e-9, "{row}");
        let sd = (values[0] - values[1]).abs() / 2f64.sqrt();
        assert!((row["distance_error"]["std"].as_f64().unwrap() - sd).abs() < 1e-9, "{row}");
        for figures in per_seed {
            let seed = figures["seed"].to_string();
            let tables = &results["by_seed"][&seed];
            let demo = tables["table2"]
                .as_array()
                .unwrap()
                .iter()
                .chain(tables["table3"].as_array().unwrap())
                .find(|r| r["task"] == row["task"] && r["agent"] == "demonstrator")
                .unwrap();
            let expected = figures["distance_error"].as_f64().unwrap()
                / demo["distance_error"]["mean"].as_f64().unwrap();
            assert!((figures["distance_ratio"].as_f64().unwrap() - expected).abs() < 1e-9);
        }
        if row["agent"] == "demonstrator" {
            assert_eq!(row["distance_ratio"]["mean"], 1.0);
            assert_eq!(row["distance_ratio"]["median"], 1.0);
        }
        // The seeds that lost the UGVs on more than 1% of their steps are named.
        for figures in per_seed {
            let marked = figures["lost_rate"].as_f64().unwrap() > 0.01;
            assert_eq!(figures["marked"], marked, "{figures}");
            let named = row["marked_seeds"].as_array().unwrap().contains(&figures["seed"]);
            assert_eq!(named, marked, "{row}");
        }
    }
    let report = std::fs::read_to_string(directory.join("out/report.md")).unwrap();
    assert!(report.contains("## Across seeds") && report.contains("## Seed 7"), "{report}");
    assert!(report.contains("over every step of the test cases, lost ones included"), "{report}");
    // The loop's convergence across the seeds: one row per apprenticeship run, one column a seed.
    assert!(
        report.contains(
            "| run | lowest share in view | collapses | seeds paid for losing | seed 3 | seed 7 |"
        ),
        "{report}"
    );
    // Each row from its runs' own figures: the lowest share, the collapses in all, the seeds
    // paid for losing, then per seed the iterations in view of those learned / the collapses.
    for run in
        results["by_seed"]["3"]["runs"].as_array().unwrap().iter().filter(|r| r["method"] != "bc")
    {
        let name = run["name"].as_str().unwrap();
        let of = |seed: &str| {
            results["by_seed"][seed]["runs"]
                .as_array()
                .unwrap()
                .iter()
                .find(|r| r["name"] == name)
                .unwrap()["convergence"]
                .clone()
        };
        let (three, seven) = (of("3"), of("7"));
        let number = |c: &Value, key: &str| c[key].as_u64().unwrap();
        let lowest =
            three["in_view_share"].as_f64().unwrap().min(seven["in_view_share"].as_f64().unwrap());
        let paid = [&three, &seven].iter().filter(|c| number(c, "lost_rewarded") > 0).count();
        let cell = |c: &Value| {
            format!(
                " {} of {} / {} |",
                number(c, "in_view"),
                number(c, "iterations"),
                number(c, "collapses")
            )
        };
        let row = format!(
            "\n| {name} | {:.0}% | {} | {paid} of 2 |{}{}\n",
            lowest * 100.0,
            number(&three, "collapses") + number(&seven, "collapses"),
            cell(&three),
            cell(&seven)
        );
        assert!(report.contains(&row), "{row} in {report}");
    }
    // Seeds differ, so do their test cases and results.
    assert_ne!(results["by_seed"]["3"]["table2"], results["by_seed"]["7"]["table2"]);
    let twice = stderr_of_failure(&abs(&["reproduce", "--out", &out, "--seeds", "3,3"]));
    assert!(twice.contains("listed twice"), "{twice}");
    let unknown = stderr_of_failure(&abs(&["reproduce", "--out", &out, "--selection", "best"]));
    assert!(unknown.contains("\"best\" is not one of closest, ensemble, worst-kind"), "{unknown}");
}

#[test]
fn a_kernel_the_processor_cannot_run_or_nobody_knows_stops_a_command_at_once() {
    let output = Command::new(env!("CARGO_BIN_EXE_abs"))
        .args(["demo", "stats", "nothing.json"])
        .env("ABS_KERNEL", "sse9")
        .output()
        .unwrap();
    assert_eq!(output.status.code(), Some(2));
    let error = String::from_utf8_lossy(&output.stderr);
    assert!(error.contains("ABS_KERNEL=\"sse9\" names no kernel"), "{error}");
    let data = format!("{}/../data/climb.json", env!("CARGO_MANIFEST_DIR"));
    for kernel in ["portable", "auto", " Portable "] {
        let output = Command::new(env!("CARGO_BIN_EXE_abs"))
            .args(["demo", "stats", &data])
            .env("ABS_KERNEL", kernel)
            .output()
            .unwrap();
        assert!(output.status.success(), "{kernel}: {}", String::from_utf8_lossy(&output.stderr));
    }
    // Every kernel this processor runs, runs; one it lacks stops the command with the reason,
    // never with an illegal instruction.
    for kernel in abs_core::learner::Kernel::ALL {
        let output = Command::new(env!("CARGO_BIN_EXE_abs"))
            .args(["bench", "learner", "--updates", "20", "--repeats", "1"])
            .env("ABS_KERNEL", kernel.name())
            .output()
            .unwrap();
        let error = String::from_utf8_lossy(&output.stderr);
        if kernel.available() {
            assert!(output.status.success(), "{kernel}: {error}");
            let printed = String::from_utf8_lossy(&output.stdout);
            assert!(printed.contains(&format!("\"kernel\":\"{}\"", kernel.name())), "{printed}");
            // Each network's roofline: the FLOPs of one update, the rate they make, and the
            // share of the FMA peak measured in the same run.
            for line in printed.lines() {
                let line: Value = serde_json::from_str(line).unwrap();
                if line["name"] == "policy/act/6-300-300-24" {
                    // A deployed policy's step, alone and as the ensemble of three.
                    let one = line["one_network_us"].as_f64().unwrap();
                    let three = line["ensemble_of_3_us"].as_f64().unwrap();
                    assert!(one > 0.0 && three > 0.0, "{line}");
                    continue;
                }
                let flops = line["flops_per_update"].as_f64().unwrap();
                let gflops = line["gflops"].as_f64().unwrap();
                let peak = line["peak_gflops"].as_f64().unwrap();
                assert!(flops > 1e5 && peak > 0.0, "{line}");
                // per_second is rounded to a whole update, gflops to 0.01.
                let per_second = line["per_second"].as_f64().unwrap();
                let (low, high) =
                    ((per_second - 0.5) * flops / 1e9, (per_second + 0.5) * flops / 1e9);
                assert!(low - 0.006 <= gflops && gflops <= high + 0.006, "{line}");
                let fraction = line["peak_fraction"].as_f64().unwrap();
                // peak_fraction is rounded to 0.001, gflops and peak_gflops to 0.01.
                let tolerance = 0.001 + 0.006 * (1.0 + fraction) / peak;
                assert!((fraction - gflops / peak).abs() <= tolerance, "{line}");
            }
        } else {
            assert_eq!(output.status.code(), Some(2), "{kernel}: {error}");
            assert!(error.contains("lacks"), "{kernel}: {error}");
        }
    }
}

#[test]
fn evaluate_flies_the_demonstrator_on_any_case_with_the_same_json_as_a_policy() {
    use abs_core::evaluation::{TestCase, demonstrator_agent, evaluation_seed, run_case};
    let flown = |extra: &[&str]| -> Value {
        let mut arguments = vec![
            "evaluate",
            "--agent",
            "demonstrator",
            "--task",
            "combined",
            "--sequence",
            "2,1,4,3",
            "--seed",
            "11",
            "--json",
        ];
        arguments.extend(extra);
        serde_json::from_str(&stdout_of(&abs(&arguments))).unwrap()
    };
    let printed = flown(&[]);
    // The same case flown here through the library the service's evaluations use.
    let world = abs_core::sim::WorldConfig::default();
    let case = TestCase { seed: evaluation_seed(11), sequence: Some([2, 1, 4, 3]) };
    let mut pilot = demonstrator_agent(Task::Combined, &world, &case);
    let expected = run_case(Task::Combined, world, &case, &mut pilot).unwrap();
    assert_eq!(printed["steps"], expected.steps);
    assert_eq!(printed["distance_error"]["mean"], expected.distance_error.unwrap().mean);
    assert_eq!(printed["radius_error"]["std"], expected.radius_error.unwrap().std);
    assert_eq!(printed["in_view_rate"], expected.in_view_rate);
    assert_eq!(printed["lost_steps"], expected.lost_steps);
    assert_eq!(printed["errors"], "in-view");
    let keys: Vec<&String> = printed.as_object().unwrap().keys().collect();
    assert_eq!(
        keys,
        ["distance_error", "errors", "in_view_rate", "lost_steps", "radius_error", "steps"]
    );
    // --errors all-steps: the same flight, its errors over every step.
    let all = flown(&["--errors", "all-steps"]);
    let expected_all = expected.measured_over(abs_core::evaluation::ErrorSteps::AllSteps);
    assert_eq!(all["errors"], "all-steps");
    assert_eq!(all["distance_error"]["mean"], expected_all.distance_error.unwrap().mean);
    assert_eq!(all["lost_steps"], printed["lost_steps"]);
    let error = stderr_of_failure(&abs(&[
        "evaluate",
        "--agent",
        "demonstrator",
        "--task",
        "climb",
        "--errors",
        "visible",
    ]));
    assert!(error.contains("expected in-view or all-steps"), "{error}");
    let error = stderr_of_failure(&abs(&["evaluate", "--task", "climb"]));
    assert!(error.contains("--agent policy needs --policy"), "{error}");
    let error = stderr_of_failure(&abs(&[
        "evaluate",
        "--agent",
        "demonstrator",
        "--policy",
        "p",
        "--task",
        "climb",
    ]));
    assert!(error.contains("not demonstrator"), "{error}");
    // A case is checked by the same rule as the service's: the part that is wrong is named.
    let case = |task: &str, sequence: &str| {
        stderr_of_failure(&abs(&[
            "evaluate",
            "--agent",
            "demonstrator",
            "--task",
            task,
            "--sequence",
            sequence,
        ]))
    };
    let error = case("combined", "1,2,9,4");
    assert!(error.contains("--sequence[2]: pattern 9 is not one of 1"), "{error}");
    let error = case("combined", "1,3,1,3");
    assert!(error.contains("--sequence: sequence") && error.contains("half-spacing"), "{error}");
    let error = case("climb", "1,2,3,4");
    assert!(error.contains("combined task only"), "{error}");
}

/// The Python of the virtual environment with `imitation` that `.ci/run` makes, or
/// `ABS_IMITATION_PYTHON`.
fn imitation_python() -> Option<PathBuf> {
    if let Ok(path) = std::env::var("ABS_IMITATION_PYTHON") {
        return Some(path.into());
    }
    let home = std::env::var("HOME").ok()?;
    let path = Path::new(&home).join(".cache/abs-imitation/bin/python");
    let ready = Command::new(&path)
        .args(["-c", "import imitation.data.serialize"])
        .output()
        .is_ok_and(|output| output.status.success());
    ready.then_some(path)
}

fn read_set(file: &str, task: Task) -> abs_core::demonstration::DemonstrationSet {
    use abs_core::demonstration::{Format, ReadOptions, read};
    let format = if file.ends_with(".npz") { Format::Npz } else { Format::Json };
    let options = ReadOptions { task: Some(task), ..ReadOptions::default() };
    read(format, &std::fs::read(file).unwrap(), &options).unwrap()
}

/// An exported `.npz` is what imitation's own `serialize.load` reads as the same episodes
/// (each with its final observation, its actions, an info per step, not terminal), and a set
/// written in imitation's flat layout by imitation's `Trajectory`s and NumPy reads here as
/// the same episodes.
#[test]
fn npz_files_cross_to_imitation_and_back_as_the_same_episodes() {
    let Some(python) = imitation_python() else {
        assert!(std::env::var("CI").is_err(), "CI must install imitation (see .ci/run)");
        eprintln!("skipped: no imitation (see .ci/run, or set ABS_IMITATION_PYTHON)");
        return;
    };
    let script = format!("{}/../scripts/imitation_check.py", env!("CARGO_MANIFEST_DIR"));
    let directory = scratch("imitation");
    let (json, npz) = (path(&directory, "climb.json"), path(&directory, "climb.npz"));
    for file in [&json, &npz] {
        let arguments = ["demo", "generate", "--task", "climb", "--episodes", "3", "--seed", "5"];
        stdout_of(&abs(&[&arguments[..], &["--out", file]].concat()));
    }
    let reference = read_set(&json, Task::Climb);
    let loaded = Command::new(&python).args([&script, "load", &npz]).output().unwrap();
    let loaded: Value = serde_json::from_str(&stdout_of(&loaded)).unwrap();
    let loaded = loaded.as_array().unwrap();
    assert_eq!(loaded.len(), reference.episodes.len());
    for (trajectory, episode) in loaded.iter().zip(&reference.episodes) {
        let obs: Vec<Vec<f64>> = serde_json::from_value(trajectory["obs"].clone()).unwrap();
        let acts: Vec<i64> = serde_json::from_value(trajectory["acts"].clone()).unwrap();
        assert_eq!(obs.len(), episode.actions.len() + 1, "with the final observation");
        assert_eq!(obs, episode.states);
        assert_eq!(acts, episode.actions);
        assert_eq!(trajectory["infos"], episode.actions.len());
        assert_eq!(trajectory["info_types"], serde_json::json!(["dict"]));
        assert_eq!(trajectory["terminal"], false);
    }

    let legacy = path(&directory, "legacy.npz");
    let episodes: Vec<Value> = reference
        .episodes
        .iter()
        .map(|e| serde_json::json!({"obs": e.states, "acts": e.actions}))
        .collect();
    let mut writer = Command::new(&python)
        .args([&script, "write", &legacy])
        .stdin(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    use std::io::Write as _;
    writer.stdin.take().unwrap().write_all(Value::from(episodes).to_string().as_bytes()).unwrap();
    assert!(writer.wait().unwrap().success());
    let back = read_set(&legacy, Task::Climb);
    assert_eq!(back.episodes.len(), reference.episodes.len());
    for (read_back, episode) in back.episodes.iter().zip(&reference.episodes) {
        assert_eq!(read_back.states, episode.states);
        assert_eq!(read_back.actions, episode.actions);
    }
}
