//! `stepstone run`: one experiment, every trial, one results folder.

use std::io::IsTerminal;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use stepstone_shared::RewardKind;

use crate::cli::RunArgs;
use crate::experiment::{Experiment, Overrides, Setting};
use crate::failure::Failure;
use crate::plots::{self, Line};
use crate::results::{self, MeanCurve, Provenance};
use crate::runner::{self, RunOutcome};

pub fn run(args: &RunArgs) -> Result<(), Failure> {
    let overrides = Overrides { trials: args.trials, generations: args.generations, seed: args.seed };
    let experiment = Experiment::load(&args.experiment, &overrides).map_err(|e| Failure::input(e.to_string()))?;
    let plan = super::EvaluationPlan::from_args(&args.evaluation)?;
    if let Some(name) = &args.service {
        stepstone_shared::wire::ServiceNames::new(name).map_err(|e| Failure::input(format!("--service: {e}")))?;
    }
    // The stateless domain has no rollouts to hand out: it always runs in-process.
    let stateless = experiment.stateless();
    let domains: Vec<_> = experiment.rover_domains().collect();
    plan.check(&domains, "rover.domain", stateless)?;
    let out = results::prepare_dir(args.out.as_deref(), &experiment).map_err(Failure::Input)?;
    let dir = out.path.as_path();

    let stop = Arc::new(AtomicBool::new(false));
    install_interrupt_handler(Arc::clone(&stop));
    let units = runner::units(&experiment).len();
    let log = Log::new(units, &experiment.name);
    if stateless
        && let Some(warning) = super::rollout_options_unused(&args.evaluation, args.service.is_some(), &experiment.name)
    {
        log.line(&warning);
    }
    // The evaluation started before anything is written: a run whose evaluators cannot start
    // leaves no folder behind, and the files of an earlier run in `--out` as they were.
    let super::Started { backend, workers, threads: trial_threads, line } =
        match plan.start(stateless, units < plan.workers, args.service.clone(), Some(Arc::clone(&stop))) {
            Ok(started) => started,
            Err(e) => {
                out.discard();
                return Err(e);
            }
        };
    // An earlier run's `config.toml` in `--out`, put back if this run finishes no trial.
    let earlier_config = std::fs::read(dir.join("config.toml")).ok();
    let put_back = || restore_folder(&out, earlier_config.as_deref());
    results::write_atomic(&dir.join("config.toml"), results::config_toml(&experiment).as_bytes())
        .map_err(|e| Failure::input(format!("{}: {e}", dir.join("config.toml").display())))?;
    if let Some(line) = line {
        log.line(&format!("{}: {line}", experiment.name));
    }
    log.line(&format!(
        "{}: {} trials ({} rewards x {} settings x {} trials), {} workers, writing {}",
        experiment.name,
        units,
        experiment.rewards.len(),
        experiment.variants.len(),
        experiment.trials,
        workers,
        dir.display()
    ));
    let outcome = runner::run(&experiment, backend.as_ref(), trial_threads, &stop, &|done, planned, unit| {
        log.progress(done, planned, unit)
    })
    .inspect_err(|_| put_back())?;
    log.finish();
    if outcome.records.is_empty() && outcome.interrupted {
        // No trial finished: there is nothing to write, and results written over an earlier
        // run's in `--out` would lose them.
        put_back();
        let left = if dir.exists() {
            format!("{} is as it was", dir.display())
        } else {
            format!("{} is removed", dir.display())
        };
        return Err(match &outcome.failure {
            Some(failure) => Failure::runtime(format!("{failure}; no trial finished, so nothing was written ({left})")),
            None => Failure::Interrupted(format!(
                "interrupted before any of {} trials finished: nothing was written ({left})",
                outcome.planned
            )),
        });
    }
    let kernel = if stateless { super::NO_KERNEL.to_string() } else { super::kernel_description(plan.kernel) };
    let provenance = Provenance::collect(backend.name(), kernel, trial_threads);
    write_results(dir, &experiment, &outcome, &provenance, !args.no_plots, &|m| log.line(m))?;
    log.line(&format!(
        "{}: {} of {} trials in {:.1} s -> {}",
        experiment.name,
        outcome.records.len(),
        outcome.planned,
        outcome.wall.as_secs_f64(),
        dir.display()
    ));
    if let Some(failure) = &outcome.failure {
        return Err(Failure::runtime(format!(
            "{failure}; {} of {} trials finished and were written to {}",
            outcome.records.len(),
            outcome.planned,
            dir.display()
        )));
    }
    if outcome.interrupted {
        return Err(Failure::Interrupted(format!(
            "interrupted: {} of {} trials finished and were written to {}",
            outcome.records.len(),
            outcome.planned,
            dir.display()
        )));
    }
    Ok(())
}

