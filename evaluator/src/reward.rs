//! G, D and D++ on a recorded trajectory (SPEC sections 2-3), the fast path.
//!
//! The input is the list of observations: every (POI, counted state, rover) within the
//! observation radius, with its distance ([`Observed`]). [`RewardEngine::score`] finds them
//! in a trajectory; the lane kernel finds them for 16 teams at once with SIMD compares
//! ([`RewardEngine::score_observed`]), so pairs outside the radius cost nothing here.
//!
//! One pass over the observations builds, for every (POI, counted state), the closest
//! `req[tau] + 1` observers of each type (clamped distance and rover id) and the observer
//! counts, and for every rover the list of (POI, state) pairs it observes. Then:
//! - `G(z)` is the sum over POIs of the time aggregate of the per-state observation values.
//! - A counterfactual that removes or copies rover `i` changes only the (POI, state) pairs
//!   rover `i` observes (copies stand at rover `i`'s position, so they observe exactly where it
//!   does), so `G(z')` re-aggregates only the POIs rover `i` ever observes.
//! - A POI of type `tau` uses at most `req[tau]` copies of type `tau`, and rover `i` itself
//!   stands with its copies, so `G(z_+nvec,i)` depends on `nvec` only through
//!   `min(nvec[tau], cap[tau])`; the D++ sweep computes each distinct value once.
//! - With every type at its cap (the full team's counterfactual, Algorithm 4's first) every
//!   requirement is met wherever rover `i` observes, and each type's sum is its stored
//!   distances up to rover `i`'s, then copies: no checks and no merge
//!   (`RewardEngine::observation_full`).
//! - Removing rover `i` (D) leaves a block's value alone where every requirement still holds
//!   and `i` is not among its type's `req` nearest: the real value is kept, no sums.
//! - With `Max`, a changed block whose value cannot exceed its POI's maximum so far is not
//!   computed. Removing a rover raises no block's value, so D passes over blocks whose real
//!   value is at most that maximum (and whole POIs whose best state rover `i` does not
//!   observe). Fewer copies raise no block above more copies, so the D++ sweep passes over
//!   blocks whose full-team value (kept from Algorithm 4's first counterfactual) is at most it.
//!   Both hold bit for bit: each type's nearest distances only grow, and rounded sums and the
//!   division are monotone.
//!
//! One rover type (the homogeneous domain) takes its own path, `one_type`: the same values
//! from less bookkeeping (see there). Tests compare the two paths bit for bit.
//!
//! Sums run in the same order as in [`crate::reference`] (types in order, distances ascending
//! within a type; POIs in order; states in order).

use stepstone_shared::{AgentOutcome, DistanceAggregation, RewardKind, RewardParams, TimeAggregation};

use crate::trajectory::Trajectory;

mod lanes;
mod one_type;

pub use lanes::LaneScorer;
pub(crate) use lanes::distances;

/// POIs as parallel slices.
#[derive(Clone, Copy, Debug)]
pub struct PoiView<'a> {
    pub x: &'a [f32],
    pub y: &'a [f32],
    pub value: &'a [f32],
}

impl PoiView<'_> {
    pub fn len(&self) -> usize {
        self.x.len()
    }

    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }
}

/// One rover within the observation radius of one POI at one counted state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Observed {
    pub poi: u32,
    /// Index into the counted states ([`counted_states`]), not the time step.
    pub state: u32,
    pub rover: u32,
    /// `sqrt(dx^2 + dy^2)`, not yet clamped to `d_min`.
    pub distance: f32,
}

/// The states the time aggregation counts, as a range of time steps of a trajectory with
/// `n_states` states (`t = 0..=T`).
pub fn counted_states(params: &RewardParams, n_states: usize) -> std::ops::Range<usize> {
    let last = n_states - 1;
    match params.time_aggregation {
        TimeAggregation::Final => last..last + 1,
        TimeAggregation::Max | TimeAggregation::Sum => (if params.include_initial { 0 } else { 1 })..last + 1,
    }
}

/// The smallest `s` with `sqrt(s) >= radius` (`sqrt` correctly rounded, so monotone): for
/// every `d2`, `d2 < radius_threshold(radius)` exactly when `d2.sqrt() < radius`. Lets SIMD
/// code test the radius on squared distances and take square roots of observers only.
pub fn radius_threshold(radius: f32) -> f32 {
    let mut s = radius * radius;
    while s > 0.0 && s.next_down().sqrt() >= radius {
        s = s.next_down();
    }
    while s.sqrt() < radius {
        s = s.next_up();
    }
    s
}

