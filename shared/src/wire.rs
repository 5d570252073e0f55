//! What crosses between the learner and the evaluator processes over iceoryx2 (zero-copy
//! shared memory). Every type is `#[repr(C)]`, `Pod` and `ZeroCopySend` with a versioned type
//! name; nothing on the wire is a `usize`.
//!
//! Services of one run, named `stepstone/<service>/...` and isolated by the file prefix
//! derived from `<service>`:
//! - `worlds` (learner -> evaluators): one sample per world: [`WorldHeader`] + the domain
//!   TOML as bytes. Kept in the service history so that late evaluators receive it.
//! - `batches-<pid>` (learner -> the evaluator of process `pid`, its inbox): [`BatchHeader`] +
//!   `team_count x agents x weights` weights, then one failure flag (0.0 or 1.0) per agent;
//!   `batch-ready-<pid>` wakes that evaluator. One inbox per evaluator, so the shared memory
//!   grows with the number of evaluators, not with its square (see [`Sizing`]).
//! - `results` (evaluators -> learner): [`ResultHeader`] + one [`AgentOutcome`] per agent;
//!   `result-ready` wakes the learner's dispatcher, `done-<world>` one session's thread.

use bytemuck::{Pod, Zeroable};
use iceoryx2::prelude::*;

use crate::outcome::AgentOutcome;

/// "STPS".
pub const MAGIC: u32 = 0x5354_5053;
/// The protocol version; bump on any change to these types or their meaning.
pub const VERSION: u32 = 1;

/// A batch of teams to evaluate.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable, ZeroCopySend)]
#[type_name("stepstone.BatchHeader.v1")]
pub struct BatchHeader {
    pub magic: u32,
    pub version: u32,
    pub batch_id: u64,
    pub world_id: u64,
    /// The evaluator (its process id) whose inbox the batch is sent to: the inbox is the
    /// address, this is informational (logs, tests).
    pub target: u32,
    pub learner_pid: u32,
    /// First team of this part within the learner's batch (informational).
    pub team_start: u32,
    pub team_count: u32,
    pub agents_per_team: u32,
    pub weights_per_agent: u32,
    /// [`crate::RewardKind::code`], or [`SHUTDOWN`].
    pub reward_kind: u32,
    pub reserved: u32,
}

/// `BatchHeader::reward_kind` of a batch that tells the evaluator of its inbox to exit.
pub const SHUTDOWN: u32 = 0xFFFF;

/// A world: the domain config and the seed it is drawn from.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable, ZeroCopySend)]
#[type_name("stepstone.WorldHeader.v1")]
pub struct WorldHeader {
    pub magic: u32,
    pub version: u32,
    pub world_id: u64,
    pub seed: u64,
    pub learner_pid: u32,
    pub reserved: u32,
}

/// What an evaluator sends back.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable, ZeroCopySend)]
#[type_name("stepstone.ResultHeader.v1")]
pub struct ResultHeader {
    pub magic: u32,
    pub version: u32,
    pub batch_id: u64,
    /// The evaluator's process id.
    pub evaluator: u32,
    /// [`ResultKind`] as a code.
    pub kind: u32,
    /// [`WireError`] code when `kind` is `Error`.
    pub error: u32,
    pub team_count: u32,
}

/// Kinds of result samples.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum ResultKind {
    /// An evaluator announces itself (no payload).
    Hello = 0,
    /// Outcomes of a batch.
    Outcomes = 1,
    /// A batch was rejected; `error` says why.
    Error = 2,
    /// An evaluator leaves.
    Bye = 3,
}

impl ResultKind {
    pub fn from_code(code: u32) -> Option<ResultKind> {
        [ResultKind::Hello, ResultKind::Outcomes, ResultKind::Error, ResultKind::Bye]
            .into_iter()
            .find(|k| *k as u32 == code)
    }
}

