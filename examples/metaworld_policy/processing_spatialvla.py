"""SpatialVLA processor: prompt, images, intrinsics, depth, statistics and action tokens.

A ``trust_remote_code`` Hub file: it imports the rest of the package only relatively.

Prompt (released layout, SPEC 6): ``"<image>" * 256 + "<bos>" + instruction.lower() + "\\n"``; in
training the suffix is the ``k*T`` action tokens + ``<eos>`` (``k`` tokens per step: 3 for the adaptive
grids, 7 for the linear baseline; see ``action_token_layout``). Batches are left padded by default.

Loading a released checkpoint folder unchanged (``SpatialVLAProcessor.from_pretrained(folder)``):

* ``processor_config.json`` holds the extra state (statistics, bin_policy, intrinsic_config, ...), which
  are named ``__init__`` parameters here (``ProcessorMixin`` rejects unknown keys).
* The released image processor lives in the legacy separate ``preprocessor_config.json``: when
  ``processor_config.json`` has no nested ``image_processor`` entry, transformers 5 loads the image
  processor with ``AutoImageProcessor`` from that file. Saving writes the v5 layout (image processor
  nested in ``processor_config.json``), which loads the same way.
* The tokenizer is loaded verbatim from ``tokenizer.json`` (``PreTrainedTokenizerFast``). transformers 5
  maps ``tokenizer_class: GemmaTokenizer`` to a class that rebuilds the model from the vocabulary (a
  WordLevel tokenizer such as the fixture's becomes a BPE with other ids), so ``from_pretrained`` loads
  the tokenizer itself unless one is passed.
* The image processor is loaded with the PIL backend (the released bicubic numerics) unless
  ``backend="torchvision"`` is passed. ``save_pretrained`` copies this file and ``action_tokenizer.py``
  and writes ``auto_map`` (``register_for_auto_class``), so ``AutoProcessor(..., trust_remote_code=True)``
  works where ``spatialvla`` is not installed.

Conventions (decisions):

* Instructions are lower-cased (the training data was) and otherwise kept exactly as given; the
  tokenizer itself does not lower-case. ``lowercase=False`` turns this off.
* Intrinsics: ``intrinsic=`` is given at each image's own size and scaled by (224/W, 224/H) of that image;
  without it the camera of ``intrinsic_config[unnorm_key]`` is scaled by its recorded width/height (the
  released rule; a missing key falls back to ``"default"`` with a warning, ``None`` -> ``"default"``).
  Scaling is done in float32 exactly as released.
* Depth: masked area resize (see :func:`resize_depths`), invalid (0 / NaN) pixels never leak into valid ones.
* ``decode_actions``: a length that is not a multiple of ``k`` raises; ``on_invalid="clip"`` reproduces the
  released behaviour (truncate / zero-pad to ``k * action_chunk_size``, clip each id into its slot).
* Slot information (tokens per step, the ids each slot may emit, slot names) comes only from
  ``action_token_layout`` (an ``ActionTokenLayout`` built by the action tokenizer).
"""

from __future__ import annotations

import copy
import inspect
import itertools
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from transformers import BatchFeature, PreTrainedTokenizerFast
from transformers.processing_utils import ProcessorMixin

from .action_tokenizer import ActionTokenLayout, build_action_tokenizer
from .ego3d import scale_intrinsics

IMAGE_TOKEN = "<image>"
ACTION_TOKEN_FORMAT = "<ACTION{:05d}>"
IGNORE_INDEX = -100
_HUB_KWARGS = ("cache_dir", "force_download", "local_files_only", "token", "revision", "subfolder", "proxies")


# ----------------------------------------------------------------------------------------------------
# small pure helpers
# ----------------------------------------------------------------------------------------------------
def _to_numpy(x) -> np.ndarray:
    """torch / numpy / nested lists -> numpy (no copy where possible)."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _jsonable(x):
    """Nested numpy / torch values -> plain Python lists, floats, ints and bools (for the JSON config)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, torch.Tensor, np.generic)):
        return _to_numpy(x).tolist()
    return x


