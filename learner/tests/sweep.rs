//! Sweeps: resumable after kill -9, trial files independent of where they ran, Slurm scripts.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("stepstone-sweep-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn stepstone(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_stepstone")).args(args).output().unwrap()
}

fn ok(args: &[&str]) -> String {
    let out = stepstone(args);
    assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

fn sweep_file(dir: &Path, generations: u32) -> PathBuf {
    let path = dir.join("sweep.toml");
    std::fs::write(
        &path,
        format!(
            "name = \"t\"\nexperiments = [\"exp.toml\", \"fig4.2\"]\nseeds = [4, 5]\ntrials = 3\ngenerations = {generations}\n[grid]\ncoupling = [2, 3]\n"
        ),
    )
    .unwrap();
    std::fs::write(
        dir.join("exp.toml"),
        "name = \"r\"\nrewards = [\"G\", \"Dpp\"]\n[rover.learner]\npool_size = 5\n[rover.domain]\nrovers = [5]\npois = 5\ncoupling = 2\n",
    )
    .unwrap();
    path
}

/// Everything in `out/trials`, sorted.
fn all_files(out: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> =
        std::fs::read_dir(out.join("trials")).map(|d| d.flatten().map(|e| e.path()).collect()).unwrap_or_default();
    files.sort();
    files
}

/// The finished trials: `*.json` (a kill between write and rename leaves a `*.json.tmp`).
fn trial_files(out: &Path) -> Vec<PathBuf> {
    all_files(out).into_iter().filter(|f| f.extension().is_some_and(|e| e == "json")).collect()
}

#[test]
fn a_sweep_killed_at_any_moment_resumes_without_losing_or_duplicating_a_trial() {
    let dir = temp("kill");
    let file = sweep_file(&dir, 150);
    let (file, clean, noisy) = (file.to_str().unwrap(), dir.join("clean"), dir.join("noisy"));
    ok(&["sweep", file, "--out", clean.to_str().unwrap(), "--in-process", "--workers", "2"]);
    let total = trial_files(&clean).len();
    // 2 seeds x 2 couplings, times 2 rewards x 3 trials (rover) and 3 rewards x 3 trials (fig4.2).
    assert_eq!(total, 2 * 2 * (2 * 3) + 2 * 2 * (3 * 3));
    // Kill -9 in the middle, twice, then finish.
    for _ in 0..2 {
        let mut child = Command::new(env!("CARGO_BIN_EXE_stepstone"))
            .args(["sweep", file, "--out", noisy.to_str().unwrap(), "--in-process", "--workers", "2"])
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let start = Instant::now();
        let before = trial_files(&noisy).len();
        while trial_files(&noisy).len() < before + 3 && start.elapsed() < Duration::from_secs(30) {
            std::thread::sleep(Duration::from_millis(5));
        }
        child.kill().unwrap();
        child.wait().unwrap();
    }
    let partial = trial_files(&noisy).len();
    assert!(partial < total, "the sweep finished before it was killed");
    // No half-written trial: every `.json` parses. A kill between writing a trial and renaming
    // it into place may leave its `.json.tmp`, which no command reads and the rerun replaces.
    for f in all_files(&noisy) {
        assert!(f.to_string_lossy().ends_with(".json") || f.to_string_lossy().ends_with(".json.tmp"), "stray {f:?}");
    }
    for f in trial_files(&noisy) {
        serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(&f).unwrap()).unwrap();
    }
    let status = ok(&["sweep", "status", file, "--out", noisy.to_str().unwrap()]);
    assert!(status.contains(&format!("{partial} of {total} trials done")), "{status}");
    ok(&["sweep", file, "--out", noisy.to_str().unwrap(), "--in-process"]);
    assert_eq!(trial_files(&noisy).len(), total);
    assert_eq!(all_files(&noisy).len(), total, "a .tmp left after the rerun");
    for (a, b) in trial_files(&clean).iter().zip(trial_files(&noisy)) {
        assert_eq!(std::fs::read_to_string(a).unwrap(), std::fs::read_to_string(&b).unwrap(), "{}", a.display());
    }
    ok(&["sweep", "aggregate", file, "--out", clean.to_str().unwrap(), "--no-plots"]);
    ok(&["sweep", "aggregate", file, "--out", noisy.to_str().unwrap(), "--no-plots"]);
    for cell in ["r-seed4-coupling2", "fig4.2-seed5-coupling3"] {
        let read = |root: &Path| std::fs::read_to_string(root.join(cell).join("curves.csv")).unwrap();
        assert_eq!(read(&clean), read(&noisy), "{cell}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn run_trial_by_index_writes_what_a_local_sweep_writes_and_slurm_scripts_are_sound() {
    let dir = temp("slurm");
    let file = sweep_file(&dir, 10);
    let file = file.to_str().unwrap();
    let (a, b) = (dir.join("a"), dir.join("b"));
    ok(&["sweep", file, "--out", a.to_str().unwrap(), "--workers", "1"]);
    ok(&["sweep", "run-trial", file, "--out", b.to_str().unwrap(), "--index", "4", "--count", "4"]);
    let names: Vec<String> =
        trial_files(&b).iter().map(|p| p.file_name().unwrap().to_string_lossy().to_string()).collect();
    assert_eq!(names, ["0000004.json", "0000005.json", "0000006.json", "0000007.json"]);
    for n in &names {
        let read = |root: &Path| std::fs::read_to_string(root.join("trials").join(n)).unwrap();
        assert_eq!(read(&a), read(&b), "{n}");
    }
    let printed = ok(&["sweep", file, "--out", b.to_str().unwrap(), "--slurm", "--chunk", "4", "--max-running", "3"]);
    let script = std::fs::read_to_string(b.join("slurm/sweep.sbatch")).unwrap();
    let total = trial_files(&a).len();
    assert!(script.contains(&format!("#SBATCH --array=0-{}%3", total.div_ceil(4) - 1)), "{script}");
    assert!(
        script.contains("sweep run-trial")
            && script.contains("--count 4")
            && script.contains("task * 4")
            && script.contains("--kernel portable"),
        "{script}"
    );
    assert!(printed.contains("sbatch"), "{printed}");
    // Status names the missing array tasks for resubmission with --array.
    let status = ok(&["sweep", "status", file, "--out", b.to_str().unwrap()]);
    assert!(status.contains("missing array tasks (chunk 4): 0,2-"), "{status}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn sweeps_larger_than_max_array_size_are_split() {
    let dir = temp("split");
    let path = dir.join("big.toml");
    std::fs::write(&path, "name = \"big\"\nexperiments = [\"fig4.3\"]\nseeds = [1, 2, 3, 4, 5]\ntrials = 50\n")
        .unwrap();
    let out = dir.join("out");
    let printed = ok(&["sweep", path.to_str().unwrap(), "--out", out.to_str().unwrap(), "--slurm"]);
    // 5 seeds x 9 couplings x 3 rewards x 50 trials = 6750 tasks: 7 submissions.
    assert_eq!(printed.matches("sbatch --export").count(), 7, "{printed}");
    assert!(printed.contains("STEPSTONE_OFFSET=6000 sbatch --export=ALL --array=0-749%16"), "{printed}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_sweep_of_the_stateless_domain_only_runs_in_process() {
    let dir = temp("stateless");
    let path = dir.join("s.toml");
    std::fs::write(&path, "name = \"s\"\nexperiments = [\"fig4.2\"]\ntrials = 1\n").unwrap();
    let out = dir.join("o");
    let run = stepstone(&["sweep", path.to_str().unwrap(), "--out", out.to_str().unwrap(), "--no-pin"]);
    let log = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{log}");
    // No evaluator processes started for trials that have no rollouts, and --no-pin named
    // as doing nothing.
    assert!(!log.contains(" on service "), "{log}");
    assert!(log.contains("s: warning: --no-pin changes nothing here"), "{log}");
    assert_eq!(trial_files(&out).len(), 3, "one trial of each reward");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_sweeps_fail_with_exit_2() {
    let dir = temp("bad");
    let path = dir.join("bad.toml");
    for file in ["e1.toml", "e2.toml"] {
        let experiment = "name = \"same\"\nrewards = [\"G\"]\n[rover.domain]\nrovers = [4]\npois = 4\ncoupling = 2\n";
        std::fs::write(dir.join(file), experiment).unwrap();
    }
    for (text, needle) in [
        ("name = \"x\"\nexperiments = []\n", "experiments"),
        ("name = \"x\"\nexperiments = [\"fig9.9\"]\n", "fig9.9"),
        ("name = \"x\"\nexperiments = [\"fig4.3\"]\nseedz = [1]\n", "seedz"),
        ("name = \"x\"\nexperiments = [\"fig4.3\"]\n[grid]\ncoupling = [2]\n", "already sweeps"),
        // A value listed twice: two cells of one name, which would run the same trials twice.
        ("name = \"x\"\nexperiments = [\"fig4.3\"]\nseeds = [1, 2, 1]\n", "seeds: `1` is listed twice"),
        ("name = \"x\"\nexperiments = [\"fig4.3\", \"fig4.3\"]\n", "experiments: `fig4.3` is listed twice"),
        ("name = \"x\"\nexperiments = [\"fig5.3\"]\n[grid]\ncoupling = [2, 2]\n", "grid.coupling: `2`"),
        ("name = \"x\"\nexperiments = [\"fig5.3\"]\n[grid]\nrovers = [4, 6, 4]\n", "grid.rovers: `4`"),
        // Two experiment files of one name.
        ("name = \"x\"\nexperiments = [\"e1.toml\", \"e2.toml\"]\n", "another experiment named `same`"),
        // An empty list, written out: it read as one left out.
        ("name = \"x\"\nexperiments = [\"fig5.3\"]\nseeds = []\n", "seeds: is empty"),
        ("name = \"x\"\nexperiments = [\"fig5.3\"]\n[grid]\ncoupling = []\n", "grid.coupling: is empty"),
        ("name = \"x\"\nexperiments = [\"fig5.3\"]\n[grid]\nrovers = []\n", "grid.rovers: is empty"),
        // A team too big for an evaluator process's samples: refused before the folder is made.
        ("name = \"x\"\nexperiments = [\"fig5.3\"]\n[grid]\nrovers = [30000]\n", "in-process"),
    ] {
        std::fs::write(&path, text).unwrap();
        let out = stepstone(&["sweep", path.to_str().unwrap(), "--out", dir.join("o").to_str().unwrap()]);
        assert_eq!(out.status.code(), Some(2), "{text}");
        assert!(
            String::from_utf8_lossy(&out.stderr).contains(needle),
            "{text}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(!dir.join("o").exists(), "{text}: the sweep's folder was made");
    }
    // A sweep file that is not there: named once, for each command that reads one.
    let (missing, o) = (dir.join("missing.toml"), dir.join("o"));
    for command in [&["sweep"][..], &["sweep", "status"], &["sweep", "aggregate"]] {
        let mut args = command.to_vec();
        args.extend([missing.to_str().unwrap(), "--out", o.to_str().unwrap()]);
        let out = stepstone(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert_eq!(err.matches("missing.toml").count(), 1, "{args:?}: {err}");
        assert!(err.contains("cannot read"), "{args:?}: {err}");
    }
    // Options for the evaluation of a local run, which would do nothing in a Slurm script.
    let rover = dir.join("rover.toml");
    std::fs::write(&rover, "name = \"y\"\nexperiments = [\"fig5.3\"]\n").unwrap();
    for (file, more, needle) in [
        (&rover, &["--slurm", "--workers", "2"][..], "--workers with --slurm"),
        (&rover, &["--slurm", "--no-pin"], "--no-pin with --slurm"),
    ] {
        let o = dir.join("o");
        let mut args = vec!["sweep", file.to_str().unwrap(), "--out", o.to_str().unwrap()];
        args.extend(more);
        let out = stepstone(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
        assert!(!dir.join("o").exists(), "{args:?}: the sweep's folder was made");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The folder records its sweep (`sweep.json`): a changed sweep file run, inspected or
/// aggregated into it is refused, naming what changed, and its trial files are left as they
/// were; a kernel with other bits is refused, an exact one with the same bits is not.
#[test]
fn a_changed_sweep_is_refused_in_the_folder_of_the_old_one() {
    let dir = temp("changed");
    let file = sweep_file(&dir, 4);
    let (f, out) = (file.to_str().unwrap(), dir.join("o"));
    let o = out.to_str().unwrap();
    ok(&["sweep", f, "--out", o, "--in-process", "--workers", "2"]);
    assert!(out.join("sweep.json").exists());
    let before: Vec<(PathBuf, Vec<u8>)> =
        trial_files(&out).into_iter().map(|p| (p.clone(), std::fs::read(p).unwrap())).collect();
    assert!(!before.is_empty());
    let original = std::fs::read_to_string(&file).unwrap();
    for (changed, needle) in [
        (original.replace("generations = 4", "generations = 5"), "differs"),
        (original.replace("seeds = [4, 5]", "seeds = [4, 6]"), "this sweep's `r-seed6-coupling2`"),
        (original.replace("coupling = [2, 3]", "coupling = [2, 3, 4]"), "its cell 2 is `r-seed5-coupling2`"),
        (original.replace("[\"exp.toml\", \"fig4.2\"]", "[\"exp.toml\"]"), "8 cells, this sweep 4"),
    ] {
        std::fs::write(&file, &changed).unwrap();
        for args in [
            vec!["sweep", f, "--out", o, "--in-process", "--workers", "2"],
            vec!["sweep", "status", f, "--out", o],
            vec!["sweep", "aggregate", f, "--out", o, "--no-plots"],
            vec!["sweep", "run-trial", f, "--out", o, "--index", "0", "--count", "1"],
            vec!["sweep", f, "--out", o, "--slurm"],
        ] {
            let run = stepstone(&args);
            let err = String::from_utf8_lossy(&run.stderr);
            assert_eq!(run.status.code(), Some(2), "{args:?}: {err}");
            assert!(err.contains("another sweep") && err.contains(needle), "{args:?}: {err}");
        }
    }
    let after: Vec<(PathBuf, Vec<u8>)> =
        trial_files(&out).into_iter().map(|p| (p.clone(), std::fs::read(p).unwrap())).collect();
    assert_eq!(before, after, "a refused sweep touched the trial files");
    assert!(!out.join("slurm").exists(), "a refused sweep wrote its Slurm script");
    // The sweep itself again: nothing to run, with an exact kernel of the same bits too.
    std::fs::write(&file, &original).unwrap();
    ok(&["sweep", f, "--out", o, "--in-process", "--workers", "2"]);
    ok(&["sweep", f, "--out", o, "--in-process", "--workers", "2", "--kernel", "scalar"]);
    ok(&["sweep", "aggregate", f, "--out", o, "--no-plots"]);
    let readme = std::fs::read_to_string(out.join("r-seed4-coupling2").join("README.md")).unwrap();
    assert!(readme.contains("kernel portable (exact: the same bits on every machine), as the sweep's folder records"));
    // A stateless cell ran no kernel.
    let readme = std::fs::read_to_string(out.join("fig4.2-seed4-coupling2").join("README.md")).unwrap();
    assert!(readme.contains("kernel none (stateless domain: no rollouts)"), "{readme}");
    // A record written otherwise, for the same trials, is this sweep's: by an older stepstone
    // that did not write a field it now fills with its default, or before a description was
    // edited.
    let record = std::fs::read_to_string(out.join("sweep.json")).unwrap();
    let mut older: serde_json::Value = serde_json::from_str(&record).unwrap();
    for cell in older["cells"].as_array_mut().unwrap() {
        let config = cell["config"].as_str().unwrap();
        let config = config.lines().filter(|l| !l.starts_with("bounds = ")).collect::<Vec<_>>().join("\n");
        let config = if config.contains("description = ") {
            config.replace("description = \"", "description = \"Edited since. ")
        } else {
            config.replace("trials = ", "description = \"Added since.\"\ntrials = ")
        };
        cell["config"] = config.into();
    }
    std::fs::write(out.join("sweep.json"), serde_json::to_string_pretty(&older).unwrap()).unwrap();
    assert_ne!(std::fs::read_to_string(out.join("sweep.json")).unwrap(), record);
    ok(&["sweep", "status", f, "--out", o]);
    ok(&["sweep", f, "--out", o, "--in-process", "--workers", "2"]);
    // and one with another parameter is still another sweep's.
    let changed = record.replace("min_distance = 1.0", "min_distance = 1.5");
    assert_ne!(changed, record);
    std::fs::write(out.join("sweep.json"), &changed).unwrap();
    let run = stepstone(&["sweep", "status", f, "--out", o]);
    let err = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(2), "{err}");
    assert!(err.contains("another sweep") && err.contains("differs"), "{err}");
    std::fs::write(out.join("sweep.json"), &record).unwrap();
    // A damaged record is named, not taken for none.
    let record = std::fs::read(out.join("sweep.json")).unwrap();
    std::fs::write(out.join("sweep.json"), &record[..record.len() / 2]).unwrap();
    let run = stepstone(&["sweep", "status", f, "--out", o]);
    let err = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(2), "{err}");
    assert!(err.contains("sweep.json: not a sweep's record"), "{err}");
    std::fs::write(out.join("sweep.json"), &record).unwrap();
    if stepstone_evaluator::Kernel::Avx2.available() {
        let run = stepstone(&["sweep", f, "--out", o, "--in-process", "--kernel", "avx2"]);
        let err = String::from_utf8_lossy(&run.stderr);
        assert_eq!(run.status.code(), Some(2), "{err}");
        assert!(err.contains("kernel `portable`") && err.contains("--kernel portable"), "{err}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
