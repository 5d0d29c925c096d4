"""Outputs of SpatialVLA's models (transformers' multimodal output classes, with the Ego3D depth).

A ``trust_remote_code`` Hub file: only public transformers imports.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from transformers.modeling_outputs import (
    BaseModelOutputWithPooling,
    MultimodalBaseModelOutputWithPast,
    MultimodalCausalLMOutputWithPast,
)

__all__ = ["SpatialVLACausalLMOutputWithPast", "SpatialVLAImageOutput", "SpatialVLAModelOutputWithPast"]


@dataclass
class SpatialVLAImageOutput(BaseModelOutputWithPooling):
    """Output of :meth:`SpatialVLAModel.get_image_features` (the 5.x VLM convention: the vision tower's
    output, with the projected features as ``pooler_output``).

    Attributes:
        last_hidden_state: ``(B, N, vision hidden)`` SigLIP output (before the Ego3D position embedding).
        pooler_output: ``(B, N, projection_dim)`` image features as they enter the language model:
            ``projector(SigLIP + Ego3D) / sqrt(text hidden)`` (the released 4.47 PaliGemma scaling; the
            embedding normaliser multiplies it back in :meth:`SpatialVLAModel.embed_inputs`).
        hidden_states / attentions: SigLIP's, with ``output_hidden_states`` / ``output_attentions``.
        depth: ``(B, 1, S, S)`` float32 metres used for the Ego3D encoding (the sensor's, or ZoeDepth's).
    """

    depth: torch.FloatTensor | None = None


class _ImageOutputFields:
    """``image_features`` / ``depth`` read from ``image_outputs``."""

    @property
    def image_features(self) -> torch.FloatTensor | None:
        """``image_outputs.pooler_output``: ``(B, N, projection_dim)`` image features / sqrt(hidden) (released)."""
        return None if self.image_outputs is None else self.image_outputs.pooler_output

    @property
    def depth(self) -> torch.FloatTensor | None:
        """``image_outputs.depth``: ``(B, 1, S, S)`` metres used for the Ego3D encoding."""
        return None if self.image_outputs is None else self.image_outputs.depth


@dataclass
class SpatialVLAModelOutputWithPast(_ImageOutputFields, MultimodalBaseModelOutputWithPast):
    """Output of :meth:`SpatialVLAModel.forward`: Gemma2's ``last_hidden_state`` ``(B, L, hidden)`` (final
    norm applied), ``cache``, ``hidden_states`` / ``attentions`` (with the flags) and ``image_outputs``
    (:class:`SpatialVLAImageOutput`, None without ``pixel_values``)."""


@dataclass
class SpatialVLACausalLMOutputWithPast(_ImageOutputFields, MultimodalCausalLMOutputWithPast):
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
