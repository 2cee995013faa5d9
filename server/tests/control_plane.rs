//! The control plane's promises with real processes: coordinator replicas on one Postgres
//! database sharing the work and surviving the loss of one, the one-coordinator rule of
//! SQLite, `abs up` stopping within seconds with a job in hand and carrying on when started
//! again, a Postgres restart that costs no healthy worker its lease, per-experiment recovery,
//! and the states that must never get stuck.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use serde_json::{Value, json};

fn launch(coordinator: &Coordinator, demonstrations: &str, seed: u64, config: Value) -> String {
    let launched = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "climb", "demonstrations": [demonstrations], "seed": seed,
                "config": config, "evaluation": {"cases": 1}}),
    );
    assert_eq!(launched.status, 201, "{}", String::from_utf8_lossy(&launched.body));
    launched.json()["id"].as_str().unwrap().to_owned()
}

/// Iterations of a second or two each on two cores.
fn steady(iterations: u64) -> Value {
    json!({"irl_iterations": iterations, "dqn_episodes": 25, "monte_carlo_episodes": 2, "hidden": [32, 32]})
}

fn recorded(coordinator: &Coordinator, id: &str) -> usize {
    get(&coordinator.url(&format!("/api/v1/experiments/{id}"))).json()["iterations"]
        .as_array()
        .map_or(0, Vec::len)
}

/// Attempt numbers run 1, 2, ... on every job of the experiment.
fn assert_attempts_increase(coordinator: &Coordinator, id: &str) {
    for job in jobs(coordinator, id) {
        let numbers: Vec<u64> = job["attempts"]
            .as_array()
            .unwrap()
            .iter()
            .map(|a| a["number"].as_u64().unwrap())
            .collect();
        let expected: Vec<u64> = (1..=numbers.len() as u64).collect();
        assert_eq!(numbers, expected, "attempts of job {}: {job:#}", job["id"]);
    }
}

#[test]
fn two_coordinators_share_the_work_and_lose_nothing_when_one_is_killed() {
    let _serial = serial();
    let Some(database) = Database::postgres() else { return };
    let settings = Settings::default();
    let mut first = Coordinator::start(&database, &settings);
    let second = Coordinator::start(&database, &settings);
    let events = EventLog::connect(&second.http);
    let climb = upload_bundled(&first, "climb");
    let _one = worker_of(&[&first.grpc, &second.grpc], "one");
    let _two = worker_of(&[&second.grpc, &first.grpc], "two");
    let mut experiments = Vec::new();
    for seed in 1..=2 {
        experiments.push(launch(&first, &climb, seed, steady(4)));
        experiments.push(launch(&second, &climb, seed + 10, steady(4)));
    }
    // Mid-experiment: some iterations recorded, none finished.
    wait_for(Duration::from_secs(120), "iterations under way", || {
        (experiments.iter().map(|id| recorded(&second, id)).sum::<usize>() >= 3).then_some(())
    });
    first.process.kill9();
    for id in &experiments {
        let finished = wait_finished(&second, id, Duration::from_secs(300));
        assert_eq!(finished["status"], "succeeded", "{finished:#}");
        assert_iterations_once(&finished);
        assert_attempts_increase(&second, id);
        // Workers whose coordinator died carried on with the other: no lease ran out.
        for job in jobs(&second, id) {
            for attempt in job["attempts"].as_array().unwrap() {
                assert_ne!(attempt["outcome"], "expired", "job {}: {job:#}", job["id"]);
            }
        }
    }
    // The survivor's stream saw every iteration of every experiment, including those launched
    // through the coordinator that died.
    let expected: BTreeMap<String, BTreeSet<u64>> = experiments
        .iter()
        .map(|id| {
            let finished = get(&second.url(&format!("/api/v1/experiments/{id}"))).json();
            let indices = finished["iterations"]
                .as_array()
                .unwrap()
                .iter()
                .map(|i| i["index"].as_u64().unwrap())
                .collect();
            (id.clone(), indices)
        })
        .collect();
    let seen = wait_for(Duration::from_secs(20), "every iteration event on the survivor", || {
        let mut seen: BTreeMap<String, BTreeSet<u64>> = BTreeMap::new();
        for event in events.snapshot() {
            if event["kind"] == "iteration"
                && let Some(id) = event["experiment"].as_str()
            {
                seen.entry(id.to_owned())
                    .or_default()
                    .insert(event["data"]["index"].as_u64().unwrap());
            }
        }
        expected.iter().all(|(id, indices)| seen.get(id) == Some(indices)).then_some(seen)
    });
    assert_eq!(seen, expected);
    // Both workers took part, and both are on the survivor now.
    let workers = get(&second.url("/api/v1/workers")).json();
    let ids: BTreeSet<&str> =
        workers["items"].as_array().unwrap().iter().map(|w| w["id"].as_str().unwrap()).collect();
    assert_eq!(ids, BTreeSet::from(["one", "two"]));
    assert_no_stuck_states(&second);
}

/// A dump of what a coordinator could change: every experiment with its jobs and attempts.
fn snapshot(coordinator: &Coordinator) -> Vec<(Value, Vec<Value>)> {
    all_experiments(coordinator)
        .into_iter()
        .map(|e| {
            let id = e["id"].as_str().unwrap().to_owned();
            (
                get(&coordinator.url(&format!("/api/v1/experiments/{id}"))).json(),
                jobs(coordinator, &id),
            )
        })
        .collect()
}

