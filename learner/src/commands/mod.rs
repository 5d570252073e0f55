//! One module per subcommand.

pub mod bench;
pub mod run;
pub mod score;
pub mod serve;
pub mod sweep;

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use stepstone_evaluator::Kernel;

use crate::failure::Failure;

/// The kernel as a results folder's README names it: its name and what its bits promise.
pub fn kernel_description(kernel: Kernel) -> String {
    let promise =
        if kernel.exact() { "exact: the same bits on every machine" } else { "fast: deterministic on one CPU model" };
    format!("{} ({promise})", kernel.name())
}

/// What a results folder's README names as the kernel of a run without rollouts.
pub const NO_KERNEL: &str = "none (stateless domain: no rollouts)";

/// For `name`, a run of the stateless domain only (no rollouts: it runs in-process, on
/// `--workers` threads), a warning naming the options given that only change how rollouts
/// are evaluated, so do nothing here. A warning, not an error: a script may pass the same
/// options to every experiment it runs (as `scripts/reproduce.sh` passes `--kernel`).
pub fn rollout_options_unused(args: &crate::cli::EvaluationArgs, service: bool, name: &str) -> Option<String> {
    let given: Vec<&str> = [("--no-pin", args.no_pin), ("--kernel", args.kernel.is_some()), ("--service", service)]
        .into_iter()
        .filter_map(|(option, given)| given.then_some(option))
        .collect();
    (!given.is_empty()).then(|| {
        format!(
            "{name}: warning: {} changes nothing here: the stateless domain has no rollouts and no evaluator processes (it runs in-process, on --workers threads)",
            given.join(", ")
        )
    })
}

/// The `--kernel` argument: a kernel this CPU runs, or the fastest one.
pub fn kernel_arg(name: Option<&str>) -> Result<Kernel, Failure> {
    let Some(name) = name else { return Ok(Kernel::best()) };
    let names: Vec<&str> = Kernel::ALL.iter().map(|k| k.name()).collect();
    let kernel = Kernel::from_name(name)
        .ok_or_else(|| Failure::input(format!("--kernel: unknown kernel `{name}` ({})", names.join(", "))))?;
    if !kernel.available() {
        return Err(Failure::input(format!("--kernel: `{name}` does not run on this CPU")));
    }
    Ok(kernel)
}

/// `stepstone evaluator`: the evaluator process's loop, in this executable.
pub fn evaluator(args: &crate::cli::EvaluatorArgs) -> Result<(), Failure> {
    let kernel = kernel_arg(args.kernel.as_deref())?;
    let options = stepstone_evaluator::server::ServeOptions {
        service: args.service.clone(),
        core: args.core,
        parent_pid: args.parent,
        kernel,
        nice: args.nice,
        forget_after: stepstone_evaluator::server::FORGET_WORLDS_AFTER,
        sizing: stepstone_shared::wire::Sizing {
            max_evaluators: args.max_evaluators,
            max_batch_floats: args.max_batch_floats,
            max_result_outcomes: args.max_result_outcomes,
            ..stepstone_shared::wire::DEFAULT_SIZING
        },
    };
    stepstone_evaluator::server::catch_hangup();
    stepstone_evaluator::server::serve(&options).map_err(Failure::Runtime)
}

/// The domain of `--domain FILE`, or the standard setting.
pub fn domain_arg(path: Option<&std::path::Path>) -> Result<stepstone_shared::Domain, Failure> {
    match path {
        Some(path) => {
            let text = std::fs::read_to_string(path).map_err(|e| Failure::input(format!("{}: {e}", path.display())))?;
            stepstone_shared::Domain::from_toml(&text).map_err(|e| Failure::input(format!("{}: {e}", path.display())))
        }
        None => stepstone_shared::DomainConfig { coupling: Some(3), ..Default::default() }
            .validate()
            .map_err(|e| Failure::input(e.to_string())),
    }
}

/// `stepstone evaluate`: in-process rewards of a weight file, as JSON.
pub fn evaluate(args: &crate::cli::EvaluateArgs) -> Result<(), Failure> {
    let domain = domain_arg(args.domain.as_deref())?;
    check_domain(&domain, "--domain", Kernel::best(), 1, false)?;
    let kind = stepstone_shared::RewardKind::from_name(&args.kind)
        .ok_or_else(|| Failure::input(format!("--kind: unknown reward `{}` (G, D, Dpp)", args.kind)))?;
    let bytes = std::fs::read(&args.weights).map_err(|e| Failure::input(format!("{}: {e}", args.weights.display())))?;
    if bytes.len() % 4 != 0 {
        return Err(Failure::input(format!("{}: not a whole number of f32 values", args.weights.display())));
    }
    let weights: Vec<f32> = bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    let mut evaluator = stepstone_evaluator::Evaluator::for_seed(&domain, args.seed);
    let failed = vec![false; domain.n_rovers()];
    let batch = stepstone_evaluator::Batch { weights: &weights, failed: &failed, kind };
    let teams = weights.len() / evaluator.team_len().max(1);
    let mut out = vec![stepstone_shared::AgentOutcome::default(); teams * domain.n_rovers()];
    evaluator.evaluate(&batch, &mut out).map_err(|e| Failure::input(format!("{}: {e}", args.weights.display())))?;
    let rows: Vec<serde_json::Value> = out
        .iter()
        .map(|o| serde_json::json!({"G": o.g, "D": o.d, "Dpp": o.dpp, "c": o.c, "g_calls": o.g_calls}))
        .collect();
    crate::output::print_line(&serde_json::to_string(&rows).map_err(|e| Failure::runtime(e.to_string()))?)
}

