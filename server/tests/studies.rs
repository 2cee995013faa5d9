//! Studies end to end, on the real `abs serve` and `abs worker` processes over SQLite and
//! Postgres: a sweep bomb refused with nothing stored, a 2 × 2 grid over 2 seeds run to the
//! end with its grouped table equal to one computed from the per-experiment API, its page,
//! charts and export, extending a finished experiment, resuming a cancelled one, a sweep
//! re-run that skips what succeeded, and cancel and delete of a whole sweep.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::BTreeMap;
use std::time::Duration;

use common::*;
use serde_json::{Value, json};

fn tiny() -> Value {
    json!({"irl_iterations": 2, "dqn_episodes": 2, "monte_carlo_episodes": 2, "hidden": [16, 16],
           "candidates": 1})
}

fn wait_sweep(coordinator: &Coordinator, id: &str, timeout: Duration) -> Value {
    wait_for(timeout, &format!("sweep {id} to finish"), || {
        let sweep = get(&coordinator.url(&format!("/api/v1/sweeps/{id}"))).json();
        let counts = &sweep["counts"];
        let going =
            counts["pending"].as_u64().unwrap_or(0) + counts["running"].as_u64().unwrap_or(0);
        let demonstrators = sweep["rows"]
            .as_array()
            .map_or(0, |rows| rows.iter().filter(|r| r["role"] == "demonstrator").count());
        (going == 0 && demonstrators as u64 == sweep["points"].as_u64().unwrap()).then_some(sweep)
    })
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * a.abs().max(b.abs()).max(1.0)
}

