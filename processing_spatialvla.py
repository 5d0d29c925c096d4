"""SpatialVLA processor: prompt, images, intrinsics, depth, statistics and action tokens.

A ``trust_remote_code`` Hub file: it imports the rest of the package only relatively. The conversion and
checks of images, depth, intrinsics and the text batch live in ``inputs_spatialvla``; action normalisation and
its inverse in ``normalization`` (exposed side by side here: :meth:`SpatialVLAProcessor.normalize_actions`,
:meth:`SpatialVLAProcessor.unnormalize_actions`).

Prompt, suffix and token ids: the "Token layout" section of docs/ARCHITECTURE.md (``<image>`` x N, ``<bos>``,
instruction, ``"\\n"``, in training ``k*T`` action tokens + ``<eos>``). Batches are left padded by default.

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
  ``backend="torchvision"`` is passed. ``save_pretrained`` copies this file and the Hub files it imports
  relatively and writes ``auto_map`` (``register_for_auto_class``), so ``AutoProcessor(..., trust_remote_code=True)``
  works where ``spatialvla`` is not installed.

Conventions (decisions):

* Instructions are lower-cased (the training data was) and otherwise kept exactly as given; the
  tokenizer itself does not lower-case. ``lowercase=False`` turns this off.
* Intrinsics: ``intrinsic=`` is given at each image's own size and scaled by (224/W, 224/H) of that image;
  without it the camera of ``intrinsic_config[unnorm_key]`` is scaled by its recorded width/height (the
  released rule; a missing key falls back to ``"default"`` with a warning, ``None`` -> ``"default"``).
  Scaling is done in float32 exactly as released.
* Depth: masked area resize (``inputs_spatialvla.resize_depths``), invalid (0 / NaN) pixels never leak into
  valid ones; a region with no valid pixel stays invalid (0) for the model's back-projection to fill.
* ``decode_actions``: a length that is not a multiple of ``k`` raises; ``on_invalid="clip"`` reproduces the
  released behaviour (truncate / zero-pad to ``k * action_chunk_size``, clip each id into its slot).
* Slot information (tokens per step, the ids each slot may emit, slot names) comes only from
  ``action_token_layout`` (an ``ActionTokenLayout`` built by the action tokenizer).
"""

import copy
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from PIL import Image
from transformers import BatchFeature, PreTrainedTokenizerFast
from transformers.processing_utils import ImagesKwargs, ProcessingKwargs, ProcessorMixin, TextKwargs
from transformers.utils import ModelOutput

from .action_tokenizer import build_action_tokenizer
from .conventions import (
    ACTION_DIM_NAMES,
    ACTION_TOKEN_FORMAT,
    ACTION_TOKEN_PATTERN,
    DEFAULT_NORMALIZATION_MASK,
    IGNORE_INDEX,
    IMAGE_TOKEN,
)
from .ego3d import principal_point_outside
from .inputs_spatialvla import (
    as_list,
    camera_intrinsics,
    check_camera,
    check_image_option_names,
    check_image_processor,
    check_option_values,
    check_text_options,
    depth_batch,
    extrinsic_batch,
    flatten_views,
    given_intrinsics,
    image_processor_kwargs,
    normalize_state,
    padded_length,
    place_rows,
    to_numpy,
    to_pil,
    views_per_sample,
)
from .normalization import normalize_actions as _normalize_actions
from .normalization import unnormalize_actions as _unnormalize_actions
from .token_layout import ActionTokenLayout
from .validation import check_finite, check_statistics, describe, local_folder, positive_int

_HUB_KWARGS = ("cache_dir", "force_download", "local_files_only", "token", "revision", "subfolder", "proxies")


# ----------------------------------------------------------------------------------------------------
# call keywords (ProcessorMixin's kwargs machinery) and the decoded-actions output
# ----------------------------------------------------------------------------------------------------
class SpatialVLATextKwargs(TextKwargs, total=False):
    """``TextKwargs`` plus ``lowercase`` (bool, default True: lower-case the instruction, as the training data
    was). Honoured: ``padding`` (True / "longest", "max_length", False / "do_not_pad"), ``max_length``,
    ``pad_to_multiple_of``, ``padding_side``, ``return_tensors``, ``return_attention_mask``,
    ``return_token_type_ids``; ``truncation`` and ``add_special_tokens`` only off (see ``__call__``)."""

    lowercase: bool


class SpatialVLAProcessorKwargs(ProcessingKwargs, total=False):
    """Keyword arguments of :meth:`SpatialVLAProcessor.__call__` (the input contract is docs/INPUTS.md).

    Per-sample inputs (never merged with defaults): ``unnorm_key`` (None, a key or B keys), ``intrinsic``
    ((3, 3), (B, 3, 3) or B 3x3 at each image's size), ``depth`` (B maps (H, W)), ``suffix_actions``
    ((B, T, 7) normalised), ``action_mask`` ((B, T) bool). Options: ``depth_unit`` ("m" default, "mm"),
    ``allow_implausible_depth`` (bool, default False: a depth map whose valid median is outside 1 cm .. 20 m
    raises, see ``inputs_spatialvla.check_depth_plausible``),
    ``text_kwargs`` (:class:`SpatialVLATextKwargs`), ``images_kwargs`` (the image processor's own options,
    passed through; a name it does not take raises, a rescale other than 1/255 warns, normalisation, another
    size, a crop or pad raise: see ``inputs_spatialvla.image_processor_kwargs``).
    """

    text_kwargs: SpatialVLATextKwargs
    images_kwargs: ImagesKwargs
    unnorm_key: Any
    intrinsic: Any
    extrinsic: Any
    state: Any
    depth: Any
    suffix_actions: Any
    action_mask: Any
    depth_unit: str
    allow_implausible_depth: bool


