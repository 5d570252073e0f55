//! What teams of random policies do in a setting: the policies of generation 0, every weight
//! drawn `N(0, 1)` (SPEC section 5), in the worlds of an experiment's trials. It prints how
//! often such a team scores G > 0 and how its rovers move: path length, how far each gets from
//! its start, how much it turns per step, how far the team spreads. A rover whose outputs
//! change little turns by about the same angle every step (its heading follows its step, and
//! its outputs are in its own frame), so it circles near where it started.
//!
//! ```sh
//! cargo run --release -p stepstone-evaluator --example random_teams               # fig5.9
//! cargo run --release -p stepstone-evaluator --example random_teams -- 50 30 domain.toml
//! ```
//! Arguments: the number of worlds (the worlds of trials `0..`, seeded as `stepstone run`
//! seeds them from the experiment seed 1; default 50), of teams per world (default 30, a
//! generation's batch) and a domain TOML file (the `[rover.domain]` table of an experiment,
//! without its header; by default the fig5.9 setting).

use std::io::Write;

use rand::RngExt;
use rand_distr::StandardNormal;
use stepstone_evaluator::{Batch, Evaluator, Trajectory};
use stepstone_shared::rng::{Stream, stream_rng, trial_seed};
use stepstone_shared::{AgentOutcome, Domain, RewardKind};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let count = |at: usize, default: usize| -> Result<usize, String> {
        args.get(at).map_or(Ok(default), |s| s.parse().map_err(|e| format!("argument {}: {s:?}: {e}", at + 1)))
    };
    let (worlds, teams) = (count(0, 50)?, count(1, 30)?);
    let domain = match args.get(2) {
        Some(path) => {
            let text = std::fs::read_to_string(path).map_err(|e| format!("{path}: {e}"))?;
            Domain::from_toml(&text).map_err(|e| format!("{path}: {e}"))?
        }
        None => Domain::from_toml("rovers = [3, 3, 3]\npois = 15\nrequirements = [1, 1, 3]")?,
    };
    if worlds == 0 || teams == 0 {
        return Err("the numbers of worlds and of teams must be at least 1".into());
    }

    let n = domain.n_rovers();
    let failed = vec![false; n];
    let mut scored = Vec::new();
    let mut rovers = Rovers::default();
    let mut spread = Vec::new();
    for world in 0..worlds {
        let mut evaluator = Evaluator::for_seed(&domain, trial_seed(1, world as u64));
        let mut rng = stream_rng(world as u64, Stream::Init, 0);
        let weights: Vec<f32> = (0..teams * evaluator.team_len()).map(|_| rng.sample(StandardNormal)).collect();
        let batch = Batch { weights: &weights, failed: &failed, kind: RewardKind::G };
        let mut outcomes = vec![AgentOutcome::default(); teams * n];
        let mut trajectories = Vec::new();
        evaluator.evaluate_recording(&batch, &mut outcomes, &mut trajectories)?;
        scored.extend(outcomes.chunks_exact(n).map(|team| f64::from(team[0].g)));
        for trajectory in &trajectories {
            rovers.add(trajectory, n, domain.steps);
            spread.push(team_radius(trajectory, n, domain.steps));
        }
    }

    let positive = scored.iter().filter(|&&g| g > 0.0).count();
    let mean_g = scored.iter().sum::<f64>() / scored.len() as f64;
    let mut out = std::io::stdout().lock();
    writeln!(out, "{worlds} worlds x {teams} random teams ({n} rovers, {} steps)", domain.steps)?;
    writeln!(out, "teams with G > 0: {:.1}% (mean G {mean_g:.3})", 100.0 * positive as f64 / scored.len() as f64)?;
    writeln!(out, "per rover (median, 90th percentile):")?;
    for (name, values) in [
        ("path length", &mut rovers.path),
        ("distance from start at the end", &mut rovers.end),
        ("farthest from start", &mut rovers.farthest),
        ("turn per step (degrees)", &mut rovers.turn),
        ("team: mean distance from its centre", &mut spread),
    ] {
        match (quantile(values, 0.5), quantile(values, 0.9)) {
            (Some(m), Some(p)) => writeln!(out, "  {name:<36} {m:7.2} {p:7.2}")?,
            _ => writeln!(out, "  {name:<36}       -       -")?,
        }
    }
    Ok(())
}

/// Per-rover measures of the trajectories seen so far.
#[derive(Default)]
struct Rovers {
    path: Vec<f64>,
    end: Vec<f64>,
    farthest: Vec<f64>,
    turn: Vec<f64>,
}

impl Rovers {
    fn add(&mut self, trajectory: &Trajectory, n: usize, steps: usize) {
        for j in 0..n {
            let at = |t: usize| trajectory.position(t, j).map(f64::from);
            let start = at(0);
            let (mut path, mut farthest) = (0.0f64, 0.0f64);
            let mut previous: Option<[f64; 2]> = None;
            for t in 1..=steps {
                let (a, b) = (at(t - 1), at(t));
                let step = [b[0] - a[0], b[1] - a[1]];
                path += step[0].hypot(step[1]);
                farthest = farthest.max((b[0] - start[0]).hypot(b[1] - start[1]));
                if let Some(p) = previous {
                    // The angle from the previous step to this one.
                    let turn = (p[0] * step[1] - p[1] * step[0]).atan2(p[0] * step[0] + p[1] * step[1]);
                    self.turn.push(turn.abs().to_degrees());
                }
                previous = Some(step);
            }
            let end = at(steps);
            self.path.push(path);
            self.end.push((end[0] - start[0]).hypot(end[1] - start[1]));
            self.farthest.push(farthest);
        }
    }
}

/// The mean distance of a team's rovers from their centre at the last state.
fn team_radius(trajectory: &Trajectory, n: usize, steps: usize) -> f64 {
    let at: Vec<[f64; 2]> = (0..n).map(|j| trajectory.position(steps, j).map(f64::from)).collect();
    let centre = [at.iter().map(|p| p[0]).sum::<f64>() / n as f64, at.iter().map(|p| p[1]).sum::<f64>() / n as f64];
    at.iter().map(|p| (p[0] - centre[0]).hypot(p[1] - centre[1])).sum::<f64>() / n as f64
}

/// The `q` quantile (nearest rank) of `values`, which it sorts; `None` if there are none.
fn quantile(values: &mut [f64], q: f64) -> Option<f64> {
    values.sort_by(f64::total_cmp);
    let last = values.len().checked_sub(1)?;
    Some(values[(last as f64 * q).round() as usize])
}