/// Appends the observations of `traj` to `out`, in the order [`RewardEngine::score_observed`]
/// needs: by POI, then counted state, then rover.
pub fn observe(pois: PoiView<'_>, traj: &Trajectory, params: &RewardParams, out: &mut Vec<Observed>) {
    let states = counted_states(params, traj.n_states);
    for p in 0..pois.len() {
        let (px, py) = (pois.x[p], pois.y[p]);
        for (si, t) in states.clone().enumerate() {
            let (xs, ys) = traj.state(t);
            for j in 0..traj.n_rovers {
                let (dx, dy) = (xs[j] - px, ys[j] - py);
                let distance = (dx * dx + dy * dy).sqrt();
                if distance < params.observation_radius {
                    out.push(Observed { poi: p as u32, state: si as u32, rover: j as u32, distance });
                }
            }
        }
    }
}

/// One (POI, state) pair a rover observes.
#[derive(Clone, Copy, Debug)]
struct Sighting {
    poi: u32,
    state: u32,
    /// The rover's distance, clamped to at least `d_min`.
    distance: f32,
}

/// Reusable state of the fast reward computation. Build once, call [`RewardEngine::score`]
/// per team; steady state allocates nothing.
#[derive(Clone, Debug, Default)]
pub struct RewardEngine {
    requirements: Vec<u32>,
    /// Start of each type's slots within one (POI, state) block.
    slot_start: Vec<usize>,
    /// Within one block, each type's first `req` slots, type by type.
    needed_slots: Vec<u32>,
    slots: usize,
    /// Number of counted states.
    n_states: usize,
    /// Per (POI, state): closest observers of each type, ascending.
    top_distance: Vec<f32>,
    top_rover: Vec<u32>,
    /// Per (POI, state, type): observers within the radius.
    count: Vec<u32>,
    /// Per (POI, state): observation value of the real team.
    base_obs: Vec<f32>,
    /// Per POI: time aggregate of the real team.
    base_poi: Vec<f32>,
    /// Per POI: a counted state where the real team's value is `base_poi` (with `Max`).
    base_best: Vec<u32>,
    /// Per rover: the (POI, state) pairs it observes, ordered by POI, then state.
    sightings: Vec<Vec<Sighting>>,
    scratch_poi: Vec<f32>,
    /// The current rover's runs of sightings, one per POI it observes: where the run starts
    /// and ends in its sightings, and (with `Max`) the POI's maximum over the states it leaves
    /// alone ([`RewardEngine::untouched_max`]), the same for every counterfactual of that
    /// rover.
    runs: Vec<(u32, u32, Option<f32>)>,
    composition: Vec<u32>,
    partners: Vec<u32>,
    full: Vec<u32>,
    cap: Vec<u32>,
    capped: Vec<u32>,
    cache_keys: Vec<u32>,
    cache_values: Vec<f32>,
    /// The current rover's full-team counterfactual (its first D++ one), capped, and its
    /// value at each of the rover's sightings and its maximum over each run (with `Max`):
    /// bounds for the sweep's counterfactuals ([`RECORDED`]).
    full_capped: Vec<u32>,
    full_values: Vec<f32>,
    full_run_max: Vec<f32>,
    observed: Vec<Observed>,
    /// `sum(req)`, the divisor of the mean distance.
    total_required: f32,
    /// The one-type (homogeneous) path.
    one: one_type::OneType,
    /// Never take the one-type path, nor a constant number of types, nor the full team's
    /// specialised observation (`observation_full`), nor D's real values where the rover is
    /// not among the nearest (`observation_without`'s `KEPT`), nor the bounds that pass over
    /// blocks (`counterfactual`'s `BOUND`); tests check that the paths give the same bits.
    general_only: bool,
}

impl RewardEngine {
    pub fn new() -> RewardEngine {
        RewardEngine::default()
    }

    /// An engine that always takes the general path, for any number of types (not the
    /// one-type path, nor the one for a constant number of types, nor the full team's
    /// observation without checks, nor D's shortcut, nor the counterfactuals' bounds): the
    /// same bits, slower.
    /// For tests of the faster paths.
    #[doc(hidden)]
    pub fn general_only() -> RewardEngine {
        RewardEngine { general_only: true, ..RewardEngine::default() }
    }

    /// Scores one recorded team: `out[j]` receives rover `j`'s rewards under `kind` (and the
    /// kinds it includes). `rover_types[j] < params.requirements.len()` is the caller's
    /// contract (checked at input validation).
    pub fn score(
        &mut self,
        pois: PoiView<'_>,
        traj: &Trajectory,
        rover_types: &[u8],
        params: &RewardParams,
        kind: RewardKind,
        out: &mut [AgentOutcome],
    ) -> f32 {
        let mut observed = std::mem::take(&mut self.observed);
        observed.clear();
        observe(pois, traj, params, &mut observed);
        let n_counted = counted_states(params, traj.n_states).len();
        let g = self.score_observed(pois, n_counted, &observed, rover_types, params, kind, out);
        self.observed = observed;
        g
    }

