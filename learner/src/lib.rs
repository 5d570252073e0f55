//! stepstone's learners, experiments and command line.

pub mod cli;
pub mod commands;
pub mod failure;
pub mod output;
