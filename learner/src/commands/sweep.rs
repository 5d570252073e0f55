//! `stepstone sweep`: run a sweep's missing trials (or write a Slurm job array for them),
//! report its status, aggregate it into one results folder per cell.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use rayon::prelude::*;
use stepstone_evaluator::Kernel;

use super::run::{Log, install_interrupt_handler, write_results};
use crate::cli::{SweepAction, SweepArgs, SweepRunArgs};
use crate::eval::InProcess;
use crate::failure::Failure;
use crate::results::{self, Provenance};
use crate::sweep::{MAX_ARRAY_SIZE, Sweep, ranges, slurm_script};

pub fn run(args: &SweepArgs) -> Result<(), Failure> {
    match &args.action {
        Some(SweepAction::Status { file, out }) => status(file, out.as_deref()),
        Some(SweepAction::Aggregate { file, out, no_plots }) => aggregate(file, out.as_deref(), !no_plots),
        Some(SweepAction::RunTrial { file, index, count, out, kernel }) => {
            run_trials(file, out.as_deref(), *index, *count, kernel.as_deref())
        }
        None => {
            let Some(file) = &args.run.file else {
                return Err(Failure::input("sweep: give a sweep file (or status / aggregate / run-trial)"));
            };
            if args.run.slurm { slurm(file, &args.run) } else { run_local(file, &args.run) }
        }
    }
}

/// The sweep and its folder, for the commands that only read trials: the folder must hold
/// this sweep's trials, or none.
fn load(file: &Path, out: Option<&Path>) -> Result<(Sweep, PathBuf), Failure> {
    load_checked(file, out, &|_| Ok(()), None)
}

/// [`load`], with `check` run on the sweep before its folder is made; with `kernel` (the
/// commands that run trials, with that kernel) the folder records the sweep if it does not yet
/// ([`Sweep::claim_folder`]).
fn load_checked(
    file: &Path,
    out: Option<&Path>,
    check: &dyn Fn(&[&stepstone_shared::Domain]) -> Result<(), Failure>,
    kernel: Option<Kernel>,
) -> Result<(Sweep, PathBuf), Failure> {
    let text =
        std::fs::read_to_string(file).map_err(|e| Failure::input(format!("{}: cannot read: {e}", file.display())))?;
    let sweep = Sweep::parse(&text, file.parent().unwrap_or(Path::new(".")))
        .map_err(|e| Failure::input(format!("{}: {e}", file.display())))?;
    let domains: Vec<_> = sweep.cells.iter().flat_map(|cell| cell.experiment.rover_domains()).collect();
    check(&domains)?;
    let out = out.map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from("results/sweeps").join(&sweep.file.name));
    std::fs::create_dir_all(out.join("trials")).map_err(|e| Failure::input(format!("{}: {e}", out.display())))?;
    sweep.claim_folder(&out, kernel).map_err(Failure::Input)?;
    Ok((sweep, out))
}

/// Sweeps default to the exact `portable` kernel: their trials may run on any machine (a
/// cluster's nodes, a resume elsewhere) and must not depend on where they ran.
fn sweep_kernel(name: Option<&str>) -> Result<Kernel, Failure> {
    match name {
        None => Ok(Kernel::Portable),
        name => super::kernel_arg(name),
    }
}

