//! `abs serve` and `abs up`: the coordinator's start-up (the SQLite lock, both listeners
//! bound before anything changes state, the store, per-experiment recovery, the sweeper and
//! the listener for other replicas, REST and gRPC), its stop, and the embedded deployment with
//! local workers. A first SIGTERM or SIGINT stops gracefully within seconds; a second exits at
//! once.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicU64;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

use crate::coordinator::store::{Backend, Store, sqlite};

/// `eprintln!` that never panics: see [`say`].
macro_rules! say {
    ($($arg:tt)*) => { say(format_args!($($arg)*)) };
}
use crate::coordinator::{Engine, Settings};
use crate::http::{self, AppState};
use crate::{bundled, grpc, tls};

/// The coordinator's settings (`abs serve`'s flags).
#[derive(Debug, Clone)]
pub struct CoordinatorOptions {
    /// `sqlite://PATH` or `postgres://...`.
    pub database_url: String,
    /// REST address.
    pub http: SocketAddr,
    /// gRPC address.
    pub grpc: SocketAddr,
    /// Token for mutating REST calls.
    pub api_token: Option<String>,
    /// Token for workers.
    pub worker_token: Option<String>,
    /// Serve a non-loopback address without tokens.
    pub allow_insecure: bool,
    /// Lease, sweep and retry settings.
    pub settings: Settings,
    /// Largest request body.
    pub body_limit: usize,
    /// The URLs clients reach the coordinator at besides loopback and the bound address
    /// (their hosts are the names it answers to).
    pub public_urls: Vec<String>,
    /// Origins besides its own whose pages may make mutations and open the teleop socket.
    pub allowed_origins: Vec<String>,
    /// Teleoperation sessions at once.
    pub teleop_sessions: usize,
    /// Anonymous event streams open at once (and as many for clients with the API token).
    pub event_streams: usize,
    /// Anonymous event streams one client address may hold at once.
    pub event_streams_per_client: usize,
    /// Serve both listeners over TLS with this certificate and key.
    pub tls: Option<tls::TlsFiles>,
    /// Uploads and launches one client may make per minute (0: no limit).
    pub client_rate: u32,
    /// Where learner states are kept: a directory, or `database` (none: the store's default,
    /// beside an SQLite file or in a Postgres database).
    pub state_dir: Option<PathBuf>,
    /// Learner states smaller than this stay in the database even with a directory.
    pub inline_state_bytes: usize,
}

/// How long a stopping coordinator waits for its servers to drain before it exits anyway.
const DRAIN: Duration = Duration::from_secs(5);

/// How long `abs up` waits for its local workers to give their jobs back.
const WORKERS_STOP: Duration = Duration::from_secs(6);

/// A running coordinator.
pub struct Coordinator {
    /// The engine.
    pub engine: Arc<Engine>,
    /// Where REST listens.
    pub http: SocketAddr,
    /// Where gRPC listens.
    pub grpc: SocketAddr,
    tls: bool,
    stop: CancellationToken,
    health: tonic_health::server::HealthReporter,
    servers: Vec<tokio::task::JoinHandle<Result<()>>>,
    _lock: Option<sqlite::FileLock>,
}

fn check_exposure(
    address: SocketAddr,
    token: &Option<String>,
    what: &str,
    allow: bool,
) -> Result<()> {
    if !address.ip().is_loopback() && token.is_none() && !allow {
        bail!(
            "refusing to serve {what} on the non-loopback address {address} without a token: set \
             {} or pass --allow-insecure",
            if what == "REST" { "ABS_API_TOKEN" } else { "ABS_WORKER_TOKEN" }
        );
    }
    Ok(())
}

/// Write one line to stderr, ignoring failure: a log line never decides whether a command
/// carries on or stops (stderr may be a closed pipe, as under `abs serve 2>&1 | head` or a
/// supervisor that restarted; `eprintln!` would panic there).
pub fn say(line: std::fmt::Arguments<'_>) {
    use std::io::Write;
    let mut stderr = std::io::stderr().lock();
    let _ = stderr.write_fmt(line);
    let _ = stderr.write_all(b"\n");
}

