//! Multi-process evaluation over iceoryx2: determinism, faults and malformed input.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use stepstone::ipc::{PoolOptions, ProcessPool, files_of};
use stepstone_evaluator::server::process_alive;
use stepstone_shared::wire::{
    BatchHeader, DEFAULT_SIZING, Inbox, Ipc, Links, MAGIC, ResultHeader, ResultKind, ServiceNames, Sizing, VERSION,
    WireError, WorldHeader, remove_run_files, wait_for_event, wait_for_notification,
};
use stepstone_shared::{AgentOutcome, Domain, RewardKind};

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("stepstone-ipc-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn evaluator_exe() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().unwrap();
    [dir.join("stepstone-evaluator"), dir.join("../stepstone-evaluator")]
        .into_iter()
        .find(|p| p.exists())
        .expect("stepstone-evaluator is built by `cargo test --workspace`")
}

fn stepstone() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_stepstone"));
    cmd.env("STEPSTONE_EVALUATOR", evaluator_exe());
    cmd
}

/// A small experiment that runs a few seconds.
fn experiment(dir: &Path, generations: u32, trials: u32) -> PathBuf {
    let path = dir.join("exp.toml");
    std::fs::write(
        &path,
        format!(
            "name = \"ipc\"\ntrials = {trials}\nseed = 21\nrewards = [\"G\", \"Dpp\"]\n[rover.learner]\ngenerations = {generations}\npool_size = 6\n[rover.domain]\nrovers = [6]\npois = 6\ncoupling = 2"
        ),
    )
    .unwrap();
    path
}

fn run_ok(args: &[&str]) {
    let out = stepstone().args(args).output().unwrap();
    assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
}

fn read(dir: &Path, file: &str) -> String {
    std::fs::read_to_string(dir.join(file)).unwrap()
}

/// The process ids of the evaluator children of `parent`.
fn evaluator_children(parent: u32) -> Vec<u32> {
    let mut pids = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else { continue };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else { continue };
        let Some((head, rest)) = stat.rsplit_once(')') else { continue };
        let ppid: u32 = rest.split_whitespace().nth(1).and_then(|p| p.parse().ok()).unwrap_or(0);
        if ppid == parent && head.contains("stepstone-eval") && process_alive(pid) {
            pids.push(pid);
        }
    }
    pids
}

/// The nice value of process `pid` (field 19 of its `stat`).
fn nice_of(pid: u32) -> i32 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    let (_, rest) = stat.rsplit_once(')').unwrap();
    rest.split_whitespace().nth(16).unwrap().parse().unwrap()
}

/// Every learner start cleans the files of dead learners. Each test holds this shared while
/// it may start one; the learner-killed test holds it alone while it checks what its killed
/// learner left, which a concurrent start would already have cleaned.
static STARTS: std::sync::RwLock<()> = std::sync::RwLock::new(());

fn starts() -> std::sync::RwLockReadGuard<'static, ()> {
    STARTS.read().unwrap_or_else(|e| e.into_inner())
}

