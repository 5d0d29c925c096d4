"""SpatialVLA model: SigLIP + Ego3D position encoding + projector + Gemma2, with an optional frozen ZoeDepth.

Cut as transformers' PaliGemma is: :class:`SpatialVLAModel` (vision tower, projector, Gemma2 decoder,
ZoeDepth, Ego3D, spatial embeddings) and :class:`SpatialVLAForConditionalGeneration` (``model`` +
``lm_head``, ``base_model_prefix = "model"``). Numerics follow the released model (docs/DESIGN.md
sections 6, 12):

* input embeddings: text rows from Gemma2's scaled embedding (``E[id] * sqrt(hidden)``), action-token rows
  (``begin <= id < begin + spatial_token_num``) from ``spatial_embed_tokens`` scaled the same way, image
  rows ``(projector_out / sqrt(hidden)) * sqrt(hidden)`` with the normaliser in the activation dtype (the
  4.47 PaliGemma division followed by Gemma2's multiplication, kept for bf16 parity);
* 1-based position ids from the attention-mask cumsum and one attention rule for training and inference
  (``config.attention_mode``: ``"causal"``, as the released weights were trained, or ``"prefix"``), as
  explicit 4D eager masks (:mod:`masks_spatialvla`; Gemma2 softcaps attention logits, so eager);
* loss (the library's ``self.loss_function``) on supervised positions only, lm_head logits computed only there.

Elsewhere: the released flat weight names and the folder / processor checks in :mod:`checkpoint_spatialvla`
(registered with transformers' checkpoint conversion mapping: released files load, ``save_pretrained``
writes them back), the input checks in :mod:`validation`, the constrained fast decoder
(``predict_action``) in :mod:`decoding_spatialvla`. The model never stores or inspects a processor.

A ``trust_remote_code`` Hub file: only public transformers imports and relative imports.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import torch
from torch import nn
from transformers import (
    DynamicCache,
    Gemma2Model,
    GenerationMixin,
    PreTrainedModel,
    SiglipVisionModel,
    ZoeDepthForDepthEstimation,
)
from transformers import initialization as hf_init
from transformers.utils import can_return_tuple
from transformers.utils.deprecation import deprecate_kwarg

from . import checkpoint_spatialvla as checkpoint
from .configuration_spatialvla import SpatialVLAConfig, resolve_attention
from .decoding_spatialvla import (
    ActionSlotLogitsProcessor,
    SlotHead,
    SpatialVLAActionOutput,
    SpatialVLADecodingMixin,
    softcap,
)
from .depth_zoe import estimate_depth
from .ego3d import Ego3DPositionEncoding, backproject_patches, points_to_frame
from .masks_spatialvla import build_attention_masks, full_2d_mask, positions_from_mask
from .outputs_spatialvla import (
    SpatialVLACausalLMOutputWithPast,
    SpatialVLAImageOutput,
    SpatialVLAModelOutputWithPast,
)
from .token_layout import ActionTokenLayout
from .validation import check_image_inputs, check_text_only_ids

__all__ = [
    "ActionSlotLogitsProcessor",
    "SlotHead",
    "SpatialVLAActionOutput",
    "SpatialVLACausalLMOutputWithPast",
    "SpatialVLAForConditionalGeneration",
    "SpatialVLAImageOutput",
    "SpatialVLAModel",
    "SpatialVLAModelOutputWithPast",
    "SpatialVLAMultiModalProjector",
    "SpatialVLAPreTrainedModel",
]

checkpoint.register_released_layout("SpatialVLAForConditionalGeneration", "SpatialVLAModel")


# ------------------------------------------------------------------------------------------ Small modules


class SpatialVLAMultiModalProjector(nn.Module):
    """``.linear``: Linear(vision hidden -> projection_dim, bias); (B, N, Hv) -> (B, N, projection_dim)."""

    def __init__(self, config: SpatialVLAConfig):
        super().__init__()
        self.linear = nn.Linear(config.vision_config.hidden_size, config.projection_dim, bias=True)

    def forward(self, image_features: torch.Tensor) -> torch.Tensor:
        return self.linear(image_features)


# ------------------------------------------------------------------------------------------ Shared base


class SpatialVLAPreTrainedModel(PreTrainedModel):
    config_class = SpatialVLAConfig
    config: SpatialVLAConfig
    base_model_prefix = "model"
    main_input_name = "input_ids"
    input_modalities = ("image", "text")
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
        any other module (``lm_head``, a new table made by ``resize_token_embeddings``) the library's generic
        init. Only the flag-aware ``transformers.initialization`` functions are used (loaded or already
        initialised parameters are kept)."""
        std = self.config.text_config.initializer_range
        base = self if isinstance(self, SpatialVLAModel) else self.model
        ego3d = base.position_embedding_3d
        ego3d_layers = list(ego3d.position_embedding_head) if ego3d is not None else []
        if any(module is layer for layer in ego3d_layers):
            if isinstance(module, nn.Linear):
                hf_init.xavier_uniform_(module.weight, gain=0.01)
                hf_init.zeros_(module.bias)
            elif isinstance(module, nn.LayerNorm):
                hf_init.ones_(module.weight)
                hf_init.zeros_(module.bias)
        elif module is base.multi_modal_projector.linear:
            hf_init.normal_(module.weight, mean=0.0, std=std)
            hf_init.zeros_(module.bias)
        elif module is base.spatial_embed_tokens or module is base.view_embedding:
            hf_init.normal_(module.weight, mean=0.0, std=std)
        elif module is base.state_projector:
            hf_init.normal_(module.weight, mean=0.0, std=std)
            hf_init.zeros_(module.bias)
        else:
            super()._init_weights(module)

    @torch.no_grad()
    def initialize_weights(self) -> None:
        """Every module gets the init of the model that owns it, new or missing from a checkpoint: library
        sub-models (SigLIP, Gemma2, ZoeDepth, BEiT) their own ``_init_weights``, everything else ours; loaded or
        initialised parameters are kept. The library's dispatch, except that for custom code it skips every
        parameter-less container (a guard for remote ``_init_weights`` bypassing ``transformers.initialization``),
        which would drop e.g. SigLIP's xavier init of missing weights; ours only uses the flag-aware functions."""
        with hf_init.guard_torch_init_functions():
            _dispatch_init(self, self._initialize_weights)


