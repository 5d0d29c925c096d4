"""``spatialvla-serve``: a websocket policy server speaking openpi's protocol, with dynamic batching.

    spatialvla-serve CHECKPOINT_DIR --host 127.0.0.1 --port 8000 [--api-key KEY] [--max-batch 8] [--max-wait-ms 5]

Protocol (openpi's, so ``openpi_client.websocket_client_policy.WebsocketClientPolicy`` works unchanged):

- ``ws://host:port`` (any path); on connect the server sends one binary msgpack frame with the metadata
  (model, ``action_chunk_size``, ``action_dim``, ``unnorm_keys``, ``image_size``, ``cameras``,
  ``state_dim``, the observation keys);
- then, per request, one binary msgpack-numpy map in (``observation/image`` (H, W, 3) uint8, ``prompt``
  str, optional ``observation/depth`` (H, W) float32 metres, ``observation/intrinsic`` (3, 3),
  ``unnorm_key`` str; a model with several cameras: ``observation/images/<camera>``, ``.../depths/<camera>``,
  ``.../intrinsics/<camera>``, ``.../extrinsics/<camera>`` (4, 4) for each camera the metadata's
  ``cameras`` names; a model with a state input: ``observation/state`` (state_dim,)) and one out:
  ``{"actions": (T, 7) float32, "unnorm_key": str, "server_timing": {"infer_ms", "batch_size",
  "queue_ms", "total_ms", "prev_total_ms"}, "policy_timing": {"infer_ms"}}``;
- a bad request is answered with a text frame naming the problem, then the connection is closed with
  code 1011 (openpi's convention); a message over ``--max-message-mb`` is closed with 1009. Every other
  connection keeps being served;
- ``GET /healthz`` answers 200 ``OK``; with ``--api-key`` (or ``SPATIALVLA_API_KEY``) a websocket
  connection needs the header ``Authorization: Api-Key KEY`` (what openpi's client sends) or
  ``Bearer KEY``, else the handshake is refused with 401.

Concurrent requests are batched into one ``predict_action`` call on a worker thread (see
:mod:`spatialvla.serve.batcher`), one call at a time; the model is batch-invariant, so a client gets the
chunk it would get alone. No pickle anywhere (:mod:`spatialvla.serve.codec`).

The model runs on ``--threads`` torch threads (default 1: more threads stall one another as soon as
another process uses the CPU; docs/SERVING.md, "Threads"). A refused handshake (wrong or missing key,
server full) is logged with the client's address and the reason, never the key. On SIGTERM / SIGINT the
server logs it, drops the requests not yet answered (their clients get close code 1001), closes every
connection and exits within 1 s, with status 0.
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
from .engine import DEFAULT_TORCH_THREADS, PolicyEngine, set_torch_threads
from .protocol import ObservationKeys, RequestError

__all__ = ["PolicyServer", "RunningServer", "build_parser", "main", "DEFAULT_PORT"]

logger = logging.getLogger("spatialvla.serve")

DEFAULT_PORT = 8000
#: request keys (and per-camera key prefixes) that ``--<name>-key`` renames
PREFIX_OPTIONS = ("images", "depths", "intrinsics", "extrinsics")
KEY_OPTIONS = ("image", "prompt", "depth", "intrinsic", "unnorm_key", "state", *PREFIX_OPTIONS)
MIB = 1 << 20
_LOOPBACK = {"127.0.0.1", "localhost", "::1"}


def _reason(text: str, limit: int = 120) -> str:
    """A websocket close reason (at most 123 UTF-8 bytes)."""
    data = text.encode("utf-8")[:limit]
    return data.decode("utf-8", errors="ignore")


#: Authorization schemes named in the log of a refused handshake (any other first word could be a key)
_KNOWN_SCHEMES = ("basic", "digest", "token", "negotiate", "ntlm", "hoba", "mutual", "oauth")


def _auth_problem(headers, api_key: str) -> str | None:
    """None when the handshake carries ``Authorization: Api-Key KEY`` / ``Bearer KEY`` or ``X-Api-Key: KEY``;
    else what is wrong, for the log (never a value the client sent, except a known scheme's name)."""
    sent = []
    scheme = None
    auth = headers.get("Authorization")
    if auth:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() in ("api-key", "bearer"):
            sent.append(value.strip())
    if headers.get("X-Api-Key"):
        sent.append(headers.get("X-Api-Key").strip())
    expected = api_key.encode()
    if any(hmac.compare_digest(v.encode(), expected) for v in sent):
        return None
    if sent:
        return "wrong API key"
    if scheme is not None and scheme.lower() in _KNOWN_SCHEMES:
        return f"Authorization scheme {scheme!r} is not 'Api-Key' or 'Bearer'"
    if scheme is not None:
        return "an Authorization header that is not 'Api-Key <key>' or 'Bearer <key>'"
    return "no API key sent"


def _auth_ok(headers, api_key: str) -> bool:
    """True when the handshake carries the right key (see :func:`_auth_problem`)."""
    return _auth_problem(headers, api_key) is None


def _peer(connection) -> str:
    """``host:port`` of a connection's client."""
    addr = getattr(connection, "remote_address", None)
    return f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) and len(addr) >= 2 else str(addr)


