//! What one bad part must never do to everyone else: a buggy worker's results, a hostile
//! client's small requests, a lost reply, a closed log pipe. Each test here failed before the
//! fix it checks.

#![allow(clippy::unwrap_used, clippy::expect_used)]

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
    token: Option<String>,
}

impl Hand {
    async fn connect(coordinator: &Coordinator, id: &str) -> Hand {
        Hand::connect_to(&coordinator.grpc, id).await
    }

    async fn connect_to(grpc: &str, id: &str) -> Hand {
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{grpc}"))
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
            token: None,
        }
    }

    /// A message as a request, with the worker token when this hand has one.
    fn request<T>(&self, message: T) -> tonic::Request<T> {
        let mut request = tonic::Request::new(message);
        if let Some(token) = &self.token {
            request
                .metadata_mut()
                .insert("authorization", format!("Bearer {token}").parse().unwrap());
        }
        request
    }

    fn claim_request(&self, kinds: &[&str]) -> v1::ClaimRequest {
        v1::ClaimRequest {
            worker: Some(self.info.clone()),
            capabilities: Some(v1::Capabilities {
                job_kinds: kinds.iter().map(|k| (*k).to_owned()).collect(),
                learner: "native".into(),
                kernel: abs_core::learner::kernel::current().name().into(),
                backends: Vec::new(),
            }),
            wait_ms: 3000,
            held_learner_states: Vec::new(),
        }
    }

    async fn claim(&mut self, kinds: &[&str]) -> v1::Job {
        for _ in 0..20 {
            let request = self.request(self.claim_request(kinds));
            if let Some(job) = self.client.claim(request).await.unwrap().into_inner().job {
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
        let request = self.request(v1::CompleteRequest {
            job_id: job.job_id.clone(),
            attempt_id: job.attempt_id.clone(),
            lease_key: job.lease_key.clone(),
            result: Some(result),
        });
        self.client.complete(request).await.map(tonic::Response::into_inner)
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
        // μ by kind of sequence: not whole kinds, then kinds a climb job has none of.
        refused!(
            |r: &mut v1::complete_request::Result| training(r).mu_by_kind = vec![0.5; 3],
            "mu_by_kind has 3 entries"
        );
        refused!(
            |r: &mut v1::complete_request::Result| {
                let message = training(r);
                message.mu_by_kind = message.mu.clone();
            },
            "mu_by_kind holds 1 kinds"
        );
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
        // A delta onto a state the experiment does not hold (or a whole state that names a
        // base) is refused, whichever this iteration's result carries.
        refused!(
            |r: &mut v1::complete_request::Result| training(r).learner_state_base =
                "00000000-0000-0000-0000-000000000000".into(),
            "learner_state_base"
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

/// The SQLite database behind a test's coordinator, opened beside it (what an older version
/// stored, or a repair, is written here).
async fn sqlite(database: &Database) -> sqlx::SqlitePool {
    sqlx::SqlitePool::connect(&database.url()).await.unwrap()
}

async fn execute(pool: &sqlx::SqlitePool, sql: &str) {
    sqlx::query(sql).execute(pool).await.unwrap_or_else(|e| panic!("{sql}: {e}"));
}

/// Run a tiny climb experiment to its end with a real worker; returns its id.
fn finished_experiment(coordinator: &Coordinator) -> String {
    let climb = upload_bundled(coordinator, "climb");
    let launched = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": tiny(), "evaluation": {"cases": 1}}),
    );
    let experiment = launched.json()["id"].as_str().unwrap().to_owned();
    let worker = coordinator.worker("honest");
    let finished = wait_finished(coordinator, &experiment, Duration::from_secs(120));
    assert_eq!(finished["status"], "succeeded", "{finished:#}");
    drop(worker);
    experiment
}

/// A row an older version stored without checking (NaN results kept as JSON null) never makes
/// a view answer 500: the view shows what it can and names the record. Migration 5's repair
/// then sets such rows aside, saying why.
#[test]
fn an_odd_stored_row_is_named_by_every_view_and_the_repair_sets_it_aside() {
    let _serial = serial();
    let database = Database::sqlite();
    let mut coordinator = Coordinator::start(&database, &Settings::default());
    let experiment = finished_experiment(&coordinator);
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    // What an older version stored for a worker that sent NaN.
    let pool = runtime.block_on(sqlite(&database));
    runtime.block_on(async {
        execute(&pool, &format!("UPDATE evaluations SET results = json_set(results, '$[0].distance_error.mean', json('null')) WHERE experiment_id = {experiment}")).await;
        execute(&pool, &format!("UPDATE iterations SET dqn = json_set(dqn, '$.returns[0]', json('null')) WHERE experiment_id = {experiment} AND idx = 1")).await;
    });
    views_answer(&coordinator, &experiment);
    let view = get(&coordinator.url(&format!("/api/v1/experiments/{experiment}"))).json();
    let problem = view["evaluation"]["problem"].as_str().unwrap_or("");
    assert!(problem.contains("evaluation") && problem.contains("do not read"), "{view:#}");
    let page = String::from_utf8(get(&coordinator.url(&format!("/experiments/{experiment}"))).body)
        .unwrap();
    assert!(page.contains("do not read"), "the page names the record");
    // The database as an older version left it: migration 5 not yet applied.
    coordinator.process.signal("TERM");
    coordinator.process.child.wait().unwrap();
    runtime.block_on(async {
        for sql in [
            "DELETE FROM abs_schema_migrations WHERE version = 5",
            "DROP INDEX attempts_worker",
            "DROP INDEX workers_last_seen",
            "DROP INDEX events_created",
            "ALTER TABLE evaluations DROP COLUMN problem",
            "ALTER TABLE jobs DROP COLUMN acknowledged",
            "ALTER TABLE jobs DROP COLUMN lease_key",
            "ALTER TABLE jobs DROP COLUMN lease_renewed_at",
        ] {
            execute(&pool, sql).await;
        }
        pool.close().await;
    });
    coordinator = Coordinator::start(&database, &Settings::default());
    let view = get(&coordinator.url(&format!("/api/v1/experiments/{experiment}"))).json();
    assert_eq!(view["evaluation"]["status"], "failed", "{view:#}");
    let problem = view["evaluation"]["problem"].as_str().unwrap_or("");
    assert!(problem.contains("repair of migration 5"), "{view:#}");
    let curve = &view["iterations"][1]["dqn"];
    assert!(curve["problem"].as_str().is_some_and(|p| p.contains("not finite")), "{curve:#}");
    assert_eq!(curve["returns"], json!([]));
    views_answer(&coordinator, &experiment);
}

/// An attempt belongs to the worker that claimed it: another client with the (shared) worker
/// token, knowing the attempt's id, can neither fail, heartbeat nor complete it, and the views
/// never show attempt ids.
#[test]
fn an_attempt_belongs_to_the_worker_that_claimed_it() {
    let _serial = serial();
    let database = Database::sqlite();
    let settings =
        Settings { env: vec![("ABS_WORKER_TOKEN".into(), "shared".into())], ..Settings::default() };
    let coordinator = Coordinator::start(&database, &settings);
    let climb = upload_bundled(&coordinator, "climb");
    let launched = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": tiny(), "evaluation": {"cases": 1}}),
    );
    let experiment = launched.json()["id"].as_str().unwrap().to_owned();
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    runtime.block_on(async {
        let mut victim = Hand::connect(&coordinator, "victim").await;
        victim.token = Some("shared".into());
        let mut thief = Hand::connect(&coordinator, "thief").await;
        thief.token = Some("shared".into());
        let job = victim.claim(&["train_iteration"]).await;
        let listed = jobs(&coordinator, &experiment);
        assert!(
            !serde_json::to_string(&listed).unwrap().contains(&job.attempt_id),
            "attempt ids are not shown: {listed:#?}"
        );
        // The thief has the attempt's id (from a log, say) but not its key.
        for key in [String::new(), "guess".to_owned()] {
            let request = thief.request(v1::FailRequest {
                job_id: job.job_id.clone(),
                attempt_id: job.attempt_id.clone(),
                lease_key: key.clone(),
                error: "stolen".into(),
                retryable: false,
                released: false,
            });
            let refused = thief.client.fail(request).await.unwrap_err();
            assert_eq!(refused.code(), tonic::Code::PermissionDenied, "{refused:?}");
            let request = thief.request(v1::HeartbeatRequest {
                job_id: job.job_id.clone(),
                attempt_id: job.attempt_id.clone(),
                progress: None,
                lease_key: key.clone(),
            });
            let refused = thief.client.heartbeat(request).await.unwrap_err();
            assert_eq!(refused.code(), tonic::Code::PermissionDenied, "{refused:?}");
            let result = run_payload(job.payload.clone().unwrap());
            let forged = v1::Job { lease_key: key, ..job.clone() };
            let refused = thief.complete(&forged, result).await.unwrap_err();
            assert_eq!(refused.code(), tonic::Code::PermissionDenied, "{refused:?}");
        }
        let stored = job_of(&coordinator, &experiment, &job.job_id);
        assert_eq!(stored["state"], "leased", "nothing the thief sent changed the job: {stored:#}");
        // The victim's own calls work.
        let request = victim.request(v1::HeartbeatRequest {
            job_id: job.job_id.clone(),
            attempt_id: job.attempt_id.clone(),
            progress: None,
            lease_key: job.lease_key.clone(),
        });
        victim.client.heartbeat(request).await.unwrap();
        let result = run_payload(job.payload.clone().unwrap());
        victim.complete(&job, result).await.unwrap();
    });
    let experiment_view =
        get(&coordinator.url(&format!("/api/v1/experiments/{experiment}"))).json();
    assert_eq!(experiment_view["status"], "running", "{experiment_view:#}");
    assert_eq!(experiment_view["iterations"].as_array().unwrap().len(), 1);
}

/// A claim whose reply is lost (the worker's deadline drops the handler, or the reply never
/// arrives) leaves a lease no worker acknowledges: it runs out without counting as a failure,
/// so even with one attempt allowed the experiment succeeds. And the dropped handlers cost
/// nobody else anything: every later call is answered.
#[test]
fn a_lease_whose_reply_was_lost_is_requeued_without_counting_a_failure() {
    let _serial = serial();
    let database = Database::sqlite();
    let settings =
        Settings { extra: vec!["--max-attempts".into(), "1".into()], ..Settings::default() };
    let coordinator = Coordinator::start(&database, &settings);
    let climb = upload_bundled(&coordinator, "climb");
    let launched = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": tiny(), "evaluation": {"cases": 1}}),
    );
    let experiment = launched.json()["id"].as_str().unwrap().to_owned();
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let lost = runtime.block_on(async {
        let mut hand = Hand::connect(&coordinator, "deaf").await;
        // Claims whose handler the deadline drops, before or after the lease commits (or inside
        // a transaction's BEGIN: the coordinator finishes the work, so none is left half done).
        for _ in 0..100 {
            let mut request = hand.request(hand.claim_request(&["train_iteration"]));
            request.set_timeout(Duration::from_micros(200));
            let _ = hand.client.claim(request).await;
        }
        // A reply that arrives but is never acknowledged (as if it had been lost).
        let request = hand.request(hand.claim_request(&["train_iteration"]));
        let answer = hand.client.claim(request).await;
        answer
            .unwrap_or_else(|e| panic!("{e:?}\n{}", coordinator.process.log_text()))
            .into_inner()
            .job
    });
    if let Some(job) = &lost {
        wait_for(Duration::from_secs(30), "the unacknowledged lease to run out", || {
            let stored = job_of(&coordinator, &experiment, &job.job_id);
            (stored["state"] != "leased").then_some(stored)
        });
    }
    let _worker = coordinator.worker("real");
    let finished = wait_finished(&coordinator, &experiment, Duration::from_secs(120));
    assert_eq!(finished["status"], "succeeded", "{finished:#}");
    let mut unacknowledged = 0;
    for job in jobs(&coordinator, &experiment) {
        assert_eq!(job["failures"], 0, "{job:#}");
        for attempt in job["attempts"].as_array().unwrap() {
            let outcome = attempt["outcome"].as_str().unwrap_or("");
            assert!(matches!(outcome, "succeeded" | "unacknowledged"), "{job:#}");
            unacknowledged += usize::from(outcome == "unacknowledged");
        }
    }
    assert!(unacknowledged >= usize::from(lost.is_some()), "the lost lease is named");
    assert_no_stuck_states(&coordinator);
}

/// Lease and sweep settings that an outage could turn against a healthy worker are refused at
/// start, with the rule.
#[test]
fn lease_settings_that_could_expire_a_healthy_lease_are_refused_at_start() {
    let database = Database::sqlite();
    for (lease, sweep) in [("4", "1"), ("10", "5")] {
        let mut process = Process::spawn(
            Command::new(ABS)
                .args(["serve", "--database-url", &database.url(), "--http", "127.0.0.1:0"])
                .args([
                    "--grpc",
                    "127.0.0.1:0",
                    "--lease-seconds",
                    lease,
                    "--sweep-seconds",
                    sweep,
                ]),
        );
        let exit =
            wait_for(Duration::from_secs(20), "the coordinator to refuse its settings", || {
                process.child.try_wait().unwrap()
            });
        assert!(!exit.success(), "{lease} s / {sweep} s started");
        std::thread::sleep(Duration::from_millis(200));
        let stderr = process.log_text();
        assert!(stderr.contains("outage gap") && stderr.contains("--lease-seconds"), "{stderr}");
        process.kill9();
    }
}

/// An inline learner-state size past its bound is refused at start, naming the flag and the
/// bound.
#[test]
fn an_inline_state_size_past_its_bound_is_refused_at_start() {
    let database = Database::sqlite();
    let output = Command::new(ABS)
        .args(["serve", "--database-url", &database.url(), "--http", "127.0.0.1:0"])
        .args(["--grpc", "127.0.0.1:0", "--inline-state-bytes", "268435457"])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("--inline-state-bytes must be 0 to 268435456, got 268435457"),
        "{stderr}"
    );
}

