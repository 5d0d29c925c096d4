"""spatialvla-serve under load and at its edges: one model call at a time, SIGTERM, refused keys, and
``spatialvla-eval --server`` against a keyed server.

The server is the real ``spatialvla-serve`` command in a subprocess on loopback (the shipped MetaWorld
policy, an API key, default threads), driven by openpi's own client and by ours. Its last test stops it
with SIGTERM, so the tests of this file run in file order.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("websockets", reason="the [serve] extra is not installed")
pytest.importorskip("msgpack", reason="the [serve] extra is not installed")

from websockets.exceptions import InvalidStatus  # noqa: E402
from websockets.sync.client import connect  # noqa: E402

from spatialvla.serve.batcher import DynamicBatcher  # noqa: E402
from spatialvla.serve.client import PolicyClient, ServerAuthError, make_observation  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "examples" / "metaworld_policy"
API_KEY = "k3y-for-the-load-tests-7f3a"
WRONG_KEY = "not-the-key-91c2"
EVAL_ARGS = ["--policy", str(SHIPPED), "--tasks", "window-open", "--episodes", "1", "--num-envs", "1",
             "--max-steps", "6", "--seed", "1", "--videos", "0", "--quiet"]  # fmt: skip

pytestmark = pytest.mark.filterwarnings(  # openpi's client opens its connection without a context manager
    "ignore:connect\\(\\) must be used as a context manager:DeprecationWarning"
)
needs_shipped = pytest.mark.skipif(not (SHIPPED / "config.json").exists(), reason="no shipped policy")


# ---------------------------------------------------------------------------------------------- batcher
def test_batcher_runs_one_model_call_at_a_time_and_answers_everyone():
    """40 concurrent submitters: every model call runs alone on the worker thread (never two at once),
    every request gets its own answer, and batches form."""
    running, peak, lock = [0], [0], threading.Lock()
    threads_seen: set[int] = set()

    def infer(xs):
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
            threads_seen.add(threading.get_ident())
        time.sleep(0.02)
        with lock:
            running[0] -= 1
        return [x * x for x in xs]

    async def main():
        b = DynamicBatcher(infer, max_batch=8, max_wait_ms=5, max_queue=64)
        await b.start()
        results = await asyncio.gather(*(b.submit(i) for i in range(40)))
        await b.stop()
        return [r[0] for r in results], b

    answers, b = asyncio.run(main())
    assert answers == [i * i for i in range(40)]
    assert peak[0] == 1 and b.worker.peak_running == 1 and len(threads_seen) == 1
    assert max(b.batch_sizes) == 8 and sum(k * v for k, v in b.batch_sizes.items()) == 40


def test_batcher_stop_aborts_waiting_requests_without_waiting_for_the_running_call():
    """stop(timeout=0) with a 3 s call running: every waiter gets ConnectionAbortedError at once."""
    started = threading.Event()

    def slow(xs):
        started.set()
        time.sleep(3.0)
        return xs

    async def main():
        b = DynamicBatcher(slow, max_batch=2, max_wait_ms=0, max_queue=8)
        await b.start()
        tasks = [asyncio.create_task(b.submit(i)) for i in range(5)]
        while not started.is_set():
            await asyncio.sleep(0.005)
        t0 = time.perf_counter()
        ended = await b.stop(timeout=0)
        results = await asyncio.gather(*tasks, return_exceptions=True)
        return time.perf_counter() - t0, ended, results

    seconds, ended, results = asyncio.run(main())
    assert seconds < 0.5 and ended is False  # the call is abandoned on its daemon thread
    assert all(isinstance(r, ConnectionAbortedError) for r in results), results


def test_thread_settings_refuse_bad_values(tmp_path):
    from spatialvla.serve.engine import DEFAULT_TORCH_THREADS, set_torch_threads
    from spatialvla.serve.server import build_parser

    assert build_parser().parse_args([str(tmp_path)]).threads == DEFAULT_TORCH_THREADS == 1
    with pytest.raises(SystemExit):
        build_parser().parse_args([str(tmp_path), "--threads", "-2"])
    with pytest.raises(ValueError, match="threads must be >= 0"):
        set_torch_threads(-1)
    with pytest.raises(ValueError, match=r"wait_fraction must be in \[0, 1\]"):
        DynamicBatcher(lambda xs: xs, wait_fraction=2.0)


class _SlowEngine:
    """A minimal engine for PolicyServer: the first model call takes 1 s; every call's requests are
    recorded. (The server, not the model, is under test here.)"""

    name = "slow"

    def __init__(self) -> None:
        self.calls: list[list[int]] = []

    def metadata(self) -> dict:
        return {"model": self.name, "action_chunk_size": 1}

    def parse_request(self, obs) -> SimpleNamespace:
        return SimpleNamespace(i=int(obs["i"]), unnorm_key="k")

    def infer_batch(self, requests):
        from spatialvla.serve.engine import BatchOutcome

        self.calls.append([r.i for r in requests])
        if len(self.calls) == 1:
            time.sleep(1.0)
        return [BatchOutcome(np.full((1, 7), r.i, np.float32), None, 1.0, len(requests)) for r in requests]


def test_a_client_that_leaves_while_queued_is_dropped_from_the_batch():
    """Client 1 waits behind a 1 s model call and closes its connection: its request never reaches the
    model, its connection stops counting at once, the others are answered."""
    from spatialvla.serve.server import PolicyServer

    engine = _SlowEngine()
    with PolicyServer(engine, port=0, max_batch=8, max_wait_ms=0).start_in_thread() as running:
        server = running.server
        clients = [PolicyClient(running.url, timeout=30) for _ in range(3)]
        clients[0].send({"i": 0})  # the 1 s call
        deadline = time.monotonic() + 10
        while not engine.calls and time.monotonic() < deadline:
            time.sleep(0.005)
        clients[1].send({"i": 1})
        clients[2].send({"i": 2})
        time.sleep(0.1)
        clients[1].close()  # leaves while queued
        deadline = time.monotonic() + 10
        while server.connections > 2 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert server.connections == 2 and len(engine.calls) == 1  # gone before the call ended
        assert clients[0].receive()["actions"][0, 0] == 0
        assert clients[2].receive()["actions"][0, 0] == 2
        assert engine.calls == [[0], [2]] and server.stats["abandoned"] == 1
        for c in (clients[0], clients[2]):
            c.close()


# ---------------------------------------------------------------------------------------------- server
@pytest.fixture(scope="module")
def keyed_server(tmp_path_factory):
    """``spatialvla-serve SHIPPED --api-key KEY`` (default threads, INFO log) in a subprocess:
    ``(url, process, log path)``."""
    if not (SHIPPED / "config.json").exists():
        pytest.skip("no shipped policy in this checkout")
    log = tmp_path_factory.mktemp("serve_load") / "server.log"
    cmd = [sys.executable, "-m", "spatialvla.serve.server", str(SHIPPED), "--port", "0", "--api-key", API_KEY]
    env = {k: v for k, v in os.environ.items() if k != "SPATIALVLA_API_KEY"}
    with open(log, "w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, env=env)
    url, deadline = None, time.monotonic() + 180
    while url is None and time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            break
        m = re.search(r"listening on (ws://\S+)", line)
        url = m.group(1) if m else None
    if url is None:
        proc.kill()
        pytest.fail(f"spatialvla-serve did not start:\n{log.read_text()[-3000:]}")
    yield url, proc, log
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def _log_lines(log: Path, pattern: str, count: int, timeout: float = 10.0) -> list[str]:
    """The log's lines matching ``pattern`` once there are ``count`` of them (or after ``timeout`` s)."""
    deadline = time.monotonic() + timeout
    while True:
        lines = [ln for ln in log.read_text().splitlines() if re.search(pattern, ln)]
        if len(lines) >= count or time.monotonic() > deadline:
            return lines
        time.sleep(0.05)


