"""Action normalisation and its inverse, side by side (docs/DESIGN.md section 4 and section 7).

A ``trust_remote_code`` Hub file (imports numpy, torch and, relatively, ``conventions`` and ``validation``).
The one implementation behind ``SpatialVLAProcessor.normalize_actions`` / ``unnormalize_actions`` and the
training data (``spatialvla.train.stats.normalize_actions``).

With the ``"action"`` entry of a dataset's statistics (``q01``, ``q99``, ``mask``; released format):

* forward, per masked dimension: ``a_n = 2 (a - q01) / (q99 - q01) - 1`` clipped to [-1, 1] (a zero range
  maps to 0); an unmasked dimension (the gripper) is not normalised but binarised
  (``>= GRIPPER_OPEN_THRESHOLD`` -> 1.0 open, else 0.0 closed);
* inverse, per masked dimension: ``a = 0.5 (a_n + 1) (q99 - q01) + q01``; unmasked dimensions pass through.

numpy in -> numpy out, torch in -> torch out on the input's device. The forward result is float32 (what
the model trains on), the inverse float64 (robot commands); both compute in float64 (float32 on a torch
device without float64).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from .conventions import GRIPPER_OPEN_THRESHOLD, default_action_mask
from .validation import check_finite, check_statistics

__all__ = ["action_bounds", "normalize_actions", "unnormalize_actions"]


def action_bounds(
    action_stats: Mapping[str, Any], action_dim: int, validate: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(q01, q99, mask)`` of the ``"action"`` statistics entry as float64 / bool ``(action_dim,)`` arrays.

    Raises ``ValueError`` naming the field when the entry is not released-format statistics of
    ``action_dim`` dimensions (``validate=False``: only the lengths are checked, for statistics validated
    when they were registered); a missing ``mask`` is the default (every dimension but the last).
    """
    if not isinstance(action_stats, Mapping) or not {"q01", "q99"} <= set(action_stats):
        raise ValueError("action_stats must be the 'action' entry of the statistics: {'q01', 'q99', 'mask'}")
    if validate:
        check_statistics("(given)", {"action": action_stats}, action_dim=action_dim)
    q01 = np.asarray(action_stats["q01"], dtype=np.float64)
    q99 = np.asarray(action_stats["q99"], dtype=np.float64)
    mask = np.asarray(action_stats.get("mask", default_action_mask(action_dim)), dtype=bool)
    if not validate and not q01.shape == q99.shape == mask.shape == (action_dim,):
        raise ValueError(
            f"the statistics have q01 {q01.shape}, q99 {q99.shape}, mask {mask.shape} for actions of "
            f"{action_dim} dimensions"
        )
    return q01, q99, mask


def _float64(actions: Any, name: str) -> tuple[Any, bool]:
    """``actions`` as float64 (numpy, or torch on its device; float32 on a device without float64, e.g. MPS)
    and whether it is torch."""
    if isinstance(actions, torch.Tensor):
        wide = torch.float32 if actions.device.type == "mps" else torch.float64
        return actions.detach().to(wide), True
    try:
        return np.asarray(actions, dtype=np.float64), False
    except (TypeError, ValueError) as err:
        raise TypeError(
            f"{name} must be a numeric (..., D) array or tensor, got {type(actions).__name__}"
        ) from err


def _like(values: np.ndarray, ref: torch.Tensor) -> torch.Tensor:
    """``values`` as a tensor of ``ref``'s dtype and device."""
    return torch.as_tensor(values, dtype=ref.dtype, device=ref.device)


def normalize_actions(actions: Any, action_stats: Mapping[str, Any], validate: bool = True) -> Any:
    """Raw actions ``(..., D)`` (metres, radians, gripper) -> normalised ``(..., D)`` float32 in [-1, 1].

    NaN / inf in ``actions`` (or, with ``validate``, in the statistics: see :func:`action_bounds`) raise
    ``ValueError`` naming the position.
    """
    a, is_torch = _float64(actions, "actions")
    if a.ndim == 0 or a.shape[-1] == 0:
        raise ValueError(f"actions must be (..., D) with D >= 1, got shape {tuple(a.shape)}")
    q01, q99, mask = action_bounds(action_stats, a.shape[-1], validate)
    if not is_torch or not bool(
        torch.isfinite(a).all()
    ):  # torch: one reduction, the message from the host copy
        axes = ("frame", "dimension") if a.ndim == 2 else None
        check_finite("actions", a.cpu().numpy() if is_torch else a, axis_names=axes)
    span = q99 - q01
    safe = np.where(span > 0, span, 1.0)
    if is_torch:
        lo, safe_t, has_span = _like(q01, a), _like(safe, a), torch.as_tensor(span > 0, device=a.device)
        norm = torch.where(has_span, 2.0 * (a - lo) / safe_t - 1.0, torch.zeros_like(a)).clamp(-1.0, 1.0)
        grip = (a >= GRIPPER_OPEN_THRESHOLD).to(a.dtype)
        return torch.where(torch.as_tensor(mask, device=a.device), norm, grip).to(torch.float32)
    norm = np.where(span > 0, 2.0 * (a - q01) / safe - 1.0, 0.0)
    norm = np.clip(norm, -1.0, 1.0)
    grip = (a >= GRIPPER_OPEN_THRESHOLD).astype(np.float64)
    return np.where(mask, norm, grip).astype(np.float32)


def unnormalize_actions(actions_norm: Any, action_stats: Mapping[str, Any], validate: bool = True) -> Any:
    """Normalised actions ``(..., D)`` -> raw actions ``(..., D)`` float64 (masked dims mapped back from
    [-1, 1] to [q01, q99], unmasked dims such as the gripper unchanged). ``validate``: see
    :func:`action_bounds`."""
    a, is_torch = _float64(actions_norm, "actions_norm")
    if a.ndim == 0 or a.shape[-1] == 0:
        raise ValueError(f"actions_norm must be (..., D) with D >= 1, got shape {tuple(a.shape)}")
    q01, q99, mask = action_bounds(action_stats, a.shape[-1], validate)
    if is_torch:
        lo, hi = _like(q01, a), _like(q99, a)
        return torch.where(torch.as_tensor(mask, device=a.device), 0.5 * (a + 1.0) * (hi - lo) + lo, a)
    return np.where(mask, 0.5 * (a + 1.0) * (q99 - q01) + q01, a)
