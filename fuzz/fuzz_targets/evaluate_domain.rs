//! Any small valid domain, evaluated: no panic, and the exact kernels (`scalar`, `baseline`,
//! `portable`) give the same bits, as they promise on every machine; the fast kernel this CPU
//! runs, if any, gives finite rewards. The input is two bytes (team count, seed and failed
//! rovers) and then the domain's TOML.
#![no_main]

use libfuzzer_sys::fuzz_target;
use stepstone_evaluator::{Batch, Evaluator, Kernel};
use stepstone_shared::{AgentOutcome, Domain, RewardKind};

fuzz_target!(|data: &[u8]| {
    let Some((head, rest)) = data.split_first_chunk::<2>() else { return };
    let Ok(text) = std::str::from_utf8(rest) else { return };
    let Ok(domain) = Domain::from_toml(text) else { return };
    // Small enough that a run of the scalar kernel stays in milliseconds.
    if domain.n_rovers() > 24 || domain.n_pois > 24 || domain.steps > 30 || domain.hidden > 16 {
        return;
    }
    // 1 to 20 teams: one lane group, a full one, and more than one.
    let teams = 1 + head[0] as usize % 20;
    let seed = u64::from(head[1]);
    let n = domain.n_rovers();
    let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let weights: Vec<f32> = (0..teams * n * domain.n_weights())
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 40) as f32 / (1u64 << 22) as f32 - 2.0
        })
        .collect();
    // Every third rover failed when the seed's bit for it is set.
    let failed: Vec<bool> = (0..n).map(|j| j % 3 == 0 && (head[1] >> (j % 8)) & 1 == 1).collect();
    let run = |kernel: Kernel, kind: RewardKind| -> Option<Vec<AgentOutcome>> {
        let mut evaluator = Evaluator::for_seed(&domain, seed).with_kernel(kernel)?;
        let mut out = vec![AgentOutcome::default(); teams * n];
        evaluator.evaluate(&Batch { weights: &weights, failed: &failed, kind }, &mut out).expect("a valid batch");
        Some(out)
    };
    let bits = |o: &AgentOutcome| (o.g.to_bits(), o.d.to_bits(), o.dpp.to_bits(), o.c, o.g_calls);
    for kind in [RewardKind::G, RewardKind::Dpp] {
        let scalar = run(Kernel::Scalar, kind).expect("scalar runs everywhere");
        for kernel in [Kernel::Baseline, Kernel::Portable] {
            let other = run(kernel, kind).expect("exact kernels run everywhere");
            for (k, (a, b)) in scalar.iter().zip(&other).enumerate() {
                assert_eq!(bits(a), bits(b), "{kind:?}, agent {k}: scalar {a:?}, {} {b:?}", kernel.name());
            }
        }
        let best = Kernel::best();
        if !best.exact() {
            let fast = run(best, kind).expect("the best kernel runs here");
            for o in &fast {
                assert!(o.g.is_finite() && o.g >= 0.0 && o.d.is_finite() && o.dpp.is_finite(), "{o:?}");
            }
        }
    }
});