    /// [`RewardEngine::score`] from the observations of a trajectory (as [`observe`] lists
    /// them: by POI, then state, then rover) with `n_counted` counted states. The team is
    /// `rover_types.len()` rovers.
    #[allow(clippy::too_many_arguments)]
    pub fn score_observed(
        &mut self,
        pois: PoiView<'_>,
        n_counted: usize,
        observed: &[Observed],
        rover_types: &[u8],
        params: &RewardParams,
        kind: RewardKind,
        out: &mut [AgentOutcome],
    ) -> f32 {
        let n = rover_types.len();
        debug_assert_eq!(out.len(), n);
        debug_assert!(rover_types.iter().all(|&t| (t as usize) < params.n_types()));
        if !self.general_only && one_type::OneType::handles(params) {
            return self.one.score(pois, n_counted, observed, n, params, kind, out);
        }
        let g = self.build(pois, n_counted, observed, rover_types, params, kind != RewardKind::G);
        // The rewards with the number of types a constant where it is small (the loops over
        // types unrolled, their bounds checks gone); 0 stands for any number.
        match if self.general_only { 0 } else { params.n_types() } {
            2 => self.rewards::<2>(g, pois, rover_types, params, kind, out),
            3 => self.rewards::<3>(g, pois, rover_types, params, kind, out),
            4 => self.rewards::<4>(g, pois, rover_types, params, kind, out),
            _ => self.rewards::<0>(g, pois, rover_types, params, kind, out),
        }
        g
    }

    /// Every rover's D and D++ (as `kind` asks) once the observer lists are built, for `T`
    /// rover types (0: any number).
    fn rewards<const T: usize>(
        &mut self,
        g: f32,
        pois: PoiView<'_>,
        rover_types: &[u8],
        params: &RewardParams,
        kind: RewardKind,
        out: &mut [AgentOutcome],
    ) {
        for (i, agent) in out.iter_mut().enumerate() {
            *agent = AgentOutcome { g, g_calls: kind.logical_g_calls(0), g_computed: 1, ..AgentOutcome::default() };
            if kind == RewardKind::G || self.sightings[i].is_empty() {
                // A rover that never observes a POI changes no counterfactual: D = 0 and
                // every D++^n = 0, so Algorithm 3/4 returns D with c_i = 0.
                continue;
            }
            let ty = rover_types[i] as usize;
            self.runs_of(i, params);
            let without = if self.general_only {
                self.counterfactual::<NO_BOUND>(i, pois, params, &Without::<T, false> { rover: i as u32, ty })
            } else {
                self.counterfactual::<REAL_BOUND>(i, pois, params, &Without::<T, true> { rover: i as u32, ty })
            };
            agent.d = g - without;
            agent.g_computed = 2;
            if kind == RewardKind::Dpp {
                let (dpp, c, computed) = self.dpp::<T>(i, ty, g, agent.d, pois, params);
                agent.dpp = dpp;
                agent.c = c;
                agent.g_calls = kind.logical_g_calls(c);
                agent.g_computed += computed;
            }
        }
    }

