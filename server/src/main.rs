//! The `abs` command-line binary: parses flags and calls the commands, nothing more.

use std::path::PathBuf;
use std::process::ExitCode;

use abs_core::Task;
use clap::{Args, Parser, Subcommand};

mod auth;
mod bundled;
mod cli;
mod coordinator;
mod formats;
mod grpc;
mod http;
mod metrics;
mod service;
mod tls;

use cli::{bench, commands, reproduce};

/// Apprenticeship Bootstrapping: learn to fly a UAV over three UGVs from demonstrations of
/// simpler tasks.
#[derive(Debug, Parser)]
#[command(name = "abs", version, about)]
struct Cli {
    /// How log lines are written to stderr: `text`, or `json` (one object a line, with the
    /// span's fields: request, experiment, job, attempt, worker) [default: text].
    #[arg(long, global = true, env = "ABS_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    log_format: LogFormat,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum LogFormat {
    Text,
    Json,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Make, inspect and convert demonstration sets.
    #[command(subcommand)]
    Demo(DemoCommand),
    /// Learn one policy from demonstration files (abs, irl or bc).
    Train(TrainArgs),
    /// Fly one test case with a saved policy and print its metrics.
    Evaluate(EvaluateArgs),
    /// The paper's whole protocol on the bundled data: Tables II and III, policies and plots.
    Reproduce(ReproduceArgs),
    /// Throughput benchmarks, printed as JSON lines.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// The coordinator on SQLite with local workers and the bundled demonstrations.
    Up(UpArgs),
    /// The coordinator only (REST + gRPC), for multi-host deployments.
    Serve(ServeArgs),
    /// One worker process: pulls jobs from a coordinator over gRPC.
    Worker(WorkerArgs),
    /// Launch a sweep on a coordinator from a spec file (the body of POST /api/v1/sweeps).
    Sweep(SweepArgs),
    /// Download an experiment's table or a sweep's grouped table (CSV or Arrow IPC).
    Export(ExportArgs),
}