/// A figure of a process's memory from /proc, in MiB: `VmHWM` (its peak so far) or `VmRSS`.
fn memory_mib(pid: u32, field: &str) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = status.lines().find(|line| line.starts_with(field)).unwrap();
    let kib: f64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
    kib / 1024.0
}

/// Run `bomb` against the coordinator and return how much its peak memory grew (MiB).
fn peak_growth(coordinator: &Coordinator, bomb: impl FnOnce()) -> f64 {
    let pid = coordinator.process.pid();
    let before = memory_mib(pid, "VmHWM");
    bomb();
    let after = memory_mib(pid, "VmHWM");
    eprintln!("peak RSS {before:.1} MiB before, {after:.1} MiB after");
    after - before
}

/// Start `pid`'s peak resident set (`VmHWM`) again from its current size.
fn reset_peak(pid: u32) {
    std::fs::write(format!("/proc/{pid}/clear_refs"), "5").unwrap();
}

/// An NPZ of `steps` climb steps of 1-byte zeros: a few kilobytes compressed.
fn npz_bomb(steps: usize) -> Vec<u8> {
    use std::io::Write;
    let array = |descr: &str, shape: &[usize], size: usize| {
        abs_core::demonstration::npy::write(
            descr,
            shape,
            &vec![0u8; shape.iter().product::<usize>() * size],
        )
    };
    let mut writer = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let deflate = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated);
    for (name, bytes) in [
        ("obs", array("|i1", &[steps, 2], 1)),
        ("acts", array("|i1", &[steps], 1)),
        ("indices", array("<i8", &[1], 8)),
    ] {
        writer.start_file(format!("{name}.npy"), deflate).unwrap();
        writer.write_all(&bytes).unwrap();
    }
    writer.finish().unwrap().into_inner()
}

