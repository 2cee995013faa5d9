//! Browser tests: the coordinator's pages in real headless Chromium (Debian's `chromium` and
//! `chromium-driver`), driven over WebDriver. Screenshots of each page are kept under
//! `target/tmp/screenshots/`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::process::{Command, Stdio};
use std::time::Duration;

use base64::Engine as _;
use common::*;
use serde_json::{Value, json};

const CHROMIUM: &str = "/usr/bin/chromium";
const CHROMEDRIVER: &str = "/usr/bin/chromedriver";

/// A WebDriver session on a chromedriver process of its own.
struct Browser {
    _driver: Process,
    base: String,
    session: String,
    _profile: tempdir::Dir,
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

impl Browser {
    /// A headless Chromium, or `None` where it is not installed (outside CI only).
    fn start() -> Option<Browser> {
        if !std::path::Path::new(CHROMEDRIVER).exists() || !std::path::Path::new(CHROMIUM).exists()
        {
            assert!(
                std::env::var("CI").as_deref() != Ok("true"),
                "CI must install chromium and chromium-driver (see .ci/run)"
            );
            eprintln!("skipping: no {CHROMIUM} / {CHROMEDRIVER}");
            return None;
        }
        let port = free_port();
        let driver = Process::spawn(
            Command::new(CHROMEDRIVER).arg(format!("--port={port}")).stdout(Stdio::null()),
        );
        let base = format!("http://127.0.0.1:{port}");
        wait_for(Duration::from_secs(20), "chromedriver", || {
            agent()
                .get(&format!("{base}/status"))
                .call()
                .ok()
                .filter(|r| r.status() == 200)
                .map(|_| ())
        });
        let profile = tempdir::Dir::new("chromium");
        let capabilities = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": {"binary": CHROMIUM, "args": [
                "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--disable-quic", "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--window-size=1280,900",
                format!("--user-data-dir={}", profile.0.display()),
            ]}
        }}});
        let created = post_json(&format!("{base}/session"), &capabilities);
        assert_eq!(created.status, 200, "new session: {}", String::from_utf8_lossy(&created.body));
        let session = created.json()["value"]["sessionId"].as_str().unwrap().to_owned();
        Some(Browser { _driver: driver, base, session, _profile: profile })
    }

    fn command(&self, path: &str, body: &Value) -> Value {
        let answer = post_json(&format!("{}/session/{}/{path}", self.base, self.session), body);
        assert_eq!(answer.status, 200, "{path}: {}", String::from_utf8_lossy(&answer.body));
        answer.json()["value"].clone()
    }

    fn open(&self, url: &str) {
        self.command("url", &json!({"url": url}));
    }

    fn script(&self, script: &str) -> Value {
        self.command("execute/sync", &json!({"script": script, "args": []}))
    }

    fn text(&self, selector: &str) -> Option<String> {
        let value = self.script(&format!(
            "const e = document.querySelector({}); return e ? e.textContent : null;",
            json!(selector)
        ));
        value.as_str().map(str::to_owned)
    }

    /// The WebDriver id of the element `selector` finds.
    fn find(&self, selector: &str) -> String {
        let value = self.command("element", &json!({"using": "css selector", "value": selector}));
        value.as_object().unwrap().values().next().unwrap().as_str().unwrap().to_owned()
    }

    fn click(&self, selector: &str) {
        let element = self.find(selector);
        self.command(&format!("element/{element}/click"), &json!({}));
    }

    /// Clear a field and type `text` into it, as a user would.
    fn type_into(&self, selector: &str, text: &str) {
        let element = self.find(selector);
        self.command(&format!("element/{element}/clear"), &json!({}));
        if !text.is_empty() {
            self.command(&format!("element/{element}/value"), &json!({"text": text}));
        }
    }

    /// Wait for a `confirm()` dialog, then accept or dismiss it.
    fn answer_prompt(&self, accept: bool) {
        let url = format!("{}/session/{}/alert/text", self.base, self.session);
        wait_for(Duration::from_secs(10), "the confirmation dialog", || {
            (get(&url).status == 200).then_some(())
        });
        self.command(if accept { "alert/accept" } else { "alert/dismiss" }, &json!({}));
    }

    fn current_url(&self) -> String {
        let answer = get(&format!("{}/session/{}/url", self.base, self.session));
        answer.json()["value"].as_str().unwrap().to_owned()
    }

    /// Save a screenshot as a test artifact; returns its path.
    fn screenshot(&self, name: &str) -> std::path::PathBuf {
        let answer = get(&format!("{}/session/{}/screenshot", self.base, self.session));
        let png = base64::engine::general_purpose::STANDARD
            .decode(answer.json()["value"].as_str().unwrap())
            .unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let directory = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("screenshots");
        std::fs::create_dir_all(&directory).unwrap();
        let path = directory.join(format!("{name}.png"));
        std::fs::write(&path, png).unwrap();
        path
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = agent().delete(&format!("{}/session/{}", self.base, self.session)).call();
    }
}

