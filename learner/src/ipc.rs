//! Evaluation in evaluator processes over iceoryx2 shared memory: the multi-process
//! [`Backend`].
//!
//! Trial threads name a target evaluator (the least loaded, the one pinned to the thread's
//! core counted one batch lighter), loan a sample from the publisher of that evaluator's own
//! inbox (opened when its hello arrives; the samples it returned come back to that
//! publisher, so they stay in its core's cache), write their team block into it, and wait on
//! their session's own event service,
//! which evaluators notify after each of that session's outcomes: the woken thread takes the
//! results waiting itself (`drain`), with no hand-over through another thread. A dispatcher
//! thread blocks on the `result-ready` event (hellos, byes, rejections),
//! takes whatever results nobody took, and every 100 ms checks that the evaluators are alive;
//! a trial thread sees a lost batch within its 20 ms wait. The batches of an evaluator
//! that died are marked lost and their trials send them again to another evaluator (or to
//! the one respawned in its place), so a run finishes with the same results as an
//! undisturbed one: evaluation is a pure function of (world, weights, failures, kind).

use std::collections::{BTreeMap, HashMap};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow, bail};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use stepstone_evaluator::server::{SPAWNED_NICE, process_alive, shm_free_bytes};
use stepstone_evaluator::{Kernel, Trajectory, World};
use stepstone_shared::wire::{
    BatchHeader, DEFAULT_SIZING, Inbox, Ipc, Links, MAGIC, ResultHeader, ResultKind, SHUTDOWN, ServiceNames, Sizing,
    VERSION, WORLD_BYTES, WORLD_LOANS, WireError, WorldHeader, find_run_files, remove_run_files,
};
use stepstone_shared::{AgentOutcome, Domain, RewardKind};

use crate::eval::{Backend, Fill, Session};
use crate::output::log_line;

/// Sessions (trial threads in `stepstone run`, clients in the end-to-end bench) that keep one
/// evaluator process busy: one batch evaluated, two waiting. The waiting ones are the slack a
/// learner thread has to answer a result with its next batch: its wake-up, the write and the
/// send. On a KVM guest a learner core that sleeps between batches wakes slowly when the host
/// is loaded. With one batch waiting, one evaluator process ran dry and reached 0.63-0.78x of
/// in-process on the AMD host of 2026-12-17; with two waiting, 0.83-0.98x (benches/README).
pub const SESSIONS_PER_PROCESS: usize = 3;

/// Evaluator processes when `--workers` is not given, on a machine with `cpus` CPUs: one per
/// CPU, at most the services' [`Sizing::max_evaluators`] (the ports of the shared services;
/// the shared memory grows by [`Sizing::evaluator_bytes`] per evaluator). More than that is a
/// clear error at start-up; a default must not be one.
pub fn default_processes(cpus: usize) -> usize {
    cpus.clamp(1, DEFAULT_SIZING.max_evaluators)
}

/// How to run the evaluator processes.
#[derive(Clone, Debug)]
pub struct PoolOptions {
    /// Evaluator processes to spawn (0: only attach ones started by hand).
    pub processes: usize,
    /// Pin each process to a core.
    pub pin: bool,
    /// The service name; a fresh one per run when `None`.
    pub service: Option<String>,
    /// Respawn an evaluator that died.
    pub respawn: bool,
    pub kernel: Kernel,
    /// The `stepstone-evaluator` executable; found next to this one when `None`.
    pub executable: Option<PathBuf>,
    pub sizing: Sizing,
    /// How long a batch may wait for any evaluator to attach.
    pub attach_timeout: Duration,
    /// The nice value of the spawned evaluators (see [`SPAWNED_NICE`]).
    pub nice: u8,
    /// The run's stop flag (raised by Ctrl-C, SIGTERM or SIGHUP, or by a failed trial). Once it
    /// is raised an evaluator that exits is not replaced, and a batch with no evaluator left
    /// fails at once: the trials running stop at their next step anyway. (A Slurm `scancel`
    /// signals every process of the job, the evaluators too.)
    pub stop: Option<Arc<AtomicBool>>,
    /// Split every batch over the evaluators attached, in whole lane groups (a 30-team batch
    /// to two evaluators as 16 and 14 teams), so that one batch at a time keeps every
    /// evaluator busy: for `stepstone serve`, whose client sends one request at a time, and for
    /// a run with fewer trials than evaluators. Without it a batch is split only where it
    /// does not fit a sample, and several sessions keep the evaluators busy. The same results
    /// either way: evaluation is a pure function of each lane group.
    pub spread: bool,
}

impl PoolOptions {
    pub fn new(processes: usize) -> PoolOptions {
        PoolOptions {
            processes,
            pin: true,
            service: None,
            respawn: true,
            kernel: Kernel::best(),
            executable: None,
            sizing: DEFAULT_SIZING,
            attach_timeout: Duration::from_secs(30),
            nice: SPAWNED_NICE,
            stop: None,
            spread: false,
        }
    }

    fn stopping(&self) -> bool {
        self.stop.as_ref().is_some_and(|stop| stop.load(Ordering::Relaxed))
    }
}

/// Time spent in the transport, for the bench.
#[derive(Clone, Copy, Debug, Default)]
pub struct TransportStats {
    pub batches: u64,
    /// Nanoseconds trial threads spent loaning, addressing and sending batch samples and
    /// announcing them (not writing their teams: `write_ns`).
    pub send_ns: u64,
    /// Nanoseconds trial threads spent writing teams into batch samples: the copy of the
    /// caller's weights, or the caller's `fill` (a learner's mutation, which it would run with
    /// any backend).
    pub write_ns: u64,
    /// Nanoseconds trial threads spent taking results in and copying them out.
    pub receive_ns: u64,
}

