//! The self-describing results folder of a run (format in `results/README.md`).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::Serialize;
use stepstone_shared::RewardKind;

use crate::experiment::Experiment;
use crate::runner::{RunOutcome, TrialRecord};
use crate::stats::{Estimate, estimate};

/// A run's output folder, made by [`prepare_dir`], with the folders that call created.
#[derive(Debug)]
pub struct OutputDir {
    pub path: PathBuf,
    /// The folders [`prepare_dir`] created, the innermost first (`path` itself, then its
    /// parents that were missing too).
    created: Vec<PathBuf>,
}

impl OutputDir {
    /// Removes the folders [`prepare_dir`] created, for a run that could not start. Only empty
    /// ones: whatever anybody wrote into them since stays.
    pub fn discard(&self) {
        for dir in &self.created {
            if std::fs::remove_dir(dir).is_err() {
                return;
            }
        }
    }
}

/// Picks and creates the output folder before any work starts: `out` as given, or
/// `results/<date>-<name>` (with `-2`, `-3`, ... when taken). Fails if it cannot be written.
pub fn prepare_dir(out: Option<&Path>, experiment: &Experiment) -> Result<OutputDir, String> {
    let dir = match out {
        Some(dir) => dir.to_path_buf(),
        None => first_free(&format!("results/{}-{}", utc_date(), experiment.name)),
    };
    let created: Vec<PathBuf> =
        dir.ancestors().take_while(|d| !d.as_os_str().is_empty() && !d.exists()).map(Path::to_path_buf).collect();
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: cannot create the output folder: {e}", dir.display()))?;
    let made = OutputDir { path: dir, created };
    let probe = made.path.join(".stepstone-write-test");
    if let Err(e) = std::fs::write(&probe, b"") {
        made.discard();
        return Err(format!("{}: output folder is not writable: {e}", made.path.display()));
    }
    let _ = std::fs::remove_file(probe);
    Ok(made)
}

/// `base`, or the first of `base-2`, `base-3`, ... that does not exist.
fn first_free(base: &str) -> PathBuf {
    let mut dir = PathBuf::from(base);
    let mut k = 2;
    while dir.exists() {
        dir = PathBuf::from(format!("{base}-{k}"));
        k += 1;
    }
    dir
}

/// Today's date, UTC, `YYYY-MM-DD`.
pub fn utc_date() -> String {
    utc_date_at(std::time::SystemTime::now())
}

/// The UTC date of `time`, `YYYY-MM-DD` (1970-01-01 for a time before it).
fn utc_date_at(time: std::time::SystemTime) -> String {
    let days = time.duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs() / 86_400) as i64;
    civil_date(days)
}

/// The date `days` days after 1970-01-01, `YYYY-MM-DD` (proleptic Gregorian).
fn civil_date(days: i64) -> String {
    // Civil from days (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + (month <= 2) as i64;
    format!("{year:04}-{month:02}-{day:02}")
}

/// Writes a file atomically (write then rename), so a crash never leaves half a file.
pub fn write_atomic(path: &Path, contents: &[u8]) -> std::io::Result<()> {
    let tmp = path.with_extension(format!("{}.tmp", path.extension().and_then(|e| e.to_str()).unwrap_or("")));
    std::fs::write(&tmp, contents)?;
    std::fs::rename(&tmp, path)
}

/// The resolved experiment as TOML.
pub fn config_toml(experiment: &Experiment) -> String {
    let mut file = experiment.file.clone();
    file.record_every = Some(experiment.record_every);
    let body = toml::to_string(&file).unwrap_or_else(|e| format!("# cannot encode: {e}\n"));
    format!("# The fully resolved experiment of this run: `stepstone run config.toml` repeats it.\n{body}")
}

/// `curves.csv`: one row per recorded point of every finished trial.
pub fn curves_csv(experiment: &Experiment, records: &[TrialRecord]) -> String {
    let step = experiment.variants[0].setting.step_name();
    let has_c = experiment.rewards.contains(&RewardKind::Dpp);
    let mut out = format!("reward,trial,{step},calls_to_g,performance");
    if has_c {
        out.push_str(",mean_c");
    }
    if let Some(name) = &experiment.swept {
        let _ = write!(out, ",{name}");
    }
    out.push('\n');
    for r in records {
        for p in &r.points {
            let _ =
                write!(out, "{},{},{},{},{}", r.unit.reward.name(), r.unit.trial, p.step, p.calls_to_g, p.performance);
            if has_c {
                out.push(',');
                if let Some(c) = p.mean_c {
                    let _ = write!(out, "{c}");
                }
            }
            if experiment.swept.is_some() {
                let _ = write!(out, ",{}", experiment.variants[r.unit.variant].value.unwrap_or(0));
            }
            out.push('\n');
        }
    }
    out
}