#[test]
fn the_overview_shows_progress_as_it_happens_without_a_reload() {
    let _serial = serial();
    let Some(browser) = Browser::start() else { return };
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    browser.open(&coordinator.url("/"));
    wait_for(Duration::from_secs(20), "the live stream", || {
        (browser.text("#live").as_deref() == Some("live")).then_some(())
    });
    assert!(browser.text("#experiments .empty").unwrap().contains("No experiments yet"));
    browser.screenshot("overview-empty");
    // Mark this page; a reload would lose the mark.
    browser.script("window.absMark = 'still here';");

    let launched = post_json(
        &coordinator.url("/api/v1/experiments"),
        &json!({"method": "irl", "task": "climb", "demonstrations": [climb], "name": "live-climb",
                "config": {"irl_iterations": 4, "dqn_episodes": 20, "monte_carlo_episodes": 2, "hidden": [32, 32]},
                "evaluation": {"cases": 1}}),
    );
    let id = launched.json()["id"].as_str().unwrap().to_owned();
    let row = format!("#experiment-{id}");
    // The row appears from the `created` event, before any worker runs.
    wait_for(Duration::from_secs(20), "the new row", || {
        browser
            .text(&format!("{row} [data-field=name]"))
            .filter(|name| name == "live-climb")
            .map(|_| ())
    });
    assert_eq!(browser.text(&format!("{row} [data-field=status]")).as_deref(), Some("pending"));
    let _worker = coordinator.worker("browser-worker");
    let mut seen = std::collections::BTreeSet::new();
    wait_for(Duration::from_secs(120), "the experiment to finish on the page", || {
        if let Some(iteration) = browser.text(&format!("{row} [data-field=iteration]")) {
            seen.insert(iteration);
        }
        (browser.text(&format!("{row} [data-field=status]")).as_deref() == Some("succeeded"))
            .then_some(())
    });
    assert!(seen.contains("4 / 4"), "the iteration count reached the end: {seen:?}");
    assert!(seen.len() >= 2, "the page showed progress along the way: {seen:?}");
    let t = browser.text(&format!("{row} [data-field=t]")).unwrap();
    let stored = get(&coordinator.url(&format!("/api/v1/experiments/{id}"))).json();
    let last_t = stored["iterations"].as_array().unwrap().last().unwrap()["t"].as_f64().unwrap();
    assert_eq!(t, format!("{last_t:.3}"), "the page shows the stored t");
    assert_eq!(browser.script("return window.absMark;"), json!("still here"), "no reload");
    browser.screenshot("overview-live");
}