#[test]
fn a_second_coordinator_on_the_same_sqlite_file_is_refused_and_changes_nothing() {
    let _serial = serial();
    let database = Database::sqlite();
    let running = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&running, "climb");
    launch(&running, &climb, 1, steady(2));
    let before = snapshot(&running);
    let output = Command::new(ABS)
        .args([
            "serve",
            "--database-url",
            &database.url(),
            "--http",
            "127.0.0.1:0",
            "--grpc",
            "127.0.0.1:0",
        ])
        .env_remove("ABS_API_TOKEN")
        .env_remove("ABS_WORKER_TOKEN")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "the second coordinator was refused: {stderr}");
    assert!(stderr.contains("another coordinator is running on the SQLite database"), "{stderr}");
    assert!(stderr.contains("Postgres"), "the message says how to run several: {stderr}");
    assert_eq!(snapshot(&running), before, "the second coordinator changed nothing");
    // The running one is unharmed.
    assert_eq!(get(&running.url("/readyz")).status, 200);
}

/// `abs up` on a data directory, with its dashboard's base URL.
struct Up {
    child: std::process::Child,
    base: String,
    log: std::sync::Arc<std::sync::Mutex<Vec<String>>>,
}

fn abs_up(directory: &std::path::Path) -> Up {
    let mut child = Command::new(ABS)
        .args(["up", "--workers", "1", "--http", "127.0.0.1:0", "--grpc", "127.0.0.1:0"])
        .args(["--lease-seconds", "3", "--sweep-seconds", "0.2"])
        .arg("--data-dir")
        .arg(directory)
        .env_remove("ABS_API_TOKEN")
        .env_remove("ABS_WORKER_TOKEN")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let log = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let kept = log.clone();
    let stderr = child.stderr.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            kept.lock().unwrap().push(line);
        }
    });
    let stdout = BufReader::new(child.stdout.take().unwrap());
    let dashboard = stdout
        .lines()
        .map_while(Result::ok)
        .find_map(|line| line.strip_prefix("Dashboard: ").map(str::to_owned))
        .expect("abs up prints its dashboard");
    Up { child, base: dashboard.trim_end_matches('/').to_owned(), log }
}

/// IRL on `abs up`'s bundled climb set, with iterations long enough to be caught in hand.
fn launch_slow_climb(up: &Up, iterations: u64, episodes: u64) -> String {
    let listed = get(&format!("{}/api/v1/demonstrations", up.base)).json();
    let climb = listed["items"][1]["id"].as_str().unwrap().to_owned();
    let launched = post_json(
        &format!("{}/api/v1/experiments", up.base),
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "seed": 3,
                "config": {"irl_iterations": iterations, "dqn_episodes": episodes, "monte_carlo_episodes": 2, "hidden": [64, 64]},
                "evaluation": {"cases": 1}}),
    );
    launched.json()["id"].as_str().unwrap().to_owned()
}

fn stop_with_a_job_in_hand(signal: &str) {
    let directory = tempdir::Dir::new("up-stop");
    let data = directory.0.join("data");
    let mut up = abs_up(&data);
    let id = launch_slow_climb(&up, 3, 400);
    let jobs_url = format!("{}/api/v1/experiments/{id}/jobs", up.base);
    wait_for(Duration::from_secs(120), "a training job in hand", || {
        get(&jobs_url).json()["items"]
            .as_array()
            .unwrap()
            .iter()
            .find(|j| j["state"] == "leased" && j["iteration"].as_u64().unwrap_or(0) > 0)
            .cloned()
    });
    let signalled = Instant::now();
    assert!(
        Command::new("kill")
            .args([&format!("-{signal}"), &up.child.id().to_string()])
            .status()
            .unwrap()
            .success()
    );
    let exit = wait_for(Duration::from_secs(30), "abs up to stop", || up.child.try_wait().unwrap());
    let took = signalled.elapsed();
    assert!(
        took < Duration::from_secs(10),
        "SIG{signal}: abs up took {took:?} to stop:\n{}",
        up.log.lock().unwrap().join("\n")
    );
    assert!(exit.success(), "SIG{signal}: {exit:?}\n{}", up.log.lock().unwrap().join("\n"));
    // Started again on the same data, the experiment carries on where it was and succeeds.
    let up = abs_up(&data);
    let finished = wait_for(Duration::from_secs(300), "the experiment to finish", || {
        let e = get(&format!("{}/api/v1/experiments/{id}", up.base)).json();
        matches!(e["status"].as_str(), Some("succeeded" | "failed" | "cancelled")).then_some(e)
    });
    assert_eq!(finished["status"], "succeeded", "{finished:#}");
    assert_iterations_once(&finished);
    let given_back = get(&format!("{}/api/v1/experiments/{id}/jobs", up.base)).json();
    let released = given_back["items"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|j| j["attempts"].as_array().unwrap().clone())
        .filter(|a| a["outcome"] == "released")
        .count();
    assert_eq!(released, 1, "the job in hand was given back once: {given_back:#}");
    drop(up);
}

