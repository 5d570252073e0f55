//! A `stepstone score` case: an error, or a case that scores, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use stepstone::commands::score::{parse, score};

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(case) = parse(text) {
        let _ = score(&case);
    }
});