class _ClientLeft(Exception):
    """The client closed its connection while its request waited for the model."""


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
        shutdown_timeout_s: longest time :meth:`serve` takes to return once ``stop`` is set (s).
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
        shutdown_timeout_s: float = 0.5,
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
        self.shutdown_timeout_s = float(shutdown_timeout_s)
        self.stopping = False
        self.shutdown_ms: float | None = None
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
        """websockets ``process_request``: /healthz, client limit and the API key, before the upgrade.
        A refused handshake is logged (client address, reason; never the key)."""
        if request.path.split("?")[0] == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.stopping:
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "the server is shutting down\n")
        problem = None if self.api_key is None else _auth_problem(request.headers, self.api_key)
        if problem is not None:
            self.stats["rejected"] += 1
            logger.warning("refused connection from %s: %s (HTTP 401)", _peer(connection), problem)
            return connection.respond(
                http.HTTPStatus.UNAUTHORIZED,
                "missing or wrong API key: send the header 'Authorization: Api-Key <key>'\n",
            )
        if self.connections >= self.max_clients:
            self.stats["rejected"] += 1
            logger.warning(
                "refused connection from %s: %d clients connected, the --max-clients limit (HTTP 503)",
                _peer(connection),
                self.connections,
            )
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
                    reply = await self._answer(message, prev_total_ms, ws)
                except _ClientLeft:  # its request was dropped from the queue / batch
                    return
                except ConnectionAbortedError:  # stop(): the request will not be answered
                    await ws.close(code=1001, reason="the server is shutting down")
                    return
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

    async def _answer(self, message, prev_total_ms: float | None, ws=None) -> dict:
        """Decode, validate, batch, infer: the reply dict for one request message. With ``ws``, a client
        that closes its connection while waiting is no longer waited for (:class:`_ClientLeft`)."""
        t0 = time.perf_counter()
        self.stats["requests"] += 1
        if isinstance(message, str):
            raise RequestError("expected a binary msgpack frame, got a text frame")
        request = self.engine.parse_request(unpackb(message))
        if ws is None:
            outcome, queue_ms = await self.batcher.submit(request)
        else:
            outcome, queue_ms = await self._submit_while_connected(ws, request)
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

    async def _submit_while_connected(self, ws, request) -> tuple:
        """``batcher.submit(request)``, given up when the client closes its connection first: its request
        then leaves the queue (a batch not yet run drops it) and its connection stops counting against
        ``max_clients``."""
        submit = asyncio.ensure_future(self.batcher.submit(request))
        closed = asyncio.ensure_future(ws.wait_closed())
        try:
            await asyncio.wait({submit, closed}, return_when=asyncio.FIRST_COMPLETED)
        except BaseException:  # this handler is cancelled (shutdown): take the request along
            submit.cancel()
            closed.cancel()
            raise
        closed.cancel()
        if submit.done():
            return submit.result()
        submit.cancel()  # cancels the request's future: the batcher skips it
        await asyncio.gather(submit, return_exceptions=True)
        self.stats["abandoned"] += 1
        raise _ClientLeft

    async def _fail(self, ws, text: str) -> None:
        """openpi's error convention: a text frame with the message, then close 1011."""
        self.stats["errors"] += 1
        logger.info("request from %s refused: %s", getattr(ws, "remote_address", "?"), text)
        await ws.send(text)
        await ws.close(code=1011, reason=_reason(text))

    # ------------------------------------------------------------------ running
    async def serve(self, on_ready: Callable[[int], None] | None = None, stop: asyncio.Event | None = None):
        """Serve until ``stop`` is set (forever without one); ``on_ready(port)`` once listening.

        When ``stop`` is set: no new connections; requests not yet answered are dropped (their clients
        get close code 1001); open connections are closed, waiting at most ``shutdown_timeout_s`` in all
        for close handshakes and for a model call still running (it is abandoned on its daemon thread).
        """
        from websockets.asyncio.server import serve

        await self.batcher.start()
        server = None
        try:
            server = await serve(
                self._handler,
                self.host,
                self.port,
                compression=None,  # no permessage-deflate: no decompression bombs, no CPU spent on it
                max_size=self.max_message_bytes,
                max_queue=2,  # frames buffered per connection before reading pauses (memory bound)
                close_timeout=self.shutdown_timeout_s,  # a client that ignores a close frame is dropped
                process_request=self._process_request,
            )
            self.port = server.sockets[0].getsockname()[1]
            if on_ready is not None:
                on_ready(self.port)
            await (stop.wait() if stop is not None else asyncio.Future())
        finally:
            await self._shutdown(server)

    async def _shutdown(self, server) -> None:
        """Stop accepting, drop unanswered requests, close every connection: at most
        ``shutdown_timeout_s`` seconds."""
        t0 = time.perf_counter()
        self.stopping = True  # handshakes from now on get HTTP 503
        abandoned = not await self.batcher.stop(timeout=0)  # unanswered requests: their clients get 1001
        if server is not None:
            server.close(close_connections=True, reason="the server is shutting down")
            left = max(0.05, self.shutdown_timeout_s - (time.perf_counter() - t0))
            try:
                await asyncio.wait_for(server.wait_closed(), left)
            except (asyncio.TimeoutError, asyncio.CancelledError):
                pass
        if self.batcher.worker is not None and self.batcher.worker.busy:
            left = max(0.0, self.shutdown_timeout_s - (time.perf_counter() - t0))
            deadline = time.perf_counter() + left
            while self.batcher.worker.busy and time.perf_counter() < deadline:
                await asyncio.sleep(0.005)
            abandoned = self.batcher.worker.busy
        self.shutdown_ms = (time.perf_counter() - t0) * 1e3
        logger.info(
            "stopped in %.0f ms%s",
            self.shutdown_ms,
            " (a model call still running was abandoned)" if abandoned else "",
        )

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
    from ..cli_errors import DefaultsHelpFormatter

    p = argparse.ArgumentParser(
        prog="spatialvla-serve", description=__doc__.split("\n\n")[0], formatter_class=DefaultsHelpFormatter
    )
    p.add_argument("checkpoint", help="checkpoint folder (Hub layout, loaded with trust_remote_code)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="port (0: any free port)")
    p.add_argument("--api-key", default=None,
                   help="shared secret checked at connect (default: $SPATIALVLA_API_KEY; none: no check)")  # fmt: skip
    p.add_argument("--max-batch", type=int, default=8, help="most requests per model call")
    p.add_argument("--max-wait-ms", type=float, default=5.0,
                   help="wait for more requests after the first (default 5; longer, up to 10%% of the last "
                   "model call, when that call took longer)")  # fmt: skip
    p.add_argument("--max-queue", type=int, default=64, help="queued requests before back-pressure")
    p.add_argument("--max-message-mb", type=float, default=16.0, help="largest request message (MiB)")
    p.add_argument("--max-clients", type=int, default=64, help="open connections accepted at once")
    p.add_argument("--unnorm-key", default=None, help="statistics key for requests that send none")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1)")
    p.add_argument("--dtype", default="float32", choices=("float32", "bfloat16", "float16"),
                   help="weights and activations")  # fmt: skip
    p.add_argument(
        "--threads",
        type=_threads,
        default=DEFAULT_TORCH_THREADS,
        help=f"torch intra-op CPU threads of the model (default {DEFAULT_TORCH_THREADS}: more threads stall "
        "one another as soon as another process uses the CPU, and batching already gives the throughput; "
        "see docs/SERVING.md; 0: torch's own count, one per core)",
    )
    p.add_argument("--compile", action="store_true", help="torch.compile the decode step")
    keys = ObservationKeys()
    for name in KEY_OPTIONS:
        what = (
            f"key prefix of the per-camera {name} (+ '/<camera>')"
            if name in PREFIX_OPTIONS
            else f"key of the {name}"
        )
        p.add_argument(f"--{name.replace('_', '-')}-key", default=getattr(keys, name),
                       help=f"request {what} (default {getattr(keys, name)!r})")  # fmt: skip
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                   help="server log verbosity")  # fmt: skip
    return p