impl Drop for Up {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[test]
fn abs_up_stops_within_seconds_on_sigterm_with_a_job_in_hand_and_carries_on_when_started_again() {
    let _serial = serial();
    stop_with_a_job_in_hand("TERM");
}

#[test]
fn abs_up_stops_within_seconds_on_sigint_with_a_job_in_hand_and_carries_on_when_started_again() {
    let _serial = serial();
    stop_with_a_job_in_hand("INT");
}

/// The version of the local PostgreSQL cluster, where this process may restart it.
fn postgres_cluster() -> Option<String> {
    let version =
        std::fs::read_dir("/etc/postgresql").ok()?.filter_map(Result::ok).next()?.file_name();
    let available = Command::new("pg_ctlcluster")
        .arg("--help")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok();
    available.then(|| version.to_string_lossy().into_owned())
}

/// PostgreSQL stopped until this is dropped (started again even when the test fails).
struct Outage {
    version: String,
}

impl Outage {
    fn begin(version: &str) -> Outage {
        let stopped = Command::new("pg_ctlcluster")
            .args(["--skip-systemctl-redirect", version, "main", "stop"])
            .status()
            .unwrap();
        assert!(stopped.success(), "pg_ctlcluster stop");
        Outage { version: version.to_owned() }
    }
}

impl Drop for Outage {
    fn drop(&mut self) {
        let started = Command::new("pg_ctlcluster")
            .args(["--skip-systemctl-redirect", &self.version, "main", "start"])
            .status();
        assert!(started.is_ok_and(|s| s.success()), "pg_ctlcluster start");
    }
}

/// Postgres stopped for twice the lease mid-run, then started: coordinators and workers carry
/// on by themselves, and the worker that kept heartbeating (into the void) keeps its lease,
/// since the lease sweep pushes leases back by the time nobody could reach the database.
#[test]
fn a_postgres_outage_longer_than_a_lease_costs_no_healthy_worker_its_lease() {
    let _serial = serial();
    let Some(database) = Database::postgres() else { return };
    let Some(version) = postgres_cluster() else {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "CI needs pg_ctlcluster to restart PostgreSQL"
        );
        eprintln!("skipping: pg_ctlcluster is not available to restart PostgreSQL");
        return;
    };
    // Sweeps far more often than the worker heartbeats, so a lease the database judged by its
    // own clock alone would be taken the moment it is back.
    let settings = Settings { lease_seconds: 3.0, sweep_seconds: 0.1, ..Settings::default() };
    let first = Coordinator::start(&database, &settings);
    let second = Coordinator::start(&database, &settings);
    let climb = upload_bundled(&first, "climb");
    let _worker = worker_of(&[&first.grpc, &second.grpc], "steady");
    let id = launch(
        &first,
        &climb,
        5,
        json!({"irl_iterations": 1, "dqn_episodes": 2500, "monte_carlo_episodes": 2, "hidden": [64, 64]}),
    );
    let held = wait_for(Duration::from_secs(120), "a training job in hand", || {
        jobs(&first, &id)
            .into_iter()
            .find(|j| j["state"] == "leased" && j["iteration"].as_u64().unwrap_or(0) > 0)
    });
    // Down for longer than a lease: nobody can hear a heartbeat meanwhile.
    let outage = Outage::begin(&version);
    let began = Instant::now();
    // Meanwhile both coordinators say they are not ready, over REST and over gRPC health.
    use tonic_health::pb::health_check_response::ServingStatus;
    std::thread::sleep(Duration::from_millis(2500));
    for coordinator in [&first, &second] {
        assert_eq!(get(&coordinator.url("/readyz")).status, 503, "not ready without the database");
        assert_eq!(grpc_health(&coordinator.grpc), ServingStatus::NotServing as i32);
    }
    std::thread::sleep(
        Duration::from_secs_f64(settings.lease_seconds * 2.0).saturating_sub(began.elapsed()),
    );
    drop(outage);
    // Several sweeps later the job is still the worker's, under its first attempt.
    std::thread::sleep(Duration::from_secs(3));
    let job = wait_for(Duration::from_secs(30), "the coordinators to answer again", || {
        let answer = get(&first.url(&format!("/api/v1/experiments/{id}/jobs")));
        (answer.status == 200).then(|| {
            answer.json()["items"]
                .as_array()
                .unwrap()
                .iter()
                .find(|j| j["id"] == held["id"])
                .cloned()
                .unwrap()
        })
    });
    assert_eq!(job["state"], "leased", "the job in hand is still running: {job:#}");
    assert_eq!(
        job["attempts"].as_array().unwrap().len(),
        1,
        "the job in hand kept its lease: {job:#}"
    );
    // Kept not by luck (a heartbeat that happened to come before the sweep) but because the
    // first sweep after the outage pushed every lease back by it.
    let logs = format!("{}\n{}", first.process.log_text(), second.process.log_text());
    assert!(logs.contains("leases pushed back"), "no sweep pushed the leases back:\n{logs}");
    let finished = wait_finished(&second, &id, Duration::from_secs(300));
    assert_eq!(finished["status"], "succeeded", "{finished:#}");
    assert_iterations_once(&finished);
    let all = jobs(&first, &id);
    for job in &all {
        for attempt in job["attempts"].as_array().unwrap() {
            assert_ne!(
                attempt["outcome"], "expired",
                "a lease was lost over the restart: {all:#?}"
            );
        }
    }
    let job = all.iter().find(|j| j["id"] == held["id"]).unwrap();
    assert_eq!(
        job["attempts"].as_array().unwrap().len(),
        1,
        "the job in hand kept its lease: {job:#}"
    );
    // Both coordinators work again without a manual step.
    for coordinator in [&first, &second] {
        assert_eq!(get(&coordinator.url("/readyz")).status, 200);
        wait_for(Duration::from_secs(10), "gRPC health SERVING again", || {
            (grpc_health(&coordinator.grpc) == ServingStatus::Serving as i32).then_some(())
        });
    }
    assert_no_stuck_states(&second);
}

