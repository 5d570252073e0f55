//! Writing to standard output and standard error (the one place that prints).

use std::io::Write;

use crate::failure::Failure;

/// Writes one line to standard error, whatever becomes of it: a log line that cannot be
/// written (stderr a pipe into `head` that has exited, a terminal gone) must not stop a run
/// that would otherwise finish and write its results. `eprintln!` panics there.
pub fn log_line(line: &str) {
    let _ = writeln!(std::io::stderr().lock(), "{line}");
}

/// Prints one line to standard output; a closed pipe is not an error worth a panic.
pub fn print_line(line: &str) -> Result<(), Failure> {
    let mut stdout = std::io::stdout().lock();
    match writeln!(stdout, "{line}").and_then(|()| stdout.flush()) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        Err(e) => Err(Failure::runtime(format!("standard output: {e}"))),
    }
}
