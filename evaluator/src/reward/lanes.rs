//! The lane path of the reward engine: G, D and D++ of up to [`LANES`] teams at once, one team
//! per SIMD lane, straight from the lane kernel's trajectories (no observation lists).
//!
//! It computes what the one-type path ([`super::one_type`]) computes, with the same correctly
//! rounded operations on the same numbers in the same order, so the same bits (the property
//! tests compare the two): per (POI, state), each lane's `req + 1` closest observers (`req`
//! for G) by an insertion network of compares and selects (stable: equal distances keep the rovers'
//! order, as [`super::insert_sorted`] does); the block's value and, per rank below `req`, the
//! value with that rover removed and with `n` copies of it added (they depend on the rank
//! alone); then, per rover, the maximum over the states of the value its change gives
//! (`max` is exact, so its order does not matter). A (POI, state) where no lane has an
//! observer changes nothing and is skipped after the distance test.
//!
//! It handles one type, a requirement up to [`MAX_REQUIREMENT`] and time aggregation `Max`
//! (the thesis's); [`LaneScorer::handles`] says when, and other settings take the list path.

// Index loops over `0..LANES` are the shape the vectoriser turns into SIMD.
#![allow(clippy::needless_range_loop)]

use stepstone_shared::{AgentOutcome, DistanceAggregation, RewardKind, RewardParams, TimeAggregation};

use super::one_type::{COPY_ORDER, MAX_REQUIREMENT, outcome};
use super::{PoiView, counted_states, radius_threshold};
use crate::lanemath::{Exact, LANES, LaneBuf, LaneIds, LaneMath, Lanes, lane_mask, pick_bits};
#[cfg(target_arch = "x86_64")]
use crate::lanemath::{ExactAvx2, ExactAvx512};

const ZERO: Lanes = [0.0; LANES];
const FAR: Lanes = [f32::INFINITY; LANES];
/// The rover index of an empty slot: no rover has it.
const NOBODY: LaneIds = [u32::MAX; LANES];

/// Reusable state of the lane path; steady state allocates nothing.
#[derive(Clone, Debug, Default)]
pub struct LaneScorer {
    /// `(radius, radius_threshold(radius))` of the last call.
    threshold: (f32, f32),
    /// Per state: the box around every rover in every lane, `[min x, max x, min y, max y]`
    /// (see [`far_from_all`]).
    boxes: Vec<[f32; 4]>,
    /// Per rover, of the POI at hand: the maximum real value over the states where the rover
    /// is not one of the `req` closest (the states its change leaves alone).
    untouched: LaneBuf,
    /// Per rover and variant, of the POI at hand: the maximum changed value over the states
    /// where it is one of the `req` closest.
    touched: LaneBuf,
    /// Per rover and variant: the changed team's `G`, summed POI by POI.
    totals: LaneBuf,
    /// Per rover: the lanes where it observes some POI at some counted state.
    observes: Vec<u32>,
    /// Of the (POI, state) at hand: each rover's squared distances and radius mask (the lanes
    /// where it is within the radius; 0 for a rover no lane has there).
    d2: LaneBuf,
    masks: Vec<u32>,
    /// Of the (POI, state) at hand: the rovers some lane has in the radius, then (from the
    /// end) the others.
    split: Vec<u32>,
}

impl LaneScorer {
    pub fn new() -> LaneScorer {
        LaneScorer::default()
    }

    /// Whether this path scores `params`: one type, a requirement in `1..=MAX_REQUIREMENT`,
    /// time aggregation `Max`.
    pub fn handles(params: &RewardParams) -> bool {
        params.requirements.len() == 1
            && (1..=MAX_REQUIREMENT as u32).contains(&params.requirements[0])
            && params.time_aggregation == TimeAggregation::Max
    }