#[test]
fn a_comparison_launched_from_the_form_shows_progress_and_its_tables() {
    let _serial = serial();
    let Some(browser) = Browser::start() else { return };
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    for task in ["fixed-altitude", "climb", "descend", "combined"] {
        upload_bundled(&coordinator, task);
    }
    browser.open(&coordinator.url("/launch"));
    assert!(
        browser.text("pre.defaults").unwrap().contains("\"irl_iterations\": 50"),
        "the defaults are shown"
    );
    browser.screenshot("launch");
    // A mistake first: no seeds. The API's problem is shown on the page, nothing is launched.
    browser.type_into("input[name=seeds]", "");
    browser.click("#launch button");
    let error = wait_for(Duration::from_secs(20), "the inline error", || {
        browser.text("#errors").filter(|text| !text.is_empty())
    });
    assert!(error.contains("seeds"), "{error}");
    browser.screenshot("launch-error");
    assert_eq!(
        get(&coordinator.url("/api/v1/experiments")).json()["items"].as_array().unwrap().len(),
        0
    );

    browser.type_into("input[name=seeds]", "4, 5");
    browser.type_into("input[name=irl_iterations]", "3");
    browser.type_into("input[name=dqn_episodes]", "3");
    browser.type_into("input[name=hidden]", "16, 16");
    browser.type_into("input[name=monte_carlo_episodes]", "2");
    browser.type_into("input[name=cases]", "1");
    browser.click("input[name=bc]");
    browser.click("#launch button");
    let url = wait_for(Duration::from_secs(20), "the comparison page", || {
        Some(browser.current_url()).filter(|url| url.contains("/comparisons/"))
    });
    wait_for(Duration::from_secs(20), "the live stream", || {
        (browser.text("#live").as_deref() == Some("live")).then_some(())
    });
    browser.script("window.absMark = 'still here';");
    let statuses = browser.script("return Array.from(document.querySelectorAll('#members [data-field=status]')).map(e => e.textContent);");
    assert_eq!(statuses, json!(vec!["pending"; 8]), "nothing runs before a worker comes");
    let _worker = coordinator.worker("form-worker");
    let rows = wait_for(Duration::from_secs(180), "Table III on the page", || {
        let rows = browser.script("return Array.from(document.querySelectorAll('#table3 tbody tr')).map(r => r.cells[1].textContent);");
        (rows.as_array().unwrap().len() == 5).then_some(rows)
    });
    for agent in ["demonstrator", "composite IRL", "ABS (mean fusion)", "ABS (block fusion)", "BC"]
    {
        assert!(rows.as_array().unwrap().iter().any(|r| r == agent), "{agent} in {rows}");
    }
    wait_for(Duration::from_secs(60), "the comparison to succeed on the page", || {
        (browser.text("#comparison-status").as_deref() == Some("succeeded")).then_some(())
    });
    let statuses = browser.script("return Array.from(document.querySelectorAll('#members [data-field=status]')).map(e => e.textContent);");
    assert_eq!(statuses, json!(vec!["succeeded"; 8]));
    // The table across the two seeds: every agent of Table III, a column per seed.
    let across = wait_for(Duration::from_secs(20), "the table across seeds", || {
        let rows = browser.script("return Array.from(document.querySelectorAll('#across tbody tr')).map(r => Array.from(r.cells).map(c => c.textContent));");
        (rows.as_array().unwrap().len() == 5).then_some(rows)
    });
    let heads = browser.script(
        "return Array.from(document.querySelectorAll('#across thead th')).map(c => c.textContent);",
    );
    assert_eq!(
        heads.as_array().unwrap()[5..],
        [json!("lost on > 1%"), json!("seed 4"), json!("seed 5")],
        "{heads}"
    );
    let demonstrator = across.as_array().unwrap().iter().find(|r| r[1] == "demonstrator").unwrap();
    assert!(demonstrator[5].as_str().unwrap().ends_with(" of 2"), "{demonstrator}");
    assert!(demonstrator[6].as_str().unwrap().starts_with("1.00× / 1.00×"), "{demonstrator}");
    assert_eq!(browser.script("return window.absMark;"), json!("still here"), "no reload");
    assert_eq!(browser.current_url(), url);
    // Error bars and the trajectories side by side, drawn by the server.
    wait_for(Duration::from_secs(20), "the comparison's charts", || {
        let sizes = browser.script("return Array.from(document.querySelectorAll('img.chart')).map(i => i.complete ? i.naturalWidth : 0);");
        (sizes.as_array().unwrap().len() == 3
            && sizes.as_array().unwrap().iter().all(|w| w.as_u64().unwrap_or(0) > 0))
        .then_some(())
    });
    let id = url.rsplit('/').next().unwrap();
    let trajectories = String::from_utf8(
        get(&coordinator.url(&format!("/comparisons/{id}/charts/trajectories.svg"))).body,
    )
    .unwrap();
    for agent in ["demonstrator", "IRL", "ABS (mean)", "ABS (block)", "BC"] {
        assert!(trajectories.contains(agent), "the trajectory panels include {agent}");
    }
    browser.screenshot("comparison");
    browser.open(&coordinator.url("/workers"));
    assert!(browser.text("#worker-list").unwrap().contains("form-worker"));
    browser.screenshot("workers");
}

