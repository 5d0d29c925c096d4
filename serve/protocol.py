"""The wire protocol's names, shared by the server and its clients (openpi's websocket protocol).

- :class:`ObservationKeys`: the request keys (openpi's ``observation/image`` / ``prompt`` plus
  SpatialVLA's depth, intrinsics and statistics key) and the openpi keys this server ignores;
- :data:`ACTION_NAMES`: the 7 columns of a reply's ``actions`` (T, 7) (``conventions.ACTION_DIM_NAMES``);
- :func:`make_observation`: a request dict from numpy inputs; :func:`keys_from_metadata`: the request keys a
  server's metadata frame announces;
- :class:`RequestError`: a request the server refuses (the text is sent back).

Plain numpy: importing it loads neither the model nor a websocket library.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..conventions import ACTION_DIM_NAMES

__all__ = [
    "ACTION_NAMES",
    "OPENPI_IGNORED_KEYS",
    "ObservationKeys",
    "RequestError",
    "keys_from_metadata",
    "make_observation",
]

#: the 7 action dimensions of a chunk row (the reply's ``actions`` columns)
ACTION_NAMES = ACTION_DIM_NAMES
#: openpi observation keys that other clients send and this server does not use
OPENPI_IGNORED_KEYS = ("observation/wrist_image", "observation/state")


class RequestError(ValueError):
    """A request the server cannot answer (bad keys, types, shapes or values); the text is sent back."""


@dataclass(frozen=True)
class ObservationKeys:
    """Names of the request keys (openpi's ``observation/image`` / ``prompt`` plus SpatialVLA's own)."""

    image: str = "observation/image"
    prompt: str = "prompt"
    depth: str = "observation/depth"
    intrinsic: str = "observation/intrinsic"
    unnorm_key: str = "unnorm_key"
    ignored: tuple[str, ...] = OPENPI_IGNORED_KEYS

    def known(self) -> list[str]:
        """The keys this server reads."""
        return [self.image, self.prompt, self.depth, self.intrinsic, self.unnorm_key]


def keys_from_metadata(meta: Mapping) -> ObservationKeys:
    """The request key names a spatialvla-serve metadata frame announces (defaults for other servers)."""
    names = meta.get("observation_keys")
    if not isinstance(names, Mapping):
        return ObservationKeys()
    fields = ("image", "prompt", "depth", "intrinsic", "unnorm_key")
    return ObservationKeys(**{k: str(v) for k, v in names.items() if k in fields})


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
