//! Cooperative coevolution for the continuous rover domain (SPEC section 5, Algorithm 2).
//!
//! The parents are stored, and a generation's children once written. Each generation the
//! pools are shuffled into `2k` teams and the teams are written, parents copied and children
//! mutated on the spot, straight into the memory evaluation reads (a loaned shared-memory
//! sample with evaluator processes): no staging copy. Each child has its own random stream,
//! so it can be written again, the same, for the champion team, for the next parents, or for
//! a batch that must be resent.

use rand::RngExt;
use rand::seq::SliceRandom;
use rand_distr::StandardNormal;
use stepstone_shared::rng::{Stream, stream_rng};
use stepstone_shared::{AgentOutcome, Domain, RewardKind};

use crate::eval::Session;
use crate::mutation::Mutation;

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
    /// G of the team of each pool's fittest policy, where the generation was measured
    /// (`Trial::step(true)`; the runner measures the generations it records). That team rides
    /// in the next generation's batch (see [`Trial::step`]); evaluated alone it costs a whole
    /// lane group's rollout for one team (a generation's batch is two): measured alone every
    /// generation, `stepstone run fig5.3` took about 1.35 times as long.
    pub performance: Option<f64>,
    /// Mean `c_i` over every agent evaluation of the generation (D++ only).
    pub mean_c: Option<f64>,
}

/// The members of every pool. Each child has its own random stream (generation, pool, child),
/// so it is the same wherever it is written: straight into the batch being evaluated, the
/// champion team, the next parents. Children written into the batch are also kept (a copy in
/// the pool's store) until the generation ends, so the champion and the next parents take
/// them from there instead of drawing the mutation again (it is the learner's largest cost;
/// the batch's are drawn together, see [`crate::mutation::mutate_all`]).
///
/// A pool's store has `2k` slots: its `k` parents' and the `k` its children are kept in.
/// Members name their slots (`slots`), so the next parents are the survivors' slots, not
/// copies of them, and the next children take the slots left over.
#[derive(Clone, Debug)]
pub struct Population {
    pub n_pools: usize,
    pub n_weights: usize,
    /// Parents per pool, `k`; a pool holds `2k` members in a generation (parents `0..k`,
    /// member `k + c` is parent `c`'s child).
    pub parents: usize,
    /// Mutation probability and standard deviation.
    pub rate: f64,
    pub sigma: f64,
    seed: u64,
    /// `2k x n_pools x n_weights`: slot `s` of pool `j` at `(s * n_pools + j) * n_weights`.
    store: Vec<f32>,
    /// `n_pools x 2k`: the slot of member `m` of pool `j` at `j * 2k + m`; a pool's `2k`
    /// slots, each once.
    slots: Vec<usize>,
    /// `n_pools x k`: whether child `c` of pool `j` of generation `children_of` is in its
    /// slot (`j * k + c`). `children_of` is `None` when the parents changed since
    /// (`advance`): no child kept is theirs.
    kept: Vec<bool>,
    children_of: Option<u32>,
}

impl Population {
    /// `k` random `N(0, 1)` policies per pool, from the trial's init stream.
    pub fn random(seed: u64, n_pools: usize, n_weights: usize, parents: usize, rate: f64, sigma: f64) -> Population {
        let mut rng = stream_rng(seed, Stream::Init, 0);
        let mut store = vec![0.0f32; 2 * parents * n_pools * n_weights];
        for j in 0..n_pools {
            for m in 0..parents {
                let at = (m * n_pools + j) * n_weights;
                for w in &mut store[at..at + n_weights] {
                    *w = rng.sample::<f32, _>(StandardNormal);
                }
            }
        }
        Population {
            n_pools,
            n_weights,
            parents,
            rate,
            sigma,
            seed,
            store,
            slots: (0..n_pools).flat_map(|_| 0..2 * parents).collect(),
            kept: vec![false; parents * n_pools],
            children_of: None,
        }
    }

    /// Where slot `slot` of pool `j` is in `store`.
    fn place(&self, slot: usize, j: usize) -> std::ops::Range<usize> {
        let at = (slot * self.n_pools + j) * self.n_weights;
        at..at + self.n_weights
    }

    /// The slot of member `member` of pool `j`.
    fn slot(&self, j: usize, member: usize) -> usize {
        self.slots[j * 2 * self.parents + member]
    }

