//! Runs every trial of an experiment, in parallel over trials, and collects their records.

use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use rayon::prelude::*;
use stepstone_shared::RewardKind;
use stepstone_shared::rng::trial_seed;

use crate::ccea::Trial;
use crate::eval::Backend;
use crate::experiment::{Experiment, Setting};
use crate::stateless::StatelessTrial;

/// One trial of one reward in one variant.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct Unit {
    pub variant: usize,
    pub reward: RewardKind,
    pub trial: u32,
}

/// One recorded point of a learning curve.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Point {
    /// Generation or episode.
    pub step: u32,
    pub calls_to_g: u64,
    pub performance: f64,
    /// Mean `c_i` over the generations since the previous point (D++ only).
    pub mean_c: Option<f64>,
}

/// The champion team's paths at the end of a trial.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct PathRecord {
    pub pois: Vec<[f32; 3]>,
    pub rover_types: Vec<u8>,
    pub failed: Vec<bool>,
    /// `states[t][j] = [x, y]`.
    pub states: Vec<Vec<[f32; 2]>>,
    pub performance: f64,
}

/// What one finished trial produced.
#[derive(Clone, Debug, PartialEq)]
pub struct TrialRecord {
    pub unit: Unit,
    pub points: Vec<Point>,
    /// G evaluations the implementation really computed (rover domain), in all.
    pub g_computed: Option<u64>,
    pub path: Option<PathRecord>,
}

/// The outcome of a run.
#[derive(Debug)]
pub struct RunOutcome {
    /// Finished trials, ordered by (variant, reward, trial).
    pub records: Vec<TrialRecord>,
    pub planned: usize,
    /// Fewer trials finished than planned: the run was stopped (by the user, or by `failure`).
    pub interrupted: bool,
    /// Why the run stopped early, when a trial failed (an evaluation error): the first such
    /// error. The trials that had finished are in `records` all the same.
    pub failure: Option<String>,
    pub wall: Duration,
}

/// Receives progress: called after each finished trial with (done, planned).
pub type ProgressFn<'a> = dyn Fn(usize, usize, &Unit) + Sync + 'a;

/// Every unit of `experiment`, in report order.
pub fn units(experiment: &Experiment) -> Vec<Unit> {
    let mut units = Vec::new();
    for variant in 0..experiment.variants.len() {
        for &reward in &experiment.rewards {
            for trial in 0..experiment.trials {
                units.push(Unit { variant, reward, trial });
            }
        }
    }
    units
}

/// Whether step `s` of `length` is recorded.
pub fn recorded(s: u32, length: u32, every: u32) -> bool {
    s.is_multiple_of(every) || s + 1 == length
}

/// Keeps every `every`-th point of a curve (and the last), with the mean `c_i` of the steps
/// in between.
struct Recorder {
    points: Vec<Point>,
    length: u32,
    every: u32,
    c_sum: f64,
    c_count: u32,
}

impl Recorder {
    fn new(length: u32, every: u32) -> Recorder {
        Recorder { points: Vec::new(), length, every, c_sum: 0.0, c_count: 0 }
    }

    /// Whether step `step` is recorded: its performance is to be measured.
    fn wants(&self, step: u32) -> bool {
        recorded(step, self.length, self.every)
    }

    /// Takes a step's numbers; a step with its performance (one [`Recorder::wants`]) is a
    /// point of the curve.
    fn observe(&mut self, step: u32, calls_to_g: u64, performance: Option<f64>, mean_c: Option<f64>) {
        if let Some(c) = mean_c {
            self.c_sum += c;
            self.c_count += 1;
        }
        if let Some(performance) = performance {
            let mean_c = mean_c.map(|_| self.c_sum / self.c_count as f64);
            (self.c_sum, self.c_count) = (0.0, 0);
            self.points.push(Point { step, calls_to_g, performance, mean_c });
        }
    }
}

/// Runs one trial; `None` when `stop` was raised before it finished. A trial that fails once
/// `stop` is raised did not finish either: it is `None`, not an error of its own (its
/// evaluators may have been stopped with the run: a Slurm `scancel` signals them too; or
/// another trial's failure raised `stop`, and that one is reported).
pub fn run_unit(
    experiment: &Experiment,
    unit: Unit,
    backend: &dyn Backend,
    stop: &AtomicBool,
) -> anyhow::Result<Option<TrialRecord>> {
    match run_unit_until(experiment, unit, backend, stop) {
        Err(_) if stop.load(Ordering::Relaxed) => Ok(None),
        result => result,
    }
}