/// Why an evaluator rejected a batch.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[repr(u32)]
pub enum WireError {
    #[error("wrong magic number (not a stepstone sample)")]
    BadMagic = 1,
    #[error("protocol version mismatch (the answering side speaks version {VERSION})")]
    BadVersion = 2,
    #[error("payload size does not match the header's team, agent and weight counts")]
    BadSize = 3,
    #[error("a weight is NaN or infinite")]
    NonFinite = 4,
    #[error("the batch names a world the evaluator does not have (not received yet, or forgotten unused)")]
    UnknownWorld = 5,
    #[error("unknown reward kind")]
    BadKind = 6,
    #[error("the batch does not fit the world's domain (rovers or weights per policy) or has too many teams")]
    WrongShape = 7,
    /// A request the server accepted but could not evaluate (its evaluator processes gone and
    /// none could be started again, say); the server's log says why.
    #[error("the server failed to evaluate the request (its log says why)")]
    EvaluationFailed = 8,
    /// What [`WireError::from_code`] makes of a code it does not know. Never sent: 0 is a
    /// response's success status.
    #[error("unknown error")]
    Unknown = 0,
}

impl WireError {
    pub fn from_code(code: u32) -> WireError {
        use WireError::*;
        [BadMagic, BadVersion, BadSize, NonFinite, UnknownWorld, BadKind, WrongShape, EvaluationFailed]
            .into_iter()
            .find(|e| *e as u32 == code)
            .unwrap_or(Unknown)
    }
}

/// The service names of one run.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ServiceNames {
    pub base: String,
}

impl ServiceNames {
    /// Names under `base`, which may use `[A-Za-z0-9-]` only. It also names the files of the
    /// run, after `stepstone_` and before a `_`: with no `_` in a name, no run's prefix begins
    /// another's (`a` and `a_b` would share `stepstone_a_`, and the end of run `a` would remove
    /// the files of `a_b`).
    pub fn new(base: &str) -> Result<ServiceNames, String> {
        if base.is_empty() || base.len() > 64 || !base.chars().all(|c| c.is_ascii_alphanumeric() || c == '-') {
            return Err(format!("service name `{base}`: use 1 to 64 characters of [A-Za-z0-9-]"));
        }
        Ok(ServiceNames { base: base.to_string() })
    }

    /// The files of this run's prefix that exist, in `/dev/shm` (the shared memory) and
    /// `/tmp/iceoryx2` (the services' and nodes' records).
    pub fn files(&self) -> Vec<std::path::PathBuf> {
        let prefix = self.prefix();
        find_run_files(&|name| name.starts_with(&prefix))
    }

    /// Removes this run's files if no live process has a node on its prefix: what a crash
    /// left, or what iceoryx2 keeps after every node is gone (the 16-byte `global_mgmt`
    /// counter of node ids). Returns how many files it removed (0 when a node is alive).
    ///
    /// A process that creates a node on the prefix between the check and the removal would
    /// lose its files; runs have fresh names unless one is given by hand. A client that finds
    /// no server uses [`ServiceNames::remove_node_counter_if_alone`] instead.
    pub fn remove_files_if_unused(&self) -> Result<usize, String> {
        if self.any_node_alive()? {
            return Ok(0);
        }
        Ok(remove_run_files(self.files()))
    }

    /// Removes what a process that opened no service leaves on the prefix, the `global_mgmt`
    /// counter of node ids, when no other file of the prefix exists and no node on it is
    /// alive: a client that found no server. It never removes a service's files. (A client
    /// polling for a server that was starting under the name removed them with
    /// [`ServiceNames::remove_files_if_unused`] when they appeared between its check and its
    /// removal, and the server then served nobody.)
    pub fn remove_node_counter_if_alone(&self) -> Result<usize, String> {
        let files = self.files();
        let counter = |f: &std::path::PathBuf| f.extension().is_some_and(|e| e == "global_mgmt");
        if files.is_empty() || !files.iter().all(counter) || self.any_node_alive()? {
            return Ok(0);
        }
        Ok(remove_run_files(files))
    }

    /// Whether a node on this prefix is alive (or its state cannot be told).
    fn any_node_alive(&self) -> Result<bool, String> {
        let mut alive = false;
        Node::<Ipc>::list(&self.config()?, |state| {
            alive |= !matches!(state, NodeState::Dead(_));
            CallbackProgression::Continue
        })
        .map_err(|e| format!("listing the nodes of service {}: {e:?}", self.base))?;
        Ok(alive)
    }