    /// Parent `m` of pool `j`.
    pub fn parent(&self, m: usize, j: usize) -> &[f32] {
        &self.store[self.place(self.slot(j, m), j)]
    }

    /// Writes member `member` (`0..2k`) of pool `j` in generation `generation` into `dst`:
    /// a parent as it is, or a child: its parent with each weight perturbed by `N(0, sigma)`
    /// with probability `rate`, from the child's own stream (the reference
    /// [`crate::mutation::mutate`]).
    pub fn write_member(&self, generation: u32, j: usize, member: usize, dst: &mut [f32]) {
        let k = self.parents;
        let parent = member % k;
        dst.copy_from_slice(self.parent(parent, j));
        if member >= k {
            crate::mutation::mutate(&self.mutation(), self.child_stream(generation, j, parent), dst);
        }
    }

    /// The mutation this population's children get.
    fn mutation(&self) -> Mutation {
        Mutation::new(self.seed, self.rate, self.sigma).expect("validated sigma")
    }

    /// The mutation stream of parent `parent`'s child in pool `j` in generation `generation`.
    fn child_stream(&self, generation: u32, j: usize, parent: usize) -> u64 {
        ((generation as u64) << 32) | (j * self.parents + parent) as u64
    }

    /// As [`Population::write_member`], the same numbers, with children kept: a child written
    /// once in `generation` is copied from where it was kept, else drawn and kept.
    pub fn write_member_kept(&mut self, generation: u32, j: usize, member: usize, dst: &mut [f32]) {
        let k = self.parents;
        if member >= k {
            self.keep_generation(generation);
            if !self.kept[j * k + member - k] {
                self.write_member(generation, j, member, dst);
                self.keep(j, member - k, dst);
                return;
            }
        }
        dst.copy_from_slice(&self.store[self.place(self.slot(j, member), j)]);
    }

    /// Keeps `weights` as child `c` of pool `j` of generation `children_of`.
    fn keep(&mut self, j: usize, c: usize, weights: &[f32]) {
        let at = self.place(self.slot(j, self.parents + c), j);
        self.store[at].copy_from_slice(weights);
        self.kept[j * self.parents + c] = true;
    }

    /// Makes the children's slots hold `generation`'s children (none kept yet when they held
    /// others).
    fn keep_generation(&mut self, generation: u32) {
        if self.children_of != Some(generation) {
            self.kept.fill(false);
            self.children_of = Some(generation);
        }
    }

    /// The teams of a generation: `order[j][m]` is the member of pool `j` in team `m`, each
    /// pool shuffled independently, so every member of every pool plays in exactly one team.
    pub fn form_teams(&self, generation: u32, order: &mut Vec<Vec<usize>>) {
        let mut rng = stream_rng(self.seed, Stream::Shuffle, generation as u64);
        order.resize_with(self.n_pools, Vec::new);
        for pool in order.iter_mut() {
            pool.clear();
            pool.extend(0..2 * self.parents);
            pool.shuffle(&mut rng);
        }
    }

    /// Writes teams `first..` of a generation (`dst` holds whole teams) in team-major order.
    /// The children not kept yet are mutated where they are written, together
    /// ([`crate::mutation::mutate_all`]), then kept.
    pub fn write_teams(&mut self, generation: u32, order: &[Vec<usize>], first: usize, dst: &mut [f32]) {
        let (n, nw, k) = (self.n_pools, self.n_weights, self.parents);
        self.keep_generation(generation);
        // Each child drawn here: where it is written, its stream, its pool and parent.
        let mut fresh: Vec<(&mut [f32], u64)> = Vec::new();
        let mut owners = Vec::new();
        for (t, team) in dst.chunks_exact_mut(n * nw).enumerate() {
            for (j, place) in team.chunks_exact_mut(nw).enumerate() {
                let member = order[j][first + t];
                match member.checked_sub(k) {
                    Some(parent) if !self.kept[j * k + parent] => {
                        place.copy_from_slice(self.parent(parent, j));
                        fresh.push((place, self.child_stream(generation, j, parent)));
                        owners.push((j, parent));
                    }
                    // A parent, or a child kept already.
                    _ => self.write_member_kept(generation, j, member, place),
                }
            }
        }
        crate::mutation::mutate_all(&self.mutation(), &mut fresh);
        for ((weights, _), (j, c)) in fresh.iter().zip(owners) {
            self.keep(j, c, weights);
        }
    }

