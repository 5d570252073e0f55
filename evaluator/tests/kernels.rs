//! Every exact lane kernel gives the same bits as the scalar rollout, on every setting; the
//! fast kernels agree with it step by step from identical states, whole rollouts agree
//! statistically (chaos), and rewards on their own trajectories are exact.

#![allow(clippy::print_stderr)] // the measured agreement, for the issue note

use rand::RngExt;
use rand_distr::StandardNormal;
use stepstone_evaluator::kernel::{Kernel, LANES, LaneRollout};
use stepstone_evaluator::reward::observe;
use stepstone_evaluator::rollout::Rollout;
use stepstone_evaluator::{Batch, Evaluator, PoiView, RewardEngine, Trajectory, World};
use stepstone_shared::rng::{Stream, stream_rng};
use stepstone_shared::{AgentOutcome, Domain, RewardKind};

fn weights(len: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut rng = stream_rng(seed, Stream::Init, 0);
    (0..len).map(|_| scale * rng.sample::<f32, _>(StandardNormal)).collect()
}

fn bits(out: &[AgentOutcome]) -> Vec<u32> {
    out.iter().flat_map(|o| [o.g.to_bits(), o.d.to_bits(), o.dpp.to_bits(), o.c, o.g_calls, o.g_computed]).collect()
}

const SETTINGS: &[&str] = &[
    "coupling = 3",
    "coupling = 6\nrovers = [12]",
    "rovers = [3, 3, 3]\npois = 15\nrequirements = [1, 1, 3]",
    "coupling = 2\nrovers = [5]\npois = 4\nbounds = \"clamp\"\nhidden = 4\nsteps = 30",
    "coupling = 1\nrovers = [1]\npois = 1",
];

#[test]
fn lane_trajectories_equal_the_scalar_rollout_bit_for_bit() {
    let mut observations = 0;
    for (s, text) in SETTINGS.iter().enumerate() {
        let d = Domain::from_toml(text).unwrap();
        let world = World::generate(&d, s as u64);
        let team = d.n_rovers() * d.n_weights();
        // Large weights saturate sigmoids and drive rovers far: the edge cases of exp.
        for scale in [1.0, 8.0] {
            let w = weights(LANES * team, 40 + s as u64, scale);
            let mut failed = vec![false; d.n_rovers()];
            failed[d.n_rovers() / 2] = d.n_rovers() > 2;
            for kernel in Kernel::ALL.into_iter().filter(|k| *k != Kernel::Scalar && k.exact() && k.available()) {
                let mut lanes = LaneRollout::new();
                assert!(lanes.run(kernel, &d, &world, &w, LANES, &failed));
                lanes.observe(kernel != Kernel::Baseline, &world, &d.reward, LANES);
                let mut scalar = Rollout::new();
                for l in 0..LANES {
                    let (mut expected, mut got) = (Trajectory::default(), Trajectory::default());
                    scalar.run(&d, &world, &w[l * team..(l + 1) * team], &failed, &mut expected);
                    lanes.trajectory(l, &mut got);
                    let eb: Vec<u32> = expected.x.iter().chain(&expected.y).map(|v| v.to_bits()).collect();
                    let gb: Vec<u32> = got.x.iter().chain(&got.y).map(|v| v.to_bits()).collect();
                    assert_eq!(eb, gb, "setting {s}, kernel {}, lane {l}, scale {scale}", kernel.name());
                    // The kernel's SIMD observation pass finds what `observe` finds.
                    let mut observed = Vec::new();
                    let pois = PoiView { x: &world.poi_x, y: &world.poi_y, value: &world.poi_value };
                    observe(pois, &got, &d.reward, &mut observed);
                    assert_eq!(lanes.observed(l), observed, "setting {s}, kernel {}, lane {l}", kernel.name());
                    observations += observed.len();
                }
            }
        }
    }
    assert!(observations > 1000, "only {observations} observations: the comparison proves little");
}

