//! The lane kernel: up to [`LANES`] teams of one world roll out together, one team per SIMD
//! lane, so every instruction serves 16 teams (the layout vectorised simulators use).
//!
//! One body, generic over its arithmetic ([`crate::lanemath`]):
//! - exact ([`Kernel::Portable`], [`Kernel::Baseline`]): only correctly rounded operations,
//!   in the scalar rollout's order, so they give the scalar rollout's bits on every machine;
//!   `portable` compiles the body for the widest vectors the CPU has, `baseline` for the
//!   architecture's baseline (SSE2, NEON);
//! - fast ([`Kernel::Avx512`], [`Kernel::Avx2`]): estimate-and-refine reciprocals and square
//!   roots, FMA; deterministic on one CPU model, within about 1e-6 of the exact step.
//!
//! The best one this CPU runs is picked at run time.

// Index loops over `0..LANES` are the shape the vectoriser turns into SIMD.
#![allow(clippy::needless_range_loop)]

use stepstone_shared::{Domain, RewardParams, WorldBounds};

pub use crate::lanemath::LANES;
#[cfg(target_arch = "x86_64")]
use crate::lanemath::{Avx2Fast, Avx512Fast, ExactAvx2, ExactAvx512};
use crate::lanemath::{Exact, LaneBuf, LaneMath, Lanes};
use crate::reward::{Observed, counted_states, distances, radius_threshold};
use crate::rollout::{MIN_TURN_STEP, N_INPUTS, N_OUTPUTS};
use crate::trajectory::Trajectory;
use crate::world::World;

const ZERO: Lanes = [0.0; LANES];

/// Which rollout code runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kernel {
    /// One team at a time, plain scalar code (exact).
    Scalar,
    /// The exact lane kernel with the architecture's baseline vectors (SSE2, NEON).
    Baseline,
    /// The exact lane kernel with the widest vectors this CPU has: the same bits as `scalar`
    /// and `baseline` on every machine.
    Portable,
    /// The fast lane kernel for AVX2 + FMA.
    Avx2,
    /// The fast lane kernel for AVX-512.
    Avx512,
}

impl Kernel {
    pub const ALL: [Kernel; 5] = [Kernel::Scalar, Kernel::Baseline, Kernel::Portable, Kernel::Avx2, Kernel::Avx512];

    pub fn name(self) -> &'static str {
        match self {
            Kernel::Scalar => "scalar",
            Kernel::Baseline => "baseline",
            Kernel::Portable => "portable",
            Kernel::Avx2 => "avx2",
            Kernel::Avx512 => "avx512",
        }
    }

    pub fn from_name(name: &str) -> Option<Kernel> {
        Kernel::ALL.into_iter().find(|k| k.name() == name)
    }

    /// Whether it uses only correctly rounded operations, so gives the same bits as the scalar
    /// rollout on every machine.
    pub fn exact(self) -> bool {
        matches!(self, Kernel::Scalar | Kernel::Baseline | Kernel::Portable)
    }

    /// Whether this CPU can run it.
    pub fn available(self) -> bool {
        match self {
            Kernel::Scalar | Kernel::Baseline | Kernel::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => has_avx2(),
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => has_avx512(),
            #[cfg(not(target_arch = "x86_64"))]
            Kernel::Avx2 | Kernel::Avx512 => false,
        }
    }

    /// The fastest kernel this CPU runs.
    pub fn best() -> Kernel {
        [Kernel::Avx512, Kernel::Avx2, Kernel::Portable].into_iter().find(|k| k.available()).unwrap_or(Kernel::Portable)
    }
}

#[cfg(target_arch = "x86_64")]
fn has_avx2() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx512() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512vl")
        && std::arch::is_x86_feature_detected!("avx512dq")
        && has_avx2()
}

