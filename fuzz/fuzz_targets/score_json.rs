//! A `stepstone score` case: an error, or a case that scores, never a panic; the reward
//! engine's fast paths (one type, a constant number of types, the full team's counterfactual
//! without checks) give the bits of its general path.
#![no_main]

use libfuzzer_sys::fuzz_target;
use stepstone::commands::score::{ScoreOutput, parse, score, score_with};
use stepstone_evaluator::RewardEngine;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(case) = parse(text) {
        let bits = |o: &ScoreOutput| {
            let rewards = o.rewards.iter().map(|r| (r.d.to_bits(), r.dpp.to_bits(), r.c, r.g_calls));
            (o.g.to_bits(), rewards.collect::<Vec<_>>())
        };
        let fast = score(&case);
        let general = score_with(&mut RewardEngine::general_only(), &case);
        assert_eq!(bits(&fast), bits(&general), "fast {fast:?}, general {general:?}");
    }
});