    /// Makes the selected members (per pool, `k` distinct members, in order) the next
    /// parents: their slots become the parents', the pool's other slots the next children's.
    ///
    /// # Panics
    /// If `survivors` does not name `k` distinct members of every pool ([`select`] does).
    pub fn advance(&mut self, generation: u32, survivors: &[Vec<usize>]) {
        let (n, k) = (self.n_pools, self.parents);
        assert_eq!(survivors.len(), n, "survivors of every pool");
        self.keep_generation(generation);
        // Usually every child was written (and kept) for the batch: then no per-member test,
        // whose answer, with survivors at random, the branch predictor could not guess.
        let all_kept = self.kept.iter().all(|&kept| kept);
        // The next slots of a pool: parents', then children's (and one spare place, written
        // past the last child by the branch-free gathering of the free slots below).
        let mut next = vec![usize::MAX; 2 * k + 1];
        let mut taken = vec![false; 2 * k];
        for (j, chosen) in survivors.iter().enumerate() {
            assert_eq!(chosen.len(), k, "k survivors in pool {j}");
            for (m, &member) in chosen.iter().enumerate() {
                // A child no batch wrote is drawn into its slot now.
                if !all_kept && member >= k && !self.kept[j * k + member - k] {
                    let mut child = vec![0.0; self.n_weights];
                    self.write_member(generation, j, member, &mut child);
                    self.keep(j, member - k, &child);
                }
                let slot = self.slot(j, member);
                assert!(!taken[slot], "member {member} of pool {j} survives twice");
                (next[m], taken[slot]) = (slot, true);
            }
            // The `k` slots left over, in order, without a branch per slot.
            let mut at = k;
            for (s, &taken) in taken.iter().enumerate() {
                next[at] = s;
                at += usize::from(!taken);
            }
            debug_assert_eq!(at, 2 * k);
            self.slots[j * 2 * k..(j + 1) * 2 * k].copy_from_slice(&next[..2 * k]);
            taken.fill(false);
        }
        // The kept children are the old parents' children.
        self.children_of = None;
    }
}

/// Epsilon-greedy selection of `k` of the members with fitness `fitness` (SPEC section 5):
/// `k` times, with probability `1 - epsilon` the fittest remaining member (the lowest index
/// among ties), else a uniformly random remaining one. The same picks, and the same draws from
/// `rng`, as [`select_scan`], which it is tested against.
///
/// The members are ranked once (fitness down, index up: a count per member of those ahead of
/// it, compares without a branch), so a greedy pick is the next member in rank order still
/// remaining, where the scan looked for the fittest of the remaining ones at every pick (its
/// running maximum's branch went either way at random: about a tenth of the learner's own time).
/// Pools of more than 64 members, or with a NaN fitness (which the scan's compares treat in a
/// way of their own), go to the scan.
pub fn select(fitness: &[f32], k: usize, epsilon: f64, rng: &mut impl rand::Rng) -> Vec<usize> {
    let n = fitness.len();
    if n > 64 || fitness.iter().any(|f| f.is_nan()) {
        return select_scan(fitness, k, epsilon, rng);
    }
    let order = ranks(fitness);
    // Bit `m`: member `m` remains.
    let mut remaining = if n == 64 { u64::MAX } else { (1 << n) - 1 };
    let mut next = 0;
    let picks = k.min(n);
    let mut chosen = Vec::with_capacity(picks);
    for left in (n - picks + 1..=n).rev() {
        let pick = if rng.random::<f64>() < 1.0 - epsilon {
            while remaining & 1 << order[next] == 0 {
                next += 1;
            }
            order[next] as usize
        } else {
            // The `r`-th remaining member in index order, as the scan's list of them has it.
            let mut rest = remaining;
            for _ in 0..rng.random_range(0..left) {
                rest &= rest - 1;
            }
            rest.trailing_zeros() as usize
        };
        remaining &= !(1 << pick);
        chosen.push(pick);
    }
    chosen
}

