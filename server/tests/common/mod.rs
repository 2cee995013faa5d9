//! A harness for the service tests: the real `abs` binary as coordinator and worker processes
//! on loopback, a plain HTTP client, and databases made fresh for each test.

#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde_json::Value;

/// The `abs` binary Cargo built for these tests.
pub const ABS: &str = env!("CARGO_BIN_EXE_abs");

/// Serialises the tests that start processes: on a two-core machine, lease timings are only
/// meaningful if tests do not starve each other.
pub static PROCESSES: std::sync::Mutex<()> = std::sync::Mutex::new(());

pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    PROCESSES.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A fresh database URL of each kind.
pub enum Database {
    Sqlite(tempdir::Dir),
    Postgres(String),
}

pub mod tempdir {
    /// A temporary directory removed on drop.
    pub struct Dir(pub std::path::PathBuf);

    impl Dir {
        pub fn new(tag: &str) -> Dir {
            let path = std::env::temp_dir().join(format!(
                "abs-test-{tag}-{}-{}",
                std::process::id(),
                uuid_like()
            ));
            std::fs::create_dir_all(&path).unwrap();
            Dir(path)
        }
    }

    impl Drop for Dir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    pub fn uuid_like() -> String {
        use std::time::{SystemTime, UNIX_EPOCH};
        let nanos = SystemTime::now().duration_since(UNIX_EPOCH).unwrap().subsec_nanos();
        static COUNTER: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        format!("{nanos:x}{}", COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed))
    }
}

impl Database {
    pub fn sqlite() -> Database {
        Database::Sqlite(tempdir::Dir::new("db"))
    }

    /// A new, empty Postgres database on the local server, or `None` where there is no server
    /// (outside CI only: under `CI=true` a missing server is a failure).
    pub fn postgres() -> Option<Database> {
        let name = format!("abs_test_{}_{}", std::process::id(), tempdir::uuid_like());
        let created = Command::new("psql")
            .args(["-h", "127.0.0.1", "-p", "5432", "-d", "test", "-v", "ON_ERROR_STOP=1", "-q"])
            .args(["-c", &format!("CREATE DATABASE {name}")])
            .stdout(Stdio::null())
            .status();
        match created {
            Ok(status) if status.success() => {
                Some(Database::Postgres(format!("postgres://root@127.0.0.1:5432/{name}")))
            }
            other => {
                assert!(
                    std::env::var("CI").as_deref() != Ok("true"),
                    "PostgreSQL on 127.0.0.1:5432 is required in CI: {other:?}"
                );
                eprintln!("skipping: no PostgreSQL on 127.0.0.1:5432 ({other:?})");
                None
            }
        }
    }

    pub fn url(&self) -> String {
        match self {
            Database::Sqlite(dir) => format!("sqlite://{}", dir.0.join("abs.db").display()),
            Database::Postgres(url) => url.clone(),
        }
    }

    /// Where a coordinator on an SQLite file keeps its learner states by default.
    pub fn state_dir(&self) -> Option<std::path::PathBuf> {
        match self {
            Database::Sqlite(dir) => Some(dir.0.join("abs.db-states")),
            Database::Postgres(_) => None,
        }
    }
}

impl Drop for Database {
    fn drop(&mut self) {
        if let Database::Postgres(url) = self {
            let name = url.rsplit('/').next().unwrap().to_owned();
            let _ = Command::new("psql")
                .args(["-h", "127.0.0.1", "-p", "5432", "-d", "test", "-q"])
                .args(["-c", &format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)")])
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .status();
        }
    }
}

/// A child process killed on drop, with its stderr collected.
pub struct Process {
    pub child: Child,
    pub lines: mpsc::Receiver<String>,
    pub log: std::sync::Arc<std::sync::Mutex<Vec<String>>>,
}

impl Process {
    /// Start a command, its stderr collected.
    pub fn spawn(command: &mut Command) -> Process {
        let mut child = command
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .stdin(Stdio::null())
            .spawn()
            .expect("start the abs binary");
        let stderr = child.stderr.take().unwrap();
        let (sender, lines) = mpsc::channel();
        let log = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let kept = log.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                kept.lock().unwrap().push(line.clone());
                let _ = sender.send(line);
            }
        });
        Process { child, lines, log }
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    pub fn signal(&self, signal: &str) {
        let status = Command::new("kill")
            .args([&format!("-{signal}"), &self.pid().to_string()])
            .status()
            .unwrap();
        assert!(status.success(), "kill -{signal} failed");
    }

    /// SIGKILL and reap.
    pub fn kill9(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    pub fn log_text(&self) -> String {
        self.log.lock().unwrap().join("\n")
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        let _ = Command::new("kill")
            .args(["-CONT", &self.pid().to_string()])
            .stderr(Stdio::null())
            .status();
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A coordinator process and the addresses it listens on.
pub struct Coordinator {
    pub process: Process,
    pub http: String,
    pub grpc: String,
}

/// Coordinator settings for tests.
#[derive(Clone)]
pub struct Settings {
    pub lease_seconds: f64,
    pub sweep_seconds: f64,
    pub extra: Vec<String>,
    pub env: Vec<(String, String)>,
    pub http: String,
    pub grpc: String,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            // The shortest lease the coordinator's rule allows with this sweep (`Settings::check`):
            // 3 s > 6 × 0.2 s + 1.5 s.
            lease_seconds: 3.0,
            sweep_seconds: 0.2,
            extra: Vec::new(),
            env: Vec::new(),
            http: "127.0.0.1:0".into(),
            grpc: "127.0.0.1:0".into(),
        }
    }
}

