"""MetaWorld evaluation through a policy server (``spatialvla-eval-remote --server ws://...``).

:class:`ServerChunkPredictor` is a chunk predictor whose chunks come from ``spatialvla-serve``: the
environments that need a chunk at a step each send their observation on their own connection (all sent
before any reply is read, so the server batches them). :class:`ServerBatchPolicy` is that predictor plus
the simulator's batch policy (:class:`spatialvla.sim.policies.ChunkBatchPolicy`: chunk / receding /
ensemble execution, sticky gripper, blank-input checks), so with a batch-invariant server the episodes
equal in-process evaluation. :func:`main` is ``spatialvla-eval`` with ``--server``: the serving side
depends on the simulator, never the other way round.
"""

from __future__ import annotations

import os
import sys
import weakref
from collections.abc import Sequence

import numpy as np

from ..sim.evaluate import build_parser as build_eval_parser
from ..sim.evaluate import evaluate as evaluate_policy
from ..sim.policies import ChunkBatchPolicy
from .client import PolicyClient
from .protocol import make_observation

__all__ = ["ServerChunkPredictor", "ServerBatchPolicy", "build_parser", "evaluate", "main"]


def _close_all(clients: list[PolicyClient]) -> None:
    for c in clients:
        c.close()


class ServerChunkPredictor:
    """``predictor(observations) -> (B, T, 7)`` float64 un-normalised actions from a policy server, one
    connection per observation of a batch (opened on first use).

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
        self.chunk_size = int(meta["action_chunk_size"])
        self.server_batch_sizes: list[int] = []  # batch size of the model call behind each reply

    def _client(self, i: int) -> PolicyClient:
        while len(self._clients) <= i:
            self._clients.append(PolicyClient(self.url, self.api_key))
        return self._clients[i]

    def __call__(self, observations: Sequence[dict]) -> np.ndarray:
        for i, o in enumerate(observations):  # one request per connection, all sent before any reply
            request = make_observation(
                o["image"], o["instruction"], o["depth_m"], o["intrinsic"], self.unnorm_key
            )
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


def build_parser():
    """``spatialvla-eval``'s arguments plus ``--server`` (required)."""
    p = build_eval_parser()
    p.prog = "spatialvla-eval-remote"
    p.description = "MetaWorld evaluation with the chunks from a policy server (spatialvla-serve)."
    p.add_argument(
        "--server",
        required=True,
        help="ws://HOST:PORT of spatialvla-serve: chunks come from it (API key: $SPATIALVLA_API_KEY); "
        "--policy then only names the checkpoint for the camera and the report",
    )
    return p


def evaluate(args) -> dict:
    """:func:`spatialvla.sim.evaluate.evaluate` with a :class:`ServerBatchPolicy` on ``args.server``."""
    policy = ServerBatchPolicy(
        args.server,
        api_key=os.environ.get("SPATIALVLA_API_KEY"),
        unnorm_key=args.unnorm_key,
        execution=args.execution,
        replan_every=args.replan_every,
        ensemble_decay=args.ensemble_decay,
        sticky_gripper=args.sticky_gripper,
        blank_images=args.blank_image,
        blank_depths=args.blank_depth,
    )
    try:
        return evaluate_policy(args, policy=policy)
    finally:
        policy.close()


def main(argv: Sequence[str] | None = None) -> int:
    from ..sim.evaluate import print_report

    args = build_parser().parse_args(argv)
    if args.episodes < 1:
        raise SystemExit("--episodes must be >= 1")
    print_report(evaluate(args), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
