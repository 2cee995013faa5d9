//! Operations: TLS on both listeners (certificates made here with rcgen), per-client rate
//! limits, the request log and JSON logs, the latency histograms of `/metrics`, and the
//! deployment files (`Dockerfile`, `docker-compose.yml`) checked against the binary's flags.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::sync::Arc;
use std::time::Duration;

use common::*;
use serde_json::{Value, json};

/// A CA, and a certificate for localhost and 127.0.0.1 that it signed, written as PEM files.
struct Certificates {
    dir: tempdir::Dir,
    ca: Vec<u8>,
}

impl Certificates {
    fn new(tag: &str) -> Certificates {
        use rcgen::{BasicConstraints, CertificateParams, IsCa, Issuer, KeyPair};
        let dir = tempdir::Dir::new(tag);
        let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
        ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        let ca_key = KeyPair::generate().unwrap();
        let ca = ca_params.self_signed(&ca_key).unwrap();
        let issuer = Issuer::new(ca_params, ca_key);
        let leaf_params =
            CertificateParams::new(vec!["localhost".to_owned(), "127.0.0.1".to_owned()]).unwrap();
        let leaf_key = KeyPair::generate().unwrap();
        let leaf = leaf_params.signed_by(&leaf_key, &issuer).unwrap();
        std::fs::write(dir.0.join("ca.pem"), ca.pem()).unwrap();
        std::fs::write(dir.0.join("cert.pem"), leaf.pem()).unwrap();
        std::fs::write(dir.0.join("key.pem"), leaf_key.serialize_pem()).unwrap();
        Certificates { ca: ca.pem().into_bytes(), dir }
    }

    fn path(&self, name: &str) -> String {
        self.dir.0.join(name).display().to_string()
    }

    fn flags(&self) -> Vec<String> {
        vec!["--tls-cert".into(), self.path("cert.pem"), "--tls-key".into(), self.path("key.pem")]
    }
}

/// One HTTPS request (HTTP/1.1, `Connection: close`) checked against `ca`: status and body.
fn https(
    ca: &[u8],
    address: &str,
    method: &str,
    path: &str,
    body: Option<(&str, &[u8])>,
) -> (u16, Vec<u8>) {
    use rustls::pki_types::pem::PemObject;
    let mut roots = rustls::RootCertStore::empty();
    for certificate in rustls::pki_types::CertificateDer::pem_slice_iter(ca) {
        roots.add(certificate.unwrap()).unwrap();
    }
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots)
        .with_no_client_auth();
    let name = "localhost".try_into().unwrap();
    let connection = rustls::ClientConnection::new(Arc::new(config), name).unwrap();
    let socket = TcpStream::connect(address).unwrap();
    socket.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    let mut stream = rustls::StreamOwned::new(connection, socket);
    let port = address.rsplit_once(':').unwrap().1;
    let mut request =
        format!("{method} {path} HTTP/1.1\r\nHost: localhost:{port}\r\nConnection: close\r\n");
    if let Some((content_type, bytes)) = body {
        request.push_str(&format!(
            "Content-Type: {content_type}\r\nContent-Length: {}\r\n",
            bytes.len()
        ));
    }
    request.push_str("\r\n");
    stream.write_all(request.as_bytes()).unwrap();
    if let Some((_, bytes)) = body {
        stream.write_all(bytes).unwrap();
    }
    let mut response = Vec::new();
    // A peer closing without close_notify after its answer is fine here.
    let _ = stream.read_to_end(&mut response);
    let text = String::from_utf8_lossy(&response);
    let (head, body) = text.split_once("\r\n\r\n").expect("an HTTP response");
    let status = head.split_whitespace().nth(1).unwrap().parse().unwrap();
    assert!(!head.to_ascii_lowercase().contains("transfer-encoding: chunked"), "{head}");
    (status, body.as_bytes().to_vec())
}