impl Coordinator {
    pub fn start(database: &Database, settings: &Settings) -> Coordinator {
        let mut command = Command::new(ABS);
        command
            .args([
                "serve",
                "--database-url",
                &database.url(),
                "--http",
                &settings.http,
                "--grpc",
                &settings.grpc,
            ])
            .args(["--lease-seconds", &settings.lease_seconds.to_string()])
            .args([
                "--sweep-seconds",
                &settings.sweep_seconds.to_string(),
                "--retry-seconds",
                "0.2",
            ])
            .args(&settings.extra)
            .env_remove("ABS_API_TOKEN")
            .env_remove("ABS_WORKER_TOKEN");
        for (key, value) in &settings.env {
            command.env(key, value);
        }
        let process = Process::spawn(&mut command);
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            let remaining = deadline.saturating_duration_since(Instant::now());
            match process.lines.recv_timeout(remaining) {
                Ok(line) => {
                    if let Some(rest) = line.strip_prefix("abs: listening ") {
                        let mut http = String::new();
                        let mut grpc = String::new();
                        for part in rest.split_whitespace() {
                            if let Some(v) = part.strip_prefix("http=") {
                                http = v.to_owned();
                            }
                            if let Some(v) = part.strip_prefix("grpc=") {
                                grpc = v.to_owned();
                            }
                        }
                        return Coordinator { process, http, grpc };
                    }
                }
                Err(_) => panic!("the coordinator did not start:\n{}", process.log_text()),
            }
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.http)
    }

    pub fn worker(&self, id: &str) -> Process {
        self.worker_with(id, &[])
    }

    pub fn worker_with(&self, id: &str, env: &[(&str, &str)]) -> Process {
        let mut command = Command::new(ABS);
        command
            .args(["worker", "--coordinator", &format!("http://{}", self.grpc), "--id", id])
            .env("ABS_LOG", "info");
        for (key, value) in env {
            command.env(key, value);
        }
        Process::spawn(&mut command)
    }
}

/// The HTTP client.
pub fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(120)))
        .build()
        .into()
}

/// An answer: status, content type, body.
pub struct Answer {
    pub status: u16,
    pub content_type: String,
    pub body: Vec<u8>,
}

impl Answer {
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&self.body)))
    }

    /// Assert a problem document with this status; returns its detail.
    pub fn problem(&self, status: u16) -> String {
        assert_eq!(
            self.status,
            status,
            "expected {status}, got {}: {}",
            self.status,
            String::from_utf8_lossy(&self.body)
        );
        assert_eq!(self.content_type, "application/problem+json");
        let body = self.json();
        assert_eq!(body["status"], status);
        body["detail"].as_str().unwrap().to_owned()
    }
}

pub fn answer_of(response: Result<ureq::http::Response<ureq::Body>, ureq::Error>) -> Answer {
    let mut response = response.expect("HTTP request");
    let status = response.status().as_u16();
    let content_type = response
        .headers()
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_owned();
    let body = response.body_mut().with_config().limit(512 * 1024 * 1024).read_to_vec().unwrap();
    Answer { status, content_type, body }
}

pub fn get(url: &str) -> Answer {
    answer_of(agent().get(url).call())
}

pub fn post(url: &str, content_type: &str, body: &[u8]) -> Answer {
    answer_of(agent().post(url).header("content-type", content_type).send(body))
}

