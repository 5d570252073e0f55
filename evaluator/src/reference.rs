//! The scalar reference: SPEC sections 1-3 line by line, in `f64`, with no caching, no
//! sparsity and no shortcuts. Used by tests and by `stepstone bench` to check and to measure
//! the fast path; never by the learner.

use stepstone_shared::{DistanceAggregation, Domain, RewardParams, TimeAggregation, WorldBounds};

use crate::world::World;

/// A POI.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Poi {
    pub x: f64,
    pub y: f64,
    pub value: f64,
}

/// `states[t][j] = [x, y]` for `t = 0..=T`.
pub type States = Vec<Vec<[f64; 2]>>;

/// A change to the team for one evaluation of G.
#[derive(Clone, Debug, PartialEq)]
pub enum Counterfactual {
    /// The real team, `G(z)`.
    None,
    /// `G(z_-i)`: rover `i` removed from every state.
    Remove(usize),
    /// `G(z_+nvec,i)`: `nvec[tau]` extra rovers of type `tau` at rover `i`'s position in
    /// every state.
    Add { rover: usize, nvec: Vec<u32> },
}

/// G of eq. 5.5 (generalised, SPEC section 2) on `states` under `change`.
pub fn global(pois: &[Poi], states: &States, types: &[usize], params: &RewardParams, change: &Counterfactual) -> f64 {
    let last = states.len() - 1;
    let counted: Vec<usize> = match params.time_aggregation {
        TimeAggregation::Final => vec![last],
        _ if params.include_initial => (0..=last).collect(),
        _ => (1..=last).collect(),
    };
    let radius = params.observation_radius as f64;
    let d_min = params.min_distance as f64;
    let mut total = 0.0;
    for poi in pois {
        let mut per_state = Vec::new();
        for &t in &counted {
            // Every observer of this POI at state t: (distance, type).
            let mut observers: Vec<(f64, usize)> = Vec::new();
            for (j, p) in states[t].iter().enumerate() {
                if *change == Counterfactual::Remove(j) {
                    continue;
                }
                let distance = ((p[0] - poi.x).powi(2) + (p[1] - poi.y).powi(2)).sqrt();
                if distance < radius {
                    observers.push((distance, types[j]));
                }
            }
            if let Counterfactual::Add { rover, nvec } = change {
                let p = states[t][*rover];
                let distance = ((p[0] - poi.x).powi(2) + (p[1] - poi.y).powi(2)).sqrt();
                if distance < radius {
                    for (tau, &extra) in nvec.iter().enumerate() {
                        for _ in 0..extra {
                            observers.push((distance, tau));
                        }
                    }
                }
            }
            // Observed when every type has enough observers; then V / mean of the clamped
            // distances of the req[tau] closest observers of each type.
            let mut selected = Vec::new();
            let mut observed = true;
            for (tau, &need) in params.requirements.iter().enumerate() {
                let mut of_type: Vec<f64> = observers.iter().filter(|o| o.1 == tau).map(|o| o.0).collect();
                of_type.sort_by(f64::total_cmp);
                if of_type.len() < need as usize {
                    observed = false;
                    break;
                }
                selected.extend(of_type[..need as usize].iter().map(|&d| d.max(d_min)));
            }
            let value = if observed {
                let sum: f64 = selected.iter().sum();
                match params.distance_aggregation {
                    DistanceAggregation::Mean => poi.value / (sum / selected.len() as f64),
                    DistanceAggregation::Sum => poi.value / sum,
                }
            } else {
                0.0
            };
            per_state.push(value);
        }
        total += match params.time_aggregation {
            TimeAggregation::Max => per_state.iter().copied().fold(0.0, f64::max),
            TimeAggregation::Final | TimeAggregation::Sum => per_state.iter().sum(),
        };
    }
    total
}

/// One rover's rewards as the reference computes them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rewards {
    pub g: f64,
    pub d: f64,
    pub dpp: f64,
    pub c: u32,
}

/// `D_i = G(z) - G(z_-i)`.
pub fn difference(pois: &[Poi], states: &States, types: &[usize], params: &RewardParams, i: usize) -> f64 {
    global(pois, states, types, params, &Counterfactual::None)
        - global(pois, states, types, params, &Counterfactual::Remove(i))
}

/// `Dpp^nvec_i = (G(z_+nvec,i) - G(z)) / |nvec|`.
pub fn dpp_n(pois: &[Poi], states: &States, types: &[usize], params: &RewardParams, i: usize, nvec: &[u32]) -> f64 {
    let n: u32 = nvec.iter().sum();
    let added = global(pois, states, types, params, &Counterfactual::Add { rover: i, nvec: nvec.to_vec() });
    (added - global(pois, states, types, params, &Counterfactual::None)) / n as f64
}

