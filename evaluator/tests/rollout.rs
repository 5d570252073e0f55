//! The `f32` rollout against the `f64` reference, and determinism of evaluation.
#![allow(clippy::print_stderr)]

use rand::RngExt;
use rand_distr::StandardNormal;
use stepstone_evaluator::reference::{self, RoverState};
use stepstone_evaluator::rollout::{Rollout, TeamState};
use stepstone_evaluator::{Batch, BatchError, Evaluator, Kernel, World};
use stepstone_shared::rng::{Stream, stream_rng};
use stepstone_shared::{AgentOutcome, Domain, RewardKind};

fn domain(text: &str) -> Domain {
    Domain::from_toml(text).unwrap()
}

fn random_weights(len: usize, seed: u64) -> Vec<f32> {
    let mut rng = stream_rng(seed, Stream::Init, 0);
    (0..len).map(|_| rng.sample::<f32, _>(StandardNormal)).collect()
}

/// From identical states, one fast step and one reference step land within 1e-4 of each
/// other, except where an object sits so close to a quadrant boundary that `f32` and `f64`
/// disagree about its quadrant (rollouts are chaotic). That must stay rare.
#[test]
fn step_matches_reference_from_identical_states() {
    let d = domain("coupling = 3");
    let (mut steps, mut diverged) = (0, 0);
    for seed in 0..40u64 {
        let world = World::generate(&d, seed);
        let weights = random_weights(d.n_rovers() * d.n_weights(), seed);
        let failed = vec![false; d.n_rovers()];
        let mut fast = TeamState::start(&world);
        let mut rollout = Rollout::new();
        for _ in 0..d.steps {
            let mut slow: Vec<RoverState> = (0..d.n_rovers())
                .map(|j| RoverState {
                    x: fast.x[j] as f64,
                    y: fast.y[j] as f64,
                    theta: (fast.sin[j] as f64).atan2(fast.cos[j] as f64),
                })
                .collect();
            reference::step(&d, &world, &weights, &failed, &mut slow);
            rollout.step(&d, &world, &weights, &failed, &mut fast);
            for (j, r) in slow.iter().enumerate() {
                steps += 1;
                let err = (fast.x[j] as f64 - r.x).abs().max((fast.y[j] as f64 - r.y).abs());
                if err > 1e-4 {
                    diverged += 1;
                }
                assert!(err < 1e-4 || diverged * 200 < steps, "too many divergent steps at seed {seed}");
            }
        }
    }
    assert!(steps == 40 * 20 * 12);
    eprintln!("{diverged} of {steps} rover steps diverged");
    assert!(diverged * 1000 <= steps, "{diverged} of {steps} rover steps diverged");
}

/// Sensor inputs from identical states agree with the reference.
#[test]
fn sensing_matches_reference() {
    let d = domain("coupling = 3\nrovers = [9]\npois = 15");
    for seed in 0..50u64 {
        let world = World::generate(&d, seed);
        let state = TeamState::start(&world);
        let mut inputs = vec![0.0; d.n_rovers() * 8];
        stepstone_evaluator::rollout::sense(&world, 1.0, &state, &mut inputs);
        let slow: Vec<RoverState> = (0..d.n_rovers())
            .map(|j| RoverState { x: state.x[j] as f64, y: state.y[j] as f64, theta: world.start_heading[j] as f64 })
            .collect();
        for j in 0..d.n_rovers() {
            let expected = reference::sense(&world, 1.0, &slow, j);
            for q in 0..8 {
                assert!((inputs[j * 8 + q] as f64 - expected[q]).abs() < 1e-4, "seed {seed} rover {j} input {q}");
            }
        }
    }
}

