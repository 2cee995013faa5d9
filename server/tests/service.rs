//! End-to-end tests of the experiment service: the real `abs serve` and `abs worker` processes
//! on loopback, a real SQLite file or Postgres database, uploads in every format, comparisons
//! watched over SSE, and the lease promises under SIGKILL and SIGSTOP.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::io::{BufRead, BufReader};
use std::time::{Duration, Instant};

use abs_core::Task;
use abs_core::demonstration::{self, Format, ReadOptions};
use common::*;
use serde_json::{Value, json};

fn bundled(task: &str) -> demonstration::DemonstrationSet {
    let path = format!("{}/../data/{task}.json", env!("CARGO_MANIFEST_DIR"));
    demonstration::read(Format::Json, &std::fs::read(path).unwrap(), &ReadOptions::default())
        .unwrap()
}

/// A tiny configuration: the loop's shape (two candidates per iteration), seconds of work.
fn tiny() -> Value {
    json!({"irl_iterations": 2, "dqn_episodes": 2, "monte_carlo_episodes": 2, "hidden": [16, 16], "bc_epochs": 2, "candidates": 2})
}

/// Read an experiment's SSE stream until `until`; returns the event kinds seen, in order.
fn watch(
    coordinator: &Coordinator,
    id: &str,
    until: &str,
    timeout: Duration,
) -> std::thread::JoinHandle<Vec<String>> {
    let url = coordinator.url(&format!("/api/v1/experiments/{id}/events"));
    let until = until.to_owned();
    std::thread::spawn(move || {
        let response = agent().get(&url).header("accept", "text/event-stream").call().unwrap();
        assert_eq!(response.headers().get("content-type").unwrap(), "text/event-stream");
        let reader = BufReader::new(response.into_body().into_reader());
        let started = Instant::now();
        let mut kinds = Vec::new();
        let mut last_id = 0i64;
        for line in reader.lines() {
            let line = line.unwrap();
            if let Some(id) = line.strip_prefix("id: ") {
                let id: i64 = id.parse().unwrap();
                assert!(id > last_id, "event ids increase");
                last_id = id;
            }
            if let Some(kind) = line.strip_prefix("event: ") {
                kinds.push(kind.to_owned());
                if kind == until || kind == "failed" {
                    break;
                }
            }
            assert!(started.elapsed() < timeout, "no {until} event within {timeout:?}: {kinds:?}");
        }
        kinds
    })
}

fn comparison_end_to_end(database: &Database) {
    let coordinator = Coordinator::start(database, &Settings::default());
    let _a = coordinator.worker("worker-a");
    let _b = coordinator.worker("worker-b");
    let uploads = coordinator.url("/api/v1/demonstrations");

    // Each format: JSON, CSV and NPZ (with the task and name as query parameters).
    let combined = upload_bundled(&coordinator, "combined");
    let fixed = upload_bundled(&coordinator, "fixed-altitude");
    let csv = demonstration::write(Format::Csv, &bundled("climb")).unwrap();
    let climb = post(&format!("{uploads}?task=climb&name=climb-csv"), "text/csv", &csv);
    assert_eq!(climb.status, 201, "{}", String::from_utf8_lossy(&climb.body));
    assert_eq!(climb.json()["steps"], 2520);
    let npz = demonstration::write(Format::Npz, &bundled("descend")).unwrap();
    let descend =
        post(&format!("{uploads}?task=descend&name=descend-npz"), "application/octet-stream", &npz);
    assert_eq!(descend.status, 201, "{}", String::from_utf8_lossy(&descend.body));
    assert_eq!(descend.json()["task"], "descend");
    // The same content again: the same id, nothing new stored.
    let again =
        post(&format!("{uploads}?task=descend&name=descend-npz"), "application/octet-stream", &npz);
    assert_eq!(again.status, 200);
    assert_eq!(again.json()["id"], descend.json()["id"]);
    let listed = get(&uploads).json();
    assert_eq!(listed["items"].as_array().unwrap().len(), 4);
    // Paging.
    let first = get(&format!("{uploads}?page_size=3")).json();
    assert_eq!(first["items"].as_array().unwrap().len(), 3);
    let token = first["next_page_token"].as_str().unwrap();
    let second = get(&format!("{uploads}?page_size=3&page_token={token}")).json();
    assert_eq!(second["items"].as_array().unwrap().len(), 1);
    assert!(second.get("next_page_token").is_none());
    let episodes = get(&format!("{uploads}/{}/episodes", climb.json()["id"].as_str().unwrap()));
    assert_eq!(episodes.json()["episodes"].as_array().unwrap().len(), 21);

    // The selection that flies stratified rollouts, so that their μs travel the whole way.
    let mut config = tiny();
    config["selection"] = json!("worst-kind");
    let launched = post_json(
        &coordinator.url("/api/v1/comparisons"),
        &json!({
            "name": "e2e",
            "demonstrations": {
                "combined": [combined],
                "fixed-altitude": [fixed],
                "climb": [climb.json()["id"]],
                "descend": [descend.json()["id"]],
            },
            "seeds": [3],
            "bc": true,
            "config": config,
            "evaluation": {"cases": 2},
        }),
    );
    assert_eq!(launched.status, 201, "{}", String::from_utf8_lossy(&launched.body));
    let group = launched.json();
    let experiments: Vec<String> = group["experiments"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e.as_str().unwrap().to_owned())
        .collect();
    assert_eq!(experiments.len(), 4, "composite IRL, ABS with each fusion, BC");
    let watcher = watch(&coordinator, &experiments[1], "succeeded", Duration::from_secs(300));

    let comparison_url =
        coordinator.url(&format!("/api/v1/comparisons/{}", group["id"].as_str().unwrap()));
    let comparison = wait_for(Duration::from_secs(300), "the comparison", || {
        let comparison = get(&comparison_url).json();
        assert_ne!(comparison["status"], "failed", "{comparison:#}");
        (comparison["status"] == "succeeded"
            && !comparison["table3"].as_array().unwrap().is_empty())
        .then_some(comparison)
    });
    let kinds = watcher.join().unwrap();
    assert!(kinds.contains(&"iteration".to_owned()), "{kinds:?}");
    assert_eq!(kinds.first().map(String::as_str), Some("created"));
    assert_eq!(kinds.last().map(String::as_str), Some("succeeded"));

    let rows = comparison["table3"].as_array().unwrap();
    let agents: Vec<String> = rows
        .iter()
        .map(|r| {
            format!(
                "{}{}",
                r["agent"].as_str().unwrap(),
                r["fusion"].as_str().map(|f| format!("-{f}")).unwrap_or_default()
            )
        })
        .collect();
    for agent in ["demonstrator", "irl", "abs-mean", "abs-block", "bc"] {
        assert!(agents.contains(&agent.to_owned()), "table III has {agent}: {agents:?}");
    }
    for row in rows {
        assert!(row["in_view_rate"].as_f64().unwrap() >= 0.0);
        assert!(row["distance_error"]["mean"].as_f64().unwrap().is_finite());
        assert!(row["significant_distance"].is_boolean());
        assert!(row["lost_steps"].as_u64().unwrap() <= row["steps"].as_u64().unwrap());
        assert!(row["significant_lost"].is_boolean() && row["p_lost"].is_number(), "{row}");
    }

    // The selected policy downloads as safetensors for the combined task.
    let policy = get(&coordinator.url(&format!("/api/v1/experiments/{}/policy", experiments[1])));
    assert_eq!(policy.status, 200);
    let loaded = abs_core::policy::Policy::from_safetensors(&policy.body).unwrap();
    assert_eq!(loaded.task, Task::Combined);

    // The service's composite IRL run equals the same run in process, bit for bit.
    let irl = get(&coordinator.url(&format!("/api/v1/experiments/{}", experiments[0]))).json();
    assert_eq!(irl["role"], "irl");
    assert_iterations_once(&irl);
    let config: abs_core::experiment::ExperimentConfig = serde_json::from_value(config).unwrap();
    let set = bundled("combined");
    let local = abs_core::experiment::run(
        abs_core::experiment::Method::Irl,
        Task::Combined,
        &[&set],
        &config,
        3,
        &mut |_| {},
    )
    .unwrap();
    let remote: Vec<f64> =
        irl["iterations"].as_array().unwrap().iter().map(|i| i["t"].as_f64().unwrap()).collect();
    let expected: Vec<f64> = local.iterations.iter().map(|i| i.t).collect();
    assert_eq!(remote, expected, "the service runs the same loop as abs train");
    assert_eq!(irl["selected"], local.selected);
    // How the loop converged: the service reports what the run in process computes, overall
    // and for each learned iteration, and the page says it in words.
    assert_eq!(irl["convergence"], local.convergence.to_json(), "{:#}", irl["convergence"]);
    assert_eq!(irl["convergence"]["iterations"], 2);
    for (stored, record) in irl["iterations"].as_array().unwrap().iter().zip(&local.iterations) {
        if record.index == 0 {
            assert_eq!(stored["in_view"], Value::Null, "π⁽⁰⁾ is not learned");
            continue;
        }
        let figures = abs_core::experiment::iteration_convergence(
            Task::Combined,
            &local.config,
            &local.expert,
            record,
        );
        assert_eq!(stored["in_view"], figures.in_view, "iteration {}", record.index);
        assert_eq!(stored["distance"], figures.distance, "iteration {}", record.index);
        assert_eq!(stored["lost_reward"], figures.lost_reward, "iteration {}", record.index);
    }
    let page =
        String::from_utf8(get(&coordinator.url(&format!("/experiments/{}", experiments[0]))).body)
            .unwrap();
    let words = format!("{} of 2 iterations kept the UGVs in view", local.convergence.in_view);
    assert!(page.contains(&words), "{page}");
    let members = String::from_utf8(
        get(&coordinator.url(&format!("/comparisons/{}", group["id"].as_str().unwrap()))).body,
    )
    .unwrap();
    assert!(members.contains("<th>iterations in view</th><th>collapses</th>"), "{members}");
    assert!(
        members.contains(&format!(
            "<td data-field=\"in-view\">{} / 2</td><td data-field=\"collapses\">{}</td>",
            local.convergence.in_view, local.convergence.collapses
        )),
        "{members}"
    );
    // `worst-kind`: μ on each kind of combined sequence, from the worker through the store to
    // the API, the same as in process.
    for (stored, record) in irl["iterations"].as_array().unwrap().iter().zip(&local.iterations) {
        let by_kind: Vec<Vec<f64>> = serde_json::from_value(stored["mu_by_kind"].clone()).unwrap();
        assert_eq!(by_kind, record.mu_by_kind, "iteration {}", record.index);
        assert_eq!(by_kind.len(), if record.index == 0 { 0 } else { 4 });
    }

    // An evaluation on given cases answers per-case metrics and trajectories.
    let evaluated = post_json(
        &coordinator.url(&format!("/api/v1/experiments/{}/evaluations", experiments[1])),
        &json!({"cases": [{"sequence": [1, 2, 3, 4], "seed": 7}]}),
    );
    assert_eq!(evaluated.status, 200, "{}", String::from_utf8_lossy(&evaluated.body));
    let evaluated = evaluated.json();
    let steps = evaluated["results"][0]["steps"].as_u64().unwrap();
    assert!(
        steps + 1 >= Task::Combined.horizon() as u64,
        "the case is flown to the horizon: {steps}"
    );
    assert_eq!(evaluated["results"][0]["trajectory"].as_array().unwrap().len() as u64, steps);
    assert_eq!(evaluated["results"][0]["case"]["sequence"], json!([1, 2, 3, 4]));
    // The demonstrator on the same case, through the same endpoint: what the library gives.
    let flown = post_json(
        &coordinator.url(&format!("/api/v1/experiments/{}/evaluations", experiments[1])),
        &json!({"agent": "demonstrator", "cases": [{"sequence": [1, 2, 3, 4], "seed": 7}]}),
    );
    assert_eq!(flown.status, 200, "{}", String::from_utf8_lossy(&flown.body));
    let flown = flown.json();
    assert_eq!(flown["agent"], "demonstrator");
    let case = abs_core::evaluation::TestCase {
        seed: abs_core::evaluation::evaluation_seed(7),
        sequence: Some([1, 2, 3, 4]),
    };
    let world = abs_core::sim::WorldConfig::default();
    let mut pilot = abs_core::evaluation::demonstrator_agent(Task::Combined, &world, &case);
    let expected =
        abs_core::evaluation::run_case(Task::Combined, world, &case, &mut pilot).unwrap();
    assert_eq!(
        flown["results"][0]["distance_error"]["mean"],
        expected.distance_error.unwrap().mean
    );
    assert_eq!(flown["results"][0]["in_view_rate"], expected.in_view_rate);
    let refused = post_json(
        &coordinator.url(&format!("/api/v1/experiments/{}/evaluations", experiments[1])),
        &json!({"agent": "pilot", "cases": [{"seed": 7}]}),
    );
    assert!(refused.problem(422).contains("agent: policy or demonstrator"));

    // Both workers took part.
    let mut workers_used = std::collections::BTreeSet::new();
    for id in &experiments {
        for job in jobs(&coordinator, id) {
            for attempt in job["attempts"].as_array().unwrap() {
                workers_used.insert(attempt["worker"].as_str().unwrap().to_owned());
            }
        }
    }
    assert_eq!(workers_used.len(), 2, "{workers_used:?}");
    let workers = get(&coordinator.url("/api/v1/workers")).json();
    assert_eq!(workers["items"].as_array().unwrap().len(), 2);
    let tasks = get(&coordinator.url("/api/v1/tasks")).json();
    let actions: Vec<(String, usize)> = tasks["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| (t["name"].as_str().unwrap().to_owned(), t["actions"].as_array().unwrap().len()))
        .collect();
    assert_eq!(
        actions,
        [
            ("fixed-altitude".into(), 8),
            ("climb".into(), 3),
            ("descend".into(), 3),
            ("combined".into(), 24)
        ]
    );
    assert_eq!(tasks["items"][1]["state_layout"][0], json!({"name": "ra_i", "unit": "px"}));
    let health = get(&coordinator.url("/readyz"));
    assert_eq!(health.status, 200);
    let metrics = String::from_utf8(get(&coordinator.url("/metrics")).body).unwrap();
    assert!(metrics.contains("abs_experiments{status=\"succeeded\"} 4"), "{metrics}");
    let openapi = get(&coordinator.url("/api/v1/openapi.json")).json();
    for path in
        ["/api/v1/demonstrations", "/api/v1/experiments/{id}/events", "/api/v1/comparisons/{id}"]
    {
        assert!(openapi["paths"].get(path).is_some(), "OpenAPI documents {path}");
    }
    // Every page names its icon, and a browser asking for /favicon.ico gets it too.
    let page = String::from_utf8(get(&coordinator.url("/")).body).unwrap();
    assert!(page.contains("rel=\"icon\" href=\"/assets/icon.svg\""), "{page}");
    for path in ["/favicon.ico", "/assets/icon.svg"] {
        let icon = get(&coordinator.url(path));
        assert_eq!((icon.status, icon.content_type.as_str()), (200, "image/svg+xml"), "{path}");
        assert!(String::from_utf8_lossy(&icon.body).starts_with("<svg"));
    }
    assert_no_stuck_states(&coordinator);
}

#[test]
fn a_comparison_runs_end_to_end_on_sqlite() {
    let _serial = serial();
    comparison_end_to_end(&Database::sqlite());
}

#[test]
fn a_comparison_runs_end_to_end_on_postgres() {
    let _serial = serial();
    let Some(database) = Database::postgres() else { return };
    comparison_end_to_end(&database);
}

/// An experiment whose training jobs take a few seconds each.
fn slow_experiment(coordinator: &Coordinator, demonstrations: &str, iterations: u64) -> String {
    let launched = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "climb", "demonstrations": [demonstrations], "seed": 2,
                "config": {"irl_iterations": iterations, "dqn_episodes": 80, "monte_carlo_episodes": 2, "hidden": [64, 64]},
                "evaluation": {"cases": 1}}),
    );
    assert_eq!(launched.status, 201, "{}", String::from_utf8_lossy(&launched.body));
    launched.json()["id"].as_str().unwrap().to_owned()
}