    pub fn name(&self, what: &str) -> String {
        format!("stepstone/{}/{what}", self.base)
    }

    /// The file prefix that isolates this run's shared memory and files from every other.
    pub fn prefix(&self) -> String {
        format!("stepstone_{}_", self.base)
    }

    /// The iceoryx2 config of this run.
    pub fn config(&self) -> Result<iceoryx2::config::Config, String> {
        let mut config = iceoryx2::config::Config::default();
        config.global.prefix =
            iceoryx2::prelude::FileName::new(self.prefix().as_bytes()).map_err(|e| format!("{e:?}"))?;
        Ok(config)
    }
}

/// Where iceoryx2 keeps a run's files: the shared memory, and the records of its services and
/// nodes (one directory per node under `nodes/`).
pub const RUN_FILE_ROOTS: [&str; 2] = ["/dev/shm", "/tmp/iceoryx2"];

/// The files under [`RUN_FILE_ROOTS`] whose names `pick` picks.
pub fn find_run_files(pick: &dyn Fn(&str) -> bool) -> Vec<std::path::PathBuf> {
    fn walk(dir: &std::path::Path, pick: &dyn Fn(&str) -> bool, found: &mut Vec<std::path::PathBuf>) {
        let Ok(entries) = std::fs::read_dir(dir) else { return };
        for entry in entries.flatten() {
            let path = entry.path();
            if path.is_dir() {
                walk(&path, pick, found);
            } else if pick(&entry.file_name().to_string_lossy()) {
                found.push(path);
            }
        }
    }
    let mut found = Vec::new();
    for dir in RUN_FILE_ROOTS {
        walk(std::path::Path::new(dir), pick, &mut found);
    }
    found
}

/// Removes `paths` (files of runs, as [`ServiceNames::files`] finds them), then each node
/// directory under `/tmp/iceoryx2/nodes` that this leaves empty. Returns how many files it
/// removed.
pub fn remove_run_files(paths: Vec<std::path::PathBuf>) -> usize {
    let nodes = std::path::Path::new(RUN_FILE_ROOTS[1]).join("nodes");
    let mut removed = 0;
    for path in &paths {
        if std::fs::remove_file(path).is_ok() {
            removed += 1;
        }
    }
    for path in &paths {
        if let Some(dir) = path.parent()
            && dir.parent() == Some(nodes.as_path())
        {
            // Fails, and leaves it, unless it is empty.
            let _ = std::fs::remove_dir(dir);
        }
    }
    removed
}

/// How big the services are. Both sides must agree: they use [`DEFAULT_SIZING`] unless both
/// are told otherwise.
///
/// Every evaluator has an inbox of its own (`batches-<pid>`, one subscriber) and its own
/// results publisher (each connection to the learner's subscriber has a queue of its own), so
/// the shared memory of a run is a fixed part (the worlds) plus [`Sizing::evaluator_bytes`]
/// per evaluator. (When every evaluator subscribed to one batch service, every queue held
/// every batch and the learner had one publisher per core: 16 evaluators would have needed
/// about 19 GB, and the default was capped at 4.)
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Sizing {
    /// Evaluator processes that may attach at once: the ports and nodes of the shared
    /// services (a few bytes each), not their samples.
    pub max_evaluators: usize,
    /// Largest batch part, in floats.
    pub max_batch_floats: usize,
    /// Largest result part, in outcomes.
    pub max_result_outcomes: usize,
    /// Batches in flight at once to one evaluator: its inbox holds them all. The learner
    /// keeps below this.
    pub queue: usize,
    /// Worlds kept for evaluators that attach late (one that misses a world asks for it
    /// again: it answers `UnknownWorld` and the session publishes its world once more).
    pub world_history: usize,
}

/// The sizes both sides use unless told otherwise.
pub const DEFAULT_SIZING: Sizing =
    Sizing { max_evaluators: 64, max_batch_floats: 1 << 19, max_result_outcomes: 1 << 15, queue: 8, world_history: 64 };

/// Publishers an inbox admits: the learner's, and two more (the tests' raw ones).
const INBOX_PUBLISHERS: usize = 3;

