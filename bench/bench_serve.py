"""Policy-server load benchmark: N concurrent clients on loopback, batched vs served one at a time.

Serves one checkpoint (default: the tiny random demo model, built in a temp dir) with ``spatialvla-serve``'s
:class:`~spatialvla.serve.server.PolicyServer` on a thread of this process, then runs the same N client
threads (each its own websocket connection, closed loop: send, wait for the chunk, send again; every
client a different image and prompt, with sensor depth) twice in the same run:

* ``batched``: ``--max-batch`` / ``--max-wait-ms`` dynamic batching;
* ``one_at_a_time``: the same server with ``max_batch=1`` (each request its own model call).

Prints one JSON object: per mode ``p50_ms`` / ``p99_ms`` / ``mean_ms`` (client round trip), ``chunks_per_s``
(all clients together), ``batch_sizes`` (model-call batch size -> replies answered from such a call, from
``server_timing``), ``mean_batch_size``, ``seconds``; ``speedup_chunks_per_s`` (batched / one at a time)
and ``p50_ratio``; ``identical_actions`` (every batched chunk equals the one-at-a-time chunk of the same
request).

    python -m spatialvla.bench.bench_serve [--checkpoint DIR] [--clients 8] [--requests 10]
        [--max-batch 8] [--max-wait-ms 5] [--threads 1] [--device cpu]
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

PROMPTS = (
    "put the red cube on the plate",
    "open the drawer",
    "pick up the blue block and place it in the bowl",
)


def make_requests(clients: int, requests: int, size: int, unnorm_key: str | None) -> list[list[dict]]:
    """``[client][request]`` observation dicts: shifted random images (size x size x 3 uint8), one of three
    prompts, a depth ramp (size x size float32 metres)."""
    from spatialvla.serve.client import make_observation

    rng = np.random.default_rng(0)
    base = (rng.random((size, size, 3)) * 255).astype(np.uint8)
    out = []
    for c in range(clients):
        row = []
        for r in range(requests):
            image = np.ascontiguousarray(np.roll(base, 7 * c + 3 * r, axis=1))
            depth = np.linspace(0.4, 1.5 + 0.05 * c, size * size, dtype=np.float32).reshape(size, size)
            row.append(make_observation(image, PROMPTS[(c + r) % 3], depth, None, unnorm_key))
        out.append(row)
    return out


def run_clients(url: str, requests: list[list[dict]]) -> dict:
    """All clients at once (one thread + connection each, closed loop); latency / throughput / batches."""
    from spatialvla.serve.client import PolicyClient

    n = len(requests)
    clients = [PolicyClient(url, timeout=600) for _ in range(n)]
    for c, reqs in zip(clients, requests):  # warm-up: connection, first model call
        c.infer(reqs[0])
    barrier = threading.Barrier(n + 1)
    latencies: list[list[float]] = [[] for _ in range(n)]
    replies: list[list[dict]] = [[] for _ in range(n)]

    def client(i: int) -> None:
        barrier.wait()
        for obs in requests[i]:
            t0 = time.perf_counter()
            replies[i].append(clients[i].infer(obs))
            latencies[i].append((time.perf_counter() - t0) * 1e3)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    barrier.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    seconds = time.perf_counter() - t0
    for c in clients:
        c.close()
    lat = np.concatenate([np.asarray(x) for x in latencies])
    sizes = Counter(int(r["server_timing"]["batch_size"]) for rs in replies for r in rs)
    return {
        "p50_ms": round(float(np.percentile(lat, 50)), 2),
        "p99_ms": round(float(np.percentile(lat, 99)), 2),
        "mean_ms": round(float(lat.mean()), 2),
        "chunks_per_s": round(lat.size / seconds, 2),
        "batch_sizes": {str(k): v for k, v in sorted(sizes.items())},
        "mean_batch_size": round(sum(k * v for k, v in sizes.items()) / max(1, sum(sizes.values())), 2),
        "seconds": round(seconds, 3),
        "_actions": [[r["actions"] for r in rs] for rs in replies],
    }


def serve_and_run(engine, requests, max_batch: int, max_wait_ms: float) -> dict:
    """Start a server on a free loopback port, run the clients, stop it."""
    from spatialvla.serve.server import PolicyServer

    server = PolicyServer(
        engine, port=0, max_batch=max_batch, max_wait_ms=max_wait_ms, max_clients=len(requests) + 4
    )
    with server.start_in_thread() as running:
        return run_clients(running.url, requests)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None, help="checkpoint folder (default: tiny random demo model)")
    p.add_argument("--clients", type=int, default=8, help="concurrent clients")
    p.add_argument("--requests", type=int, default=10, help="requests per client (after one warm-up)")
    p.add_argument("--max-batch", type=int, default=8)
    p.add_argument("--max-wait-ms", type=float, default=5.0)
    p.add_argument("--image-size", type=int, default=None, help="request image side (default: model input)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default="float32", choices=("float32", "bfloat16", "float16"))
    args = p.parse_args(argv)
    if args.clients < 1 or args.requests < 1:
        p.error("--clients and --requests must be >= 1")
    return args


def main(argv=None) -> dict:
    import torch

    from spatialvla.serve.engine import PolicyEngine

    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        if args.checkpoint is None:
            from spatialvla.examples.random_model_demo import build_and_save

            folder, name = build_and_save(Path(tmp) / "tiny"), "tiny random demo model"
        else:
            folder, name = Path(args.checkpoint), str(args.checkpoint)
        engine = PolicyEngine.from_checkpoint(folder, device=args.device, dtype=args.dtype)
    size = args.image_size or int(engine.processor.image_size)
    key = engine.default_unnorm_key or engine.unnorm_keys[0]
    requests = make_requests(args.clients, args.requests, size, key)
    batched = serve_and_run(engine, requests, args.max_batch, args.max_wait_ms)
    single = serve_and_run(engine, requests, 1, 0.0)
    identical = all(
        np.array_equal(a, b)
        for ra, rb in zip(batched.pop("_actions"), single.pop("_actions"))
        for a, b in zip(ra, rb)
    )
    result = {
        "checkpoint": name,
        "device": str(engine.device),
        "dtype": args.dtype,
        "torch_threads": args.threads,
        "cpu": platform.processor() or platform.machine(),
        "clients": args.clients,
        "requests_per_client": args.requests,
        "image_size": size,
        "max_batch": args.max_batch,
        "max_wait_ms": args.max_wait_ms,
        "batched": batched,
        "one_at_a_time": single,
        "speedup_chunks_per_s": round(batched["chunks_per_s"] / single["chunks_per_s"], 3),
        "p50_ratio": round(batched["p50_ms"] / single["p50_ms"], 3),
        "identical_actions": bool(identical),
    }
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