/// Cancel `token` on the first SIGTERM or SIGINT; exit the process at once on the second.
/// Nothing the task writes can end it: it keeps counting signals whatever stderr is.
pub fn on_signals(token: CancellationToken) {
    tokio::spawn(async move {
        use tokio::signal::unix::{SignalKind, signal};
        let (Ok(mut terminate), Ok(mut interrupt)) =
            (signal(SignalKind::terminate()), signal(SignalKind::interrupt()))
        else {
            return;
        };
        for count in 0.. {
            tokio::select! {
                _ = terminate.recv() => {}
                _ = interrupt.recv() => {}
            }
            if count == 0 {
                say!("abs: stopping (a second signal exits at once)");
                token.cancel();
            } else {
                say!("abs: exiting at once");
                std::process::exit(130);
            }
        }
    });
}

impl Coordinator {
    /// Take the database (SQLite: its lock, refused when another coordinator holds it), bind
    /// both listeners, and only then open the store, migrate, recover and start serving.
    pub async fn start(options: &CoordinatorOptions) -> Result<Coordinator> {
        check_exposure(options.http, &options.api_token, "REST", options.allow_insecure)?;
        check_exposure(options.grpc, &options.worker_token, "gRPC", options.allow_insecure)?;
        let hosts = http::AllowedHosts::new(
            options.http.ip(),
            if options.tls.is_some() { "https" } else { "http" },
            &options.public_urls,
            &options.allowed_origins,
        )
        .map_err(anyhow::Error::msg)?;
        let tls = options.tls.as_ref().map(tls::ServerTls::load).transpose()?;
        let backend = Backend::of_url(&options.database_url)?;
        let lock = match backend {
            Backend::Sqlite => sqlite::lock_database(&options.database_url)?,
            Backend::Postgres => None,
        };
        let http_listener = TcpListener::bind(options.http)
            .await
            .with_context(|| format!("cannot listen on {}", options.http))?;
        let grpc_listener = TcpListener::bind(options.grpc)
            .await
            .with_context(|| format!("cannot listen on {}", options.grpc))?;
        let http = http_listener.local_addr()?;
        let grpc = grpc_listener.local_addr()?;

        let store = match options.state_dir.as_deref() {
            None => Store::connect(&options.database_url).await?,
            Some(path) if path == std::path::Path::new("database") => {
                Store::connect(&options.database_url).await?.without_state_dir()
            }
            Some(path) => Store::connect(&options.database_url).await?.with_state_dir(path)?,
        }
        .with_inline_below(options.inline_state_bytes);
        store.migrate().await.context("migrating the database")?;
        match store.state_dir() {
            Some(directory) => {
                tracing::info!(directory = %directory.display(), "learner states in a directory")
            }
            None => tracing::info!("learner states in the database"),
        }
        let engine = Engine::new(store, options.settings);
        let (failed, again) =
            engine.recover().await.context("recovering unfinished experiments")?;
        if failed > 0 {
            say!("abs: {failed} experiment(s) could not be recovered and were failed");
        }
        if !again.is_empty() {
            tokio::spawn(engine.clone().recover_later(again));
        }
        tokio::spawn(engine.clone().run_sweeper());
        tokio::spawn(engine.clone().run_pruner());
        tokio::spawn(engine.clone().run_listener());

        let stop = CancellationToken::new();
        let state = AppState {
            engine: engine.clone(),
            token: options.api_token.clone(),
            requests: Arc::new(AtomicU64::new(0)),
            body_limit: options.body_limit,
            hosts: Arc::new(hosts),
            teleop_sessions: Arc::new(tokio::sync::Semaphore::new(options.teleop_sessions)),
            event_streams: Arc::new(http::streams::StreamSlots::new(
                options.event_streams,
                options.event_streams_per_client,
            )),
            client_rate: Arc::new(http::rate::ClientRate::new(options.client_rate)),
            heavy: Arc::new(tokio::sync::Semaphore::new(
                std::thread::available_parallelism().map_or(2, |n| n.get().max(2)),
            )),
            // Two largest uploads at once, or many smaller ones.
            bodies: http::problem::BodyBudget::new(options.body_limit.saturating_mul(2)),
        };
        let router = http::router(state);
        let http_server = match &tls {
            Some(tls) => {
                tokio::spawn(serve_http(tls.listener(http_listener)?, router, stop.clone()))
            }
            None => tokio::spawn(serve_http(http_listener, router, stop.clone())),
        };
        let (health, health_service) = tonic_health::server::health_reporter();
        health
            .set_serving::<abs_proto::v1::worker_server::WorkerServer<grpc::WorkerService>>()
            .await;
        // The worker service is SERVING only while the database answers (as `/readyz` says).
        {
            let health = health.clone();
            let engine = engine.clone();
            let stop = stop.clone();
            tokio::spawn(async move {
                let mut serving = true;
                loop {
                    tokio::select! {
                        () = stop.cancelled() => return,
                        () = tokio::time::sleep(Duration::from_secs(1)) => {}
                    }
                    let reachable = engine.ping().await;
                    if stop.is_cancelled() {
                        return;
                    }
                    if reachable != serving {
                        serving = reachable;
                        type Service =
                            abs_proto::v1::worker_server::WorkerServer<grpc::WorkerService>;
                        if serving {
                            health.set_serving::<Service>().await;
                        } else {
                            tracing::warn!("the database does not answer: gRPC health NOT_SERVING");
                            health.set_not_serving::<Service>().await;
                        }
                    }
                }
            });
        }
        let worker_service = grpc::server(engine.clone(), options.worker_token.clone());
        let grpc_tls = tls.as_ref().map(tls::ServerTls::grpc);
        let grpc_server = {
            let stop = stop.clone();
            tokio::spawn(async move {
                let mut builder = tonic::transport::Server::builder();
                if let Some(config) = grpc_tls {
                    builder = builder.tls_config(config)?;
                }
                builder
                    .add_service(health_service)
                    .add_service(worker_service)
                    .serve_with_incoming_shutdown(
                        tonic::transport::server::TcpIncoming::from(grpc_listener)
                            .with_nodelay(Some(true)),
                        async move { stop.cancelled().await },
                    )
                    .await?;
                Ok(())
            })
        };
        Ok(Coordinator {
            engine,
            http,
            grpc,
            tls: tls.is_some(),
            stop,
            health,
            servers: vec![http_server, grpc_server],
            _lock: lock,
        })
    }

