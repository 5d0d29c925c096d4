"""SpatialVLA configuration (``model_type="spatialvla"``).

A composite config: ``text_config`` (Gemma2), ``vision_config`` (SigLIP vision tower) and
``vision_zoe_config`` (ZoeDepth, optional), plus the Ego3D and action-token fields of the released
checkpoints (DESIGN.md section 8). A released ``config.json`` (written by transformers 4.47) loads unchanged:

* the legacy top-level ``_vocab_size`` key maps to ``vocab_size``;
* keys the 4.47 file omitted because they equalled the 4.47 class defaults are filled with those
  4.47 defaults (``_GEMMA2_447_DEFAULTS`` etc.), never with whatever a newer transformers defaults to;
* the 4.47-style ZoeDepth dict with a nested BEiT ``backbone_config`` is accepted as is;
* the action-token layout (:class:`~token_layout.ActionTokenLayout`) is the ``action_token_layout``
  dict; a file written before it existed has ``action_slot_sizes`` (3 contiguous slots) instead, which is
  converted; a released file has neither (the model then takes the layout from the processor's bin policy,
  else the released split with one warning).

This is a ``trust_remote_code`` Hub file: it imports transformers and (relatively) ``conventions``,
``token_layout`` and ``validation``.
"""

from __future__ import annotations

import copy
import math
import warnings
from typing import Any, ClassVar

from huggingface_hub.dataclasses import strict
from transformers import Gemma2Config, PretrainedConfig, SiglipVisionConfig, ZoeDepthConfig

from .conventions import EGO3D_NORM_CENTER_M, IGNORE_INDEX
from .token_layout import ActionTokenLayout, check_token_layout
from .validation import folder_listing, local_folder, positive_int

ATTENTION_MODES = ("causal", "prefix")

# Gemma2Config class defaults of transformers 4.47 (the version that wrote the released files).
_GEMMA2_447_DEFAULTS: dict[str, Any] = {
    "vocab_size": 256000,
    "hidden_size": 2304,
    "intermediate_size": 9216,
    "num_hidden_layers": 26,
    "num_attention_heads": 8,
    "num_key_value_heads": 4,
    "head_dim": 256,
    "hidden_activation": "gelu_pytorch_tanh",
    "max_position_embeddings": 8192,
    "initializer_range": 0.02,
    "rms_norm_eps": 1e-6,
    "use_cache": True,
    "pad_token_id": 0,
    "eos_token_id": 1,
    "bos_token_id": 2,
    "tie_word_embeddings": True,
    "rope_theta": 10000.0,
    "attention_bias": False,
    "attention_dropout": 0.0,
    "query_pre_attn_scalar": 256,
    "sliding_window": 4096,
    "final_logit_softcapping": 30.0,
    "attn_logit_softcapping": 50.0,
}

# SiglipVisionConfig class defaults of transformers 4.47.
_SIGLIP_447_DEFAULTS: dict[str, Any] = {
    "hidden_size": 768,
    "intermediate_size": 3072,
    "num_hidden_layers": 12,
    "num_attention_heads": 12,
    "num_channels": 3,
    "image_size": 224,
    "patch_size": 16,
    "hidden_act": "gelu_pytorch_tanh",
    "layer_norm_eps": 1e-6,
    "attention_dropout": 0.0,
}

# Generation-era keys that 4.47 stored inside sub-config dicts; they are not model parameters.
_DROP_KEYS = ("_attn_implementation_autoset", "cache_implementation")


def _resolve_legacy(sub: Any, defaults: dict[str, Any]) -> Any:
    """Return a copy of a sub-config dict with missing keys filled from the 4.47 ``defaults``.

    Config instances are returned unchanged (they were built explicitly by the caller).
    """
    if not isinstance(sub, dict):
        return sub
    out = copy.deepcopy(sub)
    for key, value in defaults.items():
        out.setdefault(key, value)
    for key in _DROP_KEYS:
        out.pop(key, None)
    return out


def _as_config(sub: Any, cls: type[PretrainedConfig]) -> PretrainedConfig:
    """Build a ``cls`` config from a dict (or keep an instance)."""
    if isinstance(sub, PretrainedConfig):
        return sub
    return cls(**sub)


# ----------------------------------------------------------------------------------------------------
# Sub-config presets (one helper per sub-model; the released and tiny presets differ only in sizes)
# ----------------------------------------------------------------------------------------------------