/// Where a batch's teams come from.
enum Teams<'a, 'f> {
    /// Copied from the caller's weights (all teams of the batch, team-major).
    Copy(&'a [f32]),
    /// Written by the caller's closure, straight into the sample.
    Fill(&'a mut Fill<'f>),
}

#[derive(Debug)]
enum Pending {
    /// Sent to `target`, not answered yet.
    Waiting {
        target: u32,
    },
    Done(Vec<AgentOutcome>),
    Lost,
    Failed(WireError),
    /// Sent to `target` for a session that has stopped waiting (another part of its batch
    /// failed): the result is dropped when it comes, and the evaluator's load counted down.
    Abandoned {
        target: u32,
    },
}

/// An attached evaluator: its inbox's ports on the learner's side.
struct Outbox {
    publisher: Publisher<Ipc, [f32], BatchHeader>,
    wake: Notifier<Ipc>,
    _inbox: Inbox,
}

/// An evaluator the learner knows: its batches in flight, the core it is pinned to (one
/// this pool spawned pinned), and its inbox.
struct Attached {
    load: usize,
    core: Option<usize>,
    outbox: Arc<Outbox>,
}

#[derive(Default)]
struct State {
    /// Attached evaluators by process id.
    evaluators: BTreeMap<u32, Attached>,
    pending: HashMap<u64, Pending>,
    children: Vec<(Child, Option<usize>)>,
    shutting_down: bool,
    dispatcher_error: Option<String>,
    /// Why the last respawn failed, until one succeeds: with no evaluator left, attached or
    /// running, a batch then fails at once instead of waiting for one to attach.
    respawn_failure: Option<String>,
    /// Result buffers the trials have copied out, for the dispatcher to reuse.
    spare_results: Vec<Vec<AgentOutcome>>,
}

struct Shared {
    node: Node<Ipc>,
    _links: Links,
    worlds: Publisher<Ipc, [u8], WorldHeader>,
    /// The results, drained by whichever thread wakes first: a session's thread for its own
    /// outcomes, the dispatcher for the rest (see [`drain`]).
    results: Mutex<Subscriber<Ipc, [AgentOutcome], ResultHeader>>,
    state: Mutex<State>,
    changed: Condvar,
    options: PoolOptions,
    names: ServiceNames,
    next_batch: AtomicU64,
    next_world: AtomicU64,
    send_ns: AtomicU64,
    write_ns: AtomicU64,
    receive_ns: AtomicU64,
    sent: AtomicU64,
    /// This process's id, for the headers (`getpid` is a system call, about 0.7 us on the
    /// EPYC VM: one per batch otherwise).
    pid: u32,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// A pool of evaluator processes serving one run.
pub struct ProcessPool {
    /// Dropped by hand in `Drop`, before the run's leftover files are removed.
    shared: std::mem::ManuallyDrop<Arc<Shared>>,
    dispatcher: Option<JoinHandle<()>>,
}

/// Removes the files of a run once nothing of it is open any more.
struct Cleanup(String);

impl Drop for Cleanup {
    fn drop(&mut self) {
        remove_run_files(files_of(&self.0));
    }
}

/// A fresh service name for this run: the process id and a time-derived nonce.
pub fn fresh_service_name() -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.subsec_nanos());
    format!("run-{}-{:08x}", std::process::id(), nanos)
}

/// Removes shared-memory and iceoryx2 files left by stepstone runs whose learner is dead
/// (their names start `stepstone_run-<pid>-`, the fresh names) and on whose prefix no live
/// node is left (a name given by hand may look fresh). Returns how many were removed.
pub fn clean_stale_files() -> usize {
    let dead = |name: &str| -> bool {
        let Some(rest) = name.strip_prefix("stepstone_run-") else { return false };
        let pid: Option<u32> = rest.split('-').next().and_then(|p| p.parse().ok());
        pid.is_some_and(|pid| !process_alive(pid))
    };
    // A file is `stepstone_<service>_...`, and a service name has no `_`.
    let services: std::collections::BTreeSet<String> = find_run_files(&dead)
        .iter()
        .filter_map(|path| {
            let name = path.file_name()?.to_string_lossy().into_owned();
            Some(name.strip_prefix("stepstone_")?.split('_').next()?.to_string())
        })
        .collect();
    services.iter().filter_map(|service| ServiceNames::new(service).ok()?.remove_files_if_unused().ok()).sum()
}

/// Files of one run's prefix that still exist ([`ServiceNames::files`]).
pub fn files_of(service: &str) -> Vec<PathBuf> {
    ServiceNames { base: service.to_string() }.files()
}

/// The evaluator command: `options.executable`, `$STEPSTONE_EVALUATOR`, `stepstone-evaluator`
/// next to this executable, or else this `stepstone` executable's hidden `evaluator`
/// subcommand (so `cargo run -p stepstone` works without the other binary).
fn evaluator_command(options: &PoolOptions) -> anyhow::Result<Command> {
    if let Some(path) = &options.executable {
        return Ok(Command::new(path));
    }
    if let Ok(path) = std::env::var("STEPSTONE_EVALUATOR") {
        return Ok(Command::new(path));
    }
    let exe = std::env::current_exe().context("cannot find this executable")?;
    let dir = exe.parent().map(Path::to_path_buf).unwrap_or_default();
    for candidate in [dir.join("stepstone-evaluator"), dir.join("../stepstone-evaluator")] {
        if candidate.exists() {
            return Ok(Command::new(candidate));
        }
    }
    if exe.file_stem().is_some_and(|s| s == "stepstone") {
        let mut cmd = Command::new(exe);
        cmd.arg("evaluator");
        return Ok(cmd);
    }
    bail!(
        "cannot find the stepstone-evaluator executable next to {} (build it, or set STEPSTONE_EVALUATOR)",
        exe.display()
    )
}

/// Parts bigger than this many bytes are copied with streaming stores (see [`copy_weights`]):
/// twice a core's L2 on the AMD EPYC (512 KB), half of it on the Intel Xeon (2 MB). A
/// standard batch's part (132 KB) stays below, a 3000-team batch's parts (2 MB each) go above.
/// Other architectures copy every part with `memcpy`.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
const STREAM_ABOVE: usize = 1 << 20;

