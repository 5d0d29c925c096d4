"""MetaWorld evaluation through a policy server (``spatialvla-eval --server ws://...``).

:class:`ServerBatchPolicy` is :class:`spatialvla.sim.policies.ModelBatchPolicy` with the model call
replaced by requests to ``spatialvla-serve``: the environments that need a chunk at a step each send their
observation on their own connection (all sent before any reply is read, so the server batches them), and
everything else (chunk / receding / ensemble execution, sticky gripper) is the in-process code. With a
batch-invariant server the episodes equal in-process evaluation.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..sim.policies import ModelBatchPolicy
from .client import PolicyClient, make_observation

__all__ = ["ServerBatchPolicy"]


@dataclass(frozen=True)
class _ChunkSpec:
    """What :class:`ModelBatchPolicy` reads from a processor: the chunk size."""

    action_chunk_size: int


def _close_all(clients: list[PolicyClient]) -> None:
    for c in clients:
        c.close()


class ServerBatchPolicy(ModelBatchPolicy):
    """A batch policy whose chunks come from a policy server.

    Args:
        url: ``ws://host:port`` of ``spatialvla-serve``.
        api_key: the server's shared secret (None: none).
        unnorm_key: statistics key sent with each request (None: the server's default).
        policy_kwargs: ``execution``, ``replan_every``, ``ensemble_decay``, ``sticky_gripper``,
            ``blank_images``, ``blank_depths`` as for :class:`ModelBatchPolicy`.
    """

    def __init__(self, url: str, api_key: str | None = None, unnorm_key: str | None = None, **policy_kwargs):
        self.url, self.api_key = url, api_key
        self._clients: list[PolicyClient] = [PolicyClient(url, api_key)]
        self._finalizer = weakref.finalize(self, _close_all, self._clients)
        meta = self._clients[0].metadata
        if "action_chunk_size" not in meta:
            raise ValueError(f"{url} is not a SpatialVLA server: its metadata has no 'action_chunk_size'")
        self.server_metadata = meta
        self.server_batch_sizes: list[int] = []  # batch size of the model call behind each reply
        super().__init__(
            None, _ChunkSpec(int(meta["action_chunk_size"])), unnorm_key=unnorm_key, **policy_kwargs
        )

    def _client(self, i: int) -> PolicyClient:
        while len(self._clients) <= i:
            self._clients.append(PolicyClient(self.url, self.api_key))
        return self._clients[i]

    def predict_chunks(self, observations: Sequence[dict]) -> np.ndarray:
        """Chunks for B observations from the server: (B, T, 7) float64 un-normalised actions."""
        for i, o in enumerate(observations):
            obs = make_observation(
                self.observed_image(o),
                o["instruction"],
                self.observed_depth(o),
                o["intrinsic"],
                self.unnorm_key,
            )
            self._client(i).send(obs)
        chunks = []
        for i in range(len(observations)):
            reply = self._client(i).receive()
            chunks.append(np.asarray(reply["actions"], np.float64))
            self.server_batch_sizes.append(int(reply["server_timing"]["batch_size"]))
        self.num_model_calls += 1
        self.batch_sizes.append(len(observations))
        return np.stack(chunks)

    def close(self) -> None:
        """Close every connection."""
        self._finalizer()