    /// `https` when serving over TLS, else `http`.
    pub fn scheme(&self) -> &'static str {
        if self.tls { "https" } else { "http" }
    }

    /// Stop serving: health turns NOT_SERVING, streams and waiting claims end, the listeners
    /// close and in-flight calls finish (for a few seconds at most).
    pub async fn stop(self) -> Result<()> {
        self.health
            .set_not_serving::<abs_proto::v1::worker_server::WorkerServer<grpc::WorkerService>>()
            .await;
        self.engine.close();
        self.stop.cancel();
        let servers = async {
            for server in self.servers {
                server.await.context("a server task panicked")??;
            }
            anyhow::Ok(())
        };
        match tokio::time::timeout(DRAIN, servers).await {
            Ok(result) => result,
            Err(_) => {
                say!("abs: calls still in flight after {DRAIN:?}; stopping anyway");
                Ok(())
            }
        }
    }
}

/// Serve REST on `listener` until `stop`, with each client's address known to the handlers.
async fn serve_http<L>(listener: L, router: axum::Router, stop: CancellationToken) -> Result<()>
where
    L: axum::serve::Listener<Addr = SocketAddr>,
    http::ClientAddr:
        for<'a> axum::extract::connect_info::Connected<axum::serve::IncomingStream<'a, L>>,
{
    axum::serve(listener, router.into_make_service_with_connect_info::<http::ClientAddr>())
        .with_graceful_shutdown(async move { stop.cancelled().await })
        .await?;
    Ok(())
}

/// `abs serve`.
pub async fn serve(options: CoordinatorOptions) -> Result<()> {
    let shutdown = CancellationToken::new();
    on_signals(shutdown.clone());
    let coordinator = Coordinator::start(&options).await?;
    say!(
        "abs: coordinator on {} (REST {scheme}://{}, gRPC {scheme}://{})",
        options.database_url,
        coordinator.http,
        coordinator.grpc,
        scheme = coordinator.scheme()
    );
    say!("abs: listening http={} grpc={}", coordinator.http, coordinator.grpc);
    shutdown.cancelled().await;
    coordinator.stop().await?;
    say!("abs: coordinator stopped");
    Ok(())
}

/// `abs up`'s own settings.
#[derive(Debug, Clone)]
pub struct UpOptions {
    /// The coordinator.
    pub coordinator: CoordinatorOptions,
    /// Where the SQLite database lives (when no --database-url is given).
    pub data_dir: PathBuf,
    /// Local workers.
    pub workers: usize,
    /// With TLS: the CA the local workers check the certificate against (default: the
    /// certificate itself).
    pub tls_ca: Option<PathBuf>,
}

fn local_worker_id(index: usize) -> String {
    format!("local-{}", index + 1)
}

