"""SpatialVLA configuration (``model_type="spatialvla"``).

A composite config: ``text_config`` (Gemma2), ``vision_config`` (SigLIP vision tower) and
``vision_zoe_config`` (ZoeDepth, optional), plus the Ego3D and action-token fields of the released
checkpoints (SPEC section 8). A released ``config.json`` (written by transformers 4.47) loads unchanged:

* the legacy top-level ``_vocab_size`` key maps to ``vocab_size``;
* keys the 4.47 file omitted because they equalled the 4.47 class defaults are filled with those
  4.47 defaults (``_GEMMA2_447_DEFAULTS`` etc.), never with whatever a newer transformers defaults to;
* the 4.47-style ZoeDepth dict with a nested BEiT ``backbone_config`` is accepted as is;
* the action-token layout (:class:`~action_tokenizer.ActionTokenLayout`) is the ``action_token_layout``
  dict; a file written before it existed has ``action_slot_sizes`` (3 contiguous slots) instead, which is
  converted; a released file has neither (the model then takes the layout from the processor's bin policy,
  else the released split with one warning).

This is a ``trust_remote_code`` Hub file: it imports transformers and (relatively) ``action_tokenizer``.
"""

from __future__ import annotations

import copy
import warnings
from typing import Any, ClassVar

from transformers import Gemma2Config, PretrainedConfig, SiglipVisionConfig, ZoeDepthConfig

from .action_tokenizer import ActionTokenLayout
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


