//! Several hosts on one machine: the coordinator and two workers each in a network namespace
//! of their own, joined by veth links (and the test, in the machine's own namespace, by a
//! third). One worker's link is cut in the middle of its job: the job is leased again to the
//! other and the experiment succeeds; when the link comes back, the first worker's late
//! Complete is refused. Needs root and iproute2; skipped, saying so, otherwise.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::process::{Command, Stdio};
use std::time::Duration;

use common::*;
use serde_json::json;

const API_TOKEN: &str = "netns-api-token";
const WORKER_TOKEN: &str = "netns-worker-token";

fn ip(args: &[&str]) -> bool {
    Command::new("ip")
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|status| status.success())
}

fn must(args: &[&str]) {
    assert!(ip(args), "ip {} failed", args.join(" "));
}

/// Namespaces and links, removed on drop.
struct Hosts {
    names: Vec<String>,
    root_link: String,
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for name in &self.names {
            ip(&["netns", "del", name]);
        }
        ip(&["link", "del", &self.root_link]);
    }
}

/// `c` (the coordinator) with links to `w1`, `w2` and the machine's own namespace; `None`
/// when namespaces cannot be made here.
fn hosts(tag: u32) -> Option<Hosts> {
    let is_root = Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|out| String::from_utf8_lossy(&out.stdout).trim() == "0");
    if !is_root {
        eprintln!("skipped: network namespaces need root");
        return None;
    }
    let c = format!("abs{tag}c");
    let (w1, w2) = (format!("abs{tag}w1"), format!("abs{tag}w2"));
    if !ip(&["netns", "add", &c]) {
        eprintln!("skipped: `ip netns add` failed (no iproute2, or no namespaces here)");
        return None;
    }
    let hosts =
        Hosts { names: vec![c.clone(), w1.clone(), w2.clone()], root_link: format!("ab{tag}r") };
    must(&["netns", "add", &w1]);
    must(&["netns", "add", &w2]);
    // The test's own link: ab<tag>r here, ab<tag>rc in c.
    let (root, root_peer) = (format!("ab{tag}r"), format!("ab{tag}rc"));
    must(&["link", "add", &root, "type", "veth", "peer", "name", &root_peer]);
    must(&["link", "set", &root_peer, "netns", &c]);
    must(&["addr", "add", "10.231.0.1/24", "dev", &root]);
    must(&["link", "set", &root, "up"]);
    must(&["-n", &c, "addr", "add", "10.231.0.2/24", "dev", &root_peer]);
    must(&["-n", &c, "link", "set", &root_peer, "up"]);
    must(&["-n", &c, "link", "set", "lo", "up"]);
    for (index, worker) in [(1, &w1), (2, &w2)] {
        let (here, there) = (format!("ab{tag}c{index}"), format!("ab{tag}w{index}"));
        must(&["link", "add", &here, "type", "veth", "peer", "name", &there]);
        must(&["link", "set", &here, "netns", &c]);
        must(&["link", "set", &there, "netns", worker]);
        must(&["-n", &c, "addr", "add", &format!("10.231.{index}.1/24"), "dev", &here]);
        must(&["-n", &c, "link", "set", &here, "up"]);
        must(&["-n", worker, "addr", "add", &format!("10.231.{index}.2/24"), "dev", &there]);
        must(&["-n", worker, "link", "set", &there, "up"]);
        must(&["-n", worker, "link", "set", "lo", "up"]);
    }
    Some(hosts)
}

fn in_namespace(namespace: &str, args: &[&str]) -> Command {
    let mut command = Command::new("ip");
    command.args(["netns", "exec", namespace, ABS]).args(args);
    command
}