/// The mean curve of one (variant, reward) over its finished trials.
#[derive(Clone, Debug, Serialize)]
pub struct MeanCurve {
    pub variant: usize,
    pub value: Option<u32>,
    pub reward: RewardKind,
    pub trials: usize,
    pub steps: Vec<u32>,
    pub calls_to_g: Vec<f64>,
    pub performance: Vec<Estimate>,
    /// Mean `c_i` per point, D++ only.
    pub mean_c: Option<Vec<Estimate>>,
    /// Mean of the real G evaluations per trial (rover domain).
    pub g_computed: Option<f64>,
}

/// Mean curves of every (variant, reward) with at least one finished trial.
pub fn mean_curves(experiment: &Experiment, records: &[TrialRecord]) -> Vec<MeanCurve> {
    let mut curves = Vec::new();
    for (v, variant) in experiment.variants.iter().enumerate() {
        for &reward in &experiment.rewards {
            let trials: Vec<&TrialRecord> =
                records.iter().filter(|r| r.unit.variant == v && r.unit.reward == reward).collect();
            let Some(first) = trials.first() else { continue };
            let n_points = trials.iter().map(|t| t.points.len()).min().unwrap_or(0);
            let column = |k: usize, f: &dyn Fn(&crate::runner::Point) -> f64| -> Vec<f64> {
                trials.iter().map(|t| f(&t.points[k])).collect()
            };
            let steps = first.points[..n_points].iter().map(|p| p.step).collect();
            let calls_to_g = (0..n_points).map(|k| estimate(&column(k, &|p| p.calls_to_g as f64)).mean).collect();
            let performance = (0..n_points).map(|k| estimate(&column(k, &|p| p.performance))).collect();
            let mean_c = (reward == RewardKind::Dpp)
                .then(|| (0..n_points).map(|k| estimate(&column(k, &|p| p.mean_c.unwrap_or(0.0)))).collect());
            let g_computed = first
                .g_computed
                .map(|_| trials.iter().map(|t| t.g_computed.unwrap_or(0) as f64).sum::<f64>() / trials.len() as f64);
            curves.push(MeanCurve {
                variant: v,
                value: variant.value,
                reward,
                trials: trials.len(),
                steps,
                calls_to_g,
                performance,
                mean_c,
                g_computed,
            });
        }
    }
    curves
}

/// One line of `summary.json`.
#[derive(Clone, Debug, Serialize)]
pub struct SummaryEntry {
    pub reward: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub coupling: Option<u32>,
    pub trials: usize,
    /// Performance at the last generation or episode: mean, sd, 95% interval.
    pub final_performance: Estimate,
    /// Mean logical calls to G over the whole run.
    pub final_calls_to_g: f64,
    /// Mean G evaluations really computed over the whole run (rover domain).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub g_computed: Option<f64>,
    /// Mean calls to G at the first point where the mean curve reaches 90% of D++'s final
    /// mean; `null` if it never does (or D++ was not run).
    pub calls_to_g_to_90pct_of_dpp: Option<f64>,
}

#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub experiment: String,
    pub trials_planned: usize,
    pub trials_finished: usize,
    pub interrupted: bool,
    /// Why the run stopped early when a trial failed; absent otherwise (so that a complete
    /// run's summary is the same bytes as before the field existed).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub failure: Option<String>,
    pub results: Vec<SummaryEntry>,
}

pub fn summary(experiment: &Experiment, outcome: &RunOutcome, curves: &[MeanCurve]) -> Summary {
    let mut results = Vec::new();
    for curve in curves {
        let dpp_final = curves
            .iter()
            .find(|c| c.variant == curve.variant && c.reward == RewardKind::Dpp)
            .and_then(|c| c.performance.last())
            .map(|e| e.mean);
        let reach = dpp_final.and_then(|target| {
            curve.performance.iter().position(|e| e.mean >= 0.9 * target).map(|k| curve.calls_to_g[k])
        });
        results.push(SummaryEntry {
            reward: curve.reward.name(),
            coupling: curve.value,
            trials: curve.trials,
            final_performance: curve.performance.last().copied().unwrap_or(estimate(&[])),
            final_calls_to_g: curve.calls_to_g.last().copied().unwrap_or(0.0),
            g_computed: curve.g_computed,
            calls_to_g_to_90pct_of_dpp: reach,
        });
    }
    Summary {
        experiment: experiment.name.clone(),
        trials_planned: outcome.planned,
        trials_finished: outcome.records.len(),
        interrupted: outcome.interrupted,
        failure: outcome.failure.clone(),
        results,
    }
}

