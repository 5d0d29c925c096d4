"""The model side of the server: request validation and one batched ``predict_action`` call.

:class:`PolicyEngine` turns a decoded request dict (the keys of :mod:`.protocol`) into a
:class:`PolicyRequest` holding an observation dict of :mod:`spatialvla.observations` (one camera, or
``cameras`` by name, and ``state``), and runs lists of them through ``observations.processor_inputs``, the
processor and the model's fast path. Requests that carry the same optional inputs (depth given or not,
intrinsics given or not) share one model call; the model is batch-invariant (left padding, per-sample
statistics keys), so every request gets exactly the chunk it would get alone.

The engine checks only what the wire decides: the keys (missing, misspelt, required by this checkpoint,
cameras the model does not have, a state for a model without one), the types and sizes of their values
(uint8 (H, W, 3) images within ``max_image_side``, str prompt within ``max_prompt_chars``, float depth of
its image's size, (3, 3) intrinsics, (4, 4) extrinsics, a (state_dim,) state, str statistics key), and that
depth and intrinsics come for every camera or for none. Everything about the values themselves
(statistics key, intrinsics validity, depth range, ...) is the processor's check; its ``ValueError`` /
``TypeError`` becomes a :class:`RequestError` with its message, for the request that caused it only.
"""

from __future__ import annotations

import difflib
import time
from collections.abc import Mapping, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .codec import brief
from .protocol import ACTION_NAMES, CAMERA_FIELDS, ObservationKeys, RequestError, RequestLayout

__all__ = [
    "DEFAULT_TORCH_THREADS",
    "set_torch_threads",
    "ObservationKeys",
    "PolicyRequest",
    "RequestError",
    "BatchOutcome",
    "PolicyEngine",
    "ACTION_NAMES",
]


#: torch intra-op threads of ``spatialvla-serve`` unless ``--threads`` says otherwise (docs/SERVING.md,
#: "Threads": more threads collapse as soon as another process uses the CPU; batching gives the throughput)
DEFAULT_TORCH_THREADS = 1


def set_torch_threads(threads: int) -> dict:
    """Set the process's torch threads once, before the model loads: ``threads`` intra-op threads (>= 1;
    0: leave torch's own, one per core or ``$OMP_NUM_THREADS``) and one inter-op thread. Returns
    ``{"intra_op": n, "inter_op": m}`` as in effect afterwards.

    Intra-op threads are process-wide (the worker thread uses the number set here). torch allows the
    inter-op count to be set only before its first parallel work; when that has already happened it is left
    as it is (the server never uses inter-op parallelism).
    """
    import torch

    threads = int(threads)
    if threads < 0:
        raise ValueError(f"threads must be >= 0 (0: torch's own count, one per core), got {threads}")
    if threads > 0:
        torch.set_num_threads(threads)
    if torch.get_num_interop_threads() != 1:
        try:
            torch.set_num_interop_threads(1)
        except RuntimeError:  # inter-op work already started in this process: torch refuses a change
            pass
    return {"intra_op": torch.get_num_threads(), "inter_op": torch.get_num_interop_threads()}


@dataclass
class PolicyRequest:
    """One checked observation.

    Attributes:
        observation: the observation dict of ``spatialvla.observations`` (what ``processor_inputs`` takes):
            ``instruction``; one camera without extrinsics: ``image`` (H, W, 3) uint8, optional ``depth_m``
            (H, W) float32 metres (0 / NaN = invalid) and ``intrinsic`` (3, 3) float32 at the image's size;
            otherwise ``cameras``: ``{name: {"image", "depth_m"?, "intrinsic"?, "extrinsic"? (4, 4)
            T_robot_from_cam}}`` in camera order; ``state`` (D,) float64 when the model takes one.
        unnorm_key: the statistics key (resolved: always one of the processor's keys).
        has_depth: every camera has a depth map (else none has: the model's own depth estimate).
        has_intrinsic: every camera has intrinsics (else none has: the key's camera from the checkpoint).
    """

    observation: dict
    unnorm_key: str
    has_depth: bool = False
    has_intrinsic: bool = False

    @property
    def prompt(self) -> str:
        return self.observation["instruction"]

    @property
    def group(self) -> tuple[bool, bool]:
        """Requests with the same group share one model call: (has depth, has intrinsic)."""
        return (self.has_depth, self.has_intrinsic)


