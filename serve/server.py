"""``spatialvla-serve``: a websocket policy server speaking openpi's protocol, with dynamic batching.

    spatialvla-serve CHECKPOINT_DIR --host 127.0.0.1 --port 8000 [--api-key KEY] [--max-batch 8] [--max-wait-ms 5]

Protocol (openpi's, so ``openpi_client.websocket_client_policy.WebsocketClientPolicy`` works unchanged):

- ``ws://host:port`` (any path); on connect the server sends one binary msgpack frame with the metadata
  (model, ``action_chunk_size``, ``action_dim``, ``unnorm_keys``, ``image_size``, the observation keys);
- then, per request, one binary msgpack-numpy map in (``observation/image`` (H, W, 3) uint8, ``prompt``
  str, optional ``observation/depth`` (H, W) float32 metres, ``observation/intrinsic`` (3, 3),
  ``unnorm_key`` str) and one out: ``{"actions": (T, 7) float32, "unnorm_key": str, "server_timing":
  {"infer_ms", "batch_size", "queue_ms", "total_ms", "prev_total_ms"}, "policy_timing": {"infer_ms"}}``;
- a bad request is answered with a text frame naming the problem, then the connection is closed with
  code 1011 (openpi's convention); a message over ``--max-message-mb`` is closed with 1009. Every other
  connection keeps being served;
- ``GET /healthz`` answers 200 ``OK``; with ``--api-key`` (or ``SPATIALVLA_API_KEY``) a websocket
  connection needs the header ``Authorization: Api-Key KEY`` (what openpi's client sends) or
  ``Bearer KEY``, else the handshake is refused with 401.

Concurrent requests are batched into one ``predict_action`` call on a worker thread (see
:mod:`spatialvla.serve.batcher`); the model is batch-invariant, so a client gets the chunk it would get
alone. No pickle anywhere (:mod:`spatialvla.serve.codec`).
"""

from __future__ import annotations

import argparse
import asyncio
import hmac
import http
import logging
import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence

from .batcher import DynamicBatcher
from .codec import CodecError, packb, unpackb
from .engine import PolicyEngine
from .protocol import ObservationKeys, RequestError

__all__ = ["PolicyServer", "RunningServer", "build_parser", "main", "DEFAULT_PORT"]

logger = logging.getLogger("spatialvla.serve")

DEFAULT_PORT = 8000
MIB = 1 << 20
_LOOPBACK = {"127.0.0.1", "localhost", "::1"}


def _reason(text: str, limit: int = 120) -> str:
    """A websocket close reason (at most 123 UTF-8 bytes)."""
    data = text.encode("utf-8")[:limit]
    return data.decode("utf-8", errors="ignore")


def _auth_ok(headers, api_key: str) -> bool:
    """True when the handshake carries ``Authorization: Api-Key KEY`` / ``Bearer KEY`` or ``X-Api-Key: KEY``."""
    sent = []
    auth = headers.get("Authorization")
    if auth:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() in ("api-key", "bearer"):
            sent.append(value.strip())
    if headers.get("X-Api-Key"):
        sent.append(headers.get("X-Api-Key").strip())
    expected = api_key.encode()
    return any(hmac.compare_digest(v.encode(), expected) for v in sent)


