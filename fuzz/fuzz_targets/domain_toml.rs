//! A domain TOML (an experiment's `[rover.domain]`, `serve --domain`, a world sample from the
//! learner): an error or a domain, never a panic; a domain round-trips through its TOML.
#![no_main]

use libfuzzer_sys::fuzz_target;
use stepstone_shared::Domain;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(domain) = Domain::from_toml(text) {
        let again = Domain::from_toml(&domain.to_toml()).expect("a domain's own TOML parses");
        assert_eq!(again, domain);
    }
});
