"""The wire protocol's names, shared by the server and its clients (openpi's websocket protocol).

- :class:`ObservationKeys`: the request keys: openpi's ``observation/image`` / ``prompt`` / ``observation/state``,
  SpatialVLA's depth, intrinsics and statistics key, the per-camera keys ``observation/images/<camera>``
  (``depths``, ``intrinsics``, ``extrinsics``) of a model with several cameras, and the openpi keys this server
  ignores;
- :class:`RequestLayout`: what a server's model takes (camera names in camera order, state size, extrinsics),
  read from its metadata frame;
- :data:`ACTION_NAMES`: the 7 columns of a reply's ``actions`` (T, 7) (``conventions.ACTION_DIM_NAMES``);
- :func:`make_observation` / :func:`make_camera_observation`: a request dict from numpy inputs (one camera /
  named cameras); :func:`request_from_observation`: a request from an observation dict (``observations.py``:
  ``image`` ... or ``cameras``, ``state``) holding what a :class:`RequestLayout` asks for;
  :func:`keys_from_metadata`: the request keys a server's metadata frame announces;
- :class:`RequestError`: a request the server refuses (the text is sent back).

Plain numpy: importing it loads neither the model nor a websocket library.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from ..conventions import ACTION_DIM_NAMES

__all__ = [
    "ACTION_NAMES",
    "CAMERA_FIELDS",
    "OPENPI_IGNORED_KEYS",
    "ObservationKeys",
    "RequestError",
    "RequestLayout",
    "keys_from_metadata",
    "make_camera_observation",
    "make_observation",
    "request_from_observation",
]

#: the 7 action dimensions of a chunk row (the reply's ``actions`` columns)
ACTION_NAMES = ACTION_DIM_NAMES
#: openpi observation keys that other clients send and this server does not use
OPENPI_IGNORED_KEYS = ("observation/wrist_image",)
#: a camera's entries in an observation dict -> the :class:`ObservationKeys` field of their key prefix
CAMERA_FIELDS = {"image": "images", "depth_m": "depths", "intrinsic": "intrinsics", "extrinsic": "extrinsics"}


class RequestError(ValueError):
    """A request the server cannot answer (bad keys, types, shapes or values); the text is sent back."""


@dataclass(frozen=True)
class ObservationKeys:
    """Names of the request keys.

    Single keys: ``image`` (openpi's), ``prompt``, ``depth``, ``intrinsic``, ``unnorm_key``, ``state``. Key
    prefixes of the per-camera keys (``f"{prefix}/{camera}"``, e.g. ``observation/images/wrist``): ``images``,
    ``depths``, ``intrinsics``, ``extrinsics``. ``ignored``: openpi keys that are accepted and not read.
    """

    image: str = "observation/image"
    prompt: str = "prompt"
    depth: str = "observation/depth"
    intrinsic: str = "observation/intrinsic"
    unnorm_key: str = "unnorm_key"
    state: str = "observation/state"
    images: str = "observation/images"
    depths: str = "observation/depths"
    intrinsics: str = "observation/intrinsics"
    extrinsics: str = "observation/extrinsics"
    ignored: tuple[str, ...] = OPENPI_IGNORED_KEYS

    def known(self) -> list[str]:
        """The single (not per-camera) keys this server reads."""
        return [self.image, self.prompt, self.depth, self.intrinsic, self.unnorm_key, self.state]

    def prefixes(self) -> list[str]:
        """The per-camera key prefixes (images, depths, intrinsics, extrinsics)."""
        return [getattr(self, f) for f in CAMERA_FIELDS.values()]

    def camera_key(self, entry: str, camera: str) -> str:
        """The key of a camera's ``entry`` (``image`` | ``depth_m`` | ``intrinsic`` | ``extrinsic``)."""
        return f"{getattr(self, CAMERA_FIELDS[entry])}/{camera}"

    def flat_key(self, entry: str) -> str | None:
        """The single-camera key of ``entry`` (None for ``extrinsic``: only the per-camera form has one)."""
        return {"image": self.image, "depth_m": self.depth, "intrinsic": self.intrinsic}.get(entry)


_KEY_FIELDS = tuple(f.name for f in fields(ObservationKeys) if f.name != "ignored")


def keys_from_metadata(meta: Mapping) -> ObservationKeys:
    """The request key names a spatialvla-serve metadata frame announces (defaults for other servers)."""
    names = meta.get("observation_keys")
    if not isinstance(names, Mapping):
        return ObservationKeys()
    return ObservationKeys(**{k: str(v) for k, v in names.items() if k in _KEY_FIELDS})


@dataclass(frozen=True)
class RequestLayout:
    """What a server's model takes.

    Attributes:
        cameras: camera names in camera order (one camera: the single-camera keys are enough).
        state_dim: size D of ``observation/state`` (0: the model takes no state; sending one is an error).
        use_extrinsics: every camera needs ``observation/extrinsics/<camera>`` (4, 4) T_robot_from_cam;
            False: extrinsics are an error.
        depth_required: every camera needs a depth map (the checkpoint has no depth model).
    """

    cameras: tuple[str, ...] = ("image",)
    state_dim: int = 0
    use_extrinsics: bool = False
    depth_required: bool = False

    @property
    def per_camera(self) -> bool:
        """True when requests must use the per-camera keys (several cameras, or extrinsics)."""
        return len(self.cameras) > 1 or self.use_extrinsics

    @classmethod
    def from_metadata(cls, meta: Mapping) -> RequestLayout:
        """The layout a metadata frame announces (a server without these entries: one camera, no state)."""
        cameras = meta.get("cameras") or ["image"]
        return cls(
            cameras=tuple(str(c) for c in cameras),
            state_dim=int(meta.get("state_dim") or 0),
            use_extrinsics=bool(meta.get("use_extrinsics", False)),
            depth_required=bool(meta.get("depth_required", False)),
        )


def _float32(x, shape: tuple[int, ...], what: str) -> np.ndarray:
    """``x`` as a float32 array of ``shape``; ValueError naming ``what`` otherwise."""
    arr = np.asarray(x, np.float32)
    if arr.shape != shape:
        raise ValueError(f"{what} must have shape {shape}, got {arr.shape}")
    return arr


def make_observation(
    image,
    prompt: str,
    depth=None,
    intrinsic=None,
    unnorm_key: str | None = None,
    keys: ObservationKeys | None = None,
    *,
    state=None,
) -> dict:
    """A single-camera request dict: ``image`` (H, W, 3) uint8, ``prompt``, optional ``depth`` (H, W) metres
    (sent as float32), ``intrinsic`` (3, 3) (sent as float32), ``unnorm_key`` and ``state`` (D,) (sent as
    float32; only for a model with a state input)."""
    k = keys or ObservationKeys()
    obs: dict[str, Any] = {k.image: np.ascontiguousarray(image), k.prompt: str(prompt)}
    if depth is not None:
        obs[k.depth] = np.asarray(depth, np.float32)
    if intrinsic is not None:
        obs[k.intrinsic] = np.asarray(intrinsic, np.float32)
    if unnorm_key is not None:
        obs[k.unnorm_key] = unnorm_key
    if state is not None:
        obs[k.state] = np.asarray(state, np.float32).reshape(-1)
    return obs


def make_camera_observation(
    cameras: Mapping[str, Mapping],
    prompt: str,
    unnorm_key: str | None = None,
    keys: ObservationKeys | None = None,
    *,
    state=None,
) -> dict:
    """A request dict with the per-camera keys.

    Args:
        cameras: ``{name: {"image": (H, W, 3) uint8, "depth_m": (H, W) metres, "intrinsic": (3, 3) pixels at
            the image's size, "extrinsic": (4, 4) T_robot_from_cam (OpenCV camera axes, metres)}}``; only
            ``image`` is needed, a missing or None entry is not sent. Names as the server's ``cameras``.
        prompt: the instruction.
        unnorm_key: statistics key (None: the server's default).
        keys: request key names.
        state: (D,) raw robot state (sent as float32), or None.
    """
    k = keys or ObservationKeys()
    obs: dict[str, Any] = {k.prompt: str(prompt)}
    for name, cam in cameras.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"camera names must be non-empty str, got {name!r}")
        if cam.get("image") is None:
            raise ValueError(f"camera {name!r} has no 'image' (entries given: {sorted(cam)})")
        obs[k.camera_key("image", name)] = np.ascontiguousarray(cam["image"])
        if cam.get("depth_m") is not None:
            obs[k.camera_key("depth_m", name)] = np.asarray(cam["depth_m"], np.float32)
        if cam.get("intrinsic") is not None:
            obs[k.camera_key("intrinsic", name)] = _float32(cam["intrinsic"], (3, 3), f"{name!r} intrinsic")
        if cam.get("extrinsic") is not None:
            obs[k.camera_key("extrinsic", name)] = _float32(cam["extrinsic"], (4, 4), f"{name!r} extrinsic")
    if unnorm_key is not None:
        obs[k.unnorm_key] = unnorm_key
    if state is not None:
        obs[k.state] = np.asarray(state, np.float32).reshape(-1)
    return obs