class PolicyServer:
    """Serves a :class:`PolicyEngine` over websockets (openpi's protocol) with dynamic batching.

    Args:
        engine: validates requests and runs the model.
        host / port: bind address (``127.0.0.1`` by default; port 0 picks a free port).
        api_key: shared secret checked at connect (None: no check).
        max_batch / max_wait_ms: batching limits (see :class:`DynamicBatcher`).
        max_queue: requests waiting for a batch before ``recv`` of more is paused (back-pressure).
        max_message_bytes: largest accepted request message; larger ones are closed with 1009.
        max_clients: open websocket connections accepted at once (more get HTTP 503 at the handshake).
    """

    def __init__(
        self,
        engine: PolicyEngine,
        *,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        api_key: str | None = None,
        max_batch: int = 8,
        max_wait_ms: float = 5.0,
        max_queue: int = 64,
        max_message_bytes: int = 16 * MIB,
        max_clients: int = 64,
    ) -> None:
        if int(max_message_bytes) < 1024:
            raise ValueError(f"max_message_bytes must be >= 1024, got {max_message_bytes}")
        if int(max_clients) < 1:
            raise ValueError(f"max_clients must be >= 1, got {max_clients}")
        self.engine = engine
        self.host, self.port = host, int(port)
        self.api_key = api_key or None
        self.max_message_bytes, self.max_clients = int(max_message_bytes), int(max_clients)
        self.connections = 0
        self.batcher = DynamicBatcher(
            engine.infer_batch, max_batch, max_wait_ms, max_queue, senders=lambda: self.connections
        )
        self.metadata = {
            **engine.metadata(),
            "max_batch": self.batcher.max_batch,
            "max_wait_ms": self.batcher.max_wait_s * 1e3,
            "max_message_bytes": self.max_message_bytes,
            "api_key_required": self.api_key is not None,
        }
        self._metadata_frame = packb(self.metadata)
        self.stats: Counter[str] = Counter()  # requests, errors, connections, rejected
        self.batch_sizes: Counter[int] = Counter()  # model-call batch size -> replies answered from one

    # ------------------------------------------------------------------ HTTP side
    def _process_request(self, connection, request):
        """websockets ``process_request``: /healthz, client limit and the API key, before the upgrade."""
        if request.path.split("?")[0] == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.api_key is not None and not _auth_ok(request.headers, self.api_key):
            self.stats["rejected"] += 1
            return connection.respond(
                http.HTTPStatus.UNAUTHORIZED,
                "missing or wrong API key: send the header 'Authorization: Api-Key <key>'\n",
            )
        if self.connections >= self.max_clients:
            self.stats["rejected"] += 1
            return connection.respond(
                http.HTTPStatus.SERVICE_UNAVAILABLE, f"server full: {self.max_clients} clients connected\n"
            )
        return None

    # ------------------------------------------------------------------ websocket side
    async def _handler(self, ws) -> None:
        """One connection: metadata frame, then request -> reply until the client leaves or errs."""
        import websockets

        self.connections += 1
        self.stats["connections"] += 1
        prev_total_ms = None
        try:
            await ws.send(self._metadata_frame)
            while True:
                message = await ws.recv()
                t0 = time.perf_counter()
                try:
                    reply = await self._answer(message, prev_total_ms)
                except (CodecError, RequestError) as exc:
                    await self._fail(ws, f"invalid request: {exc}")
                    return
                except Exception as exc:  # a model / processor failure: report it, keep the server up
                    logger.exception("inference failed")
                    await self._fail(ws, f"inference failed: {type(exc).__name__}: {exc}")
                    return
                await ws.send(packb(reply))
                prev_total_ms = (time.perf_counter() - t0) * 1e3
        except websockets.ConnectionClosed:
            pass
        finally:
            self.connections -= 1

    async def _answer(self, message, prev_total_ms: float | None) -> dict:
        """Decode, validate, batch, infer: the reply dict for one request message."""
        t0 = time.perf_counter()
        self.stats["requests"] += 1
        if isinstance(message, str):
            raise RequestError("expected a binary msgpack frame, got a text frame")
        request = self.engine.parse_request(unpackb(message))
        outcome, queue_ms = await self.batcher.submit(request)
        if outcome.error is not None:
            err = outcome.error
            raise RequestError(str(err)) if isinstance(err, (ValueError, TypeError)) else err
        self.batch_sizes[outcome.batch_size] += 1
        timing = {
            "infer_ms": outcome.infer_ms,
            "batch_size": outcome.batch_size,
            "queue_ms": queue_ms,
            "total_ms": (time.perf_counter() - t0) * 1e3,
        }
        if prev_total_ms is not None:
            timing["prev_total_ms"] = prev_total_ms
        return {
            "actions": outcome.actions,
            "unnorm_key": request.unnorm_key,
            "server_timing": timing,
            "policy_timing": {"infer_ms": outcome.infer_ms},
        }

    async def _fail(self, ws, text: str) -> None:
        """openpi's error convention: a text frame with the message, then close 1011."""
        self.stats["errors"] += 1
        logger.info("request from %s refused: %s", getattr(ws, "remote_address", "?"), text)
        await ws.send(text)
        await ws.close(code=1011, reason=_reason(text))

    # ------------------------------------------------------------------ running
    async def serve(self, on_ready: Callable[[int], None] | None = None, stop: asyncio.Event | None = None):
        """Serve until ``stop`` is set (forever without one); ``on_ready(port)`` once listening."""
        from websockets.asyncio.server import serve

        await self.batcher.start()
        try:
            async with serve(
                self._handler,
                self.host,
                self.port,
                compression=None,  # no permessage-deflate: no decompression bombs, no CPU spent on it
                max_size=self.max_message_bytes,
                max_queue=2,  # frames buffered per connection before reading pauses (memory bound)
                process_request=self._process_request,
            ) as server:
                self.port = server.sockets[0].getsockname()[1]
                if on_ready is not None:
                    on_ready(self.port)
                await (stop.wait() if stop is not None else asyncio.Future())
        finally:
            await self.batcher.stop()

    def start_in_thread(self, timeout: float = 60.0) -> RunningServer:
        """Serve on a background thread (its own event loop); returns once listening."""
        return RunningServer(self, timeout)


