//! A sweep file (`stepstone sweep FILE`): an error or a sweep, never a panic. Experiment files
//! it names are looked for in an empty folder, so only presets resolve.
#![no_main]

use libfuzzer_sys::fuzz_target;
use stepstone::sweep::Sweep;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let _ = Sweep::parse(text, std::path::Path::new("/nonexistent-stepstone-fuzz"));
});
