//! What an evaluation returns for one agent.

use bytemuck::{Pod, Zeroable};
use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

/// Which reward an evaluation is asked for. Each kind includes the ones before it: `D` also
/// computes `G`, `Dpp` also computes `D` (Algorithm 3 compares with `D`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum RewardKind {
    /// The global reward `G`, the same for every agent.
    G,
    /// The difference reward `D_i = G(z) - G(z_-i)`.
    D,
    /// D++ (Algorithm 3, or Algorithm 4 for heterogeneous requirements).
    Dpp,
}

impl RewardKind {
    /// All kinds, in the order used for reports.
    pub const ALL: [RewardKind; 3] = [RewardKind::G, RewardKind::D, RewardKind::Dpp];

    /// The name used in configs, CSV files and JSON (`G`, `D`, `Dpp`).
    pub fn name(self) -> &'static str {
        match self {
            RewardKind::G => "G",
            RewardKind::D => "D",
            RewardKind::Dpp => "Dpp",
        }
    }

    /// The code used on the wire (`BatchHeader::reward_kind`).
    pub fn code(self) -> u32 {
        match self {
            RewardKind::G => 0,
            RewardKind::D => 1,
            RewardKind::Dpp => 2,
        }
    }

    /// The kind of a wire code.
    pub fn from_code(code: u32) -> Option<RewardKind> {
        RewardKind::ALL.into_iter().find(|k| k.code() == code)
    }

    /// Parses a name as written by [`RewardKind::name`].
    pub fn from_name(name: &str) -> Option<RewardKind> {
        RewardKind::ALL.into_iter().find(|kind| kind.name() == name)
    }

    /// The logical number of calls to G that a learner of this kind spends on one agent in one
    /// team evaluation (SPEC section 3, Table 3.1), given that agent's `c_i`.
    pub fn logical_g_calls(self, c: u32) -> u32 {
        match self {
            RewardKind::G => 1,
            RewardKind::D => 2,
            RewardKind::Dpp => c + 3,
        }
    }
}

/// The rewards of one agent in one team evaluation.
///
/// `#[repr(C)]` and `Pod` because result blocks are written straight into shared memory.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable, ZeroCopySend)]
#[type_name("stepstone.AgentOutcome.v1")]
pub struct AgentOutcome {
    /// The team's global reward `G(z)`.
    pub g: f32,
    /// `D_i`; 0 when only `G` was asked for.
    pub d: f32,
    /// The D++ reward of Algorithm 3/4; 0 unless D++ was asked for.
    pub dpp: f32,
    /// `c_i`, the counterfactual partners D++ settled on; 0 unless D++ was asked for.
    pub c: u32,
    /// Logical calls to G for the requested kind: 1, 2 or `c_i + 3`.
    pub g_calls: u32,
    /// Full G evaluations this implementation really computed for this agent, including the
    /// shared `G(z)` (counted for every agent so that the per-agent numbers compare with
    /// `g_calls`).
    pub g_computed: u32,
}

impl AgentOutcome {
    /// This agent's fitness under `kind`.
    pub fn reward(&self, kind: RewardKind) -> f32 {
        match kind {
            RewardKind::G => self.g,
            RewardKind::D => self.d,
            RewardKind::Dpp => self.dpp,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_wire_codes_go_both_ways() {
        let names: Vec<&str> = RewardKind::ALL.iter().map(|k| k.name()).collect();
        assert_eq!(names, ["G", "D", "Dpp"]);
        // The codes are on the wire: other processes (and the Python client) rely on them.
        let codes: Vec<u32> = RewardKind::ALL.iter().map(|k| k.code()).collect();
        assert_eq!(codes, [0, 1, 2]);
        for kind in RewardKind::ALL {
            assert_eq!(RewardKind::from_code(kind.code()), Some(kind));
            assert_eq!(RewardKind::from_name(kind.name()), Some(kind));
        }
        assert_eq!(RewardKind::from_code(3), None);
        assert_eq!(RewardKind::from_name("dpp"), None);
        assert_eq!(RewardKind::from_name(""), None);
    }

    /// SPEC section 3: G one call, D two, D++ `c_i + 3`.
    #[test]
    fn logical_calls_to_g_are_the_specs() {
        for c in [0, 1, 2, 7] {
            assert_eq!(RewardKind::G.logical_g_calls(c), 1);
            assert_eq!(RewardKind::D.logical_g_calls(c), 2);
            assert_eq!(RewardKind::Dpp.logical_g_calls(c), c + 3);
        }
    }

    #[test]
    fn the_reward_of_each_kind() {
        let o = AgentOutcome { g: 1.5, d: -0.25, dpp: 2.0, c: 1, g_calls: 4, g_computed: 3 };
        assert_eq!([RewardKind::G, RewardKind::D, RewardKind::Dpp].map(|k| o.reward(k)), [1.5, -0.25, 2.0]);
    }
}