/// A worker played by the test over a real gRPC connection: claims a job, and reports what
/// the test says.
struct Hand {
    runtime: tokio::runtime::Runtime,
    client: abs_proto::v1::worker_client::WorkerClient<tonic::transport::Channel>,
}

impl Hand {
    fn connect(coordinator: &Coordinator) -> Hand {
        let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        let grpc = format!("http://{}", coordinator.grpc);
        let client = runtime.block_on(async {
            let channel =
                tonic::transport::Endpoint::from_shared(grpc).unwrap().connect().await.unwrap();
            abs_proto::v1::worker_client::WorkerClient::new(channel)
                .max_decoding_message_size(1 << 28)
        });
        Hand { runtime, client }
    }

    fn claim(&mut self) -> abs_proto::v1::Job {
        use abs_proto::v1;
        let request = v1::ClaimRequest {
            worker: Some(v1::WorkerInfo {
                worker_id: "hand".into(),
                host: "test".into(),
                version: "0".into(),
                slots: 1,
            }),
            capabilities: None,
            wait_ms: 3000,
            held_learner_states: Vec::new(),
        };
        let mut client = self.client.clone();
        self.runtime.block_on(async move {
            client.claim(request).await.unwrap().into_inner().job.expect("a job")
        })
    }

    fn complete(&mut self, job: &abs_proto::v1::Job) {
        self.complete_with(job, |_| {});
    }

    /// Run the job here and report its result after `edit` has changed it.
    fn complete_with(
        &mut self,
        job: &abs_proto::v1::Job,
        edit: impl FnOnce(&mut abs_proto::v1::complete_request::Result),
    ) {
        let mut result = run_payload(job.payload.clone().unwrap());
        edit(&mut result);
        let request = abs_proto::v1::CompleteRequest {
            job_id: job.job_id.clone(),
            attempt_id: job.attempt_id.clone(),
            lease_key: job.lease_key.clone(),
            result: Some(result),
        };
        let mut client = self.client.clone();
        self.runtime.block_on(async move { client.complete(request).await.unwrap() });
    }

    fn fail(&mut self, job: &abs_proto::v1::Job) {
        let request = abs_proto::v1::FailRequest {
            job_id: job.job_id.clone(),
            attempt_id: job.attempt_id.clone(),
            lease_key: job.lease_key.clone(),
            error: "the test fails it for good".into(),
            retryable: false,
            released: false,
        };
        let mut client = self.client.clone();
        self.runtime.block_on(async move { client.fail(request).await.unwrap() });
    }

    /// Run the experiment's jobs here until its final evaluation is the next job.
    fn train_until_evaluation(&mut self) -> abs_proto::v1::Job {
        loop {
            let job = self.claim();
            if matches!(job.payload, Some(abs_proto::v1::job::Payload::Evaluate(_))) {
                return job;
            }
            self.complete(&job);
        }
    }
}

/// The training payload of a job.
fn training_payload(job: &abs_proto::v1::Job) -> &abs_proto::v1::TrainIteration {
    match &job.payload {
        Some(abs_proto::v1::job::Payload::TrainIteration(message)) => message,
        other => panic!("not a training job: {other:?}"),
    }
}

/// An iteration's μ made to keep the UGVs in view in every rollout (`lost` false: the radius
/// block's lost bit emptied into its centre bin) or to lose them at once (`lost` true: all of
/// the block's mass on the lost bit), as a worker could report either.
fn rollouts_that(lost: bool) -> impl FnOnce(&mut abs_proto::v1::complete_request::Result) {
    move |result| {
        let abs_proto::v1::complete_request::Result::TrainIteration(message) = result else {
            panic!("not a training result");
        };
        let map = abs_core::features::FeatureMap::new(Default::default(), 360.0);
        let range = map.block_range(abs_core::features::Block::Radius);
        let (bins, bit) = (range.start..range.end - 1, range.end - 1);
        let mass: f64 = message.mu[range.clone()].iter().sum();
        for entry in range {
            message.mu[entry] = 0.0;
            message.mu_std[entry] = 0.0;
        }
        message.mu[if lost { bit } else { bins.start + bins.len() / 2 }] = mass;
    }
}

