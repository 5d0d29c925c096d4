"""spatialvla-serve over real loopback sockets: openpi's protocol, batching, errors, clients, MetaWorld.

The server under test is the real ``spatialvla-serve`` command in a subprocess (tiny random checkpoint,
API key, 1 MiB message limit), except the MetaWorld closed loop, which serves the shipped checkpoint from
a thread of this process. Reference chunks come from ``model.predict_action`` in this process.
"""

from __future__ import annotations

import asyncio
import http.client
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("websockets", reason="the [serve] extra is not installed")
pytest.importorskip("msgpack", reason="the [serve] extra is not installed")

import msgpack  # noqa: E402
from websockets.exceptions import ConnectionClosed, InvalidStatus  # noqa: E402
from websockets.sync.client import connect  # noqa: E402

from spatialvla.serve import codec  # noqa: E402
from spatialvla.serve.batcher import DynamicBatcher  # noqa: E402
from spatialvla.serve.client import PolicyClient, RemotePolicy, ServerError, make_observation  # noqa: E402

API_KEY = "test-secret"
MAX_MESSAGE_MB = 1
REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "examples" / "metaworld_policy"
RNG = np.random.default_rng(0)
BASE_IMAGE = (RNG.random((120, 160, 3)) * 255).astype(np.uint8)
K_120x160 = np.array([[150.0, 0.0, 80.0], [0.0, 150.0, 60.0], [0.0, 0.0, 1.0]], np.float32)


# ---------------------------------------------------------------------------------------------- fixtures
def _build_tiny_checkpoint(folder: Path) -> Path:
    """A tiny random checkpoint (no depth model) with two statistics keys; only ``demo_robot`` has a camera."""
    from spatialvla import SpatialVLAConfig, SpatialVLAForConditionalGeneration
    from spatialvla.examples import random_model_demo as demo
    from spatialvla.hub import save_hub_folder
    from spatialvla.tiny_tokenizer import build_tiny_processor
    from spatialvla.train.grids import gaussian_grids

    grids = gaussian_grids(demo.DEMO_GAUSSIANS, num_bins=demo.DEMO_NUM_BINS)
    other = {"action": {"q01": [-2.0] * 7, "q99": [4.0] * 7, "mask": [True] * 6 + [False]}}
    stats = {**demo.DEMO_STATISTICS, "robot_b": other}
    processor = build_tiny_processor(grids, stats, words=demo.DEMO_WORDS, intrinsic_config=demo.DEMO_CAMERA)
    config = SpatialVLAConfig.tiny(
        use_vision_zoe=False,
        base_vocab_size=len(processor.tokenizer) - grids.vocab_size,
        action_slot_sizes=tuple(b - a for a, b in grids.slot_ranges),
    )
    torch.manual_seed(0)
    model = SpatialVLAForConditionalGeneration(config).eval()
    with torch.no_grad():  # spread the random logits so different inputs give different chunks
        model.lm_head.weight.normal_(0.0, 0.5)
    return save_hub_folder(model, processor, folder, title="tiny serve test")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return _build_tiny_checkpoint(tmp_path_factory.mktemp("serve") / "tiny")


@pytest.fixture(scope="module")
def reference(checkpoint):
    """``reference(obs) -> (T, 7)``: ``predict_action`` in this process on one request's inputs."""
    from transformers import AutoModel, AutoProcessor

    processor = AutoProcessor.from_pretrained(str(checkpoint), trust_remote_code=True)
    model = AutoModel.from_pretrained(str(checkpoint), trust_remote_code=True, dtype=torch.float32).eval()

    def predict(obs: dict) -> np.ndarray:
        key = obs.get("unnorm_key")
        k = obs.get("observation/intrinsic")
        inputs = processor(
            images=[obs["observation/image"]],
            text=[obs["prompt"]],
            unnorm_key=key,
            depth=[obs["observation/depth"]],
            intrinsic=None if k is None else np.asarray(k, np.float32)[None],
        )
        with torch.no_grad():
            out = model.predict_action(**inputs, processor=processor, unnorm_key=key)
        return out.actions[0].numpy()

    return predict


