"""Policy-server load benchmark: N closed-loop clients against ``spatialvla-serve``, alone and beside a
CPU-bound neighbour process, for several server settings (torch threads, batching).

Every setting is the real ``spatialvla-serve`` command in its own subprocess on a free loopback port
(``default``: no flags; ``threads=1``: ``--threads 1``; ``threads=1,max_batch=1``: ``--threads 1
--max-batch 1``; ...), all of them up at once. N client threads of this process (each its own websocket
connection, closed loop: send, wait for the chunk, send again; each client its own image and prompt, with
sensor depth) run against each server in turn, ``--rounds`` times (the settings interleaved, in reverse
order every other round, so a background load that drifts hits them alike), under two loads:

* ``alone``: nothing else started by the benchmark (other processes of the machine still run: see
  ``loadavg_1min``);
* ``neighbour``: beside a second process running a ``torch`` matmul loop on ``--neighbour-threads``
  threads (default: one per core, torch's own default), i.e. another program using the CPU.

Then each server gets SIGTERM while the N clients keep sending, and the time until the process has
exited is measured.

Prints one JSON object: per setting and load, over all rounds, ``p50_ms`` / ``p95_ms`` / ``max_ms`` /
``mean_ms`` (client round trip), ``chunks_per_s`` (all clients together), ``over_1s`` (requests slower
than 1 s), ``requests`` (a run stops sending after ``--run-limit-s``; a client stops after a reply slower
than ``--timeout-s``, counted as that long in the latencies and in ``timeouts``), ``batch_sizes``
(model-call batch size -> replies answered from such a call), ``rounds_p50_ms``, ``loadavg_1min``; per
setting ``sigterm_exit_s`` and the server's shutdown log lines; ``summary`` per load: the best setting by
p50, ``default_vs_best_p50`` and the two checks ``default_within_1_5x_of_best`` /
``default_no_request_over_1s``; ``identical_actions`` (every setting returned the same chunks for the
same requests).

    python -m spatialvla.bench.bench_serve [--checkpoint DIR] [--clients 8] [--requests 6] [--rounds 4]
        [--settings default threads=1 threads=2] [--neighbour-threads N] [--quick]

Default settings: ``default``, ``threads=1``, one thread per core, ``threads=1,max_batch=1`` (no
batching). ``--quick``: 8 clients, 4 rounds x 2 requests, ``--run-limit-s 5 --timeout-s 2``, without the
no-batching setting (a couple of minutes on a 2-core machine).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import signal
import subprocess
import sys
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
REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "examples" / "metaworld_policy"
NEIGHBOUR = """
import sys, torch
torch.set_num_threads(int(sys.argv[1]))
a = torch.randn(384, 384)
b = a @ a
print("ready", flush=True)
while True:
    b = a @ a
