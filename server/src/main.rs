//! The `abs` command-line binary: parses flags and calls the commands, nothing more.

use std::path::PathBuf;
use std::process::ExitCode;

use abs_core::Task;
use clap::{Args, Parser, Subcommand};

mod bundled;
mod commands;
mod reproduce;
mod svg;

/// Apprenticeship Bootstrapping: learn to fly a UAV over three UGVs from demonstrations of
/// simpler tasks.
#[derive(Debug, Parser)]
#[command(name = "abs", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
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
    /// The output file (.json, .csv or .npz).
    output: PathBuf,
    /// The task, for inputs that do not record it.
    #[arg(long)]
    task: Option<Task>,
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

#[derive(Debug, Args)]
struct EvaluateArgs {
    /// A policy file written by `abs train` or `abs reproduce`.
    #[arg(long)]
    policy: PathBuf,
    /// The task (must be the policy's).
    #[arg(long)]
    task: Task,
    /// Combined only: the four patterns, e.g. 1,2,3,4 (default: drawn from the seed).
    #[arg(long)]
    sequence: Option<String>,
    /// The test case's seed (in the evaluation seed space, never a training seed).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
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
    #[arg(long, default_value_t = 1)]
    seed: u64,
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
    /// DQN updates per second (batch 32) on one thread, one line per network.
    Learner {
        /// Updates per measurement.
        #[arg(long, default_value_t = 3000)]
        updates: usize,
        /// Measurements per network; the median is reported.
        #[arg(long, default_value_t = 3)]
        repeats: usize,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo(DemoCommand::Generate(args)) => {
            commands::demo_generate(args.task, args.episodes, args.seed, &args.out, args.threads)
        }
        Command::Demo(DemoCommand::Stats(args)) => {
            commands::demo_stats(&args.file, args.task, args.json)
        }
        Command::Demo(DemoCommand::Convert(args)) => {
            commands::demo_convert(&args.input, &args.output, args.task)
        }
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
            &args.policy,
            args.task,
            args.sequence.as_deref(),
            args.seed,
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
            reproduce::reproduce(protocol, &args.out, args.threads)
        }
        Command::Bench(BenchCommand::Sim { steps, repeats }) => commands::bench_sim(steps, repeats),
        Command::Bench(BenchCommand::Learner { updates, repeats }) => {
            commands::bench_learner(updates, repeats)
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}