/// `abs up`: the coordinator, local workers over loopback gRPC, and the bundled data. On a
/// signal the local workers stop first (giving their jobs back), then the coordinator.
pub async fn up(mut options: UpOptions) -> Result<()> {
    if options.coordinator.database_url.is_empty() {
        std::fs::create_dir_all(&options.data_dir)
            .with_context(|| format!("cannot create {}", options.data_dir.display()))?;
        options.coordinator.database_url =
            format!("sqlite://{}", options.data_dir.join("abs.db").display());
    }
    let shutdown = CancellationToken::new();
    on_signals(shutdown.clone());
    let coordinator = Coordinator::start(&options.coordinator).await?;
    let workers = options.workers.max(1);
    // The local workers of an earlier run that was killed cannot be alive (this process holds
    // the database, and they lived in that one): their jobs go back to the queue at once.
    if Backend::of_url(&options.coordinator.database_url)? == Backend::Sqlite {
        let ids: Vec<String> = (0..workers.max(64)).map(local_worker_id).collect();
        let released = coordinator.engine.release_jobs_of(&ids).await?;
        if released > 0 {
            say!("abs: {released} job(s) of the last run's local workers queued again");
        }
    }
    let loaded = load_bundled(&coordinator.engine).await?;
    if loaded > 0 {
        say!("abs: loaded the {loaded} bundled demonstration sets");
    }
    // Over TLS the local workers check the certificate like any other worker: once here, so
    // that one they cannot trust stops `abs up` with the reason rather than idling them.
    let (address, tls_ca) = match &options.coordinator.tls {
        None => (format!("http://{}", coordinator.grpc), None),
        Some(files) => {
            let ca_path = options.tls_ca.as_ref().unwrap_or(&files.cert);
            let ca = std::fs::read(ca_path)
                .with_context(|| format!("cannot read --tls-ca {}", ca_path.display()))?;
            let ip = coordinator.grpc.ip();
            let host = match ip {
                _ if ip.is_loopback() || ip.is_unspecified() => "localhost".to_owned(),
                std::net::IpAddr::V4(ip) => ip.to_string(),
                std::net::IpAddr::V6(ip) => format!("[{ip}]"),
            };
            let address = format!("https://{host}:{}", coordinator.grpc.port());
            abs_worker::endpoint(&address, Some(&ca))?.connect().await.with_context(|| {
                format!(
                    "the local workers cannot reach {address} over TLS (the certificate must \
                     name {host} and be signed by {})",
                    ca_path.display()
                )
            })?;
            (address, Some(ca))
        }
    };
    let stop_workers = CancellationToken::new();
    let mut handles = Vec::new();
    for index in 0..workers {
        let worker = abs_worker::Options {
            coordinators: vec![address.clone()],
            token: options.coordinator.worker_token.clone(),
            tls_ca: tls_ca.clone(),
            jobs: 1,
            id: Some(local_worker_id(index)),
            shutdown: stop_workers.clone(),
        };
        handles.push(tokio::spawn(abs_worker::run(worker)));
    }
    say!(
        "abs: {workers} local worker(s); database {}; gRPC {}",
        options.coordinator.database_url,
        coordinator.grpc
    );
    say!("abs: listening http={} grpc={}", coordinator.http, coordinator.grpc);
    {
        // Printed for whoever reads stdout; a closed stdout is no reason to stop serving.
        use std::io::Write;
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "Dashboard: {}://{}/", coordinator.scheme(), coordinator.http);
        let _ = out.flush();
    }
    shutdown.cancelled().await;
    stop_workers.cancel();
    let stopped = async {
        for handle in handles {
            handle.await.context("a local worker panicked")??;
        }
        anyhow::Ok(())
    };
    match tokio::time::timeout(WORKERS_STOP, stopped).await {
        Ok(result) => result?,
        Err(_) => {
            say!("abs: local workers still busy after {WORKERS_STOP:?}; stopping anyway")
        }
    }
    coordinator.stop().await?;
    say!("abs: stopped");
    Ok(())
}

/// Load the bundled demonstration sets into an empty store; returns how many were added.
pub async fn load_bundled(engine: &Engine) -> Result<usize> {
    if !engine.store().list_demonstrations(0, 1).await?.is_empty() {
        return Ok(0);
    }
    let mut added = 0;
    for set in bundled::all()? {
        let (_, _, created) =
            engine.store_demonstration(&set).await.map_err(|e| anyhow::anyhow!("{e}"))?;
        added += usize::from(created);
    }
    Ok(added)
}