/// `first_dqn_episodes`, `monte_carlo_precision` and `dqn.warm_start_keep` run the same
/// through the service as in process: each job carries the t it trains towards over gRPC, the
/// worker flies more rollouts while μ's standard error is above that fraction of it and mixes a
/// fresh network into each warm start, the coordinator takes results whose rollouts the rules
/// allow, and the view says each iteration's rollouts and episodes. A keep above 1 is refused.
#[test]
fn fresh_learners_train_longer_and_rollouts_grow_through_the_service() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let _worker = coordinator.worker("precise");
    let fixed = upload_bundled(&coordinator, "fixed-altitude");
    let config = json!({"irl_iterations": 3, "dqn_episodes": 2, "first_dqn_episodes": 5,
                        "monte_carlo_episodes": 2, "monte_carlo_precision": 1e-9,
                        "monte_carlo_max_episodes": 7, "hidden": [16],
                        "dqn": {"warm_start_keep": 0.5}});
    let refused = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "fixed-altitude", "demonstrations": [fixed], "seed": 3,
                "config": {"dqn": {"warm_start_keep": 1.5}}}),
    );
    assert_eq!(refused.status, 422, "{}", String::from_utf8_lossy(&refused.body));
    assert!(String::from_utf8_lossy(&refused.body).contains("dqn.warm_start_keep"));
    let launched = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "fixed-altitude", "demonstrations": [fixed], "seed": 3,
                "config": config, "evaluation": {"cases": 1}}),
    );
    assert_eq!(launched.status, 201, "{}", String::from_utf8_lossy(&launched.body));
    let id = launched.json()["id"].as_str().unwrap().to_owned();
    let finished = wait_finished(&coordinator, &id, Duration::from_secs(300));
    assert_eq!(finished["status"], "succeeded", "{finished:#}");
    let iterations = finished["iterations"].as_array().unwrap();
    let rollouts: Vec<u64> = iterations.iter().map(|i| i["rollouts"].as_u64().unwrap()).collect();
    // π⁽⁰⁾ flies the fixed count; every later one as many as the cap allows (2, 4, 6).
    assert_eq!(rollouts, [2, 6, 6, 6]);
    let episodes: Vec<usize> =
        iterations.iter().map(|i| i["dqn"]["returns"].as_array().map_or(0, Vec::len)).collect();
    assert_eq!(episodes, [0, 5, 2, 2]);
    // The same experiment in process records the same μ, bit for bit on one kernel.
    let sets = [bundled("fixed-altitude")];
    let local = abs_core::experiment::run(
        abs_core::experiment::Method::Irl,
        Task::FixedAltitude,
        &[&sets[0]],
        &serde_json::from_value(config).unwrap(),
        3,
        &mut |_| {},
    )
    .unwrap();
    for (served, record) in iterations.iter().zip(&local.iterations) {
        let mu: Vec<f64> = serde_json::from_value(served["mu"].clone()).unwrap();
        assert_eq!(mu, record.mu, "iteration {}", record.index);
        assert_eq!(served["rollouts"], record.rollouts);
    }
}

/// The job a worker holds, once it holds a training job past iteration 0.
fn held_training_job(coordinator: &Coordinator, experiment: &str, worker: &str) -> Value {
    wait_for(Duration::from_secs(120), "a leased training job", || {
        jobs(coordinator, experiment).into_iter().find(|job| {
            job["state"] == "leased"
                && job["worker"] == worker
                && job["iteration"].as_u64().unwrap_or(0) > 0
        })
    })
}

#[test]
fn a_worker_killed_mid_job_loses_only_that_attempt() {
    let _serial = serial();
    let database = Database::sqlite();
    let settings = Settings::default();
    let coordinator = Coordinator::start(&database, &settings);
    let climb = upload_bundled(&coordinator, "climb");
    let mut doomed = coordinator.worker("doomed");
    let experiment = slow_experiment(&coordinator, &climb, 3);
    let job = held_training_job(&coordinator, &experiment, "doomed");
    doomed.kill9();
    let killed_at = Instant::now();
    let _survivor = coordinator.worker("survivor");
    let job_id = job["id"].as_str().unwrap().to_owned();
    // Leased again within lease + sweep (plus the claim's own latency).
    wait_for(Duration::from_secs(30), "the job to be leased again", || {
        jobs(&coordinator, &experiment).into_iter().find(|j| {
            j["id"] == job_id.as_str()
                && j["attempts"].as_array().unwrap().iter().any(|a| a["worker"] == "survivor")
        })
    });
    let releashed_after = killed_at.elapsed();
    assert!(
        releashed_after < Duration::from_secs_f64(2.0 + 0.5 + 2.5),
        "re-leased after {releashed_after:?}"
    );
    let finished = wait_finished(&coordinator, &experiment, Duration::from_secs(300));
    assert_eq!(finished["status"], "succeeded", "{finished:#}");
    assert_iterations_once(&finished);
    assert_eq!(finished["iterations"].as_array().unwrap().len(), 4);
    let attempts = jobs(&coordinator, &experiment)
        .into_iter()
        .find(|j| j["id"] == job_id.as_str())
        .unwrap()["attempts"]
        .as_array()
        .unwrap()
        .clone();
    assert_eq!(attempts[0]["worker"], "doomed");
    assert_eq!(attempts[0]["outcome"], "expired");
    assert_eq!(attempts.last().unwrap()["outcome"], "succeeded");
    assert_no_stuck_states(&coordinator);
}

