"""MetaWorld evaluation through a policy server (``spatialvla-eval-remote --server ws://...``).

:class:`ServerChunkPredictor` is a chunk predictor whose chunks come from ``spatialvla-serve``: the
environments that need a chunk at a step each send their observation on their own connection (all sent
before any reply is read, so the server batches them). :class:`ServerBatchPolicy` is that predictor plus
the simulator's batch policy (:class:`spatialvla.sim.policies.ChunkBatchPolicy`: chunk / receding /
ensemble execution, sticky gripper, blank-input checks), so with a batch-invariant server the episodes
equal in-process evaluation. :func:`main` is ``spatialvla-eval`` with ``--server`` (and ``--api-key``):
the serving side depends on the simulator, never the other way round. Its ``report.json`` records the
server (``"server"``: the URL without credentials, whether a key was sent, what the server's metadata
says about its model and settings, the batch sizes of its model calls).
"""

from __future__ import annotations

import os
import sys
import weakref
from collections.abc import Mapping, Sequence
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

import numpy as np

from ..atomic import write_json
from ..sim.evaluate import build_parser as build_eval_parser
from ..sim.evaluate import evaluate as evaluate_policy
from ..sim.evaluate import policy_options
from ..sim.policies import ChunkBatchPolicy
from .client import PolicyClient
from .protocol import RequestLayout, keys_from_metadata, request_from_observation

__all__ = [
    "ServerChunkPredictor",
    "ServerBatchPolicy",
    "build_parser",
    "evaluate",
    "main",
    "public_url",
    "server_record",
]

#: metadata entries of a spatialvla-serve server copied into the report
REPORTED_METADATA = (
    "server", "protocol", "model", "model_class", "action_chunk_size", "unnorm_keys", "default_unnorm_key",
    "image_size", "cameras", "state_dim", "use_extrinsics", "depth_required", "device", "dtype",
    "torch_threads", "max_batch", "max_wait_ms", "api_key_required",
)  # fmt: skip


def _close_all(clients: list[PolicyClient]) -> None:
    for c in clients:
        c.close()


class ServerChunkPredictor:
    """``predictor(observations) -> (B, T, 7)`` float64 un-normalised actions from a policy server, one
    connection per observation of a batch (opened on first use).

    Each request carries what the server's metadata asks for (:class:`~.protocol.RequestLayout`): one
    camera: the observation's ``image`` / ``depth_m`` / ``intrinsic``; several cameras (or extrinsics):
    every camera the server names from the observation's ``cameras`` (image, depth, intrinsics, and the
    extrinsic when the model uses them); the observation's ``state`` when the model takes one.

    Args:
        url: ``ws://host:port`` of ``spatialvla-serve``.
        api_key: the server's shared secret (None: none).
        unnorm_key: statistics key sent with each request (None: the server's default).
    """

    def __init__(self, url: str, api_key: str | None = None, unnorm_key: str | None = None) -> None:
        self.url, self.api_key, self.unnorm_key = url, api_key, unnorm_key
        self._clients: list[PolicyClient] = [PolicyClient(url, api_key)]
        self._finalizer = weakref.finalize(self, _close_all, self._clients)
        meta = self._clients[0].metadata
        if "action_chunk_size" not in meta:
            raise ValueError(f"{url} is not a SpatialVLA server: its metadata has no 'action_chunk_size'")
        self.server_metadata = meta
        self.layout, self.keys = RequestLayout.from_metadata(meta), keys_from_metadata(meta)
        self.chunk_size = int(meta["action_chunk_size"])
        self.server_batch_sizes: list[int] = []  # batch size of the model call behind each reply

    def _client(self, i: int) -> PolicyClient:
        while len(self._clients) <= i:
            self._clients.append(PolicyClient(self.url, self.api_key))
        return self._clients[i]

    def __call__(self, observations: Sequence[dict]) -> np.ndarray:
        for i, o in enumerate(observations):  # one request per connection, all sent before any reply
            request = request_from_observation(o, self.layout, self.unnorm_key, self.keys)
            self._client(i).send(request)
        replies = [self._client(i).receive() for i in range(len(observations))]
        self.server_batch_sizes.extend(int(r["server_timing"]["batch_size"]) for r in replies)
        return np.stack([np.asarray(r["actions"], np.float64) for r in replies])

    def close(self) -> None:
        """Close every connection."""
        self._finalizer()