    /// Builds the observer lists (and, with `sightings`, every rover's list of what it
    /// observes, which only counterfactuals read) and returns `G(z)`.
    fn build(
        &mut self,
        pois: PoiView<'_>,
        n_states: usize,
        observed: &[Observed],
        rover_types: &[u8],
        params: &RewardParams,
        sightings: bool,
    ) -> f32 {
        let n = rover_types.len();
        let n_types = params.n_types();
        self.requirements.clear();
        self.requirements.extend_from_slice(&params.requirements);
        self.slot_start.clear();
        self.needed_slots.clear();
        let mut slots = 0;
        for &need in &params.requirements {
            self.slot_start.push(slots);
            self.needed_slots.extend(slots as u32..slots as u32 + need);
            slots += need as usize + 1;
        }
        self.slots = slots;
        self.total_required = params.total_required() as f32;
        self.n_states = n_states;
        let blocks = pois.len() * n_states;
        // Slots past a type's observers read as infinitely far (`observation_full` takes the
        // rover's distance for them without a count): one fill per team.
        self.top_distance.clear();
        self.top_distance.resize(blocks * slots, f32::INFINITY);
        self.top_rover.resize(blocks * slots, 0);
        self.count.clear();
        self.count.resize(blocks * n_types, 0);
        // A block nobody observes scores 0: some type needs an observer (validation) and has
        // none.
        self.base_obs.clear();
        self.base_obs.resize(blocks, 0.0);
        self.base_poi.resize(pois.len(), 0.0);
        self.sightings.resize_with(n, Vec::new);
        for list in &mut self.sightings {
            list.clear();
        }
        self.composition.clear();
        self.composition.resize(n_types, 0);
        for &ty in rover_types {
            self.composition[ty as usize] += 1;
        }
        let d_min = params.min_distance;
        let mut k = 0;
        while k < observed.len() {
            let (p, si) = (observed[k].poi as usize, observed[k].state as usize);
            let block = p * n_states + si;
            let counts = &mut self.count[block * n_types..(block + 1) * n_types];
            let top_distance = &mut self.top_distance[block * slots..(block + 1) * slots];
            let top_rover = &mut self.top_rover[block * slots..(block + 1) * slots];
            while k < observed.len() && observed[k].poi as usize == p && observed[k].state as usize == si {
                let Observed { rover: j, distance, .. } = observed[k];
                // A comparison, not `f32::max` (see `max_outside`): distances are never NaN.
                let distance = if distance > d_min { distance } else { d_min };
                let ty = rover_types[j as usize] as usize;
                let (start, room) = (self.slot_start[ty], self.requirements[ty] as usize + 1);
                let len = (counts[ty] as usize).min(room);
                counts[ty] += 1;
                insert_sorted(
                    &mut top_distance[start..start + room],
                    &mut top_rover[start..start + room],
                    len,
                    distance,
                    j,
                );
                if sightings {
                    self.sightings[j as usize].push(Sighting { poi: p as u32, state: si as u32, distance });
                }
                k += 1;
            }
            self.base_obs[block] = self.observation(block, pois.value[p], params);
        }
        self.base_best.resize(pois.len(), 0);
        for p in 0..pois.len() {
            let values = &self.base_obs[p * n_states..(p + 1) * n_states];
            self.base_poi[p] = aggregate_time(params.time_aggregation, values.iter().copied());
            // The first state attaining the maximum (used with `Max` only).
            self.base_best[p] = values.iter().position(|&v| v == self.base_poi[p]).unwrap_or(0) as u32;
        }
        self.base_poi.iter().sum()
    }

    /// The observation value of one (POI, state) block for the real team.
    #[inline]
    fn observation(&self, block: usize, value: f32, params: &RewardParams) -> f32 {
        let n_types = self.requirements.len();
        let needs = &self.requirements[..n_types];
        let counts = &self.count[block * n_types..(block + 1) * n_types];
        if counts.iter().zip(needs).any(|(count, need)| count < need) {
            return 0.0;
        }
        let slots = &self.top_distance[block * self.slots..(block + 1) * self.slots];
        let mut sum = 0.0f32;
        for (&need, &start) in needs.iter().zip(&self.slot_start) {
            sum = add_nearest(sum, &slots[start..start + need as usize], need as usize);
        }
        block_value(params, self.total_required, value, sum)
    }

    /// `G(z')` for the team changed by `change` wherever rover `i` observes (`runs` filled
    /// for it). With `Max`, `BOUND` says which blocks it need not compute: one whose changed
    /// value cannot exceed the maximum found so far for its POI changes nothing ([`REAL_BOUND`],
    /// [`RECORDED`]); with [`RECORD`] it keeps every value for later calls' bounds.
    fn counterfactual<const BOUND: u8>(
        &mut self,
        i: usize,
        pois: PoiView<'_>,
        params: &RewardParams,
        change: &impl Changed,
    ) -> f32 {
        let n_states = self.n_states;
        let mut scratch = std::mem::take(&mut self.scratch_poi);
        scratch.clear();
        scratch.extend_from_slice(&self.base_poi);
        let mut recorded = std::mem::take(&mut self.full_values);
        let mut run_max = std::mem::take(&mut self.full_run_max);
        if BOUND == RECORD {
            recorded.clear();
            recorded.resize(self.sightings[i].len(), f32::INFINITY);
            run_max.clear();
        }
        let sightings = &self.sightings[i];
        for (r, &(start, end, untouched)) in self.runs.iter().enumerate() {
            let (start, end) = (start as usize, end as usize);
            let run = &sightings[start..end];
            let p = run[0].poi as usize;
            let (first, value) = (p * n_states, pois.value[p]);
            scratch[p] = match untouched {
                // With `Max`: the replaced values folded onto the others' maximum (`max` is
                // exact, so the order changes no bit), by comparisons (see `max_outside`).
                Some(mut m) => {
                    // A whole run passed over: no changed value of it can exceed `m`.
                    let skip = match BOUND {
                        REAL_BOUND => m >= self.base_poi[p],
                        RECORDED => m >= run_max[r],
                        _ => false,
                    };
                    if !skip {
                        let mut top = 0.0f32;
                        for (k, seen) in run.iter().enumerate() {
                            let block = first + seen.state as usize;
                            if (BOUND == REAL_BOUND && self.base_obs[block] <= m)
                                || (BOUND == RECORDED && recorded[start + k] <= m)
                            {
                                continue;
                            }
                            let v = change.value(self, block, value, seen.distance, params);
                            if BOUND == RECORD {
                                recorded[start + k] = v;
                                if v > top {
                                    top = v;
                                }
                            }
                            if v > m {
                                m = v;
                            }
                        }
                        if BOUND == RECORD {
                            run_max.push(top);
                        }
                    }
                    m
                }
                // No bounds: every value counts (and `run_max`, read with `Max` only, stays
                // empty).
                None => aggregate_replaced(
                    params.time_aggregation,
                    &self.base_obs[first..first + n_states],
                    run.len(),
                    |r| run[r].state as usize,
                    |r| change.value(self, first + run[r].state as usize, value, run[r].distance, params),
                ),
            };
        }
        let total = scratch.iter().sum();
        self.scratch_poi = scratch;
        self.full_values = recorded;
        self.full_run_max = run_max;
        total
    }