/// `order[r]`: the member of rank `r` (fitness down, index up) of at most 64 members, none
/// NaN. Ahead of member `i` are the fitter members and the equally fit ones of lower index;
/// their count is its rank. Each member in turn is compared with all of them at once, so the
/// counts are whole vectors (with AVX2 where the CPU has it) of a fixed width, 32 or 64, the
/// places past the members unused.
fn ranks(fitness: &[f32]) -> [u8; 64] {
    #[inline(always)]
    fn count<const W: usize>(fitness: &[f32]) -> [u8; 64] {
        let mut f = [0.0f32; W];
        f[..fitness.len()].copy_from_slice(fitness);
        let index: [u32; W] = std::array::from_fn(|i| i as u32);
        let mut ahead = [0u32; W];
        for (j, &g) in fitness.iter().enumerate() {
            for ((ahead, &f), &i) in ahead.iter_mut().zip(&f).zip(&index) {
                *ahead += u32::from((g > f) | ((g == f) & ((j as u32) < i)));
            }
        }
        let mut order = [0u8; 64];
        for (i, &rank) in ahead[..fitness.len()].iter().enumerate() {
            order[rank as usize] = i as u8;
        }
        order
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn count_avx2<const W: usize>(fitness: &[f32]) -> [u8; 64] {
        count::<W>(fitness)
    }
    debug_assert!(fitness.len() <= 64);
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 checked just above.
        return unsafe { if fitness.len() <= 32 { count_avx2::<32>(fitness) } else { count_avx2::<64>(fitness) } };
    }
    if fitness.len() <= 32 { count::<32>(fitness) } else { count::<64>(fitness) }
}

