//! `stepstone serve`: a long-lived fitness service for other optimisers (protocol in
//! `docs/protocol.md`). Requests come in over iceoryx2 from any number of clients; each is
//! evaluated by a pool of pinned evaluator processes (or, `--in-process`, on the server's own
//! threads) and answered, in the order it arrived.

use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use stepstone_shared::wire::{MAGIC, RequestHeader, ResponseHeader, ServiceNames, VERSION, WireError};
use stepstone_shared::{AgentOutcome, Domain, RewardKind};

use crate::cli::ServeArgs;
use crate::failure::Failure;

/// Most clients one service takes at once.
pub const MAX_CLIENTS: usize = 32;
/// Requests that may wait, over all clients.
pub const QUEUE: usize = 64;
/// Largest request in teams.
pub const MAX_TEAMS: usize = 100_000;

fn log(message: &str) {
    crate::output::log_line(&format!("stepstone serve: {message}"));
}

pub fn run(args: &ServeArgs) -> Result<(), Failure> {
    // A closed terminal (SIGHUP) stops it as Ctrl-C and SIGTERM do, which its node catches.
    stepstone_evaluator::server::catch_hangup();
    let domain = super::domain_arg(args.domain.as_deref())?;
    let names = ServiceNames::new(&args.service).map_err(|e| Failure::input(format!("--service: {e}")))?;
    if args.workers == Some(0) {
        return Err(Failure::input("--workers: must be at least 1"));
    }
    let plan = super::EvaluationPlan {
        workers: args.workers.unwrap_or_else(super::cpus),
        processes: super::processes_arg(args.workers),
        kernel: stepstone_evaluator::kernel::Kernel::best(),
        in_process: args.in_process,
        pin: !args.no_pin,
    };
    plan.check(&[&domain], "--domain", false)?;
    // In-process, each request's lane groups split over the threads.
    let super::Started { backend, workers, .. } = plan.start(false, true, None, None)?;
    let threads = if args.in_process {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(workers).build();
        Some(pool.map_err(|e| Failure::runtime(format!("thread pool: {e}")))?)
    } else {
        None
    };
    let evaluation = match &threads {
        Some(_) => format!("in-process on {workers} thread{}", if workers == 1 { "" } else { "s" }),
        None => backend.name(),
    };
    let evaluation = format!("{evaluation}, kernel {}", plan.kernel.name());
    let mut session = backend.open(&domain, args.seed).map_err(|e| Failure::runtime(format!("{e:#}")))?;
    let failed = vec![false; domain.n_rovers()];
    let mut evaluate = |weights: &[f32], kind, out: &mut [AgentOutcome]| session.evaluate(weights, &failed, kind, out);
    let result = match &threads {
        // The service loop on one of the pool's threads: a request's teams are split over the
        // pool with that thread taking its share (see `InProcess`).
        Some(pool) => pool.install(|| serve(&names, &domain, args.seed, &evaluation, &mut evaluate)),
        None => serve(&names, &domain, args.seed, &evaluation, &mut evaluate),
    };
    // The session before the evaluator processes it sends to (as a run ends).
    drop(session);
    drop(backend);
    // The service's node is gone: remove what iceoryx2 leaves of the prefix, unless a client
    // is still attached (its ports map those files, and iceoryx2 calls the storage of a
    // service removed under it corrupted). What the last client leaves, the next server
    // under the name removes at its start.
    let cleaned = names.remove_files_if_unused().map_err(|e| format!("cleaning the service's files: {e}"));
    result.and(cleaned.map(|_| ())).map_err(Failure::Runtime)
}

type Evaluate<'a> = dyn FnMut(&[f32], RewardKind, &mut [AgentOutcome]) -> anyhow::Result<()> + 'a;