def _rss_mb(pid: int) -> float:
    """Resident set size of process ``pid`` (Linux /proc), MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


@pytest.fixture(scope="module")
def server(checkpoint, tmp_path_factory):
    """The ``spatialvla-serve`` command in a subprocess: ``(url, process)``."""
    log = tmp_path_factory.mktemp("serve_log") / "server.log"
    cmd = [
        sys.executable, "-m", "spatialvla.serve.server", str(checkpoint), "--host", "127.0.0.1", "--port", "0",
        "--api-key", API_KEY, "--max-batch", "8", "--max-wait-ms", "100", "--max-message-mb", str(MAX_MESSAGE_MB),
        "--threads", "1", "--log-level", "WARNING",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with open(log, "w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, env=env)
    url = None
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and url is None:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            break
        m = re.search(r"listening on (ws://\S+)", line)
        url = m.group(1) if m else None
    if url is None:
        proc.kill()
        pytest.fail(f"spatialvla-serve did not start:\n{log.read_text()[-3000:]}")
    yield url, proc
    proc.terminate()
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
    assert proc.returncode == 0, log.read_text()[-3000:]  # SIGTERM: graceful shutdown


def _obs(i: int = 0, size=(120, 160), with_k: bool = False, key: str | None = None) -> dict:
    """Request ``i``: a shifted image, one of three prompts, a depth ramp; optionally intrinsics / key."""
    h, w = size
    image = np.ascontiguousarray(np.roll(BASE_IMAGE, 11 * i, axis=1)[:h, :w])
    depth = np.linspace(0.5, 2.0 + 0.1 * i, h * w, dtype=np.float32).reshape(h, w)
    prompt = [
        "put the red cube on the plate",
        "open the drawer",
        "pick up the blue block and place it in the bowl",
    ][i % 3]
    k = K_120x160 if (with_k or key == "robot_b") else None
    return make_observation(image, prompt, depth, k, key)


def _client(url: str) -> PolicyClient:
    return PolicyClient(url, api_key=API_KEY, timeout=60)


# ---------------------------------------------------------------------------------------------- codec
def test_codec_bytes_match_openpis_layout_and_refuse_unsafe_input():
    arr = np.arange(6, dtype=np.float32).reshape(2, 3)
    expected = (
        b"\x84\xc4\x0b__ndarray__\xc3\xc4\x04data\xc4\x18" + arr.tobytes()
        + b"\xc4\x05dtype\xa3<f4\xc4\x05shape\x92\x02\x03"
    )  # fmt: skip
    assert codec.packb(arr) == expected  # SERVER_PROTOCOL.md's measured bytes
    msg = {"a": arr, "u8": np.zeros((2, 2, 3), np.uint8), "s": np.float32(1.5), "b": np.bool_(True), "t": "x"}
    back = codec.unpackb(codec.packb(msg))
    for k in ("a", "u8"):
        assert back[k].dtype == msg[k].dtype and np.array_equal(back[k], msg[k])
    assert back["s"] == np.float32(1.5) and back["s"].dtype == np.float32 and back["t"] == "x"
    try:
        from openpi_client import msgpack_numpy
    except ImportError:
        pass
    else:
        assert codec.packb(msg) == msgpack_numpy.packb(msg)
        assert np.array_equal(msgpack_numpy.unpackb(codec.packb(msg))["a"], arr)
    bad = {
        "object dtype": msgpack.packb(
            {b"__ndarray__": True, b"data": b"12345678", b"dtype": "|O", b"shape": [1]}
        ),
        "complex": msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "<c8", b"shape": [1]}),
        "truncated": codec.packb(msg)[:-7],
        "length": msgpack.packb(
            {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "<f4", b"shape": [10**9, 10**9]}
        ),
        "ext": msgpack.packb(msgpack.ExtType(5, b"zz")),
        "deep": b"\x91" * 100_000,
        "int key": msgpack.packb({1: 2}),
    }
    for data in bad.values():
        with pytest.raises(codec.CodecError):
            codec.unpackb(data)
    with pytest.raises(codec.CodecError, match=r"dtype '\|O'.*not allowed"):
        codec.unpackb(bad["object dtype"])
    with pytest.raises(codec.CodecError, match="truncated"):
        codec.unpackb(bad["truncated"])
    with pytest.raises(codec.CodecError, match="object"):
        codec.packb(np.array([object()]))


# ---------------------------------------------------------------------------------------------- batcher
def test_batcher_gathers_batches_and_applies_back_pressure():
    seen: list[int] = []
    queued: list[int] = []

    def slow_double(xs):
        seen.append(len(xs))
        time.sleep(0.05)
        return [2 * x for x in xs]

    async def main():
        b = DynamicBatcher(slow_double, max_batch=3, max_wait_ms=30, max_queue=2)
        await b.start()
        tasks = [asyncio.create_task(b.submit(i)) for i in range(8)]
        while not all(t.done() for t in tasks):
            queued.append(b.queued)
            await asyncio.sleep(0.002)
        await b.stop()
        return [t.result()[0] for t in tasks]

    assert asyncio.run(main()) == [2 * i for i in range(8)]
    assert max(queued) <= 2  # bounded queue: the other submitters waited (back-pressure)
    assert max(seen) == 3 and sum(seen) == 8  # batches of up to max_batch
    with pytest.raises(ValueError, match="max_batch must be >= 1"):
        DynamicBatcher(slow_double, max_batch=0)


# ---------------------------------------------------------------------------------------------- server
def test_healthz_api_key_and_metadata(server):
    url, _ = server
    host, port = url.removeprefix("ws://").rsplit(":", 1)
    conn = http.client.HTTPConnection(host, int(port), timeout=10)
    conn.request("GET", "/healthz")
    resp = conn.getresponse()
    assert (resp.status, resp.read()) == (200, b"OK\n")
    for headers in (None, {"Authorization": "Api-Key wrong"}, {"Authorization": f"Basic {API_KEY}"}):
        with pytest.raises(InvalidStatus) as info:
            connect(url, additional_headers=headers, open_timeout=10)
        assert info.value.response.status_code == 401
        assert b"API key" in info.value.response.body
    for headers in ({"Authorization": f"Api-Key {API_KEY}"}, {"Authorization": f"Bearer {API_KEY}"}):
        with connect(url, additional_headers=headers, open_timeout=10, max_size=None) as ws:
            meta = codec.unpackb(ws.recv(timeout=10))
    assert meta["action_chunk_size"] == 4 and meta["action_dim"] == 7
    assert meta["unnorm_keys"] == ["demo_robot", "robot_b"] and meta["default_unnorm_key"] is None
    assert meta["required_keys"] == ["observation/image", "prompt", "observation/depth", "unnorm_key"]
    assert meta["image_size"] == 224 and meta["depth_required"] is True and meta["api_key_required"] is True


@pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")
def test_openpi_client_gets_predict_action_chunks(server, reference):
    pytest.importorskip(
        "openpi_client", reason="openpi-client is not installed (pip install --no-deps openpi-client)"
    )
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    url, _ = server
    policy = WebsocketClientPolicy(host=url, api_key=API_KEY)
    assert policy.get_server_metadata()["action_chunk_size"] == 4
    for i, key in enumerate(["demo_robot", "robot_b", "demo_robot"]):
        obs = _obs(i, key=key, with_k=i == 2)
        obs["observation/wrist_image"] = BASE_IMAGE  # an openpi extra: ignored
        reply = policy.infer(obs)
        assert reply["actions"].shape == (4, 7) and reply["actions"].dtype == np.float32
        np.testing.assert_array_equal(reply["actions"], reference(obs))
        assert reply["server_timing"]["infer_ms"] > 0 and reply["policy_timing"]["infer_ms"] > 0
        assert ("prev_total_ms" in reply["server_timing"]) == (i > 0)
    with pytest.raises(
        RuntimeError, match=r"unknown unnorm_key 'robot_c'; valid keys: \['demo_robot', 'robot_b'\]"
    ):
        policy.infer(_obs(0, key="robot_c"))
    # the robot-side helper over openpi's client: the chunk queue executes predict_action's chunk
    from spatialvla.serve.client import connect_openpi

    remote = RemotePolicy(connect_openpi(url, api_key=API_KEY), unnorm_key="robot_b")
    obs = _obs(4, key="robot_b")
    chunk = reference(obs)
    for t in range(4):
        action = remote.select_action(
            obs["observation/image"], obs["prompt"], obs["observation/depth"], K_120x160
        )
        np.testing.assert_array_equal(action, chunk[t])
    assert remote.requests == 1
    remote.close()


def test_eight_concurrent_clients_form_batches_and_get_their_single_answers(server, reference):
    url, _ = server
    n = 8
    # mixed prompts (lengths), image sizes and statistics keys; two without intrinsics (their own group)
    requests = [
        _obs(
            i,
            size=(120, 160) if i % 2 else (96, 128),
            with_k=i not in (0, 6),
            key=["demo_robot", "robot_b"][i % 2],
        )
        for i in range(n)
    ]
    clients = [_client(url) for _ in range(n)]
    singles = [c.infer(r) for c, r in zip(clients, requests)]  # one at a time
    assert all(s["server_timing"]["batch_size"] == 1 for s in singles)
    barrier = threading.Barrier(n)
    replies: list[list[dict]] = [[] for _ in range(n)]

    def run(i):
        for _ in range(3):
            barrier.wait()
            replies[i].append(clients[i].infer(requests[i]))

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    sizes = [r["server_timing"]["batch_size"] for rs in replies for r in rs]
    print("batch sizes seen by 8 concurrent clients:", sorted(sizes))
    assert len(sizes) == 3 * n and max(sizes) > 1
    assert set(sizes) <= {1, 2, 3, 4, 5, 6}  # requests without / with intrinsics never share a call
    for i in range(n):
        expected = reference(requests[i])
        np.testing.assert_array_equal(singles[i]["actions"], expected)
        for r in replies[i]:
            np.testing.assert_array_equal(r["actions"], expected)  # batched answer == single answer
    assert len({singles[i]["actions"].tobytes() for i in range(n)}) > 1  # the inputs really differ
    for c in clients:
        c.close()


def _bad_messages(good: dict) -> list[tuple[str, object, str]]:
    """(name, message, expected error text) of malformed / oversized / truncated / wrong-typed requests."""
    packed = codec.packb(good)
    arr = lambda dtype, shape, data: {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}  # noqa: E731
    with_ = lambda **kw: codec.packb({**good, **kw})  # noqa: E731
    img = good["observation/image"]
    return [
        ("garbage", b"\xc1\xc1\xc1 not msgpack", "malformed msgpack"),
        ("truncated", packed[: len(packed) // 2], "truncated"),
        ("trailing bytes", packed + b"\x00", "extra bytes"),
        ("text frame", "observation/image", "text frame"),
        ("list", codec.packb([1, 2, 3]), "must be a msgpack map"),
        ("no image", codec.packb({"prompt": "x"}), "missing key 'observation/image'"),
        ("float image", with_(**{"observation/image": img.astype(np.float32)}), "must be uint8"),
        (
            "CHW image",
            with_(**{"observation/image": np.ascontiguousarray(img.transpose(2, 0, 1))}),
            "channels-last",
        ),
        ("gray image", with_(**{"observation/image": img[..., 0].copy()}), "(H, W, 3)"),
        ("image is a str", with_(**{"observation/image": "abc"}), "numpy array"),
        (
            "lying shape",
            msgpack.packb({"observation/image": arr("|u1", [4000, 4000, 3], b"\0" * 30), "prompt": "x"}),
            "truncated or inconsistent",
        ),
        (
            "object array",
            msgpack.packb({"observation/image": arr("|O", [1], b"\0" * 8), "prompt": "x"}),
            "not allowed",
        ),
        (
            "bad dtype",
            msgpack.packb({"observation/image": arr("<q9", [1], b"\0"), "prompt": "x"}),
            "not a numpy dtype",
        ),
        ("prompt int", with_(prompt=7), "'prompt' must be a str"),
        ("no prompt", codec.packb({k: v for k, v in good.items() if k != "prompt"}), "missing key 'prompt'"),
        (
            "no depth",
            codec.packb({k: v for k, v in good.items() if k != "observation/depth"}),
            "no depth model",
        ),
        ("depth shape", with_(**{"observation/depth": np.ones((5, 5), np.float32)}), "like the image"),
        ("depth int", with_(**{"observation/depth": np.ones(img.shape[:2], np.int32)}), "float32"),
        ("intrinsic shape", with_(**{"observation/intrinsic": np.eye(4, dtype=np.float32)}), "(3, 3)"),
        ("intrinsic nan", with_(**{"observation/intrinsic": np.full((3, 3), np.nan, np.float32)}), "finite"),
        ("key typo", with_(unorm_key="demo_robot"), "did you mean 'unnorm_key'"),
        ("unknown key", with_(unnorm_key="robot_c"), "valid keys"),
        ("key int", with_(unnorm_key=3), "must be a str"),
        ("no camera", with_(unnorm_key="robot_b"), "no camera intrinsics"),
        (
            "state, no state input",
            with_(**{"observation/state": np.zeros(8, np.float32)}),
            "takes no robot state",
        ),
        ("unknown camera", with_(**{"observation/images/wrist": img}), "unknown camera 'wrist'"),
        ("ext type", msgpack.packb(msgpack.ExtType(1, b"x")), "extension"),
        ("deep", b"\x91" * 50_000 + b"\xc0", "nested too deeply"),
        ("oversized", b"\x00" * (MAX_MESSAGE_MB * (1 << 20) + 10_000), "1009"),
    ]


def _expect_error(url: str, message) -> str:
    """Send one message on a fresh connection; the server's error text (or close code 1009 for too big)."""
    with connect(
        url, additional_headers={"Authorization": f"Api-Key {API_KEY}"}, max_size=None, open_timeout=30
    ) as ws:
        ws.recv(timeout=30)  # metadata
        try:
            ws.send(message)
            reply = ws.recv(timeout=30)
        except ConnectionClosed as exc:
            assert exc.rcvd is not None, exc
            return f"closed {exc.rcvd.code}"
        assert isinstance(reply, str), "a bad request got a binary reply"
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=30)
        assert info.value.rcvd.code == 1011
        return reply