fn run_local(file: &Path, args: &SweepRunArgs) -> Result<(), Failure> {
    let mut plan = super::EvaluationPlan::from_args(&args.evaluation)?;
    plan.kernel = sweep_kernel(args.evaluation.kernel.as_deref())?;
    let (sweep, out) = load_checked(
        file,
        args.out.as_deref(),
        &|domains| plan.check(domains, "rover.domain", false),
        Some(plan.kernel),
    )?;
    let missing = sweep.missing(&out);
    let log = Log::new(missing.len(), &sweep.file.name);
    log.line(&format!(
        "{}: {} trials, {} done, {} to run, in {}",
        sweep.file.name,
        sweep.trials.len(),
        sweep.trials.len() - missing.len(),
        missing.len(),
        out.display()
    ));
    if missing.is_empty() {
        return Ok(());
    }
    let stop = Arc::new(AtomicBool::new(false));
    install_interrupt_handler(Arc::clone(&stop));
    // A sweep of the stateless domain only has no rollouts: its trials run in-process.
    let stateless = sweep.cells.iter().all(|cell| cell.experiment.stateless());
    if stateless && let Some(warning) = super::rollout_options_unused(&args.evaluation, false, &sweep.file.name) {
        log.line(&warning);
    }
    let super::Started { backend, threads, line, .. } = plan.start(stateless, false, None, Some(Arc::clone(&stop)))?;
    if let Some(line) = line {
        log.line(&format!("{}: {line}", sweep.file.name));
    }
    let done = AtomicUsize::new(0);
    let pool =
        rayon::ThreadPoolBuilder::new().num_threads(threads).build().map_err(|e| Failure::runtime(e.to_string()))?;
    let result: anyhow::Result<()> = pool.install(|| {
        missing.par_iter().try_for_each(|&i| {
            if sweep.run_trial(&out, i, backend.as_ref(), &stop)? {
                let d = done.fetch_add(1, Ordering::Relaxed) + 1;
                log.progress(d, missing.len(), &sweep.trials[i].1);
            }
            Ok(())
        })
    });
    log.finish();
    let left = sweep.missing(&out).len();
    if let Err(e) = result {
        // Every finished trial is in its file already.
        return Err(Failure::runtime(format!(
            "{e:#}; {} of {} trials are done and kept in {}: run the sweep again to finish",
            sweep.trials.len() - left,
            sweep.trials.len(),
            out.display()
        )));
    }
    if left > 0 {
        return Err(Failure::Interrupted(format!(
            "interrupted: {left} trials still missing; run the sweep again to finish"
        )));
    }
    log.line(&format!(
        "{}: all {} trials done; `stepstone sweep aggregate {}` builds the results",
        sweep.file.name,
        sweep.trials.len(),
        file.display()
    ));
    Ok(())
}

fn run_trials(
    file: &Path,
    out: Option<&Path>,
    index: usize,
    count: usize,
    kernel: Option<&str>,
) -> Result<(), Failure> {
    let kernel = sweep_kernel(kernel)?;
    let check = |domains: &[&stepstone_shared::Domain]| {
        domains.iter().try_for_each(|d| super::check_domain(d, "rover.domain", kernel, 1, false))
    };
    let (sweep, out) = load_checked(file, out, &check, Some(kernel))?;
    let stop = AtomicBool::new(false);
    let backend = InProcess { parallel_teams: false, kernel };
    for i in index..(index + count).min(sweep.trials.len()) {
        if !Sweep::trial_path(&out, i).exists() {
            sweep.run_trial(&out, i, &backend, &stop).map_err(|e| Failure::runtime(format!("trial {i}: {e:#}")))?;
        }
    }
    Ok(())
}

fn status(file: &Path, out: Option<&Path>) -> Result<(), Failure> {
    let (sweep, out) = load(file, out)?;
    let missing = sweep.missing(&out);
    let mut lines = vec![format!(
        "{}: {} of {} trials done, {} missing",
        sweep.file.name,
        sweep.trials.len() - missing.len(),
        sweep.trials.len(),
        missing.len()
    )];
    for (c, cell) in sweep.cells.iter().enumerate() {
        let total = sweep.trials.iter().filter(|(x, _)| *x == c).count();
        let left = missing.iter().filter(|&&i| sweep.trials[i].0 == c).count();
        lines.push(format!("  {}: {} of {total}", cell.name, total - left));
    }
    if !missing.is_empty() {
        lines.push(format!("missing trials: {}", ranges(&missing)));
        let mut tasks: Vec<usize> = missing.iter().map(|&i| i / chunk_of(&out)).collect();
        tasks.dedup();
        lines.push(format!("missing array tasks (chunk {}): {}", chunk_of(&out), ranges(&tasks)));
    }
    crate::output::print_line(&lines.join("\n"))
}

/// The chunk size of the Slurm script written for this sweep (1 if none).
fn chunk_of(out: &Path) -> usize {
    std::fs::read_to_string(out.join("slurm").join("chunk"))
        .ok()
        .and_then(|s| s.trim().parse().ok())
        .filter(|&c| c > 0)
        .unwrap_or(1)
}

