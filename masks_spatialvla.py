"""Attention masks and position ids of SpatialVLA's decoder (docs/DESIGN.md section 6).

One rule for training and inference, ``config.attention_mode``:

* ``"causal"`` (how the released weights were trained): key ``k`` is visible to query ``q`` iff
  ``k <= q`` and ``k`` is a real token;
* ``"prefix"`` (PaliGemma's prefix-LM): additionally every real prefix key (``token_type_ids == 0``:
  image + prompt) is visible to every query.

Positions are 1-based and counted in real tokens (the attention-mask cumsum), so a left-padded sample
gets the positions, the masks and therefore the logits it gets alone; the sliding window of Gemma2's
local layers is counted in the same real-token positions. ``transformers.masking_utils`` counts both in
sequence indices (its sliding window and its ``position_ids`` default), which would make a left-padded
row see another window than the same prompt alone, so the masks are built here: additive ``(B, 1, Q, K)``
tensors (0 where visible, the dtype's minimum elsewhere) for Gemma2's eager attention, which softcaps
its attention logits.

A ``trust_remote_code`` Hub file: it imports only torch.
"""

from __future__ import annotations

import torch

__all__ = ["build_attention_masks", "full_2d_mask", "positions_from_mask", "static_cache_masks"]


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


def full_2d_mask(attention_mask, bsz: int, past_len: int, q_len: int, device) -> torch.Tensor:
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
