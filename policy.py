"""Closed-loop control on top of the model: ``select_action`` with a chunk queue or temporal ensembling.

``SpatialVLAPolicy(model, processor, unnorm_key)`` is what a simulator or robot loop calls once per
control step (LeRobot-style ``reset`` / ``select_action``). It is a predictor (one ``predict_action`` call
per chunk) plus :class:`spatialvla.executor.ChunkExecutor` (docs/DESIGN.md section 10):

- ``ensemble_decay=None`` (default): predict a chunk of T actions, execute them one by one, predict again
  when the queue is empty (one model call per T steps); ``execution="receding"`` with ``replan_every=k``
  executes only the first k;
- ``ensemble_decay=a``: predict a chunk every step and execute the weighted mean of every chunk's action
  for the current step, a prediction made k steps ago weighing ``exp(-a * k)`` (the SimplerEnv evaluation
  used such an ensemble with a = 0.8, i.e. the newest chunk weighs most). The gripper of the mean is
  binarised again (>= 0.5 -> 1);
- ``sticky_gripper=n``: hold a gripper change for n steps.

An observation is either the single-camera arguments (``image``, ``instruction``, ``depth``,
``intrinsic``) or one observation dict of :mod:`spatialvla.observations` (several ``cameras``, a
``state``); both reach the processor through ``observations.processor_inputs``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch

from .checkpoint_spatialvla import processor_layout
from .executor import ChunkExecutor, check_decay, default_execution, ensemble_actions
from .observations import processor_inputs

__all__ = ["SpatialVLAPolicy", "PolicyObservation", "ensemble_actions"]


class PolicyObservation(NamedTuple):
    """One control step's inputs: ``image`` (PIL or HxWx3 uint8), ``instruction``, optional ``depth`` (H,W)
    (metres, or millimetres with ``depth_unit="mm"``) and ``intrinsic`` (3,3) at the image size."""

    image: Any
    instruction: str
    depth: Any = None
    intrinsic: Any = None
    depth_unit: str = "m"


def _intrinsic_3x3(intrinsic) -> np.ndarray | None:
    """(3, 3) float32, or None; another shape raises naming it."""
    if intrinsic is None:
        return None
    intrinsic = np.asarray(intrinsic, np.float32)
    if intrinsic.shape != (3, 3):
        raise ValueError(f"intrinsic must be one (3, 3) matrix for the image, got shape {intrinsic.shape}")
    return intrinsic


class SpatialVLAPolicy:
    """Stateful policy for one episode at a time (call ``reset()`` between episodes).

    Args:
        model: a ``SpatialVLAForConditionalGeneration`` (e.g. from ``AutoModel`` with trust_remote_code).
        processor: its ``SpatialVLAProcessor`` (statistics, grids, cameras).
        unnorm_key: statistics key used to un-normalise; None only when the processor has a single key.
            Checked here: an unknown or ambiguous key raises ``ValueError`` listing the valid keys.
        ensemble_decay: None for the chunk queue, else the temporal-ensembling decay a (see module doc).
        execution: ``chunk`` | ``receding`` | ``ensemble``; None: ``ensemble`` when ``ensemble_decay`` is
            given, else ``chunk``.
        replan_every: with ``receding``: actions executed per chunk (1 <= k <= T; default T // 2).
        sticky_gripper: hold a gripper change for this many steps (0: off).
    """

    def __init__(
        self,
        model,
        processor,
        unnorm_key: str | None = None,
        ensemble_decay: float | None = None,
        *,
        execution: str | None = None,
        replan_every: int | None = None,
        sticky_gripper: int = 0,
    ):
        if ensemble_decay is not None:
            ensemble_decay = check_decay(ensemble_decay, "ensemble_decay")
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
        # layout, token counts, image size: ValueError naming both sides (a stand-in processor without an
        # action-token layout decodes chunks itself and has nothing to check)
        if getattr(processor, "action_token_layout", None) is not None:
            processor_layout(model.config, processor)
        self.model = model
        self.processor = processor
        self.unnorm_key = processor.resolve_unnorm_keys(unnorm_key, 1)[0]
        self.ensemble_decay = ensemble_decay
        self.chunk_size = int(processor.action_chunk_size)
        execution, decay = default_execution(execution, ensemble_decay)
        self.executor = ChunkExecutor(
            self.predict_chunks,
            self.chunk_size,
            execution=execution,
            replan_every=replan_every,
            ensemble_decay=decay,
            sticky_gripper=sticky_gripper,
        )

    def reset(self) -> None:
        """Forget queued actions and past chunks (start of an episode)."""
        self.executor.reset(1)

    @property
    def queued_actions(self) -> list[np.ndarray]:
        """The (7,) actions still queued from the current chunk (chunk / receding execution)."""
        return list(self.executor.queued(0))

    _queue = queued_actions

    @torch.no_grad()
    def predict_chunks(self, observations: Sequence[PolicyObservation | Mapping]) -> np.ndarray:
        """One model call: (B, T, 7) un-normalised actions (float64) for B observations, each a
        :class:`PolicyObservation` or an observation dict of :mod:`spatialvla.observations` (``instruction``,
        ``image`` ... or ``cameras``, ``state``; depth in metres; the cameras' ``extrinsic`` is read only by a
        model with ``config.use_extrinsics``); depth and intrinsics are given for all of them or for none (one
        ``depth_unit``). Inputs are validated by the processor (docs/INPUTS.md). The
        tokens are decoded once, inside ``predict_action``."""
        units = {o.depth_unit if isinstance(o, PolicyObservation) else "m" for o in observations}
        if len(units) > 1:
            raise ValueError(f"one depth_unit per batch, got {sorted(units)}")
        use_extrinsics = bool(getattr(self.model.config, "use_extrinsics", False))
        observation_dicts = [_observation_dict(o) for o in observations]
        kwargs = processor_inputs(self.processor, observation_dicts, use_extrinsics=use_extrinsics)
        inputs = self.processor(**kwargs, unnorm_key=self.unnorm_key, depth_unit=units.pop())
        device = next(self.model.parameters()).device
        inputs = {k: v.to(device) for k, v in inputs.items()}
        out = self.model.predict_action(**inputs, processor=self.processor, unnorm_key=self.unnorm_key)
        return out.actions.cpu().numpy().astype(np.float64)

    def predict_chunk(
        self, image, instruction: str | None = None, depth=None, intrinsic=None, depth_unit: str = "m"
    ) -> np.ndarray:
        """One model call: (T, 7) un-normalised actions (float64) for ``image`` (PIL or HxWx3 uint8) and
        ``instruction``; ``depth`` (H,W) metres (``depth_unit="mm"``: millimetres) and ``intrinsic`` (3,3) at
        the image size are optional (with depth the depth model is not run). ``image`` may instead be one
        observation dict (several cameras, a state; the other arguments then stay unset)."""
        return self.predict_chunks([_step_observation(image, instruction, depth, intrinsic, depth_unit)])[0]

    def select_action(
        self, image, instruction: str | None = None, depth=None, intrinsic=None, depth_unit: str = "m"
    ) -> np.ndarray:
        """The (7,) float64 action to execute now (arguments as :meth:`predict_chunk`)."""
        return self.executor.act([_step_observation(image, instruction, depth, intrinsic, depth_unit)])[0]


def _step_observation(image, instruction, depth, intrinsic, depth_unit: str) -> PolicyObservation | Mapping:
    """One step's observation: the observation dict ``image`` as it is, else a :class:`PolicyObservation`."""
    if isinstance(image, Mapping):
        if instruction is not None or depth is not None or intrinsic is not None or depth_unit != "m":
            raise ValueError(
                "an observation dict carries its own instruction, depth (metres) and intrinsics: pass it alone"
            )
        return image
    if instruction is None:
        raise ValueError("instruction is required with an image (or pass one observation dict)")
    return PolicyObservation(image, instruction, depth, intrinsic, depth_unit)


def _observation_dict(o: PolicyObservation | Mapping) -> Mapping:
    """The observation dict of :mod:`spatialvla.observations` for one observation. A
    :class:`PolicyObservation`'s depth goes in as given, in its ``depth_unit`` (the processor converts
    millimetres and checks the unit), its intrinsics as one (3, 3) matrix."""
    if isinstance(o, Mapping):
        return o
    obs = {"instruction": o.instruction, "image": o.image}
    if o.depth is not None:
        obs["depth_m"] = o.depth  # in o.depth_unit: passed to the processor with it
    k = _intrinsic_3x3(o.intrinsic)
    if k is not None:
        obs["intrinsic"] = k
    return obs