/// Whole rollouts agree with the reference only statistically: count how many do.
#[test]
fn whole_rollouts_mostly_agree_with_reference() {
    let d = domain("coupling = 3");
    let mut agree = 0;
    let total = 100;
    for seed in 0..total {
        let world = World::generate(&d, seed);
        let weights = random_weights(d.n_rovers() * d.n_weights(), 1000 + seed);
        let failed = vec![false; d.n_rovers()];
        let mut evaluator = Evaluator::new(&d, world.clone());
        let mut out = vec![AgentOutcome::default(); d.n_rovers()];
        evaluator.evaluate_team(&weights, &failed, RewardKind::G, &mut out);
        let slow = reference::rollout(&d, &world, &weights, &failed);
        let traj = evaluator.trajectory();
        let max_err = (0..d.n_states())
            .flat_map(|t| (0..d.n_rovers()).map(move |j| (t, j)))
            .map(|(t, j)| {
                let p = traj.position(t, j);
                (p[0] as f64 - slow[t][j][0]).abs().max((p[1] as f64 - slow[t][j][1]).abs())
            })
            .fold(0.0, f64::max);
        if max_err < 1e-3 {
            agree += 1;
        }
    }
    eprintln!("{agree} of {total} whole rollouts agree with the reference");
    // Measured here: 99 of 100; a quadrant flip breaks the odd one.
    assert!(agree >= 95, "only {agree} of {total} rollouts agree with the reference");
}

#[test]
fn states_really_differ_from_step_to_step() {
    let d = domain("coupling = 3");
    let mut evaluator = Evaluator::for_seed(&d, 3);
    let weights = random_weights(evaluator.team_len(), 3);
    let mut out = vec![AgentOutcome::default(); d.n_rovers()];
    evaluator.evaluate_team(&weights, &[false; 12], RewardKind::G, &mut out);
    let states = evaluator.trajectory().to_states();
    assert_eq!(states.len(), 21);
    for t in 1..states.len() {
        assert_ne!(states[t], states[t - 1], "state {t} repeats state {}", t - 1);
    }
}

#[test]
fn failed_rovers_never_move_but_are_sensed() {
    let d = domain("coupling = 3");
    let mut evaluator = Evaluator::for_seed(&d, 5);
    let weights = random_weights(evaluator.team_len(), 5);
    let mut failed = vec![false; 12];
    failed[2] = true;
    failed[7] = true;
    let mut out = vec![AgentOutcome::default(); 12];
    evaluator.evaluate_team(&weights, &failed, RewardKind::G, &mut out);
    let traj = evaluator.trajectory().clone();
    for t in 0..d.n_states() {
        assert_eq!(traj.position(t, 2), traj.position(0, 2));
        assert_eq!(traj.position(t, 7), traj.position(0, 7));
    }
    assert_ne!(traj.position(20, 3), traj.position(0, 3));
    // Failed rovers are still sensed: the healthy ones move as in the reference.
    let slow = reference::rollout(&d, evaluator.world(), &weights, &failed);
    assert!((traj.position(20, 3)[0] as f64 - slow[20][3][0]).abs() < 1e-3);
}

#[test]
fn evaluation_is_bit_identical_repeated_and_inside_a_bigger_batch() {
    let d = domain("coupling = 3");
    let mut evaluator = Evaluator::for_seed(&d, 11);
    let team = evaluator.team_len();
    let weights = random_weights(30 * team, 11);
    let failed = vec![false; 12];
    let mut alone = vec![AgentOutcome::default(); 12];
    let probe = &weights[17 * team..18 * team];
    evaluator.evaluate(&Batch { weights: probe, failed: &failed, kind: RewardKind::Dpp }, &mut alone).unwrap();
    let mut again = vec![AgentOutcome::default(); 12];
    evaluator.evaluate(&Batch { weights: probe, failed: &failed, kind: RewardKind::Dpp }, &mut again).unwrap();
    let mut batch = vec![AgentOutcome::default(); 30 * 12];
    let mut fresh = Evaluator::for_seed(&d, 11);
    fresh.evaluate(&Batch { weights: &weights, failed: &failed, kind: RewardKind::Dpp }, &mut batch).unwrap();
    let bits = |a: &[AgentOutcome]| bytemuck_bits(a);
    assert_eq!(bits(&alone), bits(&again));
    assert_eq!(bits(&alone), bits(&batch[17 * 12..18 * 12]));
}

fn bytemuck_bits(a: &[AgentOutcome]) -> Vec<u32> {
    a.iter().flat_map(|o| [o.g.to_bits(), o.d.to_bits(), o.dpp.to_bits(), o.c, o.g_calls, o.g_computed]).collect()
}