/// Copies `src` to `dst` (`src.len()` floats, not overlapping). A big part (see
/// [`STREAM_ABOVE`]) goes with non-temporal stores: its lines would leave the cache before the
/// evaluator reads them anyway, and a plain store first reads each line it writes (at 3000
/// teams, the 2-process transport share went from 7.4% to 6.7% on the EPYC).
///
/// # Safety
/// `dst` is valid for `src.len()` writes of `f32` and does not overlap `src`.
unsafe fn copy_weights(src: &[f32], dst: *mut f32) {
    #[cfg(target_arch = "x86_64")]
    if std::mem::size_of_val(src) > STREAM_ABOVE {
        use std::arch::x86_64::{_mm_loadu_ps, _mm_sfence, _mm_stream_ps};
        // SAFETY: the caller's contract covers every write below; SSE2 is in the x86-64 base.
        unsafe {
            // Plain writes up to the first 16-byte boundary of `dst`, then four floats per
            // store, then the rest.
            let head = (dst.align_offset(16)).min(src.len());
            std::ptr::copy_nonoverlapping(src.as_ptr(), dst, head);
            let body = (src.len() - head) / 4 * 4;
            for k in (head..head + body).step_by(4) {
                _mm_stream_ps(dst.add(k), _mm_loadu_ps(src.as_ptr().add(k)));
            }
            _mm_sfence();
            std::ptr::copy_nonoverlapping(src.as_ptr().add(head + body), dst.add(head + body), src.len() - head - body);
        }
        return;
    }
    // The C library's `memcpy` (run-time dispatched: `rep movsb` or the widest vectors) rather
    // than the baseline SSE2 loop the compiler made of a zip.
    // SAFETY: the caller's contract.
    unsafe { std::ptr::copy_nonoverlapping(src.as_ptr(), dst, src.len()) };
}

/// The core this thread runs on now, where the system says.
fn current_cpu() -> Option<usize> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: `sched_getcpu` takes no arguments and only reads the calling thread's CPU.
        usize::try_from(unsafe { libc::sched_getcpu() }).ok()
    }
    #[cfg(not(target_os = "linux"))]
    {
        None
    }
}

fn spawn(shared_options: &PoolOptions, names: &ServiceNames, core: Option<usize>) -> anyhow::Result<Child> {
    let mut cmd = evaluator_command(shared_options)?;
    let s = &shared_options.sizing;
    cmd.arg("--service")
        .arg(&names.base)
        .arg("--parent")
        .arg(std::process::id().to_string())
        .arg("--kernel")
        .arg(shared_options.kernel.name())
        .arg("--max-evaluators")
        .arg(s.max_evaluators.to_string())
        .arg("--max-batch-floats")
        .arg(s.max_batch_floats.to_string())
        .arg("--max-result-outcomes")
        .arg(s.max_result_outcomes.to_string())
        .arg("--nice")
        .arg(shared_options.nice.to_string())
        .stdin(Stdio::null())
        // A process group of its own: a terminal's Ctrl-C (or `timeout`'s signal) reaches the
        // process group in the foreground, and the evaluators would exit with the learner still
        // running its last steps. The learner stops them itself; one whose learner is gone
        // exits within a second anyway (`--parent`).
        .process_group(0);
    if let Some(core) = core {
        cmd.arg("--core").arg(core.to_string());
    }
    cmd.spawn().with_context(|| format!("cannot start {:?}", cmd.get_program()))
}

/// The parts of a batch of `teams` teams of `team_len` weights and `n` rovers, as (first
/// team, teams): no bigger than a sample, in whole lane groups of the kernel (but the last
/// part), the groups shared out evenly, and with `spread` evaluators as many parts as a
/// multiple of `spread` where the batch has the lane groups for them (30 teams to two
/// evaluators as 16 and 14).
fn parts_of(teams: usize, team_len: usize, n: usize, sizing: &Sizing, spread: usize) -> Vec<(usize, usize)> {
    let lanes = stepstone_evaluator::kernel::LANES;
    let largest = (sizing.max_batch_floats - n) / team_len;
    if largest < lanes {
        // Teams so big that a sample holds less than a lane group.
        let largest = largest.max(1);
        return (0..teams).step_by(largest).map(|s| (s, largest.min(teams - s))).collect();
    }
    let groups = teams.div_ceil(lanes);
    let mut count = groups.div_ceil(largest / lanes);
    if spread > 1 {
        count = count.next_multiple_of(spread).min(groups);
    }
    let mut parts = Vec::with_capacity(count);
    let mut first = 0;
    for k in 0..count {
        // The first `groups % count` parts a group more than the others.
        let size = ((groups / count + usize::from(k < groups % count)) * lanes).min(teams - first);
        parts.push((first, size));
        first += size;
    }
    parts
}

impl ProcessPool {
    /// Checks shared memory, cleans stale files, opens the services and spawns the evaluators.
    /// A pool that does not start leaves no files (and no evaluator it spawned).
    pub fn start(options: PoolOptions) -> anyhow::Result<ProcessPool> {
        let names =
            ServiceNames::new(&options.service.clone().unwrap_or_else(fresh_service_name)).map_err(|e| anyhow!(e))?;
        clean_stale_files();
        let cleanup = names.clone();
        ProcessPool::start_on(options, names).inspect_err(|_| {
            // The node and ports are gone with `start_on`; iceoryx2 leaves the prefix's node
            // management segment behind.
            let _ = cleanup.remove_files_if_unused();
        })
    }

    fn start_on(options: PoolOptions, names: ServiceNames) -> anyhow::Result<ProcessPool> {
        let cores = core_ids();
        let spawn_cores: Vec<Option<usize>> = (0..options.processes)
            .map(|k| options.pin.then(|| cores.get(k % cores.len().max(1)).copied()).flatten())
            .collect();
        // The spawned evaluators, or one started by hand.
        let need = options.sizing.total_bytes(options.processes.max(1));
        if let Some(free) = shm_free_bytes()
            && free < need
        {
            bail!(
                "out of shared memory: the evaluator services need up to {} MiB in /dev/shm but only {} MiB are free; enlarge /dev/shm or lower the batch size",
                need >> 20,
                free >> 20
            );
        }
        if options.processes > options.sizing.max_evaluators {
            bail!("--workers: at most {} evaluator processes", options.sizing.max_evaluators);
        }
        let config = names.config().map_err(|e| anyhow!(e))?;
        let node = NodeBuilder::new().config(&config).create::<Ipc>().map_err(|e| anyhow!("iceoryx2 node: {e:?}"))?;
        let links = Links::open(&node, &names, &options.sizing).map_err(|e| anyhow!(e))?;
        let worlds = links
            .worlds
            .publisher_builder()
            .initial_max_slice_len(WORLD_BYTES)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(WORLD_LOANS)
            .create()
            .map_err(|e| anyhow!("world publisher: {e:?}"))?;
        let results: Subscriber<Ipc, [AgentOutcome], ResultHeader> =
            links.results.subscriber_builder().create().map_err(|e| anyhow!("result subscriber: {e:?}"))?;
        let listener = links.result_ready.listener_builder().create().map_err(|e| anyhow!("listener: {e:?}"))?;
        let mut children: Vec<(Child, Option<usize>)> = Vec::new();
        for core in spawn_cores {
            match spawn(&options, &names, core) {
                Ok(child) => children.push((child, core)),
                Err(e) => {
                    for (mut child, _) in children {
                        let _ = child.kill();
                        let _ = child.wait();
                    }
                    return Err(e);
                }
            }
        }
        let shared = Arc::new(Shared {
            node,
            _links: links,
            worlds,
            results: Mutex::new(results),
            state: Mutex::new(State { children, ..State::default() }),
            changed: Condvar::new(),
            options,
            names,
            next_batch: AtomicU64::new(1),
            next_world: AtomicU64::new(1),
            send_ns: AtomicU64::new(0),
            write_ns: AtomicU64::new(0),
            receive_ns: AtomicU64::new(0),
            sent: AtomicU64::new(0),
            pid: std::process::id(),
        });
        let for_thread = Arc::clone(&shared);
        let dispatcher = std::thread::Builder::new()
            .name("stepstone-dispatch".into())
            .spawn(move || dispatch(&for_thread, &listener))
            .context("cannot start the dispatcher thread")?;
        Ok(ProcessPool { shared: std::mem::ManuallyDrop::new(shared), dispatcher: Some(dispatcher) })
    }

