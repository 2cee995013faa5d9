//! The service benchmarks: `abs bench service` (a batch of small experiments through the
//! embedded coordinator with 1 and N local workers) and `abs bench dashboard` (the overview's
//! server time and the delay of iteration events).

use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use tokio_util::sync::CancellationToken;

use crate::coordinator::Settings;
use crate::http::DEFAULT_BODY_LIMIT;
use crate::service::{Coordinator, CoordinatorOptions, load_bundled};

/// An embedded coordinator for the benchmarks: SQLite in a temporary directory, the bundled
/// sets loaded, local workers on demand.
struct BenchCoordinator {
    coordinator: Coordinator,
    directory: PathBuf,
    shutdown: CancellationToken,
    climb: i64,
}

impl BenchCoordinator {
    async fn start(tag: &str) -> Result<BenchCoordinator> {
        let directory =
            std::env::temp_dir().join(format!("abs-bench-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&directory);
        std::fs::create_dir_all(&directory)?;
        let shutdown = CancellationToken::new();
        let options = CoordinatorOptions {
            database_url: format!("sqlite://{}", directory.join("abs.db").display()),
            http: ([127, 0, 0, 1], 0).into(),
            grpc: ([127, 0, 0, 1], 0).into(),
            api_token: None,
            worker_token: None,
            allow_insecure: false,
            settings: Settings::default(),
            body_limit: DEFAULT_BODY_LIMIT,
            public_urls: Vec::new(),
            allowed_origins: Vec::new(),
            teleop_sessions: crate::http::DEFAULT_TELEOP_SESSIONS,
            event_streams: crate::http::DEFAULT_EVENT_STREAMS,
            event_streams_per_client: crate::http::streams::DEFAULT_PER_CLIENT,
            tls: None,
            client_rate: 0,
            state_dir: None,
            inline_state_bytes: crate::coordinator::store::INLINE_STATE_BYTES,
        };
        let coordinator = Coordinator::start(&options).await?;
        load_bundled(&coordinator.engine).await?;
        let climb = coordinator
            .engine
            .store()
            .list_demonstrations(0, 10)
            .await?
            .into_iter()
            .find(|row| row.task == "climb")
            .context("the bundled climb set")?
            .id
            .parse()?;
        Ok(BenchCoordinator { coordinator, directory, shutdown, climb })
    }

    /// A local worker over loopback gRPC.
    fn worker(&self, id: String) -> tokio::task::JoinHandle<Result<()>> {
        tokio::spawn(abs_worker::run(abs_worker::Options {
            coordinators: vec![format!("http://{}", self.coordinator.grpc)],
            token: None,
            tls_ca: None,
            jobs: 1,
            id: Some(id),
            shutdown: self.shutdown.clone(),
        }))
    }

    /// Launch an IRL experiment on the bundled climb set.
    async fn launch(
        &self,
        name: String,
        seed: u64,
        iterations: usize,
        episodes: usize,
    ) -> Result<i64> {
        let launch = crate::coordinator::Launch {
            name,
            method: abs_core::experiment::Method::Irl,
            task: abs_core::Task::Climb,
            demonstrations: vec![self.climb],
            seed,
            config: abs_core::experiment::ExperimentConfig {
                irl_iterations: Some(iterations),
                dqn_episodes: Some(episodes),
                ..Default::default()
            },
            cases: abs_core::evaluation::test_cases(abs_core::Task::Climb, 1, 1),
        };
        self.coordinator.engine.launch(launch).await.map_err(|e| anyhow::anyhow!("{e}"))
    }

    /// Stop the workers (awaited) and the coordinator, and remove the directory.
    async fn stop(self, workers: Vec<tokio::task::JoinHandle<Result<()>>>) -> Result<()> {
        self.shutdown.cancel();
        for worker in workers {
            worker.await??;
        }
        self.coordinator.stop().await?;
        let _ = std::fs::remove_dir_all(&self.directory);
        Ok(())
    }
}

/// `abs bench service`: a batch of small independent experiments through the embedded
/// coordinator (SQLite in a temporary directory) with 1 and then `workers` local workers over
/// loopback gRPC; prints the wall time of each, the speed-up, and the coordinator's own time per
/// dispatched job.
pub async fn bench_service(
    experiments: usize,
    workers: usize,
    iterations: usize,
    episodes: usize,
) -> Result<()> {
    use std::io::Write;
    let mut results = Vec::new();
    let counts: Vec<usize> = if workers > 1 { vec![1, workers] } else { vec![1] };
    for &count in &counts {
        let bench = BenchCoordinator::start(&format!("service-{count}")).await?;
        let handles: Vec<_> =
            (0..count).map(|index| bench.worker(format!("bench-{}", index + 1))).collect();
        let coordinator = &bench.coordinator;
        let mut events = coordinator.engine.subscribe();
        let started = std::time::Instant::now();
        let mut ids = Vec::new();
        for seed in 0..experiments {
            ids.push(
                bench
                    .launch(format!("bench-{seed}"), seed as u64 + 1, iterations, episodes)
                    .await?,
            );
        }
        // Wait on the engine's events rather than polling the store, which would compete with
        // the workers for the cores.
        let mut finished = std::collections::BTreeSet::new();
        while finished.len() < ids.len() {
            match events.recv().await {
                Ok(event) if event.kind == "succeeded" => {
                    finished.insert(event.experiment_id);
                }
                Ok(event) if event.kind == "failed" || event.kind == "cancelled" => {
                    bail!(
                        "benchmark experiment {:?} {}: {}",
                        event.experiment_id,
                        event.kind,
                        event.data
                    )
                }
                Ok(_) => {}
                Err(error) => bail!("lost the engine's events: {error}"),
            }
        }
        let seconds = started.elapsed().as_secs_f64();
        let counters = &coordinator.engine.counters;
        let jobs = counters.completions.load(Ordering::Relaxed).max(1);
        let coordinator_ms = (counters.claim_micros.load(Ordering::Relaxed)
            + counters.completion_micros.load(Ordering::Relaxed))
            as f64
            / 1000.0
            / jobs as f64;
        bench.stop(handles).await?;
        let mut out = std::io::stdout().lock();
        writeln!(
            out,
            "{}",
            serde_json::json!({
                "name": format!("service/batch-{experiments}/workers-{count}"),
                "per_second": experiments as f64 / seconds,
                "seconds": seconds,
                "jobs": jobs,
                "coordinator_ms_per_job": coordinator_ms,
            })
        )?;
        results.push(seconds);
    }
    if results.len() == 2 {
        let mut out = std::io::stdout().lock();
        writeln!(
            out,
            "{}",
            serde_json::json!({"name": format!("service/speedup-{workers}-workers"), "ratio": results[0] / results[1]})
        )?;
    }
    Ok(())
}

/// `abs bench dashboard`: the overview's server time with `experiments` experiments stored, and
/// how long an iteration's event takes from its transaction to a client of the SSE stream.
pub async fn bench_dashboard(experiments: usize, repeats: usize) -> Result<()> {
    use std::io::Write;
    use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
    let bench = BenchCoordinator::start("dashboard").await?;
    let coordinator = &bench.coordinator;
    for seed in 0..experiments {
        bench.launch(format!("dashboard-{seed}"), seed as u64 + 1, 50, 20).await?;
    }
    // The overview, over HTTP, as a browser asks for it.
    let mut times = Vec::new();
    for _ in 0..repeats.max(1) {
        let mut stream = tokio::net::TcpStream::connect(coordinator.http).await?;
        let started = std::time::Instant::now();
        stream
            .write_all(
                format!(
                    "GET / HTTP/1.1\r\nHost: {}\r\nConnection: close\r\n\r\n",
                    coordinator.http
                )
                .as_bytes(),
            )
            .await?;
        let mut body = Vec::new();
        tokio::io::AsyncReadExt::read_to_end(&mut stream, &mut body).await?;
        times.push(started.elapsed().as_secs_f64() * 1000.0);
        if !String::from_utf8_lossy(&body).contains("ABS experiments") {
            bail!("the overview did not render");
        }
    }
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    // The stream: one small experiment run by a local worker while a client listens.
    let mut stream = tokio::net::TcpStream::connect(coordinator.http).await?;
    stream
        .write_all(
            format!(
                "GET /api/v1/events HTTP/1.1\r\nHost: {}\r\nAccept: text/event-stream\r\n\r\n",
                coordinator.http
            )
            .as_bytes(),
        )
        .await?;
    let mut lines = BufReader::new(stream).lines();
    let worker = bench.worker("dashboard-bench".into());
    // The stored experiments are queued first; cancel them so the worker takes the new one.
    for id in 1..=experiments as i64 {
        coordinator.engine.cancel(id).await.map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    let target =
        bench.launch(format!("dashboard-{experiments}"), experiments as u64 + 1, 5, 20).await?;
    let target_id = target.to_string();
    let mut latencies = Vec::new();
    while latencies.len() < 6 {
        let Some(line) =
            tokio::time::timeout(Duration::from_secs(120), lines.next_line()).await??
        else {
            bail!("the event stream ended");
        };
        let Some(data) = line.strip_prefix("data: ") else { continue };
        let event: serde_json::Value = serde_json::from_str(data)?;
        if event["kind"] == "iteration" && event["experiment"].as_str() == Some(target_id.as_str())
        {
            let recorded = event["data"]["recorded_at"].as_i64().unwrap_or(0);
            latencies.push((crate::coordinator::store::now_ms() - recorded) as f64);
        }
    }
    drop(lines);
    bench.stop(vec![worker]).await?;
    let mut out = std::io::stdout().lock();
    writeln!(
        out,
        "{}",
        serde_json::json!({"name": format!("dashboard/overview/{experiments}-experiments"),
                           "median_ms": median, "max_ms": times[times.len() - 1], "repeats": times.len()})
    )?;
    let worst = latencies.iter().copied().fold(0.0f64, f64::max);
    let mean = latencies.iter().sum::<f64>() / latencies.len() as f64;
    writeln!(
        out,
        "{}",
        serde_json::json!({"name": "dashboard/iteration-event-latency", "mean_ms": mean, "max_ms": worst, "events": latencies.len()})
    )?;
    Ok(())
}

/// `abs bench sweep`: the sweep page's server time over HTTP with a sweep of `grid` × `grid`
/// points × `seeds` seeds stored (a comparison of composite IRL and block-fused ABS per point:
/// two experiments a run), every experiment with `iterations` iteration records and every
/// evaluation its figures (synthetic records written straight to the store: the page's cost,
/// not the learning, is measured); also the grouped JSON and the t chart.
pub async fn bench_sweep(
    grid: usize,
    seeds: usize,
    iterations: usize,
    repeats: usize,
) -> Result<()> {
    use std::io::Write;
    use tokio::io::AsyncWriteExt;
    let bench = BenchCoordinator::start("sweep").await?;
    let coordinator = &bench.coordinator;
    let sets = coordinator.engine.store().list_demonstrations(0, 10).await?;
    let id_of = |task: &str| -> Result<String> {
        Ok(sets.iter().find(|row| row.task == task).context("a bundled set")?.id.clone())
    };
    let values: Vec<usize> = (0..grid).map(|i| 10 + i).collect();
    let bins: Vec<usize> = (0..grid).map(|i| 5 + 2 * i).collect();
    let spec = serde_json::json!({
        "name": "bench",
        "comparison": {
            "demonstrations": {"combined": [id_of("combined")?], "climb": [id_of("climb")?],
                               "descend": [id_of("descend")?], "fixed-altitude": [id_of("fixed-altitude")?]},
            "fusions": ["block"], "config": {"irl_iterations": iterations.max(1) - 1},
        },
        "grid": {"dqn_episodes": values, "features.distance_bins": bins},
        "seeds": (1..=seeds).collect::<Vec<_>>(),
    });
    let address = coordinator.http.to_string();
    let (status, body) =
        http_post(&address, "/api/v1/sweeps", "application/json", spec.to_string().as_bytes())
            .await?;
    if status != 201 {
        bail!("launching the sweep: {status} {body}");
    }
    let answer: serde_json::Value = serde_json::from_str(&body)?;
    let sweep: i64 = answer["id"].as_str().context("a sweep id")?.parse()?;
    coordinator.engine.cancel_sweep(sweep).await.map_err(|e| anyhow::anyhow!("{e}"))?;
    let width = abs_core::features::FeatureMap::new(
        abs_core::features::FeatureConfig::default(),
        abs_core::sim::WorldConfig::default().camera.height,
    )
    .dimension();
    coordinator
        .engine
        .bench_fill_sweep(sweep, iterations as i64, width)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let experiments = answer["experiments"].as_u64().unwrap_or(0);
    let mut out = std::io::stdout().lock();
    for (name, path, expect) in [
        ("page", format!("/sweeps/{sweep}"), "id=\"grouped\""),
        ("api", format!("/api/v1/sweeps/{sweep}"), "\"rows\""),
        ("t-chart", format!("/sweeps/{sweep}/charts/t.svg?role=abs-block"), "<svg"),
    ] {
        let mut times = Vec::new();
        for _ in 0..repeats.max(1) {
            let mut stream = tokio::net::TcpStream::connect(coordinator.http).await?;
            let started = std::time::Instant::now();
            stream
                .write_all(
                    format!("GET {path} HTTP/1.1\r\nHost: {address}\r\nConnection: close\r\n\r\n")
                        .as_bytes(),
                )
                .await?;
            let mut body = Vec::new();
            tokio::io::AsyncReadExt::read_to_end(&mut stream, &mut body).await?;
            times.push(started.elapsed().as_secs_f64() * 1000.0);
            if !String::from_utf8_lossy(&body).contains(expect) {
                bail!("{path} did not render: {}", String::from_utf8_lossy(&body));
            }
        }
        times.sort_by(f64::total_cmp);
        writeln!(
            out,
            "{}",
            serde_json::json!({"name": format!("sweep/{name}/{}x{}-points-{seeds}-seeds-{experiments}-experiments-{iterations}-iterations", grid, grid),
                               "median_ms": times[times.len() / 2], "max_ms": times[times.len() - 1],
                               "repeats": times.len()})
        )?;
    }
    drop(out);
    bench.stop(Vec::new()).await
}

/// What `abs bench control-plane` measures.
#[derive(Debug, Clone)]
pub struct ControlPlaneBench {
    /// Simulated workers per measurement.
    pub workers: Vec<usize>,
    /// Seconds measured per configuration (after a warm-up).
    pub seconds: f64,
    /// The Postgres server to make scratch databases on (`None`: SQLite only).
    pub postgres: Option<String>,
    /// Learner-state sizes: `small`, `default`.
    pub states: Vec<String>,
    /// The `abs` binary the coordinators run (`None`: this one), to measure another build
    /// beside this one.
    pub coordinator: Option<PathBuf>,
    /// Where the coordinators keep learner states.
    pub states_in: StatesIn,
    /// The simulated workers report whole learner states rather than deltas.
    pub whole_states: bool,
    /// The coordinators' `--inline-state-bytes` (`None`: their default).
    pub inline_state_bytes: Option<usize>,
}

/// Where `abs bench control-plane`'s coordinators keep learner states.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StatesIn {
    /// One scratch directory the replicas share.
    Directory,
    /// The database.
    Database,
    /// Wherever the coordinator keeps them by default (no `--state-dir`).
    Default,
}

/// The payload a simulated worker reports: a real policy and learner state of the sizes asked
/// for, a μ of the right dimension.
struct Payload {
    task: abs_core::Task,
    /// The launch's config, which the policy and learner state fit (the coordinator checks
    /// every result against its job).
    launch: abs_core::experiment::ExperimentConfig,
    policy: Vec<u8>,
    state: Vec<u8>,
    /// What a warm-started iteration reports instead of `state`: a delta appending `appended`
    /// transitions (none relabelled: the job's weights change every iteration, and a delta
    /// that relabels must name them; the bytes are the same size).
    delta: Vec<u8>,
    dimension: usize,
}

/// The IRL iterations of the benchmark's experiments: the most the bounds allow, so that one
/// experiment is a long chain of warm-started iterations.
const BENCH_ITERATIONS: usize = 1_000;

impl Payload {
    /// A learner of `task` whose replay memory holds `transitions` real transitions (the
    /// world flown with random actions, rewarded and featured as training would), at most
    /// `capacity`, for experiments of one DQN episode and one rollout an iteration; and the
    /// delta of an iteration that appends `appended` more.
    fn new(task: abs_core::Task, capacity: usize, transitions: usize, appended: usize) -> Payload {
        use abs_core::experiment::ExperimentConfig;
        use abs_core::learner::{DqnConfig, Experience};
        let launch = ExperimentConfig {
            irl_iterations: Some(BENCH_ITERATIONS),
            dqn_episodes: Some(1),
            monte_carlo_episodes: Some(1),
            dqn: Some(DqnConfig { replay_capacity: capacity, ..DqnConfig::default() }),
            // No stratified rollouts to report: the μ of the one rollout is all a result holds.
            selection: Some(abs_core::irl::Selection::Closest),
            ..ExperimentConfig::default()
        };
        let config = launch.resolve(task);
        let mut dqn = abs_core::experiment::fresh_learner(task, &config, 1, 1);
        let map = abs_core::features::FeatureMap::new(config.features, config.world.camera.height);
        let mut env =
            abs_core::environment::LearningEnv::new(task, config.world, map, config.dqn.discount);
        let mut rng = abs_core::random::Rng::new(7);
        let weights: Vec<f64> = (0..map.dimension()).map(|_| rng.uniform() - 0.5).collect();
        env.set_weights(&weights);
        let mut stored = 0;
        let mut episode = 0;
        let mut state = Vec::new();
        while stored < transitions + appended {
            if stored >= transitions && state.is_empty() {
                state = dqn.to_bytes();
                dqn = abs_core::learner::Dqn::from_bytes(config.dqn.clone(), &state).unwrap_or(dqn);
            }
            episode += 1;
            if env
                .reset(
                    abs_core::evaluation::training_seed(episode),
                    abs_core::sim::ScenarioChoice::Random,
                )
                .is_err()
            {
                continue;
            }
            loop {
                let action = rng.below(task.action_count());
                let transition = env.step(action);
                dqn.observe_only(&Experience {
                    state: env.previous_state(),
                    action,
                    reward: transition.reward as f32,
                    features: transition.features,
                    next_state: env.state(),
                    terminal: transition.terminal,
                });
                stored += 1;
                if transition.terminal
                    || transition.truncated
                    || stored == transitions
                    || stored >= transitions + appended
                {
                    break;
                }
            }
        }
        let policy = abs_core::policy::Policy {
            task,
            network: dqn.network(),
            members: Vec::new(),
            normalisation: abs_core::environment::Normalisation::for_task(task, &config.world),
            provenance: serde_json::json!({"benchmark": true}),
        };
        if state.is_empty() {
            state = dqn.to_bytes();
        }
        Payload {
            task,
            launch,
            policy: policy.to_safetensors().unwrap_or_default(),
            delta: dqn.to_delta().unwrap_or_default(),
            state,
            dimension: map.dimension(),
        }
    }

    /// What deflate makes of the learner state: the ratio of sizes and the milliseconds to
    /// compress (fast level) and to decompress.
    fn compression(&self) -> serde_json::Value {
        use std::io::{Read, Write};
        let started = std::time::Instant::now();
        let mut encoder =
            flate2::write::DeflateEncoder::new(Vec::new(), flate2::Compression::fast());
        let _ = encoder.write_all(&self.state);
        let compressed = encoder.finish().unwrap_or_default();
        let compress_ms = started.elapsed().as_secs_f64() * 1000.0;
        let started = std::time::Instant::now();
        let mut restored = Vec::with_capacity(self.state.len());
        let _ = flate2::read::DeflateDecoder::new(compressed.as_slice()).read_to_end(&mut restored);
        let decompress_ms = started.elapsed().as_secs_f64() * 1000.0;
        serde_json::json!({
            "bytes": self.state.len(), "compressed_bytes": compressed.len(),
            "ratio": compressed.len() as f64 / self.state.len().max(1) as f64,
            "compress_ms": compress_ms, "decompress_ms": decompress_ms,
            "round_trip": restored == self.state,
        })
    }
}

/// CPU seconds a process has used (user + system), from /proc.
fn cpu_seconds(pid: &str) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let rest = stat.rsplit_once(')').map_or("", |(_, rest)| rest);
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |index: usize| fields.get(index).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

/// CPU seconds of every process named `postgres` (the database server's backends).
fn database_cpu_seconds() -> f64 {
    let Ok(entries) = std::fs::read_dir("/proc") else { return 0.0 };
    entries
        .filter_map(Result::ok)
        .filter_map(|entry| entry.file_name().into_string().ok())
        .filter(|pid| pid.chars().all(|c| c.is_ascii_digit()))
        .filter(|pid| {
            std::fs::read_to_string(format!("/proc/{pid}/comm"))
                .is_ok_and(|c| c.trim() == "postgres")
        })
        .map(|pid| cpu_seconds(&pid))
        .sum()
}

/// A coordinator process (`abs serve`) of this binary.
struct Replica {
    child: std::process::Child,
    http: String,
    grpc: String,
}

impl Replica {
    fn start(
        database_url: &str,
        binary: &std::path::Path,
        state_dir: Option<&std::path::Path>,
        inline_state_bytes: Option<usize>,
    ) -> Result<Replica> {
        use std::io::BufRead;
        let mut command = std::process::Command::new(binary);
        command.args(["serve", "--database-url", database_url, "--http", "127.0.0.1:0"]);
        if let Some(directory) = state_dir {
            command.arg("--state-dir").arg(directory);
        }
        if let Some(bytes) = inline_state_bytes {
            command.arg("--inline-state-bytes").arg(bytes.to_string());
        }
        // (A build before `--state-dir` is run with `--states-in default`.)
        let mut child = command
            .args(["--grpc", "127.0.0.1:0", "--lease-seconds", "60"])
            .env_remove("ABS_API_TOKEN")
            .env_remove("ABS_WORKER_TOKEN")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()?;
        let stderr = child.stderr.take().context("the coordinator's stderr")?;
        let (sender, receiver) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
                let _ = sender.send(line);
            }
        });
        loop {
            let line = receiver
                .recv_timeout(Duration::from_secs(60))
                .context("the coordinator did not start")?;
            if let Some(rest) = line.strip_prefix("abs: listening ") {
                let mut http = String::new();
                let mut grpc = String::new();
                for part in rest.split_whitespace() {
                    if let Some(value) = part.strip_prefix("http=") {
                        value.clone_into(&mut http);
                    }
                    if let Some(value) = part.strip_prefix("grpc=") {
                        value.clone_into(&mut grpc);
                    }
                }
                return Ok(Replica { child, http, grpc });
            }
            if line.starts_with("error") {
                bail!("the coordinator did not start: {line}");
            }
        }
    }

    fn pid(&self) -> String {
        self.child.id().to_string()
    }
}

