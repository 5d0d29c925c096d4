"""Closed-loop control on top of the model: ``select_action`` with a chunk queue or temporal ensembling.

``SpatialVLAPolicy(model, processor, unnorm_key)`` is what a simulator or robot loop calls once per
control step (LeRobot-style ``reset`` / ``select_action``):

- ``ensemble_decay=None`` (default): predict a chunk of T actions, execute them one by one, predict again
  when the queue is empty (one model call per T steps).
- ``ensemble_decay=a``: predict a chunk every step and execute the weighted mean of every chunk's action
  for the current step, a prediction made k steps ago weighing ``exp(-a * k)`` (DESIGN.md section 10: the SimplerEnv
  evaluation used such an ensemble with a = 0.8, i.e. the newest chunk weighs most). The gripper of the
  mean is binarised again (>= 0.5 -> 1).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import torch

__all__ = ["SpatialVLAPolicy", "ensemble_actions"]


def ensemble_actions(predictions: list[np.ndarray], decay: float, gripper_dim: int | None = 6) -> np.ndarray:
    """Weighted mean of the current step's predictions.

    Args:
        predictions: actions (7,) for the current step, oldest first: ``predictions[-1]`` is from the chunk
            predicted now (age 0), ``predictions[-1 - k]`` from the chunk predicted k steps ago.
        decay: a >= 0; weight of age k is ``exp(-a k)``, normalised.
        gripper_dim: index of the 0/1 gripper, binarised after averaging (None: no binarisation).

    Returns:
        (7,) float64 action.
    """
    decay = _check_decay(decay, "ensemble decay")
    if not len(predictions):
        raise ValueError("ensemble_actions needs at least one prediction")
    stacked = np.stack([np.asarray(p, np.float64) for p in predictions])  # (K, 7), oldest first
    if not np.isfinite(stacked).all():
        raise ValueError(f"ensemble_actions got non-finite predictions: {stacked.tolist()}")
    ages = np.arange(len(predictions) - 1, -1, -1, dtype=np.float64)
    weights = np.exp(-decay * ages)
    action = (weights[:, None] * stacked).sum(0) / weights.sum()
    if gripper_dim is not None:
        action[gripper_dim] = float(action[gripper_dim] >= 0.5)
    return action


def _check_decay(decay, name: str) -> float:
    """A finite real number >= 0 (bools, NaN, inf and negatives raise naming ``name``)."""
    if isinstance(decay, bool) or not isinstance(decay, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a number >= 0 (or None for the chunk queue), got {decay!r}")
    if not math.isfinite(float(decay)) or decay < 0:
        raise ValueError(
            f"{name} must be a finite number >= 0 (newest chunk weighs most; SimplerEnv used 0.8), got {decay}"
        )
    return float(decay)


class SpatialVLAPolicy:
    """Stateful policy for one episode at a time (call ``reset()`` between episodes).

    Args:
        model: a ``SpatialVLAForConditionalGeneration`` (e.g. from ``AutoModel`` with trust_remote_code).
        processor: its ``SpatialVLAProcessor`` (statistics, grids, cameras).
        unnorm_key: statistics key used to un-normalise; None only when the processor has a single key.
            Checked here: an unknown or ambiguous key raises ``ValueError`` listing the valid keys.
        ensemble_decay: None for the chunk queue, else the temporal-ensembling decay a (see module doc).
    """

    def __init__(self, model, processor, unnorm_key: str | None = None, ensemble_decay: float | None = None):
        if ensemble_decay is not None:
            ensemble_decay = _check_decay(ensemble_decay, "ensemble_decay")
        if not hasattr(model, "predict_action"):
            raise TypeError(f"model must be a SpatialVLAForConditionalGeneration, got {type(model).__name__}")
        if not hasattr(processor, "resolve_unnorm_keys"):
            raise TypeError(f"processor must be a SpatialVLAProcessor, got {type(processor).__name__}")
        model_chunk = getattr(getattr(model, "config", None), "action_chunk_size", None)
        if model_chunk is not None and int(model_chunk) != int(processor.action_chunk_size):
            raise ValueError(
                f"action chunk sizes disagree: model config.action_chunk_size={model_chunk}, processor "
                f"action_chunk_size={processor.action_chunk_size}; model and processor must come from the same "
                "checkpoint"
            )
        check = getattr(model, "_processor_layout", None)
        if check is not None:
            check(processor)  # layout, token counts, image size: ValueError naming both sides
        self.model = model
        self.processor = processor
        self.unnorm_key = processor.resolve_unnorm_keys(unnorm_key, 1)[0]
        self.ensemble_decay = ensemble_decay
        self.chunk_size = int(processor.action_chunk_size)
        self.reset()

    def reset(self) -> None:
        """Forget queued actions and past chunks (start of an episode)."""
        self._queue: deque[np.ndarray] = deque()
        self._chunks: deque[np.ndarray] = deque(maxlen=self.chunk_size)

    @torch.no_grad()
    def predict_chunk(
        self, image, instruction: str, depth=None, intrinsic=None, depth_unit: str = "m"
    ) -> np.ndarray:
        """One model call: (T, 7) un-normalised actions (float64) for ``image`` (PIL or HxWx3 uint8) and
        ``instruction``; ``depth`` (H,W) metres (``depth_unit="mm"``: millimetres) and ``intrinsic`` (3,3) at
        the image size are optional (with depth the depth model is not run). Inputs are validated by the
        processor (docs/INPUTS.md). The tokens are decoded once, inside ``predict_action``."""
        if intrinsic is not None:
            intrinsic = np.asarray(intrinsic, np.float32)
            if intrinsic.shape != (3, 3):
                raise ValueError(
                    f"intrinsic must be one (3, 3) matrix for the image, got shape {intrinsic.shape}"
                )
        inputs = self.processor(
            images=[image],
            text=[instruction],
            unnorm_key=self.unnorm_key,
            depth=None if depth is None else [depth],
            intrinsic=None if intrinsic is None else intrinsic[None],
            depth_unit=depth_unit,
        )
        device = next(self.model.parameters()).device
        inputs = {k: v.to(device) for k, v in inputs.items()}
        out = self.model.predict_action(**inputs, processor=self.processor, unnorm_key=self.unnorm_key)
        return out.actions[0].cpu().numpy().astype(np.float64)

    def select_action(
        self, image, instruction: str, depth=None, intrinsic=None, depth_unit: str = "m"
    ) -> np.ndarray:
        """The (7,) action to execute now."""
        if self.ensemble_decay is None:
            if not self._queue:
                self._queue.extend(self.predict_chunk(image, instruction, depth, intrinsic, depth_unit))
            return self._queue.popleft()
        chunk = self.predict_chunk(image, instruction, depth, intrinsic, depth_unit)
        if len(chunk) != self.chunk_size:  # cannot happen after the __init__ check; never index past a chunk
            raise RuntimeError(f"the model returned {len(chunk)} steps, the policy expects {self.chunk_size}")
        self._chunks.append(chunk)
        # the chunk predicted k steps ago contributes its k-th action; oldest first
        n = len(self._chunks)
        current = [chunk[n - 1 - i] for i, chunk in enumerate(self._chunks)]
        return ensemble_actions(current, self.ensemble_decay)
