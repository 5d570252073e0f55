//! Cooperative coevolution for the continuous rover domain (SPEC section 5, Algorithm 2).
//!
//! The population is stored team-major: row `(m, j)` is member `m` of rover `j`'s pool, so
//! after the pools are shuffled, rows `m * n_rovers .. (m + 1) * n_rovers` are exactly team
//! `m` and the whole population is the batch handed to evaluation, with no staging copy.

use rand::RngExt;
use rand::seq::SliceRandom;
use rand_distr::{Distribution, Normal, StandardNormal};
use stepstone_shared::rng::{Stream, stream_rng};
use stepstone_shared::{AgentOutcome, Domain, RewardKind};

use crate::eval::Session;

/// The learner's parameters (SPEC section 5 defaults in [`CceaParams::default`]).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CceaParams {
    /// Generations to run.
    pub generations: u32,
    /// `k`: parents kept per pool.
    pub pool_size: u32,
    /// Probability that one offspring weight is perturbed.
    pub mutation_rate: f64,
    /// Standard deviation of the perturbation.
    pub mutation_sigma: f64,
    /// Epsilon of the epsilon-greedy selection.
    pub epsilon: f64,
}

impl Default for CceaParams {
    fn default() -> Self {
        CceaParams { generations: 3000, pool_size: 15, mutation_rate: 0.1, mutation_sigma: 1.0, epsilon: 0.1 }
    }
}

/// Robustness runs: from `generation` on, `fraction` of the rovers fail (SPEC 5.9).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FailurePlan {
    pub generation: u32,
    pub fraction: f64,
}

/// What one generation reports.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GenerationStats {
    pub generation: u32,
    /// Running sum of logical calls to G, this generation included.
    pub calls_to_g: u64,
    /// Running sum of G evaluations the implementation really computed.
    pub g_computed: u64,
    /// G of the team of each pool's fittest policy.
    pub performance: f64,
    /// Mean `c_i` over every agent evaluation of the generation (D++ only).
    pub mean_c: Option<f64>,
}

/// The population of all pools.
#[derive(Clone, Debug)]
pub struct Population {
    pub n_pools: usize,
    pub n_weights: usize,
    /// Parents per pool, `k`.
    pub parents: usize,
    /// `2k x n_pools x n_weights`: rows `0..k` hold parents, `k..2k` offspring.
    pub weights: Vec<f32>,
    /// `2k x n_pools` fitness of the last evaluation.
    pub fitness: Vec<f32>,
}

impl Population {
    /// `k` random `N(0, 1)` policies per pool, from the trial's init stream.
    pub fn random(seed: u64, n_pools: usize, n_weights: usize, parents: usize) -> Population {
        let mut rng = stream_rng(seed, Stream::Init, 0);
        let mut weights = vec![0.0f32; 2 * parents * n_pools * n_weights];
        for j in 0..n_pools {
            for m in 0..parents {
                let at = (m * n_pools + j) * n_weights;
                for w in &mut weights[at..at + n_weights] {
                    *w = rng.sample::<f32, _>(StandardNormal);
                }
            }
        }
        Population { n_pools, n_weights, parents, weights, fitness: vec![0.0; 2 * parents * n_pools] }
    }

    /// The policy in row `(member, pool)`.
    pub fn policy(&self, member: usize, pool: usize) -> &[f32] {
        let at = (member * self.n_pools + pool) * self.n_weights;
        &self.weights[at..at + self.n_weights]
    }

    fn policy_mut(&mut self, member: usize, pool: usize) -> &mut [f32] {
        let at = (member * self.n_pools + pool) * self.n_weights;
        &mut self.weights[at..at + self.n_weights]
    }