    /// Scores the first `teams` lanes of the trajectories `xs`, `ys` (`(T + 1) x n_rovers`
    /// lane rows, as the lane kernel records them) into `out` (`teams x n_rovers`), as
    /// [`super::RewardEngine::score`] scores each team's trajectory, bit for bit. `wide`
    /// lets it use the widest vectors this CPU has (the same bits either way).
    #[allow(clippy::too_many_arguments)]
    pub fn score(
        &mut self,
        wide: bool,
        pois: PoiView<'_>,
        xs: &[Lanes],
        ys: &[Lanes],
        n_rovers: usize,
        params: &RewardParams,
        kind: RewardKind,
        teams: usize,
        out: &mut [AgentOutcome],
    ) {
        assert!(Self::handles(params), "LaneScorer::score: a setting the lane path does not handle");
        assert!(teams <= LANES && out.len() == teams * n_rovers && xs.len() == ys.len());
        assert!(n_rovers > 0 && !xs.is_empty() && xs.len().is_multiple_of(n_rovers), "whole states of the team");
        if self.threshold.0 != params.observation_radius || self.threshold == (0.0, 0.0) {
            self.threshold = (params.observation_radius, radius_threshold(params.observation_radius));
        }
        let group = Group { pois, xs, ys, n: n_rovers, params, kind, teams };
        #[cfg(target_arch = "x86_64")]
        if wide && crate::kernel::has_avx512() {
            // SAFETY: the CPU has AVX-512F/VL/DQ and AVX2 (checked just above).
            return unsafe { score_avx512(self, group, out) };
        } else if wide && std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { score_avx2(self, group, out) };
        }
        let _ = wide;
        score_by_need::<Exact>(self, group, out)
    }
}

/// What [`LaneScorer::score`] was asked to score, checked: handed down to the body as one.
#[derive(Clone, Copy)]
struct Group<'a> {
    pois: PoiView<'a>,
    xs: &'a [Lanes],
    ys: &'a [Lanes],
    n: usize,
    params: &'a RewardParams,
    kind: RewardKind,
    teams: usize,
}

/// Entry points: the generic body compiled with each feature set.
macro_rules! entry {
    ($name:ident, $math:ty, $features:literal) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        unsafe fn $name(s: &mut LaneScorer, group: Group<'_>, out: &mut [AgentOutcome]) {
            score_by_need::<$math>(s, group, out)
        }
    };
}

entry!(score_avx512, ExactAvx512, "avx512f,avx512vl,avx512dq,avx2");
entry!(score_avx2, ExactAvx2, "avx2");