fn run_unit_until(
    experiment: &Experiment,
    unit: Unit,
    backend: &dyn Backend,
    stop: &AtomicBool,
) -> anyhow::Result<Option<TrialRecord>> {
    let variant = &experiment.variants[unit.variant];
    let seed = trial_seed(experiment.seed, unit.trial as u64);
    let length = variant.setting.length();
    let mut recorder = Recorder::new(length, experiment.record_every);
    match &variant.setting {
        Setting::Rover { learner, domain, failures } => {
            let session = backend.open(domain, seed)?;
            let mut trial = Trial::new(domain, seed, unit.reward, learner, failures.as_ref(), session);
            let mut g_computed = 0;
            for s in 0..length {
                if stop.load(Ordering::Relaxed) {
                    return Ok(None);
                }
                let stats = trial.step(recorder.wants(s))?;
                g_computed = stats.g_computed;
                recorder.observe(s, stats.calls_to_g, stats.performance, stats.mean_c);
            }
            let path = if experiment.paths {
                let champion = trial.champion().to_vec();
                let failed = trial.failed().to_vec();
                let world = trial.session().world().clone();
                let performance = recorder.points.last().map_or(0.0, |p| p.performance);
                let mut session = backend.open(domain, seed)?;
                let traj = session.rollout(&champion, &failed)?;
                Some(PathRecord {
                    pois: (0..world.n_pois()).map(|p| [world.poi_x[p], world.poi_y[p], world.poi_value[p]]).collect(),
                    rover_types: world.rover_types.clone(),
                    failed,
                    states: traj.to_states(),
                    performance,
                })
            } else {
                None
            };
            Ok(Some(TrialRecord { unit, points: recorder.points, g_computed: Some(g_computed), path }))
        }
        Setting::Stateless(params) => {
            let mut trial = StatelessTrial::new(params, unit.reward, seed);
            for s in 0..length {
                if s % 256 == 0 && stop.load(Ordering::Relaxed) {
                    return Ok(None);
                }
                let stats = trial.step();
                let performance = recorder.wants(s).then_some(stats.performance);
                recorder.observe(s, stats.calls_to_g, performance, stats.mean_c);
            }
            Ok(Some(TrialRecord { unit, points: recorder.points, g_computed: None, path: None }))
        }
    }
}

/// Runs every trial of `experiment` on a pool of `workers` threads. Results do not depend on
/// `workers` or on the order trials finish in. A trial that fails stops the others; the
/// outcome then holds the trials that finished and the first failure (`RunOutcome::failure`),
/// so that a caller can keep them. The error is only for a run that cannot start (its thread
/// pool).
pub fn run(
    experiment: &Experiment,
    backend: &dyn Backend,
    workers: usize,
    stop: &AtomicBool,
    progress: &ProgressFn<'_>,
) -> anyhow::Result<RunOutcome> {
    let start = Instant::now();
    let units = units(experiment);
    let planned = units.len();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(workers.max(1)).build()?;
    let done = Mutex::new(0usize);
    let results: Vec<anyhow::Result<Option<TrialRecord>>> = pool.install(|| {
        units
            .par_iter()
            .map(|&unit| {
                let result = run_unit(experiment, unit, backend, stop);
                if let Ok(Some(_)) = &result {
                    let mut d = done.lock().unwrap_or_else(|e| e.into_inner());
                    *d += 1;
                    progress(*d, planned, &unit);
                }
                if result.is_err() {
                    // One failed trial stops the others early; its error is reported.
                    stop.store(true, Ordering::Relaxed);
                }
                result
            })
            .collect()
    });
    let mut records = Vec::new();
    let mut failure = None;
    for r in results {
        match r {
            Ok(Some(record)) => records.push(record),
            Ok(None) => {}
            Err(e) => {
                failure.get_or_insert_with(|| format!("{e:#}"));
            }
        }
    }
    records.sort_by_key(|r| r.unit);
    let interrupted = records.len() < planned;
    Ok(RunOutcome { records, planned, interrupted, failure, wall: start.elapsed() })
}