#[test]
fn every_kernel_gives_the_same_rewards_for_any_batch_split() {
    for (s, text) in SETTINGS.iter().enumerate() {
        let d = Domain::from_toml(text).unwrap();
        let teams = 37; // two full lane groups and a partial one
        let w = weights(teams * d.n_rovers() * d.n_weights(), 7 + s as u64, 1.0);
        let failed = vec![false; d.n_rovers()];
        let mut expected = vec![AgentOutcome::default(); teams * d.n_rovers()];
        let mut scalar = Evaluator::for_seed(&d, 3).with_kernel(Kernel::Scalar).unwrap();
        scalar.evaluate(&Batch { weights: &w, failed: &failed, kind: RewardKind::Dpp }, &mut expected).unwrap();
        for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
            let mut e = Evaluator::for_seed(&d, 3).with_kernel(kernel).unwrap();
            let mut out = vec![AgentOutcome::default(); teams * d.n_rovers()];
            e.evaluate(&Batch { weights: &w, failed: &failed, kind: RewardKind::Dpp }, &mut out).unwrap();
            if kernel.exact() {
                assert_eq!(bits(&out), bits(&expected), "setting {s}, kernel {}", kernel.name());
            }
            // Recording trajectories changes nothing, and each team's rewards are the exact
            // engine's on the trajectory this kernel produced.
            let (mut recorded, mut trajectories) = (vec![AgentOutcome::default(); out.len()], Vec::new());
            e.evaluate_recording(
                &Batch { weights: &w, failed: &failed, kind: RewardKind::Dpp },
                &mut recorded,
                &mut trajectories,
            )
            .unwrap();
            assert_eq!(bits(&recorded), bits(&out), "setting {s}, kernel {} recording", kernel.name());
            let world = e.world().clone();
            let pois = PoiView { x: &world.poi_x, y: &world.poi_y, value: &world.poi_value };
            for (t, traj) in trajectories.iter().enumerate() {
                let mut want = vec![AgentOutcome::default(); d.n_rovers()];
                RewardEngine::new().score(pois, traj, &world.rover_types, &d.reward, RewardKind::Dpp, &mut want);
                let got = &out[t * d.n_rovers()..(t + 1) * d.n_rovers()];
                assert_eq!(bits(got), bits(&want), "setting {s}, kernel {}, team {t}", kernel.name());
            }
            let expected = if kernel.exact() { expected.clone() } else { out.clone() };
            // The same teams in batches of 5: the same bits.
            let team = d.n_rovers() * d.n_weights();
            let mut split = vec![AgentOutcome::default(); teams * d.n_rovers()];
            for (wc, oc) in w.chunks(5 * team).zip(split.chunks_mut(5 * d.n_rovers())) {
                e.evaluate(&Batch { weights: wc, failed: &failed, kind: RewardKind::Dpp }, oc).unwrap();
            }
            assert_eq!(bits(&split), bits(&expected), "setting {s}, kernel {} split", kernel.name());
            // A team's G is the same whatever reward its batch asks for, and alone (the learner
            // measures its champion team inside the next generation's batch).
            let g = |o: &[AgentOutcome]| o.iter().map(|a| a.g.to_bits()).collect::<Vec<_>>();
            for kind in [RewardKind::G, RewardKind::D] {
                let mut other = vec![AgentOutcome::default(); teams * d.n_rovers()];
                e.evaluate(&Batch { weights: &w, failed: &failed, kind }, &mut other).unwrap();
                assert_eq!(g(&other), g(&expected), "setting {s}, kernel {}, {kind:?}", kernel.name());
            }
            let mut alone = vec![AgentOutcome::default(); d.n_rovers()];
            e.evaluate(&Batch { weights: &w[(teams - 1) * team..], failed: &failed, kind: RewardKind::G }, &mut alone)
                .unwrap();
            assert_eq!(g(&alone), g(&expected[(teams - 1) * d.n_rovers()..]), "setting {s}, kernel {}", kernel.name());
        }
    }
}