#[test]
fn a_sweep_launched_from_the_form_sorts_compares_and_draws_its_charts() {
    let _serial = serial();
    let Some(browser) = Browser::start() else { return };
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    for task in ["fixed-altitude", "climb", "descend", "combined"] {
        upload_bundled(&coordinator, task);
    }
    let _workers = [coordinator.worker("sweep-a"), coordinator.worker("sweep-b")];
    browser.open(&coordinator.url("/sweeps/new"));
    let spec = browser.script("return document.querySelector('textarea[name=spec]').value;");
    let mut spec: Value = serde_json::from_str(spec.as_str().unwrap()).unwrap();
    spec["comparison"]["config"] = json!({"irl_iterations": 1, "dqn_episodes": 2,
        "monte_carlo_episodes": 2, "hidden": [16, 16]});
    spec["comparison"]["evaluation"] = json!({"cases": 1});
    spec["grid"] = json!({"dqn_episodes": [2, 3]});
    spec["seeds"] = json!([1, 2]);
    browser.script(&format!(
        "document.querySelector('textarea[name=spec]').value = {};",
        serde_json::to_string(&spec.to_string()).unwrap()
    ));
    browser.click("#sweep-launch button");
    let url = wait_for(Duration::from_secs(20), "the sweep page", || {
        Some(browser.current_url()).filter(|url| url.contains("/sweeps/") && !url.ends_with("/new"))
    });
    let id = url.rsplit('/').next().unwrap().to_owned();
    wait_for(Duration::from_secs(600), "the sweep to finish", || {
        let view = get(&coordinator.url(&format!("/api/v1/sweeps/{id}"))).json();
        let done = view["counts"]["succeeded"] == 8
            && view["rows"].as_array().is_some_and(|rows| rows.len() == 6);
        done.then_some(())
    });
    browser.open(&url);
    let column = |index: usize| {
        browser.script(&format!(
            "return Array.from(document.querySelectorAll('#grouped tbody tr.group')).map(r => r.cells[{index}].dataset.value);"
        ))
    };
    assert_eq!(column(0).as_array().unwrap().len(), 6);
    // Sort by the distance ratio (the sixth column: point, one axis, task, role, seeds, ratio).
    browser.click("#grouped thead th:nth-child(6)");
    let ratios: Vec<f64> = column(5)
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|v| v.as_str().and_then(|s| s.parse().ok()))
        .collect();
    assert_eq!(ratios.len(), 6, "every row has a ratio (the demonstrator's is 1)");
    assert!(ratios.windows(2).all(|w| w[0] <= w[1]), "ascending: {ratios:?}");
    browser.click("#grouped thead th:nth-child(6)");
    let descending: Vec<f64> = column(5)
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|v| v.as_str().and_then(|s| s.parse().ok()))
        .collect();
    assert!(descending.windows(2).all(|w| w[0] >= w[1]), "descending: {descending:?}");
    // Each seed's values a click away.
    browser.click("#grouped tbody tr.group details summary");
    let seeds = browser.script(
        "return document.querySelector('#grouped details[open] table.seeds tbody').rows.length;",
    );
    assert!(seeds.as_u64().unwrap() >= 1, "{seeds}");
    wait_for(Duration::from_secs(20), "the sweep's charts", || {
        let sizes = browser.script("return Array.from(document.querySelectorAll('img.chart')).map(i => i.complete ? i.naturalWidth : 0);");
        (sizes.as_array().unwrap().len() == 2
            && sizes.as_array().unwrap().iter().all(|w| w.as_u64().unwrap_or(0) > 0))
        .then_some(())
    });
    browser.screenshot("sweep");
    // Two runs compared: pick two of the list and see what differs.
    browser.script("const b = document.querySelector('#compare select[name=b]'); b.selectedIndex = b.options.length - 1;");
    browser.click("#compare button");
    wait_for(Duration::from_secs(20), "the comparison of two runs", || {
        Some(browser.current_url()).filter(|url| url.contains("/compare?"))
    });
    let diff = browser.text("#diff").unwrap();
    assert!(diff.contains("dqn_episodes") || diff.contains("method"), "{diff}");
    wait_for(Duration::from_secs(20), "the overlaid curves", || {
        let sizes = browser.script("return Array.from(document.querySelectorAll('img.chart')).map(i => i.complete ? i.naturalWidth : 0);");
        (sizes.as_array().unwrap().len() == 2
            && sizes.as_array().unwrap().iter().all(|w| w.as_u64().unwrap_or(0) > 0))
        .then_some(())
    });
    browser.screenshot("compare");
}