#[test]
fn rest_and_grpc_over_tls_run_an_experiment_and_refuse_what_cannot_be_trusted() {
    let _serial = serial();
    let certificates = Certificates::new("tls");
    let database = Database::sqlite();
    let coordinator = Coordinator::start(
        &database,
        &Settings { extra: certificates.flags(), ..Settings::default() },
    );
    let ca = &certificates.ca;
    // REST answers over TLS, checked against the CA.
    let (status, body) = https(ca, &coordinator.http, "GET", "/healthz", None);
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&body));
    // Plain HTTP on the TLS port gets no answer from the API.
    let plain = ureq::get(&coordinator.url("/healthz")).call();
    assert!(plain.is_err(), "plain HTTP was answered: {plain:?}");

    let set = std::fs::read(format!("{}/../data/climb.json", env!("CARGO_MANIFEST_DIR"))).unwrap();
    let (status, body) = https(
        ca,
        &coordinator.http,
        "POST",
        "/api/v1/demonstrations",
        Some(("application/json", &set)),
    );
    assert_eq!(status, 201, "{}", String::from_utf8_lossy(&body));
    let climb = serde_json::from_slice::<Value>(&body).unwrap()["id"].as_str().unwrap().to_owned();
    let launch = json!({"method": "irl", "task": "climb", "demonstrations": [climb], "seed": 1,
        "config": {"irl_iterations": 2, "dqn_episodes": 3, "monte_carlo_episodes": 2, "hidden": [16, 16]}});
    let (status, body) = https(
        ca,
        &coordinator.http,
        "POST",
        "/api/v1/experiments",
        Some(("application/json", launch.to_string().as_bytes())),
    );
    assert_eq!(status, 201, "{}", String::from_utf8_lossy(&body));
    let id = serde_json::from_slice::<Value>(&body).unwrap()["id"].as_str().unwrap().to_owned();
    let grpc = format!("https://localhost:{}", coordinator.grpc.rsplit_once(':').unwrap().1);

    // A worker without the CA is told what it needs and exits.
    let mut bare = Process::spawn(std::process::Command::new(ABS).args([
        "worker",
        "--coordinator",
        &grpc,
        "--id",
        "bare",
    ]));
    let status = bare.child.wait().unwrap();
    assert!(!status.success());
    // Its stderr is collected by a thread of its own: wait for the line.
    wait_for(Duration::from_secs(5), "the worker's reason", || {
        bare.log_text().contains("--tls-ca").then_some(())
    });

    // A worker trusting another CA never gets a job.
    let other = Certificates::new("tls-other");
    let mut stranger = Process::spawn(std::process::Command::new(ABS).args([
        "worker",
        "--coordinator",
        &grpc,
        "--id",
        "stranger",
        "--tls-ca",
        &other.path("ca.pem"),
    ]));
    // Nor does one speaking plain gRPC to the TLS port.
    let mut plain = Process::spawn(std::process::Command::new(ABS).args([
        "worker",
        "--coordinator",
        &format!("http://{}", coordinator.grpc),
        "--id",
        "plain",
    ]));
    std::thread::sleep(Duration::from_secs(3));
    let (_, body) = https(ca, &coordinator.http, "GET", &format!("/api/v1/experiments/{id}"), None);
    let experiment: Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(experiment["status"], "pending", "no job was leased: {experiment}");
    stranger.kill9();
    plain.kill9();

    // A worker trusting the CA runs the experiment to the end.
    let _worker = Process::spawn(std::process::Command::new(ABS).args([
        "worker",
        "--coordinator",
        &grpc,
        "--id",
        "trusting",
        "--tls-ca",
        &certificates.path("ca.pem"),
    ]));
    let finished = wait_for(Duration::from_secs(120), "the experiment over TLS", || {
        let (_, body) =
            https(ca, &coordinator.http, "GET", &format!("/api/v1/experiments/{id}"), None);
        let experiment: Value = serde_json::from_slice(&body).unwrap();
        matches!(experiment["status"].as_str(), Some("succeeded" | "failed")).then_some(experiment)
    });
    assert_eq!(finished["status"], "succeeded", "{finished}");
}