def _depth_planes(depth_m) -> np.ndarray:
    """One depth map (H,W) or (1,H,W) -> (2,H,W) float32: [depth with invalid set to 0, validity]."""
    d = _to_numpy(depth_m).astype(np.float32)
    if d.ndim == 3 and d.shape[0] == 1:
        d = d[0]
    if d.ndim != 2:
        raise ValueError(f"each depth map must be (H, W) (or (1, H, W)), got shape {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    return np.stack([np.where(valid, d, np.float32(0)), valid.astype(np.float32)])


def resize_depths(depth_maps: Sequence, size: int = 224) -> torch.Tensor:
    """Resize B depth maps (each (H_i,W_i), metres) to (B,1,size,size), keeping invalid pixels invalid.

    Rule ("masked area"): each output pixel is the mean of the *valid* input pixels it covers
    (``adaptive_avg_pool2d`` of ``depth * valid`` divided by that of ``valid``); it is 0 (invalid) when it
    covers no valid pixel. Invalid = 0, negative or NaN/inf. Downsampling therefore averages like
    ``mode="area"`` without letting holes pull depths towards 0; upsampling (an output pixel inside one
    input pixel) copies the covering pixel's depth. Maps of equal size are pooled in one call.

    Returns:
        (B,1,size,size) float32 tensor, metres, 0 where invalid.
    """
    planes = [_depth_planes(d) for d in depth_maps]
    out = torch.zeros(len(planes), 1, size, size)
    groups: dict[tuple, list[int]] = {}
    for i, p in enumerate(planes):
        groups.setdefault(p.shape, []).append(i)
    for idx in groups.values():
        pooled = F.adaptive_avg_pool2d(torch.from_numpy(np.stack([planes[i] for i in idx])), size)
        num, den = pooled[:, :1], pooled[:, 1:]
        out[idx] = torch.where(den > 0, num / den.clamp_min(1e-12), torch.zeros_like(num))
    return out


def resize_depth(depth_m, size: int = 224) -> torch.Tensor:
    """One depth map (H,W) in metres -> (1,size,size) float32 (rule in :func:`resize_depths`)."""
    return resize_depths([depth_m], size)[0]


def _as_list(x, name: str) -> list:
    """A single item or a sequence of items -> list."""
    if x is None:
        raise ValueError(f"`{name}` is required")
    if isinstance(x, (str, Image.Image)):
        return [x]
    if isinstance(x, (np.ndarray, torch.Tensor)):
        return [x] if x.ndim == 3 else list(x)
    return list(x)


def _to_pil(image) -> Image.Image:
    """PIL image or (H,W,3) uint8 array/tensor -> RGB PIL image."""
    if isinstance(image, Image.Image):
        return image if image.mode == "RGB" else image.convert("RGB")
    arr = _to_numpy(image)
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise ValueError(f"images must be PIL images or (H, W, 3) uint8 arrays, got shape {arr.shape}")
    if arr.dtype != np.uint8:
        raise ValueError(f"image arrays must be uint8 (0..255), got {arr.dtype}")
    return Image.fromarray(arr, mode="RGB")


def _per_sample_keys(unnorm_key, batch_size: int) -> list:
    """``None`` / one key / one key per sample -> list of ``batch_size`` keys."""
    if unnorm_key is None or isinstance(unnorm_key, str):
        return [unnorm_key] * batch_size
    keys = list(unnorm_key)
    if len(keys) != batch_size:
        raise ValueError(f"got {len(keys)} unnorm keys for a batch of {batch_size}")
    return keys


def _place_rows(rows: list[list[int]], suffix: np.ndarray | None, pad_value: int, left: bool):
    """Pack variable-length prompt rows (+ a fixed-length suffix) into a padded (B, L) matrix.

    Args:
        rows: B prompt id lists.
        suffix: (B, S) ids appended after each prompt, or None.
        pad_value: fill value.
        left: pad on the left (True) or right.

    Returns:
        (out (B,L) int64, prompt_mask (B,L) bool, suffix_mask (B,L) bool)
    """
    lens = np.fromiter((len(r) for r in rows), dtype=np.int64, count=len(rows))
    s = 0 if suffix is None else suffix.shape[1]
    total = lens + s
    width = int(total.max()) if len(rows) else 0
    pos = np.arange(width)[None, :]
    start = (width - total)[:, None] if left else np.zeros_like(total)[:, None]
    prompt_mask = (pos >= start) & (pos < start + lens[:, None])
    suffix_mask = (pos >= start + lens[:, None]) & (pos < start + total[:, None])
    out = np.full((len(rows), width), pad_value, dtype=np.int64)
    out[prompt_mask] = np.fromiter(itertools.chain.from_iterable(rows), dtype=np.int64, count=int(lens.sum()))
    if suffix is not None:
        out[suffix_mask] = suffix.reshape(-1)
    return out, prompt_mask, suffix_mask


# ----------------------------------------------------------------------------------------------------
# the processor
# ----------------------------------------------------------------------------------------------------
class SpatialVLAProcessor(ProcessorMixin):
    """Image processor (SigLIP, 224, rescale 1/255, no normalisation) + tokenizer + action grids + state.

    Args:
        image_processor: a SigLIP image processor (``do_normalize=False``: normalisation is in the model).
        tokenizer: a tokenizer holding ``<image>``, ``<bos>``, ``<eos>`` and the contiguous
            ``<ACTION00000>`` .. ``<ACTION{V-1}>`` tokens (V = action vocabulary).
        statistics: ``{key: {"action": {"q01", "q99", "mask", ...}, "proprio": ..., ...}}``.
        bin_policy: edge lists ``{"translation": {theta_bins, phi_bins, r_bins}, "rotation": {...}}``;
            the action grids are built from it and never recomputed.
        intrinsic_config: ``{key: {"intrinsic": 3x3, "height": H, "width": W}}`` (the camera of each
            dataset at its recorded resolution); a ``"default"`` entry is the fallback.
        action_config: ``{"num_bins": {...}, "distribution", "use_spherical"}``.
        num_obs_steps, obs_delta: observation history settings (stored for the data pipeline).
        action_chunk_size: T, steps per chunk.
        min_sigma: Gaussian sigma floor used when the grids were fitted (stored).
        chat_template: unused, accepted for ``ProcessorMixin`` compatibility.
    """

    def __init__(
        self,
        image_processor=None,
        tokenizer=None,
        statistics: dict | None = None,
        bin_policy: dict | None = None,
        intrinsic_config: dict | None = None,
        action_config: dict | None = None,
        num_obs_steps: int = 1,
        obs_delta: int = 1,
        action_chunk_size: int = 4,
        min_sigma: float = 0.0,
        chat_template=None,
    ):
        super().__init__(image_processor, tokenizer, chat_template=chat_template)
        self.statistics = _jsonable(copy.deepcopy(statistics or {}))
        self.bin_policy = _jsonable(copy.deepcopy(bin_policy)) if bin_policy is not None else None
        self.intrinsic_config = _jsonable(copy.deepcopy(intrinsic_config or {}))
        self.action_config = _jsonable(copy.deepcopy(action_config or {}))
        self.num_obs_steps = int(num_obs_steps)
        self.obs_delta = int(obs_delta)
        self.action_chunk_size = int(action_chunk_size)
        self.min_sigma = float(min_sigma)
        self.num_image_tokens = int(getattr(image_processor, "image_seq_length", None) or 256)
        self.image_size = self._image_size(image_processor)
        self.action_tokenizer = self._build_action_tokenizer()
        self.action_token_begin_idx = self._find_action_token_begin()

    # ---------------------------------------------------------------- construction helpers
    @staticmethod
    def _image_size(image_processor) -> int:
        size = getattr(image_processor, "size", None) or {}
        h, w = size.get("height", 224), size.get("width", 224)
        if h != w:
            raise ValueError(f"SpatialVLA needs a square model input, image processor size is {size}")
        return int(h)

    def _build_action_tokenizer(self):
        """Grid (or linear) tokenizer from the saved ``bin_policy`` / ``action_config``; None without them."""
        if self.bin_policy is None:
            return None
        return build_action_tokenizer(self.bin_policy, self.action_config)

    @property
    def action_token_layout(self) -> ActionTokenLayout | None:
        """The :class:`ActionTokenLayout` of this processor's action tokenizer at its token ids (None when
        the processor has no bin policy / action tokens)."""
        if self.action_tokenizer is None or self.action_token_begin_idx is None:
            return None
        return self.action_tokenizer.token_layout(self.action_token_begin_idx)

    @property
    def tokens_per_step(self) -> int:
        """Action tokens per step ``k`` (3 for the adaptive grids, 7 for the linear baseline)."""
        self._require_actions()
        return self.action_token_layout.tokens_per_step

    def _find_action_token_begin(self) -> int | None:
        """Id of ``<ACTION00000>``; checks that the V action tokens are contiguous in the tokenizer."""
        if self.action_tokenizer is None or self.tokenizer is None:
            return None
        v = int(self.action_tokenizer.vocab_size)
        names = [ACTION_TOKEN_FORMAT.format(i) for i in range(v)]
        raw = self.tokenizer.convert_tokens_to_ids(names)
        ids = np.array([-1 if i is None else i for i in raw], dtype=np.int64)
        begin = int(ids[0])
        bad = np.flatnonzero((ids != begin + np.arange(v)) | (ids == self.tokenizer.unk_token_id))
        if begin < 0 or bad.size:
            first = names[int(bad[0])] if bad.size else names[0]
            raise ValueError(
                f"the tokenizer must hold the {v} action tokens {names[0]}..{names[-1]} with contiguous ids "
                f"(first problem: {first}); add them with tokenizer.add_tokens(..., special_tokens=True)"
            )
        return begin

    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path, **kwargs):
        """Load a processor folder (released layout with legacy ``preprocessor_config.json``, or ours).

        The tokenizer is read verbatim from ``tokenizer.json`` unless ``tokenizer=`` is given (see the
        module docstring for why ``AutoTokenizer`` is not used). The image processor uses the PIL backend
        (the released numerics) unless ``backend="torchvision"`` is passed.
        """
        if kwargs.get("tokenizer") is None:
            kwargs["tokenizer"] = cls._load_verbatim_tokenizer(pretrained_model_name_or_path, kwargs)
        # the released pixels come from PIL's bicubic resize; torchvision's differs, so pin PIL unless asked
        kwargs.setdefault("backend", "pil")
        return super().from_pretrained(pretrained_model_name_or_path, **kwargs)

    @staticmethod
    def _load_verbatim_tokenizer(path, kwargs: dict):
        """``tokenizer.json`` as saved (fast backend); ``AutoTokenizer`` only if there is no such file."""
        from transformers import AutoTokenizer

        hub = {k: kwargs[k] for k in _HUB_KWARGS if k in kwargs}
        try:
            return PreTrainedTokenizerFast.from_pretrained(path, **hub)
        except (OSError, ValueError):
            return AutoTokenizer.from_pretrained(path, **hub)

    @property
    def model_input_names(self) -> list[str]:
        """Keys of ``__call__``'s output that the model consumes."""
        return [
            "input_ids",
            "attention_mask",
            "token_type_ids",
            "pixel_values",
            "intrinsic",
            "depth",
            "labels",
        ]

    # ---------------------------------------------------------------- statistics / intrinsics
    @property
    def unnorm_keys(self) -> list[str]:
        """Dataset keys with statistics (valid ``unnorm_key`` values)."""
        return list(self.statistics)

    def add_statistics(self, key: str, stats: dict, intrinsic: dict | None = None) -> None:
        """Register (or replace) the statistics of one dataset/robot, optionally with its camera.

        Args:
            key: dataset key, e.g. ``"my_robot/1.0.0"``.
            stats: ``{"action": {"q01": [7], "q99": [7], "mask": [7], ...}, ...}`` (numpy ok).
            intrinsic: ``{"intrinsic": 3x3, "height": H, "width": W}`` at the recorded resolution.
        """
        action = stats.get("action") if isinstance(stats, dict) else None
        if not isinstance(action, dict) or not {"q01", "q99"} <= set(action):
            raise ValueError("stats must be {'action': {'q01': [7], 'q99': [7], 'mask': [7], ...}, ...}")
        q01, q99 = np.asarray(action["q01"], float), np.asarray(action["q99"], float)
        if q01.shape != (7,) or q99.shape != (7,):
            raise ValueError(f"action q01/q99 must have 7 values, got {q01.shape} / {q99.shape}")
        stats = _jsonable(copy.deepcopy(stats))
        stats["action"].setdefault("mask", [True] * 6 + [False])
        self.statistics[key] = stats
        if intrinsic is not None:
            self.intrinsic_config[key] = self._check_camera(key, _jsonable(intrinsic))

    @staticmethod
    def _check_camera(key: str, cam: dict) -> dict:
        if not isinstance(cam, dict) or not {"intrinsic", "height", "width"} <= set(cam):
            raise ValueError(f"intrinsic for {key!r} must be {{'intrinsic': 3x3, 'height': H, 'width': W}}")
        if np.asarray(cam["intrinsic"]).shape != (3, 3):
            raise ValueError(f"intrinsic for {key!r} must be 3x3")
        return cam

    def resolve_unnorm_keys(self, unnorm_key: str | Sequence[str] | None, batch_size: int) -> list[str]:
        """``batch_size`` statistics keys from one key, None (the only key) or one key per sample; raises
        ValueError listing the valid keys for an unknown or ambiguous key."""
        return [self._resolve_unnorm_key(k) for k in _per_sample_keys(unnorm_key, batch_size)]

    def _resolve_unnorm_key(self, unnorm_key: str | None) -> str:
        """Statistics key: ``None`` -> the only key; unknown or ambiguous -> ValueError listing the keys."""
        keys = self.unnorm_keys
        if unnorm_key is None:
            if len(keys) == 1:
                return keys[0]
            if not keys:
                raise ValueError("this processor holds no statistics; add some with add_statistics()")
            raise ValueError(f"several statistics are available, pass unnorm_key= one of {keys}")
        if unnorm_key not in self.statistics:
            raise ValueError(f"unknown unnorm_key {unnorm_key!r}; valid keys: {keys}")
        return unnorm_key

    def _camera_for(self, key: str | None) -> dict:
        """intrinsic_config entry of ``key`` (None -> "default" or the only entry; unknown -> "default")."""
        cfg = self.intrinsic_config
        if key is not None and key in cfg:
            return cfg[key]
        if "default" in cfg:
            if key is not None:
                warnings.warn(f"no intrinsics for {key!r}; using the 'default' camera", stacklevel=3)
            return cfg["default"]
        if key is None and len(cfg) == 1:
            return next(iter(cfg.values()))
        raise ValueError(
            f"no intrinsics for unnorm_key={key!r} and no 'default' entry; pass intrinsic= or use one of "
            f"{list(cfg)}"
        )

    def intrinsic_for(self, unnorm_key: str | None = None) -> np.ndarray:
        """The (3,3) float32 intrinsics of a dataset key scaled to the model input size."""
        cam = self._camera_for(unnorm_key)
        k = np.asarray(cam["intrinsic"], dtype=np.float32)  # float32 product: the released values
        return scale_intrinsics(k, (cam["height"], cam["width"]), (self.image_size, self.image_size))

    def _intrinsics(self, intrinsic, sizes: np.ndarray, keys: list) -> np.ndarray:
        """(B,3,3) float32 intrinsics at the model input size.

        Args:
            intrinsic: None (use each key's ``intrinsic_config`` camera), (3,3), (B,3,3) or a list of B
                3x3 matrices given **at each image's original size**.
            sizes: (B,2) original (width, height) of each image.
            keys: B unnorm keys (used when ``intrinsic`` is None).
        """
        b = len(keys)
        if intrinsic is None:
            return np.stack([self.intrinsic_for(k) for k in keys]).astype(np.float32)
        k = np.asarray(
            _to_numpy(intrinsic) if not isinstance(intrinsic, list) else [_to_numpy(m) for m in intrinsic]
        )
        if k.shape == (3, 3):
            k = np.broadcast_to(k, (b, 3, 3))
        if k.shape != (b, 3, 3):
            raise ValueError(f"intrinsic must be (3, 3) or ({b}, 3, 3), got {k.shape}")
        if not np.isfinite(k).all():
            raise ValueError("intrinsic contains NaN or inf")
        size = (self.image_size, self.image_size)
        return scale_intrinsics(k.astype(np.float32), (sizes[:, 1], sizes[:, 0]), size)

    # ---------------------------------------------------------------- encoding
    def build_prompt(self, instruction: str, lowercase: bool = True) -> str:
        """Released prompt string: ``<image>*N + <bos> + instruction (lower-cased) + "\\n"``."""
        text = instruction.lower() if lowercase else instruction
        return f"{IMAGE_TOKEN * self.num_image_tokens}{self.tokenizer.bos_token}{text}\n"

    def encode_actions(self, actions_norm) -> np.ndarray:
        """Normalised actions (..., T, 7) -> absolute action token ids (..., k*T) int64."""
        self._require_actions()
        a = _to_numpy(actions_norm).astype(np.float64)
        if a.shape[-1] != 7 or a.ndim < 2:
            raise ValueError(f"actions must be (..., T, 7), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError("actions contain NaN or inf")
        offsets = _to_numpy(self.action_tokenizer.encode(a)).astype(np.int64)
        return offsets.reshape(*a.shape[:-2], -1) + self.action_token_begin_idx

    def _suffix(self, suffix_actions, action_mask, batch_size: int):
        """(ids (B,S), labels (B,S)) of the training suffix: k*T action tokens + ``<eos>``."""
        ids = self.encode_actions(suffix_actions)
        if ids.ndim != 2 or ids.shape[0] != batch_size:
            raise ValueError(
                f"suffix_actions must be (B={batch_size}, T, 7), got {_to_numpy(suffix_actions).shape}"
            )
        labels = ids.copy()
        if action_mask is not None:
            m = _to_numpy(action_mask).astype(bool)
            k = self.tokens_per_step
            steps = ids.shape[1] // k
            if m.shape != (batch_size, steps):
                raise ValueError(f"action_mask must be (B, T) = ({batch_size}, {steps}), got {m.shape}")
            labels[~np.repeat(m, k, axis=1)] = IGNORE_INDEX
        eos = np.full((batch_size, 1), self.tokenizer.eos_token_id, dtype=np.int64)
        return np.concatenate([ids, eos], 1), np.concatenate([labels, eos], 1)

    def _pixel_values(self, images: list[Image.Image]) -> torch.Tensor:
        out = self.image_processor(images, return_tensors="pt")
        return out["pixel_values"].to(torch.float32)

    def _depth(self, depth, batch_size: int) -> torch.Tensor:
        """Per-image depth maps (metres, any size) -> (B,1,S,S) float32 (see ``resize_depths``)."""
        maps = (
            list(depth) if not isinstance(depth, (np.ndarray, torch.Tensor)) or depth.ndim >= 3 else [depth]
        )
        if len(maps) != batch_size:
            raise ValueError(f"got {len(maps)} depth maps for {batch_size} images")
        return resize_depths(maps, self.image_size)

    def __call__(
        self,
        images=None,
        text: str | Sequence[str] | None = None,
        unnorm_key: str | Sequence[str] | None = None,
        suffix_actions=None,
        action_mask=None,
        depth=None,
        intrinsic=None,
        return_tensors: str | None = "pt",
        padding_side: str = "left",
        lowercase: bool = True,
        **kwargs: Any,
    ) -> BatchFeature:
        """Encode a batch of (image, instruction) pairs.

        Args:
            images: B PIL images or (H,W,3) uint8 arrays of any sizes (one image is a batch of 1).
            text: B instructions (lower-cased unless ``lowercase=False``; whitespace kept as given).
            unnorm_key: dataset key (or B keys) selecting the camera when ``intrinsic`` is None.
            suffix_actions: (B,T,7) normalised actions -> training suffix, ``labels``, ``token_type_ids``.
            action_mask: (B,T) bool, False for padded steps past an episode's end: their k tokens stay in
                the input but get label -100.
            depth: B depth maps (H,W) in metres at the original size (0/NaN = invalid) -> ``depth``.
            intrinsic: (3,3), (B,3,3) or B 3x3 at each image's original size; None -> ``intrinsic_config``.
            return_tensors: "pt", "np" or None.
            padding_side: "left" (default, generation) or "right".

        Returns:
            BatchFeature with ``input_ids`` (B,L) int64, ``attention_mask`` (B,L) int64, ``pixel_values``
            (B,3,224,224) float32 in [0,1], ``intrinsic`` (B,3,3) float32 at 224, and with a suffix
            ``token_type_ids`` (B,L) (1 on suffix tokens) and ``labels`` (B,L) (-100 off the suffix); with
            depth ``depth`` (B,1,224,224) float32.
        """
        if kwargs:
            raise TypeError(
                f"SpatialVLAProcessor.__call__() got unexpected keyword argument(s) {sorted(kwargs)}; "
                f"accepted: {_CALL_ARGUMENTS}"
            )
        if padding_side not in ("left", "right"):
            raise ValueError(f"padding_side must be 'left' or 'right', got {padding_side!r}")
        pil = [_to_pil(im) for im in _as_list(images, "images")]
        texts = _as_list(text, "text")
        if len(texts) != len(pil):
            raise ValueError(f"got {len(pil)} images and {len(texts)} instructions")
        b = len(pil)
        keys = _per_sample_keys(unnorm_key, b)
        sizes = np.array([im.size for im in pil], dtype=np.int64)  # (B, 2) width, height

        prompts = [self.build_prompt(t, lowercase) for t in texts]
        rows = self.tokenizer(prompts, add_special_tokens=False, padding=False)["input_ids"]
        suffix, suffix_labels = (None, None)
        if suffix_actions is not None:
            suffix, suffix_labels = self._suffix(suffix_actions, action_mask, b)
        ids, prompt_mask, suffix_mask = _place_rows(
            rows, suffix, self.tokenizer.pad_token_id, padding_side == "left"
        )

        data = {
            "input_ids": ids,
            "attention_mask": (prompt_mask | suffix_mask).astype(np.int64),
            "pixel_values": self._pixel_values(pil).numpy(),
            "intrinsic": self._intrinsics(intrinsic, sizes, keys),
        }
        if suffix is not None:
            labels = np.full_like(ids, IGNORE_INDEX)
            labels[suffix_mask] = suffix_labels.reshape(-1)
            data["token_type_ids"] = suffix_mask.astype(np.int64)
            data["labels"] = labels
        if depth is not None:
            data["depth"] = self._depth(depth, b).numpy()
        return BatchFeature(data=data, tensor_type=return_tensors)

    # ---------------------------------------------------------------- decoding
    def _require_actions(self) -> None:
        if self.action_tokenizer is None or self.action_token_begin_idx is None:
            raise ValueError(
                "this processor has no bin_policy/action tokens: it cannot encode or decode actions"
            )

    def _lenient_length(self, ids: np.ndarray) -> np.ndarray:
        """Authors' behaviour: keep the first k*T ids and right-pad short rows with id 0."""
        n = self.tokens_per_step * self.action_chunk_size
        if ids.shape[1] != n:
            warnings.warn(
                f"decode_actions: got {ids.shape[1]} ids, truncating/padding with 0 to {n}", stacklevel=3
            )
        out = np.zeros((ids.shape[0], n), dtype=np.int64)
        out[:, : min(n, ids.shape[1])] = ids[:, :n]
        return out

    def unnormalize(self, actions_norm: np.ndarray, unnorm_key: str | None = None) -> np.ndarray:
        """(..., 7) normalised -> a = 0.5 (a_n + 1)(q99 - q01) + q01 where mask is True (float64)."""
        stats = self.statistics[self._resolve_unnorm_key(unnorm_key)]["action"]
        q01, q99 = np.asarray(stats["q01"], np.float64), np.asarray(stats["q99"], np.float64)
        mask = np.asarray(stats.get("mask", [True] * 6 + [False]), dtype=bool)
        a = np.asarray(actions_norm, np.float64)
        return np.where(mask, 0.5 * (a + 1.0) * (q99 - q01) + q01, a)

    def decode_actions(
        self, token_ids, unnorm_key: str | Sequence[str] | None = None, on_invalid: str = "raise"
    ):
        """Absolute action token ids -> un-normalised action chunks.

        Args:
            token_ids: (B, k*T) or (k*T,) ids (torch or numpy), step-major (``t0 r0 g0 t1 r1 g1 ...`` for
                the adaptive grids, k = ``tokens_per_step``).
            unnorm_key: statistics key (or B keys); None works when there is exactly one key.
            on_invalid: "raise" (default): a length that is not a multiple of k or an id outside its slot
                raises ValueError naming the positions. "clip": the original implementation's lenient
                decoding: the ids are truncated / right-padded with id 0 to ``k * action_chunk_size`` and
                every id is clipped into its slot's range.

        Returns:
            dict with ``actions`` (B,T,7) un-normalised, ``actions_norm`` (B,T,7) and ``action_token_ids``
            (B,T,k) absolute ids (after the lenient length fix). numpy float64 for numpy input; for torch
            input torch tensors (float32 actions) on the input's device. A (k*T,) input gives B = 1.
        """
        if on_invalid not in ("raise", "clip"):
            raise ValueError(f"on_invalid must be 'raise' or 'clip', got {on_invalid!r}")
        self._require_actions()
        layout = self.action_token_layout
        k = layout.tokens_per_step
        is_torch = isinstance(token_ids, torch.Tensor)
        device = token_ids.device if is_torch else None
        ids = _to_numpy(token_ids).astype(np.int64)
        if ids.ndim == 1:
            ids = ids[None]
        if ids.ndim != 2:
            raise ValueError(f"token_ids must be (B, {k}T) or ({k}T,), got shape {ids.shape}")
        if on_invalid == "clip":
            ids = self._lenient_length(ids)
        elif ids.shape[1] % k or ids.shape[1] == 0:
            raise ValueError(
                f"got {ids.shape[1]} action token ids per sample, not a positive multiple of {k} "
                f"({', '.join(layout.slot_names)} per step); use on_invalid='clip' to pad/truncate as the "
                "original implementation did"
            )
        b = ids.shape[0]
        keys = self.resolve_unnorm_keys(unnorm_key, b)
        if on_invalid == "raise":
            layout.check_ids(ids)
        ids = ids.reshape(b, -1, k)
        offsets = ids - self.action_token_begin_idx
        norm = _to_numpy(self.action_tokenizer.decode(offsets, on_invalid=on_invalid)).astype(np.float64)
        if len(set(keys)) == 1:
            actions = self.unnormalize(norm, keys[0])
        else:
            actions = np.stack([self.unnormalize(norm[i], k) for i, k in enumerate(keys)])
        out = {"actions": actions, "actions_norm": norm, "action_token_ids": ids}
        if is_torch:
            out = {
                "actions": torch.from_numpy(actions).to(device=device, dtype=torch.float32),
                "actions_norm": torch.from_numpy(norm).to(device=device, dtype=torch.float32),
                "action_token_ids": torch.from_numpy(ids).to(device),
            }
        return out


_CALL_ARGUMENTS = [
    name
    for name, p in inspect.signature(SpatialVLAProcessor.__call__).parameters.items()
    if name != "self" and p.kind is not inspect.Parameter.VAR_KEYWORD
]

SpatialVLAProcessor.register_for_auto_class("AutoProcessor")
