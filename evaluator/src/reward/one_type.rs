//! The one-type (homogeneous) path of the reward engine: G, D and every D++ counterfactual of
//! a rover from the observations, with the same sums in the same order as the general path
//! (where the general path skips a term, this one adds `+0.0`, which leaves a non-negative
//! sum's bits alone), so the same bits; the property tests compare the two.
//!
//! Per observed (POI, state) block it keeps the closest `req + 1` observers, ascending. A
//! rover's counterfactuals change a block only where the rover is one of the `req` closest:
//! - removed from a block where it ranks `r >= req`, the `req` closest are the same;
//! - with `n` copies at its own distance added where it ranks `r >= req`, every one of the
//!   `req` closest is at most its distance, so they stay the closest.
//!
//! So each rover keeps only the blocks where it ranks below `req` (its *sightings*, with the
//! rank), at most `req` per block; its removed and copied values come straight from the
//! block's sorted distances and its rank.

use stepstone_shared::{AgentOutcome, DistanceAggregation, RewardKind, RewardParams, TimeAggregation};

use super::{Observed, PoiView, aggregate_replaced, aggregate_time, block_value, insert_sorted, max_outside};

/// The one-type path handles requirements up to this; larger ones take the general path.
/// D++ then needs at most `MAX_REQUIREMENT - 1` copies of a rover (more score the same).
pub(super) const MAX_REQUIREMENT: usize = 9;

/// `COPY_ORDER[need - 1][r][n]`: the positions, in a block's ascending distances, of the
/// `need` terms summed for the rover of rank `r` with `n` copies of it added: the closest up
/// to the rover itself, then `min(n, need - 1 - r)` copies at its distance, then the next
/// ones. Ranks and copy counts past `need - 1` are never asked for.
pub(super) const COPY_ORDER: [[[[u8; MAX_REQUIREMENT]; MAX_REQUIREMENT]; MAX_REQUIREMENT]; MAX_REQUIREMENT] =
    copy_order();

const fn copy_order() -> [[[[u8; MAX_REQUIREMENT]; MAX_REQUIREMENT]; MAX_REQUIREMENT]; MAX_REQUIREMENT] {
    let mut table = [[[[0u8; MAX_REQUIREMENT]; MAX_REQUIREMENT]; MAX_REQUIREMENT]; MAX_REQUIREMENT];
    let mut need = 1;
    while need <= MAX_REQUIREMENT {
        let mut r = 0;
        while r < need {
            let room = need - 1 - r;
            let mut n = 1;
            while n < MAX_REQUIREMENT {
                let copies = if n < room { n } else { room };
                let mut m = 0;
                while m < need {
                    let at = if m <= r {
                        m
                    } else if m <= r + copies {
                        r
                    } else {
                        m - copies
                    };
                    table[need - 1][r][n][m] = at as u8;
                    m += 1;
                }
                n += 1;
            }
            r += 1;
        }
        need += 1;
    }
    table
}

/// One observed (POI, state) block.
#[derive(Clone, Copy, Debug, Default)]
struct Block {
    poi: u32,
    state: u32,
    /// Observers within the radius.
    count: u32,
}

/// A block where a rover is one of the `req` closest observers.
#[derive(Clone, Copy, Debug, Default)]
struct Sight {
    /// Index into the observed blocks.
    block: u32,
    /// The rover's rank among the block's observers (0 = closest), below `req`.
    rank: u32,
}