def _dispatch_init(module: nn.Module, init_fn) -> None:
    """Children first, each library sub-model (``PreTrainedModel`` other than ours) with its own
    ``_initialize_weights``, then ``init_fn(module)`` (``is_custom_code=False``, see ``initialize_weights``)."""
    for child in module.children():
        own = isinstance(child, PreTrainedModel) and not isinstance(child, SpatialVLAPreTrainedModel)
        _dispatch_init(child, child._initialize_weights if own else init_fn)
    init_fn(module, False)


# ------------------------------------------------------------------------------------------ Base model


class SpatialVLAModel(SpatialVLAPreTrainedModel):
    """Vision tower + Ego3D + projector + spatial embeddings + Gemma2 decoder, without the output head."""

    def __init__(
        self, config: SpatialVLAConfig, after_language_model: Callable[[nn.Module], None] | None = None
    ):
        """``after_language_model(language_model)`` runs right after the decoder is built: the head builds its
        ``lm_head`` there, where the released class (``Gemma2ForCausalLM`` inside) drew it from the random
        stream, so a seeded new model has the same weights as the released class (a run's init is part of
        its seed)."""
        resolve_attention(config)
        super().__init__(config)
        self.vision_tower = SiglipVisionModel(config.vision_config)
        self.multi_modal_projector = SpatialVLAMultiModalProjector(config)
        self.language_model = Gemma2Model(config.text_config)
        if after_language_model is not None:
            after_language_model(self.language_model)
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
                center_m=config.ego3d_center_m,
                scale_m=config.ego3d_scale_m,
            )
            if config.use_ego3d
            else None
        )
        self.spatial_embed_tokens = nn.Embedding(config.spatial_token_num, config.text_config.hidden_size)
        # several cameras: which view a patch came from (added to the SigLIP features with Ego3D's)
        self.view_embedding = (
            nn.Embedding(config.num_views, config.vision_config.hidden_size) if config.num_views > 1 else None
        )
        # proprioception: one token after the image tokens (absent from the released layout)
        self.state_projector = (
            nn.Linear(config.state_dim, config.projection_dim) if config.state_dim > 0 else None
        )
        self.post_init()

    def get_input_embeddings(self) -> nn.Module:
        return self.language_model.get_input_embeddings()

    def set_input_embeddings(self, value: nn.Module) -> None:
        self.language_model.set_input_embeddings(value)

    def freeze_depth_model(self, frozen: bool = True) -> None:
        """Freeze the ZoeDepth model (default at construction) and keep it in eval mode."""
        if self.vision_zoe_model is not None:
            self.vision_zoe_model.requires_grad_(not frozen)
            if frozen:
                self.vision_zoe_model.eval()

    def train(self, mode: bool = True):
        super().train(mode)
        zoe = self.vision_zoe_model
        if zoe is not None and not any(p.requires_grad for p in zoe.parameters()):
            zoe.eval()  # a frozen depth model never runs in train mode (no dropout/BN updates)
        return self

    # ------------------------------------------------------------------ images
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
        extrinsic: torch.Tensor | None = None,
        **kwargs,
    ) -> SpatialVLAImageOutput | tuple:
        """Image features as transformers 5 VLMs return them (:class:`SpatialVLAImageOutput`: ``pooler_output``
        ``(B, N, projection_dim)`` as the language model sees them, ``depth`` float32 metres), with the camera
        and depth as extra inputs: ``pixel_values`` ``(B, 3, S, S)`` RGB in [0, 1] (normalised here with mean =
        std = 0.5), ``intrinsic`` ``(B, 3, 3)`` / ``(3, 3)`` scaled to the S x S input, ``depth`` ``(B, 1, S,
        S)`` metres (sensor; ZoeDepth runs when it is None). SigLIP's attentions / hidden states with the
        flags (default: the config's); ``return_dict=False`` (keyword or config) gives the tuple. Several
        cameras (``config.num_views = V > 1``): ``(B, V, ...)`` inputs, ``extrinsic`` ``(B, V, 4, 4)`` with
        ``config.use_extrinsics``, and ``pooler_output`` ``(B, V * N, projection_dim)`` in camera order."""
        if kwargs:
            raise TypeError(
                f"get_image_features() got unexpected keyword argument(s) {sorted(kwargs)}; accepted: "
                "pixel_values, intrinsic, depth, extrinsic, output_attentions, output_hidden_states, return_dict"
            )
        check_image_inputs(self.config, pixel_values, intrinsic, depth, extrinsic=extrinsic)
        return self.encode_images(
            pixel_values,
            intrinsic,
            depth,
            *self._output_flags(output_attentions, output_hidden_states),
            extrinsic=extrinsic,
        )

    def _output_flags(self, output_attentions: bool | None, output_hidden_states: bool | None):
        """``(output_attentions, output_hidden_states)``: the keywords, else ``config``'s flags; a list of
        layer indices for ``output_hidden_states`` is kept for the language model (the vision tower: all)."""
        attentions = self.config.output_attentions if output_attentions is None else output_attentions
        hidden = self.config.output_hidden_states if output_hidden_states is None else output_hidden_states
        return bool(attentions), hidden if isinstance(hidden, (list, tuple)) else bool(hidden)

    def encode_images(
        self,
        pixel_values,
        intrinsic,
        depth,
        output_attentions: bool = False,
        output_hidden_states: bool = False,
        extrinsic=None,
    ) -> SpatialVLAImageOutput:
        """:meth:`get_image_features` for inputs already checked (``validation.check_image_inputs``).

        ``(B, V, ...)`` inputs (several cameras) run as one batch of ``B * V`` images; each view's points go
        through its ``extrinsic`` into the common frame before the encoding, and its view embedding is
        added; the ``V`` views' ``N`` features are concatenated per sample (``(B, V * N, ...)``)."""
        multi = pixel_values.ndim == 5
        b, views = pixel_values.shape[0], pixel_values.shape[1] if multi else 1
        if multi:
            pixel_values = pixel_values.flatten(0, 1)
            intrinsic = None if intrinsic is None else intrinsic.reshape(b * views, 3, 3)
            depth = None if depth is None else depth.flatten(0, 1)
            extrinsic = None if extrinsic is None else extrinsic.reshape(b * views, 4, 4)
        vis_dtype = self.vision_tower.get_input_embeddings().weight.dtype
        x = ((pixel_values.to(torch.float32) - 0.5) / 0.5).to(vis_dtype)
        vision = self.vision_tower(
            pixel_values=x,
            output_attentions=output_attentions,
            output_hidden_states=bool(output_hidden_states),
        )
        feats = vision.last_hidden_state
        position = None
        if self.position_embedding_3d is not None:  # use_ego3d=False: depth and K are not used
            if depth is None:
                depth = self.estimate_depth(pixel_values)
            depth = depth.to(device=feats.device, dtype=torch.float32)
            points = backproject_patches(
                depth,
                intrinsic.to(device=feats.device, dtype=torch.float32),
                patch_size=self.config.vision_config.patch_size,
                reso=self.config.ego3d_patch_reso,
            )
            if extrinsic is not None:
                points = points_to_frame(points, extrinsic)
            position = self.position_embedding_3d(points).to(feats.dtype)
        if self.view_embedding is not None:
            view_rows = self.view_embedding.weight.to(feats.dtype)  # (V, Hv), camera order
            view_rows = view_rows.repeat(b, 1)[:, None, :]  # (B * V, 1, Hv)
            position = view_rows if position is None else position + view_rows
        projected = self.multi_modal_projector(feats if position is None else feats + position)
        if multi:
            feats = feats.reshape(b, -1, feats.shape[-1])
            projected = projected.reshape(b, -1, projected.shape[-1])
            depth = None if depth is None else depth.reshape(b, views, *depth.shape[1:])
        return SpatialVLAImageOutput(
            last_hidden_state=feats,
            pooler_output=projected / (self.config.text_config.hidden_size**0.5),
            hidden_states=vision.hidden_states,
            attentions=vision.attentions,
            depth=depth,
        )

    def embed_state(self, state: torch.Tensor) -> torch.Tensor:
        """The state token ``(B, 1, projection_dim)`` from the normalised robot state ``(B, state_dim)``,
        scaled as image features are (``pooler_output``: divided by sqrt(hidden))."""
        weight = self.state_projector.weight
        token = self.state_projector(state.to(device=weight.device, dtype=weight.dtype))
        return (token / (self.config.text_config.hidden_size**0.5))[:, None, :]

    def prefix_features(
        self, image_outputs: SpatialVLAImageOutput, state: torch.Tensor | None
    ) -> torch.Tensor:
        """The features that fill the ``<image>`` placeholders: ``(B, V * N [+ 1], projection_dim)``, the
        image features then, with ``config.state_dim > 0``, the state token."""
        features = image_outputs.pooler_output
        if self.state_projector is None:
            return features
        return torch.cat([features, self.embed_state(state).to(features.dtype)], dim=1)

    # ------------------------------------------------------------------ embeddings
    def embed_inputs(
        self, input_ids: torch.LongTensor, image_features: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Released input embeddings ``(B, L, hidden)`` (already multiplied by sqrt(hidden)).

        Text rows: Gemma2's scaled embedding; action rows: ``spatial_embed_tokens`` * sqrt(hidden);
        ``<image>`` rows: ``image_features * normaliser`` (``get_image_features(...).pooler_output``, already
        divided by sqrt(hidden)) in order of appearance. The action rows are why ``inputs_embeds`` should come
        from here rather than ``get_input_embeddings()(input_ids)`` (docs/ARCHITECTURE.md, "Deviations").
        """
        text = self.get_input_embeddings()(input_ids)
        cfg = self.config
        if cfg.use_spatial_token:
            offset = input_ids - cfg.action_token_begin_idx
            is_action = (offset >= 0) & (offset < cfg.spatial_token_num)
            act = self.spatial_embed_tokens(offset.clamp(0, cfg.spatial_token_num - 1)).to(text.dtype)
            text = torch.where(is_action[..., None], act * self._normalizer(text), text)
        if image_features is None:
            return text
        return self.merge_image_features(
            text, image_features, self.get_placeholder_mask(input_ids, text, image_features)
        )

    def _normalizer(self, embeds: torch.Tensor) -> torch.Tensor:
        """sqrt(hidden) as a 0-d tensor in the activation dtype (Gemma2's embedding normaliser)."""
        return torch.tensor(
            self.config.text_config.hidden_size**0.5, dtype=embeds.dtype, device=embeds.device
        )

    def get_placeholder_mask(
        self, input_ids: torch.LongTensor | None, inputs_embeds: torch.Tensor, image_features: torch.Tensor
    ) -> torch.Tensor:
        """``(B, L, 1)`` bool: the ``<image>`` positions, from ``input_ids`` or, without them, the rows of
        ``inputs_embeds`` equal to the ``<image>`` embedding (transformers' VLM convention); ``ValueError``
        when their number differs from the ``(B, N)`` image features."""
        if input_ids is None:
            image_id = torch.full(
                (), self.config.image_token_index, dtype=torch.long, device=inputs_embeds.device
            )
            is_image = (inputs_embeds == self.get_input_embeddings()(image_id)).all(-1)
        else:
            is_image = input_ids == self.config.image_token_index
        n_tokens, n_feats = int(is_image.sum()), image_features.shape[0] * image_features.shape[1]
        if n_tokens != n_feats:
            where = "input_ids" if input_ids is not None else "inputs_embeds"
            raise ValueError(
                f"{n_tokens} <image> tokens in {where} but {n_feats} image features "
                f"({tuple(image_features.shape[:2])}); the processor must insert one <image> per patch"
            )
        return is_image[..., None].to(inputs_embeds.device)

    def merge_image_features(
        self, embeds: torch.Tensor, image_features: torch.Tensor, image_mask: torch.Tensor
    ):
        """``embeds`` with the ``image_mask`` rows replaced by ``image_features * sqrt(hidden)`` in order."""
        img = image_features.to(embeds.dtype) * self._normalizer(embeds)
        return embeds.masked_scatter(image_mask.expand_as(embeds), img)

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
        position_ids: torch.LongTensor | None = None,
        cache: Any | None = None,
        inputs_embeds: torch.FloatTensor | None = None,
        use_cache: bool | None = None,
        output_attentions: bool | None = None,
        output_hidden_states: bool | None = None,
        extrinsic: torch.FloatTensor | None = None,
        state: torch.FloatTensor | None = None,
        **kwargs,
    ) -> SpatialVLAModelOutputWithPast | tuple:
        """Decoder hidden states. Shapes: ``input_ids`` / ``attention_mask`` / ``token_type_ids`` ``(B, L)``;
        ``pixel_values`` ``(B, 3, 224, 224)`` in [0, 1]; ``intrinsic`` ``(B, 3, 3)``; ``depth``
        ``(B, 1, 224, 224)`` metres or None (ZoeDepth). With a cache, ``attention_mask`` covers past +
        current tokens (as in ``generate``). ``position_ids`` default to the 1-based mask cumsum.
        ``inputs_embeds`` (instead of ``input_ids``): as :meth:`embed_inputs` makes them; with
        ``pixel_values`` the image features replace the rows equal to the ``<image>`` embedding. Without
        ``pixel_values``, ``<image>`` ids are embedded as text (the head refuses such a prompt). Several
        cameras: ``pixel_values`` ``(B, V, 3, S, S)``, ``intrinsic`` ``(B, V, 3, 3)``, ``depth`` ``(B, V, 1, S,
        S)``, ``extrinsic`` ``(B, V, 4, 4)`` ``T_robot_from_cam`` (with ``config.use_extrinsics``); ``state``
        ``(B, config.state_dim)`` normalised (with ``config.state_dim > 0``)."""
        output_attentions, output_hidden_states = self._output_flags(output_attentions, output_hidden_states)
        if (input_ids is None) == (inputs_embeds is None):
            raise ValueError("pass exactly one of input_ids or inputs_embeds")
        past_len = cache.get_seq_length() if cache is not None else 0
        image_outputs = None
        features = None
        if pixel_values is not None:
            check_image_inputs(self.config, pixel_values, intrinsic, depth, input_ids, extrinsic, state)
            image_outputs = self.encode_images(
                pixel_values, intrinsic, depth, output_attentions, output_hidden_states, extrinsic
            )
            features = self.prefix_features(image_outputs, state)
        elif any(x is not None for x in (depth, intrinsic, extrinsic, state)):
            raise ValueError(
                "depth / intrinsic / extrinsic / state were given without pixel_values: pass them with the images"
            )
        if inputs_embeds is None:
            inputs_embeds = self.embed_inputs(input_ids, features)
        elif features is not None:
            mask = self.get_placeholder_mask(None, inputs_embeds, features)
            inputs_embeds = self.merge_image_features(inputs_embeds, features, mask)
        bsz, q_len = inputs_embeds.shape[:2]
        if use_cache and cache is None:
            cache = DynamicCache()
        mask2d = full_2d_mask(attention_mask, bsz, past_len, q_len, inputs_embeds.device)
        if position_ids is None:
            position_ids = positions_from_mask(mask2d, q_len)
        masks = build_attention_masks(
            mask2d, q_len, self.config.attention_mode, inputs_embeds.dtype, token_type_ids=token_type_ids,
            sliding_window=getattr(self.config.text_config, "sliding_window", None),
        )  # fmt: skip
        outputs = self.language_model(
            inputs_embeds=inputs_embeds, attention_mask=masks, position_ids=position_ids, cache=cache,
            use_cache=use_cache, output_attentions=output_attentions, output_hidden_states=output_hidden_states,
            **kwargs,
        )  # fmt: skip
        return SpatialVLAModelOutputWithPast(
            last_hidden_state=outputs.last_hidden_state,
            cache=outputs.cache,
            hidden_states=outputs.hidden_states if output_hidden_states else None,
            attentions=outputs.attentions if output_attentions else None,
            image_outputs=image_outputs,
        )


# ------------------------------------------------------------------------------------------ Policy head


def _base_module(name: str, what: str) -> property:
    """Read-only ``self.model.<name>`` (the PaliGemma-style shortcut to a base-model sub-module)."""
    return property(lambda self: getattr(self.model, name), doc=f"``model.{name}`` ({what}).")


class SpatialVLAForConditionalGeneration(SpatialVLAPreTrainedModel, SpatialVLADecodingMixin, GenerationMixin):
    """SpatialVLA policy: ``model`` (:class:`SpatialVLAModel`) + ``lm_head`` (untied), the fast constrained
    decoder (``predict_action``, :class:`~decoding_spatialvla.SpatialVLADecodingMixin`) and ``generate()``.
    The sub-modules are also reachable as ``vision_tower``, ``multi_modal_projector``, ``language_model``
    (``Gemma2Model``), ``vision_zoe_model``, ``position_embedding_3d`` and ``spatial_embed_tokens``."""

    _tied_weights_keys: dict[str, str] = {}  # the head is never tied (released layout; the config refuses it)

    def __init__(self, config: SpatialVLAConfig):
        resolve_attention(config)
        super().__init__(config)
        self.model = SpatialVLAModel(config, after_language_model=self._build_lm_head)
        if not config.use_vision_zoe:
            self._keys_to_ignore_on_load_unexpected = [r"vision_zoe_model\."]
        self._compiled_decode_steps: dict[str, Any] = {}  # repr(torch.compile options) -> compiled step
        self._action_row_grids: tuple[dict, dict | None] | None = None  # grids of the last re-gridding
        self._warned_released_split = False
        self.post_init()

    def _build_lm_head(self, language_model: nn.Module) -> None:
        """The output head, built and given Gemma2's init at once (the released order of random draws)."""
        text = self.config.text_config
        self.lm_head = nn.Linear(text.hidden_size, text.vocab_size, bias=False)
        # from_pretrained builds on meta and initialises what the checkpoint lacks itself
        if self.lm_head.weight.device.type != "meta":
            with hf_init.guard_torch_init_functions():
                language_model._initialize_weights(self.lm_head)

    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path, *args, **kwargs):
        """``PreTrainedModel.from_pretrained`` after ``checkpoint_spatialvla.check_checkpoint_folder``; the
        loaded ZoeDepth is frozen again (loading resets ``requires_grad``) and a local folder's
        ``processor_config.json`` is checked against ``config.json`` (a released ``config.json`` takes its
        action-token layout from there; ``checkpoint_spatialvla.adopt_folder_layout``)."""
        folder = checkpoint.check_checkpoint_folder(
            pretrained_model_name_or_path, f"{cls.__name__}.from_pretrained", kwargs
        )
        kwargs.setdefault("use_safetensors", True)  # never unpickle weights (*.bin)
        loaded = super().from_pretrained(pretrained_model_name_or_path, *args, **kwargs)
        model = loaded[0] if isinstance(loaded, tuple) else loaded
        model.freeze_depth_model()
        if folder is not None:
            checkpoint.adopt_folder_layout(model.config, folder, kwargs.get("subfolder", ""))
        return loaded

    # ------------------------------------------------------------------ sub-modules and embeddings
    vision_tower = _base_module("vision_tower", "SiglipVisionModel")
    multi_modal_projector = _base_module("multi_modal_projector", "SpatialVLAMultiModalProjector")
    language_model = _base_module("language_model", "Gemma2Model")
    vision_zoe_model = _base_module("vision_zoe_model", "ZoeDepthForDepthEstimation or None")
    position_embedding_3d = _base_module("position_embedding_3d", "Ego3DPositionEncoding or None")
    spatial_embed_tokens = _base_module("spatial_embed_tokens", "action-token input table")

    def get_input_embeddings(self) -> nn.Module:
        return self.model.get_input_embeddings()

    def set_input_embeddings(self, value: nn.Module) -> None:
        self.model.set_input_embeddings(value)

    def get_output_embeddings(self) -> nn.Module:
        return self.lm_head

    def set_output_embeddings(self, value: nn.Module) -> None:
        self.lm_head = value

    def embed_inputs(self, input_ids, image_features=None) -> torch.Tensor:
        """:meth:`SpatialVLAModel.embed_inputs`."""
        return self.model.embed_inputs(input_ids, image_features)

    def get_image_features(self, pixel_values, *args, **kwargs):
        """:meth:`SpatialVLAModel.get_image_features`."""
        return self.model.get_image_features(pixel_values, *args, **kwargs)

    def estimate_depth(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """:meth:`SpatialVLAModel.estimate_depth`."""
        return self.model.estimate_depth(pixel_values)

    # ------------------------------------------------------------------ freezing
    def freeze_text_embeddings(self, frozen: bool = True) -> None:
        """Freeze (or unfreeze) the text embedding table (pre-training recipe); action rows come from
        the separate, trainable ``spatial_embed_tokens``."""
        self.get_input_embeddings().weight.requires_grad_(not frozen)

    def freeze_depth_model(self, frozen: bool = True) -> None:
        """:meth:`SpatialVLAModel.freeze_depth_model`."""
        self.model.freeze_depth_model(frozen)

    def trainable_parameter_summary(self) -> dict[str, dict[str, int]]:
        """``{sub-module: {"trainable": n, "total": n}}`` (``vision_tower``, ..., ``lm_head``) plus ``"all"``."""
        out: dict[str, dict[str, int]] = {}
        for name, param in self.named_parameters():
            top = name.removeprefix(f"{self.base_model_prefix}.").split(".", 1)[0]
            entry = out.setdefault(top, {"trainable": 0, "total": 0})
            entry["total"] += param.numel()
            entry["trainable"] += param.numel() if param.requires_grad else 0
        out["all"] = {key: sum(v[key] for v in out.values()) for key in ("trainable", "total")}
        return out

    # ------------------------------------------------------------------ action grids (post-training)
    @torch.no_grad()
    def regrid_action_tokens(self, old_tokenizer, new_tokenizer) -> None:
        """Spatial embedding adaptation (docs/DESIGN.md section 5), in place: the action rows of
        ``spatial_embed_tokens`` and ``lm_head`` from grids ``old_tokenizer`` to ``new_tokenizer``
        (``checkpoint_spatialvla.regrid_action_rows``); remembered for :meth:`adopt_adapter_grids`."""
        checkpoint.regrid_action_rows(self, old_tokenizer, new_tokenizer)
        self._action_row_grids = (new_tokenizer.bin_policy, dict(new_tokenizer.action_config))

    def adopt_adapter_grids(self, adapter: str | os.PathLike, **hub_kwargs) -> bool:
        """Before loading a LoRA ``adapter`` folder of ``train/finetune.py``: re-grid this model's action rows
        (:meth:`regrid_action_tokens`) when the adapter was trained on other grids; returns whether it did.
        This model's grids: those of its last re-gridding, else of the folder it was loaded from
        (``checkpoint_spatialvla.adapter_regrid`` says when it raises or warns)."""
        grids = checkpoint.adapter_regrid(self._action_row_grids, adapter, self.name_or_path, hub_kwargs)
        if grids is None:
            return False
        self.regrid_action_tokens(*grids)
        return True

    def load_adapter(self, peft_model_id: str | None = None, *args, **kwargs):
        """transformers' ``load_adapter`` (peft) after :meth:`adopt_adapter_grids`: ``AutoModel.from_pretrained(
        lora_dir, trust_remote_code=True)`` loads the adapter's base model and calls this, so a run trained with
        ``--adapt_grids`` gets its re-gridded head rows (its logits equal the merged model's)."""
        if peft_model_id is not None:
            hub = kwargs.get("adapter_kwargs") or {}
            self.adopt_adapter_grids(peft_model_id, **{k: hub[k] for k in ("revision", "token") if k in hub})
        return super().load_adapter(peft_model_id, *args, **kwargs)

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
        extrinsic: torch.FloatTensor | None = None,
        state: torch.FloatTensor | None = None,
        **kwargs,
    ) -> SpatialVLACausalLMOutputWithPast | tuple:
        """:meth:`SpatialVLAModel.forward` (same inputs and shapes) + the output head and the loss.

        ``logits_to_keep``: None -> all positions without ``labels``, supervised positions only with
        ``labels``; ``0`` -> all positions; ``k > 0`` -> the last k; a 1D tensor -> those indices.
        ``inputs_embeds``: as :meth:`embed_inputs` makes them (the action-token rows come from
        ``spatial_embed_tokens``, not from ``get_input_embeddings()``; see docs/ARCHITECTURE.md).
        ``output_attentions`` / ``output_hidden_states`` / ``return_dict`` default to the config's flags;
        ``past_key_values=`` is the deprecated name of ``cache`` (the library's ``FutureWarning``).
        ``num_items_in_batch`` (the Trainer's, with gradient accumulation) makes the loss a sum over it.
        """
        num_items_in_batch = kwargs.pop("num_items_in_batch", None)
        shift_labels = kwargs.pop("shift_labels", None)  # pre-shifted targets (B, L) (context parallelism)
        if self.config.attention_mode == "prefix" and token_type_ids is None and labels is not None:
            # no explicit suffix marking: the supervised tokens are the suffix (never bidirectional)
            token_type_ids = (labels != self.config.ignore_index).long()
        no_image = all(x is None for x in (pixel_values, depth, intrinsic, extrinsic, state))
        if no_image and input_ids is not None and (cache is None or cache.get_seq_length() == 0):
            # a prompt without its image: the base model embeds <image> ids as text (as PaliGemma's does)
            check_text_only_ids(self.config, input_ids)
        outputs = self.model(
            input_ids=input_ids, pixel_values=pixel_values, intrinsic=intrinsic, attention_mask=attention_mask,
            token_type_ids=token_type_ids, depth=depth, position_ids=position_ids, cache=cache,
            inputs_embeds=inputs_embeds, use_cache=use_cache, output_attentions=output_attentions,
            output_hidden_states=output_hidden_states, extrinsic=extrinsic, state=state, return_dict=True,
            **kwargs,
        )  # fmt: skip
        loss, logits = self._loss_and_logits(
            outputs.last_hidden_state, labels, logits_to_keep, num_items_in_batch, shift_labels
        )
        return SpatialVLACausalLMOutputWithPast(
            loss=loss,
            logits=logits,
            cache=outputs.cache,
            hidden_states=outputs.hidden_states,
            attentions=outputs.attentions,
            image_outputs=outputs.image_outputs,
        )

    def lm_logits(self, hidden: torch.Tensor) -> torch.Tensor:
        """``lm_head`` + final-logit softcapping: ``(..., hidden)`` -> ``(..., V)``."""
        return softcap(self.lm_head(hidden), self.config.text_config.final_logit_softcapping)

    def _loss_and_logits(self, hidden, labels, logits_to_keep, num_items_in_batch=None, shift_labels=None):
        """The library's loss (``self.loss_function``) from the supervised positions only, never
        materialising ``(B, L, V)`` logits for it: mean CE over the supervised tokens, or their sum /
        ``num_items_in_batch`` when the Trainer passes it (gradient accumulation across micro-batches).
        Targets: ``labels`` shifted by one, or ``shift_labels`` ``(B, L)`` as given (already aligned)."""
        loss = sup_logits = None
        if labels is not None or shift_labels is not None:
            if shift_labels is None:
                shift_labels, hidden_in = labels[:, 1:].to(hidden.device), hidden[:, :-1]
            else:
                shift_labels, hidden_in = shift_labels.to(hidden.device), hidden
            sel = shift_labels != self.config.ignore_index
            sup_logits = self.lm_logits(hidden_in[sel])  # (N, V)
            targets = shift_labels[sel]
            if targets.numel() == 0:
                loss = sup_logits.sum() * 0.0
            else:
                loss = self.loss_function(
                    logits=sup_logits, labels=None, vocab_size=self.config.text_config.vocab_size,
                    num_items_in_batch=num_items_in_batch, ignore_index=self.config.ignore_index,
                    shift_labels=targets,
                )  # fmt: skip
        if logits_to_keep is None:
            logits = sup_logits if sup_logits is not None else self.lm_logits(hidden)
        elif isinstance(logits_to_keep, int):
            logits = self.lm_logits(hidden if logits_to_keep == 0 else hidden[:, -logits_to_keep:])
        else:
            logits = self.lm_logits(hidden[:, logits_to_keep])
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
        extrinsic=None,
        state=None,
        **kwargs,
    ):
        """GenerationMixin hook: image inputs only at prefill; positions always from the mask."""
        kwargs.pop("position_ids", None)
        model_inputs = super().prepare_inputs_for_generation(
            input_ids, cache=cache, attention_mask=attention_mask, is_first_iteration=is_first_iteration, **kwargs
        )  # fmt: skip
        model_inputs.pop("position_ids", None)
        if is_first_iteration or cache is None or cache.get_seq_length() == 0:
            model_inputs.update(
                pixel_values=pixel_values, intrinsic=intrinsic, depth=depth, extrinsic=extrinsic, state=state
            )
        return model_inputs

    # ------------------------------------------------------------------ action-token layout
    @property
    def action_token_layout(self) -> ActionTokenLayout:
        """The :class:`ActionTokenLayout` used for decoding: ``config.action_token_layout`` (written by our
        checkpoints, or taken from the folder's bin policy at load / ``adopt_processor_layout``), else the
        released split with one warning per model."""
        layout = self.config.get_action_token_layout(fallback="none")
        if layout is not None:
            return layout
        if not self._warned_released_split:
            self._warned_released_split = True
            return self.config.get_action_token_layout(fallback="warn")
        return ActionTokenLayout.released_split(
            self.config.spatial_token_num, self.config.action_token_begin_idx
        )


# save_pretrained writes auto_map {"AutoModel": <the saved class>} and copies this file and its relative imports
SpatialVLAModel.register_for_auto_class("AutoModel")
SpatialVLAForConditionalGeneration.register_for_auto_class("AutoModel")
