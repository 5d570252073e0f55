//! Sweeps: a TOML grid over experiments, seeds and parameters, run trial by trial with one
//! result file per trial (written atomically), so that a sweep resumes after any crash
//! without losing or duplicating a trial, and can be spread over a Slurm job array.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use serde::{Deserialize, Serialize};
use stepstone_evaluator::Kernel;
use stepstone_shared::ConfigError;

use crate::eval::Backend;
use crate::experiment::{Experiment, Overrides, repeated};
use crate::runner::{self, Point, RunOutcome, TrialRecord, Unit};

/// A sweep file as written. Unknown keys are an error.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SweepFile {
    pub name: String,
    /// Presets or experiment files (relative to the sweep file).
    pub experiments: Vec<String>,
    /// Experiment seeds; default: each experiment's own.
    #[serde(default)]
    pub seeds: Vec<u64>,
    /// Trials per reward and setting; default: each experiment's own.
    pub trials: Option<u32>,
    /// Generations (episodes); default: each experiment's own.
    pub generations: Option<u32>,
    #[serde(default)]
    pub grid: Grid,
}

/// Parameters swept in every experiment.
#[derive(Clone, Debug, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Grid {
    /// Coupling values (homogeneous rover domain, or the stateless threshold).
    #[serde(default)]
    pub coupling: Vec<u32>,
    /// Team sizes (homogeneous rover domain: `rovers = [n]`).
    #[serde(default)]
    pub rovers: Vec<u32>,
}

/// One experiment of the sweep at one seed and grid point.
#[derive(Clone, Debug)]
pub struct Cell {
    /// `<experiment>-seed<s>[-coupling<c>][-rovers<n>]`, the name of its results folder.
    pub name: String,
    pub experiment: Experiment,
}

/// A checked sweep: its cells and every trial, numbered.
#[derive(Clone, Debug)]
pub struct Sweep {
    pub file: SweepFile,
    pub cells: Vec<Cell>,
    /// `(cell, unit)` of trial `i`.
    pub trials: Vec<(usize, Unit)>,
}

