//! Rollouts of one team in the continuous rover domain (SPEC section 1), in `f32`,
//! struct-of-arrays over rovers.
//!
//! Headings are kept as unit vectors `(cos, sin)`: the step sets them from the step itself
//! (`dx / len, dy / len`, which is `cos(atan2(dy, dx))` up to rounding), and the quadrant of a
//! sensed object comes from the signs of its body-frame coordinates, so the loop needs no
//! trigonometry.

use stepstone_shared::{Domain, WorldBounds};

use crate::trajectory::Trajectory;
use crate::world::World;

/// Sensor inputs per rover: 4 POI quadrants, then 4 rover quadrants.
pub const N_INPUTS: usize = 8;
/// Policy outputs per rover.
pub const N_OUTPUTS: usize = 2;
/// A step no longer than this leaves the heading unchanged.
pub const MIN_TURN_STEP: f32 = 1e-6;

/// The state of one team, struct-of-arrays.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TeamState {
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    /// Heading as a unit vector.
    pub cos: Vec<f32>,
    pub sin: Vec<f32>,
}

impl TeamState {
    /// The start state of `world`.
    pub fn start(world: &World) -> TeamState {
        let mut state = TeamState::default();
        state.reset(world);
        state
    }

    /// Resets to the start state of `world`, reusing the buffers.
    pub fn reset(&mut self, world: &World) {
        self.x.clear();
        self.x.extend_from_slice(&world.start_x);
        self.y.clear();
        self.y.extend_from_slice(&world.start_y);
        self.cos.clear();
        self.cos.extend_from_slice(&world.start_cos);
        self.sin.clear();
        self.sin.extend_from_slice(&world.start_sin);
    }
}

/// The quadrant of body-frame `(u, v)`, counter-clockwise from the heading: `q0 = [0, 90deg)`,
/// `q1 = [90, 180)`, `q2 = [180, 270)`, `q3 = [270, 360)`; `(0, 0)` is `q0`.
#[inline]
pub fn quadrant(u: f32, v: f32) -> usize {
    if u > 0.0 && v >= 0.0 {
        0
    } else if u <= 0.0 && v > 0.0 {
        1
    } else if u < 0.0 && v <= 0.0 {
        2
    } else if u >= 0.0 && v < 0.0 {
        3
    } else {
        0
    }
}

pub use crate::math::sigmoid;

/// Scratch space for rollouts of one team size; reused across teams so steady state allocates
/// nothing.
#[derive(Clone, Debug, Default)]
pub struct Rollout {
    state: TeamState,
    inputs: Vec<f32>,
    hidden: Vec<f32>,
    outputs: Vec<f32>,
}

impl Rollout {
    pub fn new() -> Rollout {
        Rollout::default()
    }

    /// Runs a whole rollout of the team with policies `weights` (`n_rovers x n_weights`,
    /// rover-major) and records it into `traj`. `failed[j]` rovers never move.
    pub fn run(&mut self, domain: &Domain, world: &World, weights: &[f32], failed: &[bool], traj: &mut Trajectory) {
        let n = world.n_rovers();
        debug_assert_eq!(weights.len(), n * domain.n_weights());
        debug_assert_eq!(failed.len(), n);
        self.state.reset(world);
        if traj.n_rovers != n || traj.n_states != domain.n_states() {
            *traj = Trajectory::new(n, domain.n_states());
        }
        traj.x[..n].copy_from_slice(&self.state.x);
        traj.y[..n].copy_from_slice(&self.state.y);
        for t in 1..=domain.steps {
            let mut state = std::mem::take(&mut self.state);
            self.step(domain, world, weights, failed, &mut state);
            traj.x[t * n..(t + 1) * n].copy_from_slice(&state.x);
            traj.y[t * n..(t + 1) * n].copy_from_slice(&state.y);
            self.state = state;
        }
    }

    /// One step from `state`: every rover senses the state, then every rover moves.
    pub fn step(&mut self, domain: &Domain, world: &World, weights: &[f32], failed: &[bool], state: &mut TeamState) {
        let n = state.x.len();
        self.inputs.resize(n * N_INPUTS, 0.0);
        self.outputs.resize(n * N_OUTPUTS, 0.0);
        self.hidden.resize(domain.hidden, 0.0);
        sense(world, domain.reward.min_distance, state, &mut self.inputs);
        forward(domain.hidden, weights, &self.inputs, &mut self.hidden, &mut self.outputs);
        apply_motion(domain, failed, &self.outputs, state);
    }
}