/// Reusable state of the one-type path; steady state allocates nothing.
#[derive(Clone, Debug, Default)]
pub(super) struct OneType {
    total_required: f32,
    n_states: usize,
    blocks: Vec<Block>,
    /// Per block, `req + 1` slots: the closest observers' clamped distances, ascending, and
    /// their rovers.
    distance: Vec<f32>,
    rover: Vec<u32>,
    /// Per (POI, counted state), dense: the real team's observation value.
    base_obs: Vec<f32>,
    /// Per POI: the real team's time aggregate, and (with `Max`) the first state attaining it.
    base_poi: Vec<f32>,
    base_best: Vec<u32>,
    /// Per rover: whether it observes anything at all (for the `G computed` count).
    observes: Vec<bool>,
    /// Rover `j`'s sightings are `sights[offsets[j]..offsets[j + 1]]`, by POI, then state.
    offsets: Vec<u32>,
    cursor: Vec<u32>,
    sights: Vec<Sight>,
    /// Per variant, per POI: the changed team's time aggregates.
    variant_poi: Vec<f32>,
    /// Per sighting of one POI run, per variant (aggregations other than `Max`).
    run_values: Vec<f32>,
}

impl OneType {
    /// Whether this path handles `params` (one type, requirement at most [`MAX_REQUIREMENT`]).
    pub(super) fn handles(params: &RewardParams) -> bool {
        params.requirements.len() == 1 && (1..=MAX_REQUIREMENT as u32).contains(&params.requirements[0])
    }