/// Scratch of the lane kernel for one domain; reused across groups, so steady state
/// allocates nothing.
#[derive(Clone, Debug, Default)]
pub struct LaneRollout {
    x: LaneBuf,
    y: LaneBuf,
    cos: LaneBuf,
    sin: LaneBuf,
    /// The headings after this step's motion, swapped with `cos` and `sin` after it: a
    /// heading kept in place (`cos = turn ? new : cos`) LLVM stores with `vmaskmovps` for
    /// AVX2, tens of cycles on AMD Zen 3.
    next_cos: LaneBuf,
    next_sin: LaneBuf,
    /// `n_rovers x n_weights`, lane `l` = team `l`; each rover's `W1` input-major.
    weights: LaneBuf,
    hidden: LaneBuf,
    outputs: LaneBuf,
    /// Where each weight of a team goes in `weights` (see [`weight_places`]), and for which
    /// `(n_rovers, hidden)`.
    places: Vec<u32>,
    places_for: (usize, usize),
    /// `n x n`: `1 / max(|p_k - p_j|, d_min)` of every rover pair, computed once per pair.
    pair_inv: LaneBuf,
    /// The POIs' values in the form [`LaneMath::value_form`] gives.
    poi_values: Vec<f32>,
    /// `(T + 1) x n` positions.
    traj_x: LaneBuf,
    traj_y: LaneBuf,
    /// Scratch of the observation pass: squared POI distances and radius masks per rover.
    d2: LaneBuf,
    masks: Vec<u32>,
    /// Per lane: the observations of the last run, as [`crate::reward::observe`] lists them.
    observed: Vec<Vec<Observed>>,
    n_rovers: usize,
}

impl LaneRollout {
    pub fn new() -> LaneRollout {
        LaneRollout::default()
    }

    /// Rolls out `teams <= LANES` teams (`weights` is `teams x n_rovers x n_weights`): the
    /// trajectories ([`LaneRollout::positions`]); [`LaneRollout::observe`] lists what they
    /// observe. `kernel` must be a lane kernel this CPU runs. `false`, with no rollout, if a
    /// weight is NaN or infinite.
    #[must_use]
    pub fn run(
        &mut self,
        kernel: Kernel,
        domain: &Domain,
        world: &World,
        weights: &[f32],
        teams: usize,
        failed: &[bool],
    ) -> bool {
        assert!(teams <= LANES && kernel != Kernel::Scalar && kernel.available());
        // No stale lists from an earlier run.
        self.observed.iter_mut().for_each(Vec::clear);
        let s = self;
        match kernel {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `kernel.available()` checked that the CPU has AVX-512F/VL/DQ, AVX2, FMA.
            Kernel::Avx512 => unsafe { run_fast_avx512(s, domain, world, weights, teams, failed) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `kernel.available()` checked that the CPU has AVX2 and FMA.
            Kernel::Avx2 => unsafe { run_fast_avx2(s, domain, world, weights, teams, failed) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: checked just before each call.
            Kernel::Portable if has_avx512() => unsafe { run_exact_avx512(s, domain, world, weights, teams, failed) },
            #[cfg(target_arch = "x86_64")]
            Kernel::Portable if has_avx2() => unsafe { run_exact_avx2(s, domain, world, weights, teams, failed) },
            _ => run_lanes::<Exact>(s, domain, world, weights, teams, failed),
        }
    }

    /// Lists each of the first `teams` lanes' observations of the last run
    /// ([`LaneRollout::observed`]): exact operations only, so the same lists whatever the
    /// kernel; `wide` lets it use the widest vectors this CPU has.
    pub fn observe(&mut self, wide: bool, world: &World, params: &RewardParams, teams: usize) {
        assert!(teams <= LANES);
        #[cfg(target_arch = "x86_64")]
        if wide && has_avx512() {
            // SAFETY: the CPU has AVX-512F/VL/DQ and AVX2 (checked just above).
            return unsafe { observe_avx512(self, world, params, teams) };
        } else if wide && has_avx2() {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { observe_avx2(self, world, params, teams) };
        }
        let _ = wide;
        observe::<Exact>(self, world, params, teams)
    }

    /// The positions of the last run: `(x, y)`, `(T + 1) x n_rovers` lane rows (state-major),
    /// lane `l` = team `l`.
    pub fn positions(&self) -> (&[Lanes], &[Lanes]) {
        (&self.traj_x, &self.traj_y)
    }

    /// The observations of lane (team) `lane` of the last run: the same list, bit for bit,
    /// as [`crate::reward::observe`] finds in its trajectory.
    pub fn observed(&self, lane: usize) -> &[Observed] {
        &self.observed[lane]
    }

    /// The recorded trajectory of lane (team) `lane` of the last run.
    pub fn trajectory(&self, lane: usize, traj: &mut Trajectory) {
        let n = self.n_rovers;
        let n_states = self.traj_x.len() / n.max(1);
        if traj.n_rovers != n || traj.n_states != n_states {
            *traj = Trajectory::new(n, n_states);
        }
        for (k, (x, y)) in self.traj_x.iter().zip(&self.traj_y).enumerate() {
            traj.x[k] = x[lane];
            traj.y[k] = y[lane];
        }
    }
}

/// Entry points: the generic body compiled with each feature set.
macro_rules! entry {
    ($name:ident, $math:ty, $features:literal) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        unsafe fn $name(
            s: &mut LaneRollout,
            domain: &Domain,
            world: &World,
            weights: &[f32],
            teams: usize,
            failed: &[bool],
        ) -> bool {
            run_lanes::<$math>(s, domain, world, weights, teams, failed)
        }
    };
}

entry!(run_fast_avx512, Avx512Fast, "avx512f,avx512vl,avx512dq,avx2,fma");
entry!(run_fast_avx2, Avx2Fast, "avx2,fma");
entry!(run_exact_avx512, ExactAvx512, "avx512f,avx512vl,avx512dq,avx2");
entry!(run_exact_avx2, ExactAvx2, "avx2");

/// The observation pass compiled with each feature set (exact data movement only).
macro_rules! observe_entry {
    ($name:ident, $math:ty, $features:literal) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        unsafe fn $name(s: &mut LaneRollout, world: &World, params: &RewardParams, teams: usize) {
            observe::<$math>(s, world, params, teams)
        }
    };
}