#[derive(Debug, Args)]
struct ServeArgs {
    /// `sqlite://PATH` (created if missing) or `postgres://...`.
    #[arg(long, env = "ABS_DATABASE_URL")]
    database_url: Option<String>,
    /// REST address [default: 127.0.0.1:8080].
    #[arg(long, env = "ABS_HTTP")]
    http: Option<std::net::SocketAddr>,
    /// gRPC address for workers [default: 127.0.0.1:50051].
    #[arg(long, env = "ABS_GRPC")]
    grpc: Option<std::net::SocketAddr>,
    /// Serve a non-loopback address without tokens.
    #[arg(long, env = "ABS_ALLOW_INSECURE")]
    allow_insecure: bool,
    /// Lease length in seconds: a job whose worker stops heartbeating is leased again after it
    /// [default: 30].
    #[arg(long, env = "ABS_LEASE_SECONDS")]
    lease_seconds: Option<f64>,
    /// Seconds between lease sweeps [default: 5].
    #[arg(long, env = "ABS_SWEEP_SECONDS")]
    sweep_seconds: Option<f64>,
    /// Attempts per job before its experiment fails [default: 5].
    #[arg(long, env = "ABS_MAX_ATTEMPTS")]
    max_attempts: Option<i64>,
    /// First retry delay in seconds, doubled per attempt [default: 1].
    #[arg(long, env = "ABS_RETRY_SECONDS")]
    retry_seconds: Option<f64>,
    /// Largest upload body in bytes, and largest demonstration set stored (as its canonical
    /// JSON); other JSON requests take 1 MiB at most [default: 67108864].
    #[arg(long, env = "ABS_MAX_BODY_BYTES")]
    max_body_bytes: Option<usize>,
    /// Most memory one request's demonstration sets may take once read (an upload's set, or a
    /// launch's or comparison's sets together), counted as 8 bytes a number and 48 a row
    /// (1 MiB to 64 GiB) [default: 134217728].
    #[arg(long, env = "ABS_MAX_REQUEST_MEMORY")]
    max_request_memory: Option<usize>,
    /// The URLs clients reach the REST API at, comma-separated (e.g. https://abs.example.org),
    /// besides loopback and the bound address: requests naming any other host get 421.
    #[arg(long, env = "ABS_PUBLIC_URL", value_delimiter = ',')]
    public_url: Vec<String>,
    /// Origins (scheme://host:port, comma-separated) whose pages may change state and open the
    /// teleop socket besides this coordinator's own, e.g. a development server's; none by
    /// default.
    #[arg(long, env = "ABS_ALLOW_ORIGIN", value_delimiter = ',')]
    allow_origin: Vec<String>,
    /// Teleoperation sessions at once (1–1,000) [default: 8].
    #[arg(long, env = "ABS_TELEOP_SESSIONS")]
    teleop_sessions: Option<usize>,
    /// Server-Sent Event streams open at once without the API token (1–100,000), and as many
    /// again for clients that show it [default: 256].
    #[arg(long, env = "ABS_MAX_EVENT_STREAMS")]
    max_event_streams: Option<usize>,
    /// Event streams one client address may hold open at once without the API token
    /// (1–100,000) [default: 16].
    #[arg(long, env = "ABS_MAX_EVENT_STREAMS_PER_CLIENT")]
    max_event_streams_per_client: Option<usize>,
    /// What an experiment keeps of its iterations' policies once it ends: `all`, or `selected`
    /// (only the deployed one; the iteration records stay) [default: all].
    #[arg(long, env = "ABS_RETENTION")]
    retention: Option<String>,
    /// Days that workers not heard from, and the events and attempts of deleted runs (and of
    /// no experiment), are kept before they are pruned; 0 keeps them for ever (0–36500)
    /// [default: 7].
    #[arg(long, env = "ABS_PRUNE_AFTER_DAYS")]
    prune_after_days: Option<u32>,
    /// The directory learner states and iterations' policies are kept in (created if missing;
    /// every replica on the database must share it), or `database` to keep them in the
    /// database [default: beside an SQLite file, `PATH-states`; in the database on Postgres].
    #[arg(long, env = "ABS_STATE_DIR")]
    state_dir: Option<PathBuf>,
    /// Learner states and policies smaller than this many bytes stay in the database even with
    /// a state directory; 0 puts every one in the directory (0–268435456) [default: 262144].
    #[arg(long, env = "ABS_INLINE_STATE_BYTES")]
    inline_state_bytes: Option<usize>,
    /// Serve REST and gRPC over TLS with this PEM certificate chain (needs --tls-key).
    #[arg(long, env = "ABS_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The PEM private key of --tls-cert.
    #[arg(long, env = "ABS_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Uploads, launches and evaluation requests one client address may make a minute
    /// (0–100,000; 0: no limit), a minute's worth at once at most [default: 600].
    #[arg(long, env = "ABS_RATE_LIMIT")]
    rate_limit: Option<u32>,
    /// A TOML file with any of the settings above (snake_case keys); flags and ABS_*
    /// variables take precedence.
    #[arg(long, env = "ABS_CONFIG")]
    config: Option<PathBuf>,
}

#[derive(Debug, Args)]
struct UpArgs {
    #[command(flatten)]
    serve: ServeArgs,
    /// Where the SQLite database lives unless --database-url is given.
    #[arg(long, env = "ABS_DATA_DIR", default_value = "abs-data")]
    data_dir: PathBuf,
    /// Local workers [default: one per core].
    #[arg(long, env = "ABS_WORKERS")]
    workers: Option<usize>,
    /// With --tls-cert: the CA certificate the local workers check it against [default: the
    /// certificate itself, for a self-signed one]. The certificate must name localhost (or the
    /// gRPC address, when that is neither loopback nor every address).
    #[arg(long, env = "ABS_TLS_CA")]
    tls_ca: Option<PathBuf>,
}

#[derive(Debug, Args)]
struct WorkerArgs {
    /// The coordinators' gRPC addresses, comma-separated (replicas on one database), e.g.
    /// http://10.0.0.1:50051,http://10.0.0.2:50051: the worker fails over between them.
    #[arg(long, env = "ABS_COORDINATOR", value_delimiter = ',', required = true)]
    coordinator: Vec<String>,
    /// Jobs at once, one thread each.
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// The worker's id (default: host name and a random suffix).
    #[arg(long)]
    id: Option<String>,
    /// The PEM CA certificate that https:// coordinators' certificates are checked against.
    #[arg(long, env = "ABS_TLS_CA")]
    tls_ca: Option<PathBuf>,
}

#[derive(Debug, Subcommand)]
enum DemoCommand {
    /// Fly the synthetic demonstrator and save its episodes (format from the extension:
    /// .json, .csv or .npz); prints the set's statistics as JSON.
    Generate(GenerateArgs),
    /// Print a demonstration file's statistics.
    Stats(StatsArgs),
    /// Convert a demonstration file to another format (from the output's extension).
    Convert(ConvertArgs),
}

