"""Constrained action decoding of SpatialVLA: the fast greedy path, its slot head and ``generate()``'s constraint.

:class:`SpatialVLADecodingMixin` (mixed into ``SpatialVLAForConditionalGeneration`` beside
``GenerationMixin``) gives :meth:`~SpatialVLADecodingMixin.predict_action`: prefill once (keys / values
then held in a ``StaticCache``), then exactly ``T*k`` greedy steps, step ``j`` computing logits only over
the rows of slot ``j % k`` of the output head (:class:`SlotHead`); no host sync inside the loop, fixed
shapes (``torch.compile`` friendly). :class:`ActionSlotLogitsProcessor` gives ``generate()`` the same
constraint and the same tokens (docs/DESIGN.md section 6).

The decoder returns token ids. With a processor, its action tokenizer turns them into normalised actions
(the bin centres) and the processor un-normalises them with a dataset's statistics, all on the ids'
device: the caller makes the single host transfer.

The host class provides ``config``, ``model`` (a ``SpatialVLAModel``: ``language_model``,
``embed_inputs``, ``encode_images``), ``lm_head``, ``lm_logits``, ``action_token_layout`` and a
``_compiled_decode_steps`` dict. A ``trust_remote_code`` Hub file: only public transformers imports
and relative imports.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from transformers import DynamicCache, LogitsProcessor, StaticCache
from transformers.modeling_outputs import ModelOutput

from .checkpoint_spatialvla import processor_layout
from .masks_spatialvla import build_attention_masks, positions_from_mask, static_cache_masks
from .token_layout import ActionTokenLayout
from .validation import (
    check_image_inputs,
    check_predict_arguments,
    describe,
    left_padded_prompt_mask,
    positive_int,
)

__all__ = [
    "ActionSlotLogitsProcessor",
    "SlotHead",
    "SpatialVLAActionOutput",
    "SpatialVLADecodingMixin",
    "softcap",
]


def softcap(logits: torch.Tensor, cap: float | None) -> torch.Tensor:
    """Gemma2's final-logit softcapping ``tanh(logits / cap) * cap`` (identity for ``cap=None``)."""
    return logits if cap is None else torch.tanh(logits / cap) * cap


@dataclass
class SpatialVLAActionOutput(ModelOutput):
    """Output of :meth:`SpatialVLADecodingMixin.predict_action` (key or attribute access).

    Attributes:
        action_token_ids: ``(B, T*k)`` absolute token ids, step-major (``t0 r0 g0 t1 r1 g1 ...`` for the
            adaptive grids, k = tokens per step of the action-token layout).
        actions: ``(B, T, 7)`` float32 un-normalised actions (with a processor holding statistics), else None.
        actions_norm: ``(B, T, 7)`` float32 normalised actions (same condition), else None.
    """

    action_token_ids: torch.LongTensor | None = None
    actions: torch.FloatTensor | None = None
    actions_norm: torch.FloatTensor | None = None


class SlotHead:
    """Greedy choice of a constrained token over one slot's rows of the output head.

    ``pick(hidden (B, H), j) -> (B,)`` absolute ids: ``argmax(softcap(hidden @ W[lo:hi].T (+ b[lo:hi]))) +
    lo`` for slot ``j % k``'s range ``[lo, hi)``; ``W[lo:hi]`` are views of ``lm_head.weight`` (no copy,
    follow the weights' dtype and device). The same operations as the full head in the same dtype, and the
    first maximum on ties, so the choice equals the full-vocabulary masked argmax; only ``hi - lo`` of the
    ``V`` rows are read (4096 + 4096 + 2 of 265,347 at the released size).
    """

    def __init__(self, lm_head: nn.Linear, layout: ActionTokenLayout, cap: float | None):
        weight, bias = lm_head.weight, lm_head.bias
        self.slots = [
            (weight[lo:hi], None if bias is None else bias[lo:hi], lo) for lo, hi in layout.slot_ranges
        ]
        self.softcap = cap

    def logits(self, hidden: torch.Tensor, slot: int) -> torch.Tensor:
        """Softcapped logits ``(B, hi - lo)`` of slot ``slot``."""
        weight, bias, _ = self.slots[slot]
        return softcap(F.linear(hidden, weight, bias), self.softcap)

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