#[test]
fn a_paused_worker_that_wakes_late_cannot_overwrite_the_result() {
    let _serial = serial();
    let database = Database::sqlite();
    let settings = Settings::default();
    let coordinator = Coordinator::start(&database, &settings);
    let climb = upload_bundled(&coordinator, "climb");
    let sleeper = coordinator.worker("sleeper");
    let experiment = slow_experiment(&coordinator, &climb, 2);
    let job = held_training_job(&coordinator, &experiment, "sleeper");
    let job_id = job["id"].as_str().unwrap().to_owned();
    sleeper.signal("STOP");
    let other = coordinator.worker("other");
    // The other worker finishes the job while the first one sleeps past its lease.
    wait_for(Duration::from_secs(120), "the other worker's result", || {
        jobs(&coordinator, &experiment).into_iter().find(|j| {
            j["id"] == job_id.as_str()
                && j["attempts"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|a| a["worker"] == "other" && a["outcome"] == "succeeded")
        })
    });
    let stored_before = get(&coordinator.url(&format!("/api/v1/experiments/{experiment}"))).json();
    drop(other);
    sleeper.signal("CONT");
    // The sleeper wakes, finds its attempt stale and is refused.
    wait_for(Duration::from_secs(60), "the stale attempt to be refused", || {
        let metrics = String::from_utf8(get(&coordinator.url("/metrics")).body).unwrap();
        metrics
            .lines()
            .any(|l| l.starts_with("abs_stale_attempts_total ") && !l.ends_with(" 0"))
            .then_some(())
    });
    let finished = wait_finished(&coordinator, &experiment, Duration::from_secs(300));
    assert_eq!(finished["status"], "succeeded");
    assert_iterations_once(&finished);
    // The iteration the job produced is the other worker's, unchanged.
    let index = job["iteration"].as_u64().unwrap() as usize;
    assert_eq!(finished["iterations"][index], stored_before["iterations"][index]);
    let attempts = jobs(&coordinator, &experiment)
        .into_iter()
        .find(|j| j["id"] == job_id.as_str())
        .unwrap()["attempts"]
        .as_array()
        .unwrap()
        .clone();
    let sleeper_attempt = attempts.iter().find(|a| a["worker"] == "sleeper").unwrap();
    assert_eq!(sleeper_attempt["outcome"], "expired");
    assert!(sleeper.log_text().contains("no longer current"), "{}", sleeper.log_text());
    assert_no_stuck_states(&coordinator);
}

#[test]
fn a_healthy_job_longer_than_several_leases_is_never_taken_away() {
    let _serial = serial();
    let database = Database::sqlite();
    let settings = Settings { lease_seconds: 2.5, sweep_seconds: 0.1, ..Settings::default() };
    let coordinator = Coordinator::start(&database, &settings);
    let climb = upload_bundled(&coordinator, "climb");
    let _worker = coordinator.worker("steady");
    // Enough episodes for the training job to outlast three leases on the fastest kernel (an
    // AVX-512 AMD EPYC core trained 600 in under 5 s).
    let launched = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "seed": 5,
                "config": {"irl_iterations": 1, "dqn_episodes": 1500, "monte_carlo_episodes": 2, "hidden": [64, 64]},
                "evaluation": {"cases": 1}}),
    )
    .json();
    let id = launched["id"].as_str().unwrap();
    let finished = wait_finished(&coordinator, id, Duration::from_secs(300));
    assert_eq!(finished["status"], "succeeded");
    let longest = finished["iterations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| i["seconds"].as_f64().unwrap())
        .fold(0.0, f64::max);
    assert!(longest > 3.0 * 2.5, "the training job ran {longest} s, several leases");
    for job in jobs(&coordinator, id) {
        assert_eq!(job["attempts"].as_array().unwrap().len(), 1, "job re-leased: {job:#}");
    }
    assert_no_stuck_states(&coordinator);
}

#[test]
fn a_coordinator_killed_mid_experiment_resumes_every_experiment_on_sqlite() {
    let _serial = serial();
    restart(&Database::sqlite());
}

#[test]
fn a_coordinator_killed_mid_experiment_resumes_every_experiment_on_postgres() {
    let _serial = serial();
    let Some(database) = Database::postgres() else { return };
    restart(&database);
}

fn restart(database: &Database) {
    let mut settings = Settings::default();
    let mut coordinator = Coordinator::start(database, &settings);
    let climb = upload_bundled(&coordinator, "climb");
    let descend = upload_bundled(&coordinator, "descend");
    let _worker = coordinator.worker("resilient");
    let first = slow_experiment(&coordinator, &climb, 3);
    let second = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "descend", "demonstrations": [descend], "seed": 1,
                "config": {"irl_iterations": 2, "dqn_episodes": 10, "monte_carlo_episodes": 2, "hidden": [16, 16]},
                "evaluation": {"cases": 1}}),
    )
    .json()["id"]
    .as_str()
    .unwrap()
    .to_owned();
    wait_for(Duration::from_secs(120), "an iteration", || {
        let e = get(&coordinator.url(&format!("/api/v1/experiments/{first}"))).json();
        (e["iterations"].as_array().unwrap().len() >= 2).then_some(())
    });
    coordinator.process.kill9();
    // Same database, same ports: the worker reconnects by itself.
    settings.http = coordinator.http.clone();
    settings.grpc = coordinator.grpc.clone();
    std::thread::sleep(Duration::from_millis(300));
    coordinator = Coordinator::start(database, &settings);
    for id in [&first, &second] {
        let finished = wait_finished(&coordinator, id, Duration::from_secs(300));
        assert_eq!(finished["status"], "succeeded", "{finished:#}");
        assert_iterations_once(&finished);
    }
    let listed = get(&coordinator.url("/api/v1/demonstrations")).json();
    assert_eq!(listed["items"].as_array().unwrap().len(), 2, "no accepted upload is lost");
    assert_no_stuck_states(&coordinator);
}

#[test]
fn bad_input_answers_a_problem_and_stores_nothing_on_sqlite() {
    let _serial = serial();
    bad_input(&Database::sqlite());
}

#[test]
fn bad_input_answers_a_problem_and_stores_nothing_on_postgres() {
    let _serial = serial();
    let Some(database) = Database::postgres() else { return };
    bad_input(&database);
}

fn bad_input(database: &Database) {
    let settings = Settings {
        extra: vec!["--max-body-bytes".into(), "2000000".into()],
        ..Settings::default()
    };
    let coordinator = Coordinator::start(database, &settings);
    let uploads = coordinator.url("/api/v1/demonstrations");
    let climb = upload_bundled(&coordinator, "climb");
    // Bad query parameters and methods get problem documents too.
    assert!(get(&format!("{uploads}?page_size=abc")).problem(400).contains("page_size"));
    assert!(get(&format!("{uploads}?page_size=0")).problem(400).contains("page_size"));
    let put = answer_of(agent().put(&coordinator.url("/api/v1/tasks")).send(""));
    assert!(put.problem(405).contains("PUT"));
    // Names have a bound.
    let long = "n".repeat(300);
    let named = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"name": long, "method": "irl", "task": "climb", "demonstrations": [climb]}),
    );
    assert!(named.problem(422).contains("name: at most 200"));
    let bytes =
        std::fs::read(format!("{}/../data/climb.json", env!("CARGO_MANIFEST_DIR"))).unwrap();
    let renamed = post(&format!("{uploads}?name={long}"), "application/json", &bytes);
    assert!(renamed.problem(422).contains("name: at most 200"));
    let good = |states: Value, actions: Value| json!({"task": "climb", "name": "bad", "source": "test", "episodes": [{"states": states, "actions": actions}]});
    let cases: Vec<(&str, Vec<u8>, &str, u16, &str)> = vec![
        (
            "wrong task",
            json!({"task": "hover", "name": "x", "episodes": []}).to_string().into_bytes(),
            "application/json",
            422,
            "hover",
        ),
        (
            "wrong row width",
            good(json!([[90.0, 91.0, 3.0]]), json!([0])).to_string().into_bytes(),
            "application/json",
            422,
            "episode 0",
        ),
        (
            "action outside the table",
            good(json!([[90.0, 91.0]]), json!([7])).to_string().into_bytes(),
            "application/json",
            422,
            "step 0",
        ),
        (
            "empty episode",
            good(json!([]), json!([])).to_string().into_bytes(),
            "application/json",
            422,
            "episode 0",
        ),
        (
            "no episodes",
            json!({"task": "climb", "name": "x", "episodes": []}).to_string().into_bytes(),
            "application/json",
            422,
            "episodes",
        ),
        ("not JSON", b"{\"task\": ".to_vec(), "application/json", 422, ""),
        (
            "unknown field",
            json!({"task": "climb", "name": "x", "episodes": [], "colour": 1})
                .to_string()
                .into_bytes(),
            "application/json",
            422,
            "colour",
        ),
        ("wrong content type", b"hello".to_vec(), "text/plain", 415, "text/plain"),
        (
            "CSV without a task",
            b"episode,step,ra_i,ra_a,action\n0,0,90,91,0\n".to_vec(),
            "text/csv",
            422,
            "task",
        ),
        (
            "CSV with a bad value",
            b"episode,step,ra_i,ra_a,action\n0,0,90,abc,0\n".to_vec(),
            "text/csv",
            422,
            "",
        ),
        ("NPZ that is not a zip", b"PK-not-really".to_vec(), "application/octet-stream", 422, ""),
        ("over the size limit", vec![b' '; 2_100_000], "application/json", 413, "limit"),
    ];
    for (what, body, content_type, status, needle) in &cases {
        let url = if *what == "CSV with a bad value" || *what == "NPZ that is not a zip" {
            format!("{uploads}?task=climb")
        } else {
            uploads.clone()
        };
        let answer = post(&url, content_type, body);
        let detail = answer.problem(*status);
        assert!(detail.contains(needle), "{what}: {detail:?} should mention {needle:?}");
    }
    // NaN cannot be written in JSON; CSV can carry it.
    let nan = post(
        &format!("{uploads}?task=climb"),
        "text/csv",
        b"episode,step,ra_i,ra_a,action\n0,0,90,NaN,0\n",
    );
    let detail = nan.problem(422);
    assert!(detail.contains("step 0"), "{detail}");
    let listed = get(&uploads).json();
    assert_eq!(listed["items"].as_array().unwrap().len(), 1, "nothing stored on error");

    let experiments = coordinator.url("/api/v1/experiments");
    let launches: Vec<(Value, u16, &str)> = vec![
        (json!({"method": "irl", "task": "climb", "demonstrations": ["999"]}), 422, "999"),
        (json!({"method": "abs", "task": "climb", "demonstrations": [climb]}), 422, "abs"),
        (json!({"method": "irl", "task": "descend", "demonstrations": [climb]}), 422, "descend"),
        (json!({"method": "irl", "task": "climb", "demonstrations": []}), 422, "demonstrations"),
        (json!({"method": "dqn", "task": "climb", "demonstrations": [climb]}), 422, "method"),
        (
            json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": {"hidden": [0]}}),
            422,
            "hidden",
        ),
        (
            json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": {"irl_iterations": 0}}),
            422,
            "irl_iterations",
        ),
        (
            json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": {"learning_rate": 1}}),
            422,
            "learning_rate",
        ),
        (
            json!({"method": "irl", "task": "climb", "demonstrations": [climb], "evaluation": {"cases": 0}}),
            422,
            "evaluation.cases",
        ),
    ];
    for (body, status, needle) in &launches {
        let detail = post_json(&experiments, body).problem(*status);
        assert!(detail.contains(needle), "{body}: {detail:?} should mention {needle:?}");
    }
    assert_eq!(
        get(&experiments).json()["items"].as_array().unwrap().len(),
        0,
        "no experiment stored"
    );
    assert!(get(&format!("{experiments}?page_size=0")).problem(400).contains("page_size"));
    assert!(get(&format!("{experiments}?page_token=x")).problem(400).contains("page_token"));
    assert!(get(&format!("{experiments}/42")).problem(404).contains("42"));
    assert!(get(&format!("{experiments}/nope/policy")).problem(404).contains("nope"));
    let comparison = post_json(
        &coordinator.url("/api/v1/comparisons"),
        &json!({"demonstrations": {"climb": [climb]}}),
    );
    assert!(comparison.problem(422).contains("combined"));

    // In use: a pending experiment keeps its demonstrations, and has no policy yet.
    let launched = post_json(
        &experiments,
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": {"irl_iterations": 1, "dqn_episodes": 1}}),
    );
    assert_eq!(launched.status, 201);
    let id = launched.json()["id"].as_str().unwrap().to_owned();
    assert!(delete(&format!("{uploads}/{climb}")).problem(409).contains(&id));
    assert!(
        post_json(&format!("{experiments}/{id}/evaluations"), &json!({"cases": [{"seed": 1}]}))
            .problem(409)
            .contains("no policy")
    );
    assert!(get(&format!("{experiments}/{id}/policy")).problem(409).contains("no policy"));
    let bad_sequence = post_json(
        &format!("{experiments}/{id}/evaluations"),
        &json!({"cases": [{"seed": 1, "sequence": [1, 2]}]}),
    );
    assert!(bad_sequence.problem(422).contains("sequence"));
    let no_cases = post_json(&format!("{experiments}/{id}/evaluations"), &json!({"cases": []}));
    assert!(no_cases.problem(422).contains("cases"));
    let cancelled = post(&format!("{experiments}/{id}/cancel"), "application/json", b"");
    assert_eq!(cancelled.json()["status"], "cancelled");
    assert_eq!(delete(&format!("{uploads}/{climb}")).status, 204);
    assert!(delete(&format!("{uploads}/{climb}")).problem(404).contains(&climb));
    assert_no_stuck_states(&coordinator);
}

