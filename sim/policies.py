"""Policies for the MetaWorld harness: anything with ``reset()`` / ``select_action(obs)`` is a policy.

A *batch policy* drives several environments in lockstep: ``reset(num_envs)`` then
``act(observations) -> actions`` where ``observations[i]`` is environment ``i``'s observation dict (None
once its episode ended) and ``actions[i]`` its (7,) action (None for ended ones). Single-environment
policies (the scripted expert, random) become batch policies through :class:`PerEnvPolicy`, one
instance per environment. :class:`ChunkBatchPolicy` is a batch policy over any chunk predictor
(``predictor(observations) -> (B, T, 7)``) executed by :class:`spatialvla.executor.ChunkExecutor`
(chunk / receding / ensemble, sticky gripper; docs/DESIGN.md section 10), so one prediction serves every
environment that needs a new chunk at that step; :class:`ModelBatchPolicy` is one whose predictor is a
SpatialVLA in this process (:class:`ModelChunkPredictor`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from ..executor import EXECUTIONS, ChunkExecutor
from .actions import ACTION_SCALE_M
from .expert import ExpertPolicy

__all__ = [
    "Policy",
    "ExpertPolicy",
    "RandomPolicy",
    "PerEnvPolicy",
    "ChunkBatchPolicy",
    "ModelChunkPredictor",
    "ModelBatchPolicy",
    "EXECUTIONS",
    "blank_image",
    "blank_depth",
]


class Policy(Protocol):
    def reset(self) -> None: ...

    def select_action(self, obs: dict[str, Any]) -> np.ndarray: ...


class RandomPolicy:
    """Uniform random 7-D actions (xyz within +-1 cm per step, gripper 0/1), seeded per episode."""

    def __init__(self, seed: int) -> None:
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        xyz = self.rng.uniform(-ACTION_SCALE_M, ACTION_SCALE_M, size=3)
        return np.concatenate([xyz, np.zeros(3), [float(self.rng.integers(0, 2))]]).astype(np.float32)


class PerEnvPolicy:
    """Batch policy from a factory of single-environment policies: ``factory(env_index, episode_seed)``."""

    def __init__(self, factory: Callable[[int], Policy]) -> None:
        self.factory = factory
        self.policies: list[Policy] = []

    def reset(self, num_envs: int, episode_ids: Sequence[int] | None = None) -> None:
        ids = list(episode_ids) if episode_ids is not None else list(range(num_envs))
        self.policies = [self.factory(i) for i in ids]
        for p in self.policies:
            p.reset()

    def act(self, observations: Sequence[dict | None]) -> list[np.ndarray | None]:
        return [None if o is None else p.select_action(o) for p, o in zip(self.policies, observations)]


def blank_image(image: np.ndarray) -> np.ndarray:
    """A constant mid-grey image of the same shape (the vision check keeps depth and instruction)."""
    return np.full_like(image, 128)


def blank_depth(depth_m: np.ndarray) -> np.ndarray:
    """A constant depth map of the same shape: the median of the frame's valid (> 0, finite) pixels
    everywhere, so Ego3D sees one plane facing the camera and no shapes (the depth check; the plane that
    ``--depth_dropout`` trains on)."""
    from ..ego3d import median_depth_plane  # torch: imported on first use (spatialvla-eval --help stays fast)

    return median_depth_plane(depth_m)


class ModelChunkPredictor:
    """Chunks from a SpatialVLA in this process: ``predictor(observations) -> (B, T, 7)`` float64
    un-normalised actions, one batched ``predict_action`` call for B observation dicts
    (:mod:`spatialvla.observations`: one camera's ``image`` / ``depth_m`` / ``intrinsic`` or several
    ``cameras``, ``instruction``, ``state``).

    Args:
        model / processor: e.g. from ``AutoModel`` / ``AutoProcessor.from_pretrained(..., trust_remote_code=True)``.
        unnorm_key: statistics key (None: the processor's only key).
    """

    def __init__(self, model, processor, unnorm_key: str | None = None) -> None:
        self.model, self.processor, self.unnorm_key = model, processor, unnorm_key
        self.chunk_size = int(processor.action_chunk_size)

    def __call__(self, observations: Sequence[dict]) -> np.ndarray:
        import torch

        from ..observations import processor_inputs

        robot_frame = bool(getattr(self.model.config, "use_extrinsics", False))
        # the simulator's depth is metric by construction; the plausibility check is for unit mistakes in
        # recorded data; here it could only refuse genuine views (e.g. a hand camera touching a surface)
        inputs = self.processor(
            **processor_inputs(self.processor, observations, robot_frame),
            unnorm_key=self.unnorm_key,
            allow_implausible_depth=True,
        )
        device = next(self.model.parameters()).device
        inputs = {k: v.to(device) if hasattr(v, "to") else v for k, v in inputs.items()}
        with torch.no_grad():
            out = self.model.predict_action(**inputs, processor=self.processor, unnorm_key=self.unnorm_key)
        actions = getattr(out, "actions", None)
        if isinstance(actions, torch.Tensor):
            return actions.detach().cpu().numpy().astype(np.float64)
        # remote code of an older checkpoint folder: decode the tokens here
        ids = out.action_token_ids.cpu().numpy()
        return np.asarray(
            self.processor.decode_actions(ids, unnorm_key=self.unnorm_key)["actions"], np.float64
        )


class ChunkBatchPolicy:
    """A batch policy over a chunk predictor: the observations (blanked for the ablation checks) go to
    ``predictor``, its chunks to a :class:`~spatialvla.executor.ChunkExecutor`.

    Args:
        predictor: ``predictor(observations) -> (B, T, 7)`` un-normalised actions for B observation dicts.
        chunk_size: T.
        execution: ``chunk`` | ``receding`` | ``ensemble`` (:mod:`spatialvla.executor`).
        replan_every: with ``receding``: actions executed per chunk (1 <= k <= T; default T // 2).
        ensemble_decay: with ``ensemble``: the decay ``a`` (>= 0).
        sticky_gripper: hold a gripper change for this many steps (0: off).
        blank_images: replace every image by :func:`blank_image` (vision ablation).
        blank_depths: replace every depth map by :func:`blank_depth` (depth ablation).
    """

    def __init__(
        self,
        predictor: Callable[[Sequence[dict]], np.ndarray],
        chunk_size: int,
        execution: str = "chunk",
        replan_every: int | None = None,
        ensemble_decay: float = 0.8,
        sticky_gripper: int = 0,
        blank_images: bool = False,
        blank_depths: bool = False,
    ) -> None:
        self.predictor = predictor
        self.executor = ChunkExecutor(
            self.predict_chunks,
            chunk_size,
            execution=execution,
            replan_every=replan_every,
            ensemble_decay=ensemble_decay,
            sticky_gripper=sticky_gripper,
        )
        self.blank_images = bool(blank_images)
        self.blank_depths = bool(blank_depths)

    # ------------------------------------------------------------------ settings (the executor's)
    @property
    def chunk_size(self) -> int:
        return self.executor.chunk_size

    @property
    def execution(self) -> str:
        return self.executor.execution

    @property
    def replan_every(self) -> int:
        return self.executor.replan_every

    @property
    def ensemble_decay(self) -> float:
        return self.executor.ensemble_decay

    @property
    def sticky_gripper(self) -> int:
        return self.executor.sticky_gripper

    @property
    def num_model_calls(self) -> int:
        """Predictions made while acting (one per step at which some environment needed a chunk)."""
        return self.executor.num_calls

    @property
    def batch_sizes(self) -> list[int]:
        """The number of observations of each of those predictions."""
        return self.executor.batch_sizes

    # ------------------------------------------------------------------ observations
    def observed_image(self, observation: dict) -> np.ndarray:
        """The image the predictor is given (blanked for the vision check)."""
        return blank_image(observation["image"]) if self.blank_images else observation["image"]

    def observed_depth(self, observation: dict) -> np.ndarray:
        """The depth map (metres) the predictor is given (blanked for the depth check)."""
        return blank_depth(observation["depth_m"]) if self.blank_depths else observation["depth_m"]

    def observed(self, observation: dict) -> dict:
        """The observation the predictor is given: every camera's image and depth blanked as configured
        (the single-camera keys and each ``cameras`` entry alike)."""
        out = {**observation, "image": self.observed_image(observation)}
        if observation.get("depth_m") is not None:
            out["depth_m"] = self.observed_depth(observation)
        if observation.get("cameras") is not None:
            out["cameras"] = {name: self.observed(view) for name, view in observation["cameras"].items()}
        return out

    def predict_chunks(self, observations: Sequence[dict]) -> np.ndarray:
        """One prediction: (B, T, 7) float64 un-normalised actions for B observations."""
        return np.asarray(self.predictor([self.observed(o) for o in observations]), np.float64)

    # ------------------------------------------------------------------ acting
    def reset(self, num_envs: int, episode_ids: Sequence[int] | None = None) -> None:
        """New episodes in ``num_envs`` environments (``episode_ids``: their held-out indices, unused)."""
        self.executor.reset(int(num_envs))

    def act(self, observations: Sequence[dict | None]) -> list[np.ndarray | None]:
        """(7,) float32 actions, None for the environments whose observation is None (ended)."""
        actions = self.executor.act(observations).astype(np.float32)
        return [None if o is None else a for o, a in zip(observations, actions)]

    def _sticky(self, i: int, action: np.ndarray) -> np.ndarray:
        """The sticky-gripper rule on one action of environment ``i`` (updates its state)."""
        return self.executor.sticky(i, action)


class ModelBatchPolicy(ChunkBatchPolicy):
    """A SpatialVLA (model + processor) driving ``num_envs`` environments with one batched call per step.

    Args:
        model / processor: e.g. from ``AutoModel`` / ``AutoProcessor.from_pretrained(..., trust_remote_code=True)``.
        unnorm_key: statistics key (None: the processor's only key).
        policy_kwargs: ``execution``, ``replan_every``, ``ensemble_decay``, ``sticky_gripper``,
            ``blank_images``, ``blank_depths`` as for :class:`ChunkBatchPolicy`.
    """

    def __init__(self, model, processor, unnorm_key: str | None = None, **policy_kwargs) -> None:
        predictor = ModelChunkPredictor(model, processor, unnorm_key)
        super().__init__(predictor, predictor.chunk_size, **policy_kwargs)
        self.model, self.processor, self.unnorm_key = model, processor, unnorm_key
