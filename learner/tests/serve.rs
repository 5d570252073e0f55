//! `stepstone serve` through the Rust client: in-process rewards, errors, many clients.

use std::process::{Command, Stdio};
use std::time::Duration;

use stepstone::client::Client;
use stepstone::eval::{Backend, InProcess};
use stepstone_shared::{AgentOutcome, Domain, RewardKind};

fn evaluator_exe() -> std::path::PathBuf {
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().unwrap();
    [dir.join("stepstone-evaluator"), dir.join("../stepstone-evaluator")].into_iter().find(|p| p.exists()).unwrap()
}

struct Server(std::process::Child);

impl Drop for Server {
    fn drop(&mut self) {
        // SAFETY: a signal to our own child has no memory-safety preconditions.
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        let _ = self.0.wait();
    }
}

fn serve(service: &str) -> Server {
    serve_with(service, &[])
}

fn serve_with(service: &str, more: &[&str]) -> Server {
    let child = Command::new(env!("CARGO_BIN_EXE_stepstone"))
        .args(["serve", "--service", service, "--seed", "9", "--workers", "2"])
        .args(more)
        .env("STEPSTONE_EVALUATOR", evaluator_exe())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    Server(child)
}

fn connect(service: &str) -> Client {
    for _ in 0..200 {
        if let Ok(c) = Client::connect(service) {
            return c;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("the server did not come up");
}

#[test]
fn served_rewards_equal_in_process_rewards_and_bad_requests_are_answered() {
    let service = format!("rs-{}", std::process::id());
    let server = serve(&service);
    let mut client = connect(&service);
    assert_eq!((client.agents, client.weights_per_agent), (12, 101));
    let domain = Domain::from_toml("coupling = 3").unwrap();
    let teams = 40;
    let weights: Vec<f32> = (0..teams * 12 * 101).map(|k| ((k * 7919 % 2003) as f32 / 1000.0) - 1.0).collect();
    let mut served = Vec::new();
    client.evaluate(&weights, RewardKind::Dpp, &mut served).unwrap();
    let mut local = vec![AgentOutcome::default(); teams * 12];
    InProcess::new().open(&domain, 9).unwrap().evaluate(&weights, &[false; 12], RewardKind::Dpp, &mut local).unwrap();
    assert_eq!(served, local);
    // Bad requests: an error answer each, and the server goes on.
    let mut out = Vec::new();
    let mut nan = weights[..12 * 101].to_vec();
    nan[5] = f32::NAN;
    let err = client.request(&nan, 1, 12, 101, 2, &mut out).unwrap_err().to_string();
    assert!(err.contains("NaN"), "{err}");
    let err = client.request(&weights[..12 * 101], 1, 12, 100, 2, &mut out).unwrap_err().to_string();
    assert!(err.contains("domain"), "{err}");
    let err = client.request(&weights[..12 * 101], 1, 12, 101, 9, &mut out).unwrap_err().to_string();
    assert!(err.contains("reward kind"), "{err}");
    let err = client.request(&weights[..12 * 101 - 1], 1, 12, 101, 2, &mut out).unwrap_err().to_string();
    assert!(err.contains("size"), "{err}");
    // An incompatible client gets a clear version error, not garbage.
    client.protocol_version = 99;
    let err = client.evaluate(&weights[..12 * 101], RewardKind::G, &mut out).unwrap_err().to_string();
    assert!(err.contains("protocol version mismatch"), "{err}");
    client.protocol_version = stepstone_shared::wire::VERSION;
    // A second client, interleaved: each gets its own answers.
    let mut other = connect(&service);
    let mut a = Vec::new();
    let mut b = Vec::new();
    other.evaluate(&weights[..2 * 12 * 101], RewardKind::G, &mut a).unwrap();
    client.evaluate(&weights[..2 * 12 * 101], RewardKind::G, &mut b).unwrap();
    assert_eq!(a, b);
    assert_eq!(a[0].g, local[0].g);
    // Regression: a server stopped with SIGTERM leaves nothing of its prefix behind.
    drop((client, other));
    drop(server);
    assert!(stepstone::ipc::files_of(&service).is_empty(), "{:?}", stepstone::ipc::files_of(&service));
}

/// A client that finds no server says so and leaves nothing behind (its node came and went:
/// iceoryx2 keeps the prefix's management segment, which no server would remove).
#[test]
fn a_client_with_no_server_fails_and_leaves_no_files() {
    let service = format!("rsnone-{}", std::process::id());
    let err = Client::connect(&service).err().expect("no server").to_string();
    assert!(err.contains("no stepstone service"), "{err}");
    assert!(stepstone::ipc::files_of(&service).is_empty(), "{:?}", stepstone::ipc::files_of(&service));
}

/// A client that finds no server removes only what its own node left (iceoryx2's counter of
/// node ids), never a service's files. It had removed every file of the prefix when it saw no
/// live node, and a client polling for a server that was starting then removed the files the
/// server made between that check and the removal: the server served nobody ("the server did
/// not come up", about once in a hundred starts under load). A file of the prefix stands in
/// for the starting server's.
#[test]
fn a_client_that_finds_no_server_leaves_a_services_files_alone() {
    let service = format!("rsleave-{}", std::process::id());
    let standin = std::path::PathBuf::from(format!("/dev/shm/stepstone_{service}_standin.data"));
    std::fs::write(&standin, b"a starting server's").unwrap();
    let err = Client::connect(&service).err().expect("no server").to_string();
    assert!(err.contains("no stepstone service"), "{err}");
    // The client's own counter stays too (beside another file it cannot tell it is alone);
    // the next server under the name removes both at its start.
    assert!(stepstone::ipc::files_of(&service).contains(&standin), "{:?}", stepstone::ipc::files_of(&service));
    stepstone_shared::wire::remove_run_files(stepstone::ipc::files_of(&service));
}

#[test]
fn a_dead_server_fails_the_waiting_client_quickly() {
    let service = format!("rsdead-{}", std::process::id());
    let mut server = serve(&service);
    let mut client = connect(&service);
    server.0.kill().unwrap();
    server.0.wait().unwrap();
    let start = std::time::Instant::now();
    let err = client.evaluate(&vec![0.0; 12 * 101], RewardKind::G, &mut Vec::new()).unwrap_err().to_string();
    assert!(err.contains("died"), "{err}");
    assert!(start.elapsed() < Duration::from_secs(3));
    // A killed server cannot clean up; the next server under the name would. Tidy here.
    drop(client);
    stepstone_shared::wire::remove_run_files(stepstone::ipc::files_of(&service));
}

/// A request the server accepted but cannot evaluate is answered with an error status, and
/// the server says why in its log. Here its evaluator processes are killed and none can be
/// started again (the executable it was given is gone). (The server answered such a request
/// with status 0, which is success, and no outcomes: the Python client then read outcomes
/// past the end of the sample.)
#[test]
fn a_request_the_server_cannot_evaluate_is_answered_with_an_error() {
    let service = format!("rsfail-{}", std::process::id());
    let dir = std::env::temp_dir().join(format!("stepstone-rsfail-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let exe = dir.join("stepstone-evaluator");
    std::fs::copy(evaluator_exe(), &exe).unwrap();
    let log = dir.join("server.log");
    let child = Command::new(env!("CARGO_BIN_EXE_stepstone"))
        .args(["serve", "--service", &service, "--seed", "9", "--workers", "2"])
        .env("STEPSTONE_EVALUATOR", &exe)
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let server = Server(child);
    let mut client = connect(&service);
    let weights = vec![0.5f32; 3 * 12 * 101];
    let mut out = Vec::new();
    client.evaluate(&weights, RewardKind::Dpp, &mut out).unwrap();
    assert_eq!(out.len(), 3 * 12);
    std::fs::remove_file(&exe).unwrap();
    let pid = server.0.id();
    let children: Vec<i32> = std::fs::read_dir(format!("/proc/{pid}/task"))
        .unwrap()
        .map(|task| std::fs::read_to_string(task.unwrap().path().join("children")).unwrap_or_default())
        .collect::<Vec<_>>()
        .join(" ")
        .split_whitespace()
        .map(|p| p.parse().unwrap())
        .collect();
    assert_eq!(children.len(), 2, "{children:?}");
    for child in &children {
        // SAFETY: a signal to our own child's children has no memory-safety preconditions.
        unsafe { libc::kill(*child, libc::SIGKILL) };
    }
    let err = client.evaluate(&weights, RewardKind::Dpp, &mut out).unwrap_err().to_string();
    assert!(err.contains("failed to evaluate"), "{err}");
    // The server goes on: it answers the next request too, with the same error.
    let err = client.evaluate(&weights, RewardKind::G, &mut out).unwrap_err().to_string();
    assert!(err.contains("failed to evaluate"), "{err}");
    drop(client);
    drop(server);
    let log = std::fs::read_to_string(&log).unwrap();
    assert!(log.contains("none could be started again"), "{log}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// SIGHUP (the server's terminal closed) stops the server as Ctrl-C and SIGTERM do: it exits
/// 0 with its evaluators stopped and no shared-memory file left, its own or its evaluators'.
/// (SIGHUP's default ended it at once and left both.)
#[test]
fn a_hangup_stops_the_server_cleanly() {
    let service = format!("rshup-{}", std::process::id());
    let mut server = serve(&service);
    let mut client = connect(&service);
    client.evaluate(&vec![0.5; 12 * 101], RewardKind::Dpp, &mut Vec::new()).unwrap();
    drop(client);
    let pid = server.0.id();
    // SAFETY: a signal to our own child has no memory-safety preconditions.
    unsafe { libc::kill(pid as i32, libc::SIGHUP) };
    let status = server.0.wait().unwrap();
    assert!(status.success(), "{status}");
    assert!(stepstone::ipc::files_of(&service).is_empty(), "{:?}", stepstone::ipc::files_of(&service));
    let pool_files: Vec<_> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|name| name.starts_with(&format!("stepstone_run-{pid}-")))
        .collect();
    assert!(pool_files.is_empty(), "{pool_files:?}");
}

#[test]
fn an_in_process_server_gives_the_same_rewards_with_no_evaluator_processes() {
    let service = format!("rsin-{}", std::process::id());
    let server = serve_with(&service, &["--in-process"]);
    let mut client = connect(&service);
    let domain = Domain::from_toml("coupling = 3").unwrap();
    let mut local = InProcess::new().open(&domain, 9).unwrap();
    // One lane group, two, and a part group; D++ and G.
    for (teams, kind) in [(1usize, RewardKind::Dpp), (30, RewardKind::Dpp), (77, RewardKind::G)] {
        let weights: Vec<f32> = (0..teams * 12 * 101).map(|k| ((k * 7919 % 2003) as f32 / 1000.0) - 1.0).collect();
        let mut served = Vec::new();
        client.evaluate(&weights, kind, &mut served).unwrap();
        let mut want = vec![AgentOutcome::default(); teams * 12];
        local.evaluate(&weights, &[false; 12], kind, &mut want).unwrap();
        assert_eq!(served, want, "{teams} teams");
    }
    let mut nan = vec![0.5f32; 2 * 12 * 101];
    nan[12 * 101 + 3] = f32::NAN;
    let err = client.evaluate(&nan, RewardKind::Dpp, &mut Vec::new()).unwrap_err().to_string();
    assert!(err.contains("NaN"), "{err}");
    // No evaluator processes: the server has no children.
    let pid = server.0.id();
    let children: Vec<String> = std::fs::read_dir(format!("/proc/{pid}/task"))
        .unwrap()
        .map(|task| std::fs::read_to_string(task.unwrap().path().join("children")).unwrap())
        .collect();
    assert!(!children.is_empty());
    assert!(children.iter().all(|c| c.trim().is_empty()), "the in-process server has children: {children:?}");
    drop(client);
    drop(server);
    assert!(stepstone::ipc::files_of(&service).is_empty(), "{:?}", stepstone::ipc::files_of(&service));
}

/// `--no-pin` is about evaluator processes, which `--in-process` has none of: the two together
/// are refused, naming both, before any service exists.
#[test]
fn no_pin_with_in_process_is_refused() {
    let service = format!("rsnopin-{}", std::process::id());
    let out = Command::new(env!("CARGO_BIN_EXE_stepstone"))
        .args(["serve", "--service", &service, "--in-process", "--no-pin"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("--no-pin") && err.contains("--in-process"), "{err}");
    assert!(stepstone::ipc::files_of(&service).is_empty());
}