#[test]
fn abs_up_over_tls_runs_its_local_workers_on_a_self_signed_certificate() {
    let _serial = serial();
    let dir = tempdir::Dir::new("tls-up");
    let certified =
        rcgen::generate_simple_self_signed(vec!["localhost".to_owned(), "127.0.0.1".to_owned()])
            .unwrap();
    let cert = dir.0.join("cert.pem");
    let key = dir.0.join("key.pem");
    std::fs::write(&cert, certified.cert.pem()).unwrap();
    std::fs::write(&key, certified.signing_key.serialize_pem()).unwrap();
    let mut command = std::process::Command::new(ABS);
    command
        .args(["up", "--http", "127.0.0.1:0", "--grpc", "127.0.0.1:0", "--workers", "1"])
        .args(["--data-dir", &dir.0.join("data").display().to_string()])
        .args(["--tls-cert", &cert.display().to_string(), "--tls-key", &key.display().to_string()])
        .env_remove("ABS_API_TOKEN")
        .env_remove("ABS_WORKER_TOKEN");
    let process = Process::spawn(&mut command);
    let http = wait_for(Duration::from_secs(60), "abs up to listen", || {
        process.log.lock().unwrap().iter().find_map(|line| {
            line.strip_prefix("abs: listening http=")
                .map(|rest| rest.split_whitespace().next().unwrap().to_owned())
        })
    });
    let ca = certified.cert.pem().into_bytes();
    let (status, body) = https(&ca, &http, "GET", "/api/v1/demonstrations", None);
    assert_eq!(status, 200);
    let sets: Value = serde_json::from_slice(&body).unwrap();
    let climb =
        sets["items"].as_array().unwrap().iter().find(|set| set["task"] == "climb").unwrap()["id"]
            .as_str()
            .unwrap()
            .to_owned();
    let launch = json!({"method": "irl", "task": "climb", "demonstrations": [climb], "seed": 1,
        "config": {"irl_iterations": 1, "dqn_episodes": 2, "monte_carlo_episodes": 2, "hidden": [16, 16]}});
    let (status, body) = https(
        &ca,
        &http,
        "POST",
        "/api/v1/experiments",
        Some(("application/json", launch.to_string().as_bytes())),
    );
    assert_eq!(status, 201, "{}", String::from_utf8_lossy(&body));
    let id = serde_json::from_slice::<Value>(&body).unwrap()["id"].as_str().unwrap().to_owned();
    let finished = wait_for(Duration::from_secs(120), "abs up's experiment", || {
        let (_, body) = https(&ca, &http, "GET", &format!("/api/v1/experiments/{id}"), None);
        let experiment: Value = serde_json::from_slice(&body).unwrap();
        matches!(experiment["status"].as_str(), Some("succeeded" | "failed")).then_some(experiment)
    });
    assert_eq!(finished["status"], "succeeded", "{finished}\n{}", process.log_text());
}

#[test]
fn abs_up_stops_at_once_saying_why_when_its_workers_cannot_trust_the_certificate() {
    let _serial = serial();
    let dir = tempdir::Dir::new("tls-up-untrusted");
    // Self-signed, but for another name: the local workers reach localhost.
    let certified = rcgen::generate_simple_self_signed(vec!["abs.example.org".to_owned()]).unwrap();
    let (cert, key) = (dir.0.join("cert.pem"), dir.0.join("key.pem"));
    std::fs::write(&cert, certified.cert.pem()).unwrap();
    std::fs::write(&key, certified.signing_key.serialize_pem()).unwrap();
    let started = std::time::Instant::now();
    let output = std::process::Command::new(ABS)
        .args(["up", "--http", "127.0.0.1:0", "--grpc", "127.0.0.1:0", "--workers", "1"])
        .args(["--data-dir", &dir.0.join("data").display().to_string()])
        .args(["--tls-cert", &cert.display().to_string(), "--tls-key", &key.display().to_string()])
        .env_remove("ABS_API_TOKEN")
        .env_remove("ABS_WORKER_TOKEN")
        .output()
        .unwrap();
    assert!(!output.status.success());
    assert!(started.elapsed() < Duration::from_secs(30), "{:?}", started.elapsed());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("the local workers cannot reach") && stderr.contains("localhost"),
        "{stderr}"
    );
}

#[test]
fn a_client_over_its_rate_gets_429_and_others_are_served() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(
        &database,
        &Settings { extra: vec!["--rate-limit".into(), "3".into()], ..Settings::default() },
    );
    let url = coordinator.url("/api/v1/experiments");
    // Bad launches still count: the limit is on what a client asks, not on what succeeds.
    let statuses: Vec<u16> =
        (0..5).map(|_| post_json(&url, &json!({"method": "irl"})).status).collect();
    assert_eq!(&statuses[..3], &[422, 422, 422], "{statuses:?}");
    assert_eq!(&statuses[3..], &[429, 429], "{statuses:?}");
    let answer = post_json(&url, &json!({"method": "irl"}));
    assert!(answer.problem(429).contains("try again in"));
    // Reads are not limited.
    assert_eq!(get(&url).status, 200);
    assert_eq!(get(&coordinator.url("/api/v1/demonstrations")).status, 200);
}

