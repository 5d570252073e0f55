//! Short seeded runs whose qualitative outcome is pinned, and determinism of whole runs.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::AtomicBool;

use stepstone::eval::InProcess;
use stepstone::experiment::{Experiment, Overrides};
use stepstone::runner::{self, RunOutcome};
use stepstone_shared::RewardKind;

fn run(text: &str, workers: usize) -> RunOutcome {
    let e = Experiment::parse(text, &Overrides::default()).unwrap();
    let outcome = runner::run(&e, &InProcess::new(), workers, &AtomicBool::new(false), &|_, _, _| {}).unwrap();
    assert_eq!(outcome.failure, None);
    outcome
}

fn final_mean(outcome: &RunOutcome, reward: RewardKind) -> f64 {
    let finals: Vec<f64> = outcome
        .records
        .iter()
        .filter(|r| r.unit.reward == reward)
        .map(|r| r.points.last().unwrap().performance)
        .collect();
    finals.iter().sum::<f64>() / finals.len() as f64
}

#[test]
fn stateless_step_at_coupling_8_dpp_far_ahead_of_g_and_d() {
    let outcome = run(
        "name = \"s\"\ntrials = 8\nseed = 3\nrewards = [\"G\", \"D\", \"Dpp\"]\n[stateless]\ncoupling = 8\nepisodes = 3000",
        2,
    );
    let (g, d, dpp) = (
        final_mean(&outcome, RewardKind::G),
        final_mean(&outcome, RewardKind::D),
        final_mean(&outcome, RewardKind::Dpp),
    );
    assert!(dpp > 0.7, "D++ {dpp}");
    assert!(dpp > g + 0.4 && dpp > d + 0.3, "G {g}, D {d}, D++ {dpp}");
}

#[test]
fn rover_coupling_3_dpp_beats_g_after_a_few_hundred_generations() {
    let outcome = run(
        "name = \"r\"\ntrials = 6\nseed = 5\nrewards = [\"G\", \"Dpp\"]\n[rover.learner]\ngenerations = 300\n[rover.domain]\ncoupling = 3",
        2,
    );
    let (g, dpp) = (final_mean(&outcome, RewardKind::G), final_mean(&outcome, RewardKind::Dpp));
    assert!(dpp > 1.1 * g, "G {g}, D++ {dpp}");
}

/// In-process evaluation whose sessions after the first `good` fail to open; raising `stop`
/// first when it is given (as a run's evaluators that were stopped with it).
struct FailsAfter {
    good: usize,
    opened: std::sync::atomic::AtomicUsize,
    stop: Option<std::sync::Arc<AtomicBool>>,
}

impl stepstone::eval::Backend for FailsAfter {
    fn open(
        &self,
        domain: &stepstone_shared::Domain,
        world_seed: u64,
    ) -> anyhow::Result<Box<dyn stepstone::eval::Session>> {
        if self.opened.fetch_add(1, std::sync::atomic::Ordering::Relaxed) >= self.good {
            if let Some(stop) = &self.stop {
                stop.store(true, std::sync::atomic::Ordering::Relaxed);
            }
            anyhow::bail!("no evaluator for this trial");
        }
        InProcess::new().open(domain, world_seed)
    }

    fn name(&self) -> String {
        "fails-after".into()
    }
}

/// A trial that fails stops the run, and the trials that finished before it are in the
/// outcome with the failure: the same records an undisturbed run has for them.
#[test]
fn a_failed_trial_keeps_the_finished_ones() {
    let text = "name = \"f\"\ntrials = 3\nseed = 5\nrewards = [\"G\", \"Dpp\"]\n[rover.learner]\ngenerations = 20\npool_size = 4\n[rover.domain]\nrovers = [4]\npois = 4\ncoupling = 2";
    let whole = run(text, 1);
    let e = Experiment::parse(text, &Overrides::default()).unwrap();
    let backend = FailsAfter { good: 2, opened: Default::default(), stop: None };
    let outcome = runner::run(&e, &backend, 1, &AtomicBool::new(false), &|_, _, _| {}).unwrap();
    assert_eq!(outcome.failure.as_deref(), Some("no evaluator for this trial"));
    assert!(outcome.interrupted);
    assert_eq!((outcome.records.len(), outcome.planned), (2, 6));
    for record in &outcome.records {
        let same = whole.records.iter().find(|r| r.unit == record.unit).unwrap();
        assert_eq!(record.points, same.points);
    }
}

