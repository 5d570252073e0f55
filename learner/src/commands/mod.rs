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
