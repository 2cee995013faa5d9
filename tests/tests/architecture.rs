//! The invariants ARCHITECTURE.md states as absences, checked from `cargo metadata`.

#![allow(clippy::unwrap_used)]

use std::collections::{BTreeSet, HashMap};
use std::process::Command;

use serde_json::Value;

/// The triple `rustc` builds for by default here.
fn host_triple() -> String {
    let rustc = std::env::var("RUSTC").unwrap_or_else(|_| "rustc".to_owned());
    let output = Command::new(rustc).arg("-vV").output().expect("rustc -vV runs");
    let text = String::from_utf8_lossy(&output.stdout).into_owned();
    text.lines()
        .find_map(|line| line.strip_prefix("host: "))
        .map(str::to_owned)
        .expect("rustc -vV names its host")
}

/// Every package name that `package` depends on, directly or not (normal dependencies).
fn transitive_dependencies(package: &str) -> BTreeSet<String> {
    // Resolved for this machine only: cargo then needs no manifests of other platforms'
    // packages (Windows-only crates), which a fresh cache offline does not have.
    let host = host_triple();
    let output = Command::new(env!("CARGO"))
        .args(["metadata", "--format-version", "1", "--offline", "--filter-platform", &host])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo metadata runs");
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let metadata: Value = serde_json::from_slice(&output.stdout).unwrap();
    let names: HashMap<&str, &str> = metadata["packages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p["id"].as_str().unwrap(), p["name"].as_str().unwrap()))
        .collect();
    let nodes: HashMap<&str, &Value> = metadata["resolve"]["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|node| (node["id"].as_str().unwrap(), node))
        .collect();
    let root = names.iter().find(|(_, name)| **name == package).map(|(id, _)| *id).unwrap();
    let mut seen = BTreeSet::new();
    let mut stack = vec![root];
    while let Some(id) = stack.pop() {
        for dependency in nodes[id]["deps"].as_array().unwrap() {
            let normal = dependency["dep_kinds"]
                .as_array()
                .unwrap()
                .iter()
                .any(|kind| kind["kind"].is_null() || kind["kind"] == "build");
            let target = dependency["pkg"].as_str().unwrap();
            if normal && seen.insert(names[target].to_owned()) {
                stack.push(target);
            }
        }
    }
    seen
}

#[test]
fn core_never_depends_on_async_runtimes_databases_or_wire_formats() {
    let dependencies = transitive_dependencies("abs-core");
    assert!(
        dependencies.contains("rapier3d"),
        "the check sees core's dependencies: {dependencies:?}"
    );
    for forbidden in ["tokio", "sqlx", "tonic", "axum", "prost", "hyper"] {
        assert!(!dependencies.contains(forbidden), "abs-core depends on {forbidden}");
    }
}