/// Requests of a few bytes that named gigabytes of work (repeated sets, an NPZ of millions of
/// 1-byte steps, a hundred fusions, repeated seeds) are refused with a 422 naming what is
/// wrong, store nothing, and leave the coordinator's peak memory within a few tens of MiB.
#[test]
fn small_requests_that_would_cost_gigabytes_are_refused_with_memory_bounded() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    let fixed = upload_bundled(&coordinator, "fixed-altitude");
    let descend = upload_bundled(&coordinator, "descend");
    let combined = upload_bundled(&coordinator, "combined");
    let launches = coordinator.url("/api/v1/experiments");
    let growth = peak_growth(&coordinator, || {
        let thrice = post_json(
            &launches,
            &json!({"method": "irl", "task": "climb", "demonstrations": [climb, climb, climb], "config": tiny()}),
        );
        assert!(thrice.problem(422).contains("demonstrations[1]: set"), "repeated ids");
        let many = post_json(
            &launches,
            &json!({"method": "irl", "task": "climb", "demonstrations": vec![climb.clone(); 200], "config": tiny()}),
        );
        assert!(many.problem(422).contains("demonstrations"), "200 ids");
        let bomb = npz_bomb(5_000_000);
        assert!(bomb.len() < 100_000, "{} bytes", bomb.len());
        let upload = post(
            &coordinator.url("/api/v1/demonstrations?task=climb&name=bomb"),
            "application/octet-stream",
            &bomb,
        );
        assert!(upload.problem(422).contains("bytes of memory to read"), "the NPZ bomb");
        let comparisons = coordinator.url("/api/v1/comparisons");
        let sets = json!({"fixed-altitude": [fixed], "climb": [climb], "descend": [descend], "combined": [combined]});
        let fusions = post_json(
            &comparisons,
            &json!({"demonstrations": sets, "fusions": vec!["mean"; 100], "seeds": [1, 2], "config": tiny()}),
        );
        assert!(fusions.problem(422).contains("fusions[1]"), "a hundred fusions");
        let seeds = post_json(
            &comparisons,
            &json!({"demonstrations": sets, "seeds": [3, 3], "config": tiny()}),
        );
        assert!(seeds.problem(422).contains("seeds[1]"), "repeated seeds");
    });
    assert!(growth < 48.0, "the coordinator's peak memory grew by {growth:.0} MiB");
    assert!(all_experiments(&coordinator).is_empty(), "nothing was launched");
    let sets = get(&coordinator.url("/api/v1/demonstrations")).json();
    assert_eq!(sets["items"].as_array().unwrap().len(), 4, "nothing was stored");
}