#[test]
fn tokens_guard_mutations_and_the_worker_protocol() {
    let _serial = serial();
    let database = Database::sqlite();
    let settings = Settings {
        env: vec![
            ("ABS_API_TOKEN".into(), "api-secret".into()),
            ("ABS_WORKER_TOKEN".into(), "worker-secret".into()),
        ],
        ..Settings::default()
    };
    let coordinator = Coordinator::start(&database, &settings);
    let bytes =
        std::fs::read(format!("{}/../data/climb.json", env!("CARGO_MANIFEST_DIR"))).unwrap();
    let uploads = coordinator.url("/api/v1/demonstrations");
    post(&uploads, "application/json", &bytes).problem(401);
    post_with(&uploads, "application/json", &bytes, &[("authorization", "Bearer wrong")])
        .problem(401);
    // Answered at once: a client announcing 60 MB and sending none of it hears the 401.
    {
        use std::io::{Read, Write};
        let mut stream = std::net::TcpStream::connect(&coordinator.http).unwrap();
        stream.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        write!(
            stream,
            "POST /api/v1/demonstrations HTTP/1.1\r\nHost: {}\r\nContent-Type: application/json\r\nContent-Length: 60000000\r\n\r\n",
            coordinator.http
        )
        .unwrap();
        let mut answer = [0u8; 12];
        stream.read_exact(&mut answer).expect("an answer before the body");
        assert_eq!(&answer, b"HTTP/1.1 401");
    }
    let created =
        post_with(&uploads, "application/json", &bytes, &[("authorization", "Bearer api-secret")]);
    assert_eq!(created.status, 201);
    assert_eq!(get(&uploads).status, 200, "reads stay open");
    let id = created.json()["id"].as_str().unwrap().to_owned();
    let launch = json!({"method": "irl", "task": "climb", "demonstrations": [id], "config": tiny(), "evaluation": {"cases": 1}});
    let launched = post_with(
        &coordinator.url("/api/v1/experiments"),
        "application/json",
        launch.to_string().as_bytes(),
        &[("authorization", "Bearer api-secret")],
    );
    assert_eq!(launched.status, 201);
    let experiment = launched.json()["id"].as_str().unwrap().to_owned();
    let mut intruder = coordinator.worker_with("intruder", &[("ABS_WORKER_TOKEN", "wrong")]);
    let status = wait_for(Duration::from_secs(30), "the intruder to give up", || {
        intruder.child.try_wait().unwrap()
    });
    assert!(!status.success());
    assert!(intruder.log_text().contains("refused the worker token"), "{}", intruder.log_text());
    let _worker = coordinator.worker_with("trusted", &[("ABS_WORKER_TOKEN", "worker-secret")]);
    let finished = wait_finished(&coordinator, &experiment, Duration::from_secs(120));
    assert_eq!(finished["status"], "succeeded");
    assert_no_stuck_states(&coordinator);
}

#[test]
fn a_non_loopback_address_without_a_token_is_refused() {
    let output = std::process::Command::new(ABS)
        .args([
            "serve",
            "--database-url",
            "sqlite::memory:",
            "--http",
            "0.0.0.0:0",
            "--grpc",
            "127.0.0.1:0",
        ])
        .env_remove("ABS_API_TOKEN")
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("ABS_API_TOKEN"), "{stderr}");
}

/// The protocol's promises, spoken to directly over gRPC: a retried Complete of the same
/// attempt is idempotent, and a Complete or Heartbeat from an attempt whose lease ran out is
/// refused and changes nothing.
#[test]
fn attempt_ids_fence_late_results_and_completes_are_idempotent_on_sqlite() {
    let _serial = serial();
    fencing(&Database::sqlite());
}

#[test]
fn attempt_ids_fence_late_results_and_completes_are_idempotent_on_postgres() {
    let _serial = serial();
    let Some(database) = Database::postgres() else { return };
    fencing(&database);
}

fn fencing(database: &Database) {
    use abs_proto::v1;
    use abs_proto::v1::worker_client::WorkerClient;
    let settings = Settings::default();
    let coordinator = Coordinator::start(database, &settings);
    let climb = upload_bundled(&coordinator, "climb");
    let launched = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": tiny(), "evaluation": {"cases": 1}}),
    );
    let experiment = launched.json()["id"].as_str().unwrap().to_owned();
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let grpc = format!("http://{}", coordinator.grpc);
    runtime.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(grpc).unwrap().connect().await.unwrap();
        // The gRPC health service reports the worker service as serving.
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
        let status = health
            .check(tonic_health::pb::HealthCheckRequest { service: "abs.v1.Worker".into() })
            .await
            .unwrap()
            .into_inner()
            .status;
        assert_eq!(status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
        let mut client = WorkerClient::new(channel).max_decoding_message_size(1 << 28);
        let info = v1::WorkerInfo { worker_id: "ghost".into(), host: "test".into(), version: "0".into(), slots: 1 };
        let claim = |client: &mut WorkerClient<tonic::transport::Channel>| {
            let request = v1::ClaimRequest { worker: Some(info.clone()), capabilities: None, wait_ms: 3000, held_learner_states: Vec::new() };
            let mut client = client.clone();
            async move { client.claim(request).await.unwrap().into_inner().job.expect("a job") }
        };
        // Iteration 0, run here and reported twice.
        let job = claim(&mut client).await;
        let result = run_payload(job.payload.clone().unwrap());
        let complete = |job: &v1::Job, result: &v1::complete_request::Result| v1::CompleteRequest {
            job_id: job.job_id.clone(),
            attempt_id: job.attempt_id.clone(),
            lease_key: job.lease_key.clone(),
            result: Some(result.clone()),
        };
        let first = client.complete(complete(&job, &result)).await.unwrap().into_inner();
        assert!(!first.duplicate);
        let again = client.complete(complete(&job, &result)).await.unwrap().into_inner();
        assert!(again.duplicate, "a retried Complete of the same attempt is idempotent");
        // With only π⁽⁰⁾ recorded there is a t but no pace for an ETA yet.
        let early = get(&coordinator.url(&format!("/api/v1/experiments/{experiment}")));
        assert_eq!(early.status, 200, "{}", String::from_utf8_lossy(&early.body));
        let early = early.json();
        assert_eq!(early["progress"]["iteration"], 0);
        assert!(early["progress"]["t"].as_f64().is_some());
        assert!(early["progress"]["eta_seconds"].is_null());

        // Iteration 1: claimed, then left to expire while a real worker does it.
        let stale = claim(&mut client).await;
        let stale_result = run_payload(stale.payload.clone().unwrap());
        let worker = coordinator.worker("real");
        wait_for(Duration::from_secs(60), "the real worker's result", || {
            jobs(&coordinator, &experiment).into_iter().find(|j| {
                j["id"] == stale.job_id.as_str()
                    && j["attempts"].as_array().unwrap().iter().any(|a| a["worker"] == "real" && a["outcome"] == "succeeded")
            })
        });
        let before = get(&coordinator.url(&format!("/api/v1/experiments/{experiment}"))).json()["iterations"][1].clone();
        let refused = client.complete(complete(&stale, &stale_result)).await.unwrap_err();
        assert_eq!(refused.code(), tonic::Code::FailedPrecondition, "{refused:?}");
        let heartbeat = client
            .heartbeat(v1::HeartbeatRequest { job_id: stale.job_id.clone(), attempt_id: stale.attempt_id.clone(), progress: None, lease_key: stale.lease_key.clone() })
            .await
            .unwrap_err();
        assert_eq!(heartbeat.code(), tonic::Code::FailedPrecondition);
        let after = get(&coordinator.url(&format!("/api/v1/experiments/{experiment}"))).json()["iterations"][1].clone();
        assert_eq!(before, after, "the late result changed nothing");
        let finished = wait_finished(&coordinator, &experiment, Duration::from_secs(120));
        assert_eq!(finished["status"], "succeeded");
        assert_iterations_once(&finished);
        drop(worker);
    });
    assert_no_stuck_states(&coordinator);
}

