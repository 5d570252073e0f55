//! One module per subcommand.

pub mod bench;
pub mod run;
pub mod score;

use stepstone_evaluator::Kernel;

use crate::failure::Failure;

/// The `--kernel` argument: a kernel this CPU runs, or the fastest one.
pub fn kernel_arg(name: Option<&str>) -> Result<Kernel, Failure> {
    let Some(name) = name else { return Ok(Kernel::best()) };
    let names: Vec<&str> = Kernel::ALL.iter().map(|k| k.name()).collect();
    let kernel = Kernel::from_name(name)
        .ok_or_else(|| Failure::input(format!("--kernel: unknown kernel `{name}` ({})", names.join(", "))))?;
    if !kernel.available() {
        return Err(Failure::input(format!("--kernel: `{name}` does not run on this CPU")));
    }
    Ok(kernel)
}

/// `stepstone evaluator`: the evaluator process's loop, in this executable.
pub fn evaluator(args: &crate::cli::EvaluatorArgs) -> Result<(), Failure> {
    let kernel = kernel_arg(args.kernel.as_deref())?;
    let options = stepstone_evaluator::server::ServeOptions {
        service: args.service.clone(),
        core: args.core,
        parent_pid: args.parent,
        kernel,
        sizing: stepstone_shared::wire::Sizing {
            max_evaluators: args.max_evaluators,
            max_batch_floats: args.max_batch_floats,
            max_result_outcomes: args.max_result_outcomes,
            ..stepstone_shared::wire::DEFAULT_SIZING
        },
    };
    stepstone_evaluator::server::serve(&options).map_err(Failure::Runtime)
}
