"""SpatialVLA model: SigLIP + Ego3D position encoding + projector + Gemma2, with an optional frozen ZoeDepth.

Composed of transformers' own ``SiglipVisionModel``, ``Gemma2ForCausalLM`` and
``ZoeDepthForDepthEstimation`` plus :class:`~ego3d.Ego3DPositionEncoding`; released checkpoints
(transformers 4.47 layout) load unchanged. Numerics follow the released model (DESIGN.md sections 6, 12):

* input embeddings: text rows from Gemma2's scaled embedding (``E[id] * sqrt(hidden)``), action-token rows
  (``begin <= id < begin + spatial_token_num``) from ``spatial_embed_tokens`` scaled the same way, image
  rows ``(projector_out / sqrt(hidden)) * sqrt(hidden)`` with the normaliser in the activation dtype (the
  4.47 PaliGemma division followed by Gemma2's multiplication, kept for bf16 parity);
* 1-based position ids from the attention-mask cumsum (left padding is batch invariant);
* one attention-mask rule for training and inference: ``config.attention_mode`` ``"causal"`` (how the
  released weights were trained) or ``"prefix"`` (PaliGemma prefix-LM), passed to Gemma2 as explicit 4D
  eager masks (Gemma2 softcaps attention logits, so eager attention is used);
* loss on supervised positions only, with lm_head logits computed only there.

Decisions:

* weights: the 4.47 ZoeDepth/BEiT names (``depth_zoe.ZOEDEPTH_KEY_MAPPING``) are registered with
  ``register_checkpoint_conversion_mapping`` for this class; ``save_pretrained`` applies the reverse, so
  checkpoints are written in the released layout (and ``auto_map`` + the Hub files are written/copied);
* attention: Gemma2 eager (softcapping); SigLIP and BEiT default to eager too, which reproduces the
  authors' fixture bit for bit (request ``attn_implementation={"vision_config": "sdpa"}`` for speed);
* decoding: :meth:`~SpatialVLAForConditionalGeneration.predict_action` prefills once (keys / values then
  held in a ``StaticCache``) and runs exactly ``T*k`` greedy steps, step ``j`` computing logits only over the rows
  of slot ``j % k`` of the output head (:class:`SlotHead`); ``generate()`` also works (image inputs only
  at prefill, positions always from the mask) and :class:`ActionSlotLogitsProcessor` gives it the same
  constraint and the same tokens;
* transformers conventions: ``forward`` returns the library's multimodal causal-LM output (``attentions``,
  ``hidden_states``, ``image_outputs``, ``cache``; flags and ``return_dict`` from the keyword or the config),
  ``get_image_features`` a ``BaseModelOutputWithPooling``; the deliberate deviations (action-token rows of
  ``inputs_embeds``, eager default, flat released weight layout) are in docs/ARCHITECTURE.md and every model
  card;
* action-token layout: one :class:`~action_tokenizer.ActionTokenLayout`, from ``predict_action(layout=)``,
  else the processor (passed or attached; checked against the config), else ``config.action_token_layout``
  (released files: taken at load from the folder's ``processor_config.json``), else the released split
  with one warning (see :attr:`SpatialVLAForConditionalGeneration.action_token_layout`).

This is a ``trust_remote_code`` Hub file: only public transformers imports and relative imports of the
other top-level files.
"""

from __future__ import annotations

import inspect
import json
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from transformers import (
    DynamicCache,
    Gemma2ForCausalLM,
    GenerationMixin,
    LogitsProcessor,
    PreTrainedModel,
    SiglipVisionModel,
    StaticCache,
    ZoeDepthForDepthEstimation,
)
from transformers import initialization as hf_init
from transformers.modeling_outputs import (
    BaseModelOutputWithPooling,
    ModelOutput,
    MultimodalCausalLMOutputWithPast,
)
from transformers.utils import can_return_tuple
from transformers.utils.deprecation import deprecate_kwarg

from .action_tokenizer import ActionTokenLayout, build_action_tokenizer
from .configuration_spatialvla import SpatialVLAConfig
from .depth_zoe import ZOEDEPTH_KEY_MAPPING, estimate_depth
from .ego3d import Ego3DPositionEncoding, backproject_patches, validate_intrinsics
from .validation import (
    check_weights_folder,
    describe,
    local_folder,
    positive_int,
    require_json_file,
)

#: tolerance of the [0, 1] pixel range check (bf16 rounding of the processor's values stays inside)
PIXEL_RANGE_TOL = 1e-3
#: deepest plausible sensor depth (metres) accepted by the model; more is almost always millimetres
MAX_DEPTH_M = 1000.0

__all__ = [
    "ActionSlotLogitsProcessor",
    "SlotHead",
    "SpatialVLAActionOutput",
    "SpatialVLACausalLMOutputWithPast",
    "SpatialVLAImageOutput",
    "SpatialVLAForConditionalGeneration",
    "SpatialVLAMultiModalProjector",
    "SpatialVLAPreTrainedModel",
    "build_attention_masks",
    "positions_from_mask",
    "static_cache_masks",
]


def _register_key_mapping() -> None:
    """Register the 4.47 -> 5.x ZoeDepth/BEiT weight renames for our model class (public mechanism)."""
    try:
        from transformers.conversion_mapping import register_checkpoint_conversion_mapping
        from transformers.core_model_loading import WeightRenaming
    except ImportError:  # pragma: no cover - older transformers: fall back to `key_mapping=` by the caller
        return
    renames = [
        WeightRenaming(source_patterns=r"vision_zoe_model\." + src, target_patterns="vision_zoe_model." + tgt)
        for src, tgt in ZOEDEPTH_KEY_MAPPING.items()
    ]
    register_checkpoint_conversion_mapping("SpatialVLAForConditionalGeneration", renames, overwrite=True)


_register_key_mapping()


# ----------------------------------------------------------------------------------------------------
# Outputs and small modules
# ----------------------------------------------------------------------------------------------------


@dataclass
class SpatialVLAImageOutput(BaseModelOutputWithPooling):
    """Output of :meth:`SpatialVLAForConditionalGeneration.get_image_features` (the 5.x VLM convention:
    the vision tower's output, with the projected features as ``pooler_output``).

    Attributes:
        last_hidden_state: ``(B, N, vision hidden)`` SigLIP output (before the Ego3D position embedding).
        pooler_output: ``(B, N, projection_dim)`` image features as they enter the language model:
            ``projector(SigLIP + Ego3D) / sqrt(text hidden)`` (the released 4.47 PaliGemma scaling; the
            embedding normaliser multiplies it back in :meth:`~SpatialVLAForConditionalGeneration.embed_inputs`).
        hidden_states / attentions: SigLIP's, with ``output_hidden_states`` / ``output_attentions``.
        depth: ``(B, 1, S, S)`` float32 metres used for the Ego3D encoding (the sensor's, or ZoeDepth's).
    """

    depth: torch.FloatTensor | None = None


@dataclass
class SpatialVLACausalLMOutputWithPast(MultimodalCausalLMOutputWithPast):
    """Output of :meth:`SpatialVLAForConditionalGeneration.forward` (transformers' multimodal causal-LM output).

    Attributes:
        loss: scalar CE over the supervised (``labels != -100``, shifted) positions.
        logits: ``(B, L_kept, V)`` softcapped logits; with ``labels`` and ``logits_to_keep=None`` only the
            supervised positions, packed ``(N_supervised, V)`` in batch-major order.
        cache: the KV cache (``past_key_values`` is the library's deprecated alias, with its warning).
        hidden_states / attentions: Gemma2's per-layer hidden states / attention weights, with
            ``output_hidden_states`` / ``output_attentions`` (keyword, else the config's flag).
        image_outputs: :class:`SpatialVLAImageOutput` of the images (None without ``pixel_values``).
    """

    @property
    def image_features(self) -> torch.FloatTensor | None:
        """``image_outputs.pooler_output``: ``(B, N, projection_dim)`` image features / sqrt(hidden) (released)."""
        return None if self.image_outputs is None else self.image_outputs.pooler_output

    @property
    def depth(self) -> torch.FloatTensor | None:
        """``image_outputs.depth``: ``(B, 1, S, S)`` metres used for the Ego3D encoding."""
        return None if self.image_outputs is None else self.image_outputs.depth


@dataclass
class SpatialVLAActionOutput(ModelOutput):
    """Output of :meth:`SpatialVLAForConditionalGeneration.predict_action` (key or attribute access).

    Attributes:
        action_token_ids: ``(B, T*k)`` absolute token ids, step-major (``t0 r0 g0 t1 r1 g1 ...`` for the
            adaptive grids, k = tokens per step of the action-token layout).
        actions: ``(B, T, 7)`` float32 un-normalised actions (with a processor holding statistics), else None.
        actions_norm: ``(B, T, 7)`` float32 normalised actions (same condition), else None.
    """

    action_token_ids: torch.LongTensor | None = None
    actions: torch.FloatTensor | None = None
    actions_norm: torch.FloatTensor | None = None


class SpatialVLAMultiModalProjector(nn.Module):
    """``.linear``: Linear(vision hidden -> projection_dim, bias); (B, N, Hv) -> (B, N, projection_dim)."""

    def __init__(self, config: SpatialVLAConfig):
        super().__init__()
        self.linear = nn.Linear(config.vision_config.hidden_size, config.projection_dim, bias=True)

    def forward(self, image_features: torch.Tensor) -> torch.Tensor:
        return self.linear(image_features)


# ----------------------------------------------------------------------------------------------------
# Masks and positions (pure functions, vectorised)
# ----------------------------------------------------------------------------------------------------


def positions_from_mask(attention_mask: torch.Tensor, q_len: int) -> torch.Tensor:
    """1-based position ids ``(B, q_len)`` of the last ``q_len`` tokens from a 2D mask ``(B, K)``.

    A token's position is the number of real tokens up to and including it, so a left-padded sample gets
    the same positions as alone; padding positions are clamped to 1 (they are masked anyway).
    """
    pos = attention_mask.long().cumsum(-1)[:, -q_len:]
    return pos.clamp_min(1)