/// `abs up`: the bundled sets loaded once, local workers over gRPC, the dashboard URL printed,
/// and a clean exit on SIGTERM.
#[test]
fn abs_up_serves_the_bundled_data_with_local_workers_and_stops_on_sigterm() {
    let _serial = serial();
    let directory = tempdir::Dir::new("up");
    let start = || {
        let mut child = std::process::Command::new(ABS)
            .args(["up", "--workers", "1", "--http", "127.0.0.1:0", "--grpc", "127.0.0.1:0"])
            .arg("--data-dir")
            .arg(directory.0.join("data"))
            .env_remove("ABS_API_TOKEN")
            .env_remove("ABS_WORKER_TOKEN")
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let stdout = BufReader::new(child.stdout.take().unwrap());
        let dashboard = stdout
            .lines()
            .map_while(Result::ok)
            .find_map(|line| line.strip_prefix("Dashboard: ").map(str::to_owned))
            .unwrap();
        (child, dashboard.trim_end_matches('/').to_owned())
    };
    let (mut child, base) = start();
    let listed = get(&format!("{base}/api/v1/demonstrations")).json();
    let tasks: Vec<&str> =
        listed["items"].as_array().unwrap().iter().map(|d| d["task"].as_str().unwrap()).collect();
    assert_eq!(tasks, ["fixed-altitude", "climb", "descend", "combined"]);
    let page = String::from_utf8(get(&format!("{base}/")).body).unwrap();
    assert!(page.contains("ABS experiments"));
    let climb = listed["items"][1]["id"].as_str().unwrap().to_owned();
    let launched = post_json(
        &format!("{base}/api/v1/experiments"),
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": tiny(), "evaluation": {"cases": 1}}),
    );
    let id = launched.json()["id"].as_str().unwrap().to_owned();
    wait_for(Duration::from_secs(120), "the experiment", || {
        (get(&format!("{base}/api/v1/experiments/{id}")).json()["status"] == "succeeded")
            .then_some(())
    });
    let status = std::process::Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let exit = wait_for(Duration::from_secs(30), "abs up to stop", || child.try_wait().unwrap());
    assert!(exit.success(), "abs up exits cleanly on SIGTERM: {exit:?}");
    // A second start finds its data and loads nothing again.
    let (mut child, base) = start();
    let listed = get(&format!("{base}/api/v1/demonstrations")).json();
    assert_eq!(listed["items"].as_array().unwrap().len(), 4);
    assert_eq!(get(&format!("{base}/api/v1/experiments/{id}")).json()["status"], "succeeded");
    let _ = child.kill();
    let _ = child.wait();
}

/// A worker told to stop (SIGTERM) stops the job in hand within seconds, gives it back (no
/// failure counted), and exits; another worker takes the job at once and finishes it.
#[test]
fn a_worker_stopped_with_sigterm_gives_its_job_back_and_exits_within_seconds() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    let mut worker = coordinator.worker("polite");
    let experiment = slow_experiment(&coordinator, &climb, 2);
    let job = held_training_job(&coordinator, &experiment, "polite");
    let signalled = Instant::now();
    worker.signal("TERM");
    let exit = wait_for(Duration::from_secs(30), "the worker to stop", || {
        worker.child.try_wait().unwrap()
    });
    let took = signalled.elapsed();
    assert!(exit.success(), "{exit:?}\n{}", worker.log_text());
    assert!(took < Duration::from_secs(10), "the worker took {took:?} to stop");
    let given_back =
        jobs(&coordinator, &experiment).into_iter().find(|j| j["id"] == job["id"]).unwrap();
    assert_eq!(given_back["state"], "queued", "{given_back:#}");
    assert_eq!(given_back["attempts"][0]["outcome"], "released", "{given_back:#}");
    assert_eq!(given_back["failures"], 0, "a released attempt is no failure");
    let _other = coordinator.worker("other");
    let finished = wait_finished(&coordinator, &experiment, Duration::from_secs(180));
    assert_eq!(finished["status"], "succeeded");
    let done = jobs(&coordinator, &experiment).into_iter().find(|j| j["id"] == job["id"]).unwrap();
    let numbers: Vec<u64> = done["attempts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["number"].as_u64().unwrap())
        .collect();
    assert_eq!(numbers, vec![1, 2], "{done:#}");
    assert_eq!(done["attempts"][1]["worker"], "other");
    assert_no_stuck_states(&coordinator);
}

/// Cancelling a running experiment: its leased job hears of it on the next heartbeat, nothing
/// more is queued, and the worker moves on.
#[test]
fn a_cancel_reaches_the_running_job_through_its_heartbeat() {
    let _serial = serial();
    let database = Database::sqlite();
    let settings = Settings::default();
    let coordinator = Coordinator::start(&database, &settings);
    let climb = upload_bundled(&coordinator, "climb");
    let worker = coordinator.worker("busy");
    // Iterations long enough to be cancelled mid-way.
    let launched = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "seed": 2,
                "config": {"irl_iterations": 4, "dqn_episodes": 5000, "monte_carlo_episodes": 2, "hidden": [64, 64]},
                "evaluation": {"cases": 1}}),
    );
    let experiment = launched.json()["id"].as_str().unwrap().to_owned();
    let job = held_training_job(&coordinator, &experiment, "busy");
    // The worker computes: its CPU time grows.
    let busy = cpu_seconds(worker.pid());
    std::thread::sleep(Duration::from_millis(800));
    assert!(cpu_seconds(worker.pid()) - busy > 0.3, "the worker is busy before the cancel");
    let cancelled = post(
        &coordinator.url(&format!("/api/v1/experiments/{experiment}/cancel")),
        "application/json",
        b"",
    );
    assert_eq!(cancelled.json()["status"], "cancelled");
    // Within 2 s the computation has stopped: the CPU time no longer grows.
    std::thread::sleep(Duration::from_secs(2));
    let stopped = cpu_seconds(worker.pid());
    std::thread::sleep(Duration::from_millis(1500));
    let idle = cpu_seconds(worker.pid()) - stopped;
    assert!(idle < 0.2, "the worker spent {idle:.2} s of CPU after its job was cancelled");
    let attempt = wait_for(Duration::from_secs(30), "the worker to drop the job", || {
        let job =
            jobs(&coordinator, &experiment).into_iter().find(|j| j["id"] == job["id"]).unwrap();
        let attempt = job["attempts"][0].clone();
        (!attempt["outcome"].is_null()).then_some(attempt)
    });
    assert_eq!(attempt["outcome"], "cancelled");
    let all = jobs(&coordinator, &experiment);
    assert!(all.iter().all(|j| j["state"] != "queued" && j["state"] != "leased"), "{all:#?}");
    let after = get(&coordinator.url(&format!("/api/v1/experiments/{experiment}"))).json();
    assert_eq!(after["status"], "cancelled");
    assert_eq!(after["reason"], "cancelled on request");
    // The worker is free for the next experiment.
    let next = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": tiny(), "evaluation": {"cases": 1}}),
    );
    let next = next.json()["id"].as_str().unwrap().to_owned();
    assert_eq!(wait_finished(&coordinator, &next, Duration::from_secs(120))["status"], "succeeded");
    let taken = jobs(&coordinator, &next);
    assert!(taken.iter().all(|j| j["attempts"][0]["worker"] == "busy"), "{taken:#?}");
    assert_no_stuck_states(&coordinator);
}

/// SIGTERM stops the coordinator promptly even while event streams are open: they end, and
/// the listeners close.
#[test]
fn the_coordinator_stops_on_sigterm_with_event_streams_open() {
    let _serial = serial();
    let database = Database::sqlite();
    let mut coordinator = Coordinator::start(&database, &Settings::default());
    let url = coordinator.url("/api/v1/events");
    let reader = std::thread::spawn(move || {
        let response = agent().get(&url).call().unwrap();
        let mut body = response.into_body().into_reader();
        let mut sink = Vec::new();
        // Returns once the server ends the stream.
        let _ = std::io::Read::read_to_end(&mut body, &mut sink);
    });
    std::thread::sleep(Duration::from_millis(300));
    coordinator.process.signal("TERM");
    let exit = wait_for(Duration::from_secs(15), "the coordinator to stop", || {
        coordinator.process.child.try_wait().unwrap()
    });
    assert!(exit.success(), "{exit:?}\n{}", coordinator.process.log_text());
    reader.join().unwrap();
}