/// Send a body of `size` bytes slowly (a MiB every 50 ms) and return the answer's status.
fn slow_upload(http: &str, size: usize) -> u16 {
    use std::io::{Read, Write};
    let mut stream = std::net::TcpStream::connect(http).unwrap();
    write!(
        stream,
        "POST /api/v1/demonstrations HTTP/1.1\r\nHost: {http}\r\nContent-Type: text/csv\r\n\
         Content-Length: {size}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let chunk = vec![b'0'; 1 << 20];
    let mut sent = 0;
    while sent < size {
        let part = (size - sent).min(chunk.len());
        stream.write_all(&chunk[..part]).unwrap();
        sent += part;
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut answer = String::new();
    let _ = stream.read_to_string(&mut answer);
    answer.split_whitespace().nth(1).and_then(|s| s.parse().ok()).unwrap_or(0)
}

/// Upload bodies wait for room among the bodies held at once before they are buffered: a dozen
/// large uploads sent slowly at once keep the coordinator's peak memory near twice the body
/// limit, not a dozen bodies, and every one is answered.
#[test]
fn uploads_wait_for_room_before_their_bodies_are_buffered() {
    let _serial = serial();
    let database = Database::sqlite();
    let settings = Settings {
        extra: vec![
            "--max-body-bytes".into(),
            (8 << 20).to_string(),
            "--rate-limit".into(),
            "0".into(),
        ],
        ..Settings::default()
    };
    let coordinator = Coordinator::start(&database, &settings);
    let http = coordinator.http.clone();
    // 7 MiB of CSV without ?task=: refused as soon as its turn comes, once buffered.
    let growth = peak_growth(&coordinator, || {
        let statuses: Vec<u16> = std::thread::scope(|scope| {
            let handles: Vec<_> =
                (0..12).map(|_| scope.spawn(|| slow_upload(&http, 7 << 20))).collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        assert!(statuses.iter().all(|s| *s == 422), "{statuses:?}");
    });
    // Twelve bodies held at once would be 84 MiB. Two at once (the budget) are 14 MiB, but the
    // allocator's per-thread arenas may each keep a freed pair's pages as resident memory, so
    // the peak grew by 18–34 MiB over runs of this test on a loaded 2-core machine (41 once).
    assert!(growth < 60.0, "peak memory grew by {growth:.0} MiB for 12 bodies of 7 MiB");
}

/// A gRPC call without the worker token is refused before its message is read: a 150 MiB
/// Complete, four at once, barely moves the coordinator's memory.
#[test]
fn an_unauthenticated_grpc_message_is_refused_before_it_is_read() {
    let _serial = serial();
    let database = Database::sqlite();
    let settings =
        Settings { env: vec![("ABS_WORKER_TOKEN".into(), "secret".into())], ..Settings::default() };
    let coordinator = Coordinator::start(&database, &settings);
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().unwrap();
    let growth = peak_growth(&coordinator, || {
        runtime.block_on(async {
            let hand = Hand::connect(&coordinator, "anonymous").await;
            let huge = v1::CompleteRequest {
                job_id: "1".into(),
                attempt_id: "a".into(),
                lease_key: String::new(),
                result: Some(v1::complete_request::Result::CloneBehaviour(
                    v1::CloneBehaviourResult {
                        policy: vec![7u8; 150 << 20],
                        accuracy: 0.5,
                        seconds: 1.0,
                    },
                )),
            };
            let calls: Vec<_> = (0..4)
                .map(|_| {
                    let mut client = hand.client.clone();
                    let huge = huge.clone();
                    tokio::spawn(async move { client.complete(huge).await })
                })
                .collect();
            for call in calls {
                let refused = call.await.unwrap().unwrap_err();
                assert_eq!(refused.code(), tonic::Code::Unauthenticated, "{refused:?}");
            }
        });
    });
    assert!(growth < 40.0, "peak memory grew by {growth:.0} MiB for four 150 MiB messages");
}

/// A generated set is charged one request of the rate limit per 50 episodes, and one that
/// would not fit the memory a request may use is refused before any episode is flown; neither
/// stores anything.
#[test]
fn a_generated_set_is_charged_by_its_size_and_bounded_by_request_memory() {
    let _serial = serial();
    let database = Database::sqlite();
    let settings = Settings {
        extra: vec![
            "--rate-limit".into(),
            "5".into(),
            "--max-request-memory".into(),
            "4000000".into(),
        ],
        ..Settings::default()
    };
    let coordinator = Coordinator::start(&database, &settings);
    let generate = coordinator.url("/api/v1/demonstrations/generate");
    let big = post_json(&generate, &json!({"task": "fixed-altitude", "episodes": 500}));
    let detail = big.problem(422);
    assert!(
        detail.contains("500 episodes of fixed-altitude")
            && detail.contains("--max-request-memory"),
        "{detail}"
    );
    // 5 a minute: the refused one took 1; 120 episodes are charged 3, leaving 1; 60 need 2.
    let made = post_json(&generate, &json!({"task": "climb", "episodes": 120, "seed": 2}));
    assert_eq!(made.status, 201, "{}", String::from_utf8_lossy(&made.body));
    let refused = post_json(&generate, &json!({"task": "climb", "episodes": 60, "seed": 3}));
    assert!(refused.problem(429).contains("one request per 50 episodes: 2 here"));
    let stored = get(&coordinator.url("/api/v1/demonstrations")).json();
    assert_eq!(stored["items"].as_array().unwrap().len(), 1, "{stored}");
}

/// A comparison is counted by the rate limit once per run it starts, and an evaluation of a
/// cancelled experiment is refused.
#[test]
fn comparisons_count_per_run_and_a_cancelled_experiment_takes_no_evaluation() {
    let _serial = serial();
    let database = Database::sqlite();
    let settings =
        Settings { extra: vec!["--rate-limit".into(), "15".into()], ..Settings::default() };
    let coordinator = Coordinator::start(&database, &settings);
    let sets: Vec<String> = ["fixed-altitude", "climb", "descend", "combined"]
        .iter()
        .map(|t| upload_bundled(&coordinator, t))
        .collect();
    let demonstrations = json!({"fixed-altitude": [sets[0]], "climb": [sets[1]], "descend": [sets[2]], "combined": [sets[3]]});
    // Two seeds of composite IRL and ABS with both fusions, and the demonstrator: 7 runs.
    let comparison = json!({"demonstrations": demonstrations, "seeds": [1, 2], "config": tiny()});
    let first = post_json(&coordinator.url("/api/v1/comparisons"), &comparison);
    assert_eq!(first.status, 201, "{}", String::from_utf8_lossy(&first.body));
    let second = post_json(&coordinator.url("/api/v1/comparisons"), &comparison);
    assert!(second.problem(429).contains("starts 7 runs"), "15 a minute: 4 uploads + 7 + 7 > 15");
    assert_eq!(
        get(&coordinator.url("/api/v1/comparisons")).json()["items"].as_array().unwrap().len(),
        1
    );
    let experiment = first.json()["experiments"][0].as_str().unwrap().to_owned();
    let cancelled = post_json(
        &coordinator.url(&format!("/api/v1/experiments/{experiment}/cancel")),
        &json!({}),
    );
    assert_eq!(cancelled.json()["status"], "cancelled");
    let evaluation = post_json(
        &coordinator.url(&format!("/api/v1/experiments/{experiment}/evaluations")),
        &json!({"agent": "demonstrator", "cases": [{"seed": 1, "sequence": [1, 2, 3, 4]}], "wait_seconds": 0}),
    );
    assert!(evaluation.problem(409).contains("cancelled"), "an evaluation after cancel");
}

/// An event stream from an address of our choosing (Linux answers all of 127.0.0.0/8).
fn stream_from(http: &str, source: [u8; 4], token: Option<&str>) -> (u16, std::net::TcpStream) {
    use std::io::Write;
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let mut stream = runtime.block_on(async {
        let socket = tokio::net::TcpSocket::new_v4().unwrap();
        socket.bind(std::net::SocketAddr::from((source, 0))).unwrap();
        let stream = socket.connect(http.parse().unwrap()).await.unwrap();
        let stream = stream.into_std().unwrap();
        stream.set_nonblocking(false).unwrap();
        stream
    });
    let authorization = token.map(|t| format!("Authorization: Bearer {t}\r\n")).unwrap_or_default();
    write!(stream, "GET /api/v1/events HTTP/1.1\r\nHost: {http}\r\n{authorization}Accept: text/event-stream\r\n\r\n").unwrap();
    let mut reader = BufReader::new(stream.try_clone().unwrap());
    let mut status = String::new();
    reader.read_line(&mut status).unwrap();
    (status.split_whitespace().nth(1).unwrap().parse().unwrap(), stream)
}

/// One client address cannot take every event stream, and a client with the API token is not
/// held back by anonymous ones.
#[test]
fn event_streams_are_capped_per_client_and_the_token_has_its_own() {
    let _serial = serial();
    let database = Database::sqlite();
    let settings = Settings {
        extra: vec![
            "--max-event-streams".into(),
            "4".into(),
            "--max-event-streams-per-client".into(),
            "2".into(),
        ],
        env: vec![("ABS_API_TOKEN".into(), "api".into())],
        ..Settings::default()
    };
    let coordinator = Coordinator::start(&database, &settings);
    let http = coordinator.http.clone();
    let mut held = Vec::new();
    for _ in 0..2 {
        let (status, stream) = stream_from(&http, [127, 0, 0, 1], None);
        assert_eq!(status, 200);
        held.push(stream);
    }
    assert_eq!(stream_from(&http, [127, 0, 0, 1], None).0, 503, "one client's share is 2");
    for _ in 0..2 {
        let (status, stream) = stream_from(&http, [127, 0, 0, 2], None);
        assert_eq!(status, 200, "another client is not held back by the first");
        held.push(stream);
    }
    assert_eq!(stream_from(&http, [127, 0, 0, 3], None).0, 503, "every anonymous slot taken");
    let (status, _trusted) = stream_from(&http, [127, 0, 0, 3], Some("api"));
    assert_eq!(status, 200, "the token's own slots");
}

/// Same origin is scheme, host and port; Host and Origin are parsed strictly; every error is a
/// problem document; a download's file name cannot break its header.
#[test]
fn origins_hosts_errors_and_file_names_are_strict() {
    use std::io::{Read, Write};
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let tasks = coordinator.url("/api/v1/demonstrations");
    let set = std::fs::read(format!("{}/../data/climb.json", env!("CARGO_MANIFEST_DIR"))).unwrap();
    // A page served on another local port (a dev server, a notebook) is another origin.
    let other_port =
        post_with(&tasks, "application/json", &set, &[("origin", "http://localhost:3000")]);
    assert!(other_port.problem(403).contains("localhost:3000"));
    let other_scheme = post_with(
        &tasks,
        "application/json",
        &set,
        &[("origin", &format!("https://{}", coordinator.http))],
    );
    other_scheme.problem(403);
    let own = post_with(
        &tasks,
        "application/json",
        &set,
        &[("origin", &format!("http://{}", coordinator.http))],
    );
    assert_eq!(own.status, 201, "{}", String::from_utf8_lossy(&own.body));
    let bad_host = answer_of(
        agent().get(&coordinator.url("/api/v1/tasks")).header("host", "[::1]evil.com").call(),
    );
    bad_host.problem(421);
    // HTTP/1.0 without a Host.
    let mut stream = std::net::TcpStream::connect(&coordinator.http).unwrap();
    stream.write_all(b"GET /api/v1/tasks HTTP/1.0\r\n\r\n").unwrap();
    let mut answer = String::new();
    stream.read_to_string(&mut answer).unwrap();
    assert!(
        answer.starts_with("HTTP/1.0 400") && answer.contains("application/problem+json"),
        "{answer}"
    );
    for (path, status) in [
        ("/nonexistent", 404),
        ("/?before=abc", 400),
        ("/api/v1/nope", 404),
        ("/experiments/1/charts/x.svg", 404),
    ] {
        let answer = get(&coordinator.url(path));
        answer.problem(status);
    }
    // With --allow-origin, that page may.
    drop(coordinator);
    let settings = Settings {
        extra: vec!["--allow-origin".into(), "http://localhost:3000".into()],
        ..Settings::default()
    };
    let second = Database::sqlite();
    let coordinator = Coordinator::start(&second, &settings);
    let allowed = post_with(
        &coordinator.url("/api/v1/demonstrations"),
        "application/json",
        &set,
        &[("origin", "http://localhost:3000")],
    );
    assert_eq!(allowed.status, 201, "{}", String::from_utf8_lossy(&allowed.body));
    // A name with CR, LF and quotes downloads under an encoded file name.
    let climb = allowed.json()["id"].as_str().unwrap().to_owned();
    let launched = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"name": "evil\"\r\nSet-Cookie: x=1; a=\"b", "method": "bc", "task": "climb", "demonstrations": [climb], "config": tiny(), "evaluation": {"cases": 1}}),
    );
    assert_eq!(
        launched.status,
        201,
        "{}\n{}",
        String::from_utf8_lossy(&launched.body),
        coordinator.process.log_text()
    );
    let experiment = launched.json()["id"].as_str().unwrap().to_owned();
    let _worker = coordinator.worker("bc");
    wait_finished(&coordinator, &experiment, Duration::from_secs(120));
    let response = agent()
        .get(&coordinator.url(&format!("/api/v1/experiments/{experiment}/policy")))
        .call()
        .unwrap();
    assert_eq!(response.status(), 200);
    let disposition = response.headers()["content-disposition"].to_str().unwrap().to_owned();
    assert!(disposition.contains("filename*=UTF-8''evil%22%0D%0ASet-Cookie"), "{disposition}");
    assert!(!response.headers().contains_key("set-cookie"));
}

/// Run SQL on the local Postgres server (from the `test` database).
fn psql(sql: &str) {
    let status = Command::new("psql")
        .args(["-h", "127.0.0.1", "-p", "5432", "-d", "test", "-v", "ON_ERROR_STOP=1", "-q"])
        .args(["-c", sql])
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(status.success(), "psql: {sql}");
}

/// The `created` events a stream client heard, by experiment.
fn created(log: &EventLog) -> Vec<String> {
    log.snapshot()
        .iter()
        .filter(|event| event["kind"] == "created")
        .filter_map(|event| event["experiment"].as_str().map(str::to_owned))
        .collect()
}

/// A replica whose LISTEN connection is cut (and cannot come back for a while) while another
/// replica commits still streams every event, once: its catch-up walks the events table in
/// commit order, so the events it published itself in the meantime (with higher ids) do not
/// hide the other replica's.
#[test]
fn a_replica_whose_listener_was_cut_still_streams_every_event_once() {
    let _serial = serial();
    let Some(database) = Database::postgres() else { return };
    let name = database.url().rsplit('/').next().unwrap().to_owned();
    let first = Coordinator::start(&database, &Settings::default());
    let second = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&first, "climb");
    let log = EventLog::connect(&second.http);
    // A launch while the database takes no new connections may be refused (500) when the
    // replica's pool has no idle connection at that moment: that is the service's answer to a
    // database it cannot reach, not what this test is about, so the launch is asked again.
    let launch = |coordinator: &Coordinator, label: &str| {
        let body = json!({"name": label, "method": "irl", "task": "climb", "demonstrations": [climb], "config": tiny()});
        let mut answer = post_json(&coordinator.url("/api/v1/experiments"), &body);
        for _ in 0..10 {
            if answer.status < 500 {
                break;
            }
            std::thread::sleep(Duration::from_millis(200));
            answer = post_json(&coordinator.url("/api/v1/experiments"), &body);
        }
        assert_eq!(
            answer.status,
            201,
            "{}\n{}",
            String::from_utf8_lossy(&answer.body),
            coordinator.process.log_text()
        );
        answer.json()["id"].as_str().unwrap().to_owned()
    };
    // The second replica hears the first (its listener is up).
    let warm = launch(&first, "warm");
    wait_for(Duration::from_secs(20), "the second replica to hear the first", || {
        created(&log).contains(&warm).then_some(())
    });
    // Cut every LISTEN connection, and keep new connections out while both replicas commit.
    psql(&format!("ALTER DATABASE {name} WITH ALLOW_CONNECTIONS false"));
    psql(&format!(
        "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{name}' AND query ILIKE 'LISTEN%'"
    ));
    std::thread::sleep(Duration::from_millis(500));
    let elsewhere = launch(&first, "elsewhere");
    let here = launch(&second, "here");
    psql(&format!("ALTER DATABASE {name} WITH ALLOW_CONNECTIONS true"));
    wait_for(Duration::from_secs(30), "every created event on the second replica's stream", || {
        let heard = created(&log);
        (heard.contains(&elsewhere) && heard.contains(&here)).then_some(())
    });
    // Every catch-up after this reads the same table: nothing arrives twice.
    std::thread::sleep(Duration::from_secs(3));
    let heard = created(&log);
    for experiment in [&warm, &elsewhere, &here] {
        assert_eq!(heard.iter().filter(|e| e == &experiment).count(), 1, "{experiment}: {heard:?}");
    }
}