#: The two metric heads of ``zoedepth-nyu-kitti`` (indoor up to 10 m, outdoor up to 80 m).
ZOEDEPTH_BIN_CONFIGURATIONS = (
    {"n_bins": 64, "min_depth": 0.001, "max_depth": 10.0, "name": "nyu"},
    {"n_bins": 64, "min_depth": 0.001, "max_depth": 80.0, "name": "kitti"},
)

#: Sizes of the ZoeDepth presets: the released BEiT-L/384 depth model and a tiny one for tests.
ZOEDEPTH_PRESETS: dict[str, dict[str, Any]] = {
    "released": dict(
        hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, intermediate_size=4096,
        out_indices=(6, 12, 18, 24), neck_hidden_sizes=(256, 512, 1024, 1024), fusion_hidden_size=256,
        bin_embedding_dim=128, num_relative_features=32, patch_transformer_intermediate_size=1024,
    ),
    "tiny": dict(
        hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
        out_indices=(1, 2, 3, 4), neck_hidden_sizes=(8, 16, 32, 32), fusion_hidden_size=16,
        bin_embedding_dim=16, num_relative_features=8, patch_transformer_intermediate_size=128,
    ),
}  # fmt: skip


def zoedepth_config_dict(preset: str = "released") -> dict[str, Any]:
    """The ``vision_zoe_config`` dict of a ZoeDepth preset (``"released"`` or ``"tiny"``, see
    :data:`ZOEDEPTH_PRESETS`): a BEiT backbone at 384 x 384 (patch 16) and the two-head (nyu + kitti) metric
    head, which needs 4 patch-transformer layers of width 128 (DESIGN.md section 12). Bottleneck width = fusion width."""
    if preset not in ZOEDEPTH_PRESETS:
        raise ValueError(f"unknown ZoeDepth preset {preset!r}; presets: {sorted(ZOEDEPTH_PRESETS)}")
    p = ZOEDEPTH_PRESETS[preset]
    return dict(
        backbone_config=dict(
            model_type="beit",
            image_size=384,
            patch_size=16,
            hidden_size=p["hidden_size"],
            num_hidden_layers=p["num_hidden_layers"],
            num_attention_heads=p["num_attention_heads"],
            intermediate_size=p["intermediate_size"],
            use_relative_position_bias=True,
            reshape_hidden_states=False,
            layer_scale_init_value=0.1,
            out_indices=list(p["out_indices"]),
            out_features=[f"stage{i}" for i in p["out_indices"]],
        ),
        backbone_hidden_size=p["hidden_size"],
        neck_hidden_sizes=list(p["neck_hidden_sizes"]),
        fusion_hidden_size=p["fusion_hidden_size"],
        bottleneck_features=p["fusion_hidden_size"],
        bin_embedding_dim=p["bin_embedding_dim"],
        num_relative_features=p["num_relative_features"],
        bin_configurations=[dict(c) for c in ZOEDEPTH_BIN_CONFIGURATIONS],
        num_patch_transformer_layers=4,
        patch_transformer_hidden_size=128,
        patch_transformer_intermediate_size=p["patch_transformer_intermediate_size"],
        patch_transformer_num_attention_heads=4,
    )


def gemma2_config_dict(
    vocab_size: int,
    hidden_size: int,
    num_hidden_layers: int,
    num_attention_heads: int,
    num_key_value_heads: int,
    intermediate_size: int,
    **extra: Any,
) -> dict[str, Any]:
    """A ``text_config`` dict: Gemma2 with ``head_dim = query_pre_attn_scalar = hidden / heads``, untied head and
    256 image tokens (``extra`` overrides, e.g. the released ``head_dim=256``)."""
    head_dim = hidden_size // num_attention_heads
    out = dict(
        vocab_size=vocab_size,
        hidden_size=hidden_size,
        intermediate_size=intermediate_size,
        num_hidden_layers=num_hidden_layers,
        num_attention_heads=num_attention_heads,
        num_key_value_heads=num_key_value_heads,
        head_dim=head_dim,
        query_pre_attn_scalar=head_dim,
        tie_word_embeddings=False,
        num_image_tokens=256,
    )
    out.update(extra)
    return out


