//! How a command fails, and the exit code that goes with it.

use std::fmt;

/// A failed command: bad input (exit 2, nothing started) or a failure while running (exit 1).
#[derive(Debug)]
pub enum Failure {
    /// The user's input is wrong: a config, a case, a path, an argument.
    Input(String),
    /// Something failed while running.
    Runtime(String),
    /// The user interrupted the run (exit 130); finished work was kept.
    Interrupted(String),
}

impl Failure {
    pub fn input(message: impl Into<String>) -> Failure {
        Failure::Input(message.into())
    }

    pub fn runtime(message: impl Into<String>) -> Failure {
        Failure::Runtime(message.into())
    }

    pub fn exit_code(&self) -> i32 {
        match self {
            Failure::Input(_) => 2,
            Failure::Runtime(_) => 1,
            Failure::Interrupted(_) => 130,
        }
    }
}

impl fmt::Display for Failure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Failure::Input(m) | Failure::Runtime(m) | Failure::Interrupted(m) => f.write_str(m),
        }
    }
}

impl From<anyhow::Error> for Failure {
    fn from(e: anyhow::Error) -> Failure {
        Failure::Runtime(format!("{e:#}"))
    }
}