/// Every setting a client controls has a bound: each bomb is refused at launch with a 422 that
/// names its field, nothing is stored, and the coordinator keeps answering.
#[test]
fn config_bombs_are_refused_by_name_and_the_coordinator_keeps_answering() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    let combined = upload_bundled(&coordinator, "combined");
    let bombs = [
        (
            json!({"features": {"distance_bins": 100000, "distance_range": 0.4, "radius_bins": 9, "radius_range": 0.3}}),
            "features.distance_bins",
        ),
        (json!({"hidden": [300, 1000000]}), "hidden[1]"),
        (json!({"hidden": vec![8; 64]}), "hidden"),
        (json!({"monte_carlo_episodes": 1_000_000_000u64}), "monte_carlo_episodes"),
        (json!({"candidates": 100000}), "candidates"),
        (json!({"irl_iterations": 1_000_000_000u64}), "irl_iterations"),
        (json!({"dqn_episodes": 1_000_000_000u64}), "dqn_episodes"),
        (json!({"first_dqn_episodes": 1_000_000_000u64}), "first_dqn_episodes"),
        (json!({"first_dqn_episodes": 0}), "first_dqn_episodes"),
        (json!({"monte_carlo_precision": -1.0}), "monte_carlo_precision"),
        (
            json!({"monte_carlo_precision": 0.5, "monte_carlo_max_episodes": 1_000_000_000u64}),
            "monte_carlo_max_episodes",
        ),
        (json!({"bc_epochs": 1_000_000_000u64}), "bc_epochs"),
    ];
    for (config, field) in &bombs {
        let answer = post_json(
            &coordinator.url("/api/v1/experiments"),
            &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": config}),
        );
        let detail = answer.problem(422);
        assert!(detail.contains(&format!("config.{field}")), "{field}: {detail}");
        assert_eq!(get(&coordinator.url("/healthz")).status, 200);
    }
    // The DQN's own settings, resolved in full, and the world's.
    let mut dqn = serde_json::to_value(abs_core::learner::DqnConfig::default()).unwrap();
    dqn["replay_capacity"] = json!(u64::MAX);
    let mut world = serde_json::to_value(abs_core::sim::WorldConfig::default()).unwrap();
    world["timing"]["substeps"] = json!(1_000_000_000u64);
    for (config, field) in [
        (json!({"dqn": dqn}), "dqn.replay_capacity"),
        (json!({"world": world}), "world.timing.substeps"),
    ] {
        let answer = post_json(
            &coordinator.url("/api/v1/experiments"),
            &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": config}),
        );
        assert!(answer.problem(422).contains(&format!("config.{field}")), "{field}");
    }
    // A comparison checks its runs the same way.
    let answer = post_json(
        &coordinator.url("/api/v1/comparisons"),
        &json!({"demonstrations": {"combined": [combined], "climb": [climb]},
                "config": {"features": {"distance_bins": 100000, "distance_range": 0.4, "radius_bins": 9, "radius_range": 0.3}}}),
    );
    assert!(answer.problem(422).contains("config.features.distance_bins"));
    assert!(all_experiments(&coordinator).is_empty(), "nothing was stored");
    assert_eq!(get(&coordinator.url("/readyz")).status, 200);
}

/// Cross-site requests and DNS rebinding: a host the coordinator does not answer to gets 421,
/// a mutation from another origin 403, a cancel sent as a form 415; its own pages, its public
/// URL and clients without an Origin pass.
#[test]
fn foreign_hosts_and_origins_are_refused_and_its_own_pass() {
    let _serial = serial();
    let database = Database::sqlite();
    let settings = Settings {
        extra: vec!["--public-url".into(), "https://abs.lab.example:8443/".into()],
        ..Settings::default()
    };
    let coordinator = Coordinator::start(&database, &settings);
    let climb = upload_bundled(&coordinator, "climb");
    let launched = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": tiny()}),
    );
    let id = launched.json()["id"].as_str().unwrap().to_owned();
    let cancel = coordinator.url(&format!("/api/v1/experiments/{id}/cancel"));
    // DNS rebinding: the page of evil.example reaches the coordinator under its own name.
    let rebound =
        answer_of(agent().get(&coordinator.url("/")).header("host", "evil.example").call());
    assert!(rebound.problem(421).contains("evil.example"));
    let public = agent()
        .get(&coordinator.url("/api/v1/tasks"))
        .header("host", "abs.lab.example:8443")
        .call();
    assert_eq!(answer_of(public).status, 200, "the public URL's host is answered");
    // A cross-site form (and a cross-site fetch) cannot cancel.
    let form = post_with(&cancel, "application/x-www-form-urlencoded", b"", &[]);
    assert!(form.problem(415).contains("application/json"));
    let foreign = post_with(&cancel, "application/json", b"", &[("origin", "http://evil.example")]);
    assert!(foreign.problem(403).contains("evil.example"));
    let sandboxed = post_with(&cancel, "application/json", b"", &[("origin", "null")]);
    sandboxed.problem(403);
    let upload = post_with(
        &coordinator.url("/api/v1/demonstrations"),
        "application/json",
        b"{}",
        &[("origin", "http://evil.example")],
    );
    upload.problem(403);
    assert_eq!(
        get(&coordinator.url(&format!("/api/v1/experiments/{id}"))).json()["status"],
        "pending"
    );
    // Its own pages, and clients that send no Origin, may.
    let own = format!("http://{}", coordinator.http);
    let from_page = post_with(&cancel, "application/json", b"", &[("origin", &own)]);
    assert_eq!(from_page.status, 200, "{}", String::from_utf8_lossy(&from_page.body));
    assert_eq!(from_page.json()["status"], "cancelled");
    assert_no_stuck_states(&coordinator);
}

/// Open the teleop WebSocket with these subprotocols and headers; the handshake's status, and
/// the socket when it upgraded.
fn teleop_socket(
    coordinator: &Coordinator,
    protocols: &str,
    origin: Option<&str>,
) -> (u16, Option<tungstenite::WebSocket<std::net::TcpStream>>) {
    use tungstenite::client::IntoClientRequest;
    let mut request =
        format!("ws://{}/api/v1/teleop", coordinator.http).into_client_request().unwrap();
    if !protocols.is_empty() {
        request.headers_mut().insert("sec-websocket-protocol", protocols.parse().unwrap());
    }
    if let Some(origin) = origin {
        request.headers_mut().insert("origin", origin.parse().unwrap());
    }
    let stream = std::net::TcpStream::connect(&coordinator.http).unwrap();
    match tungstenite::client(request, stream) {
        Ok((socket, response)) => {
            assert_eq!(response.headers()["sec-websocket-protocol"], "abs-teleop");
            (101, Some(socket))
        }
        Err(tungstenite::HandshakeError::Failure(tungstenite::Error::Http(response))) => {
            (response.status().as_u16(), None)
        }
        Err(other) => panic!("teleop handshake: {other}"),
    }
}

/// The teleop WebSocket saves demonstration sets, so with a token set it needs the token (as a
/// subprotocol, never in the URL), refuses other origins, and takes only so many sessions.
#[test]
fn teleop_needs_the_token_its_own_origin_and_a_free_session() {
    let _serial = serial();
    let database = Database::sqlite();
    let settings = Settings {
        env: vec![("ABS_API_TOKEN".into(), "s3cret".into())],
        extra: vec!["--teleop-sessions".into(), "2".into()],
        ..Settings::default()
    };
    let coordinator = Coordinator::start(&database, &settings);
    let token: String = "s3cret".bytes().map(|b| format!("{b:02x}")).collect();
    let with_token = format!("abs-teleop, abs-token.{token}");
    assert_eq!(teleop_socket(&coordinator, "abs-teleop", None).0, 401, "no token");
    assert_eq!(teleop_socket(&coordinator, "abs-teleop, abs-token.77726f6e67", None).0, 401);
    let own = format!("http://{}", coordinator.http);
    assert_eq!(teleop_socket(&coordinator, &with_token, Some("http://evil.example")).0, 403);
    let (status, first) = teleop_socket(&coordinator, &with_token, Some(&own));
    assert_eq!(status, 101);
    let mut first = first.unwrap();
    first
        .send(tungstenite::Message::text(
            json!({"type": "start", "task": "climb", "seed": 3, "speed": 50}).to_string(),
        ))
        .unwrap();
    let frame: Value = serde_json::from_str(first.read().unwrap().to_text().unwrap()).unwrap();
    assert_eq!(frame["type"], "frame");
    let (_, second) = teleop_socket(&coordinator, &with_token, None);
    let mut second = second.unwrap();
    assert_eq!(teleop_socket(&coordinator, &with_token, None).0, 503, "two sessions at most");
    // A pilot's messages are small: a large one ends the session.
    second.send(tungstenite::Message::text("x".repeat(100_000))).unwrap();
    assert!(
        std::iter::from_fn(|| second.read().ok()).all(|m| !m.is_text()),
        "the oversized message got no answer but the close"
    );

    // A session that ends frees its slot.
    first.close(None).unwrap();
    while first.read().is_ok() {}
    let third = wait_for(Duration::from_secs(10), "a free session", || {
        teleop_socket(&coordinator, &with_token, None).1
    });
    drop(third);
    assert_eq!(get(&coordinator.url("/healthz")).status, 200);
}

/// Every response carries a request id; an internal error shows the client that id and nothing
/// of its cause, which goes to the log under the same id.
#[test]
fn internal_errors_show_a_request_id_and_keep_their_details_in_the_log() {
    let _serial = serial();
    let Some(database) = Database::postgres() else { return };
    let coordinator = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    let tasks = answer_of(agent().get(&coordinator.url("/api/v1/tasks")).call());
    assert_eq!(tasks.status, 200);
    let name = database.url().rsplit('/').next().unwrap().to_owned();
    let psql = |sql: &str| {
        let status = std::process::Command::new("psql")
            .args(["-h", "127.0.0.1", "-p", "5432", "-d", &name, "-q", "-c", sql])
            .status()
            .unwrap();
        assert!(status.success(), "{sql}");
    };
    psql("ALTER TABLE events RENAME TO events_elsewhere");
    let response = agent()
        .post(&coordinator.url("/api/v1/experiments"))
        .header("content-type", "application/json")
        .send(
            json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": tiny()})
                .to_string(),
        )
        .unwrap();
    let header = response.headers()["x-request-id"].to_str().unwrap().to_owned();
    let failed = answer_of(Ok(response));
    psql("ALTER TABLE events_elsewhere RENAME TO events");
    let detail = failed.problem(500);
    let body = failed.json();
    assert_eq!(body["request_id"], header.as_str());
    assert!(detail.contains(&header), "{detail}");
    assert!(!detail.contains("events") && !detail.contains("relation"), "no internals: {detail}");
    let log = wait_for(Duration::from_secs(5), "the error in the log", || {
        let log = coordinator.process.log_text();
        log.contains(&header).then_some(log)
    });
    assert!(log.contains("events"), "the log says why: {log}");
    assert!(all_experiments(&coordinator).is_empty(), "nothing was stored");
}

/// Open event streams are capped: past the cap a client gets 503, and a stream that ends frees
/// its slot.
#[test]
fn event_streams_are_capped_and_a_closed_one_frees_its_slot() {
    let _serial = serial();
    let database = Database::sqlite();
    let settings =
        Settings { extra: vec!["--max-event-streams".into(), "2".into()], ..Settings::default() };
    let coordinator = Coordinator::start(&database, &settings);
    let first = EventLog::connect(&coordinator.http);
    let _second = EventLog::connect(&coordinator.http);
    let third = wait_for(Duration::from_secs(10), "the cap to be reached", || {
        let answer = get(&coordinator.url("/api/v1/events"));
        (answer.status == 503).then_some(answer)
    });
    assert!(third.problem(503).contains("--max-event-streams"));
    drop(first);
    wait_for(Duration::from_secs(10), "a free stream", || {
        let response = agent().get(&coordinator.url("/api/v1/events")).call().ok()?;
        (response.status() == 200).then_some(())
    });
    assert_eq!(get(&coordinator.url("/healthz")).status, 200);
}

