//! The continuous rover domain and its rewards.
//!
//! - [`world`]: POIs and start states drawn from a trial seed.
//! - [`rollout`]: sensing, policy forward and motion of a team, struct-of-arrays, `f32`.
//! - [`kernel`]: the same rollout for 16 teams at once, one per SIMD lane, bit-identical.
//! - [`math`]: `exp` and `sigmoid` from correctly rounded operations only.
//! - [`reward`]: G, D and D++ (Algorithms 3 and 4) on a recorded trajectory, the fast path.
//! - [`evaluate`]: the batched [`Evaluator`] the learner and the evaluator process call.
//! - [`reference`](mod@reference): the plain `f64` reference that follows SPEC.md line by line, for tests
//!   and benchmarks only.
//!
//! **Architecture Invariant:** nothing in this crate draws a random number except
//! [`World::generate`], from the trial seed's world stream.

pub mod evaluate;
pub mod kernel;
pub mod lanemath;
pub mod math;
pub mod reference;
pub mod reward;
pub mod rollout;
pub mod server;
pub mod trajectory;
pub mod world;

pub use evaluate::{Batch, BatchError, Checked, Evaluator, Scratch, first_non_finite};
pub use kernel::Kernel;
pub use reward::{PoiView, RewardEngine};
pub use trajectory::Trajectory;
pub use world::World;