def test_thousand_bad_messages_get_errors_while_good_requests_keep_working(server, reference):
    url, proc = server
    good = _obs(3, key="demo_robot")
    expected = reference(good)
    bad = _bad_messages(good)
    for name, message, text in bad:  # each kind once, checking its message
        got = _expect_error(url, message)
        assert text in got, (name, got)
    rss0 = _rss_mb(proc.pid)
    n_threads, total = 4, 1000
    errors = [0] * n_threads
    good_ok = [0] * n_threads

    def flood(t):
        with _client(url) as ok:
            for j in range(t, total, n_threads):
                _, message, _ = bad[j % len(bad)]
                got = _expect_error(url, message)
                errors[t] += bool(got)
                if j % 40 < n_threads:  # a good request now and then, on a long-lived connection
                    np.testing.assert_array_equal(ok.infer(good)["actions"], expected)
                    good_ok[t] += 1

    t0 = time.perf_counter()
    threads = [threading.Thread(target=flood, args=(t,)) for t in range(n_threads)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(300)
    seconds = time.perf_counter() - t0
    rss1 = _rss_mb(proc.pid)
    print(f"{sum(errors)} bad messages answered with errors in {seconds:.1f} s; good requests: {sum(good_ok)}; "
          f"server RSS {rss0:.0f} -> {rss1:.0f} MiB")  # fmt: skip
    assert sum(errors) == total and sum(good_ok) >= 25
    assert proc.poll() is None
    assert rss1 - rss0 < 40, (rss0, rss1)
    with _client(url) as c:  # still serving
        np.testing.assert_array_equal(c.infer(good)["actions"], expected)


# ---------------------------------------------------------------------------------------------- clients
def test_policy_client_reports_errors_and_reconnects(server, reference):
    url, _ = server
    with _client(url) as c:
        with pytest.raises(ServerError, match="missing key 'prompt'") as info:
            c.infer({"observation/image": BASE_IMAGE})
        assert info.value.code == 1011
        obs = _obs(1, key="demo_robot")
        np.testing.assert_array_equal(c.infer(obs)["actions"], reference(obs))  # a fresh connection
    with pytest.raises(ValueError, match="ws://"):
        PolicyClient("http://127.0.0.1:1")


def test_remote_policy_chunk_queue_ensemble_and_prefetch(server):
    from spatialvla.policy import ensemble_actions

    url, _ = server
    frames = [_obs(t, key="demo_robot") for t in range(11)]

    def step(policy, t):
        o = frames[t]
        return policy.select_action(o["observation/image"], o["prompt"], o["observation/depth"])

    with _client(url) as ref_client:
        ref = RemotePolicy(ref_client, unnorm_key="demo_robot")
        chunks = [
            ref.request_chunk(o["observation/image"], o["prompt"], o["observation/depth"]) for o in frames
        ]
    T = 4
    # chunk queue: a chunk at steps 0, 4, 8, executed in order
    queue = RemotePolicy(_client(url), unnorm_key="demo_robot")
    for t in range(len(frames)):
        np.testing.assert_array_equal(step(queue, t), chunks[t - t % T][t % T])
    assert queue.requests == 3
    # temporal ensembling: a chunk every step, newest weighs most
    ens = RemotePolicy(_client(url), unnorm_key="demo_robot", ensemble_decay=0.8)
    for t in range(6):
        recent = list(range(max(0, t - T + 1), t + 1))
        current = [chunks[r][t - r] for r in recent]
        np.testing.assert_allclose(step(ens, t), ensemble_actions(current, 0.8), rtol=0, atol=1e-12)
    # prefetch: the next chunk is asked for while the current one executes; every executed action is the
    # one its chunk meant for that step (chunk of step r, entry t - r)
    pre = RemotePolicy(_client(url), unnorm_key="demo_robot", prefetch=True, prefetch_at=1)
    origins = []
    for t in range(len(frames)):
        action = step(pre, t)
        r, i = pre.last_origin
        origins.append((r, i))
        assert r + i == t and 0 <= r <= t
        np.testing.assert_array_equal(action, chunks[r][i])
        time.sleep(0.05)  # a control period
    # chunk of step 0 in full, then the chunk asked for at step 2 (1 action left) from its entry 2 on, ...
    assert origins == [(0, 0), (0, 1), (0, 2), (0, 3), (2, 2), (2, 3), (4, 2), (4, 3), (6, 2), (6, 3), (8, 2)]
    print(
        f"prefetch: {pre.requests} requests, {pre.stalls} stalls, waited {pre.wait_s * 1e3:.0f} ms in total"
    )
    with pytest.raises(ValueError, match="chunk queue only"):
        RemotePolicy(pre.client, prefetch=True, ensemble_decay=0.8)
    with pytest.raises(ValueError, match=r"prefetch_at must be in \[0, 3\]"):
        RemotePolicy(pre.client, prefetch=True, prefetch_at=4)
    for p in (queue, ens, pre):
        p.close()
    assert pre.requests == 6  # steps 0 (blocking), 2, 4, 6, 8, 10 (prefetched)


def test_engine_maps_processor_errors_to_the_request_that_caused_them(checkpoint, reference):
    """Value checks are the processor's: its error reaches only the refused request, as a RequestError
    with its message; the others share one model call."""
    from spatialvla.serve.engine import PolicyEngine
    from spatialvla.serve.protocol import RequestError

    engine = PolicyEngine.from_checkpoint(checkpoint)
    good = [_obs(i, with_k=True, key="demo_robot") for i in range(3)]
    bad = {**good[1], "observation/intrinsic": np.full((3, 3), np.nan, np.float32)}
    bad_skew = {**good[1], "observation/intrinsic": K_120x160 + np.float32([[0, 0, 0], [5, 0, 0], [0, 0, 0]])}
    requests = [
        engine.parse_request(o) for o in (good[0], bad, good[1], bad_skew, good[2])
    ]  # parsed: wire-level
    outcomes = engine.infer_batch(requests)
    for j in (1, 3):
        assert isinstance(outcomes[j].error, RequestError) and outcomes[j].actions is None
    assert "non-finite" in str(outcomes[1].error) and "K[1, 0] must be 0" in str(outcomes[3].error)
    for j, obs in ((0, good[0]), (2, good[1]), (4, good[2])):
        assert outcomes[j].error is None and outcomes[j].batch_size == 3
        np.testing.assert_array_equal(outcomes[j].actions, reference(obs))
    with pytest.raises(
        RequestError, match=r"unknown unnorm_key 'robot_c'; valid keys"
    ):  # the processor's words
        engine.parse_request({**good[0], "unnorm_key": "robot_c"})


def test_cli_refuses_bad_arguments(tmp_path):
    from spatialvla.serve.server import build_parser, server_from_args

    with pytest.raises(FileNotFoundError, match="not a checkpoint folder"):
        server_from_args(build_parser().parse_args([str(tmp_path)]))
    with pytest.raises(SystemExit):
        build_parser().parse_args([str(tmp_path), "--dtype", "float8"])


# ---------------------------------------------------------------------------------------------- MetaWorld
@pytest.mark.skipif(not (SHIPPED / "config.json").exists(), reason="no shipped policy in this checkout")
def test_metaworld_through_the_server_equals_in_process(tmp_path):
    os.environ.setdefault("MUJOCO_GL", "egl")
    pytest.importorskip("metaworld", reason="the [sim] extra is not installed")
    from spatialvla.serve.engine import PolicyEngine
    from spatialvla.serve.server import PolicyServer
    from spatialvla.serve.sim_client import build_parser as remote_parser
    from spatialvla.serve.sim_client import evaluate as remote_evaluate
    from spatialvla.sim.evaluate import build_parser, evaluate

    argv = ["--policy", str(SHIPPED), "--tasks", "window-open", "--episodes", "2", "--num-envs", "2",
            "--seed", "3", "--videos", "0", "--quiet"]  # fmt: skip
    local = evaluate(build_parser().parse_args(argv + ["--out", str(tmp_path / "local")]))
    engine = PolicyEngine.from_checkpoint(SHIPPED)
    with PolicyServer(engine, port=0, max_batch=4, max_wait_ms=50).start_in_thread() as running:
        remote = remote_evaluate(
            remote_parser().parse_args(argv + ["--out", str(tmp_path / "ws"), "--server", running.url])
        )
        sizes = running.server.batch_sizes
    a, b = local["tasks"]["window-open"], remote["tasks"]["window-open"]
    print("in-process:", a["episode_success"], a["episode_returns"], " server:", b["episode_success"],
          b["episode_returns"], " batch sizes:", dict(sizes))  # fmt: skip
    assert b["episode_success"] == a["episode_success"]
    assert b["episode_steps"] == a["episode_steps"] and b["episode_returns"] == a["episode_returns"]
    assert remote["model_calls"] == local["model_calls"] and max(sizes) == 2  # both envs in one call