    /// The run's service name (for `stepstone-evaluator --service NAME`).
    pub fn service(&self) -> &str {
        &self.shared.names.base
    }

    /// Process ids of the attached evaluators.
    pub fn evaluators(&self) -> Vec<u32> {
        self.shared.lock().evaluators.keys().copied().collect()
    }

    /// Waits until `n` evaluators have attached, up to `timeout`.
    pub fn wait_for_evaluators(&self, n: usize, timeout: Duration) -> anyhow::Result<()> {
        let deadline = Instant::now() + timeout;
        let mut state = self.shared.lock();
        while state.evaluators.len() < n {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                bail!("only {} of {n} evaluator processes attached within {timeout:?}", state.evaluators.len());
            }
            state = self
                .shared
                .changed
                .wait_timeout(state, left.min(Duration::from_millis(100)))
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
        Ok(())
    }

    /// Batches sent and not answered yet, or answered and not taken yet by their session (for
    /// tests: a pool with no session evaluating has none).
    pub fn pending(&self) -> usize {
        self.shared.lock().pending.len()
    }

    pub fn stats(&self) -> TransportStats {
        TransportStats {
            batches: self.shared.sent.load(Ordering::Relaxed),
            send_ns: self.shared.send_ns.load(Ordering::Relaxed),
            write_ns: self.shared.write_ns.load(Ordering::Relaxed),
            receive_ns: self.shared.receive_ns.load(Ordering::Relaxed),
        }
    }
}

/// Core numbers to pin evaluators to, one per available CPU.
fn core_ids() -> Vec<usize> {
    (0..std::thread::available_parallelism().map_or(1, |n| n.get())).collect()
}