def siglip_config_dict(
    hidden_size: int,
    num_hidden_layers: int,
    num_attention_heads: int,
    intermediate_size: int,
    projection_dim: int,
) -> dict[str, Any]:
    """A ``vision_config`` dict: SigLIP vision tower at 224 px, patch 14 (256 patches), no pooling head."""
    return dict(
        hidden_size=hidden_size,
        intermediate_size=intermediate_size,
        num_hidden_layers=num_hidden_layers,
        num_attention_heads=num_attention_heads,
        patch_size=14,
        image_size=224,
        projection_dim=projection_dim,
        vision_use_head=False,
    )


def _released_text_config() -> dict[str, Any]:
    """Gemma2-2B of PaliGemma2-3B-pt-224 with the 265,347-token SpatialVLA vocabulary (DESIGN.md section 2)."""
    return gemma2_config_dict(265347, 2304, 26, 8, 4, 9216, head_dim=256, query_pre_attn_scalar=256,
                              sliding_window=4096)  # fmt: skip


def _released_vision_config() -> dict[str, Any]:
    """SigLIP So400m/14 at 224 px (DESIGN.md section 2)."""
    return siglip_config_dict(1152, 27, 16, 4304, projection_dim=2304)


def _explicit_tie(text_config: Any) -> bool:
    """``tie_word_embeddings`` as given in a ``text_config`` dict (a missing key is False: SpatialVLA never
    tied). A ``Gemma2Config`` instance carries its class default (True) unless set, so only dicts count."""
    return bool(text_config.get("tie_word_embeddings", False)) if isinstance(text_config, dict) else False


