"""Robot-side clients of ``spatialvla-serve`` (openpi's websocket protocol).

- :class:`PolicyClient`: a minimal synchronous client (``infer(obs) -> reply``; ``send`` / ``receive``
  to pipeline requests over several connections); errors come back as :class:`ServerError`, and the next
  call reconnects.
- :func:`connect_openpi`: the same interface around ``openpi_client``'s ``WebsocketClientPolicy`` when
  that package is installed.
- :class:`RemotePolicy`: ``reset`` / ``select_action`` for a control loop, with the chunk queue or the
  temporal ensembling of :class:`spatialvla.policy.SpatialVLAPolicy`, and an asynchronous *prefetch*
  mode that asks for the next chunk while the current one is still executing.
- :func:`make_observation`: a request dict from numpy inputs.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import ExitStack
from typing import Any

import numpy as np

from .codec import packb, unpackb
from .engine import ObservationKeys

__all__ = [
    "ServerError",
    "PolicyClient",
    "OpenpiClientAdapter",
    "connect_openpi",
    "RemotePolicy",
    "make_observation",
]


class ServerError(RuntimeError):
    """The server refused a request (its message) or closed the connection (code and reason)."""

    def __init__(self, message: str, code: int | None = None) -> None:
        super().__init__(message)
        self.code = code


def make_observation(
    image,
    prompt: str,
    depth=None,
    intrinsic=None,
    unnorm_key: str | None = None,
    keys: ObservationKeys | None = None,
) -> dict:
    """A request dict: ``image`` (H, W, 3) uint8, ``prompt``, optional ``depth`` (H, W) metres (sent as
    float32), ``intrinsic`` (3, 3) (sent as float32) and ``unnorm_key``."""
    k = keys or ObservationKeys()
    obs: dict[str, Any] = {k.image: np.ascontiguousarray(image), k.prompt: str(prompt)}
    if depth is not None:
        obs[k.depth] = np.asarray(depth, np.float32)
    if intrinsic is not None:
        obs[k.intrinsic] = np.asarray(intrinsic, np.float32)
    if unnorm_key is not None:
        obs[k.unnorm_key] = unnorm_key
    return obs


class PolicyClient:
    """Synchronous client of one connection (openpi protocol).

    Args:
        url: ``ws://host:port``.
        api_key: sent as ``Authorization: Api-Key KEY``.
        open_timeout: seconds to wait for the handshake and the metadata frame.
        timeout: seconds to wait for each reply (None: forever).
    """

    def __init__(
        self,
        url: str = "ws://127.0.0.1:8000",
        api_key: str | None = None,
        open_timeout: float = 30.0,
        timeout: float | None = None,
    ) -> None:
        if not url.startswith(("ws://", "wss://")):
            raise ValueError(f"url must start with ws:// or wss://, got {url!r}")
        self.url, self.api_key = url, api_key
        self.open_timeout, self.timeout = float(open_timeout), timeout
        self._ws = None
        self._metadata: dict | None = None
        self.connect()

    def connect(self) -> dict:
        """(Re)open the connection; returns the server's metadata."""
        from websockets.sync.client import connect

        self.close()
        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        self._stack = ExitStack()  # the connection as a context manager (websockets >= 17 wants that)
        self._ws = self._stack.enter_context(
            connect(
                self.url,
                compression=None,
                max_size=None,
                additional_headers=headers,
                open_timeout=self.open_timeout,
            )
        )
        self._metadata = unpackb(self._ws.recv(timeout=self.open_timeout))
        return self._metadata

    @property
    def metadata(self) -> dict:
        """The metadata frame of the current connection (chunk size, keys, statistics keys, ...)."""
        return dict(self._metadata or {})

    def send(self, obs: Mapping) -> None:
        """Send one request (reconnecting first if a previous error closed the connection)."""
        if self._ws is None:
            self.connect()
        self._ws.send(packb(dict(obs)))

    def receive(self, timeout: float | None = None) -> dict:
        """The reply to the request sent last: ``{"actions": (T, 7), "server_timing": ..., ...}``.

        Raises:
            ServerError: the server answered with an error (then closed) or closed the connection.
        """
        from websockets.exceptions import ConnectionClosed

        try:
            msg = self._ws.recv(timeout=self.timeout if timeout is None else timeout)
        except ConnectionClosed as exc:
            self._drop()
            code = exc.rcvd.code if exc.rcvd is not None else None
            reason = exc.rcvd.reason if exc.rcvd is not None else ""
            raise ServerError(f"connection closed by the server (code {code}): {reason}", code) from None
        if isinstance(msg, str):
            self._drop()
            raise ServerError(msg, 1011)
        return unpackb(msg)

    def infer(self, obs: Mapping) -> dict:
        """One round trip: send ``obs``, return the reply."""
        from websockets.exceptions import ConnectionClosed

        try:
            self.send(obs)
        except ConnectionClosed:  # e.g. the server closed an idle connection: one retry on a fresh one
            self.connect()
            self.send(obs)
        return self.receive()

    def _drop(self) -> None:
        if self._ws is not None:
            self._stack.close()
        self._ws = None

    def close(self) -> None:
        """Close the connection (a later ``send`` reconnects)."""
        self._drop()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class OpenpiClientAdapter:
    """``openpi_client.websocket_client_policy.WebsocketClientPolicy`` with :class:`PolicyClient`'s
    ``metadata`` / ``infer`` / ``close`` interface (for :class:`RemotePolicy`)."""

    def __init__(self, policy) -> None:
        self.policy = policy

    @property
    def metadata(self) -> dict:
        return dict(self.policy.get_server_metadata())

    def infer(self, obs: Mapping) -> dict:
        return self.policy.infer(dict(obs))

    def close(self) -> None:
        ws = getattr(self.policy, "_ws", None)
        if ws is not None:
            ws.close()


