//! The learner's one door to evaluation: open a world, submit batches of teams, get per-agent
//! outcomes back. In-process evaluation lives here; other backends (evaluator processes)
//! implement the same traits, and results never depend on which one runs, because evaluation
//! is a pure function of (world, weights, failures, reward kind).

use rayon::prelude::*;
use stepstone_evaluator::{Batch, Evaluator, Kernel};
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
        Ok(Box::new(InProcessSession { evaluator, parallel: self.parallel_teams, buffer: Vec::new() }))
    }

    fn name(&self) -> String {
        "in-process".to_string()
    }
}

struct InProcessSession {
    evaluator: Evaluator,
    parallel: bool,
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
        // Checked first here, so a bad weight is named the same way whatever the tasks' order.
        self.evaluator.check(&batch, out.len())?;
        // Whole lane groups per task, so the split never changes what a kernel computes.
        let n = self.evaluator.domain().n_rovers();
        let team_len = self.evaluator.team_len();
        let template = &self.evaluator;
        weights.par_chunks(group * team_len).zip(out.par_chunks_mut(group * n)).try_for_each_init(
            || template.clone(),
            |evaluator, (teams, agents)| evaluator.evaluate(&Batch { weights: teams, failed, kind }, agents),
        )?;
        Ok(())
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
