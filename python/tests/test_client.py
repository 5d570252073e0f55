"""The Python client against a real `stepstone serve`: same rewards as in-process
evaluation, errors for bad requests, a clear error when the server dies; and `Scorer`
against a real `stepstone score --lines`."""

import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np
import pytest

from stepstone_client import CaseRejected, Client, RequestRejected, Scorer, ServerGone

ROOT = pathlib.Path(__file__).resolve().parents[2]


def stepstone_binary() -> str:
    explicit = os.environ.get("STEPSTONE_BIN")
    if explicit:
        return explicit
    for profile in ("release", "debug"):
        path = ROOT / "target" / profile / "stepstone"
        if path.exists():
            return str(path)
    raise RuntimeError("build stepstone first (cargo build --release)")


def files_of(service: str) -> list:
    """The files of the service's prefix that exist."""
    roots = (pathlib.Path("/dev/shm"), pathlib.Path("/tmp/iceoryx2"))
    return [path for root in roots if root.exists() for path in root.rglob(f"stepstone_{service}_*")]


def remove_files(service: str) -> None:
    """Removes what a killed server leaves of its prefix."""
    for path in files_of(service):
        path.unlink(missing_ok=True)


def start_server(service: str, domain: pathlib.Path, seed: int = 3, more=(), env=None):
    proc = subprocess.Popen(
        [stepstone_binary(), "serve", "--service", service, "--domain", str(domain), "--seed", str(seed), "--workers", "2", *more],
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    line = proc.stderr.readline()
    assert "serving" in line, line
    # The start-up line says how requests are evaluated.
    how = "in-process on 2 threads" if "--in-process" in more else "2 evaluator processes over iceoryx2"
    assert how in line, line
    return proc


DOMAIN = "rovers = [3, 3, 3]\npois = 15\nrequirements = [1, 1, 3]\n"


@pytest.fixture(params=[(), ("--in-process",)], ids=["processes", "in-process"])
def server(tmp_path, request):
    """A server with evaluator processes, and one that evaluates on its own threads."""
    domain = tmp_path / "domain.toml"
    domain.write_text(DOMAIN)
    service = f"py-{os.getpid()}-{time.monotonic_ns() % 100000}"
    proc = start_server(service, domain, more=request.param)
    yield service, domain, proc
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
    else:
        remove_files(service)


def in_process(domain: pathlib.Path, weights: np.ndarray, seed: int = 3):
    with tempfile.NamedTemporaryFile(suffix=".f32") as f:
        f.write(weights.astype("<f4").tobytes())
        f.flush()
        out = subprocess.run(
            [stepstone_binary(), "evaluate", "--domain", str(domain), "--seed", str(seed), "--weights", f.name],
            check=True,
            capture_output=True,
            text=True,
        ).stdout
    return json.loads(out)


def test_rewards_equal_in_process_evaluation(server):
    service, domain, _ = server
    with Client(service) as client:
        assert (client.agents, client.weights_per_agent) == (9, 101)
        rng = np.random.default_rng(7)
        for teams in (1, 30, 70):
            weights = rng.standard_normal((teams, client.agents, client.weights_per_agent)).astype(np.float32)
            got = client.evaluate(weights)
            expected = in_process(domain, weights)
            assert got["Dpp"].shape == (teams, 9)
            flat = {key: got[key].reshape(-1) for key in ("G", "D", "Dpp", "c", "g_calls")}
            for k, row in enumerate(expected):
                for key in ("G", "D", "Dpp", "c", "g_calls"):
                    assert flat[key][k] == np.float32(row[key]) if key in ("G", "D", "Dpp") else flat[key][k] == row[key], (teams, k, key)
        # G only: the same G, no D.
        g = client.evaluate(weights, reward="G")
        assert np.array_equal(g["G"], got["G"]) and not g["D"].any()


def test_bad_requests_get_errors_and_the_server_keeps_serving(server):
    service, _, proc = server
    with Client(service) as client:
        good = np.zeros((2, client.agents, client.weights_per_agent), dtype=np.float32)
        bad = good.copy()
        bad[1, 2, 3] = np.nan
        with pytest.raises(RequestRejected, match="NaN"):
            client.evaluate(bad)
        with pytest.raises(RequestRejected, match=r"domain .*: sent 2 x 9 x 7, the server takes teams x 9 x 101"):
            client.evaluate(np.zeros((2, client.agents, 7), dtype=np.float32))
        with pytest.raises(ValueError):
            client.evaluate(good, reward="E")
        assert client.evaluate(good)["G"].shape == (2, client.agents)
    assert proc.poll() is None


def test_a_request_the_server_cannot_evaluate_raises(tmp_path):
    """A request the server accepted but cannot evaluate (its evaluator processes killed, and
    none can be started again: the executable it was given is gone) raises with status 8. (The
    server answered such a request with status 0 and no outcomes, and the client copied
    outcomes from past the end of the sample.)"""
    domain = tmp_path / "domain.toml"
    domain.write_text(DOMAIN)
    exe = tmp_path / "stepstone-evaluator"
    shutil.copy(pathlib.Path(stepstone_binary()).parent / "stepstone-evaluator", exe)
    service = f"pyfail-{os.getpid()}-{time.monotonic_ns() % 100000}"
    proc = start_server(service, domain, env={**os.environ, "STEPSTONE_EVALUATOR": str(exe)})
    try:
        with Client(service) as client:
            weights = np.zeros((3, client.agents, client.weights_per_agent), dtype=np.float32)
            assert client.evaluate(weights)["G"].shape == (3, client.agents)
            exe.unlink()
            tasks = pathlib.Path(f"/proc/{proc.pid}/task")
            children = " ".join((task / "children").read_text() for task in tasks.iterdir()).split()
            assert len(children) == 2, children
            for child in children:
                os.kill(int(child), signal.SIGKILL)
            for reward in ("Dpp", "G"):
                with pytest.raises(RequestRejected, match="failed to evaluate") as rejected:
                    client.evaluate(weights, reward=reward)
                assert rejected.value.code == 8
        assert proc.poll() is None
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
    # The client released the rejected answers' samples before raising: `rejected` (its
    # traceback) kept the last one, and with it the client's node, which left the service's
    # node counter behind once the server had gone.
    assert rejected.value.code == 8
    assert not files_of(service), files_of(service)


def test_many_clients_each_answered_in_order(server):
    service, _, _ = server
    clients = [Client(service) for _ in range(3)]
    rng = np.random.default_rng(1)
    batches = [rng.standard_normal((4, 9, 101)).astype(np.float32) for _ in range(3)]
    answers = [[c.evaluate(b)["G"] for b in batches] for c in clients]
    for a in answers[1:]:
        for x, y in zip(a, answers[0]):
            assert np.array_equal(x, y)
    for c in clients:
        c.close()


def test_a_dead_server_fails_waiting_clients_with_a_clear_error(server):
    service, _, proc = server
    client = Client(service, timeout=20)
    proc.kill()
    proc.wait()
    start = time.monotonic()
    with pytest.raises(ServerGone, match="died|no answer"):
        client.evaluate(np.zeros((3000, 9, 101), dtype=np.float32))
    assert time.monotonic() - start < 5
    client.close()


def test_a_server_stopped_under_a_client_leaves_it_its_files(server, tmp_path):
    service, domain, proc = server
    # The client in a process of its own, to read what iceoryx2 tells it on stderr.
    code = f"""
import sys, time
sys.path.insert(0, {str(ROOT / 'python')!r})
import numpy as np
from stepstone_client import Client, ServerGone
c = Client({service!r}, timeout=10)
c.evaluate(np.zeros((2, 9, 101), dtype=np.float32))
print("up", flush=True)
sys.stdin.readline()
try:
    c.evaluate(np.zeros((2, 9, 101), dtype=np.float32))
except ServerGone as e:
    print("gone", flush=True)
c.close()
print("closed", flush=True)
"""
    child = subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    assert child.stdout.readline().strip() == "up"
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=10)

    # The client still maps the service's files: they stay.
    assert files_of(service), "the stopped server removed the files of a client still attached"
    out, err = child.communicate("\n", timeout=30)
    assert out.split() == ["gone", "closed"], (out, err)
    # iceoryx2 says "The static storage was already removed. This could be caused by a
    # corrupted system." when a service's files were removed under a port of it.
    assert "removed" not in err and "corrupt" not in err, err
    # The next server under the name cleans what the last client left, and removes it all
    # when it stops with no client attached.
    again = start_server(service, domain)
    with Client(service) as client:
        assert client.evaluate(np.zeros((1, 9, 101), dtype=np.float32))["G"].shape == (1, 9)
    again.send_signal(signal.SIGTERM)
    again.wait(timeout=10)
    assert not files_of(service), files_of(service)