def connect_openpi(url: str = "ws://127.0.0.1:8000", api_key: str | None = None) -> OpenpiClientAdapter:
    """Connect with openpi's own client (``pip install --no-deps openpi-client`` plus msgpack, websockets,
    dm-tree, typing_extensions, pillow)."""
    try:
        from openpi_client.websocket_client_policy import WebsocketClientPolicy
    except ImportError as exc:
        raise ImportError(
            "openpi_client is not installed: pip install --no-deps openpi-client && pip install msgpack "
            f"websockets dm-tree typing_extensions pillow ({exc})"
        ) from None
    return OpenpiClientAdapter(WebsocketClientPolicy(host=url, api_key=api_key))


def _keys_from_metadata(meta: Mapping) -> ObservationKeys:
    """The request key names a spatialvla-serve metadata frame announces (defaults for other servers)."""
    names = meta.get("observation_keys")
    if not isinstance(names, Mapping):
        return ObservationKeys()
    fields = ("image", "prompt", "depth", "intrinsic", "unnorm_key")
    return ObservationKeys(**{k: str(v) for k, v in names.items() if k in fields})


class RemotePolicy:
    """``select_action`` over a policy server, for one episode at a time (``reset()`` between episodes).

    Modes:

    - chunk queue (default): ask for a chunk of T actions, execute them in order, ask again when empty;
    - ``ensemble_decay=a``: ask every step and execute the weighted mean of the chunks' actions for the
      current step (age k weighs ``exp(-a k)``, as :class:`spatialvla.policy.SpatialVLAPolicy`);
    - ``prefetch=True`` (chunk queue only): once only ``prefetch_at`` actions are left, the current
      observation is sent on a background thread and control goes on with the queued actions; when the
      queue runs out the answer is (usually) there already. The chunk predicted from the observation of
      step r holds the actions of steps r .. r+T-1, so with ``skip_elapsed=True`` (default) the actions of
      steps that already passed are dropped: every executed action is the one its chunk meant for that
      step. ``last_origin`` is ``(r, i)``: the executed action is entry i of the chunk of step r.

    Args:
        client: a :class:`PolicyClient` or :class:`OpenpiClientAdapter` (``metadata`` + ``infer``).
        unnorm_key: statistics key sent with each request (None: the server's default).
        ensemble_decay: None (chunk queue) or the decay a >= 0.
        prefetch: asynchronous next-chunk requests (chunk queue only).
        prefetch_at: queued actions left when the next request is sent (0 <= prefetch_at < T).
        skip_elapsed: drop the actions of steps that passed while a prefetched chunk was on its way.
        keys: request key names (the server's defaults unless it was started with others).
    """

    def __init__(
        self,
        client,
        unnorm_key: str | None = None,
        ensemble_decay: float | None = None,
        prefetch: bool = False,
        prefetch_at: int = 1,
        skip_elapsed: bool = True,
        keys: ObservationKeys | None = None,
    ) -> None:
        self.client = client
        meta = client.metadata
        if "action_chunk_size" not in meta:
            raise ValueError(f"the server's metadata has no 'action_chunk_size' (got keys {sorted(meta)})")
        self.chunk_size = int(meta["action_chunk_size"])
        if ensemble_decay is not None and not ensemble_decay >= 0:
            raise ValueError(f"ensemble_decay must be None or >= 0, got {ensemble_decay}")
        if prefetch and ensemble_decay is not None:
            raise ValueError("prefetch=True works with the chunk queue only (ensemble_decay=None)")
        if not 0 <= int(prefetch_at) < self.chunk_size:
            raise ValueError(
                f"prefetch_at must be in [0, {self.chunk_size - 1}] (chunk size - 1), got {prefetch_at}"
            )
        self.keys = keys or _keys_from_metadata(meta)
        self.unnorm_key, self.ensemble_decay = unnorm_key, ensemble_decay
        self.prefetch, self.prefetch_at, self.skip_elapsed = (
            bool(prefetch),
            int(prefetch_at),
            bool(skip_elapsed),
        )
        self._executor = (
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="spatialvla-prefetch") if prefetch else None
        )
        self.requests = 0  # chunks asked for
        self.stalls = 0  # times select_action waited for a prefetched chunk still on its way
        self.wait_s = 0.0  # total time select_action spent waiting for the server
        self.last_reply: dict | None = None
        self.reset()

    def reset(self) -> None:
        """Forget queued actions, past chunks and any request still on its way (start of an episode)."""
        pending = getattr(self, "_pending", None)
        if pending is not None:
            pending[0].cancel()
            try:
                pending[0].result()
            except Exception:  # noqa: BLE001 - the episode it was for is over
                pass
        self._pending: tuple[Future, int] | None = None
        self._queue: deque[tuple[int, int, np.ndarray]] = deque()  # (step of the observation, index, action)
        self._chunks: deque[np.ndarray] = deque(maxlen=self.chunk_size)
        self._step = 0
        self.last_origin: tuple[int, int] | None = None

    def request_chunk(self, image, instruction: str, depth=None, intrinsic=None) -> np.ndarray:
        """One blocking request: the (T, 7) float64 chunk for this observation."""
        return self._infer(self._observation(image, instruction, depth, intrinsic))

    def _observation(self, image, instruction, depth, intrinsic) -> dict:
        return make_observation(image, instruction, depth, intrinsic, self.unnorm_key, self.keys)

    def _infer(self, obs: dict) -> np.ndarray:
        reply = self.client.infer(obs)
        self.requests += 1
        self.last_reply = reply
        actions = np.asarray(reply["actions"], np.float64)
        if actions.shape != (self.chunk_size, 7):
            raise ServerError(f"expected a ({self.chunk_size}, 7) chunk from the server, got {actions.shape}")
        return actions

    def select_action(self, image, instruction: str, depth=None, intrinsic=None) -> np.ndarray:
        """The (7,) float64 action to execute now; ``image`` (H, W, 3) uint8, ``depth`` (H, W) metres,
        ``intrinsic`` (3, 3) at the image's size."""
        obs = self._observation(image, instruction, depth, intrinsic)
        if self.ensemble_decay is not None:
            action = self._ensembled(obs)
        else:
            if not self._queue:
                self._refill(obs)
            r, i, action = self._queue.popleft()
            self.last_origin = (r, i)
            if self.prefetch and self._pending is None and len(self._queue) <= self.prefetch_at:
                self._pending = (self._executor.submit(self._infer, obs), self._step)
        self._step += 1
        return action

    def _ensembled(self, obs: dict) -> np.ndarray:
        from ..policy import ensemble_actions

        t0 = time.perf_counter()
        self._chunks.append(self._infer(obs))
        self.wait_s += time.perf_counter() - t0
        n = len(self._chunks)
        self.last_origin = (self._step, 0)
        return ensemble_actions([c[n - 1 - j] for j, c in enumerate(self._chunks)], self.ensemble_decay)

    def _refill(self, obs: dict) -> None:
        """Fill the empty queue: the prefetched chunk (its still-future actions) or a fresh request."""
        t0 = time.perf_counter()
        if self._pending is not None:
            future, r = self._pending
            self._pending = None
            if not future.done():
                self.stalls += 1
            chunk = future.result()
            skip = self._step - r if self.skip_elapsed else 0
            if skip < len(chunk):
                self._queue.extend((r, i, chunk[i]) for i in range(skip, len(chunk)))
                self.wait_s += time.perf_counter() - t0
                return
        chunk = self._infer(obs)
        self._queue.extend((self._step, i, a) for i, a in enumerate(chunk))
        self.wait_s += time.perf_counter() - t0

    def close(self) -> None:
        """Finish a pending request, stop the prefetch thread and close the client."""
        self.reset()
        if self._executor is not None:
            self._executor.shutdown(wait=True)
        close = getattr(self.client, "close", None)
        if close is not None:
            close()
