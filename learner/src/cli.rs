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
}

#[derive(Debug, clap::Args)]
pub struct ScoreArgs {
    /// The JSON case; standard input when absent or `-`.
    pub file: Option<PathBuf>,
}
