//! The batched evaluator: a world and a domain, checked once; then batches of teams in,
//! per-agent rewards out. Evaluation is a pure function of (world, weights, failures, kind).

use stepstone_shared::{AgentOutcome, Domain, RewardKind};

use crate::kernel::{Kernel, LANES, LaneRollout};
use crate::reward::{LaneScorer, PoiView, RewardEngine, counted_states};
use crate::rollout::Rollout;
use crate::trajectory::Trajectory;
use crate::world::World;

/// A batch of teams to evaluate in one world.
#[derive(Clone, Copy, Debug)]
pub struct Batch<'a> {
    /// `teams x n_rovers x n_weights`, team-major then rover-major.
    pub weights: &'a [f32],
    /// Rovers that have failed (never move), one flag per rover; the same for every team.
    pub failed: &'a [bool],
    pub kind: RewardKind,
}

/// A batch [`Evaluator::check`] accepted.
#[derive(Clone, Copy, Debug)]
pub struct Checked<'a> {
    batch: Batch<'a>,
    teams: usize,
    out_len: usize,
}

impl Checked<'_> {
    /// Teams in the batch.
    pub fn teams(&self) -> usize {
        self.teams
    }
}

/// The index of the first NaN or infinity in `values`. Scans in blocks the compiler
/// vectorises (a short-circuiting search does not, and cost about 8% of a G evaluation's
/// instructions); only a block that has one is searched again to name it.
pub fn first_non_finite(values: &[f32]) -> Option<usize> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: AVX-512F checked just above.
        return unsafe { first_non_finite_avx512(values) };
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 checked just above.
        return unsafe { first_non_finite_avx2(values) };
    }
    first_non_finite_in_blocks(values)
}

/// [`first_non_finite`] compiled for AVX2: eight lanes a step instead of SSE2's four (what
/// [`Evaluator::check`] and the scalar kernel scan with; the lane kernels check on the way).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn first_non_finite_avx2(values: &[f32]) -> Option<usize> {
    first_non_finite_in_blocks(values)
}

/// [`first_non_finite`] compiled for AVX-512: sixteen lanes a step (a batch of 30 standard
/// teams, 36,360 numbers, in about 3.0 us against AVX2's 4.5-6 us here).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn first_non_finite_avx512(values: &[f32]) -> Option<usize> {
    first_non_finite_in_blocks(values)
}

#[inline(always)]
fn first_non_finite_in_blocks(values: &[f32]) -> Option<usize> {
    const BLOCK: usize = 256;
    values.chunks(BLOCK).enumerate().find_map(|(b, block)| {
        let all_finite = block.iter().fold(true, |ok, w| ok & (w.to_bits() & 0x7f80_0000 != 0x7f80_0000));
        if all_finite { None } else { block.iter().position(|w| !w.is_finite()).map(|k| b * BLOCK + k) }
    })
}

/// Why a batch cannot be evaluated. Checked before any work starts.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum BatchError {
    /// The weight block is not a whole number of teams.
    #[error("weights: {len} numbers is not a multiple of {per_team} (rovers x weights per policy)")]
    RaggedWeights { len: usize, per_team: usize },
    /// `failed` does not have one flag per rover.
    #[error("failed: {len} flags for a team of {n_rovers}")]
    FailedMask { len: usize, n_rovers: usize },
    /// A weight is NaN or infinite.
    #[error("weights: team {team}, rover {rover}, weight {weight} is not finite")]
    NonFinite { team: usize, rover: usize, weight: usize },
    /// `out` does not have one slot per agent.
    #[error("out: {len} slots for {agents} agents")]
    OutputSize { len: usize, agents: usize },
}

impl BatchError {
    /// [`BatchError::NonFinite`] of number `k` of a team-major weight block of `domain`.
    pub fn non_finite(k: usize, domain: &Domain) -> BatchError {
        let nw = domain.n_weights();
        let per_team = domain.n_rovers() * nw;
        BatchError::NonFinite { team: k / per_team, rover: (k % per_team) / nw, weight: k % nw }
    }
}

/// The buffers an [`Evaluator`] works in: rollout states, lane rows, reward slots, the last
/// trajectory. Nothing in them outlives a call but what is recomputed from its key (the
/// weight places of a team shape, the radius's threshold), so one scratch serves evaluators
/// of any worlds and domains in turn ([`Evaluator::evaluate_in`]) with the same bits: an
/// evaluator process keeps one for all the worlds it holds, not one per world.
#[derive(Clone, Debug, Default)]
pub struct Scratch {
    rollout: Rollout,
    lanes: LaneRollout,
    rewards: RewardEngine,
    /// The lane path of the rewards, for the settings it handles ([`LaneScorer::handles`]).
    lane_rewards: LaneScorer,
    trajectory: Trajectory,
    /// The lane of the lane kernel's last run that [`Evaluator::trajectory`] still has to copy
    /// into `trajectory` (taken when asked for, not after every batch).
    trajectory_lane: Option<usize>,
}

