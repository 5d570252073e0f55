//! The learner's one door to evaluation: open a world, submit batches of teams, get per-agent
//! outcomes back. In-process evaluation lives here; other backends (evaluator processes)
//! implement the same traits, and results never depend on which one runs, because evaluation
//! is a pure function of (world, weights, failures, reward kind).

use std::sync::{Mutex, MutexGuard, PoisonError};

use stepstone_evaluator::{Batch, BatchError, Evaluator, Kernel, Scratch};
use stepstone_shared::{AgentOutcome, Domain, RewardKind};

/// Opens evaluation sessions, one per world.
pub trait Backend: Send + Sync {
    /// A session evaluating teams of `domain` in the world of trial seed `world_seed`.
    fn open(&self, domain: &Domain, world_seed: u64) -> anyhow::Result<Box<dyn Session>>;

    /// A short name for reports (`in-process`, ...).
    fn name(&self) -> String;
}

/// Writes teams `first..first + dst.len() / team_len` of a batch into `dst`, every number of
/// it: `dst` holds whatever the memory held before (an earlier batch's weights), not zeros. It
/// may be called more than once for the same teams (a batch resent after an evaluator died) and
/// must then write the same numbers.
pub type Fill<'a> = dyn FnMut(usize, &mut [f32]) + 'a;

/// Evaluates batches of teams in one world.
pub trait Session: Send {
    /// Evaluates `weights` (`teams x n_rovers x n_weights`) into `out` (`teams x n_rovers`).
    fn evaluate(
        &mut self,
        weights: &[f32],
        failed: &[bool],
        kind: RewardKind,
        out: &mut [AgentOutcome],
    ) -> anyhow::Result<()>;

    /// Evaluates `teams` teams that `fill` writes straight into the memory evaluation reads
    /// (a loaned shared-memory sample for evaluator processes), with no staging copy.
    fn evaluate_with(
        &mut self,
        teams: usize,
        fill: &mut Fill<'_>,
        failed: &[bool],
        kind: RewardKind,
        out: &mut [AgentOutcome],
    ) -> anyhow::Result<()> {
        let mut buffer = vec![0.0; teams * self.team_len()];
        fill(0, &mut buffer);
        self.evaluate(&buffer, failed, kind, out)
    }

    /// Numbers in one team's weight block.
    fn team_len(&self) -> usize;

    /// The world this session evaluates in.
    fn world(&self) -> &stepstone_evaluator::World;

    /// The recorded trajectory of one team (`n_rovers x n_weights`), for path plots.
    fn rollout(&mut self, team: &[f32], failed: &[bool]) -> anyhow::Result<stepstone_evaluator::Trajectory>;
}

/// Evaluation inside the learner's process.
#[derive(Clone, Copy, Debug)]
pub struct InProcess {
    /// Split each batch over the rayon pool (useful when fewer trials than threads run).
    pub parallel_teams: bool,
    /// The rollout kernel (the exact ones give the same bits everywhere, see `Kernel::exact`).
    pub kernel: Kernel,
}

impl InProcess {
    /// The fastest kernel of this CPU, batches not split.
    pub fn new() -> InProcess {
        InProcess { parallel_teams: false, kernel: Kernel::best() }
    }
}

impl Default for InProcess {
    fn default() -> Self {
        InProcess::new()
    }
}

impl Backend for InProcess {
    fn open(&self, domain: &Domain, world_seed: u64) -> anyhow::Result<Box<dyn Session>> {
        let evaluator = Evaluator::for_seed(domain, world_seed)
            .with_kernel(self.kernel)
            .ok_or_else(|| anyhow::anyhow!("kernel `{}` does not run on this CPU", self.kernel.name()))?;
        Ok(Box::new(InProcessSession {
            evaluator,
            parallel: self.parallel_teams,
            scratches: Vec::new(),
            buffer: Vec::new(),
        }))
    }

