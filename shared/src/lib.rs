//! Types that every stepstone process agrees on.
//!
//! Only this crate defines types that cross a process or file boundary: the domain config
//! (TOML), the reward parameters, the per-agent outcome record and the seed streams. The
//! evaluator and the learner both depend on it; it depends on neither.

pub mod config;
pub mod futex;
pub mod outcome;
pub mod rng;
pub mod score;
pub mod wire;

pub use config::{
    ConfigError, DistanceAggregation, Domain, DomainConfig, PoiValues, RewardParams, TimeAggregation, WorldBounds,
};
pub use outcome::{AgentOutcome, RewardKind};