class ServerBatchPolicy(ChunkBatchPolicy):
    """A batch policy whose chunks come from a policy server.

    Args:
        url: ``ws://host:port`` of ``spatialvla-serve``.
        api_key: the server's shared secret (None: none).
        unnorm_key: statistics key sent with each request (None: the server's default).
        policy_kwargs: ``execution``, ``replan_every``, ``ensemble_decay``, ``sticky_gripper``,
            ``blank_images``, ``blank_depths`` as for :class:`~spatialvla.sim.policies.ChunkBatchPolicy`.
    """

    def __init__(self, url: str, api_key: str | None = None, unnorm_key: str | None = None, **policy_kwargs):
        predictor = ServerChunkPredictor(url, api_key, unnorm_key)
        super().__init__(predictor, predictor.chunk_size, **policy_kwargs)
        self.url, self.api_key, self.unnorm_key = url, api_key, unnorm_key
        self.server_metadata = predictor.server_metadata

    @property
    def server_batch_sizes(self) -> list[int]:
        return self.predictor.server_batch_sizes

    def close(self) -> None:
        """Close every connection."""
        self.predictor.close()


def public_url(url: str) -> str:
    """``url`` without user name, password, query or fragment (what a report may show)."""
    parts = urlsplit(url)
    host = parts.hostname or ""
    if ":" in host:
        host = f"[{host}]"
    netloc = host + (f":{parts.port}" if parts.port is not None else "")
    return urlunsplit((parts.scheme, netloc, parts.path, "", ""))


def server_record(url: str, api_key: str | None, metadata: Mapping, batch_sizes: Sequence[int]) -> dict:
    """The report's ``"server"`` entry: ``url`` (no credentials), ``api_key_sent``, the server's
    ``metadata`` (the entries of :data:`REPORTED_METADATA` it has), ``requests`` and the
    ``mean_batch_size`` of the model calls that answered them."""
    sizes = [int(b) for b in batch_sizes]
    return {
        "url": public_url(url),
        "api_key_sent": bool(api_key),
        "metadata": {k: metadata[k] for k in REPORTED_METADATA if k in metadata},
        "requests": len(sizes),
        "mean_batch_size": round(sum(sizes) / len(sizes), 3) if sizes else None,
    }


def build_parser():
    """``spatialvla-eval``'s arguments plus ``--server`` (required) and ``--api-key``."""
    p = build_eval_parser()
    p.prog = "spatialvla-eval" if Path(sys.argv[0]).name == "spatialvla-eval" else "spatialvla-eval-remote"
    p.description = "MetaWorld evaluation with the chunks from a policy server (spatialvla-serve)."
    p.add_argument(
        "--server",
        required=True,
        help="ws://HOST:PORT of spatialvla-serve: chunks come from it; --policy then only names the "
        "checkpoint for the camera and the report",
    )
    if "--api-key" not in p._option_string_actions:  # the local parser may declare it (for --help)
        p.add_argument(
            "--api-key",
            default=None,
            help="the server's shared secret (default: $SPATIALVLA_API_KEY; none: no key sent)",
        )
    return p


def api_key_from_args(args) -> str | None:
    """``--api-key``, else ``$SPATIALVLA_API_KEY``, else None (read at run time, so ``--help`` never shows
    a key)."""
    return getattr(args, "api_key", None) or os.environ.get("SPATIALVLA_API_KEY") or None


def evaluate(args) -> dict:
    """:func:`spatialvla.sim.evaluate.evaluate` with a :class:`ServerBatchPolicy` on ``args.server``; the
    report (returned and in ``args.out/report.json``) gets a ``"server"`` entry (:func:`server_record`).

    Raises:
        ServerAuthError: the server refused the API key (HTTP 401 / 403); a ``PermissionError``.
        ServerUnavailableError: nothing answered at ``args.server``.
    """
    api_key = api_key_from_args(args)
    policy = ServerBatchPolicy(args.server, api_key=api_key, **policy_options(args))
    try:
        report = evaluate_policy(args, policy=policy)
    finally:
        policy.close()
    report["server"] = server_record(args.server, api_key, policy.server_metadata, policy.server_batch_sizes)
    write_json(Path(args.out) / "report.json", report)
    return report


def main(argv: Sequence[str] | None = None) -> int:
    from ..sim.evaluate import print_report
    from .client import ServerUnavailableError

    args = build_parser().parse_args(argv)
    if args.episodes < 1:
        raise SystemExit("--episodes must be >= 1")
    try:
        report = evaluate(args)
    except ServerUnavailableError as exc:  # the URL, not the program: a one-line error
        raise SystemExit(str(exc)) from None
    print_report(report, args.out)
    return 0


if __name__ == "__main__":
    from ..cli_errors import run_main

    sys.exit(run_main(main, "spatialvla-eval-remote"))