impl Drop for ProcessPool {
    fn drop(&mut self) {
        self.shared.lock().shutting_down = true;
        self.shared.changed.notify_all();
        // Tell every evaluator to leave, then make sure the ones we spawned did.
        let outboxes: Vec<Arc<Outbox>> =
            self.shared.lock().evaluators.values().map(|e| Arc::clone(&e.outbox)).collect();
        for outbox in outboxes {
            if let Ok(mut sample) = outbox.publisher.loan_slice_uninit(0) {
                *sample.user_header_mut() =
                    BatchHeader { magic: MAGIC, version: VERSION, reward_kind: SHUTDOWN, ..Default::default() };
                let _ = sample.write_from_fn(|_| 0.0).send();
                let _ = outbox.wake.notify();
            }
        }
        if let Some(handle) = self.dispatcher.take() {
            let _ = handle.join();
        }
        let _cleanup = Cleanup(self.shared.names.base.clone());
        let mut state = self.shared.lock();
        let deadline = Instant::now() + Duration::from_secs(3);
        for (child, _) in &mut state.children {
            while Instant::now() < deadline {
                if let Ok(Some(_)) = child.try_wait() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            if let Ok(None) = child.try_wait() {
                let _ = child.kill();
                let _ = child.wait();
            }
        }
        drop(state);
        // Drop the node and its ports (the dispatcher's handle is gone) before `_cleanup` removes
        // what iceoryx2 leaves behind (the node's global management segment).
        // SAFETY: `self.shared` is not used after this line; `drop` runs once.
        unsafe { std::mem::ManuallyDrop::drop(&mut self.shared) };
    }
}

/// The dispatcher: evaluator liveness, respawns, and the results no session thread takes
/// (hellos, byes, rejections; outcomes too when a session thread is slow to wake).
fn dispatch(shared: &Shared, listener: &iceoryx2::port::listener::Listener<Ipc>) {
    let mut last_check = Instant::now();
    loop {
        if shared.lock().shutting_down {
            return;
        }
        stepstone_shared::wire::wait_for_event(listener, Duration::from_millis(20));
        if let Err(e) = drain(shared) {
            shared.lock().dispatcher_error = Some(e);
            shared.changed.notify_all();
            return;
        }
        if last_check.elapsed() >= Duration::from_millis(100) {
            last_check = Instant::now();
            check_liveness(shared);
        }
    }
}

/// Takes every result waiting and records it: outcomes and rejections into `pending` (their
/// session thread, woken by its own event, finds them there), hellos and byes into the
/// evaluator table. Any thread may call it.
fn drain(shared: &Shared) -> Result<(), String> {
    let results = shared.results.lock().unwrap_or_else(|e| e.into_inner());
    loop {
        let sample = match results.receive() {
            Ok(Some(sample)) => sample,
            Ok(None) => return Ok(()),
            Err(e) => return Err(format!("receiving results: {e:?}")),
        };
        let h = *sample.user_header();
        if h.magic != MAGIC || h.version != VERSION {
            continue;
        }
        let mut state = shared.lock();
        match ResultKind::from_code(h.kind) {
            Some(ResultKind::Hello) => {
                // One this pool spawned pinned: the core it runs on, for `submit`.
                let core =
                    state.children.iter().find(|(child, _)| child.id() == h.evaluator).and_then(|&(_, core)| core);
                // Once per evaluator (a hand-started one repeats its hello until it hears from
                // a learner).
                if let std::collections::btree_map::Entry::Vacant(slot) = state.evaluators.entry(h.evaluator) {
                    match attach(shared, h.evaluator) {
                        Ok(outbox) => {
                            slot.insert(Attached { load: 0, core, outbox: Arc::new(outbox) });
                        }
                        Err(e) => {
                            log_line(&format!("stepstone: evaluator {}: cannot open its inbox: {e}", h.evaluator))
                        }
                    }
                }
            }
            Some(ResultKind::Bye) => lose_evaluator(&mut state, h.evaluator),
            Some(kind @ (ResultKind::Outcomes | ResultKind::Error)) => {
                match state.pending.get(&h.batch_id) {
                    Some(&Pending::Abandoned { target }) => {
                        state.pending.remove(&h.batch_id);
                        if let Some(attached) = state.evaluators.get_mut(&target) {
                            attached.load = attached.load.saturating_sub(1);
                        }
                        // Senders waiting for room see it (`notify_all` below).
                    }
                    Some(&Pending::Waiting { target }) => {
                        let done = if kind == ResultKind::Outcomes {
                            let mut outcomes = state.spare_results.pop().unwrap_or_default();
                            outcomes.clear();
                            outcomes.extend_from_slice(sample.payload());
                            Pending::Done(outcomes)
                        } else {
                            Pending::Failed(WireError::from_code(h.error))
                        };
                        state.pending.insert(h.batch_id, done);
                        let mut was_full = false;
                        if let Some(attached) = state.evaluators.get_mut(&target) {
                            was_full = attached.load + 1 >= shared.options.sizing.queue;
                            attached.load = attached.load.saturating_sub(1);
                        }
                        drop(state);
                        // Senders waiting for room (they wait only when every inbox is full),
                        // when this one was.
                        if was_full {
                            shared.changed.notify_all();
                        }
                        continue;
                    }
                    // Answered or lost already, or not ours: nothing to record.
                    _ => {}
                }
            }
            None => {}
        }
        drop(state);
        shared.changed.notify_all();
    }
}

/// Marks an evaluator's batches lost and forgets it (and the abandoned ones it had).
fn lose_evaluator(state: &mut State, pid: u32) {
    if state.evaluators.remove(&pid).is_none() {
        return;
    }
    state.pending.retain(|_, pending| !matches!(pending, Pending::Abandoned { target } if *target == pid));
    for pending in state.pending.values_mut() {
        if let Pending::Waiting { target } = pending
            && *target == pid
        {
            *pending = Pending::Lost;
        }
    }
}

/// The learner's ports on the inbox of the evaluator of process `pid`, which it created
/// before its hello.
fn attach(shared: &Shared, pid: u32) -> Result<Outbox, String> {
    let sizing = &shared.options.sizing;
    let inbox = Links::inbox(&shared.node, &shared.names, sizing, pid)?;
    // Its subscriber is there before its hello. Without it batches would go nowhere and wait
    // forever: an evaluator of another stepstone build, say, that speaks the same headers but
    // has no inbox.
    if inbox.batches.dynamic_config().number_of_subscribers() == 0 {
        return Err("it has no batch subscriber (is it an evaluator of another stepstone build?)".into());
    }
    let publisher = inbox
        .batches
        .publisher_builder()
        .initial_max_slice_len(sizing.max_batch_floats)
        .max_loaned_samples(sizing.queue)
        .create()
        .map_err(|e| format!("batch publisher: {e:?}"))?;
    // Connected before the first send: a sample sent before its subscriber is connected is lost.
    iceoryx2::port::update_connections::UpdateConnections::update_connections(&publisher)
        .map_err(|e| format!("batch publisher: {e:?}"))?;
    let wake = inbox.ready.notifier_builder().create().map_err(|e| format!("batch notifier: {e:?}"))?;
    Ok(Outbox { publisher, wake, _inbox: inbox })
}

fn check_liveness(shared: &Shared) {
    let mut state = shared.lock();
    let mut respawn = Vec::new();
    for (child, core) in &mut state.children {
        if let Ok(Some(status)) = child.try_wait() {
            respawn.push((child.id(), *core, status));
        }
    }
    let dead: Vec<u32> = state.evaluators.keys().copied().filter(|&pid| !process_alive(pid)).collect();
    let mut changed = !dead.is_empty();
    for pid in dead {
        log_line(&format!("stepstone: evaluator {pid} died; its batches go to the others"));
        lose_evaluator(&mut state, pid);
    }
    for (pid, core, status) in respawn {
        lose_evaluator(&mut state, pid);
        state.children.retain(|(c, _)| c.id() != pid);
        changed = true;
        if shared.options.respawn && !state.shutting_down && !shared.options.stopping() {
            log_line(&format!("stepstone: evaluator {pid} exited ({status}); starting another"));
            match spawn(&shared.options, &shared.names, core) {
                Ok(child) => {
                    state.children.push((child, core));
                    state.respawn_failure = None;
                }
                Err(e) => {
                    log_line(&format!("stepstone: cannot respawn an evaluator: {e:#}"));
                    state.respawn_failure = Some(format!("{e:#}"));
                }
            }
        }
    }
    drop(state);
    if changed {
        shared.node.try_cleanup_dead_nodes();
        shared.changed.notify_all();
    }
}

/// Whether a team of `domain` fits the samples of services sized `sizing`: a batch part holds
/// at least one team's weights and failure flags, a result part its outcomes.
pub fn check_team_fits(domain: &Domain, sizing: &Sizing) -> Result<(), String> {
    let n = domain.n_rovers();
    let floats = n * domain.n_weights() + n;
    if floats > sizing.max_batch_floats || n > sizing.max_result_outcomes {
        return Err(format!(
            "one team of {n} rovers with {} weights each is {floats} floats and {n} outcomes; an evaluator process's samples hold {} floats and {} outcomes (evaluate it in-process)",
            domain.n_weights(),
            sizing.max_batch_floats,
            sizing.max_result_outcomes
        ));
    }
    Ok(())
}

impl Backend for ProcessPool {
    fn open(&self, domain: &Domain, world_seed: u64) -> anyhow::Result<Box<dyn Session>> {
        check_team_fits(domain, &self.shared.options.sizing).map_err(|e| anyhow!(e))?;
        let world_id = self.shared.next_world.fetch_add(1, Ordering::Relaxed);
        let shared = &self.shared;
        let done_service = Links::session_done(&shared.node, &shared.names, &shared.options.sizing, world_id, true)
            .map_err(|e| anyhow!("session event: {e}"))?;
        let done = done_service.listener_builder().create().map_err(|e| anyhow!("session listener: {e:?}"))?;
        let session = PoolSession {
            shared: Arc::clone(&*self.shared),
            done,
            _done_service: done_service,
            domain: domain.clone(),
            world: World::generate(domain, world_seed),
            world_id,
            seed: world_seed,
        };
        session.publish_world()?;
        Ok(Box::new(session))
    }