class SpatialVLAConfig(PretrainedConfig):
    r"""Configuration of [`SpatialVLAForConditionalGeneration`].

    Args:
        text_config (`dict` or `Gemma2Config`): the language model (Gemma2) config.
        vision_config (`dict` or `SiglipVisionConfig`): the SigLIP vision tower config (no pooling head).
        vision_zoe_config (`dict` or `ZoeDepthConfig`, *optional*): the frozen depth model; only used
            (and built) when ``use_vision_zoe`` is True.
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
    ignore_index: int = -100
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
    bos_token_id: int | None = 2
    eos_token_id: int | None = 1
    pad_token_id: int | None = 0
    tie_word_embeddings: bool = False

    def __post_init__(self, **kwargs):
        legacy_slot_sizes = kwargs.pop("action_slot_sizes", None)
        legacy_vocab = kwargs.pop("_vocab_size", None)
        if legacy_vocab is not None:
            self.vocab_size = int(legacy_vocab)
        if self.attention_mode not in ATTENTION_MODES:
            raise ValueError(
                f"attention_mode must be one of {list(ATTENTION_MODES)}, got {self.attention_mode!r}"
            )
        text = self.text_config if self.text_config is not None else {}
        self.text_config = _as_config(_resolve_legacy(text, _GEMMA2_447_DEFAULTS), Gemma2Config)
        vision = self.vision_config if self.vision_config is not None else {}
        self.vision_config = _as_config(_resolve_legacy(vision, _SIGLIP_447_DEFAULTS), SiglipVisionConfig)
        if self.vision_zoe_config is not None:
            zoe = self.vision_zoe_config
            if isinstance(zoe, dict):
                zoe = {k: v for k, v in zoe.items() if k not in _DROP_KEYS}
            self.vision_zoe_config = _as_config(zoe, ZoeDepthConfig)
        elif self.use_vision_zoe:
            raise ValueError(
                "use_vision_zoe=True needs a vision_zoe_config (the ZoeDepth config dict of the checkpoint); "
                "pass use_vision_zoe=False for a model that only takes sensor depth"
            )
        for name in ("action_chunk_size", "ego3d_patch_reso", "n_freqs", "spatial_token_num"):
            setattr(self, name, positive_int(name, getattr(self, name)))
        self.set_action_token_layout(self._layout_from_fields(self.action_token_layout, legacy_slot_sizes))
        super().__post_init__(**kwargs)
        self.text_config.tie_word_embeddings = False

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
        lo, hi = layout.id_span
        begin, end = self.action_token_begin_idx, self.action_token_begin_idx + self.spatial_token_num
        if lo < begin or hi > end:
            raise ValueError(
                f"action_token_layout {layout.describe()} must lie in the action tokens [{begin}, {end}) "
                f"(action_token_begin_idx={begin}, spatial_token_num={self.spatial_token_num})"
            )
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
        """The released ``spatialvla-4b-224`` layout (SPEC section 2); config only, no weights."""
        text = dict(
            vocab_size=265347,
            hidden_size=2304,
            intermediate_size=9216,
            num_hidden_layers=26,
            num_attention_heads=8,
            num_key_value_heads=4,
            head_dim=256,
            query_pre_attn_scalar=256,
            sliding_window=4096,
            tie_word_embeddings=False,
            num_image_tokens=256,
        )
        vision = dict(
            hidden_size=1152,
            intermediate_size=4304,
            num_hidden_layers=27,
            num_attention_heads=16,
            patch_size=14,
            image_size=224,
            projection_dim=2304,
            vision_use_head=False,
        )
        zoe = dict(
            backbone_config=dict(
                model_type="beit",
                image_size=384,
                patch_size=16,
                hidden_size=1024,
                num_hidden_layers=24,
                num_attention_heads=16,
                intermediate_size=4096,
                use_relative_position_bias=True,
                reshape_hidden_states=False,
                layer_scale_init_value=0.1,
                out_indices=[6, 12, 18, 24],
                out_features=["stage6", "stage12", "stage18", "stage24"],
            ),
            backbone_hidden_size=1024,
            neck_hidden_sizes=[256, 512, 1024, 1024],
            fusion_hidden_size=256,
            bottleneck_features=256,
            bin_embedding_dim=128,
            num_relative_features=32,
            bin_configurations=[
                {"n_bins": 64, "min_depth": 0.001, "max_depth": 10.0, "name": "nyu"},
                {"n_bins": 64, "min_depth": 0.001, "max_depth": 80.0, "name": "kitti"},
            ],
            num_patch_transformer_layers=4,
            patch_transformer_hidden_size=128,
            patch_transformer_intermediate_size=1024,
            patch_transformer_num_attention_heads=4,
        )
        base = dict(
            text_config=text,
            vision_config=vision,
            vision_zoe_config=zoe,
            vocab_size=265347,
            image_token_index=257152,
            action_token_begin_idx=257153,
            spatial_token_num=8194,
            action_slot_sizes=[4096, 4096, 2],
            projection_dim=2304,
            hidden_size=2304,
        )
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

        Token layout: ``<image>`` = ``base_vocab_size - 1``, action tokens follow it, so
        ``vocab_size = base_vocab_size + sum(action_slot_sizes)``; with ``action_tokenizer`` (any tokenizer
        of ``action_tokenizer.py``, e.g. the 7-token linear baseline) its ``vocab_size`` tokens and its
        :class:`ActionTokenLayout` instead. The ZoeDepth part is the two-head (nyu + kitti) layout, which
        needs 4 patch-transformer layers of width 128 (SPEC 12).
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
        heads = 4
        text = dict(
            vocab_size=vocab,
            hidden_size=text_hidden_size,
            intermediate_size=2 * text_hidden_size,
            num_hidden_layers=text_layers,
            num_attention_heads=heads,
            num_key_value_heads=2,
            head_dim=text_hidden_size // heads,
            query_pre_attn_scalar=text_hidden_size // heads,
            tie_word_embeddings=False,
            num_image_tokens=256,
        )
        vision = dict(
            hidden_size=vision_hidden_size,
            intermediate_size=2 * vision_hidden_size,
            num_hidden_layers=vision_layers,
            num_attention_heads=4,
            patch_size=14,
            image_size=224,
            projection_dim=text_hidden_size,
            vision_use_head=False,
        )
        zoe = None
        if use_vision_zoe:
            zoe = dict(
                backbone_config=dict(
                    model_type="beit",
                    image_size=384,
                    patch_size=16,
                    hidden_size=32,
                    num_hidden_layers=4,
                    num_attention_heads=2,
                    intermediate_size=64,
                    use_relative_position_bias=True,
                    reshape_hidden_states=False,
                    layer_scale_init_value=0.1,
                    out_indices=[1, 2, 3, 4],
                    out_features=["stage1", "stage2", "stage3", "stage4"],
                ),
                backbone_hidden_size=32,
                neck_hidden_sizes=[8, 16, 32, 32],
                fusion_hidden_size=16,
                bottleneck_features=16,
                bin_embedding_dim=16,
                num_relative_features=8,
                bin_configurations=[
                    {"n_bins": 64, "min_depth": 0.001, "max_depth": 10.0, "name": "nyu"},
                    {"n_bins": 64, "min_depth": 0.001, "max_depth": 80.0, "name": "kitti"},
                ],
                num_patch_transformer_layers=4,
                patch_transformer_hidden_size=128,
                patch_transformer_intermediate_size=128,
                patch_transformer_num_attention_heads=4,
            )
        base = dict(
            text_config=text,
            vision_config=vision,
            vision_zoe_config=zoe,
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

__all__ = ["SpatialVLAConfig", "ATTENTION_MODES"]
