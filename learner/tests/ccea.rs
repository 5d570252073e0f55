//! Mechanics of the coevolutionary learner (SPEC section 5), observed through a recording
//! evaluation session.

use std::sync::{Arc, Mutex};

use rand::{RngExt, SeedableRng};
use stepstone::ccea::{CceaParams, FailurePlan, Population, Trial, failing_rovers, select, select_scan};
use stepstone::eval::Session;
use stepstone_evaluator::{Trajectory, World};
use stepstone_shared::{AgentOutcome, Domain, RewardKind};

/// What the session saw: per call, the weights, the failure mask and the kind.
type Calls = Arc<Mutex<Vec<(Vec<f32>, Vec<bool>, RewardKind)>>>;

/// A session whose reward for an agent is the first weight of its policy.
struct Recording {
    calls: Calls,
    n_weights: usize,
    world: World,
}

impl Session for Recording {
    fn evaluate(
        &mut self,
        weights: &[f32],
        failed: &[bool],
        kind: RewardKind,
        out: &mut [AgentOutcome],
    ) -> anyhow::Result<()> {
        self.calls.lock().unwrap().push((weights.to_vec(), failed.to_vec(), kind));
        for (agent, policy) in out.iter_mut().zip(weights.chunks_exact(self.n_weights)) {
            *agent = AgentOutcome {
                g: policy[0],
                d: policy[0],
                dpp: policy[0],
                c: 1,
                g_calls: kind.logical_g_calls(1),
                g_computed: 1,
            };
        }
        Ok(())
    }

    fn team_len(&self) -> usize {
        self.world.n_rovers() * self.n_weights
    }

    fn world(&self) -> &World {
        &self.world
    }

    fn rollout(&mut self, _: &[f32], _: &[bool]) -> anyhow::Result<Trajectory> {
        unreachable!("not used here")
    }
}

fn domain() -> Domain {
    Domain::from_toml("coupling = 3\nrovers = [4]\nhidden = 2").unwrap()
}

fn trial<'a>(params: &'a CceaParams, failures: Option<&'a FailurePlan>, calls: &Calls) -> Trial<'a> {
    let d = domain();
    let session = Recording { calls: Arc::clone(calls), n_weights: d.n_weights(), world: World::generate(&d, 1) };
    Trial::new(&d, 7, RewardKind::Dpp, params, failures, Box::new(session))
}

fn bits(p: &[f32]) -> Vec<u32> {
    p.iter().map(|w| w.to_bits()).collect()
}

#[test]
fn every_policy_is_evaluated_exactly_once_per_generation() {
    // Every offspring weight mutated, so all policies differ and can be told apart by value.
    let params = CceaParams { pool_size: 5, mutation_rate: 1.0, ..CceaParams::default() };
    let calls: Calls = Arc::default();
    let mut t = trial(&params, None, &calls);
    let (n, nw, k) = (4, domain().n_weights(), 5);
    for g in 0..3u32 {
        let before = t.population.clone();
        let stats = t.step(true).unwrap();
        let calls = calls.lock().unwrap();
        // Generation g's batch is call g; the next generation's, evaluated at the end of this
        // step, carries this generation's champion as its last team.
        assert_eq!(calls.len(), g as usize + 2);
        let (batch, _, kind) = &calls[g as usize];
        assert_eq!(*kind, RewardKind::Dpp);
        let teams = 2 * k + (g > 0) as usize;
        assert_eq!(batch.len(), teams * n * nw, "2k teams of n rovers, and the champion before");
        for j in 0..n {
            let evaluated: Vec<Vec<u32>> =
                (0..2 * k).map(|m| bits(&batch[(m * n + j) * nw..(m * n + j + 1) * nw])).collect();
            let mut expected: Vec<Vec<u32>> = (0..2 * k)
                .map(|member| {
                    let mut w = vec![0.0; nw];
                    before.write_member(g, j, member, &mut w);
                    bits(&w)
                })
                .collect();
            let mut got = evaluated.clone();
            got.sort();
            expected.sort();
            assert_eq!(got, expected, "pool {j}: the 2k parents and offspring, each once");
            for m in 0..k {
                assert!(evaluated.contains(&bits(t.population.parent(m, j))), "a survivor was not among the evaluated");
            }
            // The champion: each pool's fittest (here: the largest first weight) of generation g.
            let best = evaluated.iter().max_by(|a, b| f32::from_bits(a[0]).total_cmp(&f32::from_bits(b[0]))).unwrap();
            assert_eq!(&bits(&t.champion()[j * nw..(j + 1) * nw]), best, "champion of pool {j}");
        }
        let (next, _, kind) = &calls[g as usize + 1];
        assert_eq!(*kind, RewardKind::Dpp);
        assert_eq!(bits(&next[2 * k * n * nw..]), bits(t.champion()), "the champion rides in the next batch");
        // The recording session's G of a team is its first agent's first weight.
        assert_eq!(stats.performance, Some(t.champion()[0] as f64));
    }
}