fn deleting(database: &Database) {
    let coordinator = Coordinator::start(database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    let combined = upload_bundled(&coordinator, "combined");
    let lateral = upload_bundled(&coordinator, "fixed-altitude");
    let experiments = coordinator.url("/api/v1/experiments");
    let launched = post_json(
        &experiments,
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": tiny(), "evaluation": {"cases": 1}}),
    );
    let id = launched.json()["id"].as_str().unwrap().to_owned();
    // Pending (no worker yet): refused, and nothing goes.
    assert!(delete(&format!("{experiments}/{id}")).problem(409).contains("cancel it"));
    assert_eq!(get(&format!("{experiments}/{id}")).status, 200);
    post(&format!("{experiments}/{id}/cancel"), "application/json", b"");
    assert_eq!(delete(&format!("{experiments}/{id}")).status, 204);
    for path in ["", "/jobs", "/policy"] {
        assert_eq!(get(&format!("{experiments}/{id}{path}")).status, 404, "{path}");
    }
    assert!(delete(&format!("{experiments}/{id}")).problem(404).contains(&id));
    // A comparison, run to the end, goes with its experiments; the list pages.
    let comparisons = coordinator.url("/api/v1/comparisons");
    let mut groups = Vec::new();
    for name in ["first", "second"] {
        let launched = post_json(
            &comparisons,
            &json!({"name": name, "demonstrations": {"combined": [combined], "climb": [climb], "fixed-altitude": [lateral]},
                    "fusions": ["block"], "config": tiny(), "evaluation": {"cases": 1}}),
        );
        assert_eq!(launched.status, 201, "{}", String::from_utf8_lossy(&launched.body));
        groups.push(launched.json());
    }
    let members: Vec<String> = groups[0]["experiments"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e.as_str().unwrap().to_owned())
        .collect();
    let group = groups[0]["id"].as_str().unwrap().to_owned();
    assert!(delete(&format!("{comparisons}/{group}")).problem(409).contains("cancel them"));
    assert!(delete(&format!("{experiments}/{}", members[0])).problem(409).contains("cancel it"));
    let _worker = coordinator.worker("deleter");
    for member in &members {
        assert_eq!(
            wait_finished(&coordinator, member, Duration::from_secs(180))["status"],
            "succeeded"
        );
    }
    wait_for(Duration::from_secs(120), "the demonstrator's evaluation", || {
        (delete(&format!("{comparisons}/{group}")).status == 204).then_some(())
    });
    assert_eq!(get(&format!("{comparisons}/{group}")).status, 404);
    for member in &members {
        assert_eq!(get(&format!("{experiments}/{member}")).status, 404);
    }
    let page = get(&format!("{comparisons}?page_size=1")).json();
    assert_eq!(page["items"].as_array().unwrap().len(), 1);
    assert_eq!(page["items"][0]["id"], groups[1]["id"]);
    assert_no_stuck_states(&coordinator);
}

#[test]
fn deleting_takes_everything_an_experiment_or_comparison_owns_on_sqlite() {
    let _serial = serial();
    deleting(&Database::sqlite());
}

#[test]
fn deleting_takes_everything_an_experiment_or_comparison_owns_on_postgres() {
    let _serial = serial();
    let Some(database) = Database::postgres() else { return };
    deleting(&database);
}

/// Tags and notes on experiments and comparisons: set and replaced by `PATCH`, shown in the
/// views, searched with `?tag=`, bounded, and kept when another run is deleted.
fn labels(database: &Database) {
    let coordinator = Coordinator::start(database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    let combined = upload_bundled(&coordinator, "combined");
    let lateral = upload_bundled(&coordinator, "fixed-altitude");
    let experiments = coordinator.url("/api/v1/experiments");
    let launch = || {
        let launched = post_json(
            &experiments,
            &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": tiny()}),
        );
        launched.json()["id"].as_str().unwrap().to_owned()
    };
    let (first, second) = (launch(), launch());
    let labelled = patch_json(
        &format!("{experiments}/{first}"),
        &json!({"tags": ["seed:1", "ablation", "seed:1"], "note": "bins 9 × 9\nagainst 5 × 5"}),
    );
    assert_eq!(labelled.status, 200, "{}", String::from_utf8_lossy(&labelled.body));
    assert_eq!(labelled.json()["tags"], json!(["ablation", "seed:1"]), "sorted, each once");
    patch_json(&format!("{experiments}/{second}"), &json!({"tags": ["ablation"]}));
    let tagged = |query: &str| -> Vec<String> {
        get(&format!("{experiments}?{query}")).json()["items"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["id"].as_str().unwrap().to_owned())
            .collect()
    };
    assert_eq!(tagged("tag=ablation"), [first.clone(), second.clone()]);
    assert_eq!(tagged("tag=seed:1"), vec![first.clone()]);
    assert_eq!(tagged("tag=ablation&page_size=1"), vec![first.clone()]);
    assert!(tagged("tag=nothing").is_empty());
    // A note alone leaves the tags; the view shows both.
    patch_json(&format!("{experiments}/{first}"), &json!({"note": "kept"}));
    let view = get(&format!("{experiments}/{first}")).json();
    assert_eq!(
        (view["tags"].clone(), view["note"].clone()),
        (json!(["ablation", "seed:1"]), json!("kept"))
    );
    // The overview filters by a tag and links every tag it shows.
    let page = String::from_utf8(get(&coordinator.url("/?tag=seed:1")).body).unwrap();
    assert!(page.contains(&format!("id=\"experiment-{first}\"")), "{page}");
    assert!(!page.contains(&format!("id=\"experiment-{second}\"")));
    assert!(page.contains("data-tag=\"seed:1\"") && page.contains("href=\"/?tag=ablation\""));
    let all = String::from_utf8(get(&coordinator.url("/")).body).unwrap();
    assert!(all.contains(&format!("id=\"experiment-{second}\"")) && !all.contains("data-tag"));
    assert_eq!(get(&coordinator.url("/?tag=a%20b")).status, 400);
    // Bounds, each refusal naming what is wrong, and nothing changed by it.
    let many: Vec<String> = (0..17).map(|i| format!("t{i}")).collect();
    for (body, says) in [
        (json!({"tags": many}), "tags: at most 16"),
        (json!({"tags": ["a b"]}), "tags[0]"),
        (json!({"tags": ["x".repeat(65)]}), "tags[0]: 1 to 64"),
        (json!({"note": "a\u{0}b"}), "note: no control"),
        (json!({"note": "n".repeat(4001)}), "note: at most 4000"),
        (json!({"color": "red"}), "color"),
        (json!({}), "give tags, a note or both"),
    ] {
        let answer = patch_json(&format!("{experiments}/{first}"), &body);
        assert!(answer.status == 422 || answer.status == 400, "{body}: {}", answer.status);
        let detail = answer.json()["detail"].as_str().unwrap_or_default().to_owned();
        assert!(detail.contains(says), "{body}: {detail}");
    }
    assert_eq!(get(&format!("{experiments}/{first}")).json()["note"], "kept");
    assert_eq!(patch_json(&format!("{experiments}/999999"), &json!({"note": "x"})).status, 404);
    assert_eq!(get(&format!("{experiments}?tag=a%20b")).status, 400);
    // Deleting another run keeps these labels; the deleted run's go with it.
    post(&format!("{experiments}/{second}/cancel"), "application/json", b"");
    assert_eq!(delete(&format!("{experiments}/{second}")).status, 204);
    assert_eq!(tagged("tag=ablation"), vec![first.clone()]);
    // Comparisons carry them too.
    let comparisons = coordinator.url("/api/v1/comparisons");
    let group = post_json(
        &comparisons,
        &json!({"name": "labelled", "demonstrations": {"combined": [combined], "climb": [climb], "fixed-altitude": [lateral]},
                "fusions": ["block"], "config": tiny()}),
    )
    .json()["id"]
        .as_str()
        .unwrap()
        .to_owned();
    let answer = patch_json(
        &format!("{comparisons}/{group}"),
        &json!({"tags": ["study-a"], "note": "the first study"}),
    );
    assert_eq!(answer.status, 200);
    let listed = get(&format!("{comparisons}?tag=study-a")).json();
    assert_eq!(listed["items"][0]["id"].as_str(), Some(group.as_str()));
    assert_eq!(listed["items"][0]["note"], "the first study");
    assert_eq!(get(&format!("{comparisons}/{group}")).json()["tags"], json!(["study-a"]));
    assert!(
        get(&format!("{comparisons}?tag=ablation")).json()["items"].as_array().unwrap().is_empty()
    );
    assert_eq!(
        get(&format!("{experiments}/{first}")).json()["tags"],
        json!(["ablation", "seed:1"])
    );
}

#[test]
fn tags_and_notes_are_set_searched_bounded_and_kept_on_sqlite() {
    let _serial = serial();
    labels(&Database::sqlite());
}

#[test]
fn tags_and_notes_are_set_searched_bounded_and_kept_on_postgres() {
    let _serial = serial();
    let Some(database) = Database::postgres() else { return };
    labels(&database);
}

/// `--retention selected`: once an experiment has chosen its policy, its iterations keep their
/// records but not their policies; the deployed one stays, and so does everything else.
#[test]
fn retention_keeps_only_the_deployed_policy_when_asked() {
    let _serial = serial();
    let Some(database) = Database::postgres() else { return };
    let name = database.url().rsplit('/').next().unwrap().to_owned();
    let kept = |experiment: &str| -> (u64, u64) {
        let output = std::process::Command::new("psql")
            .args(["-h", "127.0.0.1", "-p", "5432", "-d", &name, "-At", "-c"])
            .arg(format!(
                "SELECT count(*), count(policy) FROM iterations WHERE experiment_id = {experiment}"
            ))
            .output()
            .unwrap();
        let text = String::from_utf8(output.stdout).unwrap();
        let (rows, policies) = text.trim().split_once('|').unwrap();
        (rows.parse().unwrap(), policies.parse().unwrap())
    };
    let run = |settings: &Settings| {
        let coordinator = Coordinator::start(&database, settings);
        let climb = upload_bundled(&coordinator, "climb");
        let launched = post_json(
            &coordinator.url("/api/v1/experiments"),
            &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": tiny(), "evaluation": {"cases": 1}}),
        );
        let id = launched.json()["id"].as_str().unwrap().to_owned();
        let _worker = coordinator.worker("retainer");
        assert_eq!(
            wait_finished(&coordinator, &id, Duration::from_secs(120))["status"],
            "succeeded"
        );
        assert_eq!(get(&coordinator.url(&format!("/api/v1/experiments/{id}/policy"))).status, 200);
        id
    };
    let everything = run(&Settings::default());
    let (rows, policies) = kept(&everything);
    assert_eq!(policies, rows - 1, "by default every trained iteration keeps its policy");
    let selected = run(&Settings {
        extra: vec!["--retention".into(), "selected".into()],
        ..Settings::default()
    });
    let (rows, policies) = kept(&selected);
    assert!(rows >= 3, "the iteration records stay");
    assert_eq!(policies, 0, "only the deployed policy stays, apart");
}

/// What a worker sends is bounded too: too many held states or an oversized id is refused, a
/// training curve longer than the job's episodes is refused (the job stays leased), and a
/// failure's text is cut before it is stored.
#[test]
fn worker_messages_out_of_bounds_are_refused_or_cut() {
    use abs_proto::v1;
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    let launched = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": tiny(), "evaluation": {"cases": 1}}),
    );
    let experiment = launched.json()["id"].as_str().unwrap().to_owned();
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let grpc = format!("http://{}", coordinator.grpc);
    runtime.block_on(async {
        let channel =
            tonic::transport::Endpoint::from_shared(grpc).unwrap().connect().await.unwrap();
        let mut client =
            v1::worker_client::WorkerClient::new(channel).max_decoding_message_size(1 << 28);
        let info = |id: String| v1::WorkerInfo {
            worker_id: id,
            host: "test".into(),
            version: "0".into(),
            slots: 1,
        };
        let claim = |id: String, held: Vec<String>| v1::ClaimRequest {
            worker: Some(info(id)),
            capabilities: None,
            wait_ms: 3000,
            held_learner_states: held,
        };
        let hoard =
            client.claim(claim("bounded".into(), vec!["x".into(); 1000])).await.unwrap_err();
        assert_eq!(hoard.code(), tonic::Code::InvalidArgument, "{hoard:?}");
        let long = client.claim(claim("w".repeat(10_000), Vec::new())).await.unwrap_err();
        assert_eq!(long.code(), tonic::Code::InvalidArgument, "{long:?}");
        // π⁽⁰⁾ trains nothing: a curve of any length is too long for it.
        let job = client
            .claim(claim("bounded".into(), Vec::new()))
            .await
            .unwrap()
            .into_inner()
            .job
            .unwrap();
        let mut result = run_payload(job.payload.clone().unwrap());
        if let v1::complete_request::Result::TrainIteration(message) = &mut result {
            message.returns = vec![0.0; 10_000];
            message.losses = vec![0.0; 10_000];
            message.epsilons = vec![0.0; 10_000];
        }
        let refused = client
            .complete(v1::CompleteRequest {
                job_id: job.job_id.clone(),
                attempt_id: job.attempt_id.clone(),
                lease_key: job.lease_key.clone(),
                result: Some(result),
            })
            .await
            .unwrap_err();
        assert_eq!(refused.code(), tonic::Code::InvalidArgument, "{refused:?}");
        // The refused result was that attempt's failure: the job is queued again, and the next
        // attempt's failure text is cut.
        let again = client
            .claim(claim("bounded".into(), Vec::new()))
            .await
            .unwrap()
            .into_inner()
            .job
            .unwrap();
        assert_eq!(again.job_id, job.job_id);
        client
            .fail(v1::FailRequest {
                job_id: again.job_id.clone(),
                attempt_id: again.attempt_id.clone(),
                lease_key: again.lease_key.clone(),
                error: "e".repeat(1 << 20),
                retryable: true,
                released: false,
            })
            .await
            .unwrap();
    });
    let stored = jobs(&coordinator, &experiment).into_iter().next().unwrap();
    let error = stored["error"].as_str().unwrap();
    assert!(error.len() <= 4096 && error.starts_with("eee"), "{} bytes kept", error.len());
    assert_no_stuck_states(&coordinator);
}

/// A second signal exits at once: a worker stopping (its coordinator frozen, so giving the job
/// back waits) exits with 130 the moment it gets another SIGTERM.
#[test]
fn a_second_signal_exits_at_once() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    let mut worker = coordinator.worker("twice");
    let experiment = slow_experiment(&coordinator, &climb, 2);
    held_training_job(&coordinator, &experiment, "twice");
    coordinator.process.signal("STOP");
    worker.signal("TERM");
    std::thread::sleep(Duration::from_millis(500));
    assert!(worker.child.try_wait().unwrap().is_none(), "still giving the job back");
    let second = Instant::now();
    worker.signal("TERM");
    let exit = wait_for(Duration::from_secs(10), "the worker to exit", || {
        worker.child.try_wait().unwrap()
    });
    coordinator.process.signal("CONT");
    assert!(second.elapsed() < Duration::from_secs(1), "took {:?}", second.elapsed());
    assert_eq!(exit.code(), Some(130), "{}", worker.log_text());
}