def build_attention_masks(
    attention_mask: torch.Tensor,
    q_len: int,
    mode: str,
    dtype: torch.dtype,
    token_type_ids: torch.Tensor | None = None,
    sliding_window: int | None = None,
) -> dict[str, torch.Tensor]:
    """Additive 4D eager masks for Gemma2, ``{"full_attention", "sliding_attention"}`` -> ``(B, 1, Q, K)``.

    Args:
        attention_mask: ``(B, K)`` 1 = real token, over past + current tokens (K = past + Q).
        q_len: number of current (query) tokens; they are the last ``q_len`` of the K.
        mode: ``"causal"``: key ``k`` visible to query ``q`` iff ``k <= q`` and ``k`` real. ``"prefix"``:
            additionally every real prefix key (``token_type_ids == 0``) is visible (bidirectional over
            image + prompt, causal over the suffix). Missing ``token_type_ids`` = all prefix.
        dtype: dtype of the additive mask (the attention-score dtype).
        token_type_ids: ``(B, K)`` or ``(B, Q)`` (then past keys count as prefix; they precede every
            query so this changes nothing).
        sliding_window: window of the sliding layers (in real-token positions); None = same as full.
    """
    bsz, kv_len = attention_mask.shape
    device = attention_mask.device
    real = attention_mask.bool()
    k_idx = torch.arange(kv_len, device=device)
    q_idx = k_idx[kv_len - q_len :]
    allowed = (k_idx[None, :] <= q_idx[:, None])[None] & real[:, None, :]  # (B, Q, K)
    if mode == "prefix":
        if token_type_ids is None:
            prefix_keys = real
        else:
            tt = token_type_ids.to(device)
            if tt.shape[-1] != kv_len:
                tt = torch.cat([tt.new_zeros(bsz, kv_len - tt.shape[-1]), tt[:, -q_len:]], dim=-1)
            prefix_keys = (tt == 0) & real
        allowed = allowed | prefix_keys[:, None, :]
    elif mode != "causal":
        raise ValueError(f"unknown attention mode {mode!r}")
    full = _additive(allowed, dtype)[:, None]
    sliding = full  # the same tensor unless the window is shorter than the keys
    if sliding_window is not None and kv_len > sliding_window:
        pos = attention_mask.long().cumsum(-1)
        near = (pos[:, -q_len:, None] - pos[:, None, :]) < sliding_window
        sliding = full.masked_fill(~near[:, None], torch.finfo(dtype).min)
    return {"full_attention": full, "sliding_attention": sliding}


