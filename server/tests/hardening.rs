//! What one bad part must never do to everyone else: a buggy worker's results, a hostile
//! client's small requests, a lost reply, a closed log pipe. Each test here failed before the
//! fix it checks.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;

/// Start `command` with stderr piped, read it until a line containing `ready`, then close the
/// pipe's reading end, so every later write to stderr fails (EPIPE); then SIGTERM it and check
/// it exits within seconds, cleanly.
fn stops_on_sigterm_with_stderr_closed(mut command: Command, ready: &str) {
    let mut child = command
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .stdin(Stdio::null())
        .spawn()
        .expect("start the abs binary");
    let stderr = child.stderr.take().unwrap();
    let mut reader = BufReader::new(stderr);
    let mut seen = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let mut line = String::new();
        let read = reader.read_line(&mut line).unwrap_or(0);
        assert!(read > 0 && Instant::now() < deadline, "never ready: {seen:#?}");
        if line.contains(ready) {
            break;
        }
        seen.push(line);
    }
    // The reader goes away: the process's stderr is now a pipe nobody reads.
    drop(reader);
    std::thread::sleep(Duration::from_millis(300));
    let pid = child.id().to_string();
    assert!(Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let started = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > Duration::from_secs(15) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("did not stop within 15 s of SIGTERM with stderr closed");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "exit status {status:?}");
}

#[test]
fn abs_serve_stops_on_sigterm_when_its_stderr_is_a_closed_pipe() {
    let _serial = serial();
    let database = Database::sqlite();
    let mut command = Command::new(ABS);
    command
        .args(["serve", "--database-url", &database.url()])
        .args(["--http", "127.0.0.1:0", "--grpc", "127.0.0.1:0"])
        .env_remove("ABS_API_TOKEN")
        .env_remove("ABS_WORKER_TOKEN");
    stops_on_sigterm_with_stderr_closed(command, "abs: listening");
}

#[test]
fn abs_worker_stops_on_sigterm_when_its_stderr_is_a_closed_pipe() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let mut command = Command::new(ABS);
    command
        .args(["worker", "--coordinator", &format!("http://{}", coordinator.grpc)])
        .args(["--id", "closed-pipe"])
        .env("ABS_LOG", "info");
    stops_on_sigterm_with_stderr_closed(command, "worker pulling");
}

#[test]
fn abs_up_stops_on_sigterm_when_its_stderr_is_a_closed_pipe() {
    let _serial = serial();
    let directory = tempdir::Dir::new("up-pipe");
    let mut command = Command::new(ABS);
    command
        .args(["up", "--data-dir", &directory.0.display().to_string(), "--workers", "1"])
        .args(["--http", "127.0.0.1:0", "--grpc", "127.0.0.1:0"])
        .env_remove("ABS_API_TOKEN")
        .env_remove("ABS_WORKER_TOKEN");
    stops_on_sigterm_with_stderr_closed(command, "abs: listening");
}

use abs_proto::v1;
use abs_proto::v1::worker_client::WorkerClient;
use serde_json::{Value, json};

/// A tiny climb configuration: seconds of work.
fn tiny() -> Value {
    json!({"irl_iterations": 1, "dqn_episodes": 2, "monte_carlo_episodes": 2, "hidden": [16, 16], "bc_epochs": 2})
}

/// A worker speaking the protocol by hand, to send what a real one never would.
struct Hand {
    client: WorkerClient<tonic::transport::Channel>,
    info: v1::WorkerInfo,
}

impl Hand {
    async fn connect(coordinator: &Coordinator, id: &str) -> Hand {
        let channel =
            tonic::transport::Endpoint::from_shared(format!("http://{}", coordinator.grpc))
                .unwrap()
                .connect()
                .await
                .unwrap();
        Hand {
            client: WorkerClient::new(channel)
                .max_decoding_message_size(1 << 28)
                .max_encoding_message_size(1 << 28),
            info: v1::WorkerInfo {
                worker_id: id.into(),
                host: "test".into(),
                version: "0".into(),
                slots: 1,
            },
        }
    }

