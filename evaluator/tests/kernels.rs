//! Every lane kernel gives the same bits as the scalar rollout, on every setting.

use rand::RngExt;
use rand_distr::StandardNormal;
use stepstone_evaluator::kernel::{Kernel, LANES, LaneRollout};
use stepstone_evaluator::reward::observe;
use stepstone_evaluator::rollout::Rollout;
use stepstone_evaluator::{Batch, Evaluator, PoiView, Trajectory, World};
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
            for kernel in Kernel::ALL.into_iter().filter(|k| *k != Kernel::Scalar && k.available()) {
                let mut lanes = LaneRollout::new();
                lanes.run(kernel, &d, &world, &w, LANES, &failed);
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
            assert_eq!(bits(&out), bits(&expected), "setting {s}, kernel {}", kernel.name());
            // The same teams in batches of 5: the same bits.
            let team = d.n_rovers() * d.n_weights();
            let mut split = vec![AgentOutcome::default(); teams * d.n_rovers()];
            for (wc, oc) in w.chunks(5 * team).zip(split.chunks_mut(5 * d.n_rovers())) {
                e.evaluate(&Batch { weights: wc, failed: &failed, kind: RewardKind::Dpp }, oc).unwrap();
            }
            assert_eq!(bits(&split), bits(&expected), "setting {s}, kernel {} split", kernel.name());
        }
    }
}

#[test]
fn best_kernel_is_available_and_names_round_trip() {
    assert!(Kernel::best().available());
    for k in Kernel::ALL {
        assert_eq!(Kernel::from_name(k.name()), Some(k));
    }
}
