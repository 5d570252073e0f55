//! What teams of random policies do in a setting: policies drawn as generation 0's are, every
//! weight `N(0, 1)` (SPEC section 5), in the worlds of an experiment's trials. It prints how
//! often such a team scores G > 0 and how its rovers move: path length, how far each gets from
//! its start, how much it turns per step, how far the team spreads. A rover whose outputs
//! change little turns by about the same angle every step (its heading follows its step, and
//! its outputs are in its own frame), so it circles near where it started.
//!
//! ```sh
//! cargo run --release -p stepstone-evaluator --example random_teams               # fig5.9
//! cargo run --release -p stepstone-evaluator --example random_teams -- 50 30 results/fig5.5/config.toml
//! ```
//! Arguments: the number of worlds (the worlds of trials `0..`, seeded as `stepstone run`
//! seeds them from the experiment's seed: an experiment file's `seed`, else 1; default 50), of
//! teams per world (default 30, a generation's batch) and an experiment file (its
//! `[rover.domain]`; a swept parameter keeps the file's own value) or a domain TOML file; by
//! default the fig5.9 setting.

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
    let mut seed = 1;
    let domain = match args.get(2) {
        Some(path) => {
            let text = std::fs::read_to_string(path).map_err(|e| format!("{path}: {e}"))?;
            // An experiment file's domain is its `[rover.domain]` table.
            let table: toml::Table = text.parse().map_err(|e| format!("{path}: {e}"))?;
            if let Some(value) = table.get("seed") {
                seed =
                    value.as_integer().and_then(|s| u64::try_from(s).ok()).ok_or(format!("{path}: seed: {value}"))?;
            }
            let text = match table.get("rover").and_then(|r| r.get("domain")) {
                Some(domain) => toml::to_string(domain).map_err(|e| format!("{path}: [rover.domain]: {e}"))?,
                None if table.contains_key("name") => {
                    return Err(format!("{path}: an experiment without a [rover.domain] table").into());
                }
                None => text,
            };
            Domain::from_toml(&text).map_err(|e| format!("{path}: {e}"))?
        }
        None => Domain::from_toml("rovers = [3, 3, 3]\npois = 15\nrequirements = [1, 1, 3]")?,
    };
    if worlds == 0 || teams == 0 {
        return Err("the numbers of worlds and of teams must be at least 1".into());
    }

    let n = domain.n_rovers();
    let failed = vec![false; n];
    let mut measures = Measures::default();
    for world in 0..worlds {
        let mut evaluator = Evaluator::for_seed(&domain, trial_seed(seed, world as u64));
        let mut rng = stream_rng(world as u64, Stream::Init, 0);
        let weights: Vec<f32> = (0..teams * evaluator.team_len()).map(|_| rng.sample(StandardNormal)).collect();
        let batch = Batch { weights: &weights, failed: &failed, kind: RewardKind::G };
        let mut outcomes = vec![AgentOutcome::default(); teams * n];
        let mut trajectories = Vec::new();
        evaluator.evaluate_recording(&batch, &mut outcomes, &mut trajectories)?;
        for (team, trajectory) in outcomes.chunks_exact(n).zip(&trajectories) {
            measures.add(f64::from(team[0].g), trajectory, n, domain.steps);
        }
    }
    match measures.report(&mut std::io::stdout().lock(), worlds, teams, &domain) {
        // Output cut short (a pipe into `head`) is no failure.
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        result => Ok(result?),
    }
}

/// What the teams seen so far scored and how their rovers moved.
#[derive(Default)]
struct Measures {
    /// Per team: its G.
    g: Vec<f64>,
    /// Per team: the mean distance of its rovers from their centre at the end.
    spread: Vec<f64>,
    /// Per rover: its path's length, its distance from its start at the end and the farthest.
    path: Vec<f64>,
    end: Vec<f64>,
    farthest: Vec<f64>,
    /// Per rover and step but the first: the angle from its previous step to this one.
    turn: Vec<f64>,
}

impl Measures {
    fn add(&mut self, g: f64, trajectory: &Trajectory, n: usize, steps: usize) {
        self.g.push(g);
        let at = |t: usize, j: usize| trajectory.position(t, j).map(f64::from);
        let ends: Vec<[f64; 2]> = (0..n).map(|j| at(steps, j)).collect();
        let centre =
            [ends.iter().map(|p| p[0]).sum::<f64>() / n as f64, ends.iter().map(|p| p[1]).sum::<f64>() / n as f64];
        self.spread.push(ends.iter().map(|p| (p[0] - centre[0]).hypot(p[1] - centre[1])).sum::<f64>() / n as f64);
        for (j, end) in ends.iter().enumerate() {
            let start = at(0, j);
            let (mut path, mut farthest) = (0.0f64, 0.0f64);
            let mut previous: Option<[f64; 2]> = None;
            for t in 1..=steps {
                let (a, b) = (at(t - 1, j), at(t, j));
                let step = [b[0] - a[0], b[1] - a[1]];
                path += step[0].hypot(step[1]);
                farthest = farthest.max((b[0] - start[0]).hypot(b[1] - start[1]));
                if let Some(p) = previous {
                    let turn = (p[0] * step[1] - p[1] * step[0]).atan2(p[0] * step[0] + p[1] * step[1]);
                    self.turn.push(turn.abs().to_degrees());
                }
                previous = Some(step);
            }
            self.path.push(path);
            self.end.push((end[0] - start[0]).hypot(end[1] - start[1]));
            self.farthest.push(farthest);
        }
    }

    fn report(&mut self, out: &mut impl Write, worlds: usize, teams: usize, domain: &Domain) -> std::io::Result<()> {
        let positive = self.g.iter().filter(|&&g| g > 0.0).count();
        let mean_g = self.g.iter().sum::<f64>() / self.g.len() as f64;
        writeln!(out, "{worlds} worlds x {teams} random teams ({} rovers, {} steps)", domain.n_rovers(), domain.steps)?;
        writeln!(out, "teams with G > 0: {:.1}% (mean G {mean_g:.3})", 100.0 * positive as f64 / self.g.len() as f64)?;
        writeln!(out, "per rover (median, 90th percentile):")?;
        for (name, values) in [
            ("path length", &mut self.path),
            ("distance from start at the end", &mut self.end),
            ("farthest from start", &mut self.farthest),
            ("turn per step (degrees)", &mut self.turn),
            ("team: mean distance from its centre", &mut self.spread),
        ] {
            match (quantile(values, 0.5), quantile(values, 0.9)) {
                (Some(m), Some(p)) => writeln!(out, "  {name:<36} {m:7.2} {p:7.2}")?,
                _ => writeln!(out, "  {name:<36}       -       -")?,
            }
        }
        Ok(())
    }
}

/// The `q` quantile (nearest rank) of `values`, which it sorts; `None` if there are none.
fn quantile(values: &mut [f64], q: f64) -> Option<f64> {
    values.sort_by(f64::total_cmp);
    let last = values.len().checked_sub(1)?;
    Some(values[(last as f64 * q).round() as usize])
}