fn wait_for(what: &str, timeout: Duration, mut ok: impl FnMut() -> bool) {
    let start = Instant::now();
    while !ok() {
        assert!(start.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn same_seed_same_curves_in_process_and_with_one_two_and_six_evaluator_processes() {
    let _starts = starts();
    let dir = temp("determinism");
    let exp = experiment(&dir, 40, 3);
    let exp = exp.to_str().unwrap();
    // Six: more than this machine's cores, and more than the 4 the services were once sized
    // for (every evaluator's queue held every batch; now each has an inbox of its own).
    let runs = [
        ("inproc", vec!["--in-process", "--workers", "1"]),
        ("one", vec!["--workers", "1"]),
        ("two", vec!["--workers", "2"]),
        ("six", vec!["--workers", "6", "--no-pin"]),
    ];
    for (name, extra) in &runs {
        let out = dir.join(name);
        let mut args = vec!["run", exp, "--out", out.to_str().unwrap(), "--no-plots"];
        args.extend(extra.iter().copied());
        run_ok(&args);
    }
    let reference = read(&dir.join("inproc"), "curves.csv");
    assert_eq!(read(&dir.join("one"), "curves.csv"), reference);
    assert_eq!(read(&dir.join("two"), "curves.csv"), reference);
    assert_eq!(read(&dir.join("six"), "curves.csv"), reference);
    assert!(read(&dir.join("two"), "README.md").contains("2 evaluator processes"));
    assert!(read(&dir.join("six"), "README.md").contains("6 evaluator processes"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn an_evaluator_killed_mid_run_loses_nothing() {
    let _starts = starts();
    let dir = temp("kill-evaluator");
    // Long enough that the kill lands mid-run in any build (400 generations took 0.4 s in a
    // release build, all of it before the kill).
    let exp = experiment(&dir, 1500, 4);
    let exp = exp.to_str().unwrap();
    let quiet = dir.join("quiet");
    run_ok(&["run", exp, "--out", quiet.to_str().unwrap(), "--no-plots", "--in-process"]);
    let noisy = dir.join("noisy");
    let child = stepstone()
        .args(["run", exp, "--out", noisy.to_str().unwrap(), "--no-plots", "--workers", "2"])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let learner = child.id();
    wait_for("two evaluators", Duration::from_secs(20), || evaluator_children(learner).len() == 2);
    std::thread::sleep(Duration::from_millis(300));
    // Spawned below the learner's priority (see `SPAWNED_NICE`), the learner's own unchanged.
    for pid in evaluator_children(learner) {
        assert_eq!(nice_of(pid), i32::from(stepstone_evaluator::server::SPAWNED_NICE), "evaluator {pid}");
    }
    assert_eq!(nice_of(learner), nice_of(std::process::id()));
    let victim = *evaluator_children(learner).first().expect("the run ended before the kill: make it longer");
    // SAFETY: sending a signal to a process id has no memory-safety preconditions.
    unsafe { libc::kill(victim as i32, libc::SIGKILL) };
    let killed_at = Instant::now();
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains(&format!("evaluator {victim}")), "the learner did not notice: {stderr}");
    assert!(killed_at.elapsed() < Duration::from_secs(60));
    assert_eq!(read(&noisy, "curves.csv"), read(&quiet, "curves.csv"));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The trial a `curves.csv` row belongs to: its `reward` and `trial` fields.
fn trial_of(row: &str) -> (&str, &str) {
    let mut fields = row.split(',');
    (fields.next().unwrap(), fields.next().unwrap())
}

/// A started `stepstone` command (a run or a sweep), once its first trial is done: the child,
/// what it wrote to stderr so far, the rest of its stderr to come, and its service.
struct FirstTrial {
    child: Child,
    stderr: String,
    rest: std::io::Lines<std::io::BufReader<std::process::ChildStderr>>,
    service: String,
}

impl FirstTrial {
    fn wait_for(cmd: Command) -> FirstTrial {
        FirstTrial::until(cmd, ": trial 1/")
    }

    /// The command started, once it has written a line of stderr that holds `needle`.
    fn until(mut cmd: Command, needle: &str) -> FirstTrial {
        use std::io::BufRead;
        let mut child = cmd.stderr(Stdio::piped()).spawn().unwrap();
        let mut stderr = String::new();
        let mut rest = std::io::BufReader::new(child.stderr.take().unwrap()).lines();
        let mut service = None;
        for line in rest.by_ref() {
            let line = line.unwrap();
            stderr.push_str(&line);
            stderr.push('\n');
            if let Some((_, name)) = line.split_once("on service ") {
                service = Some(name.trim().to_string());
            }
            if line.contains(needle) {
                break;
            }
        }
        let service = service.unwrap_or_else(|| panic!("the learner logs its service: {stderr}"));
        FirstTrial { child, stderr, rest, service }
    }

    /// Its exit status and all its stderr, once it has exited.
    fn finish(mut self) -> (std::process::ExitStatus, String) {
        for line in self.rest {
            self.stderr.push_str(&line.unwrap());
            self.stderr.push('\n');
        }
        (self.child.wait().unwrap(), self.stderr)
    }
}

/// Runs `stepstone args` (a run or a sweep, on one evaluator process) with an evaluator that
/// can be started once (a script that removes itself, then becomes the evaluator) and kills
/// that evaluator once the first trial is done, so the respawn finds nothing to start. Checks
/// that the command then fails at once (not after the 30 s a batch waits for an evaluator to
/// attach), with exit code 1 and the reason, and leaves no shared-memory file; returns its
/// stderr.
fn lose_the_evaluator_after_the_first_trial(dir: &Path, args: &[&str]) -> String {
    let script = dir.join("evaluator-once.sh");
    std::fs::write(&script, format!("#!/bin/sh\nrm -f \"$0\"\nexec '{}' \"$@\"\n", evaluator_exe().display())).unwrap();
    std::fs::set_permissions(&script, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let mut cmd = stepstone();
    cmd.args(args).args(["--workers", "1"]).env("STEPSTONE_EVALUATOR", &script);
    let started = FirstTrial::wait_for(cmd);
    let service = started.service.clone();
    let victims = evaluator_children(started.child.id());
    assert_eq!(victims.len(), 1, "{}", started.stderr);
    // SAFETY: sending a signal to a process id has no memory-safety preconditions.
    unsafe { libc::kill(victims[0] as i32, libc::SIGKILL) };
    let killed_at = Instant::now();
    let (status, stderr) = started.finish();
    assert_eq!(status.code(), Some(1), "{stderr}");
    assert!(killed_at.elapsed() < Duration::from_secs(20), "the run waited for an evaluator: {stderr}");
    assert!(stderr.contains("every evaluator process is gone and none could be started again"), "{stderr}");
    assert!(files_of(&service).is_empty(), "left behind: {:?}", files_of(&service));
    stderr
}

/// Runs the small experiment (20 trials per reward, 2 evaluator processes), leading a process
/// group of its own as a shell's job does, and sends `signal` once its first trial is done: to
/// the learner, or to its whole process group when `group` (as a terminal's Ctrl-C). Checks
/// what any stopped run does: each evaluator leads a process group of its own, the run exits
/// 130 having written some but not all of its 40 trials, its evaluators exit and no file is
/// left. Returns its stderr, its results folder and how many trials finished.
fn stop_a_run(dir: &Path, signal: libc::c_int, group: bool) -> (String, PathBuf, u64) {
    use std::os::unix::process::CommandExt;
    let exp = experiment(dir, 1500, 20);
    let out = dir.join("out");
    let mut cmd = stepstone();
    cmd.args(["run", exp.to_str().unwrap(), "--out", out.to_str().unwrap(), "--no-plots", "--workers", "2"]);
    cmd.process_group(0);
    let started = FirstTrial::wait_for(cmd);
    let (learner, service) = (started.child.id(), started.service.clone());
    let evaluators = evaluator_children(learner);
    assert_eq!(evaluators.len(), 2, "{}", started.stderr);
    for &pid in &evaluators {
        // SAFETY: `getpgid` has no memory-safety preconditions.
        assert_eq!(unsafe { libc::getpgid(pid as i32) }, pid as i32, "evaluator {pid} leads a process group");
    }
    let target = if group { -(learner as i32) } else { learner as i32 };
    // SAFETY: sending a signal to a process or a process group has no memory-safety
    // preconditions.
    unsafe { libc::kill(target, signal) };
    let (status, stderr) = started.finish();
    assert_eq!(status.code(), Some(130), "{stderr}");
    let summary: serde_json::Value = serde_json::from_str(&read(&out, "summary.json")).unwrap();
    let finished = summary["trials_finished"].as_u64().unwrap();
    assert!((1..40).contains(&finished), "{finished} trials finished: make the run longer");
    wait_for("the evaluators to exit", Duration::from_secs(5), || evaluators.iter().all(|&pid| !process_alive(pid)));
    assert!(files_of(&service).is_empty(), "left behind: {:?}", files_of(&service));
    (stderr, out, finished)
}

/// SIGTERM (a Slurm time limit or `scancel`, `timeout`, `kill`) stops a run as Ctrl-C does:
/// it writes the trials that had finished, exits 130, stops its evaluators and leaves no
/// shared-memory file. (Before, it ended the learner at once and every finished trial was
/// lost.)
#[test]
fn a_terminated_run_writes_its_finished_trials() {
    let _starts = starts();
    let dir = temp("terminated");
    let (stderr, out, finished) = stop_a_run(&dir, libc::SIGTERM, false);
    assert!(stderr.contains("interrupted: "), "{stderr}");
    let summary: serde_json::Value = serde_json::from_str(&read(&out, "summary.json")).unwrap();
    assert_eq!((summary["interrupted"].as_bool(), summary.get("failure")), (Some(true), None));
    assert!(read(&out, "README.md").contains("(interrupted: only finished trials are kept)"));
    let rows = read(&out, "curves.csv");
    let trials: std::collections::BTreeSet<_> = rows.lines().skip(1).map(trial_of).collect();
    assert_eq!(trials.len() as u64, finished);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Ctrl-C at a terminal signals the whole foreground process group. The evaluators a run
/// spawned are in a group of their own, so they do not exit under the learner's last steps
/// (which then saw them gone and started others, "evaluator ... exited; starting another"):
/// the learner writes its finished trials and stops them itself.
#[test]
fn ctrl_c_at_a_terminal_stops_the_run_and_then_its_evaluators() {
    let _starts = starts();
    let dir = temp("ctrl-c");
    let (stderr, _, _) = stop_a_run(&dir, libc::SIGINT, true);
    assert!(!stderr.contains("exited") && !stderr.contains("died"), "{stderr}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Once the run is stopping (its stop flag raised), an evaluator that exits is not replaced,
/// and a batch with none left fails at once: a Slurm `scancel` signals the evaluators with
/// the learner, and the trials stop at their next step anyway.
#[test]
fn a_stopping_pool_does_not_replace_an_evaluator_that_exits() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    use stepstone::eval::Backend;
    let _starts = starts();
    let stop = Arc::new(AtomicBool::new(false));
    let mut options = PoolOptions::new(1);
    options.executable = Some(evaluator_exe());
    options.stop = Some(Arc::clone(&stop));
    let pool = ProcessPool::start(options).unwrap();
    pool.wait_for_evaluators(1, Duration::from_secs(20)).unwrap();
    let domain = Domain::from_toml("coupling = 3").unwrap();
    let weights = vec![0.5f32; 2 * domain.n_rovers() * domain.n_weights()];
    let failed = vec![false; domain.n_rovers()];
    let mut outcomes = vec![AgentOutcome::default(); 2 * domain.n_rovers()];
    let mut session = pool.open(&domain, 4).unwrap();
    session.evaluate(&weights, &failed, RewardKind::Dpp, &mut outcomes).unwrap();
    stop.store(true, Ordering::Relaxed);
    let victim = pool.evaluators()[0];
    // SAFETY: sending a signal to a process id has no memory-safety preconditions.
    unsafe { libc::kill(victim as i32, libc::SIGTERM) };
    wait_for("the pool to see its evaluator gone", Duration::from_secs(5), || pool.evaluators().is_empty());
    let signalled = Instant::now();
    let err = session.evaluate(&weights, &failed, RewardKind::Dpp, &mut outcomes).unwrap_err().to_string();
    assert!(err.contains("the run is stopping and no evaluator process is left"), "{err}");
    assert!(signalled.elapsed() < Duration::from_secs(5), "it waited {:?}", signalled.elapsed());
    assert!(evaluator_children(std::process::id()).is_empty(), "an evaluator was started in its place");
}

/// A run stopped before any trial finished writes nothing: an earlier run's results in its
/// `--out` stay as they were (they were replaced by an empty run's), and a folder it created
/// is removed.
#[test]
fn a_run_stopped_before_any_trial_finished_writes_nothing() {
    let _starts = starts();
    let dir = temp("stopped-early");
    let earlier = dir.join("earlier");
    run_ok(&["run", experiment(&dir, 20, 1).to_str().unwrap(), "--no-plots", "--out", earlier.to_str().unwrap()]);
    let files = |dir: &Path| -> Vec<(PathBuf, Vec<u8>)> {
        let mut files: Vec<_> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .map(|p| (p.clone(), std::fs::read(p).unwrap()))
            .collect();
        files.sort();
        files
    };
    let before = files(&earlier);
    // Trials far longer than the test waits.
    let exp = experiment(&dir, 1_000_000, 1);
    let fresh = dir.join("fresh").join("out");
    for (out, left) in [(&earlier, "is as it was"), (&fresh, "is removed")] {
        let mut cmd = stepstone();
        cmd.args(["run", exp.to_str().unwrap(), "--no-plots", "--workers", "2", "--out", out.to_str().unwrap()]);
        let started = FirstTrial::until(cmd, " trials (");
        // SAFETY: sending a signal to a process id has no memory-safety preconditions.
        unsafe { libc::kill(started.child.id() as i32, libc::SIGINT) };
        let (status, stderr) = started.finish();
        assert_eq!(status.code(), Some(130), "{stderr}");
        assert!(stderr.contains("interrupted before any of 2 trials finished: nothing was written"), "{stderr}");
        assert!(stderr.contains(&format!("{} {left}", out.display())), "{stderr}");
    }
    assert_eq!(files(&earlier), before);
    assert!(!dir.join("fresh").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A run started with SIGHUP ignored (`nohup`) keeps it ignored: a closed terminal does not
/// stop it.
#[test]
fn a_run_started_under_nohup_ignores_sighup() {
    use std::os::unix::process::CommandExt;
    let _starts = starts();
    let dir = temp("nohup");
    let exp = experiment(&dir, 300, 4);
    let out = dir.join("out");
    let mut cmd = stepstone();
    cmd.args(["run", exp.to_str().unwrap(), "--out", out.to_str().unwrap(), "--no-plots", "--workers", "2"]);
    // SAFETY: the closure only calls `signal`, which is async-signal-safe.
    unsafe {
        cmd.pre_exec(|| {
            libc::signal(libc::SIGHUP, libc::SIG_IGN);
            Ok(())
        })
    };
    let started = FirstTrial::wait_for(cmd);
    // SAFETY: sending a signal to a process id has no memory-safety preconditions.
    unsafe { libc::kill(started.child.id() as i32, libc::SIGHUP) };
    let (status, stderr) = started.finish();
    assert!(status.success(), "{stderr}");
    let summary: serde_json::Value = serde_json::from_str(&read(&out, "summary.json")).unwrap();
    assert_eq!((summary["trials_finished"].as_u64(), summary["interrupted"].as_bool()), (Some(8), Some(false)));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A run that loses its evaluators for good writes the trials that had finished: the same
/// rows an undisturbed run writes for them, with the failure in its README and summary.
#[test]
fn a_run_that_loses_its_evaluators_for_good_keeps_its_finished_trials() {
    let _starts = starts();
    let dir = temp("lost-evaluators");
    let exp = experiment(&dir, 1500, 4);
    let exp = exp.to_str().unwrap();
    let quiet = dir.join("quiet");
    run_ok(&["run", exp, "--out", quiet.to_str().unwrap(), "--no-plots", "--in-process"]);
    let failed = dir.join("failed");
    let stderr =
        lose_the_evaluator_after_the_first_trial(&dir, &["run", exp, "--out", failed.to_str().unwrap(), "--no-plots"]);
    assert!(stderr.contains("trials finished and were written to"), "{stderr}");
    let summary: serde_json::Value = serde_json::from_str(&read(&failed, "summary.json")).unwrap();
    let finished = summary["trials_finished"].as_u64().unwrap();
    assert!((1..8).contains(&finished), "{finished} trials finished: make the run longer");
    assert!(summary["failure"].as_str().unwrap().contains("none could be started again"), "{summary}");
    assert!(read(&failed, "README.md").contains("failed: every evaluator process is gone"));
    // The finished trials' rows, exactly as the undisturbed run wrote them.
    let all = read(&quiet, "curves.csv");
    let kept = read(&failed, "curves.csv");
    let trials: std::collections::BTreeSet<_> = kept.lines().skip(1).map(trial_of).collect();
    assert_eq!(trials.len() as u64, finished);
    let expected: Vec<&str> = all
        .lines()
        .enumerate()
        .filter(|&(i, row)| i == 0 || trials.contains(&trial_of(row)))
        .map(|(_, row)| row)
        .collect();
    assert_eq!(kept.lines().collect::<Vec<_>>(), expected);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// So does a sweep: its finished trials' files stay, the error says how many, and the sweep
/// run again finishes the rest.
#[test]
fn a_sweep_that_loses_its_evaluators_for_good_keeps_its_finished_trials() {
    let _starts = starts();
    let dir = temp("lost-evaluators-sweep");
    experiment(&dir, 1500, 4);
    let file = dir.join("sweep.toml");
    std::fs::write(&file, "name = \"lost\"\nexperiments = [\"exp.toml\"]\nseeds = [3]\ngenerations = 600\n").unwrap();
    let (file, out) = (file.to_str().unwrap(), dir.join("out"));
    let stderr = lose_the_evaluator_after_the_first_trial(&dir, &["sweep", file, "--out", out.to_str().unwrap()]);
    let (before, _) = stderr.split_once(" of 8 trials are done and kept in ").unwrap_or_else(|| panic!("{stderr}"));
    let done: usize = before.rsplit(' ').next().unwrap().parse().unwrap();
    assert!((1..8).contains(&done), "{done} trials done: make the trials longer");
    let status = stepstone().args(["sweep", "status", file, "--out", out.to_str().unwrap()]).output().unwrap();
    let status = String::from_utf8_lossy(&status.stdout);
    assert!(status.contains(&format!("{done} of 8 trials done")), "{status}");
    run_ok(&["sweep", file, "--out", out.to_str().unwrap(), "--in-process"]);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A learner running `exp` with 2 evaluator processes, its service name (which it logs) and
/// its evaluators, once both have started.
fn start_learner(exp: &Path, out: &Path) -> (Child, String, Vec<u32>) {
    use std::io::BufRead;
    let mut child = stepstone()
        .args(["run", exp.to_str().unwrap(), "--out", out.to_str().unwrap(), "--no-plots", "--workers", "2"])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let learner = child.id();
    let mut lines = std::io::BufReader::new(child.stderr.take().unwrap()).lines();
    let service = loop {
        let line = lines.next().expect("the learner logs its service").unwrap();
        if let Some((_, name)) = line.split_once("on service ") {
            break name.trim().to_string();
        }
    };
    std::thread::spawn(move || for _ in lines {});
    wait_for("two evaluators", Duration::from_secs(20), || evaluator_children(learner).len() == 2);
    (child, service, evaluator_children(learner))
}

#[test]
fn a_killed_learner_takes_its_evaluators_and_leaves_no_files() {
    let dir = temp("kill-learner");
    let exp = experiment(&dir, 100_000, 4);
    let _starting = starts();
    let (mut child, service, evaluators) = start_learner(&exp, &dir.join("out"));
    std::thread::sleep(Duration::from_millis(300));
    assert!(!files_of(&service).is_empty());
    child.kill().unwrap();
    child.wait().unwrap();
    wait_for("the evaluators to exit", Duration::from_secs(5), || evaluators.iter().all(|&pid| !process_alive(pid)));
    // The last evaluator out removed the killed learner's files and the rest of the run's,
    // before it exited.
    assert!(files_of(&service).is_empty(), "left behind: {:?}", files_of(&service));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_files_of_a_run_killed_whole_are_cleaned_at_the_next_start() {
    let dir = temp("kill-run");
    let exp = experiment(&dir, 100_000, 4);
    // No other test starts a learner from here on (see `STARTS`).
    let _alone = STARTS.write().unwrap_or_else(|e| e.into_inner());
    let (mut child, service, evaluators) = start_learner(&exp, &dir.join("out"));
    std::thread::sleep(Duration::from_millis(300));
    // Everything at once, as in a crash: the learner stopped first, so that it neither sees
    // nor replaces its evaluators.
    let signal = |name: &str, pid: u32| {
        assert!(Command::new("kill").args([name, &pid.to_string()]).status().unwrap().success());
    };
    signal("-STOP", child.id());
    for &pid in &evaluators {
        signal("-KILL", pid);
    }
    child.kill().unwrap();
    child.wait().unwrap();
    wait_for("the evaluators to be gone", Duration::from_secs(5), || evaluators.iter().all(|&pid| !process_alive(pid)));
    assert!(!files_of(&service).is_empty(), "expected the killed run's files to be left");
    run_ok(&[
        "run",
        exp.to_str().unwrap(),
        "--out",
        dir.join("next").to_str().unwrap(),
        "--no-plots",
        "--workers",
        "1",
        "--generations",
        "2",
        "--trials",
        "1",
    ]);
    assert!(files_of(&service).is_empty(), "left behind: {:?}", files_of(&service));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_live_service_whose_name_looks_like_a_dead_runs_keeps_its_files() {
    let _starts = starts();
    // Named like a fresh run of a process that cannot exist (above any pid_max).
    let service = format!("run-999999999-{}", std::process::id());
    let _clean = CleanFiles(service.clone());
    let names = ServiceNames::new(&service).unwrap();
    let node = NodeBuilder::new().config(&names.config().unwrap()).create::<Ipc>().unwrap();
    let _links = Links::open(&node, &names, &DEFAULT_SIZING).unwrap();
    let files = files_of(&service);
    assert!(!files.is_empty());
    stepstone::ipc::clean_stale_files();
    assert_eq!(files_of(&service), files, "a live service's files were removed");
    // Once its node is gone, they are stale.
    drop(_links);
    drop(node);
    assert!(!files_of(&service).is_empty(), "iceoryx2 keeps the node-id counter");
    stepstone::ipc::clean_stale_files();
    assert!(files_of(&service).is_empty(), "left behind: {:?}", files_of(&service));
}

/// Removes a service's files when dropped (declare it first: it is dropped last).
struct CleanFiles(String);

impl Drop for CleanFiles {
    fn drop(&mut self) {
        remove_run_files(files_of(&self.0));
    }
}

/// The header of a D++ batch of `teams` teams of `domain` in world `world_id`, for `target`.
fn batch_header(domain: &Domain, world_id: u64, teams: usize, target: u32, batch_id: u64) -> BatchHeader {
    BatchHeader {
        magic: MAGIC,
        version: VERSION,
        batch_id,
        world_id,
        target,
        learner_pid: std::process::id(),
        team_start: 0,
        team_count: teams as u32,
        agents_per_team: domain.n_rovers() as u32,
        weights_per_agent: domain.n_weights() as u32,
        reward_kind: RewardKind::Dpp.code(),
        reserved: 0,
    }
}

/// A hand-started evaluator on a service of its own, with the test as its learner.
struct RawLearner {
    results: iceoryx2::port::subscriber::Subscriber<Ipc, [AgentOutcome], ResultHeader>,
    node: Node<Ipc>,
    names: ServiceNames,
    links: Links,
    evaluator: Child,
    /// Last: the files go once everything else is closed and the evaluator is gone.
    _clean: CleanFiles,
}

impl RawLearner {
    /// Opens the services of a run named after `name` and this process, starts the evaluator
    /// and waits for its hello.
    fn start(name: &str) -> RawLearner {
        RawLearner::start_with(name, &[])
    }

    /// [`RawLearner::start`], with more arguments for the evaluator.
    fn start_with(name: &str, args: &[&str]) -> RawLearner {
        let service = format!("{name}-{}", std::process::id());
        let clean = CleanFiles(service.clone());
        let service = service.as_str();
        let names = ServiceNames::new(service).unwrap();
        let node = NodeBuilder::new().config(&names.config().unwrap()).create::<Ipc>().unwrap();
        let links = Links::open(&node, &names, &DEFAULT_SIZING).unwrap();
        let results = links.results.subscriber_builder().create().unwrap();
        let evaluator = Command::new(evaluator_exe())
            .args(["--service", service, "--parent", &std::process::id().to_string()])
            .args(args)
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let raw = RawLearner { results, node, names, links, evaluator, _clean: clean };
        let pid = raw.evaluator.id();
        let mut hello = false;
        let start = Instant::now();
        while !hello && start.elapsed() < Duration::from_secs(10) {
            while let Ok(Some(s)) = raw.results.receive() {
                hello |= s.user_header().kind == ResultKind::Hello as u32 && s.user_header().evaluator == pid;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        assert!(hello, "no hello from the evaluator");
        raw
    }

    /// Publishes `domain`'s world `world_id` (seed 5) from a publisher of its own, returned
    /// (keep it while the world is needed).
    fn send_world(&self, domain: &Domain, world_id: u64) -> impl Drop {
        let worlds = self.links.worlds.publisher_builder().initial_max_slice_len(1 << 16).create().unwrap();
        let text = domain.to_toml();
        let world = worlds.loan_slice_uninit(text.len()).unwrap();
        let mut world = world.write_from_slice(text.as_bytes());
        *world.user_header_mut() = WorldHeader {
            magic: MAGIC,
            version: VERSION,
            world_id,
            seed: 5,
            learner_pid: std::process::id(),
            reserved: 0,
        };
        world.send().unwrap();
        worlds
    }

    /// The evaluator's inbox: a publisher of batches into it and the notifier that wakes it.
    fn inbox(
        &self,
    ) -> (iceoryx2::port::publisher::Publisher<Ipc, [f32], BatchHeader>, iceoryx2::port::notifier::Notifier<Ipc>, Inbox)
    {
        let inbox = Links::inbox(&self.node, &self.names, &DEFAULT_SIZING, self.evaluator.id()).unwrap();
        let batches = inbox.batches.publisher_builder().initial_max_slice_len(1 << 16).create().unwrap();
        let wake = inbox.ready.notifier_builder().create().unwrap();
        (batches, wake, inbox)
    }

    /// The evaluator's answer to batch `batch_id`.
    fn answer(&self, batch_id: u64) -> (ResultHeader, Vec<AgentOutcome>) {
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(20) {
            while let Ok(Some(s)) = self.results.receive() {
                if s.user_header().batch_id == batch_id && s.user_header().kind != ResultKind::Hello as u32 {
                    return (*s.user_header(), s.payload().to_vec());
                }
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        panic!("no answer to batch {batch_id}");
    }
}

impl Drop for RawLearner {
    fn drop(&mut self) {
        let _ = self.evaluator.kill();
        let _ = self.evaluator.wait();
        let _ = &self.links;
    }
}

#[test]
fn malformed_samples_get_error_results_and_the_evaluator_keeps_serving() {
    let _starts = starts();
    let raw = RawLearner::start("raw");
    let (batches, wake, _inbox) = raw.inbox();
    let pid = raw.evaluator.id();
    let domain = Domain::from_toml("coupling = 2\nrovers = [3]\npois = 4\nhidden = 2").unwrap();
    let _world = raw.send_world(&domain, 9);
    let good = batch_header(&domain, 9, 2, pid, 0);
    let len = 2 * 3 * domain.n_weights() + 3;
    let send = |header: BatchHeader, payload: Vec<f32>| {
        let sample = batches.loan_slice_uninit(payload.len()).unwrap();
        let mut sample = sample.write_from_slice(&payload);
        *sample.user_header_mut() = header;
        sample.send().unwrap();
        wake.notify().unwrap();
    };
    let cases: Vec<(BatchHeader, Vec<f32>, WireError)> = vec![
        (BatchHeader { magic: 0xDEAD, batch_id: 1, ..good }, vec![0.5; len], WireError::BadMagic),
        (BatchHeader { version: 99, batch_id: 2, ..good }, vec![0.5; len], WireError::BadVersion),
        (BatchHeader { batch_id: 3, ..good }, vec![0.5; len - 1], WireError::BadSize),
        (
            BatchHeader { batch_id: 4, ..good },
            {
                let mut v = vec![0.5; len];
                v[7] = f32::NAN;
                v
            },
            WireError::NonFinite,
        ),
        (BatchHeader { batch_id: 5, world_id: 77, ..good }, vec![0.5; len], WireError::UnknownWorld),
        (BatchHeader { batch_id: 6, reward_kind: 42, ..good }, vec![0.5; len], WireError::BadKind),
        (BatchHeader { batch_id: 7, agents_per_team: 4, ..good }, vec![0.5; len], WireError::WrongShape),
    ];
    for (header, payload, expected) in cases {
        send(header, payload);
        let (h, _) = raw.answer(header.batch_id);
        assert_eq!(h.kind, ResultKind::Error as u32, "batch {}", header.batch_id);
        assert_eq!(WireError::from_code(h.error), expected, "batch {}", header.batch_id);
    }
    // Still serving: a good batch is evaluated.
    send(BatchHeader { batch_id: 8, ..good }, vec![0.25; len]);
    let (h, outcomes) = raw.answer(8);
    assert_eq!(h.kind, ResultKind::Outcomes as u32);
    assert_eq!(outcomes.len(), 6);
    assert!(outcomes.iter().all(|o| o.g_calls >= 3));
}

#[test]
fn an_unused_world_is_forgotten_and_served_again_once_sent_again() {
    let _starts = starts();
    let raw = RawLearner::start_with("forget", &["--forget-worlds-after", "1"]);
    let (batches, wake, _inbox) = raw.inbox();
    let domain = Domain::from_toml("coupling = 2\nrovers = [3]\npois = 4\nhidden = 2").unwrap();
    let len = 2 * 3 * domain.n_weights() + 3;
    let send = |batch_id: u64| {
        let sample = batches.loan_slice_uninit(len).unwrap();
        let mut sample = sample.write_from_slice(&vec![0.25; len]);
        *sample.user_header_mut() = batch_header(&domain, 9, 2, raw.evaluator.id(), batch_id);
        sample.send().unwrap();
        wake.notify().unwrap();
        raw.answer(batch_id)
    };
    let world = raw.send_world(&domain, 9);
    let (first, outcomes) = send(1);
    assert_eq!(first.kind, ResultKind::Outcomes as u32);
    // Used again within the time, it is kept.
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(send(2).0.kind, ResultKind::Outcomes as u32);
    // Unused for longer (the evaluator looks every 250 ms), it is forgotten.
    std::thread::sleep(Duration::from_millis(2000));
    let (forgotten, _) = send(3);
    assert_eq!(forgotten.kind, ResultKind::Error as u32);
    assert_eq!(WireError::from_code(forgotten.error), WireError::UnknownWorld);
    // Sent again, it is the same world: the same outcomes.
    drop(world);
    let _world = raw.send_world(&domain, 9);
    let (again, outcomes_again) = send(4);
    assert_eq!(again.kind, ResultKind::Outcomes as u32);
    assert_eq!(outcomes, outcomes_again);
}

/// Waits 20,000 times with `wait` (each up to 2 s) while another thread calls `notify` as fast
/// as it can: no wait may sleep through the notifications.
fn no_wait_sleeps_through_a_stream(notify: impl Fn() + Sync, wait: impl Fn(Duration)) {
    let stop = std::sync::atomic::AtomicBool::new(false);
    std::thread::scope(|scope| {
        scope.spawn(|| {
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                notify();
            }
        });
        let slowest = (0..20_000)
            .map(|_| {
                let start = Instant::now();
                wait(Duration::from_secs(2));
                start.elapsed()
            })
            .max();
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        assert!(slowest < Some(Duration::from_secs(1)), "a wait slept through notifications: {slowest:?}");
    });
}

/// The run's events ([`stepstone_shared::futex`]): a wait ends at its timeout, at once on a
/// notification sent before it (and takes it), and never sleeps through one. Two threads that
/// hand a notification back and forth sleep and wake on every round: a lost wake-up would
/// hold a round for the whole long timeout.
#[test]
fn run_event_waits_end_on_a_notification_or_at_the_timeout() {
    let service = format!("event-test-{}", std::process::id());
    // Declared first, so dropped last (after the node), also when an assertion fails.
    let _clean = CleanFiles(service.clone());
    let names = ServiceNames::new(&service).unwrap();
    let node = NodeBuilder::new().config(&names.config().unwrap()).create::<Ipc>().unwrap();
    let links = Links::open(&node, &names, &DEFAULT_SIZING).unwrap();
    let listener = links.result_ready.listener_builder().create().unwrap();
    let notifier = links.result_ready.notifier_builder().create().unwrap();
    let long = Duration::from_secs(20);
    // Nothing sent: the wait lasts its timeout.
    let start = Instant::now();
    wait_for_event(&listener, Duration::from_micros(30_500));
    let waited = start.elapsed();
    assert!(waited >= Duration::from_micros(30_500) && waited < long, "waited {waited:?}");
    // A notification sent before the wait: it returns at once and takes it, so the next
    // wait sleeps again.
    notifier.notify().unwrap();
    let start = Instant::now();
    wait_for_event(&listener, long);
    assert!(start.elapsed() < Duration::from_secs(5));
    assert_eq!(listener.try_wait(|_| {}).unwrap(), 0, "the wait took the notification");
    let start = Instant::now();
    wait_for_event(&listener, Duration::from_millis(20));
    assert!(start.elapsed() >= Duration::from_millis(20), "a taken notification ended a wait");
    // Notifications from another thread during the waits: no wait sleeps through them.
    no_wait_sleeps_through_a_stream(|| notifier.notify().map(drop).unwrap(), |t| wait_for_event(&listener, t));
    let _ = listener.try_wait(|_| {});
    // Ping-pong over two event services, a thread on each side: every round is a sleep and a
    // wake-up (or a notification that comes just before the sleep).
    let back = Links::session_done(&node, &names, &DEFAULT_SIZING, 1, true).unwrap();
    let back_listener = back.listener_builder().create().unwrap();
    let back_notifier = back.notifier_builder().create().unwrap();
    let rounds = 5_000;
    let slowest = std::thread::scope(|scope| {
        scope.spawn(|| {
            for _ in 0..rounds {
                wait_for_event(&listener, long);
                back_notifier.notify().unwrap();
            }
        });
        (0..rounds)
            .map(|_| {
                let start = Instant::now();
                notifier.notify().unwrap();
                wait_for_event(&back_listener, long);
                start.elapsed()
            })
            .max()
    });
    assert!(slowest < Some(Duration::from_secs(5)), "a round waited for its timeout: {slowest:?}");
}

/// Leaves the state a drain that races two notifications can leave behind: the listener's
/// shared state says "notified" and its socket is empty (the datagram is taken here by hand).
fn raced_notification(
    notifier: &iceoryx2::port::notifier::Notifier<ipc_threadsafe::Service>,
    listener: &iceoryx2::port::listener::Listener<ipc_threadsafe::Service>,
) {
    notifier.notify().unwrap();
    // SAFETY: the descriptor is the listener's, open for the call; `recv` writes at most 32
    // bytes into the 32-byte buffer.
    let taken = unsafe {
        let mut buffer = [0u8; 32];
        libc::recv(listener.file_descriptor().native_handle(), buffer.as_mut_ptr().cast(), 32, libc::MSG_DONTWAIT)
    };
    assert_eq!(taken, 1, "the notification's datagram");
}

/// The fitness service's events (a Unix socket, `ipc::Service`, shared with Python clients;
/// here its thread-safe twin, the same events, for the notifying thread), waited on with a
/// `poll` ([`wait_for_notification`]): as above, and a raced drain's state does not make a
/// wait sleep through the notification it recorded.
#[test]
fn socket_waits_end_on_a_notification_or_at_the_timeout() {
    let service = format!("wait-test-{}", std::process::id());
    // Declared first, so dropped last (after the node), also when an assertion fails.
    let _clean = CleanFiles(service.clone());
    let names = ServiceNames::new(&service).unwrap();
    let node = NodeBuilder::new().config(&names.config().unwrap()).create::<ipc_threadsafe::Service>().unwrap();
    let event_name: ServiceName = names.name("wake").as_str().try_into().unwrap();
    let events = node.service_builder(&event_name).event().open_or_create().unwrap();
    let listener = events.listener_builder().create().unwrap();
    let notifier = events.notifier_builder().create().unwrap();
    let long = Duration::from_secs(20);
    // Nothing sent: the wait lasts its timeout (rounded up to whole milliseconds).
    let start = Instant::now();
    wait_for_notification(&listener, Duration::from_micros(30_500));
    let waited = start.elapsed();
    assert!(waited >= Duration::from_millis(31) && waited < long, "waited {waited:?}");
    // A notification sent before the wait: it returns at once and takes it.
    notifier.notify().unwrap();
    let start = Instant::now();
    wait_for_notification(&listener, long);
    assert!(start.elapsed() < Duration::from_secs(5));
    assert_eq!(listener.try_wait(|_| {}).unwrap(), 0, "the wait took the notification");
    // The state a drain that races a notifier can leave behind: the listener's shared state
    // says "notified", its socket is empty (its datagram taken here by hand). Notifiers then
    // send nothing on the socket: the wait must not sleep on it.
    raced_notification(&notifier, &listener);
    let start = Instant::now();
    wait_for_notification(&listener, long);
    assert!(start.elapsed() < Duration::from_secs(5), "the wait slept on a notification already recorded");
    no_wait_sleeps_through_a_stream(|| notifier.notify().map(drop).unwrap(), |t| wait_for_notification(&listener, t));
}

/// A process that says hello on a run's results but has no inbox (an evaluator of another
/// build, say: this test process here) is not taken for an evaluator; the batches all go to
/// the real one. (Attached, it would get about half of them, and they would wait forever: it
/// is alive, so it is never given up on.)
#[test]
fn a_hello_without_an_inbox_gets_no_batches() {
    let _starts = starts();
    use stepstone::eval::Backend;
    let mut options = PoolOptions::new(1);
    options.pin = false;
    options.executable = Some(evaluator_exe());
    let pool = ProcessPool::start(options).unwrap();
    pool.wait_for_evaluators(1, Duration::from_secs(20)).unwrap();
    let names = ServiceNames::new(pool.service()).unwrap();
    let node = NodeBuilder::new().config(&names.config().unwrap()).create::<Ipc>().unwrap();
    let links = Links::open(&node, &names, &DEFAULT_SIZING).unwrap();
    let results = links.results.publisher_builder().initial_max_slice_len(1).create().unwrap();
    let ready = links.result_ready.notifier_builder().create().unwrap();
    let me = std::process::id();
    let mut hello = results.loan_slice_uninit(0).unwrap().write_from_fn(|_| AgentOutcome::default());
    *hello.user_header_mut() = ResultHeader {
        magic: MAGIC,
        version: VERSION,
        evaluator: me,
        kind: ResultKind::Hello as u32,
        ..Default::default()
    };
    hello.send().unwrap();
    ready.notify().unwrap();
    // The dispatcher takes it within its 20 ms wait.
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(pool.evaluators().len(), 1, "{:?}", pool.evaluators());
    let domain = Domain::from_toml("coupling = 3").unwrap();
    let weights: Vec<f32> = (0..4 * domain.n_rovers() * domain.n_weights()).map(|k| (k % 5) as f32 / 5.0).collect();
    let failed = vec![false; domain.n_rovers()];
    let (done, finished) = std::sync::mpsc::channel();
    std::thread::scope(|scope| {
        for world in 0..4 {
            let (pool, domain, weights, failed, done) = (&pool, &domain, &weights, &failed, done.clone());
            scope.spawn(move || {
                let mut session = pool.open(domain, world).unwrap();
                let mut out = vec![AgentOutcome::default(); 4 * domain.n_rovers()];
                for _ in 0..10 {
                    session.evaluate(weights, failed, RewardKind::G, &mut out).unwrap();
                }
                done.send(()).unwrap();
            });
        }
        for _ in 0..4 {
            if finished.recv_timeout(Duration::from_secs(30)).is_err() {
                // The stuck sessions never return: end the test process rather than hang.
                let message = "batches went to the process without an inbox and were never answered";
                let _ = std::io::Write::write_all(&mut std::io::stderr(), message.as_bytes());
                std::process::exit(1);
            }
        }
    });
}

/// Bytes of a run's files in `/dev/shm` (their sizes: what the segments may grow to use).
fn shm_bytes(service: &str) -> u64 {
    files_of(service)
        .iter()
        .filter(|p| p.starts_with("/dev/shm"))
        .map(|p| std::fs::metadata(p).map_or(0, |m| m.len()))
        .sum()
}

/// What a pool's services take in `/dev/shm`, once every segment exists (a session's world
/// published and a batch evaluated by every evaluator), is within `Sizing::total_bytes`, and
/// each more evaluator adds `Sizing::evaluator_bytes` at most (the services grow linearly
/// with the evaluators: with one batch service for all, 16 evaluators would have needed about
/// 19 GB).
#[test]
fn shared_memory_is_what_the_sizing_says_and_grows_linearly_with_the_evaluators() {
    let _starts = starts();
    use stepstone::eval::Backend;
    let domain = Domain::from_toml("coupling = 3").unwrap();
    let weights: Vec<f32> = (0..16 * domain.n_rovers() * domain.n_weights()).map(|k| (k % 7) as f32 / 7.0).collect();
    let failed = vec![false; domain.n_rovers()];
    let measure = |processes: usize| -> u64 {
        let mut options = PoolOptions::new(processes);
        options.pin = false;
        options.executable = Some(evaluator_exe());
        let pool = ProcessPool::start(options).unwrap();
        pool.wait_for_evaluators(processes, Duration::from_secs(20)).unwrap();
        // More batches at once than evaluators, so that each evaluates some.
        std::thread::scope(|scope| {
            for world in 0..2 * processes as u64 {
                let (pool, domain, weights, failed) = (&pool, &domain, &weights, &failed);
                scope.spawn(move || {
                    let mut session = pool.open(domain, world).unwrap();
                    let mut out = vec![AgentOutcome::default(); 16 * domain.n_rovers()];
                    for _ in 0..5 {
                        session.evaluate(weights, failed, RewardKind::G, &mut out).unwrap();
                    }
                });
            }
        });
        shm_bytes(pool.service())
    };
    let s = DEFAULT_SIZING;
    let (one, three) = (measure(1), measure(3));
    assert!(one > 0 && one <= s.total_bytes(1), "1 evaluator: {one} bytes, sized {}", s.total_bytes(1));
    assert!(three <= s.total_bytes(3), "3 evaluators: {three} bytes, sized {}", s.total_bytes(3));
    let each = (three - one) / 2;
    assert!(
        each <= s.evaluator_bytes() && each >= s.evaluator_bytes() * 3 / 4,
        "each more evaluator: {each} bytes, sized {}",
        s.evaluator_bytes()
    );
}

/// A pool whose evaluators cannot be started fails with the reason and leaves no file of its
/// run (its node came and went: iceoryx2 keeps the prefix's management segment).
#[test]
fn a_pool_that_cannot_start_its_evaluators_leaves_no_files() {
    let _starts = starts();
    let service = format!("nostart-{}", std::process::id());
    let mut options = PoolOptions::new(2);
    options.service = Some(service.clone());
    options.executable = Some(PathBuf::from("/nonexistent/stepstone-evaluator"));
    let err = ProcessPool::start(options).err().expect("must not start").to_string();
    assert!(err.contains("/nonexistent/stepstone-evaluator"), "{err}");
    assert!(files_of(&service).is_empty(), "left behind: {:?}", files_of(&service));
    // The command line says so and exits non-zero, with no file of its run either (a name
    // given by hand: the next run's cleaning of dead learners' files does not take it).
    let dir = temp("nostart");
    let exp = experiment(&dir, 2, 1);
    let service = format!("nostart-cli-{}", std::process::id());
    let out = stepstone()
        .args(["run", exp.to_str().unwrap(), "--no-plots", "--out", dir.join("new/out").to_str().unwrap()])
        .args(["--service", &service])
        .env("STEPSTONE_EVALUATOR", "/nonexistent/stepstone-evaluator")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("cannot start"), "{stderr}");
    assert!(files_of(&service).is_empty(), "left behind: {:?}", files_of(&service));
    // Nor a results folder: it was made for the run (its missing parent too) and stays empty.
    assert!(!dir.join("new").exists(), "the folder of a run that did not start is left");
    // An earlier run's folder given as `--out` keeps its files as they were.
    let earlier = dir.join("earlier");
    std::fs::create_dir_all(&earlier).unwrap();
    std::fs::write(earlier.join("config.toml"), "# an earlier run\n").unwrap();
    let out = stepstone()
        .args(["run", exp.to_str().unwrap(), "--no-plots", "--out", earlier.to_str().unwrap()])
        .args(["--service", &service])
        .env("STEPSTONE_EVALUATOR", "/nonexistent/stepstone-evaluator")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(read(&earlier, "config.toml"), "# an earlier run\n");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn too_little_shared_memory_is_a_clear_error_at_start() {
    let _starts = starts();
    let mut options = PoolOptions::new(1);
    options.sizing = Sizing { max_batch_floats: 1 << 40, ..DEFAULT_SIZING };
    options.executable = Some(evaluator_exe());
    let err = ProcessPool::start(options).err().expect("must not start").to_string();
    assert!(err.contains("out of shared memory"), "{err}");
    // An evaluator started by hand checks for its own services.
    let service = format!("shm-{}", std::process::id());
    // Its learner gone from the start: an evaluator that did not check would serve until it
    // noticed, then exit 0.
    let mut gone = Command::new("true").spawn().unwrap();
    gone.wait().unwrap();
    let out = Command::new(evaluator_exe())
        .args(["--service", &service, "--parent", &gone.id().to_string()])
        .args(["--max-batch-floats", &(1u64 << 40).to_string()])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("out of shared memory"), "{stderr}");
    assert!(files_of(&service).is_empty(), "{:?}", files_of(&service));
}

#[test]
fn an_evaluator_started_by_hand_attaches_to_a_running_learner() {
    let _starts = starts();
    use stepstone::eval::{Backend, InProcess};
    let service = format!("hand-{}", std::process::id());
    let mut options = PoolOptions::new(0);
    options.service = Some(service.clone());
    let pool = ProcessPool::start(options).unwrap();
    // The `stepstone` executable's own `evaluator` subcommand, started by hand.
    let s = DEFAULT_SIZING;
    let mut hand = Command::new(env!("CARGO_BIN_EXE_stepstone"))
        .args(["evaluator", "--service", &service, "--max-evaluators", &s.max_evaluators.to_string()])
        .args([
            "--max-batch-floats",
            &s.max_batch_floats.to_string(),
            "--max-result-outcomes",
            &s.max_result_outcomes.to_string(),
        ])
        .spawn()
        .unwrap();
    pool.wait_for_evaluators(1, Duration::from_secs(20)).unwrap();
    assert_eq!(pool.evaluators(), vec![hand.id()]);
    let domain = Domain::from_toml("coupling = 3").unwrap();
    let weights: Vec<f32> =
        (0..5 * domain.n_rovers() * domain.n_weights()).map(|k| ((k * 37 % 101) as f32 / 50.0) - 1.0).collect();
    let failed = vec![false; domain.n_rovers()];
    let mut remote = vec![AgentOutcome::default(); 5 * domain.n_rovers()];
    pool.open(&domain, 4).unwrap().evaluate(&weights, &failed, RewardKind::Dpp, &mut remote).unwrap();
    let mut local = vec![AgentOutcome::default(); 5 * domain.n_rovers()];
    InProcess::new().open(&domain, 4).unwrap().evaluate(&weights, &failed, RewardKind::Dpp, &mut local).unwrap();
    assert_eq!(remote, local);
    drop(pool);
    // The pool's shutdown message reaches hand-started evaluators too.
    wait_for("the hand-started evaluator to exit", Duration::from_secs(5), || matches!(hand.try_wait(), Ok(Some(_))));
    assert!(files_of(&service).is_empty(), "{:?}", files_of(&service));
}

/// An evaluator started by hand on a service no learner listens on (a mistyped name) says
/// so once, and keeps waiting for one.
#[test]
fn an_evaluator_with_no_learner_says_it_is_waiting() {
    let _starts = starts();
    let service = format!("nobody-{}", std::process::id());
    let _clean = CleanFiles(service.clone());
    let mut evaluator = Command::new(evaluator_exe())
        .args(["--service", &service, "--parent", &std::process::id().to_string()])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = evaluator.stderr.take().unwrap();
    let (lines, said) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        use std::io::BufRead;
        for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = lines.send(line);
        }
    });
    let notice = stepstone_evaluator::server::NO_LEARNER_NOTICE;
    let deadline = Instant::now() + notice + Duration::from_secs(10);
    let mut seen = Vec::new();
    while Instant::now() < deadline && !seen.iter().any(|l: &String| l.contains("no learner on service")) {
        if let Ok(line) = said.recv_timeout(Duration::from_millis(100)) {
            seen.push(line);
        }
    }
    assert!(matches!(evaluator.try_wait(), Ok(None)), "it should keep waiting: {seen:?}");
    let _ = evaluator.kill();
    let _ = evaluator.wait();
    assert!(seen.iter().any(|l| l.contains(&format!("no learner on service `{service}`"))), "{seen:?}");
}

/// An evaluator started by hand whose terminal is closed (SIGHUP) stops as on Ctrl-C: exit 0,
/// its files removed. (SIGHUP's default ended it at once and left them.) Both the
/// `stepstone-evaluator` executable and `stepstone evaluator`.
#[test]
fn an_evaluator_started_by_hand_stops_cleanly_on_sighup() {
    let _starts = starts();
    for (k, exe) in [evaluator_exe(), PathBuf::from(env!("CARGO_BIN_EXE_stepstone"))].into_iter().enumerate() {
        let service = format!("hup-{k}-{}", std::process::id());
        let mut cmd = Command::new(&exe);
        if k == 1 {
            let s = DEFAULT_SIZING;
            cmd.args(["evaluator", "--max-evaluators", &s.max_evaluators.to_string()]);
            cmd.args(["--max-batch-floats", &s.max_batch_floats.to_string()]);
            cmd.args(["--max-result-outcomes", &s.max_result_outcomes.to_string()]);
        }
        let mut evaluator = cmd.args(["--service", &service]).stderr(Stdio::null()).spawn().unwrap();
        wait_for("its services", Duration::from_secs(10), || !files_of(&service).is_empty());
        // SAFETY: sending a signal to our own child has no memory-safety preconditions.
        unsafe { libc::kill(evaluator.id() as i32, libc::SIGHUP) };
        let mut status = None;
        let exited = (0..500).any(|_| {
            status = evaluator.try_wait().unwrap();
            std::thread::sleep(Duration::from_millis(20));
            status.is_some()
        });
        if !exited {
            let _ = evaluator.kill();
            let _ = evaluator.wait();
            panic!("{exe:?} went on serving after SIGHUP");
        }
        let status = status.expect("it exited");
        assert!(status.success(), "{exe:?}: {status}");
        assert!(files_of(&service).is_empty(), "{exe:?} left {:?}", files_of(&service));
    }
}

#[test]
fn batches_split_into_several_samples_equal_in_process_on_both_write_paths() {
    let _starts = starts();
    for spread in [false, true] {
        batches_split_into_parts_equal_in_process(spread);
    }
}

/// Parts of at most 48 teams (sample size), so 100 teams go as 48 + 32 + 20 (or, spread over
/// the two evaluator processes, 32 + 32 + 32 + 4); some rovers failed, so the flags travel too.
fn batches_split_into_parts_equal_in_process(spread: bool) {
    use stepstone::eval::{Backend, InProcess};
    use stepstone_evaluator::Kernel;
    let domain = Domain::from_toml("coupling = 3").unwrap();
    let team_len = domain.n_rovers() * domain.n_weights();
    let mut options = PoolOptions::new(2);
    options.executable = Some(evaluator_exe());
    options.kernel = Kernel::Portable;
    options.sizing = Sizing { max_batch_floats: 48 * team_len + domain.n_rovers(), ..DEFAULT_SIZING };
    options.spread = spread;
    let pool = ProcessPool::start(options).unwrap();
    pool.wait_for_evaluators(2, Duration::from_secs(20)).unwrap();
    let teams = 100;
    let weights: Vec<f32> = (0..teams * team_len).map(|k| ((k * 7919 % 1013) as f32 / 250.0) - 2.0).collect();
    let mut failed = vec![false; domain.n_rovers()];
    failed[3] = true;
    let local_backend = InProcess { parallel_teams: false, kernel: Kernel::Portable };
    let mut local = vec![AgentOutcome::default(); teams * domain.n_rovers()];
    local_backend.open(&domain, 9).unwrap().evaluate(&weights, &failed, RewardKind::Dpp, &mut local).unwrap();
    let mut session = pool.open(&domain, 9).unwrap();
    // Copied from the caller's weights.
    let mut copied = vec![AgentOutcome::default(); teams * domain.n_rovers()];
    let sent = pool.stats().batches;
    session.evaluate(&weights, &failed, RewardKind::Dpp, &mut copied).unwrap();
    assert_eq!(copied, local);
    assert_eq!(pool.stats().batches - sent, if spread { 4 } else { 3 });
    // Written by a closure, as mutation writes offspring.
    let mut filled = vec![AgentOutcome::default(); teams * domain.n_rovers()];
    let mut fill = |first: usize, dst: &mut [f32]| dst.copy_from_slice(&weights[first * team_len..][..dst.len()]);
    session.evaluate_with(teams, &mut fill, &failed, RewardKind::Dpp, &mut filled).unwrap();
    assert_eq!(filled, local);
    // The failure flags travel with the batch: without them the same teams score otherwise.
    let mut unfailed = vec![AgentOutcome::default(); teams * domain.n_rovers()];
    session.evaluate(&weights, &vec![false; domain.n_rovers()], RewardKind::Dpp, &mut unfailed).unwrap();
    assert_ne!(unfailed, copied);
    // A weight that is not finite, in the second part: the evaluator rejects its sample and
    // the error names the number as in-process evaluation names it; the session goes on.
    let mut bad = weights.clone();
    bad[57 * team_len + 4 * domain.n_weights() + 9] = f32::INFINITY;
    let err = session.evaluate(&bad, &failed, RewardKind::Dpp, &mut copied).unwrap_err().to_string();
    assert_eq!(err, "weights: team 57, rover 4, weight 9 is not finite");
    let local_err = local_backend.open(&domain, 9).unwrap().evaluate(&bad, &failed, RewardKind::Dpp, &mut local);
    assert_eq!(local_err.unwrap_err().to_string(), err);
    // The other parts' results, which come after the error, are dropped as they come, and
    // their evaluators' loads counted down: after many such batches (more than the inboxes
    // hold) nothing is left over and the next batch goes through.
    for _ in 0..12 {
        session.evaluate(&bad, &failed, RewardKind::Dpp, &mut copied).unwrap_err();
    }
    wait_for("the abandoned parts' results", Duration::from_secs(20), || pool.pending() == 0);
    session.evaluate(&weights, &failed, RewardKind::Dpp, &mut copied).unwrap();
    assert_eq!(copied, filled);
    assert_eq!(pool.pending(), 0);
}