@dataclass
class BatchOutcome:
    """The answer to one request: ``actions`` (T, 7) float32 or ``error``; timing of its model call."""

    actions: np.ndarray | None
    error: Exception | None
    infer_ms: float
    batch_size: int


def _is_array(x: Any) -> bool:
    return isinstance(x, np.ndarray)


class PolicyEngine:
    """Validates requests and runs them through ``model.predict_action`` in batches.

    Args:
        model: a ``SpatialVLAForConditionalGeneration`` in eval mode (any device / dtype).
        processor: its ``SpatialVLAProcessor`` (statistics, grids, cameras).
        name: model name reported in the metadata.
        default_unnorm_key: statistics key for requests that send none (default: the processor's only
            key; with several keys and no default, requests must name one).
        keys: request key names.
        max_image_side: largest accepted image height / width (pixels).
        max_prompt_chars: longest accepted prompt.
        compile: passed to ``predict_action`` (``torch.compile`` the decode step).
    """

    def __init__(
        self,
        model,
        processor,
        *,
        name: str = "spatialvla",
        default_unnorm_key: str | None = None,
        keys: ObservationKeys | None = None,
        max_image_side: int = 4096,
        max_prompt_chars: int = 1024,
        compile: bool = False,
    ) -> None:
        self.model, self.processor = model, processor
        self.name = str(name)
        self.keys = keys or ObservationKeys()
        self.max_image_side, self.max_prompt_chars = int(max_image_side), int(max_prompt_chars)
        self.compile = bool(compile)
        self.unnorm_keys = list(processor.unnorm_keys)
        if default_unnorm_key is None and len(self.unnorm_keys) == 1:
            default_unnorm_key = self.unnorm_keys[0]
        if default_unnorm_key is not None:
            default_unnorm_key = processor.resolve_unnorm_keys(default_unnorm_key, 1)[0]
        self.default_unnorm_key = default_unnorm_key
        self.chunk_size = int(processor.action_chunk_size)
        self.depth_required = getattr(model, "vision_zoe_model", None) is None
        self.device = next(model.parameters()).device
        self.layout = request_layout(model, processor, self.depth_required)

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_checkpoint(
        cls, path: str | Path, device: str = "cpu", dtype: str = "float32", **kwargs
    ) -> PolicyEngine:
        """Load a checkpoint folder (Hub layout) with ``AutoModel`` / ``AutoProcessor`` (trust_remote_code).

        Args:
            path: checkpoint folder.
            device: torch device (``cpu``, ``cuda``, ``cuda:1``).
            dtype: ``float32`` | ``bfloat16`` | ``float16``.
            kwargs: :class:`PolicyEngine` arguments.
        """
        import torch
        from transformers import AutoModel, AutoProcessor

        path = Path(path)
        if not (path / "config.json").is_file():
            raise FileNotFoundError(f"{path} is not a checkpoint folder (no config.json)")
        dtypes = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
        if dtype not in dtypes:
            raise ValueError(f"unknown dtype {dtype!r}; choose from {sorted(dtypes)}")
        processor = AutoProcessor.from_pretrained(str(path), trust_remote_code=True)
        model = AutoModel.from_pretrained(str(path), trust_remote_code=True, dtype=dtypes[dtype])
        model = model.to(device).eval()
        kwargs.setdefault("name", path.resolve().name)
        return cls(model, processor, **kwargs)

    # ------------------------------------------------------------------ metadata
    def metadata(self) -> dict:
        """The metadata frame sent on connect (msgpack-able): the model, its chunk, its statistics keys and
        what a request must carry (``cameras`` in camera order, ``state_dim``, ``use_extrinsics``,
        ``depth_required``, ``required_keys`` / ``optional_keys``)."""
        k, layout = self.keys, self.layout
        required, optional = self._request_keys()
        return {
            "server": "spatialvla-serve",
            "protocol": "openpi-websocket-msgpack-numpy",
            "model": self.name,
            "model_class": type(self.model).__name__,
            "action_chunk_size": self.chunk_size,
            "action_dim": len(ACTION_NAMES),
            "action_names": list(ACTION_NAMES),
            "unnorm_keys": self.unnorm_keys,
            "default_unnorm_key": self.default_unnorm_key,
            "image_size": int(self.processor.image_size),
            "cameras": list(layout.cameras),
            "num_views": len(layout.cameras),
            "state_dim": layout.state_dim,
            "use_extrinsics": layout.use_extrinsics,
            "depth_required": self.depth_required,
            "device": str(self.device),
            "dtype": str(next(self.model.parameters()).dtype).removeprefix("torch."),
            "torch_threads": _torch_threads(),
            "observation_keys": {name: v for name, v in asdict(k).items() if name != "ignored"},
            "required_keys": required,
            "optional_keys": optional,
            "ignored_keys": list(k.ignored),
        }

    def _request_keys(self) -> tuple[list[str], list[str]]:
        """(required, optional) request keys of this model (the single-camera keys for one camera without
        extrinsics, else the per-camera keys)."""
        k, layout = self.keys, self.layout
        if layout.per_camera:
            per = {e: [k.camera_key(e, c) for c in layout.cameras] for e in CAMERA_FIELDS}
            required = per["image"] + [k.prompt]
            required += per["depth_m"] if self.depth_required else []
            required += per["extrinsic"] if layout.use_extrinsics else []
            several = len(layout.cameras) > 1  # one K per view: no fallback to the checkpoint's camera
            required += per["intrinsic"] if several else []
            optional = ([] if self.depth_required else per["depth_m"]) + ([] if several else per["intrinsic"])
        else:
            required = [k.image, k.prompt] + ([k.depth] if self.depth_required else [])
            optional = ([] if self.depth_required else [k.depth]) + [k.intrinsic]
        required += [k.state] if layout.state_dim else []
        if self.default_unnorm_key is None:
            required.append(k.unnorm_key)
        else:
            optional.append(k.unnorm_key)
        return required, optional

    # ------------------------------------------------------------------ validation
    def parse_request(self, obs: Any) -> PolicyRequest:
        """A decoded message -> :class:`PolicyRequest`; :class:`RequestError` naming the problem."""
        if not isinstance(obs, Mapping):
            raise RequestError(
                f"a request must be a msgpack map of observation keys, got {type(obs).__name__}; "
                f"expected keys: {self._request_keys()[0]}"
            )
        self._check_unknown_keys(obs)
        cameras = self._cameras(obs)
        prompt = self._prompt(obs)
        key = self._unnorm_key(obs.get(self.keys.unnorm_key))
        has_depth = self._check_depths(cameras)
        has_k = self._all_or_none(cameras, "intrinsic")
        if not has_k and (len(cameras) > 1 or not self._has_camera(key)):
            why = (
                f"a model with several cameras {list(cameras)} needs every camera's intrinsics"
                if len(cameras) > 1
                else f"the checkpoint has no camera intrinsics for unnorm_key {key!r}"
            )
            raise RequestError(
                f"{why}: send {self._entry_keys(cameras, 'intrinsic')} as (3, 3) float32 arrays at each "
                "image's size"
            )
        observation: dict[str, Any] = {"instruction": prompt}
        if self.layout.per_camera:
            observation["cameras"] = cameras
        else:
            observation.update(next(iter(cameras.values())))
        state = self._state(obs)
        if state is not None:
            observation["state"] = state
        return PolicyRequest(observation, key, has_depth=has_depth, has_intrinsic=has_k)

    def _camera_of(self, name: str) -> tuple[str, str] | None:
        """``(entry, camera)`` of a per-camera key (``observation/images/wrist`` -> ``("image", "wrist")``),
        None for any other key."""
        for entry, field in CAMERA_FIELDS.items():
            prefix = getattr(self.keys, field) + "/"
            if name.startswith(prefix):
                return entry, name[len(prefix) :]
        return None

    def _check_unknown_keys(self, obs: Mapping) -> None:
        """Per-camera keys must name one of the model's cameras; keys that look like typos of ours are
        errors; other unknown keys are ignored (openpi extras)."""
        known = self.keys.known()
        cameras = list(self.layout.cameras)
        per_camera = [self.keys.camera_key(e, c) for e in CAMERA_FIELDS for c in cameras]
        for name in obs:
            if not isinstance(name, str):
                raise RequestError(f"request keys must be strings, got {brief(name)}; expected keys: {known}")
            if name in known or name in self.keys.ignored:
                continue
            entry_camera = self._camera_of(name)
            if entry_camera is not None:
                if entry_camera[1] not in cameras:
                    raise RequestError(
                        f"unknown camera {entry_camera[1]!r} in key {name!r}; this model's cameras: {cameras}"
                    )
                continue
            close = difflib.get_close_matches(name, known + per_camera, n=1, cutoff=0.9)
            if close:
                raise RequestError(f"unknown key {name!r} (did you mean {close[0]!r}?); keys read: {known}")

    def _cameras(self, obs: Mapping) -> dict[str, dict[str, np.ndarray]]:
        """The request's cameras in camera order: ``{name: {"image", "depth_m"?, "intrinsic"?,
        "extrinsic"?}}``, each entry checked (shape, dtype; values are the processor's check)."""
        k, cameras = self.keys, list(self.layout.cameras)
        flat = [x for x in (k.image, k.depth, k.intrinsic) if x in obs]
        per = [x for x in obs if isinstance(x, str) and self._camera_of(x) is not None]
        if flat and per:
            raise RequestError(
                f"send either the single-camera keys {flat} or the per-camera keys {per}, not both"
            )
        if flat and self.layout.per_camera:
            why = f"{len(cameras)} cameras {cameras}" if len(cameras) > 1 else "extrinsics (use_extrinsics)"
            raise RequestError(
                f"this model takes {why}: send {[k.camera_key('image', c) for c in cameras]} (and the "
                f"matching {k.depths}/..., {k.intrinsics}/..., {k.extrinsics}/... keys) instead of the "
                f"single-camera keys {flat}"
            )
        if not per and not self.layout.per_camera:
            return {cameras[0]: self._camera_entries(obs, cameras[0], flat=True)}
        missing = [c for c in cameras if k.camera_key("image", c) not in obs]
        if missing:
            raise RequestError(
                f"missing camera(s) {missing}: send {[k.camera_key('image', c) for c in missing]} as (H, W, 3) "
                f"uint8 RGB; this model's cameras: {cameras}"
            )
        return {c: self._camera_entries(obs, c, flat=False) for c in cameras}

    def _camera_entries(self, obs: Mapping, camera: str, flat: bool) -> dict[str, np.ndarray]:
        """One camera's checked entries, from the single-camera keys (``flat``) or its per-camera keys."""
        k = self.keys
        name = {e: (k.flat_key(e) if flat else None) or k.camera_key(e, camera) for e in CAMERA_FIELDS}
        if name["image"] not in obs:
            raise RequestError(
                f"missing key {name['image']!r}: an (H, W, 3) uint8 RGB image; keys sent: {brief(list(obs))}"
            )
        image = self._image(obs[name["image"]], name["image"])
        out = {"image": image}
        if obs.get(name["depth_m"]) is not None:
            out["depth_m"] = self._depth(obs[name["depth_m"]], image.shape[:2], name["depth_m"])
        if obs.get(name["intrinsic"]) is not None:
            out["intrinsic"] = self._matrix(obs[name["intrinsic"]], (3, 3), name["intrinsic"])
        extrinsic = None if flat else obs.get(name["extrinsic"])
        if extrinsic is not None and not self.layout.use_extrinsics:
            raise RequestError(
                f"this model takes no extrinsics (use_extrinsics=False: each camera's points stay in its own "
                f"frame); remove {name['extrinsic']!r}"
            )
        if self.layout.use_extrinsics:
            if extrinsic is None:
                raise RequestError(
                    f"missing key {name['extrinsic']!r}: this model needs every camera's (4, 4) "
                    "T_robot_from_cam (OpenCV camera axes, metres)"
                )
            out["extrinsic"] = self._matrix(extrinsic, (4, 4), name["extrinsic"])
        return out

    def _entry_keys(self, cameras: Mapping, entry: str) -> list[str]:
        """The request keys of ``entry`` for ``cameras`` (single-camera or per-camera names)."""
        if not self.layout.per_camera:
            return [self.keys.flat_key(entry)]
        return [self.keys.camera_key(entry, c) for c in cameras]

    def _all_or_none(self, cameras: Mapping[str, Mapping], entry: str) -> bool:
        """True when every camera has ``entry``, False when none has; RequestError when only some have."""
        given = [c for c, cam in cameras.items() if entry in cam]
        if given and len(given) < len(cameras):
            missing = [c for c in cameras if c not in given]
            raise RequestError(
                f"send {entry!r} for every camera or for none: given for {given}, missing for {missing} "
                f"(keys {[self.keys.camera_key(entry, c) for c in missing]})"
            )
        return bool(given)

    def _check_depths(self, cameras: Mapping[str, Mapping]) -> bool:
        """Whether the request has depth maps (all cameras or none); required without a depth model."""
        if self.depth_required and any("depth_m" not in cam for cam in cameras.values()):
            missing = [c for c, cam in cameras.items() if "depth_m" not in cam]
            raise RequestError(
                f"this checkpoint has no depth model (use_vision_zoe=False): send "
                f"{self._entry_keys(missing, 'depth_m')} as (H, W) float32 depth maps in metres, each of its "
                "image's size"
            )
        return self._all_or_none(cameras, "depth_m")

    def _image(self, x: Any, name: str) -> np.ndarray:
        """The (H, W, 3) uint8 image sent as ``name``."""
        if not _is_array(x):
            raise RequestError(f"{name!r} must be an (H, W, 3) uint8 numpy array, got {type(x).__name__}")
        if x.ndim == 3 and x.shape[0] == 3 and x.shape[-1] != 3:
            raise RequestError(
                f"{name!r} must be (H, W, 3) channels-last, got {x.shape}: transpose (3, H, W) to (H, W, 3)"
            )
        if x.ndim != 3 or x.shape[-1] != 3:
            raise RequestError(f"{name!r} must be (H, W, 3) RGB, got shape {x.shape}")
        if x.dtype != np.uint8:
            raise RequestError(f"{name!r} must be uint8 (0..255), got dtype {x.dtype}")
        h, w = x.shape[:2]
        if not (1 <= h <= self.max_image_side and 1 <= w <= self.max_image_side):
            raise RequestError(f"{name!r} is {h}x{w}; height and width must be in [1, {self.max_image_side}]")
        return x

    def _prompt(self, obs: Mapping) -> str:
        """The instruction string."""
        name = self.keys.prompt
        if name not in obs:
            raise RequestError(f"missing key {name!r}: the instruction (str)")
        p = obs[name]
        if isinstance(p, np.ndarray) and p.dtype.kind == "U" and p.ndim == 0:
            p = str(p)
        if not isinstance(p, str):
            raise RequestError(f"{name!r} must be a str, got {type(p).__name__}")
        if len(p) > self.max_prompt_chars:
            raise RequestError(
                f"{name!r} has {len(p)} characters; at most {self.max_prompt_chars} are accepted"
            )
        return p

    def _unnorm_key(self, value: Any) -> str:
        """The statistics key: the request's (a str, resolved by the processor) or the default."""
        name = self.keys.unnorm_key
        if value is None:
            if self.default_unnorm_key is None:
                raise RequestError(
                    f"send {name!r}: this checkpoint has several statistics keys {self.unnorm_keys}"
                )
            return self.default_unnorm_key
        if not isinstance(value, str):
            raise RequestError(
                f"{name!r} must be a str, one of {self.unnorm_keys}; got {type(value).__name__}"
            )
        with processor_errors():
            return self.processor.resolve_unnorm_keys(value, 1)[0]

    def _depth(self, x: Any, hw: tuple[int, int], name: str) -> np.ndarray:
        """(H, W) float32 metres at the image's size, sent as ``name``."""
        if not _is_array(x) or x.dtype.kind != "f":
            what = f"dtype {x.dtype}" if _is_array(x) else type(x).__name__
            raise RequestError(f"{name!r} must be a float32 numpy array (metres), got {what}")
        if x.ndim == 3 and x.shape[-1] == 1:
            x = x[..., 0]
        if x.shape != tuple(hw):
            raise RequestError(f"{name!r} must be (H, W) = {tuple(hw)} like the image, got shape {x.shape}")
        return x.astype(np.float32)

    def _matrix(self, x: Any, shape: tuple[int, int], name: str) -> np.ndarray:
        """A numeric matrix of ``shape`` sent as ``name`` (intrinsics (3, 3) at the image's size, extrinsics
        (4, 4) T_robot_from_cam), as float32; its values are the processor's check."""
        if isinstance(x, (list, tuple)):
            try:
                x = np.asarray(x, dtype=np.float64)
            except (TypeError, ValueError):
                raise RequestError(f"{name!r} must be a {shape} float array, got {brief(x)}") from None
        if not _is_array(x) or x.dtype.kind not in "iuf":
            raise RequestError(f"{name!r} must be a {shape} float array, got {type(x).__name__}")
        if x.shape != shape:
            raise RequestError(f"{name!r} must be {shape}, got shape {x.shape}")
        return x.astype(np.float32)

    def _state(self, obs: Mapping) -> np.ndarray | None:
        """The (D,) float64 robot state (raw: the processor normalises it), or None for a model without
        a state input (which refuses one)."""
        name, dim = self.keys.state, self.layout.state_dim
        x = obs.get(name)
        if dim == 0:
            if x is not None:
                raise RequestError(
                    f"this model takes no robot state (state_dim 0): remove {name!r}; keys read: "
                    f"{sum(self._request_keys(), [])}"
                )
            return None
        if x is None:
            raise RequestError(f"missing key {name!r}: the robot state, a ({dim},) float32 array")
        if isinstance(x, (list, tuple)):
            try:
                x = np.asarray(x, dtype=np.float64)
            except (TypeError, ValueError):
                raise RequestError(f"{name!r} must be a ({dim},) float array, got {brief(x)}") from None
        if not _is_array(x) or x.dtype.kind not in "iuf":
            what = f"dtype {x.dtype}" if _is_array(x) else type(x).__name__
            raise RequestError(f"{name!r} must be a ({dim},) float array, got {what}")
        if x.shape != (dim,):
            raise RequestError(f"{name!r} must have shape ({dim},) (this model's state_dim), got {x.shape}")
        return x.astype(np.float64)  # as processor_inputs takes it: a float64 state is not rounded

    def _has_camera(self, key: str) -> bool:
        cams = getattr(self.processor, "intrinsic_config", {}) or {}
        return key in cams or "default" in cams

    # ------------------------------------------------------------------ inference
    def encode(self, requests: Sequence[PolicyRequest]) -> dict:
        """The processor's inputs for requests of one group (``observations.processor_inputs`` of their
        observation dicts; its and the processor's checks raise ``RequestError``)."""
        from ..observations import processor_inputs

        group = {r.group for r in requests}
        if len(group) != 1:
            raise ValueError(f"encode() needs requests of one group (depth, intrinsic given), got {group}")
        with processor_errors():
            observations = [r.observation for r in requests]
            kwargs = processor_inputs(self.processor, observations, use_extrinsics=self.layout.use_extrinsics)
            inputs = self.processor(**kwargs, unnorm_key=[r.unnorm_key for r in requests])
        return {k: v.to(self.device) if hasattr(v, "to") else v for k, v in inputs.items()}

    def run(self, inputs: dict, unnorm_keys: list[str]) -> np.ndarray:
        """One ``predict_action`` call on encoded inputs: (B, T, 7) float32 actions."""
        import torch

        extra = {"compile": True} if self.compile else {}  # older remote code has no compile argument
        with torch.inference_mode():
            out = self.model.predict_action(
                **inputs, processor=self.processor, unnorm_key=unnorm_keys, **extra
            )
        return out.actions.detach().to(torch.float32).cpu().numpy()

    def predict(self, requests: Sequence[PolicyRequest]) -> np.ndarray:
        """One processor + ``predict_action`` call for requests of one group: (B, T, 7) float32."""
        return self.run(self.encode(requests), [r.unnorm_key for r in requests])

    def infer_batch(self, requests: Sequence[PolicyRequest]) -> list[BatchOutcome]:
        """Answer every request (one model call per group); an error reaches only the request that caused
        it (a request the processor refuses is found by encoding the group's requests one by one, a failing
        model call is retried one by one). Never raises."""
        outcomes: list[BatchOutcome | None] = [None] * len(requests)
        groups: dict[tuple[bool, bool], list[int]] = {}
        for i, r in enumerate(requests):
            groups.setdefault(r.group, []).append(i)
        for idx in groups.values():
            for i, outcome in zip(idx, self._run_group([requests[i] for i in idx])):
                outcomes[i] = outcome
        return outcomes  # type: ignore[return-value]

    def _run_group(self, requests: list[PolicyRequest]) -> list[BatchOutcome]:
        t0 = time.perf_counter()
        try:
            inputs = self.encode(requests)
        except RequestError as exc:
            if len(requests) == 1:
                return [BatchOutcome(None, exc, (time.perf_counter() - t0) * 1e3, 1)]
            return self._without_refused(requests)
        try:
            actions = self.run(inputs, [r.unnorm_key for r in requests])
        except Exception as exc:
            if len(requests) > 1:
                return [o for r in requests for o in self._run_group([r])]
            return [BatchOutcome(None, exc, (time.perf_counter() - t0) * 1e3, 1)]
        ms = (time.perf_counter() - t0) * 1e3
        return [BatchOutcome(a, None, ms, len(requests)) for a in actions]

    def _without_refused(self, requests: list[PolicyRequest]) -> list[BatchOutcome]:
        """The processor refused a group: its errors for the requests it refuses alone, one model call for
        the others."""
        outcomes: list[BatchOutcome | None] = [None] * len(requests)
        good: list[int] = []
        for i, r in enumerate(requests):
            try:
                self.encode([r])
                good.append(i)
            except Exception as exc:
                outcomes[i] = BatchOutcome(None, exc, 0.0, 1)
        if len(good) == len(requests):  # refused only together: answer them one by one
            return [o for r in requests for o in self._run_group([r])]
        if good:
            for i, outcome in zip(good, self._run_group([requests[i] for i in good])):
                outcomes[i] = outcome
        return outcomes  # type: ignore[return-value]


def request_layout(model, processor, depth_required: bool) -> RequestLayout:
    """What requests to this model must carry: the processor's ``camera_names`` (camera order) and
    ``state_dim``, the model config's ``use_extrinsics`` (a model or processor from before several cameras:
    one camera ``image``, no state, no extrinsics)."""
    cameras = tuple(str(c) for c in (getattr(processor, "camera_names", None) or ["image"]))
    return RequestLayout(
        cameras=cameras,
        state_dim=int(getattr(processor, "state_dim", 0) or 0),
        use_extrinsics=bool(getattr(getattr(model, "config", None), "use_extrinsics", False)),
        depth_required=bool(depth_required),
    )


def _torch_threads() -> int:
    import torch

    return int(torch.get_num_threads())


@contextmanager
def processor_errors():
    """The processor's ``ValueError`` / ``TypeError`` -> :class:`RequestError` with its message."""
    try:
        yield
    except RequestError:
        raise
    except (ValueError, TypeError) as exc:
        raise RequestError(str(exc)) from exc
