//! The cooperatively coupled stateless rover domain (SPEC section 4) and its Monte Carlo
//! learners (Algorithm 1).
//!
//! Every reward changes only the POI the agent picked, so counterfactuals are computed from
//! that POI's value alone: `D_i = V(k) - V(k - 1)` and `Dpp^n_i = (V(k + n) - V(k)) / n`,
//! which equal `G(z) - G(z_-i)` and `(G(z_+n,i) - G(z)) / n` term for term.

use rand::RngExt;
use stepstone_shared::RewardKind;
use stepstone_shared::rng::{Stream, stream_rng};

/// The value of one POI as a function of the agents on it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Objective {
    /// `v` if `k >= C`, else 0.
    Step,
    /// `v min(k, C) / C`.
    Linear,
    /// `v (3x^2 - 2x^3)`, `x = min(k, C) / C`.
    Smooth,
}

/// The stateless domain and its learner's parameters.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StatelessParams {
    pub agents: u32,
    pub pois: u32,
    /// `v`, the value of every POI.
    pub value: f64,
    pub objective: Objective,
    /// Threshold `C`.
    pub coupling: u32,
    pub episodes: u32,
    pub epsilon: f64,
    pub alpha: f64,
}

impl Default for StatelessParams {
    fn default() -> Self {
        StatelessParams {
            agents: 40,
            pois: 25,
            value: 1.0,
            objective: Objective::Step,
            coupling: 6,
            episodes: 3000,
            epsilon: 0.1,
            alpha: 0.1,
        }
    }
}

impl StatelessParams {
    /// `V_n(k)` for one POI.
    pub fn poi_value(&self, k: u32) -> f64 {
        let c = self.coupling;
        let x = k.min(c) as f64 / c as f64;
        match self.objective {
            Objective::Step => {
                if k >= c {
                    self.value
                } else {
                    0.0
                }
            }
            Objective::Linear => self.value * x,
            Objective::Smooth => self.value * (3.0 * x * x - 2.0 * x * x * x),
        }
    }

    /// `G = sum_n V_n(k_n)`.
    pub fn global(&self, counts: &[u32]) -> f64 {
        counts.iter().map(|&k| self.poi_value(k)).sum()
    }

    /// The best achievable G: dynamic programming over POIs of how many agents each gets.
    ///
    /// A POI is given at most `C` agents: `V_n` is the same from `C` on and never falls, so
    /// capping every count at `C` loses nothing, and the agents left over (with fewer than
    /// all placed) could join a POI without lowering G. The best of "at most `N` agents" is
    /// then the best of "exactly `N`", and the same number: every capped placement sums the
    /// same values in the same POI order as the placement it came from, and rounding is
    /// monotone. `O(P N min(C, N))` steps ([`StatelessParams::optimum_steps`]) where
    /// counts up to `N` took `O(P N^2)`: minutes, not hours, for thousands of agents.
    pub fn optimum(&self) -> f64 {
        let n = self.agents as usize;
        let cap = (self.coupling as usize).min(n);
        // best[a] = best G of the POIs seen so far using exactly `a` agents (each at most `cap`).
        let mut best = vec![f64::NEG_INFINITY; n + 1];
        let mut next = best.clone();
        best[0] = 0.0;
        let values: Vec<f64> = (0..=cap).map(|k| self.poi_value(k as u32)).collect();
        for _ in 0..self.pois {
            next.fill(f64::NEG_INFINITY);
            for (used, &b) in best.iter().enumerate() {
                if b == f64::NEG_INFINITY {
                    continue;
                }
                for (k, &value) in values.iter().enumerate().take(n - used + 1) {
                    let v = b + value;
                    if v > next[used + k] {
                        next[used + k] = v;
                    }
                }
            }
            std::mem::swap(&mut best, &mut next);
        }
        best.iter().copied().fold(f64::NEG_INFINITY, f64::max)
    }

    /// The inner steps of [`StatelessParams::optimum`] (at most): `P (N + 1) (min(C, N) + 1)`.
    pub fn optimum_steps(&self) -> u64 {
        let n = u64::from(self.agents);
        u64::from(self.pois) * (n + 1) * (u64::from(self.coupling).min(n) + 1)
    }
}