/// A replica that restarts while the database is briefly in the way (here a row lock another
/// session holds past its lock timeout) leaves the experiment it could not move on as it is
/// and tries again; it never fails an experiment others run fine.
#[test]
fn recovery_meeting_a_passing_database_error_fails_nothing_and_tries_again() {
    let _serial = serial();
    let Some(database) = Database::postgres() else { return };
    let name = database.url().rsplit('/').next().unwrap().to_owned();
    let mut coordinator = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    let launched = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": tiny(), "evaluation": {"cases": 1}}),
    );
    let experiment = launched.json()["id"].as_str().unwrap().to_owned();
    coordinator.process.signal("TERM");
    coordinator.process.child.wait().unwrap();
    // Another session holds the experiment's row for a few seconds.
    let mut holder = Command::new("psql")
        .args(["-h", "127.0.0.1", "-p", "5432", "-d", &name, "-q"])
        .args(["-c", &format!("BEGIN; SELECT id FROM experiments WHERE id = {experiment} FOR UPDATE; SELECT pg_sleep(6); COMMIT;")])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(800));
    // The restarted replica waits at most a second for a lock (the same database, named with
    // that option; forgotten rather than dropped, which would drop the database).
    let impatient =
        Database::Postgres(format!("{}?options=-c%20lock_timeout%3D1000", database.url()));
    coordinator = Coordinator::start(&impatient, &Settings::default());
    std::mem::forget(impatient);
    holder.wait().unwrap();
    let worker = coordinator.worker("after-the-blip");
    let finished = wait_finished(&coordinator, &experiment, Duration::from_secs(120));
    assert_eq!(finished["status"], "succeeded", "{finished:#}\n{}", coordinator.process.log_text());
    assert!(coordinator.process.log_text().contains("passing database error"), "the blip was met");
    drop(worker);
}

/// A worker heartbeats until its result is accepted: a coordinator slow to take a finished
/// job's result (here it waits on a table lock another session holds for several leases) does
/// not cost the job its lease, and the result is taken.
#[test]
fn a_finished_job_keeps_its_lease_while_its_result_is_reported() {
    let _serial = serial();
    let Some(database) = Database::postgres() else { return };
    let name = database.url().rsplit('/').next().unwrap().to_owned();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    let launched = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "seed": 2,
                "config": {"irl_iterations": 1, "dqn_episodes": 120, "monte_carlo_episodes": 2, "hidden": [64, 64]},
                "evaluation": {"cases": 1}}),
    );
    let experiment = launched.json()["id"].as_str().unwrap().to_owned();
    let worker = coordinator.worker("patient");
    let job = wait_for(Duration::from_secs(60), "the training job of iteration 1", || {
        jobs(&coordinator, &experiment)
            .into_iter()
            .find(|job| job["state"] == "leased" && job["iteration"].as_u64() == Some(1))
    });
    // The learner states' table is locked against writes for four leases while the job runs:
    // its completion, which stores the job's learner state first, waits for it (as one whose
    // upload is slow would), and the sweep goes on judging the lease.
    let mut holder = Command::new("psql")
        .args(["-h", "127.0.0.1", "-p", "5432", "-d", &name, "-q"])
        .args([
            "-c",
            "BEGIN; LOCK TABLE learner_states IN EXCLUSIVE MODE; SELECT pg_sleep(12); COMMIT;",
        ])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    holder.wait().unwrap();
    let finished = wait_finished(&coordinator, &experiment, Duration::from_secs(120));
    assert_eq!(finished["status"], "succeeded", "{finished:#}");
    let stored = job_of(&coordinator, &experiment, job["id"].as_str().unwrap());
    let outcomes: Vec<&str> = stored["attempts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["outcome"].as_str().unwrap_or(""))
        .collect();
    assert_eq!(outcomes, ["succeeded"], "one attempt, kept through the wait: {stored:#}");
    drop(worker);
}

/// The JSON lines a command printed, each parsed.
fn json_lines(output: &std::process::Output) -> Vec<Value> {
    assert!(
        output.status.success(),
        "the command failed: {}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8_lossy(&output.stdout)
        .lines()
        .map(|line| serde_json::from_str(line).unwrap_or_else(|e| panic!("{line}: {e}")))
        .collect()
}

/// Every `abs bench` subcommand runs in a seconds-long mode with tiny sizes and measures
/// something, so none can stop working unnoticed (the control-plane benchmark on Postgres too
/// where there is one).
#[test]
fn every_benchmark_runs_in_a_seconds_long_mode() {
    let _serial = serial();
    let postgres = Database::postgres();
    let server = postgres.as_ref().map(|_| "postgres://root@127.0.0.1:5432/test".to_owned());
    let mut control_plane =
        vec!["bench", "control-plane", "--seconds", "1", "--workers", "2", "--states", "small"];
    if let Some(server) = &server {
        control_plane.extend(["--postgres", server.as_str()]);
    }
    let runs: Vec<(Vec<&str>, usize)> = vec![
        (vec!["bench", "sim", "--steps", "200", "--repeats", "1"], 4),
        (vec!["bench", "learner", "--updates", "40", "--repeats", "1"], 4),
        (
            vec![
                "bench",
                "service",
                "--experiments",
                "1",
                "--workers",
                "2",
                "--iterations",
                "1",
                "--episodes",
                "2",
            ],
            3,
        ),
        (vec!["bench", "dashboard", "--experiments", "3", "--repeats", "1"], 2),
        (
            vec![
                "bench",
                "sweep",
                "--grid",
                "2",
                "--seeds",
                "2",
                "--iterations",
                "3",
                "--repeats",
                "1",
            ],
            3,
        ),
        (control_plane, if server.is_some() { 4 } else { 2 }),
        // Whole states kept in the database, as builds before deltas ran.
        (
            vec![
                "bench",
                "control-plane",
                "--seconds",
                "1",
                "--workers",
                "2",
                "--states",
                "small",
                "--states-in",
                "database",
                "--whole-states",
            ],
            2,
        ),
    ];
    for (arguments, expected) in runs {
        let started = Instant::now();
        let output =
            Command::new(ABS).args(&arguments).env_remove("ABS_BENCH_POSTGRES").output().unwrap();
        let lines = json_lines(&output);
        assert_eq!(lines.len(), expected, "{arguments:?}: {lines:#?}");
        for line in &lines {
            let measured =
                ["per_second", "ratio", "median_ms", "mean_ms", "bytes", "ensemble_of_3_us"]
                    .iter()
                    .any(|field| line[field].as_f64().is_some_and(|v| v > 0.0));
            assert!(measured, "{arguments:?} measured nothing: {line}");
        }
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "{arguments:?} took {:?}",
            started.elapsed()
        );
    }
}