/// The CPUs this process may use.
pub(crate) fn cpus() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// The evaluator processes of a pool: `--workers`, else [`crate::ipc::default_processes`]
/// for this machine's CPUs.
pub(crate) fn processes_arg(workers: Option<usize>) -> usize {
    workers.unwrap_or_else(|| crate::ipc::default_processes(cpus()))
}

/// Evaluation arguments, checked before any work starts.
#[derive(Clone, Copy, Debug)]
pub struct EvaluationPlan {
    /// Threads with `--in-process`: `--workers`, else one per CPU.
    pub workers: usize,
    /// Evaluator processes otherwise (`processes_arg`).
    pub processes: usize,
    pub kernel: Kernel,
    pub in_process: bool,
    pub pin: bool,
}

impl EvaluationPlan {
    pub fn from_args(args: &crate::cli::EvaluationArgs) -> Result<EvaluationPlan, Failure> {
        if args.workers == Some(0) {
            return Err(Failure::input("--workers: must be at least 1"));
        }
        Ok(EvaluationPlan {
            workers: args.workers.unwrap_or_else(cpus),
            processes: processes_arg(args.workers),
            kernel: kernel_arg(args.kernel.as_deref())?,
            in_process: args.in_process,
            pin: !args.no_pin,
        })
    }

    /// Checks, before any work, that every domain of a run can be evaluated the way this
    /// plan evaluates (in-process if `in_process`, or if the plan says so): see
    /// [`check_domain`], whose errors name the domains `what`.
    pub fn check(&self, domains: &[&stepstone_shared::Domain], what: &str, in_process: bool) -> Result<(), Failure> {
        let in_process = self.in_process || in_process;
        let max = stepstone_shared::wire::DEFAULT_SIZING.max_evaluators;
        // No domain (a sweep of stateless experiments only): no evaluator process either.
        if !in_process && !domains.is_empty() && self.processes > max {
            // Before the pool's own refusal, which is a run-time failure (exit 1) to it.
            return Err(Failure::input(format!(
                "--workers: at most {max} evaluator processes (the services are sized for {max}; threads with --in-process: any number)"
            )));
        }
        let evaluators = if in_process { self.workers } else { self.processes };
        domains.iter().try_for_each(|domain| check_domain(domain, what, self.kernel, evaluators, !in_process))
    }

    /// Starts the backend: in-process (`parallel_teams` splits batches over threads), or a
    /// pool of pinned evaluator processes on `service` (`parallel_teams` splits batches over
    /// the processes: [`crate::ipc::PoolOptions::spread`]). `stop` is the run's stop flag, when it
    /// has one (see [`crate::ipc::PoolOptions::stop`]).
    pub fn start(
        &self,
        in_process: bool,
        parallel_teams: bool,
        service: Option<String>,
        stop: Option<Arc<AtomicBool>>,
    ) -> Result<Started, Failure> {
        if self.in_process || in_process {
            let backend = crate::eval::InProcess { parallel_teams, kernel: self.kernel };
            return Ok(Started {
                backend: Box::new(backend),
                workers: self.workers,
                threads: self.workers,
                line: None,
            });
        }
        let processes = self.processes;
        let mut options = crate::ipc::PoolOptions::new(processes);
        options.pin = self.pin;
        options.service = service;
        options.kernel = self.kernel;
        options.stop = stop;
        // One batch at a time over every evaluator, as in-process over every thread.
        options.spread = parallel_teams;
        let pool = crate::ipc::ProcessPool::start(options).map_err(|e| Failure::runtime(format!("{e:#}")))?;
        pool.wait_for_evaluators(processes, std::time::Duration::from_secs(20))
            .map_err(|e| Failure::runtime(format!("{e:#}")))?;
        let capped = if processes < self.workers {
            let max = stepstone_shared::wire::DEFAULT_SIZING.max_evaluators;
            format!(" (one per CPU, at most {max}: the services are sized for {max})")
        } else {
            String::new()
        };
        let line = format!("{processes} evaluator processes{capped} on service {}", pool.service());
        // Trial threads mostly wait on evaluators: keep several batches in flight per process.
        let threads = crate::ipc::SESSIONS_PER_PROCESS * processes;
        Ok(Started { backend: Box::new(pool), workers: processes, threads, line: Some(line) })
    }
}

