//! An experiment file (`stepstone run FILE`): an error or an experiment, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use stepstone::experiment::{Experiment, Overrides};

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let _ = Experiment::parse(text, &Overrides::default());
});