/// The service loop; returns on SIGINT or SIGTERM. `evaluation` says in the start-up line how
/// requests are evaluated.
pub fn serve(
    names: &ServiceNames,
    domain: &Domain,
    seed: u64,
    evaluation: &str,
    evaluate: &mut Evaluate<'_>,
) -> Result<(), String> {
    let config = names.config()?;
    // A server that crashed under this name left files behind; with no live node on the
    // prefix, nobody uses them.
    names.remove_files_if_unused()?;
    let node = NodeBuilder::new().config(&config).create::<ipc::Service>().map_err(|e| format!("node: {e:?}"))?;
    let name = |what: &str| -> Result<ServiceName, String> {
        names.name(what).as_str().try_into().map_err(|e| format!("service name: {e:?}"))
    };
    let requests = node
        .service_builder(&name("requests")?)
        .publish_subscribe::<[f32]>()
        .user_header::<RequestHeader>()
        .max_publishers(MAX_CLIENTS)
        .max_subscribers(2)
        .max_nodes(MAX_CLIENTS + 2)
        .subscriber_max_buffer_size(QUEUE)
        .history_size(0)
        .open_or_create()
        .map_err(|e| format!("{}: {e:?}", names.name("requests")))?;
    let responses = node
        .service_builder(&name("responses")?)
        .publish_subscribe::<[AgentOutcome]>()
        .user_header::<ResponseHeader>()
        .max_publishers(2)
        .max_subscribers(MAX_CLIENTS)
        .max_nodes(MAX_CLIENTS + 2)
        .subscriber_max_buffer_size(QUEUE)
        .history_size(0)
        .open_or_create()
        .map_err(|e| format!("{}: {e:?}", names.name("responses")))?;
    let event = |what: &str| -> Result<_, String> {
        node.service_builder(&name(what)?)
            .event()
            .max_notifiers(MAX_CLIENTS + 2)
            .max_listeners(MAX_CLIENTS + 2)
            .max_nodes(MAX_CLIENTS + 2)
            .open_or_create()
            .map_err(|e| format!("{}: {e:?}", names.name(what)))
    };
    let request_ready = event("request-ready")?;
    let response_ready = event("response-ready")?;
    let inbox = requests.subscriber_builder().create().map_err(|e| format!("request subscriber: {e:?}"))?;
    let outbox = responses
        .publisher_builder()
        .initial_max_slice_len(1024)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .map_err(|e| format!("response publisher: {e:?}"))?;
    let wake = request_ready.listener_builder().create().map_err(|e| format!("listener: {e:?}"))?;
    let notify = response_ready.notifier_builder().create().map_err(|e| format!("notifier: {e:?}"))?;
    let (n, nw) = (domain.n_rovers(), domain.n_weights());
    let pid = std::process::id();
    log(&format!(
        "serving `{}` (pid {}): {n} rovers x {nw} weights per team, {} POIs, requirements {:?}, world seed {seed}; \
         {evaluation}",
        names.base, pid, domain.n_pois, domain.reward.requirements
    ));
    let mut outcomes: Vec<AgentOutcome> = Vec::new();
    let mut last_cleanup = Instant::now();
    loop {
        if node.wait(Duration::ZERO).is_err() || stepstone_evaluator::server::hung_up() {
            log("stopping");
            return Ok(());
        }
        stepstone_shared::wire::wait_for_notification(&wake, Duration::from_millis(200));
        while let Ok(Some(sample)) = inbox.receive() {
            let h = *sample.user_header();
            let verdict = check(&h, sample.payload(), n, nw);
            let mut response = ResponseHeader {
                magic: MAGIC,
                version: VERSION,
                client_id: h.client_id,
                request_id: h.request_id,
                status: 0,
                team_count: h.team_count,
                agents_per_team: n as u32,
                weights_per_agent: nw as u32,
                server_pid: pid,
                reserved: 0,
            };
            let agents = match verdict {
                Ok(Some(kind)) => {
                    let teams = h.team_count as usize;
                    outcomes.clear();
                    outcomes.resize(teams * n, AgentOutcome::default());
                    match evaluate(sample.payload(), kind, &mut outcomes) {
                        Ok(()) => teams * n,
                        // A weight that is NaN or infinite: the evaluation found it on its way
                        // (the lane kernels check every weight as they load them), and only
                        // then is the request scanned for one. A scan of every request before
                        // its evaluation took 1.7 ms of a 3000-team request's 19 ms, with the
                        // other threads or evaluators waiting.
                        Err(_) if stepstone_evaluator::first_non_finite(sample.payload()).is_some() => {
                            let e = WireError::NonFinite;
                            log(&format!("request {} of client {:x}: rejected: {e}", h.request_id, h.client_id));
                            response.status = e as u32;
                            response.team_count = 0;
                            0
                        }
                        Err(e) => {
                            log(&format!("request {} of client {:x}: {e:#}", h.request_id, h.client_id));
                            response.status = WireError::EvaluationFailed as u32;
                            response.team_count = 0;
                            0
                        }
                    }
                }
                Ok(None) => 0, // hello
                Err(e) => {
                    log(&format!("request {} of client {:x}: rejected: {e}", h.request_id, h.client_id));
                    response.status = e as u32;
                    response.team_count = 0;
                    0
                }
            };
            let sample = outbox.loan_slice_uninit(agents).map_err(|e| format!("loan response: {e:?}"))?;
            let mut sample = sample.write_from_slice(&outcomes[..agents]);
            *sample.user_header_mut() = response;
            sample.send().map_err(|e| format!("send response: {e:?}"))?;
            let _ = notify.notify();
        }
        if last_cleanup.elapsed() > Duration::from_secs(1) {
            // Dead clients leave nothing behind.
            last_cleanup = Instant::now();
            node.try_cleanup_dead_nodes();
        }
    }
}

/// Checks a request: `Ok(None)` for a hello.
fn check(h: &RequestHeader, payload: &[f32], n: usize, nw: usize) -> Result<Option<RewardKind>, WireError> {
    if h.magic != MAGIC {
        return Err(WireError::BadMagic);
    }
    if h.version != VERSION {
        return Err(WireError::BadVersion);
    }
    if h.team_count == 0 {
        return Ok(None);
    }
    let kind = RewardKind::from_code(h.reward_kind).ok_or(WireError::BadKind)?;
    if h.agents_per_team as usize != n || h.weights_per_agent as usize != nw || h.team_count as usize > MAX_TEAMS {
        return Err(WireError::WrongShape);
    }
    if payload.len() != h.team_count as usize * n * nw {
        return Err(WireError::BadSize);
    }
    // The weights' finiteness is not scanned for here: the evaluation checks every weight on
    // its way (see `serve`).
    Ok(Some(kind))
}