    fn name(&self) -> String {
        let processes = self.shared.options.processes;
        let plural = if processes == 1 { "" } else { "es" };
        format!("{processes} evaluator process{plural} over iceoryx2 (service {})", self.shared.names.base)
    }
}

struct PoolSession {
    shared: Arc<Shared>,
    /// Woken when an evaluator has sent the outcome of one of this session's batches.
    done: iceoryx2::port::listener::Listener<Ipc>,
    _done_service: iceoryx2::service::port_factory::event::PortFactory<Ipc>,
    domain: Domain,
    world: World,
    world_id: u64,
    seed: u64,
}

impl PoolSession {
    fn publish_world(&self) -> anyhow::Result<()> {
        let text = self.domain.to_toml();
        // Loans are bounded; a burst of re-publications waits its turn briefly.
        let deadline = Instant::now() + Duration::from_secs(5);
        let mut sample = loop {
            match self.shared.worlds.loan_slice_uninit(text.len()) {
                Ok(sample) => break sample,
                Err(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(1)),
                Err(e) => bail!("loan world sample: {e:?}"),
            }
        };
        *sample.user_header_mut() = WorldHeader {
            magic: MAGIC,
            version: VERSION,
            world_id: self.world_id,
            seed: self.seed,
            learner_pid: self.shared.pid,
            reserved: 0,
        };
        sample.write_from_slice(text.as_bytes()).send().map_err(|e| anyhow!("send world: {e:?}"))?;
        Ok(())
    }

    /// Sends one part, written from `source`, and returns its batch id.
    fn submit(
        &self,
        source: &mut Teams<'_, '_>,
        failed: &[bool],
        kind: RewardKind,
        team_start: usize,
        teams: usize,
    ) -> anyhow::Result<u64> {
        let shared = &self.shared;
        let (target, outbox, id, start) = {
            let deadline = Instant::now() + shared.options.attach_timeout;
            let mut state = shared.lock();
            loop {
                if let Some(e) = &state.dispatcher_error {
                    bail!("evaluator transport failed: {e}");
                }
                if state.shutting_down {
                    bail!("the evaluator pool is shutting down");
                }
                // The least loaded with room in its inbox, counting the one pinned to the core
                // this thread runs on one batch lighter (and preferred among equals): its
                // inbox's publisher loans the sample that evaluator returned last, so a batch
                // is then mostly written and read in one core's cache. (A standard batch,
                // 145 KB, here: written in 4.5 us and read in 2.0 us on one core; written in
                // 10.4 us over lines the other core read last, and read there in 9.2 us. The
                // one batch of slack took the end-to-end bench's 2-over-1 from 1.60-1.77 to
                // 1.80-1.89 in three pairs of runs.)
                // Spread batches (`PoolOptions::spread`) go to the least loaded without the
                // discount: a batch's parts, each to another evaluator.
                let here = current_cpu();
                let discount = usize::from(!shared.options.spread);
                let queue = shared.options.sizing.queue;
                let least = state
                    .evaluators
                    .iter()
                    .filter(|(_, attached)| attached.load + 1 < queue)
                    .min_by_key(|&(&pid, attached)| {
                        let local = here.is_some() && attached.core == here;
                        (if local { attached.load.saturating_sub(discount) } else { attached.load }, !local, pid)
                    })
                    .map(|(pid, _)| *pid);
                if let Some(pid) = least {
                    let start = Instant::now();
                    let id = shared.next_batch.fetch_add(1, Ordering::Relaxed);
                    state.pending.insert(id, Pending::Waiting { target: pid });
                    let attached = state.evaluators.get_mut(&pid).expect("chosen among them");
                    attached.load += 1;
                    break (pid, Arc::clone(&attached.outbox), id, start);
                }
                if state.evaluators.is_empty() && state.children.is_empty() {
                    if let Some(e) = &state.respawn_failure {
                        bail!("every evaluator process is gone and none could be started again: {e}");
                    }
                    if shared.options.stopping() {
                        bail!("the run is stopping and no evaluator process is left");
                    }
                }
                if Instant::now() >= deadline {
                    bail!(
                        "no evaluator process attached to service {} within {:?}",
                        shared.names.base,
                        shared.options.attach_timeout
                    );
                }
                state =
                    shared.changed.wait_timeout(state, Duration::from_millis(50)).unwrap_or_else(|e| e.into_inner()).0;
            }
        };
        let n = self.domain.n_rovers();
        let team_len = n * self.domain.n_weights();
        let mut sample = outbox
            .publisher
            .loan_slice_uninit(teams * team_len + n)
            .map_err(|e| anyhow!("loan batch sample: {e:?}"))?;
        *sample.user_header_mut() = BatchHeader {
            magic: MAGIC,
            version: VERSION,
            batch_id: id,
            world_id: self.world_id,
            target,
            learner_pid: shared.pid,
            team_start: team_start as u32,
            team_count: teams as u32,
            agents_per_team: n as u32,
            weights_per_agent: self.domain.n_weights() as u32,
            reward_kind: kind.code(),
            reserved: 0,
        };
        let flag = |f: bool| if f { 1.0 } else { 0.0 };
        let writing = Instant::now();
        // The teams are written straight into the loaned shared-memory sample.
        let sample = match source {
            Teams::Copy(weights) => {
                // One pass: copied into the uninitialised sample, not zeroed first.
                let src = &weights[team_start * team_len..(team_start + teams) * team_len];
                let (dst, flags) = sample.payload_mut().split_at_mut(teams * team_len);
                assert!(dst.len() == src.len() && flags.len() == failed.len(), "batch shape checked by the caller");
                // SAFETY: `dst` and `src` have the same length (asserted) and do not overlap
                // (the caller's memory and the loaned sample); `MaybeUninit<f32>` has the
                // layout of `f32`.
                unsafe { copy_weights(src, dst.as_mut_ptr().cast::<f32>()) };
                for (d, &f) in flags.iter_mut().zip(failed) {
                    d.write(flag(f));
                }
                // SAFETY: the copy and the loop wrote every element of the payload (`dst` and
                // `flags` are all of it, and their lengths are those of `src` and `failed`,
                // asserted).
                unsafe { sample.assume_init() }
            }
            Teams::Fill(fill) => {
                // `fill` writes through `&mut [f32]` and overwrites every number (its contract),
                // so the sample is not zeroed first (145 KB at the standard batch, per batch).
                // SAFETY: the payload is shared memory the OS mapped: its bytes are initialised
                // (zero when the segment was created, else what a sample last held), never
                // uninitialised in Rust's sense, and every bit pattern is a valid `f32`.
                let mut sample = unsafe { sample.assume_init() };
                let (dst, flags) = sample.payload_mut().split_at_mut(teams * team_len);
                fill(team_start, dst);
                for (d, &f) in flags.iter_mut().zip(failed) {
                    *d = flag(f);
                }
                sample
            }
        };
        let written = writing.elapsed();
        sample.send().map_err(|e| anyhow!("send batch: {e:?}"))?;
        let _ = outbox.wake.notify();
        shared.write_ns.fetch_add(written.as_nanos() as u64, Ordering::Relaxed);
        shared.send_ns.fetch_add(start.elapsed().saturating_sub(written).as_nanos() as u64, Ordering::Relaxed);
        shared.sent.fetch_add(1, Ordering::Relaxed);
        Ok(id)
    }