"""


# ---------------------------------------------------------------------------------------------- requests
def make_requests(clients: int, requests: int, size: int, unnorm_key: str | None) -> list[list[dict]]:
    """``[client][request]`` observation dicts (the first of each client is its warm-up): shifted random
    images (size x size x 3 uint8), one of three prompts, a depth ramp (size x size float32 metres)."""
    from spatialvla.serve.protocol import make_observation

    rng = np.random.default_rng(0)
    base = (rng.random((size, size, 3)) * 255).astype(np.uint8)
    out = []
    for c in range(clients):
        row = []
        for r in range(requests + 1):
            image = np.ascontiguousarray(np.roll(base, 7 * c + 3 * r, axis=1))
            depth = np.linspace(0.4, 1.5 + 0.05 * c, size * size, dtype=np.float32).reshape(size, size)
            row.append(make_observation(image, PROMPTS[(c + r) % 3], depth, None, unnorm_key))
        out.append(row)
    return out


def run_clients(url: str, requests: list[list[dict]], limit_s: float, timeout_s: float) -> dict:
    """All clients at once (one thread + connection each, closed loop) after one warm-up request each;
    a client sends no new request after ``limit_s`` seconds, and stops after a reply that took over
    ``timeout_s`` (counted as ``timeout_s``, a lower bound). Latency / throughput / batch sizes."""
    from spatialvla.serve.client import PolicyClient

    n = len(requests)
    clients = [PolicyClient(url, timeout=600) for _ in range(n)]
    for c, reqs in zip(clients, requests):  # warm-up: all sent before any reply is read (one batch)
        c.send(reqs[0])
    for c in clients:
        c.receive()
    timeouts = [0]
    barrier = threading.Barrier(n + 1)
    latencies: list[list[float]] = [[] for _ in range(n)]
    replies: list[list[dict]] = [[] for _ in range(n)]
    deadline = [0.0]

    def client(i: int) -> None:
        barrier.wait()
        for obs in requests[i][1:]:
            if time.perf_counter() > deadline[0]:
                break
            t0 = time.perf_counter()
            clients[i].send(obs)
            try:
                replies[i].append(clients[i].receive(timeout=timeout_s))
            except TimeoutError:
                latencies[i].append(timeout_s * 1e3)
                timeouts[0] += 1
                break
            latencies[i].append((time.perf_counter() - t0) * 1e3)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    load = os.getloadavg()[0]
    deadline[0] = time.perf_counter() + limit_s
    barrier.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    seconds = time.perf_counter() - t0
    for c in clients:
        c.close()
    lat = np.concatenate([np.asarray(x, dtype=np.float64) for x in latencies])
    sizes = Counter(int(r["server_timing"]["batch_size"]) for rs in replies for r in rs)
    return {
        "p50_ms": round(float(np.percentile(lat, 50)), 1),
        "complete": bool(lat.size == n * (len(requests[0]) - 1) and not timeouts[0]),
        "timeouts": timeouts[0],
        "batch_sizes": {str(k): v for k, v in sorted(sizes.items())},
        "seconds": round(seconds, 3),
        "loadavg_1min": round(load, 2),
        "_latencies": lat,
        "_actions": [[r["actions"] for r in rs] for rs in replies],
    }


# ---------------------------------------------------------------------------------------------- processes
def setting_flags(setting: str) -> list[str]:
    """``"default"`` -> []; ``"threads=1,max_batch=1"`` -> ``["--threads", "1", "--max-batch", "1"]``."""
    if setting == "default":
        return []
    flags = []
    for part in setting.split(","):
        name, sep, value = part.partition("=")
        if not sep or not name or not value:
            raise ValueError(f"a setting is 'default' or NAME=VALUE[,NAME=VALUE], got {setting!r}")
        flags += [f"--{name.strip().replace('_', '-')}", value.strip()]
    return flags


def start_server(
    checkpoint: Path, flags: list[str], log: Path, max_clients: int
) -> tuple[subprocess.Popen, str]:
    """``spatialvla-serve CHECKPOINT --port 0 FLAGS`` in a subprocess; returns it and its URL once listening."""
    cmd = [sys.executable, "-m", "spatialvla.serve.server", str(checkpoint), "--port", "0",
           "--max-clients", str(max_clients), *flags]  # fmt: skip
    with open(log, "w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        m = re.search(r"listening on (ws://\S+)", line)
        if m:
            return proc, m.group(1)
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise RuntimeError(f"spatialvla-serve {' '.join(flags)} did not start:\n{log.read_text()[-2000:]}")


def sigterm_under_load(proc: subprocess.Popen, url: str, requests: list[list[dict]], log: Path) -> dict:
    """SIGTERM while every client keeps sending; seconds until the process has exited, its status and its
    shutdown log lines."""
    from spatialvla.serve.client import PolicyClient

    stop = threading.Event()
    answered = [0]

    def client(reqs: list[dict]) -> None:
        try:
            c = PolicyClient(url, timeout=30)
            while not stop.is_set():
                for obs in reqs:
                    c.infer(obs)
                    answered[0] += 1
        except Exception:  # noqa: BLE001 - the server went away: expected here
            return

    threads = [threading.Thread(target=client, args=(r,), daemon=True) for r in requests]
    for t in threads:
        t.start()
    t_end = time.monotonic() + 5
    while answered[0] < len(requests) and time.monotonic() < t_end:  # requests are in flight
        time.sleep(0.01)
    t0 = time.perf_counter()
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    exit_s = time.perf_counter() - t0
    stop.set()
    for t in threads:
        t.join(5)
    lines = [
        ln.split(" INFO ", 1)[-1]
        for ln in log.read_text().splitlines()
        if "shutting down" in ln or "stopped in" in ln
    ]
    return {"sigterm_exit_s": round(exit_s, 3), "exit_status": proc.returncode, "shutdown_log": lines}


def start_neighbour(threads: int) -> subprocess.Popen:
    """A CPU-bound process: a torch matmul loop on ``threads`` threads (returns once it runs)."""
    proc = subprocess.Popen(
        [sys.executable, "-c", NEIGHBOUR, str(threads)], stdout=subprocess.PIPE, text=True
    )
    if proc.stdout.readline().strip() != "ready":
        proc.kill()
        raise RuntimeError("the neighbour process did not start")
    time.sleep(0.5)
    return proc


def stop_process(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


# ---------------------------------------------------------------------------------------------- main
def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None,
                   help="checkpoint folder (default: examples/metaworld_policy, else the tiny random demo model)")  # fmt: skip
    p.add_argument("--clients", type=int, default=8, help="concurrent clients")
    p.add_argument("--requests", type=int, default=6, help="requests per client and round (after a warm-up)")
    p.add_argument("--rounds", type=int, default=4,
                   help="rounds per load; each round runs every setting once, in turn")  # fmt: skip
    p.add_argument("--settings", nargs="+", default=None,
                   help="server settings: 'default' or NAME=VALUE[,NAME=VALUE] of spatialvla-serve options "
                   "(default: default threads=1 threads=<cores> threads=1,max_batch=1)")  # fmt: skip
    p.add_argument("--neighbour-threads", type=int, default=None,
                   help="threads of the CPU-bound neighbour (default: one per core)")  # fmt: skip
    p.add_argument("--no-neighbour", action="store_true", help="only the 'alone' runs")
    p.add_argument("--run-limit-s", type=float, default=30.0,
                   help="a run stops sending new requests after this many seconds")  # fmt: skip
    p.add_argument("--timeout-s", type=float, default=30.0,
                   help="a client stops after a reply slower than this (counted as this long)")  # fmt: skip
    p.add_argument("--quick", action="store_true",
                   help="8 clients, 4 rounds x 2 requests; settings default, threads=1, threads=<cores>")  # fmt: skip
    args = p.parse_args(argv)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    args.cores = cores
    if args.quick:
        args.clients, args.requests, args.rounds = 8, 2, 4
        args.run_limit_s, args.timeout_s = min(args.run_limit_s, 5.0), min(args.timeout_s, 2.0)
    if args.settings is None:
        args.settings = ["default", "threads=1", f"threads={cores}"]
        if not args.quick:
            args.settings.append("threads=1,max_batch=1")
        args.settings = list(dict.fromkeys(args.settings))
    if args.clients < 1 or args.requests < 1 or args.rounds < 1:
        p.error("--clients, --requests and --rounds must be >= 1")
    for s in args.settings:
        try:
            setting_flags(s)
        except ValueError as exc:
            p.error(str(exc))
    args.neighbour_threads = args.neighbour_threads or cores
    return args


def summarise(results: dict, load: str) -> dict:
    """Best setting by p50 for one load, and the default's two checks against it."""
    runs = {s: r[load] for s, r in results.items() if load in r}
    best = min(runs, key=lambda s: runs[s]["p50_ms"])
    out = {"best_setting": best, "best_p50_ms": runs[best]["p50_ms"]}
    if "default" in runs:
        d = runs["default"]
        ratio = d["p50_ms"] / runs[best]["p50_ms"]
        out.update(
            default_p50_ms=d["p50_ms"],
            default_max_ms=d["max_ms"],
            default_vs_best_p50=round(ratio, 3),
            default_within_1_5x_of_best=bool(ratio <= 1.5),
            default_no_request_over_1s=bool(d["over_1s"] == 0 and d["complete"]),
        )
    return out


