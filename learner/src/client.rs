//! A Rust client of `stepstone serve` (protocol in `docs/protocol.md`): what the Python
//! client does, for Rust optimisers and for tests and benchmarks.

use std::time::{Duration, Instant};

use anyhow::{anyhow, bail};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use stepstone_evaluator::server::process_alive;
use stepstone_shared::wire::{MAGIC, RequestHeader, ResponseHeader, ServiceNames, VERSION, WireError};
use stepstone_shared::{AgentOutcome, RewardKind};

/// How often a waiting request checks that the server is alive: a server that dies is
/// noticed within this.
pub const LIVENESS_CHECK: Duration = Duration::from_millis(50);

/// A connection to one fitness service.
pub struct Client {
    _node: Node<ipc::Service>,
    requests: Publisher<ipc::Service, [f32], RequestHeader>,
    responses: Subscriber<ipc::Service, [AgentOutcome], ResponseHeader>,
    notify: Notifier<ipc::Service>,
    wake: Listener<ipc::Service>,
    client_id: u64,
    next_request: u64,
    pub server_pid: u32,
    pub agents: usize,
    pub weights_per_agent: usize,
    pub timeout: Duration,
    /// The protocol version this client puts in its requests ([`VERSION`]; other values
    /// exist to test how a server answers an incompatible client).
    pub protocol_version: u32,
}

impl Client {
    /// Connects to the service `service` and says hello (learning the server's shape).
    pub fn connect(service: &str) -> anyhow::Result<Client> {
        let names = ServiceNames::new(service).map_err(|e| anyhow!(e))?;
        // A client that does not connect leaves nothing: iceoryx2 keeps a node's management
        // segment of the prefix after the node is gone (with no server, nobody else would
        // remove it). Only that: a server starting under the name keeps its files.
        Client::connect_on(service, &names).inspect_err(|_| {
            let _ = names.remove_node_counter_if_alone();
        })
    }

    fn connect_on(service: &str, names: &ServiceNames) -> anyhow::Result<Client> {
        let node = NodeBuilder::new().config(&names.config().map_err(|e| anyhow!(e))?).create::<ipc::Service>()?;
        let name = |what: &str| -> anyhow::Result<ServiceName> { Ok(names.name(what).as_str().try_into()?) };
        let gone = |e: &dyn std::fmt::Debug| anyhow!("no stepstone service `{service}` is running ({e:?})");
        let requests = node
            .service_builder(&name("requests")?)
            .publish_subscribe::<[f32]>()
            .user_header::<RequestHeader>()
            .open()
            .map_err(|e| gone(&e))?;
        let responses = node
            .service_builder(&name("responses")?)
            .publish_subscribe::<[AgentOutcome]>()
            .user_header::<ResponseHeader>()
            .open()
            .map_err(|e| gone(&e))?;
        let request_ready = node.service_builder(&name("request-ready")?).event().open().map_err(|e| gone(&e))?;
        let response_ready = node.service_builder(&name("response-ready")?).event().open().map_err(|e| gone(&e))?;
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.subsec_nanos());
        let mut client = Client {
            requests: requests
                .publisher_builder()
                .initial_max_slice_len(1024)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .create()
                .map_err(|e| anyhow!("{e:?}"))?,
            responses: responses.subscriber_builder().create().map_err(|e| anyhow!("{e:?}"))?,
            notify: request_ready.notifier_builder().create().map_err(|e| anyhow!("{e:?}"))?,
            wake: response_ready.listener_builder().create().map_err(|e| anyhow!("{e:?}"))?,
            _node: node,
            client_id: ((std::process::id() as u64) << 32) | nanos as u64,
            next_request: 1,
            server_pid: 0,
            agents: 0,
            weights_per_agent: 0,
            timeout: Duration::from_secs(30),
            protocol_version: VERSION,
        };
        let hello = client.request(&[], 0, 0, 0, 0, &mut Vec::new())?;
        client.server_pid = hello.server_pid;
        client.agents = hello.agents_per_team as usize;
        client.weights_per_agent = hello.weights_per_agent as usize;
        Ok(client)
    }

    /// Evaluates `teams x agents x weights_per_agent` weights; outcomes land in `out`.
    pub fn evaluate(&mut self, weights: &[f32], kind: RewardKind, out: &mut Vec<AgentOutcome>) -> anyhow::Result<()> {
        let team_len = self.agents * self.weights_per_agent;
        if team_len == 0 || !weights.len().is_multiple_of(team_len) {
            bail!("weights: {} numbers is not a whole number of teams of {team_len}", weights.len());
        }
        let teams = weights.len() / team_len;
        self.request(weights, teams as u32, self.agents as u32, self.weights_per_agent as u32, kind.code(), out)?;
        Ok(())
    }

    /// Sends a raw request (any header values: tests use it for bad ones).
    pub fn request(
        &mut self,
        weights: &[f32],
        teams: u32,
        agents: u32,
        per_agent: u32,
        kind: u32,
        out: &mut Vec<AgentOutcome>,
    ) -> anyhow::Result<ResponseHeader> {
        let request_id = self.next_request;
        self.next_request += 1;
        let sample = self.requests.loan_slice_uninit(weights.len()).map_err(|e| anyhow!("loan request: {e:?}"))?;
        let mut sample = sample.write_from_slice(weights);
        *sample.user_header_mut() = RequestHeader {
            magic: MAGIC,
            version: self.protocol_version,
            client_id: self.client_id,
            request_id,
            team_count: teams,
            agents_per_team: agents,
            weights_per_agent: per_agent,
            reward_kind: kind,
        };
        sample.send().map_err(|e| anyhow!("send request: {e:?}"))?;
        let _ = self.notify.notify();
        let start = Instant::now();
        let deadline = start + self.timeout;
        // The server's liveness (a read of `/proc`) every `LIVENESS_CHECK` while waiting, not
        // on every wake-up: that was three system calls per request.
        let mut next_check = start + LIVENESS_CHECK;
        loop {
            while let Some(sample) = self.responses.receive().map_err(|e| anyhow!("receive: {e:?}"))? {
                let h = *sample.user_header();
                if h.client_id != self.client_id || h.request_id != request_id {
                    continue;
                }
                if h.version != VERSION || h.magic != MAGIC {
                    bail!("protocol version mismatch: server {}, client {VERSION}", h.version);
                }
                if h.status != 0 {
                    bail!("request rejected: {}", WireError::from_code(h.status));
                }
                // A success that does not answer every agent (a server from before the
                // `EvaluationFailed` status answered a failed evaluation so) is not one.
                let agents = u64::from(h.team_count) * u64::from(h.agents_per_team);
                if h.team_count != teams || sample.payload().len() as u64 != agents {
                    bail!(
                        "the server answered request {request_id} with {} outcomes for {} teams of {} agents",
                        sample.payload().len(),
                        h.team_count,
                        h.agents_per_team
                    );
                }
                out.clear();
                out.extend_from_slice(sample.payload());
                return Ok(h);
            }
            let now = Instant::now();
            if now >= next_check {
                next_check = now + LIVENESS_CHECK;
                if self.server_pid != 0 && !process_alive(self.server_pid) {
                    bail!("the stepstone server (pid {}) died while request {request_id} waited", self.server_pid);
                }
            }
            if now > deadline {
                bail!("no answer to request {request_id} within {:?}", self.timeout);
            }
            // Until the next check at most: a dead server is noticed within `LIVENESS_CHECK`.
            stepstone_shared::wire::wait_for_notification(
                &self.wake,
                next_check.saturating_duration_since(now).max(Duration::from_millis(1)),
            );
        }
    }
}
