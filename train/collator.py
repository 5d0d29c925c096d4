"""Batch collation: per-frame samples (``train.data``) -> model inputs through the processor."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

__all__ = ["SpatialVLACollator"]


class SpatialVLACollator:
    """Turn a list of samples into a training batch: the released prompt + action-token suffix + labels.

    Each sample is a dict with ``image`` (H,W,3) uint8, ``instruction`` str, ``actions_norm`` (T,7),
    ``action_mask`` (T,) bool and optionally ``intrinsic`` (3,3) in the image's pixels, ``depth_m`` (H,W)
    metres and ``intrinsics_key`` (the processor's camera table key used when no ``intrinsic`` is given).

    Steps with ``action_mask`` False (past an episode's end) keep their tokens in the input but get label
    -100, so padding never enters the loss. With ``keep_index=True`` the batch also carries
    ``sample_index`` (B,) int64 (mixture position or frame index, for data-order checks); ``SpatialVLATrainer`` removes it before the model.
    """

    def __init__(self, processor, keep_index: bool = False) -> None:
        self.processor = processor
        self.keep_index = keep_index

    def __call__(self, samples: Sequence[dict[str, Any]]) -> dict[str, torch.Tensor]:
        if not samples:
            raise ValueError("cannot collate an empty batch")
        batch = self.processor(
            images=[s["image"] for s in samples],
            text=[s["instruction"] for s in samples],
            unnorm_key=[s.get("intrinsics_key") for s in samples],
            suffix_actions=np.stack([np.asarray(s["actions_norm"], np.float32) for s in samples]),
            action_mask=np.stack([np.asarray(s["action_mask"], bool) for s in samples]),
            intrinsic=_stack_optional(samples, "intrinsic"),
            depth=_list_optional(samples, "depth_m"),
            padding_side="right",
        )
        out = dict(batch)
        if self.keep_index:
            out["sample_index"] = torch.as_tensor([_order_key(s) for s in samples], dtype=torch.long)
        return out


def _order_key(sample: dict[str, Any]) -> int:
    """A sample's place in the data stream: the mixture position, else the frame index."""
    return int(sample["position"] if "position" in sample else sample["index"])


def _present(samples: Sequence[dict[str, Any]], key: str) -> bool:
    """True when every sample has ``key``; ValueError when only some do (a mixed batch is ambiguous)."""
    have = [key in s and s[key] is not None for s in samples]
    if any(have) and not all(have):
        missing = [i for i, h in enumerate(have) if not h]
        raise ValueError(
            f"samples {missing} lack {key!r} while others have it; every sample needs it or none"
        )
    return all(have)


def _stack_optional(samples, key: str) -> np.ndarray | None:
    return np.stack([np.asarray(s[key], np.float32) for s in samples]) if _present(samples, key) else None


def _list_optional(samples, key: str) -> list[np.ndarray] | None:
    return [np.asarray(s[key], np.float32) for s in samples] if _present(samples, key) else None