/// An iteration whose policy lost the UGVs, after one that kept them in view, is recorded, and
/// with `warm_start_from = "in-view"` the next iteration warm-starts from the
/// learner that kept them — the coordinator sends that learner's state, kept for it — while
/// with `"last"` it continues from the last; both experiments then finish.
#[test]
fn the_next_iteration_continues_from_the_learner_that_kept_the_ugvs_in_view() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    for (from, back) in [("in-view", true), ("last", false)] {
        let mut config = tiny();
        config["irl_iterations"] = json!(4);
        config["warm_start_from"] = json!(from);
        let id = launch(&coordinator, &climb, 3, config);
        let mut hand = Hand::connect(&coordinator);
        let first = hand.claim();
        assert_eq!(training_payload(&first).iteration, 0);
        hand.complete(&first);
        let kept = hand.claim();
        assert_eq!(training_payload(&kept).iteration, 1);
        hand.complete_with(&kept, rollouts_that(false));
        let losing = hand.claim();
        assert_eq!(training_payload(&losing).iteration, 2);
        assert_eq!(training_payload(&losing).warm_start_attempt, kept.attempt_id);
        hand.complete_with(&losing, rollouts_that(true));
        let next = hand.claim();
        let payload = training_payload(&next);
        assert_eq!(payload.iteration, 3);
        let expected = if back { &kept.attempt_id } else { &losing.attempt_id };
        assert_eq!(&payload.warm_start_attempt, expected, "{from}");
        // The state itself travels (this hand holds none): iteration 1's learner again.
        assert!(!payload.warm_start.is_empty());
        assert_eq!(payload.warm_start == training_payload(&losing).warm_start, back, "{from}");
        hand.complete(&next);
        let evaluation = hand.train_until_evaluation();
        hand.complete(&evaluation);
        let finished = wait_finished(&coordinator, &id, Duration::from_secs(60));
        assert_eq!(finished["status"], "succeeded", "{finished:#}");
        let iterations = finished["iterations"].as_array().unwrap();
        assert_eq!(iterations.len(), 5, "every iteration is recorded: {finished:#}");
        assert_eq!(finished["config"]["warm_start_from"], from);
    }
    assert_no_stuck_states(&coordinator);
}

fn tiny() -> Value {
    json!({"irl_iterations": 1, "dqn_episodes": 2, "monte_carlo_episodes": 2, "hidden": [16, 16]})
}

fn request_evaluation(coordinator: &Coordinator, id: &str) -> Value {
    let answer = post_json(
        &coordinator.url(&format!("/api/v1/experiments/{id}/evaluations")),
        &json!({"cases": [{"seed": 9}], "wait_seconds": 0}),
    );
    assert_eq!(answer.status, 202, "{}", String::from_utf8_lossy(&answer.body));
    answer.json()
}

fn requested_evaluation_fails_after_the_final_one(database: &Database) {
    let coordinator = Coordinator::start(database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    let id = launch(&coordinator, &climb, 1, tiny());
    let mut hand = Hand::connect(&coordinator);
    let last = hand.train_until_evaluation();
    // A requested evaluation is queued behind the final one ...
    request_evaluation(&coordinator, &id);
    // ... the final one finishes while it is queued, then it fails for good.
    hand.complete(&last);
    let requested = hand.claim();
    hand.fail(&requested);
    let finished = wait_finished(&coordinator, &id, Duration::from_secs(30));
    assert_eq!(finished["status"], "succeeded", "{finished:#}");
    assert_eq!(finished["evaluations"][0]["status"], "failed", "{finished:#}");
    assert_no_stuck_states(&coordinator);
}

#[test]
fn a_requested_evaluation_failing_after_the_final_one_leaves_nothing_running_on_sqlite() {
    let _serial = serial();
    requested_evaluation_fails_after_the_final_one(&Database::sqlite());
}

#[test]
fn a_requested_evaluation_failing_after_the_final_one_leaves_nothing_running_on_postgres() {
    let _serial = serial();
    let Some(database) = Database::postgres() else { return };
    requested_evaluation_fails_after_the_final_one(&database);
}

#[test]
fn cancel_ends_every_evaluation_of_the_experiment() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    let id = launch(&coordinator, &climb, 1, tiny());
    let mut hand = Hand::connect(&coordinator);
    let _final = hand.train_until_evaluation();
    request_evaluation(&coordinator, &id);
    request_evaluation(&coordinator, &id);
    let cancelled = post(
        &coordinator.url(&format!("/api/v1/experiments/{id}/cancel")),
        "application/json",
        b"",
    );
    assert_eq!(cancelled.json()["status"], "cancelled");
    let after = get(&coordinator.url(&format!("/api/v1/experiments/{id}"))).json();
    assert_eq!(after["status"], "cancelled");
    assert_eq!(after["evaluation"]["status"], "cancelled", "{after:#}");
    let statuses: Vec<&str> = after["evaluations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["status"].as_str().unwrap())
        .collect();
    assert_eq!(statuses, ["cancelled", "cancelled"]);
    let all = jobs(&coordinator, &id);
    assert!(all.iter().all(|j| j["state"] != "queued"), "{all:#?}");
    assert_no_stuck_states(&coordinator);
}

#[test]
fn one_experiment_that_cannot_be_recovered_is_failed_and_the_rest_start() {
    let _serial = serial();
    let Some(database) = Database::postgres() else { return };
    let settings = Settings::default();
    let mut coordinator = Coordinator::start(&database, &settings);
    let climb = upload_bundled(&coordinator, "climb");
    let broken = launch(&coordinator, &climb, 1, tiny());
    let healthy = launch(&coordinator, &climb, 2, tiny());
    coordinator.process.kill9();
    // The broken one: its stored task is no task, and it has nothing queued, so the restart
    // must move it on and cannot.
    let name = database.url().rsplit('/').next().unwrap().to_owned();
    let psql = Command::new("psql")
        .args(["-h", "127.0.0.1", "-p", "5432", "-d", &name, "-v", "ON_ERROR_STOP=1", "-q"])
        .args(["-c", &format!("UPDATE experiments SET task = 'no-such-task' WHERE id = {broken}; UPDATE jobs SET state = 'cancelled' WHERE experiment_id = {broken};")])
        .status()
        .unwrap();
    assert!(psql.success());
    let coordinator = Coordinator::start(&database, &settings);
    let failed = get(&coordinator.url(&format!("/api/v1/experiments/{broken}"))).json();
    assert_eq!(failed["status"], "failed", "{failed:#}");
    assert!(failed["reason"].as_str().unwrap().contains("could not be recovered"), "{failed:#}");
    let _worker = coordinator.worker("after");
    let finished = wait_finished(&coordinator, &healthy, Duration::from_secs(120));
    assert_eq!(finished["status"], "succeeded");
    assert_no_stuck_states(&coordinator);
}

fn metric(coordinator: &Coordinator, name: &str) -> u64 {
    let text = String::from_utf8(get(&coordinator.url("/metrics")).body).unwrap();
    text.lines()
        .find_map(|line| line.strip_prefix(name).and_then(|rest| rest.trim().parse().ok()))
        .unwrap_or_else(|| panic!("no {name} in\n{text}"))
}

/// The worker that trained an iteration holds its learner state: the next iteration is
/// offered to it and sent without the state.
#[test]
fn the_worker_holding_the_learner_state_gets_the_next_iteration_without_it() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    let _worker = coordinator.worker("keeper");
    let id = launch(&coordinator, &climb, 4, steady(3));
    let finished = wait_finished(&coordinator, &id, Duration::from_secs(180));
    assert_eq!(finished["status"], "succeeded");
    let iterations = finished["iterations"].as_array().unwrap().len() as u64;
    // Every iteration after π⁽⁰⁾ warm-starts from the one before, which this worker trained.
    assert_eq!(metric(&coordinator, "abs_learner_states_reused_total"), iterations - 1);
    assert_eq!(metric(&coordinator, "abs_learner_states_sent_total"), 0);
    assert_no_stuck_states(&coordinator);
}