    fn name(&self) -> String {
        "in-process".to_string()
    }
}

struct InProcessSession {
    evaluator: Evaluator,
    parallel: bool,
    /// One per task of a split batch, kept from batch to batch (a task's lane rows, rollout
    /// and reward buffers, grown once).
    scratches: Vec<Scratch>,
    /// Where `evaluate_with` has the teams written; reused.
    buffer: Vec<f32>,
}

impl Session for InProcessSession {
    fn evaluate(
        &mut self,
        weights: &[f32],
        failed: &[bool],
        kind: RewardKind,
        out: &mut [AgentOutcome],
    ) -> anyhow::Result<()> {
        let batch = Batch { weights, failed, kind };
        let group = stepstone_evaluator::kernel::LANES;
        if !self.parallel || weights.len() <= group * self.evaluator.team_len() {
            // The weights' finiteness checked on the way, not by a scan before.
            self.evaluator.evaluate(&batch, out)?;
            return Ok(());
        }
        // The shape checked first, so that its errors name the whole batch, not a task's part.
        // The weights' finiteness is checked on the way, by each task's kernel (a scan of the
        // batch before took 1.7 ms of a 3000-team batch's 13 ms on one thread, the others
        // waiting), and the first bad weight named after (see below).
        self.evaluator.check_shape(&batch, out.len())?;
        // Lane groups handed out one at a time to as many tasks as the pool has threads, this
        // thread one of them (a batch waits for one wake-up fewer; it is often not one of the
        // pool's), each task in a scratch of its own that the next batch's task reuses. Whole
        // lane groups, so the split never changes what a kernel computes: the same bits
        // whichever task takes a group.
        let n = self.evaluator.domain().n_rovers();
        let team_len = self.evaluator.team_len();
        let groups = weights.len().div_ceil(group * team_len);
        let tasks = rayon::current_num_threads().clamp(1, groups);
        if self.scratches.len() < tasks {
            self.scratches.resize_with(tasks, Scratch::new);
        }
        let evaluator = &self.evaluator;
        let work = Mutex::new(weights.chunks(group * team_len).zip(out.chunks_mut(group * n)));
        let failure = Mutex::new(None);
        let run = |scratch: &mut Scratch| {
            loop {
                // Taken in a statement of its own: a `while let` would hold the lock through
                // the evaluation.
                let next = lock(&work).next();
                let Some((teams, agents)) = next else { break };
                if let Err(e) = evaluator.evaluate_in(scratch, &Batch { weights: teams, failed, kind }, agents) {
                    lock(&failure).get_or_insert(e);
                }
            }
        };
        let (mine, others) = self.scratches[..tasks].split_first_mut().expect("at least one task");
        rayon::in_place_scope(|scope| {
            for scratch in others {
                scope.spawn(|_| run(scratch));
            }
            run(mine);
        });
        match failure.into_inner().unwrap_or_else(PoisonError::into_inner) {
            // The first bad weight of the batch, whichever task found one first: the same error
            // as one thread's, whatever the tasks' order.
            Some(e @ BatchError::NonFinite { .. }) => {
                let first = stepstone_evaluator::first_non_finite(weights);
                Err(first.map_or(e, |k| BatchError::non_finite(k, self.evaluator.domain())).into())
            }
            Some(e) => Err(e.into()),
            None => Ok(()),
        }
    }

    fn evaluate_with(
        &mut self,
        teams: usize,
        fill: &mut Fill<'_>,
        failed: &[bool],
        kind: RewardKind,
        out: &mut [AgentOutcome],
    ) -> anyhow::Result<()> {
        let mut buffer = std::mem::take(&mut self.buffer);
        buffer.resize(teams * self.evaluator.team_len(), 0.0);
        fill(0, &mut buffer);
        let result = self.evaluate(&buffer, failed, kind, out);
        self.buffer = buffer;
        result
    }

    fn team_len(&self) -> usize {
        self.evaluator.team_len()
    }