    /// Scores one team (see [`super::RewardEngine::score_observed`]).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn score(
        &mut self,
        pois: PoiView<'_>,
        n_counted: usize,
        observed: &[Observed],
        n_rovers: usize,
        params: &RewardParams,
        kind: RewardKind,
        out: &mut [AgentOutcome],
    ) -> f32 {
        // One copy of `build` and `rovers` per requirement: loops over the closest observers
        // then have constant trip counts (unrolled, no bounds checks).
        macro_rules! by_need {
            ($this:ident . $f:ident ( $($arg:expr),* )) => {
                match params.requirements[0] {
                    1 => $this.$f::<1>($($arg),*),
                    2 => $this.$f::<2>($($arg),*),
                    3 => $this.$f::<3>($($arg),*),
                    4 => $this.$f::<4>($($arg),*),
                    5 => $this.$f::<5>($($arg),*),
                    6 => $this.$f::<6>($($arg),*),
                    7 => $this.$f::<7>($($arg),*),
                    8 => $this.$f::<8>($($arg),*),
                    9 => $this.$f::<9>($($arg),*),
                    _ => unreachable!("OneType::handles checked the requirement"),
                }
            };
        }
        const _: () = assert!(MAX_REQUIREMENT == 9);
        let g = by_need!(self.build(pois, n_counted, observed, n_rovers, params, kind != RewardKind::G));
        by_need!(self.rovers(g, pois, params, kind, out));
        g
    }

    /// Every rover's outcome, given `G(z) = g` and the blocks [`OneType::build`] made.
    fn rovers<const NEED: usize>(
        &mut self,
        g: f32,
        pois: PoiView<'_>,
        params: &RewardParams,
        kind: RewardKind,
        out: &mut [AgentOutcome],
    ) {
        let n_rovers = out.len() as u32;
        let n_pois = pois.len();
        for (i, agent) in out.iter_mut().enumerate() {
            let observes = kind != RewardKind::G && self.observes[i];
            if observes {
                self.rover::<NEED>(i, pois, params, kind);
            }
            let values = &self.variant_poi;
            let total = |v: usize| -> f32 { values[v * n_pois..(v + 1) * n_pois].iter().sum() };
            *agent = outcome(kind, g, observes, n_rovers, NEED as u32 - 1, total);
        }
    }

    /// Builds the blocks and, with `counterfactuals` (D and D++; G needs only the block
    /// values), the sightings from the observations (by POI, state, rover) and returns `G(z)`.
    fn build<const NEED: usize>(
        &mut self,
        pois: PoiView<'_>,
        n_states: usize,
        observed: &[Observed],
        n_rovers: usize,
        params: &RewardParams,
        counterfactuals: bool,
    ) -> f32 {
        let (need, stride) = (NEED, NEED + 1);
        self.total_required = params.total_required() as f32;
        self.n_states = n_states;
        // Sized for every block once (a no-op from the second team on): blocks are written by
        // index, with no capacity checks per block.
        let max_blocks = pois.len() * n_states;
        self.blocks.resize(max_blocks, Block::default());
        self.distance.resize(max_blocks * stride, 0.0);
        self.rover.resize(max_blocks * stride, 0);
        self.base_obs.clear();
        self.base_obs.resize(max_blocks, 0.0);
        self.observes.clear();
        self.observes.resize(n_rovers, false);
        // Sightings per rover, counted first (cursor), then placed.
        self.cursor.clear();
        self.cursor.resize(n_rovers, 0);
        // Each block's closest observers in fixed-size locals, then stored once: a plain loop
        // over the observations (`chunk_by` and per-block `resize` cost more than the work).
        let min_distance = params.min_distance;
        // (POI, state) as one key: one compare per observation.
        let key = |o: &Observed| (u64::from(o.poi) << 32) | u64::from(o.state);
        let mut n_blocks = 0;
        let mut k = 0;
        while k < observed.len() {
            let block_key = key(&observed[k]);
            let (p, si) = (observed[k].poi as usize, observed[k].state as usize);
            let mut top_distance = [f32::INFINITY; MAX_REQUIREMENT + 1];
            let mut top_rover = [u32::MAX; MAX_REQUIREMENT + 1];
            let mut count = 0usize;
            while k < observed.len() && key(&observed[k]) == block_key {
                let seen = observed[k];
                // (Not `f32::max`: its NaN handling cost 14 instructions; distances are never NaN.)
                let distance = if seen.distance < min_distance { min_distance } else { seen.distance };
                let (distances, rovers) = (&mut top_distance[..stride], &mut top_rover[..stride]);
                insert_sorted(distances, rovers, count, distance, seen.rover);
                if counterfactuals {
                    self.observes[seen.rover as usize] = true;
                }
                count += 1;
                k += 1;
            }
            if count >= need {
                let sum = top_distance[..need].iter().fold(0.0f32, |s, &d| s + d);
                self.base_obs[p * n_states + si] = block_value(params, self.total_required, pois.value[p], sum);
            }
            if !counterfactuals {
                continue;
            }
            for &j in &top_rover[..count.min(need)] {
                self.cursor[j as usize] += 1;
            }
            let at = n_blocks * stride;
            self.distance[at..at + stride].copy_from_slice(&top_distance[..stride]);
            self.rover[at..at + stride].copy_from_slice(&top_rover[..stride]);
            self.blocks[n_blocks] = Block { poi: p as u32, state: si as u32, count: count as u32 };
            n_blocks += 1;
        }
        let g = self.base_poi_values(pois, params, counterfactuals);
        if !counterfactuals {
            return g;
        }
        self.offsets.clear();
        self.offsets.push(0);
        let mut total = 0u32;
        for c in &mut self.cursor {
            let start = total;
            total += *c;
            *c = start;
            self.offsets.push(total);
        }
        self.sights.clear();
        self.sights.resize(total as usize, Sight::default());
        for (b, block) in self.blocks[..n_blocks].iter().enumerate() {
            let rovers = &self.rover[b * stride..b * stride + (block.count as usize).min(need)];
            for (rank, &j) in rovers.iter().enumerate() {
                let at = &mut self.cursor[j as usize];
                self.sights[*at as usize] = Sight { block: b as u32, rank: rank as u32 };
                *at += 1;
            }
        }
        g
    }

    /// Every POI's time aggregate of the real team (and, with `best`, the first state that
    /// attains it), from the block values; returns their sum, `G(z)`.
    fn base_poi_values(&mut self, pois: PoiView<'_>, params: &RewardParams, best: bool) -> f32 {
        let n_states = self.n_states;
        self.base_poi.clear();
        self.base_best.clear();
        for p in 0..pois.len() {
            // (No counted states at all is possible: T = 0 without the initial state.)
            let values = &self.base_obs[p * n_states..(p + 1) * n_states];
            let aggregate = aggregate_time(params.time_aggregation, values.iter().copied());
            self.base_poi.push(aggregate);
            if best {
                self.base_best.push(values.iter().position(|&v| v == aggregate).unwrap_or(0) as u32);
            }
        }
        self.base_poi.iter().sum()
    }

    /// The values of the block of `sight` with its rover removed (`out[0]`) and with
    /// `1..variants` copies of it added (`out[n]`): exactly the general path's values. Slots
    /// from `variants` on are left meaningless.
    #[inline]
    // A constant index range unrolls; an iterator over the slice measured more instructions.
    #[allow(clippy::needless_range_loop)]
    fn variants<const NEED: usize>(
        &self,
        sight: Sight,
        value: f32,
        params: &RewardParams,
        variants: usize,
        out: &mut [f32; NEED],
    ) {
        let stride = NEED + 1;
        let count = self.blocks[sight.block as usize].count as usize;
        let start = sight.block as usize * stride;
        let d = &self.distance[start..start + stride];
        let r = sight.rank as usize;
        // The distance sums first, then every division at once (in SIMD lanes; division is
        // correctly rounded there too). The sums are branch-free selects over `NEED`
        // positions, in the general path's order: adding `+0.0` for a skipped position leaves
        // a positive partial sum exactly as it was.
        // `NEED` slots: D++ needs at most `NEED - 1` copies (see `MAX_REQUIREMENT`).
        let mut sums = [1.0f32; NEED];
        let mut observed = [false; NEED];
        // Removed: the `NEED` closest of the others, ascending.
        let mut sum = 0.0f32;
        for k in 0..=NEED {
            sum += if k == r { 0.0 } else { d[k] };
        }
        (sums[0], observed[0]) = (sum, count > NEED);
        // With `n` copies: the closest up to the rover itself, then `min(n, room)` copies at
        // its distance, then the next ones (equal distances are equal values, so which of
        // them comes first does not change a bit).
        // The positions come from a table built at compile time (`COPY_ORDER`).
        let order = &COPY_ORDER[NEED - 1][r.min(MAX_REQUIREMENT - 1)];
        for n in 1..variants {
            let mut sum = 0.0f32;
            for &at in &order[n.min(MAX_REQUIREMENT - 1)][..NEED] {
                sum += d[(at as usize).min(NEED)];
            }
            (sums[n], observed[n]) = (sum, count + n >= NEED);
        }
        let mean = params.distance_aggregation == DistanceAggregation::Mean;
        let total = self.total_required;
        for ((slot, &sum), &seen) in out.iter_mut().zip(&sums).zip(&observed) {
            let x = if mean { value / (sum / total) } else { value / sum };
            *slot = if seen { x } else { 0.0 };
        }
    }

    /// Rover `i`'s changed teams' POI values into `variant_poi` (variant-major): variant 0
    /// removes the rover, variant `n` adds `n` copies of it (for [`RewardKind::Dpp`]).
    fn rover<const NEED: usize>(&mut self, i: usize, pois: PoiView<'_>, params: &RewardParams, kind: RewardKind) {
        let n_states = self.n_states;
        let n_pois = pois.len();
        let cap = NEED - 1;
        // Variant 0 removes rover i; variant n adds n copies at its position.
        let variants = if kind == RewardKind::Dpp { 1 + cap } else { 1 };
        let mut poi_values = std::mem::take(&mut self.variant_poi);
        poi_values.clear();
        for _ in 0..variants {
            poi_values.extend_from_slice(&self.base_poi);
        }
        let mut run_values = std::mem::take(&mut self.run_values);
        let sights = &self.sights[self.offsets[i] as usize..self.offsets[i + 1] as usize];
        let poi_of = |s: &Sight| self.blocks[s.block as usize].poi;
        let state_of = |s: &Sight| self.blocks[s.block as usize].state as usize;
        for run in sights.chunk_by(|a, b| poi_of(a) == poi_of(b)) {
            let p = poi_of(&run[0]) as usize;
            let base = &self.base_obs[p * n_states..(p + 1) * n_states];
            let mut values = [0.0f32; NEED];
            if params.time_aggregation == TimeAggregation::Max {
                // max is exact: the maximum of the same values in any order has the same bits.
                let mut best = [f32::NEG_INFINITY; NEED];
                let mut touches_best = false;
                for &s in run {
                    self.variants::<NEED>(s, pois.value[p], params, variants, &mut values);
                    for (m, &v) in best.iter_mut().zip(&values) {
                        *m = m.max(v);
                    }
                    touches_best |= state_of(&s) == self.base_best[p] as usize;
                }
                let untouched =
                    if touches_best { max_outside(base, run.iter().map(state_of)) } else { self.base_poi[p] };
                for (v, &m) in best[..variants].iter().enumerate() {
                    poi_values[v * n_pois + p] = m.max(untouched);
                }
            } else {
                run_values.clear();
                for &s in run {
                    self.variants::<NEED>(s, pois.value[p], params, variants, &mut values);
                    run_values.extend_from_slice(&values[..variants]);
                }
                for v in 0..variants {
                    poi_values[v * n_pois + p] = aggregate_replaced(
                        params.time_aggregation,
                        base,
                        run.len(),
                        |r| state_of(&run[r]),
                        |r| run_values[r * variants + v],
                    );
                }
            }
        }
        self.run_values = run_values;
        self.variant_poi = poi_values;
    }
}

