//! The evaluator process's loop: receive worlds and batches over iceoryx2, evaluate the
//! batches addressed to this process, write the outcomes straight into loaned result samples.
//!
//! Batches come to its own inbox (`batches-<pid>`, see `stepstone_shared::wire`). Idle, it
//! blocks on its `batch-ready-<pid>` event (with a short timeout to notice a dead learner);
//! it never spins. A malformed sample gets an error result and a log line naming
//! the batch, and the loop goes on.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use stepstone_shared::wire::{
    BatchHeader, Ipc, Links, MAGIC, ResultHeader, ResultKind, SHUTDOWN, ServiceNames, Sizing, VERSION, WireError,
};
use stepstone_shared::{AgentOutcome, Domain, RewardKind};

use crate::evaluate::{Batch, BatchError, Evaluator, Scratch};
use crate::kernel::Kernel;

/// How the process runs.
#[derive(Clone, Debug)]
pub struct ServeOptions {
    pub service: String,
    /// Pin to this core.
    pub core: Option<usize>,
    pub sizing: Sizing,
    /// Exit when this process is gone (the learner that spawned us).
    pub parent_pid: Option<u32>,
    pub kernel: Kernel,
    /// The nice value to run at (0: as started). The learner starts its evaluators at
    /// [`SPAWNED_NICE`]: see there.
    pub nice: u8,
    /// A world no batch has used for this long is forgotten ([`FORGET_WORLDS_AFTER`]).
    pub forget_after: Duration,
}

/// How long an evaluator keeps a world no batch uses. A run sends one world per trial, and
/// each kept world holds an evaluator: its domain, world and a trajectory's worth of
/// positions (the buffers it works in are the process's one [`Scratch`]). When each world
/// also had its own buffers, about 100 KB at the standard setting, a process that kept every
/// world of a 3000-trial run grew to 300 MB; without them a few KB a world still add up
/// over a run of any length. A batch for a
/// forgotten world is answered `UnknownWorld`, and its session publishes the world again: a
/// world forgotten too early costs a round trip and a rebuild, never a different result.
pub const FORGET_WORLDS_AFTER: Duration = Duration::from_secs(2);

/// A world's evaluator, and when a batch last used it.
struct Kept {
    evaluator: Evaluator,
    used: Instant,
}

/// The nice value `stepstone` starts its evaluator processes at. Evaluators compute for as long
/// as they have batches; the learner's threads wake for short bursts (a result to hand over, the
/// next batch to write) and the evaluators wait on them. At the same priority a woken learner
/// thread could wait for an evaluator's time slice to end while the evaluators' queues ran dry;
/// below the learner's priority, the learner runs at once. With no other work on the machine
/// the evaluators still get every cycle the learner leaves.
pub const SPAWNED_NICE: u8 = 10;

/// Lowers this process's priority to `nice` (0 leaves it).
fn lower_priority(nice: u8) -> Result<(), String> {
    if nice == 0 {
        return Ok(());
    }
    #[cfg(unix)]
    {
        // SAFETY: `setpriority` on this process (`who = 0`) only changes its nice value.
        if unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, libc::c_int::from(nice)) } != 0 {
            return Err(format!("cannot set nice {nice}: {}", std::io::Error::last_os_error()));
        }
    }
    Ok(())
}

/// How long an evaluator waits for a learner on its service before it says it is waiting.
pub const NO_LEARNER_NOTICE: Duration = Duration::from_secs(3);

/// Session notifiers an evaluator keeps at most (a run opens one session per trial); past
/// that they are all dropped and opened again as batches come.
const MAX_SESSION_NOTIFIERS: usize = 64;

/// Whether process `pid` is alive (not gone, not a zombie).
pub fn process_alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => {
            // The state follows the parenthesised command name.
            let state = stat.rsplit_once(')').and_then(|(_, rest)| rest.trim_start().chars().next());
            !matches!(state, Some('Z') | Some('X') | None)
        }
        Err(_) => false,
    }
}