#[test]
fn every_request_is_logged_once_as_json_with_its_id_and_metrics_have_histograms() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(
        &database,
        &Settings { extra: vec!["--log-format".into(), "json".into()], ..Settings::default() },
    );
    let answer = get(&coordinator.url("/api/v1/experiments/987654"));
    assert_eq!(answer.status, 404);
    let id = answer.json()["request_id"].as_str().unwrap().to_owned();
    let climb = upload_bundled(&coordinator, "climb");
    let _worker = coordinator.worker("metrics");
    let launched = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "seed": 1,
            "config": {"irl_iterations": 1, "dqn_episodes": 2, "monte_carlo_episodes": 2, "hidden": [16, 16]}}),
    );
    let experiment = launched.json()["id"].as_str().unwrap().to_owned();
    wait_finished(&coordinator, &experiment, Duration::from_secs(120));

    let lines: Vec<Value> = wait_for(Duration::from_secs(10), "the request log", || {
        let log = coordinator.process.log.lock().unwrap().clone();
        let parsed: Vec<Value> =
            log.iter().filter_map(|line| serde_json::from_str::<Value>(line).ok()).collect();
        parsed.iter().any(|line| line["span"]["request"] == id.as_str()).then_some(parsed)
    });
    let of_request: Vec<&Value> = lines
        .iter()
        .filter(|line| {
            line["span"]["request"] == id.as_str() && line["target"] == "abs::http::requests"
        })
        .collect();
    assert_eq!(of_request.len(), 1, "one line per request: {of_request:?}");
    let line = of_request[0];
    assert_eq!(line["level"], "INFO");
    assert_eq!(line["fields"]["status"], 404);
    assert_eq!(line["span"]["route"], "/api/v1/experiments/{id}");
    assert_eq!(line["fields"]["client"], "127.0.0.1");
    // The service's own events carry the experiment, job and attempt.
    let leased = lines
        .iter()
        .find(|line| line["fields"]["message"] == "leased")
        .unwrap_or_else(|| panic!("no lease logged: {lines:?}"));
    assert_eq!(leased["fields"]["experiment"].as_i64().unwrap().to_string(), experiment);
    assert!(leased["fields"]["attempt"].as_str().is_some_and(|a| !a.is_empty()));
    assert_eq!(leased["fields"]["worker"], "metrics");
    assert!(lines.iter().any(|line| line["fields"]["event"] == "succeeded"));

    let metrics = String::from_utf8(get(&coordinator.url("/metrics")).body).unwrap();
    for wanted in [
        "abs_http_request_duration_seconds_bucket{method=\"GET\",route=\"/api/v1/experiments/{id}\",status=\"4xx\",le=\"+Inf\"} 1",
        "abs_grpc_call_duration_seconds_count{method=\"Claim\"}",
        "abs_grpc_call_duration_seconds_count{method=\"Complete\"}",
        "abs_job_attempt_duration_seconds_count{kind=\"train_iteration\"}",
        "abs_attempts_retried_total 0",
        "abs_jobs{state=\"queued\"} 0",
        "abs_jobs{state=\"leased\"} 0",
        "abs_workers_online 1",
    ] {
        assert!(metrics.contains(wanted), "{wanted} missing from\n{metrics}");
    }
}

/// The long flags `abs SUBCOMMAND --help` lists.
fn flags_of(subcommand: &str) -> Vec<String> {
    let output = std::process::Command::new(ABS).args([subcommand, "--help"]).output().unwrap();
    let help = String::from_utf8(output.stdout).unwrap();
    help.split_whitespace()
        .filter_map(|word| word.strip_prefix("--"))
        .map(|flag| flag.trim_end_matches(|c: char| !c.is_ascii_alphanumeric()).to_owned())
        .filter(|flag| !flag.is_empty())
        .collect()
}