/// Rover `i`'s outcome under `kind` in a team of `n_rovers` with `G(z) = g`, from `total(v)`:
/// the changed team's `G` with the rover removed (`v = 0`) or with `v = 1..=cap` copies of it
/// added (more than `cap` copies score as `cap`). A rover that never `observes` a POI changes
/// no counterfactual: D = 0 and every D++^n = 0, so Algorithm 3 returns D with `c_i = 0`.
pub(super) fn outcome(
    kind: RewardKind,
    g: f32,
    observes: bool,
    n_rovers: u32,
    cap: u32,
    total: impl Fn(usize) -> f32,
) -> AgentOutcome {
    let mut agent = AgentOutcome { g, g_calls: kind.logical_g_calls(0), g_computed: 1, ..AgentOutcome::default() };
    if kind == RewardKind::G || !observes {
        return agent;
    }
    let d = g - total(0);
    agent.d = d;
    agent.g_computed = 2;
    if kind != RewardKind::Dpp {
        return agent;
    }
    let (dpp, c, computed) = algorithm3(g, d, n_rovers, cap, total);
    agent.dpp = dpp;
    agent.c = c;
    agent.g_calls = kind.logical_g_calls(c);
    agent.g_computed += computed;
    agent
}

/// Algorithm 3 (SPEC 3) for a rover with `D = d`: `(D++, c_i, G computed)`.
fn algorithm3(g: f32, d: f32, n_rovers: u32, cap: u32, total: impl Fn(usize) -> f32) -> (f32, u32, u32) {
    if n_rovers == 1 {
        return (d, 0, 0);
    }
    // G with n copies added, n >= 1: saturated at `cap` copies (0 copies is G).
    // With no copy that can matter (req = 1), the general path's counterfactual with 0
    // copies re-adds the real values in the real order: G itself, bit for bit.
    let with_copies = |n: u32| if cap == 0 { g } else { total(n.min(cap) as usize) };
    let full = n_rovers - 1;
    let full_value = (with_copies(full) - g) / full as f32;
    if full_value <= d {
        return (d, 0, 1);
    }
    let mut c = 0u32;
    let result = loop {
        c += 1;
        let value = (with_copies(c) - g) / c as f32;
        if value > d {
            break value;
        }
        if c == full {
            break d;
        }
    };
    // Distinct saturated copy counts asked for: min(full, cap), then min(n, cap) for
    // n = 1..=c (nondecreasing, so min(c, cap) distinct values when cap >= 1).
    let swept = c.min(cap);
    let computed = if cap == 0 { 1 } else { swept + u32::from(full.min(cap) > swept) };
    (result, c, computed)
}
