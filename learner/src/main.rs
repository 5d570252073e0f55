use clap::Parser;
use stepstone::cli::{Cli, Command};
use stepstone::commands;
use stepstone::failure::Failure;

fn main() {
    let cli = Cli::parse();
    let result: Result<(), Failure> = match &cli.command {
        Command::Score(args) => commands::score::run(args),
        Command::Run(args) => commands::run::run(args),
        Command::Bench(args) => commands::bench::run(args),
        Command::Evaluator(args) => commands::evaluator(args),
        Command::Serve(args) => commands::serve::run(args),
        Command::Sweep(args) => commands::sweep::run(args),
        Command::Evaluate(args) => commands::evaluate(args),
        Command::Presets => {
            let lines: Vec<String> = stepstone::experiment::PRESETS
                .iter()
                .map(|(name, text)| {
                    let first = text.lines().next().unwrap_or("").trim_start_matches("# ");
                    format!("{name:8} {first}")
                })
                .collect();
            stepstone::output::print_line(&lines.join("\n"))
        }
    };
    if let Err(failure) = result {
        stepstone::output::log_line(&format!("stepstone: error: {failure}"));
        std::process::exit(failure.exit_code());
    }
}
