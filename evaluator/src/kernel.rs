//! The lane kernel: up to [`LANES`] teams of one world roll out together, one team per SIMD
//! lane, so every instruction serves 16 teams (the layout vectorised simulators use).
//!
//! Only correctly rounded operations are used ([`crate::math`]), in the same order as the
//! scalar rollout in [`crate::rollout`], so every variant (AVX-512, AVX2, baseline x86-64 or
//! aarch64) gives the same bits as the scalar rollout on every machine; the variants differ
//! only in how wide the compiler may make the vectors. The best one is picked at run time.

// Index loops over `0..LANES` are the shape the vectoriser turns into SIMD.
#![allow(clippy::needless_range_loop)]

use stepstone_shared::{Domain, RewardParams, WorldBounds};

use crate::math::{select, sigmoid_lanes};
use crate::reward::{Observed, counted_states, radius_threshold};
use crate::rollout::{MIN_TURN_STEP, N_INPUTS, N_OUTPUTS};
use crate::trajectory::Trajectory;
use crate::world::World;

/// Teams per lane group.
pub const LANES: usize = 16;
type Lanes = [f32; LANES];
const ZERO: Lanes = [0.0; LANES];

/// Which rollout code runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kernel {
    /// One team at a time, plain scalar code.
    Scalar,
    /// The lane kernel with the architecture's baseline vectors (SSE2, NEON).
    Baseline,
    /// The lane kernel compiled for AVX2.
    Avx2,
    /// The lane kernel compiled for AVX-512.
    Avx512,
}

impl Kernel {
    pub const ALL: [Kernel; 4] = [Kernel::Scalar, Kernel::Baseline, Kernel::Avx2, Kernel::Avx512];

    pub fn name(self) -> &'static str {
        match self {
            Kernel::Scalar => "scalar",
            Kernel::Baseline => "baseline",
            Kernel::Avx2 => "avx2",
            Kernel::Avx512 => "avx512",
        }
    }

    pub fn from_name(name: &str) -> Option<Kernel> {
        Kernel::ALL.into_iter().find(|k| k.name() == name)
    }

    /// Whether this CPU can run it.
    pub fn available(self) -> bool {
        match self {
            Kernel::Scalar | Kernel::Baseline => true,
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => std::arch::is_x86_feature_detected!("avx2"),
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(not(target_arch = "x86_64"))]
            Kernel::Avx2 | Kernel::Avx512 => false,
        }
    }

    /// The widest kernel this CPU runs.
    pub fn best() -> Kernel {
        [Kernel::Avx512, Kernel::Avx2, Kernel::Baseline].into_iter().find(|k| k.available()).unwrap_or(Kernel::Baseline)
    }
}

/// Scratch of the lane kernel for one domain; reused across groups, so steady state
/// allocates nothing.
#[derive(Clone, Debug, Default)]
pub struct LaneRollout {
    x: Vec<Lanes>,
    y: Vec<Lanes>,
    cos: Vec<Lanes>,
    sin: Vec<Lanes>,
    /// `n_rovers x n_weights`, lane `l` = team `l`.
    weights: Vec<Lanes>,
    inputs: Vec<Lanes>,
    hidden: Vec<Lanes>,
    outputs: Vec<Lanes>,
    /// `n x n`: `1 / max(|p_k - p_j|, d_min)` of every rover pair, computed once per pair.
    pair_inv: Vec<Lanes>,
    /// `(T + 1) x n` positions.
    traj_x: Vec<Lanes>,
    traj_y: Vec<Lanes>,
    /// Scratch of the observation pass: squared POI distances and radius masks per rover.
    d2: Vec<Lanes>,
    masks: Vec<u32>,
    /// Per lane: the observations of the last run, as [`crate::reward::observe`] lists them.
    observed: Vec<Vec<Observed>>,
    n_rovers: usize,
}

impl LaneRollout {
    pub fn new() -> LaneRollout {
        LaneRollout::default()
    }