/// The `abs` processes a process started, by pid (from /proc).
fn children_of(parent: u32) -> Vec<u32> {
    std::fs::read_dir("/proc")
        .unwrap()
        .filter_map(Result::ok)
        .filter_map(|entry| entry.file_name().into_string().ok()?.parse::<u32>().ok())
        .filter(|pid| {
            let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
            let fields: Vec<&str> =
                stat.rsplit_once(')').map_or("", |(_, rest)| rest).split_whitespace().collect();
            fields.get(1).and_then(|p| p.parse::<u32>().ok()) == Some(parent)
        })
        .collect()
}

fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|stat| {
        !stat.rsplit_once(')').is_some_and(|(_, rest)| rest.trim_start().starts_with('Z'))
    })
}

/// A benchmark that fails, or is stopped with SIGTERM, leaves none of the coordinators it
/// started running.
#[test]
fn a_failed_or_stopped_benchmark_leaves_no_process_behind() {
    let _serial = serial();
    // Stopped: SIGTERM while its coordinators serve.
    let mut bench = Process::spawn(Command::new(ABS).args([
        "bench",
        "control-plane",
        "--seconds",
        "60",
        "--workers",
        "1",
        "--states",
        "small",
    ]));
    let children = wait_for(Duration::from_secs(60), "the benchmark's coordinator", || {
        let children = children_of(bench.pid());
        (!children.is_empty()).then_some(children)
    });
    std::thread::sleep(Duration::from_secs(1));
    bench.signal("TERM");
    let exit = wait_for(Duration::from_secs(20), "the benchmark to stop", || {
        bench.child.try_wait().unwrap()
    });
    assert!(!exit.success(), "a stopped benchmark says so");
    for child in &children {
        assert!(!alive(*child), "coordinator {child} outlived its benchmark");
    }
    // Failed: with no worker nothing completes, and the benchmark fails saying so.
    let mut bench = Process::spawn(Command::new(ABS).args([
        "bench",
        "control-plane",
        "--seconds",
        "1",
        "--workers",
        "0",
        "--states",
        "small",
    ]));
    let mut seen = Vec::new();
    let exit = wait_for(Duration::from_secs(60), "the benchmark to fail", || {
        for child in children_of(bench.pid()) {
            if !seen.contains(&child) {
                seen.push(child);
            }
        }
        bench.child.try_wait().unwrap()
    });
    assert!(!exit.success());
    assert!(bench.log_text().contains("no job was completed"), "{}", bench.log_text());
    assert!(!seen.is_empty(), "the benchmark started a coordinator");
    std::thread::sleep(Duration::from_millis(300));
    for child in &seen {
        assert!(!alive(*child), "coordinator {child} outlived its failed benchmark");
    }
    bench.kill9();
}

/// A coordinator on `database` with no rate limit, so a test may launch as often as it needs.
fn unlimited(database: &Database) -> Coordinator {
    let settings =
        Settings { extra: vec!["--rate-limit".into(), "0".into()], ..Settings::default() };
    Coordinator::start(database, &settings)
}

/// The sweeps' bombs, each under 1 MiB: a set named 150,000 times in a 256-point sweep, a
/// 900 KB base name, repeated seeds on an experiment base, two axes on one field (and one
/// inside another), an axis value far out of bounds. Each is refused with a 422 naming what is
/// wrong, before any point is planned (the coordinator's peak memory barely moves), and
/// nothing is stored.
#[test]
fn sweep_bombs_are_refused_by_name_before_any_point_is_planned() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = unlimited(&database);
    let climb = upload_bundled(&coordinator, "climb");
    let sweeps = coordinator.url("/api/v1/sweeps");
    let experiment = |extra: Value| {
        let mut base =
            json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": tiny()});
        for (key, value) in extra.as_object().unwrap() {
            base[key] = value.clone();
        }
        base
    };
    reset_peak(coordinator.process.pid());
    let growth = peak_growth(&coordinator, || {
        // 150,000 names of one set in the base of a 256-point sweep: 0.8 MB of body.
        let repeated = json!({"experiment": experiment(json!({"demonstrations": vec![climb.clone(); 150_000]})),
                              "grid": {"dqn_episodes": (1..=64).collect::<Vec<_>>(), "hidden": [[8], [16], [32], [64]]},
                              "seeds": [1]});
        let body = serde_json::to_vec(&repeated).unwrap();
        assert!(body.len() < 1 << 20, "{} bytes", body.len());
        let answer = post(&sweeps, "application/json", &body);
        let detail = answer.problem(422);
        assert!(detail.contains("experiment: demonstrations: at most 32 sets"), "{detail}");
        // The same on a comparison base, per task.
        let comparison = json!({"comparison": {"demonstrations": {"climb": vec![climb.clone(); 100_000]}},
                                "grid": {"dqn_episodes": [1, 2]}, "seeds": [1]});
        let detail = post_json(&sweeps, &comparison).problem(422);
        assert!(detail.contains("demonstrations.climb: at most 32 sets"), "{detail}");
        // A 900 KB name inside the base.
        let named =
            json!({"experiment": experiment(json!({"name": "n".repeat(900_000)})), "seeds": [1]});
        let detail = post_json(&sweeps, &named).problem(422);
        assert!(detail.contains("experiment.name: at most 200 characters"), "{detail}");
        let named = json!({"comparison": {"name": "n".repeat(900_000), "demonstrations": {}}, "seeds": [1]});
        assert!(post_json(&sweeps, &named).problem(422).contains("comparison.name"));
        // Seeds given twice on either base.
        let twice = json!({"experiment": experiment(json!({})), "seeds": [1, 1]});
        assert!(post_json(&sweeps, &twice).problem(422).contains("seeds[1]"), "repeated seeds");
        // Two axes on one field, one inside another.
        let aliased = json!({"experiment": experiment(json!({})), "seeds": [1],
                             "grid": {"dqn_episodes": [1, 2], "config.dqn_episodes": [3, 4]}});
        let detail = post_json(&sweeps, &aliased).problem(422);
        assert!(
            detail.contains("grid.config.dqn_episodes") && detail.contains("grid.dqn_episodes"),
            "{detail}"
        );
        let nested = json!({"experiment": experiment(json!({})), "seeds": [1],
                            "grid": {"config": [{"dqn_episodes": 1}], "config.dqn_episodes": [3, 4]}});
        let detail = post_json(&sweeps, &nested).problem(422);
        assert!(detail.contains("config holds config.dqn_episodes"), "{detail}");
        // An axis value out of bounds is named with its axis, before any point is built.
        let hidden = json!({"experiment": experiment(json!({})), "seeds": [1],
                            "grid": {"hidden": [[16], vec![8; 10_000]], "dqn_episodes": (1..=64).collect::<Vec<_>>()}});
        let detail = post_json(&sweeps, &hidden).problem(422);
        assert!(detail.contains("grid.hidden[1]") && detail.contains("config.hidden"), "{detail}");
    });
    assert!(growth < 64.0, "the coordinator's peak memory grew by {growth:.0} MiB");
    let stored = get(&coordinator.url("/api/v1/sweeps")).json();
    assert_eq!(stored["items"], json!([]), "nothing was stored");
    assert!(all_experiments(&coordinator).is_empty(), "nothing was launched");
    // What is stored of a sweep that launches: the request as checked, normalised.
    let launched = post_json(
        &sweeps,
        &json!({"name": "small", "experiment": experiment(json!({})), "grid": {"dqn_episodes": [2, 3]}, "seeds": [4, 5]}),
    );
    assert_eq!(launched.status, 201, "{}", String::from_utf8_lossy(&launched.body));
    let id = launched.json()["id"].as_str().unwrap().to_owned();
    let view = get(&coordinator.url(&format!("/api/v1/sweeps/{id}"))).json();
    assert_eq!(view["request"]["grid"], json!({"dqn_episodes": [2, 3]}), "{view:#}");
    assert_eq!(view["request"]["seeds"], json!([4, 5]), "{view:#}");
    assert_eq!(view["request"]["experiment"]["task"], "climb", "{view:#}");
}

