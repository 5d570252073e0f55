//! The evaluator as a library: build an evaluator from a domain config and a world seed,
//! evaluate a batch of team weights, read per-agent G, D, D++, `c_i` and G-call counts, and
//! get the trajectories when asked.
//!
//! ```sh
//! cargo run --release -p stepstone-evaluator --example evaluate
//! ```

#![allow(clippy::print_stdout)]

use stepstone_evaluator::{Batch, Evaluator, Trajectory};
use stepstone_shared::{AgentOutcome, Domain, RewardKind};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // Any rover-domain TOML (every SPEC option is a field); here 9 rovers of 3 types.
    let domain = Domain::from_toml("rovers = [3, 3, 3]\npois = 15\nrequirements = [1, 1, 1]")?;
    let mut evaluator = Evaluator::for_seed(&domain, 42);

    // Four teams of 9 policies with 101 weights each, team-major, then rover-major.
    let teams = 4;
    let weights: Vec<f32> = (0..teams * evaluator.team_len()).map(|k| ((k * 37 % 101) as f32 / 50.0) - 1.0).collect();
    let failed = vec![false; domain.n_rovers()];
    let batch = Batch { weights: &weights, failed: &failed, kind: RewardKind::Dpp };

    let mut out = vec![AgentOutcome::default(); teams * domain.n_rovers()];
    let mut trajectories: Vec<Trajectory> = Vec::new();
    evaluator.evaluate_recording(&batch, &mut out, &mut trajectories)?;

    for (team, agents) in out.chunks_exact(domain.n_rovers()).enumerate() {
        println!("team {team}: G = {:.4}", agents[0].g);
        for (rover, a) in agents.iter().enumerate() {
            println!("  rover {rover}: D = {:8.4}  D++ = {:8.4}  c = {}  calls to G = {}", a.d, a.dpp, a.c, a.g_calls);
        }
        let end = trajectories[team].position(domain.steps, 0);
        println!("  rover 0 ends at ({:.2}, {:.2})", end[0], end[1]);
    }

    // Without trajectories (the fast lane kernel): the same rewards, bit for bit.
    let mut again = vec![AgentOutcome::default(); out.len()];
    evaluator.evaluate(&batch, &mut again)?;
    assert_eq!(again, out);
    Ok(())
}