fn studies(database: &Database) {
    let coordinator = Coordinator::start(database, &Settings::default());
    let _workers = [coordinator.worker("study-a"), coordinator.worker("study-b")];
    let climb = upload_bundled(&coordinator, "climb");
    let combined = upload_bundled(&coordinator, "combined");
    let lateral = upload_bundled(&coordinator, "fixed-altitude");
    let sweeps = coordinator.url("/api/v1/sweeps");
    let base = json!({"demonstrations": {"combined": [combined], "climb": [climb], "fixed-altitude": [lateral]},
                      "fusions": ["block"], "config": tiny(), "evaluation": {"cases": 2}});

    // A sweep bomb: refused before anything is stored, naming the product and the limit.
    let values: Vec<u64> = (1..=40).collect();
    let bomb = post_json(
        &sweeps,
        &json!({"comparison": base, "grid": {"dqn_episodes": values, "candidates": [1, 2, 3]},
                "seeds": [1, 2, 3]}),
    );
    let detail = bomb.problem(422);
    assert!(detail.contains("3 × 40 × 3 seeds = 360 runs") && detail.contains("256"), "{detail}");
    for (body, says) in [
        (
            json!({"comparison": base, "grid": {"features.distance_binz": [5]}, "seeds": [1]}),
            "grid.features.distance_binz[0]",
        ),
        (
            json!({"comparison": base, "grid": {"dqn_episodes": [2, 0]}, "seeds": [1]}),
            "dqn_episodes",
        ),
        (json!({"comparison": base, "grid": {"seeds": [1]}, "seeds": [1]}), "grid.seeds"),
        (json!({"comparison": base, "grid": {"fusion": ["mean"]}, "seeds": [1]}), "fusions"),
        (json!({"comparison": base, "seeds": []}), "seeds"),
        (json!({"comparison": {"seeds": [1]}, "seeds": [1]}), "comparison.seeds"),
        (json!({"comparison": base, "experiment": {}, "seeds": [1]}), "one of them"),
        (json!({"seeds": [1]}), "one of them"),
        (
            json!({"experiment": {"method": "irl", "task": "climb", "demonstrations": [climb],
                               "seed": 3}, "seeds": [1]}),
            "experiment.seed",
        ),
        (
            json!({"experiment": {"method": "irl", "task": "climb", "demonstrations": [climb]},
                "grid": {"task": ["descend"]}, "seeds": [1]}),
            "grid.task",
        ),
        (
            json!({"experiment": {"method": "irl", "task": "climb", "demonstrations": [climb]},
                "grid": {"method": ["irl", "dqn"]}, "seeds": [1]}),
            "grid.method[1]",
        ),
    ] {
        let answer = post_json(&sweeps, &body);
        assert!(answer.status == 422 || answer.status == 400, "{body}: {}", answer.status);
        let detail = answer.json()["detail"].as_str().unwrap_or_default().to_owned();
        assert!(detail.contains(says), "{body}: {detail}");
    }
    assert!(get(&sweeps).json()["items"].as_array().unwrap().is_empty(), "nothing stored");
    assert!(all_experiments(&coordinator).is_empty(), "no experiment stored");

    // A 2 × 2 grid over 2 seeds: 4 comparisons of 2 runs each.
    let launched = post_json(
        &sweeps,
        &json!({"name": "grid", "comparison": base,
                "grid": {"dqn_episodes": [2, 3], "features.distance_bins": [5, 7]}, "seeds": [1, 2]}),
    );
    assert_eq!(launched.status, 201, "{}", String::from_utf8_lossy(&launched.body));
    let launched = launched.json();
    assert_eq!(
        (launched["points"].as_u64(), launched["experiments"].as_u64()),
        (Some(4), Some(16))
    );
    let id = launched["id"].as_str().unwrap().to_owned();
    let labelled = patch_json(&format!("{sweeps}/{id}"), &json!({"tags": ["grid-study"]}));
    assert_eq!(labelled.status, 200);
    assert_eq!(get(&format!("{sweeps}?tag=grid-study")).json()["items"][0]["id"], json!(id));
    let sweep = wait_sweep(&coordinator, &id, Duration::from_secs(900));
    assert_eq!(sweep["status"], "succeeded", "{sweep}");
    assert_eq!(sweep["counts"]["succeeded"], 16);

    // The grouped table against the per-experiment API.
    let rows = sweep["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 4 * 3, "per point: irl, abs-block and the demonstrator");
    let comparisons = launched["comparisons"].as_array().unwrap();
    for (point, comparison) in comparisons.iter().enumerate() {
        let comparison =
            get(&coordinator.url(&format!("/api/v1/comparisons/{}", comparison.as_str().unwrap())))
                .json();
        let demo = comparison["table3"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["agent"] == "demonstrator")
            .unwrap()["distance_error"]["mean"]
            .as_f64()
            .unwrap();
        let mut by_role: BTreeMap<String, Vec<(f64, f64, Value)>> = BTreeMap::new();
        for e in comparison["experiments"].as_array().unwrap() {
            let full = get(
                &coordinator.url(&format!("/api/v1/experiments/{}", e["id"].as_str().unwrap()))
            )
            .json();
            let summary = &full["evaluation"]["summary"];
            by_role.entry(e["role"].as_str().unwrap().to_owned()).or_default().push((
                summary["distance_error"]["mean"].as_f64().unwrap(),
                summary["in_view_rate"].as_f64().unwrap(),
                full["convergence"].clone(),
            ));
            // The point's values are the experiment's resolved settings.
            let values = &rows.iter().find(|r| r["point"] == point).unwrap()["values"];
            assert_eq!(full["config"]["dqn_episodes"], values["dqn_episodes"]);
            assert_eq!(
                full["config"]["features"]["distance_bins"],
                values["features.distance_bins"]
            );
        }
        for (role, runs) in by_role {
            let row = rows.iter().find(|r| r["point"] == point && r["role"] == role).unwrap();
            let n = runs.len() as f64;
            let mean = runs.iter().map(|r| r.0).sum::<f64>() / n;
            let sd = (runs.iter().map(|r| (r.0 - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
            let ratio = &row["distance_ratio"];
            assert_eq!(ratio["n"], 2, "{row}");
            assert!(close(ratio["mean"].as_f64().unwrap(), mean / demo), "{row} vs {mean}/{demo}");
            assert!(close(ratio["sd"].as_f64().unwrap(), sd / demo), "{row}");
            let low = runs.iter().map(|r| r.0).fold(f64::INFINITY, f64::min);
            assert!(close(row["distance"]["min"].as_f64().unwrap(), low));
            let in_view = runs.iter().map(|r| r.1).sum::<f64>() / n;
            assert!(close(row["in_view"]["mean"].as_f64().unwrap(), in_view));
            assert_eq!(row["seeds"].as_array().unwrap().len(), 2);
            assert!(row["p_vs_best"].as_f64().is_some_and(|p| (0.0..=1.0).contains(&p)));
            // How the loop converged, per seed as each experiment reports it and over the runs.
            let convergence = &row["convergence"];
            assert_eq!(convergence["runs"], 2, "{row}");
            let shares: Vec<f64> =
                runs.iter().map(|r| r.2["in_view_share"].as_f64().unwrap()).collect();
            let share = shares.iter().sum::<f64>() / n;
            assert!(close(convergence["in_view_share"].as_f64().unwrap(), share), "{row}");
            let lowest = shares.iter().copied().fold(f64::INFINITY, f64::min);
            assert_eq!(convergence["in_view_share_lowest"].as_f64().unwrap(), lowest, "{row}");
            let collapses: u64 = runs.iter().map(|r| r.2["collapses"].as_u64().unwrap()).sum();
            assert_eq!(convergence["collapses"], collapses, "{row}");
            for seed in row["seeds"].as_array().unwrap() {
                assert!(runs.iter().any(|r| r.2 == seed["convergence"]), "{seed} in {runs:?}");
                assert_eq!(seed["convergence"]["iterations"], 2, "{seed}");
            }
        }
    }
    // The default selection on the combined task deploys the ensemble of the three closest,
    // the same as the loop in process: its members in the view, their summed Q-values served.
    let point_zero = comparisons[0].as_str().unwrap();
    let comparison = get(&coordinator.url(&format!("/api/v1/comparisons/{point_zero}"))).json();
    let irl = comparison["experiments"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["role"] == "irl" && e["seed"] == 1)
        .unwrap()["id"]
        .as_str()
        .unwrap()
        .to_owned();
    let view = get(&coordinator.url(&format!("/api/v1/experiments/{irl}"))).json();
    let mut config = tiny();
    config["dqn_episodes"] = json!(2);
    config["features"] = json!({"distance_bins": 5});
    let config: abs_core::experiment::ExperimentConfig = serde_json::from_value(config).unwrap();
    let set = abs_core::demonstration::read(
        abs_core::demonstration::Format::Json,
        &std::fs::read(format!("{}/../data/combined.json", env!("CARGO_MANIFEST_DIR"))).unwrap(),
        &Default::default(),
    )
    .unwrap();
    let local = abs_core::experiment::run(
        abs_core::experiment::Method::Irl,
        abs_core::Task::Combined,
        &[&set],
        &config,
        1,
        &mut |_| {},
    )
    .unwrap();
    assert_eq!(view["config"]["selection"], "ensemble");
    assert_eq!(view["selected"], local.selected);
    assert_eq!(view["policy"]["members"], json!(local.members), "{}", view["policy"]);
    assert_eq!(local.members.len(), 2, "two learned iterations: both in the ensemble");
    let served = get(&coordinator.url(&format!("/api/v1/experiments/{irl}/policy"))).body;
    let served = abs_core::policy::Policy::from_safetensors(&served).unwrap();
    assert_eq!(served.members.len(), 1);
    let (mut remote, mut here) =
        (abs_core::policy::Actor::new(served), abs_core::policy::Actor::new(local.policy.clone()));
    for state in [[320.0, 180.0, 320.0, 180.0, 90.0, 90.0], [60.0, 300.0, 320.0, 180.0, 90.0, 30.0]]
    {
        assert_eq!(remote.q_values(&state), here.q_values(&state));
    }

    // Each role has one best point.
    for role in ["irl", "abs-block"] {
        let best = rows.iter().filter(|r| r["role"] == role && r["best"] == true).count();
        assert_eq!(best, 1, "{role}");
    }

    // The page, its charts and the export.
    let page = String::from_utf8(get(&coordinator.url(&format!("/sweeps/{id}"))).body).unwrap();
    assert!(page.contains("id=\"grouped\"") && page.contains("features.distance_bins"), "{page}");
    assert!(page.contains("iterations in view</th>") && page.contains("collapses</th>"), "{page}");
    for chart in
        ["t.svg?role=abs-block", "axes.svg?figure=distance_ratio", "axes.svg?figure=in_view"]
    {
        let svg = get(&coordinator.url(&format!("/sweeps/{id}/charts/{chart}")));
        assert_eq!(svg.status, 200, "{chart}");
        let text = String::from_utf8(svg.body).unwrap();
        assert!(
            text.starts_with("<svg")
                && (text.contains("class=\"mean\"") || text.contains("class=\"point\"")),
            "{chart}: {text}"
        );
    }
    assert_eq!(
        get(&coordinator.url(&format!("/sweeps/{id}/charts/axes.svg?figure=nope"))).status,
        400
    );
    // Without a demonstration_episodes axis there is no budget figure.
    assert!(!page.contains("budget.svg"));
    assert_eq!(get(&coordinator.url(&format!("/sweeps/{id}/charts/budget.svg"))).status, 404);
    let csv = String::from_utf8(get(&format!("{sweeps}/{id}/export?format=csv")).body).unwrap();
    assert_eq!(csv.lines().count(), rows.len() + 1);
    assert!(csv.lines().next().unwrap().contains("dqn_episodes,features.distance_bins,task,role"));
    assert!(get(&format!("{sweeps}/{id}/export?format=arrow")).body.starts_with(b"ARROW1"));
    // `abs export` writes the same bytes to its file; a refusal leaves no file behind, and an
    // id that would change the request is refused before anything is sent.
    let dir = tempdir::Dir::new("export");
    let file = dir.0.join("grouped.csv");
    let abs_export = |args: &[&str]| {
        std::process::Command::new(ABS)
            .arg("export")
            .args(args)
            .args(["--coordinator", &format!("http://{}", coordinator.http)])
            .output()
            .unwrap()
    };
    let file_arg = file.to_str().unwrap();
    let written = abs_export(&["--sweep", &id, "--format", "csv", "--output", file_arg]);
    assert!(written.status.success(), "{}", String::from_utf8_lossy(&written.stderr));
    assert_eq!(std::fs::read_to_string(&file).unwrap(), csv);
    let missing = dir.0.join("missing.csv");
    let refused = abs_export(&["--sweep", "999999", "--output", missing.to_str().unwrap()]);
    assert!(!refused.status.success() && String::from_utf8_lossy(&refused.stderr).contains("404"));
    assert!(std::fs::read_dir(&dir.0).unwrap().count() == 1, "only the first file is there");
    let injected = abs_export(&["--sweep", &format!("{id}?format=arrow"), "--format", "csv"]);
    assert!(String::from_utf8_lossy(&injected.stderr).contains("--sweep"), "refused by name");

    // Compare two runs: only what differs, both curves, both evaluations.
    let experiments = sweep["experiments"].as_array().unwrap();
    let of = |point: u64, role: &str, seed: u64| {
        experiments
            .iter()
            .find(|e| e["point"] == point && e["role"] == role && e["seed"] == seed)
            .unwrap()["id"]
            .as_str()
            .unwrap()
            .to_owned()
    };
    let (a, b) = (of(0, "abs-block", 1), of(3, "abs-block", 1));
    let compared = get(&coordinator.url(&format!("/api/v1/compare?a={a}&b={b}"))).json();
    let paths: Vec<&str> =
        compared["diff"].as_array().unwrap().iter().map(|d| d["path"].as_str().unwrap()).collect();
    assert_eq!(paths, ["dqn.episodes", "dqn_episodes", "features.distance_bins"], "{compared}");
    let page =
        String::from_utf8(get(&coordinator.url(&format!("/compare?a={a}&b={b}"))).body).unwrap();
    assert!(page.contains("id=\"diff\"") && page.contains("features.distance_bins"));
    let svg = String::from_utf8(
        get(&coordinator.url(&format!("/compare/charts/t.svg?a={a}&b={b}"))).body,
    )
    .unwrap();
    assert_eq!(svg.matches("<polyline").count(), 2, "{svg}");

    // Extend a finished experiment: iterations numbered on from its checkpoint.
    let experiment = |id: &str| get(&coordinator.url(&format!("/api/v1/experiments/{id}"))).json();
    let before = experiment(&a);
    let too_few = post_json(
        &coordinator.url(&format!("/api/v1/experiments/{a}/extend")),
        &json!({"irl_iterations": 2}),
    );
    assert!(too_few.problem(422).contains("more than the 2"));
    let extended = post_json(
        &coordinator.url(&format!("/api/v1/experiments/{a}/extend")),
        &json!({"irl_iterations": 4}),
    );
    assert_eq!(extended.status, 200, "{}", String::from_utf8_lossy(&extended.body));
    let after = wait_finished(&coordinator, &a, Duration::from_secs(300));
    assert_eq!(after["status"], "succeeded", "{after}");
    assert_iterations_once(&after);
    let iterations = after["iterations"].as_array().unwrap();
    assert_eq!(iterations.len(), 5);
    let old = before["iterations"].as_array().unwrap();
    for (kept, earlier) in iterations.iter().zip(old) {
        assert_eq!(kept["t"], earlier["t"], "recorded iterations are kept as they were");
    }
    // The checkpoint's ε carried: iteration 3 starts where iteration 2 left off, decayed once.
    let dqn = &after["config"]["dqn"];
    let last = old[2]["dqn"]["epsilons"].as_array().unwrap().last().unwrap().as_f64().unwrap();
    let carried =
        (last * dqn["epsilon_decay"].as_f64().unwrap()).max(dqn["epsilon_floor"].as_f64().unwrap());
    let first = iterations[3]["dqn"]["epsilons"][0].as_f64().unwrap();
    assert!(close(first, carried), "{first} vs {carried}");
    let history = after["history"].as_array().unwrap();
    assert_eq!(history.len(), 1);
    assert_eq!(
        (history[0]["action"].as_str(), history[0]["to_iterations"].as_u64()),
        (Some("extend"), Some(4))
    );
    assert_eq!(history[0]["kernel"], before["kernel"]);
    assert_eq!(after["config"]["irl_iterations"], 4);
    assert!(
        post(&coordinator.url(&format!("/api/v1/experiments/{a}/resume")), "application/json", b"")
            .problem(409)
            .contains("succeeded")
    );

    // A one-point sweep, cancelled, re-run: its runs resume and the next re-run skips them.
    let mut longer = base.clone();
    longer["config"]["irl_iterations"] = json!(60);
    longer["config"]["dqn_episodes"] = json!(10);
    let small =
        post_json(&sweeps, &json!({"name": "small", "comparison": longer, "seeds": [5]})).json();
    let small_id = small["id"].as_str().unwrap().to_owned();
    wait_for(Duration::from_secs(120), "a recorded iteration", || {
        let view = get(&format!("{sweeps}/{small_id}")).json();
        let ids: Vec<String> = view["experiments"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["id"].as_str().unwrap().to_owned())
            .collect();
        ids.iter()
            .any(|e| experiment(e)["iterations"].as_array().is_some_and(|i| i.len() >= 2))
            .then_some(())
    });
    assert!(delete(&format!("{sweeps}/{small_id}")).problem(409).contains("cancel it"));
    let cancelled = post(&format!("{sweeps}/{small_id}/cancel"), "application/json", b"").json();
    assert_eq!(cancelled["cancelled"].as_array().unwrap().len(), 2, "{cancelled}");
    let rerun = post(&format!("{sweeps}/{small_id}/rerun"), "application/json", b"").json();
    assert_eq!(rerun["resumed"].as_array().unwrap().len(), 2, "{rerun}");
    let done = wait_sweep(&coordinator, &small_id, Duration::from_secs(300));
    assert_eq!(done["status"], "succeeded", "{done}");
    for e in done["experiments"].as_array().unwrap() {
        let view = experiment(e["id"].as_str().unwrap());
        assert_iterations_once(&view);
        assert!(view["iterations"].as_array().unwrap().len() >= 3, "{view}");
        assert_eq!(view["history"][0]["action"], "resume");
    }
    let again = post(&format!("{sweeps}/{small_id}/rerun"), "application/json", b"").json();
    assert_eq!(
        (again["resumed"].as_array().unwrap().len(), again["skipped_succeeded"].as_u64()),
        (0, Some(2))
    );

    // Cancel and resume without end: an experiment reopens 64 times at most.
    let long = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb],
                "config": {"irl_iterations": 200, "dqn_episodes": 10, "hidden": [16, 16]}}),
    )
    .json()["id"]
        .as_str()
        .unwrap()
        .to_owned();
    for _ in 0..64 {
        let cancel = post(
            &coordinator.url(&format!("/api/v1/experiments/{long}/cancel")),
            "application/json",
            b"",
        );
        assert_eq!(cancel.json()["status"], "cancelled");
        let resumed = post(
            &coordinator.url(&format!("/api/v1/experiments/{long}/resume")),
            "application/json",
            b"",
        );
        assert_eq!(resumed.status, 200, "{}", String::from_utf8_lossy(&resumed.body));
    }
    post(&coordinator.url(&format!("/api/v1/experiments/{long}/cancel")), "application/json", b"");
    let refused = post(
        &coordinator.url(&format!("/api/v1/experiments/{long}/resume")),
        "application/json",
        b"",
    );
    assert!(refused.problem(409).contains("resumed or extended 64 times"));
    let history = experiment(&long)["history"].as_array().unwrap().clone();
    assert_eq!(history.len(), 64);
    assert!(history.iter().all(|h| h["action"] == "resume" && h["status_before"] == "cancelled"));
    assert_eq!(delete(&coordinator.url(&format!("/api/v1/experiments/{long}"))).status, 204);

    // A sweep over one experiment: one run per point and seed, grouped by its method's role.
    let launched = post_json(
        &sweeps,
        &json!({"name": "methods", "experiment": {"method": "irl", "task": "climb",
                "demonstrations": [climb], "config": tiny(), "evaluation": {"cases": 2}},
                "grid": {"method": ["irl", "bc"], "dqn_episodes": [2]}, "seeds": [1, 2]}),
    );
    assert_eq!(launched.status, 201, "{}", String::from_utf8_lossy(&launched.body));
    let launched = launched.json();
    assert_eq!((launched["points"].as_u64(), launched["experiments"].as_u64()), (Some(2), Some(4)));
    let methods = launched["id"].as_str().unwrap().to_owned();
    let sweep = wait_sweep(&coordinator, &methods, Duration::from_secs(300));
    assert_eq!(sweep["status"], "succeeded", "{sweep}");
    let rows = sweep["rows"].as_array().unwrap();
    let roles: Vec<(u64, &str, &str)> = rows
        .iter()
        .map(|r| {
            (r["point"].as_u64().unwrap(), r["task"].as_str().unwrap(), r["role"].as_str().unwrap())
        })
        .collect();
    assert_eq!(
        roles,
        [
            (0, "climb", "demonstrator"),
            (0, "climb", "irl"),
            (1, "climb", "bc"),
            (1, "climb", "demonstrator")
        ],
        "{sweep}"
    );
    for row in rows.iter().filter(|r| r["role"] != "demonstrator") {
        assert_eq!(row["distance_ratio"]["n"], 2, "{row}");
    }
    for e in sweep["experiments"].as_array().unwrap() {
        let full = experiment(e["id"].as_str().unwrap());
        assert_eq!(full["task"], "climb");
        assert_eq!(full["method"], if e["point"] == 0 { "irl" } else { "bc" }, "{full}");
    }
    assert_eq!(delete(&format!("{sweeps}/{methods}")).status, 204);

    // A comparison of a sweep goes with its sweep; deleting the sweep takes it all.
    let point = small["comparisons"][0].as_str().unwrap();
    assert!(
        delete(&coordinator.url(&format!("/api/v1/comparisons/{point}")))
            .problem(409)
            .contains("delete the sweep")
    );
    assert_eq!(delete(&format!("{sweeps}/{small_id}")).status, 204);
    assert_eq!(get(&format!("{sweeps}/{small_id}")).status, 404);
    assert_eq!(get(&coordinator.url(&format!("/api/v1/comparisons/{point}"))).status, 404);
    assert_eq!(all_experiments(&coordinator).len(), 16, "the other sweep's runs are kept");
    assert_eq!(get(&format!("{sweeps}/{id}")).json()["tags"], json!(["grid-study"]));
    assert_no_stuck_states(&coordinator);
}