    /// Every parent yields one offspring in row `k + m`; each offspring weight is perturbed by
    /// `N(0, sigma)` with probability `rate`.
    pub fn mutate(&mut self, rng: &mut impl rand::Rng, rate: f64, sigma: f64) {
        let normal = Normal::new(0.0f64, sigma).expect("validated sigma");
        let k = self.parents;
        for j in 0..self.n_pools {
            for m in 0..k {
                let (parent_at, child_at) =
                    ((m * self.n_pools + j) * self.n_weights, ((k + m) * self.n_pools + j) * self.n_weights);
                self.weights.copy_within(parent_at..parent_at + self.n_weights, child_at);
                for w in &mut self.weights[child_at..child_at + self.n_weights] {
                    if rng.random::<f64>() < rate {
                        *w += normal.sample(rng) as f32;
                    }
                }
            }
        }
    }

    /// Shuffles every pool independently (team formation).
    pub fn shuffle(&mut self, rng: &mut impl rand::Rng, scratch: &mut Vec<f32>, order: &mut Vec<usize>) {
        let members = 2 * self.parents;
        for j in 0..self.n_pools {
            order.clear();
            order.extend(0..members);
            order.shuffle(rng);
            self.permute_pool(j, order, scratch);
        }
    }

    /// Row `m` of pool `j` becomes the former row `order[m]`.
    fn permute_pool(&mut self, j: usize, order: &[usize], scratch: &mut Vec<f32>) {
        let nw = self.n_weights;
        scratch.clear();
        for &from in order {
            scratch.extend_from_slice(self.policy(from, j));
        }
        for m in 0..order.len() {
            self.policy_mut(m, j).copy_from_slice(&scratch[m * nw..(m + 1) * nw]);
        }
    }

    /// Epsilon-greedy selection of `k` survivors per pool (into rows `0..k`, in the order
    /// selected): with probability `1 - epsilon` the fittest remaining policy, else a uniformly
    /// random remaining one. Ties go to the lower row.
    pub fn select(&mut self, rng: &mut impl rand::Rng, epsilon: f64, scratch: &mut Vec<f32>, order: &mut Vec<usize>) {
        let members = 2 * self.parents;
        let mut remaining: Vec<usize> = Vec::with_capacity(members);
        for j in 0..self.n_pools {
            remaining.clear();
            remaining.extend(0..members);
            order.clear();
            for _ in 0..self.parents {
                let pick = if rng.random::<f64>() < 1.0 - epsilon {
                    let mut best = 0;
                    for (r, &m) in remaining.iter().enumerate() {
                        if self.fitness[m * self.n_pools + j] > self.fitness[remaining[best] * self.n_pools + j] {
                            best = r;
                        }
                    }
                    best
                } else {
                    rng.random_range(0..remaining.len())
                };
                order.push(remaining.remove(pick));
            }
            // Rows k..2k are overwritten by the next mutation; keep them in any order.
            order.extend(remaining.iter().copied());
            self.permute_pool(j, order, scratch);
        }
    }

    /// The fittest member of pool `j` (lowest row among ties).
    pub fn fittest(&self, j: usize) -> usize {
        let mut best = 0;
        for m in 1..2 * self.parents {
            if self.fitness[m * self.n_pools + j] > self.fitness[best * self.n_pools + j] {
                best = m;
            }
        }
        best
    }
}

/// The rovers that fail under `plan` for the trial seeded `seed`: `round(fraction * N)` of
/// them, drawn without replacement from the failures stream.
pub fn failing_rovers(seed: u64, n_rovers: usize, fraction: f64) -> Vec<bool> {
    let mut rng = stream_rng(seed, Stream::Failures, 0);
    let count = ((fraction * n_rovers as f64).round() as usize).min(n_rovers);
    let mut order: Vec<usize> = (0..n_rovers).collect();
    order.shuffle(&mut rng);
    let mut failed = vec![false; n_rovers];
    for &j in &order[..count] {
        failed[j] = true;
    }
    failed
}