observe_entry!(observe_avx512, ExactAvx512, "avx512f,avx512vl,avx512dq,avx2");
observe_entry!(observe_avx2, ExactAvx2, "avx2");

/// The body every variant compiles; `inline(always)` so it takes the caller's target features.
#[inline(always)]
fn run_lanes<M: LaneMath>(
    s: &mut LaneRollout,
    domain: &Domain,
    world: &World,
    weights: &[f32],
    teams: usize,
    failed: &[bool],
) -> bool {
    let n = world.n_rovers();
    let nw = domain.n_weights();
    let hidden = domain.hidden;
    s.n_rovers = n;
    // Every buffer below is overwritten before it is read: resized, not cleared.
    for v in [&mut s.x, &mut s.y, &mut s.cos, &mut s.sin, &mut s.next_cos, &mut s.next_sin] {
        v.resize(n, ZERO);
    }
    s.weights.resize(n * nw, ZERO);
    s.hidden.resize(hidden, ZERO);
    s.outputs.resize(n * N_OUTPUTS, ZERO);
    s.pair_inv.resize(n * n, ZERO);
    s.traj_x.resize(domain.n_states() * n, ZERO);
    s.traj_y.resize(domain.n_states() * n, ZERO);
    // Lane l of row `places[j nw + w]` is team l's weight w of rover j. Lanes past `teams`
    // get zero weights and are never read back.
    if s.places_for != (n, hidden) {
        weight_places(&mut s.places, n, hidden, nw);
        s.places_for = (n, hidden);
    }
    M::transpose(&weights[..teams * n * nw], n * nw, &mut s.weights, &s.places);
    // Whether every weight is finite, on the way: `acc + w 0` is NaN from the first NaN or
    // infinite `w` on (the padding lanes are zeros), and `±0` otherwise. One operation per
    // row, where a scan of the batch before (`first_non_finite`) read every weight once more.
    let mut poison = ZERO;
    if M::SCALED_WEIGHTS {
        // Through `M` (`0 + w k` is the product): as a lane loop, it was vectorised across
        // the rows, with gathers and scatters.
        for row in s.weights.iter_mut() {
            poison = M::mul_add(poison, *row, ZERO);
            *row = M::mul_add(ZERO, *row, [-std::f32::consts::LOG2_E; LANES]);
        }
    } else {
        for row in s.weights.iter() {
            poison = M::mul_add(poison, *row, ZERO);
        }
    }
    if poison.iter().any(|p| p.is_nan()) {
        return false;
    }
    for j in 0..n {
        let (c, sn) = (world.start_cos[j], world.start_sin[j]);
        s.x[j] = [world.start_x[j]; LANES];
        s.y[j] = [world.start_y[j]; LANES];
        s.cos[j] = [c; LANES];
        s.sin[j] = [sn; LANES];
    }
    s.poi_values.clear();
    s.poi_values.extend(world.poi_value.iter().map(|&v| M::value_form(v)));
    s.traj_x[..n].copy_from_slice(&s.x);
    s.traj_y[..n].copy_from_slice(&s.y);
    let d_min = domain.reward.min_distance;
    for t in 1..=domain.steps {
        pair_distances::<M>(s, d_min);
        // The standard policy's 9 units as a constant: the units' sums then live in registers.
        // Rovers last to first every other step: the step then starts on the weights the step
        // before used last, which are still in L1 (the order changes no bit: every rover
        // senses the positions from before this step's motion).
        let reverse = t % 2 == 0;
        match hidden {
            9 => sense_and_decide::<M, 9>(s, world, d_min, hidden, nw, reverse),
            _ => sense_and_decide::<M, 0>(s, world, d_min, hidden, nw, reverse),
        }
        motion::<M>(s, domain, failed);
        s.traj_x[t * n..(t + 1) * n].copy_from_slice(&s.x);
        s.traj_y[t * n..(t + 1) * n].copy_from_slice(&s.y);
    }
    true
}

