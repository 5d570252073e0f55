//! stepstone's learners, experiments and command line.

pub mod bench;
pub mod ccea;
pub mod cli;
pub mod client;
pub mod commands;
pub mod eval;
pub mod experiment;
pub mod failure;
pub mod ipc;
pub mod mutation;
pub mod output;
pub mod plots;
pub mod results;
pub mod runner;
pub mod stateless;
pub mod stats;
pub mod sweep;