/// Extend and resume refuse what they cannot honour, saying why, and change nothing: a
/// converged experiment (t ≤ ε), one whose learner state and iteration policies went with
/// `--retention selected`, and a bad total.
#[test]
fn extend_refuses_a_converged_run_and_one_whose_learner_was_not_kept() {
    let _serial = serial();
    let database = Database::sqlite();
    let coordinator = Coordinator::start(
        &database,
        &Settings { extra: vec!["--retention".into(), "selected".into()], ..Settings::default() },
    );
    let _worker = coordinator.worker("refusals");
    let climb = upload_bundled(&coordinator, "climb");
    let experiments = coordinator.url("/api/v1/experiments");
    let launch = |config: Value| {
        let answer = post_json(
            &experiments,
            &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "config": config}),
        );
        assert_eq!(answer.status, 201, "{}", String::from_utf8_lossy(&answer.body));
        answer.json()["id"].as_str().unwrap().to_owned()
    };
    let mut converging = tiny();
    converging["epsilon"] = json!(1000.0);
    let converged = launch(converging);
    let kept_nothing = launch(tiny());
    for id in [&converged, &kept_nothing] {
        assert_eq!(
            wait_finished(&coordinator, id, Duration::from_secs(300))["status"],
            "succeeded"
        );
    }
    let extend = |id: &str, body: Value| {
        post_json(&coordinator.url(&format!("/api/v1/experiments/{id}/extend")), &body)
    };
    assert!(extend(&converged, json!({"irl_iterations": 5})).problem(409).contains("converged"));
    let detail = extend(&kept_nothing, json!({"irl_iterations": 5})).problem(409);
    assert!(detail.contains("--retention selected"), "{detail}");
    assert!(
        extend(&kept_nothing, json!({"irl_iterations": 100000}))
            .problem(422)
            .contains("irl_iterations")
    );
    assert_eq!(extend(&kept_nothing, json!({"iterations": 5})).status, 422);
    let after = get(&format!("{experiments}/{kept_nothing}")).json();
    assert_eq!(
        (after["status"].as_str(), after["history"].as_array().map(Vec::len)),
        (Some("succeeded"), Some(0))
    );
    assert_eq!(after["config"]["irl_iterations"], 2);
}