/// [`select`] the plain way, a scan of the remaining members for the fittest at every greedy
/// pick: the reference.
pub fn select_scan(fitness: &[f32], k: usize, epsilon: f64, rng: &mut impl rand::Rng) -> Vec<usize> {
    let mut remaining: Vec<usize> = (0..fitness.len()).collect();
    let mut chosen = Vec::with_capacity(k);
    for _ in 0..k.min(fitness.len()) {
        let pick = if rng.random::<f64>() < 1.0 - epsilon {
            // The best fitness so far kept beside its index (not loaded again through
            // `remaining` for every compare): the same picks, ties and NaNs included.
            let (mut best, mut best_fitness) = (0, fitness[remaining[0]]);
            for (r, &m) in remaining.iter().enumerate().skip(1) {
                if fitness[m] > best_fitness {
                    (best, best_fitness) = (r, fitness[m]);
                }
            }
            best
        } else {
            rng.random_range(0..remaining.len())
        };
        chosen.push(remaining.remove(pick));
    }
    chosen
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
    /// `order[j][m]`: the member of pool `j` in team `m` this generation.
    order: Vec<Vec<usize>>,
    /// `fitness[j][member]` of this generation.
    fitness: Vec<Vec<f32>>,
    champion: Vec<f32>,
    champion_out: Vec<AgentOutcome>,
    calls_to_g: u64,
    g_computed: u64,
    failed_plan: Vec<bool>,
    failed: Vec<bool>,
    generation: u32,
    /// The generation whose batch `outcomes` holds already (evaluated with the champion of
    /// the one before).
    evaluated: Option<u32>,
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
            population: Population::random(seed, n, domain.n_weights(), k, params.mutation_rate, params.mutation_sigma),
            session,
            n_rovers: n,
            outcomes: vec![AgentOutcome::default(); (2 * k + 1) * n],
            order: Vec::new(),
            fitness: vec![vec![0.0; 2 * k]; n],
            champion: vec![0.0; n * domain.n_weights()],
            champion_out: vec![AgentOutcome::default(); n],
            calls_to_g: 0,
            g_computed: 0,
            failed_plan: failures.map_or_else(|| vec![false; n], |plan| failing_rovers(seed, n, plan.fraction)),
            failed: vec![false; n],
            generation: 0,
            evaluated: None,
        }
    }

    /// Runs one generation: form teams of parents and offspring (written straight into the
    /// evaluation's memory), evaluate, measure the champion team if `measure` (see
    /// [`GenerationStats::performance`]), select the next parents.
    ///
    /// A measured champion rides in the next generation's batch, as one team more (a batch of
    /// `2k` teams leaves lanes idle in its last lane group: the standard 30 teams fill 30 of
    /// 32), so that batch is evaluated here, at the end of this step, and the next step starts
    /// from its outcomes. Evaluation is a pure function of each team, so the numbers are those
    /// of evaluating each alone. The champion is evaluated alone after the last generation
    /// and where the failures start with the next one (its batch has another failure mask).
    pub fn step(&mut self, measure: bool) -> anyhow::Result<GenerationStats> {
        let g = self.generation;
        if self.fails_in(g) {
            self.failed.copy_from_slice(&self.failed_plan);
        }
        let (k, n) = (self.population.parents, self.n_rovers);
        if self.evaluated != Some(g) {
            self.population.form_teams(g, &mut self.order);
            self.evaluate_batch(g, false)?;
        }
        let outcomes = &self.outcomes[..2 * k * n];
        let mut c_sum = 0u64;
        for (m, team) in outcomes.chunks_exact(n).enumerate() {
            for (j, outcome) in team.iter().enumerate() {
                self.fitness[j][self.order[j][m]] = outcome.reward(self.kind);
                self.calls_to_g += outcome.g_calls as u64;
                self.g_computed += outcome.g_computed as u64;
                c_sum += outcome.c as u64;
            }
        }
        let mean_c = (self.kind == RewardKind::Dpp).then(|| c_sum as f64 / outcomes.len() as f64);
        if measure {
            self.write_champion(g);
        }
        let mut rng = stream_rng(self.seed, Stream::Selection, g as u64);
        let survivors: Vec<Vec<usize>> =
            self.fitness.iter().map(|f| select(f, k, self.params.epsilon, &mut rng)).collect();
        self.population.advance(g, &survivors);
        self.generation += 1;
        let performance = if !measure {
            None
        } else if g + 1 < self.params.generations && (!self.fails_in(g + 1) || self.fails_in(g)) {
            self.population.form_teams(g + 1, &mut self.order);
            self.evaluate_batch(g + 1, true)?;
            self.evaluated = Some(g + 1);
            Some(self.outcomes[2 * k * n].g as f64)
        } else {
            self.session.evaluate(&self.champion, &self.failed, RewardKind::G, &mut self.champion_out)?;
            Some(self.champion_out[0].g as f64)
        };
        Ok(GenerationStats {
            generation: g,
            calls_to_g: self.calls_to_g,
            g_computed: self.g_computed,
            performance,
            mean_c,
        })
    }

    /// Evaluates generation `g`'s batch (its teams in `order`) into `outcomes`, with the
    /// champion team as one team more if `champion`.
    fn evaluate_batch(&mut self, g: u32, champion: bool) -> anyhow::Result<()> {
        let (k, n) = (self.population.parents, self.n_rovers);
        let teams = 2 * k + champion as usize;
        let (population, order, champion_team) = (&mut self.population, &self.order, &self.champion);
        let team_len = champion_team.len();
        let mut fill = |first: usize, dst: &mut [f32]| {
            // `dst` holds teams `first..`: the population's, then the champion's.
            let ours = (2 * k).saturating_sub(first).min(dst.len() / team_len) * team_len;
            let (teams, rest) = dst.split_at_mut(ours);
            if !teams.is_empty() {
                population.write_teams(g, order, first, teams);
            }
            if !rest.is_empty() {
                rest.copy_from_slice(champion_team);
            }
        };
        self.session.evaluate_with(teams, &mut fill, &self.failed, self.kind, &mut self.outcomes[..teams * n])
    }

    /// Whether the failures are in force in generation `g` (the mask is then `failed_plan`).
    fn fails_in(&self, g: u32) -> bool {
        self.failures.is_some_and(|plan| g >= plan.generation)
    }

    /// Writes the champion team of generation `g` (each pool's fittest member of this
    /// generation) into `champion`. Its G is not counted in the calls to G: it measures the
    /// learner, it is not part of its learning.
    fn write_champion(&mut self, g: u32) {
        let (n, k, nw) = (self.n_rovers, self.population.parents, self.population.n_weights);
        for j in 0..n {
            let fitness = &self.fitness[j];
            let best = (0..2 * k).fold(0, |b, m| if fitness[m] > fitness[b] { m } else { b });
            self.population.write_member_kept(g, j, best, &mut self.champion[j * nw..(j + 1) * nw]);
        }
    }

    /// The champion team of the last measured generation (`n_rovers x n_weights`; zeros
    /// before the first).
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