/// Subscribers of the results: the learner's, and one more (a test's raw learner).
const RESULT_SUBSCRIBERS: usize = 2;

/// Result samples an evaluator may send beyond one per batch in flight before the learner
/// takes them: hellos (repeated while it has seen no learner), a bye, rejections.
const RESULT_SLACK: usize = 8;

/// Samples an evaluator borrows from its inbox at once, and the learner from the results.
const BORROWED: usize = 2;

/// The world samples' first size, in bytes: a domain's TOML (the standard one is about 700
/// bytes). The learner's world publisher doubles its samples for a bigger one (iceoryx2's
/// power-of-two allocation); [`Sizing::world_bytes`] counts this size.
pub const WORLD_BYTES: usize = 1 << 12;

/// World samples the learner may have loaned at once (every session may publish its world
/// again at the same moment after an evaluator died; more wait their turn).
pub const WORLD_LOANS: usize = 16;

/// Bytes of a run's management segments, connections and event services, roughly: a
/// fixed part and a part per evaluator (measured: well under these).
const MANAGEMENT_BYTES: u64 = 4 << 20;
const MANAGEMENT_BYTES_PER_EVALUATOR: u64 = 2 << 20;

/// Bytes of one sample slot of `payload` bytes (the sample's header and alignment).
fn slot_bytes(payload: u64) -> u64 {
    payload + 256
}

impl Sizing {
    /// Bytes of shared memory one evaluator's services need at most: its inbox (the
    /// learner's publisher: `queue` buffered, `BORROWED` borrowed, `queue` loaned) and its
    /// results publisher (`queue + RESULT_SLACK` buffered and `BORROWED` borrowed for each
    /// subscriber, `BORROWED` loaned), as iceoryx2 sizes a publisher's data segment
    /// (subscribers x (buffer + borrowed) + history + loaned samples).
    pub fn evaluator_bytes(&self) -> u64 {
        let inbox = (self.queue + BORROWED) + self.queue;
        let result = RESULT_SUBSCRIBERS * (self.queue + RESULT_SLACK + BORROWED) + BORROWED;
        let outcome = std::mem::size_of::<AgentOutcome>() as u64;
        inbox as u64 * slot_bytes(self.max_batch_floats as u64 * 4)
            + result as u64 * slot_bytes(self.max_result_outcomes as u64 * outcome)
            + MANAGEMENT_BYTES_PER_EVALUATOR
    }

    /// Bytes of shared memory the learner's world publisher needs at most (every evaluator's
    /// subscriber buffers the history, plus the history itself and the loans), and the
    /// run's management segments.
    pub fn world_bytes(&self) -> u64 {
        let slots = (self.max_evaluators + 2) * (self.world_history + BORROWED) + self.world_history + WORLD_LOANS;
        slots as u64 * slot_bytes(WORLD_BYTES as u64) + MANAGEMENT_BYTES
    }

    /// Bytes all services of a run with `evaluators` evaluator processes need at most.
    pub fn total_bytes(&self, evaluators: usize) -> u64 {
        self.world_bytes() + evaluators as u64 * self.evaluator_bytes()
    }
}

pub type Ipc = crate::futex::Service;

/// The largest event id of the run's event services: only the default id 0 is sent. (The
/// default, 255, made every wait swap four words of ids, each a cache line the other process
/// had just written.)
const EVENT_ID_MAX: usize = 1;

/// The service name of `what` in this run.
fn service_name(names: &ServiceNames, what: &str) -> Result<ServiceName, String> {
    names.name(what).as_str().try_into().map_err(|e| format!("service name {}: {e:?}", names.name(what)))
}

/// The settings of an event service of a run (up to `notifiers` notifiers and `listeners`
/// listeners), for both sides to open or create with.
fn event_service(
    node: &Node<Ipc>,
    name: &ServiceName,
    notifiers: usize,
    listeners: usize,
) -> iceoryx2::service::builder::event::Builder<Ipc> {
    node.service_builder(name)
        .event()
        .event_id_max_value(EVENT_ID_MAX)
        .max_notifiers(notifiers)
        .max_listeners(listeners)
        .max_nodes(notifiers + listeners + 2)
}