#[test]
fn worlds_are_repeatable_and_seed_dependent() {
    let d = domain("coupling = 3");
    let a = World::generate(&d, 1);
    assert_eq!(a, World::generate(&d, 1));
    let b = World::generate(&d, 2);
    assert_ne!(a.poi_x, b.poi_x);
    assert_ne!(a.start_heading, b.start_heading);
    for p in 0..a.n_pois() {
        assert!((0.0..30.0).contains(&a.poi_x[p]) && (0.0..30.0).contains(&a.poi_y[p]));
        assert!(a.poi_value[p].fract() == 0.0 && (1.0..=10.0).contains(&a.poi_value[p]));
    }
    for j in 0..a.n_rovers() {
        assert!((13.5..16.5).contains(&a.start_x[j]) && (13.5..16.5).contains(&a.start_y[j]));
        assert!((0.0..std::f32::consts::TAU + 1e-6).contains(&a.start_heading[j]));
    }
}

#[test]
fn min_poi_separation_is_respected() {
    let d = domain("coupling = 3\npois = 20\nmin_poi_separation = 4.0");
    let w = World::generate(&d, 9);
    for p in 0..20 {
        for q in 0..p {
            let dist = ((w.poi_x[p] - w.poi_x[q]).powi(2) + (w.poi_y[p] - w.poi_y[q]).powi(2)).sqrt();
            assert!(dist >= 4.0 - 1e-5);
        }
    }
}

/// The POIs of `World::generate` drawn the plain way: each candidate tested against every POI
/// placed before it (the generator looks only at the POIs in the cells around it).
fn pois_by_scan(d: &Domain, seed: u64) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let mut rng = stream_rng(seed, Stream::World, 0);
    let (width, height) = (d.width as f64, d.height as f64);
    let min_sep2 = (d.min_poi_separation as f64).powi(2);
    let (mut xs, mut ys, mut values) = (Vec::new(), Vec::new(), Vec::new());
    let stepstone_shared::PoiValues::UniformInt { min, max } = d.poi_value else { panic!("the cases draw values") };
    for _ in 0..d.n_pois {
        let (x, y) = loop {
            let x = rng.random::<f64>() * width;
            let y = rng.random::<f64>() * height;
            let clear = xs.iter().zip(&ys).all(|(&px, &py): (&f32, &f32)| {
                let (dx, dy) = (x - px as f64, y - py as f64);
                dx * dx + dy * dy >= min_sep2
            });
            if clear {
                break (x, y);
            }
        };
        xs.push(x as f32);
        ys.push(y as f32);
        values.push(rng.random_range(min..=max) as f32);
    }
    (xs, ys, values)
}

/// The cells the generator buckets POIs in give the worlds of a scan of every POI, bit for
/// bit: square and long thin worlds, one POI to a thousand, separations from a tiny one to
/// the largest the domain allows (where most candidates are rejected), and none.
#[test]
fn separated_pois_are_those_of_a_scan_of_every_poi() {
    for (width, height) in [(30.0f64, 30.0f64), (100.0, 5.0), (1000.0, 1.0), (7.0, 300.0)] {
        for n in [1usize, 2, 10, 200, 1000] {
            // The largest separation `DomainConfig::validate` accepts: `pi (s / 2)^2 n <= w h / 2`.
            let largest = (2.0 * width * height / (std::f64::consts::PI * n as f64)).sqrt();
            for fraction in [0.0, 1e-4, 0.3, 0.7, 0.95, 0.999] {
                let text = format!(
                    "coupling = 1\nwidth = {width}\nheight = {height}\nstart_box = 0.5\npois = {n}\nmin_poi_separation = {}",
                    (fraction * largest) as f32
                );
                let d = domain(&text);
                for seed in 0..3u64 {
                    let world = World::generate(&d, seed);
                    let (xs, ys, values) = pois_by_scan(&d, seed);
                    assert_eq!(
                        (&world.poi_x, &world.poi_y, &world.poi_value),
                        (&xs, &ys, &values),
                        "{width} x {height}, {n} POIs, separation {fraction} of the largest, seed {seed}"
                    );
                }
            }
        }
    }
}