fn slurm(file: &Path, args: &SweepRunArgs) -> Result<(), Failure> {
    if args.chunk == 0 || args.max_running == 0 {
        return Err(Failure::input("--chunk and --max-running must be at least 1"));
    }
    // Array tasks run their trials in-process, one at a time: these would do nothing.
    let ignored = [("--workers", args.evaluation.workers.is_some()), ("--no-pin", args.evaluation.no_pin)];
    if let Some((option, _)) = ignored.iter().find(|(_, given)| *given) {
        return Err(Failure::input(format!(
            "{option} with --slurm: each array task runs its trials in-process, one at a time, on the CPU Slurm gives it (--chunk sets trials per task)"
        )));
    }
    let kernel = sweep_kernel(args.evaluation.kernel.as_deref())?;
    let (sweep, out) = load_checked(file, args.out.as_deref(), &|_| Ok(()), Some(kernel))?;
    let abs = |p: &Path| std::fs::canonicalize(p).map_err(|e| Failure::input(format!("{}: {e}", p.display())));
    let (file_abs, out_abs) = (abs(file)?, abs(&out)?);
    let exe = std::env::current_exe().map_err(|e| Failure::runtime(e.to_string()))?;
    let tasks = sweep.trials.len().div_ceil(args.chunk);
    let dir = out_abs.join("slurm");
    std::fs::create_dir_all(dir.join("logs")).map_err(|e| Failure::input(format!("{}: {e}", dir.display())))?;
    let script = dir.join("sweep.sbatch");
    let text = slurm_script(&file_abs, &out_abs, &exe, &sweep.file.name, tasks, args.chunk, args.max_running, kernel);
    results::write_atomic(&script, text.as_bytes()).map_err(|e| Failure::runtime(e.to_string()))?;
    results::write_atomic(&dir.join("chunk"), args.chunk.to_string().as_bytes())
        .map_err(|e| Failure::runtime(e.to_string()))?;
    let mut lines = vec![format!(
        "wrote {} ({} trials, {tasks} array tasks of {} trial(s))",
        script.display(),
        sweep.trials.len(),
        args.chunk
    )];
    let per = MAX_ARRAY_SIZE - 1;
    for (k, offset) in (0..tasks).step_by(per).enumerate() {
        let count = per.min(tasks - offset);
        let env = if offset == 0 { String::new() } else { format!("STEPSTONE_OFFSET={offset} ") };
        lines.push(format!(
            "submit part {}: {env}sbatch --export=ALL --array=0-{}%{} {}",
            k + 1,
            count - 1,
            args.max_running,
            script.display()
        ));
    }
    lines.push(format!("afterwards: stepstone sweep status {0}; stepstone sweep aggregate {0}", file.display()));
    crate::output::print_line(&lines.join("\n"))
}

fn aggregate(file: &Path, out: Option<&Path>, draw: bool) -> Result<(), Failure> {
    let (sweep, out) = load(file, out)?;
    // Every trial ran with the recorded kernel's bits (`Sweep::claim_folder`).
    let recorded = Sweep::read_manifest(&out).map_err(Failure::Input)?;
    let kernel = match recorded.as_ref().and_then(|m| Kernel::from_name(&m.kernel)) {
        Some(kernel) => format!("{}, as the sweep's folder records", super::kernel_description(kernel)),
        None => "unknown (the sweep's folder has no record of it)".to_string(),
    };
    let provenance = Provenance::collect("trial files of a sweep".into(), kernel, 0);
    let mut lines = Vec::new();
    for (c, cell) in sweep.cells.iter().enumerate() {
        let outcome = sweep.outcome(&out, c).map_err(|e| Failure::runtime(format!("{e:#}")))?;
        let dir = out.join(&cell.name);
        std::fs::create_dir_all(&dir).map_err(|e| Failure::input(format!("{}: {e}", dir.display())))?;
        results::write_atomic(&dir.join("config.toml"), results::config_toml(&cell.experiment).as_bytes())
            .map_err(|e| Failure::runtime(e.to_string()))?;
        let warnings = std::cell::RefCell::new(Vec::new());
        // A stateless cell has no rollouts, so no kernel ran.
        let stateless_provenance = Provenance { kernel: super::NO_KERNEL.to_string(), ..provenance.clone() };
        let provenance = if cell.experiment.stateless() { &stateless_provenance } else { &provenance };
        write_results(&dir, &cell.experiment, &outcome, provenance, draw, &|m| {
            warnings.borrow_mut().push(m.to_string())
        })?;
        lines.extend(warnings.into_inner());
        lines.push(format!(
            "{}: {} of {} trials -> {}",
            cell.name,
            outcome.records.len(),
            outcome.planned,
            dir.display()
        ));
    }
    crate::output::print_line(&lines.join("\n"))
}
