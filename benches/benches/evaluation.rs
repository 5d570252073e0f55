//! Criterion benchmarks of the evaluation hot path, standard setting (12 rovers, 10 POIs,
//! coupling 3, 20 steps, 9 hidden units, batches of 30 teams). Setup is untimed.

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use stepstone_evaluator::kernel::{Kernel, LANES, LaneRollout};
use stepstone_evaluator::reward::{LaneScorer, counted_states, observe};
use stepstone_evaluator::rollout::{Rollout, TeamState, forward, sense};
use stepstone_evaluator::{Batch, Evaluator, PoiView, RewardEngine, Trajectory, World};
use stepstone_shared::rng::{Stream, stream_rng};
use stepstone_shared::{AgentOutcome, Domain, RewardKind};

fn domain(text: &str) -> Domain {
    Domain::from_toml(text).expect("valid bench domain")
}

fn weights(len: usize) -> Vec<f32> {
    use rand::RngExt;
    let mut rng = stream_rng(1, Stream::Init, 0);
    (0..len).map(|_| rng.sample::<f32, _>(rand_distr::StandardNormal)).collect()
}

fn rollout(c: &mut Criterion) {
    let d = domain("coupling = 3");
    let world = World::generate(&d, 1);
    let team = d.n_rovers() * d.n_weights();
    let w = weights(LANES * team);
    let failed = vec![false; d.n_rovers()];
    let mut g = c.benchmark_group("rollout");
    g.throughput(Throughput::Elements(1));
    let mut scalar = Rollout::new();
    let mut traj = Trajectory::default();
    g.bench_function("scalar", |b| b.iter(|| scalar.run(&d, &world, black_box(&w[..team]), &failed, &mut traj)));
    g.throughput(Throughput::Elements(LANES as u64));
    for kernel in
        [Kernel::Baseline, Kernel::Portable, Kernel::Avx2, Kernel::Avx512].into_iter().filter(|k| k.available())
    {
        let mut lanes = LaneRollout::new();
        g.bench_function(format!("lanes/{}", kernel.name()), |b| {
            // The rollout and the observation lists, as before `observe` was a call of its own.
            b.iter(|| {
                assert!(lanes.run(kernel, &d, &world, black_box(&w), LANES, &failed));
                lanes.observe(kernel != Kernel::Baseline, &world, &d.reward, LANES);
            })
        });
    }
    g.finish();

    let mut g = c.benchmark_group("rollout/parts");
    g.throughput(Throughput::Elements(1));
    let state = TeamState::start(&world);
    let mut inputs = vec![0.0; d.n_rovers() * 8];
    g.bench_function("sense/scalar", |b| b.iter(|| sense(&world, 1.0, black_box(&state), &mut inputs)));
    let mut hidden = vec![0.0; d.hidden];
    let mut outputs = vec![0.0; d.n_rovers() * 2];
    g.bench_function("forward/scalar", |b| {
        b.iter(|| forward(d.hidden, black_box(&w[..team]), &inputs, &mut hidden, &mut outputs))
    });
    g.finish();
}

fn rewards(c: &mut Criterion) {
    for (name, text) in
        [("homogeneous", "coupling = 3"), ("heterogeneous", "rovers = [3, 3, 3]\npois = 15\nrequirements = [1, 1, 3]")]
    {
        let d = domain(text);
        let mut e = Evaluator::for_seed(&d, 1);
        let w = weights(e.team_len());
        let mut out = vec![AgentOutcome::default(); d.n_rovers()];
        e.evaluate_team(&w, &vec![false; d.n_rovers()], RewardKind::G, &mut out);
        let traj = e.trajectory().clone();
        let world = e.world().clone();
        let pois = PoiView { x: &world.poi_x, y: &world.poi_y, value: &world.poi_value };
        let mut engine = RewardEngine::new();
        // From the trajectory: the scalar observation pass (every POI-rover distance of every
        // counted state) and the engine.
        let mut g = c.benchmark_group(format!("reward/{name}"));
        g.throughput(Throughput::Elements(1));
        for kind in RewardKind::ALL {
            g.bench_function(kind.name(), |b| {
                b.iter(|| engine.score(pois, black_box(&traj), &world.rover_types, &d.reward, kind, &mut out))
            });
        }
        g.finish();
        // From the observations, as the lane kernel hands them over for the settings the lane
        // path of the rewards does not take: the engine alone.
        let mut observed = Vec::new();
        observe(pois, &traj, &d.reward, &mut observed);
        let n_counted = counted_states(&d.reward, traj.n_states).len();
        let mut g = c.benchmark_group(format!("reward/{name}/observed"));
        g.throughput(Throughput::Elements(1));
        for kind in RewardKind::ALL {
            g.bench_function(kind.name(), |b| {
                b.iter(|| {
                    engine.score_observed(
                        pois,
                        n_counted,
                        black_box(&observed),
                        &world.rover_types,
                        &d.reward,
                        kind,
                        &mut out,
                    )
                })
            });
        }
        g.finish();
    }
}

/// The lane path of the rewards: 16 teams scored at once from the lane kernel's trajectories.
fn lane_rewards(c: &mut Criterion) {
    let d = domain("coupling = 3");
    let world = World::generate(&d, 1);
    let w = weights(LANES * d.n_rovers() * d.n_weights());
    let failed = vec![false; d.n_rovers()];
    let mut lanes = LaneRollout::new();
    assert!(lanes.run(Kernel::best(), &d, &world, &w, LANES, &failed));
    let (xs, ys) = lanes.positions();
    let pois = PoiView { x: &world.poi_x, y: &world.poi_y, value: &world.poi_value };
    let mut scorer = LaneScorer::new();
    let mut out = vec![AgentOutcome::default(); LANES * d.n_rovers()];
    let mut g = c.benchmark_group("reward/lanes/homogeneous");
    g.throughput(Throughput::Elements(LANES as u64));
    for kind in RewardKind::ALL {
        g.bench_function(kind.name(), |b| {
            b.iter(|| scorer.score(true, pois, black_box(xs), ys, d.n_rovers(), &d.reward, kind, LANES, &mut out))
        });
    }
    g.finish();
}

fn team(c: &mut Criterion) {
    let d = domain("coupling = 3");
    let mut e = Evaluator::for_seed(&d, 1);
    let teams = 30;
    let w = weights(teams * e.team_len());
    let failed = vec![false; d.n_rovers()];
    let mut out = vec![AgentOutcome::default(); teams * d.n_rovers()];
    let mut g = c.benchmark_group("team/batched");
    g.throughput(Throughput::Elements(teams as u64));
    for kind in RewardKind::ALL {
        g.bench_function(kind.name(), |b| {
            b.iter(|| {
                e.evaluate(&Batch { weights: black_box(&w), failed: &failed, kind }, &mut out).expect("valid batch")
            })
        });
    }
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(std::time::Duration::from_secs(3)).warm_up_time(std::time::Duration::from_secs(1));
    targets = rollout, rewards, lane_rewards, team
}
criterion_main!(benches);