impl Scratch {
    /// An empty scratch: its buffers grow at their first use.
    pub fn new() -> Scratch {
        Scratch::default()
    }
}

/// Evaluates teams in one world. Cheap to clone; threads can also share one, each evaluating
/// in a [`Scratch`] of its own ([`Evaluator::evaluate_in`]).
#[derive(Clone, Debug)]
pub struct Evaluator {
    domain: Domain,
    world: World,
    kernel: Kernel,
    /// Its own buffers; [`Evaluator::evaluate_in`] works in a caller's instead.
    s: Scratch,
}

impl Evaluator {
    /// An evaluator of `domain` in `world` (which must have been drawn for `domain`).
    pub fn new(domain: &Domain, world: World) -> Evaluator {
        assert_eq!(world.n_rovers(), domain.n_rovers(), "world drawn for another domain");
        assert_eq!(world.n_pois(), domain.n_pois, "world drawn for another domain");
        Evaluator {
            domain: domain.clone(),
            world,
            kernel: Kernel::best(),
            s: Scratch { trajectory: Trajectory::new(domain.n_rovers(), domain.n_states()), ..Scratch::default() },
        }
    }

    /// At least how many bytes an evaluator of `domain` running `kernel` allocates: its
    /// largest buffers. They grow with states x rovers (the trajectories), and with the
    /// square of the team on the lane kernels (the rover-pair table) or with states x POIs
    /// on the scalar one (the reward engine's closest observers per POI and state). A lower
    /// bound, so that a domain it refuses could not have run.
    pub fn working_bytes(domain: &Domain, kernel: Kernel) -> u64 {
        let (n, states, pois) = (domain.n_rovers() as u64, domain.n_states() as u64, domain.n_pois as u64);
        // The recorded trajectory's x and y (f32).
        let trajectory = 8 * n * states;
        if kernel == Kernel::Scalar {
            // The closest observers' distances and rovers (f32, u32) per POI and state.
            let slots: u64 = domain.reward.requirements.iter().map(|&need| u64::from(need) + 1).sum();
            return trajectory + 8 * pois * states * slots;
        }
        // Lane rows: the rover pairs, the lanes' trajectories (x and y), the packed weights.
        let row = std::mem::size_of::<crate::lanemath::Lanes>().next_multiple_of(64) as u64;
        trajectory + row * (n * n + 2 * states * n + n * domain.n_weights() as u64)
    }

    /// An evaluator of the world drawn for the trial seeded `seed`.
    pub fn for_seed(domain: &Domain, seed: u64) -> Evaluator {
        Evaluator::new(domain, World::generate(domain, seed))
    }