/// `Evaluator::trajectory` is the last team's that was rolled out: after a batch, its last team;
/// after a batch rejected for a bad weight, the last team before the group that holds it (the
/// lane kernels roll out group by group; the scalar kernel checks every weight first).
#[test]
fn the_trajectory_is_the_last_rolled_out_teams() {
    let d = Domain::from_toml("coupling = 3").unwrap();
    let team = d.n_rovers() * d.n_weights();
    let teams = 40; // lane groups of 16, 16 and 8
    let failed = vec![false; d.n_rovers()];
    let first = weights(teams * team, 11, 1.0);
    let second = weights(teams * team, 12, 1.0);
    let positions = |t: &Trajectory| -> Vec<u32> { t.x.iter().chain(&t.y).map(|v| v.to_bits()).collect() };
    for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
        let name = kernel.name();
        // Each team's trajectory with this kernel, recorded by another evaluator.
        let mut recorder = Evaluator::for_seed(&d, 3).with_kernel(kernel).unwrap();
        let mut out = vec![AgentOutcome::default(); teams * d.n_rovers()];
        let (mut of_first, mut of_second) = (Vec::new(), Vec::new());
        let batch = |w| Batch { weights: w, failed: &failed, kind: RewardKind::Dpp };
        recorder.evaluate_recording(&batch(&first), &mut out, &mut of_first).unwrap();
        recorder.evaluate_recording(&batch(&second), &mut out, &mut of_second).unwrap();
        assert_ne!(positions(&of_first[teams - 1]), positions(&of_second[15]), "the test needs different paths");

        let mut e = Evaluator::for_seed(&d, 3).with_kernel(kernel).unwrap();
        e.evaluate(&batch(&first), &mut out).unwrap();
        assert_eq!(positions(e.trajectory()), positions(&of_first[teams - 1]), "{name}: after a batch");
        // Asked for twice: the same.
        assert_eq!(positions(e.trajectory()), positions(&of_first[teams - 1]), "{name}: asked again");
        // A bad weight in team 20 (the second lane group).
        let mut bad = second.clone();
        bad[20 * team + 7] = f32::NAN;
        e.evaluate(&batch(&bad), &mut out).unwrap_err();
        let want = if kernel == Kernel::Scalar { &of_first[teams - 1] } else { &of_second[15] };
        assert_eq!(positions(e.trajectory()), positions(want), "{name}: after a rejection in the second group");
        // A bad weight in team 0: nothing rolled out, the trajectory stays.
        e.evaluate(&batch(&second), &mut out).unwrap();
        let mut bad = first.clone();
        bad[3] = f32::INFINITY;
        e.evaluate(&batch(&bad), &mut out).unwrap_err();
        assert_eq!(positions(e.trajectory()), positions(&of_second[teams - 1]), "{name}: after a rejection in team 0");
    }
}

#[test]
fn best_kernel_is_available_and_names_round_trip() {
    assert!(Kernel::best().available());
    for k in Kernel::ALL {
        assert_eq!(Kernel::from_name(k.name()), Some(k));
    }
}

fn fast_kernels() -> Vec<Kernel> {
    Kernel::ALL.into_iter().filter(|k| !k.exact() && k.available()).collect()
}

/// Every lane's trajectory from the scalar rollout and from `kernel`, for `LANES` teams of
/// weights `w`, no rover failed.
fn scalar_and_lanes(kernel: Kernel, d: &Domain, world: &World, w: &[f32]) -> Vec<(Trajectory, Trajectory)> {
    let team = d.n_rovers() * d.n_weights();
    let failed = vec![false; d.n_rovers()];
    let mut lanes = LaneRollout::new();
    assert!(lanes.run(kernel, d, world, w, LANES, &failed));
    let mut scalar = Rollout::new();
    (0..LANES)
        .map(|l| {
            let (mut expected, mut got) = (Trajectory::default(), Trajectory::default());
            scalar.run(d, world, &w[l * team..(l + 1) * team], &failed, &mut expected);
            lanes.trajectory(l, &mut got);
            (expected, got)
        })
        .collect()
}

/// Largest absolute difference between two trajectories' positions.
fn max_difference(a: &Trajectory, b: &Trajectory) -> f32 {
    a.x.iter().chain(&a.y).zip(b.x.iter().chain(&b.y)).map(|(p, q)| (p - q).abs()).fold(0.0, f32::max)
}

