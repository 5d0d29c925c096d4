"""The model side of the server: request validation and one batched ``predict_action`` call.

:class:`PolicyEngine` turns a decoded request dict (the keys of :mod:`.protocol`) into a
:class:`PolicyRequest` and runs lists of them through the processor and the model's fast path. Requests
that carry the same optional inputs (depth given or not, intrinsics given or not) share one model call;
the model is batch-invariant (left padding, per-sample statistics keys), so every request gets exactly
the chunk it would get alone.

The engine checks only what the wire decides: the keys (missing, misspelt, required by this checkpoint),
the types and sizes of their values (uint8 (H, W, 3) image within ``max_image_side``, str prompt within
``max_prompt_chars``, float depth of the image's size, (3, 3) numeric intrinsics, str statistics key).
Everything about the values themselves (statistics key, intrinsics validity, depth range, ...) is the
processor's check; its ``ValueError`` / ``TypeError`` becomes a :class:`RequestError` with its message, for
the request that caused it only.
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
from .protocol import ACTION_NAMES, ObservationKeys, RequestError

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
        image: (H, W, 3) uint8 RGB.
        prompt: the instruction.
        unnorm_key: the statistics key (resolved: always one of the processor's keys).
        depth: (H, W) float32 metres (0 / NaN = invalid), or None (the model's own depth estimate).
        intrinsic: (3, 3) float32 at the image's size, or None (the key's camera from the checkpoint).
    """

    image: np.ndarray
    prompt: str
    unnorm_key: str
    depth: np.ndarray | None = None
    intrinsic: np.ndarray | None = None

    @property
    def group(self) -> tuple[bool, bool]:
        """Requests with the same group share one model call: (has depth, has intrinsic)."""
        return (self.depth is not None, self.intrinsic is not None)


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
        """The metadata frame sent on connect (msgpack-able)."""
        k = self.keys
        required = [k.image, k.prompt] + ([k.depth] if self.depth_required else [])
        if self.default_unnorm_key is None:
            required.append(k.unnorm_key)
        optional = [x for x in k.known() if x not in required]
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
            "depth_required": self.depth_required,
            "device": str(self.device),
            "dtype": str(next(self.model.parameters()).dtype).removeprefix("torch."),
            "torch_threads": _torch_threads(),
            "observation_keys": {name: v for name, v in asdict(k).items() if name != "ignored"},
            "required_keys": required,
            "optional_keys": optional,
            "ignored_keys": list(k.ignored),
        }

    # ------------------------------------------------------------------ validation
    def parse_request(self, obs: Any) -> PolicyRequest:
        """A decoded message -> :class:`PolicyRequest`; :class:`RequestError` naming the problem."""
        if not isinstance(obs, Mapping):
            raise RequestError(
                f"a request must be a msgpack map of observation keys, got {type(obs).__name__}; "
                f"expected keys: {self.metadata()['required_keys']}"
            )
        self._check_unknown_keys(obs)
        k = self.keys
        image = self._image(obs)
        prompt = self._prompt(obs)
        key = self._unnorm_key(obs.get(k.unnorm_key))
        depth = self._depth(obs.get(k.depth), image.shape[:2])
        intrinsic = self._intrinsic(obs.get(k.intrinsic))
        if intrinsic is None and not self._has_camera(key):
            raise RequestError(
                f"the checkpoint has no camera intrinsics for unnorm_key {key!r}: send {k.intrinsic!r} "
                "as a (3, 3) float32 array at the image's size"
            )
        return PolicyRequest(image=image, prompt=prompt, unnorm_key=key, depth=depth, intrinsic=intrinsic)

    def _check_unknown_keys(self, obs: Mapping) -> None:
        """Keys that look like typos of ours are errors; other unknown keys are ignored (openpi extras)."""
        known = self.keys.known()
        for name in obs:
            if not isinstance(name, str):
                raise RequestError(f"request keys must be strings, got {brief(name)}; expected keys: {known}")
            if name in known or name in self.keys.ignored:
                continue
            close = difflib.get_close_matches(name, known, n=1, cutoff=0.9)
            if close:
                raise RequestError(f"unknown key {name!r} (did you mean {close[0]!r}?); keys read: {known}")

    def _image(self, obs: Mapping) -> np.ndarray:
        """The (H, W, 3) uint8 image."""
        name = self.keys.image
        if name not in obs:
            raise RequestError(
                f"missing key {name!r}: an (H, W, 3) uint8 RGB image; keys sent: {brief(list(obs))}"
            )
        x = obs[name]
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

    def _depth(self, x: Any, hw: tuple[int, int]) -> np.ndarray | None:
        """(H, W) float32 metres at the image's size, or None."""
        name = self.keys.depth
        if x is None:
            if self.depth_required:
                raise RequestError(
                    f"this checkpoint has no depth model (use_vision_zoe=False): send {name!r} as an "
                    f"(H, W) = {tuple(hw)} float32 depth map in metres"
                )
            return None
        if not _is_array(x) or x.dtype.kind != "f":
            what = f"dtype {x.dtype}" if _is_array(x) else type(x).__name__
            raise RequestError(f"{name!r} must be a float32 numpy array (metres), got {what}")
        if x.ndim == 3 and x.shape[-1] == 1:
            x = x[..., 0]
        if x.shape != tuple(hw):
            raise RequestError(f"{name!r} must be (H, W) = {tuple(hw)} like the image, got shape {x.shape}")
        return x.astype(np.float32)

    def _intrinsic(self, x: Any) -> np.ndarray | None:
        """(3, 3) float32 matrix at the image's size, or None (a valid pinhole K: checked by the processor)."""
        name = self.keys.intrinsic
        if x is None:
            return None
        if isinstance(x, (list, tuple)):
            try:
                x = np.asarray(x, dtype=np.float64)
            except (TypeError, ValueError):
                raise RequestError(f"{name!r} must be a (3, 3) float array, got {brief(x)}") from None
        if not _is_array(x) or x.dtype.kind not in "iuf":
            raise RequestError(f"{name!r} must be a (3, 3) float array, got {type(x).__name__}")
        if x.shape != (3, 3):
            raise RequestError(f"{name!r} must be (3, 3), got shape {x.shape}")
        return x.astype(np.float32)  # its values: the processor's check (validate_intrinsics)

    def _has_camera(self, key: str) -> bool:
        cams = getattr(self.processor, "intrinsic_config", {}) or {}
        return key in cams or "default" in cams

    # ------------------------------------------------------------------ inference
    def encode(self, requests: Sequence[PolicyRequest]) -> dict:
        """The processor's inputs for requests of one group (its checks raise ``RequestError``)."""
        group = {r.group for r in requests}
        if len(group) != 1:
            raise ValueError(f"encode() needs requests of one group (depth, intrinsic given), got {group}")
        has_depth, has_k = group.pop()
        with processor_errors():
            inputs = self.processor(
                images=[r.image for r in requests],
                text=[r.prompt for r in requests],
                unnorm_key=[r.unnorm_key for r in requests],
                depth=[r.depth for r in requests] if has_depth else None,
                intrinsic=np.stack([r.intrinsic for r in requests]) if has_k else None,
            )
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