/// Raised by SIGHUP once [`catch_hangup`] is called: the terminal a process started by hand
/// runs in was closed. iceoryx2's node catches SIGINT and SIGTERM only; SIGHUP's default
/// ended the process at once and left its shared-memory files behind.
static HUNG_UP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

extern "C" fn on_hangup(_: libc::c_int) {
    HUNG_UP.store(true, std::sync::atomic::Ordering::Relaxed);
}

/// Whether `signal` is ignored now (`nohup`'s SIGHUP, a shell's background job's SIGINT).
pub fn signal_ignored(signal: libc::c_int) -> bool {
    // SAFETY: `sigaction` with a null new action only reads the current one into `old`, a
    // valid out-pointer; all zeros is a valid `sigaction` value.
    let mut old: libc::sigaction = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::sigaction(signal, std::ptr::null(), &mut old) };
    rc == 0 && old.sa_sigaction == libc::SIG_IGN
}

/// Catches SIGHUP ([`hung_up`] then says so), unless the process was started ignoring it
/// (`nohup`), which it keeps doing.
pub fn catch_hangup() {
    if signal_ignored(libc::SIGHUP) {
        return;
    }
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe { libc::signal(libc::SIGHUP, on_hangup as *const () as libc::sighandler_t) };
}

/// Whether SIGHUP came since [`catch_hangup`].
pub fn hung_up() -> bool {
    HUNG_UP.load(std::sync::atomic::Ordering::Relaxed)
}

/// Free bytes in `/dev/shm`, where the services' shared memory lives (`None`: not known).
pub fn shm_free_bytes() -> Option<u64> {
    let path = std::ffi::CString::new("/dev/shm").ok()?;
    // SAFETY: `statvfs` is plain integers, for which all zeros is a valid value.
    let mut stat: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: `path` is a valid C string and `stat` a valid out-pointer.
    let rc = unsafe { libc::statvfs(path.as_ptr(), &mut stat) };
    (rc == 0).then(|| stat.f_bavail as u64 * stat.f_frsize as u64)
}

/// A log line on stderr; one that cannot be written (the learner's stderr, which the
/// evaluator shares, closed) is dropped: `eprintln!` would panic, and the evaluator stop.
fn log(message: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr().lock(), "stepstone-evaluator[{}]: {message}", std::process::id());
}

/// Serves until told to stop, until the learner is gone, or until SIGINT/SIGTERM (or SIGHUP,
/// after [`catch_hangup`]).
///
/// The last process out of a run removes what is left of it: an evaluator whose learner was
/// killed (whose files iceoryx2 does not remove) and that finds no live node on the run's
/// prefix, once its own node is gone, removes the run's files.
pub fn serve(options: &ServeOptions) -> Result<(), String> {
    let names = ServiceNames::new(&options.service)?;
    let served = serve_on(options, &names);
    if let Err(e) = names.remove_files_if_unused() {
        log(&format!("the run's files are left: {e}"));
    }
    served
}