    /// [`Session::evaluate_with`] from either source of teams: split into parts no bigger
    /// than a sample, sent, collected; lost parts are sent again.
    fn evaluate_from(
        &mut self,
        teams: usize,
        source: &mut Teams<'_, '_>,
        failed: &[bool],
        kind: RewardKind,
        out: &mut [AgentOutcome],
    ) -> anyhow::Result<()> {
        let n = self.domain.n_rovers();
        let team_len = self.team_len();
        if out.len() != teams * n || failed.len() != n {
            bail!("batch shape does not match the domain");
        }
        let spread = if self.shared.options.spread { self.shared.lock().evaluators.len() } else { 1 };
        let parts = parts_of(teams, team_len, n, &self.shared.options.sizing, spread);
        let mut ids: Vec<u64> = Vec::with_capacity(parts.len());
        let result = self.send_and_collect(&parts, &mut ids, source, failed, kind, out);
        if result.is_err() {
            // The parts still out, or in but not taken: their results would wait in `pending`
            // for ever, and their evaluators' loads never be counted down.
            let mut state = self.shared.lock();
            for id in &ids {
                match state.pending.remove(id) {
                    Some(Pending::Waiting { target } | Pending::Abandoned { target }) => {
                        state.pending.insert(*id, Pending::Abandoned { target });
                    }
                    Some(Pending::Done(outcomes)) => state.spare_results.push(outcomes),
                    Some(Pending::Failed(_) | Pending::Lost) | None => {}
                }
            }
        }
        result
    }

    /// Sends `parts` of a batch (their ids into `ids`, as they go), and collects their results
    /// into `out`; lost parts are sent again.
    fn send_and_collect(
        &mut self,
        parts: &[(usize, usize)],
        ids: &mut Vec<u64>,
        source: &mut Teams<'_, '_>,
        failed: &[bool],
        kind: RewardKind,
        out: &mut [AgentOutcome],
    ) -> anyhow::Result<()> {
        let n = self.domain.n_rovers();
        for &(start, count) in parts {
            ids.push(self.submit(source, failed, kind, start, count)?);
        }
        let mut remaining = parts.len();
        let mut done = vec![false; parts.len()];
        while remaining > 0 {
            let mut resend = Vec::new();
            {
                let shared = &self.shared;
                // This thread takes the results itself (its event woke it, or the timeout):
                // no hand-over through the dispatcher.
                let start = Instant::now();
                drain(shared).map_err(|e| anyhow!("evaluator transport failed: {e}"))?;
                shared.receive_ns.fetch_add(start.elapsed().as_nanos() as u64, Ordering::Relaxed);
                let mut state = shared.lock();
                for (k, id) in ids.iter().enumerate() {
                    if done[k] {
                        continue;
                    }
                    match state.pending.get(id) {
                        Some(Pending::Done(_)) => {
                            let start = Instant::now();
                            if let Some(Pending::Done(outcomes)) = state.pending.remove(id) {
                                let (first, count) = parts[k];
                                if outcomes.len() != count * n {
                                    bail!(
                                        "an evaluator answered batch {id} with {} outcomes for {} agents",
                                        outcomes.len(),
                                        count * n
                                    );
                                }
                                out[first * n..(first + count) * n].copy_from_slice(&outcomes);
                                // Back to the dispatcher for a later result: no allocation
                                // per batch.
                                state.spare_results.push(outcomes);
                            }
                            shared.receive_ns.fetch_add(start.elapsed().as_nanos() as u64, Ordering::Relaxed);
                            done[k] = true;
                            remaining -= 1;
                        }
                        Some(Pending::Failed(e)) => {
                            let e = *e;
                            state.pending.remove(id);
                            if e == WireError::UnknownWorld {
                                // An evaluator that attached after the world was sent: send it again.
                                resend.push(k);
                            } else if let (WireError::NonFinite, Teams::Copy(weights)) = (e, &*source)
                                && let Some(at) = stepstone_evaluator::first_non_finite(weights)
                            {
                                // Named here, once it happened, not looked for in every batch
                                // (the evaluator checks every number anyway).
                                bail!("{}", stepstone_evaluator::BatchError::non_finite(at, &self.domain));
                            } else {
                                bail!("evaluator rejected batch {id}: {e}");
                            }
                        }
                        Some(Pending::Lost) => {
                            state.pending.remove(id);
                            resend.push(k);
                        }
                        Some(Pending::Waiting { .. } | Pending::Abandoned { .. }) | None => {}
                    }
                }
                if let Some(e) = &state.dispatcher_error {
                    bail!("evaluator transport failed: {e}");
                }
                if resend.is_empty() && remaining > 0 {
                    // An evaluator notifies this session's event after each of its outcomes
                    // (a result another thread drained meanwhile is in `pending` by then); a
                    // lost batch, or a rejection the dispatcher took, is seen at the timeout.
                    drop(state);
                    stepstone_shared::wire::wait_for_event(&self.done, Duration::from_millis(20));
                }
            }
            if !resend.is_empty() {
                self.publish_world()?;
            }
            for k in resend {
                let (start, count) = parts[k];
                ids[k] = self.submit(source, failed, kind, start, count)?;
            }
        }
        Ok(())
    }
}

impl Session for PoolSession {
    fn evaluate(
        &mut self,
        weights: &[f32],
        failed: &[bool],
        kind: RewardKind,
        out: &mut [AgentOutcome],
    ) -> anyhow::Result<()> {
        let team_len = self.team_len();
        if !weights.len().is_multiple_of(team_len) {
            bail!("batch shape does not match the domain");
        }
        let teams = weights.len() / team_len;
        self.evaluate_from(teams, &mut Teams::Copy(weights), failed, kind, out)
    }