/// One agent's reward for its pick, `(reward, c_i)`, by Algorithm 3 where `kind` is D++.
pub fn agent_reward(params: &StatelessParams, kind: RewardKind, g: f64, k: u32) -> (f64, u32) {
    let v = params.poi_value(k);
    let d = v - params.poi_value(k - 1);
    match kind {
        RewardKind::G => (g, 0),
        RewardKind::D => (d, 0),
        RewardKind::Dpp => {
            let n_agents = params.agents;
            if n_agents == 1 {
                return (d, 0);
            }
            let dpp = |n: u32| (params.poi_value(k + n) - v) / n as f64;
            if dpp(n_agents - 1) <= d {
                return (d, 0);
            }
            for n in 1..n_agents {
                let value = dpp(n);
                if value > d {
                    return (value, n);
                }
            }
            (d, n_agents - 1)
        }
    }
}

/// What one episode reports.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeStats {
    pub episode: u32,
    pub calls_to_g: u64,
    /// G of the greedy joint action over the best achievable G.
    pub performance: f64,
    pub mean_c: Option<f64>,
}

/// A Monte Carlo learning trial.
pub struct StatelessTrial<'a> {
    params: &'a StatelessParams,
    kind: RewardKind,
    /// `agents x pois` action values.
    pub q: Vec<f64>,
    rng: stepstone_shared::rng::StreamRng,
    /// Breaks ties of the greedy joint action that performance is measured on; a stream of
    /// its own, so measuring never changes what is learned.
    measure_rng: stepstone_shared::rng::StreamRng,
    optimum: f64,
    actions: Vec<u32>,
    counts: Vec<u32>,
    calls_to_g: u64,
    episode: u32,
}