def merge_runs(runs: list[dict]) -> dict:
    """One setting's rounds of one load merged: latency percentiles over every request of every round,
    chunks/s over the rounds' total time, batch sizes summed."""
    lat = np.concatenate([r.pop("_latencies") for r in runs])
    seconds = sum(r["seconds"] for r in runs)
    sizes: Counter[int] = Counter()
    timeouts = sum(r["timeouts"] for r in runs)
    for r in runs:
        sizes.update({int(k): v for k, v in r["batch_sizes"].items()})
    return {
        "p50_ms": round(float(np.percentile(lat, 50)), 1),
        "p95_ms": round(float(np.percentile(lat, 95)), 1),
        "max_ms": round(float(lat.max()), 1),
        "mean_ms": round(float(lat.mean()), 1),
        "chunks_per_s": round(lat.size / seconds, 2),
        "over_1s": int((lat > 1000).sum()),
        "requests": int(lat.size),
        "complete": all(r["complete"] for r in runs),
        "timeouts": timeouts,
        "batch_sizes": {str(k): v for k, v in sorted(sizes.items())},
        "seconds": round(seconds, 2),
        "rounds_p50_ms": [r["p50_ms"] for r in runs],
        "loadavg_1min": [r["loadavg_1min"] for r in runs],
    }