/// The port factories of one run's shared services, opened or created with identical
/// settings by both sides.
pub struct Links {
    pub results: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [AgentOutcome], ResultHeader>,
    pub worlds: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], WorldHeader>,
    pub result_ready: iceoryx2::service::port_factory::event::PortFactory<Ipc>,
}

/// One evaluator's inbox: the batches addressed to it and the event that wakes it for them.
/// The evaluator creates it before its hello; the learner opens it when the hello arrives.
pub struct Inbox {
    pub batches: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [f32], BatchHeader>,
    pub ready: iceoryx2::service::port_factory::event::PortFactory<Ipc>,
}

impl Links {
    pub fn open(node: &Node<Ipc>, names: &ServiceNames, sizing: &Sizing) -> Result<Links, String> {
        let name = |what: &str| service_name(names, what);
        // Every evaluator, the learner, and two more (a test's raw ports).
        let ports = sizing.max_evaluators + 2;
        let results = node
            .service_builder(&name("results")?)
            .publish_subscribe::<[AgentOutcome]>()
            .user_header::<ResultHeader>()
            .max_publishers(ports)
            .max_subscribers(RESULT_SUBSCRIBERS)
            .max_nodes(ports + 2)
            // Per connection: each evaluator's results have a queue of their own.
            .subscriber_max_buffer_size(sizing.queue + RESULT_SLACK)
            .subscriber_max_borrowed_samples(BORROWED)
            .history_size(0)
            .enable_safe_overflow(false)
            .open_or_create()
            .map_err(|e| format!("{}: {e:?}", names.name("results")))?;
        let worlds = node
            .service_builder(&name("worlds")?)
            .publish_subscribe::<[u8]>()
            .user_header::<WorldHeader>()
            .max_publishers(4)
            .max_subscribers(ports)
            .max_nodes(ports + 2)
            .history_size(sizing.world_history)
            .subscriber_max_buffer_size(sizing.world_history)
            .subscriber_max_borrowed_samples(BORROWED)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| format!("{}: {e:?}", names.name("worlds")))?;
        let result_ready = event_service(node, &name("result-ready")?, ports, 2)
            .open_or_create()
            .map_err(|e| format!("{}: {e:?}", names.name("result-ready")))?;
        Ok(Links { results, worlds, result_ready })
    }

    /// The inbox of the evaluator of process `evaluator`, opened or created.
    pub fn inbox(node: &Node<Ipc>, names: &ServiceNames, sizing: &Sizing, evaluator: u32) -> Result<Inbox, String> {
        let (what, ready) = (format!("batches-{evaluator}"), format!("batch-ready-{evaluator}"));
        let batches = node
            .service_builder(&service_name(names, &what)?)
            .publish_subscribe::<[f32]>()
            .user_header::<BatchHeader>()
            .max_publishers(INBOX_PUBLISHERS)
            .max_subscribers(1)
            .max_nodes(INBOX_PUBLISHERS + 2)
            .subscriber_max_buffer_size(sizing.queue)
            .subscriber_max_borrowed_samples(BORROWED)
            .history_size(0)
            .enable_safe_overflow(false)
            .open_or_create()
            .map_err(|e| format!("{}: {e:?}", names.name(&what)))?;
        let ready = event_service(node, &service_name(names, &ready)?, INBOX_PUBLISHERS, 1)
            .open_or_create()
            .map_err(|e| format!("{}: {e:?}", names.name(&ready)))?;
        Ok(Inbox { batches, ready })
    }

    /// The event service that announces the outcomes of one session's batches (the session of
    /// world `world_id`), so only that session's thread wakes for them. The learner's session
    /// creates it (`create`); an evaluator only opens it, so a sample naming a world no session
    /// has creates nothing.
    pub fn session_done(
        node: &Node<Ipc>,
        names: &ServiceNames,
        sizing: &Sizing,
        world_id: u64,
        create: bool,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<Ipc>, String> {
        let what = format!("done-{world_id}");
        // Every evaluator notifies it; the session's thread listens.
        let builder = event_service(node, &service_name(names, &what)?, sizing.max_evaluators + 2, 2);
        let failed = |e: &dyn std::fmt::Debug| format!("{}: {e:?}", names.name(&what));
        if create { builder.open_or_create().map_err(|e| failed(&e)) } else { builder.open().map_err(|e| failed(&e)) }
    }
}