#: per-sample inputs among the keywords (validated by the processor itself, not merged with defaults)
_SAMPLE_KWARGS = ("unnorm_key", "intrinsic", "extrinsic", "state", "depth", "suffix_actions", "action_mask")


@dataclass
class SpatialVLADecodedActions(ModelOutput):
    """Output of :meth:`SpatialVLAProcessor.decode_actions` (attribute or key access: ``out.actions`` or
    ``out["actions"]``).

    Attributes:
        actions: ``(B, T, 7)`` un-normalised actions (float64 numpy for numpy ids, float32 torch for torch ids).
        actions_norm: ``(B, T, 7)`` normalised actions in [-1, 1] (same types).
        action_token_ids: ``(B, T, k)`` absolute ids (after the lenient length fix of ``on_invalid="clip"``).
    """

    actions: Any = None
    actions_norm: Any = None
    action_token_ids: Any = None


# ----------------------------------------------------------------------------------------------------
# small pure helpers
# ----------------------------------------------------------------------------------------------------
def _jsonable(x):
    """Nested numpy / torch values -> plain Python lists, floats, ints and bools (for the JSON config)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, torch.Tensor, np.generic)):
        return to_numpy(x).tolist()
    return x


def _per_sample_keys(unnorm_key, batch_size: int) -> list:
    """``None`` / one key / one key per sample -> list of ``batch_size`` keys."""
    if unnorm_key is None or isinstance(unnorm_key, str):
        return [unnorm_key] * batch_size
    if not isinstance(unnorm_key, (list, tuple, np.ndarray)):
        raise TypeError(f"unnorm_key must be None, a str or one str per sample, got {describe(unnorm_key)}")
    keys = list(unnorm_key)
    if len(keys) != batch_size:
        raise ValueError(f"got {len(keys)} unnorm keys for a batch of {batch_size}")
    for i, k in enumerate(keys):
        if k is not None and not isinstance(k, str):
            raise TypeError(f"unnorm_key[{i}] must be a str (or None), got {describe(k)}")
    return keys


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
        camera_names: the cameras of a sample, in the model's view order (default: one camera, ``["image"]``,
            the released layout); ``len(camera_names)`` = the model's ``config.num_views``.
        state_dim: dimension of the robot state the model takes (0 = none, released); normalised with the
            ``"state"`` entry of each dataset's statistics.
        chat_template: unused, accepted for ``ProcessorMixin`` compatibility.

    Call keywords follow ``ProcessorMixin``'s kwargs machinery (:class:`SpatialVLAProcessorKwargs`, merged by
    ``_merge_kwargs``): the defaults below (class attributes) < the tokenizer's own settings (e.g. its
    ``padding_side``, from its files or ``from_pretrained(..., padding_side=...)``) < ``text_kwargs`` /
    ``images_kwargs`` < flat keywords.
    """

    valid_processor_kwargs = SpatialVLAProcessorKwargs
    #: defaults of the text keywords: left padding to the longest row (generation), PyTorch tensors
    text_kwargs = {"padding": "longest", "padding_side": "left", "return_tensors": "pt", "lowercase": True}
    #: default of the ``depth_unit`` keyword (metres)
    depth_unit = "m"
    #: default of the ``allow_implausible_depth`` keyword (implausible depth raises)
    allow_implausible_depth = False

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
        camera_names: Sequence[str] | None = None,
        state_dim: int = 0,
        chat_template=None,
    ):
        super().__init__(image_processor, tokenizer, chat_template=chat_template)
        for name, value in (("statistics", statistics), ("intrinsic_config", intrinsic_config)):
            if value is not None and not isinstance(value, dict):
                raise TypeError(f"{name} must be a dict {{key: ...}}, got {describe(value)}")
        self.statistics = _jsonable(copy.deepcopy(statistics or {}))
        for key, stats in self.statistics.items():
            check_statistics(key, stats)
        self.bin_policy = _jsonable(copy.deepcopy(bin_policy)) if bin_policy is not None else None
        self.intrinsic_config = _jsonable(copy.deepcopy(intrinsic_config or {}))
        for key, cam in self.intrinsic_config.items():
            check_camera(key, cam)
        self.action_config = _jsonable(copy.deepcopy(action_config or {}))
        self.num_obs_steps = positive_int("num_obs_steps", num_obs_steps)
        self.obs_delta = positive_int("obs_delta", obs_delta)
        self.action_chunk_size = positive_int("action_chunk_size", action_chunk_size)
        self.min_sigma = float(min_sigma)
        if not (np.isfinite(self.min_sigma) and self.min_sigma >= 0):
            raise ValueError(f"min_sigma must be a finite number >= 0, got {min_sigma!r}")
        check_image_processor(image_processor)
        self.num_image_tokens = int(getattr(image_processor, "image_seq_length", None) or 256)
        self.image_size = self._image_size(image_processor)
        self.camera_names = _camera_names(camera_names)
        self.state_dim = positive_int("state_dim", state_dim, minimum=0)
        self.action_tokenizer = self._build_action_tokenizer()
        self.action_token_begin_idx = self._find_action_token_begin()
        self._reserved_tokens = self._reserved_token_pattern()

    # ---------------------------------------------------------------- construction helpers
    def _reserved_token_pattern(self):
        """Regex of the token strings an instruction must not contain (they would break the prompt layout)."""
        import re

        if self.tokenizer is None:
            return None
        names = {
            IMAGE_TOKEN,
            *(getattr(self.tokenizer, n, None) for n in ("bos_token", "eos_token", "pad_token")),
        }
        alternatives = sorted(re.escape(str(n)) for n in names if n)
        alternatives.append(ACTION_TOKEN_PATTERN)
        return re.compile("|".join(alternatives))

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
        folder = local_folder(pretrained_model_name_or_path, "SpatialVLAProcessor.from_pretrained", kwargs)
        if folder is not None:
            cls._check_processor_folder(
                folder / (kwargs.get("subfolder") or ""), kwargs.get("tokenizer") is None
            )
        if kwargs.get("tokenizer") is None:
            kwargs["tokenizer"] = cls._load_verbatim_tokenizer(pretrained_model_name_or_path, kwargs)
        # the released pixels come from PIL's bicubic resize; torchvision's differs, so pin PIL unless asked
        kwargs.setdefault("backend", "pil")
        return super().from_pretrained(pretrained_model_name_or_path, **kwargs)

    @classmethod
    def _load_tokenizer_from_pretrained(
        cls, sub_processor_type, pretrained_model_name_or_path, subfolder="", **kwargs
    ):
        """``ProcessorMixin``'s tokenizer hook, returning the tokenizer ``from_pretrained`` already loaded.

        transformers 5.24-5.26 ignore a ``tokenizer=`` keyword here and load the folder again through
        ``AutoTokenizer``, which reads ``config.json`` (model type ``spatialvla``, remote code) and prompts
        "Do you wish to run the custom code?" on every model folder."""
        given = kwargs.get(sub_processor_type)
        if given is not None:
            return given
        return super()._load_tokenizer_from_pretrained(
            sub_processor_type, pretrained_model_name_or_path, subfolder=subfolder, **kwargs
        )

    @classmethod
    def from_dict(cls, processor_dict: dict[str, Any], **kwargs):
        """``ProcessorMixin.from_dict`` that keeps the saved ``auto_map`` on the processor (as a config does),
        so a loaded processor serialises as the one that was saved."""
        out = super().from_dict(processor_dict, **kwargs)
        processor = out[0] if isinstance(out, tuple) else out
        if isinstance(processor_dict.get("auto_map"), dict):
            processor.auto_map = copy.deepcopy(processor_dict["auto_map"])
        return out

    def to_dict(self) -> dict[str, Any]:
        """``ProcessorMixin.to_dict`` plus this class's ``auto_map`` entry (``register_for_auto_class``), the
        one ``save_pretrained`` writes: a processor built from its parts and one loaded from a folder (whose
        saved ``auto_map`` is kept) serialise alike."""
        output = super().to_dict()
        if self._auto_class is not None:
            own = {self._auto_class: f"{type(self).__module__.split('.')[-1]}.{type(self).__name__}"}
            output["auto_map"] = {**(output.get("auto_map") or {}), **own}
        return output

    @staticmethod
    def _check_processor_folder(folder, need_tokenizer: bool = True) -> None:
        """A local processor folder needs ``processor_config.json`` (the statistics, grids and cameras) and a
        tokenizer; both are named with the folder's files when missing, and the JSON must parse."""
        from .validation import folder_listing, require_json_file

        require_json_file(folder, "processor_config.json", " (statistics, bin_policy, intrinsics)")
        if need_tokenizer and not (folder / "tokenizer.json").is_file():
            raise FileNotFoundError(
                f"{folder} has no tokenizer.json (the tokenizer, with its action tokens, is loaded verbatim from "
                f"it; rebuilding one from tokenizer_config.json would change the ids); it holds: "
                f"{folder_listing(folder)}"
            )

    @classmethod
    def _tokenizer_overrides(cls, kwargs: dict) -> dict:
        """The ``from_pretrained`` keywords for the tokenizer (e.g. ``padding_side``, ``model_max_length``):
        all but the Hub options and the processor's ``__init__`` arguments, as ``ProcessorMixin`` passes them
        (they go on to the image processor too, which takes those it knows)."""
        import inspect

        own = set(inspect.signature(cls.__init__).parameters) | set(_HUB_KWARGS)
        own |= {
            "backend",
            "trust_remote_code",
            "use_fast",
            "processor_config",
            "_from_auto",
            "return_unused_kwargs",
        }
        return {k: v for k, v in kwargs.items() if k not in own and not k.startswith("_")}

    @classmethod
    def _load_verbatim_tokenizer(cls, path, kwargs: dict):
        """``tokenizer.json`` as saved (fast backend) with the tokenizer overrides among ``kwargs``;
        ``AutoTokenizer`` only if there is no such file (never prompting: ``trust_remote_code`` is passed on,
        default False)."""
        from transformers import AutoTokenizer

        hub = {k: kwargs[k] for k in _HUB_KWARGS if k in kwargs}
        overrides = cls._tokenizer_overrides(kwargs)
        try:
            return PreTrainedTokenizerFast.from_pretrained(path, **hub, **overrides)
        except (OSError, ValueError):
            trust = bool(kwargs.get("trust_remote_code", False))
            return AutoTokenizer.from_pretrained(path, trust_remote_code=trust, **hub, **overrides)

    @property
    def model_input_names(self) -> list[str]:
        """The keys a plain ``processor(images=..., text=...)`` returns, all consumed by the model.

        On request a call adds ``depth`` (``depth=``), ``token_type_ids`` and ``labels`` (``suffix_actions=``;
        ``token_type_ids`` also with ``return_token_type_ids=True``), all model inputs too."""
        return ["input_ids", "attention_mask", "pixel_values", "intrinsic"]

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
        if not isinstance(key, str) or not key:
            raise TypeError(f"the statistics key must be a non-empty str, got {describe(key)}")
        check_statistics(key, stats)
        stats = _jsonable(copy.deepcopy(stats))
        stats["action"].setdefault("mask", list(DEFAULT_NORMALIZATION_MASK))
        self.statistics[key] = stats
        if intrinsic is not None:
            self.intrinsic_config[key] = check_camera(key, _jsonable(intrinsic))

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
        return camera_intrinsics(self._camera_for(unnorm_key), self.image_size)

    def _intrinsics(self, intrinsic, sizes: np.ndarray, keys: list) -> np.ndarray:
        """(B,3,3) float32 intrinsics at the model input size: each key's ``intrinsic_config`` camera when
        ``intrinsic`` is None, else ``intrinsic`` given at each image's size ``sizes`` (B,2) (width, height)."""
        if intrinsic is None:
            return np.stack([self.intrinsic_for(k) for k in keys]).astype(np.float32)
        return given_intrinsics(intrinsic, sizes, self.image_size)

    # ---------------------------------------------------------------- encoding
    @property
    def num_views(self) -> int:
        """Cameras per sample (``len(camera_names)``; the model's ``config.num_views``)."""
        return len(self.camera_names)

    @property
    def num_prefix_tokens(self) -> int:
        """``<image>`` placeholders per prompt: N per view, plus one for the state token when ``state_dim``."""
        return self.num_image_tokens * self.num_views + (1 if self.state_dim else 0)

    def build_prompt(self, instruction: str, lowercase: bool = True) -> str:
        """Released prompt string: ``<image>*N + <bos> + instruction (lower-cased) + "\\n"``; with several
        cameras and / or a state, ``N`` is :attr:`num_prefix_tokens` (the views' tokens, then the state's)."""
        text = instruction.lower() if lowercase else instruction
        return f"{IMAGE_TOKEN * self.num_prefix_tokens}{self.tokenizer.bos_token}{text}\n"

    def encode_actions(
        self, actions_norm, on_out_of_range: str = "clip", name: str = "actions"
    ) -> np.ndarray:
        """Normalised actions (..., T, 7) -> absolute action token ids (..., k*T) int64.

        NaN / inf raise ``ValueError`` naming the position. Values outside [-1, 1]: ``on_out_of_range="clip"``
        (default, the authors' tokenizer: clipped to the grid), ``"raise"`` (``ValueError`` naming the first
        one; what ``__call__`` uses for ``suffix_actions``).
        """
        self._require_actions()
        if on_out_of_range not in ("clip", "raise"):
            raise ValueError(f"on_out_of_range must be 'clip' or 'raise', got {on_out_of_range!r}")
        a = to_numpy(actions_norm)
        if a.dtype.kind not in "fiu":
            raise TypeError(f"{name} must be a numeric (..., T, 7) array, got {describe(a)}")
        a = a.astype(np.float64)
        if a.shape[-1:] != (7,) or a.ndim < 2:
            raise ValueError(f"{name} must be (..., T, 7) normalised actions, got shape {a.shape}")
        axes = ("sample", "step", "dimension")[-a.ndim :] if a.ndim <= 3 else None
        check_finite(name, a, axis_names=axes, dim_names=ACTION_DIM_NAMES)
        if on_out_of_range == "raise":
            outside = np.abs(a) > 1.0 + 1e-6
            if outside.any():
                idx = tuple(int(i) for i in np.unravel_index(int(np.argmax(outside)), a.shape))
                where = ", ".join(f"{n} {i}" for n, i in zip(axes, idx)) if axes else str(list(idx))
                raise ValueError(
                    f"{name} must be normalised to [-1, 1] (a_n = 2 (a - q01) / (q99 - q01) - 1, clipped; "
                    f"spatialvla.train.stats.normalize_actions): {int(outside.sum())} value(s) outside, the first "
                    f"{a[idx]} at {where} ({ACTION_DIM_NAMES[idx[-1]]})"
                )
        offsets = to_numpy(self.action_tokenizer.encode(a)).astype(np.int64)
        return offsets.reshape(*a.shape[:-2], -1) + self.action_token_begin_idx

    def _suffix(self, suffix_actions, action_mask, batch_size: int):
        """(ids (B,S), labels (B,S)) of the training suffix: k*T action tokens + ``<eos>``."""
        ids = self.encode_actions(suffix_actions, on_out_of_range="raise", name="suffix_actions")
        if ids.ndim != 2 or ids.shape[0] != batch_size:
            raise ValueError(
                f"suffix_actions must be (B={batch_size}, T, 7), got {to_numpy(suffix_actions).shape}"
            )
        labels = ids.copy()
        if action_mask is not None:
            m = to_numpy(action_mask)
            if m.dtype != bool and not (m.dtype.kind in "iuf" and np.isin(m, (0, 1)).all()):
                raise ValueError(f"action_mask must be booleans (True = a real step), got {describe(m)}")
            m = m.astype(bool)
            k = self.tokens_per_step
            steps = ids.shape[1] // k
            if m.shape != (batch_size, steps):
                raise ValueError(f"action_mask must be (B, T) = ({batch_size}, {steps}), got {m.shape}")
            labels[~np.repeat(m, k, axis=1)] = IGNORE_INDEX
        eos = np.full((batch_size, 1), self.tokenizer.eos_token_id, dtype=np.int64)
        return np.concatenate([ids, eos], 1), np.concatenate([labels, eos], 1)

    def _pixel_values(self, images: list[Image.Image], images_kwargs: dict | None = None) -> torch.Tensor:
        """(B, 3, S, S) float32 from the image processor (with the checked ``images_kwargs``): in [0, 1]
        unless a rescale other than 1/255 is asked for (honoured, with a UserWarning)."""
        kwargs = image_processor_kwargs(images_kwargs or {}, self.image_size, self.num_image_tokens)
        out = self.image_processor(images, return_tensors="pt", **kwargs)
        return out["pixel_values"].to(torch.float32)

    def __call__(self, images=None, text: str | Sequence[str] | None = None, **kwargs: Any) -> BatchFeature:
        """Encode a batch of (image, instruction) pairs.

        The full input contract (what is converted, what raises) is in docs/INPUTS.md; the keywords are
        :class:`SpatialVLAProcessorKwargs`, merged with the defaults and the tokenizer's settings by
        ``ProcessorMixin._merge_kwargs`` (flat, or grouped in ``text_kwargs`` / ``images_kwargs``).

        Args:
            images: B PIL images (8-bit modes; RGBA/L/P/... converted to RGB, alpha dropped with a warning
                when not opaque; 16-bit and float modes raise) or uint8 arrays (H,W,3) / (H,W,4) / (H,W)
                of any sizes (one image is a batch of 1; the nested ``[[image], ...]`` form, one image per
                sample, too: a sample without an image, or with several, raises).
            text: B instructions (str; lower-cased unless ``lowercase=False``; whitespace kept as given);
                they may not contain ``<image>``, ``<bos>``, ``<eos>``, ``<pad>`` or action tokens.
            unnorm_key: dataset key (or B keys) selecting the camera when ``intrinsic`` is None.
            suffix_actions: (B,T,7) normalised actions in [-1, 1] (outside raises) -> training suffix,
                ``labels``, ``token_type_ids``.
            action_mask: (B,T) bool, False for padded steps past an episode's end: their k tokens stay in
                the input but get label -100.
            depth: B depth maps (H,W) registered to their images: float metres (``depth_unit="m"``) or
                millimetres (``depth_unit="mm"``, e.g. uint16), finite and >= 0, 0 = no reading; another
                aspect ratio than the image raises, another size of the same aspect warns -> ``depth``.
            intrinsic: (3,3), (B,3,3) or B 3x3 at each image's original size (validated:
                ``ego3d.validate_intrinsics``); None -> ``intrinsic_config``.
            return_tensors: "pt" (default), "np" or None.
            padding_side: "left" (default, generation) or "right" (the tokenizer's own setting wins over
                the default).
            padding: True / "longest" (default), "max_length" (to ``max_length``) or False / "do_not_pad"
                (rows must then have equal lengths); ``pad_to_multiple_of`` rounds the length up. A row
                longer than ``max_length`` raises: a prompt cannot be truncated (``truncation=True`` raises).
            return_attention_mask / return_token_type_ids: False drops that output; ``return_token_type_ids
                =True`` returns it without a suffix too (all 0).
            lowercase: True (default) lower-cases the instructions.
            depth_unit: "m" (default) or "mm" (integer depth requires "mm").
            allow_implausible_depth: False (default): a depth map whose median valid depth lies outside
                1 cm .. 20 m (a unit mistake: metres cast to uint16 millimetres, millimetres given as
                metres, metres with ``depth_unit="mm"``) raises ``ValueError`` naming the likely mistake;
                True accepts it (sensors that really see that near / far).
            images_kwargs: image-processor options (e.g. ``resample``), flat or grouped, passed through. A
                name the image processor does not take raises ``TypeError`` listing the valid ones; a rescale
                other than 1/255 (``do_rescale=False``, ``rescale_factor``) is honoured with a UserWarning (the
                pixels leave [0, 1], which the model's forward refuses); normalisation, another size, a crop
                or a pad (which would have to change the intrinsics) raise ``ValueError``.

        Returns:
            BatchFeature with ``input_ids`` (B,L) int64, ``attention_mask`` (B,L) int64, ``pixel_values``
            (B,3,224,224) float32 in [0,1], ``intrinsic`` (B,3,3) float32 at 224 (``model_input_names``), and
            with a suffix ``token_type_ids`` (B,L) (1 on suffix tokens) and ``labels`` (B,L) (-100 off the
            suffix); with depth ``depth`` (B,1,224,224) float32.
        """
        sample = {k: kwargs.pop(k) for k in _SAMPLE_KWARGS if k in kwargs}
        self._check_call_keywords(kwargs)
        kwargs = _lift_processor_options(kwargs)
        merged = self._merge_kwargs(
            SpatialVLAProcessorKwargs, tokenizer_init_kwargs=self.tokenizer.init_kwargs, **kwargs
        )
        text_kw = merged["text_kwargs"]
        check_text_options(text_kw, merged)
        return_tensors = text_kw.get("return_tensors")
        lowercase = text_kw.get("lowercase", True)
        depth_unit = merged.get("depth_unit", "m")
        allow_implausible_depth = merged.get("allow_implausible_depth", False)
        views = self.num_views
        if views > 1 or isinstance(images, dict):
            per_sample = views_per_sample(images, "images", self.camera_names)
            pil = [to_pil(im, i) for i, im in enumerate(flatten_views(per_sample))]  # (B * V), sample-major
        else:
            pil = [to_pil(im, i) for i, im in enumerate(as_list(images, "images"))]
        texts = as_list(text, "text")
        b = len(pil) // views
        if len(texts) != b:
            what = f"{b} images" if views == 1 else f"{b} samples of {views} views"
            raise ValueError(f"got {what} and {len(texts)} instructions")
        keys = _per_sample_keys(sample.get("unnorm_key"), b)
        sizes = np.array([im.size for im in pil], dtype=np.int64)  # (B * V, 2) width, height

        prompts = [
            self.build_prompt(self._check_instruction(t, i, lowercase), lowercase)
            for i, t in enumerate(texts)
        ]
        rows = self.tokenizer(prompts, add_special_tokens=False, padding=False)["input_ids"]
        suffix, suffix_labels = (None, None)
        if sample.get("suffix_actions") is not None:
            suffix, suffix_labels = self._suffix(sample["suffix_actions"], sample.get("action_mask"), b)
        width = padded_length(rows, 0 if suffix is None else suffix.shape[1], text_kw)
        ids, prompt_mask, suffix_mask = place_rows(
            rows, suffix, self.tokenizer.pad_token_id, text_kw.get("padding_side") == "left", width
        )

        data = {"input_ids": ids}
        if text_kw.get("return_attention_mask") is not False:
            data["attention_mask"] = (prompt_mask | suffix_mask).astype(np.int64)
        data["pixel_values"] = self._pixel_values(pil, merged["images_kwargs"]).numpy()
        data["intrinsic"] = self._view_intrinsics(sample.get("intrinsic"), sizes, keys)
        if sample.get("extrinsic") is not None:
            data["extrinsic"] = extrinsic_batch(self._flat_views(sample["extrinsic"], "extrinsic", b), views)
        if sample.get("state") is not None or self.state_dim:
            data["state"] = self._state(sample.get("state"), keys)
        want_types = text_kw.get("return_token_type_ids")
        if want_types or (suffix is not None and want_types is not False):
            data["token_type_ids"] = suffix_mask.astype(np.int64)
        if suffix is not None:
            labels = np.full_like(ids, IGNORE_INDEX)
            labels[suffix_mask] = suffix_labels.reshape(-1)
            data["labels"] = labels
        if sample.get("depth") is not None:
            data["depth"] = depth_batch(
                self._flat_views(sample["depth"], "depth", b),
                sizes,
                self.image_size,
                depth_unit,
                allow_implausible_depth,
            ).numpy()
        if views > 1:  # (B * V, ...) -> (B, V, ...)
            for name in ("pixel_values", "intrinsic", "depth"):
                if name in data:
                    data[name] = data[name].reshape(b, views, *data[name].shape[1:])
        return BatchFeature(data=data, tensor_type=return_tensors)

    def _flat_views(self, x, name: str, b: int):
        """A per-view input (depth, extrinsic) as B * V items in the images' order; one camera: as given
        (the named form ``{camera: ...}`` also works there)."""
        if self.num_views == 1 and not isinstance(x, dict):
            return x
        return flatten_views(views_per_sample(x, name, self.camera_names))

    def _view_intrinsics(self, intrinsic, sizes: np.ndarray, keys: list) -> np.ndarray:
        """(B * V, 3, 3) float32 K at the model input; with several cameras ``intrinsic`` is required (one K
        per view at its image's size, nested as the images)."""
        if self.num_views == 1 and not isinstance(intrinsic, dict):
            return self._intrinsics(intrinsic, sizes, keys)
        if intrinsic is None:
            raise ValueError(
                f"intrinsic= is required with several cameras: one 3x3 K per view ({self.camera_names}) at its "
                "image's size, nested as the images ([[K_0, ...], ...] or {camera: K or (B, 3, 3)})"
            )
        if isinstance(intrinsic, dict):  # a camera's one K for the whole batch: (3, 3)
            b = len(keys)
            intrinsic = {
                c: [k] * b if np.asarray(to_numpy(k)).shape == (3, 3) else k for c, k in intrinsic.items()
            }
        flat = flatten_views(views_per_sample(intrinsic, "intrinsic", self.camera_names))
        self._check_view_intrinsics(flat, sizes)
        return given_intrinsics(flat, sizes, self.image_size)

    def _check_view_intrinsics(self, flat: list, sizes: np.ndarray) -> None:
        """With several cameras a principal point outside its own view's image is an error (one camera's
        K given for another camera, or for another resolution), naming the sample and the camera."""
        try:
            k = np.stack([np.asarray(to_numpy(m), dtype=np.float64) for m in flat])
        except (TypeError, ValueError):
            return  # given_intrinsics names the shape problem
        if k.shape[1:] != (3, 3):
            return
        c = k[:, :2, 2]
        outside = principal_point_outside(k, height=sizes[:, 1], width=sizes[:, 0])  # sizes: (W, H) per view
        if outside.any():
            i = int(np.argmax(outside))
            sample, view = divmod(i, self.num_views)
            w, h = sizes[i]
            raise ValueError(
                f"intrinsic of sample {sample}, camera {self.camera_names[view]!r}: principal point "
                f"({c[i, 0]:g}, {c[i, 1]:g}) lies outside its {w} x {h} image: K of another camera or for "
                "another resolution? Give each view the K of its own image"
            )

    def _state(self, state, keys: list) -> np.ndarray:
        """(B, state_dim) float32 normalised robot states (``inputs_spatialvla.normalize_state``) with each
        sample's ``statistics[key]["state"]``; a state for a processor without one, or none for one with, raise."""
        if not self.state_dim:
            raise ValueError(
                "state= was given but this processor (and its model) take no robot state (state_dim=0)"
            )
        if state is None:
            raise ValueError(
                f"this processor's model takes the robot state: pass state= ({len(keys)}, {self.state_dim}) raw values"
            )
        keys = [self._resolve_unnorm_key(k) for k in keys]
        missing = sorted({k for k in keys if self.statistics[k].get("state") is None})
        if missing:
            raise ValueError(
                f"no 'state' statistics for {missing}; add them with add_statistics(key, {{'action': ..., 'state': "
                "{'q01', 'q99', ...}})"
            )
        return normalize_state(state, [self.statistics[k]["state"] for k in keys], self.state_dim)

    def _check_call_keywords(self, kwargs: dict) -> None:
        """Unknown keywords raise ``TypeError`` listing the accepted ones; the documented option values are
        checked with their own messages (before ``_merge_kwargs``, whose validators raise library errors)."""
        accepted = set(_call_arguments(self))
        unknown = sorted(k for k in kwargs if k not in accepted)
        if unknown:
            raise TypeError(
                f"SpatialVLAProcessor.__call__() got unexpected keyword argument(s) {unknown}; accepted: "
                f"{_call_arguments(self)}"
            )
        for group in ("videos_kwargs", "audio_kwargs"):
            if kwargs.get(group):
                raise ValueError(f"{group} given, but SpatialVLA takes images and text only")
        for group in ("text_kwargs", "images_kwargs", "common_kwargs"):
            if group in kwargs and not isinstance(kwargs[group], dict):
                raise TypeError(f"{group} must be a dict of keyword arguments, got {describe(kwargs[group])}")
        check_image_option_names(kwargs.get("images_kwargs") or {}, _image_options(self.image_processor))
        views = [kwargs, *(kwargs.get(g) or {} for g in ("text_kwargs", "images_kwargs", "common_kwargs"))]
        for view in views:
            check_option_values(view)

    def _check_instruction(self, text, index: int, lowercase: bool) -> str:
        """``text`` must be a str without the prompt's reserved tokens (``<image>``, ``<bos>``, actions, ...)."""
        if not isinstance(text, str):
            raise TypeError(f"text[{index}] must be a str instruction, got {describe(text)}")
        pattern = self._reserved_tokens
        match = pattern.search(text.lower() if lowercase else text) if pattern is not None else None
        if match:
            raise ValueError(
                f"text[{index}] contains the reserved token {match.group(0)!r} (the processor writes the "
                f"<image>, <bos> and action tokens itself); remove it from the instruction: {text!r}"
            )
        return text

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

    # ---------------------------------------------------------------- normalisation (side by side)
    def normalize_actions(self, actions, unnorm_key: str | Sequence[str] | None = None):
        """Raw actions ``(..., 7)`` -> normalised ``(..., 7)`` float32 (docs/DESIGN.md section 4).

        ``a_n = 2 (a - q01) / (q99 - q01) - 1`` clipped to [-1, 1] where the statistics' mask is True, the
        gripper binarised (``>= 0.5`` open). ``unnorm_key``: a statistics key, None (the only key) or one key
        per sample along the first axis. numpy in -> numpy out, torch in -> torch out on its device.
        """
        return self._per_key(_normalize_actions, actions, unnorm_key)

    def unnormalize_actions(self, actions_norm, unnorm_key: str | Sequence[str] | None = None):
        """Normalised ``(..., 7)`` -> raw actions ``(..., 7)`` float64, the inverse of :meth:`normalize_actions`:
        ``a = 0.5 (a_n + 1) (q99 - q01) + q01`` where the mask is True, the gripper unchanged. Keys and types
        as in :meth:`normalize_actions`."""
        return self._per_key(_unnormalize_actions, actions_norm, unnorm_key)

    def unnormalize(self, actions_norm, unnorm_key: str | Sequence[str] | None = None):
        """Same as :meth:`unnormalize_actions`."""
        return self.unnormalize_actions(actions_norm, unnorm_key)

    def _per_key(self, fn, values, unnorm_key):
        """``fn(values, action_stats)`` with one key's statistics, or per sample (first axis) for B keys (one
        call per distinct key)."""
        if unnorm_key is None or isinstance(unnorm_key, str):
            return fn(values, self.statistics[self._resolve_unnorm_key(unnorm_key)]["action"], validate=False)
        keys = np.asarray(self.resolve_unnorm_keys(unnorm_key, len(values)), dtype=object)
        if len(set(keys)) == 1:
            return fn(values, self.statistics[keys[0]]["action"], validate=False)
        is_torch = isinstance(values, torch.Tensor)
        out = None
        for key in dict.fromkeys(keys):
            rows = np.flatnonzero(keys == key)
            rows = torch.as_tensor(rows, device=values.device) if is_torch else rows
            part = fn(values[rows], self.statistics[key]["action"], validate=False)
            if out is None:
                out = (
                    part.new_empty((len(values), *part.shape[1:]))
                    if is_torch
                    else np.empty((len(values), *part.shape[1:]), part.dtype)
                )
            out[rows] = part
        return out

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
            :class:`SpatialVLADecodedActions` (``out.actions`` or ``out["actions"]``) with ``actions`` (B,T,7)
            un-normalised, ``actions_norm`` (B,T,7) and ``action_token_ids`` (B,T,k) absolute ids (after the
            lenient length fix). numpy float64 for numpy input; for torch input torch tensors (float32
            actions) on the input's device. A (k*T,) input gives B = 1.
        """
        if on_invalid not in ("raise", "clip"):
            raise ValueError(f"on_invalid must be 'raise' or 'clip', got {on_invalid!r}")
        self._require_actions()
        layout = self.action_token_layout
        k = layout.tokens_per_step
        is_torch = isinstance(token_ids, torch.Tensor)
        device = token_ids.device if is_torch else None
        ids = to_numpy(token_ids)
        if ids.dtype.kind not in "iu":
            raise TypeError(f"token_ids must be integer token ids, got {describe(ids)}")
        ids = ids.astype(np.int64)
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
        norm = to_numpy(self.action_tokenizer.decode(offsets, on_invalid=on_invalid)).astype(np.float64)
        actions = self.unnormalize_actions(norm, keys)
        if is_torch:
            return SpatialVLADecodedActions(
                actions=torch.from_numpy(actions).to(device=device, dtype=torch.float32),
                actions_norm=torch.from_numpy(norm).to(device=device, dtype=torch.float32),
                action_token_ids=torch.from_numpy(ids).to(device),
            )
        return SpatialVLADecodedActions(actions=actions, actions_norm=norm, action_token_ids=ids)


#: the processor's own options (not the tokenizer's or the image processor's)
_PROCESSOR_OPTIONS = ("depth_unit", "allow_implausible_depth")


#: the camera name of a one-camera processor (the released layout names none)
DEFAULT_CAMERA_NAMES = ("image",)


def _camera_names(camera_names) -> list[str]:
    """``camera_names`` as a list of distinct non-empty strings (None -> ``["image"]``)."""
    if camera_names is None:
        return list(DEFAULT_CAMERA_NAMES)
    if isinstance(camera_names, str) or not all(isinstance(c, str) and c for c in camera_names):
        raise TypeError(
            f"camera_names must be a list of non-empty camera names, got {describe(camera_names)}"
        )
    names = list(camera_names)
    if not names or len(set(names)) != len(names):
        raise ValueError(f"camera_names must be at least one distinct name, got {names}")
    return names


def _lift_processor_options(kwargs: dict) -> dict:
    """The processor's own options given in ``common_kwargs`` -> flat keywords (a flat keyword wins), as
    ``_merge_kwargs`` validates ``common_kwargs`` against the common group only (a library TypeError)."""
    common = kwargs.get("common_kwargs")
    if not common or not any(k in common for k in _PROCESSOR_OPTIONS):
        return kwargs
    kwargs = {**kwargs, "common_kwargs": {k: v for k, v in common.items() if k not in _PROCESSOR_OPTIONS}}
    for key in _PROCESSOR_OPTIONS:
        if key in common:
            kwargs.setdefault(key, common[key])
    return kwargs


def _image_options(image_processor) -> list[str]:
    """The option names the image processor takes: transformers' ``ImagesKwargs`` and its own ``valid_kwargs``."""
    own = getattr(getattr(image_processor, "valid_kwargs", None), "__annotations__", {})
    return list(dict.fromkeys([*ImagesKwargs.__annotations__, *own]))


def _call_arguments(processor) -> list[str]:
    """Every keyword ``SpatialVLAProcessor.__call__`` accepts: ``images``, ``text``, the per-sample inputs and
    options of :class:`SpatialVLAProcessorKwargs`, the keyword groups, and the text / image options (also
    the image processor's own)."""
    names = ["images", "text", *SpatialVLAProcessorKwargs.__annotations__, "common_kwargs"]
    image_options = _image_options(getattr(processor, "image_processor", None))
    names += [*SpatialVLATextKwargs.__annotations__, *image_options]
    return list(dict.fromkeys(names))


SpatialVLAProcessor.register_for_auto_class("AutoProcessor")