def _state(observation: Mapping, layout: RequestLayout) -> np.ndarray | None:
    """The observation's (D,) state when the layout takes one (None otherwise); ValueError naming D."""
    if layout.state_dim == 0:
        return None
    if observation.get("state") is None:
        raise ValueError(
            f"the server's model takes a ({layout.state_dim},) robot state: the observation has no 'state'"
        )
    return _float32(observation["state"], (layout.state_dim,), "the observation's 'state'")


def _camera_entries(observation: Mapping, layout: RequestLayout) -> dict[str, dict]:
    """The observation's views of ``layout.cameras`` (``observations.camera_views``: the cameras a
    processor of those names would take), each with ``image`` / ``depth_m`` / ``intrinsic`` and, when the
    layout uses extrinsics, ``extrinsic``; ValueError naming what is missing."""
    from ..observations import camera_views

    out = {}
    for name, view in zip(layout.cameras, camera_views(observation, layout.cameras)):
        cam = {e: view.get(e) for e in ("image", "depth_m", "intrinsic")}
        if layout.use_extrinsics:
            if view.get("extrinsic") is None:
                raise ValueError(f"the server's model needs an extrinsic for camera {name!r}; none given")
            cam["extrinsic"] = view["extrinsic"]
        out[name] = cam
    return out