@strict
class SpatialVLAConfig(PretrainedConfig):
    r"""Configuration of [`SpatialVLAForConditionalGeneration`].

    Every argument is optional: ``SpatialVLAConfig()`` is the released 4B architecture (DESIGN.md section 2; the sub-configs
    of :func:`gemma2_config_dict` / :func:`siglip_config_dict` / :func:`zoedepth_config_dict` at the released
    sizes) without an action-token layout, like a released ``config.json``.

    Args:
        text_config (`dict` or `Gemma2Config`): the language model (Gemma2) config (default: the released
            Gemma2-2B with the 265,347-token vocabulary). Its ``tie_word_embeddings`` must stay False.
        vision_config (`dict` or `SiglipVisionConfig`): the SigLIP vision tower config (no pooling head;
            default: So400m/14 at 224 px).
        vision_zoe_config (`dict` or `ZoeDepthConfig`, *optional*): the frozen depth model; only used
            (and built) when ``use_vision_zoe`` is True (default then: the released ``zoedepth-nyu-kitti``).
        vocab_size (`int`): full vocabulary incl. ``<image>`` and the action tokens (legacy key
            ``_vocab_size``).
        image_token_index (`int`): id of the ``<image>`` placeholder token.
        action_token_begin_idx (`int`): id of the first action token; ids ``>=`` it are action tokens whose
            input embeddings come from ``spatial_embed_tokens``.
        spatial_token_num (`int`): number of action tokens ``V`` (rows of ``spatial_embed_tokens``).
        action_token_layout (`dict` or `ActionTokenLayout`, *optional*): the action-token layout
            ``{"slot_names": [...], "slot_ranges": [[lo, hi], ...]}`` (absolute ids; tokens per step = number
            of slots), inside ``[action_token_begin_idx, action_token_begin_idx + spatial_token_num)``.
            Released files lack it: see [`~SpatialVLAConfig.get_action_token_layout`].
        action_slot_sizes (`list[int]` of length 3, *optional*, legacy): sizes ``(Nt, Nr, Ng)`` of contiguous
            translation / rotation / gripper slots summing to ``spatial_token_num`` (files written before
            ``action_token_layout``); converted to the layout. Reading it back gives the sizes of a 3-slot
            contiguous layout, else None.
        action_chunk_size (`int`): T, the number of action steps per chunk.
        attention_mode (`str`): ``"causal"`` (default, how the released weights were trained) or ``"prefix"``
            (PaliGemma prefix-LM: bidirectional over image + prompt, causal over the suffix).
        projection_dim / hidden_size (`int`): projector output width (= text hidden size).
        ego3d_patch_reso (`int`): sub-patch resolution ``r`` of the Ego3D back-projection.
        n_freqs (`int`): number of sinusoid frequencies of the Ego3D encoding.
        use_spatial_token (`bool`): action-token input embeddings from the separate table.
        use_vision_zoe (`bool`): build the ZoeDepth model (otherwise depth must be passed by the caller).
        use_ego3d (`bool`): add the Ego3D position encoding to the SigLIP features (default True). False is
            the ablation without it: no ``position_embedding_3d`` module, depth and intrinsics are neither
            needed nor used (then ``use_vision_zoe`` must be False too: ZoeDepth only feeds Ego3D).
        num_views (`int`): cameras per sample (default 1, the released single view). Each view gives
            ``(image_size / patch_size)^2`` image tokens, views in the processor's camera order; the model's
            image inputs are then ``(B, V, ...)`` (docs/ARCHITECTURE.md, "Several cameras").
        use_extrinsics (`bool`): every view comes with ``extrinsic`` ``(B, V, 4, 4)`` ``T_robot_from_cam`` and
            Ego3D encodes robot-frame points, so the views share one metric frame. False (default): each
            view's points stay in its own camera frame (the released encoding); views are then told apart by
            their place in the sequence and, with several views, by a learned per-view embedding.
        ego3d_center_m (`list[float]` of 3) / ego3d_scale_m (`float`): the Ego3D frequency encoding sees
            ``(p - center) / scale``; released ``[0, 0, 2]`` / ``2`` (camera frame, scenes ~2 m deep). A
            robot-frame model sets its workspace centre and half-extent.
        state_dim (`int`): dimension of the optional robot-state input (proprioception, normalised by the
            processor); 0 (default, the released layout) = no state. With ``state_dim > 0`` a linear
            ``state_projector`` makes one extra token placed after the image tokens.
        tie_word_embeddings (`bool`): must be False (the output head is untied; True raises ``ValueError``).
    """

    model_type = "spatialvla"
    sub_configs: ClassVar[dict[str, type]] = {
        "text_config": Gemma2Config,
        "vision_config": SiglipVisionConfig,
        "vision_zoe_config": ZoeDepthConfig,
    }

    text_config: dict | Gemma2Config | None = None
    vision_config: dict | SiglipVisionConfig | None = None
    vision_zoe_config: dict | ZoeDepthConfig | None = None
    ignore_index: int = IGNORE_INDEX
    image_token_index: int = 257152
    vocab_size: int = 265347
    projection_dim: int = 2304
    hidden_size: int = 2304
    action_token_begin_idx: int = 257153
    spatial_token_num: int = 8194
    action_token_layout: dict | None = None
    action_chunk_size: int = 4
    attention_mode: str = "causal"
    use_spatial_token: bool = True
    ego3d_patch_reso: int = 2
    n_freqs: int = 8
    use_vision_zoe: bool = True
    use_ego3d: bool = True
    num_views: int = 1
    use_extrinsics: bool = False
    ego3d_center_m: list | None = None
    ego3d_scale_m: float = 2.0
    state_dim: int = 0
    bos_token_id: int | None = 2
    eos_token_id: int | None = 1
    pad_token_id: int | None = 0
    tie_word_embeddings: bool = False

    def __post_init__(self, **kwargs):
        legacy_slot_sizes = kwargs.pop("action_slot_sizes", None)
        legacy_vocab = kwargs.pop("_vocab_size", None)
        if legacy_vocab is not None:
            self.vocab_size = int(legacy_vocab)
        self.validate_attention_mode()
        self.validate_untied_head()
        text = self.text_config if self.text_config is not None else _released_text_config()
        self._check_untied(_explicit_tie(text), "text_config.tie_word_embeddings")
        self.text_config = _as_config(_resolve_legacy(text, _GEMMA2_447_DEFAULTS), Gemma2Config)
        vision = self.vision_config if self.vision_config is not None else _released_vision_config()
        self.vision_config = _as_config(_resolve_legacy(vision, _SIGLIP_447_DEFAULTS), SiglipVisionConfig)
        self.validate_depth_modules()
        zoe = self.vision_zoe_config
        if zoe is None and self.use_vision_zoe:
            zoe = zoedepth_config_dict("released")
        if isinstance(zoe, dict):
            zoe = {k: v for k, v in zoe.items() if k not in _DROP_KEYS}
        self.vision_zoe_config = None if zoe is None else _as_config(zoe, ZoeDepthConfig)
        for name in ("action_chunk_size", "ego3d_patch_reso", "n_freqs", "spatial_token_num", "num_views"):
            setattr(self, name, positive_int(name, getattr(self, name)))
        self.state_dim = positive_int("state_dim", self.state_dim, minimum=0)
        if self.ego3d_center_m is None:
            self.ego3d_center_m = list(EGO3D_NORM_CENTER_M)
        self.ego3d_center_m = [float(c) for c in self.ego3d_center_m]
        self.ego3d_scale_m = float(self.ego3d_scale_m)
        self.validate_views()
        self.set_action_token_layout(self._layout_from_fields(self.action_token_layout, legacy_slot_sizes))
        super().__post_init__(**kwargs)
        # the text config's flag is owned by this config: always untied (see _check_untied)
        self.text_config.tie_word_embeddings = False

    # ------------------------------------------------------------------ `@strict` class validators
    # ``__post_init__`` calls them where the value is first known (their ValueError reaches the caller as is);
    # the ``@strict`` machinery runs them all again after ``__init__`` and before every ``save_pretrained``
    # (a field set to a bad value later is caught there, wrapped in ``StrictDataclassClassValidationError``).
    def validate_attention_mode(self) -> None:
        """``attention_mode`` is one of :data:`ATTENTION_MODES`."""
        if self.attention_mode not in ATTENTION_MODES:
            raise ValueError(
                f"attention_mode must be one of {list(ATTENTION_MODES)}, got {self.attention_mode!r}"
            )

    def validate_untied_head(self) -> None:
        """``tie_word_embeddings`` stays False (see :meth:`_check_untied`)."""
        self._check_untied(self.tie_word_embeddings, "tie_word_embeddings")

    def validate_depth_modules(self) -> None:
        """ZoeDepth only feeds the Ego3D encoding: ``use_ego3d=False`` needs ``use_vision_zoe=False``."""
        if not self.use_ego3d and self.use_vision_zoe:
            raise ValueError(
                "use_ego3d=False needs use_vision_zoe=False: the ZoeDepth model only feeds the Ego3D encoding"
            )

    def validate_views(self) -> None:
        """``ego3d_center_m`` three finite metres, ``ego3d_scale_m`` positive, extrinsics only with Ego3D."""
        center = self.ego3d_center_m
        if center is not None and (len(center) != 3 or not all(math.isfinite(float(c)) for c in center)):
            raise ValueError(f"ego3d_center_m must be 3 finite numbers (metres), got {center!r}")
        if not (math.isfinite(float(self.ego3d_scale_m)) and float(self.ego3d_scale_m) > 0):
            raise ValueError(f"ego3d_scale_m must be a positive number of metres, got {self.ego3d_scale_m!r}")
        if self.use_extrinsics and not self.use_ego3d:
            raise ValueError(
                "use_extrinsics=True needs use_ego3d=True: the extrinsics only place Ego3D's points"
            )

    def validate_action_tokens(self) -> None:
        """Positive sizes, and a stored action-token layout inside the action tokens (:func:`check_token_layout`)."""
        for name in ("action_chunk_size", "ego3d_patch_reso", "n_freqs", "spatial_token_num"):
            positive_int(name, getattr(self, name))
        if self.action_token_layout is not None:
            layout = ActionTokenLayout.from_dict(self.action_token_layout)
            check_token_layout(
                layout, "", action_tokens=(self.action_token_begin_idx, self.spatial_token_num)
            )

    @staticmethod
    def _check_untied(value, name: str) -> None:
        """SpatialVLA's output head is never tied to the text embedding: ``True`` raises ``ValueError``.

        The action-token rows of the input come from the separate ``spatial_embed_tokens`` table and the
        text table is frozen in pre-training, while the head's action rows are trained (and re-gridded in
        post-training): tying would make the head a copy of the frozen, unused action rows of the text table.
        """
        if value:
            raise ValueError(
                f"{name}=True is not supported: SpatialVLA's output head (lm_head) is untied from the text "
                "embedding (its action-token rows are trained while the text table is frozen, and the action "
                "inputs come from spatial_embed_tokens), as in the released checkpoints; leave it False"
            )

    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path, *args, **kwargs):
        """``PretrainedConfig.from_pretrained``; a local folder that does not exist, or has no ``config.json``,
        raises ``FileNotFoundError`` naming it at once (no Hub retries)."""
        folder = local_folder(pretrained_model_name_or_path, "SpatialVLAConfig.from_pretrained", kwargs)
        if folder is not None:
            folder = folder / (kwargs.get("subfolder") or "")
            if not (folder / "config.json").is_file():
                raise FileNotFoundError(f"{folder} has no config.json; it holds: {folder_listing(folder)}")
        return super().from_pretrained(pretrained_model_name_or_path, *args, **kwargs)

    # ------------------------------------------------------------------ action-token layout
    def _layout_from_fields(self, layout, legacy_slot_sizes) -> ActionTokenLayout | None:
        """The layout from ``action_token_layout`` and / or the legacy ``action_slot_sizes`` (must agree)."""
        from_sizes = None
        if legacy_slot_sizes is not None:
            sizes = [int(s) for s in legacy_slot_sizes]
            if len(sizes) != 3 or sum(sizes) != self.spatial_token_num or min(sizes) < 1:
                raise ValueError(
                    f"action_slot_sizes {sizes} must be 3 positive sizes summing to "
                    f"spatial_token_num={self.spatial_token_num}"
                )
            from_sizes = ActionTokenLayout.from_slot_sizes(sizes, self.action_token_begin_idx)
        if layout is None:
            return from_sizes
        layout = ActionTokenLayout.from_dict(layout)
        layout.check_matches(from_sizes, "action_token_layout", "action_slot_sizes")
        return layout

    def set_action_token_layout(self, layout: ActionTokenLayout | dict | None) -> None:
        """Validate ``layout`` against the action-token range of this config and store it (as a dict)."""
        if layout is None:
            self.action_token_layout = None
            return
        layout = ActionTokenLayout.from_dict(layout)
        check_token_layout(layout, "", action_tokens=(self.action_token_begin_idx, self.spatial_token_num))
        self.action_token_layout = layout.to_dict()

    def get_action_token_layout(self, fallback: str = "warn") -> ActionTokenLayout | None:
        """The stored :class:`ActionTokenLayout`; without one (a released ``config.json``):

        * ``fallback="warn"``: the released split (gripper 2, the rest halved: 4096/4096/2) and a
          ``UserWarning`` (the model warns once and prefers the processor's bin policy, see
          ``SpatialVLAForConditionalGeneration.action_token_layout``);
        * ``fallback="none"``: None.
        """
        if fallback not in ("warn", "none"):
            raise ValueError(f"fallback must be 'warn' or 'none', got {fallback!r}")
        if self.action_token_layout is not None:
            return ActionTokenLayout.from_dict(self.action_token_layout)
        if fallback == "none":
            return None
        layout = ActionTokenLayout.released_split(self.spatial_token_num, self.action_token_begin_idx)
        warnings.warn(
            "config.json has no action_token_layout and no action_slot_sizes: assuming the released split "
            f"{layout.describe()} of {self.spatial_token_num} action tokens; load the model from a folder "
            "holding processor_config.json, or attach / pass the processor, to use the checkpoint's bin_policy",
            UserWarning,
            stacklevel=2,
        )
        return layout

    @property
    def action_slot_sizes(self) -> list[int] | None:
        """Legacy view: sizes of a 3-slot contiguous layout starting at ``action_token_begin_idx``, else None."""
        layout = self.get_action_token_layout(fallback="none")
        if layout is None or layout.tokens_per_step != 3:
            return None
        contiguous = ActionTokenLayout.from_slot_sizes(layout.slot_sizes, self.action_token_begin_idx)
        return list(layout.slot_sizes) if contiguous == layout else None

    @action_slot_sizes.setter
    def action_slot_sizes(self, sizes) -> None:
        self.set_action_token_layout(self._layout_from_fields(None, sizes))

    def get_action_slot_sizes(self) -> tuple[int, ...]:
        """Sizes of the layout's slots (the released-split fallback warns, see
        :meth:`get_action_token_layout`)."""
        return self.get_action_token_layout().slot_sizes

    def get_slot_ranges(self) -> tuple[tuple[int, int], ...]:
        """Absolute token-id ranges ``[lo, hi)`` of the layout's slots (fallback as above)."""
        return self.get_action_token_layout().slot_ranges

    def to_dict(self) -> dict[str, Any]:
        """Serialise; also writes the legacy ``_vocab_size`` key so 4.x-era tools can read the file."""
        out = super().to_dict()
        out["_vocab_size"] = self.vocab_size
        return out

    # ------------------------------------------------------------------ presets
    @classmethod
    def released_4b(cls, **kwargs) -> SpatialVLAConfig:
        """The released ``spatialvla-4b-224`` layout (DESIGN.md section 2) with the released 3-slot split; config
        only, no weights. ``SpatialVLAConfig()`` is the same architecture without an action-token layout (as a
        released ``config.json``)."""
        base = dict(action_slot_sizes=[4096, 4096, 2])
        base.update(kwargs)
        return cls(**base)

    @classmethod
    def tiny(
        cls,
        *,
        use_vision_zoe: bool = True,
        base_vocab_size: int = 1239,
        action_slot_sizes: tuple[int, int, int] = (64, 64, 2),
        action_tokenizer=None,
        text_hidden_size: int = 64,
        text_layers: int = 2,
        vision_hidden_size: int = 32,
        vision_layers: int = 2,
        **kwargs,
    ) -> SpatialVLAConfig:
        """A tiny random-init layout for fast CPU tests and demos (the fixture's sizes by default).

        Vocabulary: ``base_vocab_size`` ids ending with ``<image>``, then the action tokens
        (``sum(action_slot_sizes)``, or ``action_tokenizer.vocab_size`` with its :class:`ActionTokenLayout`
        for any tokenizer of ``action_tokenizer.py``); see "Token layout" in docs/ARCHITECTURE.md. The
        ZoeDepth part is :func:`zoedepth_config_dict` ``("tiny")``.
        """
        if action_tokenizer is not None:
            n_action = int(action_tokenizer.vocab_size)
            layout_kwargs = {"action_token_layout": action_tokenizer.token_layout(base_vocab_size).to_dict()}
        else:
            n_action = int(sum(action_slot_sizes))
            layout_kwargs = (
                {} if "action_token_layout" in kwargs else {"action_slot_sizes": list(action_slot_sizes)}
            )
        vocab = base_vocab_size + n_action
        base = dict(
            text_config=gemma2_config_dict(vocab, text_hidden_size, text_layers, 4, 2, 2 * text_hidden_size),
            vision_config=siglip_config_dict(
                vision_hidden_size, vision_layers, 4, 2 * vision_hidden_size, projection_dim=text_hidden_size
            ),
            vision_zoe_config=zoedepth_config_dict("tiny") if use_vision_zoe else None,
            use_vision_zoe=use_vision_zoe,
            vocab_size=vocab,
            image_token_index=base_vocab_size - 1,
            action_token_begin_idx=base_vocab_size,
            spatial_token_num=n_action,
            **layout_kwargs,
            projection_dim=text_hidden_size,
            hidden_size=text_hidden_size,
        )
        base.update(kwargs)
        return cls(**base)


