//! The evaluator process: serves batches of one run's service over iceoryx2.
//!
//! `stepstone run` spawns these by itself; started by hand with `--service NAME` (the name
//! `stepstone run --service NAME` was given), it attaches to a running learner.

use clap::Parser;
use stepstone_evaluator::kernel::Kernel;
use stepstone_evaluator::server::{ServeOptions, serve};
use stepstone_shared::wire::Sizing;

#[derive(Debug, Parser)]
#[command(name = "stepstone-evaluator", version, about = "stepstone's evaluator process (iceoryx2 zero-copy).")]
struct Args {
    /// The run's service name.
    #[arg(long)]
    service: String,
    /// Pin to this CPU core.
    #[arg(long)]
    core: Option<usize>,
    /// Exit when this process (the learner) is gone.
    #[arg(long)]
    parent: Option<u32>,
    /// Evaluator processes the service is sized for (must match the learner's).
    #[arg(long, default_value_t = stepstone_shared::wire::DEFAULT_SIZING.max_evaluators)]
    max_evaluators: usize,
    /// Largest batch part in floats (must match the learner's).
    #[arg(long, default_value_t = stepstone_shared::wire::DEFAULT_SIZING.max_batch_floats)]
    max_batch_floats: usize,
    /// Largest result part in outcomes (must match the learner's).
    #[arg(long, default_value_t = stepstone_shared::wire::DEFAULT_SIZING.max_result_outcomes)]
    max_result_outcomes: usize,
    /// The rollout kernel [default: the fastest this CPU runs].
    #[arg(long)]
    kernel: Option<String>,
    /// Run at this nice value, 0-19 (`stepstone` starts its evaluators at 10, below its own
    /// threads, which feed them).
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u8).range(0..=19))]
    nice: u8,
    /// Forget a world no batch has used for this many seconds (its learner sends it again
    /// when it needs it).
    #[arg(long, default_value_t = stepstone_evaluator::server::FORGET_WORLDS_AFTER.as_secs_f64(), value_parser = positive_seconds)]
    forget_worlds_after: f64,
}

fn positive_seconds(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(s) if s.is_finite() && s > 0.0 && s < 1e9 => Ok(s),
        _ => Err(format!("`{text}`: give a number of seconds above 0 and below 10^9")),
    }
}

fn main() {
    let args = Args::parse();
    let kernel = match args.kernel.as_deref().map(Kernel::from_name) {
        None => Kernel::best(),
        Some(Some(k)) if k.available() => k,
        Some(_) => fail(2, "--kernel: unknown kernel or not available on this CPU"),
    };
    let options = ServeOptions {
        service: args.service,
        core: args.core,
        parent_pid: args.parent,
        kernel,
        nice: args.nice,
        forget_after: std::time::Duration::from_secs_f64(args.forget_worlds_after),
        sizing: Sizing {
            max_evaluators: args.max_evaluators,
            max_batch_floats: args.max_batch_floats,
            max_result_outcomes: args.max_result_outcomes,
            ..stepstone_shared::wire::DEFAULT_SIZING
        },
    };
    // Started by hand in a terminal, a closed terminal stops it as Ctrl-C does.
    stepstone_evaluator::server::catch_hangup();
    if let Err(e) = serve(&options) {
        fail(1, &e);
    }
}

fn fail(code: i32, message: &str) -> ! {
    use std::io::Write;
    // Not `eprintln!`: with stderr closed it would panic, and exit 101 in place of `code`.
    let _ = writeln!(std::io::stderr().lock(), "stepstone-evaluator: error: {message}");
    std::process::exit(code)
}