impl<'a> StatelessTrial<'a> {
    pub fn new(params: &'a StatelessParams, kind: RewardKind, seed: u64) -> StatelessTrial<'a> {
        StatelessTrial {
            params,
            kind,
            q: vec![0.0; params.agents as usize * params.pois as usize],
            rng: stream_rng(seed, Stream::Exploration, 0),
            measure_rng: stream_rng(seed, Stream::Exploration, 1),
            optimum: params.optimum(),
            actions: vec![0; params.agents as usize],
            counts: vec![0; params.pois as usize],
            calls_to_g: 0,
            episode: 0,
        }
    }

    /// An action of highest value for agent `i`, ties broken uniformly at random with `rng`.
    fn best_action(q: &[f64], rng: &mut impl rand::Rng) -> usize {
        let top = q.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let ties = q.iter().filter(|&&v| v == top).count();
        let pick = rng.random_range(0..ties);
        q.iter().enumerate().filter(|(_, v)| **v == top).nth(pick).map_or(0, |(a, _)| a)
    }

    /// One episode: every agent picks epsilon-greedily (ties at random), is rewarded, learns.
    pub fn step(&mut self) -> EpisodeStats {
        let p = self.params.pois as usize;
        self.counts.iter_mut().for_each(|c| *c = 0);
        for i in 0..self.params.agents as usize {
            let a = if self.rng.random::<f64>() < self.params.epsilon {
                self.rng.random_range(0..p)
            } else {
                Self::best_action(&self.q[i * p..(i + 1) * p], &mut self.rng)
            };
            self.actions[i] = a as u32;
            self.counts[a] += 1;
        }
        let g = self.params.global(&self.counts);
        let mut c_sum = 0u64;
        for i in 0..self.params.agents as usize {
            let a = self.actions[i] as usize;
            let (reward, c) = agent_reward(self.params, self.kind, g, self.counts[a]);
            c_sum += c as u64;
            self.calls_to_g += self.kind.logical_g_calls(c) as u64;
            let q = &mut self.q[i * p + a];
            *q += self.params.alpha * (reward - *q);
        }
        self.counts.iter_mut().for_each(|c| *c = 0);
        for i in 0..self.params.agents as usize {
            self.counts[Self::best_action(&self.q[i * p..(i + 1) * p], &mut self.measure_rng)] += 1;
        }
        let stats = EpisodeStats {
            episode: self.episode,
            calls_to_g: self.calls_to_g,
            performance: self.params.global(&self.counts) / self.optimum,
            mean_c: (self.kind == RewardKind::Dpp).then(|| c_sum as f64 / self.params.agents as f64),
        };
        self.episode += 1;
        stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every way to place `agents` agents on `pois` POIs (counts only).
    fn brute_force(params: &StatelessParams) -> f64 {
        fn go(params: &StatelessParams, left: u32, pois_left: u32, acc: f64) -> f64 {
            if pois_left == 1 {
                return acc + params.poi_value(left);
            }
            (0..=left).map(|k| go(params, left - k, pois_left - 1, acc + params.poi_value(k))).fold(f64::MIN, f64::max)
        }
        go(params, params.agents, params.pois, 0.0)
    }

    /// The dynamic programming the optimum had before its counts were capped at `C` (counts up
    /// to `N` on every POI, exactly `N` agents placed).
    fn uncapped_optimum(params: &StatelessParams) -> f64 {
        let n = params.agents as usize;
        let mut best = vec![f64::NEG_INFINITY; n + 1];
        best[0] = 0.0;
        for _ in 0..params.pois {
            let mut next = vec![f64::NEG_INFINITY; n + 1];
            for (used, &b) in best.iter().enumerate() {
                if b == f64::NEG_INFINITY {
                    continue;
                }
                for k in 0..=n - used {
                    let v = b + params.poi_value(k as u32);
                    if v > next[used + k] {
                        next[used + k] = v;
                    }
                }
            }
            best = next;
        }
        best[n]
    }

    /// Capping the counts at `C` changes no bit of the optimum (so no committed curve, which
    /// divides by it): values that do not add exactly, every objective, couplings above and
    /// below the agents and POIs.
    #[test]
    fn the_capped_optimum_is_the_uncapped_one_bit_for_bit() {
        for objective in [Objective::Step, Objective::Linear, Objective::Smooth] {
            for value in [1.0, 0.1, 0.7, 3.3] {
                for agents in [1, 2, 5, 12, 40, 61] {
                    for pois in [1, 2, 3, 7, 25] {
                        for coupling in [1, 2, 3, 6, 10, 41, 70] {
                            let p = StatelessParams {
                                agents,
                                pois,
                                coupling,
                                objective,
                                value,
                                ..StatelessParams::default()
                            };
                            assert_eq!(p.optimum().to_bits(), uncapped_optimum(&p).to_bits(), "{p:?}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn optimum_matches_brute_force() {
        for objective in [Objective::Step, Objective::Linear, Objective::Smooth] {
            for agents in 1..=9 {
                for pois in 1..=4 {
                    for coupling in 1..=5 {
                        let p = StatelessParams { agents, pois, coupling, objective, ..StatelessParams::default() };
                        assert!((p.optimum() - brute_force(&p)).abs() < 1e-12, "{p:?}");
                    }
                }
            }
        }
        let thesis = StatelessParams::default();
        assert_eq!(thesis.optimum(), 6.0);
    }

    #[test]
    fn rewards_follow_algorithm_3() {
        let p = StatelessParams { coupling: 3, ..StatelessParams::default() };
        // Alone on a POI that needs 3: D = 0, D++^1 = 0, D++^2 = 1/2.
        assert_eq!(agent_reward(&p, RewardKind::D, 0.0, 1), (0.0, 0));
        assert_eq!(agent_reward(&p, RewardKind::Dpp, 0.0, 1), (0.5, 2));
        // Third of three: D = 1 and no partner helps more.
        assert_eq!(agent_reward(&p, RewardKind::Dpp, 0.0, 3), (1.0, 0));
        // Fourth of four: D = 0, no partner helps: c = 0.
        assert_eq!(agent_reward(&p, RewardKind::Dpp, 0.0, 4), (0.0, 0));
        assert_eq!(agent_reward(&p, RewardKind::G, 2.0, 4), (2.0, 0));
    }
}
