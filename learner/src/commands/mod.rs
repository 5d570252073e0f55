//! One module per subcommand.

pub mod run;
pub mod score;