#[derive(Debug, Args)]
struct GenerateArgs {
    /// fixed-altitude, climb, descend or combined.
    #[arg(long)]
    task: Task,
    /// Number of episodes.
    #[arg(long)]
    episodes: usize,
    /// Seed of the set: the same seed makes the same file.
    #[arg(long)]
    seed: u64,
    /// Output file (.json, .csv or .npz).
    #[arg(long)]
    out: PathBuf,
    /// Threads to fly episodes on (default: one per core); the file does not depend on it.
    #[arg(long)]
    threads: Option<usize>,
    /// The pilot's skill: expert, human or novice (docs/data.md, "Skill levels"); unset, the
    /// default pilot, the bundled sets'.
    #[arg(long)]
    skill: Option<abs_core::demonstrator::Skill>,
    /// The pilot's settings as a JSON object of `DemonstratorConfig` fields, in place of the
    /// skill level's (e.g. '{"divided_attention": 0.3}').
    #[arg(long)]
    demonstrator: Option<String>,
}

#[derive(Debug, Args)]
struct StatsArgs {
    /// The demonstration file (.json, .csv or .npz).
    file: PathBuf,
    /// The task, for formats that do not record it (CSV, NPZ); must match a JSON file's own.
    #[arg(long)]
    task: Option<Task>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
struct ConvertArgs {
    /// The input file (.json, .csv or .npz).
    input: PathBuf,
    /// The output: a file (.json, .csv or .npz), or with `--to imitation` the dataset's
    /// directory, with `--to minari` Minari's data directory (`MINARI_DATASETS_PATH`).
    output: PathBuf,
    /// The task, for inputs that do not record it.
    #[arg(long)]
    task: Option<Task>,
    /// The output format: json, csv, npz (default: from the output's extension), imitation
    /// (imitation's Hugging Face datasets directory) or minari (a Minari 0.5 dataset).
    #[arg(long)]
    to: Option<String>,
    /// The Minari dataset id (with `--to minari`; default `abs/<task>-v0`).
    #[arg(long)]
    dataset_id: Option<String>,
}

#[derive(Debug, Args)]
struct TrainArgs {
    /// abs (sub-task demonstrations, combined task), irl or bc (demonstrations of the task).
    #[arg(long)]
    method: MethodArg,
    /// The task to learn.
    #[arg(long)]
    task: Task,
    /// Demonstration files (.json, .csv, .npz), each as PATH or TASK:PATH; CSV and NPZ files
    /// take their task from the prefix or, for irl and bc, from --task.
    #[arg(long, num_args = 1.., required = true)]
    demos: Vec<PathBuf>,
    /// Experiment settings (TOML or JSON); unset fields take the paper's defaults.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Seed of the run.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Output directory: policy.safetensors, experiment.json, t-per-iteration.svg.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum MethodArg {
    Abs,
    Irl,
    Bc,
}

/// Where a coordinator's REST API is, and its token.
#[derive(Debug, Args)]
struct CoordinatorArgs {
    /// The coordinator's REST API (plain HTTP).
    #[arg(long, env = "ABS_COORDINATOR_URL", default_value = "http://127.0.0.1:8080")]
    coordinator: String,
    /// The API token, if the coordinator has one (sent as a bearer token).
    #[arg(long, env = "ABS_API_TOKEN", hide_env_values = true)]
    token: Option<String>,
}

#[derive(Debug, Args)]
struct SweepArgs {
    /// The sweep: {name, comparison, grid, seeds, random} as JSON.
    #[arg(long)]
    spec: PathBuf,
    /// Wait until none of it is pending or running, then print the grouped table.
    #[arg(long)]
    wait: bool,
    #[command(flatten)]
    coordinator: CoordinatorArgs,
}

#[derive(Debug, Args)]
struct ExportArgs {
    /// An experiment's id.
    #[arg(long, conflicts_with = "sweep")]
    experiment: Option<String>,
    /// A sweep's id (its grouped table).
    #[arg(long)]
    sweep: Option<String>,
    /// An experiment's table: iterations, dqn or steps.
    #[arg(long, default_value = "iterations")]
    table: String,
    /// csv or arrow.
    #[arg(long, default_value = "csv")]
    format: String,
    /// Where to write it (standard output without).
    #[arg(long)]
    output: Option<PathBuf>,
    #[command(flatten)]
    coordinator: CoordinatorArgs,
}

#[derive(Debug, Args)]
struct EvaluateArgs {
    /// Who flies: a learned `policy` (--policy) or the synthetic `demonstrator`.
    #[arg(long, value_enum, default_value_t = AgentArg::Policy)]
    agent: AgentArg,
    /// A policy file written by `abs train` or `abs reproduce` (with --agent policy).
    #[arg(long)]
    policy: Option<PathBuf>,
    /// The task (must be the policy's).
    #[arg(long)]
    task: Task,
    /// Combined only: the four patterns, e.g. 1,2,3,4 (default: drawn from the seed).
    #[arg(long)]
    sequence: Option<String>,
    /// The test case's seed (in the evaluation seed space, never a training seed).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Which steps the errors are over: `in-view` (every UGV inside the image; the steps with
    /// a UGV out of view are counted as lost) or `all-steps` (every step, unbounded once the
    /// group leaves the image).
    #[arg(long, default_value = "in-view")]
    errors: abs_core::metrics::ErrorSteps,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum AgentArg {
    Policy,
    Demonstrator,
}

#[derive(Debug, Args)]
struct ReproduceArgs {
    /// The shortened protocol (a few minutes) instead of the paper's.
    #[arg(long)]
    quick: bool,
    /// Output directory.
    #[arg(long, default_value = "reproduce")]
    out: PathBuf,
    /// Seed of the protocol.
    #[arg(long, default_value_t = 1, conflicts_with = "seeds")]
    seed: u64,
    /// Run the protocol for each of these seeds (comma-separated), in parallel, and report each
    /// seed's tables and the across-seed table.
    #[arg(long, value_delimiter = ',', num_args = 1..)]
    seeds: Option<Vec<u64>>,
    /// Runs at once (default: all of them, sharing the cores, which balances the three long
    /// combined runs over any number of cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Override the IRL iterations of the primitive tasks.
    #[arg(long)]
    primitive_iterations: Option<usize>,
    /// Override the IRL iterations of the combined task.
    #[arg(long)]
    combined_iterations: Option<usize>,
    /// Override the DQN episodes per iteration.
    #[arg(long)]
    dqn_episodes: Option<usize>,
    /// Override the Monte-Carlo rollouts per feature-expectation estimate.
    #[arg(long)]
    monte_carlo_episodes: Option<usize>,
    /// How the apprenticeship runs deploy a policy: unset, each run's default (`ensemble` on
    /// combined, `closest` on the primitive tasks); or `closest`, `ensemble`, `worst-kind`,
    /// `euclidean`, `mixture` for all of them.
    #[arg(long, value_parser = parse_selection)]
    selection: Option<abs_core::irl::Selection>,
    /// Which steps the tables' errors are over: `in-view` (every UGV inside the image; the
    /// steps with a UGV out of view are their own column) or `all-steps` (every step).
    #[arg(long, default_value = "in-view")]
    errors: abs_core::metrics::ErrorSteps,
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Environment steps per second on one thread, physics included, one line per task.
    Sim {
        /// Environment steps per measurement.
        #[arg(long, default_value_t = 50_000)]
        steps: usize,
        /// Measurements per task; the median is reported.
        #[arg(long, default_value_t = 3)]
        repeats: usize,
    },
    /// A batch of small experiments through the embedded coordinator with 1 and N local
    /// workers: wall time, speed-up and coordinator time per job.
    Service {
        /// Independent experiments in the batch.
        #[arg(long, default_value_t = 4)]
        experiments: usize,
        /// Workers of the second measurement.
        #[arg(long, default_value_t = 2)]
        workers: usize,
        /// IRL iterations per experiment.
        #[arg(long, default_value_t = 4)]
        iterations: usize,
        /// DQN episodes per iteration.
        #[arg(long, default_value_t = 50)]
        episodes: usize,
    },
    /// The overview's server time with many experiments stored, and the delay from an
    /// iteration's transaction to an SSE client.
    Dashboard {
        /// Experiments stored.
        #[arg(long, default_value_t = 1000)]
        experiments: usize,
        /// Overview requests; the median is reported.
        #[arg(long, default_value_t = 5)]
        repeats: usize,
    },
    /// A sweep's page with a grid of points × seeds stored, each experiment with its
    /// iterations and figures: the page's, the grouped JSON's and the t chart's server time.
    Sweep {
        /// Values on each of the two axes.
        #[arg(long, default_value_t = 3)]
        grid: usize,
        /// Seeds.
        #[arg(long, default_value_t = 10)]
        seeds: usize,
        /// Iteration records per experiment.
        #[arg(long, default_value_t = 50)]
        iterations: usize,
        /// Requests of each; the median is reported.
        #[arg(long, default_value_t = 5)]
        repeats: usize,
    },
    /// The control plane under load: coordinators (`abs serve` processes) driven by simulated
    /// workers over real gRPC that complete every job at once with realistic payloads;
    /// completions per second and CPU per job, on SQLite and on Postgres with one and two
    /// replicas, with small and default-size learner states.
    ControlPlane {
        /// Simulated workers, comma-separated (one measurement each).
        #[arg(long, value_delimiter = ',', default_value = "16,64")]
        workers: Vec<usize>,
        /// Seconds measured per configuration, after 2 s of warm-up.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// A Postgres server on which scratch databases are made (its URL names any existing
        /// database); without it, SQLite only.
        #[arg(long, env = "ABS_BENCH_POSTGRES")]
        postgres: Option<String>,
        /// Learner-state sizes: small (the climb learner, 1,000 transitions) and default (the
        /// combined learner with its full default replay memory, ≈ 8 MB).
        #[arg(long, value_delimiter = ',', default_value = "small,default")]
        states: Vec<String>,
        /// The `abs` binary to run the coordinators from [default: this one], to measure
        /// another build beside this one.
        #[arg(long)]
        coordinator_binary: Option<PathBuf>,
        /// Where the coordinators keep learner states: `directory` (one scratch directory the
        /// replicas share), `database`, or `default` (no `--state-dir` given: what a build
        /// before the flag needs).
        #[arg(long, default_value = "directory", value_parser = ["directory", "database", "default"])]
        states_in: String,
        /// The simulated workers report whole learner states, as builds before deltas did,
        /// rather than what an iteration changed.
        #[arg(long)]
        whole_states: bool,
        /// The coordinators' `--inline-state-bytes` [default: theirs].
        #[arg(long)]
        inline_state_bytes: Option<usize>,
    },
    /// DQN updates per second (batch 32) on one thread, one line per network.
    Learner {
        /// Updates per measurement.
        #[arg(long, default_value_t = 3000)]
        updates: usize,
        /// Measurements per network; the median is reported.
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// The learner backend: native, or tch in a build with `--features tch`.
        #[arg(long, default_value = "native", value_parser = ["native", "tch"])]
        backend: String,
        /// The tch device: cpu, cuda or cuda:N (default: `ABS_TCH_DEVICE`, else cuda:0 where
        /// CUDA is available, else cpu).
        #[arg(long)]
        device: Option<String>,
    },
}

/// The settings a TOML file may give.
#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct ServeFile {
    database_url: Option<String>,
    http: Option<std::net::SocketAddr>,
    grpc: Option<std::net::SocketAddr>,
    allow_insecure: Option<bool>,
    lease_seconds: Option<f64>,
    sweep_seconds: Option<f64>,
    max_attempts: Option<i64>,
    retry_seconds: Option<f64>,
    max_body_bytes: Option<usize>,
    max_request_memory: Option<usize>,
    public_url: Option<Vec<String>>,
    allow_origin: Option<Vec<String>>,
    teleop_sessions: Option<usize>,
    max_event_streams: Option<usize>,
    max_event_streams_per_client: Option<usize>,
    retention: Option<String>,
    prune_after_days: Option<u32>,
    state_dir: Option<PathBuf>,
    inline_state_bytes: Option<usize>,
    tls_cert: Option<PathBuf>,
    tls_key: Option<PathBuf>,
    rate_limit: Option<u32>,
}

fn seconds(value: f64, flag: &str) -> anyhow::Result<std::time::Duration> {
    if !(value.is_finite() && value > 0.0) {
        anyhow::bail!("--{flag} must be a positive number of seconds, got {value}");
    }
    Ok(std::time::Duration::from_secs_f64(value))
}

fn coordinator_options(
    args: ServeArgs,
    embedded: bool,
) -> anyhow::Result<service::CoordinatorOptions> {
    use anyhow::Context;
    let file: ServeFile = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read {}", path.display()))?;
            toml::from_str(&text).with_context(|| format!("{}", path.display()))?
        }
        None => ServeFile::default(),
    };
    let database_url = args.database_url.or(file.database_url);
    let database_url = match database_url {
        Some(url) => url,
        // abs up fills in its data directory.
        None if embedded => String::new(),
        None => anyhow::bail!("abs serve needs --database-url (sqlite://PATH or postgres://...)"),
    };
    let defaults = coordinator::Settings::default();
    let max_attempts = args.max_attempts.or(file.max_attempts).unwrap_or(defaults.max_attempts);
    if max_attempts < 1 {
        anyhow::bail!("--max-attempts must be at least 1, got {max_attempts}");
    }
    let teleop_sessions =
        args.teleop_sessions.or(file.teleop_sessions).unwrap_or(http::DEFAULT_TELEOP_SESSIONS);
    if !(1..=1_000).contains(&teleop_sessions) {
        anyhow::bail!("--teleop-sessions must be 1 to 1000, got {teleop_sessions}");
    }
    let event_streams =
        args.max_event_streams.or(file.max_event_streams).unwrap_or(http::DEFAULT_EVENT_STREAMS);
    if !(1..=100_000).contains(&event_streams) {
        anyhow::bail!("--max-event-streams must be 1 to 100000, got {event_streams}");
    }
    let event_streams_per_client = args
        .max_event_streams_per_client
        .or(file.max_event_streams_per_client)
        .unwrap_or(http::streams::DEFAULT_PER_CLIENT);
    if !(1..=100_000).contains(&event_streams_per_client) {
        anyhow::bail!(
            "--max-event-streams-per-client must be 1 to 100000, got {event_streams_per_client}"
        );
    }
    let retention = match args.retention.or(file.retention).as_deref() {
        None | Some("all") => coordinator::Retention::All,
        Some("selected") => coordinator::Retention::Selected,
        Some(other) => anyhow::bail!("--retention must be all or selected, got {other:?}"),
    };
    let tls = match (args.tls_cert.or(file.tls_cert), args.tls_key.or(file.tls_key)) {
        (Some(cert), Some(key)) => Some(tls::TlsFiles { cert, key }),
        (None, None) => None,
        _ => anyhow::bail!("--tls-cert and --tls-key go together: give both or neither"),
    };
    let inline_state_bytes = args
        .inline_state_bytes
        .or(file.inline_state_bytes)
        .unwrap_or(coordinator::store::INLINE_STATE_BYTES);
    if inline_state_bytes > 256 << 20 {
        anyhow::bail!("--inline-state-bytes must be 0 to 268435456, got {inline_state_bytes}");
    }
    let client_rate = args.rate_limit.or(file.rate_limit).unwrap_or(http::DEFAULT_CLIENT_RATE);
    if client_rate > 100_000 {
        anyhow::bail!("--rate-limit must be 0 to 100000 a minute, got {client_rate}");
    }
    let token = |name: &str| std::env::var(name).ok().filter(|t| !t.is_empty());
    let body_limit =
        args.max_body_bytes.or(file.max_body_bytes).unwrap_or(http::DEFAULT_BODY_LIMIT);
    if body_limit < 1024 {
        anyhow::bail!("--max-body-bytes must be at least 1024, got {body_limit}");
    }
    let settings = coordinator::Settings {
        lease: args
            .lease_seconds
            .or(file.lease_seconds)
            .map_or(Ok(defaults.lease), |s| seconds(s, "lease-seconds"))?,
        sweep: args
            .sweep_seconds
            .or(file.sweep_seconds)
            .map_or(Ok(defaults.sweep), |s| seconds(s, "sweep-seconds"))?,
        max_attempts,
        backoff: args
            .retry_seconds
            .or(file.retry_seconds)
            .map_or(Ok(defaults.backoff), |s| seconds(s, "retry-seconds"))?,
        retention,
        request_memory: args
            .max_request_memory
            .or(file.max_request_memory)
            .unwrap_or(coordinator::DEFAULT_REQUEST_MEMORY),
        stored_set_bytes: body_limit,
        prune_after: match args.prune_after_days.or(file.prune_after_days) {
            None => Some(coordinator::DEFAULT_PRUNE_AFTER),
            Some(0) => None,
            Some(days) if days <= 36_500 => {
                Some(std::time::Duration::from_secs(u64::from(days) * 24 * 3600))
            }
            Some(days) => anyhow::bail!("--prune-after-days must be 0 to 36500, got {days}"),
        },
    };
    if !((1 << 20)..=(64 << 30)).contains(&settings.request_memory) {
        anyhow::bail!(
            "--max-request-memory must be 1 MiB to 64 GiB, got {} bytes",
            settings.request_memory
        );
    }
    settings.check().map_err(anyhow::Error::msg)?;
    Ok(service::CoordinatorOptions {
        tls,
        client_rate,
        state_dir: args.state_dir.or(file.state_dir),
        inline_state_bytes,
        database_url,
        http: args.http.or(file.http).unwrap_or_else(|| ([127, 0, 0, 1], 8080).into()),
        grpc: args.grpc.or(file.grpc).unwrap_or_else(|| ([127, 0, 0, 1], 50051).into()),
        api_token: token("ABS_API_TOKEN"),
        worker_token: token("ABS_WORKER_TOKEN"),
        allow_insecure: args.allow_insecure || file.allow_insecure.unwrap_or(false),
        settings,
        body_limit,
        teleop_sessions,
        event_streams,
        event_streams_per_client,
        public_urls: if args.public_url.is_empty() {
            file.public_url.unwrap_or_default()
        } else {
            args.public_url
        },
        allowed_origins: if args.allow_origin.is_empty() {
            file.allow_origin.unwrap_or_default()
        } else {
            args.allow_origin
        },
    })
}