def main(argv=None) -> dict:
    args = parse_args(argv)
    from spatialvla.serve.client import PolicyClient

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if args.checkpoint is not None:
            checkpoint, name = Path(args.checkpoint), str(args.checkpoint)
        elif (SHIPPED / "config.json").is_file():
            checkpoint, name = SHIPPED, "examples/metaworld_policy"
        else:
            from spatialvla.examples.random_model_demo import build_and_save

            checkpoint, name = build_and_save(tmp / "tiny"), "tiny random demo model"
        servers: dict = {}  # setting -> (process, url, log, result dict)
        try:
            for i, setting in enumerate(args.settings):  # every server up at once (idle ones cost no CPU)
                log = tmp / f"server_{i}.log"
                t0 = time.perf_counter()
                proc, url = start_server(checkpoint, setting_flags(setting), log, 3 * args.clients)
                with PolicyClient(url) as c:
                    meta = c.metadata
                res = {"start_s": round(time.perf_counter() - t0, 1), "torch_threads": meta.get("torch_threads"),
                       "max_batch": meta.get("max_batch")}  # fmt: skip
                servers[setting] = (proc, url, log, res)
            size = int(meta["image_size"])
            key = meta["default_unnorm_key"] or meta["unnorm_keys"][0]
            requests = make_requests(args.clients, args.requests, size, key)
            loads = ["alone"] + ([] if args.no_neighbour else ["neighbour"])
            actions: dict = {}
            for load in loads:
                neighbour = start_neighbour(args.neighbour_threads) if load == "neighbour" else None
                try:
                    runs: dict = {s: [] for s in args.settings}
                    for r in range(args.rounds):  # settings interleaved: a drifting background load hits all
                        for setting in args.settings if r % 2 == 0 else args.settings[::-1]:
                            run = run_clients(servers[setting][1], requests, args.run_limit_s, args.timeout_s)
                            got = run.pop("_actions")
                            if load == "alone" and r == 0:
                                actions[setting] = got
                            runs[setting].append(run)
                    for setting in args.settings:
                        servers[setting][3][load] = merge_runs(runs[setting])
                finally:
                    if neighbour is not None:
                        stop_process(neighbour)
            for setting, (proc, url, log, res) in servers.items():
                res.update(sigterm_under_load(proc, url, requests, log))
                print(f"{setting}: {json.dumps(res)}", file=sys.stderr, flush=True)
        finally:
            for proc, *_ in servers.values():
                if proc.poll() is None:
                    stop_process(proc)
    results = {s: v[3] for s, v in servers.items()}
    first = next(iter(actions.values()))  # chunks of the first round alone, [client][request]
    pairs = [(u, v) for a in actions.values() for x, y in zip(a, first) for u, v in zip(x, y)]
    identical = all(np.array_equal(u, v) for u, v in pairs)
    result = {
        "checkpoint": name,
        "model": meta.get("model"),
        "device": meta.get("device"),
        "dtype": meta.get("dtype"),
        "cpu": platform.processor() or platform.machine(),
        "cores": args.cores,
        "clients": args.clients,
        "requests_per_client_per_round": args.requests,
        "rounds": args.rounds,
        "image_size": size,
        "neighbour": None if args.no_neighbour else f"torch matmul loop, {args.neighbour_threads} threads",
        "settings": results,
        "summary": {load: summarise(results, load) for load in loads},
        "identical_actions": bool(identical),
        "actions_compared": len(pairs),
    }
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
