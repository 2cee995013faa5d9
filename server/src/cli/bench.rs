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