/// Run `command` until it ends or the first SIGTERM or SIGINT, which drops it (and with it
/// whatever it started: the processes a benchmark starts end when their handles go) and ends
/// the command with an error.
async fn stoppable(command: impl Future<Output = anyhow::Result<()>>) -> anyhow::Result<()> {
    let stop = tokio_util::sync::CancellationToken::new();
    service::on_signals(stop.clone());
    tokio::select! {
        result = command => result,
        () = stop.cancelled() => Err(anyhow::anyhow!("interrupted")),
    }
}

/// Run an async command on a multi-threaded runtime.
fn runtime<F, Fut>(command: F) -> anyhow::Result<()>
where
    F: FnOnce() -> Fut,
    Fut: Future<Output = anyhow::Result<()>>,
{
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    runtime.block_on(command())
}

/// The service's own events at `info`, its dependencies' at `warn`, unless `ABS_LOG` says
/// otherwise (an `EnvFilter` directive, e.g. `debug` or `warn,abs::http=info`).
const DEFAULT_LOG: &str = "warn,abs=info,abs_server=info,abs_worker=info,abs_core=info";

fn init_logs(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_env("ABS_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(DEFAULT_LOG));
    // A log line that cannot be written is dropped: with `log_internal_errors` on, the logger
    // reports the failure with `eprintln!`, which panics when stderr is a closed pipe.
    let logs = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .log_internal_errors(false);
    match format {
        LogFormat::Text => {
            logs.with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr())).init();
        }
        LogFormat::Json => logs.json().with_current_span(true).with_span_list(false).init(),
    }
}

