"""Policies for the MetaWorld harness: anything with ``reset()`` / ``select_action(obs)`` is a policy.

A *batch policy* drives several environments in lockstep: ``reset(num_envs)`` then
``act(observations) -> actions`` where ``observations[i]`` is environment ``i``'s observation dict (None
once its episode ended) and ``actions[i]`` its (7,) action (None for ended ones). Single-environment
policies (the scripted expert, random) become batch policies through :class:`PerEnvPolicy`, one
instance per environment; the model is batched natively by :class:`ModelBatchPolicy`, so one model call
serves every environment that needs a new chunk at that step.

Chunk execution (DESIGN.md section 10) of :class:`ModelBatchPolicy`, for a model predicting T-step chunks:

- ``chunk``: execute the whole chunk, then re-plan (one call per T steps);
- ``receding``: execute the first ``k < T`` actions, then re-plan (receding horizon);
- ``ensemble``: predict every step; execute the weighted mean of all chunks' actions for the current step,
  age-``a`` predictions weighing ``exp(-decay * a)`` (SimplerEnv's temporal ensembling, newest weighs most).
- ``sticky_gripper=n``: once the commanded gripper changes, keep the new value for ``n`` steps.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from ..ego3d import median_depth_plane

__all__ = [
    "Policy",
    "ExpertPolicy",
    "RandomPolicy",
    "PerEnvPolicy",
    "ModelBatchPolicy",
    "EXECUTIONS",
    "blank_image",
    "blank_depth",
]

EXECUTIONS = ("chunk", "receding", "ensemble")


class Policy(Protocol):
    def reset(self) -> None: ...

    def select_action(self, obs: dict[str, Any]) -> np.ndarray: ...


class ExpertPolicy:
    """MetaWorld's scripted expert for ``task`` on our observation's ``state`` vector, as a 7-D action
    (metres per step for an environment moving ``action_scale_m`` metres per unit MetaWorld action)."""

    def __init__(self, task: str, action_scale_m: float | None = None) -> None:
        from metaworld.policies import ENV_POLICY_MAP

        from .metaworld_env import ACTION_SCALE_M, metaworld_env_name

        self.expert = ENV_POLICY_MAP[metaworld_env_name(task)]()
        self.action_scale_m = ACTION_SCALE_M if action_scale_m is None else float(action_scale_m)

    def reset(self) -> None:
        pass

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        import warnings

        from .metaworld_env import from_metaworld_action

        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Constant")  # gains beyond the box: clipped
            mw_action = self.expert.get_action(np.asarray(obs["state"], np.float64))
            return from_metaworld_action(mw_action, self.action_scale_m)


class RandomPolicy:
    """Uniform random 7-D actions (xyz within +-1 cm per step, gripper 0/1), seeded per episode."""

    def __init__(self, seed: int) -> None:
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        from .metaworld_env import ACTION_SCALE_M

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
    return median_depth_plane(depth_m)


class ModelBatchPolicy:
    """A SpatialVLA (model + processor) driving ``num_envs`` environments with one batched call per step.

    Args:
        model / processor: e.g. from ``AutoModel`` / ``AutoProcessor.from_pretrained(..., trust_remote_code=True)``.
        unnorm_key: statistics key (None: the processor's only key).
        execution: ``chunk`` | ``receding`` | ``ensemble`` (module docstring).
        replan_every: with ``receding``: actions executed per chunk (1 <= k < T; default T // 2).
        ensemble_decay: with ``ensemble``: the decay ``a`` (>= 0).
        sticky_gripper: hold a gripper change for this many steps (0: off).
        blank_images: replace every image by :func:`blank_image` (vision ablation).
        blank_depths: replace every depth map by :func:`blank_depth` (depth ablation).
    """

    def __init__(
        self,
        model,
        processor,
        unnorm_key: str | None = None,
        execution: str = "chunk",
        replan_every: int | None = None,
        ensemble_decay: float = 0.8,
        sticky_gripper: int = 0,
        blank_images: bool = False,
        blank_depths: bool = False,
    ) -> None:
        if execution not in EXECUTIONS:
            raise ValueError(f"execution must be one of {EXECUTIONS}, got {execution!r}")
        self.model, self.processor = model, processor
        self.unnorm_key = unnorm_key
        self.chunk_size = int(processor.action_chunk_size)
        self.execution = execution
        k = self.chunk_size if execution == "chunk" else (1 if execution == "ensemble" else replan_every)
        k = k if k is not None else max(1, self.chunk_size // 2)
        if not 1 <= int(k) <= self.chunk_size:
            raise ValueError(f"replan_every must be in [1, {self.chunk_size}] (the chunk size), got {k}")
        self.replan_every = int(k)
        if not np.isfinite(ensemble_decay) or ensemble_decay < 0:
            raise ValueError(f"ensemble_decay must be a finite number >= 0, got {ensemble_decay}")
        self.ensemble_decay = float(ensemble_decay)
        if sticky_gripper < 0:
            raise ValueError(f"sticky_gripper must be >= 0 steps, got {sticky_gripper}")
        self.sticky_gripper = int(sticky_gripper)
        self.blank_images = bool(blank_images)
        self.blank_depths = bool(blank_depths)
        self.num_model_calls = 0
        self.batch_sizes: list[int] = []
        self.reset(1)

    # ------------------------------------------------------------------ state
    def reset(self, num_envs: int, episode_ids: Sequence[int] | None = None) -> None:
        n = int(num_envs)
        self._queues = [deque() for _ in range(n)]  # chunk / receding: actions still to execute
        self._chunks = [deque(maxlen=self.chunk_size) for _ in range(n)]  # ensemble: recent chunks
        self._since_plan = [self.replan_every] * n
        self._grip_hold = [0] * n
        self._grip_value: list[float | None] = [None] * n

    # ------------------------------------------------------------------ model
    def observed_image(self, observation: dict) -> np.ndarray:
        """The image the model is given (blanked for the vision check)."""
        return blank_image(observation["image"]) if self.blank_images else observation["image"]

    def observed_depth(self, observation: dict) -> np.ndarray:
        """The depth map (metres) the model is given (blanked for the depth check)."""
        return blank_depth(observation["depth_m"]) if self.blank_depths else observation["depth_m"]

    def predict_chunks(self, observations: Sequence[dict]) -> np.ndarray:
        """One batched model call: (B, T, 7) float64 un-normalised actions for B observations."""
        import torch

        images = [self.observed_image(o) for o in observations]
        inputs = self.processor(
            images=images,
            text=[o["instruction"] for o in observations],
            unnorm_key=self.unnorm_key,
            depth=[self.observed_depth(o) for o in observations],
            intrinsic=np.stack([np.asarray(o["intrinsic"], np.float32) for o in observations]),
        )
        device = next(self.model.parameters()).device
        inputs = {k: v.to(device) if hasattr(v, "to") else v for k, v in inputs.items()}
        with torch.no_grad():
            out = self.model.predict_action(**inputs, processor=self.processor, unnorm_key=self.unnorm_key)
        actions = getattr(out, "actions", None)
        if isinstance(actions, torch.Tensor):
            chunks = actions.detach().cpu().numpy()
        else:  # older remote code: decode the tokens here
            ids = out.action_token_ids.cpu().numpy()
            chunks = np.asarray(self.processor.decode_actions(ids, unnorm_key=self.unnorm_key)["actions"])
        self.num_model_calls += 1
        self.batch_sizes.append(len(observations))
        return np.asarray(chunks, np.float64)

    # ------------------------------------------------------------------ acting
    def act(self, observations: Sequence[dict | None]) -> list[np.ndarray | None]:
        need = [
            i
            for i, o in enumerate(observations)
            if o is not None and (self.execution == "ensemble" or self._since_plan[i] >= self.replan_every)
        ]
        if need:
            chunks = self.predict_chunks([observations[i] for i in need])
            for i, chunk in zip(need, chunks):
                if self.execution == "ensemble":
                    self._chunks[i].append(chunk)
                else:
                    self._queues[i] = deque(chunk[: self.replan_every])
                self._since_plan[i] = 0
        out: list[np.ndarray | None] = []
        for i, o in enumerate(observations):
            if o is None:
                out.append(None)
                continue
            action = self._ensembled(i) if self.execution == "ensemble" else self._queues[i].popleft()
            self._since_plan[i] += 1
            out.append(self._sticky(i, np.asarray(action, np.float64)).astype(np.float32))
        return out

    def _ensembled(self, i: int) -> np.ndarray:
        from ..policy import ensemble_actions

        chunks = self._chunks[i]
        n = len(chunks)
        current = [chunk[n - 1 - j] for j, chunk in enumerate(chunks)]  # chunk j is n-1-j steps old
        return ensemble_actions(current, self.ensemble_decay)

    def _sticky(self, i: int, action: np.ndarray) -> np.ndarray:
        if self.sticky_gripper <= 0:
            return action
        if self._grip_hold[i] > 0:
            action[6] = self._grip_value[i]
            self._grip_hold[i] -= 1
        elif self._grip_value[i] is not None and action[6] != self._grip_value[i]:
            self._grip_hold[i] = self.sticky_gripper - 1
        self._grip_value[i] = float(action[6])
        return action