    fn world(&self) -> &stepstone_evaluator::World {
        self.evaluator.world()
    }

    fn rollout(&mut self, team: &[f32], failed: &[bool]) -> anyhow::Result<stepstone_evaluator::Trajectory> {
        let mut out = vec![AgentOutcome::default(); self.evaluator.domain().n_rovers()];
        self.evaluator.evaluate(&Batch { weights: team, failed, kind: RewardKind::G }, &mut out)?;
        Ok(self.evaluator.trajectory().clone())
    }
}

/// The lock of `m`, whether or not a holder panicked (what it guards stays consistent: a task
/// takes one item at a time).
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bits(out: &[AgentOutcome]) -> Vec<u32> {
        out.iter().flat_map(|o| [o.g.to_bits(), o.d.to_bits(), o.dpp.to_bits(), o.c, o.g_calls, o.g_computed]).collect()
    }

    /// A batch split over the pool gives the bits of one thread, whatever the pool (its
    /// threads, whether the caller is one of them), the batch size (a part group, batches
    /// smaller than the one before, so that kept scratches hold more than the batch) or the
    /// setting; a bad weight is named as one thread names it.
    #[test]
    fn split_batches_give_one_threads_bits_and_errors() {
        let settings = ["coupling = 3", "rovers = [3, 3, 3]\npois = 15\nrequirements = [1, 1, 3]"];
        for text in settings {
            let domain = Domain::from_toml(text).unwrap();
            let failed: Vec<bool> = (0..domain.n_rovers()).map(|j| j == 1).collect();
            let serial = InProcess { parallel_teams: false, kernel: Kernel::best() };
            let parallel = InProcess { parallel_teams: true, kernel: Kernel::best() };
            let mut one = serial.open(&domain, 4).unwrap();
            for threads in [1, 2, 3, 5] {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                let mut split = parallel.open(&domain, 4).unwrap();
                for (round, teams) in [37usize, 200, 17, 33, 1, 64].into_iter().enumerate() {
                    let kind = [RewardKind::Dpp, RewardKind::G, RewardKind::D][round % 3];
                    let weights = crate::bench::random_weights(&domain, teams, round as u64);
                    let mut want = vec![AgentOutcome::default(); teams * domain.n_rovers()];
                    one.evaluate(&weights, &failed, kind, &mut want).unwrap();
                    let mut got = vec![AgentOutcome::default(); want.len()];
                    // From a thread of the pool, and (on the global pool) from outside one.
                    pool.install(|| split.evaluate(&weights, &failed, kind, &mut got)).unwrap();
                    assert_eq!(bits(&got), bits(&want), "{text}: {threads} threads, {teams} teams");
                    got.fill(AgentOutcome::default());
                    split.evaluate(&weights, &failed, kind, &mut got).unwrap();
                    assert_eq!(bits(&got), bits(&want), "{text}: global pool, {teams} teams");
                    if teams > 16 {
                        let mut bad = weights.clone();
                        bad[weights.len() - 5] = f32::NAN;
                        let want = one.evaluate(&bad, &failed, kind, &mut got).unwrap_err();
                        let split_error = pool.install(|| split.evaluate(&bad, &failed, kind, &mut got)).unwrap_err();
                        assert_eq!(format!("{split_error:#}"), format!("{want:#}"));
                        // Bad weights in two groups, which two tasks may meet in either order:
                        // the first of the batch is named.
                        bad[16 * split.team_len() + 7] = f32::INFINITY;
                        let want = one.evaluate(&bad, &failed, kind, &mut got).unwrap_err();
                        assert!(format!("{want:#}").contains("team 16,"), "{want:#}");
                        let split_error = pool.install(|| split.evaluate(&bad, &failed, kind, &mut got)).unwrap_err();
                        assert_eq!(format!("{split_error:#}"), format!("{want:#}"));
                    }
                }
            }
        }
    }
}