/// A selection rule as configs name it (`closest`, `worst-kind`, ...).
fn parse_selection(name: &str) -> Result<abs_core::irl::Selection, String> {
    serde_json::from_value(serde_json::Value::String(name.to_owned())).map_err(|_| {
        format!("{name:?} is not one of closest, ensemble, worst-kind, euclidean, mixture")
    })
}

fn client(args: &CoordinatorArgs) -> anyhow::Result<cli::client::Client> {
    cli::client::Client::new(&args.coordinator, args.token.clone())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    init_logs(cli.log_format);
    if let Err(message) = abs_core::learner::kernel::configured() {
        service::say(format_args!("error: {message}"));
        return ExitCode::from(2);
    }
    let result = match cli.command {
        Command::Demo(DemoCommand::Generate(args)) => {
            commands::demo_generate(&commands::Generate {
                task: args.task,
                episodes: args.episodes,
                seed: args.seed,
                out: &args.out,
                threads: args.threads,
                skill: args.skill,
                demonstrator: args.demonstrator.as_deref(),
            })
        }
        Command::Demo(DemoCommand::Stats(args)) => {
            commands::demo_stats(&args.file, args.task, args.json)
        }
        Command::Demo(DemoCommand::Convert(args)) => commands::demo_convert(
            &args.input,
            &args.output,
            args.task,
            args.to.as_deref(),
            args.dataset_id.as_deref(),
        ),
        Command::Train(args) => {
            let method = match args.method {
                MethodArg::Abs => abs_core::experiment::Method::Abs,
                MethodArg::Irl => abs_core::experiment::Method::Irl,
                MethodArg::Bc => abs_core::experiment::Method::Bc,
            };
            commands::train(
                method,
                args.task,
                &args.demos,
                args.config.as_deref(),
                args.seed,
                &args.out,
            )
        }
        Command::Evaluate(args) => commands::evaluate(
            match (args.agent, &args.policy) {
                (AgentArg::Demonstrator, None) => commands::Agent::Demonstrator,
                (AgentArg::Policy, Some(path)) => commands::Agent::Policy(path),
                (AgentArg::Demonstrator, Some(_)) => {
                    service::say(format_args!(
                        "error: --policy goes with --agent policy, not demonstrator"
                    ));
                    return ExitCode::from(2);
                }
                (AgentArg::Policy, None) => {
                    service::say(format_args!("error: --agent policy needs --policy FILE"));
                    return ExitCode::from(2);
                }
            },
            args.task,
            args.sequence.as_deref(),
            args.seed,
            args.errors,
            args.json,
        ),
        Command::Reproduce(args) => {
            let mut protocol = if args.quick {
                reproduce::Protocol::quick(args.seed)
            } else {
                reproduce::Protocol::full(args.seed)
            };
            protocol.primitive_iterations =
                args.primitive_iterations.unwrap_or(protocol.primitive_iterations);
            protocol.combined_iterations =
                args.combined_iterations.unwrap_or(protocol.combined_iterations);
            protocol.dqn_episodes = args.dqn_episodes.unwrap_or(protocol.dqn_episodes);
            protocol.monte_carlo_episodes =
                args.monte_carlo_episodes.unwrap_or(protocol.monte_carlo_episodes);
            protocol.selection = args.selection.or(protocol.selection);
            let seeds = args.seeds.clone().unwrap_or_else(|| vec![args.seed]);
            reproduce::reproduce(protocol, &seeds, &args.out, args.threads, args.errors)
        }
        Command::Up(args) => {
            let workers = args
                .workers
                .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            coordinator_options(args.serve, true).and_then(|coordinator| {
                runtime(move || {
                    service::up(service::UpOptions {
                        coordinator,
                        data_dir: args.data_dir,
                        workers,
                        tls_ca: args.tls_ca,
                    })
                })
            })
        }
        Command::Serve(args) => coordinator_options(args, false)
            .and_then(|options| runtime(move || service::serve(options))),
        Command::Worker(args) => runtime(move || async move {
            let shutdown = tokio_util::sync::CancellationToken::new();
            service::on_signals(shutdown.clone());
            let tls_ca = match &args.tls_ca {
                Some(path) => Some(std::fs::read(path).map_err(|error| {
                    anyhow::anyhow!("cannot read --tls-ca {}: {error}", path.display())
                })?),
                None => None,
            };
            abs_worker::run(abs_worker::Options {
                coordinators: args.coordinator,
                token: std::env::var("ABS_WORKER_TOKEN").ok().filter(|t| !t.is_empty()),
                tls_ca,
                jobs: args.jobs,
                id: args.id,
                shutdown,
            })
            .await
        }),
        Command::Bench(BenchCommand::Service { experiments, workers, iterations, episodes }) => {
            runtime(move || {
                stoppable(bench::bench_service(experiments, workers, iterations, episodes))
            })
        }
        Command::Bench(BenchCommand::Dashboard { experiments, repeats }) => {
            runtime(move || stoppable(bench::bench_dashboard(experiments, repeats)))
        }
        Command::Bench(BenchCommand::Sweep { grid, seeds, iterations, repeats }) => {
            runtime(move || stoppable(bench::bench_sweep(grid, seeds, iterations, repeats)))
        }
        Command::Bench(BenchCommand::ControlPlane {
            workers,
            seconds,
            postgres,
            states,
            coordinator_binary,
            states_in,
            whole_states,
            inline_state_bytes,
        }) => runtime(move || {
            stoppable(bench::bench_control_plane(bench::ControlPlaneBench {
                workers,
                seconds,
                postgres,
                states,
                coordinator: coordinator_binary,
                states_in: match states_in.as_str() {
                    "directory" => bench::StatesIn::Directory,
                    "database" => bench::StatesIn::Database,
                    _ => bench::StatesIn::Default,
                },
                whole_states,
                inline_state_bytes,
            }))
        }),
        Command::Sweep(args) => {
            client(&args.coordinator).and_then(|c| cli::client::sweep(&c, &args.spec, args.wait))
        }
        Command::Export(args) => client(&args.coordinator).and_then(|c| {
            cli::client::export(
                &c,
                args.experiment.as_deref(),
                args.sweep.as_deref(),
                &args.table,
                &args.format,
                args.output.as_deref(),
            )
        }),
        Command::Bench(BenchCommand::Sim { steps, repeats }) => commands::bench_sim(steps, repeats),
        Command::Bench(BenchCommand::Learner { updates, repeats, backend, device }) => {
            let backend = if backend == "tch" {
                abs_core::learner::Backend::Tch
            } else {
                abs_core::learner::Backend::Native
            };
            commands::bench_learner(updates, repeats, backend, device.as_deref())
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            service::say(format_args!("error: {error:#}"));
            ExitCode::FAILURE
        }
    }
}
