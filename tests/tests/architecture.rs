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

#[test]
fn the_python_package_depends_on_core_and_never_on_the_coordinator_or_the_worker() {
    let dependencies = transitive_dependencies("abs-python");
    assert!(dependencies.contains("abs-core"), "the check sees abs-python's: {dependencies:?}");
    assert!(dependencies.contains("pyo3"), "the check sees abs-python's: {dependencies:?}");
    for forbidden in ["abs-server", "abs-worker", "tokio", "sqlx", "axum"] {
        assert!(!dependencies.contains(forbidden), "abs-python depends on {forbidden}");
    }
    for package in ["abs-core", "abs-proto", "abs-server", "abs-worker"] {
        assert!(
            !transitive_dependencies(package).contains("pyo3"),
            "{package} depends on pyo3: the Python binding stays in python/"
        );
    }
}

/// Every Rust file under `crate_dir/src` (relative to the workspace), with its path relative
/// to that `src` and its text.
fn rust_sources(crate_dir: &str) -> Vec<(String, String)> {
    fn walk(directory: &std::path::Path, base: &std::path::Path, out: &mut Vec<(String, String)>) {
        for entry in std::fs::read_dir(directory).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                walk(&path, base, out);
            } else if path.extension().is_some_and(|e| e == "rs") {
                let relative =
                    path.strip_prefix(base).unwrap().to_string_lossy().replace('\\', "/");
                out.push((relative, std::fs::read_to_string(&path).unwrap()));
            }
        }
    }
    let base =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(crate_dir).join("src");
    let mut out = Vec::new();
    walk(&base, &base, &mut out);
    out.sort();
    out
}

/// Every Rust file under `server/src`, with its path relative to it.
fn server_sources() -> Vec<(String, String)> {
    let out = rust_sources("server");
    assert!(
        out.iter().any(|(path, _)| path == "coordinator/store/q/queue.rs"),
        "the scan sees the server"
    );
    out
}