#[test]
fn children_are_written_the_same_every_time() {
    let pop = Population::random(3, 4, 24, 5, 0.1, 1.0);
    for member in 0..10 {
        let (mut a, mut b) = (vec![0.0; 24], vec![1.0; 24]);
        pop.write_member(7, 2, member, &mut a);
        pop.write_member(7, 2, member, &mut b);
        assert_eq!(bits(&a), bits(&b));
    }
    // Different generations mutate differently.
    let (mut a, mut b) = (vec![0.0; 24], vec![0.0; 24]);
    let pop = Population::random(3, 4, 24, 5, 1.0, 1.0);
    pop.write_member(1, 0, 7, &mut a);
    pop.write_member(2, 0, 7, &mut b);
    assert_ne!(bits(&a), bits(&b));
}

#[test]
fn kept_children_are_the_drawn_ones_and_end_with_their_generation() {
    let (n, nw, k) = (3, 24, 4);
    let mut pop = Population::random(3, n, nw, k, 0.5, 1.0);
    let pure = pop.clone();
    let drawn = |p: &Population, g: u32, j: usize, member: usize| {
        let mut w = vec![0.0; nw];
        p.write_member(g, j, member, &mut w);
        bits(&w)
    };
    // Every member, twice (drawn and kept, then copied), in an order that mixes pools: the
    // last pool first, then the first (a child kept under another pool's flag then shows).
    for pools in [(0..n).rev().collect::<Vec<_>>(), (0..n).collect()] {
        for member in (0..2 * k).rev() {
            for &j in &pools {
                let mut w = vec![f32::NAN; nw];
                pop.write_member_kept(0, j, member, &mut w);
                assert_eq!(bits(&w), drawn(&pure, 0, j, member), "member {member} of pool {j}");
            }
        }
    }
    // A later generation's children are its own, not the ones kept before.
    let mut w = vec![0.0; nw];
    pop.write_member_kept(1, 1, k + 2, &mut w);
    assert_eq!(bits(&w), drawn(&pure, 1, 1, k + 2));
    // The next parents: survivors taken from the kept children equal the drawn ones.
    let survivors: Vec<Vec<usize>> = (0..n).map(|j| vec![k + j, 0, k + 3, 2]).collect();
    pop.advance(1, &survivors);
    for (j, chosen) in survivors.iter().enumerate() {
        for (m, &member) in chosen.iter().enumerate() {
            assert_eq!(bits(pop.parent(m, j)), drawn(&pure, 1, j, member), "parent {m} of pool {j}");
        }
    }
    // After `advance` the kept children are the old parents': the same generation's child
    // is drawn from the new parents.
    pop.write_member_kept(1, 1, k + 2, &mut w);
    assert_eq!(bits(&w), drawn(&pop, 1, 1, k + 2));
    assert_ne!(bits(&w), drawn(&pure, 1, 1, k + 2));
}

#[test]
fn parents_are_the_survivors_generation_after_generation() {
    // The next parents take the survivors' slots and the next children the slots left over:
    // over generations, each parent is still the member that survived, written or not.
    let (n, nw, k) = (3, 24, 4);
    let mut pop = Population::random(9, n, nw, k, 0.5, 1.0);
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(4);
    for g in 0..8u32 {
        let mut order = Vec::new();
        pop.form_teams(g, &mut order);
        // Even generations write their teams (children drawn together and kept), odd ones
        // write nothing, so survivors that are children are drawn in `advance`.
        if g % 2 == 0 {
            let mut batch = vec![0.0; 2 * k * n * nw];
            pop.write_teams(g, &order, 0, &mut batch);
        }
        let survivors: Vec<Vec<usize>> = (0..n)
            .map(|_| select(&(0..2 * k).map(|_| rng.random::<f32>()).collect::<Vec<_>>(), k, 0.5, &mut rng))
            .collect();
        let expected: Vec<Vec<Vec<u32>>> = survivors
            .iter()
            .enumerate()
            .map(|(j, chosen)| {
                chosen
                    .iter()
                    .map(|&member| {
                        let mut w = vec![0.0; nw];
                        pop.write_member(g, j, member, &mut w);
                        bits(&w)
                    })
                    .collect()
            })
            .collect();
        pop.advance(g, &survivors);
        for (j, parents) in expected.iter().enumerate() {
            for (m, parent) in parents.iter().enumerate() {
                assert_eq!(&bits(pop.parent(m, j)), parent, "generation {g}: parent {m} of pool {j}");
            }
        }
    }
}

