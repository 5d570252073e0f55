//! The command line, as clap derive types. Converted once into validated configs by the
//! subcommand modules; nothing else in the crate sees these types.
//!
//! The doc comments of the types' fields are clap's `--help` text, written for the terminal
//! (`<name>` is a placeholder there, not an HTML tag).
#![allow(rustdoc::invalid_html_tags)]

use std::path::PathBuf;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "stepstone",
    version,
    about = "Fast, exact D++ rover-domain research: learners, experiments, rewards."
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Score one JSON case (a recorded trajectory) with G, D and D++; prints one JSON result
    /// (with --lines, one per line of JSON Lines).
    Score(ScoreArgs),
    /// Run an experiment (a preset such as `fig5.3`, or a TOML file) and write its results folder.
    Run(RunArgs),
    /// List the shipped presets.
    Presets,
    /// Team evaluations per second of the fast path and of the scalar reference.
    Bench(BenchArgs),
    /// Run, inspect or aggregate a sweep (a TOML grid of experiments, seeds and parameters).
    Sweep(SweepArgs),
    /// Serve rewards to other optimisers over iceoryx2 (protocol: docs/protocol.md).
    Serve(ServeArgs),
    /// Evaluate a batch of team weights in-process and print the rewards as JSON.
    Evaluate(EvaluateArgs),
    /// Serve as an evaluator process (what `stepstone-evaluator` does; used when that
    /// executable is not installed next to this one).
    #[command(hide = true)]
    Evaluator(EvaluatorArgs),
}

#[derive(Debug, clap::Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct SweepArgs {
    #[command(subcommand)]
    pub action: Option<SweepAction>,
    #[command(flatten)]
    pub run: SweepRunArgs,
}

#[derive(Debug, clap::Args)]
pub struct SweepRunArgs {
    /// The sweep file; runs every trial that has no result file yet.
    pub file: Option<PathBuf>,
    /// The sweep's folder [default: results/sweeps/<name>].
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub evaluation: EvaluationArgs,
    /// Write a Slurm job-array script instead of running, and print how to submit it.
    #[arg(long)]
    pub slurm: bool,
    /// Trials per array task.
    #[arg(long, default_value_t = 1)]
    pub chunk: usize,
    /// Array tasks running at once (`%` limit).
    #[arg(long, default_value_t = 16)]
    pub max_running: usize,
}

#[derive(Debug, Subcommand)]
pub enum SweepAction {
    /// What is done and what is missing.
    Status {
        file: PathBuf,
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Build each cell's curves, summary and plots from the trial files.
    Aggregate {
        file: PathBuf,
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        no_plots: bool,
    },
    /// Run trials `index .. index + count` in-process (what a Slurm array task does).
    RunTrial {
        file: PathBuf,
        #[arg(long)]
        index: usize,
        #[arg(long, default_value_t = 1)]
        count: usize,
        #[arg(long)]
        out: Option<PathBuf>,
        /// The rollout kernel [default: portable, exact on every machine].
        #[arg(long)]
        kernel: Option<String>,
    },
}

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// The domain, a TOML table of the rover domain [default: the standard setting].
    #[arg(long)]
    pub domain: Option<PathBuf>,
    /// The world seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Evaluator processes, at most 64 [default: one per available CPU, at most 64].
    #[arg(long)]
    pub workers: Option<usize>,
    /// The service name clients connect to.
    #[arg(long, default_value = "stepstone")]
    pub service: String,
    /// Do not pin evaluator processes to cores.
    #[arg(long, conflicts_with = "in_process")]
    pub no_pin: bool,
    /// Evaluate in this process on `--workers` threads (each request's teams split over them),
    /// with no evaluator processes: two process wake-ups fewer per request.
    #[arg(long)]
    pub in_process: bool,
}

#[derive(Debug, clap::Args)]
pub struct EvaluateArgs {
    /// The domain TOML [default: the standard setting].
    #[arg(long)]
    pub domain: Option<PathBuf>,
    /// The world seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// G, D or Dpp.
    #[arg(long, default_value = "Dpp")]
    pub kind: String,
    /// Raw little-endian f32 weights, `teams x rovers x weights per policy`.
    #[arg(long)]
    pub weights: PathBuf,
}