/// The source with comments and string literals' contents dropped, so prose never counts as
/// a dependency.
fn code_of(source: &str) -> String {
    source
        .lines()
        .map(|line| {
            let line = line.trim_start();
            if line.starts_with("//") { "" } else { line.split(" //").next().unwrap_or("") }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// The rooms (`crate::<room>`) a file refers to.
fn rooms_used(code: &str) -> BTreeSet<String> {
    let mut rooms = BTreeSet::new();
    for (index, _) in code.match_indices("crate::") {
        let rest = &code[index + "crate::".len()..];
        let name: String = rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
        if !name.is_empty() {
            rooms.insert(name);
        }
    }
    // `use crate::{a, b}`.
    for (index, _) in code.match_indices("crate::{") {
        let rest = &code[index + "crate::{".len()..];
        let list = rest.split('}').next().unwrap_or("");
        for name in list.split(',') {
            let name: String =
                name.trim().chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
            if !name.is_empty() {
                rooms.insert(name);
            }
        }
    }
    rooms.remove("{");
    rooms
}

/// The room a file lives in (`coordinator` for `coordinator/store/q.rs`, `auth` for `auth.rs`).
fn room_of(path: &str) -> String {
    path.split('/').next().unwrap().trim_end_matches(".rs").to_owned()
}

#[test]
fn only_the_store_writes_sql() {
    for (path, source) in server_sources() {
        if path.starts_with("coordinator/store/") {
            continue;
        }
        let code = code_of(&source);
        assert!(!code.contains("sqlx::") && !code.contains("use sqlx"), "{path} uses sqlx");
        for statement in ["SELECT ", "INSERT INTO", "UPDATE jobs", "DELETE FROM"] {
            assert!(!code.contains(statement), "{path} writes SQL ({statement:?})");
        }
    }
}

#[test]
fn the_coordinators_rooms_point_one_way() {
    // Which rooms each room may use; `main` (the binary) uses them all.
    let allowed: HashMap<&str, &[&str]> = HashMap::from([
        ("auth", &[][..]),
        ("bundled", &[][..]),
        ("metrics", &[][..]),
        ("formats", &[][..]),
        ("tls", &["http"][..]),
        ("coordinator", &["metrics"][..]),
        ("grpc", &["coordinator", "auth", "metrics"][..]),
        ("http", &["coordinator", "auth", "formats", "metrics"][..]),
        ("service", &["coordinator", "http", "grpc", "bundled", "tls"][..]),
        ("cli", &["coordinator", "http", "service", "formats", "bundled"][..]),
    ]);
    for (path, source) in server_sources() {
        let room = room_of(&path);
        if room == "main" {
            continue;
        }
        let permitted = allowed
            .get(room.as_str())
            .unwrap_or_else(|| panic!("{path}: a room ARCHITECTURE.md does not name"));
        for used in rooms_used(&code_of(&source)) {
            if used != room {
                assert!(permitted.contains(&used.as_str()), "{path} ({room}) uses crate::{used}");
            }
        }
    }
}

#[test]
fn handlers_and_pages_call_the_engine_and_never_each_other_or_the_queries() {
    for (path, source) in server_sources() {
        if !path.starts_with("http/") {
            continue;
        }
        let code = code_of(&source);
        assert!(!code.contains("store::q") && !code.contains("q::"), "{path} calls queries");
        assert!(!code.contains(".store()"), "{path} reaches into the store");
        assert!(!code.contains("Tx"), "{path} opens transactions");
        if path.starts_with("http/pages/") || path == "http/teleop.rs" {
            assert!(!code.contains("api::"), "{path} uses the API's handlers");
        }
        if path.starts_with("http/api/") {
            for sibling in ["pages::", "teleop::", "openapi::"] {
                assert!(!code.contains(sibling), "{path} uses {sibling}");
            }
        }
    }
}

#[test]
fn the_store_knows_nothing_of_the_engine_above_it() {
    for (path, source) in server_sources() {
        if !path.starts_with("coordinator/store/") {
            continue;
        }
        let code = code_of(&source);
        for above in
            ["super::super", "crate::coordinator::", "Engine", "machine::", "jobs::", "events::"]
        {
            assert!(!code.contains(above), "{path} refers to {above}");
        }
    }
}

/// Every entry point of the Python module (each `#[pyfunction]` and every method of a
/// `#[pymethods]` block) runs inside `guarded`, so a panic reaches Python as the documented
/// `RuntimeError`, never as PyO3's `PanicException`.
#[test]
fn every_python_entry_point_is_guarded() {
    let mut entries = Vec::new();
    for (path, source) in rust_sources("python") {
        let lines: Vec<&str> = source.lines().collect();
        let mut in_methods = false;
        let mut pending_function = false;
        for (index, line) in lines.iter().enumerate() {
            if line.starts_with("#[pymethods]") {
                in_methods = true;
            } else if in_methods && *line == "}" {
                in_methods = false;
            } else if line.starts_with("#[pyfunction]") {
                pending_function = true;
            }
            let method = in_methods && line.starts_with("    fn ");
            let function =
                pending_function && (line.starts_with("fn ") || line.starts_with("pub(crate) fn "));
            if method || function {
                pending_function = false;
                // The body: up to the line that closes it at the function's own indentation.
                let indent = line.len() - line.trim_start().len();
                let close = format!("{}}}", " ".repeat(indent));
                let end = (index..lines.len()).find(|&j| lines[j] == close).unwrap();
                let name = line.trim_start().trim_start_matches("pub(crate) ");
                let name = name.trim_start_matches("fn ").split(['(', '<']).next().unwrap();
                entries.push((format!("{path}: {name}"), lines[index..=end].join("\n")));
            }
        }
    }
    assert!(entries.len() > 20, "found {} entry points", entries.len());
    let unguarded: Vec<&str> = entries
        .iter()
        .filter(|(_, body)| !body.contains("guarded("))
        .map(|(name, _)| name.as_str())
        .collect();
    assert!(unguarded.is_empty(), "entry points outside guarded(): {unguarded:?}");
}

/// Every Rust file under `core/src` (its unit tests left out: `tests.rs` files and whatever
/// follows a file's `#[cfg(test)]`), with its path relative to it.
fn core_sources() -> Vec<(String, String)> {
    let out: Vec<(String, String)> = rust_sources("core")
        .into_iter()
        .filter(|(path, _)| path != "tests.rs" && !path.ends_with("/tests.rs"))
        .map(|(path, source)| {
            let code = source.split("#[cfg(test)]").next().unwrap_or("").to_owned();
            (path, code)
        })
        .collect();
    assert!(out.iter().any(|(path, _)| path == "learner/dqn.rs"), "the scan sees core");
    out
}

/// The names after `prefix` in `code`: `prefix` followed by a name, or by `{a, b::c}`.
fn names_after(code: &str, prefix: &str) -> BTreeSet<String> {
    let word = |text: &str| -> String {
        text.trim().chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect()
    };
    let mut names = BTreeSet::new();
    for (index, _) in code.match_indices(prefix) {
        let rest = &code[index + prefix.len()..];
        if let Some(list) = rest.strip_prefix('{') {
            for item in list.split('}').next().unwrap_or("").split(',') {
                names.insert(word(item));
            }
        } else {
            names.insert(word(rest));
        }
    }
    names.remove("");
    names
}

/// A cycle in `edges` (node → the nodes it uses), if there is one, as the path around it.
fn cycle(edges: &HashMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        node: &str,
        edges: &HashMap<String, BTreeSet<String>>,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(start) = path.iter().position(|n| n == node) {
            let mut around = path[start..].to_vec();
            around.push(node.to_owned());
            return Some(around);
        }
        if done.contains(node) {
            return None;
        }
        path.push(node.to_owned());
        for next in edges.get(node).into_iter().flatten() {
            if let Some(found) = visit(next, edges, path, done) {
                return Some(found);
            }
        }
        path.pop();
        done.insert(node.to_owned());
        None
    }
    let mut done = BTreeSet::new();
    let mut nodes: Vec<_> = edges.keys().collect();
    nodes.sort();
    nodes.into_iter().find_map(|node| visit(node, edges, &mut Vec::new(), &mut done))
}

#[test]
fn core_has_no_import_circles() {
    let sources = core_sources();
    // Between core's modules (`crate::<module>`), and between the files of each folder module
    // (`super::<file>`, `crate::<folder>::<file>`); unit tests may use what they like.
    let modules: BTreeSet<String> = sources.iter().map(|(path, _)| room_of(path)).collect();
    let mut between_modules: HashMap<String, BTreeSet<String>> = HashMap::new();
    let mut inside: HashMap<String, HashMap<String, BTreeSet<String>>> = HashMap::new();
    for (path, source) in &sources {
        let code = code_of(source);
        let module = room_of(path);
        let used: BTreeSet<String> = names_after(&code, "crate::")
            .into_iter()
            .filter(|name| modules.contains(name) && *name != module)
            .collect();
        between_modules.entry(module.clone()).or_default().extend(used);
        if let Some((folder, file)) = path.split_once('/') {
            let file = file.trim_end_matches(".rs").to_owned();
            if file == "mod" {
                continue;
            }
            let siblings: BTreeSet<String> = sources
                .iter()
                .filter_map(|(p, _)| p.strip_prefix(&format!("{folder}/")))
                .map(|f| f.trim_end_matches(".rs").to_owned())
                .filter(|f| f != "mod")
                .collect();
            let mut used = names_after(&code, "super::");
            used.extend(names_after(&code, &format!("crate::{folder}::")));
            used.retain(|name| siblings.contains(name) && *name != file);
            inside.entry(folder.to_owned()).or_default().entry(file).or_default().extend(used);
        }
    }
    assert!(
        between_modules.get("bounds").is_some_and(|used| used.contains("config")),
        "the scan sees bounds use config"
    );
    if let Some(around) = cycle(&between_modules) {
        panic!("core's modules use each other in a circle: {}", around.join(" → "));
    }
    for (folder, files) in &inside {
        if let Some(around) = cycle(files) {
            panic!(
                "the files of core's {folder} use each other in a circle: {}",
                around.join(" → ")
            );
        }
    }
}

#[test]
fn the_circle_check_finds_a_circle() {
    let edges: HashMap<String, BTreeSet<String>> = HashMap::from([
        ("a".to_owned(), BTreeSet::from(["b".to_owned()])),
        ("b".to_owned(), BTreeSet::from(["c".to_owned()])),
        ("c".to_owned(), BTreeSet::from(["a".to_owned()])),
        ("d".to_owned(), BTreeSet::from(["a".to_owned()])),
    ]);
    assert_eq!(
        cycle(&edges),
        Some(vec!["a", "b", "c", "a"].into_iter().map(String::from).collect())
    );
    let acyclic: HashMap<String, BTreeSet<String>> =
        HashMap::from([("a".to_owned(), BTreeSet::from(["b".to_owned()]))]);
    assert_eq!(cycle(&acyclic), None);
    assert_eq!(
        names_after("use crate::{bounds::check, task};", "crate::"),
        BTreeSet::from(["bounds".to_owned(), "task".to_owned()])
    );
}