/// Checks that `domain` can be evaluated by `evaluators` evaluators running `kernel`, in
/// evaluator processes if `processes`: a team fits an evaluator process's samples, and the
/// evaluators' buffers fit the memory this machine has available (a domain too big for either
/// would otherwise fail in the middle of the run, or abort it). `what` names where the domain
/// was given (a config table, options) in the error.
pub fn check_domain(
    domain: &stepstone_shared::Domain,
    what: &str,
    kernel: Kernel,
    evaluators: usize,
    processes: bool,
) -> Result<(), Failure> {
    if processes {
        crate::ipc::check_team_fits(domain, &stepstone_shared::wire::DEFAULT_SIZING)
            .map_err(|e| Failure::input(format!("{what}: {e}")))?;
    }
    let per = stepstone_evaluator::evaluate::Evaluator::working_bytes(domain, kernel);
    let need = per.saturating_mul(evaluators as u64);
    if let Some(free) = available_memory()
        && need > free
    {
        return Err(Failure::input(format!(
            "{what}: {} rovers, {} POIs and {} steps need at least {} MiB per evaluator, {} MiB for {evaluators} (it grows with rovers squared, rovers x steps and POIs x steps); this machine has {} MiB available",
            domain.n_rovers(),
            domain.n_pois,
            domain.steps,
            per >> 20,
            need >> 20,
            free >> 20
        )));
    }
    Ok(())
}

/// Checks that a batch of `teams` teams of `domain` (its weights and outcomes, a few copies
/// of them at most in the benches) fits the memory available; `what` names the option.
pub fn check_batch(domain: &stepstone_shared::Domain, teams: usize, what: &str) -> Result<(), Failure> {
    let n = domain.n_rovers() as u64;
    let team_bytes =
        4 * n * domain.n_weights() as u64 + n * std::mem::size_of::<stepstone_shared::AgentOutcome>() as u64;
    let need = team_bytes.saturating_mul(teams as u64);
    if let Some(free) = available_memory()
        && need > free
    {
        return Err(Failure::input(format!(
            "{what}: {teams} teams of {n} rovers are {} MiB of weights and outcomes; this machine has {} MiB available",
            need >> 20,
            free >> 20
        )));
    }
    Ok(())
}

/// The memory this machine has available (`MemAvailable` in `/proc/meminfo`; `None`: not
/// known).
fn available_memory() -> Option<u64> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = meminfo.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// A started evaluation backend.
pub struct Started {
    pub backend: Box<dyn crate::eval::Backend>,
    /// Evaluator processes, or in-process threads.
    pub workers: usize,
    /// Trial threads that keep it busy.
    pub threads: usize,
    /// What to log about it.
    pub line: Option<String>,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A domain too big for the samples or the memory is refused before any work, naming
    /// what to change; the standard one passes.
    #[test]
    fn domains_too_big_to_evaluate_are_refused_up_front() {
        let domain = |text: &str| stepstone_shared::Domain::from_toml(text).unwrap();
        let standard = domain("coupling = 3");
        let portable = Kernel::Portable;
        assert!(check_domain(&standard, "rover.domain", portable, 2, true).is_ok());
        // 12 policies of 45,058 weights: more than one batch sample holds, fine in-process.
        let wide = domain("coupling = 3\nhidden = 4096");
        let err = check_domain(&wide, "rover.domain", portable, 2, true).unwrap_err().to_string();
        assert!(err.contains("540708 floats") && err.contains("in-process"), "{err}");
        assert!(check_domain(&wide, "rover.domain", portable, 2, false).is_ok());
        // The lane kernels' rover-pair table alone: 65,536^2 rows of 64 bytes, 256 GiB.
        let huge = domain("coupling = 3\nrovers = [65536]");
        assert!(stepstone_evaluator::evaluate::Evaluator::working_bytes(&huge, portable) > 1 << 38);
        if available_memory().is_some_and(|free| free < 1 << 38) {
            let err = check_domain(&huge, "rover.domain", portable, 1, false).unwrap_err().to_string();
            assert!(err.contains("65536 rovers") && err.contains("MiB available"), "{err}");
        }
    }

    /// Without `--workers` a pool takes one process per CPU up to what the services are sized
    /// for, so the default run starts on a machine of any size; `--workers` is taken as
    /// given, and checked by the pool. (The services were sized for 4 evaluators, and a
    /// 16-CPU machine got 4; now for 64.)
    #[test]
    fn default_processes_fit_the_services() {
        let max = stepstone_shared::wire::DEFAULT_SIZING.max_evaluators;
        assert_eq!(max, 64);
        assert_eq!(crate::ipc::default_processes(16), 16);
        assert_eq!(crate::ipc::default_processes(256), max);
        assert_eq!(crate::ipc::default_processes(2), 2);
        assert_eq!(crate::ipc::default_processes(1), 1);
        assert_eq!(crate::ipc::default_processes(0), 1);
        assert!(processes_arg(None) <= max);
        assert_eq!(processes_arg(Some(16)), 16);
    }
}