/// What an experiment's iterations record, to compare two runs: each iteration's t, w and μ,
/// and the selected policy's bytes.
fn outcome(coordinator: &Coordinator, id: &str) -> (Vec<Value>, Vec<u8>) {
    let experiment = get(&coordinator.url(&format!("/api/v1/experiments/{id}"))).json();
    assert_eq!(experiment["status"], "succeeded", "{experiment:#}");
    let iterations = experiment["iterations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| json!({"index": i["index"], "t": i["t"], "w": i["w"], "mu": i["mu"]}))
        .collect();
    let policy = get(&coordinator.url(&format!("/api/v1/experiments/{id}/policy")));
    assert_eq!(policy.status, 200);
    (iterations, policy.body)
}

/// Workers report what each warm-started iteration changed (a delta), and the coordinator
/// stores it onto the chain it composes from, making a state whole again every few deltas.
/// A worker SIGKILLed mid-chain hands the chain to another, which is sent the state composed
/// from the chain: the run's iterations, w, μ and policy are exactly an undisturbed run's.
#[test]
fn a_worker_killed_mid_chain_leaves_the_run_exactly_as_an_undisturbed_one() {
    let _serial = serial();
    let database = Database::sqlite();
    // Every state in the directory, however small (the climb learner's are kilobytes).
    let settings =
        Settings { extra: vec!["--inline-state-bytes".into(), "0".into()], ..Settings::default() };
    let coordinator = Coordinator::start(&database, &settings);
    let climb = upload_bundled(&coordinator, "climb");
    let config = json!({"irl_iterations": 11, "dqn_episodes": 12, "monte_carlo_episodes": 2,
                        "hidden": [32, 32]});
    let mut steady = coordinator.worker("steady");
    let undisturbed = launch(&coordinator, &climb, 6, config.clone());
    wait_finished(&coordinator, &undisturbed, Duration::from_secs(300));
    steady.kill9();
    let deltas = metric(&coordinator, "abs_learner_state_deltas_total");
    // Every iteration after π⁽⁰⁾'s first successor warm-starts: its state comes as a delta.
    assert!(deltas >= 9, "{deltas} deltas");
    assert!(metric(&coordinator, "abs_learner_states_made_whole_total") >= 1);
    let sent = metric(&coordinator, "abs_learner_states_sent_total");

    let mut doomed = coordinator.worker("doomed");
    let disturbed = launch(&coordinator, &climb, 6, config);
    wait_for(Duration::from_secs(300), "a training job deep in the chain", || {
        jobs(&coordinator, &disturbed).into_iter().find(|job| {
            job["state"] == "leased"
                && job["worker"] == "doomed"
                && job["iteration"].as_u64().unwrap_or(0) >= 5
        })
    });
    doomed.kill9();
    let _survivor = coordinator.worker("survivor");
    let finished = wait_finished(&coordinator, &disturbed, Duration::from_secs(300));
    assert_iterations_once(&finished);
    assert!(
        metric(&coordinator, "abs_learner_states_sent_total") > sent,
        "the survivor was sent the state composed from the chain"
    );
    assert_eq!(outcome(&coordinator, &disturbed), outcome(&coordinator, &undisturbed));
    // Once ended, each keeps only the state its checkpoint warm-starts from, whole or with its
    // chain; the directory holds nothing else.
    let directory = database.state_dir().expect("an SQLite file keeps its states beside it");
    let files = std::fs::read_dir(&directory).unwrap().count();
    assert!((2..=2 * 8).contains(&files), "{files} files in {}", directory.display());
    assert_no_stuck_states(&coordinator);
}

/// An idle worker's claims look at the queue without writing: over several polls the
/// coordinator begins at most one write transaction (the worker's presence, every 5 s).
#[test]
fn an_idle_worker_polls_without_writing() {
    let _serial = serial();
    let database = Database::sqlite();
    let settings = Settings { lease_seconds: 2000.0, sweep_seconds: 600.0, ..Settings::default() };
    let coordinator = Coordinator::start(&database, &settings);
    let _worker = coordinator.worker("idle");
    wait_for(Duration::from_secs(30), "the worker's first polls", || {
        (metric(&coordinator, "abs_claim_polls_total") >= 2).then_some(())
    });
    let (polls, writes) = (
        metric(&coordinator, "abs_claim_polls_total"),
        metric(&coordinator, "abs_store_write_transactions_total"),
    );
    std::thread::sleep(Duration::from_millis(3500));
    let polled = metric(&coordinator, "abs_claim_polls_total") - polls;
    let written = metric(&coordinator, "abs_store_write_transactions_total") - writes;
    assert!(polled >= 3, "the worker polled {polled} times");
    assert!(written <= 1, "{written} write transactions over {polled} polls");
}

/// `abs up` killed with a job in hand: started again, it gives its old local workers' jobs
/// back at once (their attempt `released`, not left to expire).
#[test]
fn abs_up_killed_with_a_job_in_hand_gives_it_back_when_started_again() {
    let _serial = serial();
    let directory = tempdir::Dir::new("up-kill");
    let data = directory.0.join("data");
    let mut up = abs_up(&data);
    let id = launch_slow_climb(&up, 2, 2000);
    let held = wait_for(Duration::from_secs(120), "a training job in hand", || {
        get(&format!("{}/api/v1/experiments/{id}/jobs", up.base)).json()["items"]
            .as_array()
            .unwrap()
            .iter()
            .find(|j| j["state"] == "leased" && j["iteration"].as_u64().unwrap_or(0) > 0)
            .cloned()
    });
    let _ = up.child.kill();
    let _ = up.child.wait();
    let up = abs_up(&data);
    let jobs = get(&format!("{}/api/v1/experiments/{id}/jobs", up.base)).json();
    let job = jobs["items"].as_array().unwrap().iter().find(|j| j["id"] == held["id"]).unwrap();
    assert_eq!(job["attempts"][0]["outcome"], "released", "{job:#}");
    assert_eq!(job["failures"], 0);
}

/// An experiment's training runs on one kernel: the first training lease pins the kernel of the
/// worker that took it; a worker on another kernel gets none of its later training jobs while
/// the experiment (API and page) says it waits for one; a worker on the pinned kernel finishes
/// it, and every iteration records the kernel.
#[test]
fn an_experiments_training_stays_on_the_kernel_it_started_on() {
    use abs_core::learner::Kernel;
    let _serial = serial();
    let Some(other) = [Kernel::Avx512, Kernel::Avx2].into_iter().find(|kernel| kernel.available())
    else {
        eprintln!("only the portable kernel runs here: nothing to pin against");
        return;
    };
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    let mut first = coordinator.worker_with("portable-1", &[("ABS_KERNEL", "portable")]);
    let id = launch(&coordinator, &climb, 4, steady(5));
    wait_for(Duration::from_secs(120), "two recorded iterations", || {
        (recorded(&coordinator, &id) >= 2).then_some(())
    });
    first.signal("TERM");
    let _ = first.child.wait();
    let experiment_url = coordinator.url(&format!("/api/v1/experiments/{id}"));
    assert_eq!(get(&experiment_url).json()["kernel"], "portable");
    let _other = coordinator.worker_with("other", &[("ABS_KERNEL", other.name())]);
    let waiting = wait_for(Duration::from_secs(30), "the experiment to say it waits", || {
        get(&experiment_url).json()["waiting"].as_str().map(str::to_owned)
    });
    assert!(waiting.contains("portable kernel"), "{waiting}");
    let page =
        String::from_utf8(get(&coordinator.url(&format!("/experiments/{id}"))).body).unwrap();
    assert!(page.contains("waits for a worker with the portable kernel"), "{page}");
    // Long enough for the other worker to have claimed many times over.
    std::thread::sleep(Duration::from_secs(3));
    let before = recorded(&coordinator, &id);
    let _second = coordinator.worker_with("portable-2", &[("ABS_KERNEL", "portable")]);
    let finished = wait_finished(&coordinator, &id, Duration::from_secs(180));
    assert_eq!(finished["status"], "succeeded", "{finished:#}");
    assert!(finished["waiting"].is_null());
    let iterations = finished["iterations"].as_array().unwrap();
    assert!(iterations.len() > before);
    for iteration in iterations {
        assert_eq!(iteration["kernel"], "portable", "{iteration:#}");
        assert_eq!(iteration["backend"], "native");
    }
    for job in jobs(&coordinator, &id).iter().filter(|job| job["kind"] == "train_iteration") {
        for attempt in job["attempts"].as_array().unwrap() {
            assert_ne!(attempt["worker"], "other", "a training attempt on {other}: {job:#}");
        }
    }
    assert_no_stuck_states(&coordinator);
}

/// An experiment asks for a learner backend in its config, and a device for it; the coordinator
/// checks the request at launch and leases its training only to workers that offer that backend
/// on a device that fits. In a build without tch no worker offers it: the experiment says it
/// waits for one, no training attempt is made, and cancel ends it.
#[test]
fn an_experiment_asking_for_a_backend_no_worker_has_waits_and_says_so() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    for (method, config, expected) in [
        ("irl", json!({"backend": "tch", "device": "tpu"}), "not a device"),
        ("irl", json!({"backend": "torch"}), "backend"),
        ("irl", json!({"device": "cuda:0"}), "the native backend runs on the CPU"),
        ("bc", json!({"backend": "tch"}), "behavioural cloning runs on the native backend"),
    ] {
        let launched = post_json(
            &coordinator.url("/api/v1/experiments"),
            &json!({"method": method, "task": "climb", "demonstrations": [climb], "config": config}),
        );
        let body = String::from_utf8_lossy(&launched.body).into_owned();
        assert!(matches!(launched.status, 400 | 422), "{config}: {body}");
        assert!(body.contains(expected), "{config}: {body}");
    }
    let (backend_wanted, device) =
        if cfg!(feature = "tch") { ("tch", "cuda:7") } else { ("tch", "cpu") };
    let mut config = steady(2);
    config["backend"] = json!(backend_wanted);
    config["device"] = json!(device);
    let id = launch(&coordinator, &climb, 6, config);
    let _worker = coordinator.worker_with("plain", &[]);
    let url = coordinator.url(&format!("/api/v1/experiments/{id}"));
    let waiting = wait_for(Duration::from_secs(30), "the experiment to say it waits", || {
        get(&url).json()["waiting"].as_str().map(str::to_owned)
    });
    assert!(waiting.contains(&format!("the tch backend, device {device}")), "{waiting}");
    let value = get(&url).json();
    assert_eq!(value["backend"], "tch");
    assert_eq!(value["device"], device);
    let page =
        String::from_utf8(get(&coordinator.url(&format!("/experiments/{id}"))).body).unwrap();
    assert!(page.contains(&format!("<span id=\"backend\">tch on {device}</span>")), "{page}");
    // Long enough for the worker to have claimed many times over; π⁽⁰⁾ is a training job too.
    std::thread::sleep(Duration::from_secs(3));
    for job in jobs(&coordinator, &id).iter().filter(|job| job["kind"] == "train_iteration") {
        assert!(job["attempts"].as_array().unwrap().is_empty(), "{job:#}");
    }
    let cancelled =
        post_json(&coordinator.url(&format!("/api/v1/experiments/{id}/cancel")), &json!({}));
    assert!(cancelled.status < 300, "{}", String::from_utf8_lossy(&cancelled.body));
    let finished = wait_finished(&coordinator, &id, Duration::from_secs(30));
    assert_eq!(finished["status"], "cancelled", "{finished:#}");
    assert_no_stuck_states(&coordinator);
}