    /// [`RewardEngine::observation`] with rover `rover`, of type `removed`, taken out (it
    /// observes `block`): the same sums, specialised. With `KEPT`, a block that keeps its
    /// requirements (so the rover's type has at least `req + 1` stored) and where the rover
    /// is not among its type's `req` nearest keeps its real value: every type keeps its
    /// nearest, so the sums would be [`RewardEngine::observation`]'s.
    #[inline(always)]
    fn observation_without<const T: usize, const KEPT: bool>(
        &self,
        block: usize,
        value: f32,
        params: &RewardParams,
        rover: u32,
        removed: usize,
    ) -> f32 {
        let n_types = if T == 0 { self.requirements.len() } else { T };
        let slot_start = &self.slot_start[..n_types];
        let needs = &self.requirements[..n_types];
        let counts = &self.count[block * n_types..(block + 1) * n_types];
        for ty in 0..n_types {
            let available = if ty == removed { counts[ty].saturating_sub(1) } else { counts[ty] };
            if available < needs[ty] {
                return 0.0;
            }
        }
        let rover_slots = &self.top_rover[block * self.slots..(block + 1) * self.slots];
        if KEPT {
            let start = slot_start[removed];
            if !rover_slots[start..start + needs[removed] as usize].contains(&rover) {
                return self.base_obs[block];
            }
        }
        let slots = &self.top_distance[block * self.slots..(block + 1) * self.slots];
        let mut sum = 0.0f32;
        for ty in 0..n_types {
            let (need, start) = (needs[ty] as usize, slot_start[ty]);
            // Kept, unlike in `observation_with`: without it D took more instructions
            // (callgrind, fig5.9 setting: 562.7M -> 570.2M).
            if need == 0 {
                continue;
            }
            let stored = (counts[ty] as usize).min(need + 1);
            let distances = &slots[start..start + stored];
            sum = if ty == removed {
                add_nearest_without(sum, distances, &rover_slots[start..start + stored], rover, need)
            } else {
                add_nearest(sum, distances, need)
            };
        }
        block_value(params, self.total_required, value, sum)
    }

    /// [`RewardEngine::observation`] with `copies[tau]` extra rovers of each type `tau` at
    /// clamped distance `distance`: the same sums, specialised.
    #[inline(always)]
    fn observation_with<const T: usize>(
        &self,
        block: usize,
        value: f32,
        params: &RewardParams,
        copies: &[u32],
        distance: f32,
    ) -> f32 {
        let n_types = if T == 0 { self.requirements.len() } else { T };
        let slot_start = &self.slot_start[..n_types];
        let needs = &self.requirements[..n_types];
        let copies = &copies[..n_types];
        let counts = &self.count[block * n_types..(block + 1) * n_types];
        // Every type's requirement first: most changed blocks miss one (a type with too few
        // observers), and then no distance sum is needed.
        for ty in 0..n_types {
            if counts[ty] + copies[ty] < needs[ty] {
                return 0.0;
            }
        }
        let slots = &self.top_distance[block * self.slots..(block + 1) * self.slots];
        let mut sum = 0.0f32;
        for ty in 0..n_types {
            // A type that needs none adds nothing (`need` = 0 distances merged): no branch for
            // it here, which cost more than it saved (callgrind, fig5.9 setting, D++: 5.6% of
            // the instructions; `observation_without` keeps its branch, which pays there).
            let (need, start) = (needs[ty] as usize, slot_start[ty]);
            let stored = (counts[ty] as usize).min(need + 1);
            sum = add_nearest_with_copies(sum, &slots[start..start + stored], need, copies[ty] as usize, distance);
        }
        block_value(params, self.total_required, value, sum)
    }