impl Sweep {
    /// A sweep file's text; the experiment files it names are read from under `base` (the
    /// file's folder: `commands::sweep` reads the file and names it in every error).
    pub fn parse(text: &str, base: &Path) -> Result<Sweep, ConfigError> {
        let file: SweepFile = toml::from_str(text).map_err(|e| ConfigError::new("sweep", e.message().to_string()))?;
        if file.name.is_empty() || file.name.contains(['/', '\\']) {
            return Err(ConfigError::new("name", "must be a non-empty name without slashes"));
        }
        if file.experiments.is_empty() {
            return Err(ConfigError::new("experiments", "name at least one preset or experiment file"));
        }
        // A value listed twice would make two cells of one name: the same trials run twice, and
        // both aggregated into one results folder.
        repeated("experiments", &file.experiments)?;
        // An empty list reads as one left out (each experiment's own seed, no grid over that
        // parameter): written out, it is more likely a mistake than a way to say that.
        let raw: toml::Table = toml::from_str(text).map_err(|e| ConfigError::new("sweep", e.message().to_string()))?;
        let grid = raw.get("grid").and_then(toml::Value::as_table);
        let lists = [
            ("seeds", raw.get("seeds")),
            ("grid.coupling", grid.and_then(|g| g.get("coupling"))),
            ("grid.rovers", grid.and_then(|g| g.get("rovers"))),
        ];
        for (field, value) in lists {
            if value.and_then(toml::Value::as_array).is_some_and(Vec::is_empty) {
                return Err(ConfigError::new(field, "is empty: list at least one value, or leave it out"));
            }
        }
        repeated("seeds", &file.seeds)?;
        repeated("grid.coupling", &file.grid.coupling)?;
        repeated("grid.rovers", &file.grid.rovers)?;
        let seeds: Vec<Option<u64>> =
            if file.seeds.is_empty() { vec![None] } else { file.seeds.iter().map(|&s| Some(s)).collect() };
        let couplings: Vec<Option<u32>> = if file.grid.coupling.is_empty() {
            vec![None]
        } else {
            file.grid.coupling.iter().map(|&c| Some(c)).collect()
        };
        let rovers: Vec<Option<u32>> =
            if file.grid.rovers.is_empty() { vec![None] } else { file.grid.rovers.iter().map(|&r| Some(r)).collect() };
        let mut cells = Vec::new();
        for spec in &file.experiments {
            let resolved = if crate::experiment::PRESETS.iter().any(|(n, _)| n == spec) {
                spec.clone()
            } else {
                base.join(spec).display().to_string()
            };
            for &seed in &seeds {
                for &coupling in &couplings {
                    for &n in &rovers {
                        let overrides = Overrides { trials: file.trials, generations: file.generations, seed };
                        let mut experiment = Experiment::load(&resolved, &overrides)
                            .map_err(|e| e.within(&format!("experiments[{spec}]: ")))?;
                        if coupling.is_some() && experiment.swept.is_some() {
                            return Err(ConfigError::new(
                                "grid.coupling",
                                format!("experiment `{spec}` already sweeps the coupling itself"),
                            ));
                        }
                        if coupling.is_some() || n.is_some() {
                            let mut ef = experiment.file.clone();
                            if let Some(rover) = &mut ef.rover {
                                if let Some(c) = coupling {
                                    rover.domain.coupling = Some(c);
                                    rover.domain.requirements = None;
                                }
                                if let Some(n) = n {
                                    rover.domain.rovers = vec![n];
                                }
                            } else if let Some(stateless) = &mut ef.stateless {
                                if let Some(c) = coupling {
                                    stateless.coupling = c;
                                }
                                if n.is_some() {
                                    return Err(ConfigError::new("grid.rovers", "only for the rover domain"));
                                }
                            }
                            let text = toml::to_string(&ef).map_err(|e| ConfigError::new("sweep", e.to_string()))?;
                            experiment = Experiment::parse(&text, &Overrides::default())
                                .map_err(|e| e.within(&format!("experiments[{spec}]: ")))?;
                        }
                        let mut name = format!("{}-seed{}", experiment.name, experiment.seed);
                        if let Some(c) = coupling {
                            name.push_str(&format!("-coupling{c}"));
                        }
                        if let Some(n) = n {
                            name.push_str(&format!("-rovers{n}"));
                        }
                        if let Some(other) = cells.iter().find(|c: &&Cell| c.name == name) {
                            return Err(ConfigError::new(
                                format!("experiments[{spec}]"),
                                format!(
                                    "its cell `{name}` is also a cell of another experiment named `{}`: \
                                     give the experiments different names",
                                    other.experiment.name
                                ),
                            ));
                        }
                        cells.push(Cell { name, experiment });
                    }
                }
            }
        }
        let trials = cells
            .iter()
            .enumerate()
            .flat_map(|(c, cell)| runner::units(&cell.experiment).into_iter().map(move |u| (c, u)))
            .collect();
        Ok(Sweep { file, cells, trials })
    }

    /// The file of trial `i` under `out`.
    pub fn trial_path(out: &Path, i: usize) -> PathBuf {
        out.join("trials").join(format!("{i:07}.json"))
    }

    /// Indices of the trials without a result file.
    pub fn missing(&self, out: &Path) -> Vec<usize> {
        (0..self.trials.len()).filter(|&i| !Sweep::trial_path(out, i).exists()).collect()
    }

    /// Runs trial `i` with `backend` and writes its file (write, then rename).
    pub fn run_trial(&self, out: &Path, i: usize, backend: &dyn Backend, stop: &AtomicBool) -> anyhow::Result<bool> {
        let (c, unit) = self.trials[i];
        let Some(record) = runner::run_unit(&self.cells[c].experiment, unit, backend, stop)? else { return Ok(false) };
        let file = TrialFile::from_record(i, &self.cells[c].name, &record);
        let path = Sweep::trial_path(out, i);
        std::fs::create_dir_all(path.parent().expect("trial files live in a folder"))?;
        crate::results::write_atomic(&path, serde_json::to_string(&file)?.as_bytes())?;
        Ok(true)
    }

    /// The finished records of cell `c`, read back from their files.
    pub fn records(&self, out: &Path, c: usize) -> anyhow::Result<Vec<TrialRecord>> {
        let mut records = Vec::new();
        for (i, &(cell, unit)) in self.trials.iter().enumerate() {
            if cell != c {
                continue;
            }
            let path = Sweep::trial_path(out, i);
            let Ok(text) = std::fs::read_to_string(&path) else { continue };
            let file: TrialFile =
                serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            if file.index != i
                || file.cell != self.cells[c].name
                || file.reward != unit.reward.name()
                || file.trial != unit.trial
            {
                anyhow::bail!(
                    "{}: belongs to another sweep (cell {}, trial {})",
                    path.display(),
                    file.cell,
                    file.trial
                );
            }
            records.push(file.into_record(unit));
        }
        Ok(records)
    }