/// A small experiment on the tch backend through coordinator and worker: the worker offers tch
/// on its device, trains every iteration there (each records backend tch and kernel cpu), and
/// the policy it trained is flown by the native actor in the final evaluation.
#[cfg(feature = "tch")]
#[test]
fn a_small_experiment_trains_on_the_tch_backend_through_a_worker() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    let _worker = coordinator.worker_with("torch", &[("ABS_TCH_DEVICE", "cpu")]);
    let mut config = steady(3);
    config["backend"] = json!("tch");
    config["device"] = json!("cpu");
    let id = launch(&coordinator, &climb, 4, config);
    let finished = wait_finished(&coordinator, &id, Duration::from_secs(180));
    assert_eq!(finished["status"], "succeeded", "{finished:#}");
    assert_eq!(finished["backend"], "tch");
    assert_eq!(finished["kernel"], "cpu");
    let iterations = finished["iterations"].as_array().unwrap();
    assert_eq!(iterations.len(), 4, "{finished:#}");
    for iteration in iterations {
        assert_eq!(iteration["backend"], "tch", "{iteration:#}");
        assert_eq!(iteration["kernel"], "cpu", "{iteration:#}");
    }
    let t: Vec<f64> = iterations.iter().map(|i| i["t"].as_f64().unwrap()).collect();
    assert!(t[3] < t[0], "the loop closes in on tch: {t:?}");
    let evaluation = &finished["evaluation"];
    assert!(evaluation["summary"].is_object() || evaluation["agents"].is_object(), "{finished:#}");
    let workers = get(&coordinator.url("/api/v1/workers")).json();
    let listed = workers["items"].as_array().unwrap().iter().find(|w| w["id"] == "torch").cloned();
    let capabilities = &listed.unwrap()["capabilities"];
    assert_eq!(capabilities["backends"][0]["name"], "tch", "{workers:#}");
    assert_eq!(capabilities["backends"][0]["device"], "cpu", "{workers:#}");
    assert_no_stuck_states(&coordinator);
}

/// A worker told to train tch on a device its machine lacks stops at start and says why,
/// rather than offering a backend it cannot run.
#[cfg(feature = "tch")]
#[test]
fn a_worker_whose_tch_backend_device_is_missing_stops_at_start() {
    let missing = format!("cuda:{}", abs_core::learner::backend::cuda_devices());
    let output = Command::new(ABS)
        .args(["worker", "--coordinator", "http://127.0.0.1:9", "--id", "nowhere"])
        .env("ABS_TCH_DEVICE", &missing)
        .output()
        .unwrap();
    assert!(!output.status.success());
    let error = String::from_utf8_lossy(&output.stderr);
    assert!(error.contains(&format!("ABS_TCH_DEVICE: {missing} is not available here")), "{error}");
}
