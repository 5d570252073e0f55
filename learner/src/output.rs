//! Writing to standard output from the binary (the one place that prints).

use std::io::Write;

use crate::failure::Failure;

/// Prints one line to standard output; a closed pipe is not an error worth a panic.
pub fn print_line(line: &str) -> Result<(), Failure> {
    let mut stdout = std::io::stdout().lock();
    match writeln!(stdout, "{line}").and_then(|()| stdout.flush()) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        Err(e) => Err(Failure::runtime(format!("standard output: {e}"))),
    }
}