def _observation(i: int, size: int) -> dict:
    rng = np.random.default_rng(i)
    image = (rng.random((size, size, 3)) * 255).astype(np.uint8)
    depth = np.linspace(0.5, 1.5, size * size, dtype=np.float32).reshape(size, size)
    return make_observation(image, "open the window", depth)


def test_refused_handshakes_get_401_and_are_logged_without_the_key(keyed_server):
    openpi = pytest.importorskip(
        "openpi_client.websocket_client_policy", reason="openpi-client is not installed"
    )
    url, proc, log = keyed_server
    with pytest.raises(InvalidStatus) as info:  # openpi's own client with a wrong key
        openpi.WebsocketClientPolicy(host=url, api_key=WRONG_KEY)
    assert info.value.response.status_code == 401
    with pytest.raises(InvalidStatus):
        connect(url, open_timeout=10)  # no key at all
    with pytest.raises(InvalidStatus):
        connect(url, additional_headers={"Authorization": f"Basic {WRONG_KEY}"}, open_timeout=10)
    with pytest.raises(InvalidStatus):  # a key without a scheme: its value must not reach the log either
        connect(url, additional_headers={"Authorization": WRONG_KEY}, open_timeout=10)
    with pytest.raises(ServerAuthError) as ours:  # our client: a PermissionError naming URL and status
        PolicyClient(url, api_key=WRONG_KEY)
    assert isinstance(ours.value, PermissionError) and ours.value.code == 401
    assert str(ours.value) == f"the server at {url} refused the API key (HTTP 401)"
    with pytest.raises(ServerAuthError, match=r"requires an API key \(HTTP 401\) and none was given"):
        PolicyClient(url)
    lines = _log_lines(log, "refused connection from", 6)
    reasons = [ln.split("refused connection from ", 1)[1] for ln in lines]
    assert len(reasons) == 6, log.read_text()[-2000:]
    assert all(re.match(r"127\.0\.0\.1:\d+: ", r) and r.endswith("(HTTP 401)") for r in reasons), reasons
    assert [r.split(": ", 1)[1] for r in reasons] == [
        "wrong API key (HTTP 401)",
        "no API key sent (HTTP 401)",
        "Authorization scheme 'Basic' is not 'Api-Key' or 'Bearer' (HTTP 401)",
        "an Authorization header that is not 'Api-Key <key>' or 'Bearer <key>' (HTTP 401)",
        "wrong API key (HTTP 401)",
        "no API key sent (HTTP 401)",
    ]
    text = log.read_text()
    assert WRONG_KEY not in text and API_KEY not in text
    # the right key still works, and the server runs the default thread count
    openpi_policy = openpi.WebsocketClientPolicy(host=url, api_key=API_KEY)
    meta = openpi_policy.get_server_metadata()
    assert meta["torch_threads"] == 1 and meta["api_key_required"] is True
    reply = openpi_policy.infer(_observation(0, int(meta["image_size"])))
    assert reply["actions"].shape == (meta["action_chunk_size"], 7)
    openpi_policy._ws.close()