/// Uploads beyond what the coordinator handles at once wait for their turn: eight at once on
/// two cores all succeed.
#[test]
fn concurrent_uploads_wait_their_turn_and_all_succeed() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let bytes =
        std::fs::read(format!("{}/../data/fixed-altitude.json", env!("CARGO_MANIFEST_DIR")))
            .unwrap();
    let uploads = coordinator.url("/api/v1/demonstrations");
    let statuses: Vec<u16> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..8)
            .map(|index| {
                let (uploads, bytes) = (&uploads, &bytes);
                scope.spawn(move || {
                    post(&format!("{uploads}?name=set-{index}"), "application/json", bytes).status
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert_eq!(statuses, vec![201; 8]);
    assert_eq!(get(&uploads).json()["items"].as_array().unwrap().len(), 8);
}

#[test]
fn seeds_above_2_53_are_strings_in_responses_and_may_be_sent_as_strings() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    let experiments = coordinator.url("/api/v1/experiments");
    let big = u64::MAX.to_string();
    let launched = post_json(
        &experiments,
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "seed": big, "config": tiny()}),
    );
    assert_eq!(launched.status, 201, "{}", String::from_utf8_lossy(&launched.body));
    let id = launched.json()["id"].as_str().unwrap().to_owned();
    let shown = get(&format!("{experiments}/{id}")).json();
    assert_eq!(shown["seed"], json!(big), "a seed above 2^53 - 1 is a string");
    // Test cases live in the upper half of the seed space: every one is a string.
    let cases = shown["evaluation"]["cases"].as_array().unwrap();
    assert!(!cases.is_empty());
    for case in cases {
        let seed = case["seed"].as_str().unwrap_or_else(|| panic!("{case}"));
        assert!(seed.parse::<u64>().unwrap() > (1u64 << 53) - 1);
    }
    // The same seed sent as a number, and a small one, as numbers.
    let as_number: Value = serde_json::from_str(&format!(
        r#"{{"method": "irl", "task": "climb", "demonstrations": ["{climb}"], "seed": {big}, "config": {}}}"#,
        tiny()
    ))
    .unwrap();
    let again = post_json(&experiments, &as_number).json();
    assert_eq!(
        get(&format!("{experiments}/{}", again["id"].as_str().unwrap())).json()["seed"],
        json!(big)
    );
    let small = post_json(
        &experiments,
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "seed": "7", "config": tiny()}),
    )
    .json();
    assert_eq!(
        get(&format!("{experiments}/{}", small["id"].as_str().unwrap())).json()["seed"],
        json!(7)
    );
    // A seed that is no whole number is refused by name.
    for bad in [json!("seven"), json!(-1), json!(1.5)] {
        let answer = post_json(
            &experiments,
            &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "seed": bad}),
        );
        assert!(answer.problem(422).contains("seed"), "{bad}");
    }
}

/// A comparison over two seeds reports each seed's figures and the table across them: per
/// seed, what that seed's experiment's final evaluation measured and its ratio to the
/// demonstrator on the same cases; across, their mean and sd. The page has the table's place.
#[test]
fn a_comparison_over_seeds_reports_the_table_across_them() {
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let _worker = coordinator.worker("seeds");
    let mut demonstrations = serde_json::Map::new();
    for task in ["combined", "fixed-altitude", "climb", "descend"] {
        demonstrations.insert(task.into(), json!([upload_bundled(&coordinator, task)]));
    }
    let launched = post_json(
        &coordinator.url("/api/v1/comparisons"),
        &json!({"name": "seeds", "demonstrations": demonstrations, "seeds": [5, 6],
                "fusions": ["block"], "config": tiny(), "evaluation": {"cases": 1}}),
    );
    assert_eq!(launched.status, 201, "{}", String::from_utf8_lossy(&launched.body));
    let id = launched.json()["id"].as_str().unwrap().to_owned();
    let url = coordinator.url(&format!("/api/v1/comparisons/{id}"));
    let comparison = wait_for(Duration::from_secs(300), "the comparison", || {
        let comparison = get(&url).json();
        assert_ne!(comparison["status"], "failed", "{comparison:#}");
        (comparison["status"] == "succeeded"
            && !comparison["table3"].as_array().unwrap().is_empty())
        .then_some(comparison)
    });
    let across = comparison["across_seeds"].as_array().unwrap();
    let demonstrator = across.iter().find(|r| r["agent"] == "demonstrator").unwrap();
    let block = across.iter().find(|r| r["fusion"] == "block").unwrap();
    assert_eq!(demonstrator["distance_ratio"]["mean"], 1.0);
    let per_seed = block["per_seed"].as_array().unwrap();
    assert_eq!(per_seed.iter().map(|s| s["seed"].as_u64().unwrap()).collect::<Vec<_>>(), [5, 6]);
    let demo_distance = demonstrator["per_seed"][0]["distance_error"].as_f64().unwrap();
    for figures in per_seed {
        let experiment = comparison["experiments"]
            .as_array()
            .unwrap()
            .iter()
            .find(|e| e["role"] == "abs-block" && e["seed"] == figures["seed"])
            .unwrap();
        let measured = experiment["evaluation"]["summary"]["distance_error"]["mean"].as_f64();
        assert_eq!(figures["distance_error"].as_f64(), measured, "{figures}");
        let ratio = figures["distance_error"].as_f64().unwrap() / demo_distance;
        assert!((figures["distance_ratio"].as_f64().unwrap() - ratio).abs() < 1e-12);
    }
    let values: Vec<f64> = per_seed.iter().map(|s| s["distance_error"].as_f64().unwrap()).collect();
    let mean = (values[0] + values[1]) / 2.0;
    assert!((block["distance_error"]["mean"].as_f64().unwrap() - mean).abs() < 1e-9);
    let page =
        String::from_utf8(get(&coordinator.url(&format!("/comparisons/{id}"))).body).unwrap();
    assert!(page.contains("<h2>Across seeds</h2><div id=\"across\">"), "{page}");
    assert_no_stuck_states(&coordinator);
}
