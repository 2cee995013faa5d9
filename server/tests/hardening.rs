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
    token: Option<String>,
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
            token: None,
        }
    }

    /// A message as a request, with the worker token when this hand has one.
    fn request<T>(&self, message: T) -> tonic::Request<T> {
        let mut request = tonic::Request::new(message);
        if let Some(token) = &self.token {
            request.metadata_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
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
    let page = String::from_utf8(get(&coordinator.url(&format!("/experiments/{experiment}"))).body).unwrap();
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
    let settings = Settings {
        env: vec![("ABS_WORKER_TOKEN".into(), "shared".into())],
        ..Settings::default()
    };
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
        assert!(!serde_json::to_string(&listed).unwrap().contains(&job.attempt_id), "attempt ids are not shown: {listed:#?}");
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
    let experiment_view = get(&coordinator.url(&format!("/api/v1/experiments/{experiment}"))).json();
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
    let settings = Settings { extra: vec!["--max-attempts".into(), "1".into()], ..Settings::default() };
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
        answer.unwrap_or_else(|e| panic!("{e:?}\n{}", coordinator.process.log_text())).into_inner().job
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
        let output = Command::new(ABS)
            .args(["serve", "--database-url", &database.url(), "--http", "127.0.0.1:0"])
            .args(["--grpc", "127.0.0.1:0", "--lease-seconds", lease, "--sweep-seconds", sweep])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{lease} s / {sweep} s started");
        assert!(stderr.contains("outage gap") && stderr.contains("--lease-seconds"), "{stderr}");
    }
}