/// One trial's learning run: state and scratch kept between generations.
pub struct Trial<'a> {
    pub seed: u64,
    pub kind: RewardKind,
    pub params: &'a CceaParams,
    pub failures: Option<&'a FailurePlan>,
    pub population: Population,
    session: Box<dyn Session>,
    n_rovers: usize,
    outcomes: Vec<AgentOutcome>,
    champion: Vec<f32>,
    champion_out: Vec<AgentOutcome>,
    scratch: Vec<f32>,
    order: Vec<usize>,
    calls_to_g: u64,
    g_computed: u64,
    failed_plan: Vec<bool>,
    failed: Vec<bool>,
    generation: u32,
}

impl<'a> Trial<'a> {
    pub fn new(
        domain: &Domain,
        seed: u64,
        kind: RewardKind,
        params: &'a CceaParams,
        failures: Option<&'a FailurePlan>,
        session: Box<dyn Session>,
    ) -> Trial<'a> {
        let n = domain.n_rovers();
        let k = params.pool_size as usize;
        Trial {
            seed,
            kind,
            params,
            failures,
            population: Population::random(seed, n, domain.n_weights(), k),
            session,
            n_rovers: n,
            outcomes: vec![AgentOutcome::default(); 2 * k * n],
            champion: vec![0.0; n * domain.n_weights()],
            champion_out: vec![AgentOutcome::default(); n],
            scratch: Vec::new(),
            order: Vec::new(),
            calls_to_g: 0,
            g_computed: 0,
            failed_plan: failures.map_or_else(|| vec![false; n], |plan| failing_rovers(seed, n, plan.fraction)),
            failed: vec![false; n],
            generation: 0,
        }
    }

    /// Runs one generation: mutate, form teams, evaluate, measure the champion team, select.
    pub fn step(&mut self) -> anyhow::Result<GenerationStats> {
        let g = self.generation;
        if let Some(plan) = self.failures {
            if g >= plan.generation {
                self.failed.copy_from_slice(&self.failed_plan);
            }
        }
        let pop = &mut self.population;
        pop.mutate(
            &mut stream_rng(self.seed, Stream::Mutation, g as u64),
            self.params.mutation_rate,
            self.params.mutation_sigma,
        );
        pop.shuffle(&mut stream_rng(self.seed, Stream::Shuffle, g as u64), &mut self.scratch, &mut self.order);
        self.session.evaluate(&pop.weights, &self.failed, self.kind, &mut self.outcomes)?;
        let mut c_sum = 0u64;
        for (fitness, outcome) in pop.fitness.iter_mut().zip(&self.outcomes) {
            *fitness = outcome.reward(self.kind);
            self.calls_to_g += outcome.g_calls as u64;
            self.g_computed += outcome.g_computed as u64;
            c_sum += outcome.c as u64;
        }
        let nw = pop.n_weights;
        for j in 0..self.n_rovers {
            let best = pop.fittest(j);
            self.champion[j * nw..(j + 1) * nw].copy_from_slice(pop.policy(best, j));
        }
        self.session.evaluate(&self.champion, &self.failed, RewardKind::G, &mut self.champion_out)?;
        let performance = self.champion_out[0].g as f64;
        pop.select(
            &mut stream_rng(self.seed, Stream::Selection, g as u64),
            self.params.epsilon,
            &mut self.scratch,
            &mut self.order,
        );
        self.generation += 1;
        Ok(GenerationStats {
            generation: g,
            calls_to_g: self.calls_to_g,
            g_computed: self.g_computed,
            performance,
            mean_c: (self.kind == RewardKind::Dpp).then(|| c_sum as f64 / self.outcomes.len() as f64),
        })
    }

    /// The champion team of the last generation (`n_rovers x n_weights`).
    pub fn champion(&self) -> &[f32] {
        &self.champion
    }

    /// The failure mask in force.
    pub fn failed(&self) -> &[bool] {
        &self.failed
    }

    pub fn session(&self) -> &dyn Session {
        self.session.as_ref()
    }
}