    async fn claim(&mut self, kinds: &[&str]) -> v1::Job {
        let request = v1::ClaimRequest {
            worker: Some(self.info.clone()),
            capabilities: Some(v1::Capabilities {
                job_kinds: kinds.iter().map(|k| (*k).to_owned()).collect(),
                learner: "native".into(),
                kernel: abs_core::learner::kernel::current().name().into(),
                backends: Vec::new(),
            }),
            wait_ms: 3000,
            held_learner_states: Vec::new(),
        };
        for _ in 0..20 {
            if let Some(job) = self.client.claim(request.clone()).await.unwrap().into_inner().job {
                return job;
            }
        }
        panic!("no job came up");
    }

    async fn complete(
        &mut self,
        job: &v1::Job,
        result: v1::complete_request::Result,
    ) -> Result<v1::CompleteResponse, tonic::Status> {
        self.client
            .complete(v1::CompleteRequest {
                job_id: job.job_id.clone(),
                attempt_id: job.attempt_id.clone(),
                lease_key: job.lease_key.clone(),
                result: Some(result),
            })
            .await
            .map(tonic::Response::into_inner)
    }
}

fn training(result: &mut v1::complete_request::Result) -> &mut v1::TrainIterationResult {
    match result {
        v1::complete_request::Result::TrainIteration(message) => message,
        other => panic!("not a training result: {other:?}"),
    }
}

fn evaluated(result: &mut v1::complete_request::Result) -> &mut v1::EvaluateResult {
    match result {
        v1::complete_request::Result::Evaluate(message) => message,
        other => panic!("not an evaluation result: {other:?}"),
    }
}

/// The job's attempts as the API lists them, and its last error.
fn job_of(coordinator: &Coordinator, experiment: &str, job: &str) -> Value {
    jobs(coordinator, experiment).into_iter().find(|j| j["id"] == job).unwrap()
}

/// Every view of an experiment answers 200.
fn views_answer(coordinator: &Coordinator, experiment: &str) {
    for path in [
        "/".to_owned(),
        "/api/v1/experiments".to_owned(),
        format!("/api/v1/experiments/{experiment}"),
        format!("/experiments/{experiment}"),
        format!("/experiments/{experiment}/charts/t.svg"),
        format!("/experiments/{experiment}/charts/trajectory.svg"),
        format!("/experiments/{experiment}/charts/returns.svg"),
    ] {
        let answer = get(&coordinator.url(&path));
        assert_eq!(answer.status, 200, "{path}: {}", String::from_utf8_lossy(&answer.body));
    }
}