/// The lane row of every weight of a team: rover by rover, each rover's `W1 [H][8]` block
/// input-major (`[8][H]`), so the policy sums every unit at once along consecutive rows; the
/// rest of a rover's weights in order. The transpose writes each row straight to its place.
fn weight_places(places: &mut Vec<u32>, n: usize, hidden: usize, nw: usize) {
    places.clear();
    for j in 0..n {
        for w in 0..nw {
            let at = if w < hidden * N_INPUTS { (w % N_INPUTS) * hidden + w / N_INPUTS } else { w };
            places.push((j * nw + at) as u32);
        }
    }
}

/// Finds every (POI, counted state, rover) within the observation radius in every lane:
/// squared distances and the radius test 16 lanes at a time, square roots only for the few
/// observers. Each lane's list comes out by POI, then state, then rover, with the distance
/// [`crate::reward::observe`] computes (the same operations on the same positions).
#[inline(always)]
fn observe<M: LaneMath>(s: &mut LaneRollout, world: &World, params: &RewardParams, teams: usize) {
    let n = s.n_rovers;
    // Disjoint borrows of the fields: the compiler then knows the stores below do not touch
    // the trajectory (with `s.d2[j] = ..` it reloaded every pointer and bound each time).
    let LaneRollout { traj_x, traj_y, d2, masks, observed, .. } = s;
    observed.resize_with(LANES, Vec::new);
    for list in observed.iter_mut() {
        list.clear();
    }
    d2.resize(n, ZERO);
    masks.resize(n, 0);
    let (d2, masks) = (&mut d2[..n], &mut masks[..n]);
    let threshold = radius_threshold(params.observation_radius);
    let valid = if teams == LANES { u32::MAX } else { (1u32 << teams) - 1 };
    let states = counted_states(params, traj_x.len() / n.max(1));
    for (p, (&px, &py)) in world.poi_x.iter().zip(&world.poi_y).enumerate() {
        for (si, t) in states.clone().enumerate() {
            let (xs, ys) = (&traj_x[t * n..(t + 1) * n], &traj_y[t * n..(t + 1) * n]);
            if distances::<M>(xs, ys, px, py, threshold, valid, d2, masks) == 0 {
                continue;
            }
            for (j, (d2, &mask)) in d2.iter().zip(masks.iter()).enumerate() {
                let mut mask = mask;
                while mask != 0 {
                    let l = mask.trailing_zeros() as usize;
                    mask &= mask - 1;
                    let distance = d2[l].sqrt();
                    observed[l].push(Observed { poi: p as u32, state: si as u32, rover: j as u32, distance });
                }
            }
        }
    }
}