/// The ranked selection picks as the scan does, with the same draws: pools from empty to past
/// the ranked path's 64 members, fitness with ties (zeros of both signs among them),
/// infinities and, in some pools, NaNs (the scan then), every `k` up to more than the pool,
/// epsilon from never to always random.
#[test]
fn ranked_selection_picks_as_the_scan() {
    let mut cases = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(11);
    let palette = [-1.0, -0.0, 0.0, 0.5, 1.0, 3.0, f32::INFINITY, f32::NEG_INFINITY];
    for case in 0..4000u64 {
        let n = cases.random_range(0..=70usize);
        let nan = case % 7 == 0;
        let fitness: Vec<f32> = (0..n)
            .map(|_| match cases.random_range(0..10) {
                0 if nan => f32::NAN,
                0..=5 => palette[cases.random_range(0..palette.len())],
                _ => cases.random::<f32>(),
            })
            .collect();
        let k = cases.random_range(0..=n + 1);
        let epsilon = [0.0, 0.1, 0.5, 1.0][case as usize % 4];
        let mut a = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(case);
        let mut b = a.clone();
        assert_eq!(
            select(&fitness, k, epsilon, &mut a),
            select_scan(&fitness, k, epsilon, &mut b),
            "case {case}: {k} of {fitness:?}, epsilon {epsilon}"
        );
        assert_eq!(a.random::<u64>(), b.random::<u64>(), "case {case}: the draws taken");
    }
}

#[test]
fn greedy_selection_keeps_the_fittest_and_epsilon_explores() {
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(1);
    let fitness: Vec<f32> = (0..20).map(|m| m as f32).collect();
    assert_eq!(select(&fitness, 10, 0.0, &mut rng), (10..20).rev().collect::<Vec<_>>());
    // Ties go to the lowest member.
    assert_eq!(select(&[1.0, 3.0, 3.0, 0.0], 2, 0.0, &mut rng), vec![1, 2]);
    // With epsilon = 0.1, about 10% of the picks are random: count picks that are not the
    // fittest remaining.
    let (mut random_picks, mut picks) = (0, 0);
    for _ in 0..2000 {
        let chosen = select(&fitness, 10, 0.1, &mut rng);
        let mut remaining: Vec<usize> = (0..20).collect();
        for m in chosen {
            if m != *remaining.iter().max().unwrap() {
                random_picks += 1;
            }
            remaining.retain(|&r| r != m);
            picks += 1;
        }
    }
    let rate = random_picks as f64 / picks as f64;
    // Expected: 0.1 x (1 - 1/|remaining|), about 0.093 averaged over the picks.
    assert!((0.08..0.105).contains(&rate), "non-greedy pick rate {rate}");
}

#[test]
fn mutation_perturbs_about_one_weight_in_ten() {
    let (n, nw, k) = (12, 101, 15);
    let pop = Population::random(5, n, nw, k, 0.1, 1.0);
    let (mut changed, mut total) = (0, 0);
    let mut child = vec![0.0; nw];
    for m in 0..k {
        for j in 0..n {
            pop.write_member(0, j, k + m, &mut child);
            for (a, b) in pop.parent(m, j).iter().zip(&child) {
                total += 1;
                if a != b {
                    changed += 1;
                }
            }
        }
    }
    let rate = changed as f64 / total as f64;
    // 18180 weights: the standard deviation of the rate is about 0.0022.
    assert!((0.093..0.107).contains(&rate), "mutation rate {rate}");
    // A parent is written as it is.
    pop.write_member(0, 3, 2, &mut child);
    assert_eq!(bits(&child), bits(pop.parent(2, 3)));
}