/// A test case is checked at the door, whatever state its experiment is in: a pattern that is
/// none, a sequence of the wrong length, one whose spread leaves the bounds, a sequence for a
/// task that takes none — each a 422 naming `cases[i].sequence[j]` (or `.sequence`).
#[test]
fn evaluation_cases_are_checked_at_the_door() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let combined = upload_bundled(&coordinator, "combined");
    let climb = upload_bundled(&coordinator, "climb");
    let launch = |task: &str, set: &str| {
        let answer = post_json(
            &coordinator.url("/api/v1/experiments"),
            &json!({"method": "irl", "task": task, "demonstrations": [set], "config": tiny()}),
        );
        assert_eq!(answer.status, 201, "{}", String::from_utf8_lossy(&answer.body));
        answer.json()["id"].as_str().unwrap().to_owned()
    };
    // No worker: the experiments have no policy, which must not hide what is wrong with a case.
    let composite = launch("combined", &combined);
    let primitive = launch("climb", &climb);
    let evaluate = |experiment: &str, sequence: Value| {
        post_json(
            &coordinator.url(&format!("/api/v1/experiments/{experiment}/evaluations")),
            &json!({"agent": "demonstrator", "cases": [{"seed": 1}, {"seed": 2, "sequence": sequence}], "wait_seconds": 0}),
        )
    };
    let detail = evaluate(&composite, json!([9, 9, 9, 9])).problem(422);
    assert!(detail.contains("cases[1].sequence[0]: pattern 9 is not one of 1"), "{detail}");
    let detail = evaluate(&composite, json!([1, 2, 300, 4])).problem(422);
    assert!(detail.contains("cases[1].sequence[2]: pattern 300"), "{detail}");
    let detail = evaluate(&composite, json!([1, 2, 3])).problem(422);
    assert!(detail.contains("cases[1].sequence: give 4 pattern numbers, got 3"), "{detail}");
    let detail = evaluate(&composite, json!([1, 3, 1, 3])).problem(422);
    assert!(
        detail.contains("cases[1].sequence: sequence") && detail.contains("half-spacing"),
        "{detail}"
    );
    let detail = evaluate(&primitive, json!([1, 2, 3, 4])).problem(422);
    assert!(
        detail.contains("cases[1].sequence: a pattern sequence applies to the combined task only"),
        "{detail}"
    );
    // A good case of the demonstrator is queued.
    let queued = evaluate(&composite, json!([1, 2, 3, 4]));
    assert!(
        queued.status == 202 || queued.status == 200,
        "{}",
        String::from_utf8_lossy(&queued.body)
    );
}

/// A demonstration set of many one-step episodes (within the memory a set may take) is
/// exported as a Minari dataset (an archive many times the set's size, a pair of files an
/// episode) with the coordinator's memory bounded: the archive is written as it is read.
#[test]
fn an_export_of_many_short_episodes_is_streamed_with_memory_bounded() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = unlimited(&database);
    let episodes = 100_000usize;
    let npz = one_step_npz(episodes);
    let upload = post(
        &coordinator.url("/api/v1/demonstrations?task=climb&name=short"),
        "application/octet-stream",
        &npz,
    );
    assert_eq!(upload.status, 201, "{}", String::from_utf8_lossy(&upload.body));
    let id = upload.json()["id"].as_str().unwrap().to_owned();
    let url = coordinator.url(&format!("/api/v1/demonstrations/{id}/episodes?format=minari"));
    let mut entries = 0usize;
    let mut bytes = 0u64;
    // The upload's own peak is forgotten first, so the export's growth cannot hide under it.
    reset_peak(coordinator.process.pid());
    let growth = peak_growth(&coordinator, || {
        let response = agent().get(&url).call().unwrap();
        assert_eq!(response.headers()["content-type"], "application/x-tar");
        let reader = response.into_body().into_with_config().limit(u64::MAX).reader();
        let counting = CountingReader { inner: reader, count: &mut bytes };
        let mut archive = tar::Archive::new(counting);
        for entry in archive.entries().unwrap() {
            let entry = entry.unwrap();
            entries += 1;
            if entries == 1 {
                assert!(entry.path().unwrap().to_string_lossy().contains("/data/0/"), "first");
            }
        }
    });
    assert_eq!(entries, 2 * episodes + 2, "a part and a metadata file an episode, two more");
    assert!(bytes > 300 << 20, "the archive is {bytes} bytes");
    // Before, the archive was built whole (and copied) in memory: growth of twice its size.
    assert!(growth < 128.0, "peak memory grew by {growth:.0} MiB for a {bytes}-byte archive");
    // imitation's dataset of the same set, and the JSON document, are served too.
    for format in ["imitation", "json", "csv"] {
        let answer =
            get(&coordinator.url(&format!("/api/v1/demonstrations/{id}/episodes?format={format}")));
        assert_eq!(answer.status, 200, "{format}");
        assert!(answer.body.len() > 1 << 20, "{format}: {} bytes", answer.body.len());
    }
}

/// Counts the bytes read through it.
struct CountingReader<'a, R> {
    inner: R,
    count: &'a mut u64,
}

impl<R: std::io::Read> std::io::Read for CountingReader<'_, R> {
    fn read(&mut self, buffer: &mut [u8]) -> std::io::Result<usize> {
        let read = self.inner.read(buffer)?;
        *self.count += read as u64;
        Ok(read)
    }
}

/// An NPZ of `episodes` one-step climb episodes, each with its final observation.
fn one_step_npz(episodes: usize) -> Vec<u8> {
    use std::io::Write;
    let width = abs_core::Task::Climb.state_width();
    let row: Vec<f64> = (0..width).map(|j| 100.0 + j as f64).collect();
    let obs: Vec<u8> =
        (0..2 * episodes).flat_map(|_| row.iter().flat_map(|v| v.to_le_bytes())).collect();
    let acts: Vec<u8> = (0..episodes).flat_map(|_| 0i64.to_le_bytes()).collect();
    let indices: Vec<u8> = (1..episodes as i64).flat_map(|i| i.to_le_bytes()).collect();
    let mut writer = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let deflate = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated);
    for (name, descr, shape, data) in [
        ("obs", "<f8", vec![2 * episodes, width], obs),
        ("acts", "<i8", vec![episodes], acts),
        ("indices", "<i8", vec![episodes - 1], indices),
    ] {
        writer.start_file(format!("{name}.npy"), deflate).unwrap();
        writer.write_all(&abs_core::demonstration::npy::write(descr, &shape, &data)).unwrap();
    }
    writer.finish().unwrap().into_inner()
}