def request_from_observation(
    observation: Mapping,
    layout: RequestLayout,
    unnorm_key: str | None = None,
    keys: ObservationKeys | None = None,
) -> dict:
    """A request from an observation dict (``observations.py``) with what ``layout`` asks for.

    The views are the ones ``observations.processor_inputs`` would give a processor with
    ``layout.cameras`` (the named ``cameras``; a one-camera model: its camera, the observation's only camera,
    or the single-camera ``image`` / ``depth_m`` / ``intrinsic`` keys), so the server computes the chunk an
    in-process policy computes for the same observation. One camera without extrinsics is sent in the
    single-camera keys, otherwise every camera of ``layout.cameras`` in the per-camera keys (extrinsics only
    when ``layout.use_extrinsics``). The ``state`` is sent when ``layout.state_dim > 0``. Raises
    ``ValueError`` naming a camera, extrinsic or state the observation lacks.
    """
    state = _state(observation, layout)
    cameras = _camera_entries(observation, layout)
    if not layout.per_camera:
        (view,) = cameras.values()
        return make_observation(
            view["image"],
            observation["instruction"],
            view["depth_m"],
            view["intrinsic"],
            unnorm_key,
            keys,
            state=state,
        )
    return make_camera_observation(cameras, observation["instruction"], unnorm_key, keys, state=state)