#[derive(Debug, clap::Args)]
pub struct EvaluatorArgs {
    #[arg(long)]
    pub service: String,
    #[arg(long)]
    pub core: Option<usize>,
    #[arg(long)]
    pub parent: Option<u32>,
    #[arg(long)]
    pub max_evaluators: usize,
    #[arg(long)]
    pub max_batch_floats: usize,
    #[arg(long)]
    pub max_result_outcomes: usize,
    #[arg(long)]
    pub kernel: Option<String>,
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u8).range(0..=19))]
    pub nice: u8,
}

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Rovers per team (POIs scale alike unless --pois is given).
    #[arg(long, default_value_t = 12)]
    pub rovers: u32,
    #[arg(long)]
    pub pois: Option<u32>,
    #[arg(long, default_value_t = 3)]
    pub coupling: u32,
    /// Teams per batch.
    #[arg(long, default_value_t = 30)]
    pub teams: u32,
    /// Seconds per measurement (six measurements in all).
    #[arg(long, default_value_t = 2.0)]
    pub seconds: f64,
    /// The rollout kernel of the fast path [default: the fastest this CPU runs].
    #[arg(long)]
    pub kernel: Option<String>,
    /// Skip the reference (for large teams, where it takes hours); its rates print as 0.
    #[arg(long)]
    pub no_reference: bool,
    /// End to end instead: D++ team evaluations per second in-process on one thread and
    /// through 1 and 2 evaluator processes, at each of `--sizes` teams per batch.
    #[arg(long)]
    pub end_to_end: bool,
    /// Through the Rust client against the running `stepstone serve --service NAME`
    /// (standard setting), at each of `--sizes` teams per request.
    #[arg(long)]
    pub client: Option<String>,
    /// Teams per batch (per request) of `--end-to-end` and `--client`, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "30,3000")]
    pub sizes: Vec<u32>,
}

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// A preset name (`stepstone presets` lists them) or the path of an experiment TOML file.
    pub experiment: String,
    /// Trials per reward (and per swept value).
    #[arg(long)]
    pub trials: Option<u32>,
    /// Generations (rover domain) or episodes (stateless domain).
    #[arg(long)]
    pub generations: Option<u32>,
    /// The experiment seed; trial seeds derive from it.
    #[arg(long)]
    pub seed: Option<u64>,
    /// The results folder [default: results/<date>-<experiment>].
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub evaluation: EvaluationArgs,
    /// The iceoryx2 service name of this run, so that `stepstone-evaluator --service NAME`
    /// started by hand can attach [default: a fresh name per run].
    #[arg(long, conflicts_with = "in_process")]
    pub service: Option<String>,
    /// Do not draw plots.
    #[arg(long)]
    pub no_plots: bool,
}

/// How trials are evaluated (shared by `run` and `sweep`).
#[derive(Debug, clap::Args)]
pub struct EvaluationArgs {
    /// Evaluator processes, at most 64 (threads with --in-process, any number) [default: one
    /// per available CPU, at most 64 processes].
    #[arg(long)]
    pub workers: Option<usize>,
    /// Evaluate inside this process (rayon threads), with no evaluator processes.
    #[arg(long)]
    pub in_process: bool,
    /// Do not pin evaluator processes to cores.
    #[arg(long, conflicts_with = "in_process")]
    pub no_pin: bool,
    /// The rollout kernel [default: the fastest this CPU runs]: scalar, baseline, portable
    /// (exact: the same bits on every machine), avx2, avx512 (fast: deterministic on one CPU
    /// model, statistically equal rollouts).
    #[arg(long)]
    pub kernel: Option<String>,
}

#[derive(Debug, clap::Args)]
pub struct ScoreArgs {
    /// The JSON case (with --lines, the cases); standard input when absent or `-`.
    pub file: Option<PathBuf>,
    /// JSON Lines: one case per line in, one result per line out, each written as soon as its
    /// line is read (a bad line's result is `{"line": N, "error": ...}`); blank lines are skipped.
    #[arg(long)]
    pub lines: bool,
}