/// Facts about the run for its README.
#[derive(Clone, Debug)]
pub struct Provenance {
    pub command: String,
    pub git_revision: String,
    pub cpu: String,
    pub versions: String,
    pub backend: String,
    pub kernel: String,
    pub workers: usize,
}

impl Provenance {
    pub fn collect(backend: String, kernel: String, workers: usize) -> Provenance {
        let command = std::env::args().map(|a| shell_quote(&a)).collect::<Vec<_>>().join(" ");
        let git = |args: &[&str]| {
            std::process::Command::new("git")
                .args(args)
                .output()
                .ok()
                .filter(|o| o.status.success())
                .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        };
        let git_revision = match git(&["rev-parse", "HEAD"]) {
            Some(rev) => {
                let dirty = git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
                if dirty { format!("{rev} (with uncommitted changes)") } else { rev }
            }
            None => format!("unknown (not a git checkout); stepstone {}", env!("CARGO_PKG_VERSION")),
        };
        let cpu = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|s| {
                s.lines()
                    .find(|l| l.starts_with("model name"))
                    .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
            })
            .unwrap_or_else(|| std::env::consts::ARCH.to_string());
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        Provenance {
            command,
            git_revision,
            cpu: format!("{cpu} ({cpus} CPUs available)"),
            versions: env!("STEPSTONE_VERSIONS").to_string(),
            backend,
            kernel,
            workers,
        }
    }
}

/// The CPU model name (from `/proc/cpuinfo`), or the architecture.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

/// `arg` as a POSIX shell reads it back: as it is when it has only safe characters, else in
/// single quotes (an empty one too).
fn shell_quote(arg: &str) -> String {
    if !arg.is_empty() && arg.chars().all(|c| c.is_ascii_alphanumeric() || "-_./=:,".contains(c)) {
        arg.to_string()
    } else {
        format!("'{}'", arg.replace('\'', "'\\''"))
    }
}

/// `README.md` of the results folder.
pub fn readme(
    experiment: &Experiment,
    outcome: &RunOutcome,
    provenance: &Provenance,
    summary: &Summary,
    plots: &[String],
) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# {}\n\n{}\n", experiment.name, experiment.description);
    let _ = writeln!(s, "| | |\n|---|---|");
    let _ = writeln!(s, "| command | `{}` |", provenance.command);
    let _ = writeln!(s, "| git revision | {} |", provenance.git_revision);
    let _ = writeln!(s, "| CPU | {} |", provenance.cpu);
    let _ = writeln!(s, "| versions | {} |", provenance.versions);
    let _ = writeln!(
        s,
        "| evaluation | {}, kernel {}, {} trial threads |",
        provenance.backend, provenance.kernel, provenance.workers
    );
    let _ = writeln!(s, "| wall time | {:.1} s |", outcome.wall.as_secs_f64());
    let status = match (&outcome.failure, outcome.interrupted) {
        // In a table cell: no line breaks, and its bars escaped.
        (Some(failure), _) => {
            format!("failed: {}; only finished trials are kept", failure.replace('\n', " ").replace('|', "\\|"))
        }
        (None, true) => "interrupted: only finished trials are kept".to_string(),
        (None, false) => "complete".to_string(),
    };
    let _ = writeln!(s, "| trials | {} of {} finished ({status}) |", outcome.records.len(), outcome.planned);
    let _ = writeln!(s, "| seed | {} |\n", experiment.seed);
    let _ = writeln!(s, "## Final performance (mean and 95% interval over trials)\n");
    let swept = experiment.swept.as_deref();
    let _ = writeln!(
        s,
        "| reward |{} trials | final performance | 95% interval | calls to G | calls to G to 90% of D++ final |",
        swept.map_or(String::new(), |n| format!(" {n} |"))
    );
    let _ = writeln!(s, "|---|{}---|---|---|---|---|", swept.map_or("", |_| "---|"));
    for e in &summary.results {
        let reach = e.calls_to_g_to_90pct_of_dpp.map_or("never".to_string(), |c| format!("{c:.0}"));
        let _ = writeln!(
            s,
            "| {} |{} {} | {:.4} | [{:.4}, {:.4}] | {:.0} | {} |",
            e.reward,
            e.coupling.map_or(String::new(), |c| format!(" {c} |")),
            e.trials,
            e.final_performance.mean,
            e.final_performance.ci95[0],
            e.final_performance.ci95[1],
            e.final_calls_to_g,
            reach
        );
    }
    let _ = writeln!(s, "\n## Files\n");
    let _ = writeln!(s, "- `config.toml`: the fully resolved experiment.");
    let _ =
        writeln!(s, "- `curves.csv`: every recorded point of every trial (regenerated, not committed, for big runs).");
    let _ = writeln!(s, "- `mean_curves.csv`: the mean curves with 95% intervals.");
    let _ = writeln!(s, "- `summary.json`: the table above, as data.");
    if experiment.paths {
        let _ = writeln!(s, "- `paths.json`: the champion team's paths in the trial with the best final performance.");
    }
    for p in plots {
        let _ = writeln!(s, "- `{p}`");
    }
    s
}