#[test]
fn the_compose_file_runs_postgres_two_coordinators_and_scalable_workers_with_real_flags() {
    let root = format!("{}/..", env!("CARGO_MANIFEST_DIR"));
    let compose = std::fs::read_to_string(format!("{root}/docker-compose.yml")).unwrap();
    let compose: Value = serde_yaml_ng::from_str(&compose).unwrap();
    let services = compose["services"].as_object().unwrap();
    let names: Vec<&str> = services.keys().map(String::as_str).collect();
    for wanted in ["postgres", "coordinator-1", "coordinator-2", "worker"] {
        assert!(names.contains(&wanted), "{wanted} missing: {names:?}");
    }
    assert!(compose["volumes"].get("postgres-data").is_some(), "Postgres keeps a volume");
    for (name, service) in services {
        assert!(service.get("healthcheck").is_some() || name == "worker", "{name}: healthcheck");
    }
    let serve_flags = flags_of("serve");
    let worker_flags = flags_of("worker");
    let command_of = |service: &Value| -> Vec<String> {
        service["command"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap().to_owned())
            .collect()
    };
    for name in ["coordinator-1", "coordinator-2"] {
        let service = &services[name];
        let command = command_of(service);
        assert_eq!(command[0], "serve", "{name}: {command:?}");
        for flag in command.iter().filter_map(|word| word.strip_prefix("--")) {
            let flag = flag.split('=').next().unwrap();
            assert!(serve_flags.iter().any(|f| f == flag), "{name}: abs serve has no --{flag}");
        }
        let url = service["environment"]["ABS_DATABASE_URL"].as_str().unwrap();
        assert!(url.starts_with("postgres://") && url.contains("@postgres:"), "{url}");
        assert_eq!(service["depends_on"]["postgres"]["condition"], "service_healthy");
        for port in service["ports"].as_array().unwrap() {
            let port = port.as_str().unwrap();
            assert!(
                port.starts_with("${ABS_BIND:-127.0.0.1}:"),
                "{name}: {port} is published beyond loopback by default"
            );
        }
        for token in ["ABS_API_TOKEN", "ABS_WORKER_TOKEN"] {
            assert!(
                service["environment"][token].as_str().unwrap().starts_with("${"),
                "{name}: {token} from the environment"
            );
        }
    }
    let worker = &services["worker"];
    let command = command_of(worker);
    assert_eq!(command[0], "worker");
    let at = command.iter().position(|word| word == "--coordinator").unwrap();
    let addresses = &command[at + 1];
    assert!(
        addresses.contains("coordinator-1:50051") && addresses.contains("coordinator-2:50051"),
        "workers know every coordinator: {addresses}"
    );
    for flag in command.iter().filter_map(|word| word.strip_prefix("--")) {
        assert!(worker_flags.iter().any(|f| f == flag), "abs worker has no --{flag}");
    }
    assert!(worker.get("container_name").is_none(), "a container name would stop --scale");
    assert!(worker.get("ports").is_none(), "scaled workers publish nothing");

    let example = std::fs::read_to_string(format!("{root}/.env.example")).unwrap();
    for token in ["ABS_API_TOKEN=", "ABS_WORKER_TOKEN=", "POSTGRES_PASSWORD="] {
        assert!(example.contains(token), ".env.example names {token}");
    }
    let dockerfile = std::fs::read_to_string(format!("{root}/Dockerfile")).unwrap();
    assert!(dockerfile.matches("FROM ").count() >= 2, "multi-stage");
    assert!(dockerfile.contains("USER abs"), "runs as a non-root user");
    assert!(dockerfile.contains("cargo build --release --locked --bin abs"));
}

/// The schemathesis command: `ABS_SCHEMATHESIS`, or the virtual environment `.ci/run` makes.
fn schemathesis() -> Option<std::path::PathBuf> {
    if let Ok(path) = std::env::var("ABS_SCHEMATHESIS") {
        return Some(path.into());
    }
    let home = std::env::var("HOME").ok()?;
    let path = std::path::Path::new(&home).join(".cache/abs-schemathesis/bin/schemathesis");
    path.exists().then_some(path)
}

/// The REST API against its own OpenAPI document, fuzzed by schemathesis in a bounded run
/// with a fixed seed: no 5xx, every status and content type documented (every error a problem
/// document), every schema-violating request refused. Not checked: that every schema-valid
/// request is accepted (an id must also exist, a set must also be valid).
#[test]
fn the_rest_api_holds_to_its_openapi_document_under_schemathesis() {
    let _serial = serial();
    let Some(command) = schemathesis() else {
        assert!(std::env::var("CI").is_err(), "CI must install schemathesis (see .ci/run)");
        eprintln!("skipped: no schemathesis (pip install schemathesis, or set ABS_SCHEMATHESIS)");
        return;
    };
    let database = Database::sqlite();
    let coordinator = Coordinator::start(
        &database,
        &Settings { extra: vec!["--rate-limit".into(), "0".into()], ..Settings::default() },
    );
    for task in ["fixed-altitude", "climb", "descend", "combined"] {
        upload_bundled(&coordinator, task);
    }
    let output = std::process::Command::new(command)
        .args(["run", &coordinator.url("/api/v1/openapi.json"), "--url", &coordinator.url("")])
        .args(["--checks", "all", "--exclude-checks", "positive_data_acceptance"])
        // One worker: with two, the generator once failed inside hypothesis (an AST cache race).
        .args(["--max-examples", "25", "--seed", "1", "--workers", "1"])
        .args(["--phases", "examples,coverage,fuzzing"])
        // Streams never end and the WebSocket only upgrades: checked by their own tests.
        .args(["--exclude-path-regex", "events|teleop"])
        .env("NO_COLOR", "1")
        .output()
        .unwrap();
    let report = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{report}\n{}", String::from_utf8_lossy(&output.stderr));
    assert!(report.contains("passed"), "{report}");
    assert_eq!(get(&coordinator.url("/healthz")).status, 200);
}
