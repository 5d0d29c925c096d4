"""Robot-side clients of ``spatialvla-serve`` (openpi's websocket protocol).

- :class:`PolicyClient`: a minimal synchronous client (``infer(obs) -> reply``; ``send`` / ``receive``
  to pipeline requests over several connections); errors come back as :class:`ServerError`, and the next
  call reconnects.
- :func:`connect_openpi`: the same interface around ``openpi_client``'s ``WebsocketClientPolicy`` when
  that package is installed.
- :class:`RemotePolicy`: ``reset`` / ``select_action`` for a control loop: chunks from the server executed
  by :class:`spatialvla.executor.ChunkExecutor` (the chunk queue, receding horizon or temporal ensembling
  of :class:`spatialvla.policy.SpatialVLAPolicy`, and an asynchronous *prefetch* mode that asks for the
  next chunk while the current one is still executing).
- :func:`make_observation` (from :mod:`.protocol`): a request dict from numpy inputs.

A server whose model takes several cameras or a robot state announces them in its metadata (``cameras``,
``state_dim``, ``use_extrinsics``); :class:`RemotePolicy` then takes observation dicts
(``{"instruction", "cameras": {name: {"image", "depth_m", "intrinsic", "extrinsic"}}, "state"}``) and sends
what the server asks for (:func:`~.protocol.request_from_observation`).

The client speaks the protocol (:mod:`.protocol`, :mod:`.codec`); it never imports the server's engine.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from contextlib import ExitStack

import numpy as np

from ..conventions import ACTION_DIM
from ..executor import ChunkExecutor, default_execution
from .codec import packb, unpackb
from .protocol import (
    ObservationKeys,
    RequestLayout,
    keys_from_metadata,
    make_observation,
    request_from_observation,
)

__all__ = [
    "ServerError",
    "ServerAuthError",
    "ServerUnavailableError",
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


class ServerAuthError(ServerError, PermissionError):
    """The server refused the handshake's API key (HTTP 401 / 403); ``code`` is the HTTP status. A
    ``PermissionError`` too: the commands report it as a user error (one line, status 2)."""


class ServerUnavailableError(ServerError, ConnectionError):
    """No policy server answered at the URL (connection refused, timeout, HTTP 503)."""


def _handshake_error(url: str, api_key: str | None, exc: BaseException) -> ServerError | None:
    """The :class:`ServerError` for a failed opening handshake, or None when ``exc`` is no such failure.
    Its message names the URL and the HTTP status, never the key."""
    from websockets.exceptions import InvalidStatus

    if isinstance(exc, InvalidStatus):
        status = exc.response.status_code
        body = bytes(exc.response.body or b"").decode("utf-8", errors="replace").strip()[:200]
        if status in (401, 403):
            if api_key:
                return ServerAuthError(f"the server at {url} refused the API key (HTTP {status})", status)
            return ServerAuthError(
                f"the server at {url} requires an API key (HTTP {status}) and none was given "
                "(--api-key KEY or $SPATIALVLA_API_KEY)",
                status,
            )
        if status == 503:
            return ServerUnavailableError(
                f"the server at {url} is not taking connections (HTTP 503: {body})", 503
            )
        return ServerError(f"the server at {url} refused the connection (HTTP {status}: {body})", status)
    if isinstance(exc, (ConnectionRefusedError, TimeoutError)):
        what = "connection refused" if isinstance(exc, ConnectionRefusedError) else "no answer in time"
        return ServerUnavailableError(
            f"could not connect to {url}: {what} (is spatialvla-serve running there?)"
        )
    return None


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
        """(Re)open the connection; returns the server's metadata.

        Raises:
            ServerAuthError: the server refused the API key (HTTP 401 / 403).
            ServerUnavailableError: nothing listens at the URL, or the server is full / shutting down.
        """
        from websockets.sync.client import connect

        self.close()
        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        self._stack = ExitStack()  # the connection as a context manager (websockets >= 17 wants that)
        try:
            self._ws = self._stack.enter_context(
                connect(
                    self.url,
                    compression=None,
                    max_size=None,
                    additional_headers=headers,
                    open_timeout=self.open_timeout,
                )
            )
        except Exception as exc:
            error = _handshake_error(self.url, self.api_key, exc)
            if error is None:
                raise
            raise error from None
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
    try:
        return OpenpiClientAdapter(WebsocketClientPolicy(host=url, api_key=api_key))
    except Exception as exc:
        error = _handshake_error(url, api_key, exc)
        if error is None:
            raise
        raise error from None


class RemotePolicy:
    """``select_action`` over a policy server, for one episode at a time (``reset()`` between episodes): the
    server's chunks executed by a :class:`~spatialvla.executor.ChunkExecutor`.

    Modes:

    - chunk queue (default): ask for a chunk of T actions, execute them in order, ask again when empty
      (``execution="receding"``, ``replan_every=k``: execute only the first k);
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
        execution: ``chunk`` | ``receding`` | ``ensemble``; None: ``ensemble`` when ``ensemble_decay`` is
            given, else ``chunk``.
        replan_every: with ``receding``: actions executed per chunk.
        sticky_gripper: hold a gripper change for this many steps (0: off).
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
        *,
        execution: str | None = None,
        replan_every: int | None = None,
        sticky_gripper: int = 0,
    ) -> None:
        self.client = client
        meta = client.metadata
        if "action_chunk_size" not in meta:
            raise ValueError(f"the server's metadata has no 'action_chunk_size' (got keys {sorted(meta)})")
        self.chunk_size = int(meta["action_chunk_size"])
        self.keys = keys or keys_from_metadata(meta)
        self.layout = RequestLayout.from_metadata(meta)
        self.unnorm_key, self.ensemble_decay = unnorm_key, ensemble_decay
        self.requests = 0  # chunks asked for
        self.last_reply: dict | None = None
        execution, decay = default_execution(execution, ensemble_decay)
        self.executor = ChunkExecutor(
            self._predict_chunks,
            self.chunk_size,
            execution=execution,
            replan_every=replan_every,
            ensemble_decay=decay,
            sticky_gripper=sticky_gripper,
            prefetch=prefetch,
            prefetch_at=prefetch_at,
            skip_elapsed=skip_elapsed,
        )
        self.prefetch, self.prefetch_at, self.skip_elapsed = (
            self.executor.prefetch,
            self.executor.prefetch_at,
            self.executor.skip_elapsed,
        )

    @property
    def stalls(self) -> int:
        """Times ``select_action`` waited for a prefetched chunk still on its way."""
        return self.executor.stalls

    @property
    def wait_s(self) -> float:
        """Total seconds ``select_action`` spent waiting for the server."""
        return self.executor.wait_s

    @property
    def last_origin(self) -> tuple[int, int] | None:
        """``(r, i)``: the last executed action is entry i of the chunk of step r (None before the first)."""
        r, i = (int(v) for v in self.executor.last_origin[0])
        return None if r < 0 else (r, i)

    def reset(self) -> None:
        """Forget queued actions, past chunks and any request still on its way (start of an episode)."""
        self.executor.reset(1)

    def request_chunk(self, image, instruction: str | None = None, depth=None, intrinsic=None) -> np.ndarray:
        """One blocking request: the (T, 7) float64 chunk for this observation (arguments as
        :meth:`select_action`)."""
        return self._infer(self._observation(image, instruction, depth, intrinsic))

    def _observation(self, image, instruction, depth, intrinsic) -> dict:
        """The request for one step: from an observation dict (``image`` is a Mapping; the layout the
        server announced picks its cameras and state), else from the single-camera arguments."""
        if isinstance(image, Mapping):
            if instruction is not None or depth is not None or intrinsic is not None:
                raise ValueError(
                    "an observation dict carries its own instruction, depth and intrinsics: pass it alone"
                )
            return request_from_observation(image, self.layout, self.unnorm_key, self.keys)
        if instruction is None:
            raise ValueError("instruction is required with an image (or pass one observation dict)")
        return make_observation(image, instruction, depth, intrinsic, self.unnorm_key, self.keys)

    def _infer(self, obs: dict) -> np.ndarray:
        reply = self.client.infer(obs)
        self.requests += 1
        self.last_reply = reply
        actions = np.asarray(reply["actions"], np.float64)
        if actions.shape != (self.chunk_size, ACTION_DIM):
            raise ServerError(
                f"expected a ({self.chunk_size}, {ACTION_DIM}) chunk from the server, got {actions.shape}"
            )
        return actions

    def _predict_chunks(self, observations: Sequence[dict]) -> np.ndarray:
        """The executor's predictor: (1, T, 7) for the one request of this episode."""
        (obs,) = observations
        return self._infer(obs)[None]

    def select_action(self, image, instruction: str | None = None, depth=None, intrinsic=None) -> np.ndarray:
        """The (7,) float64 action to execute now; ``image`` (H, W, 3) uint8, ``depth`` (H, W) metres,
        ``intrinsic`` (3, 3) at the image's size; or ``image`` an observation dict (several cameras,
        ``state``: ``{"instruction", "cameras": {name: {"image", "depth_m", "intrinsic", "extrinsic"}},
        "state"}``, the cameras and state the server's metadata names are sent)."""
        return self.executor.act([self._observation(image, instruction, depth, intrinsic)])[0]

    def close(self) -> None:
        """Finish a pending request, stop the prefetch thread and close the client."""
        self.executor.close()
        close = getattr(self.client, "close", None)
        if close is not None:
            close()