def test_no_server_is_a_clear_error_and_leaves_no_files():
    service = f"nobody-{os.getpid()}"
    with pytest.raises(ServerGone, match="no stepstone service"):
        Client(service)
    assert not files_of(service), files_of(service)


def test_a_client_that_finds_no_server_leaves_a_services_files_alone():
    # A client removes only what its own node left, never a service's files: polling for a
    # server that was starting, it had removed the files the server had just made. A file of
    # the prefix stands in for the starting server's.
    service = f"leave-{os.getpid()}"
    standin = pathlib.Path(f"/dev/shm/stepstone_{service}_standin.data")
    standin.write_bytes(b"a starting server's")
    try:
        with pytest.raises(ServerGone, match="no stepstone service"):
            Client(service)
        assert standin in files_of(service), files_of(service)
    finally:
        remove_files(service)


def test_a_killed_client_leaves_nothing_behind(server):
    service, _, _ = server
    code = f"import sys; sys.path.insert(0, {str(ROOT / 'python')!r}); from stepstone_client import Client; c = Client({service!r}); print('up', flush=True); import time; time.sleep(60)"
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "up"
    pid = child.pid
    child.kill()
    child.wait()
    # The dead client's node is Dead until the server cleans it (within about a second).
    import iceoryx2 as iox2

    config = iox2.config.default()
    config.global_cfg.prefix = iox2.FileName.new(f"stepstone_{service}_")

    def dead_nodes():
        return [n for n in iox2.Node.list(iox2.ServiceType.Ipc, config) if isinstance(n, iox2.NodeState.Dead)]

    deadline = time.monotonic() + 10
    while dead_nodes() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not dead_nodes(), "the dead client's resources were not cleaned"
    # And the server still serves.
    with Client(service) as client:
        assert client.evaluate(np.zeros((1, 9, 101), dtype=np.float32))["G"].shape == (1, 9)