/// Sensor inputs of every rover from `state` (SPEC section 1, full observability).
pub fn sense(world: &World, min_distance: f32, state: &TeamState, inputs: &mut [f32]) {
    let n = state.x.len();
    let (px, py, pv) = (&world.poi_x[..], &world.poi_y[..], &world.poi_value[..]);
    for j in 0..n {
        let (xj, yj, cj, sj) = (state.x[j], state.y[j], state.cos[j], state.sin[j]);
        let mut s = [0.0f32; N_INPUTS];
        for p in 0..px.len() {
            let (rx, ry) = (px[p] - xj, py[p] - yj);
            let len = (rx * rx + ry * ry).sqrt().max(min_distance);
            let (u, v) = (rx * cj + ry * sj, ry * cj - rx * sj);
            s[quadrant(u, v)] += pv[p] / len;
        }
        for k in 0..n {
            if k == j {
                continue;
            }
            let (rx, ry) = (state.x[k] - xj, state.y[k] - yj);
            let len = (rx * rx + ry * ry).sqrt().max(min_distance);
            let (u, v) = (rx * cj + ry * sj, ry * cj - rx * sj);
            s[4 + quadrant(u, v)] += 1.0 / len;
        }
        inputs[j * N_INPUTS..(j + 1) * N_INPUTS].copy_from_slice(&s);
    }
}

/// The `8-H-2` policy of every rover: `o = sigmoid(W2 sigmoid(W1 s + b1) + b2)`. Weights are
/// `W1 [H][8]`, `b1 [H]`, `W2 [2][H]`, `b2 [2]` per rover.
pub fn forward(hidden_units: usize, weights: &[f32], inputs: &[f32], hidden: &mut [f32], outputs: &mut [f32]) {
    let nw = 11 * hidden_units + 2;
    let n = inputs.len() / N_INPUTS;
    for j in 0..n {
        let w = &weights[j * nw..(j + 1) * nw];
        let (w1, rest) = w.split_at(hidden_units * N_INPUTS);
        let (b1, rest) = rest.split_at(hidden_units);
        let (w2, b2) = rest.split_at(N_OUTPUTS * hidden_units);
        let s = &inputs[j * N_INPUTS..(j + 1) * N_INPUTS];
        // Explicit left-to-right sums from 0.0: the lane kernel sums in the same order.
        for (k, h) in hidden.iter_mut().enumerate() {
            let mut acc = 0.0f32;
            for i in 0..N_INPUTS {
                acc += w1[k * N_INPUTS + i] * s[i];
            }
            *h = sigmoid(acc + b1[k]);
        }
        for m in 0..N_OUTPUTS {
            let mut acc = 0.0f32;
            for k in 0..hidden_units {
                acc += w2[m * hidden_units + k] * hidden[k];
            }
            outputs[j * N_OUTPUTS + m] = sigmoid(acc + b2[m]);
        }
    }
}

/// Moves every rover that has not failed by its policy output (body frame to world frame).
pub fn apply_motion(domain: &Domain, failed: &[bool], outputs: &[f32], state: &mut TeamState) {
    let reach = 2.0 * domain.max_step;
    for j in 0..state.x.len() {
        if failed[j] {
            continue;
        }
        let dxb = reach * (outputs[j * N_OUTPUTS] - 0.5);
        let dyb = reach * (outputs[j * N_OUTPUTS + 1] - 0.5);
        let (c, s) = (state.cos[j], state.sin[j]);
        let dx = dxb * c - dyb * s;
        let dy = dxb * s + dyb * c;
        state.x[j] += dx;
        state.y[j] += dy;
        let len = (dx * dx + dy * dy).sqrt();
        if len > MIN_TURN_STEP {
            state.cos[j] = dx / len;
            state.sin[j] = dy / len;
        }
        if domain.bounds == WorldBounds::Clamp {
            state.x[j] = state.x[j].clamp(0.0, domain.width);
            state.y[j] = state.y[j].clamp(0.0, domain.height);
        }
    }
}