    /// [`RewardEngine::observation_with`] with the copies at their caps (`RewardEngine::cap`:
    /// each type's requirement, one fewer of the rover's own type), as the full team's
    /// counterfactual has them: every requirement is met (the rover itself observes `block`),
    /// and each type's merge takes its stored distances up to the rover's, then copies, which
    /// never run out. The same sums in the same order, without the checks.
    #[inline(always)]
    fn observation_full(&self, block: usize, value: f32, params: &RewardParams, distance: f32) -> f32 {
        let slots = &self.top_distance[block * self.slots..(block + 1) * self.slots];
        let mut sum = 0.0f32;
        // Each type's slots ascending, infinite past the stored ones (`build`): once a slot is
        // past the rover's distance, the rest of its type's are copies.
        for &at in &self.needed_slots {
            let stored = slots[at as usize];
            sum += if stored <= distance { stored } else { distance };
        }
        block_value(params, self.total_required, value, sum)
    }

    /// Fills `runs` for rover `i`, before its counterfactuals.
    fn runs_of(&mut self, i: usize, params: &RewardParams) {
        let mut runs = std::mem::take(&mut self.runs);
        runs.clear();
        let mut start = 0;
        for run in self.sightings[i].chunk_by(|a, b| a.poi == b.poi) {
            let p = run[0].poi as usize;
            let base = &self.base_obs[p * self.n_states..(p + 1) * self.n_states];
            let end = start + run.len() as u32;
            runs.push((start, end, self.untouched_max(p, base, run, params)));
            start = end;
        }
        self.runs = runs;
    }

    /// With `Max`, the maximum of POI `p`'s real values (`base`, per counted state) over the
    /// states `run` (sightings of `p`, by state) leaves alone; `None` for other aggregations.
    /// When the real team's best state is untouched, that is the real maximum.
    fn untouched_max(&self, p: usize, base: &[f32], run: &[Sighting], params: &RewardParams) -> Option<f32> {
        (params.time_aggregation == TimeAggregation::Max).then(|| {
            let best = self.base_best[p] as usize;
            if run.iter().all(|seen| seen.state as usize != best) {
                return self.base_poi[p];
            }
            max_outside(base, run.iter().map(|seen| seen.state as usize))
        })
    }

    /// Algorithm 3 (one type) or 4 (several) for rover `i`: `(reward, c_i, G computed)`.
    fn dpp<const T: usize>(
        &mut self,
        i: usize,
        ty: usize,
        g: f32,
        d: f32,
        pois: PoiView<'_>,
        params: &RewardParams,
    ) -> (f32, u32, u32) {
        let n_rovers: u32 = self.composition.iter().sum();
        if n_rovers == 1 {
            return (d, 0, 0);
        }
        let n_types = self.requirements.len();
        self.cap.clear();
        self.cap.extend(self.requirements.iter().enumerate().map(|(tau, &need)| {
            // Rover i stands with its own-type copies, so one fewer of them can matter.
            if tau == ty { need.saturating_sub(1) } else { need }
        }));
        self.cache_keys.clear();
        self.cache_values.clear();
        let mut full = std::mem::take(&mut self.full);
        full.clear();
        full.extend(self.composition.iter().enumerate().map(|(tau, &have)| have - (tau == ty) as u32));
        let full_value = (self.with_partners::<T, true>(i, &full, pois, params) - g) / (n_rovers - 1) as f32;
        self.full = full;
        if full_value <= d {
            return (d, 0, self.cache_values.len() as u32);
        }
        let mut partners = std::mem::take(&mut self.partners);
        partners.clear();
        partners.resize(n_types, 0);
        let mut c = 0u32;
        let result = 'sweep: loop {
            for tau in 0..n_types {
                partners[tau] += 1;
                c += 1;
                let value = (self.with_partners::<T, false>(i, &partners, pois, params) - g) / c as f32;
                if value > d {
                    break 'sweep value;
                }
                if c == n_rovers - 1 {
                    break 'sweep d;
                }
            }
        };
        self.partners = partners;
        (result, c, self.cache_values.len() as u32)
    }

    /// `G(z_+partners,i)`, computed once per distinct saturated partner vector. `FULL`: the
    /// rover's first, the full team's (Algorithm 4's first counterfactual), whose values are
    /// kept as bounds for the sweep's: copies only add observers, so fewer copies of every type
    /// give each block at most the value of more (each type's nearest distances, in order,
    /// only grow, and rounded sums and the division are monotone).
    fn with_partners<const T: usize, const FULL: bool>(
        &mut self,
        i: usize,
        partners: &[u32],
        pois: PoiView<'_>,
        params: &RewardParams,
    ) -> f32 {
        let n_types = partners.len();
        let mut capped = std::mem::take(&mut self.capped);
        capped.clear();
        capped.extend(partners.iter().zip(&self.cap).map(|(&n, &cap)| n.min(cap)));
        let hit = self.cache_keys.chunks_exact(n_types).position(|key| key == capped.as_slice());
        let value = match hit {
            Some(k) => self.cache_values[k],
            None => {
                let value = if self.general_only {
                    self.counterfactual::<NO_BOUND>(i, pois, params, &With::<T> { copies: &capped })
                } else if FULL {
                    self.full_capped.clone_from(&capped);
                    if capped == self.cap {
                        self.counterfactual::<RECORD>(i, pois, params, &Full)
                    } else {
                        self.counterfactual::<RECORD>(i, pois, params, &With::<T> { copies: &capped })
                    }
                } else if capped.iter().zip(&self.full_capped).all(|(n, full)| n <= full) {
                    // The sweep may add more of a type than the team has (Algorithm 4 adds one
                    // of every type in turn): then the full team's values bound nothing.
                    self.counterfactual::<RECORDED>(i, pois, params, &With::<T> { copies: &capped })
                } else {
                    self.counterfactual::<NO_BOUND>(i, pois, params, &With::<T> { copies: &capped })
                };
                self.cache_keys.extend_from_slice(&capped);
                self.cache_values.push(value);
                value
            }
        };
        self.capped = capped;
        value
    }
}