/// Results with numbers that are not finite or out of their bounds, and policies that do not
/// fit the job, are refused: each is a failed attempt with the reason, and nothing of it is
/// stored; the experiment carries on with a good result and every view answers.
#[test]
fn worker_results_out_of_bounds_or_not_fitting_the_job_are_failed_attempts_that_store_nothing() {
    let _serial = serial();
    let database = Database::sqlite();
    let settings =
        Settings { extra: vec!["--max-attempts".into(), "10".into()], ..Settings::default() };
    let coordinator = Coordinator::start(&database, &settings);
    let climb = upload_bundled(&coordinator, "climb");
    let launched = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": tiny(), "evaluation": {"cases": 1}}),
    );
    assert_eq!(launched.status, 201, "{}", String::from_utf8_lossy(&launched.body));
    let experiment = launched.json()["id"].as_str().unwrap().to_owned();
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    runtime.block_on(async {
        let mut hand = Hand::connect(&coordinator, "buggy").await;
        let kinds = ["train_iteration", "evaluate", "clone_behaviour"];
        // Refuse `edit` of a real result of the next job; returns the job.
        macro_rules! refused {
            ($edit:expr, $reason:expr) => {{
                let job = hand.claim(&kinds).await;
                let mut result = run_payload(job.payload.clone().unwrap());
                ($edit)(&mut result);
                let status = hand.complete(&job, result).await.unwrap_err();
                assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
                assert!(status.message().contains($reason), "{status:?}");
                let stored = job_of(&coordinator, &experiment, &job.job_id);
                let error = stored["error"].as_str().unwrap_or("");
                assert!(
                    error.contains("refused the result") && error.contains($reason),
                    "{stored:#}"
                );
                let attempt = stored["attempts"].as_array().unwrap().last().unwrap().clone();
                assert_eq!(attempt["outcome"], "failed", "{stored:#}");
                views_answer(&coordinator, &experiment);
                job
            }};
        }
        // Iteration 0: a μ that is not finite, then one out of its bounds.
        refused!(|r: &mut v1::complete_request::Result| training(r).mu[0] = f64::NAN, "mu[0]");
        refused!(|r: &mut v1::complete_request::Result| training(r).mu_std[1] = -3.0, "mu_std[1]");
        let iterations = get(&coordinator.url(&format!("/api/v1/experiments/{experiment}"))).json()
            ["iterations"]
            .clone();
        assert_eq!(iterations, json!([]), "nothing of a refused result is stored");
        let job = hand.claim(&kinds).await;
        let result = run_payload(job.payload.clone().unwrap());
        hand.complete(&job, result).await.unwrap();
        // Iteration 1: curves that are not finite, then policies that do not fit.
        refused!(
            |r: &mut v1::complete_request::Result| training(r).losses[0] = f64::NAN,
            "losses[0]"
        );
        refused!(
            |r: &mut v1::complete_request::Result| training(r).returns[1] = f64::INFINITY,
            "returns[1]"
        );
        refused!(|r: &mut v1::complete_request::Result| training(r).epsilon = 7.0, "epsilon");
        let combined =
            abs_core::experiment::ExperimentConfig::default().resolve(abs_core::Task::Combined);
        let other_task = abs_core::experiment::policy_of(
            abs_core::experiment::Method::Irl,
            abs_core::Task::Combined,
            &combined,
            1,
            abs_core::experiment::fresh_learner(abs_core::Task::Combined, &combined, 1, 1)
                .network(),
            1,
            &abs_core::experiment::Compute::of(abs_core::learner::Learner::Native),
        )
        .to_safetensors()
        .unwrap();
        refused!(
            |r: &mut v1::complete_request::Result| training(r).policy = other_task.clone(),
            "flies combined"
        );
        let mut small = abs_core::experiment::ExperimentConfig {
            hidden: Some(vec![2, 3]),
            ..Default::default()
        }
        .resolve(abs_core::Task::Climb);
        small.dqn.hidden = vec![2, 3];
        let mut shaped = abs_core::experiment::policy_of(
            abs_core::experiment::Method::Irl,
            abs_core::Task::Climb,
            &small,
            1,
            abs_core::experiment::fresh_learner(abs_core::Task::Climb, &small, 1, 1).network(),
            1,
            &abs_core::experiment::Compute::of(abs_core::learner::Learner::Native),
        );
        shaped.network.parameters_mut().iter_mut().for_each(|w| *w = f32::NAN);
        let shaped = shaped.to_safetensors().unwrap();
        refused!(
            |r: &mut v1::complete_request::Result| training(r).policy = shaped.clone(),
            "layer sizes"
        );
        refused!(
            |r: &mut v1::complete_request::Result| training(r).learner_state = b"junk".to_vec(),
            "learner state"
        );
        let job = hand.claim(&kinds).await;
        let result = run_payload(job.payload.clone().unwrap());
        hand.complete(&job, result).await.unwrap();
        // The final evaluation: NaN and infinite errors, steps beyond the horizon.
        refused!(
            |r: &mut v1::complete_request::Result| evaluated(r).cases[0].distance_mean = f64::NAN,
            "distance_error.mean"
        );
        refused!(
            |r: &mut v1::complete_request::Result| evaluated(r).cases[0].radius_mean =
                f64::INFINITY,
            "radius_error.mean"
        );
        refused!(
            |r: &mut v1::complete_request::Result| evaluated(r).cases[0].steps = 4_000_000_000,
            "steps"
        );
        let job = hand.claim(&kinds).await;
        let result = run_payload(job.payload.clone().unwrap());
        hand.complete(&job, result).await.unwrap();
    });
    let finished = wait_finished(&coordinator, &experiment, Duration::from_secs(60));
    assert_eq!(finished["status"], "succeeded", "{finished:#}");
    let summary = &finished["evaluation"]["summary"];
    assert!(summary["distance_error"]["mean"].as_f64().unwrap().is_finite(), "{summary}");
    views_answer(&coordinator, &experiment);
    assert_no_stuck_states(&coordinator);
}
