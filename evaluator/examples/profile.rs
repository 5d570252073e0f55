//! A fixed amount of work for instruction-count profiling: `batches` batches of 30 random
//! teams of the standard setting (12 rovers, 10 POIs, coupling 3; or, with `heterogeneous`,
//! the fig5.9 setting, with `mixed` the fig5.7 one), one reward kind, one kernel; weights spread uniformly in about
//! `[-2, 2]`, or with `normal` drawn `N(0, 1)` as `stepstone bench` draws them (rovers then
//! stay closer together: more observers per POI). Counts, unlike times, repeat on a noisy
//! machine:
//!
//! ```sh
//! cargo build --release -p stepstone-evaluator --example profile
//! valgrind --tool=callgrind target/release/examples/profile avx2 dpp 100
//! ```
//! (valgrind cannot run AVX-512 code; the AVX2 kernel's counts stand in for it.)

#![allow(clippy::print_stdout)]

use rand::RngExt;
use rand_distr::StandardNormal;
use stepstone_evaluator::{Batch, Evaluator, Kernel};
use stepstone_shared::rng::{Stream, stream_rng};
use stepstone_shared::{AgentOutcome, Domain, RewardKind};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let kernel = args.first().map_or(Some(Kernel::best()), |k| Kernel::from_name(k)).ok_or("unknown kernel")?;
    let kind = match args.get(1).map_or("dpp", String::as_str) {
        "g" => RewardKind::G,
        "d" => RewardKind::D,
        "dpp" => RewardKind::Dpp,
        other => return Err(format!("unknown reward kind {other:?} (g, d, dpp)").into()),
    };
    let batches: usize = args.get(2).map_or(Ok(100), |b| b.parse())?;
    // Then any of: `heterogeneous`, the fig5.9 setting (9 rovers of 3 types, 15 POIs,
    // requirements [1, 1, 3]), which takes the reward engine's general path; `mixed`, the
    // fig5.7 setting (the same with requirements [1, 1, 1]); `normal`.
    let mut text = "rovers = [12]\npois = 10\ncoupling = 3";
    let mut normal = false;
    for word in args.iter().skip(3) {
        match word.as_str() {
            "heterogeneous" => text = "rovers = [3, 3, 3]\npois = 15\nrequirements = [1, 1, 3]",
            // The fig5.7 setting: one observer of each type.
            "mixed" => text = "rovers = [3, 3, 3]\npois = 15\nrequirements = [1, 1, 1]",
            "normal" => normal = true,
            other => return Err(format!("unknown option {other:?} (heterogeneous, mixed, normal)").into()),
        }
    }
    let domain = Domain::from_toml(text)?;
    let mut evaluator = Evaluator::for_seed(&domain, 1).with_kernel(kernel).ok_or("kernel does not run here")?;
    let teams = 30;
    let len = teams * evaluator.team_len();
    let weights: Vec<f32> = if normal {
        let mut rng = stream_rng(1, Stream::Init, 0);
        (0..len).map(|_| rng.sample::<f32, _>(StandardNormal)).collect()
    } else {
        // A cheap deterministic spread of weights in about [-2, 2].
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        (0..len)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 40) as f32 / (1u64 << 22) as f32 - 2.0
            })
            .collect()
    };
    let failed = vec![false; domain.n_rovers()];
    let batch = Batch { weights: &weights, failed: &failed, kind };
    let mut out = vec![AgentOutcome::default(); teams * domain.n_rovers()];
    let start = std::time::Instant::now();
    let mut checksum = 0.0f64;
    for _ in 0..batches {
        evaluator.evaluate(&batch, &mut out)?;
        checksum += out.iter().map(|a| (a.g + a.d + a.dpp) as f64).sum::<f64>();
    }
    let per_team = start.elapsed().as_secs_f64() / (batches * teams) as f64;
    println!("{} {:?}: {:.2} us per team (checksum {checksum:.6})", kernel.name(), kind, per_team * 1e6);
    Ok(())
}