/// `mean_curves.csv`: the aggregated, down-sampled curves (small enough to commit).
pub fn mean_curves_csv(experiment: &Experiment, curves: &[MeanCurve]) -> String {
    let step = experiment.variants[0].setting.step_name();
    let mut out = format!("reward,{step},calls_to_g,performance_mean,performance_ci_low,performance_ci_high,mean_c");
    if let Some(name) = &experiment.swept {
        let _ = write!(out, ",{name}");
    }
    out.push('\n');
    for c in curves {
        for k in 0..c.steps.len() {
            let p = c.performance[k];
            let _ = write!(
                out,
                "{},{},{:.1},{},{},{},",
                c.reward.name(),
                c.steps[k],
                c.calls_to_g[k],
                p.mean,
                p.ci95[0],
                p.ci95[1]
            );
            if let Some(mc) = &c.mean_c {
                let _ = write!(out, "{}", mc[k].mean);
            }
            if experiment.swept.is_some() {
                let _ = write!(out, ",{}", c.value.unwrap_or(0));
            }
            out.push('\n');
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every day from 1600 to 2400 (the Gregorian rules for 1700, 1800, 1900, 2000 and 2100
    /// among them), against a calendar that counts days one at a time from the epoch.
    #[test]
    fn civil_dates_follow_the_calendar_day_by_day() {
        let leap = |y: i64| y % 4 == 0 && (y % 100 != 0 || y % 400 == 0);
        let days_in = |y: i64, m: i64| match m {
            2 if leap(y) => 29,
            2 => 28,
            4 | 6 | 9 | 11 => 30,
            _ => 31,
        };
        let text = |(y, m, d): (i64, i64, i64)| format!("{y:04}-{m:02}-{d:02}");
        let (mut date, mut day) = ((1970, 1, 1), 0);
        while date.0 < 2400 {
            assert_eq!(civil_date(day), text(date), "day {day}");
            let (y, m, d) = date;
            date = if d < days_in(y, m) {
                (y, m, d + 1)
            } else if m < 12 {
                (y, m + 1, 1)
            } else {
                (y + 1, 1, 1)
            };
            day += 1;
        }
        let (mut date, mut day) = ((1970, 1, 1), 0);
        while date.0 >= 1600 {
            assert_eq!(civil_date(day), text(date), "day {day}");
            let (y, m, d) = date;
            date = if d > 1 {
                (y, m, d - 1)
            } else if m > 1 {
                (y, m - 1, days_in(y, m - 1))
            } else {
                (y - 1, 12, 31)
            };
            day -= 1;
        }
        // A day is 86,400 s of the clock.
        let at = |secs: u64| utc_date_at(std::time::UNIX_EPOCH + std::time::Duration::from_secs(secs));
        assert_eq!((at(86_399), at(86_400)), ("1970-01-01".to_string(), "1970-01-02".to_string()));
        assert_eq!(at(20_809 * 86_400 + 43_200), civil_date(20_809));
        assert_eq!(utc_date().len(), 10);
    }

    #[test]
    fn command_lines_are_quoted_as_a_shell_reads_them() {
        for plain in ["fig5.3", "--out", "results/a-b_c.d=e:f,g"] {
            assert_eq!(shell_quote(plain), plain);
        }
        assert_eq!(shell_quote("my run.toml"), "'my run.toml'");
        assert_eq!(shell_quote("it's"), r"'it'\''s'");
        assert_eq!(shell_quote("$HOME"), "'$HOME'");
        assert_eq!(shell_quote(""), "''");
    }

    #[test]
    fn a_taken_folder_name_gets_the_next_free_number() {
        let root = std::env::temp_dir().join(format!("stepstone-free-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let base = root.join("2026-12-22-fig5.3");
        let base = base.to_str().unwrap();
        assert_eq!(first_free(base), PathBuf::from(base));
        std::fs::create_dir_all(base).unwrap();
        assert_eq!(first_free(base), PathBuf::from(format!("{base}-2")));
        std::fs::create_dir_all(format!("{base}-2")).unwrap();
        std::fs::create_dir_all(format!("{base}-4")).unwrap();
        assert_eq!(first_free(base), PathBuf::from(format!("{base}-3")));
        std::fs::remove_dir_all(&root).unwrap();
    }
}