/// How [`RewardEngine::counterfactual`] may pass over blocks (with `Max`): every block
/// computed.
const NO_BOUND: u8 = 0;
/// A block's real value bounds its changed one: removing a rover (D) lowers no value.
const REAL_BOUND: u8 = 1;
/// Every block computed, and its value kept ([`RewardEngine::with_partners`]'s full team).
const RECORD: u8 = 2;
/// The values [`RECORD`] kept bound the changed ones (a D++ sweep vector of at most the full
/// team's copies of every type).
const RECORDED: u8 = 3;

/// A change to the team at the (POI, state) blocks one rover observes, for
/// [`RewardEngine::counterfactual`]: a type per change, so that each is compiled into its
/// loop (a closure was not inlined).
trait Changed {
    /// The changed observation value of `block`, of POI value `value`, where the rover
    /// stands at clamped distance `distance`.
    fn value(&self, engine: &RewardEngine, block: usize, value: f32, distance: f32, params: &RewardParams) -> f32;
}

/// Rover `rover`, of type `ty`, removed (D), among `T` types (0: any number); with `KEPT`,
/// a block where the rover is not one of its type's `req` nearest keeps its real value (see
/// [`RewardEngine::observation_without`]).
struct Without<const T: usize, const KEPT: bool> {
    rover: u32,
    ty: usize,
}

impl<const T: usize, const KEPT: bool> Changed for Without<T, KEPT> {
    #[inline(always)]
    fn value(&self, engine: &RewardEngine, block: usize, value: f32, _: f32, params: &RewardParams) -> f32 {
        engine.observation_without::<T, KEPT>(block, value, params, self.rover, self.ty)
    }
}

/// `copies[tau]` copies of each type `tau` added at the rover's position (D++), among `T`
/// types (0: any number).
struct With<'a, const T: usize> {
    copies: &'a [u32],
}

impl<const T: usize> Changed for With<'_, T> {
    #[inline(always)]
    fn value(&self, engine: &RewardEngine, block: usize, value: f32, distance: f32, params: &RewardParams) -> f32 {
        engine.observation_with::<T>(block, value, params, self.copies, distance)
    }
}

/// Every type's copies at their caps (D++ with the full team, or a sweep that reached it).
struct Full;

impl Changed for Full {
    #[inline(always)]
    fn value(&self, engine: &RewardEngine, block: usize, value: f32, distance: f32, params: &RewardParams) -> f32 {
        engine.observation_full(block, value, params, distance)
    }
}

/// `sum` plus the first `need` of the ascending `distances`, in order.
#[inline]
fn add_nearest(mut sum: f32, distances: &[f32], need: usize) -> f32 {
    for &d in &distances[..need] {
        sum += d;
    }
    sum
}

/// `sum` plus the first `need` of the ascending `distances` whose rover is not `rover`, in
/// order (the caller checked that `need` others are stored).
#[inline]
fn add_nearest_without(mut sum: f32, distances: &[f32], rovers: &[u32], rover: u32, need: usize) -> f32 {
    let mut taken = 0;
    for (&d, &r) in distances.iter().zip(rovers) {
        if taken == need {
            break;
        }
        if r != rover {
            sum += d;
            taken += 1;
        }
    }
    sum
}

