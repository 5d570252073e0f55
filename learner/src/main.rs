use clap::Parser;
use stepstone::cli::{Cli, Command};
use stepstone::commands;
use stepstone::failure::Failure;

fn main() {
    let cli = Cli::parse();
    let result: Result<(), Failure> = match &cli.command {
        Command::Score(args) => commands::score::run(args),
    };
    if let Err(failure) = result {
        #[allow(clippy::print_stderr)]
        {
            eprintln!("stepstone: error: {failure}");
        }
        std::process::exit(failure.exit_code());
    }
}