@needs_shipped
def test_eval_server_with_a_wrong_key_is_one_error_line_and_status_2(keyed_server, tmp_path):
    """``spatialvla-eval --server URL --api-key WRONG``: ``spatialvla-eval: error: ...`` and status 2."""
    url, _, _ = keyed_server
    code = "import sys; from spatialvla.cli import eval_command; sys.exit(eval_command())"
    args = EVAL_ARGS + ["--out", str(tmp_path / "wrong"), "--server", url, "--api-key", WRONG_KEY]
    env = {k: v for k, v in os.environ.items() if k != "SPATIALVLA_API_KEY"}
    env.setdefault("MUJOCO_GL", "egl")
    res = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, timeout=300
    )
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2, res.stderr[-3000:]
    assert lines[-1] == f"spatialvla-eval: error: the server at {url} refused the API key (HTTP 401)"
    assert "Traceback" not in res.stderr and WRONG_KEY not in res.stderr + res.stdout
    assert not (tmp_path / "wrong" / "report.json").exists()


@needs_shipped
def test_eval_server_with_the_key_from_the_environment_runs_and_reports_the_server(
    keyed_server, tmp_path, monkeypatch
):
    """The key from ``$SPATIALVLA_API_KEY``; one short episode; report.json names the server (URL
    without credentials, its model and settings), never the key."""
    pytest.importorskip("metaworld", reason="the [sim] extra is not installed")
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    monkeypatch.setenv("SPATIALVLA_API_KEY", API_KEY)
    from spatialvla.serve.sim_client import main

    url, _, _ = keyed_server
    out = tmp_path / "ok"
    assert main(EVAL_ARGS + ["--out", str(out), "--server", url]) == 0
    text = (out / "report.json").read_text()
    report = json.loads(text)
    server = report["server"]
    assert server["url"] == url and server["api_key_sent"] is True
    meta = server["metadata"]
    assert meta["model"] == "metaworld_policy" and meta["server"] == "spatialvla-serve"
    assert meta["torch_threads"] == 1 and meta["device"] == "cpu" and meta["api_key_required"] is True
    chunk = meta["action_chunk_size"]
    steps = report["tasks"]["window-open"]["episode_steps"][0]
    assert server["requests"] == -(-steps // chunk) and server["mean_batch_size"] == 1.0
    assert API_KEY not in text


def test_report_url_drops_credentials_query_and_fragment():
    from spatialvla.serve.sim_client import public_url

    assert public_url("ws://user:secret@gpu-box:8000/policy?api_key=s#x") == "ws://gpu-box:8000/policy"
    assert public_url("wss://[::1]:9000") == "wss://[::1]:9000"
    assert public_url("ws://127.0.0.1:8000") == "ws://127.0.0.1:8000"


@needs_shipped
def test_sigterm_under_load_exits_within_1s_with_log_lines(keyed_server):
    """8 openpi clients sending; SIGTERM: the process is gone within 1 s, status 0, the shutdown logged,
    and every client sees its connection closed (no client hangs)."""
    openpi = pytest.importorskip(
        "openpi_client.websocket_client_policy", reason="openpi-client is not installed"
    )
    url, proc, log = keyed_server
    assert proc.poll() is None
    policies = [openpi.WebsocketClientPolicy(host=url, api_key=API_KEY) for _ in range(8)]
    size = int(policies[0].get_server_metadata()["image_size"])
    answered, ended = [0] * 8, [None] * 8

    def client(i: int) -> None:
        obs = _observation(i, size)
        try:
            while True:
                policies[i].infer(obs)
                answered[i] += 1
        except Exception as exc:  # noqa: BLE001 - the server went away
            ended[i] = type(exc).__name__

    threads = [threading.Thread(target=client, args=(i,), daemon=True) for i in range(8)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 120
    while sum(answered) < 16 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert sum(answered) >= 16
    t0 = time.perf_counter()
    proc.send_signal(signal.SIGTERM)
    proc.wait(30)
    seconds = time.perf_counter() - t0
    for t in threads:
        t.join(10)
    print(f"SIGTERM with 8 clients sending: exited in {seconds * 1e3:.0f} ms; answered {sum(answered)}")
    assert proc.returncode == 0 and seconds < 1.0, (proc.returncode, seconds)
    assert not any(t.is_alive() for t in threads) and all(ended), ended
    (down,) = _log_lines(log, r"SIGTERM received: shutting down \(\d+ connections open", 1)
    (stopped,) = _log_lines(log, r"spatialvla\.serve INFO stopped in \d+ ms", 1)
    assert down and stopped