#[test]
fn the_experiment_page_follows_its_iterations_and_cancels() {
    let _serial = serial();
    let Some(browser) = Browser::start() else { return };
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    let launch = |iterations: u64, episodes: u64| {
        let launched = post_json(
            &coordinator.url("/api/v1/experiments"),
            &json!({"method": "irl", "task": "climb", "demonstrations": [climb],
                    "config": {"irl_iterations": iterations, "dqn_episodes": episodes, "monte_carlo_episodes": 2, "hidden": [32, 32]},
                    "evaluation": {"cases": 1}}),
        );
        launched.json()["id"].as_str().unwrap().to_owned()
    };
    let id = launch(3, 10);
    browser.open(&coordinator.url(&format!("/experiments/{id}")));
    wait_for(Duration::from_secs(20), "the live stream", || {
        (browser.text("#live").as_deref() == Some("live")).then_some(())
    });
    assert_eq!(browser.text("#status").as_deref(), Some("pending"));
    browser.script("window.absMark = 'still here';");
    let worker = coordinator.worker("page-worker");
    wait_for(Duration::from_secs(120), "the experiment to finish on the page", || {
        (browser.text("#status").as_deref() == Some("succeeded")).then_some(())
    });
    let rows = browser.script("return document.querySelectorAll('#iterations tbody tr').length;");
    assert_eq!(rows, json!(4), "π⁽⁰⁾ and three iterations, appended live");
    // The convergence paragraph, written live from the events, says what the server writes.
    let live = browser.text("#convergence").unwrap_or_default();
    assert!(live.contains("of 3 iterations kept the UGVs in view"), "{live}");
    let cells = browser.script("return document.querySelector('#iteration-3').children.length;");
    assert_eq!(cells, json!(6), "iteration, t, distance, in view, seconds, return");
    wait_for(Duration::from_secs(20), "the policy link and evaluation", || {
        let shown = browser.script("return !document.querySelector('#policy').hidden;");
        (shown == json!(true)
            && browser.text("#evaluation").is_some_and(|t| t.contains("distance error")))
        .then_some(())
    });
    let charts = wait_for(Duration::from_secs(20), "the charts", || {
        let sizes = browser.script("return Array.from(document.querySelectorAll('img.chart')).map(i => i.complete ? i.naturalWidth : 0);");
        sizes.as_array().unwrap().iter().all(|w| w.as_u64().unwrap_or(0) > 0).then_some(sizes)
    });
    assert_eq!(charts.as_array().unwrap().len(), 4);
    let svg = get(&coordinator.url(&format!("/experiments/{id}/charts/t.svg")));
    assert_eq!(svg.content_type, "image/svg+xml");
    assert!(String::from_utf8(svg.body).unwrap().contains("<polyline"));
    assert_eq!(browser.script("return window.absMark;"), json!("still here"), "no reload");
    browser.screenshot("experiment");
    browser.open(&coordinator.url(&format!("/experiments/{id}")));
    assert_eq!(browser.text("#convergence").unwrap_or_default(), live, "live and served agree");
    drop(worker);

    // Cancel from the page.
    let slow = launch(6, 60);
    let _worker = coordinator.worker("page-worker-2");
    browser.open(&coordinator.url(&format!("/experiments/{slow}")));
    wait_for(Duration::from_secs(60), "the slow experiment to run", || {
        (browser.text("#status").as_deref() == Some("running")).then_some(())
    });
    browser.click("#cancel");
    wait_for(Duration::from_secs(20), "the cancel", || {
        (browser.text("#status").as_deref() == Some("cancelled")).then_some(())
    });
    assert_eq!(
        get(&coordinator.url(&format!("/api/v1/experiments/{slow}"))).json()["status"],
        "cancelled"
    );
    browser.screenshot("experiment-cancelled");

    // Delete from the page: it asks first; dismissed, nothing happens; accepted, the
    // experiment is gone and the page goes back to the overview.
    wait_for(Duration::from_secs(20), "the delete button", || {
        (browser.script("return document.querySelector('#delete').disabled;") == json!(false))
            .then_some(())
    });
    browser.click("#delete");
    browser.answer_prompt(false);
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(get(&coordinator.url(&format!("/api/v1/experiments/{slow}"))).status, 200);
    browser.click("#delete");
    browser.answer_prompt(true);
    wait_for(Duration::from_secs(20), "the overview after the delete", || {
        (browser.current_url() == coordinator.url("/")).then_some(())
    });
    assert_eq!(get(&coordinator.url(&format!("/api/v1/experiments/{slow}"))).status, 404);
    // A page of an experiment still running offers no delete.
    let running = launch(6, 60);
    browser.open(&coordinator.url(&format!("/experiments/{running}")));
    assert_eq!(browser.script("return document.querySelector('#delete').disabled;"), json!(true));
}