def decode_with_processor(processor, action_ids: torch.Tensor, keys: list[str]) -> tuple[torch.Tensor, ...]:
    """``(actions, actions_norm)`` ``(B, T, 7)`` float32 on the ids' device from ``(B, T*k)`` ids: the
    processor's action tokenizer gives the bin centres (normalised), the processor un-normalises them
    (``unnormalize_actions``; a processor without it: its ``decode_actions``)."""
    if not hasattr(processor, "unnormalize_actions"):
        decoded = processor.decode_actions(action_ids, unnorm_key=keys)
        return decoded["actions"], decoded["actions_norm"]
    layout = processor.action_token_layout
    offsets = (action_ids - processor.action_token_begin_idx).reshape(
        action_ids.shape[0], -1, layout.tokens_per_step
    )
    actions_norm = processor.action_tokenizer.decode(offsets)  # float64 (float32 where a device has none)
    actions = processor.unnormalize_actions(actions_norm, unnorm_key=keys)
    return actions.to(torch.float32), actions_norm.to(torch.float32)


class SpatialVLADecodingMixin:
    """Greedy, constrained, batched action decoding for ``SpatialVLAForConditionalGeneration``."""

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
        extrinsic: torch.FloatTensor | None = None,
        state: torch.FloatTensor | None = None,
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
                Several cameras: ``(B, V, ...)`` of each, ``extrinsic`` ``(B, V, 4, 4)``; ``state`` ``(B, D)``
                normalised (``SpatialVLAModel.forward``).
            processor: a ``SpatialVLAProcessor``: its layout is used (checked against the config,
                ``checkpoint_spatialvla.processor_layout``) and, when it holds statistics, the tokens are
                decoded into ``actions`` / ``actions_norm`` (on the ids' device).
            unnorm_key: statistics key, or one key per sample (mixed batches); None = the only key.
            num_steps: T (default ``config.action_chunk_size``).
            layout: an :class:`ActionTokenLayout` overriding the processor's / config's.
            unconstrained: plain greedy over the whole vocabulary (parity checks); ``max_new_tokens`` may
                then override ``T*k``; nothing is decoded.
            compile: ``torch.compile`` the per-token decode step (True, or a dict of ``torch.compile``
                keyword arguments); compiled once per model and option set, and reused.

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
                f"{PREDICT_ACTION_ARGUMENTS}"
            )
        check_predict_arguments(
            input_ids, attention_mask, token_type_ids, max_new_tokens, unconstrained, compile
        )
        layout = self._decoding_layout(layout, processor)
        steps = self.config.action_chunk_size if num_steps is None else positive_int("num_steps", num_steps)
        n_new = int(max_new_tokens) if (unconstrained and max_new_tokens) else layout.tokens_per_step * steps
        decode = processor is not None and not unconstrained and bool(getattr(processor, "statistics", None))
        keys = processor.resolve_unnorm_keys(unnorm_key, input_ids.shape[0]) if decode else None
        mask = left_padded_prompt_mask(input_ids, attention_mask)
        check_image_inputs(self.config, pixel_values, intrinsic, depth, input_ids, extrinsic, state)
        image_outputs = self.model.encode_images(pixel_values, intrinsic, depth, extrinsic=extrinsic)
        image_features = self.model.prefix_features(image_outputs, state)
        embeds = self.model.embed_inputs(input_ids, image_features)
        pick = self._full_vocab_argmax if unconstrained else self._slot_picker(layout)
        action_ids = self._greedy_tokens(embeds, mask, token_type_ids, n_new, pick, compile)
        if not decode:
            return SpatialVLAActionOutput(action_token_ids=action_ids)
        actions, actions_norm = decode_with_processor(processor, action_ids, keys)
        return SpatialVLAActionOutput(action_token_ids=action_ids, actions=actions, actions_norm=actions_norm)

    def _decoding_layout(self, layout, processor) -> ActionTokenLayout:
        """``layout``, else the processor's (checked against the config), else the model's; inside the
        vocabulary."""
        if layout is None:
            layout = (
                processor_layout(self.config, processor)
                if processor is not None
                else self.action_token_layout
            )
        elif not isinstance(layout, ActionTokenLayout):
            raise TypeError(f"layout must be an ActionTokenLayout, got {describe(layout)}")
        layout.check_within(self.config.text_config.vocab_size, "the model's vocabulary")
        return layout

    def _slot_picker(self, layout: ActionTokenLayout):
        """``pick(hidden (B, H), j) -> (B,)`` absolute ids constrained to slot ``j % k``: a
        :class:`SlotHead` over views of the head's rows, or the masked full head for a non-standard head
        (e.g. a peft wrapper)."""
        head = self.lm_head
        if type(head).forward is nn.Linear.forward:
            return SlotHead(head, layout, self.config.text_config.final_logit_softcapping)
        allowed = layout.allowed_mask(self.config.text_config.vocab_size, head.weight.device)
        k = layout.tokens_per_step

        def pick(hidden: torch.Tensor, j: int) -> torch.Tensor:
            logits = self.lm_logits(hidden).float()
            return logits.masked_fill(~allowed[j % k], float("-inf")).argmax(dim=-1)

        return pick

    def _full_vocab_argmax(self, hidden: torch.Tensor, j: int) -> torch.Tensor:
        """Unconstrained greedy choice ``(B,)`` over the whole vocabulary."""
        return self.lm_logits(hidden).float().argmax(dim=-1)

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
                step_embeds = self.model.embed_inputs(tokens[-1][:, None])
                hidden = self._lm_hidden(step_embeds, masks, positions_from_mask(mask, 1), cache)[:, -1]
        return torch.stack(tokens, dim=1)

    def _lm_hidden(self, embeds, masks, position_ids, cache) -> torch.Tensor:
        """Gemma2 decoder over ``embeds (B, Q, hidden)`` -> final-norm hidden states ``(B, Q, hidden)``.

        ``masks``: one additive ``(B, 1, Q, S)`` mask for both layer kinds, or the
        ``{"full_attention", "sliding_attention"}`` dict of :func:`masks_spatialvla.build_attention_masks`."""
        if not isinstance(masks, dict):
            masks = {"full_attention": masks, "sliding_attention": masks}
        out = self.model.language_model(
            inputs_embeds=embeds, attention_mask=masks, position_ids=position_ids, use_cache=True, cache=cache
        )
        return out.last_hidden_state

    def _decode_step(self, token_ids, mask4d, position_ids, cache) -> torch.Tensor:
        """One new token ``(B,)`` (mask ``(B, 1, 1, S)``, positions ``(B, 1)``) -> last hidden ``(B, H)``."""
        return self._lm_hidden(self.model.embed_inputs(token_ids[:, None]), mask4d, position_ids, cache)[
            :, -1
        ]

    def _compiled_decode_step(self, options: bool | dict):
        """``torch.compile(self._decode_step, **options)``, built once per model and option set (held in the
        host's ``_compiled_decode_steps``)."""
        options = {} if options is True else dict(options)
        key = repr(sorted(options.items()))
        if key not in self._compiled_decode_steps:
            self._compiled_decode_steps[key] = torch.compile(self._decode_step, **options)
        return self._compiled_decode_steps[key]


#: the keyword arguments ``predict_action`` accepts (named in its unknown-keyword error)
PREDICT_ACTION_ARGUMENTS = [
    name
    for name, p in inspect.signature(SpatialVLADecodingMixin.predict_action).parameters.items()
    if name != "self" and p.kind is not inspect.Parameter.VAR_KEYWORD
]