/// One copy of the body per requirement and reward kind: the loops over the closest observers
/// and the variants then have constant trip counts (unrolled into lane code), and G keeps only
/// the `req` closest.
#[inline(always)]
fn score_by_need<M: LaneMath>(s: &mut LaneScorer, group: Group<'_>, out: &mut [AgentOutcome]) {
    macro_rules! by_need {
        ($(($need:literal, $slots:literal)),*) => {
            match (group.params.requirements[0], group.kind) {
                $(
                    ($need, RewardKind::G) => score_lanes::<M, $need, $need, 1>(s, group, out),
                    ($need, RewardKind::D) => score_lanes::<M, $need, $slots, 1>(s, group, out),
                    ($need, RewardKind::Dpp) => score_lanes::<M, $need, $slots, $need>(s, group, out),
                )*
                _ => unreachable!("LaneScorer::handles checked the requirement"),
            }
        };
    }
    const _: () = assert!(MAX_REQUIREMENT == 9);
    by_need!((1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (6, 7), (7, 8), (8, 9), (9, 10))
}

// Lane masks are `0` or all ones and select with `&` and `|` ([`pick_bits`]): the vectoriser
// kept them in vector registers (`bool` lanes it did not).

/// Inserts rover `j` at distances `d` into each lane's ascending `top` (and its rovers `who`):
/// slot `k` takes the one below it where `d` is closer than that one, `d` where `d` is closer
/// than slot `k` alone, and stays otherwise; strictly closer, so an equal distance stays
/// behind the earlier rovers (arrival order, as [`super::insert_sorted`]). Each slot's new
/// value from the old ones, from the top down: no value carried from slot to slot. (The
/// carried form, a swap down the slots, was vectorised wrongly by rustc 1.95 / LLVM 22 at
/// `opt-level = 2` for AVX2: the carried rover was lost.)
#[inline(always)]
fn insert<M: LaneMath, const S: usize>(top: &mut [Lanes; S], who: &mut [LaneIds; S], d: &Lanes, j: u32) {
    // The compares through `M`: as a lane loop, this loop was vectorised across the slots,
    // with a gather and a scatter per lane.
    let mut closer: [LaneIds; S] = [[0; LANES]; S];
    for (closer, slot) in closer.iter_mut().zip(top.iter()) {
        *closer = M::less(d, slot);
    }
    for k in (0..S).rev() {
        let (mut slot, mut slot_id) = (top[k], who[k]);
        for l in 0..LANES {
            let here = closer[k][l];
            slot[l] = pick_bits(here, d[l], slot[l]);
            slot_id[l] = (j & here) | (slot_id[l] & !here);
            if k > 0 {
                // Closer than the one below too: that one moves up.
                let shift = closer[k - 1][l];
                slot[l] = pick_bits(shift, top[k - 1][l], slot[l]);
                slot_id[l] = (who[k - 1][l] & shift) | (slot_id[l] & !shift);
            }
        }
        (top[k], who[k]) = (slot, slot_id);
    }
}

/// Every rover's squared distance to `(px, py)` into `d2` (`dx^2 + dy^2`, the scalar
/// observation pass's operations) and the lanes (of `valid`) where it is within the radius
/// (`d2 < threshold`, see [`radius_threshold`]) into `masks`; returns the union of the masks.
/// Also the lane kernel's observation pass. (Into a local first: written straight into `d2`,
/// or through `norm2`, the lane loop stayed scalar for some instantiations.)
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn distances<M: LaneMath>(
    xs: &[Lanes],
    ys: &[Lanes],
    px: f32,
    py: f32,
    threshold: f32,
    valid: u32,
    d2: &mut [Lanes],
    masks: &mut [u32],
) -> u32 {
    let mut any = 0u32;
    for (((x, y), d2), mask) in xs.iter().zip(ys).zip(d2.iter_mut()).zip(masks.iter_mut()) {
        let mut v = ZERO;
        for l in 0..LANES {
            let (dx, dy) = (x[l] - px, y[l] - py);
            v[l] = dx * dx + dy * dy;
        }
        *d2 = v;
        *mask = M::below(v, threshold) & valid;
        any |= *mask;
    }
    any
}

/// The box `[min x, max x, min y, max y]` around the rows `xs`, `ys`, all lanes.
#[inline(always)]
fn bounding_box(xs: &[Lanes], ys: &[Lanes]) -> [f32; 4] {
    let (mut lo_x, mut hi_x, mut lo_y, mut hi_y) = (FAR, [f32::NEG_INFINITY; LANES], FAR, [f32::NEG_INFINITY; LANES]);
    for (x, y) in xs.iter().zip(ys) {
        for l in 0..LANES {
            lo_x[l] = lo_x[l].min(x[l]);
            hi_x[l] = hi_x[l].max(x[l]);
            lo_y[l] = lo_y[l].min(y[l]);
            hi_y[l] = hi_y[l].max(y[l]);
        }
    }
    let fold = |v: Lanes, f: fn(f32, f32) -> f32| v.into_iter().reduce(f).unwrap_or(0.0);
    [fold(lo_x, f32::min), fold(hi_x, f32::max), fold(lo_y, f32::min), fold(hi_y, f32::max)]
}

/// Whether no point of `b` (see [`bounding_box`]) is within the radius of `(px, py)`, by
/// [`distances`]' test: its nearest point's `dx^2 + dy^2` is not below `threshold`. Exact,
/// not an estimate: for a rover inside the box `|x - px| >= |nearest x - px|`, correct rounding
/// keeps that order through the difference, the squares and the sum, so the rover's own
/// squared distance is not below the box's either.
#[inline(always)]
fn far_from_all(b: &[f32; 4], px: f32, py: f32, threshold: f32) -> bool {
    // `max` then `min`, not `clamp`: no panic on a box that is not one.
    let (dx, dy) = (px.max(b[0]).min(b[1]) - px, py.max(b[2]).min(b[3]) - py);
    // (A NaN, which finite positions never give, would not skip.)
    dx * dx + dy * dy >= threshold
}

/// `sum += row`, lane by lane.
#[inline(always)]
fn add_row(sum: &mut Lanes, row: &Lanes) {
    let mut v = *sum;
    for l in 0..LANES {
        v[l] += row[l];
    }
    *sum = v;
}

/// A block's value from its distance sum, `V / (sum / scale)`, in the lanes with at least
/// `enough` observers; 0 elsewhere.
#[inline(always)]
fn block_values(value: f32, scale: f32, sum: &Lanes, count: &[u32; LANES], enough: u32) -> Lanes {
    let mut out = ZERO;
    for l in 0..LANES {
        let v = value / (sum[l] / scale);
        out[l] = if count[l] >= enough { v } else { 0.0 };
    }
    out
}

/// The body: `NEED` observers needed, `S` slots per lane (`NEED` for G; `NEED + 1` for D and
/// D++, whose removed values need the next closest), `V` variants per rover (1: removed, for
/// D; `NEED`: removed and `1..NEED` copies, for D++).
#[inline(always)]
fn score_lanes<M: LaneMath, const NEED: usize, const S: usize, const V: usize>(
    s: &mut LaneScorer,
    group: Group<'_>,
    out: &mut [AgentOutcome],
) {
    let Group { pois, xs, ys, n, params, kind, teams } = group;
    const { assert!((S == NEED + 1 || S == NEED) && (V == 1 || V == NEED)) };
    debug_assert!(kind == RewardKind::G || S == NEED + 1);
    let states = counted_states(params, xs.len() / n);
    let threshold = s.threshold.1;
    let d_min = params.min_distance;
    // `V / mean = V / (sum / total)`; `V / sum` as `V / (sum / 1)`, the same bits.
    let scale = match params.distance_aggregation {
        DistanceAggregation::Mean => params.total_required() as f32,
        DistanceAggregation::Sum => 1.0,
    };
    let counterfactuals = kind != RewardKind::G;
    let valid = if teams == LANES { u32::MAX } else { (1u32 << teams) - 1 };
    let used: LaneIds = std::array::from_fn(|l| lane_mask(l < teams));
    let LaneScorer { boxes, untouched, touched, totals, observes, d2, masks, split, .. } = s;
    split.resize(n, 0);
    boxes.clear();
    boxes.extend(states.clone().map(|t| bounding_box(&xs[t * n..(t + 1) * n], &ys[t * n..(t + 1) * n])));
    d2.resize(n, ZERO);
    masks.resize(n, 0);
    let (d2, masks) = (&mut d2[..n], &mut masks[..n]);
    totals.clear();
    totals.resize(n * V, ZERO);
    observes.clear();
    observes.resize(n, 0);
    // Each POI's maxima start at zero: zeroed here once, then by the fold that reads them at
    // the end of each POI (a separate fill per POI was a `memset` call, about 0.8% of a D++
    // evaluation). G reads neither.
    if counterfactuals {
        untouched.clear();
        touched.clear();
    }
    untouched.resize(n, ZERO);
    touched.resize(n * V, ZERO);
    let (untouched, touched) = (&mut untouched[..n], &mut touched[..n * V]);
    let mut g = ZERO;
    for ((&px, &py), &value) in pois.x.iter().zip(pois.y).zip(pois.value) {
        // The real team's time aggregate of this POI.
        let mut best = ZERO;
        for (t, bounds) in states.clone().zip(boxes.iter()) {
            // No lane has an observer (every value here is 0, which changes no maximum) when
            // the POI is far from the box around all rovers, or else by the distances.
            if far_from_all(bounds, px, py, threshold) {
                continue;
            }
            let (x, y) = (&xs[t * n..(t + 1) * n], &ys[t * n..(t + 1) * n]);
            if distances::<M>(x, y, px, py, threshold, valid, d2, masks) == 0 {
                continue;
            }
            // The rovers some lane has in the radius, in order, and the others: without a
            // branch per rover (which lane has an observer is as good as random).
            let (mut seen, mut unseen) = (0, n);
            for (j, &inside) in masks.iter().enumerate() {
                let at = if inside != 0 { seen } else { unseen - 1 };
                split[at] = j as u32;
                seen += usize::from(inside != 0);
                unseen -= usize::from(inside == 0);
            }
            let (seen, unseen) = split.split_at(seen);
            // Each lane's `S` closest observers, ascending (clamped distances), and how many
            // observers it has.
            let mut top = [FAR; S];
            let mut who = [NOBODY; S];
            let mut count = [0u32; LANES];
            for &j in seen {
                let (d2, inside) = (&d2[j as usize], masks[j as usize]);
                observes[j as usize] |= inside;
                // The rover's clamped distance where it observes, infinity elsewhere (it then
                // changes no slot).
                let mut d = ZERO;
                for l in 0..LANES {
                    let seen = d2[l] < threshold;
                    let distance = d2[l].sqrt();
                    let clamped = if distance < d_min { d_min } else { distance };
                    d[l] = if seen { clamped } else { f32::INFINITY };
                    count[l] += u32::from(seen);
                }
                insert::<M, S>(&mut top, &mut who, &d, j);
            }
            // The most observers any lane has: a value that needs more is 0 in every lane.
            // (All lanes, the unused ones masked: over `count[..teams]`, it compiled to a
            // loop with a scalar tail for part groups.)
            let mut most = 0;
            for l in 0..LANES {
                most = most.max(count[l] & used[l]);
            }
            let most = most as usize;
            let mut base = ZERO;
            if most >= NEED {
                let mut sum = ZERO;
                for row in &top[..NEED] {
                    add_row(&mut sum, row);
                }
                base = block_values(value, scale, &sum, &count, NEED as u32);
                best = M::max(base, best);
            }
            if !counterfactuals {
                continue;
            }
            // The values with the rover of rank `r` removed (`var[r][0]`) and with `m` copies
            // of it added (`var[r][m]`), as the one-type path's `variants` sums them (it adds
            // `+0.0` for the skipped position, which leaves a non-negative sum's bits alone);
            // the copies' positions come from `COPY_ORDER`. Ranks no lane has are never read.
            // Whole rows are summed (lanes innermost): with the row chosen per lane, the
            // vectoriser made gathers of it.
            let mut var = [[ZERO; V]; NEED];
            for (r, var) in var.iter_mut().enumerate().take(most) {
                let mut sum = ZERO;
                for (k, row) in top.iter().enumerate() {
                    if k != r {
                        add_row(&mut sum, row);
                    }
                }
                var[0] = block_values(value, scale, &sum, &count, NEED as u32 + 1);
                for m in 1..V {
                    let mut sum = ZERO;
                    for &at in &COPY_ORDER[NEED - 1][r][m][..NEED] {
                        add_row(&mut sum, &top[at as usize]);
                    }
                    var[m] = block_values(value, scale, &sum, &count, (NEED - m) as u32);
                }
            }
            // Each rover some lane has in the radius: in the lanes where it ranks below `NEED`,
            // its variants' values; elsewhere the real value, which its change leaves alone. A
            // rover no lane has here ranks nowhere: the real value in every lane.
            // Lane operations through `M` in this loop: as lane loops, the loop was vectorised
            // across the rovers (gathers and scatters) for AVX-512.
            for &i in unseen {
                untouched[i as usize] = M::max(base, untouched[i as usize]);
            }
            for &i in seen {
                let i = i as usize;
                let mut values = [ZERO; V];
                let mut ranked = [0u32; LANES];
                for r in 0..NEED.min(most) {
                    let here = M::equal(&who[r], i as u32);
                    for l in 0..LANES {
                        ranked[l] |= here[l];
                    }
                    for (values, var) in values.iter_mut().zip(&var[r]) {
                        *values = M::pick(&here, *var, *values);
                    }
                }
                untouched[i] = M::max(M::pick(&ranked, ZERO, base), untouched[i]);
                for (acc, values) in touched[i * V..(i + 1) * V].iter_mut().zip(&values) {
                    *acc = M::max(*values, *acc);
                }
            }
        }
        for l in 0..LANES {
            g[l] += best[l];
        }
        if counterfactuals {
            // The POI's changed value per rover and variant: the larger of the two maxima
            // (a rover that never ranks here keeps the real aggregate, `untouched`); both
            // maxima back to zero for the next POI.
            for (i, kept) in untouched.iter_mut().enumerate() {
                for (total, changed) in totals[i * V..(i + 1) * V].iter_mut().zip(&mut touched[i * V..(i + 1) * V]) {
                    add_row(total, &M::max(*changed, *kept));
                    *changed = ZERO;
                }
                *kept = ZERO;
            }
        }
    }
    let cap = NEED as u32 - 1;
    for (l, team) in out.chunks_exact_mut(n).enumerate() {
        for (i, agent) in team.iter_mut().enumerate() {
            let observes = observes[i] >> l & 1 == 1;
            *agent = outcome(kind, g[l], observes, n as u32, cap, |v| totals[i * V + v][l]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A point of a box the test calls far gets no rover of the box within the radius, by the
    /// distance pass's own arithmetic: corners, edges and points inside, around POIs on every
    /// side of boxes, including ones at the radius's edge.
    #[test]
    fn far_from_all_never_skips_an_observer() {
        let mut next = crate::lanemath::uniform(0x2545_f491_4f6c_dd1d);
        let (mut far, mut near) = (0, 0);
        for _ in 0..20_000 {
            let radius = 0.5 + 4.0 * next();
            let threshold = radius_threshold(radius);
            let (x0, y0) = (20.0 * next(), 20.0 * next());
            let b = [x0, x0 + 5.0 * next(), y0, y0 + 5.0 * next()];
            // POIs near the box's edges: about the radius away, on every side.
            let (px, py) = (b[0] - radius + (b[1] - b[0] + 2.0 * radius) * next(), b[2] - radius * 1.2 * next());
            let (px, py) = if next() < 0.5 { (px, py) } else { (py - y0 + x0, px - x0 + y0) };
            if !far_from_all(&b, px, py, threshold) {
                near += 1;
                continue;
            }
            far += 1;
            let mut points = vec![(b[0], b[2]), (b[0], b[3]), (b[1], b[2]), (b[1], b[3])];
            for _ in 0..8 {
                let (u, v) = (next(), next());
                points.push((b[0] + (b[1] - b[0]) * u, b[2]));
                points.push((b[0], b[2] + (b[3] - b[2]) * v));
                points.push((b[0] + (b[1] - b[0]) * u, b[2] + (b[3] - b[2]) * v));
            }
            for (x, y) in points {
                let (x, y) = (x.max(b[0]).min(b[1]), y.max(b[2]).min(b[3]));
                let (dx, dy) = (x - px, y - py);
                assert!(dx * dx + dy * dy >= threshold, "box {b:?}, POI ({px}, {py}), rover ({x}, {y}) inside");
            }
        }
        assert!(far > 1000 && near > 1000, "both kinds of POIs: {far} far, {near} near");
    }
}
