"""Client of `stepstone serve`: send team weights, get G, D and D++ rewards back; and
`Scorer`, which scores recorded trajectories (from any simulator) through `stepstone score`.

The protocol (service names, types, header fields, error codes) is in docs/protocol.md of
the stepstone repository. Example::

    import numpy as np
    from stepstone_client import Client

    with Client("stepstone") as client:
        weights = np.random.randn(30, client.agents, client.weights_per_agent).astype(np.float32)
        r = client.evaluate(weights)          # D++ (and D and G)
        r["Dpp"].shape                        # (30, agents)
"""

from __future__ import annotations

import ctypes
import json
import os
import random
import subprocess
import time
from typing import Dict, Optional

import iceoryx2 as iox2
import numpy as np

__all__ = ["Client", "Scorer", "StepstoneError", "ServerGone", "RequestRejected", "CaseRejected"]

MAGIC = 0x5354_5053
VERSION = 1
REWARD_CODES = {"G": 0, "D": 1, "Dpp": 2}
ERRORS = {
    1: "wrong magic number (not a stepstone sample)",
    2: "protocol version mismatch",
    3: "payload size does not match the header's team, agent and weight counts",
    4: "a weight is NaN or infinite",
    5: "unknown world",
    6: "unknown reward kind",
    7: "the request does not fit the server's domain (rovers or weights per policy) or has too many teams",
    8: "the server failed to evaluate the request (its log says why)",
}