def _additive(allowed: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Bool ``allowed`` -> additive mask of the same shape (0 where allowed, dtype minimum elsewhere), one
    allocation."""
    zero = torch.zeros((), dtype=dtype, device=allowed.device)
    minimum = torch.full((), torch.finfo(dtype).min, dtype=dtype, device=allowed.device)
    return torch.where(allowed, zero, minimum)


def static_cache_masks(
    attention_mask: torch.Tensor,
    n_steps: int,
    mode: str,
    dtype: torch.dtype,
    token_type_ids: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Additive masks of the static-cache decoder.

    The prefill runs over the prompt alone (:func:`build_attention_masks`, exactly as ``forward``); the
    decode steps run over a static KV cache of ``S = L + n_steps`` slots, the prompt in slots ``0..L-1``
    and the token fed at step ``j`` in slot ``L + j``: step ``j`` sees the real prompt keys and the slots
    up to its own, never a slot not written yet (the same causal / prefix rule: decode queries come after
    every prefix key).

    Args:
        attention_mask: ``(B, L)`` prompt mask, 1 = real token (left padded).
        n_steps: number of one-token decode steps after the prefill.
        mode: ``"causal"`` or ``"prefix"`` (prompt keys with ``token_type_ids == 0`` visible to all queries).
        dtype: dtype of the additive masks.
        token_type_ids: ``(B, L)`` or None (= the whole prompt is prefix).

    Returns:
        ``prefill (B, 1, L, L)`` and ``steps (B, 1, n_steps, S)`` (row ``j``: decode step ``j``).
    """
    bsz, prompt_len = attention_mask.shape
    prefill = build_attention_masks(attention_mask, prompt_len, mode, dtype, token_type_ids)["full_attention"]
    device = attention_mask.device
    real = torch.cat(
        [attention_mask.bool(), torch.ones(bsz, n_steps, dtype=torch.bool, device=device)], dim=1
    )  # (B, S)
    slots = torch.arange(prompt_len + n_steps, device=device)
    allowed = (slots[None, :] <= slots[prompt_len:, None])[None] & real[:, None, :]  # (B, n_steps, S)
    return prefill, _additive(allowed, dtype)[:, None]


def _softcap(logits: torch.Tensor, cap: float | None) -> torch.Tensor:
    return logits if cap is None else torch.tanh(logits / cap) * cap


# ----------------------------------------------------------------------------------------------------
# Model
# ----------------------------------------------------------------------------------------------------


class SpatialVLAPreTrainedModel(PreTrainedModel):
    config_class = SpatialVLAConfig
    config: SpatialVLAConfig
    base_model_prefix = ""
    main_input_name = "input_ids"
    supports_gradient_checkpointing = True
    _no_split_modules = ["Gemma2DecoderLayer", "SiglipEncoderLayer", "BeitLayer", "Ego3DPositionEncoding"]
    _skip_keys_device_placement = ["past_key_values", "cache"]
    _supports_sdpa = True
    _supports_flash_attn = False
    _supports_flex_attn = False

    def _init_weights(self, module: nn.Module) -> None:
        """Init of the modules that belong to no sub-model (SigLIP, Gemma2 and ZoeDepth init their own, see
        :meth:`initialize_weights`): N(0, ``text_config.initializer_range``) spatial table and projector (zero
        bias), Ego3D MLP xavier-uniform with gain 0.01 and zero biases, LayerNorm 1 / 0 (the released init);
        any other module (e.g. a new table made by ``resize_token_embeddings``) the library's generic init.

        Only ``transformers.initialization`` functions are used: they skip parameters already loaded or
        initialised (``_is_hf_initialized``)."""
        std = self.config.text_config.initializer_range
        ego3d = getattr(self, "position_embedding_3d", None)
        ego3d_layers = list(ego3d.position_embedding_head) if ego3d is not None else []
        projector = getattr(self, "multi_modal_projector", None)
        if any(module is layer for layer in ego3d_layers):
            if isinstance(module, nn.Linear):
                hf_init.xavier_uniform_(module.weight, gain=0.01)
                hf_init.zeros_(module.bias)
            elif isinstance(module, nn.LayerNorm):
                hf_init.ones_(module.weight)
                hf_init.zeros_(module.bias)
        elif projector is not None and module is projector.linear:
            hf_init.normal_(module.weight, mean=0.0, std=std)
            hf_init.zeros_(module.bias)
        elif module is getattr(self, "spatial_embed_tokens", None):
            hf_init.normal_(module.weight, mean=0.0, std=std)
        else:
            super()._init_weights(module)

    @torch.no_grad()
    def initialize_weights(self) -> None:
        """Give every module the init of the model that owns it, whether its weights are new or missing from a
        checkpoint: sub-models (SigLIP, Gemma2, ZoeDepth and its BEiT backbone) their own ``_init_weights``,
        everything else ours; parameters already loaded or initialised are kept.

        This is the library's dispatch (``PreTrainedModel.initialize_weights``) with one difference: for a
        custom-code class the library skips every parameter-less container module (a guard for remote code
        whose ``_init_weights`` bypasses ``transformers.initialization``), which would drop e.g. SigLIP's
        xavier init of its attention / MLP layers for missing weights (generic init instead: fc1 std 0.20 vs
        0.14 at the tiny size). Our ``_init_weights`` only uses the flag-aware ``transformers.initialization``
        functions, so the guard is not needed and a loaded model with missing weights is initialised exactly
        as a new one.
        """
        with hf_init.guard_torch_init_functions():
            _dispatch_init(self, self._initialize_weights)


def _dispatch_init(module: nn.Module, init_fn) -> None:
    """Children first, each sub-model (``PreTrainedModel``) with its own ``_initialize_weights``, then
    ``init_fn(module)`` (``is_custom_code=False``: see ``SpatialVLAPreTrainedModel.initialize_weights``)."""
    for child in module.children():
        _dispatch_init(child, child._initialize_weights if isinstance(child, PreTrainedModel) else init_fn)
    init_fn(module, False)


def _output_cache(outputs):
    """The KV cache of a decoder output: ``cache`` (transformers >= 5.2x) or ``past_key_values``, read
    without the deprecated alias."""
    fields = getattr(outputs, "__dataclass_fields__", {})
    return getattr(outputs, "cache" if "cache" in fields else "past_key_values", None)


def _read_json_file(path_or_repo, filename: str, hub_kwargs: dict | None = None) -> dict | None:
    """``filename`` of a local folder or Hub repo parsed as JSON; None when it has no such file."""
    if path_or_repo is None or str(path_or_repo) == "":
        return None
    folder = Path(path_or_repo)
    if folder.is_dir():
        path = folder / filename
        resolved = str(path) if path.is_file() else None
    else:
        from transformers.utils import cached_file

        resolved = cached_file(
            str(path_or_repo), filename, _raise_exceptions_for_missing_entries=False, **(hub_kwargs or {})
        )
    if resolved is None:
        return None
    try:
        return json.loads(Path(resolved).read_text())
    except ValueError as err:
        raise ValueError(f"corrupt {resolved}: {err}") from None


_LM_CACHE_KW: str | None = None


def _lm_cache_kwarg(model) -> str:
    """``"cache"`` (transformers >= 5.2x) or ``"past_key_values"`` for Gemma2Model.forward."""
    global _LM_CACHE_KW
    if _LM_CACHE_KW is None:
        params = inspect.signature(type(model).forward).parameters
        _LM_CACHE_KW = "cache" if "cache" in params else "past_key_values"
    return _LM_CACHE_KW


class SpatialVLAForConditionalGeneration(SpatialVLAPreTrainedModel, GenerationMixin):
    """SpatialVLA policy. Attributes (released weight names): ``vision_tower``, ``multi_modal_projector``,
    ``language_model`` (``Gemma2ForCausalLM``), ``vision_zoe_model`` (optional), ``position_embedding_3d``,
    ``spatial_embed_tokens``.
    """

    _tied_weights_keys: dict[str, str] = {}

    def __init__(self, config: SpatialVLAConfig):
        if config._attn_implementation is None:
            # nothing requested: eager, the released numerics (see below); the top-level value is what the
            # library reports and checks (e.g. config.output_attentions=True needs eager); sub-configs untouched
            config._attn_implementation = {"": "eager"}
        super().__init__(config)
        text_cfg = config.text_config
        if text_cfg._attn_implementation == "sdpa":  # only an explicit request arrives here as "sdpa"
            warnings.warn(
                "attn_implementation='sdpa' was requested for the language model, but Gemma2 softcaps its "
                "attention logits (and SpatialVLA passes explicit 4D masks): the language model uses 'eager'; "
                "the vision tower (and ZoeDepth) keep the requested implementation",
                UserWarning,
                stacklevel=3,
            )
        if text_cfg._attn_implementation in (None, "sdpa"):
            text_cfg._attn_implementation = "eager"  # softcapping + explicit 4D masks
        # SigLIP / BEiT default to eager like the released model (bit-exact fixture parity); ask for
        # e.g. attn_implementation={"vision_config": "sdpa"} explicitly for speed.
        for sub in (config.vision_config, config.vision_zoe_config):
            if sub is not None and sub._attn_implementation is None:
                sub._attn_implementation = "eager"
        text_cfg.tie_word_embeddings = False
        self.vision_tower = SiglipVisionModel(config.vision_config)
        self.multi_modal_projector = SpatialVLAMultiModalProjector(config)
        self.language_model = Gemma2ForCausalLM(text_cfg)
        if config.use_vision_zoe:
            self.vision_zoe_model = ZoeDepthForDepthEstimation(config.vision_zoe_config)
            self.vision_zoe_model.requires_grad_(False)
        else:
            self.vision_zoe_model = None
            # sensor-depth deployments may load a released checkpoint and drop its depth model
            self._keys_to_ignore_on_load_unexpected = [r"vision_zoe_model\."]
        # use_ego3d=False (the ablation): no module, so its absence is visible in the state dict too
        self.position_embedding_3d = (
            Ego3DPositionEncoding(
                reso=config.ego3d_patch_reso,
                hidden_size=config.vision_config.hidden_size,
                n_freqs=config.n_freqs,
            )
            if config.use_ego3d
            else None
        )
        self.spatial_embed_tokens = nn.Embedding(config.spatial_token_num, text_cfg.hidden_size)
        self.post_init()

    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path, *args, **kwargs):
        """``PreTrainedModel.from_pretrained``; the loaded ZoeDepth is frozen again (loading replaces the
        parameters, which resets ``requires_grad``). A ``config.json`` without an action-token layout (the
        released files) takes it from the bin policy of the folder's ``processor_config.json``; a layout
        that disagrees with that file raises ``ValueError`` naming both."""
        folder = local_folder(pretrained_model_name_or_path, f"{cls.__name__}.from_pretrained", kwargs)
        if folder is not None:
            cls._check_checkpoint_folder(folder / (kwargs.get("subfolder") or ""), kwargs)
        kwargs.setdefault("use_safetensors", True)  # never unpickle weights (*.bin)
        loaded = super().from_pretrained(pretrained_model_name_or_path, *args, **kwargs)
        model = loaded[0] if isinstance(loaded, tuple) else loaded
        model.freeze_depth_model()
        if folder is not None:
            model._adopt_folder_layout(folder, kwargs.get("subfolder", ""))
        return loaded

    @staticmethod
    def _check_checkpoint_folder(folder: Path, kwargs: dict) -> None:
        """Fail fast, naming the file: ``config.json`` must exist and parse (unless a config is passed) and the
        weights must be complete safetensors files (``validation.check_weights_folder``; no pickle)."""
        if kwargs.get("config") is None:
            require_json_file(folder, "config.json", ", so it is not a SpatialVLA checkpoint folder")
        if kwargs.get("use_safetensors", True) is False:
            raise ValueError("use_safetensors=False would unpickle weight files: only safetensors are loaded")
        check_weights_folder(folder)

    # ------------------------------------------------------------------ embeddings API
    def get_input_embeddings(self) -> nn.Module:
        return self.language_model.get_input_embeddings()

    def set_input_embeddings(self, value: nn.Module) -> None:
        self.language_model.set_input_embeddings(value)

    def get_output_embeddings(self) -> nn.Module:
        return self.language_model.get_output_embeddings()

    def set_output_embeddings(self, value: nn.Module) -> None:
        self.language_model.set_output_embeddings(value)

    # ------------------------------------------------------------------ freezing helpers
    def freeze_text_embeddings(self, frozen: bool = True) -> None:
        """Freeze (or unfreeze) the text embedding table (pre-training recipe); action rows come from
        the separate, trainable ``spatial_embed_tokens``."""
        self.get_input_embeddings().weight.requires_grad_(not frozen)

    def freeze_depth_model(self, frozen: bool = True) -> None:
        """Freeze the ZoeDepth model (default at construction) and keep it in eval mode."""
        if self.vision_zoe_model is not None:
            self.vision_zoe_model.requires_grad_(not frozen)
            if frozen:
                self.vision_zoe_model.eval()

    def train(self, mode: bool = True):
        super().train(mode)
        zoe = getattr(self, "vision_zoe_model", None)
        if zoe is not None and not any(p.requires_grad for p in zoe.parameters()):
            zoe.eval()  # a frozen depth model never runs in train mode (no dropout/BN updates)
        return self

    # ------------------------------------------------------------------ action grids (post-training)
    @torch.no_grad()
    def regrid_action_tokens(self, old_tokenizer, new_tokenizer) -> None:
        """Spatial embedding adaptation (DESIGN.md section 5), in place: both action-token tables from grids ``old_tokenizer``
        to ``new_tokenizer`` (``SpatialActionTokenizer`` s with this model's ``spatial_token_num`` tokens).

        The input rows (``spatial_embed_tokens`` ``(V, hidden)``) and the output-head rows of the action tokens
        (``lm_head.weight[begin : begin + V]``) become ``old_tokenizer.adapt_embeddings(new_tokenizer, rows)``:
        trilinear interpolation at the new cells' centroids. Deterministic, so a LoRA adapter stores only the
        trained input table and the head rows are redone at load (:meth:`load_adapter`,
        ``train/merge_lora.py``) exactly as ``train/finetune.py --adapt_grids`` did before training.
        """
        n = int(self.config.spatial_token_num)
        for side, tokenizer in (("old", old_tokenizer), ("new", new_tokenizer)):
            if int(tokenizer.vocab_size) != n:
                raise ValueError(
                    f"the {side} grids have {tokenizer.vocab_size} action tokens, the model {n} "
                    "(config.spatial_token_num): re-gridding keeps the number of action tokens"
                )
        table = self.spatial_embed_tokens.weight
        table.copy_(old_tokenizer.adapt_embeddings(new_tokenizer, table))
        head = self.get_output_embeddings().weight
        rows = slice(self.config.action_token_begin_idx, self.config.action_token_begin_idx + n)
        head[rows] = old_tokenizer.adapt_embeddings(new_tokenizer, head[rows])
        self._action_row_grids = (new_tokenizer.bin_policy, dict(new_tokenizer.action_config))

    def adopt_adapter_grids(self, adapter: str | os.PathLike, **hub_kwargs) -> bool:
        """Before loading a LoRA ``adapter`` folder of ``train/finetune.py``: re-grid this model's action rows
        (:meth:`regrid_action_tokens`) when the adapter was trained on other grids; returns whether it did.

        The adapter's grids are the ``bin_policy`` of its ``processor_config.json``; this model's are those of
        its last :meth:`regrid_action_tokens`, else those of the ``processor_config.json`` of the folder it was
        loaded from (``name_or_path``). Raises ``ValueError`` (saying to merge the run instead) when the
        adapter has other grids and this model's cannot be found; warns when the adapter folder has no grids.
        """
        adapter_proc = _read_json_file(adapter, "processor_config.json", hub_kwargs)
        if adapter_proc is None or adapter_proc.get("bin_policy") is None:
            warnings.warn(
                f"{adapter} has no processor_config.json with a bin_policy: cannot check that this adapter was "
                "trained on the base model's action grids (a spatialvla.train.finetune output folder has one)",
                UserWarning,
                stacklevel=3,
            )
            return False
        current = self.__dict__.get("_action_row_grids")
        if current is None:
            base_proc = _read_json_file(self.name_or_path, "processor_config.json", hub_kwargs)
            if base_proc is None or base_proc.get("bin_policy") is None:
                raise ValueError(
                    f"cannot tell which action grids the base model ({self.name_or_path!r}) was trained on (no "
                    f"processor_config.json with a bin_policy there), so the adapter {adapter} cannot be loaded "
                    "onto it safely: merge the run instead (python -m spatialvla.train.merge_lora --adapter "
                    f"{adapter} --base BASE --out MERGED) and load the merged folder"
                )
            current = (base_proc["bin_policy"], base_proc.get("action_config"))
        if current[0] == adapter_proc["bin_policy"]:
            return False
        self.regrid_action_tokens(
            build_action_tokenizer(*current),
            build_action_tokenizer(adapter_proc["bin_policy"], adapter_proc.get("action_config")),
        )
        return True

    def load_adapter(self, peft_model_id: str | None = None, *args, **kwargs):
        """transformers' ``load_adapter`` (peft) after :meth:`adopt_adapter_grids`.

        ``AutoModel.from_pretrained(lora_dir, trust_remote_code=True)`` loads the base model named in the
        adapter's ``adapter_config.json`` and calls this, so a run trained with ``--adapt_grids`` loads with its
        re-gridded output-head rows (its logits equal the merged model's) instead of the base grids' rows.
        """
        if peft_model_id is not None:
            hub = kwargs.get("adapter_kwargs") or {}
            self.adopt_adapter_grids(peft_model_id, **{k: hub[k] for k in ("revision", "token") if k in hub})
        return super().load_adapter(peft_model_id, *args, **kwargs)

    def trainable_parameter_summary(self) -> dict[str, dict[str, int]]:
        """``{top-level module: {"trainable": n, "total": n}}`` plus ``"all"``."""
        out: dict[str, dict[str, int]] = {}
        for name, param in self.named_parameters():
            top = name.split(".", 1)[0]
            entry = out.setdefault(top, {"trainable": 0, "total": 0})
            entry["total"] += param.numel()
            entry["trainable"] += param.numel() if param.requires_grad else 0
        out["all"] = {
            "trainable": sum(v["trainable"] for v in out.values()),
            "total": sum(v["total"] for v in out.values()),
        }
        return out

    # ------------------------------------------------------------------ image path
    def estimate_depth(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """ZoeDepth metric depth ``(B, 1, H, W)`` float32 metres from ``pixel_values`` in [0, 1]."""
        if self.vision_zoe_model is None:
            raise ValueError("this model has no depth model (use_vision_zoe=False): pass depth= in metres")
        return estimate_depth(self.vision_zoe_model, pixel_values)

    @can_return_tuple
    def get_image_features(
        self,
        pixel_values: torch.Tensor,
        intrinsic: torch.Tensor | None = None,
        depth: torch.Tensor | None = None,
        output_attentions: bool | None = None,
        output_hidden_states: bool | None = None,
        **kwargs,
    ) -> SpatialVLAImageOutput | tuple:
        """Image features as transformers 5 VLMs return them, with the camera and depth as extra inputs.

        Args:
            pixel_values: ``(B, 3, S, S)`` RGB in [0, 1] (normalised here with mean = std = 0.5).
            intrinsic: ``(B, 3, 3)`` or ``(3, 3)`` intrinsics scaled to the S x S input (required).
            depth: optional ``(B, 1, S, S)`` metres (sensor); ZoeDepth runs only when it is None.
            output_attentions / output_hidden_states: SigLIP's attentions / hidden states (default: the
                config's flags); ``return_dict=False`` (keyword or config) gives the tuple.

        Returns:
            :class:`SpatialVLAImageOutput`: ``pooler_output`` ``(B, N, projection_dim)`` the features the
            language model sees (``projector(SigLIP + Ego3D) / sqrt(text hidden)``, released scaling),
            ``last_hidden_state`` SigLIP's, ``depth`` float32 metres.
        """
        if kwargs:
            raise TypeError(
                f"get_image_features() got unexpected keyword argument(s) {sorted(kwargs)}; accepted: "
                "pixel_values, intrinsic, depth, output_attentions, output_hidden_states, return_dict"
            )
        self._check_image_inputs(pixel_values, intrinsic, depth)
        return self._image_outputs(
            pixel_values, intrinsic, depth, *self._output_flags(output_attentions, output_hidden_states)
        )

    def _output_flags(self, output_attentions: bool | None, output_hidden_states: bool | None):
        """``(output_attentions, output_hidden_states)``: the keywords, else ``config``'s flags."""
        attentions = self.config.output_attentions if output_attentions is None else output_attentions
        hidden = self.config.output_hidden_states if output_hidden_states is None else output_hidden_states
        return bool(attentions), bool(hidden)

    def _image_outputs(
        self,
        pixel_values,
        intrinsic,
        depth,
        output_attentions: bool = False,
        output_hidden_states: bool = False,
    ) -> SpatialVLAImageOutput:
        """:meth:`get_image_features` after :meth:`_check_image_inputs` (callers that checked already)."""
        vis_dtype = self.vision_tower.get_input_embeddings().weight.dtype
        x = ((pixel_values.to(torch.float32) - 0.5) / 0.5).to(vis_dtype)
        vision = self.vision_tower(
            pixel_values=x, output_attentions=output_attentions, output_hidden_states=output_hidden_states
        )
        feats = vision.last_hidden_state
        if self.position_embedding_3d is None:  # use_ego3d=False: depth and K are not used
            projected = self.multi_modal_projector(feats)
        else:
            if depth is None:
                depth = self.estimate_depth(pixel_values)
            depth = depth.to(device=feats.device, dtype=torch.float32)
            points = backproject_patches(
                depth,
                intrinsic.to(device=feats.device, dtype=torch.float32),
                patch_size=self.config.vision_config.patch_size,
                reso=self.config.ego3d_patch_reso,
            )
            projected = self.multi_modal_projector(feats + self.position_embedding_3d(points).to(feats.dtype))
        return SpatialVLAImageOutput(
            last_hidden_state=feats,
            pooler_output=projected / (self.config.text_config.hidden_size**0.5),
            hidden_states=vision.hidden_states,
            attentions=vision.attentions,
            depth=depth,
        )

    def _check_image_inputs(self, pixel_values, intrinsic, depth, input_ids=None) -> None:
        """Validate the image inputs (and ``input_ids``) where they enter the model, with one host sync.

        ``pixel_values`` ``(B, 3, S, S)`` float in [0, 1] (S = ``vision_config.image_size``), finite;
        ``intrinsic`` ``(B, 3, 3)`` / ``(3, 3)`` a valid pinhole K (``ego3d.validate_intrinsics``) at the
        S x S input (principal point outside it: a warning); ``depth`` ``(B, 1, S, S)`` finite metres
        ``>= 0`` and ``<= MAX_DEPTH_M``; ``input_ids`` ``(B, L)`` integer ids in the vocabulary. Shapes are
        checked without touching the values; the value checks are reductions on the inputs' device.
        """
        size = int(self.config.vision_config.image_size)
        if pixel_values is None:
            raise ValueError(
                f"pixel_values (B, 3, {size}, {size}) in [0, 1] are required (the processor's output): the policy "
                "cannot act without an image"
            )
        if intrinsic is None and self.config.use_ego3d:
            raise ValueError("intrinsic (B, 3, 3) scaled to the model input is required with pixel_values")
        if not isinstance(pixel_values, torch.Tensor):
            raise TypeError(
                f"pixel_values must be a torch tensor (B, 3, {size}, {size}), got {describe(pixel_values)}"
            )
        if pixel_values.ndim != 4 or tuple(pixel_values.shape[1:]) != (3, size, size):
            raise ValueError(
                f"pixel_values must have shape (B, 3, {size}, {size}) (the processor's output), got "
                f"{tuple(pixel_values.shape)}"
            )
        if not pixel_values.is_floating_point():
            raise TypeError(
                f"pixel_values must be floating point in [0, 1], got {pixel_values.dtype} (uint8 pixels? use the "
                "processor, which rescales by 1/255)"
            )
        b = pixel_values.shape[0]
        if intrinsic is not None:  # None only reaches here for a use_ego3d=False model
            if not isinstance(intrinsic, torch.Tensor):
                raise TypeError(f"intrinsic must be a torch tensor (B, 3, 3), got {describe(intrinsic)}")
            if tuple(intrinsic.shape) not in ((b, 3, 3), (3, 3)):
                raise ValueError(
                    f"intrinsic must have shape ({b}, 3, 3) or (3, 3), got {tuple(intrinsic.shape)}"
                )
        if depth is not None:
            if not isinstance(depth, torch.Tensor):
                raise TypeError(
                    f"depth must be a torch tensor (B, 1, {size}, {size}) in metres, got {describe(depth)}"
                )
            if tuple(depth.shape) != (b, 1, size, size):
                raise ValueError(
                    f"depth must have shape ({b}, 1, {size}, {size}) (metres, the processor's output), got "
                    f"{tuple(depth.shape)}"
                )
            if not depth.is_floating_point():
                raise TypeError(f"depth must be floating point metres, got {depth.dtype} (millimetres? the "
                                "processor converts with depth_unit='mm')")  # fmt: skip
        if input_ids is not None and input_ids.shape[0] != b:
            raise ValueError(f"input_ids has batch size {input_ids.shape[0]}, pixel_values {b}")
        flags = self._input_flags(pixel_values, intrinsic, depth, input_ids, size)
        if any(flags):
            self._raise_input_problem(flags, pixel_values, intrinsic, depth, input_ids, size)

    def _input_flags(self, pixel_values, intrinsic, depth, input_ids, size: int) -> list[bool]:
        """``[pixels bad, K bad, principal point outside, depth bad, ids bad]``: a few reductions on the
        inputs' device and one device-to-host copy (comparisons with NaN are False, so NaN counts as bad)."""
        with torch.no_grad():
            dev = pixel_values.device
            if intrinsic is None:  # only a use_ego3d=False model accepts none
                k_checks = torch.ones(2, dtype=torch.bool, device=dev)
            else:
                k = intrinsic.detach().reshape(-1, 9).to(device=dev, dtype=torch.float32)
                k_lo, k_hi, c_lo, c_hi = self._intrinsic_bounds(dev, size)
                k_ok = ((k >= k_lo) & (k <= k_hi)).all(1) & (
                    k[:, 3].abs() <= 1e-6 * k[:, 4].abs().clamp_min(1.0)
                )
                k_checks = torch.stack([k_ok.all(), ((k >= c_lo) & (k <= c_hi)).all()])
            parts = [torch.stack(torch.aminmax(pixel_values.detach())).float(), k_checks]
            if depth is not None:
                parts.append(torch.stack(torch.aminmax(depth.detach())).float().to(dev))
            if input_ids is not None:
                parts.append(torch.stack(torch.aminmax(input_ids.detach())).float().to(dev))
            values = torch.cat([t.float() for t in parts]).tolist()
        p_lo, p_hi, k_good, centre_good = values[:4]
        rest = values[4:]
        depth_bad = ids_bad = False
        if depth is not None:
            d_lo, d_hi = rest[:2]
            depth_bad = not (d_lo >= 0 and d_hi <= MAX_DEPTH_M)
            rest = rest[2:]
        if input_ids is not None:
            ids_bad = not (rest[0] >= 0 and rest[1] < self.config.text_config.vocab_size)
        pixels_bad = not (p_lo >= -PIXEL_RANGE_TOL and p_hi <= 1 + PIXEL_RANGE_TOL)
        return [pixels_bad, not k_good, not centre_good, depth_bad, ids_bad]

    def _intrinsic_bounds(self, device, size: int) -> tuple[torch.Tensor, ...]:
        """Element bounds of a flattened valid K (``fx, fy > 0``, finite, bottom row ``[0, 0, 1]``) and of a
        principal point inside the ``size`` x ``size`` input; cached per device."""
        cache = self.__dict__.setdefault("_k_bounds", {})
        key = (str(device), int(size))
        if key not in cache:
            big = torch.finfo(torch.float32).max
            tiny = 1e-45  # the smallest float32 above 0: ``>= tiny`` is ``> 0``
            tol = 1e-6
            k_lo = [tiny, -big, -big, -big, tiny, -big, -tol, -tol, 1 - tol]
            k_hi = [big, big, big, big, big, big, tol, tol, 1 + tol]
            inf = float("inf")
            c_lo = [-inf, -inf, 0.0, -inf, -inf, 0.0, -inf, -inf, -inf]
            c_hi = [inf, inf, float(size), inf, inf, float(size), inf, inf, inf]
            cache[key] = tuple(
                torch.tensor(v, dtype=torch.float32, device=device) for v in (k_lo, k_hi, c_lo, c_hi)
            )
        return cache[key]

    def _raise_input_problem(self, flags, pixel_values, intrinsic, depth, input_ids, size: int) -> None:
        """Slow path of :meth:`_check_image_inputs`: the detailed message (or the principal-point warning)."""
        pixels_bad, k_bad, outside, depth_bad, ids_bad = flags
        if pixels_bad:
            pv = pixel_values.detach().float()
            finite = torch.isfinite(pv)
            if not bool(finite.all()):
                idx = [int(i) for i in torch.nonzero(~finite)[0]]
                raise ValueError(
                    f"pixel_values hold {int((~finite).sum())} NaN/inf value(s); the first at (batch, channel, "
                    f"row, col) = {tuple(idx)}"
                )
            lo, hi = float(pv.min()), float(pv.max())
            if hi > 1 + PIXEL_RANGE_TOL:
                hint = "0..255 pixels? divide by 255, or use the processor" if hi > 2 else "rescale to [0, 1]"
            else:
                hint = (
                    "already normalised to [-1, 1]? pass the processor's pixel_values (the model normalises "
                    "with mean = std = 0.5 itself)"
                )
            raise ValueError(
                f"pixel_values must lie in [0, 1] (RGB / 255), got min {lo:g}, max {hi:g}: {hint}"
            )
        if k_bad:
            validate_intrinsics(intrinsic, name="intrinsic")  # raises naming the problem
            raise ValueError(f"intrinsic is not a valid pinhole K: {intrinsic.tolist()}")  # pragma: no cover
        if depth_bad:
            d = depth.detach().float()
            finite = torch.isfinite(d)
            if not bool(finite.all()):
                idx = tuple(int(i) for i in torch.nonzero(~finite)[0])
                raise ValueError(
                    f"depth holds {int((~finite).sum())} NaN/inf value(s), the first at (batch, 0, row, col) = {idx}; "
                    "mark missing readings with 0 (the processor does)"
                )
            lo, hi = float(d.min()), float(d.max())
            if lo < 0:
                raise ValueError(f"depth must be >= 0 metres (0 = no reading), got min {lo:g}")
            raise ValueError(
                f"depth reaches {hi:g} m (limit {MAX_DEPTH_M:g} m): millimetres? convert to metres (the processor "
                "does with depth_unit='mm')"
            )
        if ids_bad:
            vocab = self.config.text_config.vocab_size
            lo, hi = int(input_ids.min()), int(input_ids.max())
            raise ValueError(
                f"input_ids must lie in [0, {vocab}) (the model's vocabulary), got min {lo}, max {hi}"
            )
        if outside:
            validate_intrinsics(intrinsic, size, size, name="intrinsic (scaled to the model input)")

    def embed_inputs(
        self,
        input_ids: torch.LongTensor,
        image_features: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Released input embeddings ``(B, L, hidden)`` (already multiplied by sqrt(hidden)).

        Text rows: Gemma2's scaled embedding; action rows: ``spatial_embed_tokens`` * sqrt(hidden);
        ``<image>`` rows: ``image_features * normaliser`` (``get_image_features(...).pooler_output``, already
        divided by sqrt(hidden)) in order of appearance. The action rows are why ``inputs_embeds`` must come
        from here rather than ``get_input_embeddings()(input_ids)`` (docs/ARCHITECTURE.md, "Deviations").
        """
        embed = self.get_input_embeddings()
        text = embed(input_ids)
        dtype = text.dtype
        sqrt_h = self.config.text_config.hidden_size**0.5
        normalizer = torch.tensor(sqrt_h, dtype=dtype, device=text.device)
        cfg = self.config
        if cfg.use_spatial_token:
            offset = input_ids - cfg.action_token_begin_idx
            is_action = (offset >= 0) & (offset < cfg.spatial_token_num)
            act = self.spatial_embed_tokens(offset.clamp(0, cfg.spatial_token_num - 1)).to(dtype) * normalizer
            text = torch.where(is_action[..., None], act, text)
        if image_features is not None:
            is_image = input_ids == cfg.image_token_index
            n_tokens, n_feats = int(is_image.sum()), image_features.shape[0] * image_features.shape[1]
            if n_tokens != n_feats:
                raise ValueError(
                    f"{n_tokens} <image> tokens in input_ids but {n_feats} image features "
                    f"({tuple(image_features.shape[:2])}); the processor must insert one <image> per patch"
                )
            img = image_features.to(dtype) * normalizer
            text = text.masked_scatter(is_image[..., None].expand_as(text), img)
        return text

    # ------------------------------------------------------------------ forward
    @can_return_tuple
    @deprecate_kwarg("past_key_values", version="5.40.0", new_name="cache")
    def forward(
        self,
        input_ids: torch.LongTensor | None = None,
        pixel_values: torch.FloatTensor | None = None,
        intrinsic: torch.FloatTensor | None = None,
        attention_mask: torch.Tensor | None = None,
        token_type_ids: torch.LongTensor | None = None,
        depth: torch.FloatTensor | None = None,
        labels: torch.LongTensor | None = None,
        position_ids: torch.LongTensor | None = None,
        cache: Any | None = None,
        inputs_embeds: torch.FloatTensor | None = None,
        use_cache: bool | None = None,
        logits_to_keep: int | torch.Tensor | None = None,
        output_attentions: bool | None = None,
        output_hidden_states: bool | None = None,
        **kwargs,
    ) -> SpatialVLACausalLMOutputWithPast | tuple:
        """Shapes: ``input_ids`` / ``attention_mask`` / ``token_type_ids`` / ``labels`` ``(B, L)``;
        ``pixel_values`` ``(B, 3, 224, 224)`` in [0, 1]; ``intrinsic`` ``(B, 3, 3)``; ``depth``
        ``(B, 1, 224, 224)`` metres or None (ZoeDepth). With a cache, ``attention_mask`` covers past +
        current tokens (as in ``generate``). ``position_ids`` default to the 1-based mask cumsum.

        ``logits_to_keep``: None -> all positions without ``labels``, supervised positions only with
        ``labels``; ``0`` -> all positions; ``k > 0`` -> the last k; a 1D tensor -> those indices.
        ``inputs_embeds``: as :meth:`embed_inputs` makes them (the action-token rows come from
        ``spatial_embed_tokens``, not from ``get_input_embeddings()``; see docs/ARCHITECTURE.md).

        ``output_attentions`` / ``output_hidden_states`` / ``return_dict`` default to the config's flags
        (``return_dict=False`` gives ``to_tuple()``); ``past_key_values=`` is the deprecated name of ``cache``
        (the library's ``FutureWarning``).
        """
        num_items_in_batch = kwargs.pop("num_items_in_batch", None)  # Trainer gradient accumulation
        kwargs.pop("cache_position", None)  # transformers 4.x callers; positions come from the mask
        output_attentions, output_hidden_states = self._output_flags(output_attentions, output_hidden_states)
        if (input_ids is None) == (inputs_embeds is None):
            raise ValueError("pass exactly one of input_ids or inputs_embeds")
        past_len = cache.get_seq_length() if cache is not None else 0
        image_outputs = None
        if pixel_values is not None:
            self._check_image_inputs(pixel_values, intrinsic, depth, input_ids)
            image_outputs = self._image_outputs(
                pixel_values, intrinsic, depth, output_attentions, output_hidden_states
            )
        else:
            if depth is not None or intrinsic is not None:
                raise ValueError(
                    "depth / intrinsic were given without pixel_values: pass all three (or none)"
                )
            if input_ids is not None and past_len == 0:
                self._check_text_only_ids(input_ids)
        if inputs_embeds is None:
            image_features = None if image_outputs is None else image_outputs.pooler_output
            inputs_embeds = self.embed_inputs(input_ids, image_features)
        bsz, q_len = inputs_embeds.shape[:2]
        if use_cache and cache is None:
            cache = DynamicCache()
        mask2d = self._full_2d_mask(attention_mask, bsz, past_len, q_len, inputs_embeds.device)
        if position_ids is None:
            position_ids = positions_from_mask(mask2d, q_len)
        if self.config.attention_mode == "prefix" and token_type_ids is None and labels is not None:
            # no explicit suffix marking: the supervised tokens are the suffix (never bidirectional)
            token_type_ids = (labels != self.config.ignore_index).long()
        text_cfg = self.config.text_config
        masks = build_attention_masks(
            mask2d,
            q_len,
            self.config.attention_mode,
            inputs_embeds.dtype,
            token_type_ids=token_type_ids,
            sliding_window=getattr(text_cfg, "sliding_window", None),
        )
        lm = self.language_model.model
        outputs = lm(
            inputs_embeds=inputs_embeds,
            attention_mask=masks,
            position_ids=position_ids,
            use_cache=use_cache,
            output_attentions=output_attentions,
            output_hidden_states=output_hidden_states,
            **{_lm_cache_kwarg(lm): cache},
            **kwargs,
        )
        loss, logits = self._loss_and_logits(
            outputs.last_hidden_state, labels, logits_to_keep, num_items_in_batch
        )
        return SpatialVLACausalLMOutputWithPast(
            loss=loss,
            logits=logits,
            cache=_output_cache(outputs),
            hidden_states=outputs.hidden_states if output_hidden_states else None,
            attentions=outputs.attentions if output_attentions else None,
            image_outputs=image_outputs,
        )

    def _check_text_only_ids(self, input_ids: torch.Tensor) -> None:
        """A prefill without pixel_values: ids in the vocabulary and no ``<image>`` token (it would be
        embedded as text, silently: the model would act without seeing an image)."""
        if input_ids.is_floating_point() or input_ids.ndim != 2:
            raise ValueError(f"input_ids must be integer ids (B, L), got {describe(input_ids)}")
        vocab = self.config.text_config.vocab_size
        lo, hi = torch.aminmax(input_ids.detach())
        n_image, lo, hi = torch.stack([(input_ids == self.config.image_token_index).sum(), lo, hi]).tolist()
        if lo < 0 or hi >= vocab:
            raise ValueError(
                f"input_ids must lie in [0, {vocab}) (the model's vocabulary), got min {lo}, max {hi}"
            )
        if n_image:
            raise ValueError(
                f"input_ids hold {n_image} <image> tokens but pixel_values is None: pass pixel_values (B, 3, S, S) "
                "in [0, 1] and intrinsic from the processor"
            )

    @staticmethod
    def _full_2d_mask(attention_mask, bsz: int, past_len: int, q_len: int, device) -> torch.Tensor:
        """``(B, past + q)`` 0/1 mask; a mask covering only the current tokens is left-extended with ones."""
        kv_len = past_len + q_len
        if attention_mask is None:
            return torch.ones(bsz, kv_len, dtype=torch.long, device=device)
        if attention_mask.ndim != 2:
            raise ValueError("attention_mask must be 2D (B, L); 4D masks are built internally")
        mask = attention_mask.to(device=device, dtype=torch.long)
        if mask.shape[1] == kv_len:
            return mask
        if mask.shape[1] == q_len:
            return torch.cat([mask.new_ones(bsz, past_len), mask], dim=1)
        raise ValueError(
            f"attention_mask length {mask.shape[1]} matches neither past+current ({kv_len}) nor {q_len}"
        )

    def _lm_logits(self, hidden: torch.Tensor) -> torch.Tensor:
        """lm_head + final-logit softcapping."""
        logits = self.language_model.lm_head(hidden)
        return _softcap(logits, self.config.text_config.final_logit_softcapping)

    def _loss_and_logits(self, hidden, labels, logits_to_keep, num_items_in_batch=None):
        """Loss from the supervised positions only (never materialising (B, L, V) logits for it).

        Mean CE over the supervised tokens, or their sum / ``num_items_in_batch`` when the Trainer passes
        it (gradient accumulation across micro-batches).
        """
        loss = sup_logits = None
        if labels is not None:
            shift_labels = labels[:, 1:].to(hidden.device)
            sel = shift_labels != self.config.ignore_index
            sup_logits = self._lm_logits(hidden[:, :-1][sel])  # (N, V)
            targets = shift_labels[sel]
            if targets.numel() == 0:
                loss = sup_logits.sum() * 0.0
            elif num_items_in_batch is not None:
                loss = F.cross_entropy(sup_logits.float(), targets, reduction="sum")
                loss = loss / torch.as_tensor(num_items_in_batch, device=loss.device, dtype=loss.dtype)
            else:
                loss = F.cross_entropy(sup_logits.float(), targets, reduction="mean")
        if logits_to_keep is None:
            logits = sup_logits if labels is not None else self._lm_logits(hidden)
        elif isinstance(logits_to_keep, int):
            logits = self._lm_logits(hidden if logits_to_keep == 0 else hidden[:, -logits_to_keep:])
        else:
            logits = self._lm_logits(hidden[:, logits_to_keep])
        return loss, logits

    # ------------------------------------------------------------------ generation
    def prepare_inputs_for_generation(
        self,
        input_ids,
        cache=None,
        attention_mask=None,
        pixel_values=None,
        intrinsic=None,
        depth=None,
        is_first_iteration: bool | None = False,
        **kwargs,
    ):
        """GenerationMixin hook: image inputs only at prefill; positions always from the mask."""
        kwargs.pop("position_ids", None)
        kwargs.pop("past_key_values", None)
        model_inputs = super().prepare_inputs_for_generation(
            input_ids,
            cache=cache,
            attention_mask=attention_mask,
            is_first_iteration=is_first_iteration,
            **kwargs,
        )
        model_inputs.pop("position_ids", None)
        model_inputs.pop("cache_position", None)
        prefill = is_first_iteration or cache is None or cache.get_seq_length() == 0
        if prefill:
            model_inputs.update(pixel_values=pixel_values, intrinsic=intrinsic, depth=depth)
        return model_inputs

    # ------------------------------------------------------------------ action-token layout
    @property
    def action_token_layout(self) -> ActionTokenLayout:
        """The :class:`ActionTokenLayout` used for decoding: ``config.action_token_layout`` (written by our
        checkpoints, or taken from the processor's bin policy at load / :meth:`attach_processor`), else the
        released split with one warning per model."""
        layout = self.config.get_action_token_layout(fallback="none")
        if layout is not None:
            return layout
        if not getattr(self, "_warned_released_split", False):
            self._warned_released_split = True
            return self.config.get_action_token_layout(fallback="warn")
        return ActionTokenLayout.released_split(
            self.config.spatial_token_num, self.config.action_token_begin_idx
        )

    @property
    def processor(self):
        """The processor attached with :meth:`attach_processor` (None if none)."""
        return getattr(self, "_attached_processor", None)

    def attach_processor(self, processor) -> None:
        """Attach a ``SpatialVLAProcessor``: ``predict_action`` then decodes actions without ``processor=``.

        Its layout must equal ``config.action_token_layout`` (ValueError naming both otherwise); a config
        without one (a released ``config.json``) takes the processor's, so a later save writes it.
        """
        layout = self._processor_layout(processor)
        if self.config.get_action_token_layout(fallback="none") is None:
            self.config.set_action_token_layout(layout)
        self._attached_processor = processor

    def _processor_layout(self, processor) -> ActionTokenLayout:
        """``processor.action_token_layout``, checked against the vocabulary and the config's layout, and the
        rest of the processor with :meth:`check_processor` (once per processor object and config layout)."""
        layout = getattr(processor, "action_token_layout", None)
        if layout is None:
            raise ValueError(
                f"processor {type(processor).__name__} has no action-token layout (no bin_policy / action "
                "tokens): it cannot be used to decode actions"
            )
        stored = self.config.get_action_token_layout(fallback="none")
        cached = self.__dict__.get("_checked_processor")
        if cached is not None and cached[0] is processor and cached[1] == stored and cached[2] == layout:
            return layout
        layout.check_within(self.config.text_config.vocab_size, "the model's vocabulary")
        layout.check_matches(
            stored,
            "the processor (bin_policy)",
            "the model (config.action_token_layout)",
            hint="model and processor must come from the same checkpoint",
        )
        self.check_processor(processor)
        self.__dict__["_checked_processor"] = (processor, stored, layout)
        return layout

    def check_processor(self, processor) -> None:
        """Raise ``ValueError`` listing every disagreement between ``processor`` and this model's config:
        number of action tokens, first action-token id, action chunk size T, image size, number of
        ``<image>`` tokens, the ``<image>`` id, and a tokenizer larger than the vocabulary (each naming both
        sides). Called by :meth:`attach_processor` and ``predict_action(processor=...)``."""
        cfg = self.config
        vision = cfg.vision_config
        n_patches = (int(vision.image_size) // int(vision.patch_size)) ** 2
        checks = [
            ("action tokens", getattr(getattr(processor, "action_tokenizer", None), "vocab_size", None),
             cfg.spatial_token_num, "spatial_token_num"),
            ("first action-token id", getattr(processor, "action_token_begin_idx", None),
             cfg.action_token_begin_idx, "action_token_begin_idx"),
            ("action chunk size", getattr(processor, "action_chunk_size", None), cfg.action_chunk_size,
             "action_chunk_size"),
            ("image size", getattr(processor, "image_size", None), int(vision.image_size),
             "vision_config.image_size"),
            ("<image> tokens per image", getattr(processor, "num_image_tokens", None), n_patches,
             "(image_size / patch_size)^2"),
        ]  # fmt: skip
        tokenizer = getattr(processor, "tokenizer", None)
        if tokenizer is not None:
            image_id = tokenizer.convert_tokens_to_ids("<image>")
            checks.append(("<image> token id", image_id, cfg.image_token_index, "image_token_index"))
        problems = [
            f"{what}: processor {mine} vs model {theirs} (config {field})"
            for what, mine, theirs, field in checks
            if mine is not None and int(mine) != int(theirs)
        ]
        if tokenizer is not None and len(tokenizer) > cfg.text_config.vocab_size:
            problems.append(
                f"tokenizer size: processor {len(tokenizer)} tokens vs model vocabulary {cfg.text_config.vocab_size}"
            )
        if problems:
            raise ValueError(
                "model and processor disagree (they must come from the same checkpoint):\n  - "
                + "\n  - ".join(problems)
            )

    def _adopt_folder_layout(self, folder: str | os.PathLike, subfolder: str = "") -> None:
        """Released checkpoints (no layout in ``config.json``): take the layout from the bin policy of the
        ``processor_config.json`` next to the weights (a local folder); a disagreeing one raises."""
        path = Path(folder) / (subfolder or "") / "processor_config.json"
        if not path.is_file():
            return
        try:
            saved = json.loads(path.read_text())
        except ValueError as err:
            raise ValueError(f"corrupt {path}: {err}") from None
        self._check_folder_processor_config(path, saved)
        if saved.get("bin_policy") is None:
            return
        tokenizer = build_action_tokenizer(saved["bin_policy"], saved.get("action_config"))
        layout = tokenizer.token_layout(self.config.action_token_begin_idx)
        stored = self.config.get_action_token_layout(fallback="none")
        layout.check_matches(stored, f"{path} (bin_policy)", "config.json (action_token_layout)")
        if tokenizer.vocab_size != self.config.spatial_token_num:
            raise ValueError(
                f"{path} (bin_policy) has {tokenizer.vocab_size} action tokens, config.json has "
                f"spatial_token_num={self.config.spatial_token_num}: model and processor do not belong together"
            )
        if stored is None:
            self.config.set_action_token_layout(layout)

    def _check_folder_processor_config(self, path: Path, saved: dict) -> None:
        """``processor_config.json`` next to the weights vs ``config.json``: chunk size, image size and the
        number of ``<image>`` tokens (the legacy ``preprocessor_config.json`` holds the image processor)."""
        image = saved.get("image_processor")
        legacy = path.with_name("preprocessor_config.json")
        if not isinstance(image, dict) and legacy.is_file():
            try:
                image = json.loads(legacy.read_text())
            except ValueError as err:
                raise ValueError(f"corrupt {legacy}: {err}") from None
        image = image if isinstance(image, dict) else {}
        vision = self.config.vision_config
        size = image.get("size") if isinstance(image.get("size"), dict) else {}
        checks = [
            ("action_chunk_size", saved.get("action_chunk_size"), self.config.action_chunk_size,
             "action_chunk_size"),
            ("image size", size.get("height"), int(vision.image_size), "vision_config.image_size"),
            ("image_seq_length", image.get("image_seq_length"),
             (int(vision.image_size) // int(vision.patch_size)) ** 2, "(image_size / patch_size)^2"),
        ]  # fmt: skip
        problems = [
            f"{what}: {path.name} {mine} vs config.json {theirs} ({field})"
            for what, mine, theirs, field in checks
            if mine is not None and int(mine) != int(theirs)
        ]
        if problems:
            raise ValueError(
                f"{path.parent}: processor and model configs disagree:\n  - " + "\n  - ".join(problems)
            )

    # ------------------------------------------------------------------ action decoding
    @torch.no_grad()
    def predict_action(
        self,
        input_ids: torch.LongTensor,
        pixel_values: torch.FloatTensor,
        intrinsic: torch.FloatTensor,
        attention_mask: torch.Tensor | None = None,
        depth: torch.FloatTensor | None = None,
        token_type_ids: torch.LongTensor | None = None,
        *,
        processor=None,
        unnorm_key: str | Sequence[str] | None = None,
        num_steps: int | None = None,
        layout: ActionTokenLayout | None = None,
        unconstrained: bool = False,
        max_new_tokens: int | None = None,
        compile: bool | dict = False,
        **unexpected,
    ) -> SpatialVLAActionOutput:
        """Greedy, constrained, batched action decoding (the fast path).

        Prefill once (then a static KV cache of prompt + ``T*k - 1`` slots), then exactly ``T*k`` greedy tokens
        (``T = num_steps or config.action_chunk_size``, ``k = layout.tokens_per_step``); new token ``j`` is
        the argmax over the rows of slot ``j % k`` of the output head only (same tokens, ties included, as
        full-vocabulary logits with the other ids masked: first maximum). No host sync inside the loop.
        Prompts must be left padded (as the processor makes them).

        Args:
            input_ids, attention_mask, token_type_ids: ``(B, L)`` processor outputs.
            pixel_values: ``(B, 3, 224, 224)`` in [0, 1]; intrinsic: ``(B, 3, 3)`` (float32 geometry in
                any model dtype); depth: ``(B, 1, 224, 224)`` metres (sensor; ZoeDepth is skipped).
            processor: a ``SpatialVLAProcessor`` (default: the one attached with :meth:`attach_processor`):
                its layout is used (checked against the config) and, when it holds statistics, the tokens
                are decoded into ``actions`` / ``actions_norm``.
            unnorm_key: statistics key, or one key per sample (mixed batches); None = the only key.
            num_steps: T (default ``config.action_chunk_size``).
            layout: an :class:`ActionTokenLayout` overriding the processor's / config's.
            unconstrained: plain greedy over the whole vocabulary (parity checks); ``max_new_tokens`` may
                then override ``T*k``; nothing is decoded.
            compile: ``torch.compile`` the per-token decode step (True, or a dict of ``torch.compile``
                keyword arguments); compiled once per model and reused.

        Returns:
            :class:`SpatialVLAActionOutput` with ``action_token_ids`` ``(B, T*k)`` absolute ids and, with
            a processor holding statistics, ``actions`` ``(B, T, 7)`` un-normalised and ``actions_norm``
            ``(B, T, 7)`` (float32 tensors on the ids' device).

        Raises:
            TypeError: an unknown keyword argument (listing the accepted ones).
        """
        if unexpected:
            raise TypeError(
                f"predict_action() got unexpected keyword argument(s) {sorted(unexpected)}; accepted: "
                f"{_PREDICT_ACTION_ARGUMENTS}"
            )
        self._check_predict_arguments(input_ids, attention_mask, token_type_ids, max_new_tokens, unconstrained,
                                      compile)  # fmt: skip
        processor = processor if processor is not None else self.processor
        if layout is None:
            layout = self._processor_layout(processor) if processor is not None else self.action_token_layout
        elif not isinstance(layout, ActionTokenLayout):
            raise TypeError(f"layout must be an ActionTokenLayout, got {describe(layout)}")
        layout.check_within(self.config.text_config.vocab_size, "the model's vocabulary")
        steps = self.config.action_chunk_size if num_steps is None else positive_int("num_steps", num_steps)
        n_new = int(max_new_tokens) if (unconstrained and max_new_tokens) else layout.tokens_per_step * steps
        decode = processor is not None and not unconstrained and bool(getattr(processor, "statistics", None))
        keys = processor.resolve_unnorm_keys(unnorm_key, input_ids.shape[0]) if decode else None
        mask = self._prompt_mask(input_ids, attention_mask)
        self._check_image_inputs(pixel_values, intrinsic, depth, input_ids)
        image_features = self._image_outputs(pixel_values, intrinsic, depth).pooler_output
        embeds = self.embed_inputs(input_ids, image_features)
        pick = self._full_vocab_argmax if unconstrained else self._slot_picker(layout)
        action_ids = self._greedy_tokens(embeds, mask, token_type_ids, n_new, pick, compile)
        if not decode:
            return SpatialVLAActionOutput(action_token_ids=action_ids)
        decoded = processor.decode_actions(action_ids, unnorm_key=keys)
        return SpatialVLAActionOutput(
            action_token_ids=action_ids, actions=decoded["actions"], actions_norm=decoded["actions_norm"]
        )

    @staticmethod
    def _check_predict_arguments(
        input_ids, attention_mask, token_type_ids, max_new_tokens, unconstrained, compile
    ):
        """Types and shapes of ``predict_action``'s prompt arguments (no values read)."""
        if not isinstance(input_ids, torch.Tensor) or input_ids.ndim != 2 or input_ids.is_floating_point():
            raise ValueError(
                f"input_ids must be an integer tensor (B, L) from the processor, got {describe(input_ids)}"
            )
        for name, value in (("attention_mask", attention_mask), ("token_type_ids", token_type_ids)):
            if value is not None and (not isinstance(value, torch.Tensor) or value.shape != input_ids.shape):
                raise ValueError(
                    f"{name} must be a tensor of input_ids' shape {tuple(input_ids.shape)}, got {describe(value)}"
                )
        if max_new_tokens is not None:
            if not unconstrained:
                raise ValueError(
                    "max_new_tokens is only used with unconstrained=True; constrained decoding always makes "
                    "num_steps * tokens_per_step tokens (set num_steps instead)"
                )
            positive_int("max_new_tokens", max_new_tokens)
        if not isinstance(compile, (bool, dict)):
            raise TypeError(
                f"compile must be True / False or a dict of torch.compile options, got {describe(compile)}"
            )

    @staticmethod
    def _prompt_mask(input_ids: torch.Tensor, attention_mask: torch.Tensor | None) -> torch.Tensor:
        """``(B, L)`` int64 mask on the ids' device; the prompts must be left padded."""
        if attention_mask is None:
            return torch.ones_like(input_ids, dtype=torch.long)
        mask = attention_mask.to(device=input_ids.device, dtype=torch.long)
        if not bool(mask[:, -1].all()):
            raise ValueError("predict_action needs left-padded prompts (the last position of every row real)")
        return mask

    def _slot_picker(self, layout: ActionTokenLayout):
        """``pick(hidden (B, H), j) -> (B,)`` absolute ids constrained to slot ``j % k``: a
        :class:`SlotHead` over views of the head's rows, or the masked full head for a non-standard head
        (e.g. a peft wrapper)."""
        head = self.language_model.lm_head
        cap = self.config.text_config.final_logit_softcapping
        if type(head).forward is nn.Linear.forward:
            return SlotHead(head, layout, cap)
        allowed = layout.allowed_mask(self.config.text_config.vocab_size, head.weight.device)
        k = layout.tokens_per_step

        def pick(hidden: torch.Tensor, j: int) -> torch.Tensor:
            logits = self._lm_logits(hidden).float()
            return logits.masked_fill(~allowed[j % k], float("-inf")).argmax(dim=-1)

        return pick

    def _full_vocab_argmax(self, hidden: torch.Tensor, j: int) -> torch.Tensor:
        """Unconstrained greedy choice ``(B,)`` over the whole vocabulary."""
        return self._lm_logits(hidden).float().argmax(dim=-1)

    def _greedy_tokens(self, embeds, mask, token_type_ids, n_new: int, pick, compile) -> torch.Tensor:
        """``(B, n_new)`` greedy ids after the prompt ``embeds (B, L, hidden)``: a static cache when the
        whole sequence fits the sliding window (always at SpatialVLA's lengths), else a dynamic one."""
        window = getattr(self.config.text_config, "sliding_window", None)
        if window is None or mask.shape[1] + n_new - 1 <= window:
            return self._greedy_static(embeds, mask, token_type_ids, n_new, pick, compile)
        return self._greedy_dynamic(embeds, mask, token_type_ids, n_new, pick)

    def _greedy_static(self, embeds, mask, token_type_ids, n_new: int, pick, compile) -> torch.Tensor:
        """Prefill over the prompt alone (exactly ``forward``'s numbers), its keys / values copied into a
        ``StaticCache`` of ``L + n_new - 1`` slots, then ``n_new - 1`` one-token steps with precomputed masks
        and positions (no host sync, fixed shapes: ``torch.compile`` friendly)."""
        prompt_len = mask.shape[1]
        prefill_mask, step_masks = static_cache_masks(
            mask, n_new - 1, self.config.attention_mode, embeds.dtype, token_type_ids
        )
        step_positions = mask.sum(-1, keepdim=True) + torch.arange(1, n_new, device=mask.device)
        prefill_cache = DynamicCache()
        positions = positions_from_mask(mask, prompt_len)
        hidden = self._lm_hidden(embeds, prefill_mask, positions, prefill_cache)[:, -1]
        cache = StaticCache(config=self.config.text_config, max_cache_len=prompt_len + n_new - 1)
        for layer_idx, layer in enumerate(prefill_cache.layers):
            cache.update(layer.keys, layer.values, layer_idx)
        del prefill_cache
        step = self._compiled_decode_step(compile) if compile else self._decode_step
        tokens = []
        for j in range(n_new):
            tokens.append(pick(hidden, j))
            if j + 1 < n_new:
                hidden = step(tokens[-1], step_masks[:, :, j : j + 1], step_positions[:, j : j + 1], cache)
        return torch.stack(tokens, dim=1)

    def _greedy_dynamic(self, embeds, mask, token_type_ids, n_new: int, pick) -> torch.Tensor:
        """Fallback for sequences longer than the sliding window: a ``DynamicCache`` and per-step masks."""
        cache = DynamicCache()
        window = self.config.text_config.sliding_window
        mode = self.config.attention_mode
        masks = build_attention_masks(mask, mask.shape[1], mode, embeds.dtype, token_type_ids, window)
        hidden = self._lm_hidden(embeds, masks, positions_from_mask(mask, mask.shape[1]), cache)[:, -1]
        tokens = []
        for j in range(n_new):
            tokens.append(pick(hidden, j))
            if j + 1 < n_new:
                mask = torch.cat([mask, mask.new_ones(mask.shape[0], 1)], dim=1)
                masks = build_attention_masks(mask, 1, mode, embeds.dtype, sliding_window=window)
                step_embeds = self.embed_inputs(tokens[-1][:, None])
                hidden = self._lm_hidden(step_embeds, masks, positions_from_mask(mask, 1), cache)[:, -1]
        return torch.stack(tokens, dim=1)

    def _lm_hidden(self, embeds, masks, position_ids, cache) -> torch.Tensor:
        """Gemma2 decoder over ``embeds (B, Q, hidden)`` -> final-norm hidden states ``(B, Q, hidden)``.

        ``masks``: one additive ``(B, 1, Q, S)`` mask for both layer kinds, or the
        ``{"full_attention", "sliding_attention"}`` dict of :func:`build_attention_masks`."""
        if not isinstance(masks, dict):
            masks = {"full_attention": masks, "sliding_attention": masks}
        lm = self.language_model.model
        out = lm(
            inputs_embeds=embeds,
            attention_mask=masks,
            position_ids=position_ids,
            use_cache=True,
            **{_lm_cache_kwarg(lm): cache},
        )
        return out.last_hidden_state

    def _decode_step(self, token_ids, mask4d, position_ids, cache) -> torch.Tensor:
        """One new token ``(B,)`` (mask ``(B, 1, 1, S)``, positions ``(B, 1)``) -> last hidden ``(B, H)``."""
        return self._lm_hidden(self.embed_inputs(token_ids[:, None]), mask4d, position_ids, cache)[:, -1]

    def _compiled_decode_step(self, options: bool | dict):
        """``torch.compile(self._decode_step, **options)``, built once per model and option set."""
        options = {} if options is True else dict(options)
        key = repr(sorted(options.items()))
        compiled = self.__dict__.setdefault("_compiled_decode_steps", {})
        if key not in compiled:
            compiled[key] = torch.compile(self._decode_step, **options)
        return compiled[key]


class SlotHead:
    """Greedy choice of a constrained token over one slot's rows of the output head.

    ``pick(hidden (B, H), j) -> (B,)`` absolute ids: ``argmax(softcap(hidden @ W[lo:hi].T (+ b[lo:hi]))) +
    lo`` for slot ``j % k``'s range ``[lo, hi)``; ``W[lo:hi]`` are views of ``lm_head.weight`` (no copy,
    follow the weights' dtype and device). The same operations as the full head in the same dtype, and the
    first maximum on ties, so the choice equals the full-vocabulary masked argmax; only ``hi - lo`` of the
    ``V`` rows are read (4096 + 4096 + 2 of 265,347 at the released size).
    """

    def __init__(self, lm_head: nn.Linear, layout: ActionTokenLayout, softcap: float | None):
        weight, bias = lm_head.weight, lm_head.bias
        self.slots = [
            (weight[lo:hi], None if bias is None else bias[lo:hi], lo) for lo, hi in layout.slot_ranges
        ]
        self.softcap = softcap

    def logits(self, hidden: torch.Tensor, slot: int) -> torch.Tensor:
        """Softcapped logits ``(B, hi - lo)`` of slot ``slot``."""
        weight, bias, _ = self.slots[slot]
        return _softcap(F.linear(hidden, weight, bias), self.softcap)

    def __call__(self, hidden: torch.Tensor, j: int) -> torch.Tensor:
        slot = j % len(self.slots)
        return self.logits(hidden, slot).argmax(dim=-1) + self.slots[slot][2]


class ActionSlotLogitsProcessor(LogitsProcessor):
    """``generate()`` constraint: new token ``j`` may only be an id of slot ``j % k`` of ``layout``.

    ``model.generate(**inputs, max_new_tokens=T * k, do_sample=False,
    logits_processor=[ActionSlotLogitsProcessor(model.action_token_layout, inputs["input_ids"].shape[1])])``
    gives the tokens of ``model.predict_action(**inputs)``.

    Args:
        layout: the model's :class:`ActionTokenLayout`.
        prompt_length: ``L``, the (padded) prompt length; ``input_ids.shape[1] - L`` tokens are new.
    """

    def __init__(self, layout: ActionTokenLayout, prompt_length: int):
        if not hasattr(layout, "slot_ranges"):
            raise TypeError(
                f"layout must be an ActionTokenLayout (model.action_token_layout), got {layout!r}"
            )
        if int(prompt_length) < 1:
            raise ValueError(f"prompt_length must be >= 1, got {prompt_length}")
        self.layout = ActionTokenLayout.from_dict(layout)
        self.prompt_length = int(prompt_length)
        self._allowed: dict[tuple[int, str], torch.Tensor] = {}

    def __call__(self, input_ids: torch.LongTensor, scores: torch.FloatTensor) -> torch.FloatTensor:
        j = input_ids.shape[1] - self.prompt_length
        if j < 0:
            raise ValueError(
                f"input_ids has {input_ids.shape[1]} tokens, fewer than prompt_length={self.prompt_length}"
            )
        key = (scores.shape[-1], str(scores.device))
        if key not in self._allowed:
            self._allowed[key] = self.layout.allowed_mask(scores.shape[-1], scores.device)
        allowed = self._allowed[key][j % self.layout.tokens_per_step]
        return scores.masked_fill(~allowed, float("-inf"))


_PREDICT_ACTION_ARGUMENTS = [
    name
    for name, p in inspect.signature(SpatialVLAForConditionalGeneration.predict_action).parameters.items()
    if name != "self" and p.kind is not inspect.Parameter.VAR_KEYWORD
]


# save_pretrained writes auto_map {"AutoModel": ...} and copies this file and its relative imports
SpatialVLAForConditionalGeneration.register_for_auto_class("AutoModel")
