//! Helpers shared by the evaluator's integration tests.
#![allow(dead_code)]

use stepstone_evaluator::reference::{self, Poi};
use stepstone_evaluator::{PoiView, RewardEngine, Trajectory};
use stepstone_shared::{AgentOutcome, RewardKind, RewardParams};

/// A reward case: POIs `(x, y, value)`, `states[t][j]`, rover types, parameters.
#[derive(Clone, Debug)]
pub struct Case {
    pub pois: Vec<(f32, f32, f32)>,
    pub states: Vec<Vec<[f32; 2]>>,
    pub types: Vec<u8>,
    pub params: RewardParams,
}

impl Case {
    pub fn fast(&self, kind: RewardKind) -> (f32, Vec<AgentOutcome>) {
        self.fast_with(RewardEngine::new(), kind)
    }

    /// [`Case::fast`] with the engine's general path only.
    pub fn general(&self, kind: RewardKind) -> (f32, Vec<AgentOutcome>) {
        self.fast_with(RewardEngine::general_only(), kind)
    }

    fn fast_with(&self, mut engine: RewardEngine, kind: RewardKind) -> (f32, Vec<AgentOutcome>) {
        let x: Vec<f32> = self.pois.iter().map(|p| p.0).collect();
        let y: Vec<f32> = self.pois.iter().map(|p| p.1).collect();
        let value: Vec<f32> = self.pois.iter().map(|p| p.2).collect();
        let traj = Trajectory::from_states(&self.states);
        let mut out = vec![AgentOutcome::default(); self.types.len()];
        let g = engine.score(PoiView { x: &x, y: &y, value: &value }, &traj, &self.types, &self.params, kind, &mut out);
        (g, out)
    }

    /// Whether Algorithm 3/4's decision for rover `i` is a tie in the reference: one of the
    /// `D++^nvec` it compares with `D` (the full team's, then the sweep's) is within `tol` of
    /// `D`. There the strict `>` is decided by rounding, and `f32` and `f64` may differ.
    pub fn decided_by_a_tie(&self, i: usize, d: f64, tol: f64) -> bool {
        let pois: Vec<Poi> =
            self.pois.iter().map(|p| Poi { x: p.0 as f64, y: p.1 as f64, value: p.2 as f64 }).collect();
        let states: reference::States =
            self.states.iter().map(|s| s.iter().map(|p| [p[0] as f64, p[1] as f64]).collect()).collect();
        let types: Vec<usize> = self.types.iter().map(|&t| t as usize).collect();
        let n_types = self.params.requirements.len();
        let near = |nvec: &[u32]| (reference::dpp_n(&pois, &states, &types, &self.params, i, nvec) - d).abs() <= tol;
        let mut full = vec![0u32; n_types];
        for (j, &tau) in types.iter().enumerate() {
            if j != i {
                full[tau] += 1;
            }
        }
        if types.len() < 2 {
            return false;
        }
        if near(&full) {
            return true;
        }
        let mut nvec = vec![0u32; n_types];
        for c in 1..types.len() {
            nvec[(c - 1) % n_types] += 1;
            if near(&nvec) {
                return true;
            }
        }
        false
    }

    pub fn reference(&self) -> Vec<reference::Rewards> {
        let pois: Vec<Poi> =
            self.pois.iter().map(|p| Poi { x: p.0 as f64, y: p.1 as f64, value: p.2 as f64 }).collect();
        let states: reference::States =
            self.states.iter().map(|s| s.iter().map(|p| [p[0] as f64, p[1] as f64]).collect()).collect();
        let types: Vec<usize> = self.types.iter().map(|&t| t as usize).collect();
        (0..self.types.len()).map(|i| reference::rewards(&pois, &states, &types, &self.params, i)).collect()
    }
}

/// `|fast - reference| <= 1e-5 * max(1, |scale|)`.
pub fn close(fast: f32, reference: f64, scale: f64) -> bool {
    (fast as f64 - reference).abs() <= 1e-5 * scale.abs().max(1.0)
}