    fn evaluate_with(
        &mut self,
        teams: usize,
        fill: &mut Fill<'_>,
        failed: &[bool],
        kind: RewardKind,
        out: &mut [AgentOutcome],
    ) -> anyhow::Result<()> {
        self.evaluate_from(teams, &mut Teams::Fill(fill), failed, kind, out)
    }

    fn team_len(&self) -> usize {
        self.domain.n_rovers() * self.domain.n_weights()
    }

    fn world(&self) -> &World {
        &self.world
    }

    fn rollout(&mut self, team: &[f32], failed: &[bool]) -> anyhow::Result<Trajectory> {
        // Paths are drawn once per run: computed here, not worth a protocol message.
        // With the kernel the spawned evaluators run, so the path is the one they score.
        let mut e = stepstone_evaluator::Evaluator::new(&self.domain, self.world.clone())
            .with_kernel(self.shared.options.kernel)
            .ok_or_else(|| anyhow!("kernel {} does not run on this CPU", self.shared.options.kernel.name()))?;
        let mut out = vec![AgentOutcome::default(); self.domain.n_rovers()];
        e.evaluate(&stepstone_evaluator::Batch { weights: team, failed, kind: RewardKind::G }, &mut out)?;
        Ok(e.trajectory().clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Parts cover the batch in order, no bigger than a sample, in whole lane groups (but the
    /// last) shared out evenly; spread over `e` evaluators, a batch has a multiple of `e` parts,
    /// or one per lane group.
    #[test]
    fn parts_are_lane_groups_that_fit_a_sample_and_spread_evenly() {
        let lanes = stepstone_evaluator::kernel::LANES;
        let (n, team_len) = (12, 12 * 101);
        for sample_teams in [1, 5, 16, 48, 432] {
            let sizing = Sizing { max_batch_floats: sample_teams * team_len + n, ..DEFAULT_SIZING };
            for teams in [0, 1, 15, 16, 17, 30, 40, 100, 431, 432, 433, 3000] {
                let plain = parts_of(teams, team_len, n, &sizing, 1).len();
                for spread in [1, 2, 3, 7] {
                    let what = format!("{teams} teams, samples of {sample_teams}, {spread} evaluators");
                    let parts = parts_of(teams, team_len, n, &sizing, spread);
                    let mut next = 0;
                    for &(first, size) in &parts {
                        assert_eq!(first, next, "{what}: {parts:?}");
                        assert!((1..=sample_teams).contains(&size), "{what}: {parts:?}");
                        next += size;
                    }
                    assert_eq!(next, teams, "{what}: {parts:?}");
                    if sample_teams < lanes {
                        // Parts as big as a sample.
                        assert_eq!(parts.len(), teams.div_ceil(sample_teams), "{what}: {parts:?}");
                        continue;
                    }
                    assert!(parts.iter().all(|&(first, _)| first.is_multiple_of(lanes)), "{what}: {parts:?}");
                    assert_eq!(plain, teams.div_ceil(lanes).div_ceil(sample_teams / lanes), "{what}");
                    let groups = teams.div_ceil(lanes);
                    if spread > 1 {
                        let count = parts.len();
                        assert!(count.is_multiple_of(spread) || count == groups, "{what}: {parts:?}");
                        assert!(count >= plain, "{what}: {parts:?}");
                    }
                    // Even: but the last, the parts' groups at most one apart.
                    if let Some((_, rest)) = parts.split_last() {
                        let sizes = rest.iter().map(|&(_, size)| size / lanes);
                        let (lo, hi) = (sizes.clone().min().unwrap_or(0), sizes.max().unwrap_or(0));
                        assert!(hi - lo <= 1, "{what}: {parts:?}");
                    }
                }
            }
        }
        // The standard batch over two evaluators: 16 + 14 teams; 3000 teams: 8 parts.
        let sizing = DEFAULT_SIZING;
        assert_eq!(parts_of(30, team_len, n, &sizing, 1), [(0, 30)]);
        assert_eq!(parts_of(30, team_len, n, &sizing, 2), [(0, 16), (16, 14)]);
        assert_eq!(parts_of(3000, team_len, n, &sizing, 1).len(), 7);
        let spread = parts_of(3000, team_len, n, &sizing, 2);
        assert_eq!(spread.iter().map(|&(_, size)| size).collect::<Vec<_>>(), [384, 384, 384, 384, 368, 368, 368, 360]);
    }

    /// The streaming copy of big parts gives the plain copy's bits, whatever the destination's
    /// alignment and the length's remainder, and touches nothing past the part.
    #[test]
    fn big_parts_copy_exactly_at_every_alignment() {
        let floats = STREAM_ABOVE / 4 + 37;
        let src: Vec<f32> =
            (0..floats).map(|k| f32::from_bits(0x3f80_0000 ^ (k as u32).wrapping_mul(2_654_435_761))).collect();
        for len in [floats - 3, floats - 2, floats - 1, floats, 100] {
            for offset in 0..4 {
                let mut dst = vec![-7.0f32; floats + 8];
                // SAFETY: `dst` holds `offset + len` floats and more; it does not overlap `src`.
                unsafe { copy_weights(&src[..len], dst.as_mut_ptr().add(offset)) };
                assert!(dst[..offset].iter().all(|&v| v == -7.0), "before the part, offset {offset}");
                let copied = &dst[offset..offset + len];
                assert!(
                    copied.iter().zip(&src[..len]).all(|(a, b)| a.to_bits() == b.to_bits()),
                    "len {len}, offset {offset}"
                );
                assert!(dst[offset + len..].iter().all(|&v| v == -7.0), "after the part, len {len}, offset {offset}");
            }
        }
    }
}