/// A small budget study: synthetic sets flown by the service (`POST /demonstrations/generate`,
/// a skill level), a sweep over `demonstration_episodes`, each run's chosen episodes in its
/// view (nested across budgets, as many as asked), the axis in the sweep's export, and
/// refusals that store nothing.
fn budget_study(database: &Database) {
    let coordinator = Coordinator::start(database, &Settings::default());
    let _workers = [coordinator.worker("budget-a"), coordinator.worker("budget-b")];
    let generate = coordinator.url("/api/v1/demonstrations/generate");
    let sets = coordinator.url("/api/v1/demonstrations");
    for (body, says) in [
        (json!({"task": "climb", "episodes": 0}), "episodes"),
        (json!({"task": "climb", "episodes": 501}), "episodes: 1 to 500"),
        (json!({"task": "climb", "episodes": 2, "skill": "ace"}), "skill"),
        (json!({"task": "climb", "episodes": 2, "demonstrator": {"divided": 1}}), "divided"),
        (
            json!({"task": "climb", "episodes": 2, "demonstrator": {"divided_attention": 2.0}}),
            "demonstrator.divided_attention must be 0 to 1",
        ),
        (json!({"task": "hover", "episodes": 2}), "task"),
        (json!({"task": "climb", "episodes": 2, "name": " "}), "name"),
    ] {
        let answer = post_json(&generate, &body);
        assert!(answer.status == 422 || answer.status == 400, "{body}: {}", answer.status);
        let detail = answer.json()["detail"].as_str().unwrap_or_default().to_owned();
        assert!(detail.contains(says), "{body}: {detail}");
    }
    assert!(get(&sets).json()["items"].as_array().unwrap().is_empty(), "nothing stored");

    let mut ids = BTreeMap::new();
    for task in ["combined", "fixed-altitude", "climb", "descend"] {
        let body = json!({"task": task, "episodes": 6, "seed": 11, "skill": "human"});
        let made = post_json(&generate, &body);
        assert_eq!(made.status, 201, "{}", String::from_utf8_lossy(&made.body));
        let made = made.json();
        assert_eq!(made["episodes"], 6, "{made}");
        assert_eq!(made["name"], format!("{task}-synthetic-human-seed11"));
        // The same request again makes the same set: stored once.
        let again = post_json(&generate, &body);
        assert_eq!((again.status, &again.json()["id"]), (200, &made["id"]));
        ids.insert(task, made["id"].as_str().unwrap().to_owned());
    }
    // Another skill level flies another set.
    let expert = post_json(
        &generate,
        &json!({"task": "climb", "episodes": 6, "seed": 11, "skill": "expert"}),
    );
    assert_eq!(expert.status, 201);
    assert_ne!(expert.json()["id"].as_str(), Some(ids["climb"].as_str()));

    let base = json!({
        "demonstrations": {"combined": [ids["combined"]], "climb": [ids["climb"]],
                           "descend": [ids["descend"]], "fixed-altitude": [ids["fixed-altitude"]]},
        "fusions": ["block"], "bc": true, "config": tiny(), "evaluation": {"cases": 1}});
    let sweeps = coordinator.url("/api/v1/sweeps");
    // A budget larger than a set is refused, naming the set; nothing is stored.
    let over = post_json(
        &sweeps,
        &json!({"comparison": base, "grid": {"demonstration_episodes": [2, 7]}, "seeds": [1]}),
    );
    let detail = over.problem(422);
    assert!(
        detail.contains("demonstration_episodes asks for 7 episodes")
            && detail.contains("which has 6"),
        "{detail}"
    );
    for (grid, says) in [
        (json!({"demonstration_episodes": [0]}), "demonstration_episodes"),
        (
            json!({"demonstration_episodes": ["two"]}),
            "demonstration_episodes must be a whole number",
        ),
        (json!({"demonstration_episodes": [{"hover": 2}]}), "demonstration_episodes"),
    ] {
        let answer = post_json(&sweeps, &json!({"comparison": base, "grid": grid, "seeds": [1]}));
        assert!(answer.status == 422 || answer.status == 400, "{grid}: {}", answer.status);
        let detail = answer.json()["detail"].as_str().unwrap_or_default().to_owned();
        assert!(detail.contains(says), "{grid}: {detail}");
    }
    assert!(get(&sweeps).json()["items"].as_array().unwrap().is_empty(), "no sweep stored");
    assert!(all_experiments(&coordinator).is_empty(), "no experiment stored");

    let launched = post_json(
        &sweeps,
        &json!({"name": "budget", "comparison": base,
                "grid": {"demonstration_episodes": [2, 4]}, "seeds": [3]}),
    );
    assert_eq!(launched.status, 201, "{}", String::from_utf8_lossy(&launched.body));
    let id = launched.json()["id"].as_str().unwrap().to_owned();
    let sweep = wait_sweep(&coordinator, &id, Duration::from_secs(600));
    assert_eq!(sweep["status"], "succeeded", "{sweep}");
    // Each run learned from as many episodes of each of its sets as its point asked, chosen
    // by its seed: the 2 of a set are among its 4.
    let mut chosen: BTreeMap<(String, String), BTreeMap<u64, Vec<u64>>> = BTreeMap::new();
    for experiment in all_experiments(&coordinator) {
        let view = get(&coordinator
            .url(&format!("/api/v1/experiments/{}", experiment["id"].as_str().unwrap())))
        .json();
        let budget = view["config"]["demonstration_episodes"].as_u64().expect("a budget");
        let subsets = view["demonstration_episodes"].as_object().expect("the chosen episodes");
        let named: Vec<&str> = view["demonstrations"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_str().unwrap())
            .collect();
        assert_eq!(subsets.len(), named.len(), "{view}");
        for (set, episodes) in subsets {
            let episodes: Vec<u64> =
                episodes.as_array().unwrap().iter().map(|e| e.as_u64().unwrap()).collect();
            assert_eq!(episodes.len() as u64, budget, "{view}");
            assert!(episodes.windows(2).all(|w| w[0] < w[1]) && episodes.iter().all(|e| *e < 6));
            chosen
                .entry((view["role"].as_str().unwrap().to_owned(), set.clone()))
                .or_default()
                .insert(budget, episodes);
        }
    }
    let roles: std::collections::BTreeSet<&str> =
        chosen.keys().map(|(role, _)| role.as_str()).collect();
    assert_eq!(roles.into_iter().collect::<Vec<_>>(), ["abs-block", "bc", "irl"]);
    for (key, by_budget) in &chosen {
        let (two, four) = (&by_budget[&2], &by_budget[&4]);
        assert!(two.iter().all(|e| four.contains(e)), "{key:?}: {two:?} within {four:?}");
    }
    let export = get(&coordinator.url(&format!("/api/v1/sweeps/{id}/export?format=csv")));
    assert_eq!(export.status, 200);
    let text = String::from_utf8_lossy(&export.body).into_owned();
    assert!(text.lines().next().unwrap().contains("demonstration_episodes"), "{text}");
    // The figure: the page shows it, one line per method against the budget.
    let page = String::from_utf8(get(&coordinator.url(&format!("/sweeps/{id}"))).body).unwrap();
    assert!(
        page.contains(&format!("/sweeps/{id}/charts/budget.svg?figure=distance_ratio")),
        "{page}"
    );
    let chart =
        get(&coordinator.url(&format!("/sweeps/{id}/charts/budget.svg?figure=radius_ratio")));
    assert_eq!((chart.status, chart.content_type.as_str()), (200, "image/svg+xml"));
    let svg = String::from_utf8(chart.body).unwrap();
    for role in ["irl (1 seeds)", "abs-block (1 seeds)", "bc (1 seeds)", "episodes of each set"] {
        assert!(svg.contains(role), "{role}: {svg}");
    }
    assert!(!svg.contains("demonstrator ("), "{svg}");
}

#[test]
fn a_budget_study_on_generated_sets_on_sqlite() {
    let _serial = serial();
    budget_study(&Database::sqlite());
}

#[test]
fn a_budget_study_on_generated_sets_on_postgres() {
    let _serial = serial();
    let Some(database) = Database::postgres() else { return };
    budget_study(&database);
}

#[test]
fn sweeps_group_extend_resume_and_delete_on_sqlite() {
    let _serial = serial();
    studies(&Database::sqlite());
}

#[test]
fn sweeps_group_extend_resume_and_delete_on_postgres() {
    let _serial = serial();
    let Some(database) = Database::postgres() else { return };
    studies(&database);
}