#[test]
fn fast_kernels_take_the_scalar_step_from_identical_states() {
    // One step from many random states (rovers anywhere, random headings): no chaos yet, so
    // every step must agree closely. Runs of one step from worlds drawn with start boxes the
    // size of the world put rovers next to POIs and to each other.
    for kernel in fast_kernels() {
        let mut worst = 0.0f32;
        for (s, text) in [
            "coupling = 3
steps = 1
start_box = 30.0",
            "rovers = [3, 3, 3]
pois = 15
steps = 1
start_box = 30.0
requirements = [1, 1, 3]",
        ]
        .iter()
        .enumerate()
        {
            let d = Domain::from_toml(text).unwrap();
            let team = d.n_rovers() * d.n_weights();
            for seed in 0..40u64 {
                let w = weights(LANES * team, 100 + seed, 2.0);
                for (l, (expected, got)) in
                    scalar_and_lanes(kernel, &d, &World::generate(&d, seed), &w).iter().enumerate()
                {
                    let diff = max_difference(expected, got);
                    assert!(
                        diff < 1e-4,
                        "kernel {}, setting {s}, seed {seed}, lane {l}: step off by {diff}",
                        kernel.name()
                    );
                    worst = worst.max(diff);
                }
            }
        }
        eprintln!("kernel {}: worst one-step difference {worst:e}", kernel.name());
        // Not bit-identical (the kernel approximates), but close.
        assert!(worst > 0.0 && worst < 1e-4, "kernel {}: worst step difference {worst}", kernel.name());
    }
}

#[test]
fn fast_kernel_rollouts_agree_with_the_scalar_rollout_statistically() {
    // Whole rollouts are chaotic: a 1e-7 difference can move an object across a quadrant
    // boundary and the paths then part. Most teams must still end where the scalar rollout
    // ends; measured here: about 97-100% of teams within 1e-3 on the standard setting.
    let d = Domain::from_toml("coupling = 3").unwrap();
    let team = d.n_rovers() * d.n_weights();
    for kernel in fast_kernels() {
        let (mut close, mut total) = (0, 0);
        for seed in 0..20u64 {
            let w = weights(LANES * team, 500 + seed, 1.0);
            for (expected, got) in scalar_and_lanes(kernel, &d, &World::generate(&d, seed), &w) {
                close += (max_difference(&expected, &got) < 1e-3) as usize;
                total += 1;
            }
        }
        let share = close as f64 / total as f64;
        eprintln!("kernel {}: {close} of {total} whole rollouts within 1e-3 of the scalar rollout", kernel.name());
        assert!(share >= 0.9, "kernel {}: only {close} of {total} rollouts agree", kernel.name());
    }
}

#[test]
fn fast_kernels_are_deterministic() {
    let d = Domain::from_toml("coupling = 3").unwrap();
    let team = d.n_rovers() * d.n_weights();
    let w = weights(LANES * team, 9, 1.0);
    let failed = vec![false; d.n_rovers()];
    let world = World::generate(&d, 4);
    for kernel in fast_kernels() {
        let (mut a, mut b) = (LaneRollout::new(), LaneRollout::new());
        assert!(a.run(kernel, &d, &world, &w, LANES, &failed));
        assert!(b.run(kernel, &d, &world, &w, LANES, &failed));
        // Team 5 alone, in lane 0 of a partial group: lanes do not interact.
        let mut alone = LaneRollout::new();
        assert!(alone.run(kernel, &d, &world, &w[5 * team..6 * team], 1, &failed));
        for l in 0..LANES {
            let (mut ta, mut tb) = (Trajectory::default(), Trajectory::default());
            a.trajectory(l, &mut ta);
            b.trajectory(l, &mut tb);
            assert_eq!(ta, tb, "kernel {}, lane {l}", kernel.name());
            if l == 5 {
                alone.trajectory(0, &mut tb);
                assert_eq!(ta, tb, "kernel {}: team 5 alone", kernel.name());
            }
        }
    }
}