/// Puts `out` back as it was before the run wrote its `config.toml`: the earlier run's
/// `config.toml` when there was one, else none, and the folders the run created removed when
/// they are empty.
fn restore_folder(out: &results::OutputDir, earlier_config: Option<&[u8]>) {
    let path = out.path.join("config.toml");
    match earlier_config {
        Some(bytes) => {
            let _ = results::write_atomic(&path, bytes);
        }
        None => {
            let _ = std::fs::remove_file(&path);
            out.discard();
        }
    }
}

/// Writes everything but `config.toml` (written before the run) into `dir`.
pub fn write_results(
    dir: &Path,
    experiment: &Experiment,
    outcome: &RunOutcome,
    provenance: &Provenance,
    draw: bool,
    log: &dyn Fn(&str),
) -> Result<(), Failure> {
    let write = |name: &str, text: &str| {
        results::write_atomic(&dir.join(name), text.as_bytes())
            .map_err(|e| Failure::runtime(format!("{}: {e}", dir.join(name).display())))
    };
    write("curves.csv", &results::curves_csv(experiment, &outcome.records))?;
    let curves = results::mean_curves(experiment, &outcome.records);
    write("mean_curves.csv", &results::mean_curves_csv(experiment, &curves))?;
    let summary = results::summary(experiment, outcome, &curves);
    write("summary.json", &serde_json::to_string_pretty(&summary).map_err(|e| Failure::runtime(e.to_string()))?)?;
    let best_path =
        outcome.records.iter().filter_map(|r| r.path.as_ref()).max_by(|a, b| a.performance.total_cmp(&b.performance));
    if let Some(path) = best_path {
        write("paths.json", &serde_json::to_string(path).map_err(|e| Failure::runtime(e.to_string()))?)?;
    }
    let mut files = Vec::new();
    if draw && !curves.is_empty() {
        match draw_plots(dir, experiment, &curves, best_path) {
            Ok(f) => files = f,
            Err(e) => log(&format!("warning: plots skipped: {e}")),
        }
    }
    write("README.md", &results::readme(experiment, outcome, provenance, &summary, &files))?;
    let mut written = files;
    if best_path.is_some() {
        written.push("paths.json".into());
    }
    remove_stale_outputs(dir, &written, log);
    Ok(())
}

/// The names of [`draw_plots`]' plots (each a `.png` and an `.svg`): the learning curves of an
/// experiment, or of each coupling of a sweep (the prefix and the value), the final performance
/// over the couplings, D++'s calls to G, the champion's paths.
const LEARNING_CURVES: &str = "learning_curves";
const LEARNING_CURVES_AT_COUPLING: &str = "learning_curves_coupling_";
const FINAL_VS_COUPLING: &str = "final_vs_coupling";
const CALLS_PER_EVALUATION: &str = "calls_per_evaluation";
const PATHS: &str = "paths";