/// `1 / max(|p_k - p_j|, d_min)` of every rover pair, into `s.pair_inv`.
#[inline(always)]
fn pair_distances<M: LaneMath>(s: &mut LaneRollout, d_min: f32) {
    let n = s.n_rovers;
    // Disjoint borrows (see `observe`): through `s`, every store reloaded the buffer's pointer
    // and length.
    let LaneRollout { x, y, pair_inv, .. } = s;
    let (x, y, pair_inv) = (&x[..n], &y[..n], &mut pair_inv[..n * n]);
    // Every rover pair once: the distance is the same both ways (the differences are exact
    // negations), so the scalar rollout's per-direction value is reproduced bit for bit.
    // Slices and iterators rather than indices: bounds checks were a fifth of the kernel's
    // instructions (and `enumerate().skip(..)` stepped to its start one rover at a time).
    for j in 0..n {
        let (xj, yj) = (x[j], y[j]);
        for (k, (xk, yk)) in (j + 1..n).zip(x[j + 1..].iter().zip(&y[j + 1..])) {
            let (mut rx, mut ry) = (ZERO, ZERO);
            for l in 0..LANES {
                (rx[l], ry[l]) = (xk[l] - xj[l], yk[l] - yj[l]);
            }
            let inv = M::over_distance(M::value_form(1.0), M::norm2(rx, ry), d_min);
            pair_inv[j * n + k] = inv;
            pair_inv[k * n + j] = inv;
        }
    }
}

/// Senses and runs the policy of one rover after the other, into `s.outputs`: the same work
/// as every sensing and then every policy, with a rover's policy (long chains of dependent
/// operations on weights that come from L2) next to the following rover's independent
/// sensing, and no buffer of inputs; `reverse` takes the rovers last to first. `H > 0` is
/// the number of units, known at compile time; `H = 0` takes it from `hidden`.
#[inline(always)]
fn sense_and_decide<M: LaneMath, const H: usize>(
    s: &mut LaneRollout,
    world: &World,
    d_min: f32,
    hidden: usize,
    nw: usize,
    reverse: bool,
) {
    let mut fixed = [ZERO; H];
    let n = s.n_rovers;
    for i in 0..n {
        let j = if reverse { n - 1 - i } else { i };
        let inputs = sense::<M>(s, world, j, d_min);
        let h: &mut [Lanes] = if H > 0 { &mut fixed } else { &mut s.hidden[..hidden] };
        let [a, b] = policy::<M>(&s.weights[j * nw..(j + 1) * nw], &inputs, h);
        s.outputs[j * N_OUTPUTS] = a;
        s.outputs[j * N_OUTPUTS + 1] = b;
    }
}

/// The sensor inputs of rover `j`: POI values and rover counts over distance, by quadrant.
#[inline(always)]
fn sense<M: LaneMath>(s: &LaneRollout, world: &World, j: usize, d_min: f32) -> [Lanes; N_INPUTS] {
    let n = s.n_rovers;
    let pois = world.poi_x.iter().zip(&world.poi_y).zip(&s.poi_values);
    let (xj, yj, cj, sj) = (s.x[j], s.y[j], s.cos[j], s.sin[j]);
    let (mut poi_acc, mut rover_acc) = ([ZERO; 4], [ZERO; 4]);
    let (mut rx, mut ry) = (ZERO, ZERO);
    for ((&px, &py), &pv) in pois {
        for l in 0..LANES {
            (rx[l], ry[l]) = (px - xj[l], py - yj[l]);
        }
        let (u, v) = M::rotate(rx, ry, cj, sj);
        M::add_quadrant(&mut poi_acc, &u, &v, &M::over_distance(pv, M::norm2(rx, ry), d_min));
    }
    // The rovers' values are their pairs' (`pair_inv`): only their quadrants are left.
    let frame = M::frame(xj, yj, cj, sj);
    let pair_row = &s.pair_inv[j * n..(j + 1) * n];
    for (k, ((&xk, &yk), inv)) in s.x.iter().zip(&s.y).zip(pair_row).enumerate() {
        if k == j {
            continue;
        }
        let (u, v) = M::bearing(&frame, xk, yk);
        M::add_quadrant(&mut rover_acc, &u, &v, inv);
    }
    let [p0, p1, p2, p3] = M::finish_quadrants(poi_acc);
    let [r0, r1, r2, r3] = M::finish_quadrants(rover_acc);
    [p0, p1, p2, p3, r0, r1, r2, r3]
}