    /// The same evaluator running `kernel`; `None` if this CPU cannot run it. The exact
    /// kernels give the same bits; a fast one gives rollouts within about 1e-6 per step.
    pub fn with_kernel(mut self, kernel: Kernel) -> Option<Evaluator> {
        kernel.available().then(|| {
            self.kernel = kernel;
            self
        })
    }

    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    pub fn domain(&self) -> &Domain {
        &self.domain
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    /// Numbers in one team's weight block.
    pub fn team_len(&self) -> usize {
        self.domain.n_rovers() * self.domain.n_weights()
    }

    /// Checks a batch once, every weight's finiteness included: [`Evaluator::evaluate_checked`]
    /// then evaluates it without checking again. ([`Evaluator::evaluate`] checks the weights
    /// on the way instead, which costs less than this scan.)
    pub fn check<'a>(&self, batch: &Batch<'a>, out_len: usize) -> Result<Checked<'a>, BatchError> {
        let checked = self.check_shape(batch, out_len)?;
        if let Some(k) = first_non_finite(batch.weights) {
            return Err(BatchError::non_finite(k, &self.domain));
        }
        Ok(checked)
    }

    /// [`Evaluator::check`] but for the weights' finiteness: the weight block, the failure
    /// flags and `out` against the domain, nothing read from the weights.
    pub fn check_shape<'a>(&self, batch: &Batch<'a>, out_len: usize) -> Result<Checked<'a>, BatchError> {
        let n = self.domain.n_rovers();
        let per_team = self.team_len();
        if !batch.weights.len().is_multiple_of(per_team) {
            return Err(BatchError::RaggedWeights { len: batch.weights.len(), per_team });
        }
        if batch.failed.len() != n {
            return Err(BatchError::FailedMask { len: batch.failed.len(), n_rovers: n });
        }
        let teams = batch.weights.len() / per_team;
        if out_len != teams * n {
            return Err(BatchError::OutputSize { len: out_len, agents: teams * n });
        }
        Ok(Checked { batch: *batch, teams, out_len })
    }

    /// Evaluates every team of `batch` into `out` (`teams x n_rovers`). The same errors as
    /// [`Evaluator::check`], with the first NaN or infinite weight named; the lane kernels
    /// find one on the way (`out` is then left partly written).
    pub fn evaluate(&mut self, batch: &Batch<'_>, out: &mut [AgentOutcome]) -> Result<(), BatchError> {
        self.with_own(|e, s| e.evaluate_in(s, batch, out))
    }

    /// [`Evaluator::evaluate`] of a batch [`Evaluator::check`] accepted (on this evaluator or
    /// a clone of it), into the `out` it was checked for.
    pub fn evaluate_checked(&mut self, checked: &Checked<'_>, out: &mut [AgentOutcome]) {
        assert_eq!(out.len(), checked.out_len, "evaluate_checked: not the `out` the batch was checked for");
        let finite = self.with_own(|e, s| e.run(s, &checked.batch, out, None));
        debug_assert!(finite.is_ok(), "a checked batch's weights are finite");
    }

    /// [`Evaluator::evaluate`] in `scratch` in place of this evaluator's own buffers: the same
    /// results, bit for bit, and the evaluator is only read, so threads can share it, each
    /// with a scratch of its own. Its own buffers (and so [`Evaluator::trajectory`]) are left
    /// as they were.
    pub fn evaluate_in(
        &self,
        scratch: &mut Scratch,
        batch: &Batch<'_>,
        out: &mut [AgentOutcome],
    ) -> Result<(), BatchError> {
        let checked = self.check_shape(batch, out.len())?;
        self.run(scratch, &checked.batch, out, None)
    }

    /// Like [`Evaluator::evaluate`], and records every team's trajectory into `trajectories`
    /// (one per team, reusing its buffers). The same rewards, bit for bit.
    pub fn evaluate_recording(
        &mut self,
        batch: &Batch<'_>,
        out: &mut [AgentOutcome],
        trajectories: &mut Vec<Trajectory>,
    ) -> Result<(), BatchError> {
        let checked = self.check_shape(batch, out.len())?;
        trajectories.resize_with(checked.teams, Trajectory::default);
        self.with_own(|e, s| e.run(s, batch, out, Some(trajectories)))
    }

    /// `work` with this evaluator read-only and its own scratch (taken out for the call: an
    /// empty scratch allocates nothing).
    fn with_own<R>(&mut self, work: impl FnOnce(&Evaluator, &mut Scratch) -> R) -> R {
        let mut s = std::mem::take(&mut self.s);
        let result = work(self, &mut s);
        self.s = s;
        result
    }

    /// Evaluates a batch of checked shape with this evaluator's kernel; the error of its first
    /// NaN or infinite weight, if it has one.
    fn run(
        &self,
        s: &mut Scratch,
        batch: &Batch<'_>,
        out: &mut [AgentOutcome],
        mut record: Option<&mut [Trajectory]>,
    ) -> Result<(), BatchError> {
        let n = self.domain.n_rovers();
        let team_len = self.team_len();
        if self.kernel == Kernel::Scalar {
            if let Some(k) = first_non_finite(batch.weights) {
                return Err(BatchError::non_finite(k, &self.domain));
            }
            for (t, (weights, agents)) in batch.weights.chunks_exact(team_len).zip(out.chunks_exact_mut(n)).enumerate()
            {
                self.evaluate_team_in(s, weights, batch.failed, batch.kind, agents);
                if let Some(trajectories) = record.as_deref_mut() {
                    trajectories[t].clone_from(&s.trajectory);
                }
            }
            return Ok(());
        }
        let n_counted = counted_states(&self.domain.reward, self.domain.n_states()).len();
        let pois = PoiView { x: &self.world.poi_x, y: &self.world.poi_y, value: &self.world.poi_value };
        let params = &self.domain.reward;
        // Scored in the lanes straight from the trajectories where the lane path handles the
        // setting; otherwise from each lane's observation list. The same bits either way.
        let in_lanes = LaneScorer::handles(params);
        // The widest vectors this CPU has, except for the baseline kernel (the same bits).
        let wide = self.kernel != Kernel::Baseline;
        let mut teams = 0;
        for (g, (weights, agents)) in batch.weights.chunks(LANES * team_len).zip(out.chunks_mut(LANES * n)).enumerate()
        {
            teams = weights.len() / team_len;
            if !s.lanes.run(self.kernel, &self.domain, &self.world, weights, teams, batch.failed) {
                // The groups before were finite: the first bad weight is in this one (where
                // the scan finds it, as the kernel's check and the scan agree).
                let from = g * LANES * team_len;
                let k = first_non_finite(weights).map_or(from, |k| from + k);
                // A rejected group is not rolled out: the lanes still hold the group before
                // (its last team was the last one evaluated), or, for the first group, what
                // `trajectory_lane` already names.
                if g > 0 {
                    s.trajectory_lane = Some(LANES - 1);
                }
                return Err(BatchError::non_finite(k, &self.domain));
            }
            if in_lanes {
                let (xs, ys) = s.lanes.positions();
                s.lane_rewards.score(wide, pois, xs, ys, n, params, batch.kind, teams, agents);
            } else {
                s.lanes.observe(wide, &self.world, params, teams);
                for (lane, team_out) in agents.chunks_exact_mut(n).enumerate() {
                    let observed = s.lanes.observed(lane);
                    let types = &self.world.rover_types;
                    s.rewards.score_observed(pois, n_counted, observed, types, params, batch.kind, team_out);
                }
            }
            if let Some(trajectories) = record.as_deref_mut() {
                for lane in 0..teams {
                    s.lanes.trajectory(lane, &mut trajectories[g * LANES + lane]);
                }
            }
        }
        if teams > 0 {
            // What [`Evaluator::trajectory`] promises: the last team's, copied when asked for.
            s.trajectory_lane = Some(teams - 1);
        }
        Ok(())
    }

    /// Evaluates one team (weights already checked) with the scalar rollout; the trajectory
    /// stays available through [`Evaluator::trajectory`] until the next evaluation.
    pub fn evaluate_team(
        &mut self,
        weights: &[f32],
        failed: &[bool],
        kind: RewardKind,
        out: &mut [AgentOutcome],
    ) -> f32 {
        self.with_own(|e, s| e.evaluate_team_in(s, weights, failed, kind, out))
    }

    /// [`Evaluator::evaluate_team`] in `s`.
    fn evaluate_team_in(
        &self,
        s: &mut Scratch,
        weights: &[f32],
        failed: &[bool],
        kind: RewardKind,
        out: &mut [AgentOutcome],
    ) -> f32 {
        s.rollout.run(&self.domain, &self.world, weights, failed, &mut s.trajectory);
        s.trajectory_lane = None;
        let pois = PoiView { x: &self.world.poi_x, y: &self.world.poi_y, value: &self.world.poi_value };
        s.rewards.score(pois, &s.trajectory, &self.world.rover_types, &self.domain.reward, kind, out)
    }

    /// The trajectory of the last team rolled out in this evaluator's own buffers (not by
    /// [`Evaluator::evaluate_in`]). After a batch rejected for a NaN or
    /// infinite weight, that is the last team before the lane group that holds it (the lane
    /// kernels roll out group by group), or, with the scalar kernel (which checks every weight
    /// first), the last team of the batch before.
    pub fn trajectory(&mut self) -> &Trajectory {
        if let Some(lane) = self.s.trajectory_lane.take() {
            self.s.lanes.trajectory(lane, &mut self.s.trajectory);
        }
        &self.s.trajectory
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_non_finite_finds_the_first_bad_value_on_every_path() {
        for len in [0usize, 1, 7, 255, 256, 257, 1000] {
            let clean: Vec<f32> = (0..len).map(|k| k as f32 * 0.25 - 3.0).collect();
            assert_eq!(first_non_finite(&clean), None, "len {len}");
            for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
                for at in [0, len / 3, len.saturating_sub(1)].into_iter().filter(|&at| at < len) {
                    let mut values = clean.clone();
                    values[at] = bad;
                    // A second bad value later: the first is the one named.
                    if at + 300 < len {
                        values[at + 300] = f32::NAN;
                    }
                    assert_eq!(first_non_finite(&values), Some(at), "len {len}, {bad} at {at}");
                    assert_eq!(first_non_finite_in_blocks(&values), Some(at), "len {len}, {bad} at {at}");
                    #[cfg(target_arch = "x86_64")]
                    {
                        if std::arch::is_x86_feature_detected!("avx2") {
                            // SAFETY: AVX2 checked just above.
                            assert_eq!(unsafe { first_non_finite_avx2(&values) }, Some(at), "avx2, len {len}");
                        }
                        if std::arch::is_x86_feature_detected!("avx512f") {
                            // SAFETY: AVX-512F checked just above.
                            assert_eq!(unsafe { first_non_finite_avx512(&values) }, Some(at), "avx512, len {len}");
                        }
                    }
                }
            }
        }
    }
}