class RequestHeader(ctypes.Structure):
    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("version", ctypes.c_uint32),
        ("client_id", ctypes.c_uint64),
        ("request_id", ctypes.c_uint64),
        ("team_count", ctypes.c_uint32),
        ("agents_per_team", ctypes.c_uint32),
        ("weights_per_agent", ctypes.c_uint32),
        ("reward_kind", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "stepstone.RequestHeader.v1"


class ResponseHeader(ctypes.Structure):
    _fields_ = [
        ("magic", ctypes.c_uint32),
        ("version", ctypes.c_uint32),
        ("client_id", ctypes.c_uint64),
        ("request_id", ctypes.c_uint64),
        ("status", ctypes.c_uint32),
        ("team_count", ctypes.c_uint32),
        ("agents_per_team", ctypes.c_uint32),
        ("weights_per_agent", ctypes.c_uint32),
        ("server_pid", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "stepstone.ResponseHeader.v1"


class AgentOutcome(ctypes.Structure):
    _fields_ = [
        ("g", ctypes.c_float),
        ("d", ctypes.c_float),
        ("dpp", ctypes.c_float),
        ("c", ctypes.c_uint32),
        ("g_calls", ctypes.c_uint32),
        ("g_computed", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "stepstone.AgentOutcome.v1"


OUTCOME_DTYPE = np.dtype(
    [("g", "<f4"), ("d", "<f4"), ("dpp", "<f4"), ("c", "<u4"), ("g_calls", "<u4"), ("g_computed", "<u4")]
)
assert ctypes.sizeof(RequestHeader) == 40 and ctypes.sizeof(ResponseHeader) == 48
assert ctypes.sizeof(AgentOutcome) == 24 == OUTCOME_DTYPE.itemsize


class StepstoneError(RuntimeError):
    """Base class of the client's errors."""


class ServerGone(StepstoneError):
    """The server is not there, or died while a request was waiting."""


class RequestRejected(StepstoneError):
    """The server answered a request with an error."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


class CaseRejected(StepstoneError):
    """`stepstone score` found a case invalid; the message names the field."""


class Scorer:
    """One `stepstone score --lines` process kept open: G, D and D++ of recorded trajectories,
    one case at a time, without starting a process for each. Example::

        from stepstone_client import Scorer

        with Scorer() as scorer:
            r = scorer.score(pois=[[0, 0, 6]], trajectory=[[[2, 0], [50, 50], [60, 50]]], coupling=3)
            r["G"], r["rewards"][0]["Dpp"], r["rewards"][0]["c"]

    `pois` is `[x, y, value]` per POI and `trajectory` `[t][rover] = [x, y]` (lists or numpy
    arrays); the other keys of a case (`coupling` or `requirements` with `rover_types`,
    `observation_radius`, ...) are keyword arguments, as the README's `stepstone score` section
    lists them. `binary` is the `stepstone` executable (default: `$STEPSTONE_BIN`, else
    `stepstone` on the PATH).
    """

    def __init__(self, binary: Optional[str] = None):
        binary = binary or os.environ.get("STEPSTONE_BIN") or "stepstone"
        try:
            self._proc = subprocess.Popen(
                [binary, "score", "--lines"],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                bufsize=1,
            )
        except OSError as e:
            raise ServerGone(f"cannot start {binary} score --lines: {e}") from e

    def score(self, pois, trajectory, **options) -> dict:
        """The case's `{"G": g, "rewards": [{"D", "Dpp", "c", "g_calls"} per rover]}`;
        `CaseRejected` if the case is not valid (the scorer goes on serving)."""
        case = {"pois": np.asarray(pois, dtype=np.float64).tolist(),
                "trajectory": np.asarray(trajectory, dtype=np.float64).tolist(), **options}
        try:
            line = json.dumps(case, allow_nan=False)
        except ValueError as e:
            raise CaseRejected(f"case: not valid JSON: {e}") from e
        try:
            self._proc.stdin.write(line + "\n")
            self._proc.stdin.flush()
            answer = self._proc.stdout.readline()
        except (BrokenPipeError, ValueError):
            answer = ""
        if not answer:
            raise ServerGone(f"stepstone score exited: {self._finish().strip()}")
        result = json.loads(answer)
        if "error" in result:
            raise CaseRejected(result["error"])
        return result

    def _finish(self) -> str:
        """Closes its input, waits for it to exit; what it wrote on standard error."""
        if self._proc.stdin and not self._proc.stdin.closed:
            try:
                self._proc.stdin.close()
            except BrokenPipeError:
                pass
        err = self._proc.stderr.read() if self._proc.stderr else ""
        self._proc.wait()
        return err

    def close(self) -> None:
        self._finish()
        for stream in (self._proc.stdout, self._proc.stderr):
            if stream:
                stream.close()

    def __enter__(self) -> "Scorer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
        return state not in ("Z", "X")
    except (OSError, IndexError):
        return False


# Where iceoryx2 keeps a service's files: its shared memory, and the records of its
# services and nodes (stepstone's `wire::RUN_FILE_ROOTS`).
_FILE_ROOTS = ("/dev/shm", "/tmp/iceoryx2")


def _remove_node_counter_if_alone(service: str, config) -> None:
    """Removes what a client that found no server leaves on the service's prefix, iceoryx2's
    `global_mgmt` counter of node ids, when no other file of the prefix exists and no node on
    it is alive (or unknown). It never removes a service's files: a server starting under the
    name at that moment keeps them (stepstone's `ServiceNames::remove_node_counter_if_alone`)."""
    prefix = f"stepstone_{service}_"
    found = [
        os.path.join(folder, name)
        for root in _FILE_ROOTS
        for folder, _, files in os.walk(root)
        for name in files
        if name.startswith(prefix)
    ]
    if not found or not all(path.endswith(".global_mgmt") for path in found):
        return
    try:
        nodes = iox2.Node.list(iox2.ServiceType.Ipc, config)
    except Exception:
        return
    if any(not isinstance(node, iox2.NodeState.Dead) for node in nodes):
        return
    for path in found:
        try:
            os.remove(path)
        except OSError:
            pass


class Client:
    """A connection to the fitness service `service` (the `--service` of `stepstone serve`).

    `timeout` bounds how long one request may wait for its answer; a server that dies is
    noticed within about 100 ms.
    """

    def __init__(self, service: str = "stepstone", timeout: float = 30.0, max_teams: int = 4096):
        self.service = service
        self.timeout = timeout
        self.client_id = (os.getpid() << 32) | random.getrandbits(32)
        self._next_request = 1
        config = iox2.config.default()
        config.global_cfg.prefix = iox2.FileName.new(f"stepstone_{service}_")
        self._node = iox2.NodeBuilder.new().config(config).create(iox2.ServiceType.Ipc)

        def name(what: str):
            return iox2.ServiceName.new(f"stepstone/{service}/{what}")

        try:
            requests = (
                self._node.service_builder(name("requests"))
                .publish_subscribe(iox2.Slice[ctypes.c_float])
                .user_header(RequestHeader)
                .open()
            )
            responses = (
                self._node.service_builder(name("responses"))
                .publish_subscribe(iox2.Slice[AgentOutcome])
                .user_header(ResponseHeader)
                .open()
            )
            request_ready = self._node.service_builder(name("request-ready")).event().open()
            response_ready = self._node.service_builder(name("response-ready")).event().open()
        except Exception as e:  # the binding raises its own error types
            # A client that does not connect leaves nothing: iceoryx2 keeps the prefix's node
            # management segment after the node is gone, and with no server nobody else would
            # remove it. Only that: a server starting under the name keeps its files.
            self._node = None
            _remove_node_counter_if_alone(service, config)
            raise ServerGone(f"no stepstone service `{service}` is running ({e})") from None
        self._publisher = requests.publisher_builder().initial_max_slice_len(1024).allocation_strategy(
            iox2.AllocationStrategy.PowerOfTwo
        ).create()
        self._subscriber = responses.subscriber_builder().create()
        self._notifier = request_ready.notifier_builder().create()
        self._listener = response_ready.listener_builder().create()
        self.server_pid = 0
        hello = self._request(np.zeros(0, dtype=np.float32), 0, 0, 0, 0)
        self.server_pid = hello[0].server_pid
        self.agents = hello[0].agents_per_team
        self.weights_per_agent = hello[0].weights_per_agent

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Releases the client's ports and node (also done when the process exits)."""
        for attr in ("_listener", "_notifier", "_subscriber", "_publisher", "_node"):
            port = getattr(self, attr, None)
            if port is not None and hasattr(port, "delete"):
                port.delete()
            setattr(self, attr, None)

    def evaluate(self, weights: np.ndarray, reward: str = "Dpp") -> Dict[str, np.ndarray]:
        """Rewards of `weights`, a `(teams, agents, weights_per_agent)` float32 array.

        Returns arrays of shape `(teams, agents)`: `G`, `D`, `Dpp`, `c` (D++'s partners) and
        `g_calls` (logical calls to G), `g_computed` (G evaluations really computed). `reward`
        is `G`, `D` or `Dpp` (each includes the ones before it).
        """
        if reward not in REWARD_CODES:
            raise ValueError(f"reward must be one of {sorted(REWARD_CODES)}, got {reward!r}")
        weights = np.ascontiguousarray(weights, dtype=np.float32)
        if weights.ndim != 3:
            raise ValueError(f"weights must be (teams, agents, weights_per_agent), got shape {weights.shape}")
        teams, agents, per_agent = weights.shape
        header, outcomes = self._request(weights.reshape(-1), teams, agents, per_agent, REWARD_CODES[reward])
        table = outcomes.reshape(teams, header.agents_per_team)
        return {
            "G": table["g"].copy(),
            "D": table["d"].copy(),
            "Dpp": table["dpp"].copy(),
            "c": table["c"].copy(),
            "g_calls": table["g_calls"].copy(),
            "g_computed": table["g_computed"].copy(),
        }

    def _request(self, flat: np.ndarray, teams: int, agents: int, per_agent: int, kind: int):
        request_id = self._next_request
        self._next_request += 1
        sample = self._publisher.loan_slice_uninit(max(flat.size, 0))
        # The samples' raw addresses: the binding's `user_header()` and `payload()` wrap them
        # in ctypes pointers through `typing` look-ups, a tenth of a 30-team request's CPU.
        header = RequestHeader.from_address(sample.user_header_ptr)
        header.magic = MAGIC
        header.version = VERSION
        header.client_id = self.client_id
        header.request_id = request_id
        header.team_count = teams
        header.agents_per_team = agents
        header.weights_per_agent = per_agent
        header.reward_kind = kind
        if flat.size:
            ctypes.memmove(sample.payload_ptr, flat.ctypes.data, flat.nbytes)
        sample = sample.assume_init()
        sample.send()
        self._notifier.notify()
        start = time.monotonic()
        deadline = start + self.timeout
        # The server's liveness (a read of /proc) at most every 100 ms: checked on every
        # wake-up, it was about a tenth of a 30-team request's time.
        next_check = start + 0.1
        while True:
            sample = self._subscriber.receive()
            while sample is not None:
                # A copy of the header: the sample is released before anything is raised (an
                # exception's traceback, kept by the caller, would keep it, and with it the
                # client's node, alive after `close`).
                h = ResponseHeader.from_buffer_copy(ResponseHeader.from_address(sample.user_header_ptr))
                if h.client_id == self.client_id and h.request_id == request_id:
                    count = h.team_count * h.agents_per_team
                    answered = sample.header.number_of_elements
                    answers = h.magic == MAGIC and h.version == VERSION and h.status == 0
                    answers = answers and h.team_count == teams and answered == count
                    outcomes = np.empty(count if answers else 0, dtype=OUTCOME_DTYPE)
                    if answers and count:
                        # Copy exactly `count` outcomes (0.10.0's memory view of a slice is too long).
                        ctypes.memmove(outcomes.ctypes.data, sample.payload_ptr, count * OUTCOME_DTYPE.itemsize)
                    sample.delete()
                    if h.magic != MAGIC:
                        raise StepstoneError("the server answered with a wrong magic number")
                    if h.version != VERSION:
                        raise StepstoneError(f"protocol version mismatch: server {h.version}, client {VERSION}")
                    if h.status != 0:
                        message = f"request rejected: {ERRORS.get(h.status, 'error ' + str(h.status))}"
                        if h.status == 7 and (agents, per_agent) != (self.agents, self.weights_per_agent):
                            message += (
                                f": sent {teams} x {agents} x {per_agent}, the server takes teams x"
                                f" {self.agents} x {self.weights_per_agent}"
                            )
                        raise RequestRejected(h.status, message)
                    # A success that does not answer every agent (a server from before status 8
                    # answered a failed evaluation so) is not one, and its payload is too short
                    # to copy `count` outcomes from.
                    if h.team_count != teams or answered != count:
                        raise StepstoneError(
                            f"the server answered request {request_id} with {answered} outcomes"
                            f" for {h.team_count} teams of {h.agents_per_team} agents"
                        )
                    return h, outcomes
                sample.delete()
                sample = self._subscriber.receive()
            now = time.monotonic()
            if now >= next_check:
                next_check = now + 0.1
                if self.server_pid and not _alive(self.server_pid):
                    raise ServerGone(
                        f"the stepstone server (pid {self.server_pid}) died while request {request_id} waited"
                    )
            if now > deadline:
                raise ServerGone(f"no answer to request {request_id} within {self.timeout} s")
            # Until the next liveness check: a dead server is noticed within about 100 ms.
            wait_ms = max(1, min(100, int((next_check - now) * 1000) + 1))
            self._listener.timed_wait(iox2.Duration.from_millis(wait_ms))