/// The lane kernels check the weights on the way (in the transpose's pass over them), not
/// by a scan before: wherever a NaN or infinity sits (in a 16-column block of the transpose
/// or in its scalar tail, in a full lane group or in the part one), `evaluate` names the
/// first one as `check`'s scan does, on every kernel, and the evaluator works on after it.
#[test]
fn every_kernel_names_the_first_bad_weight_as_the_scan_does() {
    let d = domain("coupling = 3");
    let team_len = d.n_rovers() * d.n_weights();
    let teams = 30;
    let clean = random_weights(teams * team_len, 3);
    let failed = vec![false; d.n_rovers()];
    let expected = {
        let mut out = vec![AgentOutcome::default(); teams * d.n_rovers()];
        let mut fresh = Evaluator::for_seed(&d, 1).with_kernel(Kernel::Portable).unwrap();
        let batch = Batch { weights: &clean, failed: &failed, kind: RewardKind::Dpp };
        fresh.evaluate(&batch, &mut out).unwrap();
        out
    };
    // The transpose takes 16 columns of a team's 1212 at a time, the last 12 one by one.
    let places = [0, 5, team_len - 1, 7 * team_len + 1199, 7 * team_len + 1200, 15 * team_len + 1211];
    let places = places.into_iter().chain([16 * team_len, 29 * team_len + 600, teams * team_len - 1]);
    for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
        let mut evaluator = Evaluator::for_seed(&d, 1).with_kernel(kernel).unwrap();
        let mut out = vec![AgentOutcome::default(); teams * d.n_rovers()];
        let mut trajectories = Vec::new();
        for at in places.clone() {
            for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
                let mut weights = clean.clone();
                weights[at] = bad;
                // A later one too, in another lane group where there is room: not the one named.
                if let Some(later) = weights.get_mut(at + 17 * team_len) {
                    *later = f32::NAN;
                }
                let batch = Batch { weights: &weights, failed: &failed, kind: RewardKind::Dpp };
                let want = evaluator.check(&batch, out.len()).unwrap_err();
                assert_eq!(want, BatchError::non_finite(at, &d), "the scan, {bad} at {at}");
                let got = evaluator.evaluate(&batch, &mut out).unwrap_err();
                assert_eq!(got, want, "kernel {}: {bad} at {at}", kernel.name());
                let got = evaluator.evaluate_recording(&batch, &mut out, &mut trajectories).unwrap_err();
                assert_eq!(got, want, "kernel {} (recording): {bad} at {at}", kernel.name());
            }
        }
        // Nothing left over from the rejected batches.
        let batch = Batch { weights: &clean, failed: &failed, kind: RewardKind::Dpp };
        evaluator.evaluate(&batch, &mut out).unwrap();
        // (Outcome lists are long: `assert!`, not `assert_eq!`.)
        assert!(!kernel.exact() || out == expected, "kernel {}: not the exact outcomes", kernel.name());
        let mut again = Evaluator::for_seed(&d, 1).with_kernel(kernel).unwrap();
        let mut fresh = vec![AgentOutcome::default(); out.len()];
        again.evaluate(&batch, &mut fresh).unwrap();
        assert!(out == fresh, "kernel {}: not a fresh evaluator's outcomes after the rejected batches", kernel.name());
    }
}

#[test]
fn bad_batches_are_rejected_before_any_work() {
    let d = domain("coupling = 3");
    let mut evaluator = Evaluator::for_seed(&d, 1);
    let mut weights = random_weights(2 * evaluator.team_len(), 1);
    let failed = vec![false; 12];
    let mut out = vec![AgentOutcome::default(); 24];
    let short = &weights[..weights.len() - 1];
    assert!(evaluator.evaluate(&Batch { weights: short, failed: &failed, kind: RewardKind::G }, &mut out).is_err());
    // In the first lane group: found before that group's rollout, so nothing is written (a
    // bad weight in a later group leaves the groups before it written).
    weights[101 * 12 + 101 * 3 + 7] = f32::NAN;
    let err =
        evaluator.evaluate(&Batch { weights: &weights, failed: &failed, kind: RewardKind::G }, &mut out).unwrap_err();
    assert_eq!(err.to_string(), "weights: team 1, rover 3, weight 7 is not finite");
    assert!(out.iter().all(|o| *o == AgentOutcome::default()));
}