/// A trial that fails once the run is stopping (its evaluators stopped with it, as a Slurm
/// `scancel` signals them all) is a trial that did not finish: the run is interrupted, not
/// failed, and keeps the trials that finished.
#[test]
fn a_trial_that_fails_once_the_run_is_stopping_is_not_a_failure() {
    let text = "name = \"f\"\ntrials = 3\nseed = 5\nrewards = [\"G\", \"Dpp\"]\n[rover.learner]\ngenerations = 20\npool_size = 4\n[rover.domain]\nrovers = [4]\npois = 4\ncoupling = 2";
    let e = Experiment::parse(text, &Overrides::default()).unwrap();
    let stop = std::sync::Arc::new(AtomicBool::new(false));
    let backend = FailsAfter { good: 2, opened: Default::default(), stop: Some(std::sync::Arc::clone(&stop)) };
    let outcome = runner::run(&e, &backend, 1, &stop, &|_, _, _| {}).unwrap();
    assert_eq!(outcome.failure, None);
    assert!(outcome.interrupted);
    assert_eq!((outcome.records.len(), outcome.planned), (2, 6));
}

fn stepstone(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_stepstone")).args(args).output().unwrap()
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("stepstone-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn read(dir: &Path, file: &str) -> String {
    std::fs::read_to_string(dir.join(file)).unwrap_or_else(|e| panic!("{}: {e}", dir.join(file).display()))
}

#[test]
fn same_seed_same_curves_on_one_and_two_threads() {
    let base = temp("threads");
    std::fs::create_dir_all(&base).unwrap();
    let exp = base.join("tiny.toml");
    std::fs::write(
        &exp,
        "name = \"tiny\"\ntrials = 3\nseed = 11\nrewards = [\"G\", \"D\", \"Dpp\"]\n[rover.learner]\ngenerations = 25\npool_size = 4\n[rover.domain]\nrovers = [2, 2]\nrequirements = [1, 1]\npois = 5",
    )
    .unwrap();
    let (one, two) = (base.join("one"), base.join("two"));
    for (dir, workers) in [(&one, "1"), (&two, "2")] {
        let out = stepstone(&[
            "run",
            exp.to_str().unwrap(),
            "--out",
            dir.to_str().unwrap(),
            "--workers",
            workers,
            "--no-plots",
        ]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    assert_eq!(read(&one, "curves.csv"), read(&two, "curves.csv"));
    assert_eq!(read(&one, "summary.json"), read(&two, "summary.json"));
    // A different seed gives different curves.
    let other = base.join("other");
    let out =
        stepstone(&["run", exp.to_str().unwrap(), "--out", other.to_str().unwrap(), "--seed", "12", "--no-plots"]);
    assert!(out.status.success());
    assert_ne!(read(&one, "curves.csv"), read(&other, "curves.csv"));
    std::fs::remove_dir_all(&base).unwrap();
}

#[test]
fn results_folder_is_self_describing() {
    let dir = temp("folder");
    let out = stepstone(&["run", "fig5.8", "--trials", "2", "--generations", "5", "--out", dir.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let readme = read(&dir, "README.md");
    for needle in ["command", "git revision", "CPU", "versions", "wall time", "kernel"] {
        assert!(readme.contains(needle), "README lacks {needle}:\n{readme}");
    }
    // A stateless run has no rollouts, so no kernel ran; options for rollouts are named as
    // doing nothing (a warning: a script may pass them to every experiment).
    let stateless = temp("folder-stateless");
    let out = stepstone(&[
        "run",
        "fig4.2",
        "--trials",
        "1",
        "--no-plots",
        "--kernel",
        "scalar",
        "--no-pin",
        "--out",
        stateless.to_str().unwrap(),
    ]);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{log}");
    assert!(log.contains("fig4.2: warning: --no-pin, --kernel changes nothing here"), "{log}");
    let text = read(&stateless, "README.md");
    assert!(text.contains("| evaluation | in-process, kernel none (stateless domain: no rollouts)"), "{text}");
    std::fs::remove_dir_all(&stateless).unwrap();
    let curves = read(&dir, "curves.csv");
    assert!(curves.starts_with("reward,trial,generation,calls_to_g,performance,mean_c\n"), "{curves}");
    assert_eq!(curves.lines().count(), 1 + 2 * 5);
    let summary: serde_json::Value = serde_json::from_str(&read(&dir, "summary.json")).unwrap();
    assert_eq!(summary["results"][0]["reward"], "Dpp");
    assert!(summary["results"][0]["final_performance"]["ci95"].is_array());
    // The resolved config runs again as an experiment file.
    let config = read(&dir, "config.toml");
    let again = Experiment::parse(&config, &Overrides::default()).unwrap();
    assert_eq!(again.trials, 2);
    for file in ["paths.json", "paths.png", "paths.svg", "learning_curves.png", "calls_per_evaluation.svg"] {
        assert!(dir.join(file).exists(), "missing {file}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_run_into_an_earlier_runs_folder_leaves_none_of_its_plots() {
    let dir = temp("rerun");
    let path = dir.to_str().unwrap();
    let files = |ext: &str| -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .filter(|n| n.ends_with(ext))
            .collect();
        names.sort();
        names
    };
    // A sweep's plots (per coupling, and the finals), then a rover run's (paths too).
    let out = stepstone(&["run", "fig4.4", "--trials", "1", "--generations", "20", "--out", path]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(files(".png").contains(&"learning_curves_coupling_10.png".to_string()), "{:?}", files(".png"));
    std::fs::write(dir.join("notes.txt"), "mine").unwrap();
    std::fs::write(dir.join("my_plot.png"), "mine").unwrap();
    let out = stepstone(&["run", "fig5.4", "--trials", "1", "--generations", "3", "--out", path]);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{log}");
    assert!(log.contains("removed final_vs_coupling.png: an earlier run's"), "{log}");
    let plots = ["calls_per_evaluation", "learning_curves", "my_plot", "paths"];
    assert_eq!(files(".png"), plots.map(|p| format!("{p}.png")));
    assert_eq!(files(".svg"), ["calls_per_evaluation.svg", "learning_curves.svg", "paths.svg"]);
    // Without plots and without paths: none of the earlier run's is left, and the files
    // of other names stay.
    let out = stepstone(&["run", "fig4.2", "--trials", "1", "--generations", "20", "--no-plots", "--out", path]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(files(".png"), ["my_plot.png"]);
    assert!(files(".svg").is_empty(), "{:?}", files(".svg"));
    assert!(!dir.join("paths.json").exists());
    assert_eq!(read(&dir, "notes.txt"), "mine");
    assert!(read(&dir, "README.md").starts_with("# fig4.2"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn sweep_adds_its_column_and_the_final_plot() {
    let dir = temp("sweep");
    let out = stepstone(&["run", "fig4.4", "--trials", "2", "--generations", "30", "--out", dir.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let curves = read(&dir, "curves.csv");
    assert!(curves.starts_with("reward,trial,episode,calls_to_g,performance,mean_c,coupling\n"), "{curves}");
    assert!(curves.lines().any(|l| l.ends_with(",10")));
    assert!(dir.join("final_vs_coupling.png").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_experiments_fail_with_exit_2_before_any_work() {
    let base = temp("bad");
    std::fs::create_dir_all(&base).unwrap();
    let bad = base.join("bad.toml");
    let cases = [
        ("name = \"b\"\nrewards = [\"G\"]\n[rover.domain]\nrovers = [2]\ncoupling = 3", "rover.domain.coupling"),
        (
            "name = \"b\"\nrewards = [\"G\"]\n[rover.learner]\ngenerations = 0\n[rover.domain]\ncoupling = 3",
            "rover.learner.generations",
        ),
        (
            "name = \"b\"\nrewards = [\"G\"]\n[rover.domain]\ncoupling = 3\nobservation_radius = -4.0",
            "rover.domain.observation_radius",
        ),
        ("name = \"b\"\nrewards = [\"G\"]\n[rover.domain\ncoupling = 3", "experiment"),
        // A value twice: its trials would run twice and be reported as two settings.
        ("name = \"b\"\nrewards = [\"G\", \"G\"]\n[rover.domain]\ncoupling = 3", "rewards: `G` is listed twice"),
        (
            "name = \"b\"\nrewards = [\"G\"]\n[rover.domain]\ncoupling = 3\n[sweep]\ncoupling = [2, 3, 2]",
            "sweep.coupling: `2` is listed twice",
        ),
        // Too much to hold, to send or to allocate: checked before the folder is made.
        ("name = \"b\"\nrewards = [\"G\"]\ntrials = 2000000\n[rover.domain]\ncoupling = 3", "trials"),
        ("name = \"b\"\nrewards = [\"G\"]\n[rover.domain]\ncoupling = 3\nhidden = 4096", "in-process"),
        ("name = \"b\"\nrewards = [\"G\"]\n[rover.domain]\ncoupling = 3\nrovers = [40000]", "rover.domain"),
    ];
    for (text, field) in cases {
        std::fs::write(&bad, text).unwrap();
        let out_dir = base.join("never");
        let out = stepstone(&["run", bad.to_str().unwrap(), "--out", out_dir.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{text}: {err}");
        assert!(err.contains(field), "{text}: {err}");
        assert!(!out_dir.exists(), "{text}: work started");
    }
    // Options for evaluator processes with --in-process, which has none: named, not ignored.
    for (more, named) in [(["--no-pin"], "--no-pin"), (["--service=s"], "--service")] {
        let out_dir = base.join("never");
        let mut args = vec!["run", "fig5.3", "--in-process", "--out", out_dir.to_str().unwrap()];
        args.extend(more);
        let out = stepstone(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(named) && err.contains("--in-process"), "{args:?}: {err}");
        assert!(!out_dir.exists(), "{args:?}: work started");
    }
    // More evaluator processes than the services are sized for: bad input (exit 2), checked
    // before the folder is made; with --in-process, threads, any number.
    let out_dir = base.join("never");
    let out = stepstone(&["run", "fig5.3", "--workers", "65", "--out", out_dir.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("--workers") && err.contains("at most 64"), "{err}");
    assert!(!out_dir.exists(), "work started");
    let out = stepstone(&[
        "run",
        "fig5.3",
        "--workers",
        "65",
        "--in-process",
        "--trials",
        "1",
        "--generations",
        "1",
        "--no-plots",
        "--out",
        out_dir.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    std::fs::remove_dir_all(&out_dir).unwrap();
    let out = stepstone(&["run", "fig9.9"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("preset"));
    // An unwritable output folder (a path under a regular file).
    let file = base.join("file");
    std::fs::write(&file, "x").unwrap();
    let out = stepstone(&[
        "run",
        "fig5.3",
        "--trials",
        "1",
        "--generations",
        "1",
        "--out",
        file.join("sub").to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("sub"));
    std::fs::remove_dir_all(&base).unwrap();
}

/// A run whose stderr is closed (a pipe into `head` that has exited) finishes and writes its
/// results: a log line that cannot be written is dropped, not a panic. The same through two
/// evaluator processes, which share the learner's stderr.
#[test]
fn a_closed_stderr_does_not_stop_a_run() {
    let base = temp("closed-stderr");
    for (name, mode) in [("in-process", &["--in-process"][..]), ("pool", &["--workers", "2"][..])] {
        let out = base.join(name);
        let out_arg = out.to_str().unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_stepstone"))
            .args(["run", "fig5.3", "--trials", "1", "--generations", "30", "--no-plots", "--out", out_arg])
            .args(mode)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        // The read end closed before the first line: every write to stderr fails.
        drop(child.stderr.take());
        let status = child.wait().unwrap();
        assert!(status.success(), "{name}: {status}");
        assert!(read(&out, "curves.csv").lines().count() > 1, "{name}: no curves");
        assert!(read(&out, "README.md").contains("fig5.3"), "{name}");
    }
    // A failure still exits with its own code (an unknown preset: input, 2), not a panic's 101.
    let mut child = Command::new(env!("CARGO_BIN_EXE_stepstone"))
        .args(["run", "no-such-preset"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stderr.take());
    assert_eq!(child.wait().unwrap().code(), Some(2));
    let _ = std::fs::remove_dir_all(&base);
}

/// The files of `dir` named `files` against those of `expected`, byte for byte; a failure
/// names the first differing line.
fn assert_same_files(dir: &Path, expected: &Path, files: &[&str], regenerate: &str) {
    for file in files {
        let (got, want) = (read(dir, file), read(expected, file));
        if got != want {
            let line = got
                .lines()
                .zip(want.lines())
                .position(|(a, b)| a != b)
                .unwrap_or(got.lines().count().min(want.lines().count()));
            panic!(
                "{file} differs from {} at line {}:\n  got  {:?}\n  want {:?}\nIf the change of results is meant: {regenerate}",
                expected.join(file).display(),
                line + 1,
                got.lines().nth(line).unwrap_or("(end)"),
                want.lines().nth(line).unwrap_or("(end)"),
            );
        }
    }
}

/// `results/fig4.2`, committed, is what `stepstone run fig4.2` writes today, bit for bit
/// (the stateless domain: the seed streams, the Monte Carlo learners, the statistics and the
/// writers; a second in this profile). The rover folders take minutes each; the golden runs
/// below pin that path.
#[test]
fn committed_fig4_2_is_reproduced_bit_for_bit() {
    let dir = temp("fig4.2");
    let out = stepstone(&["run", "fig4.2", "--no-plots", "--out", dir.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let committed = Path::new(env!("CARGO_MANIFEST_DIR")).join("../results/fig4.2");
    let again = "rerun every committed folder (`scripts/reproduce.sh`), not only this one";
    assert_same_files(&dir, &committed, &["mean_curves.csv", "summary.json"], again);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Every preset's and variant's committed folder holds the experiment that
/// `scripts/reproduce.sh` runs into it, resolved: `results/<name>/config.toml` is what the
/// preset `<name>` (or, for a variant, `scripts/ablations/<name>.toml`) resolves to today, and
/// it resolves to itself, so `stepstone run config.toml` repeats the run it describes. A
/// default or field changed since a folder was computed fails here, naming the folder to run
/// again.
#[test]
fn committed_results_hold_their_experiments_resolved() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let variants: Vec<String> = std::fs::read_dir(root.join("scripts/ablations"))
        .unwrap()
        .filter_map(|entry| {
            let path = entry.unwrap().path();
            (path.extension()? == "toml").then(|| path.file_stem().unwrap().to_str().unwrap().to_string())
        })
        .collect();
    assert!(!variants.is_empty(), "no variants in scripts/ablations/");
    let resolve = |spec: &str| {
        let experiment = Experiment::load(spec, &Overrides::default()).unwrap_or_else(|e| panic!("{spec}: {e}"));
        stepstone::results::config_toml(&experiment)
    };
    // Every preset of SPEC section 7 and every variant has its folder. (Other folders, such as
    // the `results/<date>-<name>/` of a run on this checkout, are not checked.)
    let presets = stepstone::experiment::PRESETS.iter().map(|(name, _)| (name.to_string(), false));
    for (name, variant) in presets.chain(variants.iter().map(|name| (name.clone(), true))) {
        let (source, shown) = if variant {
            let file = format!("scripts/ablations/{name}.toml");
            (root.join(&file).to_str().unwrap().to_string(), file)
        } else {
            (name.clone(), format!("the preset {name}"))
        };
        let config = root.join(format!("results/{name}/config.toml"));
        let again = format!("run `scripts/reproduce.sh {name}` again");
        let committed = std::fs::read_to_string(&config).unwrap_or_else(|e| panic!("results/{name}: {e}: {again}"));
        assert_eq!(resolve(&source), committed, "results/{name}/config.toml is not {shown} resolved: {again}");
        assert_eq!(resolve(config.to_str().unwrap()), committed, "results/{name}: {again}");
    }
}

/// Short rover runs with the exact kernel against the files in `tests/golden` (see its
/// README): the world, the rollout, G, D and D++ of one type and of three, rover failures,
/// mutation, team shuffles and selection, and the champion's paths, bit for bit on any
/// machine.
#[test]
fn golden_rover_runs_are_reproduced_bit_for_bit() {
    let golden = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden");
    for (name, files) in [
        ("rover-failures", &["curves.csv", "summary.json", "paths.json"][..]),
        ("rover-types", &["curves.csv", "summary.json"][..]),
    ] {
        let dir = temp(name);
        let experiment = golden.join(format!("{name}.toml"));
        let (experiment, to) = (experiment.to_str().unwrap(), dir.to_str().unwrap());
        let out = stepstone(&["run", experiment, "--kernel", "portable", "--in-process", "--no-plots", "--out", to]);
        assert!(out.status.success(), "{name}: {}", String::from_utf8_lossy(&out.stderr));
        let again = format!("regenerate tests/golden/{name}/ as tests/golden/README.md says");
        assert_same_files(&dir, &golden.join(name), files, &again);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