/// A broken worker beside an honest one: it claims everything and answers each job at once with
/// a result the coordinator refuses. Its refusals count against it as well as the job: the job
/// goes to the other worker first, the broken one is quarantined (shown on the workers view and
/// in `/metrics`), and no experiment fails for what one worker did.
#[test]
fn a_broken_worker_beside_an_honest_one_fails_no_experiment() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = unlimited(&database);
    let climb = upload_bundled(&coordinator, "climb");
    let _honest = coordinator.worker("honest");
    let experiments: Vec<String> = (1..=4)
        .map(|seed| {
            let launched = post_json(
                &coordinator.url("/api/v1/experiments"),
                &json!({"method": "bc", "task": "climb", "demonstrations": [climb], "seed": seed,
                        "config": tiny(), "evaluation": {"cases": 1}}),
            );
            assert_eq!(launched.status, 201, "{}", String::from_utf8_lossy(&launched.body));
            launched.json()["id"].as_str().unwrap().to_owned()
        })
        .collect();
    let done = std::sync::atomic::AtomicBool::new(false);
    let refused = std::sync::atomic::AtomicUsize::new(0);
    let grpc = coordinator.grpc.clone();
    std::thread::scope(|scope| {
        scope.spawn(|| {
            let runtime =
                tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
            runtime.block_on(async {
                let mut hole = Hand::connect_to(&grpc, "black-hole").await;
                let kinds = ["train_iteration", "evaluate", "clone_behaviour"];
                while !done.load(std::sync::atomic::Ordering::Relaxed) {
                    let mut request = hole.request(hole.claim_request(&kinds));
                    request.get_mut().wait_ms = 200;
                    let Some(job) = hole.client.claim(request).await.unwrap().into_inner().job
                    else {
                        continue;
                    };
                    let garbage =
                        v1::complete_request::Result::CloneBehaviour(v1::CloneBehaviourResult {
                            policy: b"garbage".to_vec(),
                            accuracy: 0.5,
                            seconds: 0.0,
                        });
                    if hole.complete(&job, garbage).await.is_err() {
                        refused.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    }
                }
            });
        });
        for id in &experiments {
            let finished = wait_finished(&coordinator, id, Duration::from_secs(120));
            assert_eq!(finished["status"], "succeeded", "{finished:#}");
        }
        // While it is quarantined, the workers view and /metrics say so.
        let workers = get(&coordinator.url("/api/v1/workers")).json();
        let hole =
            workers["items"].as_array().unwrap().iter().find(|w| w["id"] == "black-hole").cloned();
        let metrics = String::from_utf8(get(&coordinator.url("/metrics")).body).unwrap();
        done.store(true, std::sync::atomic::Ordering::Relaxed);
        let hole = hole.expect("the black hole is listed");
        assert!(refused.load(std::sync::atomic::Ordering::Relaxed) >= 3, "it was refused");
        assert!(metrics.contains("abs_worker_quarantines_total "), "{metrics}");
        let quarantines: u64 = metrics
            .lines()
            .find_map(|l| l.strip_prefix("abs_worker_quarantines_total "))
            .unwrap()
            .parse()
            .unwrap();
        assert!(quarantines >= 1, "{metrics}");
        assert!(hole["quarantines"].as_i64().unwrap() >= 1, "{hole:#}");
        let page = String::from_utf8(get(&coordinator.url("/workers")).body).unwrap();
        assert!(page.contains("standing"), "the workers page shows each worker's standing");
    });
    assert_no_stuck_states(&coordinator);
}

/// Everything that starts runs is counted by the rate limit: a sweep by every run it starts,
/// extend and resume as a launch, a sweep's re-run by every experiment it resumes; and an
/// experiment is resumed or extended at most 64 times (its jobs, attempts and events bounded by
/// that many runs of its size).
#[test]
fn sweeps_and_resumes_are_counted_and_an_experiment_reopens_a_bounded_number_of_times() {
    let _serial = serial();
    let database = Database::sqlite();
    let settings =
        Settings { extra: vec!["--rate-limit".into(), "12".into()], ..Settings::default() };
    let coordinator = Coordinator::start(&database, &settings);
    let climb = upload_bundled(&coordinator, "climb");
    // 1 upload; a sweep of 2 points × 2 seeds: 4 runs and a demonstrator per point = 6.
    let sweep = json!({"experiment": {"method": "irl", "task": "climb", "demonstrations": [climb], "config": tiny()},
                       "grid": {"dqn_episodes": [2, 3]}, "seeds": [1, 2]});
    let first = post_json(&coordinator.url("/api/v1/sweeps"), &sweep);
    assert_eq!(first.status, 201, "{}", String::from_utf8_lossy(&first.body));
    let second = post_json(&coordinator.url("/api/v1/sweeps"), &sweep);
    assert!(second.problem(429).contains("starts 6 runs"), "1 + 6 + 6 > 12");
    assert_eq!(
        get(&coordinator.url("/api/v1/sweeps")).json()["items"].as_array().unwrap().len(),
        1
    );
    let id = first.json()["id"].as_str().unwrap().to_owned();
    // Cancelled, its 4 experiments would be resumed by a re-run: 4 more than the 5 left.
    let cancelled = post_json(&coordinator.url(&format!("/api/v1/sweeps/{id}/cancel")), &json!({}));
    assert_eq!(cancelled.status, 200);
    let rerun = post_json(&coordinator.url(&format!("/api/v1/sweeps/{id}/rerun")), &json!({}));
    assert_eq!(rerun.status, 200, "{}", String::from_utf8_lossy(&rerun.body));
    assert_eq!(rerun.json()["resumed"].as_array().unwrap().len(), 4);
    assert_eq!(rerun.json()["not_resumed"], json!([]));
    // 1 + 6 + 1 (refused) + 4: another re-run of the 4 is more than is left.
    let again = post_json(&coordinator.url(&format!("/api/v1/sweeps/{id}/cancel")), &json!({}));
    assert_eq!(again.status, 200);
    let rerun = post_json(&coordinator.url(&format!("/api/v1/sweeps/{id}/rerun")), &json!({}));
    rerun.problem(429);

    // Without a rate limit, an experiment that is cancelled and resumed again and again is
    // refused at the 65th reopening.
    drop(coordinator);
    let database = Database::sqlite();
    let coordinator = unlimited(&database);
    let climb = upload_bundled(&coordinator, "climb");
    // The experiment is a sweep's only run, so the sweep's re-run meets the same bound.
    let launched = post_json(
        &coordinator.url("/api/v1/sweeps"),
        &json!({"experiment": {"method": "irl", "task": "climb", "demonstrations": [climb], "config": tiny()},
                "grid": {"dqn_episodes": [2]}, "seeds": [1]}),
    );
    assert_eq!(launched.status, 201, "{}", String::from_utf8_lossy(&launched.body));
    let sweep = launched.json()["id"].as_str().unwrap().to_owned();
    let view = get(&coordinator.url(&format!("/api/v1/sweeps/{sweep}"))).json();
    let runs: Vec<&Value> = view["experiments"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["role"] != "demonstrator")
        .collect();
    assert_eq!(runs.len(), 1, "{view:#}");
    let experiment = runs[0]["id"].as_str().unwrap().to_owned();
    let cancel = coordinator.url(&format!("/api/v1/experiments/{experiment}/cancel"));
    let resume = coordinator.url(&format!("/api/v1/experiments/{experiment}/resume"));
    for round in 0..64 {
        assert_eq!(post_json(&cancel, &json!({})).status, 200);
        let answer = post_json(&resume, &json!({}));
        assert_eq!(answer.status, 200, "round {round}: {}", String::from_utf8_lossy(&answer.body));
    }
    assert_eq!(post_json(&cancel, &json!({})).status, 200);
    let detail = post_json(&resume, &json!({})).problem(409);
    assert!(detail.contains("resumed or extended 64 times"), "{detail}");
    let rerun = post_json(&coordinator.url(&format!("/api/v1/sweeps/{sweep}/rerun")), &json!({}));
    assert_eq!(rerun.status, 200, "{}", String::from_utf8_lossy(&rerun.body));
    assert_eq!(rerun.json()["resumed"], json!([]), "{:#}", rerun.json());
    let not_resumed = rerun.json()["not_resumed"].clone();
    assert_eq!(not_resumed[0]["id"], experiment.as_str(), "{not_resumed:#}");
    assert!(
        not_resumed[0]["reason"].as_str().unwrap().contains("resumed or extended 64 times"),
        "{not_resumed:#}"
    );
    let view = get(&coordinator.url(&format!("/api/v1/experiments/{experiment}"))).json();
    assert_eq!(view["history"].as_array().unwrap().len(), 64);
    let jobs = jobs(&coordinator, &experiment);
    assert!(jobs.len() <= 2 * 65, "{} jobs", jobs.len());
}