    /// The outcome of cell `c` as far as its trial files go.
    pub fn outcome(&self, out: &Path, c: usize) -> anyhow::Result<RunOutcome> {
        let records = self.records(out, c)?;
        let planned = self.trials.iter().filter(|(cell, _)| *cell == c).count();
        Ok(RunOutcome {
            interrupted: records.len() < planned,
            records,
            planned,
            failure: None,
            wall: std::time::Duration::ZERO,
        })
    }
}

/// One trial's result file.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrialFile {
    pub index: usize,
    pub cell: String,
    pub reward: String,
    pub trial: u32,
    pub variant: usize,
    /// `[step, calls_to_g, performance, mean_c or null]`.
    pub points: Vec<(u32, u64, f64, Option<f64>)>,
    pub g_computed: Option<u64>,
}

impl TrialFile {
    fn from_record(index: usize, cell: &str, r: &TrialRecord) -> TrialFile {
        TrialFile {
            index,
            cell: cell.to_string(),
            reward: r.unit.reward.name().to_string(),
            trial: r.unit.trial,
            variant: r.unit.variant,
            points: r.points.iter().map(|p| (p.step, p.calls_to_g, p.performance, p.mean_c)).collect(),
            g_computed: r.g_computed,
        }
    }

    fn into_record(self, unit: Unit) -> TrialRecord {
        TrialRecord {
            unit,
            points: self
                .points
                .into_iter()
                .map(|(step, calls_to_g, performance, mean_c)| Point { step, calls_to_g, performance, mean_c })
                .collect(),
            g_computed: self.g_computed,
            path: None,
        }
    }
}

/// `0-3,7,9-12`: indices as ranges, for Slurm's `--array`.
pub fn ranges(indices: &[usize]) -> String {
    let mut parts = Vec::new();
    let mut k = 0;
    while k < indices.len() {
        let start = indices[k];
        let mut end = start;
        while k + 1 < indices.len() && indices[k + 1] == end + 1 {
            k += 1;
            end = indices[k];
        }
        parts.push(if start == end { start.to_string() } else { format!("{start}-{end}") });
        k += 1;
    }
    parts.join(",")
}

/// Slurm's default `MaxArraySize`: task ids stay below it; larger sweeps are split.
pub const MAX_ARRAY_SIZE: usize = 1001;

/// The job-array script: task `t` of a submission with `STEPSTONE_OFFSET=o` runs trials
/// `(o + t) * chunk ..` (at most `chunk` of them).
#[allow(clippy::too_many_arguments)]
pub fn slurm_script(
    sweep_file: &Path,
    out: &Path,
    exe: &Path,
    name: &str,
    tasks: usize,
    chunk: usize,
    max_running: usize,
    kernel: stepstone_evaluator::Kernel,
) -> String {
    let last = tasks.min(MAX_ARRAY_SIZE - 1).saturating_sub(1);
    format!(
        "#!/bin/bash\n\
         # stepstone sweep `{name}`: one array task per {chunk} trial(s). Submit with\n\
         #   sbatch {script}\n\
         # and resubmit only missing tasks with --array=LIST (see `stepstone sweep status`).\n\
         #SBATCH --job-name=stepstone-{name}\n\
         #SBATCH --array=0-{last}%{max_running}\n\
         #SBATCH --cpus-per-task=1\n\
         #SBATCH --output={logs}/%A_%a.out\n\
         set -euo pipefail\n\
         task=$(( ${{STEPSTONE_OFFSET:-0}} + SLURM_ARRAY_TASK_ID ))\n\
         exec {exe} sweep run-trial {file} --out {out} --index $(( task * {chunk} )) --count {chunk} --kernel {kernel}\n",
        script = out.join("slurm").join("sweep.sbatch").display(),
        logs = out.join("slurm").join("logs").display(),
        exe = exe.display(),
        file = sweep_file.display(),
        out = out.display(),
        kernel = kernel.name(),
    )
}

/// What a sweep's folder records of the sweep its trial files belong to, in `sweep.json`:
/// every cell's name and resolved experiment, and the kernel the trials run with. Trial files
/// are numbered, so a changed sweep file (another seed, grid value, generation count) run into
/// the same folder would take the old files for its own trials; with the record it is refused.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub name: String,
    pub kernel: String,
    pub cells: Vec<ManifestCell>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ManifestCell {
    pub name: String,
    /// The cell's resolved experiment ([`crate::results::config_toml`]).
    pub config: String,
}