#[test]
fn a_worker_cut_off_mid_job_loses_it_to_another_host_and_its_late_result_is_refused() {
    let _serial = serial();
    let tag = std::process::id() % 10_000;
    let Some(hosts) = hosts(tag) else { return };
    let (c, w1, w2) = (&hosts.names[0], &hosts.names[1], &hosts.names[2]);
    let dir = tempdir::Dir::new("netns");
    let database = format!("sqlite://{}", dir.0.join("abs.db").display());
    let mut serve = in_namespace(
        c,
        &[
            "serve",
            "--database-url",
            &database,
            "--http",
            "0.0.0.0:8080",
            "--grpc",
            "0.0.0.0:50051",
            "--public-url",
            "http://10.231.0.2:8080",
            "--lease-seconds",
            "3",
            "--sweep-seconds",
            "0.2",
            "--retry-seconds",
            "0.2",
        ],
    );
    serve.env("ABS_API_TOKEN", API_TOKEN).env("ABS_WORKER_TOKEN", WORKER_TOKEN);
    let coordinator = Process::spawn(&mut serve);
    let api = "http://10.231.0.2:8080/api/v1";
    let auth = format!("Bearer {API_TOKEN}");
    wait_for(Duration::from_secs(60), "the coordinator in its namespace", || {
        let answer = ureq::get(&format!("{api}/tasks")).call().ok()?;
        (answer.status() == 200).then_some(())
    });
    let set = std::fs::read(format!("{}/../data/climb.json", env!("CARGO_MANIFEST_DIR"))).unwrap();
    let uploaded = post_with(
        &format!("{api}/demonstrations"),
        "application/json",
        &set,
        &[("authorization", &auth)],
    );
    assert_eq!(uploaded.status, 201, "{}", String::from_utf8_lossy(&uploaded.body));
    let climb = uploaded.json()["id"].as_str().unwrap().to_owned();
    let launch = json!({"method": "irl", "task": "climb", "demonstrations": [climb], "seed": 3,
        "config": {"irl_iterations": 2, "dqn_episodes": 150, "monte_carlo_episodes": 2, "hidden": [64, 64]}});
    let launched = post_with(
        &format!("{api}/experiments"),
        "application/json",
        launch.to_string().as_bytes(),
        &[("authorization", &auth)],
    );
    assert_eq!(launched.status, 201, "{}", String::from_utf8_lossy(&launched.body));
    let id = launched.json()["id"].as_str().unwrap().to_owned();

    let worker = |namespace: &str, address: &str, name: &str| {
        let mut command = in_namespace(
            namespace,
            &["worker", "--coordinator", &format!("http://{address}:50051"), "--id", name],
        );
        command.env("ABS_WORKER_TOKEN", WORKER_TOKEN).env("ABS_LOG", "debug");
        Process::spawn(&mut command)
    };
    let first = worker(w1, "10.231.1.1", "host-1");
    let jobs_url = format!("{api}/experiments/{id}/jobs");
    let held = wait_for(Duration::from_secs(60), "host-1 to lease the first job", || {
        let jobs = get(&jobs_url).json()["items"].as_array()?.clone();
        jobs.into_iter().find(|job| job["state"] == "leased" && job["worker"] == "host-1")
    });
    let second = worker(w2, "10.231.2.1", "host-2");
    // Cut host-1 off (its end of the link, inside its namespace) while it computes.
    must(&["-n", w1, "link", "set", &format!("ab{tag}w1"), "down"]);

    let finished = wait_for(Duration::from_secs(180), "the experiment to finish", || {
        let experiment = get(&format!("{api}/experiments/{id}")).json();
        matches!(experiment["status"].as_str(), Some("succeeded" | "failed")).then_some(experiment)
    });
    assert_eq!(finished["status"], "succeeded", "{finished}\n{}", coordinator.log_text());
    assert_iterations_once(&finished);
    let jobs = get(&jobs_url).json()["items"].as_array().unwrap().clone();
    let first_job = jobs.iter().find(|job| job["id"] == held["id"]).unwrap();
    assert_eq!(first_job["state"], "succeeded");
    assert!(first_job["attempts"].as_array().unwrap().len() >= 2, "leased again: {first_job}");

    // host-1 finishes its copy and cannot report it; once it can, the result is refused.
    wait_for(Duration::from_secs(120), "host-1 to try to report", || {
        first.log_text().contains("complete failed; retrying").then_some(())
    });
    must(&["-n", w1, "link", "set", &format!("ab{tag}w1"), "up"]);
    wait_for(Duration::from_secs(90), "host-1's late result to be refused", || {
        first.log_text().contains("the coordinator refused the result").then_some(())
    });
    let after = get(&format!("{api}/experiments/{id}")).json();
    assert_eq!(after["iterations"], finished["iterations"], "the late result changed nothing");
    let metrics = String::from_utf8(get("http://10.231.0.2:8080/metrics").body).unwrap();
    let stale: u64 = metrics
        .lines()
        .find_map(|line| line.strip_prefix("abs_stale_attempts_total "))
        .unwrap()
        .parse()
        .unwrap();
    assert!(stale >= 1, "{metrics}");
    drop(second);
}