/// A coordinator the benchmark started ends with it, on every path out (an error, a signal's
/// stop): stopped gracefully when the value goes, killed if it does not exit in time.
impl Drop for Replica {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_some() {
            return;
        }
        let _ = std::process::Command::new("kill").args(["-TERM", &self.pid()]).status();
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        while std::time::Instant::now() < deadline {
            if self.child.try_wait().ok().flatten().is_some() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// One HTTP request with a JSON body over a fresh connection; returns the status and body.
async fn http_post(
    address: &str,
    path: &str,
    content_type: &str,
    body: &[u8],
) -> Result<(u16, String)> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut stream = tokio::net::TcpStream::connect(address).await?;
    let head = format!(
        "POST {path} HTTP/1.1\r\nHost: {address}\r\nContent-Type: {content_type}\r\n\
         Content-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes()).await?;
    stream.write_all(body).await?;
    let mut answer = Vec::new();
    stream.read_to_end(&mut answer).await?;
    let text = String::from_utf8_lossy(&answer).into_owned();
    let status = text.split_whitespace().nth(1).and_then(|s| s.parse().ok()).unwrap_or(0);
    let body = text.split_once("\r\n\r\n").map_or(String::new(), |(_, body)| body.to_owned());
    Ok((status, body))
}

/// A simulated worker: claims, and completes each job at once with the payload.
async fn simulated_worker(
    grpc: String,
    id: String,
    payload: std::sync::Arc<Payload>,
    completions: std::sync::Arc<std::sync::atomic::AtomicU64>,
    stop: CancellationToken,
    whole_states: bool,
) -> Result<()> {
    use abs_proto::v1;
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{grpc}"))?
        .tcp_nodelay(true)
        .connect()
        .await?;
    let mut client = v1::worker_client::WorkerClient::new(channel)
        .max_decoding_message_size(256 << 20)
        .max_encoding_message_size(256 << 20);
    let info =
        v1::WorkerInfo { worker_id: id, host: "bench".into(), version: "0".into(), slots: 1 };
    let mut held: Vec<String> = Vec::new();
    while !stop.is_cancelled() {
        let request = v1::ClaimRequest {
            worker: Some(info.clone()),
            capabilities: None,
            wait_ms: 1000,
            held_learner_states: held.clone(),
        };
        let Some(job) = client.claim(request).await?.into_inner().job else { continue };
        let result = match job.payload {
            Some(v1::job::Payload::TrainIteration(message)) => {
                // What a worker sends: π⁽⁰⁾ trains nothing; later iterations one episode.
                let episodes = usize::from(message.iteration > 0);
                // Deltas where the real worker sends them: warm-started, and paying.
                let delta = !whole_states
                    && !message.warm_start_attempt.is_empty()
                    && abs_core::learner::dqn::delta_pays(payload.delta.len(), payload.state.len());
                v1::complete_request::Result::TrainIteration(v1::TrainIterationResult {
                    mu: vec![0.0; payload.dimension],
                    mu_std: vec![0.0; payload.dimension],
                    mu_by_kind: Vec::new(),
                    rollouts: 1,
                    returns: vec![0.0; episodes],
                    losses: vec![0.0; episodes],
                    epsilons: vec![message.epsilon; episodes],
                    epsilon: message.epsilon,
                    policy: payload.policy.clone(),
                    // What a worker sends: the whole state when it started fresh or reports
                    // whole states, else what the iteration changed.
                    learner_state: if delta {
                        payload.delta.clone()
                    } else {
                        payload.state.clone()
                    },
                    learner_state_base: if delta {
                        message.warm_start_attempt.clone()
                    } else {
                        String::new()
                    },
                    seconds: 0.001,
                    backend: "bench".into(),
                    kernel: "bench".into(),
                })
            }
            _ => bail!("the benchmark queues training jobs only"),
        };
        let request = v1::CompleteRequest {
            job_id: job.job_id.clone(),
            attempt_id: job.attempt_id.clone(),
            lease_key: job.lease_key.clone(),
            result: Some(result),
        };
        client.complete(request).await?;
        held = vec![job.attempt_id];
        completions.fetch_add(1, Ordering::Relaxed);
    }
    Ok(())
}

/// One configuration: coordinators on `database_url`, `workers` simulated workers spread over
/// them, as many experiments as workers (each a long chain of warm-started iterations).
async fn control_plane_run(
    binary: &std::path::Path,
    database_url: &str,
    replicas: usize,
    workers: usize,
    payload: std::sync::Arc<Payload>,
    bench: &ControlPlaneBench,
    state_dir: Option<&std::path::Path>,
) -> Result<serde_json::Value> {
    let (seconds, whole_states) = (bench.seconds, bench.whole_states);
    let coordinators = (0..replicas)
        .map(|_| Replica::start(database_url, binary, state_dir, bench.inline_state_bytes))
        .collect::<Result<Vec<_>>>()?;
    let http = coordinators[0].http.clone();
    let set = crate::bundled::all()?
        .into_iter()
        .find(|set| set.task == payload.task)
        .context("the bundled set of the payload's task")?;
    let document = abs_core::demonstration::write(abs_core::demonstration::Format::Json, &set)?;
    let (status, body) =
        http_post(&http, "/api/v1/demonstrations", "application/json", &document).await?;
    if status != 201 && status != 200 {
        bail!("uploading the climb set: {status} {body}");
    }
    let uploaded: serde_json::Value = serde_json::from_str(&body)?;
    let demonstrations = uploaded["id"].as_str().context("the set's id")?.to_owned();
    for index in 0..workers {
        let launch = serde_json::json!({
            "name": format!("bench-{index}"), "method": "irl", "task": payload.task.name(),
            "demonstrations": [demonstrations], "seed": index + 1,
            "config": payload.launch, "evaluation": {"cases": 1},
        });
        let address = &coordinators[index % replicas].http;
        let (status, body) = http_post(
            address,
            "/api/v1/experiments",
            "application/json",
            launch.to_string().as_bytes(),
        )
        .await?;
        if status != 201 {
            bail!("launching: {status} {body}");
        }
    }
    let completions = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let stop = CancellationToken::new();
    let mut handles = Vec::new();
    for index in 0..workers {
        handles.push(tokio::spawn(simulated_worker(
            coordinators[index % replicas].grpc.clone(),
            format!("bench-{index}"),
            payload.clone(),
            completions.clone(),
            stop.clone(),
            whole_states,
        )));
    }
    // Warm up, then measure.
    tokio::time::sleep(Duration::from_secs(2)).await;
    let pids: Vec<String> = coordinators.iter().map(Replica::pid).collect();
    let coordinator_cpu = || pids.iter().map(|pid| cpu_seconds(pid)).sum::<f64>();
    let (jobs0, cpu0, database0, own0) = (
        completions.load(Ordering::Relaxed),
        coordinator_cpu(),
        database_cpu_seconds(),
        cpu_seconds("self"),
    );
    let started = std::time::Instant::now();
    tokio::time::sleep(Duration::from_secs_f64(seconds)).await;
    let elapsed = started.elapsed().as_secs_f64();
    let jobs = completions.load(Ordering::Relaxed) - jobs0;
    let coordinator = coordinator_cpu() - cpu0;
    let database = database_cpu_seconds() - database0;
    let own = cpu_seconds("self") - own0;
    stop.cancel();
    let mut failures = Vec::new();
    for handle in handles {
        if let Ok(Err(error)) = handle.await {
            failures.push(format!("{error:#}"));
        }
    }
    // A run that completed nothing measured nothing: say why rather than print zeros.
    if jobs == 0 {
        bail!(
            "no job was completed in {elapsed:.1} s; the simulated workers said: {}",
            if failures.is_empty() { "nothing".to_owned() } else { failures.join("; ") }
        );
    }
    // Each coordinator is stopped as it goes (and on any earlier way out).
    drop(coordinators);
    let per_job = |cpu: f64| if jobs > 0 { cpu * 1000.0 / jobs as f64 } else { 0.0 };
    Ok(serde_json::json!({
        "per_second": jobs as f64 / elapsed,
        "jobs": jobs,
        "seconds": elapsed,
        "coordinator_cpu_ms_per_job": per_job(coordinator),
        "database_cpu_ms_per_job": per_job(database),
        "workers_cpu_ms_per_job": per_job(own),
        "learner_state_bytes": payload.state.len(),
        "learner_state_delta_bytes": match whole_states
            || !abs_core::learner::dqn::delta_pays(payload.delta.len(), payload.state.len())
        {
            true => 0,
            false => payload.delta.len(),
        },
        "states_in": match bench.states_in {
            StatesIn::Directory => "directory",
            StatesIn::Database => "database",
            StatesIn::Default => "default",
        },
        "policy_bytes": payload.policy.len(),
    }))
}

/// `abs bench control-plane`: completions per second and CPU per job of coordinators driven by
/// simulated workers over real gRPC, on SQLite and on Postgres with one and two replicas, with
/// small and default-size learner states; one JSON line per configuration.
pub async fn bench_control_plane(bench: ControlPlaneBench) -> Result<()> {
    use std::io::Write;
    let mut backends: Vec<(&str, usize)> = vec![("sqlite", 1)];
    if bench.postgres.is_some() {
        backends.push(("postgres", 1));
        backends.push(("postgres", 2));
    }
    for state in &bench.states {
        let payload = std::sync::Arc::new(match state.as_str() {
            // The climb network with a replay memory of 1,000 transitions, one climb episode's
            // transitions appended an iteration;
            "small" => Payload::new(abs_core::Task::Climb, 1_000, 1_000, 120),
            // the combined task's learner at the default replay size, full, and what an
            // iteration at the paper's settings appends (100 episodes of 131 steps).
            "default" => Payload::new(abs_core::Task::Combined, 100_000, 100_000, 13_100),
            other => bail!("--states: {other:?} is not small or default"),
        });
        {
            let mut line = payload.compression();
            line["name"] = serde_json::json!(format!("control-plane/{state}-state/deflate"));
            let mut out = std::io::stdout().lock();
            writeln!(out, "{line}")?;
        }
        for (backend, replicas) in &backends {
            for &workers in &bench.workers {
                let tag = format!(
                    "abs_bench_{}_{}",
                    std::process::id(),
                    crate::coordinator::store::now_ms()
                );
                let directory = std::env::temp_dir().join(&tag);
                let url = match *backend {
                    "sqlite" => {
                        std::fs::create_dir_all(&directory)?;
                        format!("sqlite://{}", directory.join("abs.db").display())
                    }
                    _ => {
                        let server = bench.postgres.as_deref().context("--postgres")?;
                        crate::coordinator::store::postgres::create_database(server, &tag).await?
                    }
                };
                let binary = match &bench.coordinator {
                    Some(path) => path.clone(),
                    None => std::env::current_exe()?,
                };
                // One scratch directory the replicas share; SQLite keeps its states in the
                // database only when asked.
                let states = directory.join("states");
                let state_dir = match bench.states_in {
                    StatesIn::Directory => Some(states.as_path()),
                    StatesIn::Database => Some(std::path::Path::new("database")),
                    StatesIn::Default => None,
                };
                let result = control_plane_run(
                    &binary,
                    &url,
                    *replicas,
                    workers,
                    payload.clone(),
                    &bench,
                    state_dir,
                )
                .await;
                let _ = std::fs::remove_dir_all(&directory);
                match *backend {
                    "sqlite" => {}
                    _ => {
                        if let Some(server) = &bench.postgres {
                            let _ =
                                crate::coordinator::store::postgres::drop_database(server, &tag)
                                    .await;
                        }
                    }
                }
                let mut line = result?;
                line["name"] = serde_json::json!(format!(
                    "control-plane/{backend}-{replicas}-replica{}/{state}-state/workers-{workers}",
                    if *replicas == 1 { "" } else { "s" }
                ));
                let mut out = std::io::stdout().lock();
                writeln!(out, "{line}")?;
                out.flush()?;
            }
        }
    }
    Ok(())
}