#[test]
fn a_lane_rollout_reused_across_worlds_and_settings_gives_a_fresh_ones_trajectories() {
    // Its scratch (the weights' places among it) is kept between runs: each run must still
    // take the world and setting it is given.
    let settings: Vec<Domain> = ["coupling = 3", "coupling = 2\nrovers = [5]\npois = 4\nhidden = 4"]
        .iter()
        .map(|text| Domain::from_toml(text).unwrap())
        .collect();
    for kernel in Kernel::ALL.into_iter().filter(|k| *k != Kernel::Scalar && k.available()) {
        let mut reused = LaneRollout::new();
        for (round, (d, seed)) in
            [(0, 1), (0, 2), (1, 2), (0, 1)].into_iter().map(|(s, w)| (&settings[s], w)).enumerate()
        {
            let world = World::generate(d, seed);
            let w = weights(LANES * d.n_rovers() * d.n_weights(), 70 + seed, 1.0);
            let failed = vec![false; d.n_rovers()];
            let mut fresh = LaneRollout::new();
            assert!(reused.run(kernel, d, &world, &w, LANES, &failed));
            assert!(fresh.run(kernel, d, &world, &w, LANES, &failed));
            assert!(reused.positions() == fresh.positions(), "kernel {}, round {round}", kernel.name());
        }
    }
}

#[test]
fn one_scratch_serves_evaluators_of_every_setting_in_turn_with_fresh_ones_bits() {
    // An evaluator process keeps one `Scratch` for all the worlds it holds: evaluations of
    // worlds of different settings take turns in it, and each must give what an evaluator of
    // its own gives, whatever ran in the scratch before.
    let domains: Vec<Domain> = SETTINGS.iter().map(|text| Domain::from_toml(text).unwrap()).collect();
    let kinds = [RewardKind::Dpp, RewardKind::G, RewardKind::D];
    for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
        let name = kernel.name();
        let mut scratch = stepstone_evaluator::Scratch::new();
        // Two worlds per setting, each with an evaluator whose own buffers are never used.
        let mut held: Vec<(usize, Evaluator)> = (0..domains.len())
            .flat_map(|s| [3, 4].map(|seed| (s, Evaluator::for_seed(&domains[s], seed).with_kernel(kernel).unwrap())))
            .collect();
        let own_before: Vec<Trajectory> = held.iter_mut().map(|(_, e)| e.trajectory().clone()).collect();
        let mut compared = 0;
        for round in 0..3 {
            // Back and forth over the settings: every pair of neighbours in both orders.
            let order: Vec<usize> =
                if round % 2 == 0 { (0..held.len()).collect() } else { (0..held.len()).rev().collect() };
            for k in order {
                let (s, e) = &mut held[k];
                let d = &domains[*s];
                let teams = [37, 5, 16][round];
                let w = weights(teams * d.n_rovers() * d.n_weights(), 100 * round as u64 + k as u64, 1.0);
                let mut failed = vec![false; d.n_rovers()];
                if round == 1 && d.n_rovers() > 1 {
                    failed[1] = true;
                }
                let batch = Batch { weights: &w, failed: &failed, kind: kinds[(k + round) % kinds.len()] };
                let mut got = vec![AgentOutcome::default(); teams * d.n_rovers()];
                e.evaluate_in(&mut scratch, &batch, &mut got).unwrap();
                let mut fresh = Evaluator::for_seed(d, [3, 4][k % 2]).with_kernel(kernel).unwrap();
                let mut want = vec![AgentOutcome::default(); got.len()];
                fresh.evaluate(&batch, &mut want).unwrap();
                assert_eq!(bits(&got), bits(&want), "kernel {name}, setting {s}, evaluator {k}, round {round}");
                compared += 1;
            }
        }
        assert_eq!(compared, 3 * held.len());
        // The evaluators' own buffers were not used.
        for ((_, e), before) in held.iter_mut().zip(&own_before) {
            assert_eq!(e.trajectory(), before, "kernel {name}: an evaluator's own trajectory changed");
        }
    }
}