# save_pretrained writes auto_map {"AutoConfig": ...} and copies this file (trust_remote_code)
SpatialVLAConfig.register_for_auto_class()

__all__ = [
    "ATTENTION_MODES",
    "ZOEDEPTH_PRESETS",
    "SpatialVLAConfig",
    "gemma2_config_dict",
    "resolve_attention",
    "siglip_config_dict",
    "zoedepth_config_dict",
]


def resolve_attention(config: SpatialVLAConfig) -> None:
    """Eager attention unless asked otherwise (the released numerics; the top-level value is what the library
    reports and checks); the language model always eager (Gemma2 softcaps attention logits and gets explicit
    4D masks: an explicit ``"sdpa"`` for it warns). SigLIP / BEiT keep an explicit request (e.g.
    ``attn_implementation={"vision_config": "sdpa"}`` for speed), else eager (bit-exact fixture parity)."""
    if config._attn_implementation is None:
        config._attn_implementation = {"": "eager"}
    text_cfg = config.text_config
    if text_cfg._attn_implementation == "sdpa":  # only an explicit request arrives here as "sdpa"
        warnings.warn(
            "attn_implementation='sdpa' was requested for the language model, but Gemma2 softcaps its "
            "attention logits (and SpatialVLA passes explicit 4D masks): the language model uses 'eager'; "
            "the vision tower (and ZoeDepth) keep the requested implementation",
            UserWarning,
            stacklevel=4,
        )
    if text_cfg._attn_implementation in (None, "sdpa"):
        text_cfg._attn_implementation = "eager"
    for sub in (config.vision_config, config.vision_zoe_config):
        if sub is not None and sub._attn_implementation is None:
            sub._attn_implementation = "eager"
    text_cfg.tie_word_embeddings = False
