//! The command line, as clap derive types. Converted once into validated configs by the
//! subcommand modules; nothing else in the crate sees these types.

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
    /// Score one JSON case (a recorded trajectory) with G, D and D++; prints one JSON result.
    Score(ScoreArgs),
    /// Run an experiment (a preset such as `fig5.3`, or a TOML file) and write its results folder.
    Run(RunArgs),
    /// List the shipped presets.
    Presets,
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
    /// Worker threads [default: one per available CPU].
    #[arg(long)]
    pub workers: Option<usize>,
    /// Do not draw plots.
    #[arg(long)]
    pub no_plots: bool,
}

#[derive(Debug, clap::Args)]
pub struct ScoreArgs {
    /// The JSON case; standard input when absent or `-`.
    pub file: Option<PathBuf>,
}