/// Waits on a listener of the run's services until a notification comes or `timeout` has
/// passed, and takes the notifications there are ([`crate::futex`]: the wait is a
/// `FUTEX_WAIT`, a notification to a listener that does not sleep costs no system call).
pub fn wait_for_event(listener: &iceoryx2::port::listener::Listener<Ipc>, timeout: std::time::Duration) {
    // An interrupted or failed wait ends like a timeout: every caller waits in a loop that
    // looks at what it waits for.
    let _ = listener.timed_wait(|_| {}, timeout);
}

/// Waits until `listener` has a notification or `timeout` has passed, then takes every
/// notification waiting (the callers then look at what arrived). The same as iceoryx2's
/// `timed_wait` followed by `try_wait`, in fewer system calls: `timed_wait` switches the
/// listener's socket to blocking and sets its timeout before each wait, and back to
/// non-blocking for the drain after it (four `fcntl` and a `setsockopt` per wait, on every
/// batch); a `poll` of the socket leaves it non-blocking. A signal ends the wait early, as it
/// does `timed_wait`'s. For listeners whose events are a Unix socket (`ipc::Service`: the
/// fitness service's, which Python clients share); the run's own services wait with
/// [`wait_for_event`].
pub fn wait_for_notification<S: iceoryx2::service::Service>(
    listener: &iceoryx2::port::listener::Listener<S>,
    timeout: std::time::Duration,
) where
    iceoryx2::port::listener::Listener<S>: FileDescriptorBased,
{
    // A notifier sends nothing on the socket while the listener's shared state still says
    // "notified", which a drain racing two notifications can leave behind with the socket
    // empty (the drain takes the second one's datagram, the first one then marks the state);
    // `timed_wait` returns at once on that state, a `poll` would sleep through the
    // notifications that follow, until the timeout. The drain resets that state, and the
    // notifications it counts (they are recorded before anything is sent) mean there is no
    // need to wait.
    if !matches!(listener.try_wait(|_| {}), Ok(0)) {
        return;
    }
    // SAFETY: the descriptor stays owned by `listener`, which outlives the call; `poll` only
    // reads it.
    let fd = unsafe { listener.file_descriptor().native_handle() };
    let mut polled = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
    // Rounded up: a wait of less than a millisecond is not a busy loop.
    let millis = timeout.as_micros().div_ceil(1000).min(i32::MAX as u128) as i32;
    // SAFETY: one valid `pollfd`, `nfds` 1. Whatever ended it (data, the timeout, a signal),
    // the drain below takes what is there.
    let ready = unsafe { libc::poll(&mut polled, 1, millis) };
    if ready > 0 && polled.revents & libc::POLLIN == 0 {
        // An error on the socket, not data: it would end every wait at once, and the callers
        // wait in loops. They look again after the timeout, as after a wait nothing ended.
        std::thread::sleep(timeout);
    }
    let _ = listener.try_wait(|_| {});
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wire_layouts_are_fixed() {
        assert_eq!((std::mem::size_of::<BatchHeader>(), std::mem::align_of::<BatchHeader>()), (56, 8));
        assert_eq!((std::mem::size_of::<WorldHeader>(), std::mem::align_of::<WorldHeader>()), (32, 8));
        assert_eq!((std::mem::size_of::<ResultHeader>(), std::mem::align_of::<ResultHeader>()), (32, 8));
        assert_eq!((std::mem::size_of::<AgentOutcome>(), std::mem::align_of::<AgentOutcome>()), (24, 4));
        assert_eq!((std::mem::size_of::<RequestHeader>(), std::mem::align_of::<RequestHeader>()), (40, 8));
        assert_eq!((std::mem::size_of::<ResponseHeader>(), std::mem::align_of::<ResponseHeader>()), (48, 8));
        // SAFETY: type_name is safe to call; it is unsafe only to discourage implementing it by hand.
        unsafe {
            assert_eq!(BatchHeader::type_name(), "stepstone.BatchHeader.v1");
            assert_eq!(AgentOutcome::type_name(), "stepstone.AgentOutcome.v1");
        }
        let h = BatchHeader { magic: MAGIC, batch_id: 7, ..BatchHeader::default() };
        let bytes = bytemuck::bytes_of(&h);
        assert_eq!(&bytes[0..4], &MAGIC.to_ne_bytes());
        assert_eq!(&bytes[8..16], &7u64.to_ne_bytes());
    }

    #[test]
    fn removing_a_runs_files_removes_the_node_directories_it_empties_and_no_other() {
        let names = ServiceNames::new(&format!("wire-test-{}", std::process::id())).unwrap();
        let nodes = std::path::Path::new(RUN_FILE_ROOTS[1]).join("nodes");
        let (emptied, shared) =
            (nodes.join(format!("9{}1", std::process::id())), nodes.join(format!("9{}2", std::process::id())));
        let other = shared.join("stepstone_another-run_node.details");
        for dir in [&emptied, &shared] {
            std::fs::create_dir_all(dir).unwrap();
            std::fs::write(dir.join(format!("{}node.details", names.prefix())), b"x").unwrap();
        }
        std::fs::write(&other, b"x").unwrap();
        std::fs::write(format!("/dev/shm/{}1.data", names.prefix()), b"x").unwrap();
        assert_eq!(names.files().len(), 3);
        assert_eq!(remove_run_files(names.files()), 3);
        assert!(names.files().is_empty());
        assert!(!emptied.exists());
        assert!(other.exists());
        std::fs::remove_dir_all(&shared).unwrap();
    }

    #[test]
    fn names_are_checked_and_isolated() {
        assert!(ServiceNames::new("run-1-a").is_ok());
        assert!(ServiceNames::new("run-1_a").is_err());
        assert!(ServiceNames::new("a/b").is_err());
        assert!(ServiceNames::new("").is_err());
        assert_ne!(ServiceNames::new("a").unwrap().prefix(), ServiceNames::new("b").unwrap().prefix());
        assert!(ServiceNames::new("x").unwrap().config().is_ok());
        // No run's files are another's: no prefix begins another (`a_b` is refused).
        let names = ["a", "a-b", "a-", "ab", "b", "run-1", "run-12", "run-1-2"];
        for x in names {
            for y in names {
                let (px, py) = (ServiceNames::new(x).unwrap().prefix(), ServiceNames::new(y).unwrap().prefix());
                assert_eq!(py.starts_with(&px), x == y, "{px} {py}");
            }
        }
    }
}