/// `sum` plus the `need` smallest of the stored ascending `distances` merged with `extra`
/// copies at `distance`, in order; originals first among equals, as a stable sort would.
#[inline]
fn add_nearest_with_copies(mut sum: f32, distances: &[f32], need: usize, extra: usize, distance: f32) -> f32 {
    let (mut a, mut left) = (0, extra);
    for _ in 0..need {
        if a < distances.len() && (left == 0 || distances[a] <= distance) {
            sum += distances[a];
            a += 1;
        } else {
            sum += distance;
            left -= 1;
        }
    }
    sum
}

/// A block's observation value from its distance term: `V / mean` or `V / sum`.
#[inline]
fn block_value(params: &RewardParams, total_required: f32, value: f32, sum: f32) -> f32 {
    match params.distance_aggregation {
        DistanceAggregation::Mean => value / (sum / total_required),
        DistanceAggregation::Sum => value / sum,
    }
}

/// Inserts `(distance, rover)` into the ascending prefix `distances[..len]`, keeping at most
/// `distances.len()` entries; equal distances keep their arrival order.
#[inline]
fn insert_sorted(distances: &mut [f32], rovers: &mut [u32], len: usize, distance: f32, rover: u32) {
    let capacity = distances.len();
    // One pass from the end: shift the farther ones up (the last drops off when full), then
    // place the new one.
    let mut pos = len.min(capacity);
    while pos > 0 && distances[pos - 1] > distance {
        if pos < capacity {
            distances[pos] = distances[pos - 1];
            rovers[pos] = rovers[pos - 1];
        }
        pos -= 1;
    }
    if pos < capacity {
        distances[pos] = distance;
        rovers[pos] = rover;
    }
}

/// The maximum (at least 0) of the values `base` (per counted state) at the states not in
/// `states` (ascending): the gaps between them, each a plain fold the compiler vectorises.
/// Comparisons, not `f32::max`: values are never NaN, and its NaN handling cost 14
/// instructions a value.
#[inline]
fn max_outside(base: &[f32], states: impl Iterator<Item = usize>) -> f32 {
    let gap = |m: f32, values: &[f32]| values.iter().fold(m, |m, &b| if b > m { b } else { m });
    let (mut m, mut from) = (0.0f32, 0);
    for state in states {
        m = gap(m, &base[from..state]);
        from = state + 1;
    }
    gap(m, &base[from..])
}

/// One POI's time aggregate with `len` of its states, `state_at(r)` ascending for
/// `r = 0..len`, taking `value_at(r)` and the others their real values `base`; each
/// `value_at(r)` is asked once. (With `Max` both reward paths fold the replaced values onto
/// the maximum over the other states instead: `max` is exact, so the order changes no bit.)
#[inline]
fn aggregate_replaced(
    aggregation: TimeAggregation,
    base: &[f32],
    len: usize,
    state_at: impl Fn(usize) -> usize,
    mut value_at: impl FnMut(usize) -> f32,
) -> f32 {
    let mut next = 0;
    let values = base.iter().enumerate().map(|(si, &b)| {
        if next < len && state_at(next) == si {
            next += 1;
            value_at(next - 1)
        } else {
            b
        }
    });
    aggregate_time(aggregation, values)
}

/// Aggregates one POI's per-state values over time.
#[inline]
fn aggregate_time(aggregation: TimeAggregation, values: impl Iterator<Item = f32>) -> f32 {
    match aggregation {
        // A comparison, not `f32::max` (whose NaN handling costs): values are never NaN.
        TimeAggregation::Max => values.fold(0.0f32, |m, v| if v > m { v } else { m }),
        TimeAggregation::Final | TimeAggregation::Sum => values.sum(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn radius_threshold_is_the_square_root_test() {
        for radius in [4.0f32, 1.0, 0.3, 3.7, 1e-3, 17.25, 2.5e9, 1e-19] {
            let threshold = radius_threshold(radius);
            assert!(threshold.sqrt() >= radius && threshold.next_down().sqrt() < radius, "radius {radius}");
            let mut d2 = radius * radius;
            for _ in 0..300 {
                d2 = d2.next_down();
            }
            for _ in 0..600 {
                assert_eq!(d2 < threshold, d2.sqrt() < radius, "radius {radius}, d2 {d2}");
                d2 = d2.next_up();
            }
        }
    }

    #[test]
    fn insert_sorted_keeps_the_smallest_in_order() {
        let mut d = [0.0f32; 3];
        let mut r = [0u32; 3];
        let mut len = 0;
        for (k, x) in [5.0, 1.0, 3.0, 1.0, 0.5, 9.0].into_iter().enumerate() {
            insert_sorted(&mut d, &mut r, len, x, k as u32);
            len = (len + 1).min(3);
        }
        assert_eq!(d, [0.5, 1.0, 1.0]);
        assert_eq!(r, [4, 1, 3]);
    }
}