def _threads(text: str) -> int:
    """``--threads``: an int >= 0."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0 (0: torch's own count), got {n}")
    return n


def api_key_from_args(args: argparse.Namespace) -> str | None:
    """``--api-key``, else ``$SPATIALVLA_API_KEY``, else None (read at run time: ``--help`` never shows it)."""
    return args.api_key or os.environ.get("SPATIALVLA_API_KEY") or None


def server_from_args(args: argparse.Namespace) -> PolicyServer:
    """Load the checkpoint and build the server described by parsed CLI ``args`` (sets the process's torch
    threads first, once)."""
    threads = set_torch_threads(args.threads)
    logger.info("torch threads: %d intra-op, %d inter-op", threads["intra_op"], threads["inter_op"])
    keys = ObservationKeys(**{name: getattr(args, f"{name}_key") for name in KEY_OPTIONS})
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
        api_key=api_key_from_args(args),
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
    if args.host not in _LOOPBACK and not api_key_from_args(args):
        logger.warning(
            "serving on %s without --api-key: anyone who can reach this port can drive it", args.host
        )
    server = server_from_args(args)

    def ready(port: int) -> None:
        print(
            f"spatialvla-serve: listening on ws://{args.host}:{port} (model {server.engine.name}, "
            f"{server.metadata['torch_threads']} torch threads)",
            flush=True,
        )

    signalled: list[signal.Signals] = []

    async def run() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()

        def on_signal(sig: signal.Signals) -> None:
            signalled.append(sig)
            if not stop.is_set():
                logger.info(
                    "%s received: shutting down (%d connections open, %d requests queued)",
                    sig.name,
                    server.connections,
                    server.batcher.queued,
                )
            stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, on_signal, sig)
            except (NotImplementedError, RuntimeError):  # not the main thread / not supported
                pass
        await server.serve(on_ready=ready, stop=stop)

    asyncio.run(run())
    if signalled:  # stopped by SIGTERM / SIGINT: exit now, without the interpreter's 1-4 s teardown of torch
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
    return 0


if __name__ == "__main__":
    from ..cli_errors import run_main

    sys.exit(run_main(main, "spatialvla-serve"))