#[test]
fn demonstrations_upload_with_their_errors_shown_and_replay_in_the_camera_view() {
    let _serial = serial();
    let Some(browser) = Browser::start() else { return };
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    let climb = upload_bundled(&coordinator, "climb");
    let files = tempdir::Dir::new("uploads");
    browser.open(&coordinator.url("/demonstrations"));
    assert!(browser.text(&format!("#demonstration-{climb}")).unwrap().contains("climb-synthetic"));

    // A CSV whose second step takes an action climb does not have.
    let bad = files.0.join("bad-climb.csv");
    std::fs::write(&bad, "episode,step,ra_i,ra_a,action\n0,0,90,91,0\n0,1,90,91,7\n").unwrap();
    browser.script("document.querySelector('select[name=task]').value = 'climb';");
    browser.type_into("input[name=file]", bad.to_str().unwrap());
    browser.click("#upload button");
    let error = wait_for(Duration::from_secs(20), "the upload error", || {
        browser.text("#upload-errors").filter(|t| {
            !t.is_empty()
                && browser.script("return !document.querySelector('#upload-errors').hidden;")
                    == json!(true)
        })
    });
    assert!(error.contains("bad-climb.csv") && error.contains("step 1"), "{error}");
    browser.screenshot("demonstrations-error");
    assert_eq!(
        get(&coordinator.url("/api/v1/demonstrations")).json()["items"].as_array().unwrap().len(),
        1
    );

    // A good one, in NPZ.
    let set = abs_core::demonstration::read(
        abs_core::demonstration::Format::Json,
        &std::fs::read(format!("{}/../data/descend.json", env!("CARGO_MANIFEST_DIR"))).unwrap(),
        &Default::default(),
    )
    .unwrap();
    let good = files.0.join("descend-small.npz");
    std::fs::write(
        &good,
        abs_core::demonstration::write(abs_core::demonstration::Format::Npz, &set).unwrap(),
    )
    .unwrap();
    browser.script("document.querySelector('select[name=task]').value = 'descend';");
    browser.type_into("input[name=file]", good.to_str().unwrap());
    browser.click("#upload button");
    let done = wait_for(Duration::from_secs(20), "the upload", || {
        browser.text("#upload-done").filter(|t| !t.is_empty())
    });
    assert!(done.contains("descend-small") && done.contains("24 episodes"), "{done}");
    let listed = get(&coordinator.url("/api/v1/demonstrations")).json();
    let items = listed["items"].as_array().unwrap();
    assert_eq!(items.len(), 2);
    let id = items[1]["id"].as_str().unwrap();
    assert!(browser.text(&format!("#demonstration-{id}")).unwrap().contains("descend"));
    browser.screenshot("demonstrations");
    // Every row offers the set in each download format: the row the page drew and the one the
    // upload added alike, each link a real download of that format.
    for set in [climb.as_str(), id] {
        let links = browser.script(&format!(
            "return [...document.querySelectorAll('#demonstration-{set} td.downloads a')]\
             .map(a => a.getAttribute('href'));"
        ));
        let links: Vec<&str> =
            links.as_array().unwrap().iter().map(|l| l.as_str().unwrap()).collect();
        assert_eq!(links.len(), 5, "{links:?}");
        for (link, (format, content_type)) in links.iter().zip([
            ("json", "application/json"),
            ("csv", "text/csv"),
            ("npz", "application/octet-stream"),
            ("imitation", "application/x-tar"),
            ("minari", "application/x-tar"),
        ]) {
            assert_eq!(*link, format!("/api/v1/demonstrations/{set}/episodes?format={format}"));
            let answer = get(&coordinator.url(link));
            assert_eq!(
                (answer.status, answer.content_type.as_str()),
                (200, content_type),
                "{link}"
            );
            assert!(!answer.body.is_empty());
        }
    }

    browser.open(&coordinator.url(&format!("/demonstrations/{climb}/replay")));
    let first = wait_for(Duration::from_secs(20), "the replay", || {
        browser.text("#frame").filter(|t| t.starts_with("step"))
    });
    let later = wait_for(Duration::from_secs(20), "the replay to move on", || {
        browser.text("#frame").filter(|t| *t != first)
    });
    let episodes =
        get(&coordinator.url(&format!("/api/v1/demonstrations/{climb}/episodes"))).json();
    let frames = episodes["episodes"][0]["camera"].as_array().unwrap().len();
    assert!(later.ends_with(&format!("/ {frames}")), "{later} of {frames} frames");
    browser.screenshot("replay");
}

