//! Criterion benchmarks of the learner's own work per generation, standard setting (12 pools of
//! 2 x 15 members, 101 weights each, mutation rate 0.1, sigma 1): the CPU a run's evaluators do
//! not get. Setup is untimed.

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use rand::RngExt;
use stepstone::ccea::{Population, select, select_scan};
use stepstone::mutation::{Mutation, mutate, mutate_all};
use stepstone_shared::rng::{Stream, stream_rng};

const POOLS: usize = 12;
const WEIGHTS: usize = 101;
const PARENTS: usize = 15;

/// A generation's children: `mutate_all` (four streams at once with AVX2) against the
/// reference `mutate`, one child at a time, the same bits.
fn mutation(c: &mut Criterion) {
    let m = Mutation::new(1, 0.1, 1.0).expect("valid sigma");
    let children = POOLS * PARENTS;
    let mut rng = stream_rng(1, Stream::Init, 0);
    let parents: Vec<f32> = (0..children * WEIGHTS).map(|_| rng.random::<f32>() - 0.5).collect();
    let mut buf = parents.clone();
    let mut g = c.benchmark_group("learner/mutation");
    g.throughput(Throughput::Elements(children as u64));
    let mut generation = 0u64;
    g.bench_function("mutate_all", |b| {
        b.iter(|| {
            generation += 1;
            buf.copy_from_slice(&parents);
            let mut list: Vec<(&mut [f32], u64)> =
                buf.chunks_exact_mut(WEIGHTS).enumerate().map(|(i, w)| (w, generation << 32 | i as u64)).collect();
            mutate_all(&m, black_box(&mut list));
        })
    });
    g.bench_function("reference", |b| {
        b.iter(|| {
            generation += 1;
            buf.copy_from_slice(&parents);
            for (i, w) in buf.chunks_exact_mut(WEIGHTS).enumerate() {
                mutate(&m, generation << 32 | i as u64, black_box(w));
            }
        })
    });
    g.finish();
}

/// A fitness for every member of every pool, the same in each bench.
fn pool_fitness() -> Vec<Vec<f32>> {
    let mut rng = stream_rng(2, Stream::Init, 0);
    (0..POOLS).map(|_| (0..2 * PARENTS).map(|_| rng.random::<f32>()).collect()).collect()
}

/// A generation's selections (15 of 30 in each of 12 pools, epsilon 0.1): the ranked `select`
/// against the reference scan, the same picks.
fn selection(c: &mut Criterion) {
    let fitness = pool_fitness();
    let mut g = c.benchmark_group("learner/selection");
    g.throughput(Throughput::Elements(POOLS as u64));
    let mut generation = 0u64;
    g.bench_function("ranked", |b| {
        b.iter(|| {
            generation += 1;
            let mut rng = stream_rng(3, Stream::Selection, generation);
            fitness.iter().map(|f| select(black_box(f), PARENTS, 0.1, &mut rng)).collect::<Vec<_>>()
        })
    });
    g.bench_function("reference", |b| {
        b.iter(|| {
            generation += 1;
            let mut rng = stream_rng(3, Stream::Selection, generation);
            fitness.iter().map(|f| select_scan(black_box(f), PARENTS, 0.1, &mut rng)).collect::<Vec<_>>()
        })
    });
    g.finish();
}

/// One generation's learner step without the evaluation: teams formed, written (parents copied,
/// children mutated and kept), selection from given fitness, the next parents.
fn generation(c: &mut Criterion) {
    let mut population = Population::random(1, POOLS, WEIGHTS, PARENTS, 0.1, 1.0);
    let mut order = Vec::new();
    let mut batch = vec![0.0f32; 2 * PARENTS * POOLS * WEIGHTS];
    let fitness = pool_fitness();
    let mut g = c.benchmark_group("learner/generation");
    g.throughput(Throughput::Elements(1));
    let mut generation = 0u32;
    g.bench_function("write_select_advance", |b| {
        b.iter(|| {
            population.form_teams(generation, &mut order);
            population.write_teams(generation, &order, 0, black_box(&mut batch));
            let mut rng = stream_rng(3, Stream::Selection, generation as u64);
            let survivors: Vec<Vec<usize>> = fitness.iter().map(|f| select(f, PARENTS, 0.1, &mut rng)).collect();
            population.advance(generation, &survivors);
            generation += 1;
        })
    });
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(std::time::Duration::from_secs(3)).warm_up_time(std::time::Duration::from_secs(1));
    targets = mutation, selection, generation
}
criterion_main!(benches);