/// [`serve`], with every port and the node dropped on return.
fn serve_on(options: &ServeOptions, names: &ServiceNames) -> Result<(), String> {
    if let Err(e) = lower_priority(options.nice) {
        log(&format!("{e}; running at the priority it was started with"));
    }
    if let Some(core) = options.core {
        let cores = core_affinity::get_core_ids().unwrap_or_default();
        match cores.iter().find(|c| c.id == core) {
            Some(&id) if core_affinity::set_for_current(id) => {}
            _ => log(&format!("could not pin to core {core}; running unpinned")),
        }
    }
    // `/dev/shm` is sparse: a segment bigger than what is free is created fine, and the
    // process dies of SIGBUS when it touches the pages that are not there. (The learner checks
    // for the evaluators it spawns; this covers one started by hand.)
    let need = options.sizing.evaluator_bytes();
    if let Some(free) = shm_free_bytes()
        && free < need
    {
        return Err(format!(
            "out of shared memory: this evaluator's services need up to {} MiB in /dev/shm but only {} MiB are free; enlarge /dev/shm or lower the batch size",
            need >> 20,
            free >> 20
        ));
    }
    let config = names.config()?;
    let node = NodeBuilder::new().config(&config).create::<Ipc>().map_err(|e| format!("node: {e:?}"))?;
    let links = Links::open(&node, names, &options.sizing)?;
    let me = std::process::id();
    // This evaluator's own inbox, ready before the hello that tells the learner of it.
    let inbox = Links::inbox(&node, names, &options.sizing, me)?;
    let batches = inbox.batches.subscriber_builder().create().map_err(|e| format!("batch subscriber: {e:?}"))?;
    let worlds = links.worlds.subscriber_builder().create().map_err(|e| format!("world subscriber: {e:?}"))?;
    let results = links
        .results
        .publisher_builder()
        .initial_max_slice_len(options.sizing.max_result_outcomes.max(1))
        .max_loaned_samples(2)
        .create()
        .map_err(|e| format!("result publisher: {e:?}"))?;
    let wake = inbox.ready.listener_builder().create().map_err(|e| format!("listener: {e:?}"))?;
    let notify = links.result_ready.notifier_builder().create().map_err(|e| format!("notifier: {e:?}"))?;
    // Outcomes are evaluated straight into the loaned result sample: a result sample of `len`
    // outcomes that `fill` writes; if `fill` rejects the batch, the sample goes back to the
    // pool unsent and the rejection is returned.
    type Fill<'f> = dyn FnMut(&mut [AgentOutcome]) -> Result<(), WireError> + 'f;
    let send_filled =
        |header: ResultHeader, len: usize, fill: &mut Fill<'_>| -> Result<Result<(), WireError>, String> {
            let mut sample = results.loan_slice_uninit(len).map_err(|e| format!("loan result: {e:?}"))?;
            *sample.user_header_mut() = header;
            let mut sample = sample.write_from_fn(|_| AgentOutcome::default());
            if let Err(rejected) = fill(sample.payload_mut()) {
                return Ok(Err(rejected));
            }
            sample.send().map_err(|e| format!("send result: {e:?}"))?;
            Ok(Ok(()))
        };
    let send = |header: ResultHeader| send_filled(header, 0, &mut |_| Ok(())).map(|_| ());
    // A batch's outcomes wake only its session's thread, through the session's own event
    // service (opened on its first batch; `Links::session_done`); everything else, and a
    // session whose service does not open, wakes the learner's dispatcher.
    let mut sessions: HashMap<u64, iceoryx2::port::notifier::Notifier<Ipc>> = HashMap::new();
    let mut announce = |world: Option<u64>| {
        if let Some(world) = world {
            if !sessions.contains_key(&world) {
                if sessions.len() >= MAX_SESSION_NOTIFIERS {
                    sessions.clear();
                }
                let opened = Links::session_done(&node, names, &options.sizing, world, false)
                    .and_then(|service| service.notifier_builder().create().map_err(|e| format!("{e:?}")));
                if let Ok(notifier) = opened {
                    sessions.insert(world, notifier);
                }
            }
            if let Some(notifier) = sessions.get(&world) {
                let _ = notifier.notify();
                return;
            }
        }
        let _ = notify.notify();
    };
    let hello = ResultHeader {
        magic: MAGIC,
        version: VERSION,
        evaluator: me,
        kind: ResultKind::Hello as u32,
        ..Default::default()
    };
    send(hello)?;
    announce(None);
    let mut evaluators: HashMap<u64, Kept> = HashMap::new();
    // One set of buffers for every world's evaluator: a run keeps several worlds in flight
    // (one per trial), and their batches take turns, so one scratch in the core's cache, not
    // one per world.
    let mut scratch = Scratch::new();
    let mut learner = options.parent_pid;
    let mut last_check = Instant::now();
    let mut last_hello = Instant::now();
    let (started, mut said_waiting) = (Instant::now(), false);
    let mut worked = false;
    let mut failed: Vec<bool> = Vec::new();
    'serve: loop {
        if node.wait(Duration::ZERO).is_err() || hung_up() {
            break;
        }
        // Right after work, poll for the next batch a little (a sleep and a wake-up across
        // cores cost about 6 us of CPU here, and their latency grows on a loaded host; a
        // batch announced during the poll costs its notifier no system call); otherwise
        // block until a batch is announced, or until it is time to check on the learner.
        let spin_until = Instant::now() + Duration::from_micros(if worked { 50 } else { 0 });
        let mut announced = false;
        while Instant::now() < spin_until && !announced {
            announced = batches.has_samples().unwrap_or(false);
            std::hint::spin_loop();
        }
        if announced {
            let _ = wake.try_wait(|_| {});
        } else {
            stepstone_shared::wire::wait_for_event(&wake, Duration::from_millis(200));
        }
        worked = false;
        drain_worlds(&worlds, &mut evaluators, &mut learner, options.kernel);
        // The inbox's samples in the order they came: the inbox is the address, every sample
        // in it is this evaluator's.
        while let Ok(Some(sample)) = batches.receive() {
            let h = *sample.user_header();
            if h.magic == MAGIC && h.reward_kind == SHUTDOWN {
                break 'serve;
            }
            if learner.is_none() && h.learner_pid != 0 && h.magic == MAGIC {
                learner = Some(h.learner_pid);
            }
            let mut verdict = check(&h, sample.payload(), &evaluators);
            if verdict == Err(WireError::UnknownWorld) {
                // The world may have arrived after this round drained the worlds.
                drain_worlds(&worlds, &mut evaluators, &mut learner, options.kernel);
                verdict = check(&h, sample.payload(), &evaluators);
            }
            // The weights' finiteness is checked by the evaluation itself (the lane kernels'
            // pass over them; the header and layout were checked above), into the loaned
            // result sample: a rejected batch's sample goes back unsent, an error in its place.
            let outcome = match verdict {
                Err(error) => Err(error),
                Ok(kind) => {
                    let evaluator = &evaluators.get(&h.world_id).expect("checked").evaluator;
                    let payload = sample.payload();
                    let weights_len = payload.len() - h.agents_per_team as usize;
                    failed.clear();
                    failed.extend(payload[weights_len..].iter().map(|&f| f != 0.0));
                    let batch = Batch { weights: &payload[..weights_len], failed: &failed, kind };
                    let header = ResultHeader {
                        batch_id: h.batch_id,
                        kind: ResultKind::Outcomes as u32,
                        team_count: h.team_count,
                        ..hello
                    };
                    worked = true;
                    let agents = h.team_count as usize * h.agents_per_team as usize;
                    let mut evaluate = |out: &mut [AgentOutcome]| {
                        evaluator.evaluate_in(&mut scratch, &batch, out).map_err(|e| match e {
                            BatchError::NonFinite { .. } => WireError::NonFinite,
                            _ => WireError::BadSize,
                        })
                    };
                    send_filled(header, agents, &mut evaluate)?
                }
            };
            // Used from the end of its batch: nothing forgets a world during one.
            if let Some(kept) = evaluators.get_mut(&h.world_id) {
                kept.used = Instant::now();
            }
            match outcome {
                Ok(()) => announce(Some(h.world_id)),
                Err(error) => {
                    // Not a fault: a world this process has not received yet (it attached
                    // late) or has forgotten; the session publishes it again.
                    if error != WireError::UnknownWorld {
                        log(&format!("batch {}: rejected: {error}", h.batch_id));
                    }
                    let header = ResultHeader {
                        batch_id: h.batch_id,
                        kind: ResultKind::Error as u32,
                        error: error as u32,
                        ..hello
                    };
                    send(header)?;
                    // The dispatcher too: a rejected sample may name no session.
                    announce(Some(h.world_id));
                    announce(None);
                }
            }
        }
        if last_check.elapsed() > Duration::from_millis(250) {
            last_check = Instant::now();
            if let Some(pid) = learner
                && !process_alive(pid)
            {
                log(&format!("learner {pid} is gone; exiting"));
                break;
            }
            node.try_cleanup_dead_nodes();
            evaluators.retain(|_, kept| kept.used.elapsed() < options.forget_after);
            // Said once: with no learner listening on the service, a mistyped name (or the
            // name of a `stepstone serve`, whose own evaluators are on a service of their
            // own) would otherwise look like an evaluator at work.
            if !said_waiting
                && started.elapsed() > NO_LEARNER_NOTICE
                && links.results.dynamic_config().number_of_subscribers() == 0
            {
                said_waiting = true;
                log(&format!(
                    "no learner on service `{}` after {} s (a run started with `--service {}` attaches this evaluator); waiting",
                    options.service,
                    NO_LEARNER_NOTICE.as_secs(),
                    options.service
                ));
            }
        }
        // A learner that attached after our first hello (hand-started evaluators) learns of us
        // from a repeated hello while we have seen no learner.
        if learner.is_none() && last_hello.elapsed() > Duration::from_millis(500) {
            last_hello = Instant::now();
            send(hello)?;
            announce(None);
        }
    }
    let bye = ResultHeader { kind: ResultKind::Bye as u32, ..hello };
    let _ = send(bye);
    announce(None);
    Ok(())
}