/// Whether `name` is one of the files a run writes only sometimes: `paths.json` and the
/// plots. The others (`curves.csv`, `mean_curves.csv`, `summary.json`, `README.md`,
/// `config.toml`) every run writes.
fn is_optional_output(name: &str) -> bool {
    let Some(stem) = name.strip_suffix(".png").or_else(|| name.strip_suffix(".svg")) else {
        return name == "paths.json";
    };
    [LEARNING_CURVES, FINAL_VS_COUPLING, CALLS_PER_EVALUATION, PATHS].contains(&stem)
        || stem.strip_prefix(LEARNING_CURVES_AT_COUPLING).is_some_and(|c| c.parse::<u64>().is_ok())
}

/// Removes from `dir` the optional outputs ([`is_optional_output`]) this run did not write
/// (`written`): an earlier run's in the same folder, whose data files this run has just
/// replaced, so they no longer describe what the folder holds. Files of other names stay. A
/// file that cannot be removed is a warning: the run's own files are written.
fn remove_stale_outputs(dir: &Path, written: &[String], log: &dyn Fn(&str)) {
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) => return log(&format!("warning: {}: {e}; an earlier run's plots may be left", dir.display())),
    };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if is_optional_output(name) && !written.iter().any(|w| w == name) {
            match std::fs::remove_file(entry.path()) {
                Ok(()) => log(&format!("removed {name}: an earlier run's, which this run does not write")),
                Err(e) => log(&format!("warning: {}: {e} (an earlier run's)", entry.path().display())),
            }
        }
    }
}

fn draw_plots(
    dir: &Path,
    experiment: &Experiment,
    curves: &[MeanCurve],
    best_path: Option<&crate::runner::PathRecord>,
) -> Result<Vec<String>, String> {
    let mut files = Vec::new();
    let step = experiment.variants[0].setting.step_name();
    let y_label = match experiment.variants[0].setting {
        Setting::Rover { .. } => "G of the champion team",
        Setting::Stateless(_) => "G / best achievable G",
    };
    for (v, variant) in experiment.variants.iter().enumerate() {
        let lines: Vec<Line> = curves
            .iter()
            .filter(|c| c.variant == v)
            .map(|c| Line {
                label: c.reward.name().to_string(),
                color: plots::reward_color(c.reward.name()),
                x: c.calls_to_g.clone(),
                mean: c.performance.iter().map(|e| e.mean).collect(),
                low: c.performance.iter().map(|e| e.ci95[0]).collect(),
                high: c.performance.iter().map(|e| e.ci95[1]).collect(),
            })
            .collect();
        let (stem, title) = match variant.value {
            Some(c) => (format!("{LEARNING_CURVES_AT_COUPLING}{c}"), format!("{}: coupling {c}", experiment.name)),
            None => (LEARNING_CURVES.to_string(), experiment.name.clone()),
        };
        files.extend(plots::line_chart(dir, &stem, &title, "calls to G", y_label, &lines, false)?);
    }
    if experiment.swept.is_some() && experiment.variants.len() > 1 {
        let lines: Vec<Line> = experiment
            .rewards
            .iter()
            .map(|&reward| {
                let finals: Vec<(f64, crate::stats::Estimate)> = curves
                    .iter()
                    .filter(|c| c.reward == reward)
                    .filter_map(|c| Some((c.value? as f64, *c.performance.last()?)))
                    .collect();
                Line {
                    label: reward.name().to_string(),
                    color: plots::reward_color(reward.name()),
                    x: finals.iter().map(|f| f.0).collect(),
                    mean: finals.iter().map(|f| f.1.mean).collect(),
                    low: finals.iter().map(|f| f.1.ci95[0]).collect(),
                    high: finals.iter().map(|f| f.1.ci95[1]).collect(),
                }
            })
            .collect();
        let title = format!("{}: final performance", experiment.name);
        files.extend(plots::line_chart(dir, FINAL_VS_COUPLING, &title, "coupling C", y_label, &lines, true)?);
    }
    let dpp: Vec<&MeanCurve> = curves.iter().filter(|c| c.reward == RewardKind::Dpp).collect();
    if !dpp.is_empty() {
        let lines: Vec<Line> = dpp
            .iter()
            .enumerate()
            .map(|(k, c)| {
                let mc = c.mean_c.as_ref().expect("D++ curves carry mean_c");
                Line {
                    label: c.value.map_or("D++".to_string(), |v| format!("coupling {v}")),
                    color: plots::series_color(k),
                    x: c.steps.iter().map(|&s| s as f64).collect(),
                    mean: mc.iter().map(|e| e.mean + 3.0).collect(),
                    low: mc.iter().map(|e| e.ci95[0] + 3.0).collect(),
                    high: mc.iter().map(|e| e.ci95[1] + 3.0).collect(),
                }
            })
            .collect();
        let title = format!("{}: calls to G per agent evaluation (D++)", experiment.name);
        files.extend(plots::line_chart(
            dir,
            CALLS_PER_EVALUATION,
            &title,
            step,
            "average calls to G (c_i + 3)",
            &lines,
            false,
        )?);
    }
    if let (Some(path), Setting::Rover { domain, .. }) = (best_path, &experiment.variants[0].setting) {
        let title = format!("{}: champion paths (G = {:.2})", experiment.name, path.performance);
        files.extend(plots::paths_chart(
            dir,
            PATHS,
            &title,
            path,
            domain.reward.observation_radius as f64,
            domain.width as f64,
            domain.height as f64,
        )?);
    }
    Ok(files)
}

