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
    A several-camera sample (``train.data``'s ``camera_keys`` layout) holds ``images`` (V (H,W,3) uint8, in
    the processor's camera order) instead of ``image``, and optionally ``depths_m`` (V (H,W) metres),
    ``intrinsics`` (V (3,3)) and ``extrinsics`` (V (4,4) T_robot_from_cam); they reach the processor nested
    per sample per view. ``state`` (D,) raw robot state, when present, goes to the processor as (B, D).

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
        views = _present(samples, "images")
        view_inputs = self._view_inputs(samples) if views else _single_view_inputs(samples)
        state = _stack_optional(samples, "state")
        batch = self.processor(
            text=[s["instruction"] for s in samples],
            unnorm_key=[s.get("intrinsics_key") for s in samples],
            suffix_actions=np.stack([np.asarray(s["actions_norm"], np.float32) for s in samples]),
            action_mask=np.stack([np.asarray(s["action_mask"], bool) for s in samples]),
            padding_side="right",
            **view_inputs,
            **({} if state is None else {"state": state}),
        )
        out = dict(batch)
        if self.keep_index:
            out["sample_index"] = torch.as_tensor([_order_key(s) for s in samples], dtype=torch.long)
        return out

    def _view_inputs(self, samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
        """Processor image inputs of several-camera samples, nested per sample per view in the processor's
        camera order (a one-camera processor gets them flat); the samples' cameras must be the processor's."""
        if any("image" in s for s in samples):
            raise ValueError(
                "a batch mixes one-camera samples ('image') with several-camera samples ('images')"
            )
        expected = list(getattr(self.processor, "camera_names", ["image"]))
        for i, s in enumerate(samples):
            names = list(s.get("camera_names") or [])
            if names != expected:
                raise ValueError(
                    f"sample {i} (dataset {s.get('dataset_key')!r}) has the cameras {names}, the processor "
                    f"{expected} (camera order matters): train with --camera_keys in the processor's order"
                )
        nested = {
            "images": [list(s["images"]) for s in samples],
            "intrinsic": _nested_optional(samples, "intrinsics"),
            "depth": _nested_optional(samples, "depths_m"),
            "extrinsic": _nested_optional(samples, "extrinsics"),
        }
        if len(expected) == 1:  # the released one-view inputs: B items
            nested = {k: None if v is None else [views[0] for views in v] for k, v in nested.items()}
        if nested["extrinsic"] is None:
            del nested["extrinsic"]
        return nested


def _single_view_inputs(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Processor image inputs of one-camera samples: B images, (B,3,3) K or None, B depth maps or None."""
    return {
        "images": [s["image"] for s in samples],
        "intrinsic": _stack_optional(samples, "intrinsic"),
        "depth": _list_optional(samples, "depth_m"),
    }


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


def _nested_optional(samples, key: str) -> list[list[np.ndarray]] | None:
    """Per sample the list of its views' ``key`` arrays (float32), or None when no sample has ``key``."""
    if not _present(samples, key):
        return None
    return [[np.asarray(view, np.float32) for view in s[key]] for s in samples]