def test_an_incompatible_client_gets_a_version_error(server, monkeypatch):
    import stepstone_client

    service, _, _ = server
    with Client(service) as client:
        monkeypatch.setattr(stepstone_client, "VERSION", 99)
        # Whichever side notices first (the server's rejection or the client's own check of
        # the answer's version), the error names the version mismatch.
        with pytest.raises(stepstone_client.StepstoneError, match="version mismatch"):
            client.evaluate(np.zeros((1, client.agents, client.weights_per_agent), dtype=np.float32))


def test_scorer_answers_as_stepstone_score_does():
    """`Scorer` keeps one `stepstone score --lines` open: each answer is what `stepstone score`
    prints for the case alone; a bad case raises `CaseRejected` naming the field, and the
    cases after it are still answered."""
    binary = stepstone_binary()

    def alone(case):
        out = subprocess.run([binary, "score"], input=json.dumps(case), capture_output=True, text=True, check=True)
        return json.loads(out.stdout)

    toy = {"pois": [[0, 0, 6]], "trajectory": [[[2, 0], [50, 50], [60, 50], [70, 50]]], "coupling": 3}
    traj = np.random.default_rng(1).uniform(0, 6, size=(5, 4, 2)).astype(np.float32)
    mixed = {"pois": [[3, 3, 2], [1, 4, 5]], "trajectory": traj.tolist(), "requirements": [1, 1],
             "rover_types": [0, 1, 0, 1], "time_aggregation": "sum"}
    with Scorer(binary) as scorer:
        assert scorer.score(**toy) == alone(toy)
        assert scorer.score(np.array(toy["pois"]), np.array(toy["trajectory"]), coupling=3) == alone(toy)
        with pytest.raises(CaseRejected, match="rover_types"):
            scorer.score(pois=[[0, 0, 6]], trajectory=traj, requirements=[1, 1])
        with pytest.raises(CaseRejected, match="not valid JSON"):
            scorer.score(pois=[[0, 0, float("nan")]], trajectory=traj, coupling=2)
        with pytest.raises(CaseRejected, match="pois"):
            scorer.score(pois=[[0, 0]], trajectory=traj, coupling=2)
        got = scorer.score(**mixed)
        assert got == alone(mixed)
        assert len(got["rewards"]) == 4


def test_scorer_says_when_stepstone_is_gone():
    with pytest.raises(ServerGone, match="cannot start"):
        Scorer("/nonexistent/stepstone")
    scorer = Scorer(stepstone_binary())
    scorer._proc.kill()
    scorer._proc.wait()
    with pytest.raises(ServerGone, match="exited"):
        scorer.score(pois=[[0, 0, 6]], trajectory=[[[1, 0]]], coupling=1)
    scorer.close()