#[test]
fn failures_start_at_their_generation_and_stay() {
    let params = CceaParams { pool_size: 2, ..CceaParams::default() };
    let plan = FailurePlan { generation: 3, fraction: 0.5 };
    let calls: Calls = Arc::default();
    let mut t = trial(&params, Some(&plan), &calls);
    for _ in 0..6 {
        t.step(true).unwrap();
    }
    let expected = failing_rovers(7, 4, 0.5);
    assert_eq!(expected.iter().filter(|&&f| f).count(), 2);
    let none = vec![false; 4];
    let (n, nw) = (4, domain().n_weights());
    // Batches 0, 1 and 2 (each from the second on with the champion before it), then the
    // champion of generation 2 alone: generation 3's batch has the failures, its champion
    // did not; then batches 3 to 6.
    let seen: Vec<(usize, Vec<bool>, RewardKind)> =
        calls.lock().unwrap().iter().map(|(w, failed, kind)| (w.len() / (n * nw), failed.clone(), *kind)).collect();
    let (batch, first, champion) = ((4, RewardKind::Dpp), (5, RewardKind::Dpp), (1, RewardKind::G));
    let plan_of_calls = [
        (batch, &none),
        (first, &none),
        (first, &none),
        (champion, &none),
        (batch, &expected),
        (first, &expected),
        (first, &expected),
        (first, &expected),
    ];
    let wanted: Vec<(usize, Vec<bool>, RewardKind)> =
        plan_of_calls.iter().map(|&((teams, kind), failed)| (teams, failed.clone(), kind)).collect();
    assert_eq!(seen, wanted);
}

#[test]
fn the_last_generation_measures_its_champion_alone() {
    let params = CceaParams { pool_size: 2, generations: 3, ..CceaParams::default() };
    let calls: Calls = Arc::default();
    let mut t = trial(&params, None, &calls);
    for _ in 0..3 {
        assert!(t.step(true).unwrap().performance.is_some());
    }
    let (n, nw) = (4, domain().n_weights());
    let seen: Vec<(usize, RewardKind)> =
        calls.lock().unwrap().iter().map(|(w, _, kind)| (w.len() / (n * nw), *kind)).collect();
    // No batch of a generation past the last.
    assert_eq!(seen, [(4, RewardKind::Dpp), (5, RewardKind::Dpp), (5, RewardKind::Dpp), (1, RewardKind::G)]);
    assert_eq!(bits(&calls.lock().unwrap()[3].0), bits(t.champion()));
}

#[test]
fn calls_to_g_accumulate_and_mean_c_is_reported() {
    let params = CceaParams { pool_size: 3, ..CceaParams::default() };
    let calls: Calls = Arc::default();
    let mut t = trial(&params, None, &calls);
    let a = t.step(true).unwrap();
    let b = t.step(true).unwrap();
    // 6 teams of 4 agents, each with c = 1: 4 logical calls per agent.
    assert_eq!(a.calls_to_g, 6 * 4 * 4);
    assert_eq!(b.calls_to_g, 2 * 6 * 4 * 4);
    assert_eq!(a.mean_c, Some(1.0));
}

#[test]
fn an_unmeasured_generation_evaluates_no_champion_and_learns_the_same() {
    let params = CceaParams { pool_size: 3, ..CceaParams::default() };
    let (every, some): (Calls, Calls) = (Arc::default(), Arc::default());
    let (mut a, mut b) = (trial(&params, None, &every), trial(&params, None, &some));
    let (n, nw, k) = (4, domain().n_weights(), 3);
    let measured = |g: u32| g % 3 == 2;
    for g in 0..6u32 {
        let (x, y) = (a.step(true).unwrap(), b.step(measured(g)).unwrap());
        assert_eq!(y.performance.is_some(), measured(g), "generation {g}");
        if measured(g) {
            assert_eq!(y.performance, x.performance, "generation {g}");
            assert_eq!(bits(b.champion()), bits(a.champion()), "generation {g}");
        }
        assert!(x.performance.is_some());
        assert_eq!((x.calls_to_g, x.g_computed, x.mean_c), (y.calls_to_g, y.g_computed, y.mean_c));
        // The same batches, so the same parents next.
        for j in 0..n {
            for m in 0..k {
                assert_eq!(bits(a.population.parent(m, j)), bits(b.population.parent(m, j)), "generation {g}");
            }
        }
    }
    // One batch per generation (and the next one's), each with the champion of the generation
    // before it where that one was measured; no other evaluation.
    let teams = |calls: &Calls| calls.lock().unwrap().iter().map(|c| (c.0.len() / (n * nw), c.2)).collect::<Vec<_>>();
    let expected = |measure: &dyn Fn(u32) -> bool| {
        (0..7u32).map(|g| (2 * k + (g > 0 && measure(g - 1)) as usize, RewardKind::Dpp)).collect::<Vec<_>>()
    };
    assert_eq!(teams(&every), expected(&|_| true));
    assert_eq!(teams(&some), expected(&measured));
    let batches =
        |calls: &Calls| calls.lock().unwrap().iter().map(|c| bits(&c.0[..2 * k * n * nw])).collect::<Vec<_>>();
    assert_eq!(batches(&every), batches(&some));
}