/// Ctrl-C (SIGINT), SIGTERM and SIGHUP set `stop`: the trials running stop, the finished ones
/// are written. A second one ends the process at once. A signal this process was started
/// ignoring stays ignored: `nohup` (SIGHUP), a shell's background job (SIGINT).
pub(crate) fn install_interrupt_handler(stop: Arc<AtomicBool>) {
    let ignored = ignored_signals();
    let _ = ctrlc::set_handler(move || {
        if stop.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
    });
    for signal in ignored {
        // SAFETY: setting a signal's disposition to "ignore" has no memory-safety
        // preconditions.
        unsafe { libc::signal(signal, libc::SIG_IGN) };
    }
}

/// Of the signals [`install_interrupt_handler`] handles, those ignored now.
fn ignored_signals() -> Vec<libc::c_int> {
    [libc::SIGINT, libc::SIGTERM, libc::SIGHUP]
        .into_iter()
        .filter(|&signal| stepstone_evaluator::server::signal_ignored(signal))
        .collect()
}

/// Progress: a bar when stderr is a terminal, plain lines otherwise.
pub(crate) struct Log {
    bar: Option<indicatif::ProgressBar>,
    start: Instant,
    name: String,
}

impl Log {
    pub(crate) fn new(total: usize, name: &str) -> Log {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = indicatif::ProgressBar::new(total as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "{prefix} [{elapsed_precise}] {bar:40} {pos}/{len} trials, ETA {eta}",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            bar.set_prefix(name.to_string());
            bar
        });
        Log { bar, start: Instant::now(), name: name.to_string() }
    }

    pub(crate) fn line(&self, message: &str) {
        match &self.bar {
            Some(bar) => bar.println(message),
            None => crate::output::log_line(message),
        }
    }

    pub(crate) fn progress(&self, done: usize, planned: usize, unit: &runner::Unit) {
        match &self.bar {
            Some(bar) => bar.set_position(done as u64),
            None => {
                let elapsed = self.start.elapsed().as_secs_f64();
                let eta = elapsed / done as f64 * (planned - done) as f64;
                self.line(&format!(
                    "{}: trial {done}/{planned} done ({} trial {}, setting {}), {elapsed:.1} s elapsed, ETA {eta:.0} s",
                    self.name,
                    unit.reward.name(),
                    unit.trial,
                    unit.variant
                ));
            }
        }
    }

    pub(crate) fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}