// The fitness service of `stepstone serve` (see docs/protocol.md): clients in any language
// send requests and receive responses. It uses `ipc::Service`, the flavour other language
// bindings speak.

/// A client's request: `team_count x agents_per_team x weights_per_agent` weights follow.
/// `team_count = 0` is a hello: the response carries the server's shape and process id.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable, ZeroCopySend)]
#[type_name("stepstone.RequestHeader.v1")]
pub struct RequestHeader {
    pub magic: u32,
    pub version: u32,
    /// Chosen by the client, unique among clients (e.g. pid and a random number).
    pub client_id: u64,
    /// Increasing per client; the response carries it back.
    pub request_id: u64,
    pub team_count: u32,
    pub agents_per_team: u32,
    pub weights_per_agent: u32,
    /// [`crate::RewardKind::code`]: 0 G, 1 D (and G), 2 D++ (and D and G).
    pub reward_kind: u32,
}

/// The server's answer: `team_count x agents_per_team` [`AgentOutcome`]s follow when
/// `status` is 0.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Pod, Zeroable, ZeroCopySend)]
#[type_name("stepstone.ResponseHeader.v1")]
pub struct ResponseHeader {
    pub magic: u32,
    pub version: u32,
    pub client_id: u64,
    pub request_id: u64,
    /// 0 for success, else a [`WireError`] code.
    pub status: u32,
    pub team_count: u32,
    pub agents_per_team: u32,
    pub weights_per_agent: u32,
    pub server_pid: u32,
    pub reserved: u32,
}