/// Algorithm 3 (homogeneous: one type in the requirements) or Algorithm 4 (heterogeneous) for
/// rover `i`.
pub fn rewards(pois: &[Poi], states: &States, types: &[usize], params: &RewardParams, i: usize) -> Rewards {
    let g = global(pois, states, types, params, &Counterfactual::None);
    let d = difference(pois, states, types, params, i);
    let n_rovers = types.len();
    let n_types = params.requirements.len();
    if n_rovers == 1 {
        return Rewards { g, d, dpp: d, c: 0 };
    }
    let (dpp, c) = if n_types == 1 {
        // Algorithm 3.
        let full = dpp_n(pois, states, types, params, i, &[(n_rovers - 1) as u32]);
        if full <= d {
            (d, 0)
        } else {
            let mut found = None;
            for n in 1..n_rovers {
                let value = dpp_n(pois, states, types, params, i, &[n as u32]);
                if value > d {
                    found = Some((value, n as u32));
                    break;
                }
            }
            found.unwrap_or((d, (n_rovers - 1) as u32))
        }
    } else {
        // Algorithm 4: `full` is the team's composition minus rover i.
        let mut full = vec![0u32; n_types];
        for (j, &tau) in types.iter().enumerate() {
            if j != i {
                full[tau] += 1;
            }
        }
        if dpp_n(pois, states, types, params, i, &full) <= d {
            (d, 0)
        } else {
            let mut nvec = vec![0u32; n_types];
            let mut c = 0u32;
            'sweep: loop {
                for tau in 0..n_types {
                    nvec[tau] += 1;
                    c += 1;
                    let value = dpp_n(pois, states, types, params, i, &nvec);
                    if value > d {
                        break 'sweep (value, c);
                    }
                    if c as usize == n_rovers - 1 {
                        break 'sweep (d, c);
                    }
                }
            }
        }
    };
    Rewards { g, d, dpp, c }
}

/// A rover's state in the reference rollout: position and heading angle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RoverState {
    pub x: f64,
    pub y: f64,
    pub theta: f64,
}

/// The start states of `world`.
pub fn start(world: &World) -> Vec<RoverState> {
    (0..world.n_rovers())
        .map(|j| RoverState {
            x: world.start_x[j] as f64,
            y: world.start_y[j] as f64,
            theta: world.start_heading[j] as f64,
        })
        .collect()
}

/// Sensor inputs of rover `j` (SPEC section 1).
pub fn sense(world: &World, d_min: f64, rovers: &[RoverState], j: usize) -> [f64; 8] {
    let me = rovers[j];
    let mut s = [0.0; 8];
    let quadrant_of = |rx: f64, ry: f64| {
        let u = rx * me.theta.cos() + ry * me.theta.sin();
        let v = -rx * me.theta.sin() + ry * me.theta.cos();
        // The angle of (u, v) counter-clockwise from the heading, by quadrant; r = 0 is q0.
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
    };
    for p in 0..world.n_pois() {
        let (rx, ry) = (world.poi_x[p] as f64 - me.x, world.poi_y[p] as f64 - me.y);
        let l = (rx * rx + ry * ry).sqrt().max(d_min);
        s[quadrant_of(rx, ry)] += world.poi_value[p] as f64 / l;
    }
    for (k, other) in rovers.iter().enumerate() {
        if k == j {
            continue;
        }
        let (rx, ry) = (other.x - me.x, other.y - me.y);
        let l = (rx * rx + ry * ry).sqrt().max(d_min);
        s[4 + quadrant_of(rx, ry)] += 1.0 / l;
    }
    s
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// The policy `o = sigmoid(W2 sigmoid(W1 s + b1) + b2)` with flat weights
/// `W1 [H][8], b1 [H], W2 [2][H], b2 [2]`.
pub fn policy(hidden: usize, w: &[f32], s: &[f64; 8]) -> [f64; 2] {
    let w1 = |k: usize, i: usize| w[k * 8 + i] as f64;
    let b1 = |k: usize| w[8 * hidden + k] as f64;
    let w2 = |m: usize, k: usize| w[9 * hidden + m * hidden + k] as f64;
    let b2 = |m: usize| w[11 * hidden + m] as f64;
    let h: Vec<f64> = (0..hidden).map(|k| sigmoid((0..8).map(|i| w1(k, i) * s[i]).sum::<f64>() + b1(k))).collect();
    [0, 1].map(|m| sigmoid((0..hidden).map(|k| w2(m, k) * h[k]).sum::<f64>() + b2(m)))
}

/// One step: all rovers sense the current state, then all move.
pub fn step(domain: &Domain, world: &World, weights: &[f32], failed: &[bool], rovers: &mut [RoverState]) {
    let nw = domain.n_weights();
    let d_min = domain.reward.min_distance as f64;
    let outputs: Vec<[f64; 2]> = (0..rovers.len())
        .map(|j| policy(domain.hidden, &weights[j * nw..(j + 1) * nw], &sense(world, d_min, rovers, j)))
        .collect();
    let d = 2.0 * domain.max_step as f64;
    for (j, rover) in rovers.iter_mut().enumerate() {
        if failed[j] {
            continue;
        }
        let (dxb, dyb) = (d * (outputs[j][0] - 0.5), d * (outputs[j][1] - 0.5));
        let dx = dxb * rover.theta.cos() - dyb * rover.theta.sin();
        let dy = dxb * rover.theta.sin() + dyb * rover.theta.cos();
        rover.x += dx;
        rover.y += dy;
        if (dx * dx + dy * dy).sqrt() > 1e-6 {
            rover.theta = dy.atan2(dx);
        }
        if domain.bounds == WorldBounds::Clamp {
            rover.x = rover.x.clamp(0.0, domain.width as f64);
            rover.y = rover.y.clamp(0.0, domain.height as f64);
        }
    }
}

/// A whole rollout: the positions at `t = 0..=T`.
pub fn rollout(domain: &Domain, world: &World, weights: &[f32], failed: &[bool]) -> States {
    let mut rovers = start(world);
    let mut states = vec![rovers.iter().map(|r| [r.x, r.y]).collect::<Vec<_>>()];
    for _ in 0..domain.steps {
        step(domain, world, weights, failed, &mut rovers);
        states.push(rovers.iter().map(|r| [r.x, r.y]).collect());
    }
    states
}

/// The POIs of `world` in reference form.
pub fn pois_of(world: &World) -> Vec<Poi> {
    (0..world.n_pois())
        .map(|p| Poi { x: world.poi_x[p] as f64, y: world.poi_y[p] as f64, value: world.poi_value[p] as f64 })
        .collect()
}