    /// Rolls out `teams <= LANES` teams (`weights` is `teams x n_rovers x n_weights`).
    /// `kernel` must be a lane kernel this CPU runs.
    pub fn run(
        &mut self,
        kernel: Kernel,
        domain: &Domain,
        world: &World,
        weights: &[f32],
        teams: usize,
        failed: &[bool],
    ) {
        assert!(teams <= LANES && kernel != Kernel::Scalar && kernel.available());
        match kernel {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `kernel.available()` checked that the CPU has AVX-512F.
            Kernel::Avx512 => unsafe { run_avx512(self, domain, world, weights, teams, failed) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `kernel.available()` checked that the CPU has AVX2.
            Kernel::Avx2 => unsafe { run_avx2(self, domain, world, weights, teams, failed) },
            _ => run_lanes(self, domain, world, weights, teams, failed),
        }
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

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx2")]
unsafe fn run_avx512(
    s: &mut LaneRollout,
    domain: &Domain,
    world: &World,
    weights: &[f32],
    teams: usize,
    failed: &[bool],
) {
    run_lanes(s, domain, world, weights, teams, failed)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn run_avx2(
    s: &mut LaneRollout,
    domain: &Domain,
    world: &World,
    weights: &[f32],
    teams: usize,
    failed: &[bool],
) {
    run_lanes(s, domain, world, weights, teams, failed)
}

/// The body every variant compiles; `inline(always)` so it takes the caller's target features.
#[inline(always)]
fn run_lanes(s: &mut LaneRollout, domain: &Domain, world: &World, weights: &[f32], teams: usize, failed: &[bool]) {
    let n = world.n_rovers();
    let nw = domain.n_weights();
    let hidden = domain.hidden;
    s.n_rovers = n;
    for v in [&mut s.x, &mut s.y, &mut s.cos, &mut s.sin] {
        v.clear();
        v.resize(n, ZERO);
    }
    s.weights.resize(n * nw, ZERO);
    s.inputs.resize(n * N_INPUTS, ZERO);
    s.hidden.resize(hidden, ZERO);
    s.outputs.resize(n * N_OUTPUTS, ZERO);
    s.pair_inv.resize(n * n, ZERO);
    s.traj_x.clear();
    s.traj_x.resize(domain.n_states() * n, ZERO);
    s.traj_y.clear();
    s.traj_y.resize(domain.n_states() * n, ZERO);
    // Transpose the weights: lane l of row (j, w) is team l's weight w of rover j. Lanes past
    // `teams` keep zero weights and are never read back.
    // Row by row (contiguous stores, strided loads): a scatter per team was 17% of the kernel.
    let team_len = n * nw;
    if teams == LANES {
        for (r, row) in s.weights.iter_mut().enumerate() {
            for l in 0..LANES {
                row[l] = weights[l * team_len + r];
            }
        }
    } else {
        for (r, row) in s.weights.iter_mut().enumerate() {
            for l in 0..LANES {
                row[l] = if l < teams { weights[l * team_len + r] } else { 0.0 };
            }
        }
    }
    for j in 0..n {
        let (c, sn) = ((world.start_heading[j] as f64).cos() as f32, (world.start_heading[j] as f64).sin() as f32);
        s.x[j] = [world.start_x[j]; LANES];
        s.y[j] = [world.start_y[j]; LANES];
        s.cos[j] = [c; LANES];
        s.sin[j] = [sn; LANES];
    }
    s.traj_x[..n].copy_from_slice(&s.x);
    s.traj_y[..n].copy_from_slice(&s.y);
    let d_min = domain.reward.min_distance;
    for t in 1..=domain.steps {
        sense(s, world, d_min);
        forward(s, hidden, nw);
        motion(s, domain, failed);
        s.traj_x[t * n..(t + 1) * n].copy_from_slice(&s.x);
        s.traj_y[t * n..(t + 1) * n].copy_from_slice(&s.y);
    }
    observe(s, world, &domain.reward, teams);
}

/// Finds every (POI, counted state, rover) within the observation radius in every lane:
/// squared distances and the radius test 16 lanes at a time, square roots only for the few
/// observers. Each lane's list comes out by POI, then state, then rover, with the distance
/// [`crate::reward::observe`] computes (the same operations on the same positions).
#[inline(always)]
fn observe(s: &mut LaneRollout, world: &World, params: &RewardParams, teams: usize) {
    let n = s.n_rovers;
    s.observed.resize_with(LANES, Vec::new);
    for list in &mut s.observed {
        list.clear();
    }
    s.d2.resize(n, ZERO);
    s.masks.resize(n, 0);
    let threshold = radius_threshold(params.observation_radius);
    let valid = if teams == LANES { u32::MAX } else { (1u32 << teams) - 1 };
    let states = counted_states(params, s.traj_x.len() / n.max(1));
    for p in 0..world.n_pois() {
        let (px, py) = (world.poi_x[p], world.poi_y[p]);
        for (si, t) in states.clone().enumerate() {
            let mut any = 0u32;
            for j in 0..n {
                let (xs, ys, d2) = (&s.traj_x[t * n + j], &s.traj_y[t * n + j], &mut s.d2[j]);
                let mut mask = 0u32;
                for l in 0..LANES {
                    let (dx, dy) = (xs[l] - px, ys[l] - py);
                    d2[l] = dx * dx + dy * dy;
                    mask |= ((d2[l] < threshold) as u32) << l;
                }
                s.masks[j] = mask;
                any |= mask;
            }
            if any & valid == 0 {
                continue;
            }
            for j in 0..n {
                let mut mask = s.masks[j] & valid;
                while mask != 0 {
                    let l = mask.trailing_zeros() as usize;
                    mask &= mask - 1;
                    let distance = s.d2[j][l].sqrt();
                    s.observed[l].push(Observed { poi: p as u32, state: si as u32, rover: j as u32, distance });
                }
            }
        }
    }
}

/// Adds `value` to the quadrant accumulator of `(u, v)`, lane by lane, without branches.
#[inline(always)]
fn add_quadrant(acc: &mut [Lanes], u: &Lanes, v: &Lanes, value: &Lanes) {
    for l in 0..LANES {
        let (u, v, val) = (u[l], v[l], value[l]);
        // Bitwise `&`, not `&&`: no short-circuit branches inside the lane loop.
        let q1 = (u <= 0.0) & (v > 0.0);
        let q2 = (u < 0.0) & (v <= 0.0);
        let q3 = (u >= 0.0) & (v < 0.0);
        let q0 = !(q1 | q2 | q3);
        acc[0][l] += select(q0, val, 0.0);
        acc[1][l] += select(q1, val, 0.0);
        acc[2][l] += select(q2, val, 0.0);
        acc[3][l] += select(q3, val, 0.0);
    }
}

#[inline(always)]
fn sense(s: &mut LaneRollout, world: &World, d_min: f32) {
    let n = s.n_rovers;
    // Every rover pair once: the distance is the same both ways (the differences are exact
    // negations), so the scalar rollout's per-direction value is reproduced bit for bit.
    for j in 0..n {
        for k in j + 1..n {
            let mut inv = ZERO;
            for l in 0..LANES {
                let (rx, ry) = (s.x[k][l] - s.x[j][l], s.y[k][l] - s.y[j][l]);
                inv[l] = 1.0 / (rx * rx + ry * ry).sqrt().max(d_min);
            }
            s.pair_inv[j * n + k] = inv;
            s.pair_inv[k * n + j] = inv;
        }
    }
    for j in 0..n {
        let (xj, yj, cj, sj) = (s.x[j], s.y[j], s.cos[j], s.sin[j]);
        let mut acc = [ZERO; N_INPUTS];
        let (u, v, val) = (&mut ZERO.clone(), &mut ZERO.clone(), &mut ZERO.clone());
        for p in 0..world.n_pois() {
            let (px, py, pv) = (world.poi_x[p], world.poi_y[p], world.poi_value[p]);
            for l in 0..LANES {
                let (rx, ry) = (px - xj[l], py - yj[l]);
                let len = (rx * rx + ry * ry).sqrt().max(d_min);
                val[l] = pv / len;
                u[l] = rx * cj[l] + ry * sj[l];
                v[l] = ry * cj[l] - rx * sj[l];
            }
            add_quadrant(&mut acc[..4], u, v, val);
        }
        for k in 0..n {
            if k == j {
                continue;
            }
            for l in 0..LANES {
                let (rx, ry) = (s.x[k][l] - xj[l], s.y[k][l] - yj[l]);
                u[l] = rx * cj[l] + ry * sj[l];
                v[l] = ry * cj[l] - rx * sj[l];
            }
            add_quadrant(&mut acc[4..], u, v, &s.pair_inv[j * n + k]);
        }
        s.inputs[j * N_INPUTS..(j + 1) * N_INPUTS].copy_from_slice(&acc);
    }
}

#[inline(always)]
fn forward(s: &mut LaneRollout, hidden: usize, nw: usize) {
    let n = s.n_rovers;
    for j in 0..n {
        let w = &s.weights[j * nw..(j + 1) * nw];
        let (w1, rest) = w.split_at(hidden * N_INPUTS);
        let (b1, rest) = rest.split_at(hidden);
        let (w2, b2) = rest.split_at(N_OUTPUTS * hidden);
        let inputs = &s.inputs[j * N_INPUTS..(j + 1) * N_INPUTS];
        for (k, h) in s.hidden.iter_mut().enumerate() {
            let mut acc = ZERO;
            for i in 0..N_INPUTS {
                let (wi, si) = (&w1[k * N_INPUTS + i], &inputs[i]);
                for l in 0..LANES {
                    acc[l] += wi[l] * si[l];
                }
            }
            for l in 0..LANES {
                h[l] = acc[l] + b1[k][l];
            }
            sigmoid_lanes(h);
        }
        for m in 0..N_OUTPUTS {
            let mut acc = ZERO;
            for k in 0..hidden {
                let (wk, hk) = (&w2[m * hidden + k], &s.hidden[k]);
                for l in 0..LANES {
                    acc[l] += wk[l] * hk[l];
                }
            }
            let out = &mut s.outputs[j * N_OUTPUTS + m];
            for l in 0..LANES {
                out[l] = acc[l] + b2[m][l];
            }
            sigmoid_lanes(out);
        }
    }
}

#[inline(always)]
fn motion(s: &mut LaneRollout, domain: &Domain, failed: &[bool]) {
    let reach = 2.0 * domain.max_step;
    let clamp = domain.bounds == WorldBounds::Clamp;
    for j in 0..s.n_rovers {
        if failed[j] {
            continue;
        }
        let (o0, o1) = (s.outputs[j * N_OUTPUTS], s.outputs[j * N_OUTPUTS + 1]);
        let (x, y, c, sn) = (&mut s.x[j], &mut s.y[j], &mut s.cos[j], &mut s.sin[j]);
        for l in 0..LANES {
            let dxb = reach * (o0[l] - 0.5);
            let dyb = reach * (o1[l] - 0.5);
            let dx = dxb * c[l] - dyb * sn[l];
            let dy = dxb * sn[l] + dyb * c[l];
            x[l] += dx;
            y[l] += dy;
            let len = (dx * dx + dy * dy).sqrt();
            let turn = len > MIN_TURN_STEP;
            c[l] = select(turn, dx / len, c[l]);
            sn[l] = select(turn, dy / len, sn[l]);
        }
        if clamp {
            for l in 0..LANES {
                x[l] = x[l].clamp(0.0, domain.width);
                y[l] = y[l].clamp(0.0, domain.height);
            }
        }
    }
}