impl Browser {
    /// Hold `key` down for `millis`, through WebDriver's actions (real key events).
    fn hold_key(&self, key: &str, millis: u64) {
        self.command(
            "actions",
            &json!({"actions": [{"type": "key", "id": "keyboard", "actions": [
                {"type": "keyDown", "value": key}, {"type": "pause", "duration": millis}, {"type": "keyUp", "value": key}
            ]}]}),
        );
    }

    fn press_key(&self, key: &str) {
        self.hold_key(key, 10);
    }

    /// Radius of the UGV group at each step of the episode so far.
    fn radii(&self) -> std::collections::BTreeMap<u64, f64> {
        let history = self.script("return window.teleopHistory;");
        history
            .as_array()
            .unwrap()
            .iter()
            .map(|f| (f["step"].as_u64().unwrap(), f["radius"].as_f64().unwrap()))
            .collect()
    }
}

#[test]
fn teleop_keys_change_the_camera_view_and_a_recorded_episode_is_saved() {
    let _serial = serial();
    let Some(browser) = Browser::start() else { return };
    let database = Database::sqlite();
    let coordinator = Coordinator::start(&database, &Settings::default());
    browser.open(&coordinator.url("/teleop?speed=20&seed=5"));
    browser.script("document.querySelector('#task').value = 'climb';");
    let horizon = abs_core::Task::Climb.horizon() as u64;

    // Two episodes of the same world: one flown hands-off, one with W (climb) held.
    let fly = |key: Option<&str>| {
        browser.click("#start");
        wait_for(Duration::from_secs(20), "frames", || (browser.radii().len() > 2).then_some(()));
        if let Some(key) = key {
            browser.hold_key(key, 1500);
        }
        wait_for(Duration::from_secs(30), "step 40", || {
            (browser.radii().keys().max().copied().unwrap_or(0) >= 40).then_some(())
        });
        browser.radii()
    };
    let still = fly(None);
    let climbing = fly(Some("w"));
    assert!(
        climbing[&40] < still[&40] - 1.0,
        "climbing makes the group look smaller: {} vs {}",
        climbing[&40],
        still[&40]
    );
    browser.screenshot("teleop");

    // Record a whole episode (R toggles recording), then save it from the page.
    browser.click("#start");
    wait_for(Duration::from_secs(20), "frames", || (!browser.radii().is_empty()).then_some(()));
    browser.click("#camera");
    browser.press_key("r");
    wait_for(Duration::from_secs(30), "the episode's end", || {
        browser.text("#status").filter(|s| s.contains("episode over")).map(|_| ())
    });
    let recorded: u64 = browser
        .script("return document.querySelector('#status').dataset.recordedSteps;")
        .as_str()
        .unwrap()
        .parse()
        .unwrap();
    assert!(recorded > 0 && recorded <= horizon, "{recorded} steps recorded");
    browser.type_into("#name", "teleop-climb");
    browser.click("#save");
    let saved = wait_for(Duration::from_secs(20), "the save", || {
        browser
            .script("return document.querySelector('#status').dataset.saved ?? null;")
            .as_str()
            .map(str::to_owned)
    });
    let listed = get(&coordinator.url("/api/v1/demonstrations")).json();
    let set = listed["items"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["id"] == saved.as_str())
        .expect("the saved set is listed")
        .clone();
    assert_eq!(set["task"], "climb");
    assert_eq!(set["name"], "teleop-climb");
    assert_eq!(set["source"], "teleop");
    assert_eq!(set["steps"].as_u64().unwrap(), recorded);
    assert_eq!(set["episodes"], 1);
    browser.screenshot("teleop-saved");
}