impl Sweep {
    /// The record of the sweep in its folder `out`.
    pub fn manifest_path(out: &Path) -> PathBuf {
        out.join("sweep.json")
    }

    /// The record of the sweep in the folder `out`, if it has one.
    pub fn read_manifest(out: &Path) -> Result<Option<Manifest>, String> {
        let path = Sweep::manifest_path(out);
        match std::fs::read_to_string(&path) {
            Ok(text) => serde_json::from_str(&text)
                .map(Some)
                .map_err(|e| format!("{}: not a sweep's record: {e}", path.display())),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(format!("{}: {e}", path.display())),
        }
    }

    fn manifest_cells(&self) -> Vec<ManifestCell> {
        self.cells
            .iter()
            .map(|c| ManifestCell { name: c.name.clone(), config: crate::results::config_toml(&c.experiment) })
            .collect()
    }

    /// Checks that the folder `out` holds this sweep's trials (or none yet). With `kernel`
    /// (the commands that run trials) the kernel must give the recorded one's bits (the same
    /// kernel, or both exact), and a folder with no record yet gets this sweep's.
    pub fn claim_folder(&self, out: &Path, kernel: Option<Kernel>) -> Result<(), String> {
        let path = Sweep::manifest_path(out);
        let recorded = match Sweep::read_manifest(out)? {
            Some(recorded) => recorded,
            None => {
                let Some(kernel) = kernel else { return Ok(()) };
                let manifest = Manifest {
                    name: self.file.name.clone(),
                    kernel: kernel.name().to_string(),
                    cells: self.manifest_cells(),
                };
                let text = serde_json::to_string_pretty(&manifest).map_err(|e| e.to_string())?;
                // A name of this process's own: array tasks may write the record at once (the
                // same text), and each rename is of a whole file.
                let tmp = out.join(format!("sweep.json.{}.tmp", std::process::id()));
                return std::fs::write(&tmp, text)
                    .and_then(|()| std::fs::rename(&tmp, &path))
                    .map_err(|e| format!("{}: {e}", path.display()));
            }
        };
        let another = |what: String| {
            format!(
                "{} holds the trials of another sweep ({what}); give this one another --out, or remove the folder \
                 to start over",
                out.display()
            )
        };
        let mine = self.manifest_cells();
        for (k, (a, b)) in recorded.cells.iter().zip(&mine).enumerate() {
            if a.name != b.name {
                return Err(another(format!("its cell {k} is `{}`, this sweep's `{}`", a.name, b.name)));
            }
            if a.config != b.config && !same_trials(&a.config, &self.cells[k].experiment) {
                return Err(another(format!("cell `{}` differs: generations, trials or a parameter changed", a.name)));
            }
        }
        if recorded.cells.len() != mine.len() {
            return Err(another(format!("{} cells, this sweep {}", recorded.cells.len(), mine.len())));
        }
        if let Some(kernel) = kernel {
            let same_bits = match Kernel::from_name(&recorded.kernel) {
                Some(r) => r == kernel || (r.exact() && kernel.exact()),
                None => false,
            };
            if !same_bits {
                return Err(format!(
                    "{}: its trials ran with kernel `{}`, whose bits `{}` does not give: pass --kernel {} (or use \
                     another --out)",
                    out.display(),
                    recorded.kernel,
                    kernel.name(),
                    recorded.kernel
                ));
            }
        }
        Ok(())
    }
}

/// Whether a cell's experiment as the sweep's record has it (`recorded`, a `config.toml`) runs
/// the trials `mine` runs, though its text differs: the record was written by a stepstone that
/// wrote the experiment otherwise (a field added since, which its default fills in) or with
/// another description (a preset's text edited), neither of which changes a trial. Both are
/// read as this stepstone reads them and compared as it writes them, descriptions left out.
fn same_trials(recorded: &str, mine: &Experiment) -> bool {
    let written = |e: &Experiment| {
        let mut e = e.clone();
        e.file.description.clear();
        crate::results::config_toml(&e)
    };
    Experiment::parse(recorded, &Overrides::default()).is_ok_and(|r| written(&r) == written(mine))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_compress() {
        assert_eq!(ranges(&[0, 1, 2, 3, 7, 9, 10, 11, 12]), "0-3,7,9-12");
        assert_eq!(ranges(&[5]), "5");
        assert_eq!(ranges(&[]), "");
    }
}