/// One rover's policy on its inputs: the two outputs. `w` is the rover's weights with `W1`
/// input-major (see `weight_places`); `h` holds the units' sums (as many as units).
#[inline(always)]
fn policy<M: LaneMath>(w: &[Lanes], inputs: &[Lanes; N_INPUTS], h: &mut [Lanes]) -> [Lanes; N_OUTPUTS] {
    const _: () = assert!(N_OUTPUTS == 2, "the output layer below is written for two outputs");
    let hidden = h.len();
    let (w1, rest) = w.split_at(hidden * N_INPUTS);
    let (b1, rest) = rest.split_at(hidden);
    let (w2, b2) = rest.split_at(N_OUTPUTS * hidden);
    let (w2a, w2b) = w2.split_at(hidden);
    // Inputs outer, units inner: the units' sums are independent chains the CPU overlaps
    // (unit after unit, each term waited on the one before). Each sum adds its terms in input
    // order from where `sum_start` says, so the exact variants give the scalar rollout's
    // bits. The first input's terms start the sums (a copy of the starts into `h` was a call
    // to `memcpy`).
    let mut w1 = w1.chunks_exact(hidden);
    for ((acc, &w), &b) in h.iter_mut().zip(w1.next().unwrap_or_default()).zip(b1) {
        *acc = M::mul_add(sum_start::<M>(b), w, inputs[0]);
    }
    for (&x, w1i) in inputs[1..].iter().zip(w1) {
        for (acc, &w) in h.iter_mut().zip(w1i) {
            *acc = M::mul_add(*acc, w, x);
        }
    }
    for (acc, &b) in h.iter_mut().zip(b1) {
        *acc = activate::<M>(*acc, b);
    }
    let (mut a, mut b) = (sum_start::<M>(b2[0]), sum_start::<M>(b2[1]));
    for ((&wa, &wb), &hk) in w2a.iter().zip(w2b).zip(h.iter()) {
        a = M::mul_add(a, wa, hk);
        b = M::mul_add(b, wb, hk);
    }
    [activate::<M>(a, b2[0]), activate::<M>(b, b2[1])]
}

/// Where a unit's sum starts: at its bias with scaled weights ([`LaneMath::SCALED_WEIGHTS`]),
/// at zero otherwise (the bias is then added after the terms, as the scalar rollout adds it).
#[inline(always)]
fn sum_start<M: LaneMath>(bias: Lanes) -> Lanes {
    if M::SCALED_WEIGHTS { bias } else { ZERO }
}

/// A unit's output from its sum (see [`sum_start`]): `1 / (1 + 2^sum)` with scaled weights,
/// the sigmoid of `sum + bias` otherwise.
#[inline(always)]
fn activate<M: LaneMath>(sum: Lanes, bias: Lanes) -> Lanes {
    if M::SCALED_WEIGHTS { M::logistic2(sum) } else { M::sigmoid(M::add(sum, bias)) }
}

#[inline(always)]
fn motion<M: LaneMath>(s: &mut LaneRollout, domain: &Domain, failed: &[bool]) {
    let reach = 2.0 * domain.max_step;
    let clamp = domain.bounds == WorldBounds::Clamp;
    for j in 0..s.n_rovers {
        if failed[j] {
            (s.next_cos[j], s.next_sin[j]) = (s.cos[j], s.sin[j]);
            continue;
        }
        let (o0, o1) = (s.outputs[j * N_OUTPUTS], s.outputs[j * N_OUTPUTS + 1]);
        let (x, y, c, sn) = (&mut s.x[j], &mut s.y[j], &s.cos[j], &s.sin[j]);
        let (mut dx, mut dy) = (ZERO, ZERO);
        for l in 0..LANES {
            let dxb = reach * (o0[l] - 0.5);
            let dyb = reach * (o1[l] - 0.5);
            dx[l] = dxb * c[l] - dyb * sn[l];
            dy[l] = dxb * sn[l] + dyb * c[l];
            x[l] += dx[l];
            y[l] += dy[l];
        }
        (s.next_cos[j], s.next_sin[j]) = M::turn(dx, dy, MIN_TURN_STEP, *c, *sn);
        if clamp {
            for l in 0..LANES {
                x[l] = x[l].clamp(0.0, domain.width);
                y[l] = y[l].clamp(0.0, domain.height);
            }
        }
    }
    std::mem::swap(&mut s.cos, &mut s.next_cos);
    std::mem::swap(&mut s.sin, &mut s.next_sin);
}