pub fn post_with(url: &str, content_type: &str, body: &[u8], headers: &[(&str, &str)]) -> Answer {
    let mut request = agent().post(url).header("content-type", content_type);
    for (key, value) in headers {
        request = request.header(*key, *value);
    }
    answer_of(request.send(body))
}

pub fn post_json(url: &str, body: &Value) -> Answer {
    post(url, "application/json", body.to_string().as_bytes())
}

pub fn patch_json(url: &str, body: &Value) -> Answer {
    answer_of(
        agent()
            .patch(url)
            .header("content-type", "application/json")
            .send(body.to_string().as_bytes()),
    )
}

pub fn delete(url: &str) -> Answer {
    answer_of(agent().delete(url).call())
}

/// Poll `probe` until it returns `Some`, or panic after `timeout`.
pub fn wait_for<T>(timeout: Duration, what: &str, mut probe: impl FnMut() -> Option<T>) -> T {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(value) = probe() {
            return value;
        }
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Wait for an experiment to end; returns its document.
pub fn wait_finished(coordinator: &Coordinator, id: &str, timeout: Duration) -> Value {
    wait_for(timeout, &format!("experiment {id} to finish"), || {
        let experiment = get(&coordinator.url(&format!("/api/v1/experiments/{id}"))).json();
        let status = experiment["status"].as_str().unwrap_or("").to_owned();
        matches!(status.as_str(), "succeeded" | "failed" | "cancelled").then_some(experiment)
    })
}

/// Upload a bundled set (JSON); returns its id.
pub fn upload_bundled(coordinator: &Coordinator, task: &str) -> String {
    let path = format!("{}/../data/{task}.json", env!("CARGO_MANIFEST_DIR"));
    let bytes = std::fs::read(path).unwrap();
    let answer = post(&coordinator.url("/api/v1/demonstrations"), "application/json", &bytes);
    assert!(
        answer.status == 201 || answer.status == 200,
        "upload: {}",
        String::from_utf8_lossy(&answer.body)
    );
    answer.json()["id"].as_str().unwrap().to_owned()
}

/// The jobs of an experiment.
pub fn jobs(coordinator: &Coordinator, id: &str) -> Vec<Value> {
    get(&coordinator.url(&format!("/api/v1/experiments/{id}/jobs"))).json()["items"]
        .as_array()
        .unwrap()
        .clone()
}

/// Assert iterations are recorded once each, 0, 1, 2, ... in order.
pub fn assert_iterations_once(experiment: &Value) {
    let indices: Vec<u64> = experiment["iterations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| i["index"].as_u64().unwrap())
        .collect();
    let expected: Vec<u64> = (0..indices.len() as u64).collect();
    assert_eq!(indices, expected, "iterations recorded once each, in order");
}

/// CPU time (user + system) a process has used, in seconds, from /proc.
pub fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    // Fields after the parenthesised command name: state is 3rd, utime 14th, stime 15th.
    let rest = stat.rsplit_once(')').map_or("", |(_, rest)| rest);
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |index: usize| fields.get(index).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    // utime and stime are fields 14 and 15; `rest` starts at field 3.
    (ticks(11) + ticks(12)) / 100.0
}

/// Every experiment's id, status and document (all pages).
pub fn all_experiments(coordinator: &Coordinator) -> Vec<Value> {
    let mut out = Vec::new();
    let mut token: Option<String> = None;
    loop {
        let url = match &token {
            Some(token) => {
                coordinator.url(&format!("/api/v1/experiments?page_size=500&page_token={token}"))
            }
            None => coordinator.url("/api/v1/experiments?page_size=500"),
        };
        let page = get(&url).json();
        out.extend(page["items"].as_array().unwrap().iter().cloned());
        match page["next_page_token"].as_str() {
            Some(next) => token = Some(next.to_owned()),
            None => return out,
        }
    }
}

/// The no-stuck-state invariant: every experiment that is not terminal has a queued or leased
/// job (a retry waiting on its due time is a queued job), and every pending evaluation of an
/// experiment has an evaluation job queued or leased.
///
/// The experiment is read before and after its jobs, so that work finishing between the reads
/// is not taken for a stuck state: a job's end and its experiment's next state commit together,
/// and a terminal status stays terminal.
pub fn assert_no_stuck_states(coordinator: &Coordinator) {
    for summary in all_experiments(coordinator) {
        let id = summary["id"].as_str().unwrap().to_owned();
        let url = coordinator.url(&format!("/api/v1/experiments/{id}"));
        let before = get(&url).json();
        let all = jobs(coordinator, &id);
        let after = get(&url).json();
        let status = after["status"].as_str().unwrap_or("");
        let active = |kind: Option<&str>| {
            all.iter()
                .filter(|j| j["state"] == "queued" || j["state"] == "leased")
                .filter(|j| kind.is_none_or(|k| j["kind"] == k))
                .count()
        };
        if !matches!(status, "succeeded" | "failed" | "cancelled") {
            assert!(
                active(None) > 0,
                "experiment {id} is {status} with no job queued or leased: {all:#?}"
            );
        }
        // Evaluations pending both before and after the jobs were read.
        let pending_ids = |experiment: &Value| -> Vec<String> {
            let mut ids: Vec<String> = experiment["evaluations"]
                .as_array()
                .into_iter()
                .flatten()
                .filter(|e| e["status"] == "pending")
                .filter_map(|e| e["id"].as_str().map(str::to_owned))
                .collect();
            if experiment["evaluation"]["status"] == "pending" && experiment["policy"].is_object() {
                ids.push(format!("final-{}", experiment["evaluation"]["id"]));
            }
            ids
        };
        let later = pending_ids(&after);
        let pending = pending_ids(&before).iter().filter(|id| later.contains(id)).count();
        assert!(
            active(Some("evaluate")) >= pending,
            "experiment {id} ({status}) has {pending} pending evaluation(s) and no job for them: {all:#?}"
        );
    }
}

/// A client of the global event stream, collecting every event it hears.
pub struct EventLog {
    pub events: std::sync::Arc<std::sync::Mutex<Vec<Value>>>,
    stream: std::net::TcpStream,
}

impl EventLog {
    /// Connect to `GET /api/v1/events` of the coordinator at `http`, wait for the answer's
    /// status line, and collect in the background.
    pub fn connect(http: &str) -> EventLog {
        use std::io::Write;
        let mut stream = std::net::TcpStream::connect(http).unwrap();
        write!(
            stream,
            "GET /api/v1/events HTTP/1.1\r\nHost: {http}\r\nAccept: text/event-stream\r\n\r\n"
        )
        .unwrap();
        let events = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let mut reader = BufReader::new(stream.try_clone().unwrap());
        // The stream is open (and counted against the cap) once its head has come back.
        let mut status = String::new();
        reader.read_line(&mut status).unwrap();
        assert!(status.starts_with("HTTP/1.1 200"), "the event stream: {status}");
        let kept = events.clone();
        std::thread::spawn(move || {
            for line in reader.lines().map_while(Result::ok) {
                if let Some(data) = line.strip_prefix("data: ")
                    && let Ok(event) = serde_json::from_str::<Value>(data)
                {
                    kept.lock().unwrap().push(event);
                }
            }
        });
        EventLog { events, stream }
    }

    /// The events heard so far.
    pub fn snapshot(&self) -> Vec<Value> {
        self.events.lock().unwrap().clone()
    }
}

impl Drop for EventLog {
    fn drop(&mut self) {
        let _ = self.stream.shutdown(std::net::Shutdown::Both);
    }
}

/// A worker process given several coordinators' gRPC addresses.
pub fn worker_of(grpc: &[&str], id: &str) -> Process {
    let addresses: Vec<String> = grpc.iter().map(|g| format!("http://{g}")).collect();
    let mut command = Command::new(ABS);
    command
        .args(["worker", "--coordinator", &addresses.join(","), "--id", id])
        .env("ABS_LOG", "info");
    Process::spawn(&mut command)
}

/// Run a job's payload here, as a worker would (with the learner state it was sent).
pub fn run_payload(
    payload: abs_proto::v1::job::Payload,
) -> abs_proto::v1::complete_request::Result {
    let warm = match &payload {
        abs_proto::v1::job::Payload::TrainIteration(message) => Some(message.warm_start.clone()),
        _ => None,
    };
    abs_worker::jobs::run(payload, warm.as_deref(), &abs_core::cancel::Cancel::never())
        .unwrap()
        .result
}

/// The gRPC health status of a coordinator's worker service (tonic-health's enum as i32).
pub fn grpc_health(grpc: &str) -> i32 {
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let address = format!("http://{grpc}");
    runtime.block_on(async {
        let channel =
            tonic::transport::Endpoint::from_shared(address).unwrap().connect().await.unwrap();
        let mut client = tonic_health::pb::health_client::HealthClient::new(channel);
        client
            .check(tonic_health::pb::HealthCheckRequest { service: "abs.v1.Worker".into() })
            .await
            .unwrap()
            .into_inner()
            .status
    })
}