class RunningServer:
    """A :class:`PolicyServer` running on a daemon thread: ``url``, ``port``, ``stop()``; a context manager."""

    def __init__(self, server: PolicyServer, timeout: float = 60.0) -> None:
        self.server = server
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="spatialvla-serve", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout) or self._error is not None:
            raise RuntimeError(f"the policy server did not start: {self._error!r}")

    def _main(self) -> None:
        async def run():
            self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
            await self.server.serve(on_ready=lambda port: self._ready.set(), stop=self._stop)

        try:
            asyncio.run(run())
        except BaseException as exc:  # noqa: BLE001 - reported to the starting thread
            self._error = exc
            self._ready.set()

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def url(self) -> str:
        host = self.server.host if self.server.host not in ("0.0.0.0", "::") else "127.0.0.1"
        return f"ws://{host}:{self.port}"

    def stop(self, timeout: float = 30.0) -> None:
        """Close every connection, stop the worker thread and join."""
        if self._loop is not None and self._stop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout)

    def __enter__(self) -> RunningServer:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


# ---------------------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="spatialvla-serve", description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="checkpoint folder (Hub layout, loaded with trust_remote_code)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="port (0: any free port)")
    p.add_argument("--api-key", default=os.environ.get("SPATIALVLA_API_KEY"),
                   help="shared secret checked at connect (default: $SPATIALVLA_API_KEY)")  # fmt: skip
    p.add_argument("--max-batch", type=int, default=8, help="most requests per model call")
    p.add_argument("--max-wait-ms", type=float, default=5.0, help="wait for more requests after the first")
    p.add_argument("--max-queue", type=int, default=64, help="queued requests before back-pressure")
    p.add_argument("--max-message-mb", type=float, default=16.0, help="largest request message (MiB)")
    p.add_argument("--max-clients", type=int, default=64, help="open connections accepted at once")
    p.add_argument("--unnorm-key", default=None, help="statistics key for requests that send none")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1)")
    p.add_argument("--dtype", default="float32", choices=("float32", "bfloat16", "float16"))
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--compile", action="store_true", help="torch.compile the decode step")
    keys = ObservationKeys()
    for name in ("image", "prompt", "depth", "intrinsic", "unnorm_key"):
        p.add_argument(f"--{name.replace('_', '-')}-key", default=getattr(keys, name),
                       help=f"request key of the {name} (default {getattr(keys, name)!r})")  # fmt: skip
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def server_from_args(args: argparse.Namespace) -> PolicyServer:
    """Load the checkpoint and build the server described by parsed CLI ``args``."""
    if args.threads:
        import torch

        torch.set_num_threads(int(args.threads))
    keys = ObservationKeys(
        image=args.image_key,
        prompt=args.prompt_key,
        depth=args.depth_key,
        intrinsic=args.intrinsic_key,
        unnorm_key=args.unnorm_key_key,
    )
    engine = PolicyEngine.from_checkpoint(
        args.checkpoint,
        device=args.device,
        dtype=args.dtype,
        default_unnorm_key=args.unnorm_key,
        keys=keys,
        compile=args.compile,
    )
    return PolicyServer(
        engine,
        host=args.host,
        port=args.port,
        api_key=args.api_key,
        max_batch=args.max_batch,
        max_wait_ms=args.max_wait_ms,
        max_queue=args.max_queue,
        max_message_bytes=int(args.max_message_mb * MIB),
        max_clients=args.max_clients,
    )


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    logging.getLogger("websockets").setLevel(logging.WARNING)
    if args.host not in _LOOPBACK and not args.api_key:
        logger.warning(
            "serving on %s without --api-key: anyone who can reach this port can drive it", args.host
        )
    server = server_from_args(args)

    def ready(port: int) -> None:
        print(
            f"spatialvla-serve: listening on ws://{args.host}:{port} (model {server.engine.name})", flush=True
        )

    async def run() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, stop.set)
            except (NotImplementedError, RuntimeError):  # not the main thread / not supported
                pass
        await server.serve(on_ready=ready, stop=stop)

    asyncio.run(run())
    return 0


if __name__ == "__main__":
    sys.exit(main())