type WorldSubscriber = iceoryx2::port::subscriber::Subscriber<Ipc, [u8], stepstone_shared::wire::WorldHeader>;

/// Takes every world sample waiting: builds its evaluator, learns the learner's pid.
fn drain_worlds(
    worlds: &WorldSubscriber,
    evaluators: &mut HashMap<u64, Kept>,
    learner: &mut Option<u32>,
    kernel: Kernel,
) {
    while let Ok(Some(sample)) = worlds.receive() {
        let h = *sample.user_header();
        if h.magic != MAGIC || h.version != VERSION {
            log(&format!("world {}: rejected: wrong magic or version", h.world_id));
            continue;
        }
        let text = String::from_utf8_lossy(sample.payload());
        match Domain::from_toml(&text) {
            Ok(domain) => {
                evaluators.entry(h.world_id).or_insert_with(|| {
                    let evaluator = Evaluator::for_seed(&domain, h.seed);
                    Kept { evaluator: evaluator.clone().with_kernel(kernel).unwrap_or(evaluator), used: Instant::now() }
                });
            }
            Err(e) => log(&format!("world {}: rejected: {e}", h.world_id)),
        }
        if learner.is_none() && h.learner_pid != 0 {
            *learner = Some(h.learner_pid);
        }
    }
}

/// Checks a batch sample against its header and the known worlds.
fn check(h: &BatchHeader, payload: &[f32], evaluators: &HashMap<u64, Kept>) -> Result<RewardKind, WireError> {
    if h.magic != MAGIC {
        return Err(WireError::BadMagic);
    }
    if h.version != VERSION {
        return Err(WireError::BadVersion);
    }
    let kind = RewardKind::from_code(h.reward_kind).ok_or(WireError::BadKind)?;
    let domain = evaluators.get(&h.world_id).ok_or(WireError::UnknownWorld)?.evaluator.domain();
    if h.agents_per_team as usize != domain.n_rovers() || h.weights_per_agent as usize != domain.n_weights() {
        return Err(WireError::WrongShape);
    }
    let expected =
        h.team_count as u64 * h.agents_per_team as u64 * h.weights_per_agent as u64 + h.agents_per_team as u64;
    if payload.len() as u64 != expected {
        return Err(WireError::BadSize);
    }
    // The failure flags here; the weights in the evaluator's own check.
    let flags = &payload[payload.len() - h.agents_per_team as usize..];
    if flags.iter().any(|f| !f.is_finite()) {
        return Err(WireError::NonFinite);
    }
    Ok(kind)
}
